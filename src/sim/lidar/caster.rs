//! The ray caster ([`Caster`]): per sweep, the boxes and facing walls within range are
//! binned by azimuth; per column the horizontal ray meets its bin's candidates as sorted
//! spans; per beam the elevation picks the nearest hit (or the ground). A tilted sensor
//! takes the exact per-ray path.

use std::f64::consts::PI;

use rand::RngCore;

#[cfg(test)]
use super::output::Surface;
use super::output::{
    probability_threshold, EmitParams, Emitter, RayGeom, Returns, Staged, GLASS_DROPOUT, GROUND_REFLECTIVITY,
};
use super::scene::{BoxMaterial, Obstacle, StaticScene};
use super::sensor::SensorModel;
use crate::geom::{point_in_polygon, wrap_angle, Point, Pose3};
#[cfg(test)]
use crate::log::map::{Building, Id};
#[cfg(test)]
use crate::log::HdMap;

/// An obstacle prepared for one sweep, relative to the sensor.
#[derive(Clone, Copy, Debug)]
pub(super) struct SweepBox {
    pub(super) cos: f64,
    pub(super) sin: f64,
    pub(super) half: [f64; 2],
    /// The sensor in the box frame.
    pub(super) origin: [f64; 2],
    pub(super) dz: [f32; 2],
    pub(super) material: BoxMaterial,
    pub(super) index: u32,
}

/// A building wall prepared for one sweep, relative to the sensor.
#[derive(Clone, Copy, Debug)]
pub(super) struct SweepWall {
    pub(super) a: [f64; 2],
    pub(super) e: [f64; 2],
    pub(super) inv_len: f64,
    pub(super) dz: [f32; 2],
    pub(super) building: u32,
    pub(super) reflectivity: f32,
    /// The building's roof is below the sensor, so rays over this wall may hit the roof.
    pub(super) roof: bool,
}

/// A candidate's extent along one horizontal ray.
#[derive(Clone, Copy, Debug)]
pub(super) struct Span {
    pub(super) t_in: f32,
    pub(super) t_out: f32,
    /// z extent relative to the sensor.
    pub(super) dz0: f32,
    pub(super) dz1: f32,
    /// |cos| of the horizontal angle between the ray and the entered face's normal.
    pub(super) cos_h: f32,
    /// Diffuse reflectivity of the surface (for boxes, of the body).
    pub(super) refl: f32,
    pub(super) tag: u32,
}

pub(super) const KIND_SHIFT: u32 = 29;
pub(super) const INDEX_MASK: u32 = (1 << KIND_SHIFT) - 1;
/// Box entered through a face at +-x of its frame (front or back).
pub(super) const KIND_BOX_X: u32 = 0;
/// Box entered through a side face (+-y).
pub(super) const KIND_BOX_Y: u32 = 1;
pub(super) const KIND_WALL: u32 = 2;
/// Wall of a building whose roof the sensor can see.
pub(super) const KIND_ROOF_WALL: u32 = 3;
pub(super) const KIND_GROUND: u32 = 4;
pub(super) const KIND_NONE: u32 = 5;
pub(super) const TAG_GROUND: u32 = KIND_GROUND << KIND_SHIFT;
pub(super) const TAG_NONE: u32 = KIND_NONE << KIND_SHIFT;

#[derive(Clone, Copy, Debug)]
pub(super) struct Hit {
    pub(super) t: f32,
    pub(super) tag: u32,
    /// Entered through a horizontal face (a box top or a roof).
    pub(super) top: bool,
    pub(super) cos_h: f32,
    pub(super) refl: f32,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Beam {
    pub(super) cos_e: f32,
    pub(super) inv_cos_e: f32,
    pub(super) sin_e: f32,
    pub(super) slope: f32,
    pub(super) inv_slope: f32,
    pub(super) shift: usize,
}

/// Reusable ray caster for one sensor model: holds the sensor's tables and the per-sweep
/// scratch space, so that casting a sweep allocates only its output.
#[derive(Clone, Debug)]
pub struct Caster {
    pub(super) sensor: SensorModel,
    pub(super) beams: Vec<Beam>,
    /// Sensor-frame unit direction of each column (cos, sin).
    pub(super) column_dirs: Vec<[f64; 2]>,
    pub(super) column_dirs32: Vec<[f32; 2]>,
    pub(super) scratch: Scratch,
}

#[derive(Clone, Debug, Default)]
pub(super) struct Scratch {
    pub(super) boxes: Vec<SweepBox>,
    pub(super) walls: Vec<SweepWall>,
    /// (first bin, bin count) of each candidate: boxes, then walls.
    pub(super) bin_ranges: Vec<(u32, u32)>,
    /// Lower bound on the horizontal distance to each candidate.
    pub(super) cand_near: Vec<f32>,
    pub(super) bin_start: Vec<u32>,
    pub(super) bin_items: Vec<u32>,
    /// Fill cursor while binning.
    pub(super) span_start: Vec<u32>,
    /// Per bin (level path): its range in `spans` and its directions.
    pub(super) bins: Vec<BinInfo>,
    pub(super) spans: Vec<Span>,
    /// Map-frame direction of each bin's centre (tilted path).
    pub(super) bin_dirs: Vec<[f64; 2]>,
    /// Per beam (level path): the distance to search to and what is hit there.
    pub(super) limits: Vec<(f32, u32)>,
    pub(super) seen: Vec<u32>,
    pub(super) epoch: u32,
}

/// What the level path needs per azimuth bin.
#[derive(Clone, Copy, Debug)]
pub(super) struct BinInfo {
    pub(super) spans: (u32, u32),
    /// Map-frame horizontal direction.
    pub(super) u: [f64; 2],
    /// Sensor-frame horizontal direction.
    pub(super) dir: [f32; 2],
}

impl Caster {
    /// # Panics
    /// If the sensor model does not [`validate`](SensorModel::validate).
    pub fn new(sensor: SensorModel) -> Caster {
        if let Err(e) = sensor.validate() {
            panic!("{e}");
        }
        let shifts = sensor.beam_shifts();
        let beams = sensor
            .elevations_deg
            .iter()
            .zip(shifts)
            .map(|(&e, shift)| {
                let e = (e as f64).to_radians();
                let slope = e.tan();
                // A horizontal laser is treated as (imperceptibly) rising.
                let slope = if slope.abs() < 1e-9 { 1e-9 } else { slope };
                Beam {
                    cos_e: e.cos() as f32,
                    inv_cos_e: (1.0 / e.cos()) as f32,
                    sin_e: e.sin() as f32,
                    slope: slope as f32,
                    inv_slope: (1.0 / slope) as f32,
                    shift,
                }
            })
            .collect();
        let column_dirs: Vec<[f64; 2]> = (0..sensor.azimuth_steps)
            .map(|c| {
                let (s, co) = sensor.column_azimuth(c).sin_cos();
                [co, s]
            })
            .collect();
        let column_dirs32 = column_dirs.iter().map(|&[c, s]: &[f64; 2]| [c as f32, s as f32]).collect();
        Caster { sensor, beams, column_dirs, column_dirs32, scratch: Scratch::default() }
    }

    pub fn sensor(&self) -> &SensorModel {
        &self.sensor
    }

    /// Casts one sweep from `map_from_lidar`. `ground_z` is the ground plane's height in
    /// the map frame; buildings stand on it. Draws exactly one `u64` from `rng` (the
    /// sweep's seed), so the result is deterministic for a given `rng` state and the
    /// caller's stream does not depend on the scene.
    pub fn cast<R: RngCore + ?Sized>(
        &mut self,
        map_from_lidar: Pose3,
        dynamic: &[Obstacle],
        scene: &StaticScene,
        ground_z: f64,
        rng: &mut R,
    ) -> Returns {
        let mut out = Returns::default();
        self.cast_into(map_from_lidar, dynamic, scene, ground_z, rng, &mut out);
        out
    }

    /// Like [`cast`](Caster::cast), reusing `out`'s buffers (it is cleared first).
    pub fn cast_into<R: RngCore + ?Sized>(
        &mut self,
        map_from_lidar: Pose3,
        dynamic: &[Obstacle],
        scene: &StaticScene,
        ground_z: f64,
        rng: &mut R,
        out: &mut Returns,
    ) {
        out.clear();
        let rays = self.sensor.rays_per_sweep();
        out.points.reserve(rays);
        out.intensity.reserve(rays);
        out.surface.reserve(rays);
        let q = map_from_lidar.rotation;
        let level = q[0].abs() < 1e-9 && q[1].abs() < 1e-9;
        let yaw = map_from_lidar.yaw();
        let s = map_from_lidar.translation;
        // Bin k's centre looks at map azimuth theta0 - k * step (clockwise, like columns).
        let theta0 = yaw + PI;
        self.prepare(s, theta0, dynamic, scene, ground_z);
        let sensor = &self.sensor;
        // The only draw from the caller's generator: per-ray randomness is a hash of this
        // seed and the ray's index, so it does not depend on what other rays hit.
        let seed = rng.next_u64();
        let unit = if sensor.range_resolution > 0.0 { sensor.range_resolution } else { 1.0 };
        // Range noise: sigma * z with z = ((sum of four random bytes + 2) / 256 - 2) * sqrt(3),
        // an Irwin-Hall approximation of a standard normal (exact mean, variance within
        // 0.002 %, tails cut at 3.46 sigma).
        let noise = sensor.range_noise_std / unit;
        let params = EmitParams {
            seed,
            drop_threshold: probability_threshold(sensor.dropout),
            glass_drop_threshold: if sensor.dropout > 0.0 {
                probability_threshold(1.0 - (1.0 - sensor.dropout) * (1.0 - GLASS_DROPOUT))
            } else {
                0
            },
            unit: unit as f32,
            inv_unit: (1.0 / unit) as f32,
            quantise: sensor.range_resolution > 0.0,
            noise_a: (noise * 3f64.sqrt() / 256.0) as f32,
            noise_b: (noise * 3f64.sqrt() * (2.0 / 256.0 - 2.0)) as f32,
            min_units: (sensor.min_range / unit) as f32,
            max_units: (sensor.max_range / unit) as f32,
        };
        if level {
            self.level_spans(yaw, s[2] - ground_z);
            self.cast_level(s, params, scene, out);
        } else {
            self.cast_general(&map_from_lidar, theta0, ground_z, params, scene, out);
        }
    }

    /// Finds this sweep's candidates and bins them by azimuth.
    pub(super) fn prepare(
        &mut self,
        s: [f64; 3],
        theta0: f64,
        dynamic: &[Obstacle],
        scene: &StaticScene,
        ground_z: f64,
    ) {
        let n = self.sensor.azimuth_steps;
        let step = std::f64::consts::TAU / n as f64;
        let max_range = self.sensor.max_range;
        let sc = &mut self.scratch;
        sc.boxes.clear();
        sc.walls.clear();
        sc.bin_ranges.clear();
        sc.cand_near.clear();
        // The bins overlapping the CCW azimuth interval [alpha0, alpha0 + width]; bin k
        // covers clockwise bin coordinates [k - 0.5, k + 0.5).
        let bins_of = |alpha0: f64, width: f64| -> (u32, u32) {
            // Rays of a tilted sensor find their bin by a small-angle estimate good to 1e-7.
            let margin = 1e-6;
            let f_end = ((theta0 - alpha0) / step).rem_euclid(n as f64);
            let lo = f_end - (width + margin) / step;
            let first = (lo + 0.5).floor();
            let last = (f_end + margin / step + 0.5).floor();
            let count = ((last - first) as i64 + 1).clamp(1, n as i64) as u32;
            (((first as i64).rem_euclid(n as i64)) as u32, count)
        };

        for (i, ob) in dynamic.iter().enumerate() {
            let half = [ob.size[0] * 0.5, ob.size[1] * 0.5];
            if !(half[0] > 0.0 && half[1] > 0.0 && ob.size[2] > 0.0) {
                continue;
            }
            let c = [ob.center[0] - s[0], ob.center[1] - s[1]];
            let dist = c[0].hypot(c[1]);
            if !dist.is_finite() || dist - half[0].hypot(half[1]) > max_range {
                continue;
            }
            let (sin, cos) = ob.yaw.sin_cos();
            let origin = [-(cos * c[0] + sin * c[1]), -(-sin * c[0] + cos * c[1])];
            if origin[0].abs() <= half[0] && origin[1].abs() <= half[1] {
                // The sensor is inside the box's footprint (its own vehicle): ignore it.
                continue;
            }
            let ac = c[1].atan2(c[0]);
            let (mut dlo, mut dhi) = (f64::INFINITY, f64::NEG_INFINITY);
            for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                let (lx, ly) = (sx * half[0], sy * half[1]);
                let p = [c[0] + cos * lx - sin * ly, c[1] + sin * lx + cos * ly];
                let d = wrap_angle(p[1].atan2(p[0]) - ac);
                dlo = dlo.min(d);
                dhi = dhi.max(d);
            }
            let half_h = ob.size[2] * 0.5;
            sc.boxes.push(SweepBox {
                cos,
                sin,
                half,
                origin,
                dz: [(ob.center[2] - half_h - s[2]) as f32, (ob.center[2] + half_h - s[2]) as f32],
                material: ob.material(),
                index: i as u32,
            });
            sc.bin_ranges.push(bins_of(ac + dlo, dhi - dlo));
            sc.cand_near.push((dist - half[0].hypot(half[1])).max(0.0) as f32);
        }

        if !scene.buildings.is_empty() {
            if sc.seen.len() < scene.buildings.len() {
                sc.seen.resize(scene.buildings.len(), 0);
            }
            if sc.epoch == u32::MAX {
                sc.seen.iter_mut().for_each(|v| *v = 0);
                sc.epoch = 0;
            }
            sc.epoch += 1;
            let (x0, y0) = scene.cell_of([s[0] - max_range, s[1] - max_range]);
            let (x1, y1) = scene.cell_of([s[0] + max_range, s[1] + max_range]);
            let r2 = max_range * max_range;
            for cy in y0..=y1 {
                for cx in x0..=x1 {
                    let cell = cy * scene.dims[0] + cx;
                    let items = &scene.cell_items
                        [scene.cell_start[cell] as usize..scene.cell_start[cell + 1] as usize];
                    for &bi in items {
                        if sc.seen[bi as usize] == sc.epoch {
                            continue;
                        }
                        sc.seen[bi as usize] = sc.epoch;
                        let b = &scene.buildings[bi as usize];
                        let dx = (b.lo[0] - s[0]).max(s[0] - b.hi[0]).max(0.0);
                        let dy = (b.lo[1] - s[1]).max(s[1] - b.hi[1]).max(0.0);
                        if dx * dx + dy * dy > r2 {
                            continue;
                        }
                        let top = ground_z + b.height;
                        let dz = [(ground_z - s[2]) as f32, (top - s[2]) as f32];
                        let roof = top < s[2];
                        for w in &scene.walls[b.walls.clone()] {
                            let a = [w.a[0] - s[0], w.a[1] - s[1]];
                            // Only faces looking at the sensor can be the first thing a ray meets.
                            if -(w.normal[0] * a[0] + w.normal[1] * a[1]) <= 1e-9 {
                                continue;
                            }
                            let e = w.e;
                            let len2 = e[0] * e[0] + e[1] * e[1];
                            let tt = (-(a[0] * e[0] + a[1] * e[1]) / len2).clamp(0.0, 1.0);
                            let (qx, qy) = (a[0] + tt * e[0], a[1] + tt * e[1]);
                            if qx * qx + qy * qy > r2 {
                                continue;
                            }
                            let aa = a[1].atan2(a[0]);
                            let ab = (a[1] + e[1]).atan2(a[0] + e[0]);
                            let w_ang = wrap_angle(ab - aa);
                            let (start, width) = if w_ang >= 0.0 { (aa, w_ang) } else { (ab, -w_ang) };
                            let reflectivity = b.reflectivity;
                            sc.walls.push(SweepWall {
                                a,
                                e,
                                inv_len: w.inv_len,
                                dz,
                                building: bi,
                                reflectivity,
                                roof,
                            });
                            sc.bin_ranges.push(bins_of(start, width));
                            sc.cand_near.push((qx * qx + qy * qy).sqrt() as f32);
                        }
                    }
                }
            }
        }

        // CSR of candidate ids (boxes, then walls) per bin.
        sc.bin_start.clear();
        sc.bin_start.resize(n + 1, 0);
        for &(first, count) in &sc.bin_ranges {
            let (first, count) = (first as usize, count as usize);
            let end = first + count;
            for k in first..end.min(n) {
                sc.bin_start[k + 1] += 1;
            }
            for k in 0..end.saturating_sub(n) {
                sc.bin_start[k + 1] += 1;
            }
        }
        for k in 0..n {
            sc.bin_start[k + 1] += sc.bin_start[k];
        }
        sc.bin_items.clear();
        sc.bin_items.resize(sc.bin_start[n] as usize, 0);
        sc.span_start.clear();
        sc.span_start.extend_from_slice(&sc.bin_start);
        for (id, &(first, count)) in sc.bin_ranges.iter().enumerate() {
            let mut k = first as usize;
            for _ in 0..count {
                let slot = &mut sc.span_start[k];
                sc.bin_items[*slot as usize] = id as u32;
                *slot += 1;
                k += 1;
                if k == n {
                    k = 0;
                }
            }
        }
    }

    /// Level sensor, stage 1: per bin, the spans of its candidates along the bin's
    /// horizontal ray, sorted by entry distance.
    pub(super) fn level_spans(&mut self, yaw: f64, height_above_ground: f64) {
        let n = self.sensor.azimuth_steps;
        let max_range = self.sensor.max_range as f32;
        let sc = &mut self.scratch;
        // Per-beam limits: the ground, else the horizontal reach of max_range.
        let h = -height_above_ground as f32;
        sc.limits.clear();
        sc.limits.extend(self.beams.iter().map(|b| {
            let t_max = max_range * b.cos_e;
            let t_ground = if b.slope < 0.0 && h < 0.0 { h / b.slope } else { f32::INFINITY };
            if t_ground <= t_max {
                (t_ground, TAG_GROUND)
            } else {
                (t_max, TAG_NONE)
            }
        }));
        let n_boxes = sc.boxes.len();
        let (sy, cy) = yaw.sin_cos();
        sc.spans.clear();
        sc.bins.clear();
        for k in 0..n {
            let [c, si] = self.column_dirs[k];
            let u = [cy * c - sy * si, sy * c + cy * si];
            let start = sc.spans.len();
            for &id in &sc.bin_items[sc.bin_start[k] as usize..sc.bin_start[k + 1] as usize] {
                let id = id as usize;
                let span = if id < n_boxes {
                    box_span(&sc.boxes[id], id, u)
                } else {
                    wall_span(&sc.walls[id - n_boxes], id - n_boxes, u)
                };
                if let Some(sp) = span {
                    if sp.t_in < max_range {
                        sc.spans.push(sp);
                    }
                }
            }
            let bin = &mut sc.spans[start..];
            if bin.len() > 1 {
                bin.sort_unstable_by(|a, b| a.t_in.total_cmp(&b.t_in));
            }
            sc.bins.push(BinInfo {
                spans: (start as u32, sc.spans.len() as u32),
                u,
                dir: self.column_dirs32[k],
            });
        }
    }

    /// Level sensor, stage 2: per column and beam, the nearest hit among the bin's spans.
    pub(super) fn cast_level(&self, s: [f64; 3], params: EmitParams, scene: &StaticScene, out: &mut Returns) {
        let out = &mut Staged::new(out);
        let n = self.sensor.azimuth_steps;
        let sc = &self.scratch;
        let emit = Emitter { p: params, boxes: &sc.boxes };
        let spans = &sc.spans;
        let bins = &sc.bins;
        let sxy = [s[0], s[1]];
        let mut ray = 0u64;
        for c in 0..n {
            for (beam, &(t_lim, tag)) in self.beams.iter().zip(&sc.limits) {
                ray += 1;
                let mut k = c + beam.shift;
                if k >= n {
                    k -= n;
                }
                let mut hit = Hit { t: t_lim, tag, top: false, cos_h: 0.0, refl: GROUND_REFLECTIVITY };
                let info = &bins[k];
                let (b0, b1) = info.spans;
                let bin = &spans[b0 as usize..b1 as usize];
                let u = info.u;
                resolve(bin, beam.slope, beam.inv_slope, &mut hit, |wi, t| {
                    roof_contains(scene, sc.walls[wi as usize].building, sxy, u, t)
                });
                if hit.tag == TAG_NONE {
                    continue;
                }
                let [dc, ds] = info.dir;
                let geom = RayGeom {
                    dir: [beam.cos_e * dc, beam.cos_e * ds, beam.sin_e],
                    cos_e: beam.cos_e,
                    sin_e_abs: beam.sin_e.abs(),
                    slope: beam.slope,
                    u,
                };
                emit.emit(hit, hit.t * beam.inv_cos_e, &geom, ray, out);
            }
        }
    }
}

impl Caster {
    /// The exact path for a tilted sensor: every ray is traced on its own against the
    /// candidates of the azimuth bin it falls in.
    pub(super) fn cast_general(
        &mut self,
        pose: &Pose3,
        theta0: f64,
        ground_z: f64,
        params: EmitParams,
        scene: &StaticScene,
        out: &mut Returns,
    ) {
        let n = self.sensor.azimuth_steps;
        let step = std::f64::consts::TAU / n as f64;
        let max_range = self.sensor.max_range;
        let Scratch { boxes, walls, bin_start, bin_items, cand_near, bin_dirs, .. } = &mut self.scratch;
        let (boxes, walls, cand_near) = (&boxes[..], &walls[..], &cand_near[..]);
        let n_boxes = boxes.len();
        // Nearest candidates first, so that a ray can stop at the first one beyond its hit.
        for k in 0..n {
            let items = &mut bin_items[bin_start[k] as usize..bin_start[k + 1] as usize];
            items.sort_unstable_by(|a, b| cand_near[*a as usize].total_cmp(&cand_near[*b as usize]));
        }
        // Map-frame directions of the bin centres, as the level path has them.
        let (sy, cy) = (theta0 - PI).sin_cos();
        bin_dirs.clear();
        bin_dirs.extend(self.column_dirs.iter().map(|&[c, si]| [cy * c - sy * si, sy * c + cy * si]));
        let rot = Pose3 { translation: [0.0; 3], rotation: pose.rotation };
        let [ex, ey, ez] =
            [rot.apply([1.0, 0.0, 0.0]), rot.apply([0.0, 1.0, 0.0]), rot.apply([0.0, 0.0, 1.0])];
        let s = pose.translation;
        let sxy = [s[0], s[1]];
        let h = ground_z - s[2];
        let emit = Emitter { p: params, boxes };
        let out = &mut Staged::new(out);
        let mut ray = 0u64;
        for c in 0..n {
            for beam in &self.beams {
                ray += 1;
                let mut k = c + beam.shift;
                if k >= n {
                    k -= n;
                }
                let [dc, ds] = self.column_dirs[k];
                let ds3 = [beam.cos_e as f64 * dc, beam.cos_e as f64 * ds, beam.sin_e as f64];
                let dir = [ds3[0] as f32, ds3[1] as f32, ds3[2] as f32];
                let d = [
                    ex[0] * ds3[0] + ey[0] * ds3[1] + ez[0] * ds3[2],
                    ex[1] * ds3[0] + ey[1] * ds3[1] + ez[1] * ds3[2],
                    ex[2] * ds3[0] + ey[2] * ds3[1] + ez[2] * ds3[2],
                ];
                let hz = (d[0] * d[0] + d[1] * d[1]).sqrt();
                if hz < 1e-6 {
                    // Straight up or down: only the ground can be hit.
                    if d[2] < 0.0 && h < 0.0 && h / d[2] <= max_range {
                        let t = (h / d[2]) as f32;
                        let hit =
                            Hit { t, tag: TAG_GROUND, top: true, cos_h: 0.0, refl: GROUND_REFLECTIVITY };
                        let geom = RayGeom { dir, cos_e: 0.0, sin_e_abs: 1.0, slope: -1e9, u: [1.0, 0.0] };
                        emit.emit(hit, hit.t, &geom, ray, out);
                    }
                    continue;
                }
                let u = [d[0] / hz, d[1] / hz];
                let slope = d[2] / hz;
                let slope = if slope.abs() < 1e-9 { 1e-9 } else { slope };
                let t_max = max_range * hz;
                let t_ground = if slope < 0.0 && h < 0.0 { h / slope } else { f64::INFINITY };
                let mut hit = if t_ground <= t_max {
                    Hit {
                        t: t_ground as f32,
                        tag: TAG_GROUND,
                        top: false,
                        cos_h: 0.0,
                        refl: GROUND_REFLECTIVITY,
                    }
                } else {
                    Hit { t: t_max as f32, tag: TAG_NONE, top: false, cos_h: 0.0, refl: 0.0 }
                };
                // The ray's bin: the level bin, moved by the angle the tilt turns the ray.
                let b = bin_dirs[k];
                let (sin_d, cos_d) = (b[0] * u[1] - b[1] * u[0], b[0] * u[0] + b[1] * u[1]);
                let delta = if cos_d > 0.99 {
                    let x2 = sin_d * sin_d;
                    sin_d * (1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0))) // asin, |x| < 0.141
                } else {
                    sin_d.atan2(cos_d)
                };
                // |delta| <= pi, so the sum is positive and truncation rounds it.
                let mut kb = (k as f64 - delta / step + 0.5 + n as f64) as usize;
                while kb >= n {
                    kb -= n;
                }
                let (slope32, inv32) = (slope as f32, (1.0 / slope) as f32);
                for &id in &bin_items[bin_start[kb] as usize..bin_start[kb + 1] as usize] {
                    let id = id as usize;
                    if cand_near[id] >= hit.t {
                        break;
                    }
                    let span = if id < n_boxes {
                        box_span(&boxes[id], id, u)
                    } else {
                        wall_span(&walls[id - n_boxes], id - n_boxes, u)
                    };
                    if let Some(sp) = span {
                        resolve(std::slice::from_ref(&sp), slope32, inv32, &mut hit, |wi, t| {
                            roof_contains(scene, walls[wi as usize].building, sxy, u, t)
                        });
                    }
                }
                if hit.tag == TAG_NONE {
                    continue;
                }
                let geom =
                    RayGeom { dir, cos_e: hz as f32, sin_e_abs: d[2].abs() as f32, slope: slope as f32, u };
                emit.emit(hit, (hit.t as f64 / hz) as f32, &geom, ray, out);
            }
        }
    }
}

/// The nearest hit among `spans` (sorted by `t_in`) for a ray of the given slope (dz per
/// horizontal metre), closer than `hit.t`; stops at the first span starting beyond the
/// best hit so far.
#[inline(always)]
pub(super) fn resolve(
    spans: &[Span],
    slope: f32,
    inv_slope: f32,
    hit: &mut Hit,
    mut roof_contains: impl FnMut(u32, f32) -> bool,
) {
    for sp in spans {
        if sp.t_in >= hit.t {
            break;
        }
        // The 3-D slab test: the horizontal interval meets the z window.
        let za = sp.dz0 * inv_slope;
        let zb = sp.dz1 * inv_slope;
        let (zlo, zhi) = if za < zb { (za, zb) } else { (zb, za) };
        // (Plain comparisons: no NaN can occur here, and they compile to minss/maxss.)
        let lo = if sp.t_in > zlo { sp.t_in } else { zlo };
        let hi = if sp.t_out < zhi { sp.t_out } else { zhi };
        if lo <= hi {
            if lo < hit.t {
                *hit = Hit { t: lo, tag: sp.tag, top: zlo > sp.t_in, cos_h: sp.cos_h, refl: sp.refl };
            }
        } else if sp.tag >> KIND_SHIFT == KIND_ROOF_WALL && slope < 0.0 && slope * sp.t_in > sp.dz1 {
            // Over the wall of a building lower than the sensor, coming down: the roof?
            let t_roof = sp.dz1 * inv_slope;
            if t_roof < hit.t && roof_contains(sp.tag & INDEX_MASK, t_roof) {
                *hit = Hit { t: t_roof, tag: sp.tag, top: true, cos_h: sp.cos_h, refl: sp.refl };
            }
        }
    }
}

/// Whether the point `t` along the horizontal ray `u` from `sxy` lies on building `b`'s roof.
pub(super) fn roof_contains(scene: &StaticScene, b: u32, sxy: [f64; 2], u: [f64; 2], t: f32) -> bool {
    let t = t as f64;
    let p = Point::new(sxy[0] + u[0] * t, sxy[1] + u[1] * t);
    point_in_polygon(p, &scene.buildings[b as usize].polygon)
}

/// The horizontal ray `u` (from the sensor) against an oriented box's footprint.
#[inline(always)]
pub(super) fn box_span(bx: &SweepBox, id: usize, u: [f64; 2]) -> Option<Span> {
    let ux = bx.cos * u[0] + bx.sin * u[1];
    let uy = -bx.sin * u[0] + bx.cos * u[1];
    let [ox, oy] = bx.origin;
    let [hx, hy] = bx.half;
    let (ix, iy) = (1.0 / ux, 1.0 / uy);
    let (a, b) = ((-hx - ox) * ix, (hx - ox) * ix);
    let (tx0, tx1) = if a < b { (a, b) } else { (b, a) };
    let (a, b) = ((-hy - oy) * iy, (hy - oy) * iy);
    let (ty0, ty1) = if a < b { (a, b) } else { (b, a) };
    let t_in = tx0.max(ty0);
    let t_out = tx1.min(ty1);
    if !(t_in <= t_out && t_out > 0.0) {
        return None;
    }
    let (kind, cos_h) = if tx0 > ty0 { (KIND_BOX_X, ux.abs()) } else { (KIND_BOX_Y, uy.abs()) };
    Some(Span {
        t_in: t_in.max(0.0) as f32,
        t_out: t_out as f32,
        dz0: bx.dz[0],
        dz1: bx.dz[1],
        cos_h: cos_h as f32,
        refl: bx.material.body_reflectivity(),
        tag: (kind << KIND_SHIFT) | id as u32,
    })
}

/// The horizontal ray `u` (from the sensor) against a wall's footprint segment.
#[inline(always)]
pub(super) fn wall_span(w: &SweepWall, id: usize, u: [f64; 2]) -> Option<Span> {
    let [a0, a1] = w.a;
    let [e0, e1] = w.e;
    let denom = u[0] * e1 - u[1] * e0;
    if denom.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / denom;
    let t = (a0 * e1 - a1 * e0) * inv;
    let s = (a0 * u[1] - a1 * u[0]) * inv;
    if !((0.0..=1.0).contains(&s) && t > 0.0) {
        return None;
    }
    let kind = if w.roof { KIND_ROOF_WALL } else { KIND_WALL };
    Some(Span {
        t_in: t as f32,
        t_out: t as f32,
        dz0: w.dz[0],
        dz1: w.dz[1],
        cos_h: (denom.abs() * w.inv_len) as f32,
        refl: w.reflectivity,
        tag: (kind << KIND_SHIFT) | id as u32,
    })
}

/// Casts one sweep (see [`Caster::cast`]); keep a [`Caster`] to reuse its buffers.
pub fn cast<R: RngCore + ?Sized>(
    sensor: &SensorModel,
    map_from_lidar: Pose3,
    dynamic: &[Obstacle],
    scene: &StaticScene,
    ground_z: f64,
    rng: &mut R,
) -> Returns {
    Caster::new(sensor.clone()).cast(map_from_lidar, dynamic, scene, ground_z, rng)
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// No noise, no dropout, no quantisation: answers are exact.
    fn quiet(sensor: SensorModel) -> SensorModel {
        SensorModel { range_noise_std: 0.0, dropout: 0.0, range_resolution: 0.0, ..sensor }
    }

    fn rng(seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(seed)
    }

    fn building(id: Id, x0: f64, y0: f64, x1: f64, y1: f64, height: f64) -> Building {
        let polygon = vec![Point::new(x0, y0), Point::new(x1, y0), Point::new(x1, y1), Point::new(x0, y1)];
        Building { id, polygon, height }
    }

    fn scene_of(buildings: &[Building]) -> StaticScene {
        let mut map = HdMap::new("test");
        for b in buildings {
            map.buildings.insert(b.id, b.clone());
        }
        StaticScene::new(&map)
    }

    fn car_at(x: f64, y: f64, yaw: f64) -> Obstacle {
        Obstacle { center: [x, y, 0.75], yaw, size: [4.5, 1.9, 1.5] }
    }

    fn on(r: &Returns, want: Surface) -> Vec<[f32; 3]> {
        r.points.iter().zip(&r.surface).filter(|(_, s)| **s == want).map(|(p, _)| *p).collect()
    }

    #[test]
    fn sensor_tables() {
        let v = SensorModel::vlp32c();
        assert_eq!(v.beams(), 32);
        assert_eq!(v.rays_per_sweep(), 57_600);
        let min = v.elevations_deg.iter().copied().fold(f32::INFINITY, f32::min);
        let max = v.elevations_deg.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!((min, max), (-25.0, 15.0));
        assert_eq!(v.beam_shifts()[..3], [7, 1800 - 21, 7]);
        assert_eq!(v.sweep_period(), 100_000_000);
        let h = SensorModel::hdl64e();
        assert_eq!(h.beams(), 64);
        assert!((h.elevations_deg[0] - 2.0).abs() < 1e-6 && (h.elevations_deg[31] + 8.333).abs() < 1e-3);
        assert!((h.elevations_deg[32] + 8.833).abs() < 1e-6 && (h.elevations_deg[63] + 24.333).abs() < 1e-3);
        for s in [v, h, SensorModel::vlp16(), SensorModel::test_sensor()] {
            s.validate().unwrap();
        }
        let bad = SensorModel { azimuth_offsets_deg: vec![0.0; 3], ..SensorModel::vlp16() };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn columns_look_where_documented() {
        let s = SensorModel::test_sensor();
        assert!((s.column_azimuth(0) - PI).abs() < 1e-12);
        assert!((s.column_azimuth(90) - PI / 2.0).abs() < 1e-12);
        assert!(s.column_azimuth(180).abs() < 1e-12);
        assert!((s.column_azimuth(270) + PI / 2.0).abs() < 1e-12);
    }

    #[test]
    fn box_ahead_gives_returns_at_its_range_in_the_right_columns() {
        let sensor = quiet(SensorModel::test_sensor());
        let pose = Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.0);
        // Near face at x = 8, 2 m wide, as tall as the sensor.
        let boxes = [Obstacle { center: [10.0, 0.0, 0.9], yaw: 0.0, size: [4.0, 2.0, 1.8] }];
        let r = cast(&sensor, pose, &boxes, &StaticScene::empty(), 0.0, &mut rng(1));
        let hits = on(&r, Surface::Obstacle(0));
        // Columns within atan(1/8) = 7.1 degrees of forward: 15 columns of 1 degree; the
        // lasers that meet the face between z = 0 and 1.8: -11, -9, ..., -1 degrees.
        assert_eq!(hits.len(), 15 * 6);
        assert_eq!(r.points_per_obstacle(1), vec![90]);
        for p in &hits {
            assert!((p[0] - 8.0).abs() < 1e-4, "{p:?}");
            assert!(p[1].abs() <= 1.0 + 1e-4 && p[2] <= 1e-4 && p[2] >= -1.8 - 1e-4, "{p:?}");
            let az = (p[1] as f64).atan2(p[0] as f64).to_degrees();
            assert!(az.abs() <= 7.01, "{az}");
        }
        // With the default noise the ranges stay within a few sigma.
        let noisy = SensorModel { dropout: 0.0, ..SensorModel::test_sensor() };
        let r = cast(&noisy, pose, &boxes, &StaticScene::empty(), 0.0, &mut rng(2));
        let hits = on(&r, Surface::Obstacle(0));
        assert_eq!(hits.len(), 90);
        for p in &hits {
            let range = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let true_range = 8.0 * range / p[0];
            assert!((range - true_range).abs() < 4.0 * 0.03 + 0.002, "{range} vs {true_range}");
        }
    }

    #[test]
    fn ground_ring_radius_is_height_over_tan_elevation() {
        let sensor = quiet(SensorModel::test_sensor());
        let h = 1.8;
        let r = cast(
            &sensor,
            Pose3::from_xyz_yaw(5.0, -3.0, h + 0.5, 0.3),
            &[],
            &StaticScene::empty(),
            0.5,
            &mut rng(3),
        );
        // Downward lasers whose ring lies within 100 m, in laser-id order.
        let rings: Vec<f64> = sensor
            .elevations_deg
            .iter()
            .filter(|e| **e < 0.0)
            .map(|e| h / (-(*e as f64)).to_radians().tan())
            .filter(|d| d.hypot(h) <= sensor.max_range)
            .collect();
        assert_eq!(rings.len(), 7);
        assert_eq!(r.len(), 360 * rings.len());
        for (i, p) in r.points.iter().enumerate() {
            assert!((p[2] as f64 + h).abs() < 1e-4);
            let radius = (p[0] as f64).hypot(p[1] as f64);
            assert!((radius - rings[i % rings.len()]).abs() < 1e-3 * radius, "{radius}");
        }
        // First column looks backwards.
        assert!(r.points[0][0] < 0.0 && r.points[0][1].abs() < 1e-4);
    }

    #[test]
    fn building_wall_occludes_a_box_behind_it() {
        let sensor = quiet(SensorModel::vlp32c());
        let scene = scene_of(&[building(7, 5.0, -5.0, 6.0, 5.0, 10.0)]);
        let pose = Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.0);
        let boxes = [car_at(12.0, 0.0, 0.0)];
        let r = cast(&sensor, pose, &boxes, &scene, 0.0, &mut rng(4));
        assert!(on(&r, Surface::Obstacle(0)).is_empty());
        let wall = on(&r, Surface::Building);
        assert!(wall.len() > 1000);
        for p in &wall {
            assert!((p[0] - 5.0).abs() < 1e-3 && p[1].abs() <= 5.0 + 1e-3, "{p:?}");
            assert!(p[2] >= -1.8 - 1e-3 && p[2] <= 8.2 + 1e-3);
        }
        // Without the building the car is seen.
        let r = cast(&sensor, pose, &boxes, &StaticScene::empty(), 0.0, &mut rng(4));
        assert!(on(&r, Surface::Obstacle(0)).len() > 100);
    }

    #[test]
    fn nearer_box_hides_farther_box() {
        let sensor = quiet(SensorModel::vlp32c());
        let pose = Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.0);
        let van = Obstacle { center: [10.0, 0.0, 1.5], yaw: 0.0, size: [5.0, 2.2, 3.0] };
        let boxes = [car_at(20.0, 0.0, 0.0), van];
        let r = cast(&sensor, pose, &boxes, &StaticScene::empty(), 0.0, &mut rng(5));
        let counts = r.points_per_obstacle(2);
        assert!(counts[1] > 100);
        assert_eq!(counts[0], 0, "{counts:?}");
        // Behind a lower car, the far car's upper part shows over the near car's roof.
        let boxes = [car_at(20.0, 0.0, 0.0), car_at(10.0, 0.0, 0.0)];
        let r = cast(&sensor, pose, &boxes, &StaticScene::empty(), 0.0, &mut rng(5));
        let far = on(&r, Surface::Obstacle(0));
        assert!(!far.is_empty());
        for p in far {
            let range = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            assert!(p[2] > -0.45 && (p[2] / range).asin().to_degrees() > -1.5, "{p:?}");
        }
    }

    #[test]
    fn points_are_in_the_sensor_frame() {
        let sensor = quiet(SensorModel::vlp32c());
        let pose = Pose3::from_xyz_yaw(100.0, 50.0, 2.0, std::f64::consts::FRAC_PI_2);
        // 10 m ahead of the sensor (map +y), its near face at map y = 58.
        let boxes = [Obstacle { center: [100.0, 60.0, 1.0], yaw: 0.0, size: [2.0, 4.0, 1.6] }];
        let r = cast(&sensor, pose, &boxes, &StaticScene::empty(), 0.2, &mut rng(6));
        let hits = on(&r, Surface::Obstacle(0));
        assert!(hits.len() > 50);
        let mut top = 0;
        for p in &hits {
            if (p[2] + 0.2).abs() < 1e-3 {
                top += 1; // the box top at z = 1.8 in the map, 0.2 m below the sensor
                assert!(p[0] >= 8.0 - 1e-3 && p[0] <= 12.0 + 1e-3, "{p:?}");
            } else {
                assert!((p[0] - 8.0).abs() < 1e-3, "{p:?}");
            }
            assert!(p[1].abs() <= 1.0 + 1e-3, "{p:?}");
        }
        assert!(top > 0);
        for (p, s) in r.points.iter().zip(&r.surface) {
            let m = pose.apply([p[0] as f64, p[1] as f64, p[2] as f64]);
            if *s == Surface::Ground {
                assert!((p[2] + 1.8).abs() < 1e-3);
                assert!((m[2] - 0.2).abs() < 1e-3);
            } else {
                assert!(m[1] >= 58.0 - 1e-3 && m[2] <= 1.8 + 1e-3, "{m:?}");
            }
        }
    }

    #[test]
    fn tilted_sensor_is_exact() {
        let sensor = quiet(SensorModel::vlp32c());
        let scene = scene_of(&[
            building(1, 15.0, -20.0, 25.0, 20.0, 12.0),
            building(2, -30.0, 10.0, -10.0, 30.0, 6.0),
        ]);
        let boxes = [car_at(8.0, 3.0, 0.4), car_at(-6.0, -4.0, 2.0), car_at(0.0, 9.0, 1.0)];
        // Pitched 10 degrees down and rolled 3 degrees: map-frame points must still lie on
        // the ground, the walls and the boxes.
        let pitch = 10f64.to_radians();
        let roll = 3f64.to_radians();
        let qp = [0.0, (pitch / 2.0).sin(), 0.0, (pitch / 2.0).cos()];
        let qr = [(roll / 2.0).sin(), 0.0, 0.0, (roll / 2.0).cos()];
        let base = Pose3::from_xyz_yaw(0.0, 0.0, 1.9, 0.25);
        let pose = base
            .compose(&Pose3 { translation: [0.0; 3], rotation: qp })
            .compose(&Pose3 { translation: [0.0; 3], rotation: qr });
        let r = cast(&sensor, pose, &boxes, &scene, 0.0, &mut rng(7));
        let counts = r.points_per_obstacle(3);
        assert!(counts.iter().all(|c| *c > 20), "{counts:?}");
        let mut seen = [0; 3];
        for (p, s) in r.points.iter().zip(&r.surface) {
            let m = pose.apply([p[0] as f64, p[1] as f64, p[2] as f64]);
            match s {
                Surface::Ground => {
                    seen[0] += 1;
                    assert!(m[2].abs() < 1e-3, "{m:?}")
                }
                Surface::Building => {
                    seen[1] += 1;
                    let on_b1 =
                        (m[0] - 15.0).abs() < 1e-3 && m[1].abs() <= 20.0 + 1e-3 && m[2] <= 12.0 + 1e-3;
                    let on_b2 =
                        ((m[0] + 10.0).abs() < 1e-3 || (m[1] - 10.0).abs() < 1e-3) && m[2] <= 6.0 + 1e-3;
                    assert!(on_b1 || on_b2, "{m:?}");
                }
                Surface::Obstacle(i) => {
                    seen[2] += 1;
                    let b = &boxes[*i as usize];
                    let d = [m[0] - b.center[0], m[1] - b.center[1], m[2] - b.center[2]];
                    let (s, c) = b.yaw.sin_cos();
                    let l = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
                    for k in 0..3 {
                        assert!(l[k].abs() <= b.size[k] / 2.0 + 1e-3, "{l:?}");
                    }
                }
            }
        }
        assert!(seen.iter().all(|n| *n > 0));
    }

    #[test]
    fn general_path_matches_level_path() {
        // Noise and dropout on (the random streams must stay in step), no quantisation.
        let sensor = SensorModel { range_resolution: 0.0, ..SensorModel::vlp32c() };
        let scene = scene_of(&[
            building(1, 15.0, -20.0, 25.0, 20.0, 12.0),
            building(2, -30.0, 10.0, -10.0, 30.0, 6.0),
            building(3, -8.0, -12.0, -4.0, -8.0, 1.0),
        ]);
        let boxes = [car_at(8.0, 3.0, 0.4), car_at(-6.0, -4.0, 2.0), car_at(0.0, 9.0, 1.0)];
        let level = Pose3::from_xyz_yaw(1.0, 2.0, 1.9, -0.7);
        // A tilt of 1e-8 rad forces the per-ray path without changing the answer (beyond
        // what the tilt moves grazing ground hits: 1e-8 / tan(1.3°) relative).
        let eps = 1e-8f64;
        let tilt =
            Pose3 { translation: [0.0; 3], rotation: [(eps / 2.0).sin(), 0.0, 0.0, (eps / 2.0).cos()] };
        let a = cast(&sensor, level, &boxes, &scene, 0.0, &mut rng(8));
        let b = cast(&sensor, level.compose(&tilt), &boxes, &scene, 0.0, &mut rng(8));
        assert_eq!(a.len(), b.len());
        assert_eq!(a.surface, b.surface);
        for (p, q) in a.points.iter().zip(&b.points) {
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() < 1e-3, "{p:?} {q:?}");
            }
        }
        for (i, j) in a.intensity.iter().zip(&b.intensity) {
            assert!((i - j).abs() < 1.01 / 255.0);
        }
    }

    #[test]
    fn roofs_below_the_sensor_are_seen() {
        let sensor = quiet(SensorModel::vlp32c());
        let pose = Pose3::from_xyz_yaw(0.0, 0.0, 2.5, 0.0);
        // A 1 m high building 4..8 m ahead and a car to the left.
        let scene = scene_of(&[building(1, 4.0, -2.0, 8.0, 2.0, 1.0)]);
        let boxes = [car_at(0.0, 7.0, 0.0)];
        let r = cast(&sensor, pose, &boxes, &scene, 0.0, &mut rng(9));
        let roof: Vec<_> =
            on(&r, Surface::Building).into_iter().filter(|p| (p[2] + 1.5).abs() < 1e-3).collect();
        assert!(roof.len() > 20);
        for p in &roof {
            assert!(p[0] > 4.0 && p[0] <= 8.0 + 1e-3 && p[1].abs() <= 2.0 + 1e-3, "{p:?}");
        }
        for p in on(&r, Surface::Building) {
            assert!(p[2] <= -1.5 + 1e-3 && p[0] >= 4.0 - 1e-3 && p[0] <= 8.0 + 1e-3, "{p:?}");
        }
        // The far side of the roof hides nothing behind: ground continues beyond x = 8.
        assert!(on(&r, Surface::Ground).iter().any(|p| p[0] > 9.0 && p[1].abs() < 1.0));
        let car_top = on(&r, Surface::Obstacle(0)).into_iter().filter(|p| (p[2] + 1.0).abs() < 1e-3).count();
        assert!(car_top > 10);
    }

    #[test]
    fn no_returns_beyond_max_range() {
        let sensor = SensorModel { max_range: 30.0, ..SensorModel::vlp32c() };
        let scene = scene_of(&[
            building(1, 25.0, -40.0, 35.0, 40.0, 20.0),
            building(2, -60.0, -5.0, -50.0, 5.0, 8.0),
        ]);
        let boxes = [car_at(29.0, -15.0, 0.0), car_at(-20.0, 0.0, 0.0), car_at(0.0, 40.0, 0.0)];
        let r = cast(&sensor, Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.0), &boxes, &scene, 0.0, &mut rng(10));
        assert!(r.len() > 10_000);
        for p in &r.points {
            let range = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            // (The f32 direction's norm is 1 within 1e-7.)
            assert!((1.0 - 1e-4..=30.0 + 1e-4).contains(&range), "{range}");
        }
        assert_eq!(r.points_per_obstacle(3)[2], 0);
    }

    #[test]
    fn dropout_rate_is_as_configured() {
        let base = SensorModel { range_noise_std: 0.0, ..SensorModel::vlp32c() };
        let pose = Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.0);
        let all = cast(
            &SensorModel { dropout: 0.0, ..base.clone() },
            pose,
            &[],
            &StaticScene::empty(),
            0.0,
            &mut rng(11),
        );
        let some =
            cast(&SensorModel { dropout: 0.2, ..base }, pose, &[], &StaticScene::empty(), 0.0, &mut rng(11));
        let kept = some.len() as f64 / all.len() as f64;
        assert!(all.len() > 20_000);
        assert!((kept - 0.8).abs() < 0.01, "{kept}");
    }

    #[test]
    fn empty_scene_gives_ground_returns_only() {
        let sensor = SensorModel::vlp32c();
        let r = cast(
            &sensor,
            Pose3::from_xyz_yaw(3.0, 4.0, 1.8, 1.0),
            &[],
            &StaticScene::empty(),
            0.0,
            &mut rng(12),
        );
        assert!(r.len() > 20_000);
        assert!(r.surface.iter().all(|s| *s == Surface::Ground));
        assert!(r.points.iter().all(|p| (p[2] + 1.8).abs() < 0.05));
        // No upward laser sees anything.
        let map = HdMap::new("empty");
        let r2 = cast(
            &sensor,
            Pose3::from_xyz_yaw(3.0, 4.0, 1.8, 1.0),
            &[],
            &StaticScene::new(&map),
            0.0,
            &mut rng(12),
        );
        assert_eq!(r, r2);
    }

    #[test]
    fn deterministic_for_a_seed() {
        let sensor = SensorModel::vlp32c();
        let scene = scene_of(&[building(1, 15.0, -20.0, 25.0, 20.0, 12.0)]);
        let boxes = [car_at(8.0, 3.0, 0.4), car_at(-6.0, -4.0, 2.0)];
        let pose = Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.3);
        let mut caster = Caster::new(sensor);
        let a = caster.cast(pose, &boxes, &scene, 0.0, &mut rng(13));
        let b = caster.cast(pose, &boxes, &scene, 0.0, &mut rng(13));
        let c = caster.cast(pose, &boxes, &scene, 0.0, &mut rng(14));
        assert_eq!(a, b);
        assert_ne!(a, c);
        let sweep = a.into_sweep(42);
        assert_eq!(sweep.time, 42);
        assert_eq!(sweep.intensity.as_ref().map(|i| i.len()), Some(sweep.points.len()));
    }

    #[test]
    fn intensity_is_plausible_per_material() {
        let sensor = SensorModel::vlp32c();
        let scene = scene_of(&[building(1, 15.0, -20.0, 25.0, 20.0, 12.0)]);
        let boxes = [car_at(8.0, 3.0, 0.0), car_at(-8.0, 0.0, 0.0)];
        let r = cast(&sensor, Pose3::from_xyz_yaw(0.0, 0.0, 1.8, 0.0), &boxes, &scene, 0.0, &mut rng(15));
        let mean = |f: &dyn Fn(&Surface) -> bool| {
            let v: Vec<f32> =
                r.intensity.iter().zip(&r.surface).filter(|(_, s)| f(s)).map(|(i, _)| *i).collect();
            assert!(!v.is_empty());
            v.iter().sum::<f32>() / v.len() as f32
        };
        let ground = mean(&|s| *s == Surface::Ground);
        let wall = mean(&|s| *s == Surface::Building);
        let car = mean(&|s| matches!(s, Surface::Obstacle(_)));
        assert!(ground < wall && ground < car, "{ground} {wall} {car}");
        assert!(r.intensity.iter().all(|i| (0.0..=1.0).contains(i)));
        // The rear of the car at -8 m shows its licence plate.
        let bright =
            r.intensity.iter().zip(&r.surface).filter(|(i, s)| **s == Surface::Obstacle(1) && **i > 0.6);
        assert!(bright.count() > 0);
    }

    #[test]
    fn scene_accepts_clockwise_closed_polygons() {
        let mut b = building(1, 0.0, 0.0, 10.0, 10.0, 5.0);
        b.polygon.reverse();
        b.polygon.push(b.polygon[0]);
        let flat = Building { id: 2, polygon: vec![Point::new(0.0, 0.0), Point::new(1.0, 0.0)], height: 3.0 };
        let scene = scene_of(&[b, flat]);
        assert_eq!(scene.building_count(), 1);
        assert_eq!(scene.wall_count(), 4);
        // Seen from outside, on every side.
        for (x, y) in [(-5.0, 5.0), (15.0, 5.0), (5.0, -5.0), (5.0, 15.0)] {
            let r = cast(
                &SensorModel::test_sensor(),
                Pose3::from_xyz_yaw(x, y, 1.8, 0.0),
                &[],
                &scene,
                0.0,
                &mut rng(16),
            );
            assert!(on(&r, Surface::Building).len() > 50);
        }
    }
}
