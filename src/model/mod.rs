//! The universal embedding network (Segal et al., section 3.2), in candle.
//!
//! - Two independent backbones, one over the LiDAR occupancy and one over the map
//!   channels of [`crate::raster`]. Each has three or more stages (a stride-2 3x3
//!   convolution, then a 3x3 one), giving features at 1/2, 1/4, 1/8 (and 1/16, ...) of the
//!   input resolution; the `paper` preset has four (a receptive field of 91 input pixels,
//!   45 m).
//! - Every stage's features (both backbones) are upsampled (nearest) to the output grid
//!   (1/2 of the input: the paper's r = 2) and concatenated; a header of two 1x1
//!   convolutions (ReLU between) produces the embedding E with `embedding_dim` channels
//!   per output pixel. Fully convolutional: every output pixel sees all the frame's sweeps.
//!   The header's first 1x1 convolution over the concatenation is computed as the sum of
//!   one 1x1 convolution per stage, each at its stage's own resolution, upsampled and
//!   added ([`ops::merge`]): the same function (nearest upsampling commutes with a 1x1
//!   convolution) without materialising the concatenation or multiplying the coarse
//!   stages at full resolution.
//! - Each attribute has a learned embedding a (a row of A, `1 x embedding_dim`); its values
//!   are V = E . a per pixel, with nothing else learned per attribute (logits for discrete
//!   tags, values for speed, `relu(E . a)` for densities, which cannot be negative:
//!   [`crate::tagger::learned::post_process`]).
//!
//! Tensors are `(C, B, H, W)` (see [`ops`]). Pure: loading and saving weights is in
//! [`checkpoint`].

pub mod backprop;
mod calibration;
pub mod checkpoint;
mod config;
pub mod conv;
pub mod loss;
mod net;
pub mod ops;
mod surgery;
mod train_step;

pub use calibration::{AttributeCalibration, Calibration};
pub use checkpoint::{Checkpoint, CheckpointError, TrainingRecord};
pub use config::{ConfigError, Layer, ModelConfig};
pub use loss::{LossConfig, LossParts};
pub use net::EmbeddingNet;
pub use surgery::Widened;
pub use train_step::{train_step, Adam, Input, StepBatch, StepSettings};

/// The error of the network's operations (candle's), for the callers outside `model`,
/// which name no candle type.
pub type Error = candle_core::Error;
