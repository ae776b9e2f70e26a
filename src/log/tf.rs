//! The frame tree of a log, as ROS's tf2 keeps it: every transform a log records
//! (`/tf`, `/tf_static`, Foxglove `FrameTransforms`, odometry) is an edge from a parent
//! frame to a child frame, and a frame has one parent. A lookup composes the edges between
//! two frames, each interpolated at the time asked for.
//!
//! A dynamic edge is known between its first and last sample; a lookup further than
//! [`MAX_EXTRAPOLATION_NS`] outside that span fails instead of reusing an old pose. A
//! static edge (from `/tf_static`) holds at every time.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use super::ros2::StampedTransform;
use super::Nanos;
use crate::geom::Pose3;

/// How far outside a dynamic edge's samples a lookup may take its first or last sample:
/// 100 ms, one frame at 10 Hz (tf2 itself allows none; a sweep stamped a few ms after the
/// last pose is common at the end of a recording).
pub const MAX_EXTRAPOLATION_NS: Nanos = 100_000_000;

#[derive(Clone, Debug, Default)]
struct Edge {
    parent: String,
    is_static: bool,
    /// `parent_from_child` by time, sorted by [`FrameTree::finish`].
    samples: Vec<(Nanos, Pose3)>,
}

/// Why a lookup failed, in words a user can act on.
#[derive(Clone, Debug, PartialEq)]
pub enum LookupError {
    UnknownFrame(String),
    /// The two frames are in different trees.
    NotConnected {
        from: String,
        to: String,
    },
    /// The time lies outside what an edge on the way records.
    Extrapolation {
        parent: String,
        child: String,
        time: Nanos,
        first: Nanos,
        last: Nanos,
    },
}

impl fmt::Display for LookupError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = |ns: Nanos| ns as f64 / 1e9;
        match self {
            LookupError::UnknownFrame(frame) => write!(f, "no transform names frame `{frame}`"),
            LookupError::NotConnected { from, to } => write!(f, "no transform from {from} to {to}"),
            LookupError::Extrapolation { parent, child, time, first, last } => write!(
                f,
                "the transform {parent} -> {child} is recorded from {:.3} s to {:.3} s, not at {:.3} s",
                s(*first),
                s(*last),
                s(*time)
            ),
        }
    }
}

/// Every frame's parent and its transform over time.
#[derive(Clone, Debug, Default)]
pub struct FrameTree {
    /// By child frame.
    edges: BTreeMap<String, Edge>,
    /// Transforms refused because they gave a frame a second parent, or closed a cycle.
    pub conflicts: usize,
}

impl FrameTree {
    /// Adds one transform. A frame keeps the parent it was first given (tf2 would let a
    /// later message re-parent it; a recording that does is inconsistent): others count
    /// as [`FrameTree::conflicts`]. Empty frame names and self-edges are ignored.
    pub fn insert(&mut self, t: StampedTransform, is_static: bool) {
        if t.parent.is_empty() || t.child.is_empty() || t.parent == t.child {
            self.conflicts += 1;
            return;
        }
        let pose = t.parent_from_child.normalized();
        if let Some(edge) = self.edges.get_mut(&t.child) {
            if edge.parent != t.parent {
                self.conflicts += 1;
                return;
            }
            edge.is_static |= is_static;
            edge.samples.push((t.time, pose));
            return;
        }
        if self.ancestors(&t.parent).iter().any(|a| *a == t.child) {
            self.conflicts += 1;
            return;
        }
        let edge = Edge { parent: t.parent, is_static, samples: vec![(t.time, pose)] };
        self.edges.insert(t.child, edge);
    }

    /// Whether a transform gives `child` its pose (to let `/tf` win over odometry).
    pub fn has_parent(&self, child: &str) -> bool {
        self.edges.contains_key(child)
    }

    /// Sorts every edge's samples by time (call once, after the last insert).
    pub fn finish(&mut self) {
        for e in self.edges.values_mut() {
            e.samples.sort_by_key(|s| s.0);
            e.samples.dedup_by_key(|s| s.0);
        }
    }

    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// Every frame named, parents and children.
    pub fn frames(&self) -> BTreeSet<&str> {
        self.edges.iter().flat_map(|(c, e)| [c.as_str(), e.parent.as_str()]).collect()
    }

    /// Whether any transform names `frame`.
    pub fn knows(&self, frame: &str) -> bool {
        self.edges.contains_key(frame) || self.edges.values().any(|e| e.parent == frame)
    }

    /// `frame`, its parent, its parent's parent, ... up to the root.
    fn ancestors<'a>(&'a self, frame: &'a str) -> Vec<&'a str> {
        let mut out = vec![frame];
        let mut at = frame;
        while let Some(e) = self.edges.get(at) {
            at = e.parent.as_str();
            if out.contains(&at) {
                break;
            }
            out.push(at);
        }
        out
    }

    /// The edges from `source` up to the common ancestor, and from `target` up to it.
    fn path<'a>(
        &'a self,
        target: &'a str,
        source: &'a str,
    ) -> Result<(Vec<&'a str>, Vec<&'a str>), LookupError> {
        for f in [target, source] {
            if !self.knows(f) {
                return Err(LookupError::UnknownFrame(f.to_string()));
            }
        }
        let up_s = self.ancestors(source);
        let up_t = self.ancestors(target);
        let Some((i, j)) =
            up_s.iter().enumerate().find_map(|(i, f)| up_t.iter().position(|g| g == f).map(|j| (i, j)))
        else {
            return Err(LookupError::NotConnected { from: target.to_string(), to: source.to_string() });
        };
        // The children whose edges lie on the way.
        Ok((up_s[..i].to_vec(), up_t[..j].to_vec()))
    }

    /// `target_from_source` at `time`: maps points in `source` into `target`.
    pub fn lookup(&self, target: &str, source: &str, time: Nanos) -> Result<Pose3, LookupError> {
        let (from_source, from_target) = self.path(target, source)?;
        // Up from each frame to the common ancestor `a`, nearest edge first.
        let mut a_from_s = Pose3::default();
        for child in &from_source {
            a_from_s = self.edge_at(child, time)?.compose(&a_from_s);
        }
        let mut a_from_t = Pose3::default();
        for child in &from_target {
            a_from_t = self.edge_at(child, time)?.compose(&a_from_t);
        }
        Ok(a_from_t.inverse().compose(&a_from_s))
    }

    /// The times at which the dynamic edges between the two frames are sampled (their
    /// union, sorted): where [`FrameTree::lookup`] needs no interpolation on at least one
    /// edge. Empty when every edge on the way is static.
    pub fn sample_times(&self, target: &str, source: &str) -> Result<Vec<Nanos>, LookupError> {
        let (a, b) = self.path(target, source)?;
        let mut times: Vec<Nanos> = a
            .iter()
            .chain(&b)
            .filter_map(|c| self.edges.get(*c))
            .filter(|e| !e.is_static)
            .flat_map(|e| e.samples.iter().map(|s| s.0))
            .collect();
        times.sort_unstable();
        times.dedup();
        Ok(times)
    }

    /// `parent_from_child` of one edge at `time`.
    fn edge_at(&self, child: &str, time: Nanos) -> Result<Pose3, LookupError> {
        let e = &self.edges[child];
        let s = &e.samples;
        let (first, last) = (s[0].0, s[s.len() - 1].0);
        if e.is_static {
            return Ok(s[s.len() - 1].1);
        }
        let out_of_range = || LookupError::Extrapolation {
            parent: e.parent.clone(),
            child: child.to_string(),
            time,
            first,
            last,
        };
        if time < first {
            return if first - time <= MAX_EXTRAPOLATION_NS { Ok(s[0].1) } else { Err(out_of_range()) };
        }
        if time > last {
            return if time - last <= MAX_EXTRAPOLATION_NS {
                Ok(s[s.len() - 1].1)
            } else {
                Err(out_of_range())
            };
        }
        let i = s.partition_point(|x| x.0 < time);
        if s[i].0 == time {
            return Ok(s[i].1);
        }
        let ((ta, a), (tb, b)) = (s[i - 1], s[i]);
        Ok(a.interpolate(&b, (time - ta) as f64 / (tb - ta) as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(time: Nanos, parent: &str, child: &str, pose: Pose3) -> StampedTransform {
        StampedTransform { time, parent: parent.into(), child: child.into(), parent_from_child: pose }
    }

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < 1e-9)
    }

    /// map -> odom (static), odom -> base_link (moving along x at 10 m/s), base_link ->
    /// velodyne (static, 1 m up and turned by 90 degrees).
    fn tree() -> FrameTree {
        let mut tree = FrameTree::default();
        tree.insert(t(0, "map", "odom", Pose3::from_xyz_yaw(100.0, 0.0, 0.0, 0.0)), true);
        for k in 0..=10 {
            let ns = k * 100_000_000;
            tree.insert(t(ns, "odom", "base_link", Pose3::from_xyz_yaw(k as f64, 0.0, 0.0, 0.0)), false);
        }
        let up = Pose3::from_xyz_yaw(0.0, 0.0, 1.0, std::f64::consts::FRAC_PI_2);
        tree.insert(t(0, "base_link", "velodyne", up), true);
        tree.finish();
        tree
    }

    #[test]
    fn lookups_compose_the_chain_and_interpolate_between_samples() {
        let tree = tree();
        let map_from_base = tree.lookup("map", "base_link", 250_000_000).unwrap();
        assert!(close(map_from_base.translation, [102.5, 0.0, 0.0]), "{map_from_base:?}");
        // A point 2 m ahead of the velodyne (its x axis points left of the car).
        let map_from_lidar = tree.lookup("map", "velodyne", 500_000_000).unwrap();
        assert!(close(map_from_lidar.apply([2.0, 0.0, 0.0]), [105.0, 2.0, 1.0]));
        // The other way round, and between siblings' descendants.
        let lidar_from_map = tree.lookup("velodyne", "map", 500_000_000).unwrap();
        assert!(close(lidar_from_map.apply([105.0, 2.0, 1.0]), [2.0, 0.0, 0.0]));
        let base_from_lidar = tree.lookup("base_link", "velodyne", 0).unwrap();
        assert!(close(base_from_lidar.translation, [0.0, 0.0, 1.0]));
    }

    #[test]
    fn a_lookup_outside_the_recorded_poses_is_refused_not_clamped() {
        let tree = tree();
        assert!(tree.lookup("map", "base_link", 1_050_000_000).is_ok(), "within the 100 ms allowed");
        let err = tree.lookup("map", "base_link", 1_500_000_000).unwrap_err();
        assert!(
            matches!(err, LookupError::Extrapolation { ref child, .. } if child == "base_link"),
            "{err:?}"
        );
        assert_eq!(
            err.to_string(),
            "the transform odom -> base_link is recorded from 0.000 s to 1.000 s, not at 1.500 s"
        );
    }

    #[test]
    fn unknown_and_unconnected_frames_are_named() {
        let mut tree = tree();
        tree.insert(t(0, "world", "gps", Pose3::default()), true);
        tree.finish();
        assert_eq!(tree.lookup("map", "imu", 0).unwrap_err(), LookupError::UnknownFrame("imu".into()));
        assert_eq!(tree.lookup("map", "gps", 0).unwrap_err().to_string(), "no transform from map to gps");
    }

    #[test]
    fn second_parents_and_cycles_are_refused() {
        let mut tree = tree();
        tree.insert(t(0, "map", "base_link", Pose3::default()), false);
        tree.insert(t(0, "velodyne", "map", Pose3::default()), false);
        assert_eq!(tree.conflicts, 2);
        assert!(tree.lookup("map", "velodyne", 0).is_ok());
    }

    #[test]
    fn sample_times_are_those_of_the_dynamic_edges() {
        let tree = tree();
        let times = tree.sample_times("map", "velodyne").unwrap();
        assert_eq!(times.len(), 11);
        assert!(tree.sample_times("base_link", "velodyne").unwrap().is_empty());
    }
}
