//! The learned tagger's inputs and targets (issue 4, section 1): bird's-eye-view tensors
//! of the last N LiDAR sweeps and of the HD map, in the SDV's frame at one timestep, and
//! the per-attribute targets with their supervision masks on the output grid.
//!
//! - **LiDAR**: the last `sweeps` sweeps, `sweep_spacing_ns` apart by their timestamps (the
//!   paper: 10 sweeps at 5 Hz, i.e. every other sweep of a 10 Hz log), each within
//!   `sweep_tolerance_ns` of its time ([`sweep_history`]; a frame with a gap is not drawn
//!   from stale sweeps), moved into the SDV frame at time `t` with the ego poses
//!   (ego-motion compensation), voxelized into occupancy with `z_bins` height bins; channel
//!   `k * z_bins + z` is sweep `k` (0 = newest), height bin `z`.
//! - **Map**: one channel per [`MapChannel`] (15), drawn in the SDV frame.
//! - **Targets**: V's ground truth per attribute on the output grid (from the track
//!   tagger's rasterization) and where each is supervised: actions, interactions, speed and
//!   the causal set where a vehicle is, map tags where an intersection is, densities
//!   everywhere.
//!
//! Tensors are `ndarray::Array3<f32>` in CHW order. Pure.

use ndarray::Array3;

use crate::geom::{Point, Pose2};
use crate::labels::TaggedFrame;
use crate::labels::{Attribute, AttributeGroup, AttributeKind, BevGrid};
use crate::log::map::TurnDirection;
use crate::log::{HdMap, Log, Nanos};
use crate::regions::for_cells_in_polygon;

/// The map layers, in channel order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MapChannel {
    /// Drivable area polygons.
    DrivableArea,
    /// Lane polygons (between the lane's boundaries).
    Lanes,
    /// Lane centrelines.
    Centerlines,
    /// Lane boundaries.
    LaneBoundaries,
    /// Lane direction relative to the SDV's heading, cosine, on lane polygons.
    LaneDirectionCos,
    /// Lane direction relative to the SDV's heading, sine, on lane polygons.
    LaneDirectionSin,
    /// Lanes inside intersections.
    IntersectionLanes,
    /// Left-turn lanes.
    LeftTurnLanes,
    /// Right-turn lanes.
    RightTurnLanes,
    /// Speed limit on lane polygons, in units of 30 m/s.
    SpeedLimit,
    /// Intersection polygons (not their arm counts: those are what `three_way`/`four_way`
    /// tag).
    Intersections,
    /// Pedestrian crossings.
    Crossings,
    /// Sidewalks.
    Sidewalks,
    /// Traffic lights (a 1.5 m disc at each).
    TrafficLights,
    /// Stop lines.
    StopLines,
}

impl MapChannel {
    pub const ALL: [MapChannel; 15] = [
        MapChannel::DrivableArea,
        MapChannel::Lanes,
        MapChannel::Centerlines,
        MapChannel::LaneBoundaries,
        MapChannel::LaneDirectionCos,
        MapChannel::LaneDirectionSin,
        MapChannel::IntersectionLanes,
        MapChannel::LeftTurnLanes,
        MapChannel::RightTurnLanes,
        MapChannel::SpeedLimit,
        MapChannel::Intersections,
        MapChannel::Crossings,
        MapChannel::Sidewalks,
        MapChannel::TrafficLights,
        MapChannel::StopLines,
    ];

    pub fn index(self) -> usize {
        MapChannel::ALL.iter().position(|&c| c == self).expect("in ALL")
    }
}

/// Rasterization settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RasterConfig {
    /// The input grid (paper: 0.5 m, 160 x 280).
    pub input: BevGrid,
    /// The output (embedding) grid (paper: the input downsampled by 2).
    pub output: BevGrid,
    /// Sweeps per frame (paper: 10).
    pub sweeps: usize,
    /// Time between the sweeps of a frame's history, ns (paper: 200 ms, 5 Hz). Chosen by
    /// time, not by position in the log ([`sweep_history`]).
    pub sweep_spacing_ns: u64,
    /// How far from its time a sweep may be and still stand for it, ns (50 ms: half a
    /// 10 Hz sensor's period, so a neighbouring sweep never stands in for a dropped one).
    pub sweep_tolerance_ns: u64,
    /// Height bins (paper: 3 of 1 m).
    pub z_bins: usize,
    /// Lowest height, metres in the SDV frame (the ground is near 0).
    pub z_min: f64,
    pub z_step: f64,
}

impl RasterConfig {
    /// The paper's: 10 sweeps at 5 Hz, 160 x 280 at 0.5 m, 3 height bins of 1 m, output
    /// 80 x 140 at 1 m.
    pub fn paper() -> RasterConfig {
        RasterConfig {
            input: BevGrid::paper(),
            output: BevGrid::paper_output(),
            sweeps: 10,
            sweep_spacing_ns: 200_000_000,
            sweep_tolerance_ns: 50_000_000,
            z_bins: 3,
            z_min: -0.5,
            z_step: 1.0,
        }
    }

    /// A small one for tests: 2 sweeps, 40 m x 24 m at 1 m, output at 2 m.
    pub fn small() -> RasterConfig {
        RasterConfig {
            input: BevGrid::new(1.0, 24.0, 16.0, 12.0, 12.0),
            output: BevGrid::new(2.0, 24.0, 16.0, 12.0, 12.0),
            sweeps: 2,
            sweep_spacing_ns: 200_000_000,
            sweep_tolerance_ns: 50_000_000,
            z_bins: 3,
            z_min: -0.5,
            z_step: 1.0,
        }
    }

    pub fn lidar_channels(&self) -> usize {
        self.sweeps * self.z_bins
    }

    /// How far back a frame's history reaches: the oldest sweep's age.
    pub fn history_ns(&self) -> u64 {
        self.sweeps.saturating_sub(1) as u64 * self.sweep_spacing_ns
    }
}

/// Why a frame's LiDAR input cannot be made the way the network was trained on it: every
/// model here is trained on frames with their whole sweep history, so such a frame is
/// skipped, never filled with whatever sweep is nearest.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum HistoryGap {
    /// No SDV pose at the frame's time (or at a history sweep's).
    NoPose { at: Nanos },
    /// No sweep within the tolerance of the frame; `newest` is the last one before it.
    Stale { frame: Nanos, newest: Option<Nanos> },
    /// No sweep within the tolerance of where history sweep `k` (0 = newest) should be:
    /// dropped, or before the log's first sweep.
    Missing { k: usize, at: Nanos },
}

impl HistoryGap {
    /// In words, with times in seconds from `start` (the log's start).
    pub fn describe(&self, start: Nanos) -> String {
        let s = |ns: Nanos| ns.saturating_sub(start) as f64 / 1e9;
        match self {
            HistoryGap::NoPose { at } => format!("no SDV pose at {:.3} s", s(*at)),
            HistoryGap::Stale { frame, newest: Some(n) } => {
                format!("no sweep near {:.3} s; the one before is from {:.3} s", s(*frame), s(*n))
            }
            HistoryGap::Stale { frame, newest: None } => format!("no sweep at or before {:.3} s", s(*frame)),
            HistoryGap::Missing { k, at } => format!("no sweep near {:.3} s (history sweep {k})", s(*at)),
        }
    }
}

/// The sweeps of the frame at `t`, newest first: the sweep nearest `t` (within the
/// tolerance of it), then one sweep near each `sweep_spacing_ns` step
/// back, each the sweep nearest its time within the tolerance and older than the one
/// before. Indices into `log.sweeps`; an `Err` names the first thing missing.
pub fn sweep_history(log: &Log, t: Nanos, cfg: &RasterConfig) -> Result<Vec<usize>, HistoryGap> {
    let tol = cfg.sweep_tolerance_ns;
    log.ego_pose_at(t).ok_or(HistoryGap::NoPose { at: t })?;
    let sweeps = &log.sweeps;
    let after = sweeps.partition_point(|s| s.time <= t);
    // The sweep nearest the frame: a driver may stamp it a few ms after the frame's time.
    let newest = [after.checked_sub(1), (after < sweeps.len()).then_some(after)]
        .into_iter()
        .flatten()
        .min_by_key(|&j| sweeps[j].time.abs_diff(t))
        .ok_or(HistoryGap::Stale { frame: t, newest: None })?;
    let t0 = sweeps[newest].time;
    if t0.abs_diff(t) > tol {
        let before = after.checked_sub(1).map(|j| sweeps[j].time);
        return Err(HistoryGap::Stale { frame: t, newest: before });
    }
    let mut out = Vec::with_capacity(cfg.sweeps);
    out.push(newest);
    for k in 1..cfg.sweeps {
        let at = t0.saturating_sub(k as u64 * cfg.sweep_spacing_ns);
        let below = *out.last().expect("the newest sweep is in");
        // The candidates: the last sweep at or before `at`, and the first after it.
        let i = sweeps[..below].partition_point(|s| s.time <= at);
        let best = [i.checked_sub(1), (i < below).then_some(i)]
            .into_iter()
            .flatten()
            .min_by_key(|&j| sweeps[j].time.abs_diff(at))
            .filter(|&j| sweeps[j].time.abs_diff(at) <= tol)
            .ok_or(HistoryGap::Missing { k, at })?;
        out.push(best);
    }
    for &i in &out {
        let at = sweeps[i].time;
        log.ego_pose_at(at).ok_or(HistoryGap::NoPose { at })?;
    }
    Ok(out)
}

/// Points per call of [`ToCells::cells`].
const CELL_BLOCK: usize = 256;
/// [`ToCells::cells`] of a point outside the grid or the height bins.
const OUTSIDE: u32 = u32::MAX;

/// Sensor points to LiDAR cells (`z_bin * rows * cols + row * cols + col`) for one sweep:
/// its sensor -> SDV(now) matrix and the grid, with the divisions of
/// `BevGrid::to_grid_coords` hoisted.
struct ToCells {
    m: [[f64; 4]; 3],
    z_min: f64,
    inv_z: f64,
    inv_res: f64,
    left_m: f64,
    behind_m: f64,
    rows: f64,
    cols: f64,
    bins: f64,
    grid_cols: u32,
    plane: u32,
}

impl ToCells {
    fn new(m: [[f64; 4]; 3], cfg: &RasterConfig) -> ToCells {
        let g = cfg.input;
        ToCells {
            m,
            z_min: cfg.z_min,
            inv_z: 1.0 / cfg.z_step,
            inv_res: 1.0 / g.resolution_m,
            left_m: g.left_m,
            behind_m: g.behind_m,
            rows: g.rows as f64,
            cols: g.cols as f64,
            bins: cfg.z_bins as f64,
            grid_cols: g.cols as u32,
            plane: (g.rows * g.cols) as u32,
        }
    }

    /// The cell of each point, or [`OUTSIDE`]. A branch-free loop that the compiler
    /// vectorizes; on CPUs with AVX-512 (or AVX2), checked at run time, compiled for
    /// them: the same f64 arithmetic lane by lane, so the same cells on every CPU.
    fn cells(&self, points: &[[f32; 3]], out: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F, checked just above.
                return unsafe { self.cells_avx512(points, out) };
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2, checked just above.
                return unsafe { self.cells_avx2(points, out) };
            }
        }
        self.cells_portable(points, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn cells_avx512(&self, points: &[[f32; 3]], out: &mut [u32]) {
        self.cells_portable(points, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn cells_avx2(&self, points: &[[f32; 3]], out: &mut [u32]) {
        self.cells_portable(points, out)
    }

    #[inline(always)]
    fn cells_portable(&self, points: &[[f32; 3]], out: &mut [u32]) {
        let m = &self.m;
        for (p, o) in points.iter().zip(out.iter_mut()) {
            let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let zb = (m[2][0] * x + m[2][1] * y + m[2][2] * z + m[2][3] - self.z_min) * self.inv_z;
            let r = (self.left_m - (m[1][0] * x + m[1][1] * y + m[1][2] * z + m[1][3])) * self.inv_res;
            let c = (m[0][0] * x + m[0][1] * y + m[0][2] * z + m[0][3] + self.behind_m) * self.inv_res;
            // `&` rather than `&&`: no branches.
            let inside =
                (zb >= 0.0) & (zb < self.bins) & (r >= 0.0) & (r < self.rows) & (c >= 0.0) & (c < self.cols);
            // Inside the grid all three are non-negative, so truncation is the floor.
            // Clamped first (NaN to 0), which changes no inside value's integer part, so
            // that the cast needs no saturation and vectorizes (a saturating `as` does not).
            let floor = |v: f64, n: f64| -> u32 {
                // SAFETY: the clamped value is finite and in [0, n - 1], which a u32 holds.
                unsafe { v.max(0.0).min(n - 1.0).to_int_unchecked::<u32>() }
            };
            let cell = floor(zb, self.bins) * self.plane
                + floor(r, self.rows) * self.grid_cols
                + floor(c, self.cols);
            *o = if inside { cell } else { OUTSIDE };
        }
    }
}

/// Sensor-level perturbations of a log's sweeps, for training frames
/// (`sdvsearch rasterize --noise-*`): what a real LiDAR and its clock do that a simulated one
/// does not. Applied to the points before they are rasterized, so they act where the
/// sensor does (a range error moves a return along its ray; a late timestamp
/// mis-compensates a whole sweep for the SDV's motion).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SensorNoise {
    /// Standard deviation of a return's range error, metres (along its ray).
    pub range_sigma_m: f64,
    /// Probability that a return is lost.
    pub point_dropout: f64,
    /// Standard deviation of a sweep's timestamp error, ms (the ego pose it is compensated
    /// with is taken at the wrong time).
    pub timing_sigma_ms: f64,
    pub seed: u64,
}

impl SensorNoise {
    pub fn is_none(&self) -> bool {
        self.range_sigma_m <= 0.0 && self.point_dropout <= 0.0 && self.timing_sigma_ms <= 0.0
    }

    /// Checks the settings; an error names the one out of range.
    pub fn validate(&self) -> anyhow::Result<()> {
        if !(0.0..1.0).contains(&self.point_dropout) {
            anyhow::bail!("--noise-dropout {} is not a probability in [0, 1)", self.point_dropout);
        }
        if !(self.range_sigma_m >= 0.0 && self.range_sigma_m.is_finite()) {
            anyhow::bail!("--noise-range {} is not a non-negative number of metres", self.range_sigma_m);
        }
        // Past a quarter of the 50 ms tolerance, the history would start to pick neighbours.
        if !(0.0..=12.5).contains(&self.timing_sigma_ms) {
            anyhow::bail!("--noise-timing {} ms is not between 0 and 12.5 ms", self.timing_sigma_ms);
        }
        Ok(())
    }

    /// Perturbs every sweep of `log` (the `log_index`-th of a run: each log draws its own
    /// noise, the same on every run with the same seed).
    pub fn apply(&self, log: &mut Log, log_index: usize) {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, Normal};
        if self.is_none() {
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            self.seed ^ (log_index as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let range = Normal::new(0.0, self.range_sigma_m.max(0.0)).expect("a finite, non-negative sigma");
        let timing =
            Normal::new(0.0, self.timing_sigma_ms.max(0.0) * 1e6).expect("a finite, non-negative sigma");
        let dropout = self.point_dropout.clamp(0.0, 1.0);
        for sweep in &mut log.sweeps {
            let keep: Vec<bool> =
                sweep.points.iter().map(|_| !(dropout > 0.0 && rng.gen_bool(dropout))).collect();
            if dropout > 0.0 {
                let mut k = keep.iter();
                sweep.points.retain(|_| *k.next().expect("one flag per point"));
                if let Some(intensity) = &mut sweep.intensity {
                    let mut k = keep.iter();
                    intensity.retain(|_| *k.next().expect("one flag per point"));
                }
            }
            if self.range_sigma_m > 0.0 {
                for p in &mut sweep.points {
                    let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                    if r > 1e-3 {
                        let scale = ((f64::from(r) + range.sample(&mut rng)).max(0.0) / f64::from(r)) as f32;
                        p.iter_mut().for_each(|v| *v *= scale);
                    }
                }
            }
            if self.timing_sigma_ms > 0.0 {
                let dt = timing.sample(&mut rng).round() as i64;
                sweep.time = sweep.time.saturating_add_signed(dt);
            }
        }
        // A sweep moved past its neighbour keeps the list in time order.
        log.sweeps.sort_by_key(|s| s.time);
    }
}

/// Occupancy of the frame's sweep history ([`sweep_history`]), in the SDV frame at `t`
/// (`lidar_channels()` x rows x cols); all zeros for a frame without a whole history
/// (callers that tag check [`sweep_history`] first and skip such frames).
pub fn rasterize_lidar(log: &Log, t: Nanos, cfg: &RasterConfig) -> Array3<f32> {
    let g = cfg.input;
    let plane = g.rows * g.cols;
    let mut out = vec![0f32; cfg.lidar_channels() * plane];
    rasterize_lidar_into(log, t, cfg, &mut out.chunks_mut(plane).collect::<Vec<_>>());
    Array3::from_shape_vec((cfg.lidar_channels(), g.rows, g.cols), out).expect("the shape fits the buffer")
}

/// [`rasterize_lidar`] into `planes` (its channels, one slice of rows x cols each), every
/// value written: the tagger rasterizes a batch straight into the network's input tensor.
pub fn rasterize_lidar_into(log: &Log, t: Nanos, cfg: &RasterConfig, planes: &mut [&mut [f32]]) {
    let plane = cfg.input.rows * cfg.input.cols;
    assert_eq!(planes.len(), cfg.lidar_channels(), "one plane per LiDAR channel");
    planes.iter_mut().for_each(|p| p.fill(0.0));
    let (Ok(history), Some(now)) = (sweep_history(log, t, cfg), log.ego_pose_at(t)) else { return };
    let ego_now_inv = now.inverse();
    // One sweep's channels as bytes: the points land in random order, and a byte per
    // cell keeps those writes in cache (a quarter of the f32 channels' size).
    let mut hits = vec![0u8; cfg.z_bins * plane];
    let mut cells = [0u32; CELL_BLOCK];
    for (k, &i) in history.iter().enumerate() {
        let out = &mut planes[k * cfg.z_bins..][..cfg.z_bins];
        let sweep = &log.sweeps[i];
        let then = log.ego_pose_at(sweep.time).expect("sweep_history checked the pose");
        // sensor -> ego(then) -> map -> ego(now), as one matrix for every point.
        let to_cells = ToCells::new(ego_now_inv.compose(&then.compose(&log.ego_from_lidar)).matrix(), cfg);
        hits.fill(0);
        for points in sweep.points.chunks(CELL_BLOCK) {
            let cells = &mut cells[..points.len()];
            to_cells.cells(points, cells);
            for &c in cells.iter() {
                if c != OUTSIDE {
                    hits[c as usize] = 1;
                }
            }
        }
        for (p, h) in out.iter_mut().zip(hits.chunks_exact(plane)) {
            for (o, &h) in p.iter_mut().zip(h) {
                *o = f32::from(h);
            }
        }
    }
}

/// Marks the cells a polyline passes through (sampled every quarter cell). Each segment is
/// clipped to the grid first, so only the samples that can land on it are visited (a map
/// vertex a million kilometres away costs what a local one does); the samples are those
/// of the whole segment, so clipping changes no cell.
fn for_cells_on_line(g: &BevGrid, sdv: Pose2, line: &[Point], mut f: impl FnMut(usize, usize)) {
    let to_local = sdv.inverse_transform();
    let (x0, x1) = (-g.behind_m, g.cols as f64 * g.resolution_m - g.behind_m);
    let (y0, y1) = (g.left_m - g.rows as f64 * g.resolution_m, g.left_m);
    let step = g.resolution_m / 4.0;
    for w in line.windows(2) {
        let (a, b) = (to_local(w[0]), to_local(w[1]));
        let Some((t0, t1)) = crate::geom::clip_segment(a, b, (x0, x1), (y0, y1)) else {
            continue;
        };
        let n = (a.dist(b) / step).ceil().max(1.0);
        if !n.is_finite() {
            continue;
        }
        // Samples i / n of the segment for i in 0..=n; those in [t0, t1] (widened by one
        // sample each way against rounding) are the ones inside the grid.
        let first = ((t0 * n).floor() - 1.0).max(0.0) as u64;
        let last = ((t1 * n).ceil() + 1.0).min(n) as u64;
        let n_int = n as u64;
        for i in first..=last {
            let f_ = i as f64 / n_int as f64;
            let p = Point::new(a.x + (b.x - a.x) * f_, a.y + (b.y - a.y) * f_);
            if let Some((r, c)) = g.cell_at(p) {
                f(r, c);
            }
        }
    }
}

/// The map's channels (15 x rows x cols) in the frame of an SDV at `sdv` (map frame).
pub fn rasterize_map(map: &HdMap, sdv: Pose2, g: &BevGrid) -> Array3<f32> {
    let plane = g.rows * g.cols;
    let mut out = vec![0f32; MapChannel::ALL.len() * plane];
    rasterize_map_into(map, sdv, g, &mut out.chunks_mut(plane).collect::<Vec<_>>());
    Array3::from_shape_vec((MapChannel::ALL.len(), g.rows, g.cols), out).expect("the shape fits the buffer")
}

/// [`rasterize_map`] into `planes` (its 15 channels, one zeroed slice of rows x cols each):
/// the tagger rasterizes a batch straight into the network's input tensor.
pub fn rasterize_map_into(map: &HdMap, sdv: Pose2, g: &BevGrid, out: &mut [&mut [f32]]) {
    assert_eq!(out.len(), MapChannel::ALL.len(), "one plane per map channel");
    let at = |r: usize, col: usize| r * g.cols + col;
    for d in map.drivable_areas.values() {
        for_cells_in_polygon(g, sdv, &d.area_boundary, |r, c| {
            out[MapChannel::DrivableArea.index()][at(r, c)] = 1.0
        });
    }
    for lane in map.lane_segments.values() {
        let poly = lane.polygon();
        // Direction of the lane from its centreline's ends, relative to the SDV's heading.
        let direction = match (lane.centerline.first(), lane.centerline.last()) {
            (Some(a), Some(b)) if a.dist(*b) > 1e-6 => {
                let h = (b.y - a.y).atan2(b.x - a.x) - sdv.yaw;
                Some((h.cos() as f32, h.sin() as f32))
            }
            _ => None,
        };
        let speed = (lane.speed_limit / 30.0).clamp(0.0, 2.0) as f32;
        let turn = match lane.turn_direction {
            TurnDirection::Left | TurnDirection::Uturn => Some(MapChannel::LeftTurnLanes),
            TurnDirection::Right => Some(MapChannel::RightTurnLanes),
            TurnDirection::Straight => None,
        };
        for_cells_in_polygon(g, sdv, &poly, |r, c| {
            out[MapChannel::Lanes.index()][at(r, c)] = 1.0;
            if let Some((cos, sin)) = direction {
                out[MapChannel::LaneDirectionCos.index()][at(r, c)] = cos;
                out[MapChannel::LaneDirectionSin.index()][at(r, c)] = sin;
            }
            if lane.is_intersection {
                out[MapChannel::IntersectionLanes.index()][at(r, c)] = 1.0;
            }
            if let Some(turn) = turn {
                out[turn.index()][at(r, c)] = 1.0;
            }
            out[MapChannel::SpeedLimit.index()][at(r, c)] = speed;
        });
        for_cells_on_line(g, sdv, &lane.centerline, |r, c| {
            out[MapChannel::Centerlines.index()][at(r, c)] = 1.0
        });
        for line in [&lane.left_lane_boundary, &lane.right_lane_boundary] {
            for_cells_on_line(g, sdv, line, |r, c| out[MapChannel::LaneBoundaries.index()][at(r, c)] = 1.0);
        }
    }
    for i in map.intersections.values() {
        for_cells_in_polygon(g, sdv, &i.polygon, |r, c| {
            out[MapChannel::Intersections.index()][at(r, c)] = 1.0
        });
    }
    for x in map.pedestrian_crossings.values() {
        for_cells_in_polygon(g, sdv, &x.polygon, |r, c| out[MapChannel::Crossings.index()][at(r, c)] = 1.0);
    }
    for s in map.sidewalks.values() {
        for_cells_in_polygon(g, sdv, &s.polygon, |r, c| out[MapChannel::Sidewalks.index()][at(r, c)] = 1.0);
    }
    for l in map.traffic_lights.values() {
        let disc: Vec<Point> = (0..12)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 12.0;
                Point::new(l.position.x + 1.5 * a.cos(), l.position.y + 1.5 * a.sin())
            })
            .collect();
        for_cells_in_polygon(g, sdv, &disc, |r, c| out[MapChannel::TrafficLights.index()][at(r, c)] = 1.0);
    }
    for s in map.stop_lines.values() {
        for_cells_on_line(g, sdv, &s.line, |r, c| out[MapChannel::StopLines.index()][at(r, c)] = 1.0);
    }
}

/// Where an attribute is supervised.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Supervision {
    /// Every cell (densities).
    Everywhere,
    /// Cells a vehicle covers (actions, interactions, speed, the causal set).
    Vehicles,
    /// Cells inside an intersection (map tags).
    Intersections,
}

pub fn supervision(a: Attribute) -> Supervision {
    match (a.kind(), a.group()) {
        (AttributeKind::Density, _) => Supervision::Everywhere,
        (_, AttributeGroup::Map) => Supervision::Intersections,
        _ => Supervision::Vehicles,
    }
}

/// Targets and masks of one tagged frame on the output grid: `(targets, mask)`, both
/// attributes x rows x cols in [`Attribute::ALL`] order. `frame` must be tagged on
/// `cfg.output` (e.g. by a `TrackTagger` with that grid). A tag supervised where vehicles
/// are has no target elsewhere: the SDV's own tags and a cyclist's speed, which its grid
/// also holds, are not the network's to learn.
pub fn targets(frame: &TaggedFrame, map: Option<&HdMap>, cfg: &RasterConfig) -> (Array3<f32>, Array3<f32>) {
    let g = cfg.output;
    let n = Attribute::ALL.len();
    let mut t = Array3::<f32>::zeros((n, g.rows, g.cols));
    let mut m = Array3::<f32>::zeros((n, g.rows, g.cols));
    let vehicles = frame.grids.get(Attribute::VehicleDensity);
    let tau = crate::labels::vehicle_cell_threshold(&g);
    let mut intersection = vec![false; g.rows * g.cols];
    if let Some(map) = map {
        for i in map.intersections.values() {
            for_cells_in_polygon(&g, frame.sdv, &i.polygon, |r, c| intersection[r * g.cols + c] = true);
        }
    }
    for (k, &a) in Attribute::ALL.iter().enumerate() {
        let Some(values) = frame.grids.get(a) else { continue };
        if values.rows != g.rows || values.cols != g.cols {
            continue;
        }
        let rule = supervision(a);
        for r in 0..g.rows {
            for c in 0..g.cols {
                let on = match rule {
                    Supervision::Everywhere => true,
                    Supervision::Vehicles => vehicles.is_some_and(|v| v.get(r, c) >= tau),
                    Supervision::Intersections => intersection[r * g.cols + c],
                };
                m[[k, r, c]] = f32::from(u8::from(on));
                // A vehicle tag's grid also holds the values of actors that are no vehicle
                // of the density (the SDV's own tags, a cyclist's speed): they mean nothing
                // there (docs/ATTRIBUTES.md, "BEV grids"), so they are no target.
                if on || rule != Supervision::Vehicles {
                    t[[k, r, c]] = values.get(r, c);
                }
            }
        }
    }
    (t, m)
}

// The byte quantization of map values, which the training set stores them in
// (`train::dataset`) and the learned tagger passes its inputs through.

/// Map values are in [-1, 2] (direction cosines and sines, speed limits up to 60 m/s):
/// `round((v + 1) / 3 * 255)` clamped to a byte (NaN to 0).
pub(crate) fn quantize_map(v: f32) -> u8 {
    quantized_byte(v) as u8
}

/// [`quantize_map`]'s byte as an i32. `f32::round` (half away from zero) is a libm call on
/// the baseline x86-64 target and was most of the time: rounded by hand instead, the same
/// bytes, and without branches, through an i32 (x86 converts vectors of floats to i32,
/// not to u32), so that loops over planes vectorize.
#[inline(always)]
fn quantized_byte(v: f32) -> i32 {
    let q = ((v + 1.0) / 3.0 * 255.0).clamp(0.0, 255.0);
    let t = q as i32;
    // Exact: q and its integer part are at most 255. NaN stays NaN through the clamp, casts
    // to 0 and compares false.
    t + i32::from(q - t as f32 >= 0.5)
}

pub(crate) fn dequantize_map(q: u8) -> f32 {
    DEQUANTIZED[usize::from(q)]
}

/// `q / 255 * 3 - 1` for every byte, computed at compile time (the same IEEE operations):
/// a table lookup instead of a division per value.
const DEQUANTIZED: [f32; 256] = {
    let mut t = [0f32; 256];
    let mut q = 0;
    while q < 256 {
        t[q] = q as f32 / 255.0 * 3.0 - 1.0;
        q += 1;
    }
    t
};

/// The map tensor as the network sees it at training time (the training set keeps map
/// values as these bytes, `train::dataset`): every value passed through the
/// byte quantization (`dequantize_map(quantize_map(v))`), so that inference matches. In
/// place, in a loop that vectorizes: the table's formula instead of its lookup, the same
/// bits (tested).
pub fn quantize_map_in_place(values: &mut [f32]) {
    for v in values {
        *v = quantized_byte(*v) as f32 / 255.0 * 3.0 - 1.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Pose3;
    use crate::log::map::{LaneSegment, LaneType, MarkType};
    use crate::log::{EgoPose, Sweep};

    fn log_with_sweeps() -> Log {
        // The SDV drives along +x at 10 m/s; a post stands still at map (20, 0), 1 m tall.
        let mut log = Log::default();
        for i in 0..5u64 {
            let t = i * 100_000_000;
            let x = i as f64;
            log.ego_poses.push(EgoPose { time: t, map_from_ego: Pose3::from_xyz_yaw(x, 0.0, 0.0, 0.0) });
            // In the sensor (= ego) frame the post is at 20 - x ahead.
            log.sweeps.push(Sweep { time: t, points: vec![[(20.0 - x) as f32, 0.0, 1.0]], intensity: None });
        }
        log.ego_from_lidar = Pose3::from_xyz_yaw(0.0, 0.0, 0.0, 0.0);
        log
    }

    #[test]
    fn sensor_noise_moves_returns_along_their_rays_drops_some_and_shifts_sweep_times() {
        let mut log = Log::default();
        for i in 0..20u64 {
            let points = (0..500).map(|k| [10.0 + k as f32 * 0.1, 5.0, 1.0]).collect();
            log.sweeps.push(Sweep { time: i * 100_000_000, points, intensity: None });
        }
        let clean = log.clone();
        let noise = SensorNoise { range_sigma_m: 0.05, point_dropout: 0.2, timing_sigma_ms: 5.0, seed: 7 };
        noise.validate().unwrap();
        noise.apply(&mut log, 3);
        let mut again = clean.clone();
        noise.apply(&mut again, 3);
        assert_eq!(log.sweeps, again.sweeps, "the same seed and log index draw the same noise");
        let kept: usize = log.sweeps.iter().map(|s| s.points.len()).sum();
        let all = 20 * 500;
        assert!((all * 7 / 10..all * 9 / 10).contains(&kept), "{kept} of {all} returns kept");
        for p in &log.sweeps[0].points {
            // Along its ray: the direction is unchanged, the range a few cm off.
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let (ux, uy) = (p[0] / r, p[1] / r);
            let original = clean.sweeps[0]
                .points
                .iter()
                .map(|q| (q, (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt()))
                .find(|(q, rq)| (q[0] / rq - ux).abs() < 1e-5 && (q[1] / rq - uy).abs() < 1e-5)
                .expect("a clean return on the same ray");
            assert!((r - original.1).abs() < 0.3, "range moved by {}", r - original.1);
        }
        let moved = log.sweeps.iter().zip(&clean.sweeps).filter(|(a, b)| a.time != b.time).count();
        assert!(moved > 10, "{moved} of 20 sweep times moved");
        assert!(log.sweeps.windows(2).all(|w| w[0].time <= w[1].time));
        assert!(SensorNoise { point_dropout: 1.0, ..noise }.validate().is_err());
        assert!(SensorNoise { timing_sigma_ms: 40.0, ..noise }.validate().is_err());
    }

    /// The vectorized cell computation against the plain per-point test it replaced, on
    /// points inside, outside and exactly on cell edges.
    #[test]
    fn lidar_cells_match_the_scalar_rule() {
        use rand::{Rng, SeedableRng};
        let cfg = RasterConfig::paper();
        let g = cfg.input;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (yaw, pitch) = (0.3f64, 0.02f64);
        let m = [
            [yaw.cos() * pitch.cos(), -yaw.sin(), yaw.cos() * pitch.sin(), 1.7],
            [yaw.sin() * pitch.cos(), yaw.cos(), yaw.sin() * pitch.sin(), -0.4],
            [-pitch.sin(), 0.0, pitch.cos(), 1.9],
        ];
        let mut points: Vec<[f32; 3]> = (0..20_000)
            .map(|_| [rng.gen_range(-150.0..150.0), rng.gen_range(-90.0..90.0), rng.gen_range(-4.0..3.0)])
            .collect();
        points.extend((0..2_000).map(|i| [i as f32 * 0.5 - 40.0, (i % 160) as f32 * 0.5 - 40.0, -1.9]));
        points.extend([[f32::NAN, 0.0, 0.0], [f32::INFINITY, 1.0, 0.0], [0.0, 0.0, f32::NEG_INFINITY]]);
        let to_cells = ToCells::new(m, &cfg);
        let mut got = vec![0u32; points.len()];
        for (p, o) in points.chunks(CELL_BLOCK).zip(got.chunks_mut(CELL_BLOCK)) {
            to_cells.cells(p, o);
        }
        let plane = g.rows * g.cols;
        let mut inside = 0;
        for (p, &cell) in points.iter().zip(&got) {
            let (x, y, z) = (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let q = |row: &[f64; 4]| row[0] * x + row[1] * y + row[2] * z + row[3];
            let zb = (q(&m[2]) - cfg.z_min) / cfg.z_step;
            let r = (g.left_m - q(&m[1])) / g.resolution_m;
            let c = (q(&m[0]) + g.behind_m) / g.resolution_m;
            let expected = if zb >= 0.0
                && zb < cfg.z_bins as f64
                && r >= 0.0
                && r < g.rows as f64
                && c >= 0.0
                && c < g.cols as f64
            {
                inside += 1;
                (zb.floor() as usize * plane + r.floor() as usize * g.cols + c.floor() as usize) as u32
            } else {
                OUTSIDE
            };
            assert_eq!(cell, expected, "{p:?}");
        }
        assert!(inside > 1_000, "{inside} points inside");
    }

    #[test]
    fn history_sweeps_are_chosen_by_time_and_gaps_are_never_filled() {
        let cfg = RasterConfig::paper();
        // 10 Hz for 4 s, with the sweeps from 1.2 to 1.5 s dropped, and a few ms of jitter
        // on the stamps, as real drivers have.
        let mut log = Log::default();
        for i in 0..=40u64 {
            let t = i * 100_000_000;
            log.ego_poses.push(EgoPose { time: t, map_from_ego: Pose3::default() });
            if !(12..=15).contains(&i) {
                log.sweeps.push(Sweep { time: t + (i % 3) * 2_000_000, points: vec![], intensity: None });
            }
        }
        let tenths = |h: Vec<usize>| h.iter().map(|&i| log.sweeps[i].time / 100_000_000).collect::<Vec<_>>();
        // At 3.4 s: 3.4, 3.2, ..., 1.6 s, every one there.
        let h = sweep_history(&log, 3_400_000_000, &cfg).unwrap();
        assert_eq!(tenths(h), vec![34, 32, 30, 28, 26, 24, 22, 20, 18, 16]);
        // At 3.3 s the oldest would be 1.5 s, which is dropped: never its neighbour instead.
        assert_eq!(
            sweep_history(&log, 3_300_000_000, &cfg),
            Err(HistoryGap::Missing { k: 9, at: 1_500_000_000 })
        );
        // Frames inside the gap would reuse the sweep of 1.1 s: refused as stale.
        assert_eq!(
            sweep_history(&log, 1_400_000_000, &cfg),
            Err(HistoryGap::Stale { frame: 1_400_000_000, newest: Some(1_104_000_000) })
        );
        // The first 1.8 s have no whole history.
        assert!(matches!(sweep_history(&log, 1_000_000_000, &cfg), Err(HistoryGap::Missing { .. })));
        // And such frames rasterize to nothing rather than to stale sweeps.
        assert_eq!(rasterize_lidar(&log, 1_400_000_000, &cfg).sum(), 0.0);
    }

    #[test]
    fn sweeps_are_ego_motion_compensated_into_the_current_frame() {
        let log = log_with_sweeps();
        let cfg = RasterConfig::small();
        let t = 400_000_000; // the SDV is at x = 4
        let x = rasterize_lidar(&log, t, &cfg);
        assert_eq!(x.shape(), &[cfg.lidar_channels(), cfg.input.rows, cfg.input.cols]);
        // Both sweeps (t = 0.4 s and t = 0.2 s) put the post at 16 m ahead, height bin 1.
        let (r, c) = cfg.input.cell_at(Point::new(16.0, 0.0)).unwrap();
        for k in 0..cfg.sweeps {
            assert_eq!(x[[k * cfg.z_bins + 1, r, c]], 1.0, "sweep {k}");
        }
        assert_eq!(x.sum(), cfg.sweeps as f32, "one cell per sweep");
    }

    #[test]
    fn map_channels_mark_lanes_and_directions() {
        let mut map = HdMap::new("test");
        let line = |y: f64| vec![Point::new(-20.0, y), Point::new(20.0, y)];
        map.lane_segments.insert(
            1,
            LaneSegment {
                id: 1,
                is_intersection: false,
                lane_type: LaneType::Vehicle,
                centerline: line(0.0),
                left_lane_boundary: line(1.75),
                right_lane_boundary: line(-1.75),
                left_lane_mark_type: MarkType::SolidWhite,
                right_lane_mark_type: MarkType::SolidWhite,
                successors: vec![],
                predecessors: vec![],
                left_neighbor_id: None,
                right_neighbor_id: None,
                width: 3.5,
                turn_direction: TurnDirection::Straight,
                speed_limit: 15.0,
                intersection_id: None,
            },
        );
        assert_eq!(map.lane_segments.len(), 1, "test map parsed");
        let g = RasterConfig::small().input;
        // The SDV faces +y: the lane runs across it, direction -90 degrees.
        let sdv = Pose2 { x: 0.0, y: 0.0, yaw: std::f64::consts::FRAC_PI_2 };
        let m = rasterize_map(&map, sdv, &g);
        assert_eq!(m.shape(), &[15, g.rows, g.cols]);
        let (r, c) = g.cell_at(Point::new(0.5, 5.5)).unwrap(); // 5.5 m to the SDV's left = map x -5.5
        assert_eq!(m[[MapChannel::Lanes.index(), r, c]], 1.0);
        assert!((m[[MapChannel::LaneDirectionSin.index(), r, c]] + 1.0).abs() < 1e-5);
        assert!((m[[MapChannel::SpeedLimit.index(), r, c]] - 0.5).abs() < 1e-6);
        let (r2, c2) = g.cell_at(Point::new(10.0, 0.0)).unwrap(); // 10 m ahead = map y 10: off the lane
        assert_eq!(m[[MapChannel::Lanes.index(), r2, c2]], 0.0);
    }

    /// The SDV carries the vehicle tags (for its interactions) but no vehicle density, and a
    /// cyclist has a speed: the track tagger paints both into the grids, where no vehicle is
    /// counted. Neither may become a target, which would be a positive the mask never
    /// supervises (a stopped SDV was one, beside a stopped car that is a real target).
    #[test]
    fn targets_hold_no_vehicle_tag_where_no_vehicle_is() {
        use crate::log::{ActorClass, ActorState, ActorTags, TagFrame};
        let cfg = RasterConfig::small();
        let sdv = Pose2 { x: 50.0, y: 20.0, yaw: 0.3 };
        let at = |id: &str, class, local: Point, size: [f64; 3]| {
            let p = sdv.apply(local);
            let (x, y, yaw, velocity) = (p.x, p.y, sdv.yaw, [0.0, 0.0]);
            ActorState { track_id: id.into(), class, x, y, z: 0.0, yaw, size, velocity, is_sdv: id == "sdv" }
        };
        let car = [4.5, 1.8, 1.5];
        let actors = vec![
            at("sdv", ActorClass::Vehicle, Point::new(0.0, 0.0), car),
            at("car", ActorClass::Vehicle, Point::new(13.0, 1.0), car),
            at("bike", ActorClass::Cyclist, Point::new(-7.0, 7.0), [1.8, 0.65, 1.7]),
        ];
        let tags = |id: &str, values: &[(&str, f32)]| ActorTags {
            track_id: id.into(),
            tags: values.iter().map(|&(k, v)| (k.to_string(), v)).collect(),
        };
        let tags = TagFrame {
            timestamp_ns: 0,
            actors: vec![
                tags("sdv", &[("stopped", 1.0), ("speed", 0.0)]),
                tags("car", &[("stopped", 1.0), ("speed", 0.0), ("vehicle_density", 1.0)]),
                tags("bike", &[("speed", 5.0)]),
            ],
        };
        let grids = crate::labels::rasterize_frame(&cfg.output, sdv, &actors, &tags, None, Attribute::ALL);
        let frame = TaggedFrame { time: 0, sdv, grids, footprints: None };
        let (t, m) = targets(&frame, None, &cfg);
        let g = cfg.output;
        let cell = |p: Point| g.cell_at(p).unwrap();
        let (stopped, speed, density) =
            (Attribute::Stopped.index(), Attribute::Speed.index(), Attribute::VehicleDensity.index());
        // The grids hold the SDV's stop (where no vehicle is counted) and the cyclist's
        // speed ...
        let tau = crate::labels::vehicle_cell_threshold(&g);
        let vehicles = frame.grids.get(Attribute::VehicleDensity).unwrap();
        let sdv_stop = (0..g.rows).flat_map(|r| (0..g.cols).map(move |c| (r, c))).find(|&(r, c)| {
            frame.grids.get(Attribute::Stopped).unwrap().get(r, c) == 1.0 && vehicles.get(r, c) < tau
        });
        let (sr, sc) = sdv_stop.expect("the SDV's stop is painted");
        let (br, bc) = cell(Point::new(-7.0, 7.0));
        assert_eq!(frame.grids.get(Attribute::Speed).unwrap().get(br, bc), 5.0);
        // ... which are no targets: every positive of a vehicle tag is supervised.
        assert_eq!(t[[stopped, sr, sc]], 0.0);
        assert_eq!(t[[speed, br, bc]], 0.0);
        for a in Attribute::ALL.iter().filter(|&&a| supervision(a) == Supervision::Vehicles) {
            for ((r, c), v) in t.index_axis(ndarray::Axis(0), a.index()).indexed_iter() {
                assert!(*v == 0.0 || m[[a.index(), r, c]] == 1.0, "{a}: {v} unsupervised at {r},{c}");
            }
        }
        // The car is a target where it stands, and the densities are the grid's everywhere.
        let (cr, cc) = cell(Point::new(13.0, 1.0));
        assert_eq!((t[[stopped, cr, cc]], m[[stopped, cr, cc]]), (1.0, 1.0));
        let grid = frame.grids.get(Attribute::VehicleDensity).unwrap();
        assert!(t
            .index_axis(ndarray::Axis(0), density)
            .indexed_iter()
            .all(|((r, c), v)| *v == grid.get(r, c)));
    }

    #[test]
    fn the_dequantization_table_is_the_formula() {
        for q in 0..=255u8 {
            assert_eq!(dequantize_map(q).to_bits(), (f32::from(q) / 255.0 * 3.0 - 1.0).to_bits(), "{q}");
        }
    }

    #[test]
    fn map_quantization_rounds_like_f32_round() {
        let reference = |v: f32| (((v + 1.0) / 3.0 * 255.0).round()).clamp(0.0, 255.0) as u8;
        let mut values: Vec<f32> = (-3000..=9000).map(|i| i as f32 / 2000.0).collect();
        // Every byte's boundary, and the float on either side of it.
        for k in 0..=256 {
            let v = (k as f32 - 0.5) / 255.0 * 3.0 - 1.0;
            values.extend([v, v.next_down(), v.next_up()]);
        }
        values.extend([f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 0.0, -0.0]);
        for &v in &values {
            assert_eq!(quantize_map(v), reference(v), "{v}");
        }
        let mut in_place = values.clone();
        quantize_map_in_place(&mut in_place);
        for (v, q) in values.iter().zip(&in_place) {
            assert_eq!(q.to_bits(), dequantize_map(quantize_map(*v)).to_bits(), "{v}");
        }
    }
}
