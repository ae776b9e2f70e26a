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
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;

use foxglove::messages as fg;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use prost::Message as _;

use super::pointcloud2::{decode_foxglove_pointcloud_within, decode_pointcloud2_within, FramedSweep};
pub use super::poses::FrameOptions;
use super::ros2::{decode_odometry, decode_tf_message, StampedTransform};
use super::schema::*;
use super::tf::FrameTree;
use super::{ActorClass, ActorFrame, ActorState, HdMap, Log, Nanos, TagFrame};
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
    /// How far the log may expand in memory against its file size.
    pub expansion: ExpansionLimits,
    /// Which frames are the map, the SDV and the LiDAR ([`super::poses`]).
    pub frames: FrameOptions,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            lidar: true,
            lidar_topic: None,
            record_length_limit: DEFAULT_RECORD_LENGTH_LIMIT,
            lidar_windows: None,
            expansion: ExpansionLimits::default(),
            frames: FrameOptions::default(),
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
    /// The map, SDV and LiDAR frames the poses were resolved in, where found.
    pub frames: (Option<String>, Option<String>, Option<String>),
    /// Sweeps left out: their frame has no transform to the LiDAR's at their time.
    pub dropped_sweeps: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    FoxglovePointCloud,
    Ros2PointCloud2,
    FrameTransforms,
    Ros2Tf,
    Ros2Odometry,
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
    /// Every transform met (`/tf`, `/tf_static`, FrameTransforms).
    tree: FrameTree,
    /// Odometry poses, which join the tree where no transform gives their frame a pose.
    odometry: Vec<StampedTransform>,
    odometry_children: std::collections::BTreeSet<String>,
    /// Point clouds met in the last record, to decode (`read_log_detailed` takes them).
    clouds: Vec<Cloud>,
    /// Point clouds met so far: the next one's index in file order.
    cloud_count: usize,
    /// The bytes of point-cloud messages copied out of their chunks may still take.
    cloud_bytes: Budget,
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
    /// Decodes the cloud, spending its decoded size from `budget` first.
    fn decode(&self, budget: &Budget) -> Result<FramedSweep, String> {
        let room = |bytes: u64| {
            if budget.spend(bytes) {
                Ok(())
            } else {
                Err(format!(
                    "the point clouds decode to more than {} bytes, over {}x the file's size (do the clouds \
                     declare more points than a sensor records?); set {EXPANSION_ENV}=N to allow N times more",
                    budget.total, budget.factor
                ))
            }
        };
        let sweep = if self.ros2 {
            decode_pointcloud2_within(&self.data, self.log_time, &room)
        } else {
            decode_foxglove_pointcloud_within(&self.data, self.log_time, &room)
        };
        sweep.map_err(|e| format!("{}: {e}", self.context))
    }
}

/// A decoded point cloud: its index, the reader's position after its record, the sweep.
type Decoded = (usize, u64, Result<FramedSweep, String>);

/// What one log may expand to in memory, against the file's size, so that a small hostile
/// file (chunks of compressed zeros, point clouds that declare more points than they carry)
/// is refused before it makes the reader allocate gigabytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpansionLimits {
    /// Decompressed chunk bytes per compressed byte, at most, for chunks over
    /// [`SMALL_CHUNK`]. Real sensor data compresses 1.5-10:1; compressed zeros, 1000s:1.
    pub chunk_ratio: u64,
    /// Point-cloud bytes (the messages copied out of their chunks, and the decoded sweeps,
    /// each counted on its own) per byte of the file, at most, plus [`EXPANSION_FLOOR`].
    pub cloud_factor: u64,
}

/// A chunk of at most this many bytes uncompressed passes any ratio check.
pub const SMALL_CHUNK: u64 = 1 << 20;
/// Every log may decode this many point-cloud bytes whatever its size.
pub const EXPANSION_FLOOR: u64 = 64 << 20;
/// The environment variable that scales [`ExpansionLimits`] for data that compresses
/// unusually well (`SDVSEARCH_EXPANSION=4` allows four times the defaults).
pub const EXPANSION_ENV: &str = "SDVSEARCH_EXPANSION";

impl Default for ExpansionLimits {
    fn default() -> Self {
        let scale = std::env::var(EXPANSION_ENV).ok().and_then(|v| v.parse::<u64>().ok()).unwrap_or(1).max(1);
        ExpansionLimits { chunk_ratio: 100 * scale, cloud_factor: 8 * scale }
    }
}

impl ExpansionLimits {
    fn cloud_budget(&self, file_size: u64) -> u64 {
        file_size.saturating_mul(self.cloud_factor).saturating_add(EXPANSION_FLOOR)
    }

    /// The decompressed bytes a file of `file_size` bytes may declare in all (also what
    /// `import::feather` allows a feather file's compressed buffers).
    pub fn chunk_budget(&self, file_size: u64) -> u64 {
        file_size.saturating_mul(self.chunk_ratio).saturating_add(EXPANSION_FLOOR)
    }
}

/// A count of bytes that may still be spent, shared by the decoding threads.
struct Budget {
    left: AtomicU64,
    total: u64,
    /// Bytes per byte of the file, as set in [`ExpansionLimits`] (for messages).
    factor: u64,
}

impl Budget {
    fn new(total: u64, factor: u64) -> Budget {
        Budget { left: AtomicU64::new(total), total, factor }
    }

    /// Spends `n` bytes; `false` (and nothing spent) when fewer are left.
    fn spend(&self, n: u64) -> bool {
        self.left.fetch_update(Ordering::AcqRel, Ordering::Acquire, |left| left.checked_sub(n)).is_ok()
    }
}

/// Point-cloud bytes copied out and waiting for (or in) decoding, at most.
const MAX_CLOUD_BYTES_IN_FLIGHT: usize = 128 << 20;

/// Reads a whole log. See the module docs for what it accepts.
pub fn read_log(path: &Path, options: &ReadOptions) -> Result<Log, LogError> {
    read_log_detailed(path, options).map(|r| r.log)
}

/// Opens a log for reading: only a regular file (opening a FIFO or a device would block
/// or read without end).
fn open_regular(path: &Path) -> Result<(File, u64), String> {
    let meta = std::fs::metadata(path).map_err(|e| format!("cannot open: {e}"))?;
    if !meta.is_file() {
        return Err(format!("not a regular file ({}): logs are read only from files", file_kind(&meta)));
    }
    let file = File::open(path).map_err(|e| format!("cannot open: {e}"))?;
    Ok((file, meta.len()))
}

/// What kind of file system entry `meta` describes, in words.
pub fn file_kind(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_block_device() || t.is_char_device() {
        "a device"
    } else {
        "not a file"
    }
}

/// Reads a whole log and reports per-topic figures.
pub fn read_log_detailed(path: &Path, options: &ReadOptions) -> Result<ReadLog, LogError> {
    let err = |offset: Option<u64>, what: String| LogError { path: path.to_path_buf(), offset, what };
    let (mut file, file_size) = open_regular(path).map_err(|what| err(None, what))?;

    // Chunks come out whole (compressed) so that their declared sizes are checked before
    // anything is decompressed; see `Chunks`.
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(options.record_length_limit)
            .with_emit_chunks(true),
    );
    let mut state = State {
        options,
        schemas: HashMap::new(),
        channels: BTreeMap::new(),
        lidar_channel: None,
        log: Log::default(),
        saw_meta: false,
        tree: FrameTree::default(),
        odometry: Vec::new(),
        odometry_children: Default::default(),
        clouds: Vec::new(),
        cloud_count: 0,
        cloud_bytes: Budget::new(options.expansion.cloud_budget(file_size), options.expansion.cloud_factor),
    };
    let mut chunks = Chunks {
        limit: options.record_length_limit as u64,
        ratio: options.expansion.chunk_ratio,
        budget: Budget::new(options.expansion.chunk_budget(file_size), options.expansion.chunk_ratio),
        buf: Vec::new(),
        zstd: None,
    };
    let decoded_bytes =
        Budget::new(options.expansion.cloud_budget(file_size), options.expansion.cloud_factor);
    let (tx, rx) = mpsc::channel::<Decoded>();
    let in_flight = AtomicUsize::new(0);
    let in_flight_bytes = AtomicUsize::new(0);
    // Set by a cloud that failed to decode: nothing later in the file can be reported
    // first, so the reader stops.
    let failed = AtomicBool::new(false);
    let read = rayon::scope(|scope| -> Result<(), LogError> {
        let mut fed: u64 = 0;
        // Hands the clouds the last record held to the decoding threads.
        let dispatch = |state: &mut State<'_>, at: u64| {
            for cloud in state.clouds.drain(..) {
                let (failed, decoded_bytes) = (&failed, &decoded_bytes);
                let decode = move |cloud: Cloud, tx: &mpsc::Sender<Decoded>| {
                    let sweep = cloud.decode(decoded_bytes);
                    if sweep.is_err() {
                        failed.store(true, Ordering::Release);
                    }
                    let _ = tx.send((cloud.index, at, sweep));
                };
                let bytes = cloud.data.len();
                if in_flight.load(Ordering::Acquire) >= MAX_CLOUDS_IN_FLIGHT
                    || in_flight_bytes.load(Ordering::Acquire) + bytes > MAX_CLOUD_BYTES_IN_FLIGHT
                {
                    // Decoding is behind: this one here, rather than a further copy.
                    decode(cloud, &tx);
                    continue;
                }
                in_flight.fetch_add(1, Ordering::AcqRel);
                in_flight_bytes.fetch_add(bytes, Ordering::AcqRel);
                let (tx, in_flight, in_flight_bytes) = (tx.clone(), &in_flight, &in_flight_bytes);
                scope.spawn(move |_| {
                    decode(cloud, &tx);
                    in_flight.fetch_sub(1, Ordering::AcqRel);
                    in_flight_bytes.fetch_sub(bytes, Ordering::AcqRel);
                });
            }
        };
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
                    if let Record::Chunk { header, data } = record {
                        let records = chunks.open(&header, &data).map_err(|what| err(Some(fed), what))?;
                        for inner in ChunkRecords::new(records) {
                            let (opcode, body) = inner.map_err(|what| err(Some(fed), what))?;
                            let record = mcap::parse_record(opcode, body).map_err(|e| {
                                err(Some(fed), format!("bad record (opcode {opcode:#04x}) in a chunk: {e}"))
                            })?;
                            state.handle(record).map_err(|what| err(Some(fed), what))?;
                            dispatch(&mut state, fed);
                        }
                    } else {
                        state.handle(record).map_err(|what| err(Some(fed), what))?;
                        dispatch(&mut state, fed);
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
    let clouds = decoded.into_iter().filter_map(|(_, _, r)| r.ok()).collect();
    let mut read = state.finish(clouds).map_err(|what| err(None, what))?;
    read.file_size = file_size;
    if read.log.meta.log_id.is_empty() {
        // Logs from other writers carry no id: name them after the file.
        read.log.meta.log_id = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    }
    Ok(read)
}

/// Decompresses chunks after checking what they declare: the uncompressed size against
/// the record length limit, the compression ratio, and the bytes decompressed so far
/// against the file's budget. Each check runs before any byte is decompressed.
struct Chunks {
    limit: u64,
    ratio: u64,
    budget: Budget,
    /// The last chunk's records, decompressed (reused between chunks).
    buf: Vec<u8>,
    /// The zstd context, made at the first zstd chunk and reused for the others.
    zstd: Option<zstd::bulk::Decompressor<'static>>,
}

impl Chunks {
    fn open<'a>(
        &'a mut self,
        header: &mcap::records::ChunkHeader,
        data: &'a [u8],
    ) -> Result<&'a [u8], String> {
        let size = header.uncompressed_size;
        let packed = data.len() as u64;
        if size > self.limit {
            return Err(format!(
                "a chunk declares {size} bytes uncompressed, over the limit of {} bytes per chunk",
                self.limit
            ));
        }
        if size > SMALL_CHUNK && size > packed.saturating_mul(self.ratio) {
            return Err(format!(
                "a chunk declares {size} bytes uncompressed from {packed} compressed, a ratio over {}:1 that \
                 real sensor data does not reach (a decompression bomb?); set {EXPANSION_ENV}=N to allow N \
                 times more",
                self.ratio
            ));
        }
        if !self.budget.spend(size) {
            return Err(format!(
                "the chunks so far decompress to more than {} bytes, over {}x the file's size; set \
                 {EXPANSION_ENV}=N to allow N times more",
                self.budget.total, self.budget.factor
            ));
        }
        let size = size as usize;
        let records: &[u8] = match header.compression.as_str() {
            "" => data,
            "zstd" => {
                self.buf.clear();
                self.buf.reserve(size);
                let d = match &mut self.zstd {
                    Some(d) => d,
                    None => {
                        self.zstd.insert(zstd::bulk::Decompressor::new().map_err(|e| format!("zstd: {e}"))?)
                    }
                };
                d.decompress_to_buffer(data, &mut self.buf).map_err(|e| {
                    format!("a zstd chunk does not decompress to its declared {size} bytes: {e}")
                })?;
                &self.buf
            }
            "lz4" => {
                self.buf.clear();
                self.buf.reserve(size);
                let decoder = lz4::Decoder::new(data).map_err(|e| format!("an lz4 chunk: {e}"))?;
                decoder
                    .take(size as u64 + 1)
                    .read_to_end(&mut self.buf)
                    .map_err(|e| format!("an lz4 chunk does not decompress: {e}"))?;
                &self.buf
            }
            other => {
                return Err(format!("a chunk is compressed with `{other}`, which sdvsearch does not read"))
            }
        };
        if records.len() != size {
            return Err(format!(
                "a chunk declares {size} bytes uncompressed but holds {} (corrupt chunk)",
                records.len()
            ));
        }
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(records);
            if crc != header.uncompressed_crc {
                return Err(format!(
                    "corrupt MCAP: chunk CRC mismatch (saved {:#010x}, computed {crc:#010x})",
                    header.uncompressed_crc
                ));
            }
        }
        Ok(records)
    }
}

/// The records of a decompressed chunk: opcode, then a little-endian u64 length, then the
/// body.
struct ChunkRecords<'a> {
    rest: &'a [u8],
}

impl<'a> ChunkRecords<'a> {
    fn new(records: &'a [u8]) -> Self {
        ChunkRecords { rest: records }
    }
}

impl<'a> Iterator for ChunkRecords<'a> {
    type Item = Result<(u8, &'a [u8]), String>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.rest.is_empty() {
            return None;
        }
        let Some((head, body)) = self.rest.split_at_checked(9) else {
            self.rest = &[];
            return Some(Err("corrupt chunk: it ends inside a record header".to_string()));
        };
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        match usize::try_from(len).ok().and_then(|len| body.split_at_checked(len)) {
            Some((record, rest)) => {
                self.rest = rest;
                Some(Ok((opcode, record)))
            }
            None => {
                self.rest = &[];
                Some(Err(format!(
                    "corrupt chunk: a record (opcode {opcode:#04x}) declares {len} bytes, {} are left",
                    body.len()
                )))
            }
        }
    }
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

/// Whether transforms on this topic hold at every time (ROS's `/tf_static`).
fn is_static_topic(topic: &str) -> bool {
    topic == "/tf_static" || topic.ends_with("/tf_static")
}

fn kind_of(schema_name: &str, schema_encoding: &str, message_encoding: &str) -> Kind {
    match (schema_name, message_encoding) {
        ("foxglove.PointCloud", "protobuf") => Kind::FoxglovePointCloud,
        ("sensor_msgs/msg/PointCloud2", "cdr") => Kind::Ros2PointCloud2,
        ("foxglove.FrameTransforms", "protobuf") => Kind::FrameTransforms,
        ("tf2_msgs/msg/TFMessage", "cdr") => Kind::Ros2Tf,
        ("nav_msgs/msg/Odometry", "cdr") => Kind::Ros2Odometry,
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
                if !self.cloud_bytes.spend(data.len() as u64) {
                    return Err(format!(
                        "the point-cloud messages hold more than {} bytes, over {}x the file's size (chunks \
                         that expand this much are not sensor data); set {EXPANSION_ENV}=N to allow N times more",
                        self.cloud_bytes.total, self.cloud_bytes.factor
                    ));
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
                let is_static = is_static_topic(&self.channels[&id].topic);
                for t in msg.transforms {
                    let edge = StampedTransform {
                        time: nanos(t.timestamp, log_time),
                        parent_from_child: pose_of(t.translation, t.rotation),
                        parent: t.parent_frame_id,
                        child: t.child_frame_id,
                    };
                    self.tree.insert(edge, is_static);
                }
            }
            Kind::Ros2Tf => {
                let is_static = is_static_topic(&self.channels[&id].topic);
                for edge in decode_tf_message(data, log_time).map_err(|e| format!("bad TFMessage: {e}"))? {
                    self.tree.insert(edge, is_static);
                }
            }
            Kind::Ros2Odometry => {
                self.odometry
                    .push(decode_odometry(data, log_time).map_err(|e| format!("bad Odometry: {e}"))?);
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

    fn finish(mut self, clouds: Vec<FramedSweep>) -> Result<ReadLog, String> {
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
        // Odometry gives a frame its pose only where no transform does.
        for edge in std::mem::take(&mut self.odometry) {
            if !self.tree.has_parent(&edge.child) || self.odometry_children.contains(&edge.child) {
                self.odometry_children.insert(edge.child.clone());
                self.tree.insert(edge, false);
            }
        }
        self.tree.finish();
        let has = self.sources();
        let resolved = super::poses::resolve(&self.tree, clouds, &self.options.frames, &has);
        let log = &mut self.log;
        log.sweeps = resolved.sweeps;
        log.sweeps.sort_by_key(|s| s.time);
        log.ego_poses = resolved.ego_poses;
        log.ego_from_lidar = resolved.ego_from_lidar;
        log.pose_note = resolved.note;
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
        Ok(ReadLog {
            log: self.log,
            topics,
            file_size: 0,
            lidar_topic,
            frames: resolved.frames,
            dropped_sweeps: resolved.dropped_sweeps,
        })
    }

    /// What the log holds that poses come from, for messages: "has /points (PointCloud2)
    /// and /tf, /tf_static".
    fn sources(&self) -> String {
        let short = |schema: &str| schema.rsplit(['/', '.']).next().unwrap_or(schema).to_string();
        let lidar = self
            .lidar_channel
            .map(|id| &self.channels[&id])
            .map(|c| format!("{} ({})", c.topic, short(&c.stats.schema)));
        let poses: Vec<&str> = self
            .channels
            .values()
            .filter(|c| {
                matches!(c.kind, Kind::FrameTransforms | Kind::Ros2Tf | Kind::Ros2Odometry)
                    && c.stats.messages > 0
            })
            .map(|c| c.topic.as_str())
            .collect();
        let poses = (!poses.is_empty()).then(|| poses.join(", "));
        match (lidar, poses) {
            (Some(l), Some(p)) => format!("has {l} and {p}"),
            (Some(l), None) => format!("has {l}"),
            (None, Some(p)) => format!("has {p}"),
            (None, None) => "has no point clouds or transforms".to_string(),
        }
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
