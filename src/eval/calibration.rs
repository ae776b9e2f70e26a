//! `sdvsearch calibrate`: the decision threshold of every discrete tag and the tagger's
//! vehicle threshold, chosen on held-out calibration logs (never the test split).

use super::*;

/// The vehicle thresholds [`calibrate`] tries, as fractions of the ground truth's
/// ([`vehicle_cell_threshold`]). A network's vehicle density is smoother than a box's (a
/// car's mass spread over more, fainter cells), so the cells where its vehicle tags are
/// best read often start below the density a box puts on its cells.
pub const VEHICLE_THRESHOLD_SCALES: [f32; 8] = [1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625, 0.0078125];

/// Chooses, for each checkpoint on the calibration `logs` (never the test split), the
/// decision threshold of every discrete attribute: the threshold on the pooled,
/// uncalibrated probability that maximizes F1 over every (timestep, region) decision, ties
/// going to the threshold nearest 0.5; and the tagger's vehicle threshold
/// ([`crate::tagger::Tagger::vehicle_threshold`]): of [`VEHICLE_THRESHOLD_SCALES`], the one
/// whose calibrated vehicle tags (those pooled where a vehicle is; the original ones where
/// the checkpoint has them) have the highest mean F1, ties going to the higher threshold. Attributes without a positive in the
/// calibration logs are left uncalibrated. Each log is read once for all checkpoints. Logs
/// that cannot be used are skipped and returned.
pub fn calibrate(
    logs: &[PathBuf],
    read: &crate::log::read::ReadOptions,
    checkpoints: Vec<Checkpoint>,
    stride: usize,
    min_lidar_points: usize,
    command: String,
    on_log: &dyn Fn(&std::path::Path),
) -> Result<(Vec<Calibration>, Skipped)> {
    let taggers: Vec<LearnedTagger> = checkpoints
        .into_iter()
        .map(|mut c| {
            c.net.calibration = None;
            // The thresholds are of the network's own values, the map tags' included.
            LearnedTagger::new(c).with_map_tags(crate::tagger::MapTags::Learned)
        })
        .collect();
    let raster = taggers.first().context("no checkpoint to calibrate")?.checkpoint.net.raster.clone();
    if taggers.iter().any(|t| t.checkpoint.net.raster != raster) {
        anyhow::bail!("the checkpoints rasterize differently: calibrate them separately");
    }
    let discrete = |t: &LearnedTagger| -> Vec<Attribute> {
        t.checkpoint
            .net
            .attributes()
            .iter()
            .copied()
            .filter(|a| a.kind() == AttributeKind::Discrete)
            .collect()
    };
    let default_tau = vehicle_cell_threshold(&raster.output);
    // Per checkpoint, per vehicle threshold: each attribute's (score, truth) decisions.
    type Decisions = BTreeMap<Attribute, Vec<(f32, bool)>>;
    let mut decisions: Vec<Vec<Decisions>> =
        vec![vec![BTreeMap::new(); VEHICLE_THRESHOLD_SCALES.len()]; taggers.len()];
    let mut skipped = Vec::new();
    let (mut used, mut frames) = (0, 0);
    for path in logs {
        on_log(path);
        let Scored { log, times, truth } = match scored_frames(path, read, &raster, stride, min_lidar_points)
        {
            Ok(x) => x,
            Err(why) => {
                skipped.push((path.clone(), why));
                continue;
            }
        };
        let gt = pool_truth(&log, &raster, &truth);
        for (tagger, decisions) in taggers.iter().zip(&mut decisions) {
            let tagged = tagger.tag_at(&log, &times).with_context(|| path.display().to_string())?;
            for (scale, decisions) in VEHICLE_THRESHOLD_SCALES.iter().zip(decisions.iter_mut()) {
                let pred = pool_log(&raster.output, &tagged, log.map.as_ref(), scale * default_tau);
                for (p, t) in pred.iter().zip(&gt) {
                    for a in discrete(tagger) {
                        let d = decisions.entry(a).or_default();
                        for &r in Region::ALL {
                            let c = Column::Score(a, r);
                            d.push((p.get(c), t.get(c) >= 0.5));
                        }
                    }
                }
            }
        }
        used += 1;
        frames += gt.len();
    }
    let calibrations = decisions
        .into_iter()
        .map(|by_scale| {
            let thresholds: Vec<BTreeMap<Attribute, AttributeCalibration>> = by_scale
                .iter()
                .map(|d| d.iter().filter_map(|(&a, d)| Some((a, best_threshold(d)?))).collect())
                .collect();
            let best = vehicle_threshold_choice(&thresholds);
            // "F1 at 0.5" stays the uncalibrated tagger's: 0.5 at the ground truth's threshold.
            let mut attributes = thresholds[best].clone();
            for (a, c) in attributes.iter_mut() {
                if let Some(uncalibrated) = thresholds[0].get(a) {
                    c.f1_before = uncalibrated.f1_before;
                }
            }
            Calibration {
                command: command.clone(),
                logs: used,
                frames,
                attributes,
                vehicle_threshold: Some(VEHICLE_THRESHOLD_SCALES[best] * default_tau),
            }
        })
        .collect();
    Ok((calibrations, skipped))
}

/// Which of the per-vehicle-threshold calibrations (one per [`VEHICLE_THRESHOLD_SCALES`]
/// entry) [`calibrate`] keeps: the highest mean F1 over the vehicle tags (pooled where a
/// vehicle is), ties to the earlier (higher) threshold. The original vehicle tags decide
/// where there are any: continual learning leaves them (and the vehicle density) as they
/// were, so a continued checkpoint gets its base's threshold and the index's columns stay
/// comparable.
pub(super) fn vehicle_threshold_choice(thresholds: &[BTreeMap<Attribute, AttributeCalibration>]) -> usize {
    let gated = |a: Attribute| rule(a) == Rule::MaxWhereVehicle;
    let original = thresholds.iter().flat_map(|t| t.keys()).any(|&a| gated(a) && a.is_original());
    let mean_f1 = |t: &BTreeMap<Attribute, AttributeCalibration>| {
        let f1: Vec<f64> = t
            .iter()
            .filter(|(&a, _)| gated(a) && (a.is_original() || !original))
            .map(|(_, c)| c.f1_after)
            .collect();
        f1.iter().sum::<f64>() / f1.len().max(1) as f64
    };
    let mut best = 0;
    for (k, t) in thresholds.iter().enumerate() {
        if mean_f1(t) > mean_f1(&thresholds[best]) + 1e-9 {
            best = k;
        }
    }
    best
}

/// The F1-maximizing threshold of scored decisions (None without a positive).
pub(super) fn best_threshold(decisions: &[(f32, bool)]) -> Option<AttributeCalibration> {
    let positives = decisions.iter().filter(|d| d.1).count();
    if positives == 0 {
        return None;
    }
    let f1_at = |t: f32| {
        let (mut tp, mut fp) = (0usize, 0usize);
        for &(s, truth) in decisions {
            if s >= t {
                if truth {
                    tp += 1;
                } else {
                    fp += 1;
                }
            }
        }
        100.0 * 2.0 * tp as f64 / (tp + fp + positives) as f64
    };
    let f1_before = f1_at(0.5);
    // Thresholds evenly spaced in logit space, 0.5 among them.
    let mut best = (f1_before, 0.0f32);
    for k in -200..=200 {
        let x = k as f32 * 0.05;
        let f1 = f1_at(sigmoid(x));
        if f1 > best.0 + 1e-9 || (f1 > best.0 - 1e-9 && x.abs() < best.1.abs()) {
            best = (f1, x);
        }
    }
    let chosen = decisions.iter().filter(|d| d.0 >= sigmoid(best.1)).count();
    let pct = |k: usize| 100.0 * k as f64 / decisions.len() as f64;
    Some(AttributeCalibration {
        logit_offset: best.1,
        threshold: sigmoid(best.1),
        f1_before,
        f1_after: best.0,
        positive_pct: pct(chosen),
        truth_pct: pct(positives),
    })
}
