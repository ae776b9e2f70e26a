//! Frames files: a rasterized training set on disk (`sdvsearch rasterize`), so that a
//! fleet is rasterized once and trained on many times, and so that its logs need not stay
//! on disk. A paper-preset frame takes about 90 kB here against about 100 MB for the log
//! of 47 frames it came from.
//!
//! The layout, all integers little-endian:
//!
//! ```text
//! magic        b"sdvsearch-frames\n"
//! header       u32 length, JSON (`FramesHeader`), u32 CRC-32 of the JSON
//! frame *      u32 length, record, u32 CRC-32 of the record
//! end          u32 0xFFFF_FFFF, u64 number of frames, u32 CRC-32 of that u64
//! record       u32 log (index into the header's logs), u64 time (ns), u32 positives,
//!              3 x plane (LiDAR bits, map bytes, mask bits),
//!              u32 n, n x (u32 index, f32 value) (the non-zero targets)
//! plane        u32 unpacked length, u32 packed length, the zstd bytes
//! ```
//!
//! A file is written under a hidden `.partial` name and renamed when complete, so a killed
//! job never leaves a file that looks whole; a truncated or damaged one is refused with
//! its path and the byte offset of the first bad record.
//!
//! IO: reads and writes frames files.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::dataset::{Packed, Sample};
use super::Dataset;
use crate::cursor::Cursor;
use crate::labels::Attribute;
use crate::raster::RasterConfig;

const MAGIC: &[u8] = b"sdvsearch-frames\n";
const END: u32 = u32::MAX;
/// The largest record accepted: a paper-preset frame is under 1 MB even uncompressed.
const MAX_RECORD: u32 = 64 << 20;
/// 2: the raster settings choose history sweeps by time (`sweep_spacing_ns`).
pub const FORMAT_VERSION: u32 = 2;
pub const EXTENSION: &str = "frames";

/// What a frames file says about its frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FramesHeader {
    pub format: u32,
    /// The raster preset's name, for messages.
    pub preset: String,
    pub raster: RasterConfig,
    /// Every `frame_stride`-th usable frame of each log was kept.
    pub frame_stride: usize,
    /// Targets from the actors with at least this many LiDAR returns on them.
    pub min_lidar_points: usize,
    /// The attribute catalogue the targets, masks and positives are laid out by.
    pub attributes: Vec<String>,
    /// The logs rasterized, by path as given.
    pub logs: Vec<String>,
    /// The logs that could not be used, with why.
    pub skipped: Vec<(String, String)>,
    /// The sensor noise the sweeps were perturbed with, if any.
    #[serde(default)]
    pub sensor_noise: Option<crate::raster::SensorNoise>,
}

impl FramesHeader {
    pub fn new(preset: &str, data: &Dataset, frame_stride: usize, min_lidar_points: usize) -> FramesHeader {
        FramesHeader {
            format: FORMAT_VERSION,
            preset: preset.to_string(),
            raster: data.raster.clone(),
            frame_stride,
            min_lidar_points,
            attributes: catalogue(),
            logs: data.logs.iter().map(|p| p.display().to_string()).collect(),
            skipped: data.skipped.iter().map(|(p, why)| (p.display().to_string(), why.clone())).collect(),
            sensor_noise: None,
        }
    }
}

fn catalogue() -> Vec<String> {
    Attribute::ALL.iter().map(|a| a.name().to_string()).collect()
}

/// The hidden name a file is written under until it is complete.
fn partial_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.partial"))
}

/// Writes `data` to `path` (through a hidden `.partial` file, renamed at the end). Returns
/// the file's size in bytes.
pub fn save(data: &Dataset, header: &FramesHeader, path: &Path) -> Result<u64> {
    let tmp = partial_path(path);
    let write = || -> std::io::Result<u64> {
        let mut w = BufWriter::new(File::create(&tmp)?);
        w.write_all(MAGIC)?;
        let json = serde_json::to_vec(header)?;
        put_checked(&mut w, &json)?;
        let mut record = Vec::new();
        for s in &data.samples {
            record.clear();
            encode(s, &mut record);
            put_checked(&mut w, &record)?;
        }
        w.write_all(&END.to_le_bytes())?;
        let count = (data.samples.len() as u64).to_le_bytes();
        w.write_all(&count)?;
        w.write_all(&crc32fast::hash(&count).to_le_bytes())?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        Ok(f.metadata()?.len())
    };
    let bytes = write().with_context(|| format!("{}: cannot write", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("{}: cannot rename to {}", tmp.display(), path.display()))?;
    Ok(bytes)
}

/// A length, the bytes and their CRC-32.
fn put_checked(w: &mut impl Write, bytes: &[u8]) -> std::io::Result<()> {
    let len = u32::try_from(bytes.len()).map_err(|_| std::io::Error::other("a record over 4 GB"))?;
    w.write_all(&len.to_le_bytes())?;
    w.write_all(bytes)?;
    w.write_all(&crc32fast::hash(bytes).to_le_bytes())
}

fn encode(s: &Sample, out: &mut Vec<u8>) {
    out.extend((s.log as u32).to_le_bytes());
    out.extend(s.time.to_le_bytes());
    out.extend(s.positives.to_le_bytes());
    for p in [&s.lidar, &s.map, &s.mask] {
        out.extend((p.len as u32).to_le_bytes());
        out.extend((p.bytes.len() as u32).to_le_bytes());
        out.extend(&p.bytes);
    }
    out.extend((s.targets.len() as u32).to_le_bytes());
    for &(i, v) in &s.targets {
        out.extend(i.to_le_bytes());
        out.extend(v.to_le_bytes());
    }
}

fn plane(f: &mut Cursor) -> Result<Packed, String> {
    let len = f.u32()? as usize;
    let packed = f.u32()? as usize;
    Ok(Packed { len, bytes: f.take(packed)?.to_vec() })
}

fn decode(bytes: &[u8], logs: usize) -> Result<Sample, String> {
    let mut f = Cursor::new(bytes);
    let log = f.u32()? as usize;
    if log >= logs {
        return Err(format!("log {log} of a file of {logs} logs"));
    }
    let time = f.u64()?;
    let positives = f.u32()?;
    let (lidar, map, mask) = (plane(&mut f)?, plane(&mut f)?, plane(&mut f)?);
    let n = f.u32()? as usize;
    let raw = f.take(n.checked_mul(8).ok_or("too many targets")?)?;
    let targets = raw
        .chunks_exact(8)
        .map(|c| {
            let (i, v) = c.split_at(4);
            (
                u32::from_le_bytes(i.try_into().expect("4 bytes")),
                f32::from_le_bytes(v.try_into().expect("4 bytes")),
            )
        })
        .collect();
    if !f.done() {
        return Err(format!("{} bytes past the end of the frame", bytes.len() - f.at));
    }
    Ok(Sample { log, time, lidar, map, targets, mask, positives })
}

/// Reads exactly `buf.len()` bytes at `*offset`, advancing it; a short file is an error
/// that names what was being read.
fn read_at(r: &mut impl Read, buf: &mut [u8], offset: &mut u64, what: &str) -> Result<()> {
    r.read_exact(buf).map_err(|e| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            anyhow::anyhow!("truncated at byte {offset}: the file ends inside {what}")
        } else {
            anyhow::anyhow!("byte {offset}: {e}")
        }
    })?;
    *offset += buf.len() as u64;
    Ok(())
}

fn read_u32(r: &mut impl Read, offset: &mut u64, what: &str) -> Result<u32> {
    let mut b = [0u8; 4];
    read_at(r, &mut b, offset, what)?;
    Ok(u32::from_le_bytes(b))
}

/// A length-prefixed, checksummed record (`put_checked`) starting at `*offset`, whose
/// length was already read as `len`.
fn read_checked(r: &mut impl Read, len: u32, buf: &mut Vec<u8>, offset: &mut u64, what: &str) -> Result<()> {
    let start = *offset - 4;
    if len > MAX_RECORD {
        bail!("byte {start}: {what} claims {len} bytes (the file is damaged or not a frames file)");
    }
    buf.resize(len as usize, 0);
    read_at(r, buf, offset, what)?;
    let crc = read_u32(r, offset, what)?;
    if crc32fast::hash(buf) != crc {
        bail!("byte {start}: {what} fails its checksum (the file is damaged)");
    }
    Ok(())
}

/// Reads only the header of a frames file.
pub fn read_header(path: &Path) -> Result<FramesHeader> {
    let f = File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut r = BufReader::new(f);
    header(&mut r, &mut 0).with_context(|| path.display().to_string())
}

fn header(r: &mut impl Read, offset: &mut u64) -> Result<FramesHeader> {
    let mut magic = Vec::with_capacity(MAGIC.len());
    r.take(MAGIC.len() as u64).read_to_end(&mut magic)?;
    if !MAGIC.starts_with(&magic) {
        bail!("not a frames file (it does not start with `sdvsearch-frames`)");
    }
    if magic.len() < MAGIC.len() {
        bail!("truncated at byte {}: the file ends inside the magic", magic.len());
    }
    *offset += magic.len() as u64;
    let len = read_u32(r, offset, "the header")?;
    let mut json = Vec::new();
    read_checked(r, len, &mut json, offset, "the header")?;
    let value: serde_json::Value = serde_json::from_slice(&json).context("the header")?;
    let format = value.get("format").and_then(serde_json::Value::as_u64);
    if format != Some(u64::from(FORMAT_VERSION)) {
        bail!("frames format {format:?}; this sdvsearch reads format {FORMAT_VERSION} (rasterize the logs again)");
    }
    let header: FramesHeader = serde_json::from_value(value).context("the header")?;
    if header.attributes != catalogue() {
        bail!(
            "rasterized with another attribute catalogue ({}); rasterize the logs again",
            header.attributes.join(", ")
        );
    }
    Ok(header)
}

/// Reads a frames file into a [`Dataset`]. `on_frame` is called after each frame.
pub fn load(path: &Path, on_frame: &mut dyn FnMut()) -> Result<(Dataset, FramesHeader)> {
    let f = File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut r = BufReader::with_capacity(1 << 20, f);
    let mut offset = 0u64;
    let mut read = || -> Result<(Dataset, FramesHeader)> {
        let header = header(&mut r, &mut offset)?;
        let mut samples = Vec::new();
        let mut buf = Vec::new();
        loop {
            let start = offset;
            let len = read_u32(&mut r, &mut offset, "a frame")?;
            if len == END {
                let mut count = [0u8; 8];
                read_at(&mut r, &mut count, &mut offset, "the end marker")?;
                let crc = read_u32(&mut r, &mut offset, "the end marker")?;
                let n = u64::from_le_bytes(count);
                if crc32fast::hash(&count) != crc || n != samples.len() as u64 {
                    bail!("byte {start}: the end marker counts {n} frames, the file holds {}", samples.len());
                }
                let mut rest = [0u8; 1];
                if r.read(&mut rest)? != 0 {
                    bail!("byte {offset}: data after the end marker");
                }
                break;
            }
            let what = format!("frame {}", samples.len());
            read_checked(&mut r, len, &mut buf, &mut offset, &what)?;
            let s =
                decode(&buf, header.logs.len()).map_err(|e| anyhow::anyhow!("byte {start}: {what}: {e}"))?;
            samples.push(s);
            on_frame();
        }
        let data = Dataset {
            raster: header.raster.clone(),
            logs: header.logs.iter().map(PathBuf::from).collect(),
            samples,
            skipped: header.skipped.iter().map(|(p, why)| (PathBuf::from(p), why.clone())).collect(),
        };
        Ok((data, header))
    };
    read().with_context(|| path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(log: usize, seed: u8) -> Sample {
        let plane =
            |n: usize| Packed::pack(&(0..n).map(|i| if i % 97 == 0 { seed } else { 0 }).collect::<Vec<u8>>());
        Sample {
            log,
            time: 1_000_000_000 + u64::from(seed),
            lidar: plane(3000),
            map: plane(9000),
            targets: vec![(3, 0.5), (700, -1.25)],
            mask: plane(500),
            positives: 0b1011,
        }
    }

    fn dataset() -> Dataset {
        Dataset {
            raster: RasterConfig::small(),
            logs: vec!["a.mcap".into(), "b.mcap".into()],
            samples: vec![sample(0, 1), sample(1, 2), sample(1, 3)],
            skipped: vec![("c.mcap".into(), "no map".into())],
        }
    }

    #[test]
    fn a_saved_set_loads_back_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.frames");
        let data = dataset();
        let header = FramesHeader::new("small", &data, 5, 3);
        save(&data, &header, &path).unwrap();
        assert!(!partial_path(&path).exists());
        let mut n = 0;
        let (back, h) = load(&path, &mut || n += 1).unwrap();
        assert_eq!((n, h), (3, header));
        assert_eq!(back.samples, data.samples);
        assert_eq!(back.logs, data.logs);
        assert_eq!(back.skipped, data.skipped);
    }

    #[test]
    fn damaged_and_truncated_files_are_refused_with_the_offset() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.frames");
        let data = dataset();
        save(&data, &FramesHeader::new("small", &data, 5, 3), &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let err = |b: &[u8]| {
            std::fs::write(&path, b).unwrap();
            format!("{:#}", load(&path, &mut || {}).err().expect("refused"))
        };
        // Every truncation is refused, and none panics.
        for cut in [0, 5, MAGIC.len() + 2, bytes.len() / 2, bytes.len() - 1] {
            let e = err(&bytes[..cut]);
            assert!(
                e.contains("x.frames") && (e.contains("truncated at byte") || e.contains("not a frames")),
                "{cut}: {e}"
            );
        }
        // A flipped byte in the second frame fails that frame's checksum.
        let mut flipped = bytes.clone();
        let at = bytes.len() - 40;
        flipped[at] ^= 0x40;
        let e = err(&flipped);
        assert!(e.contains("fails its checksum") && e.contains("frame 2"), "{e}");
        assert!(err(b"PK\x03\x04 a zip file").contains("not a frames file"));
        let mut extra = bytes.clone();
        extra.push(0);
        assert!(err(&extra).contains("data after the end marker"));
    }
}
