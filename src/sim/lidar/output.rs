//! What the sensor reports: [`Returns`] (points in the sensor frame, intensity, the
//! surface each lies on) and turning a hit into a return: material, dropout, range noise
//! and quantisation, intensity; returns are staged on the stack and appended in blocks.

use super::caster::{Hit, SweepBox, INDEX_MASK, KIND_BOX_X, KIND_BOX_Y, KIND_GROUND, KIND_SHIFT, TAG_GROUND};
use super::scene::{mix64, BoxMaterial};
use crate::log::{Nanos, Sweep};

/// What a returned point lies on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Surface {
    Ground,
    Building,
    /// Index into the `dynamic` slice given to the cast.
    Obstacle(u32),
}

/// One sweep's returns, in firing order (column, then laser id).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Returns {
    /// x, y, z in metres in the sensor frame.
    pub points: Vec<[f32; 3]>,
    /// Intensity in [0, 1] (8-bit steps, like a Velodyne's calibrated reflectivity).
    pub intensity: Vec<f32>,
    /// What each point lies on: ground truth for per-actor point counts.
    pub surface: Vec<Surface>,
}

impl Returns {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn clear(&mut self) {
        self.points.clear();
        self.intensity.clear();
        self.surface.clear();
    }

    /// Number of points on each obstacle, indexed like the cast's `dynamic` slice.
    pub fn points_per_obstacle(&self, obstacles: usize) -> Vec<u32> {
        let mut counts = vec![0; obstacles];
        for s in &self.surface {
            if let Surface::Obstacle(i) = *s {
                if let Some(c) = counts.get_mut(i as usize) {
                    *c += 1;
                }
            }
        }
        counts
    }

    pub fn into_sweep(self, time: Nanos) -> Sweep {
        Sweep { time, points: self.points, intensity: Some(self.intensity) }
    }
}

/// Per-sweep constants for turning hits into returns.
#[derive(Clone, Copy, Debug)]
pub(super) struct EmitParams {
    /// Per-sweep seed of the per-ray random bits.
    pub(super) seed: u64,
    pub(super) drop_threshold: u64,
    pub(super) glass_drop_threshold: u64,
    /// Ranges are computed in units of the range resolution (metres when not quantised).
    pub(super) unit: f32,
    pub(super) inv_unit: f32,
    pub(super) quantise: bool,
    /// Range noise in units: `noise_a * (sum of four random bytes) + noise_b`.
    pub(super) noise_a: f32,
    pub(super) noise_b: f32,
    pub(super) min_units: f32,
    pub(super) max_units: f32,
}

/// Turns hits into returns: material, dropout, noise, intensity.
pub(super) struct Emitter<'a> {
    pub(super) p: EmitParams,
    pub(super) boxes: &'a [SweepBox],
}

/// Per-ray geometry the emitter needs besides the hit.
#[derive(Clone, Copy, Debug)]
pub(super) struct RayGeom {
    /// Unit direction in the sensor frame.
    pub(super) dir: [f32; 3],
    /// cos and |sin| of the ray's elevation in the map frame.
    pub(super) cos_e: f32,
    pub(super) sin_e_abs: f32,
    pub(super) slope: f32,
    /// Horizontal map-frame direction.
    pub(super) u: [f64; 2],
}

/// Diffuse reflectivity of road surface (asphalt).
pub(super) const GROUND_REFLECTIVITY: f32 = 0.10;
/// Extra probability that a return from a car window is lost (glass transmits).
pub(super) const GLASS_DROPOUT: f64 = 0.3;

/// What a hit surface reflects.
pub(super) struct Material {
    pub(super) reflectivity: f32,
    /// cos of the angle of incidence.
    pub(super) cos_incidence: f32,
    /// Retro-reflective (licence plates, lamp reflectors): bright, little angle falloff.
    pub(super) retro: bool,
    pub(super) glass: bool,
    pub(super) surface: Surface,
}

impl Emitter<'_> {
    #[inline(always)]
    pub(super) fn material(&self, hit: Hit, g: &RayGeom) -> Material {
        let kind = hit.tag >> KIND_SHIFT;
        let flat = hit.top | (kind == KIND_GROUND);
        let mut m = Material {
            reflectivity: hit.refl,
            cos_incidence: if flat { g.sin_e_abs } else { g.cos_e * hit.cos_h },
            retro: false,
            glass: false,
            surface: if kind == KIND_GROUND { Surface::Ground } else { Surface::Building },
        };
        if kind <= KIND_BOX_Y {
            self.box_details(hit, g, &mut m);
        }
        m
    }

    /// Vehicles are not uniformly painted: licence plates and lamp reflectors are
    /// retro-reflective, windows are dark and lose returns.
    #[inline(never)]
    pub(super) fn box_details(&self, hit: Hit, g: &RayGeom, m: &mut Material) {
        let kind = hit.tag >> KIND_SHIFT;
        let bx = &self.boxes[(hit.tag & INDEX_MASK) as usize];
        m.surface = Surface::Obstacle(bx.index);
        if hit.top || !matches!(bx.material, BoxMaterial::Car | BoxMaterial::Truck) {
            return;
        }
        // Height of the hit above the box's bottom.
        let z = g.slope * hit.t - bx.dz[0];
        let height = bx.dz[1] - bx.dz[0];
        if kind == KIND_BOX_X {
            // Front or back: licence plate in the middle, lamps at the corners.
            let uy = -bx.sin * g.u[0] + bx.cos * g.u[1];
            let y = (bx.origin[1] + uy * hit.t as f64).abs() as f32;
            let half_w = bx.half[1] as f32;
            if y <= 0.26 && (0.3..=0.55).contains(&z) {
                m.retro = true;
                m.reflectivity = 0.9;
                return;
            } else if y >= half_w - 0.3 && (0.6..=0.95).contains(&z) {
                m.retro = true;
                m.reflectivity = 0.7;
                return;
            }
        }
        if bx.material == BoxMaterial::Car && z >= 0.55 * height && z <= 0.9 * height {
            m.glass = true;
            m.reflectivity = 0.05;
        }
    }

    /// Turns a hit at true range `range` into a return (or none: dropout, blind zone).
    /// `ray` numbers the ray within the sweep and keys its random bits.
    #[inline(always)]
    pub(super) fn emit(&self, hit: Hit, range: f32, g: &RayGeom, ray: u64, out: &mut Staged<'_>) {
        let m = if hit.tag == TAG_GROUND {
            Material {
                reflectivity: GROUND_REFLECTIVITY,
                cos_incidence: g.sin_e_abs,
                retro: false,
                glass: false,
                surface: Surface::Ground,
            }
        } else {
            self.material(hit, g)
        };
        // SplitMix64 of (seed, ray): 24 bits decide dropout, 8 the speckle, 32 the noise.
        let bits = mix64(self.p.seed.wrapping_add(ray.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
        let threshold = if m.glass { self.p.glass_drop_threshold } else { self.p.drop_threshold };
        if (bits >> 40) < threshold {
            return;
        }
        let mut r = range * self.p.inv_unit + self.p.noise_a * byte_sum(bits as u32) + self.p.noise_b;
        if self.p.quantise {
            r = round_small(r);
        }
        if !(r >= self.p.min_units && r <= self.p.max_units) {
            return;
        }
        let r = r * self.p.unit;
        let falloff = if m.retro { 0.8 + 0.2 * m.cos_incidence } else { 0.25 + 0.75 * m.cos_incidence };
        // Speckle: a factor uniform in [0.85, 1.15).
        let scale = m.reflectivity * falloff * 255.0;
        let level = scale * 0.85 + (scale * (0.3 / 256.0)) * ((bits >> 32) & 0xff) as f32;
        let intensity = round_small(level.clamp(0.0, 255.0)) * (1.0 / 255.0);
        out.push([r * g.dir[0], r * g.dir[1], r * g.dir[2]], intensity, m.surface);
    }
}

/// The sum of the four bytes of `bits`, as a float.
#[inline(always)]
pub(super) fn byte_sum(bits: u32) -> f32 {
    let pairs = (bits & 0x00ff_00ff) + ((bits >> 8) & 0x00ff_00ff);
    ((pairs & 0xffff) + (pairs >> 16)) as f32
}

/// Rounds to the nearest integer (ties to even) for |x| < 2^22, in two additions: cheaper
/// than `f32::round` (a libm call without SSE4.1) or a saturating `as` conversion.
#[inline(always)]
pub(super) fn round_small(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    (x + MAGIC) - MAGIC
}

pub(super) const STAGE: usize = 256;

/// Returns collected on the stack and appended to the output in blocks (three `push`es per
/// point cost more than the rest of the ray).
pub(super) struct Staged<'a> {
    pub(super) points: [[f32; 3]; STAGE],
    pub(super) intensity: [f32; STAGE],
    pub(super) surface: [Surface; STAGE],
    pub(super) n: usize,
    pub(super) out: &'a mut Returns,
}

impl<'a> Staged<'a> {
    pub(super) fn new(out: &'a mut Returns) -> Staged<'a> {
        Staged {
            points: [[0.0; 3]; STAGE],
            intensity: [0.0; STAGE],
            surface: [Surface::Ground; STAGE],
            n: 0,
            out,
        }
    }

    #[inline(always)]
    pub(super) fn push(&mut self, p: [f32; 3], intensity: f32, surface: Surface) {
        // (The mask proves the index in bounds: n < STAGE always holds here.)
        let i = self.n & (STAGE - 1);
        self.points[i] = p;
        self.intensity[i] = intensity;
        self.surface[i] = surface;
        self.n = i + 1;
        if self.n == STAGE {
            self.flush();
        }
    }

    pub(super) fn flush(&mut self) {
        let n = self.n;
        self.out.points.extend_from_slice(&self.points[..n]);
        self.out.intensity.extend_from_slice(&self.intensity[..n]);
        self.out.surface.extend_from_slice(&self.surface[..n]);
        self.n = 0;
    }
}

impl Drop for Staged<'_> {
    fn drop(&mut self) {
        self.flush();
    }
}

/// `p` as a threshold on 24 uniform bits.
pub(super) fn probability_threshold(p: f64) -> u64 {
    (p.clamp(0.0, 1.0) * (1u64 << 24) as f64).round() as u64
}
