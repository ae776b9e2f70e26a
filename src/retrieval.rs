//! Retrieval quality (`sdvsearch eval-queries`): runs queries against the index and
//! against the ground truth of a labelled split, and scores the index's hits with the
//! Argoverse 2 scenario-mining metrics: log-level and timestamp-level balanced accuracy.
//!
//! The ground truth of a log is its own `/ground_truth/tags` (or tags computed from its
//! tracks), rasterized and pooled by the same code as the index, unquantized, and turned
//! into spans by the same span rule. With the track tagger on ground-truth tracks, the
//! index must reproduce it: any difference is a bug in quantization, pooling, storage or
//! composition. IO: reads logs.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use rayon::prelude::*;
use serde::Serialize;

use crate::index::build::find_logs;
use crate::index::{SearchOptions, Searcher};
use crate::log::read::read_log;
use crate::pool::{pool_log, FrameScores};
use crate::query::eval::{median_frame_ms, score_frames, spans, LogSeries, MemoryPlaces, SpanOptions};
use crate::query::Plan;
use crate::tagger::{Tagger, TrackTagger};

/// Confusion counts and balanced accuracy at one level (logs or timestamps).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Confusion {
    pub tp: u64,
    pub fp: u64,
    pub tn: u64,
    pub fn_: u64,
}

impl Confusion {
    fn add(&mut self, truth: bool, predicted: bool) {
        match (truth, predicted) {
            (true, true) => self.tp += 1,
            (false, true) => self.fp += 1,
            (false, false) => self.tn += 1,
            (true, false) => self.fn_ += 1,
        }
    }

    /// (TPR + TNR) / 2; with no negatives, the TPR. None (n/a) without positives: there
    /// is nothing to retrieve, and a query that finds nothing would score a perfect TNR.
    pub fn balanced_accuracy(&self) -> Option<f64> {
        let pos = self.tp + self.fn_;
        let neg = self.tn + self.fp;
        if pos == 0 {
            return None;
        }
        let tpr = self.tp as f64 / pos as f64;
        Some(if neg > 0 { (tpr + self.tn as f64 / neg as f64) / 2.0 } else { tpr })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct QueryEval {
    pub name: String,
    pub query: String,
    pub logs: Confusion,
    pub timestamps: Confusion,
    pub log_balanced_accuracy: Option<f64>,
    pub timestamp_balanced_accuracy: Option<f64>,
    /// Of the first [`PRECISION_AT`] hits in the search's ranking (fewer when it has
    /// fewer), how many overlap a span of the ground truth: what a user reading the top of
    /// the list finds. None when the search has no hit.
    pub precision_at_10: Option<f64>,
    /// How many hits that precision is over.
    pub ranked_hits: usize,
    /// The same query under the semantics of pooling every operand first
    /// ([`Plan::compile_pooled`]), on the index, scored against the per-place ground truth:
    /// how many of its hits are false.
    pub pooled: PooledHits,
}

/// The rank cut of [`QueryEval::precision_at_10`].
pub const PRECISION_AT: usize = 10;

/// Hits of the pooled semantics on the index, and those of them the per-place ground truth
/// does not have.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PooledHits {
    pub hit_logs: u64,
    pub false_logs: u64,
    pub hit_timestamps: u64,
    pub false_timestamps: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub logs_dir: PathBuf,
    pub logs: usize,
    pub timestamps: u64,
    /// The ground truth's actors: those with at least this many LiDAR returns on them
    /// (0: every actor of the tracks; [`TrackTagger::min_lidar_points`]).
    pub min_lidar_points: usize,
    pub queries: Vec<QueryEval>,
    /// Logs that could not be read, or are not in the index (skipped).
    pub skipped: Vec<(PathBuf, String)>,
}

/// One ground-truth log: its key in the index and its pooled frames.
struct TruthLog {
    key: String,
    times_ms: Vec<u64>,
    frames: Vec<FrameScores>,
}

fn truth_log(path: &Path, min_lidar_points: usize) -> Result<TruthLog> {
    let tagger = TrackTagger { min_lidar_points, ..TrackTagger::default() };
    let log = read_log(path, &tagger.read_options())?;
    let frames = tagger.tag(&log)?;
    let frames = pool_log(&tagger.grid(), &frames, log.map.as_ref(), tagger.vehicle_threshold());
    let start = frames.first().map_or(0, |f| f.time);
    let key = std::fs::canonicalize(path)
        .with_context(|| format!("{}: cannot resolve", path.display()))?
        .to_string_lossy()
        .into_owned();
    Ok(TruthLog { key, times_ms: frames.iter().map(|f| (f.time - start) / 1_000_000).collect(), frames })
}

fn truth_series(t: &TruthLog, plan: &Plan) -> LogSeries {
    LogSeries::whole(
        t.times_ms.clone(),
        median_frame_ms(&t.times_ms),
        plan.columns.iter().map(|&c| t.frames.iter().map(|f| f.get(c)).collect()).collect(),
    )
}

/// Evaluates `queries` (name, plan, the plan under pooled semantics) over the logs under
/// `logs_dir` against the index.
pub fn eval_queries(
    searcher: &Searcher,
    logs_dir: &Path,
    queries: &[(String, Plan, Plan)],
    opts: SpanOptions,
    min_lidar_points: usize,
) -> Result<EvalReport> {
    let paths = find_logs(logs_dir)?;
    let loaded: Vec<(PathBuf, Result<TruthLog>)> =
        paths.into_par_iter().map(|p| (p.clone(), truth_log(&p, min_lidar_points))).collect();
    let mut skipped = Vec::new();
    let mut truths = Vec::new();
    for (path, t) in loaded {
        match t {
            Ok(t) => truths.push(t),
            Err(e) => skipped.push((path, format!("{e:#}"))),
        }
    }
    // Map index logs to their keys once.
    let mut by_key = BTreeMap::new();
    for r in searcher.log_refs()? {
        by_key.insert(searcher.log(r)?.key, r);
    }
    let key_of: BTreeMap<_, _> = by_key.iter().map(|(k, r)| (*r, k.clone())).collect();
    truths.retain(|t| {
        let known = by_key.contains_key(&t.key);
        if !known {
            skipped
                .push((PathBuf::from(&t.key), "not in the index (run `sdvsearch index build`)".to_string()));
        }
        known
    });
    let wanted: BTreeSet<&str> = truths.iter().map(|t| t.key.as_str()).collect();

    let mut out = Vec::new();
    for (name, plan, pooled_plan) in queries {
        // Predicted spans per log, in ms from the log's start: by time, not by frame
        // position, since a tagger may leave frames out (the learned tagger skips those
        // without their whole sweep history) and the ground truth has every frame.
        // Also the hits in the search's ranking (of the logs evaluated).
        type Predicted<'k> = (BTreeMap<&'k str, Vec<(u64, u64)>>, Vec<(&'k str, (u64, u64))>);
        let predict = |plan: &Plan| -> Result<Predicted<'_>> {
            let result = searcher.search(plan, &SearchOptions { spans: opts })?;
            let mut predicted: BTreeMap<&str, Vec<(u64, u64)>> = BTreeMap::new();
            let mut ranked = Vec::new();
            for hit in &result.hits {
                let key = key_of.get(&hit.log).context("a hit in a log without a log document")?;
                if let Some(k) = wanted.get(key.as_str()) {
                    predicted.entry(k).or_default().push((hit.span.start_ms, hit.span.end_ms));
                    ranked.push((*k, (hit.span.start_ms, hit.span.end_ms)));
                }
            }
            Ok((predicted, ranked))
        };
        // The truth frames a predicted span covers.
        let covered = |t: &TruthLog, spans: Option<&Vec<(u64, u64)>>| -> Vec<bool> {
            let spans = spans.map_or(&[][..], |v| v.as_slice());
            t.times_ms.iter().map(|&ms| spans.iter().any(|&(a, b)| a <= ms && ms < b)).collect()
        };
        let (predicted, ranked) = predict(plan)?;
        let (old, _) = predict(pooled_plan)?;
        let mut truth_ms: BTreeMap<&str, Vec<u64>> = BTreeMap::new();
        let mut pooled = PooledHits::default();
        let mut logs = Confusion::default();
        let mut stamps = Confusion::default();
        for t in &truths {
            let series = truth_series(t, plan);
            let places = MemoryPlaces(t.frames.iter().map(|f| f.places.as_slice()).collect());
            let truth_spans = spans(&score_frames(plan, &series, &places, opts.min_score), &series, opts);
            let n = series.len();
            let mut truth = vec![false; n];
            for s in &truth_spans {
                truth[s.first..s.end].fill(true);
            }
            truth_ms.insert(
                t.key.as_str(),
                t.times_ms.iter().zip(&truth).filter(|(_, &x)| x).map(|(&ms, _)| ms).collect(),
            );
            let pred_spans = predicted.get(t.key.as_str());
            let pred = covered(t, pred_spans);
            logs.add(!truth_spans.is_empty(), pred_spans.is_some_and(|v| !v.is_empty()));
            for (x, y) in truth.iter().zip(&pred) {
                stamps.add(*x, *y);
            }
            let old_pred = covered(t, old.get(t.key.as_str()));
            if old_pred.iter().any(|&x| x) {
                pooled.hit_logs += 1;
                pooled.false_logs += u64::from(truth_spans.is_empty());
            }
            for (x, y) in truth.iter().zip(&old_pred) {
                pooled.hit_timestamps += u64::from(*y);
                pooled.false_timestamps += u64::from(*y && !*x);
            }
        }
        let top = &ranked[..ranked.len().min(PRECISION_AT)];
        let relevant = top
            .iter()
            .filter(|(k, (a, b))| truth_ms.get(k).is_some_and(|ms| ms.iter().any(|&m| *a <= m && m < *b)))
            .count();
        out.push(QueryEval {
            name: name.clone(),
            query: plan.query.clone(),
            precision_at_10: (!top.is_empty()).then(|| relevant as f64 / top.len() as f64),
            ranked_hits: top.len(),
            log_balanced_accuracy: logs.balanced_accuracy(),
            timestamp_balanced_accuracy: stamps.balanced_accuracy(),
            logs,
            timestamps: stamps,
            pooled,
        });
    }
    Ok(EvalReport {
        logs_dir: logs_dir.to_path_buf(),
        min_lidar_points,
        logs: truths.len(),
        timestamps: truths.iter().map(|t| t.times_ms.len() as u64).sum(),
        queries: out,
        skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_accuracy_averages_the_two_rates() {
        let c = Confusion { tp: 3, fn_: 1, tn: 8, fp: 2 };
        assert!((c.balanced_accuracy().unwrap() - (0.75 + 0.8) / 2.0).abs() < 1e-12);
        let only_neg = Confusion { tn: 5, fp: 0, ..Default::default() };
        assert_eq!(only_neg.balanced_accuracy(), None, "no positives: n/a, not a perfect 1");
        let only_pos = Confusion { tp: 3, fn_: 1, ..Default::default() };
        assert_eq!(only_pos.balanced_accuracy(), Some(0.75));
        assert_eq!(Confusion::default().balanced_accuracy(), None);
    }
}
