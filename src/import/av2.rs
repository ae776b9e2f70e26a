//! Argoverse 2 sensor-dataset logs into the project's log format.
//!
//! One log directory (`sensors/lidar/<timestamp_ns>.feather`, `city_SE3_egovehicle.feather`,
//! `calibration/egovehicle_SE3_sensor.feather`, `annotations.feather` when the log is
//! annotated, `map/log_map_archive_*.json`) becomes one MCAP log written by
//! [`crate::log::write::LogWriter`]. What maps to what, in which frame, is in
//! docs/LOG_FORMAT.md ("Argoverse 2 import"); the mapping itself (categories, the vector
//! map, intersections and their arms, frames, velocities) is the pure functions here.
//!
//! ```no_run
//! use std::path::Path;
//! use sdvsearch::import::av2::{import_log, ImportOptions};
//! let done = import_log(Path::new("av2/val/0a1b2c"), Path::new("logs"), &ImportOptions::default())?;
//! println!("{} sweeps into {}", done.sweeps, done.path.display());
//! # Ok::<(), sdvsearch::import::ImportError>(())
//! ```

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Deserialize;

use super::feather::Table;
use super::ImportError;
use crate::geom::{polyline_length, quaternion_to_yaw, wrap_angle, Point, Pose3};
use crate::log::map::{
    DrivableArea, Intersection, LaneSegment, LaneType, MapLayer, MarkType, PedestrianCrossing, TurnDirection,
};
use crate::log::write::{LogWriter, WriteOptions};
use crate::log::{ActorClass, ActorFrame, ActorState, EgoPose, HdMap, LogMeta, Nanos, Sweep};

/// What imported logs give as their `simulator` (the source) in the metadata.
pub const SOURCE: &str = "argoverse2";
/// The LiDAR whose frame the sweeps are written in (AV2 has `up_lidar` and `down_lidar`).
pub const REFERENCE_LIDAR: &str = "up_lidar";
/// How far from the nearest ego pose a sweep or annotation may be, when no pose brackets it.
const POSE_TOLERANCE_NS: u64 = 100_000_000;
/// Two annotations of a track further apart than this are not differenced for velocity.
const MAX_VELOCITY_GAP_NS: u64 = 350_000_000;
/// Sweeps converted in parallel before they are written in order.
const SWEEP_BATCH: usize = 8;

#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// The split recorded in the metadata (`train`, `val`, `test`, or empty).
    pub split: String,
    pub write: WriteOptions,
}

/// What one import wrote.
#[derive(Clone, Debug)]
pub struct Imported {
    pub log_id: String,
    pub path: PathBuf,
    pub sweeps: usize,
    pub actor_frames: usize,
    pub tracks: usize,
    /// Cuboids left out, by AV2 category (bollards, cones, signs, ...).
    pub skipped_categories: BTreeMap<String, usize>,
    /// Bytes of every input file read.
    pub input_bytes: u64,
    pub output_bytes: u64,
    /// Things worth telling the user that are not errors (references the local map cut off).
    pub notes: Vec<String>,
}

fn err(path: &Path, what: impl Into<String>) -> ImportError {
    ImportError { path: path.to_path_buf(), what: what.into() }
}

/// Our actor class for an AV2 annotation category; `None` for what is left out (static
/// objects, animals, and the devices whose rider has a cuboid of their own). The table
/// is in docs/LOG_FORMAT.md.
pub fn actor_class(category: &str) -> Option<ActorClass> {
    match category {
        "REGULAR_VEHICLE" | "LARGE_VEHICLE" | "BUS" | "ARTICULATED_BUS" | "SCHOOL_BUS" | "BOX_TRUCK"
        | "TRUCK" | "TRUCK_CAB" | "VEHICULAR_TRAILER" | "MOTORCYCLE" | "RAILED_VEHICLE" => {
            Some(ActorClass::Vehicle)
        }
        "PEDESTRIAN" | "OFFICIAL_SIGNALER" | "WHEELCHAIR" => Some(ActorClass::Pedestrian),
        "BICYCLIST" | "WHEELED_RIDER" => Some(ActorClass::Cyclist),
        _ => None,
    }
}

/// An AV2 quaternion (`qw`, `qx`, `qy`, `qz`) and translation as a [`Pose3`]; the quaternion
/// is normalised, and `None` when it has no direction (zero or not finite).
pub fn av2_pose(q_wxyz: [f64; 4], t: [f64; 3]) -> Option<Pose3> {
    let [w, x, y, z] = q_wxyz;
    let n = (w * w + x * x + y * y + z * z).sqrt();
    if !(n.is_finite() && n > 1e-9 && t.iter().all(|v| v.is_finite())) {
        return None;
    }
    Some(Pose3 { translation: t, rotation: [x / n, y / n, z / n, w / n] })
}

/// The pose at `t` from poses sorted by time: exact, interpolated between the two that
/// bracket it (translation linearly, rotation by normalised linear interpolation, fine at
/// AV2's pose rate), or the nearest within [`POSE_TOLERANCE_NS`]; `None` otherwise.
pub fn pose_at(poses: &[(Nanos, Pose3)], t: Nanos) -> Option<Pose3> {
    let i = poses.partition_point(|p| p.0 < t);
    if let Some(p) = poses.get(i).filter(|p| p.0 == t) {
        return Some(p.1);
    }
    if i > 0 && i < poses.len() {
        let ((ta, a), (tb, b)) = (poses[i - 1], poses[i]);
        let f = (t - ta) as f64 / (tb - ta) as f64;
        let lerp = |x: f64, y: f64| x + (y - x) * f;
        let (qa, mut qb) = (a.rotation, b.rotation);
        if (0..4).map(|k| qa[k] * qb[k]).sum::<f64>() < 0.0 {
            qb = qb.map(|v| -v);
        }
        let q: [f64; 4] = std::array::from_fn(|k| lerp(qa[k], qb[k]));
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let translation = std::array::from_fn(|k| lerp(a.translation[k], b.translation[k]));
        return Some(Pose3 { translation, rotation: q.map(|v| v / n) });
    }
    let nearest = if i == 0 { poses.first() } else { poses.last() }?;
    (nearest.0.abs_diff(t) <= POSE_TOLERANCE_NS).then_some(nearest.1)
}

/// Points given in the ego frame, into the frame of a sensor mounted at `ego_from_sensor`
/// (NaN and infinite points dropped, with their intensities).
pub fn ego_points_to_sensor(
    ego_from_sensor: &Pose3,
    xyz: (&[f32], &[f32], &[f32]),
    intensity: Option<&[f32]>,
) -> (Vec<[f32; 3]>, Option<Vec<f32>>) {
    let m = ego_from_sensor.inverse().matrix();
    let (xs, ys, zs) = xyz;
    let mut points = Vec::with_capacity(xs.len());
    let mut kept = intensity.map(|_| Vec::with_capacity(xs.len()));
    for i in 0..xs.len() {
        let (x, y, z) = (xs[i] as f64, ys[i] as f64, zs[i] as f64);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let p = [0, 1, 2].map(|r| (m[r][0] * x + m[r][1] * y + m[r][2] * z + m[r][3]) as f32);
        points.push(p);
        if let (Some(k), Some(src)) = (kept.as_mut(), intensity) {
            k.push(src[i]);
        }
    }
    (points, kept)
}

/// A cuboid given in the ego frame at time `t`, in the map frame: `map_from_ego * ego_from_box`.
pub fn box_in_map(map_from_ego: &Pose3, ego_from_box: &Pose3) -> Pose3 {
    map_from_ego.compose(ego_from_box)
}

/// Planar velocities (m/s) of one track's samples, sorted by time: the central difference
/// of the neighbours, one-sided at the ends or where a neighbour is more than
/// [`MAX_VELOCITY_GAP_NS`] away, zero for a sample with no close neighbour.
pub fn track_velocities(samples: &[(Nanos, [f64; 2])]) -> Vec<[f64; 2]> {
    let close = |a: usize, b: usize| {
        samples[b].0 > samples[a].0 && samples[b].0 - samples[a].0 <= MAX_VELOCITY_GAP_NS
    };
    (0..samples.len())
        .map(|i| {
            let prev = (i > 0 && close(i - 1, i)).then(|| i - 1);
            let next = (i + 1 < samples.len() && close(i, i + 1)).then_some(i + 1);
            let (a, b) = match (prev, next) {
                (Some(p), Some(n)) => (p, n),
                (Some(p), None) => (p, i),
                (None, Some(n)) => (i, n),
                (None, None) => return [0.0, 0.0],
            };
            let dt = (samples[b].0 - samples[a].0) as f64 * 1e-9;
            [(samples[b].1[0] - samples[a].1[0]) / dt, (samples[b].1[1] - samples[a].1[1]) / dt]
        })
        .collect()
}

/// Our lane mark type for AV2's: white dashed only is dashed white, any other white
/// marking solid white, any yellow marking solid yellow (it separates opposing traffic),
/// the rest (`NONE`, `UNKNOWN`, `SOLID_BLUE`) none.
pub fn mark_type(av2: &str) -> MarkType {
    match av2 {
        "DASHED_WHITE" | "DOUBLE_DASH_WHITE" => MarkType::DashedWhite,
        s if s.ends_with("YELLOW") => MarkType::SolidYellow,
        s if s.ends_with("WHITE") => MarkType::SolidWhite,
        _ => MarkType::None,
    }
}

/// `line` resampled to `n` points (n >= 2) evenly spaced by arc length.
fn resample(line: &[Point], n: usize) -> Vec<Point> {
    let total = polyline_length(line);
    if line.len() < 2 || total <= 0.0 {
        return vec![line.first().copied().unwrap_or_default(); n];
    }
    let mut out = Vec::with_capacity(n);
    let (mut seg, mut seg_start) = (0usize, 0.0f64);
    for k in 0..n {
        let s = total * k as f64 / (n - 1) as f64;
        while seg + 2 < line.len() && seg_start + line[seg].dist(line[seg + 1]) < s {
            seg_start += line[seg].dist(line[seg + 1]);
            seg += 1;
        }
        let (a, b) = (line[seg], line[seg + 1]);
        let len = a.dist(b);
        let f = if len > 0.0 { ((s - seg_start) / len).clamp(0.0, 1.0) } else { 0.0 };
        out.push(Point { x: a.x + (b.x - a.x) * f, y: a.y + (b.y - a.y) * f, z: a.z + (b.z - a.z) * f });
    }
    out
}

/// A lane's centerline and mean width from its two boundaries, as av2-api computes the
/// centerline: both boundaries resampled to the same number of points, then averaged.
pub fn centerline_and_width(left: &[Point], right: &[Point]) -> (Vec<Point>, f64) {
    let n = left.len().max(right.len()).max(2);
    let (l, r) = (resample(left, n), resample(right, n));
    let center: Vec<Point> = l
        .iter()
        .zip(&r)
        .map(|(a, b)| Point { x: (a.x + b.x) / 2.0, y: (a.y + b.y) / 2.0, z: (a.z + b.z) / 2.0 })
        .collect();
    let width = l.iter().zip(&r).map(|(a, b)| a.dist(*b)).sum::<f64>() / n as f64;
    (center, width)
}

fn heading(a: Point, b: Point) -> f64 {
    (b.y - a.y).atan2(b.x - a.x)
}

/// The lane's heading at its start and at its end (first and last segment of length).
fn end_headings(line: &[Point]) -> Option<(f64, f64)> {
    let first = line.windows(2).find(|w| w[0].dist(w[1]) > 1e-6)?;
    let last = line.windows(2).rev().find(|w| w[0].dist(w[1]) > 1e-6)?;
    Some((heading(first[0], first[1]), heading(last[0], last[1])))
}

/// The manoeuvre an intersection lane makes, from its heading change: within 30 degrees
/// straight, beyond 150 degrees a U-turn, else left (counter-clockwise) or right.
pub fn turn_direction(centerline: &[Point]) -> TurnDirection {
    let Some((start, end)) = end_headings(centerline) else {
        return TurnDirection::Straight;
    };
    let d = wrap_angle(end - start).to_degrees();
    if d.abs() < 30.0 {
        TurnDirection::Straight
    } else if d.abs() > 150.0 {
        TurnDirection::Uturn
    } else if d > 0.0 {
        TurnDirection::Left
    } else {
        TurnDirection::Right
    }
}

/// The number of arms of an intersection from the outward directions (radians) of the
/// lanes that enter and leave it: directions within 30 degrees of a neighbour (around the
/// circle) are one arm, since the lanes of one road run parallel whichever way they go.
pub fn arm_count(outward: &[f64]) -> u32 {
    if outward.is_empty() {
        return 0;
    }
    let mut d: Vec<f64> = outward.iter().map(|a| a.rem_euclid(std::f64::consts::TAU)).collect();
    d.sort_by(f64::total_cmp);
    let gap = 30f64.to_radians();
    let mut breaks = 0u32;
    for w in d.windows(2) {
        if w[1] - w[0] > gap {
            breaks += 1;
        }
    }
    let wrap = d[0] + std::f64::consts::TAU - d[d.len() - 1];
    // Around the circle, n clusters have n gaps; a single cluster has none above `gap`.
    if wrap > gap {
        breaks + 1
    } else {
        breaks.max(1)
    }
}

/// The distance between two segments in the plane (0 when they cross).
fn segment_distance(a: Point, b: Point, c: Point, d: Point) -> f64 {
    let cross = |o: Point, p: Point, q: Point| (p.x - o.x) * (q.y - o.y) - (p.y - o.y) * (q.x - o.x);
    let (d1, d2, d3, d4) = (cross(c, d, a), cross(c, d, b), cross(a, b, c), cross(a, b, d));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return 0.0;
    }
    let point_seg = |p: Point, s: Point, e: Point| {
        let (dx, dy) = (e.x - s.x, e.y - s.y);
        let l2 = dx * dx + dy * dy;
        let f = if l2 > 0.0 { (((p.x - s.x) * dx + (p.y - s.y) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
        p.dist(Point::new(s.x + f * dx, s.y + f * dy))
    };
    point_seg(a, c, d).min(point_seg(b, c, d)).min(point_seg(c, a, b)).min(point_seg(d, a, b))
}

fn polylines_within(a: &[Point], b: &[Point], dist: f64) -> bool {
    a.windows(2).any(|s| b.windows(2).any(|t| segment_distance(s[0], s[1], t[0], t[1]) <= dist))
}

/// The convex hull of `points` (counter-clockwise, Andrew's monotone chain).
fn convex_hull(points: &[Point]) -> Vec<Point> {
    let mut p: Vec<Point> = points.iter().map(|q| Point::new(q.x, q.y)).collect();
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup_by(|a, b| a.dist(*b) < 1e-9);
    if p.len() < 3 {
        return p;
    }
    let cross = |o: Point, a: Point, b: Point| (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x);
    let mut hull: Vec<Point> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Point>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// The intersections of a lane graph. The lanes with `is_intersection` are grouped into
/// connected components: two such lanes belong together when one follows or neighbours the
/// other, when they share a predecessor or a successor, or when their centerlines come
/// within 1 m (crossing paths). Each component is one intersection: its polygon is the
/// convex hull of its lanes' boundaries, its arms are counted by [`arm_count`] from the
/// outward directions where its lanes enter (where no lane of the component precedes a
/// lane: the reverse of the last heading of the lane it comes from) and leave (where none
/// follows: the first heading of the lane it leads to); a lane's own first or last
/// heading stands in where the local map has cut the outside lane off.
pub fn derive_intersections(lanes: &BTreeMap<u64, LaneSegment>) -> Vec<Intersection> {
    let ids: Vec<u64> = lanes.values().filter(|l| l.is_intersection).map(|l| l.id).collect();
    let index: HashMap<u64, usize> = ids.iter().enumerate().map(|(i, &id)| (id, i)).collect();
    let mut parent: Vec<usize> = (0..ids.len()).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let mut union = |a: usize, b: usize| {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        if ra != rb {
            parent[ra.max(rb)] = ra.min(rb);
        }
    };
    for (i, id) in ids.iter().enumerate() {
        let lane = &lanes[id];
        let linked = lane
            .successors
            .iter()
            .chain(&lane.predecessors)
            .chain(&lane.left_neighbor_id)
            .chain(&lane.right_neighbor_id);
        for other in linked {
            if let Some(&j) = index.get(other) {
                union(i, j);
            }
        }
    }
    // Shared predecessors and successors (the lanes that fan out of one approach lane).
    let mut by_neighbour: HashMap<(bool, u64), Vec<usize>> = HashMap::new();
    for (i, id) in ids.iter().enumerate() {
        for &p in &lanes[id].predecessors {
            by_neighbour.entry((false, p)).or_default().push(i);
        }
        for &s in &lanes[id].successors {
            by_neighbour.entry((true, s)).or_default().push(i);
        }
    }
    for group in by_neighbour.values() {
        for w in group.windows(2) {
            union(w[0], w[1]);
        }
    }
    // Crossing or touching paths, with a bounding-box test first.
    let boxes: Vec<(Point, Point)> =
        ids.iter().map(|id| crate::geom::bounds(&lanes[id].centerline).unwrap_or_default()).collect();
    for i in 0..ids.len() {
        for j in i + 1..ids.len() {
            let ((alo, ahi), (blo, bhi)) = (boxes[i], boxes[j]);
            if alo.x > bhi.x + 1.0 || blo.x > ahi.x + 1.0 || alo.y > bhi.y + 1.0 || blo.y > ahi.y + 1.0 {
                continue;
            }
            if polylines_within(&lanes[&ids[i]].centerline, &lanes[&ids[j]].centerline, 1.0) {
                union(i, j);
            }
        }
    }
    let mut components: BTreeMap<usize, Vec<u64>> = BTreeMap::new();
    for (i, &id) in ids.iter().enumerate() {
        let root = find(&mut parent, i);
        components.entry(root).or_default().push(id);
    }
    let mut out = Vec::new();
    for (k, members) in components.into_values().enumerate() {
        let set: BTreeSet<u64> = members.iter().copied().collect();
        let mut outward = Vec::new();
        let mut boundary = Vec::new();
        for id in &members {
            let lane = &lanes[id];
            boundary.extend(lane.left_lane_boundary.iter().chain(&lane.right_lane_boundary).copied());
            let Some((start, end)) = end_headings(&lane.centerline) else { continue };
            // The road's direction is that of the lane outside the intersection that the
            // lane comes from or leads to (straighter than a turning lane's own ends);
            // the lane's own heading where the local map has cut that lane off.
            let outside = |ids: &[u64], first: bool| {
                ids.iter().filter(|i| !set.contains(i)).find_map(|i| {
                    let (s, e) = end_headings(&lanes.get(i)?.centerline)?;
                    Some(if first { s } else { e })
                })
            };
            if !lane.predecessors.iter().any(|p| set.contains(p)) {
                outward.push(outside(&lane.predecessors, false).unwrap_or(start) + std::f64::consts::PI);
            }
            if !lane.successors.iter().any(|s| set.contains(s)) {
                outward.push(outside(&lane.successors, true).unwrap_or(end));
            }
        }
        let polygon = convex_hull(&boundary);
        if polygon.len() < 3 {
            continue;
        }
        out.push(Intersection {
            id: k as u64 + 1,
            polygon,
            arm_count: arm_count(&outward),
            has_traffic_light: false,
            lane_segment_ids: members,
        });
    }
    out
}

// The AV2 vector map JSON, as av2-api's `ArgoverseStaticMap.from_json` reads it.
#[derive(Deserialize)]
struct Av2Map {
    lane_segments: BTreeMap<String, Av2Lane>,
    #[serde(default)]
    pedestrian_crossings: BTreeMap<String, Av2Crossing>,
    #[serde(default)]
    drivable_areas: BTreeMap<String, Av2Area>,
}

#[derive(Deserialize, Clone, Copy)]
struct Av2Point {
    x: f64,
    y: f64,
    #[serde(default)]
    z: f64,
}

#[derive(Deserialize)]
struct Av2Lane {
    id: u64,
    is_intersection: bool,
    lane_type: String,
    left_lane_boundary: Vec<Av2Point>,
    right_lane_boundary: Vec<Av2Point>,
    left_lane_mark_type: String,
    right_lane_mark_type: String,
    #[serde(default)]
    successors: Vec<u64>,
    #[serde(default)]
    predecessors: Vec<u64>,
    #[serde(default)]
    left_neighbor_id: Option<u64>,
    #[serde(default)]
    right_neighbor_id: Option<u64>,
}

#[derive(Deserialize)]
struct Av2Crossing {
    id: u64,
    edge1: Vec<Av2Point>,
    edge2: Vec<Av2Point>,
}

#[derive(Deserialize)]
struct Av2Area {
    id: u64,
    area_boundary: Vec<Av2Point>,
}

fn points(v: &[Av2Point]) -> Vec<Point> {
    v.iter().map(|p| Point { x: p.x, y: p.y, z: p.z }).collect()
}

/// The layers an AV2 map does not have, marked absent in every imported map.
pub const ABSENT_LAYERS: [MapLayer; 5] = [
    MapLayer::Sidewalks,
    MapLayer::TrafficLights,
    MapLayer::StopLines,
    MapLayer::Buildings,
    MapLayer::SpeedLimits,
];

/// Converts the text of an AV2 vector map into our map, returning it with notes (lane
/// references cut off by the local map's extent, which are dropped).
pub fn convert_map(path: &Path, json: &[u8], source: &str) -> Result<(HdMap, Vec<String>), ImportError> {
    let av2: Av2Map = serde_json::from_slice(json).map_err(|e| {
        err(path, format!("not an AV2 vector map at line {}, column {}: {e}", e.line(), e.column()))
    })?;
    let mut map = HdMap::new(source);
    map.absent_layers = ABSENT_LAYERS.into_iter().collect();
    let lane_ids: BTreeSet<u64> = av2.lane_segments.values().map(|l| l.id).collect();
    let mut dropped = 0usize;
    for lane in av2.lane_segments.values() {
        let lane_type = match lane.lane_type.as_str() {
            "VEHICLE" => LaneType::Vehicle,
            "BIKE" => LaneType::Bike,
            "BUS" => LaneType::Bus,
            other => return Err(err(path, format!("lane segment {}: unknown lane_type {other:?}", lane.id))),
        };
        let (left, right) = (points(&lane.left_lane_boundary), points(&lane.right_lane_boundary));
        if left.len() < 2 || right.len() < 2 {
            return Err(err(path, format!("lane segment {}: a boundary has fewer than 2 points", lane.id)));
        }
        let (centerline, width) = centerline_and_width(&left, &right);
        let mut keep = |ids: &[u64]| -> Vec<u64> {
            let kept: Vec<u64> = ids.iter().copied().filter(|i| lane_ids.contains(i)).collect();
            dropped += ids.len() - kept.len();
            kept
        };
        let successors = keep(&lane.successors);
        let predecessors = keep(&lane.predecessors);
        let mut neighbour = |n: Option<u64>| match n {
            Some(i) if !lane_ids.contains(&i) => {
                dropped += 1;
                None
            }
            n => n,
        };
        let (left_neighbor_id, right_neighbor_id) =
            (neighbour(lane.left_neighbor_id), neighbour(lane.right_neighbor_id));
        let turn = if lane.is_intersection { turn_direction(&centerline) } else { TurnDirection::Straight };
        map.lane_segments.insert(
            lane.id,
            LaneSegment {
                id: lane.id,
                is_intersection: lane.is_intersection,
                lane_type,
                centerline,
                left_lane_boundary: left,
                right_lane_boundary: right,
                left_lane_mark_type: mark_type(&lane.left_lane_mark_type),
                right_lane_mark_type: mark_type(&lane.right_lane_mark_type),
                successors,
                predecessors,
                left_neighbor_id,
                right_neighbor_id,
                width,
                turn_direction: turn,
                speed_limit: 0.0,
                intersection_id: None,
            },
        );
    }
    for c in av2.pedestrian_crossings.values() {
        let (e1, e2) = (points(&c.edge1), points(&c.edge2));
        let (Ok(edge1), Ok(edge2)) = (<[Point; 2]>::try_from(e1), <[Point; 2]>::try_from(e2)) else {
            return Err(err(
                path,
                format!("pedestrian crossing {}: an edge does not have exactly 2 points", c.id),
            ));
        };
        let polygon = vec![edge1[0], edge1[1], edge2[1], edge2[0]];
        map.pedestrian_crossings.insert(c.id, PedestrianCrossing { id: c.id, edge1, edge2, polygon });
    }
    for a in av2.drivable_areas.values() {
        let area_boundary = points(&a.area_boundary);
        if area_boundary.len() < 3 {
            return Err(err(path, format!("drivable area {}: fewer than 3 boundary points", a.id)));
        }
        map.drivable_areas.insert(a.id, DrivableArea { id: a.id, area_boundary });
    }
    let completed = complete_links(&mut map.lane_segments);
    for ix in derive_intersections(&map.lane_segments) {
        for id in &ix.lane_segment_ids {
            if let Some(lane) = map.lane_segments.get_mut(id) {
                lane.intersection_id = Some(ix.id);
            }
        }
        map.intersections.insert(ix.id, ix);
    }
    map.validate().map_err(|e| err(path, e.to_string()))?;
    let mut notes = Vec::new();
    if dropped > 0 {
        notes.push(format!(
            "{}: {dropped} lane references to lanes outside the local map dropped",
            path.display()
        ));
    }
    if completed > 0 {
        notes.push(format!(
            "{}: {completed} lane links listed by one lane only (a successor that does not list its predecessor, \
             or the reverse) completed",
            path.display()
        ));
    }
    Ok((map, notes))
}

/// Makes the lane graph's links two-way: a lane that lists another as its successor is
/// that lane's predecessor, and the reverse. AV2's maps list many links on one side only
/// (av2-api's own test map: approach lanes list the intersection lanes they lead into,
/// whose predecessor lists are empty), and the intersections' arms are read from the lanes
/// that enter them. Returns the number of links added.
fn complete_links(lanes: &mut BTreeMap<u64, LaneSegment>) -> usize {
    let mut missing: Vec<(u64, u64, bool)> = Vec::new();
    for lane in lanes.values() {
        for &s in &lane.successors {
            if lanes.get(&s).is_some_and(|o| !o.predecessors.contains(&lane.id)) {
                missing.push((s, lane.id, false));
            }
        }
        for &p in &lane.predecessors {
            if lanes.get(&p).is_some_and(|o| !o.successors.contains(&lane.id)) {
                missing.push((p, lane.id, true));
            }
        }
    }
    for &(at, link, successor) in &missing {
        let lane = lanes.get_mut(&at).expect("checked above");
        let list = if successor { &mut lane.successors } else { &mut lane.predecessors };
        list.push(link);
    }
    missing.len()
}

/// The city code in an AV2 map file name (`log_map_archive_<log>____<CITY>_city_<n>.json`).
pub fn city_of_map_file(name: &str) -> Option<&str> {
    let rest = name.strip_prefix("log_map_archive_")?;
    let after = &rest[rest.rfind("____")? + 4..];
    let city = &after[..after.find("_city_")?];
    (!city.is_empty()).then_some(city)
}

/// One AV2 annotation row in the ego frame.
#[derive(Clone, Debug)]
struct Cuboid {
    time: Nanos,
    track: String,
    class: ActorClass,
    ego_from_box: Pose3,
    size: [f64; 3],
}

/// Everything of a log directory except the sweeps' points, read and checked.
struct Parts {
    log_id: String,
    poses: Vec<(Nanos, Pose3)>,
    ego_from_lidar: Pose3,
    sweeps: Vec<(Nanos, PathBuf)>,
    cuboids: Option<Vec<Cuboid>>,
    skipped: BTreeMap<String, usize>,
    map: HdMap,
    city: String,
    notes: Vec<String>,
    /// (device, inode) and size of every input file.
    inputs: Vec<((u64, u64), u64)>,
}

fn require_dir(path: &Path) -> Result<(), ImportError> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => Err(err(path, "not a directory")),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(err(path, "missing directory")),
        Err(e) => Err(err(path, format!("cannot open: {e}"))),
    }
}

/// A feather file that must exist.
fn read_table(path: &Path, inputs: &mut Vec<((u64, u64), u64)>) -> Result<Table, ImportError> {
    let meta = std::fs::metadata(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => err(path, "missing file"),
        _ => err(path, format!("cannot open: {e}")),
    })?;
    if !meta.is_file() {
        return Err(err(path, "not a regular file"));
    }
    inputs.push(((meta.dev(), meta.ino()), meta.len()));
    Table::read(path)
}

/// Poses (or mountings) from the AV2 columns `qw, qx, qy, qz, tx_m, ty_m, tz_m`.
fn pose_columns(t: &Table) -> Result<Vec<Pose3>, ImportError> {
    let cols: Vec<Vec<f64>> = ["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"]
        .iter()
        .map(|c| t.f64s(c))
        .collect::<Result<_, _>>()?;
    (0..t.rows())
        .map(|i| {
            av2_pose([cols[0][i], cols[1][i], cols[2][i], cols[3][i]], [cols[4][i], cols[5][i], cols[6][i]])
                .ok_or_else(|| {
                    err(t.path(), format!("row {i}: the pose is not finite or its quaternion is zero"))
                })
        })
        .collect()
}

fn read_parts(dir: &Path) -> Result<Parts, ImportError> {
    require_dir(dir)?;
    let log_id = dir
        .file_name()
        .and_then(|n| n.to_str())
        .filter(|n| !n.is_empty())
        .ok_or_else(|| err(dir, "the directory name (the log id) is not valid UTF-8"))?
        .to_string();
    let mut inputs = Vec::new();

    // Ego poses.
    let poses_path = dir.join("city_SE3_egovehicle.feather");
    let t = read_table(&poses_path, &mut inputs)?;
    let times = t.u64s("timestamp_ns")?;
    let mut poses: Vec<(Nanos, Pose3)> = times.into_iter().zip(pose_columns(&t)?).collect();
    if poses.is_empty() {
        return Err(err(&poses_path, "no poses"));
    }
    poses.sort_by_key(|p| p.0);

    // The reference LiDAR's mounting.
    let calib_dir = dir.join("calibration");
    require_dir(&calib_dir)?;
    let calib_path = calib_dir.join("egovehicle_SE3_sensor.feather");
    let t = read_table(&calib_path, &mut inputs)?;
    let names = t.strings("sensor_name")?;
    let mountings = pose_columns(&t)?;
    let ego_from_lidar = names
        .iter()
        .position(|n| n == REFERENCE_LIDAR)
        .map(|i| mountings[i])
        .ok_or_else(|| err(&calib_path, format!("no row for sensor_name {REFERENCE_LIDAR:?}")))?;

    // Sweeps, by the timestamp in their names.
    let lidar_dir = dir.join("sensors").join("lidar");
    require_dir(&dir.join("sensors"))?;
    require_dir(&lidar_dir)?;
    let mut sweeps = Vec::new();
    let entries = std::fs::read_dir(&lidar_dir).map_err(|e| err(&lidar_dir, format!("cannot list: {e}")))?;
    for entry in entries {
        let entry = entry.map_err(|e| err(&lidar_dir, format!("cannot list: {e}")))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if name.starts_with('.') || !name.ends_with(".feather") {
            continue;
        }
        let path = entry.path();
        let stamp = name.trim_end_matches(".feather");
        let time: Nanos = stamp.parse().map_err(|_| {
            err(&path, "the file name is not a nanosecond timestamp (<timestamp_ns>.feather)")
        })?;
        sweeps.push((time, path));
    }
    if sweeps.is_empty() {
        return Err(err(&lidar_dir, "no <timestamp_ns>.feather sweeps"));
    }
    sweeps.sort();
    if let Some(w) = sweeps.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(err(&w[1].1, format!("has the same timestamp as {}", w[0].1.display())));
    }
    for (time, path) in &sweeps {
        if pose_at(&poses, *time).is_none() {
            return Err(err(
                &poses_path,
                format!(
                    "no ego pose at or near the sweep {} (poses span {} to {} ns)",
                    path.display(),
                    poses[0].0,
                    poses[poses.len() - 1].0
                ),
            ));
        }
    }

    // Annotations, when the log has them (the test split has none).
    let ann_path = dir.join("annotations.feather");
    let mut skipped = BTreeMap::new();
    let cuboids = if ann_path.exists() {
        let t = read_table(&ann_path, &mut inputs)?;
        let times = t.u64s("timestamp_ns")?;
        let tracks = t.strings("track_uuid")?;
        let categories = t.strings("category")?;
        let sizes: Vec<Vec<f64>> =
            ["length_m", "width_m", "height_m"].iter().map(|c| t.f64s(c)).collect::<Result<_, _>>()?;
        let boxes = pose_columns(&t)?;
        let mut out = Vec::with_capacity(t.rows());
        for i in 0..t.rows() {
            let Some(class) = actor_class(&categories[i]) else {
                *skipped.entry(categories[i].clone()).or_insert(0) += 1;
                continue;
            };
            let size = [sizes[0][i], sizes[1][i], sizes[2][i]];
            if !size.iter().all(|v| v.is_finite() && *v >= 0.0) {
                return Err(err(&ann_path, format!("row {i}: the size is not finite and non-negative")));
            }
            if pose_at(&poses, times[i]).is_none() {
                return Err(err(
                    &poses_path,
                    format!("no ego pose at or near the annotation time {} ns", times[i]),
                ));
            }
            out.push(Cuboid {
                time: times[i],
                track: tracks[i].clone(),
                class,
                ego_from_box: boxes[i],
                size,
            });
        }
        Some(out)
    } else {
        None
    };

    // The vector map.
    let map_dir = dir.join("map");
    require_dir(&map_dir)?;
    let mut map_files: Vec<PathBuf> = std::fs::read_dir(&map_dir)
        .map_err(|e| err(&map_dir, format!("cannot list: {e}")))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("log_map_archive_") && n.ends_with(".json"))
        })
        .collect();
    map_files.sort();
    let map_path = match map_files.as_slice() {
        [one] => one.clone(),
        [] => return Err(err(&map_dir, "no log_map_archive_*.json vector map")),
        more => {
            return Err(err(&map_dir, format!("{} log_map_archive_*.json files, expected one", more.len())))
        }
    };
    let meta = std::fs::metadata(&map_path).map_err(|e| err(&map_path, format!("cannot open: {e}")))?;
    inputs.push(((meta.dev(), meta.ino()), meta.len()));
    let json = std::fs::read(&map_path).map_err(|e| err(&map_path, format!("cannot read: {e}")))?;
    let file_name = map_path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let city = city_of_map_file(file_name).unwrap_or_default().to_string();
    let (map, notes) = convert_map(&map_path, &json, file_name)?;
    Ok(Parts { log_id, poses, ego_from_lidar, sweeps, cuboids, skipped, map, city, notes, inputs })
}

/// Reads one sweep file: its points from the ego frame into the reference LiDAR's frame,
/// intensity from AV2's 0-255 to 0-1.
pub fn read_sweep(path: &Path, time: Nanos, ego_from_lidar: &Pose3) -> Result<(Sweep, u64), ImportError> {
    let t = Table::read(path)?;
    let (x, y, z) = (t.f32s("x")?, t.f32s("y")?, t.f32s("z")?);
    let intensity = if t.has_column("intensity") {
        Some(t.f32s("intensity")?.into_iter().map(|v| (v / 255.0).clamp(0.0, 1.0)).collect::<Vec<f32>>())
    } else {
        None
    };
    let (points, intensity) = ego_points_to_sensor(ego_from_lidar, (&x, &y, &z), intensity.as_deref());
    Ok((Sweep { time, points, intensity }, t.file_bytes))
}

/// The actor frames of the annotations: every annotated time and every sweep time, boxes
/// in the map frame, velocities from each track's positions.
fn actor_frames(
    cuboids: &[Cuboid],
    poses: &[(Nanos, Pose3)],
    sweep_times: &[Nanos],
) -> (Vec<ActorFrame>, usize) {
    let mut states: Vec<(Nanos, ActorState)> = cuboids
        .iter()
        .filter_map(|c| {
            let map_from_box = box_in_map(&pose_at(poses, c.time)?, &c.ego_from_box);
            let [x, y, z] = map_from_box.translation;
            Some((
                c.time,
                ActorState {
                    track_id: c.track.clone(),
                    class: c.class,
                    x,
                    y,
                    z,
                    yaw: quaternion_to_yaw(map_from_box.rotation),
                    size: c.size,
                    velocity: [0.0, 0.0],
                    is_sdv: false,
                },
            ))
        })
        .collect();
    let mut by_track: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, (_, s)) in states.iter().enumerate() {
        by_track.entry(s.track_id.as_str()).or_default().push(i);
    }
    let tracks = by_track.len();
    let mut velocities = vec![[0.0; 2]; states.len()];
    for idx in by_track.values_mut() {
        idx.sort_by_key(|&i| states[i].0);
        let samples: Vec<(Nanos, [f64; 2])> =
            idx.iter().map(|&i| (states[i].0, [states[i].1.x, states[i].1.y])).collect();
        for (&i, v) in idx.iter().zip(track_velocities(&samples)) {
            velocities[i] = v;
        }
    }
    for (s, v) in states.iter_mut().zip(velocities) {
        s.1.velocity = v;
    }
    let mut frames: BTreeMap<Nanos, Vec<ActorState>> = sweep_times.iter().map(|&t| (t, Vec::new())).collect();
    for (t, s) in states {
        frames.entry(t).or_default().push(s);
    }
    let frames = frames
        .into_iter()
        .map(|(time, mut actors)| {
            actors.sort_by(|a, b| a.track_id.cmp(&b.track_id));
            ActorFrame { time, actors }
        })
        .collect();
    (frames, tracks)
}

/// Imports one AV2 log directory into `out_dir/<log_id>.mcap`, written under a hidden
/// temporary name and renamed into place when complete.
pub fn import_log(dir: &Path, out_dir: &Path, opts: &ImportOptions) -> Result<Imported, ImportError> {
    let parts = read_parts(dir)?;
    std::fs::create_dir_all(out_dir).map_err(|e| err(out_dir, format!("cannot create: {e}")))?;
    let out = out_dir.join(format!("{}.mcap", parts.log_id));
    // The output never replaces an input, whatever links lead there.
    if let Ok(m) = std::fs::metadata(&out) {
        if parts.inputs.iter().any(|(id, _)| *id == (m.dev(), m.ino())) {
            return Err(err(&out, "is one of the log's own input files; choose another --out"));
        }
    }
    let sweep_times: Vec<Nanos> = parts.sweeps.iter().map(|s| s.0).collect();
    let (frames, tracks) = match &parts.cuboids {
        Some(c) => actor_frames(c, &parts.poses, &sweep_times),
        None => (Vec::new(), 0),
    };
    let times: BTreeSet<Nanos> = sweep_times.iter().copied().chain(frames.iter().map(|f| f.time)).collect();
    let (start, end) = (times.first().copied().unwrap_or(0), times.last().copied().unwrap_or(0));
    let meta = LogMeta {
        log_id: parts.log_id.clone(),
        simulator: SOURCE.to_string(),
        simulator_version: "sensor".to_string(),
        network: parts.city.clone(),
        seed: 0,
        split: opts.split.clone(),
        start_time: start,
        duration: end - start,
    };
    let io = |e: anyhow::Error| err(&out, format!("{e:#}"));
    let mut writer =
        LogWriter::create(&out, &meta, Some(&parts.map), parts.ego_from_lidar, &opts.write).map_err(io)?;
    let mut input_bytes: u64 = parts.inputs.iter().map(|(_, len)| len).sum();
    let (mut next_sweep, mut next_frame) = (0usize, 0usize);
    let mut pending: std::collections::VecDeque<Sweep> = std::collections::VecDeque::new();
    for &t in &times {
        if let Some(pose) = pose_at(&parts.poses, t) {
            writer.write_pose(&EgoPose { time: t, map_from_ego: pose }).map_err(io)?;
        }
        if next_sweep < parts.sweeps.len() && parts.sweeps[next_sweep].0 == t {
            if pending.is_empty() {
                let batch = &parts.sweeps[next_sweep..(next_sweep + SWEEP_BATCH).min(parts.sweeps.len())];
                let read: Vec<(Sweep, u64)> = batch
                    .par_iter()
                    .map(|(time, path)| read_sweep(path, *time, &parts.ego_from_lidar))
                    .collect::<Result<_, _>>()?;
                for (sweep, bytes) in read {
                    input_bytes += bytes;
                    pending.push_back(sweep);
                }
            }
            if let Some(sweep) = pending.pop_front() {
                writer.write_sweep(&sweep).map_err(io)?;
            }
            next_sweep += 1;
        }
        if next_frame < frames.len() && frames[next_frame].time == t {
            writer.write_actors(&frames[next_frame]).map_err(io)?;
            next_frame += 1;
        }
    }
    let output_bytes = writer.finish().map_err(io)?;
    Ok(Imported {
        log_id: parts.log_id,
        path: out,
        sweeps: parts.sweeps.len(),
        actor_frames: frames.len(),
        tracks,
        skipped_categories: parts.skipped,
        input_bytes,
        output_bytes,
        notes: parts.notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn categories_map_onto_our_three_classes_and_static_objects_are_left_out() {
        let cases = [
            ("REGULAR_VEHICLE", Some(ActorClass::Vehicle)),
            ("BOX_TRUCK", Some(ActorClass::Vehicle)),
            ("ARTICULATED_BUS", Some(ActorClass::Vehicle)),
            ("MOTORCYCLE", Some(ActorClass::Vehicle)),
            ("PEDESTRIAN", Some(ActorClass::Pedestrian)),
            ("WHEELCHAIR", Some(ActorClass::Pedestrian)),
            ("BICYCLIST", Some(ActorClass::Cyclist)),
            ("WHEELED_RIDER", Some(ActorClass::Cyclist)),
            // A ridden bicycle or motorcycle's rider has its own cuboid: counted once.
            ("BICYCLE", None),
            ("MOTORCYCLIST", None),
            ("BOLLARD", None),
            ("CONSTRUCTION_CONE", None),
            ("STOP_SIGN", None),
            ("SIGN", None),
            ("DOG", None),
            ("STROLLER", None),
            ("regular_vehicle", None),
        ];
        for (category, class) in cases {
            assert_eq!(actor_class(category), class, "{category}");
        }
    }

    #[test]
    fn arm_counts_cluster_parallel_lanes_into_roads() {
        let deg = |v: &[f64]| v.iter().map(|d| d.to_radians()).collect::<Vec<f64>>();
        let cases: [(&[f64], u32); 7] = [
            (&[], 0),
            (&[0.0, 2.0, 359.0], 1),
            (&[0.0, 180.0], 2),
            // A T junction: east, west, north, each with lanes in and out.
            (&[0.0, 1.0, 180.0, 179.0, 90.0, 91.0], 3),
            // A crossroads, lanes slightly off-parallel, one arm across 0/360.
            (&[358.0, 3.0, 90.0, 92.0, 180.0, 185.0, 270.0, 268.0], 4),
            // A Y junction: arms 60 degrees apart still count apart.
            (&[0.0, 60.0, 200.0], 3),
            (&[0.0, 20.0, 40.0, 60.0], 1),
        ];
        for (dirs, arms) in cases {
            assert_eq!(arm_count(&deg(dirs)), arms, "{dirs:?}");
        }
    }

    fn lane(id: u64, pts: &[(f64, f64)], is_intersection: bool, pred: &[u64], succ: &[u64]) -> LaneSegment {
        let centerline: Vec<Point> = pts.iter().map(|&(x, y)| Point::new(x, y)).collect();
        // Boundaries 1.5 m either side of a straight-enough line.
        let (h, _) = end_headings(&centerline).unwrap();
        let (nx, ny) = (-h.sin() * 1.5, h.cos() * 1.5);
        let off = |s: f64| centerline.iter().map(|p| Point::new(p.x + s * nx, p.y + s * ny)).collect();
        LaneSegment {
            id,
            is_intersection,
            lane_type: LaneType::Vehicle,
            left_lane_boundary: off(1.0),
            right_lane_boundary: off(-1.0),
            centerline,
            left_lane_mark_type: MarkType::None,
            right_lane_mark_type: MarkType::None,
            successors: succ.to_vec(),
            predecessors: pred.to_vec(),
            left_neighbor_id: None,
            right_neighbor_id: None,
            width: 3.0,
            turn_direction: TurnDirection::Straight,
            speed_limit: 0.0,
            intersection_id: None,
        }
    }

    /// A T junction at the origin (10 m box): roads east, west and south; the lanes of the
    /// junction do not follow one another, they only cross or share an approach.
    fn t_junction() -> BTreeMap<u64, LaneSegment> {
        let lanes = [
            // Approaches and exits.
            lane(1, &[(-40.0, -1.5), (-10.0, -1.5)], false, &[], &[10, 11]),
            lane(2, &[(10.0, 1.5), (40.0, 1.5)], false, &[10, 12], &[]),
            lane(3, &[(40.0, 1.5), (10.0, 1.5)], false, &[], &[]),
            lane(4, &[(1.5, -40.0), (1.5, -10.0)], false, &[], &[12]),
            lane(5, &[(-1.5, -10.0), (-1.5, -40.0)], false, &[11], &[]),
            // Through the junction: west to east, west to south, south to east.
            lane(10, &[(-10.0, -1.5), (10.0, 1.5)], true, &[1], &[2]),
            lane(11, &[(-10.0, -1.5), (-5.0, -3.0), (-1.5, -10.0)], true, &[1], &[5]),
            lane(12, &[(1.5, -10.0), (3.0, -5.0), (10.0, 1.5)], true, &[4], &[2]),
        ];
        lanes.into_iter().map(|l| (l.id, l)).collect()
    }

    #[test]
    fn intersections_are_the_components_of_intersection_lanes_with_their_arms() {
        let lanes = t_junction();
        let ix = derive_intersections(&lanes);
        assert_eq!(ix.len(), 1, "{ix:?}");
        assert_eq!(ix[0].lane_segment_ids, vec![10, 11, 12]);
        assert_eq!(ix[0].arm_count, 3);
        assert!(ix[0].polygon.len() >= 3);
        assert!(crate::geom::point_in_polygon(Point::new(0.0, -1.0), &ix[0].polygon));

        // A second, separate junction far away is its own component.
        let mut two = lanes.clone();
        for mut l in t_junction().into_values() {
            l.id += 100;
            for p in
                l.centerline.iter_mut().chain(&mut l.left_lane_boundary).chain(&mut l.right_lane_boundary)
            {
                p.x += 500.0;
            }
            l.successors.iter_mut().chain(&mut l.predecessors).for_each(|i| *i += 100);
            two.insert(l.id, l);
        }
        let ix = derive_intersections(&two);
        assert_eq!(ix.len(), 2);
        assert!(ix.iter().all(|i| i.arm_count == 3));
    }

    #[test]
    fn links_listed_on_one_side_are_completed() {
        let whole = t_junction();
        // As in AV2's maps: the junction's lanes list no predecessors, the exits none either.
        let mut one_sided = whole.clone();
        for id in [10, 11, 12, 2, 5] {
            one_sided.get_mut(&id).unwrap().predecessors.clear();
        }
        assert_eq!(complete_links(&mut one_sided), 6);
        for (id, lane) in &whole {
            let sorted = |v: &[u64]| {
                let mut v = v.to_vec();
                v.sort();
                v
            };
            assert_eq!(sorted(&one_sided[id].predecessors), sorted(&lane.predecessors), "lane {id}");
            assert_eq!(sorted(&one_sided[id].successors), sorted(&lane.successors), "lane {id}");
        }
        assert_eq!(complete_links(&mut one_sided), 0, "nothing left to complete");
        let arms = |lanes: &BTreeMap<u64, LaneSegment>| {
            derive_intersections(lanes).iter().map(|i| i.arm_count).collect::<Vec<_>>()
        };
        assert_eq!(arms(&one_sided), arms(&whole));
    }

    #[test]
    fn turn_directions_follow_the_heading_change() {
        let line = |pts: &[(f64, f64)]| pts.iter().map(|&(x, y)| Point::new(x, y)).collect::<Vec<_>>();
        assert_eq!(turn_direction(&line(&[(0.0, 0.0), (10.0, 1.0)])), TurnDirection::Straight);
        assert_eq!(turn_direction(&line(&[(0.0, 0.0), (5.0, 0.0), (5.0, 5.0)])), TurnDirection::Left);
        assert_eq!(turn_direction(&line(&[(0.0, 0.0), (5.0, 0.0), (5.0, -5.0)])), TurnDirection::Right);
        assert_eq!(
            turn_direction(&line(&[(0.0, 0.0), (5.0, 0.0), (5.0, 3.0), (0.0, 3.0)])),
            TurnDirection::Uturn
        );
    }

    #[test]
    fn boxes_and_points_change_frames_by_the_ego_pose_and_the_mounting() {
        // The SDV at (10, 5) heading north; a box 2 m ahead of it heading along the SDV.
        let map_from_ego = Pose3::from_xyz_yaw(10.0, 5.0, 0.0, std::f64::consts::FRAC_PI_2);
        let ego_from_box = Pose3::from_xyz_yaw(2.0, 0.0, 0.5, 0.0);
        let b = box_in_map(&map_from_ego, &ego_from_box);
        assert!(
            close(b.translation[0], 10.0) && close(b.translation[1], 7.0) && close(b.translation[2], 0.5)
        );
        assert!(close(quaternion_to_yaw(b.rotation), std::f64::consts::FRAC_PI_2));

        // AV2 quaternions are w, x, y, z; ours x, y, z, w, and a scaled one is normalised.
        let p = av2_pose([2.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]).unwrap();
        assert_eq!(p.rotation, [0.0, 0.0, 0.0, 1.0]);
        assert!(av2_pose([0.0; 4], [0.0; 3]).is_none());

        // Ego-frame points into a LiDAR 1.5 m up and turned 90 degrees: applying the
        // mounting gives the ego points back; NaN points are dropped.
        let ego_from_lidar = Pose3::from_xyz_yaw(1.0, 0.0, 1.5, std::f64::consts::FRAC_PI_2);
        let (xs, ys, zs) = ([3.0f32, f32::NAN, -2.0], [0.0f32, 0.0, 4.0], [1.5f32, 0.0, 0.5]);
        let (pts, inten) = ego_points_to_sensor(&ego_from_lidar, (&xs, &ys, &zs), Some(&[0.1, 0.2, 0.3]));
        assert_eq!(pts.len(), 2);
        assert_eq!(inten, Some(vec![0.1, 0.3]));
        // Ahead of the SDV by 2 m from the sensor: to the sensor's right (-y).
        assert!((pts[0][0] - 0.0).abs() < 1e-5 && (pts[0][1] + 2.0).abs() < 1e-5 && pts[0][2].abs() < 1e-5);
        let back = ego_from_lidar.apply([pts[1][0] as f64, pts[1][1] as f64, pts[1][2] as f64]);
        assert!((back[0] + 2.0).abs() < 1e-5 && (back[1] - 4.0).abs() < 1e-5 && (back[2] - 0.5).abs() < 1e-5);
    }

    #[test]
    fn poses_are_exact_interpolated_or_nearest_within_the_tolerance() {
        let poses = [
            (1_000_000_000, Pose3::from_xyz_yaw(0.0, 0.0, 0.0, 0.0)),
            (1_100_000_000, Pose3::from_xyz_yaw(1.0, 0.0, 0.0, 0.2)),
        ];
        let mid = pose_at(&poses, 1_050_000_000).unwrap();
        assert!(close(mid.translation[0], 0.5) && (mid.yaw() - 0.1).abs() < 1e-6);
        assert_eq!(pose_at(&poses, 1_100_000_000), Some(poses[1].1));
        assert_eq!(pose_at(&poses, 1_150_000_000), Some(poses[1].1));
        assert_eq!(pose_at(&poses, 1_300_000_000), None);
        assert_eq!(pose_at(&poses, 0), None);
    }

    #[test]
    fn velocities_are_track_differences() {
        let s = |t: u64, x: f64| (t * 100_000_000, [x, 0.0]);
        // 10 Hz, 1 m per step: 10 m/s everywhere, also at the ends.
        let v = track_velocities(&[s(0, 0.0), s(1, 1.0), s(2, 2.0)]);
        assert!(v.iter().all(|v| close(v[0], 10.0) && close(v[1], 0.0)), "{v:?}");
        // A gap of a second splits the track: no differencing across it.
        let v = track_velocities(&[s(0, 0.0), s(1, 0.5), s(11, 50.0)]);
        assert!(close(v[0][0], 5.0) && close(v[1][0], 5.0) && close(v[2][0], 0.0), "{v:?}");
        assert_eq!(track_velocities(&[s(3, 1.0)]), vec![[0.0, 0.0]]);
    }

    #[test]
    fn centerlines_average_the_boundaries_and_marks_keep_colour() {
        let left = [Point::new(0.0, 2.0), Point::new(10.0, 2.0)];
        let right = [Point::new(0.0, -2.0), Point::new(5.0, -2.0), Point::new(10.0, -2.0)];
        let (c, w) = centerline_and_width(&left, &right);
        assert_eq!(c.len(), 3);
        assert!(c.iter().all(|p| close(p.y, 0.0)) && close(c[1].x, 5.0) && close(w, 4.0));
        assert_eq!(mark_type("DASHED_WHITE"), MarkType::DashedWhite);
        assert_eq!(mark_type("DOUBLE_SOLID_YELLOW"), MarkType::SolidYellow);
        assert_eq!(mark_type("DASHED_YELLOW"), MarkType::SolidYellow);
        assert_eq!(mark_type("SOLID_DASH_WHITE"), MarkType::SolidWhite);
        assert_eq!(mark_type("UNKNOWN"), MarkType::None);
    }

    #[test]
    fn the_city_comes_from_the_map_file_name() {
        assert_eq!(
            city_of_map_file("log_map_archive_00a6ffc1-6ce9-3bc3-a060-6006e9893a1a____PIT_city_31785.json"),
            Some("PIT")
        );
        assert_eq!(city_of_map_file("log_map_archive_x____WDC_city_1.json"), Some("WDC"));
        assert_eq!(city_of_map_file("map.json"), None);
        assert_eq!(city_of_map_file("log_map_archive_x.json"), None);
    }
}
