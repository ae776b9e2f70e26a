//! The training set: rasterized frames of labelled logs, held compactly in memory
//! (LiDAR occupancy and masks as bits, map channels as bytes, each zstd-compressed; targets
//! sparse) and expanded into `(C, B, H, W)` tensors a batch at a time. A paper-preset frame
//! is about 870 kB as plain bits and bytes and about a tenth of that compressed, which is
//! what lets the trainer hold a fleet of a thousand logs ([`super::frames`] stores the same
//! samples in a file).

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::labels::{Attribute, AttributeKind};
use crate::log::read::{read_log, ReadOptions};
use crate::log::{Log, Nanos};
use crate::model::Input;
use crate::raster::{
    dequantize_map, quantize_map, rasterize_lidar, rasterize_map, targets, RasterConfig, SensorNoise,
};
use crate::tagger::TrackTagger;

/// One rasterized training frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Which log (index into [`Dataset::logs`]) and when.
    pub log: usize,
    pub time: Nanos,
    /// LiDAR occupancy, `channels x rows x cols` bits ([`set_bit`]'s order).
    pub(crate) lidar: Packed,
    /// Map channels, quantized to bytes ([`quantize_map`]).
    pub(crate) map: Packed,
    /// Non-zero targets: `(attribute slot * pixels + pixel, value)`.
    pub(crate) targets: Vec<(u32, f32)>,
    /// Supervision masks, `attributes x pixels` bits.
    pub(crate) mask: Packed,
    /// Bit `i`: the frame has a positive for `Attribute::ALL[i]` (what task balancing
    /// samples from).
    pub positives: u32,
}

/// A zstd-compressed byte array and its length. Rasterized planes are mostly runs (empty
/// space, constant map areas), which zstd at its fastest level shrinks about tenfold; a
/// batch of 8 frames decompresses in a few milliseconds, next to a training step of
/// several hundred.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Packed {
    pub(crate) len: usize,
    pub(crate) bytes: Vec<u8>,
}

/// zstd's level for [`Packed`]: 1, its fastest, compresses these planes nearly as well as
/// its default (3) in a third of the time.
const PACK_LEVEL: i32 = 1;

impl Packed {
    pub(crate) fn pack(raw: &[u8]) -> Packed {
        // Compressing an in-memory slice into a vector fails only on allocation failure.
        let bytes = zstd::bulk::compress(raw, PACK_LEVEL).expect("zstd compresses in memory");
        Packed { len: raw.len(), bytes }
    }

    /// The bytes back. An error only if `bytes` were not made by [`Packed::pack`] (a
    /// frames file that passed its checksums but was written by something else).
    pub(crate) fn unpack(&self) -> std::io::Result<Vec<u8>> {
        let raw = zstd::bulk::decompress(&self.bytes, self.len)?;
        if raw.len() != self.len {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("a packed plane holds {} bytes, {} expected", raw.len(), self.len),
            ));
        }
        Ok(raw)
    }
}

fn unpacked(p: &Packed) -> anyhow::Result<Vec<u8>> {
    p.unpack().map_err(|e| anyhow::anyhow!("a training frame's plane: {e}"))
}

fn set_bit(bits: &mut [u8], i: usize) {
    bits[i / 8] |= 1 << (i % 8);
}

fn get_bit(bits: &[u8], i: usize) -> bool {
    bits[i / 8] >> (i % 8) & 1 == 1
}

/// Whether a frame has a positive for an attribute: a supervised cell above 0.5 for
/// discrete tags, a supervised cell at all for speed, half an actor for densities.
fn has_positive(
    kind: AttributeKind,
    values: ndarray::ArrayView2<f32>,
    mask: ndarray::ArrayView2<f32>,
) -> bool {
    match kind {
        AttributeKind::Discrete => values.iter().zip(mask.iter()).any(|(v, m)| *m > 0.0 && *v > 0.5),
        AttributeKind::Continuous => mask.iter().any(|m| *m > 0.0),
        AttributeKind::Density => values.sum() >= 0.5,
    }
}

/// The times of a log worth training on: actor frames with their whole sweep history
/// ([`crate::raster::sweep_history`]), every `stride`-th.
pub fn training_times(log: &Log, raster: &RasterConfig, stride: usize) -> Vec<Nanos> {
    log.actors
        .iter()
        .map(|f| f.time)
        .filter(|&t| crate::raster::sweep_history(log, t, raster).is_ok())
        .step_by(stride.max(1))
        .collect()
}

/// Rasterizes the frames of one log at `times`, the targets from the actors with at least
/// `min_lidar_points` LiDAR returns on them (0: every actor; [`TrackTagger::min_lidar_points`]).
pub fn log_samples(
    log: &Log,
    log_index: usize,
    raster: &RasterConfig,
    times: &[Nanos],
    min_lidar_points: usize,
) -> anyhow::Result<Vec<Sample>> {
    let map = log.map.as_ref().ok_or_else(|| anyhow::anyhow!("log {} has no HD map", log.meta.log_id))?;
    let tagger = TrackTagger { grid: raster.output, min_lidar_points, ..TrackTagger::default() };
    let frames = tagger.tag_at(log, times)?;
    let out_pixels = raster.output.rows * raster.output.cols;
    let mut out = Vec::with_capacity(frames.len());
    for frame in &frames {
        let lidar = rasterize_lidar(log, frame.time, raster);
        let mut lidar_bits = vec![0u8; lidar.len().div_ceil(8)];
        for (i, v) in lidar.iter().enumerate() {
            if *v > 0.0 {
                set_bit(&mut lidar_bits, i);
            }
        }
        let map_t = rasterize_map(map, frame.sdv, &raster.input);
        let (t, m) = targets(frame, Some(map), raster);
        let mut sparse = Vec::new();
        for (i, v) in t.iter().enumerate() {
            if *v != 0.0 {
                sparse.push((i as u32, *v));
            }
        }
        let mut mask_bits = vec![0u8; m.len().div_ceil(8)];
        for (i, v) in m.iter().enumerate() {
            if *v > 0.0 {
                set_bit(&mut mask_bits, i);
            }
        }
        let mut positives = 0u32;
        for (k, a) in Attribute::ALL.iter().enumerate() {
            let values = t.index_axis(ndarray::Axis(0), k);
            let mask = m.index_axis(ndarray::Axis(0), k);
            if has_positive(a.kind(), values, mask) {
                positives |= 1 << k;
            }
        }
        debug_assert_eq!(t.len(), Attribute::ALL.len() * out_pixels);
        let map_bytes: Vec<u8> = map_t.iter().map(|&v| quantize_map(v)).collect();
        out.push(Sample {
            log: log_index,
            time: frame.time,
            lidar: Packed::pack(&lidar_bits),
            map: Packed::pack(&map_bytes),
            targets: sparse,
            mask: Packed::pack(&mask_bits),
            positives,
        });
    }
    Ok(out)
}

/// Rasterized frames of many logs.
pub struct Dataset {
    pub raster: RasterConfig,
    pub logs: Vec<PathBuf>,
    pub samples: Vec<Sample>,
    /// Logs that could not be used, with why.
    pub skipped: Vec<(PathBuf, String)>,
}

impl Dataset {
    /// Reads and rasterizes every log (in parallel, one log per worker), keeping every
    /// `stride`-th usable frame, with targets from the actors with at least `min_lidar_points`
    /// returns on them, the sweeps perturbed by `noise` first when given (the targets come
    /// from the tracks and are unchanged). Unreadable or unlabelled logs are skipped and
    /// reported.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        paths: &[PathBuf],
        read: &ReadOptions,
        raster: &RasterConfig,
        stride: usize,
        min_lidar_points: usize,
        noise: Option<&SensorNoise>,
        on_log_done: &(dyn Fn(&Path) + Sync),
    ) -> Dataset {
        let results: Vec<(PathBuf, anyhow::Result<Vec<Sample>>)> = paths
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                let r = (|| {
                    let mut log = read_log(p, read)?;
                    if let Some(noise) = noise {
                        noise.apply(&mut log, i);
                    }
                    let times = training_times(&log, raster, stride);
                    if times.is_empty() {
                        anyhow::bail!("no frame with {} sweeps of history and ground truth", raster.sweeps);
                    }
                    log_samples(&log, i, raster, &times, min_lidar_points)
                })();
                on_log_done(p);
                (p.clone(), r)
            })
            .collect();
        let mut samples = Vec::new();
        let mut skipped = Vec::new();
        for (p, r) in results {
            match r {
                Ok(s) => samples.extend(s),
                Err(e) => skipped.push((p, format!("{e:#}"))),
            }
        }
        Dataset { raster: raster.clone(), logs: paths.to_vec(), samples, skipped }
    }

    /// Frames with a positive for the attribute.
    pub fn frames_with(&self, a: Attribute) -> Vec<usize> {
        let bit = 1 << a.index();
        (0..self.samples.len()).filter(|&i| self.samples[i].positives & bit != 0).collect()
    }

    /// The inputs of a batch: LiDAR `(channels, B, H, W)` and map `(15, B, H, W)`.
    pub fn inputs(&self, batch: &[usize]) -> anyhow::Result<(Input, Input)> {
        let r = &self.raster;
        let plane = r.input.rows * r.input.cols;
        let lc = r.lidar_channels();
        let mc = crate::raster::MapChannel::ALL.len();
        let b = batch.len();
        // Sequential: `sdvsearch train` draws the next batch on a thread of its own while
        // a step runs, in the cores' idle time where the step's parallel passes join.
        let frames: Vec<(Vec<u8>, Vec<u8>)> = batch
            .iter()
            .map(|&i| {
                let s = &self.samples[i];
                let (bits, bytes) = (unpacked(&s.lidar)?, unpacked(&s.map)?);
                if bits.len() * 8 < lc * plane || bytes.len() < mc * plane {
                    return Err(anyhow::anyhow!(
                        "training frame {i} was rasterized on another grid ({} LiDAR bits, {} map bytes; {} and {} expected)",
                        bits.len() * 8,
                        bytes.len(),
                        lc * plane,
                        mc * plane
                    ));
                }
                Ok((bits, bytes))
            })
            .collect::<anyhow::Result<_>>()?;
        // Then every (channel, frame) plane of the `(C, B, H, W)` tensors.
        let mut lidar = vec![0f32; lc * b * plane];
        lidar.chunks_mut(plane.max(1)).enumerate().for_each(|(cj, dst)| {
            let (c, bits) = (cj / b, &frames[cj % b].0);
            let first = c * plane;
            if first.is_multiple_of(8) {
                // A byte of bits at a time (bit k of byte i is value 8 i + k).
                for (d, &byte) in dst.chunks_mut(8).zip(&bits[first / 8..]) {
                    for (k, d) in d.iter_mut().enumerate() {
                        *d = f32::from(byte >> k & 1);
                    }
                }
            } else {
                for (p, d) in dst.iter_mut().enumerate() {
                    *d = f32::from(u8::from(get_bit(bits, first + p)));
                }
            }
        });
        let mut map = vec![0f32; mc * b * plane];
        map.chunks_mut(plane.max(1)).enumerate().for_each(|(cj, dst)| {
            let (c, bytes) = (cj / b, &frames[cj % b].1);
            for (d, &q) in dst.iter_mut().zip(&bytes[c * plane..][..plane]) {
                *d = dequantize_map(q);
            }
        });
        let dims = (r.input.rows, r.input.cols);
        Ok((Input::new(lidar, (lc, b, dims.0, dims.1)), Input::new(map, (mc, b, dims.0, dims.1))))
    }

    /// Targets and masks of a batch for these attributes: two `(attributes, B, H, W)`
    /// arrays, flattened.
    pub fn targets(&self, batch: &[usize], attributes: &[Attribute]) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
        let pixels = self.raster.output.rows * self.raster.output.cols;
        let b = batch.len();
        let mut t = vec![0f32; attributes.len() * b * pixels];
        let mut m = vec![0f32; attributes.len() * b * pixels];
        for (j, &i) in batch.iter().enumerate() {
            let s = &self.samples[i];
            for &(idx, v) in &s.targets {
                let (slot, p) = (idx as usize / pixels, idx as usize % pixels);
                if let Some(k) = attributes.iter().position(|a| a.index() == slot) {
                    t[(k * b + j) * pixels + p] = v;
                }
            }
            let mask = unpacked(&s.mask)?;
            for (k, a) in attributes.iter().enumerate() {
                let base = a.index() * pixels;
                if mask.len() * 8 < base + pixels {
                    return Err(anyhow::anyhow!(
                        "training frame {i} has masks for {} pixels, {} expected",
                        mask.len() * 8,
                        Attribute::ALL.len() * pixels
                    ));
                }
                let dst = &mut m[(k * b + j) * pixels..][..pixels];
                for (p, d) in dst.iter_mut().enumerate() {
                    if get_bit(&mask, base + p) {
                        *d = 1.0;
                    }
                }
            }
        }
        Ok((t, m))
    }

    /// Bytes held in memory.
    pub fn memory_bytes(&self) -> usize {
        self.samples
            .iter()
            .map(|s| s.lidar.bytes.len() + s.map.bytes.len() + s.targets.len() * 8 + s.mask.bytes.len())
            .sum()
    }

    /// Bytes the frames would take as plain bits and bytes, uncompressed.
    pub fn unpacked_bytes(&self) -> usize {
        self.samples.iter().map(|s| s.lidar.len + s.map.len + s.targets.len() * 8 + s.mask.len).sum()
    }

    /// Appends another set's frames (their log indices moved past this set's logs).
    pub fn append(&mut self, other: Dataset) {
        let base = self.logs.len();
        self.logs.extend(other.logs);
        self.skipped.extend(other.skipped);
        self.samples.extend(other.samples.into_iter().map(|mut s| {
            s.log += base;
            s
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::BevGrid;

    #[test]
    fn packed_planes_unpack_to_their_bytes_and_foreign_bytes_are_an_error() {
        let mut bits = vec![0u8; 44_800 * 30 / 8];
        for i in (0..bits.len() * 8).step_by(37) {
            set_bit(&mut bits, i);
        }
        let p = Packed::pack(&bits);
        assert!(p.bytes.len() * 4 < bits.len(), "{} of {}", p.bytes.len(), bits.len());
        assert_eq!(p.unpack().unwrap(), bits);
        assert!((0..bits.len() * 8).all(|i| get_bit(&bits, i) == (i % 37 == 0)));
        assert!(Packed::pack(&[]).unpack().unwrap().is_empty());
        let foreign = Packed { len: 10, bytes: b"not zstd".to_vec() };
        assert!(foreign.unpack().is_err());
        let short = Packed { len: bits.len() + 1, bytes: p.bytes.clone() };
        assert!(short.unpack().is_err());
    }

    /// A batch's input tensors hold each frame's bits and map bytes, on a plane whose
    /// channels start on byte boundaries (the presets) and on one whose do not.
    #[test]
    fn a_batch_unpacks_every_frames_planes_into_place() {
        for (ahead, right) in [(24.0, 12.0), (23.0, 11.0)] {
            let mut raster = RasterConfig::small();
            raster.input = BevGrid::new(1.0, ahead, 16.0, 12.0, right);
            let plane = raster.input.rows * raster.input.cols;
            let (lc, mc) = (raster.lidar_channels(), crate::raster::MapChannel::ALL.len());
            let frame = |seed: usize| {
                let mut bits = vec![0u8; (lc * plane).div_ceil(8)];
                (0..lc * plane)
                    .filter(|i| (i * 7 + seed).is_multiple_of(5))
                    .for_each(|i| set_bit(&mut bits, i));
                let bytes: Vec<u8> = (0..mc * plane).map(|i| ((i * 31 + seed) % 256) as u8).collect();
                (bits, bytes)
            };
            let samples = (0..3)
                .map(|seed| {
                    let (bits, bytes) = frame(seed);
                    Sample {
                        log: 0,
                        time: 0,
                        lidar: Packed::pack(&bits),
                        map: Packed::pack(&bytes),
                        targets: Vec::new(),
                        mask: Packed::pack(&[]),
                        positives: 0,
                    }
                })
                .collect();
            let data = Dataset { raster, logs: vec![PathBuf::from("a.mcap")], samples, skipped: Vec::new() };
            let batch = [2, 0, 2, 1];
            let (lidar, map) = data.inputs(&batch).unwrap();
            let (lidar, map) = (lidar.values, map.values);
            let b = batch.len();
            for (j, &seed) in batch.iter().enumerate() {
                let (bits, bytes) = frame(seed);
                for c in 0..lc {
                    for p in 0..plane {
                        let want = if get_bit(&bits, c * plane + p) { 1.0 } else { 0.0 };
                        assert_eq!(lidar[(c * b + j) * plane + p], want, "{plane}: lidar {c} {j} {p}");
                    }
                }
                for c in 0..mc {
                    for p in 0..plane {
                        assert_eq!(map[(c * b + j) * plane + p], dequantize_map(bytes[c * plane + p]));
                    }
                }
            }
        }
    }
}
