//! The network's training pass, forward and backward, written for its shape rather than
//! taken from candle's autograd.
//!
//! - candle's `backward` adds every gradient into a zeroed tensor of its own
//!   (`GradStore::or_insert`, then `add`), so each activation's gradient costs two more
//!   passes over memory than it needs; at the `paper` preset a dozen of them are 11-23 MB
//!   per batch of 8. Here [`EmbeddingNet::forward_traced`] runs the forward pass with the
//!   same ops as [`EmbeddingNet::embed`] on the parameters detached (candle records no
//!   graph) and keeps each layer's input and output; [`Trace::backward`] runs the ops'
//!   backward functions, the ones their candle `bwd` runs ([`super::conv::Conv::grads`],
//!   [`ops::add_up2_coarse_grad`]; [`ops::merge_grads`] fused with the last layer's in
//!   [`ops::last_layer_and_merge_grads`]), in reverse order. A stage's
//!   output is read by two layers (the next stage and its part of the header); its two
//!   gradients are summed inside the convolution's ReLU pass. Where the CPU has the fused
//!   header's kernels, the forward pass runs the header's full-resolution layers in one
//!   pass ([`ops::fused_header_training`]), as the tagger does.
//! - Training needs V, not E: with the header's last layer `E = W h + b` (a 1x1
//!   convolution of the hidden layer h) and `V = A E`, `V = (A W) h + A b`, and every
//!   gradient of that last step is a product with the `attributes x De` matrix A, which
//!   has a row per trained attribute (12 in stage two) against De = 64 channels: `dA = (dV
//!   h^T) W^T + (dV 1) b^T`, `dW = A^T (dV h^T)`, `db = A^T (dV 1)`, `dh = (A W)^T dV`. E
//!   and its gradient (23 MB each per batch of 8 at the `paper` preset) are never formed,
//!   and the two 64 x 64 products per pixel of the last layer's forward and backward
//!   passes become products with 12 rows.
//!
//! The gradients are candle's up to the order of float additions (the tests compare every
//! parameter's). Pure, like the rest of [`crate::model`].

use std::collections::BTreeMap;

use candle_core::{Result, Tensor};

use super::net::attribute_param;
use super::{ops, EmbeddingNet};
use crate::labels::Attribute;

/// A forward pass's activations, for [`Trace::backward`].
pub struct Trace {
    backbones: Vec<Backbone>,
    stages: usize,
    /// The attributes of V's rows.
    attributes: Vec<Attribute>,
    /// The header's hidden layer h (`merge`'s output), `(hidden, B, H, W)`.
    hidden: Tensor,
    /// V `(attributes, B, H, W)`.
    values: Tensor,
}

/// One backbone's activations.
struct Backbone {
    prefix: &'static str,
    input: Tensor,
    /// Per stage: the stride-2 convolution's output, the stage's output and the stage's
    /// part of the header's first layer (none for the first stage where the fused header
    /// computed it: a layer without a ReLU needs no output for its backward pass).
    down: Vec<Tensor>,
    out: Vec<Tensor>,
    header: Vec<Option<Tensor>>,
}

impl EmbeddingNet {
    /// Layer `name` on `x` with the parameters detached (no graph).
    fn conv_untracked(&self, name: &str, x: &Tensor, relu: bool) -> Result<Tensor> {
        let (op, w, b) = self.conv_op(name, relu, false);
        ops::conv2d_with(x, &w.detach(), &b.detach(), op)
    }

    /// V of a batch for `attributes`, as [`EmbeddingNet::embed`] and
    /// [`EmbeddingNet::values`] compute it, keeping what [`Trace::backward`] needs.
    pub fn forward_traced(
        &self,
        lidar: Option<&Tensor>,
        map: Option<&Tensor>,
        attributes: &[Attribute],
    ) -> Result<Trace> {
        self.forward_traced_on(lidar, map, attributes, true)
    }

    /// [`EmbeddingNet::forward_traced`], with the fused header if `fused` and the CPU has
    /// it, else its layers one by one (the tests compare the two).
    fn forward_traced_on(
        &self,
        lidar: Option<&Tensor>,
        map: Option<&Tensor>,
        attributes: &[Attribute],
        fused: bool,
    ) -> Result<Trace> {
        let stages = self.config.stages();
        // The header's full-resolution layers in one pass (`ops::fused_header_training`),
        // where the CPU has the kernels: the first stages' parts of the first layer, their
        // sum, the merge and V, without writing the parts or their sum.
        let fused = fused && ops::fused_header_available();
        let mut backbones = Vec::with_capacity(2);
        let mut scales = None;
        for (prefix, x) in self.inputs(lidar, map)? {
            let input = x.detach();
            let (mut down, mut out) = (Vec::with_capacity(stages), Vec::with_capacity(stages));
            for s in 0..stages {
                let d = self.conv_untracked(
                    &format!("{prefix}.stage{s}.down"),
                    out.last().unwrap_or(&input),
                    true,
                )?;
                out.push(self.conv_untracked(&format!("{prefix}.stage{s}.conv"), &d, true)?);
                down.push(d);
            }
            // The first stage's part of the header is left to the fused header where the
            // CPU has it.
            let first = usize::from(fused);
            let header = (first..stages)
                .map(|s| self.conv_untracked(&format!("{prefix}.header{s}"), &out[s], false))
                .collect::<Result<Vec<_>>>()?;
            scales = Some(Self::sum_parts(scales, header.clone())?);
            let header = std::iter::repeat_n(None, first).chain(header.into_iter().map(Some)).collect();
            backbones.push(Backbone { prefix, input, down, out, header });
        }
        let scales = scales.expect("validated: at least one input");
        // V = (A W) h + A b.
        let (a, weight, bias) = self.last_layer(attributes)?;
        let (aw, ab) = (a.matmul(&weight)?, a.matmul(&bias.unsqueeze(1)?)?);
        let (hidden, values) = if fused {
            let coarse = Self::fold_coarse_stages(scales, 2)?;
            let param = |name: String| self.params[&name].as_tensor().detach();
            let header0: Vec<(Tensor, Tensor)> = backbones
                .iter()
                .map(|bb| {
                    (
                        param(format!("{}.header0.weight", bb.prefix)),
                        param(format!("{}.header0.bias", bb.prefix)),
                    )
                })
                .collect();
            let parts: Vec<(&Tensor, &Tensor, &Tensor)> =
                backbones.iter().zip(&header0).map(|(bb, (w, b))| (&bb.out[0], w, b)).collect();
            ops::fused_header_training(&parts, [&coarse[0], &coarse[1]], (&aw, &ab.squeeze(1)?))?
                .expect("checked: the CPU has the fused header")
        } else {
            let s = Self::fold_coarse_stages(scales, 3)?;
            let hidden = ops::merge(&s[0], &s[1], &s[2])?;
            let (c, b, h, w) = hidden.dims4()?;
            let values = aw.matmul(&hidden.reshape((c, b * h * w))?)?.broadcast_add(&ab)?.reshape((
                attributes.len(),
                b,
                h,
                w,
            ))?;
            (hidden, values)
        };
        Ok(Trace { backbones, stages, attributes: attributes.to_vec(), hidden, values })
    }

    /// A for `attributes`, the last layer's weight `(De, hidden)` and bias, detached.
    fn last_layer(&self, attributes: &[Attribute]) -> Result<(Tensor, Tensor, Tensor)> {
        let (_, weight, bias) = self.conv_op("header.embedding", false, false);
        Ok((self.attribute_matrix(attributes)?.detach(), weight.detach(), bias.detach()))
    }

    /// Layer `name`'s backward pass given its input `x`, output `y` and the output's
    /// gradients: its weight and bias gradients go into `grads`; the input's gradient is
    /// returned when `input_grad`.
    fn conv_grads(
        &self,
        name: &str,
        relu: bool,
        (x, y): (&Tensor, Option<&Tensor>),
        grads_y: &[&Tensor],
        input_grad: bool,
        grads: &mut BTreeMap<String, Tensor>,
    ) -> Result<Option<Tensor>> {
        let (op, w, b) = self.conv_op(name, relu, false);
        let (gx, gw, gb) = op.grads(x, w, b, y, grads_y, input_grad)?;
        grads.insert(format!("{name}.weight"), gw);
        grads.insert(format!("{name}.bias"), gb);
        Ok(gx)
    }
}

impl Trace {
    /// V `(attributes, B, H, W)`.
    pub fn values(&self) -> &Tensor {
        &self.values
    }

    /// The gradients, by parameter name, of the rows of A for the trace's attributes and,
    /// with `backbone`, of every other parameter of `net`, from dL/dV. `net` must be the
    /// network that made the trace.
    pub fn backward(
        self,
        net: &EmbeddingNet,
        grad_v: &Tensor,
        backbone: bool,
    ) -> Result<BTreeMap<String, Tensor>> {
        let (_, b, h, w) = self.hidden.dims4()?;
        let n = b * h * w;
        let na = self.attributes.len();
        let (a, weight, bias) = net.last_layer(&self.attributes)?;
        let gv = grad_v.reshape((na, n))?;
        // dV h^T and dV 1, and with the backbone h's gradient (A W)^T dV through the merge.
        let awt = if backbone { Some(a.matmul(&weight)?.t()?) } else { None };
        let (gv_h, merged) = ops::last_layer_and_merge_grads(&self.hidden, grad_v, awt.as_ref())?;
        let gv_1 = gv.sum_keepdim(1)?;
        let grad_a = (gv_h.matmul(&weight.t()?)? + gv_1.matmul(&bias.unsqueeze(0)?)?)?;
        let mut grads: BTreeMap<String, Tensor> = self
            .attributes
            .iter()
            .enumerate()
            .map(|(k, &attr)| Ok((attribute_param(attr), grad_a.narrow(0, k, 1)?.contiguous()?)))
            .collect::<Result<_>>()?;
        if !backbone {
            return Ok(grads);
        }
        grads.insert("header.embedding.weight".into(), a.t()?.matmul(&gv_h)?);
        grads.insert("header.embedding.bias".into(), a.t()?.matmul(&gv_1)?.squeeze(1)?);
        drop(gv);
        let (g0, g1, g2) = merged.expect("asked for with the backbone");
        // `fold_coarse_stages` added each stage past the third into the one before it.
        let mut grad_parts = vec![g0, g1, g2];
        while grad_parts.len() < self.stages {
            let coarse = ops::add_up2_coarse_grad(grad_parts.last().expect("three at least"))?;
            grad_parts.push(coarse);
        }
        for bb in self.backbones {
            let p = bb.prefix;
            // The gradient of the previous stage's output from this stage's `down`.
            let mut from_next: Option<Tensor> = None;
            for s in (0..self.stages).rev() {
                let from_header = net
                    .conv_grads(
                        &format!("{p}.header{s}"),
                        false,
                        (&bb.out[s], bb.header[s].as_ref()),
                        &[&grad_parts[s]],
                        true,
                        &mut grads,
                    )?
                    .expect("asked for");
                let mut grads_out = vec![&from_header];
                grads_out.extend(from_next.as_ref());
                let grad_down = net
                    .conv_grads(
                        &format!("{p}.stage{s}.conv"),
                        true,
                        (&bb.down[s], Some(&bb.out[s])),
                        &grads_out,
                        true,
                        &mut grads,
                    )?
                    .expect("asked for");
                let input = if s == 0 { &bb.input } else { &bb.out[s - 1] };
                // The rasterized input takes no gradient.
                from_next = net.conv_grads(
                    &format!("{p}.stage{s}.down"),
                    true,
                    (input, Some(&bb.down[s])),
                    &[&grad_down],
                    s > 0,
                    &mut grads,
                )?;
            }
        }
        Ok(grads)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::loss::{loss, loss_and_grad, LossConfig};
    use crate::model::ModelConfig;
    use candle_core::{DType, Device};

    fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b): (Vec<f32>, Vec<f32>) =
            (a.flatten_all().unwrap().to_vec1().unwrap(), b.flatten_all().unwrap().to_vec1().unwrap());
        assert_eq!(a.len(), b.len());
        let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
        a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// Every parameter's gradient, by this module and by candle's autograd of the same
    /// loss, for the small preset's network with `stages` stages.
    fn compare_with_candle(stages: usize) {
        let mut config = ModelConfig::small();
        config.lidar_widths.truncate(stages);
        config.map_widths.truncate(stages);
        let mut net = EmbeddingNet::new(config, Attribute::ALL, 3).unwrap();
        while net.config.stages() < stages {
            net.add_stage(10 + net.config.stages() as u64).unwrap();
        }
        // Perturb the header's parts (an added stage's start at zero), so that every path
        // carries a gradient.
        for (name, var) in net.params() {
            if name.contains(".header") && name.ends_with(".weight") {
                let t = var.as_tensor();
                let noise = (Tensor::randn(0f32, 0.05, t.dims(), &Device::Cpu).unwrap() + t).unwrap();
                var.set(&noise).unwrap();
            }
        }
        let r = net.raster.clone();
        let b = 2;
        let input = |c: usize| {
            let t = Tensor::rand(0f32, 1.0, (c, b, r.input.rows, r.input.cols), &Device::Cpu).unwrap();
            t.ge(0.7).unwrap().to_dtype(DType::F32).unwrap()
        };
        let (lidar, map) = (input(r.lidar_channels()), input(15));
        let attrs: Vec<Attribute> = Attribute::ALL.iter().copied().filter(|a| a.is_original()).collect();
        let n = attrs.len() * b * r.output.rows * r.output.cols;
        let targets: Vec<f32> = (0..n).map(|i| if i % 7 == 0 { 1.0 } else { 0.0 }).collect();
        let masks: Vec<f32> = (0..n).map(|i| if i % 5 == 0 { 0.0 } else { 1.0 }).collect();
        let cfg = LossConfig::default();

        // candle's autograd.
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let v = net.values(&e, &attrs).unwrap();
        let (l, parts) = loss(&v, targets.clone(), masks.clone(), &attrs, &cfg).unwrap();
        let theirs = l.backward().unwrap();

        // This module, from the gradient of candle's V (mining picks negatives by their
        // logits, and V here is summed in another order); with the fused header where the
        // CPU has it, and with the layers one by one.
        for fused in [true, false] {
            compare_trace(&net, (&lidar, &map), &attrs, fused, (&v, &theirs), (&targets, &masks, &parts));
        }
    }

    /// `forward_traced_on` and `Trace::backward` against candle's V, loss and gradients.
    #[allow(clippy::type_complexity)]
    fn compare_trace(
        net: &EmbeddingNet,
        (lidar, map): (&Tensor, &Tensor),
        attrs: &[Attribute],
        fused: bool,
        (v, theirs): (&Tensor, &candle_core::backprop::GradStore),
        (targets, masks, parts): (&[f32], &[f32], &crate::model::loss::LossParts),
    ) {
        let cfg = LossConfig::default();
        let (targets, masks) = (targets.to_vec(), masks.to_vec());
        let trace = net.forward_traced_on(Some(lidar), Some(map), attrs, fused).unwrap();
        let d = max_rel_diff(v, trace.values());
        assert!(d < 1e-5, "V differs by {d} of its largest");
        let v_var = candle_core::Var::from_tensor(&v.detach()).unwrap();
        let (l_var, _) = loss(v_var.as_tensor(), targets.clone(), masks.clone(), attrs, &cfg).unwrap();
        let grad_v_candle = l_var.backward().unwrap().get(v_var.as_tensor()).unwrap().clone();
        let (parts2, grad_v) = loss_and_grad(v, targets, masks, attrs, &cfg).unwrap();
        assert_eq!(parts, &parts2);
        assert_eq!(max_rel_diff(&grad_v_candle, &grad_v), 0.0, "dL/dV");
        let ours = trace.backward(net, &grad_v, true).unwrap();
        let trace = net.forward_traced_on(Some(lidar), Some(map), attrs, fused).unwrap();
        let only_rows = trace.backward(net, &grad_v, false).unwrap();
        assert_eq!(only_rows.len(), attrs.len());
        for (name, g) in &only_rows {
            assert_eq!(max_rel_diff(g, &ours[name]), 0.0, "{name}: without the backbone's gradients");
        }

        assert_eq!(
            ours.len(),
            net.params().iter().filter(|(n, _)| !n.starts_with("attribute.")).count() + attrs.len()
        );
        for (name, var) in net.params() {
            let Some(g) = theirs.get(var.as_tensor()) else {
                assert!(!ours.contains_key(name) || name.starts_with("attribute."), "{name}: only ours");
                continue;
            };
            let mine = ours.get(name).unwrap_or_else(|| panic!("{name}: no gradient"));
            assert_eq!(mine.dims(), g.dims(), "{name}");
            let d = max_rel_diff(g, mine);
            assert!(d < 1e-4, "{name}: gradients differ by {d} of their largest");
        }
    }

    #[test]
    fn gradients_are_candles_for_three_stages() {
        compare_with_candle(3);
    }

    #[test]
    fn gradients_are_candles_with_stages_folded_into_the_third() {
        compare_with_candle(5);
    }
}
