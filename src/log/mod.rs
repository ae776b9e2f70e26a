//! Self-driving logs: the in-memory model of one log, and its MCAP encoding.
//!
//! This is the only module that knows MCAP. [`write`] produces logs in the project's
//! format (Foxglove well-known schemas, see `docs/LOG_FORMAT.md`); [`read`] takes both
//! those and what real fleets record (ROS 2 `sensor_msgs/msg/PointCloud2`).

pub mod cdr;
pub mod identity;
pub mod map;
pub mod pointcloud2;
pub mod poses;
pub mod read;
pub mod ros2;
pub mod schema;
pub mod tf;
pub mod write;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::geom::Pose3;
pub use map::HdMap;

/// Nanoseconds since the Unix epoch, as MCAP stores log time.
pub type Nanos = u64;

/// What every log says about itself (an MCAP metadata record named `sdvsearch.log`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LogMeta {
    pub log_id: String,
    /// `sumo` for simulated logs, a fleet or vehicle name for recorded ones.
    pub simulator: String,
    pub simulator_version: String,
    /// The road network's name: `grid-3`, `berlin-drt`, a file stem.
    pub network: String,
    pub seed: u64,
    /// `train`, `val` or `test`; empty for logs from outside the project.
    pub split: String,
    pub start_time: Nanos,
    pub duration: Nanos,
}

/// One LiDAR sweep in the sensor frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sweep {
    pub time: Nanos,
    /// x, y, z in metres in the sensor frame.
    pub points: Vec<[f32; 3]>,
    /// Return intensity in [0, 1]; `None` when the source has no intensity field.
    pub intensity: Option<Vec<f32>>,
}

/// The SDV's pose in the map frame at one time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EgoPose {
    pub time: Nanos,
    pub map_from_ego: Pose3,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorClass {
    Vehicle,
    Pedestrian,
    Cyclist,
}

impl ActorClass {
    pub fn as_str(self) -> &'static str {
        match self {
            ActorClass::Vehicle => "vehicle",
            ActorClass::Pedestrian => "pedestrian",
            ActorClass::Cyclist => "cyclist",
        }
    }

    pub fn parse(s: &str) -> Option<ActorClass> {
        match s {
            "vehicle" => Some(ActorClass::Vehicle),
            "pedestrian" => Some(ActorClass::Pedestrian),
            "cyclist" => Some(ActorClass::Cyclist),
            _ => None,
        }
    }
}

/// One actor at one time, in the map frame. Boxes sit on the ground: `z` is the box centre.
#[derive(Clone, Debug, PartialEq)]
pub struct ActorState {
    pub track_id: String,
    pub class: ActorClass,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw: f64,
    /// length (along heading), width, height in metres.
    pub size: [f64; 3],
    /// Velocity in the map frame, m/s.
    pub velocity: [f64; 2],
    /// Whether this actor is the SDV itself.
    pub is_sdv: bool,
}

impl ActorState {
    pub fn speed(&self) -> f64 {
        self.velocity[0].hypot(self.velocity[1])
    }
}

/// All ground-truth actors at one time (`/ground_truth/actors`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ActorFrame {
    pub time: Nanos,
    pub actors: Vec<ActorState>,
}

/// Ground-truth tag values of every actor at one time (`/ground_truth/tags`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TagFrame {
    pub timestamp_ns: Nanos,
    pub actors: Vec<ActorTags>,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorTags {
    pub track_id: String,
    /// Attribute name -> value: 0/1 for discrete tags, m/s for speed.
    pub tags: BTreeMap<String, f32>,
}

/// One whole log in memory.
#[derive(Clone, Debug, Default)]
pub struct Log {
    pub meta: LogMeta,
    pub map: Option<HdMap>,
    pub sweeps: Vec<Sweep>,
    pub ego_poses: Vec<EgoPose>,
    /// The sensor's mounting on the SDV.
    pub ego_from_lidar: Pose3,
    /// Why the log has no SDV poses or LiDAR mounting, where it lacks them, in words a
    /// user can act on ("has /points (PointCloud2) and /tf with frames map, base_link; no
    /// transform from base_link to velodyne: record /tf_static or pass --lidar-frame").
    pub pose_note: Option<String>,
    pub actors: Vec<ActorFrame>,
    pub tags: Vec<TagFrame>,
}

impl Log {
    /// Where the log starts and ends: the first actor frame (the first timestep the index
    /// counts from) or, without actors, the first sweep; the last actor frame or sweep.
    /// `None` for a log with neither.
    pub fn time_range(&self) -> Option<(Nanos, Nanos)> {
        let first = self.actors.first().map(|f| f.time).or(self.sweeps.first().map(|s| s.time))?;
        let last =
            self.actors.last().map(|f| f.time).into_iter().chain(self.sweeps.last().map(|s| s.time)).max()?;
        Some((first, last.max(first)))
    }

    /// The SDV pose at `time`, interpolated between the two nearest poses; `None` without
    /// poses, or further than [`tf::MAX_EXTRAPOLATION_NS`] before the first or after the
    /// last (a pose is never reused far from when it held).
    pub fn ego_pose_at(&self, time: Nanos) -> Option<Pose3> {
        let poses = &self.ego_poses;
        let (first, last) = (poses.first()?, poses.last()?);
        if time <= first.time {
            return (first.time - time <= tf::MAX_EXTRAPOLATION_NS).then_some(first.map_from_ego);
        }
        if time >= last.time {
            return (time - last.time <= tf::MAX_EXTRAPOLATION_NS).then_some(last.map_from_ego);
        }
        let i = poses.partition_point(|p| p.time < time);
        if poses[i].time == time {
            return Some(poses[i].map_from_ego);
        }
        let (a, b) = (&poses[i - 1], &poses[i]);
        let f = (time - a.time) as f64 / (b.time - a.time) as f64;
        Some(a.map_from_ego.interpolate(&b.map_from_ego, f))
    }
}
