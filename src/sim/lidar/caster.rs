//! A fast spinning-LiDAR simulator: casts one sweep of a real sensor's beam pattern into
//! a scene of buildings (static, from the HD map), oriented boxes (traffic, per sweep) and
//! the ground plane, and reports what the sensor would: points in the sensor frame in
//! firing order, with range noise, dropout and a per-material intensity.
//!
//! # Geometry and conventions
//!
//! The sensor frame is x forward, y left, z up (ROS REP 103, as the Velodyne ROS driver
//! publishes). The head spins clockwise seen from above, like every Velodyne: column `c`
//! of `N` looks at the clockwise azimuth `c * 360° / N` measured from the sensor's rear
//! (-x), i.e. at the counter-clockwise angle `pi - c * 2pi / N` from +x
//! ([`SensorModel::column_azimuth`]). Column 0 looks backwards, column `N / 4` left,
//! column `N / 2` forwards. Within a column the points come in laser-id order (the order
//! of [`SensorModel::elevations_deg`]), and a laser with a rotational offset (the VLP-32C
//! has them) points at its column's azimuth plus that offset, rounded to whole columns.
//! A ray that hits nothing within range gives no point, as with real sensors.
//!
//! # How it is fast
//!
//! When the sensor's z axis is vertical (a yaw-only `map_from_lidar`, the normal case for
//! a vehicle-mounted sensor on a flat road) every column is a vertical half-plane, so the
//! work splits into a cheap 2-D part per column and a tiny 1-D part per beam:
//!
//! 1. per sweep, every obstacle box and every building wall that faces the sensor within
//!    `max_range` (found through a grid built once in [`StaticScene::new`]) is binned by
//!    the azimuth interval it subtends;
//! 2. per column, the horizontal ray is intersected with the candidates of its bin only,
//!    giving horizontal-distance intervals `[t_in, t_out]` with a z extent, sorted by `t_in`;
//! 3. per beam, the elevation turns each interval's z extent into a distance window (the
//!    3-D slab test) and the nearest hit wins, with an early exit once the next interval
//!    starts beyond the best hit; the ground is a per-beam constant distance.
//!
//! A tilted sensor (any roll or pitch) takes an exact but slower per-ray path.
//!
//! # Sensor tables
//!
//! * [`SensorModel::vlp32c`]: Velodyne VLP-32C (Ultra Puck). Elevations and azimuth
//!   offsets per laser id are the "Laser ID / Vertical Angle / Azimuth Offset" table of
//!   the *VLP-32C User Manual* (Velodyne LiDAR, 63-9325), also in Velodyne's public
//!   `VLP-32C.xml` / ROS `VLP32C_db.yaml` calibrations. 0.2° azimuth resolution at 600 rpm
//!   (10 Hz, 1800 columns), range accuracy up to ±3 cm, 4 mm range resolution.
//! * [`SensorModel::hdl64e`]: Velodyne HDL-64E S2/S3, nominal pattern from the
//!   *HDL-64E S2/S3 User's Manual*: upper block of 32 lasers from +2° down to -8.33° in 1/3°
//!   steps, lower block of 32 lasers from -8.83° down to -24.33° in 1/2° steps; 0.1728°
//!   azimuth resolution at 600 rpm (2083 columns), accuracy < 2 cm. Real units ship with a
//!   per-unit calibration (`db.xml`) that moves each laser by fractions of a degree and
//!   adds rotational corrections; this nominal table has none.
//! * [`SensorModel::vlp16`] / [`SensorModel::test_sensor`]: Velodyne VLP-16, 16 lasers from
//!   -15° to +15° in 2° steps in the interleaved laser-id order of the *VLP-16 User Manual*
//!   (63-9243); the test sensor uses that table with only 360 columns (1°).
//!
//! Ranges are capped at 100 m by default (the VLP-32C is rated to 200 m, but returns from
//! dark surfaces at those ranges are rare and they cost time).

use std::f64::consts::PI;

use rand::RngCore;

use crate::geom::{point_in_polygon, polygon_area, wrap_angle, Point, Pose3};
use crate::log::map::{Building, Id};
use crate::log::{ActorClass, ActorState, HdMap, Nanos, Sweep};

/// A spinning LiDAR's beam pattern and error model.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorModel {
    pub name: String,
    /// Elevation of each laser in degrees (positive up), in laser-id (reporting) order.
    pub elevations_deg: Vec<f32>,
    /// Rotational offset of each laser in degrees, clockwise positive like the rotation,
    /// same length as `elevations_deg`; empty means all zero. Applied rounded to whole
    /// columns (exact for the VLP-32C's ±1.4° / ±4.2° at 0.2°).
    pub azimuth_offsets_deg: Vec<f32>,
    /// Columns (firings per laser) per revolution.
    pub azimuth_steps: usize,
    /// Revolutions per second (the sweep rate).
    pub rotation_hz: f64,
    /// Returns closer than this are not reported (the blind zone), metres.
    pub min_range: f64,
    /// Nothing beyond this range is reported, metres.
    pub max_range: f64,
    /// Standard deviation of the range error along the ray, metres.
    pub range_noise_std: f64,
    /// Ranges are reported in multiples of this (0: not quantised), metres.
    pub range_resolution: f64,
    /// Probability that a ray which hit something reports nothing. Car windows lose 30 %
    /// more on top; 0 turns all random loss off.
    pub dropout: f64,
}

const VLP32C_ELEVATIONS_DEG: [f32; 32] = [
    -25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333, 1.333,
    0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0, 7.0, 4.667, -2.333, -2.0,
    15.0, 10.333, -1.333,
];

const VLP32C_AZIMUTH_OFFSETS_DEG: [f32; 32] = [
    1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4,
    -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4,
];

const VLP16_ELEVATIONS_DEG: [f32; 16] =
    [-15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0];

impl Default for SensorModel {
    fn default() -> SensorModel {
        SensorModel::vlp32c()
    }
}

impl SensorModel {
    /// Velodyne VLP-32C at 10 Hz: 32 non-uniform lasers from -25° to +15°, 1800 columns.
    /// Table from the VLP-32C User Manual (see the module docs).
    pub fn vlp32c() -> SensorModel {
        SensorModel {
            name: "VLP-32C".to_string(),
            elevations_deg: VLP32C_ELEVATIONS_DEG.to_vec(),
            azimuth_offsets_deg: VLP32C_AZIMUTH_OFFSETS_DEG.to_vec(),
            azimuth_steps: 1800,
            rotation_hz: 10.0,
            min_range: 1.0,
            max_range: 100.0,
            range_noise_std: 0.03,
            range_resolution: 0.004,
            dropout: 0.01,
        }
    }

    /// Velodyne HDL-64E S2/S3 at 10 Hz, nominal 64-laser pattern (+2° to -24.33°),
    /// 2083 columns. Table from the HDL-64E user's manual (see the module docs).
    pub fn hdl64e() -> SensorModel {
        let upper = (0..32).map(|i| 2.0 - i as f32 / 3.0);
        let lower = (0..32).map(|i| -8.833 - i as f32 * 0.5);
        SensorModel {
            name: "HDL-64E".to_string(),
            elevations_deg: upper.chain(lower).collect(),
            azimuth_offsets_deg: Vec::new(),
            azimuth_steps: 2083,
            rotation_hz: 10.0,
            min_range: 1.0,
            max_range: 100.0,
            range_noise_std: 0.02,
            range_resolution: 0.002,
            dropout: 0.01,
        }
    }

    /// Velodyne VLP-16 (Puck) at 10 Hz: 16 lasers from -15° to +15°, 1800 columns.
    pub fn vlp16() -> SensorModel {
        SensorModel {
            name: "VLP-16".to_string(),
            elevations_deg: VLP16_ELEVATIONS_DEG.to_vec(),
            azimuth_offsets_deg: Vec::new(),
            azimuth_steps: 1800,
            rotation_hz: 10.0,
            min_range: 1.0,
            max_range: 100.0,
            range_noise_std: 0.03,
            range_resolution: 0.002,
            dropout: 0.01,
        }
    }

    /// A small sensor for fast tests: the VLP-16 pattern with 360 columns (5,760 rays).
    pub fn test_sensor() -> SensorModel {
        SensorModel { name: "test-16x360".to_string(), azimuth_steps: 360, ..SensorModel::vlp16() }
    }

    pub fn beams(&self) -> usize {
        self.elevations_deg.len()
    }

    /// Rays fired per sweep (beams x columns).
    pub fn rays_per_sweep(&self) -> usize {
        self.beams() * self.azimuth_steps
    }

    /// Sweep period in nanoseconds.
    pub fn sweep_period(&self) -> Nanos {
        (1e9 / self.rotation_hz).round() as Nanos
    }

    /// The direction column `column` looks at: counter-clockwise from the sensor's +x axis,
    /// radians in (-pi, pi].
    pub fn column_azimuth(&self, column: usize) -> f64 {
        wrap_angle(PI - column as f64 * std::f64::consts::TAU / self.azimuth_steps as f64)
    }

    /// The column shift of each laser's rotational offset.
    fn beam_shifts(&self) -> Vec<usize> {
        let n = self.azimuth_steps as i64;
        let step_deg = 360.0 / self.azimuth_steps as f64;
        (0..self.beams())
            .map(|b| {
                let off = self.azimuth_offsets_deg.get(b).copied().unwrap_or(0.0) as f64;
                ((off / step_deg).round() as i64).rem_euclid(n) as usize
            })
            .collect()
    }

    /// Why this model cannot be simulated, if it cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.elevations_deg.is_empty() {
            return Err(format!("sensor {} has no beams", self.name));
        }
        if self.azimuth_steps == 0 {
            return Err(format!("sensor {} has no columns", self.name));
        }
        if !self.azimuth_offsets_deg.is_empty() && self.azimuth_offsets_deg.len() != self.elevations_deg.len()
        {
            return Err(format!(
                "sensor {} has {} azimuth offsets for {} beams",
                self.name,
                self.azimuth_offsets_deg.len(),
                self.elevations_deg.len()
            ));
        }
        if self.elevations_deg.iter().any(|e| !e.is_finite() || e.abs() >= 89.0) {
            return Err(format!("sensor {} has an elevation outside (-89°, 89°)", self.name));
        }
        let ok = self.min_range >= 0.0 && self.max_range > self.min_range && self.max_range.is_finite();
        if !ok
            || !(0.0..=1.0).contains(&self.dropout)
            || self.range_noise_std < 0.0
            || self.range_resolution < 0.0
        {
            return Err(format!("sensor {} has invalid ranges, noise or dropout", self.name));
        }
        Ok(())
    }
}

/// A dynamic obstacle: an oriented box in the map frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Obstacle {
    /// Box centre in the map frame, metres.
    pub center: [f64; 3],
    /// Heading of the box's length axis, counter-clockwise from +x, radians.
    pub yaw: f64,
    /// Length (along `yaw`), width, height in metres.
    pub size: [f64; 3],
}

impl Obstacle {
    /// The box of a ground-truth actor (whose `z` is already the box centre).
    pub fn from_actor(actor: &ActorState) -> Obstacle {
        Obstacle { center: [actor.x, actor.y, actor.z], yaw: actor.yaw, size: actor.size }
    }

    /// What the box is made of, guessed from its size (the intensity model needs it).
    fn material(&self) -> BoxMaterial {
        let [l, w, h] = self.size;
        if l <= 1.3 && w <= 1.3 {
            BoxMaterial::Pedestrian
        } else if l <= 2.5 && w <= 1.2 {
            BoxMaterial::Cyclist
        } else if h > 2.6 {
            BoxMaterial::Truck
        } else {
            BoxMaterial::Car
        }
    }
}

/// The class an obstacle box's size suggests; `ActorClass` for callers that want it.
pub fn class_from_size(size: [f64; 3]) -> ActorClass {
    match (Obstacle { size, ..Obstacle::default() }).material() {
        BoxMaterial::Pedestrian => ActorClass::Pedestrian,
        BoxMaterial::Cyclist => ActorClass::Cyclist,
        BoxMaterial::Car | BoxMaterial::Truck => ActorClass::Vehicle,
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BoxMaterial {
    Car,
    Truck,
    Cyclist,
    Pedestrian,
}

impl BoxMaterial {
    /// Diffuse reflectivity of paint (cars, trucks) or clothing and frames.
    fn body_reflectivity(self) -> f32 {
        match self {
            BoxMaterial::Car => 0.4,
            BoxMaterial::Truck => 0.45,
            BoxMaterial::Cyclist => 0.3,
            BoxMaterial::Pedestrian => 0.25,
        }
    }
}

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

/// One wall of a building: a vertical rectangle from the ground to the building's height.
#[derive(Clone, Copy, Debug)]
struct Wall {
    a: [f64; 2],
    e: [f64; 2],
    inv_len: f64,
    /// Outward unit normal.
    normal: [f64; 2],
}

#[derive(Clone, Debug)]
struct SceneBuilding {
    id: Id,
    height: f64,
    reflectivity: f32,
    walls: std::ops::Range<usize>,
    polygon: Vec<Point>,
    lo: [f64; 2],
    hi: [f64; 2],
}

/// The static part of the scene, built once per map: building walls behind a grid index.
#[derive(Clone, Debug, Default)]
pub struct StaticScene {
    walls: Vec<Wall>,
    buildings: Vec<SceneBuilding>,
    origin: [f64; 2],
    cell: f64,
    dims: [usize; 2],
    /// CSR: the buildings whose bounding box touches each cell.
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
}

impl StaticScene {
    /// The map's buildings as extruded polygons standing on the ground.
    pub fn new(map: &HdMap) -> StaticScene {
        StaticScene::from_buildings(map.buildings.values())
    }

    /// A scene with nothing but the ground.
    pub fn empty() -> StaticScene {
        StaticScene::default()
    }

    pub fn from_buildings<'a>(buildings: impl IntoIterator<Item = &'a Building>) -> StaticScene {
        let mut scene = StaticScene::default();
        for b in buildings {
            scene.add_building(b);
        }
        scene.build_grid();
        scene
    }

    /// Buildings kept (those with a proper polygon and a positive height).
    pub fn building_count(&self) -> usize {
        self.buildings.len()
    }

    pub fn wall_count(&self) -> usize {
        self.walls.len()
    }

    /// Map ids of the buildings kept, in scene order.
    pub fn building_ids(&self) -> impl Iterator<Item = Id> + '_ {
        self.buildings.iter().map(|b| b.id)
    }

    fn add_building(&mut self, b: &Building) {
        if !(b.height > 0.0 && b.height.is_finite()) {
            return;
        }
        let mut poly: Vec<Point> = Vec::with_capacity(b.polygon.len());
        for p in &b.polygon {
            if !(p.x.is_finite() && p.y.is_finite()) {
                return;
            }
            if poly.last().is_none_or(|q| q.dist(*p) > 1e-6) {
                poly.push(Point::new(p.x, p.y));
            }
        }
        while poly.len() > 1 && poly[0].dist(poly[poly.len() - 1]) <= 1e-6 {
            poly.pop();
        }
        if poly.len() < 3 {
            return;
        }
        let area = polygon_area(&poly);
        if area.abs() < 1e-6 {
            return;
        }
        if area < 0.0 {
            poly.reverse();
        }
        let first = self.walls.len();
        let n = poly.len();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for i in 0..n {
            let (a, q) = (poly[i], poly[(i + 1) % n]);
            lo = [lo[0].min(a.x), lo[1].min(a.y)];
            hi = [hi[0].max(a.x), hi[1].max(a.y)];
            let e = [q.x - a.x, q.y - a.y];
            let len = e[0].hypot(e[1]);
            // Counter-clockwise polygon: the outside is on the right of each edge.
            self.walls.push(Wall { a: [a.x, a.y], e, inv_len: 1.0 / len, normal: [e[1] / len, -e[0] / len] });
        }
        // Facades differ: a stable pseudo-random diffuse reflectivity per building.
        let h = mix64(b.id ^ 0x9e37_79b9_7f4a_7c15);
        let reflectivity = 0.15 + 0.2 * ((h >> 40) as f32 / (1u64 << 24) as f32);
        self.buildings.push(SceneBuilding {
            id: b.id,
            height: b.height,
            reflectivity,
            walls: first..self.walls.len(),
            polygon: poly,
            lo,
            hi,
        });
    }

    fn build_grid(&mut self) {
        self.cell_start.clear();
        self.cell_items.clear();
        if self.buildings.is_empty() {
            self.dims = [0, 0];
            return;
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for b in &self.buildings {
            lo = [lo[0].min(b.lo[0]), lo[1].min(b.lo[1])];
            hi = [hi[0].max(b.hi[0]), hi[1].max(b.hi[1])];
        }
        let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        self.cell = (extent / 1024.0).max(32.0);
        self.origin = lo;
        let dims = [((hi[0] - lo[0]) / self.cell) as usize + 1, ((hi[1] - lo[1]) / self.cell) as usize + 1];
        self.dims = dims;
        let mut counts = vec![0u32; dims[0] * dims[1] + 1];
        for pass in 0..2 {
            for (i, b) in self.buildings.iter().enumerate() {
                let (x0, y0) = self.cell_of(b.lo);
                let (x1, y1) = self.cell_of(b.hi);
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        let c = y * dims[0] + x;
                        if pass == 0 {
                            counts[c + 1] += 1;
                        } else {
                            self.cell_items[counts[c] as usize] = i as u32;
                            counts[c] += 1;
                        }
                    }
                }
            }
            if pass == 0 {
                for c in 1..counts.len() {
                    counts[c] += counts[c - 1];
                }
                self.cell_start = counts.clone();
                self.cell_items = vec![0; counts[counts.len() - 1] as usize];
            }
        }
    }

    fn cell_of(&self, p: [f64; 2]) -> (usize, usize) {
        let fx = ((p[0] - self.origin[0]) / self.cell).floor().max(0.0) as usize;
        let fy = ((p[1] - self.origin[1]) / self.cell).floor().max(0.0) as usize;
        (fx.min(self.dims[0] - 1), fy.min(self.dims[1] - 1))
    }
}

/// A well-mixed 64-bit hash (splitmix64's finaliser).
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// An obstacle prepared for one sweep, relative to the sensor.
#[derive(Clone, Copy, Debug)]
struct SweepBox {
    cos: f64,
    sin: f64,
    half: [f64; 2],
    /// The sensor in the box frame.
    origin: [f64; 2],
    dz: [f32; 2],
    material: BoxMaterial,
    index: u32,
}

/// A building wall prepared for one sweep, relative to the sensor.
#[derive(Clone, Copy, Debug)]
struct SweepWall {
    a: [f64; 2],
    e: [f64; 2],
    inv_len: f64,
    dz: [f32; 2],
    building: u32,
    reflectivity: f32,
    /// The building's roof is below the sensor, so rays over this wall may hit the roof.
    roof: bool,
}

/// A candidate's extent along one horizontal ray.
#[derive(Clone, Copy, Debug)]
struct Span {
    t_in: f32,
    t_out: f32,
    /// z extent relative to the sensor.
    dz0: f32,
    dz1: f32,
    /// |cos| of the horizontal angle between the ray and the entered face's normal.
    cos_h: f32,
    /// Diffuse reflectivity of the surface (for boxes, of the body).
    refl: f32,
    tag: u32,
}

const KIND_SHIFT: u32 = 29;
const INDEX_MASK: u32 = (1 << KIND_SHIFT) - 1;
/// Box entered through a face at +-x of its frame (front or back).
const KIND_BOX_X: u32 = 0;
/// Box entered through a side face (+-y).
const KIND_BOX_Y: u32 = 1;
const KIND_WALL: u32 = 2;
/// Wall of a building whose roof the sensor can see.
const KIND_ROOF_WALL: u32 = 3;
const KIND_GROUND: u32 = 4;
const KIND_NONE: u32 = 5;
const TAG_GROUND: u32 = KIND_GROUND << KIND_SHIFT;
const TAG_NONE: u32 = KIND_NONE << KIND_SHIFT;

#[derive(Clone, Copy, Debug)]
struct Hit {
    t: f32,
    tag: u32,
    /// Entered through a horizontal face (a box top or a roof).
    top: bool,
    cos_h: f32,
    refl: f32,
}

#[derive(Clone, Copy, Debug)]
struct Beam {
    cos_e: f32,
    inv_cos_e: f32,
    sin_e: f32,
    slope: f32,
    inv_slope: f32,
    shift: usize,
}

/// Reusable ray caster for one sensor model: holds the sensor's tables and the per-sweep
/// scratch space, so that casting a sweep allocates only its output.
#[derive(Clone, Debug)]
pub struct Caster {
    sensor: SensorModel,
    beams: Vec<Beam>,
    /// Sensor-frame unit direction of each column (cos, sin).
    column_dirs: Vec<[f64; 2]>,
    column_dirs32: Vec<[f32; 2]>,
    scratch: Scratch,
}

#[derive(Clone, Debug, Default)]
struct Scratch {
    boxes: Vec<SweepBox>,
    walls: Vec<SweepWall>,
    /// (first bin, bin count) of each candidate: boxes, then walls.
    bin_ranges: Vec<(u32, u32)>,
    /// Lower bound on the horizontal distance to each candidate.
    cand_near: Vec<f32>,
    bin_start: Vec<u32>,
    bin_items: Vec<u32>,
    /// Fill cursor while binning.
    span_start: Vec<u32>,
    /// Per bin (level path): its range in `spans` and its directions.
    bins: Vec<BinInfo>,
    spans: Vec<Span>,
    /// Map-frame direction of each bin's centre (tilted path).
    bin_dirs: Vec<[f64; 2]>,
    /// Per beam (level path): the distance to search to and what is hit there.
    limits: Vec<(f32, u32)>,
    seen: Vec<u32>,
    epoch: u32,
}

/// What the level path needs per azimuth bin.
#[derive(Clone, Copy, Debug)]
struct BinInfo {
    spans: (u32, u32),
    /// Map-frame horizontal direction.
    u: [f64; 2],
    /// Sensor-frame horizontal direction.
    dir: [f32; 2],
}

/// Per-sweep constants for turning hits into returns.
#[derive(Clone, Copy, Debug)]
struct EmitParams {
    /// Per-sweep seed of the per-ray random bits.
    seed: u64,
    drop_threshold: u64,
    glass_drop_threshold: u64,
    /// Ranges are computed in units of the range resolution (metres when not quantised).
    unit: f32,
    inv_unit: f32,
    quantise: bool,
    /// Range noise in units: `noise_a * (sum of four random bytes) + noise_b`.
    noise_a: f32,
    noise_b: f32,
    min_units: f32,
    max_units: f32,
}

/// Turns hits into returns: material, dropout, noise, intensity.
struct Emitter<'a> {
    p: EmitParams,
    boxes: &'a [SweepBox],
}

/// Per-ray geometry the emitter needs besides the hit.
#[derive(Clone, Copy, Debug)]
struct RayGeom {
    /// Unit direction in the sensor frame.
    dir: [f32; 3],
    /// cos and |sin| of the ray's elevation in the map frame.
    cos_e: f32,
    sin_e_abs: f32,
    slope: f32,
    /// Horizontal map-frame direction.
    u: [f64; 2],
}

/// Diffuse reflectivity of road surface (asphalt).
const GROUND_REFLECTIVITY: f32 = 0.10;
/// Extra probability that a return from a car window is lost (glass transmits).
const GLASS_DROPOUT: f64 = 0.3;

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
    fn prepare(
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
    fn level_spans(&mut self, yaw: f64, height_above_ground: f64) {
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
    fn cast_level(&self, s: [f64; 3], params: EmitParams, scene: &StaticScene, out: &mut Returns) {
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
    fn cast_general(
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
fn resolve(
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
fn roof_contains(scene: &StaticScene, b: u32, sxy: [f64; 2], u: [f64; 2], t: f32) -> bool {
    let t = t as f64;
    let p = Point::new(sxy[0] + u[0] * t, sxy[1] + u[1] * t);
    point_in_polygon(p, &scene.buildings[b as usize].polygon)
}

/// The horizontal ray `u` (from the sensor) against an oriented box's footprint.
#[inline(always)]
fn box_span(bx: &SweepBox, id: usize, u: [f64; 2]) -> Option<Span> {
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
fn wall_span(w: &SweepWall, id: usize, u: [f64; 2]) -> Option<Span> {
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

/// What a hit surface reflects.
struct Material {
    reflectivity: f32,
    /// cos of the angle of incidence.
    cos_incidence: f32,
    /// Retro-reflective (licence plates, lamp reflectors): bright, little angle falloff.
    retro: bool,
    glass: bool,
    surface: Surface,
}

impl Emitter<'_> {
    #[inline(always)]
    fn material(&self, hit: Hit, g: &RayGeom) -> Material {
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
    fn box_details(&self, hit: Hit, g: &RayGeom, m: &mut Material) {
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
    fn emit(&self, hit: Hit, range: f32, g: &RayGeom, ray: u64, out: &mut Staged<'_>) {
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
fn byte_sum(bits: u32) -> f32 {
    let pairs = (bits & 0x00ff_00ff) + ((bits >> 8) & 0x00ff_00ff);
    ((pairs & 0xffff) + (pairs >> 16)) as f32
}

/// Rounds to the nearest integer (ties to even) for |x| < 2^22, in two additions: cheaper
/// than `f32::round` (a libm call without SSE4.1) or a saturating `as` conversion.
#[inline(always)]
fn round_small(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    (x + MAGIC) - MAGIC
}

const STAGE: usize = 256;

/// Returns collected on the stack and appended to the output in blocks (three `push`es per
/// point cost more than the rest of the ray).
struct Staged<'a> {
    points: [[f32; 3]; STAGE],
    intensity: [f32; STAGE],
    surface: [Surface; STAGE],
    n: usize,
    out: &'a mut Returns,
}

impl<'a> Staged<'a> {
    fn new(out: &'a mut Returns) -> Staged<'a> {
        Staged {
            points: [[0.0; 3]; STAGE],
            intensity: [0.0; STAGE],
            surface: [Surface::Ground; STAGE],
            n: 0,
            out,
        }
    }

    #[inline(always)]
    fn push(&mut self, p: [f32; 3], intensity: f32, surface: Surface) {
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

    fn flush(&mut self) {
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
fn probability_threshold(p: f64) -> u64 {
    (p.clamp(0.0, 1.0) * (1u64 << 24) as f64).round() as u64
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
