//! Places: the locations at which compositional tags are evaluated (`GRAMMAR.md`,
//! "Places").
//!
//! The paper composes tags per location: `blocked_by AND four_way` is the product of the
//! two tag grids cell by cell, pooled over a region afterwards. Vehicle tags only hold where
//! a vehicle is, so the cells that can satisfy a composition with a vehicle tag are those
//! of vehicles; sdvsearch groups them into **places**, one per vehicle, and evaluates a
//! composition once per place:
//!
//! - a **vehicle place** is one vehicle: for a tagger with tracks (the track tagger) the
//!   cells of one actor's box, with its track id; for a tagger without tracks (the learned
//!   tagger) a 4-connected blob of cells whose vehicle density is at least the tagger's
//!   vehicle threshold τ (the same gate pooling uses);
//! - an **intersection place** is one 4-connected blob of the `intersection` region, so
//!   that compositions of map tags and map regions alone (`four_way AND crosswalk`) have a
//!   place too. Vehicle tags are 0 there.
//!
//! At a place, a vehicle tag is the vehicle's value (for a blob, its maximum over the blob),
//! a map tag the maximum over the place's cells, and a region holds when some cell of the
//! place lies in it. Pure: no IO.

use crate::geom::{Point, Pose2};
use crate::labels::{rule, Attribute, AttributeGrids, BevGrid, Footprint, Region, Rule};
use crate::regions::Mask;

/// What a place is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum PlaceKind {
    Vehicle,
    Intersection,
}

impl PlaceKind {
    pub fn name(self) -> &'static str {
        match self {
            PlaceKind::Vehicle => "vehicle",
            PlaceKind::Intersection => "intersection",
        }
    }

    /// The code stored in the index.
    pub fn code(self) -> u64 {
        match self {
            PlaceKind::Vehicle => 0,
            PlaceKind::Intersection => 1,
        }
    }

    pub fn from_code(code: u64) -> Option<PlaceKind> {
        match code {
            0 => Some(PlaceKind::Vehicle),
            1 => Some(PlaceKind::Intersection),
            _ => None,
        }
    }
}

/// One place at one timestep.
#[derive(Clone, Debug, PartialEq)]
pub struct Place {
    pub kind: PlaceKind,
    /// The actor's track id, for a tagger with tracks.
    pub track_id: Option<String>,
    /// Bit `r` set when some cell of the place lies in `Region::ALL[r]`.
    pub regions: u8,
    /// By [`Attribute::index`]: the spatial attributes' values here ([`is_spatial`]); the
    /// densities are 0.
    pub values: Vec<f32>,
    /// Centre in the SDV frame (x forward, y left), metres.
    pub x_m: f64,
    pub y_m: f64,
    /// Centre in the map frame, metres.
    pub map_x_m: f64,
    pub map_y_m: f64,
    /// Extent: along the SDV's heading and across it (a box's own length and width for a
    /// tracked vehicle), metres.
    pub length_m: f64,
    pub width_m: f64,
    /// Heading relative to the SDV's (radians; 0 for blobs).
    pub yaw: f64,
}

impl Place {
    pub fn in_region(&self, region: Region) -> bool {
        self.regions & region_bit(region) != 0
    }

    pub fn value(&self, attribute: Attribute) -> f32 {
        self.values[attribute.index()]
    }
}

/// The bit of a region in [`Place::regions`].
pub fn region_bit(region: Region) -> u8 {
    let r = Region::ALL.iter().position(|&x| x == region).expect("region in ALL");
    1 << r
}

/// Whether an attribute is evaluated per place: vehicle tags (including speed) and map
/// tags. Densities are counts over a region, so they are evaluated per frame.
pub fn is_spatial(attribute: Attribute) -> bool {
    rule(attribute) != Rule::Sum
}

/// Whether an attribute is a map tag (`three_way`, `four_way`): defined at every place.
pub fn is_map_tag(attribute: Attribute) -> bool {
    rule(attribute) == Rule::Max
}

/// The places of one frame, vehicles first (in track order, or blobs in cell order),
/// then intersections. `masks` are the frame's region masks ([`crate::regions`]);
/// `footprints`, the vehicles of a tagger with tracks (None: blobs of vehicle density at
/// least `tau`).
pub fn frame_places(
    grid: &BevGrid,
    sdv: Pose2,
    grids: &AttributeGrids,
    masks: &[(Region, Mask)],
    tau: f32,
    footprints: Option<&[Footprint]>,
) -> Vec<Place> {
    let n = grid.rows * grid.cols;
    let region_bits = |cells: &[u32]| -> u8 {
        let mut bits = 0u8;
        for (region, mask) in masks {
            if cells.iter().any(|&c| mask.data[c as usize]) {
                bits |= region_bit(*region);
            }
        }
        bits
    };
    let max_over = |a: Attribute, cells: &[u32]| -> f32 {
        grids.get(a).map_or(0.0, |g| cells.iter().map(|&c| g.data[c as usize]).fold(0.0, f32::max))
    };
    let mut out = Vec::new();
    let mut make = |kind: PlaceKind, cells: &[u32], values: Vec<f32>, track: Option<&Footprint>| {
        let (x_m, y_m, length_m, width_m, yaw) = match track {
            Some(f) => (f.centre.x, f.centre.y, f.length_m, f.width_m, f.yaw),
            None => {
                let (mut sx, mut sy) = (0.0, 0.0);
                let (mut lo, mut hi) = (Point::new(f64::MAX, f64::MAX), Point::new(f64::MIN, f64::MIN));
                for &c in cells {
                    let p = grid.cell_center(c as usize / grid.cols, c as usize % grid.cols);
                    sx += p.x;
                    sy += p.y;
                    lo = Point::new(lo.x.min(p.x), lo.y.min(p.y));
                    hi = Point::new(hi.x.max(p.x), hi.y.max(p.y));
                }
                let k = cells.len().max(1) as f64;
                let r = grid.resolution_m;
                (sx / k, sy / k, hi.x - lo.x + r, hi.y - lo.y + r, 0.0)
            }
        };
        let map = sdv.apply(Point::new(x_m, y_m));
        out.push(Place {
            kind,
            track_id: track.map(|f| f.track_id.clone()),
            regions: region_bits(cells),
            values,
            x_m,
            y_m,
            map_x_m: map.x,
            map_y_m: map.y,
            length_m,
            width_m,
            yaw,
        });
    };
    let map_values = |cells: &[u32], values: &mut Vec<f32>| {
        for &a in Attribute::ALL {
            if is_map_tag(a) {
                values[a.index()] = max_over(a, cells);
            }
        }
    };
    match footprints {
        Some(tracks) => {
            for f in tracks.iter().filter(|f| !f.cells.is_empty()) {
                let mut values: Vec<f32> =
                    Attribute::ALL
                        .iter()
                        .map(|&a| {
                            if is_spatial(a) {
                                f.values.get(a.index()).copied().unwrap_or(0.0)
                            } else {
                                0.0
                            }
                        })
                        .collect();
                map_values(&f.cells, &mut values);
                make(PlaceKind::Vehicle, &f.cells, values, Some(f));
            }
        }
        None => {
            if let Some(density) = grids.get(Attribute::VehicleDensity) {
                let vehicle: Vec<bool> = density.data.iter().map(|&d| d >= tau).collect();
                for cells in blobs(grid.rows, grid.cols, &vehicle) {
                    let mut values = vec![0.0; Attribute::COUNT];
                    for &a in Attribute::ALL {
                        if is_spatial(a) && !is_map_tag(a) {
                            values[a.index()] = max_over(a, &cells);
                        }
                    }
                    map_values(&cells, &mut values);
                    make(PlaceKind::Vehicle, &cells, values, None);
                }
            }
        }
    }
    if let Some((_, intersection)) = masks.iter().find(|(r, _)| *r == Region::Intersection) {
        debug_assert_eq!(intersection.data.len(), n);
        for cells in blobs(grid.rows, grid.cols, &intersection.data) {
            let mut values = vec![0.0; Attribute::COUNT];
            map_values(&cells, &mut values);
            make(PlaceKind::Intersection, &cells, values, None);
        }
    }
    out
}

/// The 4-connected components of the set cells of a row-major grid, each as its cells in
/// increasing order; components ordered by their first cell.
pub fn blobs(rows: usize, cols: usize, set: &[bool]) -> Vec<Vec<u32>> {
    let mut seen = vec![false; set.len()];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..set.len().min(rows * cols) {
        if !set[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut cells = Vec::new();
        while let Some(i) = stack.pop() {
            cells.push(i as u32);
            let (r, c) = (i / cols, i % cols);
            let mut visit = |j: usize| {
                if set[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            };
            if r > 0 {
                visit(i - cols);
            }
            if r + 1 < rows {
                visit(i + cols);
            }
            if c > 0 {
                visit(i - 1);
            }
            if c + 1 < cols {
                visit(i + 1);
            }
        }
        cells.sort_unstable();
        out.push(cells);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::Grid;

    #[test]
    fn blobs_are_four_connected_components_in_cell_order() {
        // 3 x 4:  1 1 0 1
        //         0 0 0 1
        //         1 0 1 0   (the diagonal 1s are separate)
        let set = [true, true, false, true, false, false, false, true, true, false, true, false];
        let b = blobs(3, 4, &set);
        assert_eq!(b, vec![vec![0, 1], vec![3, 7], vec![8], vec![10]]);
    }

    #[test]
    fn a_blob_takes_each_vehicle_tag_at_its_maximum_and_the_regions_it_touches() {
        let grid = BevGrid::new(1.0, 2.0, 2.0, 1.0, 1.0); // 2 rows x 4 cols
        assert_eq!((grid.rows, grid.cols), (2, 4));
        let g = |v: [f32; 8]| Grid { rows: 2, cols: 4, data: v.to_vec() };
        let grids = AttributeGrids {
            attributes: vec![Attribute::VehicleDensity, Attribute::Stopped, Attribute::FourWay],
            grids: vec![
                g([0.2, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3]),
                g([0.4, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1]),
                g([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8]),
            ],
        };
        let front = Mask { rows: 2, cols: 4, data: vec![false, false, true, true, false, false, true, true] };
        let inter = Mask { rows: 2, cols: 4, data: vec![false; 8] };
        let full = Mask { rows: 2, cols: 4, data: vec![true; 8] };
        let masks = [(Region::Full, full), (Region::Front, front), (Region::Intersection, inter)];
        let places = frame_places(&grid, Pose2::default(), &grids, &masks, 0.1, None);
        assert_eq!(places.len(), 2);
        assert_eq!(places[0].value(Attribute::Stopped), 0.9);
        assert!(!places[0].in_region(Region::Front));
        assert_eq!(places[1].value(Attribute::Stopped), 0.1);
        assert_eq!(places[1].value(Attribute::FourWay), 0.8);
        assert!(places[1].in_region(Region::Front) && places[1].in_region(Region::Full));
        assert_eq!(places[1].value(Attribute::VehicleDensity), 0.0);
    }
}
