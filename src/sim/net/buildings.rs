//! Generated building footprints for networks without a polygon file: rows of
//! rectangles set back from the kerb, never on a road, junction or walking area nor on
//! each other; deterministic per edge id.

use std::collections::BTreeSet;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::fnv1a;
use super::geometry::{
    dedup_points, offset_polyline, point_at, polygon_area_signed, strip_closing_point, PolygonGrid,
};
use super::model::{EdgeFunction, LaneKind, SumoNet};
use crate::geom::{polyline_length, Point};

/// Plausible building footprints along the roads, set back from the outermost lane
/// (sidewalk included), never overlapping a lane, junction, crossing, walking area or
/// another building. Deterministic: each edge draws from a generator seeded by its id.
pub(super) fn generate_buildings(net: &SumoNet) -> Vec<(Vec<Point>, f64)> {
    let mut obstacles = PolygonGrid::new(40.0);
    for e in &net.edges {
        for l in &e.lanes {
            if e.function == EdgeFunction::WalkingArea {
                obstacles.insert(strip_closing_point(l.shape.clone()));
                continue;
            }
            let c = dedup_points(&l.shape);
            if c.len() < 2 {
                continue;
            }
            // Keep a clearance of one metre around every lane, and room for vehicles that
            // SUMO parks beside the road.
            let extra = if e.function == EdgeFunction::Normal && l.index == 0 { 3.0 } else { 1.0 };
            let mut poly = offset_polyline(&c, l.width / 2.0 + 1.0);
            poly.extend(offset_polyline(&c, -(l.width / 2.0 + extra)).into_iter().rev());
            obstacles.insert(poly);
        }
    }
    for j in &net.junctions {
        let poly = strip_closing_point(j.shape.clone());
        if poly.len() >= 3 {
            obstacles.insert(poly);
        }
    }
    let pairs: BTreeSet<(&str, &str)> =
        net.normal_edges().map(|e| (e.from.as_str(), e.to.as_str())).collect();
    let mut placed = PolygonGrid::new(40.0);
    let mut out = Vec::new();
    for e in net.normal_edges() {
        let has_road = e.lanes.iter().any(|l| matches!(l.kind(), LaneKind::Vehicle | LaneKind::Bus));
        if !has_road {
            continue;
        }
        let mut sides: Vec<(Vec<Point>, f64)> = Vec::new();
        if let Some(l0) = e.lanes.first() {
            let c = dedup_points(&l0.shape);
            if c.len() >= 2 {
                sides.push((offset_polyline(&c, -l0.width / 2.0), -1.0));
            }
        }
        // One-way roads: buildings on the left as well.
        if !pairs.contains(&(e.to.as_str(), e.from.as_str())) {
            if let Some(ll) = e.lanes.last() {
                let c = dedup_points(&ll.shape);
                if c.len() >= 2 {
                    sides.push((offset_polyline(&c, ll.width / 2.0), 1.0));
                }
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(e.id.as_bytes()));
        for (kerb, side) in sides {
            let setback = rng.gen_range(4.0..7.0);
            let line = offset_polyline(&kerb, side * setback);
            let len = polyline_length(&line);
            let mut s = rng.gen_range(3.0..8.0);
            while s + 8.0 < len - 3.0 {
                let frontage: f64 = rng.gen_range(8.0..22.0_f64).min(len - 3.0 - s);
                let depth = rng.gen_range(9.0..18.0);
                let gap = rng.gen_range(2.0..6.0);
                let height =
                    if rng.gen_bool(0.15) { rng.gen_range(18.0..40.0) } else { rng.gen_range(5.0..16.0) };
                if frontage >= 6.0 {
                    let a = point_at(&line, s);
                    let b = point_at(&line, s + frontage);
                    let (dx, dy) = (b.x - a.x, b.y - a.y);
                    let l = dx.hypot(dy);
                    if l > 1.0 {
                        // Outward normal: right of travel for side -1, left for side +1.
                        let (nx, ny) = (-dy / l * side, dx / l * side);
                        let c = Point::new(b.x + nx * depth, b.y + ny * depth);
                        let d = Point::new(a.x + nx * depth, a.y + ny * depth);
                        let mut poly = vec![Point::new(a.x, a.y), Point::new(b.x, b.y), c, d];
                        if polygon_area_signed(&poly) < 0.0 {
                            poly.reverse();
                        }
                        if !obstacles.overlaps(&poly) && !placed.overlaps(&poly) {
                            placed.insert(poly.clone());
                            out.push((poly, height));
                        }
                    }
                }
                s += frontage + gap;
            }
        }
    }
    out
}
