//! Training the universal embedding network (`sdvsearch train`; Segal et al., section 3.3).
//!
//! - **Task balancing**: each batch slot samples an attribute uniformly, then a frame with a
//!   positive for it ([`dataset::Sample::positives`]); the loss covers every attribute of
//!   the stage on the sampled frames.
//! - **Two stages**: densities first (the backbone and the density rows of A), then every
//!   attribute. Each stage has a linear warm-up then a cosine decay of the learning rate.
//! - **Adam** ([`crate::model::Adam`]), implemented so that its moments are saved with the
//!   checkpoint.
//! - **Resume**: the output directory holds the checkpoint, the optimizer's moments and
//!   the step; training continues from there and takes exactly the steps an uninterrupted
//!   run would (the batch of step `s` depends only on the seed and `s`).
//! - **Continual learning**: with a frozen backbone, only the new rows of A are trained.
//!
//! IO: reads the training logs (through [`dataset`]), reads and writes frames files
//! ([`frames`]) and writes the output directory.

pub mod augment;
pub mod dataset;
pub mod frames;

use std::path::Path;
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

pub use augment::Augment;
pub use dataset::Dataset;

use crate::labels::{Attribute, AttributeKind};
use crate::model::{
    checkpoint, train_step, Adam, EmbeddingNet, LossConfig, LossParts, StepBatch, StepSettings,
    TrainingRecord,
};

pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub const TRAINER_FILE: &str = "trainer.json";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub seed: u64,
    pub batch: usize,
    pub lr: f64,
    pub warmup_steps: usize,
    /// Final learning rate as a fraction of `lr`.
    pub final_lr_fraction: f64,
    /// Steps of stage 1 (densities only); 0 skips it.
    pub stage1_steps: usize,
    /// Steps of stage 2 (every attribute in `attributes`).
    pub stage2_steps: usize,
    /// The attributes trained (stage 2; stage 1 takes the densities among them).
    pub attributes: Vec<Attribute>,
    /// Train only the rows of A for `attributes` (continual learning).
    pub freeze_backbone: bool,
    pub loss: LossConfig,
    pub save_every: usize,
    /// Training-time augmentation ([`augment`]); none in runs from before it existed.
    #[serde(default)]
    pub augment: Augment,
}

impl TrainConfig {
    pub fn total_steps(&self) -> usize {
        self.stage1_steps + self.stage2_steps
    }

    /// The stage of a step: (1 or 2, step within the stage, the stage's length).
    fn stage_of(&self, step: usize) -> (u8, usize, usize) {
        if step < self.stage1_steps {
            (1, step, self.stage1_steps)
        } else {
            (2, step - self.stage1_steps, self.stage2_steps)
        }
    }

    /// The learning rate at a step within a stage: linear warm-up, then cosine decay to
    /// `final_lr_fraction * lr`.
    pub fn learning_rate(&self, step_in_stage: usize, stage_len: usize) -> f64 {
        let warm = self.warmup_steps.min(stage_len / 4).max(1);
        if step_in_stage < warm {
            return self.lr * (step_in_stage + 1) as f64 / warm as f64;
        }
        let p = (step_in_stage - warm) as f64 / (stage_len - warm).max(1) as f64;
        let lo = self.lr * self.final_lr_fraction;
        lo + (self.lr - lo) * 0.5 * (1.0 + (std::f64::consts::PI * p.min(1.0)).cos())
    }

    fn stage_attributes(&self, stage: u8) -> Vec<Attribute> {
        match stage {
            1 => self.attributes.iter().copied().filter(|a| a.kind() == AttributeKind::Density).collect(),
            _ => self.attributes.clone(),
        }
    }
}

/// What the trainer saves beside the checkpoint to resume.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainerState {
    /// Steps done.
    step: usize,
    config: TrainConfig,
    seconds: f64,
    recent_losses: Vec<f64>,
}

/// One step's report, for the progress bar.
#[derive(Clone, Copy, Debug)]
pub struct StepReport {
    pub step: usize,
    pub total: usize,
    pub stage: u8,
    pub lr: f64,
    pub loss: LossParts,
    pub seconds: f64,
}

/// What a training run did.
#[derive(Clone, Debug)]
pub struct TrainSummary {
    pub steps: usize,
    pub resumed_from: usize,
    /// Training time of the whole run, every resumed piece included.
    pub seconds: f64,
    /// Training time of this invocation's steps (`steps - resumed_from` of them).
    pub seconds_here: f64,
    pub final_loss: f64,
}

/// The batch of a step: for each slot an attribute (uniformly among those with positive
/// frames), then one of its positive frames.
pub fn sample_batch(
    seed: u64,
    step: usize,
    batch: usize,
    frames_by_attribute: &[(Attribute, Vec<usize>)],
) -> Vec<usize> {
    let mut rng =
        rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ (step as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    (0..batch)
        .filter_map(|_| {
            let (_, frames) = frames_by_attribute.choose(&mut rng)?;
            frames.choose(&mut rng).copied()
        })
        .collect()
}

/// Trains `net` on `data` into the checkpoint directory `out`. With `resume` and a
/// trainer state in `out`, continues from it (the state's config must match `cfg`).
/// `stop_after` ends this run after that many steps (saved; resume later).
#[allow(clippy::too_many_arguments)]
pub fn train(
    net: &mut EmbeddingNet,
    data: &Dataset,
    cfg: &TrainConfig,
    out: &Path,
    resume: bool,
    stop_after: Option<usize>,
    record: TrainingRecord,
    on_step: &mut dyn FnMut(&StepReport),
) -> anyhow::Result<TrainSummary> {
    std::fs::create_dir_all(out)?;
    let state_path = out.join(TRAINER_FILE);
    let mut adam = Adam::new();
    let mut start = 0;
    let mut seconds_before = 0.0;
    let mut recent: Vec<f64> = Vec::new();
    if resume && state_path.exists() {
        let state: TrainerState = serde_json::from_str(&std::fs::read_to_string(&state_path)?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", state_path.display()))?;
        if state.config != *cfg {
            anyhow::bail!(
                "{}: the run there was started with other settings ({}); train into a new --out or drop --resume",
                state_path.display(),
                setting_differences(&state.config, cfg)
            );
        }
        let ckpt = crate::model::Checkpoint::load(out)?;
        *net = ckpt.net;
        adam = Adam::load(&out.join(OPTIMIZER_FILE))?;
        start = state.step;
        seconds_before = state.seconds;
        recent = state.recent_losses;
    }
    for &a in &cfg.attributes {
        if !net.attributes().contains(&a) {
            anyhow::bail!("the network has no embedding for `{a}` (add it with --add)");
        }
    }
    let frames_for = |stage: u8| -> Vec<(Attribute, Vec<usize>)> {
        cfg.stage_attributes(stage)
            .into_iter()
            .map(|a| (a, data.frames_with(a)))
            .filter(|(_, f)| !f.is_empty())
            .collect()
    };
    let stage_frames = [frames_for(1), frames_for(2)];
    if stage_frames[1].is_empty() {
        anyhow::bail!("no training frame has a positive for any of the attributes trained");
    }
    let t0 = Instant::now();
    let total = cfg.total_steps();
    let save =
        |net: &EmbeddingNet, adam: &Adam, step: usize, recent: &[f64], seconds: f64| -> anyhow::Result<()> {
            let mut rec = record.clone();
            rec.steps = step as u64;
            rec.seconds = seconds;
            rec.final_loss = mean(recent);
            checkpoint::save(net, out, rec)?;
            adam.save(&out.join(OPTIMIZER_FILE))?;
            let state = TrainerState { step, config: cfg.clone(), seconds, recent_losses: recent.to_vec() };
            let tmp = state_path.with_extension("tmp");
            std::fs::write(&tmp, serde_json::to_string_pretty(&state)?)?;
            std::fs::rename(&tmp, &state_path)?;
            Ok(())
        };
    let end = stop_after.map_or(total, |n| (start + n).min(total));
    // A step's batch: its attributes, inputs, targets and masks (none for a step with
    // nothing to train: stage 1 without densities). Which frames depends on the seed and
    // the step alone.
    let draw = |step: usize| -> anyhow::Result<Option<StepBatch>> {
        let (stage, _, _) = cfg.stage_of(step);
        let frames = &stage_frames[usize::from(stage - 1)];
        let attrs: Vec<Attribute> = frames.iter().map(|(a, _)| *a).collect();
        if attrs.is_empty() {
            return Ok(None);
        }
        let batch = sample_batch(cfg.seed, step, cfg.batch, frames);
        let (mut lidar, mut map) = data.inputs(&batch)?;
        let (mut targets, mut masks) = data.targets(&batch, &attrs)?;
        let r = &data.raster;
        cfg.augment.apply(
            cfg.seed,
            step,
            &r.input,
            &r.output,
            &mut lidar,
            &mut map,
            &attrs,
            &mut targets,
            &mut masks,
        );
        Ok(Some(StepBatch { attributes: attrs, lidar, map, targets, masks }))
    };
    // The batch of the step to come; an error drawing it surfaces at that step, after this
    // one is recorded (and saved, if it is a saving step).
    let mut next = if start < end { draw(start) } else { Ok(None) };
    for step in start..end {
        let (stage, in_stage, stage_len) = cfg.stage_of(step);
        let lr = cfg.learning_rate(in_stage, stage_len);
        let drawn = std::mem::replace(&mut next, Ok(None))?;
        // The next step's batch is drawn on a thread of its own while this step trains:
        // the network's parallel passes leave the cores idle where they join.
        let (trained, upcoming) = std::thread::scope(|scope| {
            let upcoming = (step + 1 < end).then(|| scope.spawn(|| draw(step + 1)));
            let settings = StepSettings { loss: &cfg.loss, freeze_backbone: cfg.freeze_backbone, lr };
            let trained = drawn.map(|b| train_step(net, &mut adam, b, settings).map_err(anyhow::Error::from));
            (trained, upcoming.map(|h| h.join()))
        });
        next = match upcoming {
            Some(Ok(drawn)) => drawn,
            Some(Err(_)) => Err(anyhow::anyhow!("drawing the batch of step {} panicked", step + 2)),
            None => Ok(None),
        };
        let Some(parts) = trained.transpose()? else { continue };
        recent.push(parts.total);
        if recent.len() > 50 {
            recent.remove(0);
        }
        let seconds = seconds_before + t0.elapsed().as_secs_f64();
        on_step(&StepReport { step: step + 1, total, stage, lr, loss: parts, seconds });
        let done = step + 1 == end;
        if done || (cfg.save_every > 0 && (step + 1) % cfg.save_every == 0) {
            save(net, &adam, step + 1, &recent, seconds)?;
        }
    }
    Ok(TrainSummary {
        steps: end,
        resumed_from: start,
        seconds: seconds_before + t0.elapsed().as_secs_f64(),
        seconds_here: t0.elapsed().as_secs_f64(),
        final_loss: mean(&recent),
    })
}

fn mean(x: &[f64]) -> f64 {
    if x.is_empty() {
        0.0
    } else {
        x.iter().sum::<f64>() / x.len() as f64
    }
}

/// The settings in which two training configs differ, as `name: old there, new here`
/// (nested settings by their path, `loss.density_beta`).
fn setting_differences<T: Serialize>(there: &T, here: &T) -> String {
    fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let null = serde_json::Value::Null;
                    let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                    walk(&p, x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null), out);
                }
            }
            _ if a != b => out.push(format!("{path}: {a} there, {b} here")),
            _ => {}
        }
    }
    let (a, b) = (serde_json::to_value(there), serde_json::to_value(here));
    let mut out = Vec::new();
    if let (Ok(a), Ok(b)) = (a, b) {
        walk("", &a, &b, &mut out);
    }
    if out.is_empty() {
        "they serialize the same".into()
    } else {
        out.join("; ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn setting_differences_name_each_changed_setting() {
        let a = serde_json::json!({"save_every": 200, "lr": 0.001, "loss": {"beta": 0.125, "w": 1}});
        let b = serde_json::json!({"save_every": 100, "lr": 0.001, "loss": {"beta": 0.5, "w": 1}});
        assert_eq!(
            setting_differences(&a, &b),
            "loss.beta: 0.125 there, 0.5 here; save_every: 200 there, 100 here"
        );
        assert_eq!(setting_differences(&a, &a), "they serialize the same");
    }
}
