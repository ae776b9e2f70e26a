//! From a log's frame tree ([`super::tf`]) to what the rest of sdvsearch reads: the SDV's
//! pose in the map frame over time ([`super::EgoPose`]), the LiDAR's mounting on the SDV,
//! and every sweep in that one sensor frame.
//!
//! Frames are found by name: the map frame is `--map-frame`, else the first of
//! [`MAP_FRAMES`] the log's transforms name; the SDV's frame `--base-frame`, else the first
//! of [`BASE_FRAMES`]; a sweep's frame is `--lidar-frame`, else its own `frame_id`. What
//! cannot be resolved leaves the poses (or the mounting) unset and says why in words a
//! user can act on ([`Resolved::note`]); reading the log does not fail for it.

use super::pointcloud2::FramedSweep;
use super::tf::FrameTree;
use super::{EgoPose, Nanos, Sweep};
use crate::geom::Pose3;

/// Map frames, in the order they are looked for: ours, then ROS's REP 105 names.
pub const MAP_FRAMES: &[&str] = &["map", "odom", "world"];
/// The SDV's own frame: ours, then REP 105's.
pub const BASE_FRAMES: &[&str] = &["ego", "base_link", "base_footprint"];

/// The frame names a user can set (`--map-frame`, `--base-frame`, `--lidar-frame`).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FrameOptions {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_frame: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_frame: Option<String>,
    /// The frame every sweep is in, whatever its `frame_id` says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar_frame: Option<String>,
}

impl FrameOptions {
    /// No frame named: every default applies.
    pub fn is_empty(&self) -> bool {
        *self == FrameOptions::default()
    }
}

/// The frames a log was read in, and what came of them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Resolved {
    pub ego_poses: Vec<EgoPose>,
    pub ego_from_lidar: Pose3,
    pub sweeps: Vec<Sweep>,
    /// `(map, base, lidar)` frame names, where found.
    pub frames: (Option<String>, Option<String>, Option<String>),
    /// Sweeps left out because their frame has no transform to the LiDAR frame at their time.
    pub dropped_sweeps: usize,
    /// Why the poses or the mounting are missing, where they are.
    pub note: Option<String>,
}

/// Resolves the frames. `has` says what the log holds ("has /points (PointCloud2) and
/// /tf"), to begin a note with.
pub fn resolve(tree: &FrameTree, clouds: Vec<FramedSweep>, opts: &FrameOptions, has: &str) -> Resolved {
    let mut out = Resolved::default();
    let frames: Vec<&str> = tree.frames().into_iter().collect();
    let has =
        if frames.is_empty() { has.to_string() } else { format!("{has} with frames {}", frames.join(", ")) };
    // Nothing resolved: the sweeps as they are, and why.
    let unresolved = |what: String, clouds: Vec<FramedSweep>| Resolved {
        note: Some(format!("{has}; {what}")),
        sweeps: clouds.into_iter().map(|c| c.sweep).collect(),
        ..Default::default()
    };
    let pick = |given: &Option<String>, names: &[&str]| {
        given.clone().or_else(|| names.iter().find(|n| tree.knows(n)).map(|n| n.to_string()))
    };
    let sweep_times: Vec<Nanos> = clouds.iter().map(|c| c.sweep.time).collect();
    if tree.is_empty() {
        return unresolved(
            "no transforms (/tf, /tf_static or odometry): the SDV's pose is unknown".into(),
            clouds,
        );
    }
    let Some(map) = pick(&opts.map_frame, MAP_FRAMES) else {
        return unresolved(format!("no frame is named {}: pass --map-frame", MAP_FRAMES.join(", ")), clouds);
    };
    let Some(base) = pick(&opts.base_frame, BASE_FRAMES).filter(|b| *b != map) else {
        return unresolved(
            format!("no frame is named {}: pass --base-frame", BASE_FRAMES.join(", ")),
            clouds,
        );
    };
    out.frames = (Some(map.clone()), Some(base.clone()), None);
    match tree.sample_times(&map, &base) {
        Err(e) => {
            return Resolved {
                frames: out.frames,
                ..unresolved(format!("{e}: pass --map-frame or --base-frame"), clouds)
            };
        }
        Ok(mut times) => {
            if times.is_empty() {
                // Every edge is static: the SDV stands still; give it a pose at each sweep.
                times = sweep_times.clone();
            }
            let mut last_error = None;
            for t in times {
                match tree.lookup(&map, &base, t) {
                    Ok(map_from_ego) => out.ego_poses.push(EgoPose { time: t, map_from_ego }),
                    Err(e) => last_error = Some(e),
                }
            }
            if out.ego_poses.is_empty() {
                let why = last_error.map_or("no pose sample".to_string(), |e| e.to_string());
                out.note = Some(format!("{has}; no pose of {base} in {map}: {why}"));
            }
        }
    }
    // The LiDAR frame: the option, else the first sweep's own.
    let lidar = opts
        .lidar_frame
        .clone()
        .or_else(|| clouds.iter().map(|c| c.frame_id.as_str()).find(|f| !f.is_empty()).map(str::to_string));
    if clouds.is_empty() {
        // Reading without sweeps: the mounting where the log states it, for what draws it.
        let lidar = lidar.unwrap_or_else(|| super::schema::LIDAR_FRAME.to_string());
        let first = out.ego_poses.first().map_or(0, |p| p.time);
        out.ego_from_lidar = tree.lookup(&base, &lidar, first).unwrap_or_default();
        return out;
    }
    let Some(lidar) = lidar else {
        out.note
            .get_or_insert(format!("{has}; the sweeps name no frame (empty frame_id): pass --lidar-frame"));
        out.sweeps = clouds.into_iter().map(|c| c.sweep).collect();
        return out;
    };
    out.frames.2 = Some(lidar.clone());
    match tree.lookup(&base, &lidar, sweep_times[0]) {
        Ok(m) => out.ego_from_lidar = m,
        Err(_) if lidar == base => {}
        Err(e) => {
            let why = match e {
                super::tf::LookupError::Extrapolation { .. } => e.to_string(),
                _ => format!("no transform from {base} to {lidar}"),
            };
            out.note.get_or_insert(format!("{has}; {why}: record /tf_static or pass --lidar-frame"));
        }
    }
    for c in clouds {
        let frame = if opts.lidar_frame.is_some() || c.frame_id.is_empty() { &lidar } else { &c.frame_id };
        if *frame == lidar {
            out.sweeps.push(c.sweep);
            continue;
        }
        match tree.lookup(&lidar, frame, c.sweep.time) {
            Ok(m) => out.sweeps.push(moved(c.sweep, &m)),
            Err(_) => out.dropped_sweeps += 1,
        }
    }
    out
}

/// A sweep's points mapped by `to_lidar` (from their own frame into the LiDAR frame).
fn moved(mut sweep: Sweep, to_lidar: &Pose3) -> Sweep {
    let m = to_lidar.matrix();
    for p in &mut sweep.points {
        let v = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
        *p = [0, 1, 2].map(|r| (m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2] + m[r][3]) as f32);
    }
    sweep
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::ros2::StampedTransform;

    fn edge(time: Nanos, parent: &str, child: &str, pose: Pose3) -> StampedTransform {
        StampedTransform { time, parent: parent.into(), child: child.into(), parent_from_child: pose }
    }

    fn cloud(time: Nanos, frame: &str) -> FramedSweep {
        FramedSweep {
            sweep: Sweep { time, points: vec![[1.0, 0.0, 0.0]], intensity: None },
            frame_id: frame.into(),
        }
    }

    /// A ROS 2 tree: map -> odom -> base_link (10 Hz over 1 s) -> velodyne (static).
    fn ros_tree(with_static: bool) -> FrameTree {
        let mut tree = FrameTree::default();
        tree.insert(edge(0, "map", "odom", Pose3::default()), true);
        for k in 0..=10u64 {
            tree.insert(
                edge(k * 100_000_000, "odom", "base_link", Pose3::from_xyz_yaw(k as f64, 0.0, 0.0, 0.0)),
                false,
            );
        }
        if with_static {
            tree.insert(edge(0, "base_link", "velodyne", Pose3::from_xyz_yaw(0.5, 0.0, 1.8, 0.0)), true);
        }
        tree.finish();
        tree
    }

    #[test]
    fn ros_frames_give_poses_the_mounting_and_the_sweeps() {
        let clouds = vec![cloud(200_000_000, "velodyne"), cloud(400_000_000, "velodyne")];
        let r = resolve(&ros_tree(true), clouds, &FrameOptions::default(), "has /points");
        assert_eq!(r.note, None);
        assert_eq!(r.frames, (Some("map".into()), Some("base_link".into()), Some("velodyne".into())));
        assert_eq!(r.ego_poses.len(), 11);
        assert_eq!(r.ego_from_lidar.translation, [0.5, 0.0, 1.8]);
        assert_eq!(r.sweeps.len(), 2);
    }

    #[test]
    fn a_missing_mounting_says_what_the_log_has_and_what_to_do() {
        let clouds = vec![cloud(200_000_000, "velodyne")];
        let r = resolve(
            &ros_tree(false),
            clouds,
            &FrameOptions::default(),
            "has /velodyne_points (PointCloud2) and /tf",
        );
        assert_eq!(
            r.note.as_deref(),
            Some(
                "has /velodyne_points (PointCloud2) and /tf with frames base_link, map, odom; no transform from \
                 base_link to velodyne: record /tf_static or pass --lidar-frame"
            )
        );
        // Told the sweeps are in the SDV's frame, the log resolves.
        let opts = FrameOptions { lidar_frame: Some("base_link".into()), ..Default::default() };
        let r = resolve(&ros_tree(false), vec![cloud(200_000_000, "velodyne")], &opts, "has");
        assert_eq!(r.note, None);
        assert_eq!(r.ego_from_lidar, Pose3::default());
    }

    #[test]
    fn unknown_frame_names_ask_for_the_option() {
        let mut tree = FrameTree::default();
        tree.insert(edge(0, "earth", "vehicle", Pose3::default()), false);
        tree.finish();
        let r = resolve(&tree, vec![], &FrameOptions::default(), "has /tf");
        assert_eq!(
            r.note.as_deref(),
            Some("has /tf with frames earth, vehicle; no frame is named map, odom, world: pass --map-frame")
        );
        let opts = FrameOptions {
            map_frame: Some("earth".into()),
            base_frame: Some("vehicle".into()),
            ..Default::default()
        };
        let r = resolve(&tree, vec![], &opts, "has /tf");
        assert_eq!((r.note, r.ego_poses.len()), (None, 1));
    }

    #[test]
    fn sweeps_in_another_frame_are_moved_into_the_lidar_frame() {
        let mut tree = ros_tree(true);
        tree.insert(edge(0, "velodyne", "velodyne_rear", Pose3::from_xyz_yaw(-2.0, 0.0, 0.0, 0.0)), true);
        tree.finish();
        let clouds = vec![
            cloud(200_000_000, "velodyne"),
            cloud(300_000_000, "velodyne_rear"),
            cloud(300_000_000, "radar"),
        ];
        let r = resolve(&tree, clouds, &FrameOptions::default(), "has");
        assert_eq!(r.sweeps.len(), 2);
        assert_eq!(r.sweeps[1].points[0], [-1.0, 0.0, 0.0]);
        assert_eq!(r.dropped_sweeps, 1, "no transform from radar");
    }
}
