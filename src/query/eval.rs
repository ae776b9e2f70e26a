//! Evaluating a [`Plan`] over one log's per-frame columns: a score per frame, then the
//! hit spans. The same code scores frames read from the index and frames pooled straight
//! from a log (the reference of `eval-queries`, the brute-force baseline of the bench).
//! Pure; the meaning of every operator is in `GRAMMAR.md`.

use super::plan::{test_score, Node, Plan};
use super::SeqOp;

/// One log's frames as the plan needs them: every frame of the log, or (for plans that
/// look at each frame alone) only the frames the index says can match.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LogSeries {
    /// Frame times in milliseconds from the log's start, increasing.
    pub times_ms: Vec<u64>,
    /// Where each frame ends: the next frame's time in the log, or one frame period after
    /// the log's last frame.
    pub ends_ms: Vec<u64>,
    /// Each frame's position in the log (`0..n` for a whole log).
    pub frames: Vec<u32>,
    /// One vector per [`Plan::columns`] entry, as long as `times_ms`.
    pub values: Vec<Vec<f32>>,
}

impl LogSeries {
    /// A whole log: frame `i` at `times_ms[i]`, the last one lasting `frame_ms`.
    pub fn whole(times_ms: Vec<u64>, frame_ms: u64, values: Vec<Vec<f32>>) -> LogSeries {
        let n = times_ms.len();
        let ends_ms =
            (0..n).map(|i| times_ms.get(i + 1).copied().unwrap_or(times_ms[i] + frame_ms)).collect();
        LogSeries { times_ms, ends_ms, frames: (0..n as u32).collect(), values }
    }

    pub fn len(&self) -> usize {
        self.times_ms.len()
    }

    pub fn is_empty(&self) -> bool {
        self.times_ms.is_empty()
    }
}

/// The median gap between frames (100 ms, the logs' rate, for fewer than two frames).
pub fn median_frame_ms(times_ms: &[u64]) -> u64 {
    let mut gaps: Vec<u64> = times_ms.windows(2).map(|w| w[1].saturating_sub(w[0])).collect();
    if gaps.is_empty() {
        return 100;
    }
    let mid = gaps.len() / 2;
    *gaps.select_nth_unstable(mid).1
}

/// How scores become hits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpanOptions {
    /// A frame is a hit (and, inside temporal operators, an expression "holds") when its
    /// score is at least this.
    pub min_score: f32,
    /// Hit runs separated by at most this many milliseconds of non-hit frames are merged
    /// into one span.
    pub max_gap_ms: u64,
}

/// Default `--min-score`.
pub const DEFAULT_MIN_SCORE: f32 = 0.5;
/// Default `--gap`: 0.5 s.
pub const DEFAULT_MAX_GAP_MS: u64 = 500;

impl Default for SpanOptions {
    fn default() -> Self {
        SpanOptions { min_score: DEFAULT_MIN_SCORE, max_gap_ms: DEFAULT_MAX_GAP_MS }
    }
}

/// A maximal time span of one log where the query holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HitSpan {
    /// First and one-past-last frame of the log (positions in the log, not the series).
    pub first: usize,
    pub end: usize,
    /// Start and end in ms from the log's start (the end is where the last frame ends).
    pub start_ms: u64,
    pub end_ms: u64,
    /// Mean score over the span's hit frames (those at or above the minimum score; the
    /// frames of merged gaps do not count), so never below the minimum score.
    pub score: f32,
    /// The log's frame with the highest score (the middle one when several tie).
    pub best: usize,
}

/// Scores every frame of `series` (the plan's root).
pub fn score_frames(plan: &Plan, series: &LogSeries, min_score: f32) -> Vec<f32> {
    eval(&plan.root, series, min_score, &mut None)
}

/// Every node's per-frame scores, in pre-order (the root first): for `--explain`.
pub fn trace_frames(plan: &Plan, series: &LogSeries, min_score: f32) -> Vec<(String, usize, Vec<f32>)> {
    let mut trace = Some(Vec::new());
    eval(&plan.root, series, min_score, &mut trace);
    let mut out = trace.expect("set");
    // eval pushes in post-order; the root is last. Re-order by recorded pre-order index.
    out.sort_by_key(|(_, order, _, _)| *order);
    out.into_iter().map(|(label, _, depth, v)| (label, depth, v)).collect()
}

type Trace = Option<Vec<(String, usize, usize, Vec<f32>)>>;

fn eval(node: &Node, s: &LogSeries, theta: f32, trace: &mut Trace) -> Vec<f32> {
    let mut counter = 0;
    eval_at(node, s, theta, trace, 0, &mut counter)
}

fn eval_at(
    node: &Node,
    s: &LogSeries,
    theta: f32,
    trace: &mut Trace,
    depth: usize,
    order: &mut usize,
) -> Vec<f32> {
    let my_order = *order;
    *order += 1;
    let n = s.len();
    let sub = |child: &Node, trace: &mut Trace, order: &mut usize| {
        eval_at(child, s, theta, trace, depth + 1, order)
    };
    let out = match node {
        Node::Test { attr, op, threshold, columns, .. } => (0..n)
            .map(|i| {
                let v = columns.iter().map(|&c| s.values[c][i]).fold(f32::INFINITY, f32::min);
                test_score(*attr, *op, *threshold, v)
            })
            .collect(),
        Node::Present { columns, .. } => (0..n)
            .map(|i| columns.iter().map(|&c| s.values[c][i]).fold(1.0f32, f32::min).clamp(0.0, 1.0))
            .collect(),
        Node::Not(a) => sub(a, trace, order).into_iter().map(|x| 1.0 - x).collect(),
        Node::And(a, b) => {
            let (x, y) = (sub(a, trace, order), sub(b, trace, order));
            x.iter().zip(&y).map(|(p, q)| p * q).collect()
        }
        Node::Or(a, b) => {
            let (x, y) = (sub(a, trace, order), sub(b, trace, order));
            x.iter().zip(&y).map(|(p, q)| p + q - p * q).collect()
        }
        Node::For(a, ms) => {
            let x = sub(a, trace, order);
            for_op(&x, s, theta, *ms)
        }
        Node::Seq { op, lhs, rhs, within_ms } => {
            let (x, y) = (sub(lhs, trace, order), sub(rhs, trace, order));
            match op {
                SeqOp::Then => then_op(&x, &y, s, theta, *within_ms),
                SeqOp::Before => window_op(&x, &y, s, theta, *within_ms, true),
                SeqOp::After => window_op(&x, &y, s, theta, *within_ms, false),
            }
        }
        Node::During(a, b) => {
            let (x, y) = (sub(a, trace, order), sub(b, trace, order));
            during_op(&x, &y, s, theta)
        }
    };
    if let Some(t) = trace {
        t.push((node.describe(), my_order, depth, out.clone()));
    }
    out
}

/// Maximal runs `[first, end)` of consecutive frames of the log where `x >= theta` (in a
/// series of some of a log's frames, a run also ends where the next frame of the log is
/// missing).
fn episodes(x: &[f32], s: &LogSeries, theta: f32) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < x.len() {
        if x[i] >= theta {
            let start = i;
            i += 1;
            while i < x.len() && x[i] >= theta && s.times_ms[i] == s.ends_ms[i - 1] {
                i += 1;
            }
            out.push((start, i));
        } else {
            i += 1;
        }
    }
    out
}

fn peak(x: &[f32], (a, b): (usize, usize)) -> f32 {
    x[a..b].iter().copied().fold(0.0, f32::max)
}

fn for_op(x: &[f32], s: &LogSeries, theta: f32, ms: u64) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for (a, b) in episodes(x, s, theta) {
        if s.ends_ms[b - 1] - s.times_ms[a] >= ms {
            out[a..b].copy_from_slice(&x[a..b]);
        }
    }
    out
}

/// `a THEN b`: from the start of an `a` episode to the end of the first `b` episode that
/// starts after it ends (no more than `within` later), scored peak(a) * peak(b).
fn then_op(x: &[f32], y: &[f32], s: &LogSeries, theta: f32, within: Option<u64>) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    let b_eps = episodes(y, s, theta);
    for a in episodes(x, s, theta) {
        let a_end = s.ends_ms[a.1 - 1];
        let Some(&b) = b_eps.iter().find(|b| b.0 >= a.1) else { continue };
        if within.is_some_and(|w| s.times_ms[b.0] - a_end > w) {
            continue;
        }
        let score = peak(x, a) * peak(y, b);
        for o in &mut out[a.0..b.1] {
            *o = o.max(score);
        }
    }
    out
}

/// `a BEFORE b` (`before`): `a` at t and `b` holding somewhere in (t, t + w];
/// `a AFTER b`: `b` holding somewhere in [t - w, t). Scored a(t) * max b over the window.
/// Without `WITHIN` the window runs to the end (or from the start) of the log.
fn window_op(x: &[f32], y: &[f32], s: &LogSeries, theta: f32, within: Option<u64>, before: bool) -> Vec<f32> {
    let n = x.len();
    let held: Vec<f32> = y.iter().map(|&v| if v >= theta { v } else { 0.0 }).collect();
    // Unbounded: a running maximum from the far end; bounded: a scan over the window
    // (a few dozen frames for windows of seconds).
    let best_in_window = |t: usize, running: f32| -> f32 {
        match within {
            None => running,
            Some(w) if before => {
                let limit = s.times_ms[t].saturating_add(w);
                held[t + 1..]
                    .iter()
                    .zip(&s.times_ms[t + 1..])
                    .take_while(|(_, &tj)| tj <= limit)
                    .fold(0.0, |m, (&h, _)| m.max(h))
            }
            Some(w) => {
                let lo = s.times_ms[t].saturating_sub(w);
                held[..t]
                    .iter()
                    .zip(&s.times_ms[..t])
                    .rev()
                    .take_while(|(_, &tj)| tj >= lo)
                    .fold(0.0, |m, (&h, _)| m.max(h))
            }
        }
    };
    let mut out = vec![0.0; n];
    let mut running = 0.0f32;
    let order: Vec<usize> = if before { (0..n).rev().collect() } else { (0..n).collect() };
    for t in order {
        let best = best_in_window(t, running);
        if x[t] >= theta && best >= theta {
            out[t] = x[t] * best;
        }
        running = running.max(held[t]);
    }
    out
}

/// `a DURING b`: `a` episodes lying entirely inside a `b` episode, scored a(t) * peak(b).
fn during_op(x: &[f32], y: &[f32], s: &LogSeries, theta: f32) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    let b_eps = episodes(y, s, theta);
    for a in episodes(x, s, theta) {
        if let Some(&b) = b_eps.iter().find(|b| b.0 <= a.0 && a.1 <= b.1) {
            let p = peak(y, b);
            for i in a.0..a.1 {
                out[i] = x[i] * p;
            }
        }
    }
    out
}

/// The hit spans of one log from its frame scores: frames at or above `min_score`, a new
/// span starting when more than `max_gap_ms` passed since the last hit frame ended.
pub fn spans(scores: &[f32], series: &LogSeries, opts: SpanOptions) -> Vec<HitSpan> {
    let mut out: Vec<HitSpan> = Vec::new();
    // The open span's hit frames: (frame in the log, score).
    let mut hits: Vec<(usize, f32)> = Vec::new();
    // Score: the mean of the hit frames; best frame: the middle one of those with the top
    // score (a plateau of 1.0 shows its middle, not its first frame).
    let close = |span: &mut HitSpan, hits: &[(usize, f32)]| {
        span.score = hits.iter().map(|h| h.1).sum::<f32>() / hits.len() as f32;
        let top = hits.iter().map(|h| h.1).fold(f32::MIN, f32::max);
        let at_top: Vec<usize> = hits.iter().filter(|h| h.1 >= top).map(|h| h.0).collect();
        span.best = at_top[at_top.len() / 2];
    };
    for (i, &v) in scores.iter().enumerate() {
        if v < opts.min_score {
            continue;
        }
        let (t, end, frame) = (series.times_ms[i], series.ends_ms[i], series.frames[i] as usize);
        match out.last_mut() {
            Some(span) if t.saturating_sub(span.end_ms) <= opts.max_gap_ms => {
                span.end = frame + 1;
                span.end_ms = end;
            }
            last => {
                if let Some(span) = last {
                    close(span, &hits);
                }
                hits.clear();
                out.push(HitSpan {
                    first: frame,
                    end: frame + 1,
                    start_ms: t,
                    end_ms: end,
                    score: v,
                    best: frame,
                });
            }
        }
        hits.push((frame, v));
    }
    if let Some(span) = out.last_mut() {
        close(span, &hits);
    }
    out
}

/// Whether a plan gives the same scores and spans on the frames of its support alone as
/// on the whole log. True when no node looks at other frames (no temporal operator), and
/// when the root is `x FOR d` with such an `x`: frames outside the support score 0, so the
/// episodes of `x` are the same (episodes end where the series skips frames). Not in
/// general: in `(NOT a) FOR 2s AND b` the support is `b`'s frames, and the episodes of
/// `NOT a` run through frames outside it.
pub fn runs_on_support_frames(plan: &Plan) -> bool {
    fn pointwise(n: &Node) -> bool {
        !matches!(n, Node::For(..) | Node::Seq { .. } | Node::During(..))
            && n.children().into_iter().all(pointwise)
    }
    match &plan.root {
        Node::For(x, _) => pointwise(x),
        root => pointwise(root),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::query::parse;

    /// A series with one column per letter of `cols`, frames 100 ms apart.
    fn series(plan: &Plan, data: &[(&str, &[f32])]) -> LogSeries {
        let n = data[0].1.len();
        let mut values = vec![vec![0.0; n]; plan.columns.len()];
        for (name, v) in data {
            let i = plan
                .columns
                .iter()
                .position(|c| crate::query::plan::column_name(*c).starts_with(name))
                .unwrap_or_else(|| panic!("no column {name}"));
            values[i] = v.to_vec();
        }
        LogSeries::whole((0..n as u64).map(|i| i * 100).collect(), 100, values)
    }

    fn run(q: &str, data: &[(&str, &[f32])]) -> Vec<f32> {
        let plan = Plan::compile(&parse(q).unwrap());
        let s = series(&plan, data);
        score_frames(&plan, &s, 0.5)
    }

    #[test]
    fn boolean_operators_compose_as_the_paper_says() {
        let a: &[f32] = &[0.0, 0.6, 0.9, 1.0];
        let b: &[f32] = &[1.0, 0.6, 0.0, 0.8];
        let and = run("braking AND stopped", &[("braking@", a), ("stopped@", b)]);
        assert_eq!(and, vec![0.0, 0.36, 0.0, 0.8]);
        let or = run("braking OR stopped", &[("braking@", a), ("stopped@", b)]);
        let expected: Vec<f32> = a.iter().zip(b).map(|(x, y)| x + y - x * y).collect();
        assert_eq!(or, expected);
        let not = run("NOT braking", &[("braking@", a)]);
        // Values at or below the 0.5 threshold score 0, so NOT gives 1.
        let expected = [1.0, 0.4, 0.1, 0.0];
        assert!(not.iter().zip(expected).all(|(x, y)| (x - y).abs() < 1e-6), "{not:?}");
    }

    #[test]
    fn for_keeps_only_long_enough_episodes() {
        let a: &[f32] = &[1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0];
        // Episodes: frames 0-1 (200 ms) and 3-6 (400 ms).
        assert_eq!(run("braking FOR 300ms", &[("braking@", a)]), vec![0., 0., 0., 1., 1., 1., 1., 0.]);
        assert_eq!(run("braking FOR 200ms", &[("braking@", a)]), a.to_vec());
    }

    #[test]
    fn then_spans_from_the_first_episode_to_the_next() {
        let a: &[f32] = &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let b: &[f32] = &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0];
        let then = run("braking THEN stopped", &[("braking@", a), ("stopped@", b)]);
        assert_eq!(then, vec![1., 1., 1., 1., 1., 1., 0., 0.]);
        // The gap from a's end (200 ms) to b's start (400 ms) is 200 ms.
        let tight = run("braking THEN stopped WITHIN 100ms", &[("braking@", a), ("stopped@", b)]);
        assert!(tight.iter().all(|&v| v == 0.0));
        let ok = run("braking THEN stopped WITHIN 200ms", &[("braking@", a), ("stopped@", b)]);
        assert_eq!(ok, then);
        // b before a does not count.
        let rev = run("stopped THEN braking", &[("braking@", a), ("stopped@", b)]);
        assert!(rev.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn before_after_and_during_use_their_windows() {
        let a: &[f32] = &[1.0, 0.0, 1.0, 0.0, 0.0, 1.0];
        let b: &[f32] = &[0.0, 1.0, 0.0, 0.0, 0.0, 0.0];
        let before = run("braking BEFORE stopped WITHIN 100ms", &[("braking@", a), ("stopped@", b)]);
        assert_eq!(before, vec![1., 0., 0., 0., 0., 0.]);
        let after = run("braking AFTER stopped WITHIN 100ms", &[("braking@", a), ("stopped@", b)]);
        assert_eq!(after, vec![0., 0., 1., 0., 0., 0.]);
        let after_all = run("braking AFTER stopped", &[("braking@", a), ("stopped@", b)]);
        assert_eq!(after_all, vec![0., 0., 1., 0., 0., 1.]);
        let x: &[f32] = &[0.0, 1.0, 1.0, 0.0, 1.0, 1.0];
        let y: &[f32] = &[1.0, 1.0, 1.0, 1.0, 0.0, 1.0];
        let during = run("braking DURING stopped", &[("braking@", x), ("stopped@", y)]);
        assert_eq!(during, vec![0., 1., 1., 0., 0., 0.]);
    }

    #[test]
    fn spans_merge_small_gaps_and_score_by_the_mean_of_hit_frames() {
        let plan = Plan::compile(&parse("braking").unwrap());
        let s = series(&plan, &[("braking@", &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8, 0.6])]);
        let scores = score_frames(&plan, &s, 0.5);
        let hits = spans(&scores, &s, SpanOptions { min_score: 0.5, max_gap_ms: 500 });
        assert_eq!(hits.len(), 2, "{hits:?}");
        assert_eq!((hits[0].start_ms, hits[0].end_ms), (0, 200));
        assert_eq!((hits[1].start_ms, hits[1].end_ms, hits[1].best), (800, 1000, 8));
        assert!((hits[1].score - 0.7).abs() < 1e-6);
        let merged = spans(&scores, &s, SpanOptions { min_score: 0.5, max_gap_ms: 600 });
        assert_eq!(merged.len(), 1);
        assert_eq!((merged[0].first, merged[0].end), (0, 10));
        assert!((merged[0].score - 0.85).abs() < 1e-6);

        // The same frames as a subset of the log (the hit frames only) give the same spans.
        let keep = [0usize, 1, 8, 9];
        let subset = LogSeries {
            times_ms: keep.iter().map(|&i| s.times_ms[i]).collect(),
            ends_ms: keep.iter().map(|&i| s.ends_ms[i]).collect(),
            frames: keep.iter().map(|&i| i as u32).collect(),
            values: s.values.iter().map(|v| keep.iter().map(|&i| v[i]).collect()).collect(),
        };
        let sub_scores = score_frames(&plan, &subset, 0.5);
        for gap in [500, 600] {
            let opts = SpanOptions { min_score: 0.5, max_gap_ms: gap };
            assert_eq!(spans(&sub_scores, &subset, opts), spans(&scores, &s, opts));
        }
    }
}
