//! The standard regions as masks over the BEV grid at one timestep (`docs/REGIONS.md`).
//!
//! `full`, `front`, `behind` and `around` are fixed areas in the SDV's frame (x forward,
//! y left); `intersection` and `crosswalk` are the cells whose centres lie inside the map's
//! intersection or pedestrian-crossing polygons. Pure: no IO.

use crate::geom::{Point, Pose2};
use crate::labels::BevGrid;
use crate::labels::Region;
use crate::log::HdMap;

/// `front`: from the SDV's origin to this far ahead...
pub const FRONT_LENGTH_M: f64 = 40.0;
/// ...and this far to either side of its heading (about three lanes each way).
pub const FRONT_HALF_WIDTH_M: f64 = 10.0;
/// `behind`: the mirror image of `front`.
pub const BEHIND_LENGTH_M: f64 = 40.0;
pub const BEHIND_HALF_WIDTH_M: f64 = 10.0;
/// `around`: every cell whose centre is within this distance of the SDV's origin.
pub const AROUND_RADIUS_M: f64 = 20.0;

/// Which cells of a BEV grid belong to a region. Row-major, the grid's convention.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mask {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<bool>,
}

impl Mask {
    pub fn empty(rows: usize, cols: usize) -> Mask {
        Mask { rows, cols, data: vec![false; rows * cols] }
    }

    pub fn get(&self, row: usize, col: usize) -> bool {
        self.data[row * self.cols + col]
    }

    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }

    pub fn is_empty(&self) -> bool {
        !self.data.iter().any(|&b| b)
    }
}

/// The mask of `region` for an SDV at `sdv` (map frame). Map regions are empty without a map.
pub fn region_mask(region: Region, bev: &BevGrid, sdv: Pose2, map: Option<&HdMap>) -> Mask {
    let mut mask = Mask::empty(bev.rows, bev.cols);
    let fixed = |f: &dyn Fn(Point) -> bool, mask: &mut Mask| {
        for r in 0..bev.rows {
            for c in 0..bev.cols {
                mask.data[r * bev.cols + c] = f(bev.cell_center(r, c));
            }
        }
    };
    match region {
        Region::Full => mask.data.fill(true),
        Region::Front => {
            fixed(&|p| p.x >= 0.0 && p.x <= FRONT_LENGTH_M && p.y.abs() <= FRONT_HALF_WIDTH_M, &mut mask)
        }
        Region::Behind => {
            fixed(&|p| p.x < 0.0 && p.x >= -BEHIND_LENGTH_M && p.y.abs() <= BEHIND_HALF_WIDTH_M, &mut mask)
        }
        Region::Around => fixed(&|p| p.x.hypot(p.y) <= AROUND_RADIUS_M, &mut mask),
        Region::Intersection => {
            if let Some(map) = map {
                for ix in map.intersections.values() {
                    paint_polygon(&mut mask, bev, sdv, &ix.polygon);
                }
            }
        }
        Region::Crosswalk => {
            if let Some(map) = map {
                for pc in map.pedestrian_crossings.values() {
                    paint_polygon(&mut mask, bev, sdv, &pc.polygon);
                }
            }
        }
    }
    mask
}

/// All regions, in [`Region::ALL`] order.
pub fn all_region_masks(bev: &BevGrid, sdv: Pose2, map: Option<&HdMap>) -> Vec<(Region, Mask)> {
    Region::ALL.iter().map(|&r| (r, region_mask(r, bev, sdv, map))).collect()
}

/// Marks the cells whose centres lie inside `polygon` (map frame).
fn paint_polygon(mask: &mut Mask, bev: &BevGrid, sdv: Pose2, polygon: &[Point]) {
    let cols = bev.cols;
    for_cells_in_polygon(bev, sdv, polygon, |r, c| mask.data[r * cols + c] = true);
}

/// Calls `f(row, col)` for every cell whose centre lies inside `polygon` (map frame), by
/// the even-odd rule of [`crate::geom::point_in_polygon`].
///
/// Scanline form of that test: a grid row has one `y` for all its cell centres, so the
/// edges the row's horizontal ray can cross and where they cross it are computed once per
/// row (with the very expression `point_in_polygon` evaluates), and a cell is inside when
/// an odd number of those crossings lie to the right of its centre. Same cells, bit for
/// bit, in O(rows x edges + cells) instead of O(cells x edges).
pub(crate) fn for_cells_in_polygon(
    bev: &BevGrid,
    sdv: Pose2,
    polygon: &[Point],
    mut f: impl FnMut(usize, usize),
) {
    if polygon.len() < 3 {
        return;
    }
    let to_local = sdv.inverse_transform();
    let local: Vec<Point> = polygon.iter().map(|&p| to_local(p)).collect();
    let (mut r0, mut r1, mut c0, mut c1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &p in &local {
        let (r, c) = bev.to_grid_coords(p);
        r0 = r0.min(r);
        r1 = r1.max(r);
        c0 = c0.min(c);
        c1 = c1.max(c);
    }
    if !(r0.is_finite() && r1.is_finite() && c0.is_finite() && c1.is_finite()) {
        return;
    }
    let clamp = |v: f64, n: usize| v.max(0.0).min(n as f64) as usize;
    let (r0, r1) = (clamp(r0.floor(), bev.rows), clamp(r1.ceil(), bev.rows));
    let (c0, c1) = (clamp(c0.floor(), bev.cols), clamp(c1.ceil(), bev.cols));
    let mut crossings = Vec::new();
    for r in r0..r1 {
        let y = bev.cell_center(r, c0).y;
        crossings.clear();
        let mut j = local.len() - 1;
        for i in 0..local.len() {
            let (a, b) = (local[i], local[j]);
            if (a.y > y) != (b.y > y) {
                crossings.push((b.x - a.x) * (y - a.y) / (b.y - a.y) + a.x);
            }
            j = i;
        }
        if crossings.is_empty() {
            continue;
        }
        crossings.sort_by(f64::total_cmp);
        // `left`: how many crossings lie at or left of the current centre.
        let mut left = 0;
        for c in c0..c1 {
            let x = bev.cell_center(r, c).x;
            while left < crossings.len() && crossings[left] <= x {
                left += 1;
            }
            if (crossings.len() - left) % 2 == 1 {
                f(r, c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::point_in_polygon;
    use crate::log::map::{Intersection, PedestrianCrossing};

    fn bev() -> BevGrid {
        BevGrid::new(1.0, 70.0, 70.0, 40.0, 40.0)
    }

    #[test]
    fn the_scanline_fill_marks_the_cells_point_in_polygon_accepts() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let grid = BevGrid::paper();
        for case in 0..200 {
            // A star-shaped (often concave) polygon, sometimes larger than the grid.
            let n = rng.gen_range(3..40);
            let (cx, cy) = (rng.gen_range(-60.0..60.0), rng.gen_range(-60.0..60.0));
            let radius = if case % 10 == 0 { 200.0 } else { 25.0 };
            let polygon: Vec<Point> = (0..n)
                .map(|k| {
                    let a = k as f64 / n as f64 * std::f64::consts::TAU;
                    let r = rng.gen_range(0.1..1.0) * radius;
                    Point::new(cx + r * a.cos(), cy + r * a.sin())
                })
                .collect();
            let sdv = Pose2 {
                x: rng.gen_range(-5.0..5.0),
                y: rng.gen_range(-5.0..5.0),
                yaw: rng.gen_range(-3.2..3.2),
            };
            let mut scan = Mask::empty(grid.rows, grid.cols);
            for_cells_in_polygon(&grid, sdv, &polygon, |r, c| scan.data[r * grid.cols + c] = true);
            let local: Vec<Point> = polygon.iter().map(|&p| sdv.inverse_apply(p)).collect();
            for r in 0..grid.rows {
                for c in 0..grid.cols {
                    let want = point_in_polygon(grid.cell_center(r, c), &local);
                    assert_eq!(scan.get(r, c), want, "case {case}, cell ({r}, {c})");
                }
            }
        }
    }

    fn square(cx: f64, cy: f64, half: f64) -> Vec<Point> {
        vec![
            Point::new(cx - half, cy - half),
            Point::new(cx + half, cy - half),
            Point::new(cx + half, cy + half),
            Point::new(cx - half, cy + half),
        ]
    }

    #[test]
    fn fixed_regions_have_the_documented_areas() {
        let sdv = Pose2 { x: 100.0, y: -50.0, yaw: 1.0 };
        let area = |r| region_mask(r, &bev(), sdv, None).count();
        assert_eq!(area(Region::Full), 80 * 140);
        assert_eq!(area(Region::Front), 40 * 20);
        assert_eq!(area(Region::Behind), 40 * 20);
        // A disc of radius 20 m in 1 m cells: about pi * 400.
        let around = area(Region::Around) as f64;
        assert!((around - std::f64::consts::PI * 400.0).abs() < 30.0, "{around}");
        // Front is ahead: its cells have x > 0 in the SDV frame.
        let front = region_mask(Region::Front, &bev(), sdv, None);
        for r in 0..front.rows {
            for c in 0..front.cols {
                if front.get(r, c) {
                    assert!(bev().cell_center(r, c).x > 0.0);
                }
            }
        }
    }

    #[test]
    fn map_regions_follow_the_sdv_pose() {
        let mut map = HdMap::new("test");
        // A 20 m square intersection 30 m north of an SDV heading north: straight ahead.
        map.intersections.insert(
            1,
            Intersection {
                id: 1,
                polygon: square(0.0, 30.0, 10.0),
                arm_count: 4,
                has_traffic_light: false,
                lane_segment_ids: vec![],
            },
        );
        let poly = square(0.0, -20.0, 2.0);
        map.pedestrian_crossings.insert(
            2,
            PedestrianCrossing { id: 2, edge1: [poly[0], poly[1]], edge2: [poly[3], poly[2]], polygon: poly },
        );
        let sdv = Pose2 { x: 0.0, y: 0.0, yaw: std::f64::consts::FRAC_PI_2 };
        let ix = region_mask(Region::Intersection, &bev(), sdv, Some(&map));
        assert_eq!(ix.count(), 400);
        let front = region_mask(Region::Front, &bev(), sdv, Some(&map));
        let overlap = ix.data.iter().zip(&front.data).filter(|(a, b)| **a && **b).count();
        assert_eq!(overlap, 400, "the intersection is entirely in front");
        let cw = region_mask(Region::Crosswalk, &bev(), sdv, Some(&map));
        assert_eq!(cw.count(), 16);
        let behind = region_mask(Region::Behind, &bev(), sdv, Some(&map));
        assert!(cw.data.iter().zip(&behind.data).filter(|(a, b)| **a && **b).count() == 16);
        // Without a map the map regions are empty; out of view they are empty too.
        assert!(region_mask(Region::Intersection, &bev(), sdv, None).is_empty());
        let far = Pose2 { x: 5000.0, y: 0.0, yaw: 0.0 };
        assert!(region_mask(Region::Intersection, &bev(), far, Some(&map)).is_empty());
    }
}
