//! Taggers: whatever turns a log into per-timestep, per-attribute value grids V on the BEV
//! grid. The indexer runs any [`Tagger`] and does not care which.
//!
//! [`TrackTagger`] computes V from a log's actor tracks and map with the ground-truth rules
//! of [`crate::labels`]: on ground-truth tracks it is the upper bound of what a tagger can
//! do; on a perception system's tracks it is the heuristic baseline. Pure: no IO.

mod learned;
pub mod stored;
mod track;

pub use learned::{sigmoid, LearnedTagger, MapTags};
pub use track::TrackTagger;

use crate::labels::{Attribute, BevGrid, TaggedFrame};
use crate::log::read::ReadOptions;
use crate::log::Log;

#[derive(Debug, thiserror::Error)]
pub enum TagError {
    #[error("log {log_id}: {what}")]
    Unusable { log_id: String, what: String },
}

/// Produces V for every timestep of a log, for every attribute it knows.
pub trait Tagger: Send + Sync {
    /// A short name (`track`, `learned`), stored in the index beside the scores.
    fn name(&self) -> &str;
    /// The attributes this tagger produces, in its output order.
    fn attributes(&self) -> &[Attribute];
    /// The grid V is produced on.
    fn grid(&self) -> BevGrid;
    /// Whether [`Tagger::tag`] reads LiDAR sweeps (the indexer skips decoding them if not).
    fn needs_lidar(&self) -> bool {
        true
    }
    /// How to read a log for [`Tagger::tag`]: without decoding the sweeps where it does
    /// not need them.
    fn read_options(&self) -> ReadOptions {
        if self.needs_lidar() {
            ReadOptions::default()
        } else {
            ReadOptions::without_lidar()
        }
    }
    /// What identifies the model behind the scores beyond the name (the learned tagger's
    /// backbone hash), recorded in the index manifest.
    fn model_id(&self) -> Option<String> {
        None
    }
    /// Where a learned tagger's map tags (`three_way`, `four_way`) come from; None for a
    /// tagger without that choice. Recorded in the index manifest.
    fn map_tags(&self) -> Option<MapTags> {
        None
    }
    /// The model that tags this log, where a tagger picks one per log (the learned tagger
    /// tags a log without an HD map with its LiDAR-only model): recorded per log.
    fn model_for(&self, _log: &Log) -> Option<String> {
        self.model_id()
    }
    /// [`Tagger::vehicle_threshold`] of the model that tags this log.
    fn vehicle_threshold_for(&self, _log: &Log) -> f32 {
        self.vehicle_threshold()
    }
    /// The vehicle density on a cell at which pooling counts a vehicle as present there
    /// and reads the vehicle tags ([`crate::pool`]): [`crate::labels::vehicle_cell_threshold`]
    /// for a tagger that draws boxes; a learned tagger's calibration may choose another.
    fn vehicle_threshold(&self) -> f32 {
        crate::labels::vehicle_cell_threshold(&self.grid())
    }
    /// The timesteps of the log [`Tagger::tag`] leaves out, and why the first was: the
    /// learned tagger skips frames without their whole sweep history. None by default.
    fn skipped(&self, _log: &Log) -> Skipped {
        Skipped::default()
    }
    /// One frame per timestep of the log (but those [`Tagger::skipped`]), in time order.
    fn tag(&self, log: &Log) -> Result<Vec<TaggedFrame>, TagError>;
    /// [`Tagger::tag`], also returning the stored-embedding file of the log
    /// ([`stored::LogEmbeddings`]) for taggers that have embeddings.
    fn tag_keeping_embeddings(&self, log: &Log) -> Result<(Vec<TaggedFrame>, Option<Vec<u8>>), TagError> {
        Ok((self.tag(log)?, None))
    }
    /// [`Tagger::tag`] (or [`Tagger::tag_keeping_embeddings`] with `keep_embeddings`),
    /// handing the frames to `sink` in time order a batch at a time, so that the indexer
    /// never holds every frame's grids of a long log at once (a grid of every attribute per
    /// frame is about 1 MB, and a small file can hold many thousands of frames). Returns
    /// the stored embeddings. The default tags the whole log as one batch.
    fn tag_batches(
        &self,
        log: &Log,
        keep_embeddings: bool,
        sink: &mut dyn FnMut(Vec<TaggedFrame>),
    ) -> Result<Option<Vec<u8>>, TagError> {
        let (frames, stored) =
            if keep_embeddings { self.tag_keeping_embeddings(log)? } else { (self.tag(log)?, None) };
        sink(frames);
        Ok(stored)
    }
}

/// Timesteps a tagger left out of a log.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Skipped {
    /// Every timestep left out ...
    pub count: usize,
    /// ... of which these at the start of the log, before the first whole sweep history
    /// (expected: the first 1.8 s of any log) ...
    pub at_start: usize,
    /// ... and why the first of the others was (a dropped sweep, a missing pose).
    pub first: Option<String>,
}

impl Skipped {
    /// The timesteps left out after the log's start: what a gap in the log costs.
    pub fn in_gaps(&self) -> usize {
        self.count - self.at_start
    }
}

/// Frames per batch of [`Tagger::tag_batches`] for taggers without a batch of their own.
pub const FRAMES_PER_BATCH: usize = 64;
