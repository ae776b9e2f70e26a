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
pub mod checkpoint;
pub mod conv;
pub mod loss;
pub mod ops;
mod train_step;

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor, Var};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::labels::Attribute;
use crate::raster::RasterConfig;

pub use checkpoint::{Checkpoint, CheckpointError, TrainingRecord};
pub use loss::{LossConfig, LossParts};
pub use train_step::{train_step, Adam, Input, StepBatch, StepSettings};

/// The error of the network's operations (candle's), for the callers outside `model`,
/// which name no candle type.
pub type Error = candle_core::Error;

/// Stages per backbone: the header merges the first three exactly ([`ops::merge`]); each
/// stage past them is added into the one before it ([`ops::add_up2`]).
pub const MIN_STAGES: usize = 3;
pub const MAX_STAGES: usize = 6;

/// The network's shape. Stored beside the weights.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Rasterization preset: `paper` or `small` ([`RasterConfig`]).
    pub raster: String,
    /// De, channels of E (paper: 64).
    pub embedding_dim: usize,
    /// Channels of the LiDAR backbone's stages (at 1/2, 1/4, 1/8, ... of the input; at
    /// least 3 stages, as many as the map backbone's).
    pub lidar_widths: Vec<usize>,
    /// Channels of the map backbone's stages.
    pub map_widths: Vec<usize>,
    /// Channels of the header's hidden layer.
    pub header_width: usize,
    /// Which inputs the network reads (the input ablation turns one off).
    pub use_lidar: bool,
    pub use_map: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset `{0}` (expected `paper` or `small`)")]
    UnknownPreset(String),
    #[error("the network needs at least one input (LiDAR or map)")]
    NoInput,
    #[error(
        "output grid {rows} x {cols} must be a multiple of 4 (the header merges 1/1, 1/2 and 1/4 of it exactly)"
    )]
    GridNotDivisible { rows: usize, cols: usize },
    #[error("the backbones have {lidar} and {map} stages: they need the same number, {MIN_STAGES} to {MAX_STAGES}")]
    Stages { lidar: usize, map: usize },
    #[error("every layer needs at least one channel: {0} is 0")]
    ZeroWidth(&'static str),
}

impl ModelConfig {
    /// The paper's sizes: De = 64 on the `paper` raster preset.
    pub fn paper() -> ModelConfig {
        ModelConfig {
            raster: "paper".into(),
            embedding_dim: 64,
            lidar_widths: vec![32, 64, 128, 128],
            map_widths: vec![16, 32, 64, 64],
            header_width: 64,
            use_lidar: true,
            use_map: true,
        }
    }

    /// A tiny network on the `small` raster preset, for tests.
    pub fn small() -> ModelConfig {
        ModelConfig {
            raster: "small".into(),
            embedding_dim: 16,
            lidar_widths: vec![8, 16, 16, 16],
            map_widths: vec![4, 8, 8, 8],
            header_width: 16,
            use_lidar: true,
            use_map: true,
        }
    }

    pub fn preset(name: &str) -> std::result::Result<ModelConfig, ConfigError> {
        match name {
            "paper" => Ok(ModelConfig::paper()),
            "small" => Ok(ModelConfig::small()),
            other => Err(ConfigError::UnknownPreset(other.to_string())),
        }
    }

    pub fn raster_config(&self) -> std::result::Result<RasterConfig, ConfigError> {
        let cfg = match self.raster.as_str() {
            "paper" => RasterConfig::paper(),
            "small" => RasterConfig::small(),
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        };
        Ok(cfg)
    }

    pub fn validate(&self) -> std::result::Result<RasterConfig, ConfigError> {
        if !self.use_lidar && !self.use_map {
            return Err(ConfigError::NoInput);
        }
        let (lidar, map) = (self.lidar_widths.len(), self.map_widths.len());
        if lidar != map || !(MIN_STAGES..=MAX_STAGES).contains(&lidar) {
            return Err(ConfigError::Stages { lidar, map });
        }
        if self.lidar_widths.contains(&0) {
            return Err(ConfigError::ZeroWidth("a LiDAR stage's width"));
        }
        if self.map_widths.contains(&0) {
            return Err(ConfigError::ZeroWidth("a map stage's width"));
        }
        if self.header_width == 0 {
            return Err(ConfigError::ZeroWidth("the header's width"));
        }
        if self.embedding_dim == 0 {
            return Err(ConfigError::ZeroWidth("the embedding size De"));
        }
        let r = self.raster_config()?;
        if r.output.rows % 4 != 0 || r.output.cols % 4 != 0 {
            return Err(ConfigError::GridNotDivisible { rows: r.output.rows, cols: r.output.cols });
        }
        Ok(r)
    }

    /// Stages per backbone.
    pub fn stages(&self) -> usize {
        self.lidar_widths.len()
    }

    /// Which inputs, in words (`lidar+map`, `lidar`, `map`).
    pub fn inputs_name(&self) -> &'static str {
        match (self.use_lidar, self.use_map) {
            (true, true) => "lidar+map",
            (true, false) => "lidar",
            (false, true) => "map",
            (false, false) => "none",
        }
    }
}

/// A layer [`EmbeddingNet::widen`] changed: its `(c_in, c_out)` before and after.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Widened {
    pub layer: String,
    pub before: (usize, usize),
    pub after: (usize, usize),
}

/// One convolution of the network: its parameter names, shape and stride.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layer {
    pub name: String,
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// Every convolution of a backbone named `prefix`, in forward order: two 3x3 per stage,
/// then its parts of the header's first 1x1 convolution, one per stage
/// (`{prefix}.header{s}`).
fn backbone_layers(prefix: &str, c_in: usize, widths: &[usize], header: usize) -> Vec<Layer> {
    let mut out = Vec::new();
    let mut c = c_in;
    for (s, &w) in widths.iter().enumerate() {
        out.push(Layer { name: format!("{prefix}.stage{s}.down"), c_in: c, c_out: w, kernel: 3, stride: 2 });
        out.push(Layer { name: format!("{prefix}.stage{s}.conv"), c_in: w, c_out: w, kernel: 3, stride: 1 });
        c = w;
    }
    for (s, &w) in widths.iter().enumerate() {
        out.push(Layer { name: format!("{prefix}.header{s}"), c_in: w, c_out: header, kernel: 1, stride: 1 });
    }
    out
}

/// The network's layers for a config (LiDAR backbone, map backbone, header).
pub fn layers(cfg: &ModelConfig, raster: &RasterConfig) -> Vec<Layer> {
    let mut out = Vec::new();
    if cfg.use_lidar {
        out.extend(backbone_layers("lidar", raster.lidar_channels(), &cfg.lidar_widths, cfg.header_width));
    }
    if cfg.use_map {
        out.extend(backbone_layers(
            "map",
            crate::raster::MapChannel::ALL.len(),
            &cfg.map_widths,
            cfg.header_width,
        ));
    }
    out.push(Layer {
        name: "header.embedding".into(),
        c_in: cfg.header_width,
        c_out: cfg.embedding_dim,
        kernel: 1,
        stride: 1,
    });
    out
}

/// The parameter name of an attribute's embedding (its row of A).
pub fn attribute_param(a: Attribute) -> String {
    format!("attribute.{}", a.name())
}

/// The network and its attribute embeddings. Parameters are candle [`Var`]s so that
/// training can differentiate through them; inference uses them as plain tensors.
pub struct EmbeddingNet {
    pub config: ModelConfig,
    pub raster: RasterConfig,
    layers: Vec<Layer>,
    /// Weights (`C_out x C_in k k`) and biases (`C_out`) by layer name.
    params: BTreeMap<String, Var>,
    /// The attributes with an embedding, in the order of A's rows.
    attributes: Vec<Attribute>,
    /// Decision offsets of discrete tags chosen on held-out logs (`sdvsearch calibrate`);
    /// `None` until calibrated.
    pub calibration: Option<Calibration>,
}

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

impl EmbeddingNet {
    /// A freshly initialised network (He-normal weights, zero biases, attribute embeddings
    /// normal with std 1/sqrt(De)), the same for the same seed.
    pub fn new(config: ModelConfig, attributes: &[Attribute], seed: u64) -> anyhow::Result<EmbeddingNet> {
        let raster = config.validate()?;
        let layers = layers(&config, &raster);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut params = BTreeMap::new();
        for l in &layers {
            params.insert(format!("{}.weight", l.name), he_normal(&mut rng, l)?);
            params.insert(format!("{}.bias", l.name), Var::zeros(l.c_out, DType::F32, &Device::Cpu)?);
        }
        let mut net =
            EmbeddingNet { config, raster, layers, params, attributes: Vec::new(), calibration: None };
        net.add_attributes(attributes, seed ^ 0x5eed)?;
        Ok(net)
    }

    /// Adds an embedding row for each attribute not yet in A (continual learning), the new
    /// rows initialised from `seed`. Returns the attributes added.
    pub fn add_attributes(&mut self, attributes: &[Attribute], seed: u64) -> Result<Vec<Attribute>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let std = 1.0 / (self.config.embedding_dim as f64).sqrt();
        let mut added = Vec::new();
        for &a in attributes {
            if self.attributes.contains(&a) {
                continue;
            }
            self.params
                .insert(attribute_param(a), normal_var(&mut rng, &[1, self.config.embedding_dim], std)?);
            self.attributes.push(a);
            added.push(a);
        }
        Ok(added)
    }

    /// Rebuilds a network from named tensors (a checkpoint).
    pub fn from_tensors(
        config: ModelConfig,
        attributes: Vec<Attribute>,
        tensors: &BTreeMap<String, Tensor>,
    ) -> anyhow::Result<EmbeddingNet> {
        let raster = config.validate()?;
        let layers = layers(&config, &raster);
        let mut params = BTreeMap::new();
        let mut take = |name: String, shape: &[usize]| -> anyhow::Result<()> {
            let t = tensors.get(&name).ok_or_else(|| anyhow::anyhow!("missing tensor `{name}`"))?;
            if t.dims() != shape {
                anyhow::bail!("tensor `{name}` has shape {:?}, the config wants {shape:?}", t.dims());
            }
            params.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
            Ok(())
        };
        for l in &layers {
            take(format!("{}.weight", l.name), &[l.c_out, l.c_in * l.kernel * l.kernel])?;
            take(format!("{}.bias", l.name), &[l.c_out])?;
        }
        for &a in &attributes {
            take(attribute_param(a), &[1, config.embedding_dim])?;
        }
        Ok(EmbeddingNet { config, raster, layers, params, attributes, calibration: None })
    }

    pub fn attributes(&self) -> &[Attribute] {
        &self.attributes
    }

    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    /// Every parameter by name.
    pub fn params(&self) -> &BTreeMap<String, Var> {
        &self.params
    }

    /// The embedding network's parameters (everything but A).
    pub fn backbone_vars(&self) -> Vec<Var> {
        self.params.iter().filter(|(n, _)| !n.starts_with("attribute.")).map(|(_, v)| v.clone()).collect()
    }

    /// The rows of A for these attributes.
    pub fn attribute_vars(&self, attributes: &[Attribute]) -> Vec<Var> {
        attributes.iter().filter_map(|&a| self.params.get(&attribute_param(a)).cloned()).collect()
    }

    fn conv(&self, name: &str, x: &Tensor, relu: bool) -> Result<Tensor> {
        self.conv_with(name, x, relu, false)
    }

    /// Layer `name` on `x`, with its output rounded to f16 when `f16` is set.
    fn conv_with(&self, name: &str, x: &Tensor, relu: bool, f16: bool) -> Result<Tensor> {
        let (op, w, b) = self.conv_op(name, relu, f16);
        ops::conv2d_with(x, w, b, op)
    }

    /// Layer `name`'s op, weight and bias.
    fn conv_op(&self, name: &str, relu: bool, f16: bool) -> (conv::Conv, &Tensor, &Tensor) {
        let l = self.layers.iter().find(|l| l.name == name).expect("layer exists for this config");
        let w = self.params[&format!("{name}.weight")].as_tensor();
        let b = self.params[&format!("{name}.bias")].as_tensor();
        (
            conv::Conv { kernel: l.kernel, stride: l.stride, relu, path: conv::Path::Auto, round_f16: f16 },
            w,
            b,
        )
    }

    /// One backbone: each stage's part of the header's first layer, at the stage's
    /// resolution (1/1, 1/2, 1/4, ... of the output grid).
    fn backbone(&self, prefix: &str, x: &Tensor) -> Result<Vec<Tensor>> {
        let features = self.features(prefix, x)?;
        features
            .iter()
            .enumerate()
            .map(|(s, h)| self.conv(&format!("{prefix}.header{s}"), h, false))
            .collect()
    }

    /// One backbone's stage outputs (1/1, 1/2, 1/4, ... of the output grid).
    fn features(&self, prefix: &str, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut h = x.clone();
        let stages = self.config.stages();
        let mut out = Vec::with_capacity(stages);
        for s in 0..stages {
            h = self.conv(&format!("{prefix}.stage{s}.down"), &h, true)?;
            h = self.conv(&format!("{prefix}.stage{s}.conv"), &h, true)?;
            out.push(h.clone());
        }
        Ok(out)
    }

    /// The backbones this config reads, with their inputs.
    fn inputs<'a>(
        &self,
        lidar: Option<&'a Tensor>,
        map: Option<&'a Tensor>,
    ) -> Result<Vec<(&'static str, &'a Tensor)>> {
        let mut out = Vec::with_capacity(2);
        if self.config.use_lidar {
            out.push((
                "lidar",
                lidar.ok_or_else(|| candle_core::Error::Msg("this network reads LiDAR".into()))?,
            ));
        }
        if self.config.use_map {
            out.push((
                "map",
                map.ok_or_else(|| candle_core::Error::Msg("this network reads the map".into()))?,
            ));
        }
        Ok(out)
    }

    /// Adds the coarsest stage into the one before it (upsampled), until `left` are left.
    fn fold_coarse_stages(mut s: Vec<Tensor>, left: usize) -> Result<Vec<Tensor>> {
        while s.len() > left {
            let coarse = s.pop().expect("more than `left`");
            let finer = s.pop().expect("more than `left`");
            s.push(ops::add_up2(&finer, &coarse)?);
        }
        Ok(s)
    }

    /// Sums the inputs' parts stage by stage.
    fn sum_parts(acc: Option<Vec<Tensor>>, parts: Vec<Tensor>) -> Result<Vec<Tensor>> {
        match acc {
            None => Ok(parts),
            Some(acc) => acc.iter().zip(&parts).map(|(a, b)| a + b).collect(),
        }
    }

    /// E for a batch: `lidar` is `(sweeps z_bins, B, H_in, W_in)`, `map` `(15, B, H_in, W_in)`
    /// (either may be `None` when the config does not read it); the result is
    /// `(De, B, H_out, W_out)`.
    pub fn embed(&self, lidar: Option<&Tensor>, map: Option<&Tensor>) -> Result<Tensor> {
        self.embed_rounded(lidar, map, false)
    }

    /// What the tagger needs of a batch, for inference only: [`EmbeddingNet::embed`] with E
    /// rounded to the nearest f16 (the precision the tagger and stored embeddings keep), and
    /// V of that E for `attributes` ([`EmbeddingNet::values`]). Where the CPU has the
    /// kernels, the header's full-resolution layers run fused (`ops::fused_header`) and V
    /// comes out of the same pass (E's chunks are in the cache there); else the last
    /// convolution rounds E in place and V is the product after it.
    pub fn embed_and_values_f16(
        &self,
        lidar: Option<&Tensor>,
        map: Option<&Tensor>,
        attributes: &[Attribute],
    ) -> Result<(Tensor, Tensor)> {
        let inputs = self.inputs(lidar, map)?;
        let a = self.attribute_matrix(attributes)?;
        if let Some((e, Some(v))) = self.embed_fused(&inputs, Some(&a))? {
            return Ok((e, v));
        }
        let e = self.embed_rounded(lidar, map, true)?;
        let v = self.values(&e, attributes)?;
        Ok((e, v))
    }

    /// [`EmbeddingNet::embed_and_values_f16`] on plain inputs, handing E and V (`(De, B, H,
    /// W)` and `(attributes, B, H, W)`, flattened) to `f`: the learned tagger's network
    /// call. The inputs are dropped once the network has run.
    pub fn with_embed_and_values_f16<R>(
        &self,
        lidar: Option<Input>,
        map: Option<Input>,
        attributes: &[Attribute],
        f: impl FnOnce(&[f32], &[f32]) -> R,
    ) -> Result<R> {
        let lidar = lidar.map(Input::into_tensor).transpose()?;
        let map = map.map(Input::into_tensor).transpose()?;
        let (e, v) = self.embed_and_values_f16(lidar.as_ref(), map.as_ref(), attributes)?;
        drop((lidar, map));
        ops::with_f32(&e, |e_flat| ops::with_f32(&v, |v_flat| f(e_flat, v_flat)))?
    }

    fn embed_rounded(&self, lidar: Option<&Tensor>, map: Option<&Tensor>, f16: bool) -> Result<Tensor> {
        let inputs = self.inputs(lidar, map)?;
        let mut scales = None;
        for (prefix, x) in &inputs {
            scales = Some(Self::sum_parts(scales, self.backbone(prefix, x)?)?);
        }
        let s = Self::fold_coarse_stages(scales.expect("validated: at least one input"), 3)?;
        let hidden = ops::merge(&s[0], &s[1], &s[2])?;
        self.conv_with("header.embedding", &hidden, false, f16)
    }

    /// E rounded to f16 by the fused header (`ops::fused_header`): each backbone's
    /// full-resolution features go into it with their header weights, its coarser stages'
    /// parts summed as in [`EmbeddingNet::embed`], and V for the rows of `a` (A) if given.
    /// `None` where the CPU has no kernel for it.
    fn embed_fused(
        &self,
        inputs: &[(&'static str, &Tensor)],
        a: Option<&Tensor>,
    ) -> Result<Option<(Tensor, Option<Tensor>)>> {
        if !ops::fused_header_available() {
            return Ok(None);
        }
        let mut full = Vec::with_capacity(inputs.len());
        let mut coarse = None;
        for (prefix, x) in inputs {
            let mut features = self.features(prefix, x)?;
            let rest = features.split_off(1);
            let parts = rest
                .iter()
                .enumerate()
                .map(|(s, h)| self.conv(&format!("{prefix}.header{}", s + 1), h, false))
                .collect::<Result<Vec<_>>>()?;
            coarse = Some(Self::sum_parts(coarse, parts)?);
            full.push((prefix, features.remove(0)));
        }
        let coarse = Self::fold_coarse_stages(coarse.expect("validated: at least one input"), 2)?;
        let param = |name: String| self.params[&name].as_tensor();
        let parts: Vec<(&Tensor, &Tensor, &Tensor)> = full
            .iter()
            .map(|(prefix, x)| {
                (x, param(format!("{prefix}.header0.weight")), param(format!("{prefix}.header0.bias")))
            })
            .collect();
        ops::fused_header(
            &parts,
            [&coarse[0], &coarse[1]],
            (param("header.embedding.weight".into()), param("header.embedding.bias".into())),
            a,
            true,
        )
    }

    /// A for these attributes: `(attributes, De)`.
    pub fn attribute_matrix(&self, attributes: &[Attribute]) -> Result<Tensor> {
        let rows: Vec<Tensor> = attributes
            .iter()
            .map(|&a| {
                self.params
                    .get(&attribute_param(a))
                    .map(|v| v.as_tensor().clone())
                    .ok_or_else(|| candle_core::Error::Msg(format!("no embedding for `{a}`")))
            })
            .collect::<Result<_>>()?;
        Tensor::cat(&rows, 0)
    }

    /// V = E . a for each attribute: `(attributes, B, H, W)` from E `(De, B, H, W)`.
    pub fn values(&self, e: &Tensor, attributes: &[Attribute]) -> Result<Tensor> {
        let (de, b, h, w) = e.dims4()?;
        let a = self.attribute_matrix(attributes)?;
        a.matmul(&e.reshape((de, b * h * w))?)?.reshape((attributes.len(), b, h, w))
    }

    /// The calibration's logit offset of an attribute (0 when uncalibrated).
    pub fn logit_offset(&self, a: Attribute) -> f32 {
        self.calibration.as_ref().map_or(0.0, |c| c.offset(a))
    }

    /// Multiply-adds per frame of the embedding network (A excluded). Stage `s` and its
    /// header part work at `1 / 2^s` of the output grid (rounded up, as the stride-2
    /// convolutions round); the header on the output grid.
    pub fn macs_per_frame(&self) -> u64 {
        let (rows, cols) = (self.raster.output.rows, self.raster.output.cols);
        self.layers
            .iter()
            .map(|l| {
                let s = l.name.chars().rev().find(|c| c.is_ascii_digit()).and_then(|c| c.to_digit(10));
                let s = if l.name.starts_with("header") { 0 } else { s.unwrap_or(0) };
                let pixels = rows.div_ceil(1 << s) * cols.div_ceil(1 << s);
                (l.c_out * l.c_in * l.kernel * l.kernel * pixels) as u64
            })
            .sum()
    }

    /// Appends a coarser stage to both backbones (the last stage's widths, half its
    /// resolution): its convolutions initialised from `seed` (He-normal), its parts of the
    /// header zero, so that the network still computes exactly what it did and training
    /// grows the new stage from there (`sdvsearch train --init CKPT --add-stage`).
    /// Returns the new parameters' names.
    pub fn add_stage(&mut self, seed: u64) -> anyhow::Result<Vec<String>> {
        let mut config = self.config.clone();
        let last = |w: &[usize]| *w.last().expect("validated: at least 3 stages");
        config.lidar_widths.push(last(&config.lidar_widths));
        config.map_widths.push(last(&config.map_widths));
        let raster = config.validate()?;
        let layers = layers(&config, &raster);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x57a6e);
        let mut added = Vec::new();
        for l in &layers {
            let (w, b) = (format!("{}.weight", l.name), format!("{}.bias", l.name));
            if self.params.contains_key(&w) {
                continue;
            }
            let weight = if l.name.contains(".header") {
                Var::zeros((l.c_out, l.c_in * l.kernel * l.kernel), DType::F32, &Device::Cpu)?
            } else {
                he_normal(&mut rng, l)?
            };
            self.params.insert(w.clone(), weight);
            self.params.insert(b.clone(), Var::zeros(l.c_out, DType::F32, &Device::Cpu)?);
            added.extend([w, b]);
        }
        self.config = config;
        self.layers = layers;
        Ok(added)
    }

    /// Widens the backbones' stages and the header's hidden layer to `lidar`, `map` and
    /// `header` channels (each at least what it is, the same number of stages), so that
    /// the network still computes exactly what it did (up to float summation order):
    /// every old weight is kept, the old channels read the new ones through zero weights,
    /// and each new channel gets He-normal weights from `seed` (over all of its inputs)
    /// and a zero bias. Nothing reads a new channel yet, but the weights that would read
    /// it get a gradient (its ReLU output is not zero), so training grows it from there
    /// (`sdvsearch train --init CKPT --lidar-widths ...`). Returns the layers that
    /// changed.
    pub fn widen(
        &mut self,
        lidar: &[usize],
        map: &[usize],
        header: usize,
        seed: u64,
    ) -> anyhow::Result<Vec<Widened>> {
        let old = &self.config;
        let narrower =
            |new: &[usize], old: &[usize]| new.len() != old.len() || new.iter().zip(old).any(|(n, o)| n < o);
        if narrower(lidar, &old.lidar_widths) || narrower(map, &old.map_widths) || header < old.header_width {
            anyhow::bail!(
                "cannot widen a network of LiDAR widths {:?}, map widths {:?} and header width {} to {lidar:?}, {map:?} and {header}: \
                 every width must be at least the old one, with the same number of stages",
                old.lidar_widths,
                old.map_widths,
                old.header_width
            );
        }
        let config = ModelConfig {
            lidar_widths: lidar.to_vec(),
            map_widths: map.to_vec(),
            header_width: header,
            ..old.clone()
        };
        let raster = config.validate()?;
        let layers = layers(&config, &raster);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x71de);
        let mut changed = Vec::new();
        for (l, was) in layers.iter().zip(&self.layers) {
            debug_assert_eq!(l.name, was.name, "widening keeps the layers and their order");
            if (l.c_out, l.c_in) == (was.c_out, was.c_in) {
                continue;
            }
            let (k2, old_row) = (l.kernel * l.kernel, was.c_in * l.kernel * l.kernel);
            let row = l.c_in * k2;
            let old_w = self.params[&format!("{}.weight", l.name)].flatten_all()?.to_vec1::<f32>()?;
            let mut w = he_normal(&mut rng, l)?.flatten_all()?.to_vec1::<f32>()?;
            for o in 0..was.c_out {
                w[o * row..o * row + old_row].copy_from_slice(&old_w[o * old_row..(o + 1) * old_row]);
                w[o * row + old_row..(o + 1) * row].iter_mut().for_each(|v| *v = 0.0);
            }
            let mut b = vec![0f32; l.c_out];
            b[..was.c_out].copy_from_slice(&self.params[&format!("{}.bias", l.name)].to_vec1::<f32>()?);
            self.params.insert(format!("{}.weight", l.name), Var::from_vec(w, (l.c_out, row), &Device::Cpu)?);
            self.params.insert(format!("{}.bias", l.name), Var::from_vec(b, l.c_out, &Device::Cpu)?);
            changed.push(Widened {
                layer: l.name.clone(),
                before: (was.c_in, was.c_out),
                after: (l.c_in, l.c_out),
            });
        }
        self.config = config;
        self.layers = layers;
        Ok(changed)
    }

    /// Per ReLU layer (the backbones' 3x3 convolutions), the largest output of each
    /// channel on this batch: a channel whose largest output is 0 is dead there (its ReLU
    /// never lets anything through, so nothing trains its weights).
    pub fn channel_maxima(
        &self,
        lidar: Option<&Tensor>,
        map: Option<&Tensor>,
    ) -> Result<BTreeMap<String, Vec<f32>>> {
        let mut out = BTreeMap::new();
        for (prefix, x) in self.inputs(lidar, map)? {
            let mut h = x.clone();
            for s in 0..self.config.stages() {
                for part in ["down", "conv"] {
                    let name = format!("{prefix}.stage{s}.{part}");
                    h = self.conv(&name, &h, true)?;
                    let c = h.dim(0)?;
                    out.insert(name, h.reshape((c, ()))?.max(1)?.to_vec1::<f32>()?);
                }
            }
        }
        Ok(out)
    }

    /// [`EmbeddingNet::channel_maxima`] on plain inputs.
    pub fn channel_maxima_of(
        &self,
        lidar: Option<Input>,
        map: Option<Input>,
    ) -> Result<BTreeMap<String, Vec<f32>>> {
        let lidar = lidar.map(Input::into_tensor).transpose()?;
        let map = map.map(Input::into_tensor).transpose()?;
        self.channel_maxima(lidar.as_ref(), map.as_ref())
    }

    /// Re-initialises the dead channels (largest output <= 0 in `maxima`, from
    /// [`EmbeddingNet::channel_maxima`]): each one's weights He-normal from `seed` and
    /// bias 0, and the weights that read it in the layers after it zero, so that the
    /// network computes exactly what it did (a dead channel's output was 0, and nothing
    /// reads the revived one yet) while both sides of it train again. Returns, per layer
    /// with dead channels, how many were revived.
    pub fn revive_dead_channels(
        &mut self,
        maxima: &BTreeMap<String, Vec<f32>>,
        seed: u64,
    ) -> Result<Vec<(String, usize)>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xdead);
        let mut report = Vec::new();
        for (name, max) in maxima {
            let dead: Vec<usize> = (0..max.len()).filter(|&c| max[c] <= 0.0).collect();
            let Some(layer) = self.layers.iter().find(|l| &l.name == name).cloned() else { continue };
            if dead.is_empty() || max.len() != layer.c_out {
                continue;
            }
            let fan_in = layer.c_in * layer.kernel * layer.kernel;
            let normal = Normal::new(0.0, (2.0 / fan_in as f64).sqrt()).expect("positive std");
            self.edit(&format!("{name}.weight"), |w| {
                for &c in &dead {
                    w[c * fan_in..(c + 1) * fan_in]
                        .iter_mut()
                        .for_each(|v| *v = normal.sample(&mut rng) as f32);
                }
            })?;
            self.edit(&format!("{name}.bias"), |b| dead.iter().for_each(|&c| b[c] = 0.0))?;
            for reader in self.readers(name) {
                let k2 = reader.kernel * reader.kernel;
                let row = reader.c_in * k2;
                self.edit(&format!("{}.weight", reader.name), |w| {
                    for o in 0..reader.c_out {
                        for &c in &dead {
                            w[o * row + c * k2..o * row + (c + 1) * k2].iter_mut().for_each(|v| *v = 0.0);
                        }
                    }
                })?;
            }
            report.push((name.clone(), dead.len()));
        }
        Ok(report)
    }

    /// The layers that read layer `name`'s output: a stage's `down` is read by its `conv`,
    /// a stage's `conv` by the next stage's `down` and by its part of the header.
    fn readers(&self, name: &str) -> Vec<Layer> {
        let mut names = Vec::new();
        if let Some((prefix, rest)) = name.split_once(".stage") {
            if let Some((s, part)) = rest.split_once('.') {
                if let Ok(s) = s.parse::<usize>() {
                    if part == "down" {
                        names.push(format!("{prefix}.stage{s}.conv"));
                    } else {
                        names.push(format!("{prefix}.stage{}.down", s + 1));
                        names.push(format!("{prefix}.header{s}"));
                    }
                }
            }
        }
        self.layers.iter().filter(|l| names.contains(&l.name)).cloned().collect()
    }

    /// Rewrites a parameter's values in place (same shape).
    fn edit(&self, param: &str, f: impl FnOnce(&mut [f32])) -> Result<()> {
        let var = &self.params[param];
        let mut values = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        f(&mut values);
        var.set(&Tensor::from_vec(values, var.dims(), var.device())?)
    }

    /// Number of learned values.
    pub fn num_params(&self) -> usize {
        self.params.values().map(|v| v.elem_count()).sum()
    }
}

/// A layer's weights `(C_out, C k k)`, He-normal: std `sqrt(2 / fan_in)`.
fn he_normal(rng: &mut rand_chacha::ChaCha8Rng, l: &Layer) -> Result<Var> {
    let fan_in = l.c_in * l.kernel * l.kernel;
    normal_var(rng, &[l.c_out, fan_in], (2.0 / fan_in as f64).sqrt())
}

fn normal_var(rng: &mut rand_chacha::ChaCha8Rng, shape: &[usize], std: f64) -> Result<Var> {
    let normal = Normal::new(0.0, std).expect("positive std");
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| normal.sample(rng) as f32).collect();
    Var::from_vec(v, shape, &Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_network_produces_one_embedding_per_output_pixel() {
        let net = EmbeddingNet::new(ModelConfig::small(), Attribute::ALL, 1).unwrap();
        let r = net.raster.clone();
        let lidar =
            Tensor::zeros((r.lidar_channels(), 2, r.input.rows, r.input.cols), DType::F32, &Device::Cpu)
                .unwrap();
        let map = Tensor::ones((15, 2, r.input.rows, r.input.cols), DType::F32, &Device::Cpu).unwrap();
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        assert_eq!(e.dims(), &[16, 2, r.output.rows, r.output.cols]);
        let v = net.values(&e, &[Attribute::Parked, Attribute::Speed]).unwrap();
        assert_eq!(v.dims(), &[2, 2, r.output.rows, r.output.cols]);
        // V is E . a, nothing else: check one pixel by hand.
        let a: Vec<f32> =
            net.attribute_matrix(&[Attribute::Speed]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let e0: Vec<f32> = e
            .narrow(1, 1, 1)
            .unwrap()
            .narrow(2, 3, 1)
            .unwrap()
            .narrow(3, 5, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let expected: f32 = a.iter().zip(&e0).map(|(x, y)| x * y).sum();
        let got: f32 = v
            .narrow(0, 1, 1)
            .unwrap()
            .narrow(1, 1, 1)
            .unwrap()
            .narrow(2, 3, 1)
            .unwrap()
            .narrow(3, 5, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        assert!((got - expected).abs() < 1e-5);
    }

    /// The tagger's path (`embed_and_values_f16`: the fused header where the CPU has it) against the
    /// layers one by one, E rounded to f16 after: both inputs, one input, and five stages
    /// (two folded into the third), with every weight and bias random.
    #[test]
    fn the_fused_header_computes_what_the_layers_do() {
        for (use_lidar, use_map, stages) in [(true, true, 4), (true, false, 3), (false, true, 5)] {
            let mut cfg = ModelConfig::small();
            (cfg.use_lidar, cfg.use_map) = (use_lidar, use_map);
            cfg.lidar_widths.resize(stages, 16);
            cfg.map_widths.resize(stages, 8);
            let attrs = [Attribute::Parked, Attribute::Speed, Attribute::FourWay];
            let net = EmbeddingNet::new(cfg, &attrs, 1).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(stages as u64);
            for var in net.params().values() {
                var.set(&normal_var(&mut rng, var.dims(), 0.3).unwrap()).unwrap();
            }
            let r = net.raster.clone();
            let input = |c: usize, rng: &mut rand_chacha::ChaCha8Rng| {
                let t = normal_var(rng, &[c, 2, r.input.rows, r.input.cols], 1.0).unwrap();
                t.as_tensor().relu().unwrap()
            };
            let (lidar, map) = (input(r.lidar_channels(), &mut rng), input(15, &mut rng));
            let what = format!("lidar {use_lidar}, map {use_map}, {stages} stages");
            let inputs = net.inputs(Some(&lidar), Some(&map)).unwrap();
            let fused = net.embed_fused(&inputs, None).unwrap();
            assert_eq!(fused.is_some(), conv::Path::direct_isa().is_some(), "{what}: the fused header runs");
            let layers: Vec<f32> =
                net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let (e, v) = net.embed_and_values_f16(Some(&lidar), Some(&map), &attrs).unwrap();
            let tagger: Vec<f32> = e.flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(layers.len(), tagger.len());
            let spread = layers.iter().map(|v| v.abs()).fold(0f32, f32::max);
            assert!(spread > 0.1, "{what}: E is not trivial ({spread})");
            for (i, (t, l)) in tagger.iter().zip(&layers).enumerate() {
                let rounded = half::f16::from_f32(*l).to_f32();
                assert!((t - rounded).abs() <= 2e-3 * l.abs() + 1e-4, "{what}: element {i}: {t} against {l}");
            }
            // V out of the same pass is the product with that E.
            let product: Vec<f32> = net.values(&e, &attrs).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let v: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(v.len(), product.len());
            for (i, (x, y)) in v.iter().zip(&product).enumerate() {
                assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{what}: V element {i}: {x} against {y}");
            }
        }
    }

    #[test]
    fn initialisation_is_deterministic_and_continual_rows_leave_the_rest_alone() {
        let a = EmbeddingNet::new(
            ModelConfig::small(),
            &Attribute::ALL.iter().copied().filter(|a| a.is_original()).collect::<Vec<_>>(),
            3,
        )
        .unwrap();
        let mut b = EmbeddingNet::new(
            ModelConfig::small(),
            &Attribute::ALL.iter().copied().filter(|a| a.is_original()).collect::<Vec<_>>(),
            3,
        )
        .unwrap();
        let before: Vec<f32> =
            b.params()["lidar.stage0.down.weight"].flatten_all().unwrap().to_vec1().unwrap();
        let added = b.add_attributes(Attribute::ALL, 9).unwrap();
        assert_eq!(added, Attribute::ALL[15..].to_vec());
        for (name, v) in a.params() {
            let x: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = b.params()[name].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, y, "{name}");
        }
        assert_eq!(before.len(), 8 * 6 * 9);
        assert!(EmbeddingNet::new(
            ModelConfig { use_lidar: false, use_map: false, ..ModelConfig::small() },
            &[],
            1
        )
        .is_err());
    }

    #[test]
    fn an_added_stage_starts_out_computing_what_the_network_did() {
        let config =
            ModelConfig { lidar_widths: vec![8, 16, 16], map_widths: vec![4, 8, 8], ..ModelConfig::small() };
        let mut net = EmbeddingNet::new(config, &[Attribute::Parked], 5).unwrap();
        let r = net.raster.clone();
        let lidar =
            super::ops::tests_support::random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = super::ops::tests_support::random(&[15, 2, r.input.rows, r.input.cols], 2);
        let before: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let macs = net.macs_per_frame();
        let added = net.add_stage(7).unwrap();
        assert_eq!(net.config.stages(), 4);
        assert_eq!(added.len(), 2 * 3 * 2, "down, conv and header part per backbone, weight and bias");
        assert!(net.macs_per_frame() > macs);
        let after: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(before, after);
        // The new stage is live: its header part gets a gradient.
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let grads = e.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(net.params()["lidar.header3.weight"].as_tensor()).unwrap();
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        let bad = ModelConfig { map_widths: vec![4, 8, 8], ..ModelConfig::small() };
        assert!(matches!(bad.validate(), Err(ConfigError::Stages { lidar: 4, map: 3 })));
        let zero = ModelConfig { map_widths: vec![4, 0, 8, 8], ..ModelConfig::small() };
        assert!(matches!(zero.validate(), Err(ConfigError::ZeroWidth(_))));
    }

    #[test]
    fn a_widened_network_starts_out_computing_what_it_did() {
        let mut net =
            EmbeddingNet::new(ModelConfig::small(), &[Attribute::Parked, Attribute::Speed], 5).unwrap();
        let r = net.raster.clone();
        let lidar =
            super::ops::tests_support::random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = super::ops::tests_support::random(&[15, 2, r.input.rows, r.input.cols], 2);
        let embed = |net: &EmbeddingNet| -> Vec<f32> {
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        let before = embed(&net);
        let (params, macs) = (net.num_params(), net.macs_per_frame());
        let changed = net.widen(&[16, 24, 16, 16], &[4, 8, 8, 8], 32, 3).unwrap();
        let names: Vec<&str> = changed.iter().map(|w| w.layer.as_str()).collect();
        assert!(names.contains(&"lidar.stage0.down") && names.contains(&"lidar.stage2.down"));
        assert!(names.contains(&"map.header0") && names.contains(&"header.embedding"));
        assert!(!names.contains(&"map.stage0.conv") && !names.contains(&"lidar.stage3.conv"));
        assert_eq!(net.config.lidar_widths, vec![16, 24, 16, 16]);
        assert!(net.num_params() > params && net.macs_per_frame() > macs);
        let after = embed(&net);
        assert_eq!(before.len(), after.len());
        for (i, (x, y)) in before.iter().zip(&after).enumerate() {
            assert!((x - y).abs() <= 1e-5 * (1.0 + x.abs()), "element {i}: {x} against {y}");
        }
        // The new channels are live: what reads them gets a gradient.
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let grads = e.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g: Vec<Vec<f32>> =
            grads.get(net.params()["lidar.stage1.down.weight"].as_tensor()).unwrap().to_vec2().unwrap();
        assert!(g[0][8 * 9..].iter().any(|v| *v != 0.0), "old channel 0 reading the new inputs 8..16");
        let g: Vec<Vec<f32>> =
            grads.get(net.params()["header.embedding.weight"].as_tensor()).unwrap().to_vec2().unwrap();
        assert!(g[0][16..].iter().any(|v| *v != 0.0), "E reading the new hidden channels");
        // Narrowing, or a different number of stages, is refused.
        assert!(net.widen(&[8, 24, 16, 16], &[4, 8, 8, 8], 32, 3).is_err());
        assert!(net.widen(&[16, 24, 16], &[4, 8, 8], 32, 3).is_err());
        assert!(net.widen(&[16, 24, 16, 16], &[4, 8, 8, 8], 16, 3).is_err());
    }

    /// Kills two channels (weights 0, bias -1), then revives them: the network computes
    /// exactly what it did, the channels are alive again and their weights train.
    #[test]
    fn revived_channels_change_nothing_until_they_train() {
        let mut net = EmbeddingNet::new(ModelConfig::small(), &[Attribute::Parked], 5).unwrap();
        let r = net.raster.clone();
        let lidar =
            super::ops::tests_support::random(&[r.lidar_channels(), 2, r.input.rows, r.input.cols], 1);
        let map = super::ops::tests_support::random(&[15, 2, r.input.rows, r.input.cols], 2);
        let name = "lidar.stage1.conv";
        let fan_in = 16 * 9;
        net.edit(&format!("{name}.weight"), |w| w[3 * fan_in..5 * fan_in].iter_mut().for_each(|v| *v = 0.0))
            .unwrap();
        net.edit(&format!("{name}.bias"), |b| b[3..5].iter_mut().for_each(|v| *v = -1.0)).unwrap();
        let maxima = net.channel_maxima(Some(&lidar), Some(&map)).unwrap();
        assert_eq!(maxima.len(), 2 * 2 * 4, "two ReLU layers per stage and backbone");
        assert!(maxima[name][3] <= 0.0 && maxima[name][4] <= 0.0 && maxima[name][5] > 0.0);
        let before: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let report = net.revive_dead_channels(&maxima, 1).unwrap();
        assert!(report.contains(&(name.to_string(), 2)), "{report:?}");
        let after: Vec<f32> =
            net.embed(Some(&lidar), Some(&map)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(before, after);
        let maxima = net.channel_maxima(Some(&lidar), Some(&map)).unwrap();
        assert!(maxima[name][3] > 0.0 && maxima[name][4] > 0.0);
        // What reads the revived channels trains (the next stage and the header part).
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let grads = e.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        for reader in ["lidar.header1.weight", "lidar.stage2.down.weight"] {
            let g: Vec<f32> =
                grads.get(net.params()[reader].as_tensor()).unwrap().to_vec2::<f32>().unwrap()[0].clone();
            let k2 = if reader.contains("header") { 1 } else { 9 };
            assert!(g[3 * k2..5 * k2].iter().any(|v| *v != 0.0), "{reader}");
        }
    }
}
