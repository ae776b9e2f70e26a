//! Bird's-eye-view rasterisation of tags in the SDV's frame: the spatial form of the
//! tags that the search indexer pools over regions and the learned model regresses.
//!
//! # Grid convention
//!
//! The grid is an image of the ground seen from above with the SDV heading pointing to
//! the **right** of the image (increasing column) and the SDV's left pointing **up**
//! (decreasing row), i.e. the usual drawing of the SDV frame (x forward, y left):
//!
//! * column `c` spans `x ∈ [-behind_m + c·res, -behind_m + (c+1)·res)` — column 0 is the
//!   farthest behind the SDV, column `cols-1` the farthest ahead;
//! * row `r` spans `y ∈ (left_m - (r+1)·res, left_m - r·res]` — row 0 is the leftmost
//!   strip, row `rows-1` the rightmost;
//! * storage is row-major: cell `(r, c)` is `data[r * cols + c]`.
//!
//! The default grid ([`BevGrid::paper`]) is the paper's input grid: 0.5 m cells,
//! `H = 160` rows across (40 m left and right) by `W = 280` columns along the heading
//! (70 m behind and ahead), centred on the SDV.
//!
//! # Cell values
//!
//! * density attributes: each box spreads its tag value (1.0) over the cells it covers in
//!   proportion to the exact area of box ∩ cell over the box's area, so a box fully inside
//!   the grid sums to exactly 1 and a region's sum is a (fractional) count; boxes cut by
//!   the grid edge count with the fraction that lies inside;
//! * other per-actor attributes: the actor's value is painted on the cells its box covers
//!   (at least half of the cell inside the box, plus the cell holding the box centre),
//!   taking the maximum where boxes overlap; 0 elsewhere;
//! * `three_way` / `four_way` with a map: 1 on the cells whose centre lies inside an
//!   intersection polygon of 3 / exactly 4 arms (without a map: painted from the actors'
//!   own tags like the other discrete attributes).

use std::collections::HashMap;
use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::geom::{point_in_polygon, Point, Pose2};
use crate::log::{ActorFrame, ActorState, HdMap, TagFrame};

use super::{Attribute, AttributeGroup, AttributeKind, Pooling};

/// Geometry of a BEV grid in the SDV frame. See the module docs for the row/column
/// convention. Build with [`BevGrid::new`] (which derives `rows` and `cols` from the
/// extents); the extents ahead and to the right follow from the fields.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BevGrid {
    /// Side of a square cell in metres.
    pub resolution_m: f64,
    /// `H`: number of rows, across the SDV heading.
    pub rows: usize,
    /// `W`: number of columns, along the SDV heading.
    pub cols: usize,
    /// Distance covered behind the SDV's origin (column 0 starts at `x = -behind_m`).
    pub behind_m: f64,
    /// Distance covered to the SDV's left (row 0 starts at `y = +left_m`).
    pub left_m: f64,
}

impl Default for BevGrid {
    fn default() -> BevGrid {
        BevGrid::paper()
    }
}

impl BevGrid {
    /// A grid covering the given distances around the SDV origin; each extent is rounded
    /// to whole cells.
    pub fn new(resolution_m: f64, ahead_m: f64, behind_m: f64, left_m: f64, right_m: f64) -> BevGrid {
        let res = if resolution_m > 0.0 { resolution_m } else { 1.0 };
        let cells = |m: f64| (m.max(0.0) / res).round() as usize;
        let (nb, na, nl, nr) = (cells(behind_m), cells(ahead_m), cells(left_m), cells(right_m));
        BevGrid {
            resolution_m: res,
            rows: nl + nr,
            cols: nb + na,
            behind_m: nb as f64 * res,
            left_m: nl as f64 * res,
        }
    }

    /// The paper's input grid: 0.5 m cells, 160 rows (±40 m across) × 280 columns (±70 m
    /// along the heading).
    pub fn paper() -> BevGrid {
        BevGrid::new(0.5, 70.0, 70.0, 40.0, 40.0)
    }

    /// The paper's tag (output) grid: the input grid downsampled by 2, 1 m cells, 80 × 140.
    pub fn paper_output() -> BevGrid {
        BevGrid::new(1.0, 70.0, 70.0, 40.0, 40.0)
    }

    pub fn ahead_m(&self) -> f64 {
        self.cols as f64 * self.resolution_m - self.behind_m
    }

    pub fn right_m(&self) -> f64 {
        self.rows as f64 * self.resolution_m - self.left_m
    }

    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Continuous (row, col) coordinates of an SDV-frame point: cell `(r, c)` is
    /// `[r, r+1) × [c, c+1)`.
    pub fn to_grid_coords(&self, p: Point) -> (f64, f64) {
        ((self.left_m - p.y) / self.resolution_m, (p.x + self.behind_m) / self.resolution_m)
    }

    /// The cell holding an SDV-frame point, if inside the grid.
    pub fn cell_at(&self, p: Point) -> Option<(usize, usize)> {
        let (r, c) = self.to_grid_coords(p);
        if r >= 0.0 && c >= 0.0 && r < self.rows as f64 && c < self.cols as f64 {
            Some((r as usize, c as usize))
        } else {
            None
        }
    }

    /// Centre of cell `(row, col)` in the SDV frame.
    pub fn cell_center(&self, row: usize, col: usize) -> Point {
        Point::new(
            -self.behind_m + (col as f64 + 0.5) * self.resolution_m,
            self.left_m - (row as f64 + 0.5) * self.resolution_m,
        )
    }

    /// Centre of cell `(row, col)` in the map frame, for an SDV at `sdv`.
    pub fn cell_center_map(&self, sdv: Pose2, row: usize, col: usize) -> Point {
        sdv.apply(self.cell_center(row, col))
    }

    /// An all-zero grid of this shape.
    pub fn zeros(&self) -> Grid {
        Grid::zeros(self.rows, self.cols)
    }
}

/// A row-major `rows × cols` array of cell values.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl Grid {
    pub fn zeros(rows: usize, cols: usize) -> Grid {
        Grid { rows, cols, data: vec![0.0; rows * cols] }
    }

    pub fn get(&self, row: usize, col: usize) -> f32 {
        self.data[row * self.cols + col]
    }

    pub fn set(&mut self, row: usize, col: usize, v: f32) {
        self.data[row * self.cols + col] = v;
    }

    /// Sum over all cells (in f64 to keep counts exact).
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }

    /// Maximum over all cells; 0 for an empty grid.
    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(0.0, f32::max)
    }

    /// Pools a rectangle of rows and columns (clipped to the grid).
    pub fn pool_rect(&self, rows: Range<usize>, cols: Range<usize>, pooling: Pooling) -> f64 {
        let rows = rows.start.min(self.rows)..rows.end.min(self.rows);
        let cols = cols.start.min(self.cols)..cols.end.min(self.cols);
        self.pool(pooling, rows.flat_map(|r| cols.clone().map(move |c| (r, c))))
    }

    /// Pools the cells where `mask` holds.
    pub fn pool_where(&self, pooling: Pooling, mask: impl Fn(usize, usize) -> bool) -> f64 {
        let cells = (0..self.rows).flat_map(|r| (0..self.cols).map(move |c| (r, c)));
        self.pool(pooling, cells.filter(|&(r, c)| mask(r, c)))
    }

    fn pool(&self, pooling: Pooling, cells: impl Iterator<Item = (usize, usize)>) -> f64 {
        let values = cells.map(|(r, c)| self.get(r, c) as f64);
        match pooling {
            Pooling::Sum => values.sum(),
            Pooling::Max => values.fold(0.0, f64::max),
        }
    }
}

/// The rasterised grids of one frame, one per requested attribute.
#[derive(Clone, Debug, PartialEq)]
pub struct AttributeGrids {
    pub attributes: Vec<Attribute>,
    pub grids: Vec<Grid>,
}

impl AttributeGrids {
    pub fn get(&self, attribute: Attribute) -> Option<&Grid> {
        self.attributes.iter().position(|&a| a == attribute).map(|i| &self.grids[i])
    }
}

/// The SDV's planar pose in a frame (its actor with `is_sdv`).
pub fn sdv_pose(frame: &ActorFrame) -> Option<Pose2> {
    frame.actors.iter().find(|a| a.is_sdv).map(|a| Pose2 { x: a.x, y: a.y, yaw: a.yaw })
}

/// A convex polygon with few vertices, on the stack.
#[derive(Clone, Copy)]
struct SmallPoly {
    pts: [(f64, f64); 12],
    n: usize,
}

impl SmallPoly {
    fn new(pts: &[(f64, f64)]) -> SmallPoly {
        let mut p = SmallPoly { pts: [(0.0, 0.0); 12], n: pts.len().min(12) };
        p.pts[..p.n].copy_from_slice(&pts[..p.n]);
        p
    }

    /// Keeps the part where `coord(axis) >= bound` (`keep_above`) or `<= bound`.
    fn clip(&self, axis: usize, bound: f64, keep_above: bool) -> SmallPoly {
        let mut out = SmallPoly { pts: [(0.0, 0.0); 12], n: 0 };
        let val = |p: (f64, f64)| if axis == 0 { p.0 } else { p.1 };
        let inside = |p: (f64, f64)| if keep_above { val(p) >= bound } else { val(p) <= bound };
        for i in 0..self.n {
            let a = self.pts[i];
            let b = self.pts[(i + 1) % self.n];
            let (ia, ib) = (inside(a), inside(b));
            if ia && out.n < 12 {
                out.pts[out.n] = a;
                out.n += 1;
            }
            if ia != ib && out.n < 12 {
                let f = (bound - val(a)) / (val(b) - val(a));
                out.pts[out.n] = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
                out.n += 1;
            }
        }
        out
    }

    fn area(&self) -> f64 {
        let mut s = 0.0;
        for i in 0..self.n {
            let (a, b) = (self.pts[i], self.pts[(i + 1) % self.n]);
            s += a.0 * b.1 - b.0 * a.1;
        }
        (s / 2.0).abs()
    }

    fn range(&self, axis: usize) -> (f64, f64) {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for p in &self.pts[..self.n] {
            let v = if axis == 0 { p.0 } else { p.1 };
            lo = lo.min(v);
            hi = hi.max(v);
        }
        (lo, hi)
    }
}

/// Exact area (in cell units) of a convex polygon, given in (row, col) grid coordinates,
/// within each cell it touches: calls `f(cell index, area)`.
fn cover(poly: &SmallPoly, rows: usize, cols: usize, mut f: impl FnMut(usize, f64)) {
    let (r0, r1) = poly.range(0);
    if !(r0.is_finite() && r1.is_finite()) || r1 <= 0.0 || r0 >= rows as f64 {
        return;
    }
    let rlo = r0.floor().max(0.0) as usize;
    let rhi = (r1.ceil() as usize).min(rows);
    for r in rlo..rhi {
        let strip = poly.clip(0, r as f64, true).clip(0, (r + 1) as f64, false);
        if strip.n < 3 {
            continue;
        }
        let (c0, c1) = strip.range(1);
        if c1 <= 0.0 || c0 >= cols as f64 {
            continue;
        }
        let clo = c0.floor().max(0.0) as usize;
        let chi = (c1.ceil() as usize).min(cols);
        for c in clo..chi {
            let cell = strip.clip(1, c as f64, true).clip(1, (c + 1) as f64, false);
            if cell.n >= 3 {
                let a = cell.area();
                if a > 0.0 {
                    f(r * cols + c, a);
                }
            }
        }
    }
}

/// The cells an actor's box covers on the grid, with the area of each it covers (in
/// cells), into `cells`; returns the box's area in cells and the cell of its centre. A box
/// of no area covers its centre cell (area 0).
pub fn actor_cells(
    bev: &BevGrid,
    sdv: Pose2,
    actor: &ActorState,
    cells: &mut Vec<(usize, f64)>,
) -> (f64, Option<usize>) {
    let res = bev.resolution_m;
    let centre = sdv.inverse_apply(Point::new(actor.x, actor.y));
    let (len, wid) = (actor.size[0].max(0.0), actor.size[1].max(0.0));
    let (s, c) = (actor.yaw - sdv.yaw).sin_cos();
    let mut corners = [(0.0, 0.0); 4];
    for (i, (dl, dw)) in [(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)].into_iter().enumerate() {
        let p = Point::new(centre.x + c * dl * len - s * dw * wid, centre.y + s * dl * len + c * dw * wid);
        corners[i] = bev.to_grid_coords(p);
    }
    let box_area = len * wid / (res * res);
    let centre_cell = bev.cell_at(centre).map(|(r, c)| r * bev.cols + c);
    cells.clear();
    if box_area > 1e-9 {
        cover(&SmallPoly::new(&corners), bev.rows, bev.cols, |i, a| cells.push((i, a)));
    } else if let Some(i) = centre_cell {
        cells.push((i, 0.0));
    }
    (box_area, centre_cell)
}

/// The cells where an actor's tags (other than densities) are painted: those its box
/// covers at least half of, and its centre cell. Sorted, without duplicates.
pub fn actor_footprint(bev: &BevGrid, sdv: Pose2, actor: &ActorState) -> Vec<u32> {
    let mut cells = Vec::new();
    let (_, centre) = actor_cells(bev, sdv, actor, &mut cells);
    let mut out: Vec<u32> = cells.iter().filter(|(_, a)| *a >= 0.5).map(|&(i, _)| i as u32).collect();
    out.extend(centre.map(|i| i as u32));
    out.sort_unstable();
    out.dedup();
    out
}

/// Rasterises one frame's tags in the SDV frame (see the module docs for the values).
///
/// `tags` is matched to `actors` by track id (fast when in the same order, as
/// [`crate::labels::label_log`] makes them); actors without tags are skipped. With
/// `map`, `three_way`/`four_way` are painted from its intersection polygons.
pub fn rasterize_frame(
    bev: &BevGrid,
    sdv: Pose2,
    actors: &[ActorState],
    tags: &TagFrame,
    map: Option<&HdMap>,
    attributes: &[Attribute],
) -> AttributeGrids {
    let mut grids: Vec<Grid> = attributes.iter().map(|_| bev.zeros()).collect();
    let is_map_attr = |a: Attribute| map.is_some() && a.group() == AttributeGroup::Map;
    let by_id: HashMap<&str, usize> = if tags.actors.len() == actors.len()
        && tags.actors.iter().zip(actors).all(|(t, a)| t.track_id == a.track_id)
    {
        HashMap::new()
    } else {
        tags.actors.iter().enumerate().rev().map(|(i, t)| (t.track_id.as_str(), i)).collect()
    };
    let mut cells: Vec<(usize, f64)> = Vec::new();
    for (ai, actor) in actors.iter().enumerate() {
        let ti = if by_id.is_empty() { Some(ai) } else { by_id.get(actor.track_id.as_str()).copied() };
        let Some(actor_tags) = ti.and_then(|i| tags.actors.get(i)) else { continue };
        let values: Vec<(usize, f32)> = attributes
            .iter()
            .enumerate()
            .filter(|&(_, &a)| !is_map_attr(a))
            .filter_map(|(gi, a)| actor_tags.tags.get(a.name()).map(|&v| (gi, v)))
            .filter(|&(_, v)| v.is_finite() && v != 0.0)
            .collect();
        if values.is_empty() {
            continue;
        }
        let (box_area, centre_cell) = actor_cells(bev, sdv, actor, &mut cells);
        for (gi, v) in values {
            let grid = &mut grids[gi].data;
            if attributes[gi].kind() == AttributeKind::Density {
                for &(i, a) in &cells {
                    grid[i] += if box_area > 1e-9 { v * (a / box_area) as f32 } else { v };
                }
            } else {
                for &(i, a) in &cells {
                    if a >= 0.5 {
                        grid[i] = grid[i].max(v);
                    }
                }
                if let Some(i) = centre_cell {
                    grid[i] = grid[i].max(v);
                }
            }
        }
    }
    if let Some(map) = map {
        for (gi, &a) in attributes.iter().enumerate() {
            if is_map_attr(a) {
                grids[gi] = map_tag_grid(bev, sdv, map, a);
            }
        }
    }
    AttributeGrids { attributes: attributes.to_vec(), grids }
}

/// A map tag (`three_way`, `four_way`) read off the map: 1 on the cells whose centre lies
/// inside an intersection polygon of that arm count, 0 elsewhere (all 0 for any other
/// attribute). What the ground truth paints, and what the learned tagger reports by
/// default (`--map-tags rule`).
pub fn map_tag_grid(bev: &BevGrid, sdv: Pose2, map: &HdMap, a: Attribute) -> Grid {
    let mut grid = bev.zeros();
    for ix in map.intersections.values() {
        if Attribute::for_arm_count(ix.arm_count) == Some(a) {
            paint_polygon(bev, sdv, &ix.polygon, &mut grid);
        }
    }
    grid
}

/// Sets to 1 the cells whose centre lies inside a map-frame polygon.
fn paint_polygon(bev: &BevGrid, sdv: Pose2, polygon: &[Point], grid: &mut Grid) {
    let local: Vec<Point> = polygon
        .iter()
        .map(|&p| {
            let (r, c) = bev.to_grid_coords(sdv.inverse_apply(p));
            Point::new(c, r)
        })
        .collect();
    let Some((lo, hi)) = crate::geom::bounds(&local) else { return };
    if !(lo.x.is_finite() && lo.y.is_finite() && hi.x.is_finite() && hi.y.is_finite()) {
        return;
    }
    let clamp = |v: f64, n: usize| v.max(0.0).min(n as f64) as usize;
    let (c0, c1) = (clamp(lo.x.floor(), bev.cols), clamp(hi.x.ceil(), bev.cols));
    let (r0, r1) = (clamp(lo.y.floor(), bev.rows), clamp(hi.y.ceil(), bev.rows));
    for r in r0..r1 {
        for c in c0..c1 {
            if point_in_polygon(Point::new(c as f64 + 0.5, r as f64 + 0.5), &local) {
                grid.set(r, c, 1.0);
            }
        }
    }
}

/// Rasterises a frame with the SDV pose taken from its `is_sdv` actor; `None` when the
/// frame has no SDV.
pub fn rasterize_sdv_frame(
    bev: &BevGrid,
    frame: &ActorFrame,
    tags: &TagFrame,
    map: Option<&HdMap>,
    attributes: &[Attribute],
) -> Option<AttributeGrids> {
    let sdv = sdv_pose(frame)?;
    Some(rasterize_frame(bev, sdv, &frame.actors, tags, map, attributes))
}

/// Footprint of a typical car (4.5 m x 1.8 m), for the vehicle-presence threshold.
pub const TYPICAL_CAR_AREA_M2: f64 = 8.0;

/// τ: vehicle density on a cell above which a vehicle counts as present there. A box's
/// density is spread so that it sums to 1, so a car puts about cell_area / 8 m² on each
/// cell it covers; τ is a quarter of that.
pub fn vehicle_cell_threshold(grid: &BevGrid) -> f32 {
    (0.25 * grid.resolution_m * grid.resolution_m / TYPICAL_CAR_AREA_M2) as f32
}
