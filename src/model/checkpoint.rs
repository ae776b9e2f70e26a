//! Checkpoints: a directory with the weights in `model.safetensors` and, beside them,
//! `model.json` (the [`ModelConfig`], the attribute order of A, the backbone's identity and
//! how it was trained). The repository's default checkpoint is compiled into the binary
//! ([`Checkpoint::default_model`]), so a fresh clone tags without training first.
//!
//! The backbone identity is a hash of every parameter but A: two checkpoints with the same
//! identity produce the same E, which is what lets `index retag` reuse stored embeddings.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::{EmbeddingNet, ModelConfig};
use crate::labels::Attribute;

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const META_FILE: &str = "model.json";

/// The shipped default, trained by the command in `docs/RESULTS.md`.
static DEFAULT_WEIGHTS: &[u8] = include_bytes!("../../assets/model/model.safetensors");
static DEFAULT_META: &str = include_str!("../../assets/model/model.json");
/// The shipped LiDAR-only model (the input ablation's, calibrated; docs/RESULTS.md), which
/// the learned tagger runs on logs without an HD map.
static LIDAR_ONLY_WEIGHTS: &[u8] = include_bytes!("../../assets/models/lidar-only/model.safetensors");
static LIDAR_ONLY_META: &str = include_str!("../../assets/models/lidar-only/model.json");

/// How a checkpoint was made (informational; stored in `model.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingRecord {
    /// The command line.
    pub command: String,
    pub seed: u64,
    /// Optimizer steps taken in total (both stages).
    pub steps: u64,
    /// Frames the training set had.
    pub frames: usize,
    /// Logs the training set came from.
    pub logs: usize,
    /// The checkpoint this one started from, if any (`--from`: continual learning;
    /// `--init`: a further run on all weights).
    pub from: Option<String>,
    /// Wall-clock seconds spent training.
    pub seconds: f64,
    /// Mean loss over the last 50 steps.
    pub final_loss: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    pub config: ModelConfig,
    /// The attributes of A's rows, in order.
    pub attributes: Vec<Attribute>,
    /// Hash of every parameter but A (hex).
    pub backbone_id: String,
    pub training: TrainingRecord,
    /// Decision offsets of discrete tags (`sdvsearch calibrate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<super::Calibration>,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {what}")]
    Io { path: PathBuf, what: String },
    #[error("{path}: not a checkpoint: {what}")]
    Invalid { path: PathBuf, what: String },
}

/// A loaded checkpoint: its metadata and the network.
pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub net: EmbeddingNet,
    /// Where it came from (`<default>` for the compiled-in one).
    pub source: String,
}

impl Checkpoint {
    /// Reads a checkpoint directory (or the `model.safetensors` inside one).
    pub fn load(path: &Path) -> Result<Checkpoint, CheckpointError> {
        let dir = if path.is_file() { path.parent().unwrap_or(Path::new(".")) } else { path };
        let io =
            |p: &Path, e: std::io::Error| CheckpointError::Io { path: p.to_path_buf(), what: e.to_string() };
        let meta_path = dir.join(META_FILE);
        let weights_path = dir.join(WEIGHTS_FILE);
        let meta = std::fs::read_to_string(&meta_path).map_err(|e| io(&meta_path, e))?;
        let weights = std::fs::read(&weights_path).map_err(|e| io(&weights_path, e))?;
        Checkpoint::from_bytes(&meta, &weights, dir)
    }

    /// The compiled-in default checkpoint.
    pub fn default_model() -> Result<Checkpoint, CheckpointError> {
        Checkpoint::from_bytes(DEFAULT_META, DEFAULT_WEIGHTS, Path::new("<default>"))
    }

    /// The compiled-in LiDAR-only checkpoint, for logs without an HD map.
    pub fn lidar_only_model() -> Result<Checkpoint, CheckpointError> {
        Checkpoint::from_bytes(LIDAR_ONLY_META, LIDAR_ONLY_WEIGHTS, Path::new("<lidar-only>"))
    }

    /// `--checkpoint` if given, else the default.
    pub fn load_or_default(path: Option<&Path>) -> Result<Checkpoint, CheckpointError> {
        match path {
            Some(p) => Checkpoint::load(p),
            None => Checkpoint::default_model(),
        }
    }

    fn from_bytes(meta: &str, weights: &[u8], source: &Path) -> Result<Checkpoint, CheckpointError> {
        let invalid = |what: String| CheckpointError::Invalid { path: source.to_path_buf(), what };
        let meta: CheckpointMeta =
            serde_json::from_str(meta).map_err(|e| invalid(format!("{META_FILE}: {e}")))?;
        let tensors = candle_core::safetensors::load_buffer(weights, &Device::Cpu)
            .map_err(|e| invalid(format!("{WEIGHTS_FILE}: {e}")))?;
        let tensors: BTreeMap<String, Tensor> = tensors.into_iter().collect();
        let mut net = EmbeddingNet::from_tensors(meta.config.clone(), meta.attributes.clone(), &tensors)
            .map_err(|e| invalid(format!("{WEIGHTS_FILE}: {e}")))?;
        net.calibration = meta.calibration.clone();
        let id = backbone_id(&net).map_err(|e| invalid(e.to_string()))?;
        if id != meta.backbone_id {
            return Err(invalid(format!(
                "the weights' backbone hash {id} differs from the recorded {}",
                meta.backbone_id
            )));
        }
        Ok(Checkpoint { meta, net, source: source.display().to_string() })
    }

    /// A short description for logs and the index manifest.
    pub fn describe(&self) -> String {
        format!(
            "{} ({}, De {}, inputs {}, backbone {})",
            self.source,
            self.meta.config.raster,
            self.meta.config.embedding_dim,
            self.meta.config.inputs_name(),
            &self.meta.backbone_id
        )
    }
}

/// Writes a network as a checkpoint directory (created if needed). Files are written
/// beside their final names and renamed, so a killed save leaves the old checkpoint.
///
/// The calibration saved is the network's ([`EmbeddingNet::calibration`]).
pub fn save(net: &EmbeddingNet, dir: &Path, training: TrainingRecord) -> anyhow::Result<CheckpointMeta> {
    std::fs::create_dir_all(dir)?;
    let meta = CheckpointMeta {
        format: 1,
        config: net.config.clone(),
        attributes: net.attributes().to_vec(),
        backbone_id: backbone_id(net)?,
        training,
        calibration: net.calibration.clone(),
    };
    let tensors: HashMap<String, Tensor> =
        net.params().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    let tmp = dir.join(format!("{WEIGHTS_FILE}.tmp"));
    candle_core::safetensors::save(&tensors, &tmp)?;
    std::fs::rename(&tmp, dir.join(WEIGHTS_FILE))?;
    let tmp = dir.join(format!("{META_FILE}.tmp"));
    std::fs::write(&tmp, serde_json::to_string_pretty(&meta)? + "\n")?;
    std::fs::rename(&tmp, dir.join(META_FILE))?;
    Ok(meta)
}

/// FNV-1a 64 over every backbone parameter's name and little-endian f32 bytes, in name
/// order.
pub fn backbone_id(net: &EmbeddingNet) -> candle_core::Result<String> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for (name, var) in net.params() {
        if name.starts_with("attribute.") {
            continue;
        }
        eat(name.as_bytes());
        for v in var.flatten_all()?.to_vec1::<f32>()? {
            eat(&v.to_le_bytes());
        }
    }
    Ok(format!("{h:016x}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn save_then_load_gives_the_same_network() {
        let dir = tempfile::tempdir().unwrap();
        let net = EmbeddingNet::new(ModelConfig::small(), Attribute::ALL, 5).unwrap();
        let meta = save(&net, dir.path(), TrainingRecord { seed: 5, ..Default::default() }).unwrap();
        let back = Checkpoint::load(dir.path()).unwrap();
        assert_eq!(back.meta, meta);
        for (name, v) in net.params() {
            let a: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = back.net.params()[name].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(a, b, "{name}");
        }
        // A tampered weight file is refused with the file named.
        std::fs::write(dir.path().join(WEIGHTS_FILE), b"not safetensors").unwrap();
        let err = Checkpoint::load(dir.path()).err().unwrap().to_string();
        assert!(err.contains("model.safetensors"), "{err}");
    }

    #[test]
    fn the_default_checkpoint_loads() {
        let c = Checkpoint::default_model().unwrap();
        assert_eq!(c.meta.config.raster, "paper");
        assert!(c.net.attributes().len() >= 15);
    }
}
