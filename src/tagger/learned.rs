//! The learned tagger: V from raw LiDAR and the HD map through the universal embedding
//! network ([`crate::model`]), the default tagger of `index build`.
//!
//! For each timestep (the log's actor frames, or its sweeps when it has no tracks): the
//! rasterized inputs at the SDV's pose ([`crate::raster`]), E from the network (rounded to
//! f16, the precision stored embeddings keep, so that retagging from them gives the same
//! values), and V = E . a per attribute ([`post_process`]: discrete tags become calibrated
//! probabilities; map tags are kept inside the map's intersections, the only place they
//! are learned; densities cannot be negative). Frames are rasterized (straight into the
//! batch's input tensors) and post-processed in parallel, the network runs on batches of
//! them, and the next batch is rasterized while the network runs on this one.
//! Pure: the checkpoint is loaded by the caller.

use rayon::prelude::*;

use super::stored::{FrameEmbeddings, LogEmbeddings};
use super::{Skipped, TagError, Tagger};
use crate::labels::Region;
use crate::labels::TaggedFrame;
use crate::labels::{Attribute, AttributeGrids, AttributeGroup, AttributeKind, BevGrid, Grid};
use crate::log::{Log, Nanos};
use crate::model::{Checkpoint, Input};
use crate::raster::{rasterize_lidar_into, rasterize_map_into, MapChannel};
use crate::regions::{all_region_masks, Mask};

/// The planes of a `(C, B, H, W)` batch buffer, by frame: frame `j` gets planes
/// `c B + j` for every channel `c`, in channel order (none when the buffer is empty).
fn frame_planes(buf: &mut [f32], b: usize, plane: usize) -> Vec<Vec<&mut [f32]>> {
    let mut frames: Vec<Vec<&mut [f32]>> = (0..b).map(|_| Vec::new()).collect();
    for (i, p) in buf.chunks_mut(plane).enumerate() {
        frames[i % b].push(p);
    }
    frames
}

/// One batch's timesteps, SDV poses and network inputs (`(C, B, H, W)`; `None` for an input
/// the network does not read).
struct Batch<'t> {
    times: &'t [Nanos],
    poses: Vec<crate::geom::Pose2>,
    lidar: Option<Input>,
    map: Option<Input>,
}

/// Frames per network call.
pub const DEFAULT_BATCH: usize = 8;

/// Where the learned tagger's map tags (`three_way`, `four_way`) come from.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum MapTags {
    /// Read off the log's HD map: the cells inside an intersection of three or four arms
    /// (the map defines the arm count; docs/RESULTS.md measures both on held-out real
    /// cities). The network's values are used for logs without a map: none, there.
    #[default]
    Rule,
    /// The network's values (V = E . a), as for every other tag.
    Learned,
}

impl MapTags {
    pub fn name(self) -> &'static str {
        match self {
            MapTags::Rule => "rule",
            MapTags::Learned => "learned",
        }
    }
}

pub struct LearnedTagger {
    pub checkpoint: Checkpoint,
    /// Where the map tags come from.
    pub map_tags: MapTags,
    pub batch: usize,
    /// The model for logs without an HD map when `checkpoint` reads one (the shipped
    /// LiDAR-only model): it tags what LiDAR shows, and the map tags are left out.
    pub map_less: Option<Box<LearnedTagger>>,
}

impl LearnedTagger {
    pub fn new(checkpoint: Checkpoint) -> LearnedTagger {
        LearnedTagger { checkpoint, map_tags: MapTags::default(), batch: DEFAULT_BATCH, map_less: None }
    }

    /// This tagger with its map tags from `map_tags`.
    pub fn with_map_tags(mut self, map_tags: MapTags) -> LearnedTagger {
        self.map_tags = map_tags;
        self
    }

    /// This tagger, running `lidar_only` on logs without an HD map.
    pub fn with_map_less(mut self, lidar_only: Checkpoint) -> LearnedTagger {
        if self.checkpoint.net.config.use_map && !lidar_only.net.config.use_map {
            self.map_less = Some(Box::new(LearnedTagger::new(lidar_only)));
        }
        self
    }

    /// The tagger for this log: the map-less one for a log without a map, where there is one.
    pub fn for_log(&self, log: &Log) -> &LearnedTagger {
        match (&self.map_less, log.map.is_none()) {
            (Some(m), true) => m,
            _ => self,
        }
    }

    /// Whether this log is tagged without its map tags (by the map-less model).
    fn drops_map_tags(&self, log: &Log) -> bool {
        self.map_less.is_some() && log.map.is_none()
    }

    /// The timesteps the log has: actor frames, else sweeps.
    pub fn times(log: &Log) -> Vec<Nanos> {
        if log.actors.is_empty() {
            log.sweeps.iter().map(|s| s.time).collect()
        } else {
            log.actors.iter().map(|f| f.time).collect()
        }
    }

    /// Of `times`, those the network can tag as it was trained to: with an SDV pose and,
    /// for a network that reads LiDAR, the whole sweep history
    /// ([`crate::raster::sweep_history`]). The others are counted in [`Skipped`].
    pub fn taggable(&self, log: &Log, times: &[Nanos]) -> (Vec<Nanos>, Skipped) {
        let r = &self.checkpoint.net.raster;
        let lidar = self.checkpoint.net.config.use_lidar;
        let mut skipped = Skipped::default();
        let history_from = log.sweeps.first().map(|s| s.time + r.history_ns() + r.sweep_tolerance_ns);
        let start = log.time_range().map_or(0, |(first, _)| first);
        let ok = times
            .iter()
            .copied()
            .filter(|&t| {
                let why = if lidar {
                    crate::raster::sweep_history(log, t, r).err().map(|g| g.describe(start))
                } else {
                    log.ego_pose_at(t)
                        .is_none()
                        .then(|| crate::raster::HistoryGap::NoPose { at: t }.describe(start))
                };
                match why {
                    None => true,
                    Some(why) => {
                        skipped.count += 1;
                        if lidar && history_from.is_some_and(|h| t < h) {
                            skipped.at_start += 1;
                        } else {
                            skipped.first.get_or_insert(why);
                        }
                        false
                    }
                }
            })
            .collect();
        (ok, skipped)
    }

    /// Tags these timesteps (ns), for jobs that look at some moments (evaluation,
    /// pictures): one frame for each time [`LearnedTagger::taggable`] keeps, in order.
    pub fn tag_at(&self, log: &Log, times: &[Nanos]) -> Result<Vec<TaggedFrame>, TagError> {
        let mut frames = self.for_log(log).run(log, times, false)?.0;
        if self.drops_map_tags(log) {
            without_map_tags(&mut frames);
        }
        Ok(frames)
    }

    fn run(
        &self,
        log: &Log,
        times: &[Nanos],
        keep: bool,
    ) -> Result<(Vec<TaggedFrame>, Option<LogEmbeddings>), TagError> {
        let mut frames = Vec::with_capacity(times.len());
        let stored = self.run_batches(log, times, keep, &mut |mut f| frames.append(&mut f))?;
        Ok((frames, stored))
    }

    /// [`LearnedTagger::run`], handing each batch's frames to `sink` as it is done.
    fn run_batches(
        &self,
        log: &Log,
        times: &[Nanos],
        keep: bool,
        sink: &mut dyn FnMut(Vec<TaggedFrame>),
    ) -> Result<Option<LogEmbeddings>, TagError> {
        let unusable = |what: String| TagError::Unusable { log_id: log.meta.log_id.clone(), what };
        if let (Some(note), true) = (&log.pose_note, self.checkpoint.net.config.use_lidar) {
            // Poses, or the LiDAR's mounting, that the sweeps need are missing.
            return Err(unusable(note.clone()));
        }
        if log.ego_poses.is_empty() {
            return Err(unusable(log.pose_note.clone().unwrap_or_else(|| {
                "the learned tagger needs the SDV's poses (/tf) to compensate the sweeps, and the log has none"
                    .into()
            })));
        }
        if self.checkpoint.net.config.use_lidar && log.sweeps.is_empty() {
            return Err(unusable("the learned tagger needs LiDAR sweeps and the log has none".into()));
        }
        if self.checkpoint.net.config.use_map && log.map.is_none() {
            return Err(unusable("the learned tagger needs the HD map and the log has none".into()));
        }
        let (times, _) = self.taggable(log, times);
        let times = &times[..];
        let mut stored =
            keep.then(|| LogEmbeddings::new(&self.checkpoint, self.grid(), self.vehicle_threshold()));
        let network = |e: crate::model::Error| unusable(format!("network: {e}"));
        // The next batch is rasterized while the network runs on this one: both share the
        // thread pool, and rasterizing fills the network's idle moments (its small layers
        // and the syncs between layers).
        let chunks: Vec<&[Nanos]> = times.chunks(self.batch.max(1)).collect();
        let mut next = chunks.first().map(|c| self.rasterize_batch(log, c));
        for i in 0..chunks.len() {
            let batch = next.take().expect("each batch is rasterized before its turn");
            let (tagged, following) = rayon::join(
                || self.tag_batch(log, batch, keep),
                || chunks.get(i + 1).map(|c| self.rasterize_batch(log, c)),
            );
            next = following;
            let (f, e) = tagged.map_err(network)?;
            sink(f);
            if let (Some(s), Some(e)) = (stored.as_mut(), e) {
                s.frames.extend(e);
            }
        }
        Ok(stored)
    }

    /// The network's inputs for these timesteps.
    fn rasterize_batch<'t>(&self, log: &Log, times: &'t [Nanos]) -> Batch<'t> {
        let net = &self.checkpoint.net;
        let r = &net.raster;
        let map = log.map.as_ref();
        // Every time here passed `taggable`, which checked its pose.
        let poses: Vec<crate::geom::Pose2> =
            times.iter().map(|&t| log.ego_pose_at(t).map(|p| p.to_pose2()).unwrap_or_default()).collect();
        let b = times.len();
        let plane = r.input.rows * r.input.cols;
        // The batch's input tensors, `(C, B, H, W)`, each frame rasterized straight into
        // its planes, in parallel; map values through the byte quantization the training
        // set keeps them in.
        let lidar_c = if net.config.use_lidar { r.lidar_channels() } else { 0 };
        let map_c = if net.config.use_map && map.is_some() { MapChannel::ALL.len() } else { 0 };
        let mut lidar_buf = vec![0f32; lidar_c * b * plane];
        let mut map_buf = vec![0f32; map_c * b * plane];
        let mut planes: Vec<_> = frame_planes(&mut lidar_buf, b, plane)
            .into_iter()
            .zip(frame_planes(&mut map_buf, b, plane))
            .collect();
        planes.par_iter_mut().zip(times.par_iter().zip(&poses)).for_each(|((lp, mp), (&t, &sdv))| {
            if lidar_c > 0 {
                rasterize_lidar_into(log, t, r, lp);
            }
            if let (true, Some(map)) = (map_c > 0, map) {
                rasterize_map_into(map, sdv, &r.input, mp);
                for p in mp.iter_mut() {
                    crate::raster::quantize_map_in_place(p);
                }
            }
        });
        drop(planes);
        let shape = |c| (c, b, r.input.rows, r.input.cols);
        let lidar = (lidar_c > 0).then(|| Input::new(lidar_buf, shape(lidar_c)));
        let map_t = (map_c > 0).then(|| Input::new(map_buf, shape(map_c)));
        Batch { times, poses, lidar, map: map_t }
    }

    /// The network on a rasterized batch, and each frame's grids (and stored embeddings
    /// when `keep`).
    fn tag_batch(
        &self,
        log: &Log,
        batch: Batch<'_>,
        keep: bool,
    ) -> Result<(Vec<TaggedFrame>, Option<Vec<FrameEmbeddings>>), crate::model::Error> {
        let net = &self.checkpoint.net;
        let r = &net.raster;
        let map = log.map.as_ref();
        let Batch { times, poses, lidar, map: map_t } = batch;
        let b = times.len();
        let attrs = net.attributes();
        let offsets: Vec<f32> = attrs.iter().map(|&a| net.logit_offset(a)).collect();
        let g = r.output;
        let pixels = g.rows * g.cols;
        let tau = self.vehicle_threshold();
        // Per frame, in parallel: the reported grids and what stored embeddings keep.
        let per_frame = |e_flat: &[f32], v_flat: &[f32]| -> Vec<(TaggedFrame, Option<FrameEmbeddings>)> {
            (0..b)
                .into_par_iter()
                .map(|j| {
                    let sdv = poses[j];
                    // Every region when stored embeddings are kept (they record which
                    // regions hold each pixel), else only what post-processing needs.
                    let masks = keep.then(|| all_region_masks(&g, sdv, map));
                    let intersections =
                        match masks.as_ref().and_then(|m| m.iter().find(|(r, _)| *r == Region::Intersection))
                        {
                            Some((_, m)) => m.clone(),
                            None => crate::regions::region_mask(Region::Intersection, &g, sdv, map),
                        };
                    let grids: Vec<Grid> = attrs
                        .iter()
                        .enumerate()
                        .map(|(k, &a)| match map {
                            Some(map)
                                if self.map_tags == MapTags::Rule && a.group() == AttributeGroup::Map =>
                            {
                                crate::labels::map_tag_grid(&g, sdv, map, a)
                            }
                            _ => {
                                let raw = &v_flat[(k * b + j) * pixels..][..pixels];
                                Grid {
                                    rows: g.rows,
                                    cols: g.cols,
                                    data: post_process(a, raw, offsets[k], &intersections),
                                }
                            }
                        })
                        .collect();
                    let grids = AttributeGrids { attributes: attrs.to_vec(), grids };
                    let kept = masks.map(|masks| {
                        FrameEmbeddings::from_frame(
                            times[j],
                            e_flat,
                            j,
                            b,
                            &g,
                            &grids,
                            &intersections,
                            &masks,
                            tau,
                        )
                    });
                    (TaggedFrame { time: times[j], sdv, grids, footprints: None }, kept)
                })
                .collect()
        };
        // E at the precision stored embeddings keep, and V = E . a of it for every attribute
        // and frame (out of the fused header's pass where it runs).
        let out = net.with_embed_and_values_f16(lidar, map_t, attrs, per_frame)?;
        let (frames, kept): (Vec<TaggedFrame>, Vec<Option<FrameEmbeddings>>) = out.into_iter().unzip();
        Ok((frames, keep.then(|| kept.into_iter().flatten().collect())))
    }
}

/// V (the network's values, [`crate::model::EmbeddingNet::values`]) to what the tagger
/// reports: discrete tags as probabilities after the calibration's logit offset
/// ([`crate::model::EmbeddingNet::logit_offset`]), map tags only inside intersections,
/// densities through a ReLU (counts per cell cannot be negative: a background of exact
/// zeros instead of noise that sums to phantom actors over a region), speed as it is.
pub fn post_process(a: Attribute, raw: &[f32], logit_offset: f32, intersections: &Mask) -> Vec<f32> {
    match (a.kind(), a.group()) {
        (AttributeKind::Discrete, AttributeGroup::Map) => raw
            .iter()
            .zip(&intersections.data)
            .map(|(&x, &inside)| if inside { sigmoid(x - logit_offset) } else { 0.0 })
            .collect(),
        (AttributeKind::Discrete, _) => raw.iter().map(|&x| sigmoid(x - logit_offset)).collect(),
        (AttributeKind::Density, _) => raw.iter().map(|&x| x.max(0.0)).collect(),
        (AttributeKind::Continuous, _) => raw.to_vec(),
    }
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl Tagger for LearnedTagger {
    fn name(&self) -> &str {
        "learned"
    }

    fn attributes(&self) -> &[Attribute] {
        self.checkpoint.net.attributes()
    }

    fn grid(&self) -> BevGrid {
        self.checkpoint.net.raster.output
    }

    fn needs_lidar(&self) -> bool {
        self.checkpoint.net.config.use_lidar
    }

    fn vehicle_threshold(&self) -> f32 {
        self.checkpoint
            .net
            .calibration
            .as_ref()
            .and_then(|c| c.vehicle_threshold)
            .unwrap_or_else(|| crate::labels::vehicle_cell_threshold(&self.grid()))
    }

    fn model_id(&self) -> Option<String> {
        Some(self.checkpoint.meta.backbone_id.clone())
    }

    fn map_tags(&self) -> Option<MapTags> {
        Some(self.map_tags)
    }

    fn model_for(&self, log: &Log) -> Option<String> {
        Some(self.for_log(log).checkpoint.meta.backbone_id.clone())
    }

    fn vehicle_threshold_for(&self, log: &Log) -> f32 {
        self.for_log(log).vehicle_threshold()
    }

    fn tag(&self, log: &Log) -> Result<Vec<TaggedFrame>, TagError> {
        let mut frames = Vec::new();
        self.tag_batches(log, false, &mut |mut f| frames.append(&mut f))?;
        Ok(frames)
    }

    fn tag_keeping_embeddings(&self, log: &Log) -> Result<(Vec<TaggedFrame>, Option<Vec<u8>>), TagError> {
        let mut frames = Vec::new();
        let stored = self.tag_batches(log, true, &mut |mut f| frames.append(&mut f))?;
        Ok((frames, stored))
    }

    fn skipped(&self, log: &Log) -> Skipped {
        let t = self.for_log(log);
        t.taggable(log, &LearnedTagger::times(log)).1
    }

    fn tag_batches(
        &self,
        log: &Log,
        keep_embeddings: bool,
        sink: &mut dyn FnMut(Vec<TaggedFrame>),
    ) -> Result<Option<Vec<u8>>, TagError> {
        if self.drops_map_tags(log) {
            // Another backbone's embeddings could not be retagged with this index's
            // attribute embeddings: none are kept for such a log.
            let t = self.for_log(log);
            t.run_batches(log, &LearnedTagger::times(log), false, &mut |mut frames| {
                without_map_tags(&mut frames);
                sink(frames)
            })?;
            return Ok(None);
        }
        let stored = self.run_batches(log, &LearnedTagger::times(log), keep_embeddings, sink)?;
        Ok(stored.map(|s| s.to_bytes()))
    }
}

/// Leaves out the map tags (three-way, four-way) of frames tagged without a map: whatever
/// the LiDAR-only network says of them, the map is what defines them.
fn without_map_tags(frames: &mut [TaggedFrame]) {
    for f in frames {
        let g = &mut f.grids;
        (g.attributes, g.grids) = std::mem::take(&mut g.attributes)
            .into_iter()
            .zip(std::mem::take(&mut g.grids))
            .filter(|(a, _)| a.group() != AttributeGroup::Map)
            .unzip();
    }
}
