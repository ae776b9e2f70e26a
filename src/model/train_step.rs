//! Training's use of the network, for `train` (which names no tensor type): a batch's
//! inputs as plain values ([`Input`]), Adam with its moments saved beside the checkpoint
//! ([`Adam`]), and one step (forward with the trace kept, the loss, the network's own
//! backward pass, Adam: [`train_step`]). The step is the one `train` ran itself before.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Result, Tensor, Var};

use super::loss::{loss_and_grad, LossConfig, LossParts};
use super::net::attribute_param;
use super::EmbeddingNet;
use crate::labels::Attribute;

/// One input of the network for a batch of frames, as plain values: `(C, B, H, W)`,
/// row-major (`channels` planes per frame, each `rows x cols`, channel-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Input {
    pub values: Vec<f32>,
    /// `(C, B, H, W)`.
    pub shape: (usize, usize, usize, usize),
}

impl Input {
    pub fn new(values: Vec<f32>, shape: (usize, usize, usize, usize)) -> Input {
        Input { values, shape }
    }

    /// The tensor the network reads (the values moved, not copied). An error when the
    /// values are not `C B H W` of them.
    pub fn into_tensor(self) -> Result<Tensor> {
        Tensor::from_vec(self.values, self.shape, &Device::Cpu)
    }
}

/// Adam with bias correction; moments by parameter name.
#[derive(Default)]
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    moments: BTreeMap<String, (Tensor, Tensor, u64)>,
}

impl Adam {
    pub fn new() -> Adam {
        Adam { beta1: 0.9, beta2: 0.999, eps: 1e-8, moments: BTreeMap::new() }
    }

    pub fn step(&mut self, vars: &[(String, Var)], grads: &BTreeMap<String, Tensor>, lr: f64) -> Result<()> {
        for (name, var) in vars {
            let Some(g) = grads.get(name) else { continue };
            let (m, v, t) = match self.moments.remove(name) {
                Some(x) => x,
                None => (g.zeros_like()?, g.zeros_like()?, 0),
            };
            let t = t + 1;
            let m = ((m * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            let v = ((v * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let mhat = (&m / (1.0 - self.beta1.powi(t as i32)))?;
            let vhat = (&v / (1.0 - self.beta2.powi(t as i32)))?;
            let update = (mhat / (vhat.sqrt()? + self.eps)?)?;
            var.set(&(var.as_tensor() - (update * lr)?)?.detach())?;
            self.moments.insert(name.clone(), (m.detach(), v.detach(), t));
        }
        Ok(())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors = std::collections::HashMap::new();
        for (name, (m, v, t)) in &self.moments {
            tensors.insert(format!("m.{name}"), m.clone());
            tensors.insert(format!("v.{name}"), v.clone());
            tensors.insert(format!("t.{name}"), Tensor::new(&[*t as f32], m.device())?);
        }
        let tmp = path.with_extension("tmp");
        candle_core::safetensors::save(&tensors, &tmp)?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Adam> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
        let mut adam = Adam::new();
        for (key, m) in &tensors {
            let Some(name) = key.strip_prefix("m.") else { continue };
            let v = tensors.get(&format!("v.{name}"));
            let t = tensors.get(&format!("t.{name}"));
            if let (Some(v), Some(t)) = (v, t) {
                let t = t.to_vec1::<f32>()?[0] as u64;
                adam.moments.insert(name.to_string(), (m.clone(), v.clone(), t));
            }
        }
        Ok(adam)
    }
}

/// One step's batch: its attributes, inputs, targets and masks (`(attributes, B, H, W)`,
/// flattened).
pub struct StepBatch {
    pub attributes: Vec<Attribute>,
    pub lidar: Input,
    pub map: Input,
    pub targets: Vec<f32>,
    pub masks: Vec<f32>,
}

/// How a step trains: the loss, whether the backbone is frozen (only the batch's rows of A
/// train), the learning rate.
#[derive(Clone, Copy, Debug)]
pub struct StepSettings<'a> {
    pub loss: &'a LossConfig,
    pub freeze_backbone: bool,
    pub lr: f64,
}

/// One training step on `batch`: the forward pass, the loss, the network's own backward
/// pass ([`super::backprop`], not candle's autograd) and Adam.
pub fn train_step(
    net: &EmbeddingNet,
    adam: &mut Adam,
    batch: StepBatch,
    settings: StepSettings<'_>,
) -> Result<LossParts> {
    let StepBatch { attributes: attrs, lidar, map, targets, masks } = batch;
    let (lidar, map) = (lidar.into_tensor()?, map.into_tensor()?);
    let trace = net.forward_traced(Some(&lidar), Some(&map), &attrs)?;
    let (parts, grad_v) = loss_and_grad(trace.values(), targets, masks, &attrs, settings.loss)?;
    let grads = trace.backward(net, &grad_v, !settings.freeze_backbone)?;
    let mut trainable: Vec<(String, Var)> = Vec::new();
    for (name, var) in net.params() {
        let is_row = name.starts_with("attribute.");
        let row_trained = attrs.iter().any(|&a| attribute_param(a) == *name);
        if (is_row && row_trained) || (!is_row && !settings.freeze_backbone) {
            trainable.push((name.clone(), var.clone()));
        }
    }
    adam.step(&trainable, &grads, settings.lr)?;
    Ok(parts)
}
