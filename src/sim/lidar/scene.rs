//! What the rays can hit: [`StaticScene`] (the map's buildings as extruded polygons behind
//! a grid index, built once per map) and [`Obstacle`] boxes (traffic, per sweep), with the
//! material a box's size suggests.

use crate::geom::{polygon_area, Point};
use crate::log::map::{Building, Id};
use crate::log::{ActorClass, ActorState, HdMap};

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
    pub(super) fn material(&self) -> BoxMaterial {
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
pub(super) enum BoxMaterial {
    Car,
    Truck,
    Cyclist,
    Pedestrian,
}

impl BoxMaterial {
    /// Diffuse reflectivity of paint (cars, trucks) or clothing and frames.
    pub(super) fn body_reflectivity(self) -> f32 {
        match self {
            BoxMaterial::Car => 0.4,
            BoxMaterial::Truck => 0.45,
            BoxMaterial::Cyclist => 0.3,
            BoxMaterial::Pedestrian => 0.25,
        }
    }
}

/// One wall of a building: a vertical rectangle from the ground to the building's height.
#[derive(Clone, Copy, Debug)]
pub(super) struct Wall {
    pub(super) a: [f64; 2],
    pub(super) e: [f64; 2],
    pub(super) inv_len: f64,
    /// Outward unit normal.
    pub(super) normal: [f64; 2],
}

#[derive(Clone, Debug)]
pub(super) struct SceneBuilding {
    pub(super) id: Id,
    pub(super) height: f64,
    pub(super) reflectivity: f32,
    pub(super) walls: std::ops::Range<usize>,
    pub(super) polygon: Vec<Point>,
    pub(super) lo: [f64; 2],
    pub(super) hi: [f64; 2],
}

/// The static part of the scene, built once per map: building walls behind a grid index.
#[derive(Clone, Debug, Default)]
pub struct StaticScene {
    pub(super) walls: Vec<Wall>,
    pub(super) buildings: Vec<SceneBuilding>,
    pub(super) origin: [f64; 2],
    pub(super) cell: f64,
    pub(super) dims: [usize; 2],
    /// CSR: the buildings whose bounding box touches each cell.
    pub(super) cell_start: Vec<u32>,
    pub(super) cell_items: Vec<u32>,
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

    pub(super) fn add_building(&mut self, b: &Building) {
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

    pub(super) fn build_grid(&mut self) {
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

    pub(super) fn cell_of(&self, p: [f64; 2]) -> (usize, usize) {
        let fx = ((p[0] - self.origin[0]) / self.cell).floor().max(0.0) as usize;
        let fy = ((p[1] - self.origin[1]) / self.cell).floor().max(0.0) as usize;
        (fx.min(self.dims[0] - 1), fy.min(self.dims[1] - 1))
    }
}

/// A well-mixed 64-bit hash (splitmix64's finaliser).
pub(super) fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
