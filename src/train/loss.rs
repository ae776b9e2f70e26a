//! The paper's multi-task loss (section 3.3).
//!
//! - Discrete tags: per-pixel binary cross-entropy on the logits where the tag is
//!   supervised, with **hard negative mining**: every positive pixel, and per frame the
//!   highest-scoring negatives, at most `negatives_per_positive` per positive (at least
//!   `min_negatives` in a frame with no positive, so that frames teach "nothing here" too).
//! - Speed: smooth L1 per supervised pixel (beta 1 m/s).
//! - Densities: smooth L1 per pixel (beta `density_beta`) on V, and smooth L1 of the sum
//!   over the scene (a count, beta 1) of `relu(V)`, what the tagger reports
//!   ([`crate::model::EmbeddingNet::outputs`]): the per-pixel term keeps every pixel's
//!   gradient alive, the count term removes the positive noise the ReLU lets through.
//!
//! Each term is averaged over its frames and attributes and weighted by [`LossConfig`].
//! The weights of hard negative mining are chosen from the logits' current values and
//! carry no gradient.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::labels::{Attribute, AttributeKind};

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

/// Smooth L1 of `d` elementwise with a per-row beta `(rows, 1)`.
fn smooth_l1(d: &Tensor, beta: &Tensor) -> Result<Tensor> {
    let ad = d.abs()?;
    let q = ad.broadcast_minimum(beta)?;
    q.sqr()?.broadcast_div(&(beta * 2.0)?)? + (ad - q)?
}

/// Per-pixel weights of the cross-entropy for one (attribute, frame): 1 on positives and on
/// the top-scoring negatives, 0 elsewhere. Returns how many pixels were selected.
fn mine(logits: &[f32], targets: &[f32], mask: &[f32], cfg: &LossConfig, weights: &mut [f32]) -> usize {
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
    if k < negatives.len() {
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
/// shape.
pub fn loss(
    v: &Tensor,
    targets: Vec<f32>,
    masks: Vec<f32>,
    attributes: &[Attribute],
    cfg: &LossConfig,
) -> Result<(Tensor, LossParts)> {
    let (na, b, h, w) = v.dims4()?;
    let pixels = h * w;
    let n = b * pixels;
    let x = v.reshape((na, n))?;
    let logits: Vec<f32> = x.flatten_all()?.to_vec1()?;

    let count = |kind: AttributeKind| attributes.iter().filter(|a| a.kind() == kind).count().max(1) as f64;
    let (n_disc, n_cont, n_dens) =
        (count(AttributeKind::Discrete), count(AttributeKind::Continuous), count(AttributeKind::Density));

    let mut w_bce = vec![0f32; na * n];
    let mut w_l1 = vec![0f32; na * n];
    let mut beta = vec![1f32; na];
    let mut w_sum = vec![0f32; na * b];
    let mut group = vec![0u8; na];
    for (k, a) in attributes.iter().enumerate() {
        for j in 0..b {
            let at = k * n + j * pixels;
            let range = at..at + pixels;
            match a.kind() {
                AttributeKind::Discrete => {
                    group[k] = 0;
                    let sel = mine(
                        &logits[range.clone()],
                        &targets[range.clone()],
                        &masks[range.clone()],
                        cfg,
                        &mut w_bce[range.clone()],
                    );
                    if sel > 0 {
                        let s = (cfg.discrete_weight / (sel as f64 * b as f64 * n_disc)) as f32;
                        w_bce[range].iter_mut().for_each(|x| *x *= s);
                    }
                }
                AttributeKind::Continuous => {
                    group[k] = 1;
                    let sel = masks[range.clone()].iter().filter(|m| **m > 0.0).count();
                    if sel > 0 {
                        let s = (cfg.speed_weight / (sel as f64 * b as f64 * n_cont)) as f32;
                        for i in range {
                            w_l1[i] = masks[i] * s;
                        }
                    }
                }
                AttributeKind::Density => {
                    group[k] = 2;
                    beta[k] = cfg.density_beta as f32;
                    let occupied = targets[range.clone()].iter().filter(|t| **t > 0.0).count().max(1);
                    let s = (cfg.density_pixel_weight / (occupied as f64 * b as f64 * n_dens)) as f32;
                    w_l1[range].iter_mut().for_each(|x| *x = s);
                    w_sum[k * b + j] = (cfg.density_sum_weight / (b as f64 * n_dens)) as f32;
                }
            }
        }
    }
    let dev = v.device();
    let t = Tensor::from_vec(targets, (na, n), dev)?;
    let w_bce = Tensor::from_vec(w_bce, (na, n), dev)?;
    let w_l1 = Tensor::from_vec(w_l1, (na, n), dev)?;
    let beta = Tensor::from_vec(beta, (na, 1), dev)?;
    let w_sum = Tensor::from_vec(w_sum, (na, b), dev)?;
    let ones = Tensor::ones((na, 1), v.dtype(), dev)?;

    // BCE with logits: max(x, 0) - x t + log(1 + exp(-|x|)).
    let bce = ((x.relu()? - (&x * &t)?)? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    let bce = (bce * &w_bce)?.sum(1)?; // per attribute
    let l1 = (smooth_l1(&(&x - &t)?, &beta)? * &w_l1)?.sum(1)?;
    let sums = x.relu()?.reshape((na, b, pixels))?.sum(2)?;
    let target_sums = t.reshape((na, b, pixels))?.sum(2)?;
    let sum_l1 = (smooth_l1(&(sums - target_sums)?, &ones)? * &w_sum)?.sum(1)?;
    let per_attribute = ((bce + l1)? + sum_l1)?;
    let total = per_attribute.sum_all()?;

    let values: Vec<f32> = per_attribute.to_vec1()?;
    let mut parts = LossParts::default();
    for (k, v) in values.iter().enumerate() {
        let v = f64::from(*v);
        match group[k] {
            0 => parts.discrete += v,
            1 => parts.speed += v,
            _ => parts.density += v,
        }
    }
    parts.total = parts.discrete + parts.speed + parts.density;
    Ok((total, parts))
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
        assert_eq!(mine(&logits, &targets, &mask, &cfg, &mut w), 4);
        assert_eq!(w, [1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
        // No positive: min_negatives of the highest.
        let mut w = [0.0; 8];
        assert_eq!(mine(&logits, &[0.0; 8], &mask, &cfg, &mut w), 1);
        assert_eq!(w[1], 1.0);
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
}
