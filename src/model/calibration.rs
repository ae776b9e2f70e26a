//! The decision offsets `sdvsearch calibrate` chooses on held-out logs, stored with a
//! checkpoint ([`Calibration`], one [`AttributeCalibration`] per discrete attribute).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::labels::Attribute;

/// Per discrete attribute, a logit offset subtracted from V before the sigmoid, so that
/// a pooled probability of 0.5 is the decision threshold that maximized F1 on the
/// calibration logs (max pooling commutes with the shift, so this is exactly a
/// per-attribute threshold on the pooled score). Not part of the backbone: stored
/// embeddings stay valid.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The command that chose the offsets.
    pub command: String,
    /// Logs and timesteps it saw.
    pub logs: usize,
    pub frames: usize,
    pub attributes: BTreeMap<Attribute, AttributeCalibration>,
    /// The vehicle density on a cell at which the tagger reads its vehicle tags
    /// ([`crate::tagger::Tagger::vehicle_threshold`]), chosen with the offsets; `None`:
    /// the ground truth's ([`crate::labels::vehicle_cell_threshold`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle_threshold: Option<f32>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AttributeCalibration {
    /// Subtracted from V before the sigmoid.
    pub logit_offset: f32,
    /// The uncalibrated pooled probability that became 0.5.
    pub threshold: f32,
    /// F1 (percent, every region's decisions together) on the calibration logs at the
    /// uncalibrated 0.5 and at the chosen threshold.
    pub f1_before: f64,
    pub f1_after: f64,
    /// Of those decisions, the percentage the chosen threshold makes positive, and the
    /// percentage truly positive (0 in checkpoints calibrated before these were recorded).
    #[serde(default)]
    pub positive_pct: f64,
    #[serde(default)]
    pub truth_pct: f64,
}

impl AttributeCalibration {
    /// F1 (percent) of calling every decision positive, the score a threshold below every
    /// pooled score gets: a chosen threshold no better than this has found no skill.
    pub fn f1_always_positive(&self) -> f64 {
        let p = self.truth_pct / 100.0;
        if p > 0.0 {
            100.0 * 2.0 * p / (1.0 + p)
        } else {
            0.0
        }
    }

    /// Whether the chosen threshold is no better (within 1 point of F1) than calling
    /// every decision positive: the model found nothing that tells the tag's decisions
    /// apart on the calibration logs.
    pub fn no_skill(&self) -> bool {
        self.truth_pct > 0.0 && self.f1_after <= self.f1_always_positive() + 1.0
    }
}

impl Calibration {
    pub fn offset(&self, a: Attribute) -> f32 {
        self.attributes.get(&a).map_or(0.0, |c| c.logit_offset)
    }
}
