//! The paper's multi-task loss (section 3.3).
//!
//! - Discrete tags: per-pixel binary cross-entropy on the logits where the tag is
//!   supervised, with **hard negative mining**: every positive pixel, and per frame the
//!   highest-scoring negatives, at most `negatives_per_positive` per positive (at least
//!   `min_negatives` in a frame with no positive, so that frames teach "nothing here" too).
//!   Tags supervised only inside intersections (the map tags `three_way` and `four_way`;
//!   [`crate::raster::supervision`]) are balanced by that mask already and take every
//!   supervised pixel: a frame usually shows one intersection, so it holds only positives
//!   or only negatives of a map tag, and the top-scoring negatives of the negative frames
//!   then penalize any spread of the logits while nothing rewards it until features tell
//!   3 arms from 4; trained that way, E inside intersections collapsed to a constant
//!   (per-channel spread 0.84 at initialisation, 0.001 after 600 steps of the map tags
//!   alone) and never learned them.
//! - Speed: smooth L1 per supervised pixel (beta 1 m/s).
//! - Densities: smooth L1 per pixel (beta `density_beta`) on V, and smooth L1 of the sum
//!   over the scene (a count, beta 1) of `relu(V)`, what the tagger reports
//!   ([`crate::model::EmbeddingNet::outputs`]): the per-pixel term keeps every pixel's
//!   gradient alive, the count term removes the positive noise the ReLU lets through.
//!   Also the same count over square tiles of `density_tile` cells (8 m at the `paper`
//!   preset), weighted per occupied tile: the scene's count alone pushes every cell
//!   the same way, so a network trained on it (with the per-pixel term, whose gradient at
//!   a cell is ~50x smaller) got the scene's total right and put the vehicles in the wrong
//!   places, under-counting by 30 % within 20 m of the SDV and over-counting beyond 50 m
//!   (docs/RESULTS-discussion.md). The tiles count where the regions do.
//!
//! Each term is averaged over its frames and attributes and weighted by [`LossConfig`].
//! The weights of hard negative mining are chosen from the logits' current values and
//! carry no gradient. The terms are computed in one pass over V with their gradient (a
//! candle custom op, tested against candle's graph of the same terms).

use candle_core::{Result, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::labels::{Attribute, AttributeKind};
use crate::raster::{supervision, Supervision};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossConfig {
    pub negatives_per_positive: usize,
    pub min_negatives: usize,
    pub discrete_weight: f64,
    pub speed_weight: f64,
    pub density_pixel_weight: f64,
    pub density_sum_weight: f64,
    /// Smooth L1's beta for per-pixel densities: the density a typical car puts on one
    /// 1 m cell (~0.125), so that the loss is quadratic over the values densities take and
    /// a cell's prediction goes to the *mean* of what it might hold. (A much smaller beta
    /// makes it an L1 loss, whose per-cell optimum is the median: zero wherever the network
    /// is less than half sure of a vehicle, which leaves most vehicles below the pooling's
    /// presence threshold.)
    pub density_beta: f64,
    /// Weight of the tile counts (0: none, as in checkpoints trained before them).
    #[serde(default)]
    pub density_tile_weight: f64,
    /// Side of a tile of the tile counts, in cells of V.
    #[serde(default = "default_tile")]
    pub density_tile: usize,
}

fn default_tile() -> usize {
    8
}

impl Default for LossConfig {
    fn default() -> LossConfig {
        LossConfig {
            negatives_per_positive: 3,
            min_negatives: 16,
            discrete_weight: 5.0,
            speed_weight: 0.5,
            density_pixel_weight: 0.5,
            density_sum_weight: 0.1,
            density_beta: 0.125,
            density_tile_weight: 1.0,
            density_tile: default_tile(),
        }
    }
}

/// The loss's terms, for progress reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    pub total: f64,
    pub discrete: f64,
    pub speed: f64,
    pub density: f64,
}

/// The derivative of smooth L1 (`d^2 / (2 beta)` below `beta`, `|d| - beta / 2` above).
fn smooth_l1_grad(d: f32, beta: f32) -> f32 {
    if d.abs() < beta {
        d / beta
    } else {
        d.signum()
    }
}

/// The loss terms of [`loss`], per attribute, in one pass over V (`attributes x (B
/// pixels)`), with their gradient: the same function as candle's graph of them (a test
/// compares both), which took ~110 ms of a training step at the `paper` preset in 20-odd
/// elementwise ops over 1.3 M values and their backward passes.
///
/// Per value: `w_bce (max(x, 0) - x t + ln(1 + exp(-|x|)))` + `w_l1 smooth_l1(x - t,
/// beta)`; per frame and attribute: `w_sum smooth_l1(sum relu(x) - sum t, 1)` and, per
/// tile of `tile x tile` pixels, `w_tile smooth_l1(sum_tile relu(x) - sum_tile t, 1)`.
struct Terms {
    na: usize,
    b: usize,
    pixels: usize,
    /// Columns of a frame (`pixels / cols` rows), for the tiles.
    cols: usize,
    tile: usize,
    targets: Vec<f32>,
    w_bce: Vec<f32>,
    w_l1: Vec<f32>,
    /// Per attribute.
    beta: Vec<f32>,
    /// Per attribute and frame.
    w_sum: Vec<f32>,
    /// Per attribute and frame.
    w_tile: Vec<f32>,
    /// The tile column of each pixel column.
    tile_col: Vec<u32>,
}

impl Terms {
    /// `(sum relu(x), sum t)` of frame `j` of attribute `k`.
    fn sums(&self, x: &[f32], k: usize, j: usize) -> (f32, f32) {
        let at = (k * self.b + j) * self.pixels;
        let xs: f32 = x[at..at + self.pixels].iter().map(|v| v.max(0.0)).sum();
        let ts: f32 = self.targets[at..at + self.pixels].iter().sum();
        (xs, ts)
    }

    fn tiles_across(&self) -> usize {
        self.cols.div_ceil(self.tile)
    }

    /// Per tile of frame `j` of attribute `k`: `sum relu(x) - sum t`, the pixels added in
    /// order.
    fn tile_errors(&self, x: &[f32], k: usize, j: usize) -> Vec<f32> {
        let rows = self.pixels / self.cols;
        let across = self.tiles_across();
        let mut err = vec![0f32; rows.div_ceil(self.tile) * across];
        let at = (k * self.b + j) * self.pixels;
        for (r, (xs, ts)) in x[at..at + self.pixels]
            .chunks(self.cols)
            .zip(self.targets[at..at + self.pixels].chunks(self.cols))
            .enumerate()
        {
            let row = &mut err[(r / self.tile) * across..][..across];
            for ((&v, &t), &tc) in xs.iter().zip(ts).zip(&self.tile_col) {
                row[tc as usize] += v.max(0.0) - t;
            }
        }
        err
    }

    /// Every attribute's term, each its frames' terms added in frame order (the frames
    /// computed in parallel).
    fn per_attribute(&self, x: &[f32]) -> Vec<f32> {
        let frames: Vec<f32> =
            (0..self.na * self.b).into_par_iter().map(|f| self.frame(x, f / self.b, f % self.b)).collect();
        frames.chunks(self.b.max(1)).map(|f| f.iter().sum()).collect()
    }

    /// The term of frame `j` of attribute `k`: its pixels', then its scene sum's and its
    /// tiles'.
    fn frame(&self, x: &[f32], k: usize, j: usize) -> f32 {
        // The fused pass, its gradient dropped (this serves the candle graph of `loss`, not
        // training), so that the terms are written once.
        self.frame_and_grad::<true>(x, k, j, 1.0, &mut vec![0f32; self.pixels])
    }

    /// d(frame j of attribute k's term)/dx, times `g`, into `dx` (that frame's values).
    fn frame_grad(&self, x: &[f32], k: usize, j: usize, g: f32, dx: &mut [f32]) {
        self.frame_and_grad::<false>(x, k, j, g, dx);
    }

    /// [`Terms::frame_grad`], and with `VALUE` the frame's term as well, in one pass over
    /// the frame (the cross-entropy's exponential is shared by its value and its gradient).
    fn frame_and_grad<const VALUE: bool>(
        &self,
        x: &[f32],
        k: usize,
        j: usize,
        g: f32,
        dx: &mut [f32],
    ) -> f32 {
        let mut total = 0f32;
        let w = self.w_sum[k * self.b + j];
        let (sum_grad, sum_term) = if w != 0.0 {
            let (xs, ts) = self.sums(x, k, j);
            let d = (xs - ts).abs();
            let q = d.min(1.0);
            (w * smooth_l1_grad(xs - ts, 1.0), w * (q * q / 2.0 + (d - q)))
        } else {
            (0.0, 0.0)
        };
        let w = self.w_tile[k * self.b + j];
        let errors = if w != 0.0 { self.tile_errors(x, k, j) } else { Vec::new() };
        let tile_grad: Vec<f32> = errors.iter().map(|&e| w * smooth_l1_grad(e, 1.0)).collect();
        let across = self.tiles_across();
        let at = (k * self.b + j) * self.pixels;
        let beta = self.beta[k];
        for (r, d) in dx.chunks_mut(self.cols).enumerate() {
            let row = at + r * self.cols;
            let tiles =
                if tile_grad.is_empty() { &[][..] } else { &tile_grad[(r / self.tile) * across..][..across] };
            for (c, d) in d.iter_mut().enumerate() {
                let i = row + c;
                let (v, t) = (x[i], self.targets[i]);
                let (wb, wl) = (self.w_bce[i], self.w_l1[i]);
                let mut grad = 0.0;
                if wb != 0.0 {
                    // e = exp(-|v|): ln(1 + exp(-|v|)) for the value, and sigmoid(v) is
                    // 1 / (1 + e) for v >= 0, e / (1 + e) below.
                    let e = (-v.abs()).exp();
                    let sigmoid = if v >= 0.0 { 1.0 / (1.0 + e) } else { e / (1.0 + e) };
                    grad += wb * (sigmoid - t);
                    if VALUE {
                        total += wb * (v.max(0.0) - v * t + e.ln_1p());
                    }
                }
                if wl != 0.0 {
                    grad += wl * smooth_l1_grad(v - t, beta);
                    if VALUE {
                        let d = (v - t).abs();
                        let q = d.min(beta);
                        total += wl * (q * q / (2.0 * beta) + (d - q));
                    }
                }
                if v > 0.0 {
                    grad += sum_grad;
                    if !tiles.is_empty() {
                        grad += tiles[self.tile_col[c] as usize];
                    }
                }
                *d = g * grad;
            }
        }
        if VALUE {
            total += sum_term;
            for e in errors {
                let d = e.abs();
                let q = d.min(1.0);
                total += w * (q * q / 2.0 + (d - q));
            }
        }
        total
    }
}

impl candle_core::CustomOp1 for Terms {
    fn name(&self) -> &'static str {
        "sdvsearch-loss-terms"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = values(storage, layout, self.na * self.b * self.pixels)?;
        let out = self.per_attribute(x);
        Ok((candle_core::CpuStorage::F32(out), candle_core::Shape::from(self.na)))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g: Vec<f32> = grad_res.to_vec1()?;
        let n = self.b * self.pixels;
        let (storage, layout) = arg.storage_and_layout();
        let candle_core::Storage::Cpu(cpu) = &*storage else {
            candle_core::bail!("loss terms: CPU tensors only")
        };
        let x = values(cpu, layout, self.na * n)?;
        let mut dx = vec![0f32; self.na * n];
        dx.par_chunks_mut(self.pixels.max(1))
            .enumerate()
            .for_each(|(f, d)| self.frame_grad(x, f / self.b, f % self.b, g[f / self.b], d));
        drop(storage);
        Ok(Some(Tensor::from_vec(dx, arg.dims(), arg.device())?))
    }
}

fn values<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
    len: usize,
) -> Result<&'a [f32]> {
    let candle_core::CpuStorage::F32(data) = storage else { candle_core::bail!("loss terms: f32 only") };
    match layout.contiguous_offsets() {
        Some((a, b)) if b - a == len => Ok(&data[a..b]),
        _ => candle_core::bail!("loss terms: values must be contiguous, {len} of them"),
    }
}

/// Per-pixel weights of the cross-entropy for one (attribute, frame): 1 on positives and on
/// the top-scoring negatives (on every supervised negative with `every_negative`), 0
/// elsewhere. Returns how many pixels were selected.
fn mine(
    logits: &[f32],
    targets: &[f32],
    mask: &[f32],
    cfg: &LossConfig,
    every_negative: bool,
    weights: &mut [f32],
) -> usize {
    let mut negatives = Vec::new();
    let mut positives = 0;
    for i in 0..logits.len() {
        if mask[i] <= 0.0 {
            continue;
        }
        if targets[i] > 0.5 {
            weights[i] = 1.0;
            positives += 1;
        } else {
            negatives.push(i);
        }
    }
    let k = (positives * cfg.negatives_per_positive).max(cfg.min_negatives).min(negatives.len());
    if !every_negative && k < negatives.len() {
        // Highest logits first; ties by pixel index so the choice is deterministic.
        negatives.select_nth_unstable_by(k, |&a, &b| logits[b].total_cmp(&logits[a]).then(a.cmp(&b)));
        negatives.truncate(k);
    }
    for &i in &negatives {
        weights[i] = 1.0;
    }
    positives + negatives.len()
}

/// The loss of V `(attributes, B, H, W)` against flattened targets and masks of the same
/// shape, as a candle graph (its gradient by candle's `backward`).
pub fn loss(
    v: &Tensor,
    targets: Vec<f32>,
    masks: Vec<f32>,
    attributes: &[Attribute],
    cfg: &LossConfig,
) -> Result<(Tensor, LossParts)> {
    let (na, b, h, w) = v.dims4()?;
    let (terms, group, _) = prepare(v, targets, masks, attributes, cfg)?;
    let per_attribute = v.reshape((na, b * h * w))?.apply_op1(terms)?;
    let total = per_attribute.sum_all()?;
    Ok((total, parts(&per_attribute.to_vec1()?, &group)))
}

/// [`loss`]'s value and its gradient with respect to V, `(attributes, B, H, W)`, without
/// a graph: what the network's own backward pass ([`crate::model::backprop`]) starts from.
pub fn loss_and_grad(
    v: &Tensor,
    targets: Vec<f32>,
    masks: Vec<f32>,
    attributes: &[Attribute],
    cfg: &LossConfig,
) -> Result<(LossParts, Tensor)> {
    let (terms, group, x) = prepare(v, targets, masks, attributes, cfg)?;
    let n = terms.b * terms.pixels;
    let mut dx = vec![0f32; terms.na * n];
    let frames: Vec<f32> = dx
        .par_chunks_mut(terms.pixels.max(1))
        .enumerate()
        .map(|(f, d)| terms.frame_and_grad::<true>(&x, f / terms.b, f % terms.b, 1.0, d))
        .collect();
    let values: Vec<f32> = frames.chunks(terms.b.max(1)).map(|f| f.iter().sum()).collect();
    Ok((parts(&values, &group), Tensor::from_vec(dx, v.dims(), v.device())?))
}

/// The loss's terms by group (0 discrete, 1 speed, 2 density) from their values per
/// attribute.
fn parts(values: &[f32], group: &[u8]) -> LossParts {
    let mut parts = LossParts::default();
    for (v, g) in values.iter().zip(group) {
        let v = f64::from(*v);
        match g {
            0 => parts.discrete += v,
            1 => parts.speed += v,
            _ => parts.density += v,
        }
    }
    parts.total = parts.discrete + parts.speed + parts.density;
    parts
}

/// The terms' weights for V, with each attribute's group (see [`parts`]) and V's values
/// (`attributes x (B pixels)`, flattened).
fn prepare(
    v: &Tensor,
    targets: Vec<f32>,
    masks: Vec<f32>,
    attributes: &[Attribute],
    cfg: &LossConfig,
) -> Result<(Terms, Vec<u8>, Vec<f32>)> {
    let (na, b, h, w) = v.dims4()?;
    let pixels = h * w;
    let n = b * pixels;
    if attributes.len() != na || targets.len() != na * n || masks.len() != na * n {
        candle_core::bail!(
            "loss: V {:?} for {} attributes, {} targets and {} masks",
            v.dims(),
            attributes.len(),
            targets.len(),
            masks.len()
        );
    }
    let logits: Vec<f32> = v.flatten_all()?.to_vec1()?;

    let count = |kind: AttributeKind| attributes.iter().filter(|a| a.kind() == kind).count().max(1) as f64;
    let (n_disc, n_cont, n_dens) =
        (count(AttributeKind::Discrete), count(AttributeKind::Continuous), count(AttributeKind::Density));

    let mut w_bce = vec![0f32; na * n];
    let mut w_l1 = vec![0f32; na * n];
    let tile = cfg.density_tile.max(1);
    let group: Vec<u8> = attributes
        .iter()
        .map(|a| match a.kind() {
            AttributeKind::Discrete => 0,
            AttributeKind::Continuous => 1,
            AttributeKind::Density => 2,
        })
        .collect();
    let beta: Vec<f32> = attributes
        .iter()
        .map(|a| if a.kind() == AttributeKind::Density { cfg.density_beta as f32 } else { 1.0 })
        .collect();
    // Frame by frame (attribute k, frame j), in parallel: each writes its own pixels'
    // weights, and returns its scene-sum and tile weights.
    let frame_weights: Vec<(f32, f32)> = w_bce
        .par_chunks_mut(pixels.max(1))
        .zip(w_l1.par_chunks_mut(pixels.max(1)))
        .enumerate()
        .map(|(f, (w_bce, w_l1))| {
            let (k, at) = (f / b, f * pixels);
            let range = at..at + pixels;
            let (targets, masks) = (&targets[range.clone()], &masks[range.clone()]);
            let a = attributes[k];
            match a.kind() {
                AttributeKind::Discrete => {
                    let every_negative = supervision(a) == Supervision::Intersections;
                    let sel = mine(&logits[range], targets, masks, cfg, every_negative, w_bce);
                    if sel > 0 {
                        let s = (cfg.discrete_weight / (sel as f64 * b as f64 * n_disc)) as f32;
                        w_bce.iter_mut().for_each(|x| *x *= s);
                    }
                    (0.0, 0.0)
                }
                AttributeKind::Continuous => {
                    let sel = masks.iter().filter(|m| **m > 0.0).count();
                    if sel > 0 {
                        let s = (cfg.speed_weight / (sel as f64 * b as f64 * n_cont)) as f32;
                        for (d, &m) in w_l1.iter_mut().zip(masks) {
                            *d = m * s;
                        }
                    }
                    (0.0, 0.0)
                }
                AttributeKind::Density => {
                    let occupied = targets.iter().filter(|t| **t > 0.0).count().max(1);
                    let s = (cfg.density_pixel_weight / (occupied as f64 * b as f64 * n_dens)) as f32;
                    w_l1.iter_mut().for_each(|x| *x = s);
                    let w_sum = (cfg.density_sum_weight / (b as f64 * n_dens)) as f32;
                    let mut w_tile = 0.0;
                    if cfg.density_tile_weight > 0.0 {
                        let mut occupied = std::collections::HashSet::new();
                        for (p, &t) in targets.iter().enumerate() {
                            if t > 0.0 {
                                occupied.insert((p / w / tile, (p % w) / tile));
                            }
                        }
                        let tiles = occupied.len().max(1) as f64;
                        w_tile = (cfg.density_tile_weight / (tiles * b as f64 * n_dens)) as f32;
                    }
                    (w_sum, w_tile)
                }
            }
        })
        .collect();
    let (w_sum, w_tile): (Vec<f32>, Vec<f32>) = frame_weights.into_iter().unzip();
    let tile_col = (0..w).map(|c| (c / tile) as u32).collect();
    let terms = Terms { na, b, pixels, cols: w, tile, targets, w_bce, w_l1, beta, w_sum, w_tile, tile_col };
    Ok((terms, group, logits))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn hard_negative_mining_keeps_the_highest_scoring_negatives() {
        let logits = [0.1, 5.0, -2.0, 3.0, 0.0, 4.0, 9.0, 1.0];
        let targets = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut mask = [1.0; 8];
        mask[6] = 0.0; // not supervised: never chosen, however high
        let cfg = LossConfig { min_negatives: 1, ..LossConfig::default() };
        let mut w = [0.0; 8];
        assert_eq!(mine(&logits, &targets, &mask, &cfg, false, &mut w), 4);
        assert_eq!(w, [1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
        // No positive: min_negatives of the highest.
        let mut w = [0.0; 8];
        assert_eq!(mine(&logits, &[0.0; 8], &mask, &cfg, false, &mut w), 1);
        assert_eq!(w[1], 1.0);
        // Every supervised negative (map tags), with or without positives.
        let mut w = [0.0; 8];
        assert_eq!(mine(&logits, &targets, &mask, &cfg, true, &mut w), 7);
        assert_eq!(w, [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 1.0]);
        let mut w = [0.0; 8];
        assert_eq!(mine(&logits, &[0.0; 8], &mask, &cfg, true, &mut w), 7);
    }

    #[test]
    fn loss_is_small_for_a_perfect_prediction_and_large_for_a_wrong_one() {
        let attrs = [Attribute::Parked, Attribute::Speed, Attribute::VehicleDensity];
        let (b, h, w) = (1, 2, 3);
        let n = b * h * w;
        let mut t = vec![0f32; 3 * n];
        t[0] = 1.0; // parked at pixel 0
        t[n] = 7.0; // speed 7 at pixel 0
        t[2 * n] = 0.5;
        t[2 * n + 1] = 0.5; // one vehicle over two cells
        let m = vec![1f32; 3 * n];
        let mut good = vec![-20f32; 3 * n];
        good[0] = 20.0;
        good[n..2 * n].copy_from_slice(&t[n..2 * n]);
        good[2 * n..].copy_from_slice(&t[2 * n..]);
        let v = Tensor::from_vec(good, (3, b, h, w), &Device::Cpu).unwrap();
        let (l, parts) = loss(&v, t.clone(), m.clone(), &attrs, &LossConfig::default()).unwrap();
        assert!(l.to_scalar::<f32>().unwrap() < 1e-6, "{parts:?}");
        let bad = Tensor::zeros((3, b, h, w), candle_core::DType::F32, &Device::Cpu).unwrap();
        let (l, parts) = loss(&bad, t, m, &attrs, &LossConfig::default()).unwrap();
        assert!(l.to_scalar::<f32>().unwrap() > 0.5, "{parts:?}");
        assert!(parts.discrete > 0.3 && parts.speed > 0.1 && parts.density > 0.1, "{parts:?}");
    }

    /// A frame without positives: `parked` trains on its `min_negatives` highest-scoring
    /// supervised pixels, the map tag `three_way` on every supervised pixel.
    #[test]
    fn map_tags_train_on_every_supervised_pixel() {
        let attrs = [Attribute::Parked, Attribute::ThreeWay];
        let (b, h, w) = (1, 4, 5);
        let n = b * h * w;
        let cfg = LossConfig { min_negatives: 2, ..LossConfig::default() };
        // Pixel 19 is not supervised; the logits rise with the pixel index.
        let mut m = vec![1f32; 2 * n];
        m[19] = 0.0;
        m[n + 19] = 0.0;
        let x: Vec<f32> = (0..2 * n).map(|i| (i % n) as f32 * 0.1).collect();
        let v =
            candle_core::Var::from_tensor(&Tensor::from_vec(x, (2, b, h, w), &Device::Cpu).unwrap()).unwrap();
        let (l, _) = loss(v.as_tensor(), vec![0f32; 2 * n], m, &attrs, &cfg).unwrap();
        let g: Vec<f32> = l.backward().unwrap().get(&v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let trained = |k: usize| (0..n).filter(|&p| g[k * n + p] != 0.0).collect::<Vec<_>>();
        assert_eq!(trained(0), vec![17, 18]);
        assert_eq!(trained(1), (0..19).collect::<Vec<_>>());
    }

    /// The fused terms against candle's graph of the same function (the loss's form
    /// before it was fused), values and gradients, on random weights with zeros.
    #[test]
    fn fused_terms_match_candle_forward_and_backward() {
        use rand::{Rng, SeedableRng};
        fn smooth_l1(d: &Tensor, beta: &Tensor) -> Result<Tensor> {
            let ad = d.abs()?;
            let q = ad.broadcast_minimum(beta)?;
            q.sqr()?.broadcast_div(&(beta * 2.0)?)? + (ad - q)?
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (na, b, pixels) = (4, 3, 50);
        let n = b * pixels;
        let mut r = |lo: f32, hi: f32, zeros: f64| -> Vec<f32> {
            (0..na * n).map(|_| if rng.gen_bool(zeros) { 0.0 } else { rng.gen_range(lo..hi) }).collect()
        };
        let (x, targets, w_bce, w_l1) =
            (r(-4.0, 4.0, 0.0), r(0.0, 1.0, 0.5), r(0.0, 1.0, 0.5), r(0.0, 1.0, 0.5));
        let w_sum: Vec<f32> = (0..na * b).map(|i| if i % 2 == 0 { 0.3 } else { 0.0 }).collect();
        let w_tile: Vec<f32> = (0..na * b).map(|i| if i % 3 != 1 { 0.2 } else { 0.0 }).collect();
        // Frames of 5 x 10 pixels in tiles of 3 x 3: 2 x 4 tiles, the last row and column
        // of tiles partial.
        let (cols, tile, tiles) = (10, 3, 8);
        let beta = vec![1.0, 0.125, 0.5, 2.0];
        let dev = Device::Cpu;
        let xv = candle_core::Var::from_tensor(&Tensor::from_vec(x, (na, n), &dev).unwrap()).unwrap();
        let weights = Tensor::from_vec(vec![1.0f32, -2.0, 0.5, 3.0], na, &dev).unwrap();

        let t = Tensor::from_vec(targets.clone(), (na, n), &dev).unwrap();
        let (wb, wl) = (
            Tensor::from_vec(w_bce.clone(), (na, n), &dev).unwrap(),
            Tensor::from_vec(w_l1.clone(), (na, n), &dev).unwrap(),
        );
        let be = Tensor::from_vec(beta.clone(), (na, 1), &dev).unwrap();
        let ws = Tensor::from_vec(w_sum.clone(), (na, b), &dev).unwrap();
        let x = xv.as_tensor();
        let bce = ((x.relu().unwrap() - (x * &t).unwrap()).unwrap()
            + (x.abs().unwrap().neg().unwrap().exp().unwrap() + 1.0).unwrap().log().unwrap())
        .unwrap();
        let bce = (bce * &wb).unwrap().sum(1).unwrap();
        let l1 = (smooth_l1(&(x - &t).unwrap(), &be).unwrap() * &wl).unwrap().sum(1).unwrap();
        let sums = x.relu().unwrap().reshape((na, b, pixels)).unwrap().sum(2).unwrap();
        let target_sums = t.reshape((na, b, pixels)).unwrap().sum(2).unwrap();
        let ones = Tensor::ones((na, 1), candle_core::DType::F32, &dev).unwrap();
        let sum_l1 =
            (smooth_l1(&(sums - target_sums).unwrap(), &ones).unwrap() * &ws).unwrap().sum(1).unwrap();
        let mut one_hot = vec![0f32; pixels * tiles];
        for p in 0..pixels {
            one_hot[p * tiles + (p / cols / tile) * 4 + (p % cols) / tile] = 1.0;
        }
        let one_hot = Tensor::from_vec(one_hot, (pixels, tiles), &dev).unwrap();
        let tile_sums = |v: &Tensor| v.reshape((na * b, pixels)).unwrap().matmul(&one_hot).unwrap();
        let tile_err = (tile_sums(&x.relu().unwrap()) - tile_sums(&t)).unwrap();
        let ones_t = Tensor::ones((na * b, 1), candle_core::DType::F32, &dev).unwrap();
        let wt = Tensor::from_vec(w_tile.clone(), (na * b, 1), &dev).unwrap();
        let tile_l1 = smooth_l1(&tile_err, &ones_t).unwrap().broadcast_mul(&wt).unwrap();
        let tile_l1 = tile_l1.reshape((na, b * tiles)).unwrap().sum(1).unwrap();
        let theirs = (((bce + l1).unwrap() + sum_l1).unwrap() + tile_l1).unwrap();

        let ours = x
            .apply_op1(Terms {
                na,
                b,
                pixels,
                cols,
                tile,
                targets,
                w_bce,
                w_l1,
                beta,
                w_sum,
                w_tile,
                tile_col: (0..cols).map(|c| (c / tile) as u32).collect(),
            })
            .unwrap();
        let diff = |a: &Tensor, b: &Tensor| -> f32 {
            (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
        };
        assert!(diff(&ours, &theirs) < 1e-3, "{ours} {theirs}");
        let g_ours = (&ours * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (&theirs * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(diff(g_ours.get(x).unwrap(), g_theirs.get(x).unwrap()) < 1e-4);
    }
}
