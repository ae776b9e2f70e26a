//! Reading logs: ours, and what real fleets record.
//!
//! One streaming pass over the file with the `mcap` crate's sans-io [`LinearReader`]. It
//! needs no summary or chunk index (files from crashed recorders have neither), takes zstd,
//! lz4 and uncompressed chunks, checks chunk CRCs, and bounds every record it will buffer
//! by [`ReadOptions::record_length_limit`], so a corrupt length field cannot make it
//! allocate gigabytes. Messages are dispatched on their channel's schema name, not on the
//! topic, so `/lidar` can be a `foxglove.PointCloud` or a ROS 2 `sensor_msgs/msg/PointCloud2`
//! on whatever topic a fleet uses.
//!
//! Point clouds (most of a log's bytes) are decoded on other threads while the reader goes
//! on decompressing chunks: each message's bytes are copied out of its chunk and decoded by
//! a rayon task, at most [`MAX_CLOUDS_IN_FLIGHT`] at once (beyond that the reader decodes
//! the message itself), and the sweeps are put back in file order. A bad point cloud fails
//! the read with the same error, at the same position, as if it had been decoded in turn.
//!
//! Errors name the file, the byte position the reader had reached, and what is wrong.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;

use foxglove::messages as fg;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use prost::Message as _;

use super::pointcloud2::{decode_foxglove_pointcloud, decode_pointcloud2};
use super::schema::*;
use super::{ActorClass, ActorFrame, ActorState, EgoPose, HdMap, Log, Nanos, Sweep, TagFrame};
use crate::geom::Pose3;

/// Point clouds copied out and waiting for (or in) decoding, at most: bounds the memory the
/// copies take when decoding falls behind reading.
pub const MAX_CLOUDS_IN_FLIGHT: usize = 32;

/// Default bound on any single record (and decompressed chunk): 512 MiB.
pub const DEFAULT_RECORD_LENGTH_LIMIT: usize = 512 << 20;

#[derive(Clone, Debug)]
pub struct ReadOptions {
    /// Decode LiDAR sweeps. Off for jobs that need only tracks, tags and the map.
    pub lidar: bool,
    /// The point-cloud topic. `None`: `/lidar` if present, else the only point-cloud
    /// channel in the file.
    pub lidar_topic: Option<String>,
    pub record_length_limit: usize,
    /// Decode only the sweeps whose log time lies in one of these inclusive windows (ns);
    /// `None` decodes every sweep. For jobs that look at a few moments of a log.
    pub lidar_windows: Option<Vec<(Nanos, Nanos)>>,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            lidar: true,
            lidar_topic: None,
            record_length_limit: DEFAULT_RECORD_LENGTH_LIMIT,
            lidar_windows: None,
        }
    }
}

impl ReadOptions {
    pub fn without_lidar() -> Self {
        ReadOptions { lidar: false, ..Default::default() }
    }
}

/// A log that could not be read. Displays as one line: `FILE: at byte N: what is wrong`.
#[derive(Debug)]
pub struct LogError {
    pub path: PathBuf,
    /// How far into the file the reader had got when the problem showed.
    pub offset: Option<u64>,
    pub what: String,
}

impl fmt::Display for LogError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: ", self.path.display())?;
        if let Some(offset) = self.offset {
            write!(f, "at byte {offset}: ")?;
        }
        f.write_str(&self.what)
    }
}

impl std::error::Error for LogError {}

/// Per-channel figures collected while reading (for `inspect` and `stats`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TopicStats {
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub messages: u64,
    pub bytes: u64,
    pub first_time: Option<Nanos>,
    pub last_time: Option<Nanos>,
}

impl TopicStats {
    /// Messages per second between the first and last message.
    pub fn rate_hz(&self) -> Option<f64> {
        let (a, b) = (self.first_time?, self.last_time?);
        (b > a && self.messages > 1).then(|| (self.messages - 1) as f64 / ((b - a) as f64 * 1e-9))
    }
}

/// A log and what the reader saw of the file.
#[derive(Debug)]
pub struct ReadLog {
    pub log: Log,
    pub topics: Vec<TopicStats>,
    pub file_size: u64,
    pub lidar_topic: Option<String>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    FoxglovePointCloud,
    Ros2PointCloud2,
    FrameTransforms,
    SceneUpdate,
    Tags,
    Other,
}

struct ChannelInfo {
    topic: String,
    kind: Kind,
    stats: TopicStats,
}

struct State<'a> {
    options: &'a ReadOptions,
    schemas: HashMap<u16, (String, String)>,
    channels: BTreeMap<u16, ChannelInfo>,
    lidar_channel: Option<u16>,
    log: Log,
    saw_meta: bool,
    /// Point clouds met in the last record, to decode (`read_log_detailed` takes them).
    clouds: Vec<Cloud>,
    /// Point clouds met so far: the next one's index in file order.
    cloud_count: usize,
}

/// A point-cloud message, copied out of its chunk.
struct Cloud {
    /// Its place among the file's point clouds.
    index: usize,
    ros2: bool,
    log_time: Nanos,
    data: Vec<u8>,
    /// What an error decoding it begins with ("message at log time ... on ...").
    context: String,
}

impl Cloud {
    fn decode(&self) -> Result<Sweep, String> {
        let sweep = if self.ros2 {
            decode_pointcloud2(&self.data, self.log_time)
        } else {
            decode_foxglove_pointcloud(&self.data, self.log_time)
        };
        sweep.map_err(|e| format!("{}: {e}", self.context))
    }
}

/// A decoded point cloud: its index, the reader's position after its record, the sweep.
type Decoded = (usize, u64, Result<Sweep, String>);

/// Reads a whole log. See the module docs for what it accepts.
pub fn read_log(path: &Path, options: &ReadOptions) -> Result<Log, LogError> {
    read_log_detailed(path, options).map(|r| r.log)
}

/// Reads a whole log and reports per-topic figures.
pub fn read_log_detailed(path: &Path, options: &ReadOptions) -> Result<ReadLog, LogError> {
    let err = |offset: Option<u64>, what: String| LogError { path: path.to_path_buf(), offset, what };
    let mut file = File::open(path).map_err(|e| err(None, format!("cannot open: {e}")))?;
    let file_size = file.metadata().map(|m| m.len()).unwrap_or(0);

    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(options.record_length_limit)
            .with_validate_chunk_crcs(true),
    );
    let mut state = State {
        options,
        schemas: HashMap::new(),
        channels: BTreeMap::new(),
        lidar_channel: None,
        log: Log::default(),
        saw_meta: false,
        clouds: Vec::new(),
        cloud_count: 0,
    };
    let (tx, rx) = mpsc::channel::<Decoded>();
    let in_flight = AtomicUsize::new(0);
    // Set by a cloud that failed to decode: nothing later in the file can be reported
    // first, so the reader stops.
    let failed = AtomicBool::new(false);
    let read = rayon::scope(|scope| -> Result<(), LogError> {
        let mut fed: u64 = 0;
        while let Some(event) = reader.next_event() {
            if failed.load(Ordering::Acquire) {
                break;
            }
            let event = event.map_err(|e| err(Some(fed), describe_mcap_error(&e, file_size)))?;
            match event {
                LinearReadEvent::ReadRequest(n) => {
                    let buf = reader.insert(n);
                    let read = file.read(buf).map_err(|e| err(Some(fed), format!("read failed: {e}")))?;
                    reader.notify_read(read);
                    fed += read as u64;
                }
                LinearReadEvent::Record { data, opcode } => {
                    let record = mcap::parse_record(opcode, data)
                        .map_err(|e| err(Some(fed), format!("bad record (opcode {opcode:#04x}): {e}")))?;
                    state.handle(record).map_err(|what| err(Some(fed), what))?;
                    for cloud in state.clouds.drain(..) {
                        let (at, failed) = (fed, &failed);
                        let decode = move |cloud: Cloud, tx: &mpsc::Sender<Decoded>| {
                            let sweep = cloud.decode();
                            if sweep.is_err() {
                                failed.store(true, Ordering::Release);
                            }
                            let _ = tx.send((cloud.index, at, sweep));
                        };
                        if in_flight.load(Ordering::Acquire) >= MAX_CLOUDS_IN_FLIGHT {
                            // Decoding is behind: this one here, rather than a further copy.
                            decode(cloud, &tx);
                            continue;
                        }
                        in_flight.fetch_add(1, Ordering::AcqRel);
                        let (tx, in_flight) = (tx.clone(), &in_flight);
                        scope.spawn(move |_| {
                            decode(cloud, &tx);
                            in_flight.fetch_sub(1, Ordering::AcqRel);
                        });
                    }
                }
            }
        }
        Ok(())
    });
    drop(tx);
    let mut decoded: Vec<Decoded> = rx.into_iter().collect();
    decoded.sort_by_key(|d| d.0);
    // The first error in the file wins, as if every cloud had been decoded in turn.
    let bad = decoded.iter().find_map(|(_, at, r)| r.as_ref().err().map(|what| (*at, what)));
    match (read, bad) {
        (Err(e), Some((at, what))) if at <= e.offset.unwrap_or(u64::MAX) => {
            return Err(err(Some(at), what.clone()))
        }
        (Err(e), _) => return Err(e),
        (Ok(()), Some((at, what))) => return Err(err(Some(at), what.clone())),
        (Ok(()), None) => {}
    }
    state.log.sweeps = decoded.into_iter().filter_map(|(_, _, r)| r.ok()).collect();
    state.finish().map_err(|what| err(None, what)).map(|(log, topics, lidar_topic)| ReadLog {
        log,
        topics,
        file_size,
        lidar_topic,
    })
}

fn describe_mcap_error(e: &mcap::McapError, file_size: u64) -> String {
    match e {
        mcap::McapError::UnexpectedEof => {
            format!("file is truncated: it ends ({file_size} bytes) in the middle of a record")
        }
        mcap::McapError::BadMagic => "not an MCAP file (bad magic bytes)".to_string(),
        other => format!("corrupt MCAP: {other}"),
    }
}

fn kind_of(schema_name: &str, schema_encoding: &str, message_encoding: &str) -> Kind {
    match (schema_name, message_encoding) {
        ("foxglove.PointCloud", "protobuf") => Kind::FoxglovePointCloud,
        ("sensor_msgs/msg/PointCloud2", "cdr") => Kind::Ros2PointCloud2,
        ("foxglove.FrameTransforms", "protobuf") => Kind::FrameTransforms,
        ("foxglove.SceneUpdate", "protobuf") => Kind::SceneUpdate,
        (TAGS_SCHEMA_NAME, "json") if schema_encoding == "jsonschema" => Kind::Tags,
        _ => Kind::Other,
    }
}

fn nanos(t: Option<fg::Timestamp>, fallback: Nanos) -> Nanos {
    t.map_or(fallback, |t| u64::from(t.sec()) * 1_000_000_000 + u64::from(t.nsec()))
}

fn pose_of(translation: Option<fg::Vector3>, rotation: Option<fg::Quaternion>) -> Pose3 {
    let t = translation.map_or([0.0; 3], |v| [v.x, v.y, v.z]);
    let q = rotation.map_or([0.0, 0.0, 0.0, 1.0], |q| [q.x, q.y, q.z, q.w]);
    Pose3 { translation: t, rotation: q }
}

impl State<'_> {
    fn handle(&mut self, record: Record<'_>) -> Result<(), String> {
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, (header.name, header.encoding));
            }
            // The summary section repeats channels; the first record is the one that counts.
            Record::Channel(ch) if self.channels.contains_key(&ch.id) => {}
            Record::Channel(ch) => {
                let (schema_name, schema_encoding) =
                    self.schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                let kind = kind_of(&schema_name, &schema_encoding, &ch.message_encoding);
                self.channels.insert(
                    ch.id,
                    ChannelInfo {
                        topic: ch.topic.clone(),
                        kind,
                        stats: TopicStats {
                            topic: ch.topic,
                            schema: schema_name,
                            message_encoding: ch.message_encoding,
                            ..Default::default()
                        },
                    },
                );
            }
            Record::Message { header, data } => {
                let Some(info) = self.channels.get_mut(&header.channel_id) else {
                    return Err(format!(
                        "message {} on unknown channel {}",
                        header.sequence, header.channel_id
                    ));
                };
                let s = &mut info.stats;
                s.messages += 1;
                s.bytes += data.len() as u64;
                s.first_time = Some(s.first_time.map_or(header.log_time, |t| t.min(header.log_time)));
                s.last_time = Some(s.last_time.map_or(header.log_time, |t| t.max(header.log_time)));
                let (kind, id) = (info.kind, header.channel_id);
                self.message(kind, id, header.log_time, &data).map_err(|e| {
                    format!("message at log time {} on {}: {e}", header.log_time, self.channels[&id].topic)
                })?;
            }
            Record::Attachment { header, data, .. } if header.name == super::map::MAP_ATTACHMENT_NAME => {
                let map =
                    HdMap::from_json(&data).map_err(|e| format!("map attachment does not parse: {e}"))?;
                self.log.map = Some(map);
            }
            Record::Metadata(m) if m.name == META_NAME => {
                self.log.meta = super::write::parse_meta_record(&m.metadata);
                self.saw_meta = true;
            }
            _ => {}
        }
        Ok(())
    }

    fn is_lidar_channel(&mut self, id: u16) -> bool {
        if let Some(chosen) = self.lidar_channel {
            return chosen == id;
        }
        let topic = &self.channels[&id].topic;
        let wanted = match &self.options.lidar_topic {
            Some(t) => t == topic,
            // Without a configured topic take `/lidar`, or else the first point-cloud channel.
            None => topic == LIDAR_TOPIC || !self.channels.values().any(|c| c.topic == LIDAR_TOPIC),
        };
        if wanted {
            self.lidar_channel = Some(id);
        }
        wanted
    }

    fn message(&mut self, kind: Kind, id: u16, log_time: Nanos, data: &[u8]) -> Result<(), String> {
        match kind {
            Kind::FoxglovePointCloud | Kind::Ros2PointCloud2 => {
                let wanted = |w: &Vec<(Nanos, Nanos)>| w.iter().any(|&(a, b)| log_time >= a && log_time <= b);
                if !self.options.lidar
                    || !self.is_lidar_channel(id)
                    || self.options.lidar_windows.as_ref().is_some_and(|w| !wanted(w))
                {
                    return Ok(());
                }
                self.clouds.push(Cloud {
                    index: self.cloud_count,
                    ros2: kind == Kind::Ros2PointCloud2,
                    log_time,
                    data: data.to_vec(),
                    context: format!("message at log time {log_time} on {}", self.channels[&id].topic),
                });
                self.cloud_count += 1;
            }
            Kind::FrameTransforms => {
                let msg =
                    fg::FrameTransforms::decode(data).map_err(|e| format!("bad FrameTransforms: {e}"))?;
                for t in msg.transforms {
                    let pose = pose_of(t.translation, t.rotation);
                    match (t.parent_frame_id.as_str(), t.child_frame_id.as_str()) {
                        (MAP_FRAME, EGO_FRAME) => self
                            .log
                            .ego_poses
                            .push(EgoPose { time: nanos(t.timestamp, log_time), map_from_ego: pose }),
                        (EGO_FRAME, LIDAR_FRAME) => self.log.ego_from_lidar = pose,
                        _ => {}
                    }
                }
            }
            Kind::SceneUpdate => {
                let msg = fg::SceneUpdate::decode(data).map_err(|e| format!("bad SceneUpdate: {e}"))?;
                self.log.actors.push(actor_frame(msg, log_time)?);
            }
            Kind::Tags => {
                let tags: TagFrame =
                    serde_json::from_slice(data).map_err(|e| format!("bad tags JSON: {e}"))?;
                self.log.tags.push(tags);
            }
            Kind::Other => {}
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(Log, Vec<TopicStats>, Option<String>), String> {
        let has_cloud = |c: &ChannelInfo| matches!(c.kind, Kind::FoxglovePointCloud | Kind::Ros2PointCloud2);
        if self.lidar_channel.is_none() {
            // A point-cloud channel that carried no messages still names the LiDAR topic.
            let ids: Vec<u16> =
                self.channels.iter().filter(|(_, c)| has_cloud(c)).map(|(id, _)| *id).collect();
            for id in ids {
                if self.is_lidar_channel(id) {
                    break;
                }
            }
        }
        if self.options.lidar {
            match (&self.options.lidar_topic, self.lidar_channel) {
                (_, Some(_)) => {}
                (Some(topic), None) => {
                    let clouds: Vec<&str> =
                        self.channels.values().filter(|c| has_cloud(c)).map(|c| c.topic.as_str()).collect();
                    let what = match self.channels.values().find(|c| &c.topic == topic) {
                        Some(c) => format!(
                            "topic {topic} has schema `{}` ({}), not foxglove.PointCloud or sensor_msgs/msg/PointCloud2",
                            c.stats.schema, c.stats.message_encoding
                        ),
                        None => format!("no topic {topic}; point-cloud topics here: [{}]", clouds.join(", ")),
                    };
                    return Err(what);
                }
                (None, None) => {
                    if let Some(c) = self.channels.values().find(|c| c.topic == LIDAR_TOPIC) {
                        return Err(format!(
                            "topic {LIDAR_TOPIC} has schema `{}` ({}), not foxglove.PointCloud or sensor_msgs/msg/PointCloud2",
                            c.stats.schema, c.stats.message_encoding
                        ));
                    }
                    if !self.channels.values().any(has_cloud) {
                        return Err(format!(
                            "missing topic {LIDAR_TOPIC}: the file has no point-cloud channel"
                        ));
                    }
                }
            }
        }
        let log = &mut self.log;
        log.sweeps.sort_by_key(|s| s.time);
        log.ego_poses.sort_by_key(|p| p.time);
        log.actors.sort_by_key(|a| a.time);
        log.tags.sort_by_key(|t| t.timestamp_ns);
        if !self.saw_meta {
            // Logs from other writers: derive what we can from the messages.
            let first = self.channels.values().filter_map(|c| c.stats.first_time).min().unwrap_or(0);
            let last = self.channels.values().filter_map(|c| c.stats.last_time).max().unwrap_or(0);
            log.meta.start_time = first;
            log.meta.duration = last - first;
        }
        let lidar_topic = self.lidar_channel.map(|id| self.channels[&id].topic.clone());
        let topics = self.channels.into_values().map(|c| c.stats).collect();
        Ok((self.log, topics, lidar_topic))
    }
}

fn actor_frame(msg: fg::SceneUpdate, log_time: Nanos) -> Result<ActorFrame, String> {
    let mut frame = ActorFrame { time: log_time, actors: Vec::with_capacity(msg.entities.len()) };
    for e in msg.entities {
        let meta: HashMap<&str, &str> =
            e.metadata.iter().map(|kv| (kv.key.as_str(), kv.value.as_str())).collect();
        let Some(cube) = e.cubes.first() else { continue };
        let class_name = meta.get("class").copied().unwrap_or("vehicle");
        let class = ActorClass::parse(class_name)
            .ok_or_else(|| format!("actor {}: unknown class `{class_name}`", e.id))?;
        let num = |k: &str| meta.get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        let pose = cube.pose.map_or(Pose3::default(), |p| pose_of(p.position, p.orientation));
        let size = cube.size.map_or([0.0; 3], |s| [s.x, s.y, s.z]);
        frame.actors.push(ActorState {
            track_id: e.id,
            class,
            x: pose.translation[0],
            y: pose.translation[1],
            z: pose.translation[2],
            yaw: pose.yaw(),
            size,
            velocity: [num("velocity_x"), num("velocity_y")],
            is_sdv: meta.get("is_sdv") == Some(&"true"),
        });
    }
    Ok(frame)
}
