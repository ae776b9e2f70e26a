//! [`EmbeddingNet`]: the parameters, their initialisation, and the forward pass (E and
//! V = E . a, layer by layer or through the fused header).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor, Var};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use super::config::{layers, Layer, ModelConfig};
use super::{conv, ops, Calibration, Input};
use crate::labels::Attribute;
use crate::raster::RasterConfig;

/// The parameter name of an attribute's embedding (its row of A).
pub(super) fn attribute_param(a: Attribute) -> String {
    format!("attribute.{}", a.name())
}

/// The network and its attribute embeddings. Parameters are candle [`Var`]s so that
/// training can differentiate through them; inference uses them as plain tensors.
pub struct EmbeddingNet {
    pub config: ModelConfig,
    pub raster: RasterConfig,
    pub(super) layers: Vec<Layer>,
    /// Weights (`C_out x C_in k k`) and biases (`C_out`) by layer name.
    pub(super) params: BTreeMap<String, Var>,
    /// The attributes with an embedding, in the order of A's rows.
    pub(super) attributes: Vec<Attribute>,
    /// Decision offsets of discrete tags chosen on held-out logs (`sdvsearch calibrate`);
    /// `None` until calibrated.
    pub calibration: Option<Calibration>,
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

    pub(super) fn conv(&self, name: &str, x: &Tensor, relu: bool) -> Result<Tensor> {
        self.conv_with(name, x, relu, false)
    }

    /// Layer `name` on `x`, with its output rounded to f16 when `f16` is set.
    fn conv_with(&self, name: &str, x: &Tensor, relu: bool, f16: bool) -> Result<Tensor> {
        let (op, w, b) = self.conv_op(name, relu, f16);
        ops::conv2d_with(x, w, b, op)
    }

    /// Layer `name`'s op, weight and bias.
    pub(super) fn conv_op(&self, name: &str, relu: bool, f16: bool) -> (conv::Conv, &Tensor, &Tensor) {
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
    pub(super) fn backbone(&self, prefix: &str, x: &Tensor) -> Result<Vec<Tensor>> {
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
    pub(super) fn inputs<'a>(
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
    pub(super) fn fold_coarse_stages(mut s: Vec<Tensor>, left: usize) -> Result<Vec<Tensor>> {
        while s.len() > left {
            let coarse = s.pop().expect("more than `left`");
            let finer = s.pop().expect("more than `left`");
            s.push(ops::add_up2(&finer, &coarse)?);
        }
        Ok(s)
    }

    /// Sums the inputs' parts stage by stage.
    pub(super) fn sum_parts(acc: Option<Vec<Tensor>>, parts: Vec<Tensor>) -> Result<Vec<Tensor>> {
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

    /// Number of learned values.
    pub fn num_params(&self) -> usize {
        self.params.values().map(|v| v.elem_count()).sum()
    }
}

/// A layer's weights `(C_out, C k k)`, He-normal: std `sqrt(2 / fan_in)`.
pub(super) fn he_normal(rng: &mut rand_chacha::ChaCha8Rng, l: &Layer) -> Result<Var> {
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
}
