//! Writing logs in the project's MCAP format (see `docs/LOG_FORMAT.md`).
//!
//! [`LogWriter`] streams: the simulator hands it one timestep at a time, so a log never has
//! to sit in memory whole. The file is written under a temporary name beside the target and
//! renamed into place by [`LogWriter::finish`], so a killed writer never leaves a
//! half-written log under the real name.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use foxglove::messages as fg;
use prost::Message as _;

use super::schema::*;
use super::{ActorClass, ActorFrame, EgoPose, HdMap, LogMeta, Nanos, Sweep, TagFrame};
use crate::geom::Pose3;

/// Chunk compression. Chosen by measurement (`cargo bench --bench log_io`): see
/// `docs/LOG_FORMAT.md` for the figures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Compression {
    #[default]
    Zstd,
    Lz4,
    None,
}

impl Compression {
    pub fn parse(s: &str) -> Option<Compression> {
        match s {
            "zstd" => Some(Compression::Zstd),
            "lz4" => Some(Compression::Lz4),
            "none" => Some(Compression::None),
            _ => None,
        }
    }
}

#[derive(Clone, Debug)]
pub struct WriteOptions {
    pub compression: Compression,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// zstd level; ignored for other compressions.
    pub zstd_level: u32,
    /// Write the summary section (statistics, chunk and attachment indexes). Off only to
    /// produce files like those of a recorder that died before closing its log.
    pub summary: bool,
    /// Put messages in chunks; off writes every message as a top-level record.
    pub chunked: bool,
}

impl Default for WriteOptions {
    fn default() -> Self {
        WriteOptions {
            compression: Compression::Zstd,
            chunk_size: 4 << 20,
            zstd_level: 1,
            summary: true,
            chunked: true,
        }
    }
}

struct Channels {
    lidar: u16,
    tf: u16,
    actors: u16,
    tags: u16,
    /// Channels added on first use (`write_grid`, `write_note`), by topic.
    extra: BTreeMap<String, u16>,
    grid_schema: Option<u16>,
    log_schema: Option<u16>,
    scene_schema: u16,
}

/// A highlighted place (a search hit's vehicle or intersection), for
/// [`LogWriter::write_highlight`]: a box in the map frame with its id and annotations.
#[derive(Clone, Debug, PartialEq)]
pub struct HighlightBox {
    pub id: String,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length_m: f64,
    pub width_m: f64,
    /// Shown in Foxglove's entity metadata: what holds there and its score.
    pub metadata: Vec<(String, String)>,
}

/// One float per cell of a grid, for [`LogWriter::write_grid`]: `values` is row-major with
/// row 0 at the origin corner's side and rows running along +y, columns along +x.
#[derive(Clone, Copy, Debug)]
pub struct GridLayer<'a> {
    /// The corner of cell (0, 0), in the SDV (`ego`) frame.
    pub origin: [f64; 2],
    pub cell_m: f64,
    pub columns: u32,
    /// The name of the value field.
    pub field: &'a str,
    pub values: &'a [f32],
}

/// Writes one log, timestep by timestep.
pub struct LogWriter {
    writer: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    tmp_path: PathBuf,
    path: PathBuf,
    ego_from_lidar: Pose3,
    sequence: u32,
    buf: Vec<u8>,
}

fn timestamp(t: Nanos) -> fg::Timestamp {
    fg::Timestamp::new((t / 1_000_000_000) as u32, (t % 1_000_000_000) as u32)
}

fn vector3(v: [f64; 3]) -> fg::Vector3 {
    fg::Vector3 { x: v[0], y: v[1], z: v[2] }
}

fn quaternion(q: [f64; 4]) -> fg::Quaternion {
    fg::Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] }
}

fn add_foxglove_schema<T: foxglove::Encode>(w: &mut mcap::Writer<BufWriter<File>>) -> Result<u16> {
    let schema = T::get_schema().context("foxglove schema missing")?;
    Ok(w.add_schema(&schema.name, &schema.encoding, &schema.data)?)
}

impl LogWriter {
    /// Starts a log at `path`: writes the metadata record and the map attachment up front.
    pub fn create(
        path: &Path,
        meta: &LogMeta,
        map: Option<&HdMap>,
        ego_from_lidar: Pose3,
        options: &WriteOptions,
    ) -> Result<LogWriter> {
        let file_name = path.file_name().context("log path has no file name")?.to_string_lossy();
        let tmp_path = path.with_file_name(format!(".{file_name}.partial"));
        let file =
            File::create(&tmp_path).with_context(|| format!("{}: cannot create", tmp_path.display()))?;
        let compression = match options.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(compression)
            .compression_level(options.zstd_level)
            .chunk_size(Some(options.chunk_size))
            .use_chunks(options.chunked)
            .emit_summary_records(options.summary)
            .emit_summary_offsets(options.summary)
            .emit_statistics(options.summary)
            .emit_chunk_indexes(options.summary)
            .emit_attachment_indexes(options.summary)
            .emit_metadata_indexes(options.summary)
            .emit_message_indexes(options.summary)
            .repeat_channels(options.summary)
            .repeat_schemas(options.summary)
            .profile("")
            .library(concat!("sdvsearch ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, file))?;

        let no_meta = BTreeMap::new();
        let pc = add_foxglove_schema::<fg::PointCloud>(&mut writer)?;
        let tf = add_foxglove_schema::<fg::FrameTransforms>(&mut writer)?;
        let scene = add_foxglove_schema::<fg::SceneUpdate>(&mut writer)?;
        let tags = writer.add_schema(TAGS_SCHEMA_NAME, "jsonschema", TAGS_JSON_SCHEMA.as_bytes())?;
        let channels = Channels {
            lidar: writer.add_channel(pc, LIDAR_TOPIC, "protobuf", &no_meta)?,
            tf: writer.add_channel(tf, TF_TOPIC, "protobuf", &no_meta)?,
            actors: writer.add_channel(scene, ACTORS_TOPIC, "protobuf", &no_meta)?,
            tags: writer.add_channel(tags, TAGS_TOPIC, "json", &no_meta)?,
            extra: BTreeMap::new(),
            grid_schema: None,
            log_schema: None,
            scene_schema: scene,
        };

        writer.write_metadata(&mcap::records::Metadata {
            name: META_NAME.to_string(),
            metadata: meta_record(meta),
        })?;
        if let Some(map) = map {
            writer.attach(&mcap::Attachment {
                log_time: meta.start_time,
                create_time: meta.start_time,
                name: super::map::MAP_ATTACHMENT_NAME.to_string(),
                media_type: super::map::MAP_MEDIA_TYPE.to_string(),
                data: Cow::Owned(map.to_json()),
            })?;
        }
        Ok(LogWriter {
            writer,
            channels,
            tmp_path,
            path: path.to_path_buf(),
            ego_from_lidar,
            sequence: 0,
            buf: Vec::new(),
        })
    }

    fn put(&mut self, channel: u16, time: Nanos) -> Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: time,
            publish_time: time,
        };
        self.sequence += 1;
        self.writer.write_to_known_channel(&header, &self.buf)?;
        Ok(())
    }

    /// `/tf`: map -> ego at the pose's time, and the static ego -> lidar mounting.
    pub fn write_pose(&mut self, pose: &EgoPose) -> Result<()> {
        let ts = Some(timestamp(pose.time));
        let transform = |parent: &str, child: &str, p: &Pose3| fg::FrameTransform {
            timestamp: ts,
            parent_frame_id: parent.to_string(),
            child_frame_id: child.to_string(),
            translation: Some(vector3(p.translation)),
            rotation: Some(quaternion(p.rotation)),
        };
        let msg = fg::FrameTransforms {
            transforms: vec![
                transform(MAP_FRAME, EGO_FRAME, &pose.map_from_ego),
                transform(EGO_FRAME, LIDAR_FRAME, &self.ego_from_lidar),
            ],
        };
        self.buf.clear();
        msg.encode(&mut self.buf)?;
        self.put(self.channels.tf, pose.time)
    }

    /// `/lidar`: one sweep as x, y, z, intensity f32 in the sensor frame.
    pub fn write_sweep(&mut self, sweep: &Sweep) -> Result<()> {
        let field = |name: &str, offset: u32| fg::PackedElementField {
            name: name.to_string(),
            offset,
            r#type: fg::packed_element_field::NumericType::Float32 as i32,
        };
        let mut data = Vec::with_capacity(sweep.points.len() * 16);
        for (i, p) in sweep.points.iter().enumerate() {
            let inten = sweep.intensity.as_ref().map_or(0.0, |v| v.get(i).copied().unwrap_or(0.0));
            for v in [p[0], p[1], p[2], inten] {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let msg = fg::PointCloud {
            timestamp: Some(timestamp(sweep.time)),
            frame_id: LIDAR_FRAME.to_string(),
            pose: Some(fg::Pose {
                position: Some(vector3([0.0; 3])),
                orientation: Some(quaternion([0.0, 0.0, 0.0, 1.0])),
            }),
            point_stride: 16,
            fields: vec![field("x", 0), field("y", 4), field("z", 8), field("intensity", 12)],
            data: data.into(),
        };
        self.buf.clear();
        msg.encode(&mut self.buf)?;
        self.put(self.channels.lidar, sweep.time)
    }

    /// `/ground_truth/actors`: one cube per actor in the map frame, replacing the last frame.
    pub fn write_actors(&mut self, frame: &ActorFrame) -> Result<()> {
        let ts = Some(timestamp(frame.time));
        let entities = frame
            .actors
            .iter()
            .map(|a| {
                let pose = Pose3::from_xyz_yaw(a.x, a.y, a.z, a.yaw);
                let kv = |k: &str, v: String| fg::KeyValuePair { key: k.to_string(), value: v };
                fg::SceneEntity {
                    timestamp: ts,
                    frame_id: MAP_FRAME.to_string(),
                    id: a.track_id.clone(),
                    lifetime: None,
                    frame_locked: false,
                    metadata: vec![
                        kv("class", a.class.as_str().to_string()),
                        kv("velocity_x", format!("{:.4}", a.velocity[0])),
                        kv("velocity_y", format!("{:.4}", a.velocity[1])),
                        kv("is_sdv", a.is_sdv.to_string()),
                    ],
                    cubes: vec![fg::CubePrimitive {
                        pose: Some(fg::Pose {
                            position: Some(vector3(pose.translation)),
                            orientation: Some(quaternion(pose.rotation)),
                        }),
                        size: Some(vector3(a.size)),
                        color: Some(class_color(a.class, a.is_sdv)),
                    }],
                    ..Default::default()
                }
            })
            .collect();
        self.put_scene(self.channels.actors, frame.time, entities)
    }

    /// A `foxglove.SceneUpdate` on `topic` with one translucent box per highlight (in the
    /// map frame), replacing the previous message's.
    pub fn write_highlight(&mut self, topic: &str, time: Nanos, boxes: &[HighlightBox]) -> Result<()> {
        let channel = match self.channels.extra.get(topic) {
            Some(&c) => c,
            None => {
                let c = self.writer.add_channel(
                    self.channels.scene_schema,
                    topic,
                    "protobuf",
                    &BTreeMap::new(),
                )?;
                self.channels.extra.insert(topic.to_string(), c);
                c
            }
        };
        let ts = Some(timestamp(time));
        let entities = boxes
            .iter()
            .map(|b| {
                let pose = Pose3::from_xyz_yaw(b.x, b.y, 0.0, b.yaw);
                fg::SceneEntity {
                    timestamp: ts,
                    frame_id: MAP_FRAME.to_string(),
                    id: b.id.clone(),
                    lifetime: None,
                    frame_locked: false,
                    metadata: b
                        .metadata
                        .iter()
                        .map(|(k, v)| fg::KeyValuePair { key: k.clone(), value: v.clone() })
                        .collect(),
                    cubes: vec![fg::CubePrimitive {
                        pose: Some(fg::Pose {
                            position: Some(vector3(pose.translation)),
                            orientation: Some(quaternion(pose.rotation)),
                        }),
                        size: Some(vector3([b.length_m + 1.0, b.width_m + 1.0, 3.0])),
                        color: Some(fg::Color { r: 0.0, g: 0.67, b: 1.0, a: 0.35 }),
                    }],
                    ..Default::default()
                }
            })
            .collect();
        self.put_scene(channel, time, entities)
    }

    /// A `SceneUpdate` of `entities` that replaces the channel's previous one.
    fn put_scene(&mut self, channel: u16, time: Nanos, entities: Vec<fg::SceneEntity>) -> Result<()> {
        let msg = fg::SceneUpdate {
            deletions: vec![fg::SceneEntityDeletion {
                timestamp: Some(timestamp(time)),
                r#type: fg::scene_entity_deletion::Type::All as i32,
                id: String::new(),
            }],
            entities,
        };
        self.buf.clear();
        msg.encode(&mut self.buf)?;
        self.put(channel, time)
    }

    /// `/ground_truth/tags`: JSON per the schema in [`TAGS_JSON_SCHEMA`].
    pub fn write_tags(&mut self, tags: &TagFrame) -> Result<()> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, tags)?;
        self.put(self.channels.tags, tags.timestamp_ns)
    }

    /// The channel of an extra topic, added (with its schema) on first use.
    fn extra_channel(&mut self, topic: &str, grid: bool) -> Result<u16> {
        if let Some(&c) = self.channels.extra.get(topic) {
            return Ok(c);
        }
        let schema = match (grid, self.channels.grid_schema, self.channels.log_schema) {
            (true, Some(s), _) | (false, _, Some(s)) => s,
            (true, None, _) => {
                let s = add_foxglove_schema::<fg::Grid>(&mut self.writer)?;
                self.channels.grid_schema = Some(s);
                s
            }
            (false, _, None) => {
                let s = add_foxglove_schema::<fg::Log>(&mut self.writer)?;
                self.channels.log_schema = Some(s);
                s
            }
        };
        let c = self.writer.add_channel(schema, topic, "protobuf", &BTreeMap::new())?;
        self.channels.extra.insert(topic.to_string(), c);
        Ok(c)
    }

    /// A `foxglove.Grid` of one float field per cell, in the SDV frame (`ego`), on `topic`.
    pub fn write_grid(&mut self, topic: &str, time: Nanos, layer: &GridLayer) -> Result<()> {
        let channel = self.extra_channel(topic, true)?;
        let mut data = Vec::with_capacity(layer.values.len() * 4);
        for v in layer.values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let msg = fg::Grid {
            timestamp: Some(timestamp(time)),
            frame_id: EGO_FRAME.to_string(),
            pose: Some(fg::Pose {
                position: Some(vector3([layer.origin[0], layer.origin[1], 0.05])),
                orientation: Some(quaternion([0.0, 0.0, 0.0, 1.0])),
            }),
            column_count: layer.columns,
            cell_size: Some(fg::Vector2 { x: layer.cell_m, y: layer.cell_m }),
            row_stride: layer.columns * 4,
            cell_stride: 4,
            fields: vec![fg::PackedElementField {
                name: layer.field.to_string(),
                offset: 0,
                r#type: fg::packed_element_field::NumericType::Float32 as i32,
            }],
            data: data.into(),
        };
        self.buf.clear();
        msg.encode(&mut self.buf)?;
        self.put(channel, time)
    }

    /// A `foxglove.Log` message (an annotation shown in Foxglove's Log panel) on `topic`.
    pub fn write_note(&mut self, topic: &str, time: Nanos, text: &str) -> Result<()> {
        let channel = self.extra_channel(topic, false)?;
        let msg = fg::Log {
            timestamp: Some(timestamp(time)),
            level: fg::log::Level::Info as i32,
            message: text.to_string(),
            name: "sdvsearch".to_string(),
            file: String::new(),
            line: 0,
        };
        self.buf.clear();
        msg.encode(&mut self.buf)?;
        self.put(channel, time)
    }

    /// Writes the summary and moves the file into place. Returns the file size in bytes.
    pub fn finish(mut self) -> Result<u64> {
        self.writer.finish()?;
        let file = self.writer.into_inner().into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        let size = file.metadata()?.len();
        drop(file);
        std::fs::rename(&self.tmp_path, &self.path)
            .with_context(|| format!("{}: cannot move into place", self.path.display()))?;
        Ok(size)
    }
}

fn class_color(class: ActorClass, is_sdv: bool) -> fg::Color {
    let (r, g, b) = match (class, is_sdv) {
        (_, true) => (0.1, 0.9, 0.3),
        (ActorClass::Vehicle, _) => (0.2, 0.5, 1.0),
        (ActorClass::Pedestrian, _) => (1.0, 0.6, 0.1),
        (ActorClass::Cyclist, _) => (0.9, 0.2, 0.8),
    };
    fg::Color { r, g, b, a: 0.6 }
}

fn meta_record(meta: &LogMeta) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("log_id".into(), meta.log_id.clone());
    m.insert("simulator".into(), meta.simulator.clone());
    m.insert("simulator_version".into(), meta.simulator_version.clone());
    m.insert("network".into(), meta.network.clone());
    m.insert("seed".into(), meta.seed.to_string());
    m.insert("split".into(), meta.split.clone());
    m.insert("start_time".into(), meta.start_time.to_string());
    m.insert("duration".into(), meta.duration.to_string());
    m.insert("format_version".into(), super::schema::LOG_FORMAT_VERSION.to_string());
    m
}

/// Parses the metadata record written by [`meta_record`]; unknown keys are ignored and
/// missing ones left at their defaults, since logs from other writers carry less.
pub(crate) fn parse_meta_record(m: &BTreeMap<String, String>) -> LogMeta {
    let s = |k: &str| m.get(k).cloned().unwrap_or_default();
    let n = |k: &str| m.get(k).and_then(|v| v.parse().ok()).unwrap_or(0);
    LogMeta {
        log_id: s("log_id"),
        simulator: s("simulator"),
        simulator_version: s("simulator_version"),
        network: s("network"),
        seed: n("seed"),
        split: s("split"),
        start_time: n("start_time"),
        duration: n("duration"),
    }
}

/// Writes a whole in-memory log.
pub fn write_log(path: &Path, log: &super::Log, options: &WriteOptions) -> Result<u64> {
    let mut w = LogWriter::create(path, &log.meta, log.map.as_ref(), log.ego_from_lidar, options)?;
    // Interleave by time so chunks are time-ordered.
    let mut events: Vec<(Nanos, u8, usize)> = Vec::new();
    events.extend(log.ego_poses.iter().enumerate().map(|(i, p)| (p.time, 0, i)));
    events.extend(log.sweeps.iter().enumerate().map(|(i, s)| (s.time, 1, i)));
    events.extend(log.actors.iter().enumerate().map(|(i, a)| (a.time, 2, i)));
    events.extend(log.tags.iter().enumerate().map(|(i, t)| (t.timestamp_ns, 3, i)));
    events.sort();
    for (_, kind, i) in events {
        match kind {
            0 => w.write_pose(&log.ego_poses[i])?,
            1 => w.write_sweep(&log.sweeps[i])?,
            2 => w.write_actors(&log.actors[i])?,
            _ => w.write_tags(&log.tags[i])?,
        }
    }
    w.finish()
}
