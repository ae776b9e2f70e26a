//! Polyline and polygon helpers of the map builder: sideways offsets with mitred
//! joins, cleaning point lists, polygon overlap and a grid index for overlap queries,
//! and the point at an arc length.

use std::collections::{BTreeSet, HashMap};

use crate::geom::{bounds, point_in_polygon, polygon_area, Point};

/// Offsets a polyline sideways by `d` (positive = left of the direction of travel), with
/// mitred joins limited to three times the offset.
pub(super) fn offset_polyline(line: &[Point], d: f64) -> Vec<Point> {
    let n = line.len();
    if n < 2 || d == 0.0 {
        return line.to_vec();
    }
    // Unit left normal of each segment; None for zero-length segments.
    let normals: Vec<Option<(f64, f64)>> = line
        .windows(2)
        .map(|w| {
            let (dx, dy) = (w[1].x - w[0].x, w[1].y - w[0].y);
            let len = dx.hypot(dy);
            (len > 1e-9).then(|| (-dy / len, dx / len))
        })
        .collect();
    let prev_normal = |i: usize| (0..i).rev().find_map(|k| normals[k]);
    let next_normal = |i: usize| (i..normals.len()).find_map(|k| normals[k]);
    let mut out = Vec::with_capacity(n);
    for (i, p) in line.iter().enumerate() {
        let a = prev_normal(i);
        let b = next_normal(i);
        let (nx, ny, scale) = match (a, b) {
            (Some(a), Some(b)) => {
                let (sx, sy) = (a.0 + b.0, a.1 + b.1);
                let len = sx.hypot(sy);
                if len < 1e-9 {
                    (b.0, b.1, 1.0)
                } else {
                    let (mx, my) = (sx / len, sy / len);
                    let cos = mx * b.0 + my * b.1;
                    (mx, my, (1.0 / cos.max(1e-9)).min(3.0))
                }
            }
            (Some(a), None) => (a.0, a.1, 1.0),
            (None, Some(b)) => (b.0, b.1, 1.0),
            (None, None) => (0.0, 0.0, 0.0),
        };
        out.push(Point { x: p.x + nx * d * scale, y: p.y + ny * d * scale, z: p.z });
    }
    out
}

pub(super) fn dedup_points(line: &[Point]) -> Vec<Point> {
    let mut out: Vec<Point> = Vec::with_capacity(line.len());
    for p in line {
        if out.last().is_none_or(|q| q.dist(*p) > 1e-6) {
            out.push(*p);
        }
    }
    if out.len() == 1 && line.len() >= 2 {
        // A zero-length lane: keep two identical points so the lane stays a polyline.
        out.push(out[0]);
    }
    out
}

pub(super) fn strip_closing_point(mut poly: Vec<Point>) -> Vec<Point> {
    while poly.len() > 1 && poly[0].dist(poly[poly.len() - 1]) < 1e-6 {
        poly.pop();
    }
    poly
}

fn segments_intersect(a: Point, b: Point, c: Point, d: Point) -> bool {
    let orient = |p: Point, q: Point, r: Point| (q.x - p.x) * (r.y - p.y) - (q.y - p.y) * (r.x - p.x);
    let (d1, d2) = (orient(c, d, a), orient(c, d, b));
    let (d3, d4) = (orient(a, b, c), orient(a, b, d));
    ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
}

/// Whether two simple polygons overlap (share interior points or cross).
pub(super) fn polygons_overlap(a: &[Point], b: &[Point]) -> bool {
    if a.len() < 2 || b.len() < 2 {
        return false;
    }
    for i in 0..a.len() {
        let (p, q) = (a[i], a[(i + 1) % a.len()]);
        for j in 0..b.len() {
            if segments_intersect(p, q, b[j], b[(j + 1) % b.len()]) {
                return true;
            }
        }
    }
    (a.len() >= 3 && point_in_polygon(b[0], a)) || (b.len() >= 3 && point_in_polygon(a[0], b))
}

/// Axis-aligned box as `[xmin, ymin, xmax, ymax]`.
type Aabb = [f64; 4];

fn aabb(points: &[Point]) -> Option<Aabb> {
    bounds(points).map(|(lo, hi)| [lo.x, lo.y, hi.x, hi.y])
}

/// A uniform-grid index over polygons, for overlap queries.
pub(super) struct PolygonGrid {
    cell: f64,
    polys: Vec<(Aabb, Vec<Point>)>,
    cells: HashMap<(i64, i64), Vec<usize>>,
}

impl PolygonGrid {
    pub(super) fn new(cell: f64) -> PolygonGrid {
        PolygonGrid { cell, polys: Vec::new(), cells: HashMap::new() }
    }

    fn cell_range(&self, b: &Aabb) -> (i64, i64, i64, i64) {
        let f = |v: f64| (v / self.cell).floor() as i64;
        (f(b[0]), f(b[1]), f(b[2]), f(b[3]))
    }

    pub(super) fn insert(&mut self, poly: Vec<Point>) {
        let Some(b) = aabb(&poly) else { return };
        let idx = self.polys.len();
        let (x0, y0, x1, y1) = self.cell_range(&b);
        // Very large polygons are rare; cap the cells they cover.
        if (x1 - x0 + 1) * (y1 - y0 + 1) > 10_000 {
            return;
        }
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                self.cells.entry((cx, cy)).or_default().push(idx);
            }
        }
        self.polys.push((b, poly));
    }

    pub(super) fn overlaps(&self, poly: &[Point]) -> bool {
        let Some(b) = aabb(poly) else { return false };
        let (x0, y0, x1, y1) = self.cell_range(&b);
        let mut seen = BTreeSet::new();
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                let Some(list) = self.cells.get(&(cx, cy)) else { continue };
                for &i in list {
                    if !seen.insert(i) {
                        continue;
                    }
                    let (ob, op) = &self.polys[i];
                    if ob[0] > b[2] || ob[2] < b[0] || ob[1] > b[3] || ob[3] < b[1] {
                        continue;
                    }
                    if polygons_overlap(poly, op) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

pub(super) fn polygon_area_signed(poly: &[Point]) -> f64 {
    polygon_area(poly)
}

/// The point at arc length `s` along a polyline (clamped to its ends).
pub(crate) fn point_at(line: &[Point], s: f64) -> Point {
    let mut acc = 0.0;
    for w in line.windows(2) {
        let l = w[0].dist(w[1]);
        if acc + l >= s && l > 0.0 {
            let t = ((s - acc) / l).clamp(0.0, 1.0);
            return Point {
                x: w[0].x + (w[1].x - w[0].x) * t,
                y: w[0].y + (w[1].y - w[0].y) * t,
                z: w[0].z + (w[1].z - w[0].z) * t,
            };
        }
        acc += l;
    }
    line.last().copied().unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets() {
        let line = [Point::new(0.0, 0.0), Point::new(10.0, 0.0), Point::new(10.0, 10.0)];
        let left = offset_polyline(&line, 1.0);
        assert!((left[0].y - 1.0).abs() < 1e-9);
        assert!((left[1].x - 9.0).abs() < 1e-9 && (left[1].y - 1.0).abs() < 1e-9);
        assert!((left[2].x - 9.0).abs() < 1e-9);
        let right = offset_polyline(&line, -1.0);
        assert!((right[0].y + 1.0).abs() < 1e-9);
        assert!((right[1].x - 11.0).abs() < 1e-9 && (right[1].y + 1.0).abs() < 1e-9);
    }

    #[test]
    fn overlap() {
        let a = [Point::new(0.0, 0.0), Point::new(2.0, 0.0), Point::new(2.0, 2.0), Point::new(0.0, 2.0)];
        let b: Vec<Point> = a.iter().map(|p| Point::new(p.x + 1.0, p.y + 1.0)).collect();
        let c: Vec<Point> = a.iter().map(|p| Point::new(p.x + 5.0, p.y)).collect();
        let inner: Vec<Point> = a.iter().map(|p| Point::new(0.5 + p.x / 4.0, 0.5 + p.y / 4.0)).collect();
        assert!(polygons_overlap(&a, &b));
        assert!(!polygons_overlap(&a, &c));
        assert!(polygons_overlap(&a, &inner));
    }
}
