//! Summaries of logs and of directories of logs (`sdvsearch inspect` and `sdvsearch stats`).
//!
//! Pure functions over what [`crate::log::read`] returns; no IO here except
//! [`find_logs`], which walks a directory.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::labels::Attribute;
use crate::log::read::{ReadLog, TopicStats};
use crate::log::{Log, LogMeta};

/// Whether a tag value counts as a positive (for positive rates).
pub fn is_positive(attribute: Attribute, value: f32) -> bool {
    match attribute {
        // A moving vehicle: above the stopped threshold.
        Attribute::Speed => value > 0.5,
        a if a.is_discrete() => value >= 0.5,
        _ => value > 0.0,
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct MapSummary {
    pub lane_segments: usize,
    pub intersection_lanes: usize,
    /// Intersections by arm count.
    pub intersections_by_arms: BTreeMap<u32, usize>,
    pub traffic_light_intersections: usize,
    pub pedestrian_crossings: usize,
    pub sidewalks: usize,
    pub traffic_lights: usize,
    pub stop_lines: usize,
    pub buildings: usize,
    pub drivable_areas: usize,
    /// The layers the map's source does not have (`speed_limits`, `sidewalks`, ...).
    pub absent_layers: Vec<String>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct TopicSummary {
    pub topic: String,
    pub schema: String,
    pub messages: u64,
    pub bytes: u64,
    pub rate_hz: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct LogSummary {
    pub path: PathBuf,
    pub meta: LogMeta,
    pub file_size: u64,
    pub topics: Vec<TopicSummary>,
    pub lidar_topic: Option<String>,
    pub sweeps: usize,
    pub mean_points_per_sweep: f64,
    pub has_intensity: bool,
    pub ego_poses: usize,
    /// The map, SDV and LiDAR frames the poses were resolved in.
    pub frames: [Option<String>; 3],
    /// Why the log has no poses or LiDAR mounting, where it lacks them.
    pub pose_note: Option<String>,
    /// Sweeps left out: no transform from their frame to the LiDAR's.
    pub dropped_sweeps: usize,
    pub map: Option<MapSummary>,
    /// Distinct tracks by class.
    pub tracks: BTreeMap<String, usize>,
    pub tag_frames: usize,
    /// Frames with at least one positive, per attribute (every known attribute listed).
    pub positive_frames: BTreeMap<String, usize>,
    /// Actor-frames that are positive, per attribute.
    pub positive_actor_frames: BTreeMap<String, usize>,
    /// Tag names in the log that this build does not know.
    pub unknown_tags: BTreeSet<String>,
}

pub fn summarize_map(map: &crate::log::HdMap) -> MapSummary {
    MapSummary {
        lane_segments: map.lane_segments.len(),
        intersection_lanes: map.lane_segments.values().filter(|l| l.is_intersection).count(),
        intersections_by_arms: map.intersections_by_arms(),
        traffic_light_intersections: map.intersections.values().filter(|i| i.has_traffic_light).count(),
        pedestrian_crossings: map.pedestrian_crossings.len(),
        sidewalks: map.sidewalks.len(),
        traffic_lights: map.traffic_lights.len(),
        stop_lines: map.stop_lines.len(),
        buildings: map.buildings.len(),
        drivable_areas: map.drivable_areas.len(),
        absent_layers: map.absent_layers.iter().map(|l| l.name().to_string()).collect(),
    }
}

fn topic_summary(t: &TopicStats) -> TopicSummary {
    TopicSummary {
        topic: t.topic.clone(),
        schema: t.schema.clone(),
        messages: t.messages,
        bytes: t.bytes,
        rate_hz: t.rate_hz(),
    }
}

pub fn summarize(path: &Path, read: &ReadLog) -> LogSummary {
    let log: &Log = &read.log;
    let points: usize = log.sweeps.iter().map(|s| s.points.len()).sum();
    let mut tracks: BTreeMap<String, BTreeSet<&str>> = BTreeMap::new();
    for f in &log.actors {
        for a in &f.actors {
            let class = if a.is_sdv { "sdv" } else { a.class.as_str() };
            tracks.entry(class.to_string()).or_default().insert(&a.track_id);
        }
    }
    let mut positive_frames: BTreeMap<String, usize> =
        Attribute::ALL.iter().map(|a| (a.name().to_string(), 0)).collect();
    let mut positive_actor_frames = positive_frames.clone();
    let mut unknown_tags = BTreeSet::new();
    for frame in &log.tags {
        let mut in_frame: BTreeSet<Attribute> = BTreeSet::new();
        for actor in &frame.actors {
            for (name, value) in &actor.tags {
                match Attribute::parse(name) {
                    Some(a) if is_positive(a, *value) => {
                        in_frame.insert(a);
                        *positive_actor_frames.entry(a.name().to_string()).or_default() += 1;
                    }
                    Some(_) => {}
                    None => {
                        unknown_tags.insert(name.clone());
                    }
                }
            }
        }
        for a in in_frame {
            *positive_frames.entry(a.name().to_string()).or_default() += 1;
        }
    }
    LogSummary {
        path: path.to_path_buf(),
        meta: log.meta.clone(),
        file_size: read.file_size,
        topics: read.topics.iter().map(topic_summary).collect(),
        lidar_topic: read.lidar_topic.clone(),
        sweeps: log.sweeps.len(),
        mean_points_per_sweep: if log.sweeps.is_empty() {
            0.0
        } else {
            points as f64 / log.sweeps.len() as f64
        },
        has_intensity: log.sweeps.iter().any(|s| s.intensity.is_some()),
        ego_poses: log.ego_poses.len(),
        frames: [read.frames.0.clone(), read.frames.1.clone(), read.frames.2.clone()],
        pose_note: log.pose_note.clone(),
        dropped_sweeps: read.dropped_sweeps,
        map: log.map.as_ref().map(summarize_map),
        tracks: tracks.into_iter().map(|(k, v)| (k, v.len())).collect(),
        tag_frames: log.tags.len(),
        positive_frames,
        positive_actor_frames,
        unknown_tags,
    }
}

/// Totals of one split in a directory of logs.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SplitStats {
    pub logs: usize,
    pub seconds: f64,
    pub tag_frames: usize,
    pub networks: BTreeSet<String>,
    pub positive_frames: BTreeMap<String, usize>,
    pub tracks: BTreeMap<String, usize>,
}

impl SplitStats {
    /// Fraction of tag frames with at least one positive for `attribute`.
    pub fn positive_rate(&self, attribute: Attribute) -> f64 {
        let n = self.positive_frames.get(attribute.name()).copied().unwrap_or(0);
        if self.tag_frames == 0 {
            0.0
        } else {
            n as f64 / self.tag_frames as f64
        }
    }

    pub fn add(&mut self, s: &LogSummary) {
        self.logs += 1;
        self.seconds += s.meta.duration as f64 * 1e-9;
        self.tag_frames += s.tag_frames;
        self.networks.insert(s.meta.network.clone());
        for (k, v) in &s.positive_frames {
            *self.positive_frames.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &s.tracks {
            *self.tracks.entry(k.clone()).or_default() += v;
        }
    }
}

/// Per-split statistics of many logs. Key: split name (`(none)` for logs without one).
pub fn split_stats<'a>(summaries: impl IntoIterator<Item = &'a LogSummary>) -> BTreeMap<String, SplitStats> {
    let mut out: BTreeMap<String, SplitStats> = BTreeMap::new();
    for s in summaries {
        let split = if s.meta.split.is_empty() { "(none)".to_string() } else { s.meta.split.clone() };
        out.entry(split).or_default().add(s);
    }
    out
}

/// All `.mcap` files under `dir`, recursively, sorted; hidden entries (in-progress files,
/// work directories) are skipped.
pub fn find_logs(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    find_files(dir, "mcap")
}

/// The files under `dir` (recursively, hidden entries skipped) whose extension is `ext`,
/// sorted.
pub fn find_files(dir: &Path, ext: &str) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d)? {
            let entry = entry?;
            let name = entry.file_name();
            if name.to_string_lossy().starts_with('.') {
                continue;
            }
            let path = entry.path();
            if entry.file_type()?.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == ext) {
                out.push(path);
            }
        }
    }
    out.sort();
    Ok(out)
}
