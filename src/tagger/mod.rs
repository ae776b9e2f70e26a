//! Taggers: whatever turns a log into per-timestep, per-attribute value grids V on the BEV
//! grid. The indexer runs any [`Tagger`] and does not care which.
//!
//! [`TrackTagger`] computes V from a log's actor tracks and map with the ground-truth rules
//! of [`crate::labels`]: on ground-truth tracks it is the upper bound of what a tagger can
//! do; on a perception system's tracks it is the heuristic baseline. Pure: no IO.

mod learned;
pub mod stored;
mod track;

pub use learned::{sigmoid, LearnedTagger};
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
    /// The vehicle density on a cell at which pooling counts a vehicle as present there
    /// and reads the vehicle tags ([`crate::pool`]): [`crate::labels::vehicle_cell_threshold`]
    /// for a tagger that draws boxes; a learned tagger's calibration may choose another.
    fn vehicle_threshold(&self) -> f32 {
        crate::labels::vehicle_cell_threshold(&self.grid())
    }
    /// One frame per timestep of the log, in time order.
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

/// Frames per batch of [`Tagger::tag_batches`] for taggers without a batch of their own.
pub const FRAMES_PER_BATCH: usize = 64;
