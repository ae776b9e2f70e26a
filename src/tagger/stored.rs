//! Stored embeddings: what `index build --keep-embeddings` keeps of E so that
//! `index retag` can score a new or retrained attribute without running the network
//! (the paper: embeddings "precomputed and stored for fast on-demand tagging").
//!
//! Pooling reads the values of vehicle tags only where a vehicle is (by the tagger's own
//! vehicle density) and of map tags only inside intersections ([`crate::labels::rule`]). So
//! a frame keeps E (f16, the precision the tagger itself uses) at those pixels, with a byte
//! of flags per pixel: which regions contain it, and whether it is a vehicle or an
//! intersection pixel (a vehicle pixel: the tagger's vehicle density at least its vehicle
//! threshold, recorded in the header). That is everything pooling reads for the vehicle and map tags,
//! which is what continual learning adds. Densities are sum-pooled over every pixel of a
//! region through a ReLU, so they would need all of E; retagging them is refused.
//!
//! File format (`.sdve`): magic `SDVE`, a u32 version, a u32 header length and a JSON
//! header ([`Header`]), a u32 block count, then per block a u32 length, the CRC-32 of the
//! block's bytes (u32) and the bytes: [`BLOCK_FRAMES`] frames each (the last block fewer),
//! apart so that they decode in parallel. A frame is its time (u64), pixel count n (u32),
//! pixel indices (n u16), flags (n u8) and values (n x De f16), all little-endian. Pure
//! (bytes in, bytes out).
//!
//! The blocks are not compressed: E's f16 values are mostly mantissa noise, and zstd (level
//! 3, version 3 of this format) saved 10 % of a 25 s log's file (20.9 MB against 23.3) for
//! 18-37 ms of decompression in every `index retag`, where reading the uncompressed file
//! takes 3-4 ms from the page cache. The checksum still catches a damaged block.

use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::learned::sigmoid;
use crate::cursor::Cursor;
use crate::labels::Region;
use crate::labels::{rule, Rule};
use crate::labels::{Attribute, AttributeGrids, AttributeGroup, AttributeKind, BevGrid};
use crate::log::Nanos;
use crate::model::Checkpoint;
use crate::regions::Mask;

const MAGIC: &[u8; 4] = b"SDVE";
const VERSION: u32 = 4;
const VEHICLE: u8 = 1 << 6;
const INTERSECTION: u8 = 1 << 7;
/// Frames per independently compressed block.
pub const BLOCK_FRAMES: usize = 16;
/// The largest embedding size a file may declare (the `paper` preset's is 64).
const MAX_EMBEDDING_DIM: usize = 4096;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// The backbone that produced E ([`crate::model::checkpoint::backbone_id`]).
    pub backbone_id: String,
    pub embedding_dim: usize,
    pub rows: usize,
    pub cols: usize,
    /// The vehicle density at which pixels were flagged as vehicle pixels
    /// ([`crate::tagger::Tagger::vehicle_threshold`]).
    pub vehicle_threshold: f32,
    /// Region order of flag bits 0-5.
    pub regions: Vec<String>,
    pub frames: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct FrameEmbeddings {
    pub time: Nanos,
    pub pixels: Vec<u16>,
    pub flags: Vec<u8>,
    /// `pixels x De`.
    pub values: Vec<f16>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct LogEmbeddings {
    pub backbone_id: String,
    pub embedding_dim: usize,
    pub rows: usize,
    pub cols: usize,
    /// See [`Header::vehicle_threshold`].
    pub vehicle_threshold: f32,
    pub frames: Vec<FrameEmbeddings>,
}

#[derive(Debug, thiserror::Error)]
#[error("stored embeddings: {0}")]
pub struct StoredError(pub String);

impl FrameEmbeddings {
    /// Picks what pooling reads out of frame `j` of a batch's E (`De x B x pixels`,
    /// flattened) and the frame's reported grids, with vehicles present where the vehicle
    /// density is at least `tau`.
    #[allow(clippy::too_many_arguments)]
    pub fn from_frame(
        time: Nanos,
        e: &[f32],
        j: usize,
        batch: usize,
        grid: &BevGrid,
        grids: &AttributeGrids,
        intersections: &Mask,
        masks: &[(Region, Mask)],
        tau: f32,
    ) -> FrameEmbeddings {
        let pixels = grid.rows * grid.cols;
        let de = e.len() / (batch * pixels);
        let vehicles = grids.get(Attribute::VehicleDensity);
        let (mut px, mut flags) = (Vec::new(), Vec::new());
        for p in 0..pixels {
            let mut f = 0u8;
            if vehicles.is_some_and(|v| v.data[p] >= tau) {
                f |= VEHICLE;
            }
            if intersections.data[p] {
                f |= INTERSECTION;
            }
            if f == 0 {
                continue;
            }
            for (r, (_, mask)) in masks.iter().enumerate() {
                if mask.data[p] {
                    f |= 1 << r;
                }
            }
            px.push(p as u16);
            flags.push(f);
        }
        // E is channel-major (`De x B x pixels`): one pass over each channel's plane, in
        // pixel order, rather than De reads a plane apart per pixel.
        let mut values = vec![f16::ZERO; px.len() * de];
        for d in 0..de {
            let plane = &e[(d * batch + j) * pixels..][..pixels];
            for (i, &p) in px.iter().enumerate() {
                values[i * de + d] = f16::from_f32(plane[p as usize]);
            }
        }
        FrameEmbeddings { time, pixels: px, flags, values }
    }
}

impl LogEmbeddings {
    pub fn new(checkpoint: &Checkpoint, grid: BevGrid, vehicle_threshold: f32) -> LogEmbeddings {
        LogEmbeddings {
            backbone_id: checkpoint.meta.backbone_id.clone(),
            embedding_dim: checkpoint.meta.config.embedding_dim,
            rows: grid.rows,
            cols: grid.cols,
            vehicle_threshold,
            frames: Vec::new(),
        }
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header {
            backbone_id: self.backbone_id.clone(),
            embedding_dim: self.embedding_dim,
            rows: self.rows,
            cols: self.cols,
            vehicle_threshold: self.vehicle_threshold,
            regions: region_names(),
            frames: self.frames.len(),
        };
        let h = serde_json::to_vec(&header).expect("header serializes");
        let blocks: Vec<Vec<u8>> = self
            .frames
            .par_chunks(BLOCK_FRAMES)
            .map(|frames| {
                let len = frames.iter().map(|f| 12 + 3 * f.pixels.len() + 2 * f.values.len()).sum();
                let mut raw = Vec::with_capacity(len);
                for f in frames {
                    raw.extend(f.time.to_le_bytes());
                    raw.extend((f.pixels.len() as u32).to_le_bytes());
                    raw.extend(f.pixels.iter().flat_map(|v| v.to_le_bytes()));
                    raw.extend(&f.flags);
                    raw.extend(f.values.iter().flat_map(|v| v.to_bits().to_le_bytes()));
                }
                raw
            })
            .collect();
        let mut out = Vec::with_capacity(16 + h.len() + blocks.iter().map(|b| b.len() + 8).sum::<usize>());
        out.extend(MAGIC);
        out.extend(VERSION.to_le_bytes());
        out.extend((h.len() as u32).to_le_bytes());
        out.extend(&h);
        out.extend((blocks.len() as u32).to_le_bytes());
        for b in &blocks {
            out.extend((b.len() as u32).to_le_bytes());
            out.extend(crc32fast::hash(b).to_le_bytes());
            out.extend(b);
        }
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<LogEmbeddings, StoredError> {
        let err = |s: String| StoredError(s);
        let mut r = Reader(Cursor::new(bytes));
        if r.take(4).ok() != Some(&MAGIC[..]) {
            return Err(err("not an .sdve file (bad magic)".into()));
        }
        let version = r.u32()?;
        if version != VERSION {
            return Err(err(format!(
                "version {version}, this build reads {VERSION} (rebuild the index with --keep-embeddings)"
            )));
        }
        let hl = r.u32()? as usize;
        let header: Header = serde_json::from_slice(r.take(hl)?).map_err(|e| err(format!("header: {e}")))?;
        if header.regions != region_names() {
            return Err(err("written with another region order".into()));
        }
        if !(1..=MAX_EMBEDDING_DIM).contains(&header.embedding_dim) {
            return Err(err(format!("embedding size {} in the header", header.embedding_dim)));
        }
        let n_blocks = r.u32()? as usize;
        if n_blocks != header.frames.div_ceil(BLOCK_FRAMES) {
            return Err(err(format!("{n_blocks} blocks for {} frames", header.frames)));
        }
        // Sized by what the file holds, never by the header's counts alone.
        let mut blocks = Vec::new();
        for _ in 0..n_blocks {
            let len = r.u32()? as usize;
            let crc = r.u32()?;
            blocks.push((r.0.at, crc, r.take(len)?));
        }
        if !r.0.done() {
            return Err(err(format!("{} trailing bytes", bytes.len() - r.0.at)));
        }
        let de = header.embedding_dim;
        let decoded: Vec<Result<Vec<FrameEmbeddings>, StoredError>> = blocks
            .par_iter()
            .map(|&(at, crc, data)| {
                if crc32fast::hash(data) != crc {
                    return Err(err(format!("block at byte {at}: checksum mismatch (the file is damaged)")));
                }
                let mut r = Reader(Cursor::new(data));
                let mut frames = Vec::with_capacity(BLOCK_FRAMES);
                while !r.0.done() {
                    let time = r.u64()?;
                    let n = r.u32()? as usize;
                    let mut pixels = vec![0u16; n];
                    read_u16s(r.take(2 * n)?, &mut pixels);
                    let flags = r.take(n)?.to_vec();
                    let mut bits = vec![0u16; de * n];
                    read_u16s(r.take(2 * de * n)?, &mut bits);
                    let values = bits.into_iter().map(f16::from_bits).collect();
                    frames.push(FrameEmbeddings { time, pixels, flags, values });
                }
                Ok(frames)
            })
            .collect();
        let mut frames = Vec::new();
        for block in decoded {
            frames.extend(block?);
        }
        if frames.len() != header.frames {
            return Err(err(format!("{} frames, the header says {}", frames.len(), header.frames)));
        }
        Ok(LogEmbeddings {
            backbone_id: header.backbone_id,
            embedding_dim: de,
            rows: header.rows,
            cols: header.cols,
            vehicle_threshold: header.vehicle_threshold,
            frames,
        })
    }

    /// An attribute's pooled scores per frame and region (`Region::ALL` order) from its
    /// embedding `a` (De values) and calibration offset
    /// ([`crate::model::EmbeddingNet::logit_offset`]), as pooling the tagger's grids would
    /// give them (up to float summation order). Vehicle and map tags only.
    pub fn pool_attribute(
        &self,
        attribute: Attribute,
        a: &[f32],
        logit_offset: f32,
    ) -> Result<Vec<[f32; 6]>, StoredError> {
        Ok(self.score_attribute(attribute, a, logit_offset)?.into_iter().map(|f| f.pooled).collect())
    }

    /// An attribute's value at every place of every frame ([`crate::places`]: the vehicle
    /// blobs, then the intersection blobs, as [`crate::places::frame_places`] orders them
    /// for a tagger without tracks).
    pub fn place_values(
        &self,
        attribute: Attribute,
        a: &[f32],
        logit_offset: f32,
    ) -> Result<Vec<Vec<f32>>, StoredError> {
        Ok(self.score_attribute(attribute, a, logit_offset)?.into_iter().map(|f| f.places).collect())
    }

    /// Both in one pass over the embeddings, per frame: the pooled scores (vehicle tags over
    /// the vehicles touching each region, as `pool` does; map tags over the region's
    /// intersection pixels) and the value at each place (a vehicle tag is 0 at
    /// intersections; a map tag the maximum over the place).
    pub fn score_attribute(
        &self,
        attribute: Attribute,
        a: &[f32],
        logit_offset: f32,
    ) -> Result<Vec<ScoredFrame>, StoredError> {
        let de = self.embedding_dim;
        if a.len() != de {
            return Err(StoredError(format!("the attribute embedding has {} values, E has {de}", a.len())));
        }
        if rule(attribute) == Rule::Sum {
            return Err(StoredError(format!(
                "`{attribute}` is sum-pooled over every pixel; stored embeddings keep E only where \
                 vehicle and map tags are pooled, so retag it with `index rebuild`"
            )));
        }
        let map_tag = attribute.group() == AttributeGroup::Map;
        let discrete = attribute.kind() == AttributeKind::Discrete;
        let (rows, cols) = (self.rows, self.cols);
        Ok(self
            .frames
            .par_iter()
            .map_init(Vec::new, |e, f| {
                let scored = scores(f, e, de, a, logit_offset, discrete);
                // Each stored pixel's value and flags.
                let mut value = vec![0f32; rows * cols];
                let mut bits = vec![0u8; rows * cols];
                let mut pooled = [0f32; 6];
                for ((&p, &fl), &v) in f.pixels.iter().zip(&f.flags).zip(&scored) {
                    if let (Some(x), Some(b)) = (value.get_mut(p as usize), bits.get_mut(p as usize)) {
                        *x = v;
                        *b = fl;
                    }
                    if map_tag && fl & INTERSECTION != 0 {
                        for (r, o) in pooled.iter_mut().enumerate() {
                            if fl & (1 << r) != 0 {
                                *o = o.max(v);
                            }
                        }
                    }
                }
                let mut places = Vec::new();
                let vehicle: Vec<bool> = bits.iter().map(|b| b & VEHICLE != 0).collect();
                for cells in crate::places::blobs(rows, cols, &vehicle) {
                    let top = cells.iter().map(|&c| value[c as usize]).fold(0.0, f32::max);
                    places.push(top);
                    if !map_tag {
                        let touched = cells.iter().fold(0u8, |b, &c| b | bits[c as usize]);
                        for (r, o) in pooled.iter_mut().enumerate() {
                            if touched & (1 << r) != 0 {
                                *o = o.max(top);
                            }
                        }
                    }
                }
                let intersection: Vec<bool> = bits.iter().map(|b| b & INTERSECTION != 0).collect();
                for cells in crate::places::blobs(rows, cols, &intersection) {
                    places.push(if map_tag {
                        cells.iter().map(|&c| value[c as usize]).fold(0.0, f32::max)
                    } else {
                        0.0
                    });
                }
                ScoredFrame { pooled, places }
            })
            .collect())
    }
}

/// One frame of [`LogEmbeddings::score_attribute`].
#[derive(Clone, Debug, PartialEq)]
pub struct ScoredFrame {
    /// The pooled score per region (`Region::ALL` order).
    pub pooled: [f32; 6],
    /// The value at each place.
    pub places: Vec<f32>,
}

/// The attribute's value at each stored pixel of a frame: `sigmoid(E . a - offset)` for a
/// discrete attribute, `E . a` otherwise. `e` is scratch for the frame's E in f32, converted
/// at once (vectorized where the CPU converts f16).
fn scores(
    f: &FrameEmbeddings,
    e: &mut Vec<f32>,
    de: usize,
    a: &[f32],
    logit_offset: f32,
    discrete: bool,
) -> Vec<f32> {
    e.resize(f.values.len(), 0f32);
    f.values.convert_to_f32_slice(e);
    (0..f.pixels.len())
        .map(|i| {
            let raw: f32 = e[i * de..][..de].iter().zip(a).map(|(e, w)| e * w).sum();
            if discrete {
                sigmoid(raw - logit_offset)
            } else {
                raw
            }
        })
        .collect()
}

/// Little-endian u16s into `out` (as many as it holds), in a loop LLVM turns into vector
/// moves (collecting `chunks_exact(2)` was a third of `index retag`'s time).
fn read_u16s(bytes: &[u8], out: &mut [u16]) {
    for (o, c) in out.iter_mut().zip(bytes.chunks_exact(2)) {
        *o = u16::from_le_bytes([c[0], c[1]]);
    }
}

fn region_names() -> Vec<String> {
    Region::ALL.iter().map(|r| r.name().to_string()).collect()
}

/// [`Cursor`] with this module's error.
struct Reader<'a>(Cursor<'a>);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], StoredError> {
        self.0.take(n).map_err(StoredError)
    }

    fn u32(&mut self) -> Result<u32, StoredError> {
        self.0.u32().map_err(StoredError)
    }

    fn u64(&mut self) -> Result<u64, StoredError> {
        self.0.u64().map_err(StoredError)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> LogEmbeddings {
        let frame = |t: u64| FrameEmbeddings {
            time: t,
            pixels: vec![3, 7],
            flags: vec![VEHICLE | 0b11, INTERSECTION | 0b1],
            values: [1.0f32, -2.0, 0.5, 4.0].iter().map(|&v| f16::from_f32(v)).collect(),
        };
        LogEmbeddings {
            backbone_id: "abc".into(),
            embedding_dim: 2,
            rows: 4,
            cols: 4,
            vehicle_threshold: 0.01,
            frames: vec![frame(1), frame(2)],
        }
    }

    #[test]
    fn round_trips_and_refuses_truncated_files() {
        let e = sample();
        let bytes = e.to_bytes();
        assert_eq!(LogEmbeddings::from_bytes(&bytes).unwrap(), e);
        let err = LogEmbeddings::from_bytes(&bytes[..bytes.len() - 3]).unwrap_err().to_string();
        assert!(err.contains("truncated"), "{err}");
        assert!(LogEmbeddings::from_bytes(b"garbage").unwrap_err().to_string().contains("magic"));
        // A block with a changed byte: named by its byte offset.
        let hl = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
        let block = 12 + hl + 4 + 4 + 4;
        for at in [block, block + 13, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[at] ^= 0x10;
            let err = LogEmbeddings::from_bytes(&bad).unwrap_err().to_string();
            assert!(err.contains(&format!("block at byte {block}: checksum mismatch")), "{err}");
        }
        // A file of another version is refused with what to do.
        let mut old = bytes.clone();
        old[4..8].copy_from_slice(&3u32.to_le_bytes());
        let err = LogEmbeddings::from_bytes(&old).unwrap_err().to_string();
        assert!(err.contains("version 3") && err.contains("--keep-embeddings"), "{err}");
        // A header that declares an impossible embedding size is refused, not allocated for.
        let mut odd = sample();
        odd.embedding_dim = 1 << 40;
        let err = LogEmbeddings::from_bytes(&odd.to_bytes()).unwrap_err().to_string();
        assert!(err.contains("embedding size"), "{err}");
        // Many frames: several blocks, decoded back in order.
        let mut many = sample();
        many.frames = (0..40).map(|t| FrameEmbeddings { time: t, ..sample().frames[0].clone() }).collect();
        let back = LogEmbeddings::from_bytes(&many.to_bytes()).unwrap();
        assert_eq!(back, many);
    }

    #[test]
    fn pools_like_the_tagger_takes_maxima_where_pooling_looks() {
        let e = sample();
        // Densities are refused, with why.
        let err = e.pool_attribute(Attribute::VehicleDensity, &[1.0, 2.0], 0.0).unwrap_err().to_string();
        assert!(err.contains("sum-pooled"), "{err}");
        // A vehicle tag: only the vehicle pixel (regions 0 and 1), sigmoid of E . a.
        let v = e.pool_attribute(Attribute::Stopped, &[1.0, 1.0], 0.0).unwrap();
        assert!((v[0][0] - sigmoid(-1.0)).abs() < 1e-6 && (v[0][1] - sigmoid(-1.0)).abs() < 1e-6);
        assert_eq!(v[0][2], 0.0);
        // Calibrated: the offset comes off the logit before the sigmoid.
        let c = e.pool_attribute(Attribute::Stopped, &[1.0, 1.0], -2.0).unwrap();
        assert!((c[0][0] - sigmoid(1.0)).abs() < 1e-6);
        // A map tag: only the intersection pixel (region 0).
        let m = e.pool_attribute(Attribute::FourWay, &[1.0, 1.0], 0.0).unwrap();
        assert!((m[0][0] - sigmoid(4.5)).abs() < 1e-6);
        assert_eq!(m[0][1], 0.0);
        assert!(e.pool_attribute(Attribute::Stopped, &[1.0], 0.0).is_err());
    }

    #[test]
    fn place_values_follow_the_places_of_the_build() {
        let e = sample();
        // One vehicle (pixel 3), then one intersection (pixel 7).
        let v = e.place_values(Attribute::Stopped, &[1.0, 1.0], 0.0).unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].len(), 2);
        assert!((v[0][0] - sigmoid(-1.0)).abs() < 1e-6);
        assert_eq!(v[0][1], 0.0, "no vehicle tag at an intersection");
        let m = e.place_values(Attribute::FourWay, &[1.0, 1.0], 0.0).unwrap();
        assert!((m[0][0] - sigmoid(-1.0)).abs() < 1e-6 && (m[0][1] - sigmoid(4.5)).abs() < 1e-6);
        assert!(e.place_values(Attribute::VehicleDensity, &[1.0, 1.0], 0.0).is_err());
    }
}
