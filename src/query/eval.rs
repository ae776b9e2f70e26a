//! Evaluating a [`Plan`] over one log's per-frame columns: a score per frame, then the
//! hit spans. The same code scores frames read from the index and frames pooled straight
//! from a log (the reference of `eval-queries`, the brute-force baseline of the bench).
//! Pure; the meaning of every operator is in `GRAMMAR.md`.

use super::plan::{test_score, Node, PlaceExpr, PlacesNode, Plan};
use super::SeqOp;
use crate::labels::Attribute;
use crate::places::{is_map_tag, Place, PlaceKind};

/// The places of one frame, with the values of the attributes a plan reads at places
/// ([`Plan::place_attributes`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlaceRows {
    pub kinds: Vec<PlaceKind>,
    pub regions: Vec<u8>,
    /// Row-major: place `p`'s value of `attributes[k]` at `p * attributes.len() + k`.
    pub values: Vec<f32>,
}

impl PlaceRows {
    pub fn len(&self) -> usize {
        self.kinds.len()
    }

    pub fn is_empty(&self) -> bool {
        self.kinds.is_empty()
    }

    pub fn clear(&mut self) {
        self.kinds.clear();
        self.regions.clear();
        self.values.clear();
    }

    /// Appends one place.
    pub fn push(&mut self, place: &Place, attributes: &[Attribute]) {
        self.kinds.push(place.kind);
        self.regions.push(place.regions);
        self.values.extend(attributes.iter().map(|&a| place.value(a)));
    }
}

/// Where a plan reads the places of a series' frames: the index's place columns, or
/// places pooled straight from a log.
pub trait PlaceSource {
    /// The places of frame `i` of the series, with the values of `attributes`, into `out`
    /// (cleared first).
    fn places(&self, i: usize, attributes: &[Attribute], out: &mut PlaceRows);
}

/// A series without places (every per-place composition is 0).
pub struct NoPlaces;

impl PlaceSource for NoPlaces {
    fn places(&self, _: usize, _: &[Attribute], out: &mut PlaceRows) {
        out.clear();
    }
}

/// Places held in memory, one list per frame of the series.
pub struct MemoryPlaces<'a>(pub Vec<&'a [Place]>);

impl PlaceSource for MemoryPlaces<'_> {
    fn places(&self, i: usize, attributes: &[Attribute], out: &mut PlaceRows) {
        out.clear();
        for p in self.0.get(i).copied().unwrap_or(&[]) {
            out.push(p, attributes);
        }
    }
}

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

/// Scores every frame of `series` (the plan's root), reading places from `places`.
pub fn score_frames(plan: &Plan, series: &LogSeries, places: &dyn PlaceSource, min_score: f32) -> Vec<f32> {
    score_and_hold(plan, series, places, min_score).0
}

/// [`score_frames`] exact on every frame, also below the minimum score (where a search
/// keeps the pooled bound): what a zero-hit search's nearest miss is measured with.
pub fn score_frames_exact(
    plan: &Plan,
    series: &LogSeries,
    places: &dyn PlaceSource,
    min_score: f32,
) -> Vec<f32> {
    let mut ctx = Ctx::new(plan, series, places, min_score, Mode::Exact);
    ctx.eval(&plan.root, 0)
}

/// [`score_frames`] reading the places of every frame, whatever the pooled columns say:
/// the brute-force baseline of the benches (the same scores).
pub fn score_frames_brute_force(
    plan: &Plan,
    series: &LogSeries,
    places: &dyn PlaceSource,
    min_score: f32,
) -> Vec<f32> {
    let mut ctx = Ctx::new(plan, series, places, min_score, Mode::BruteForce);
    ctx.eval(&plan.root, 0)
}

/// [`score_frames`], and, for a plan with `THEN`, on which frames the query actually
/// holds: the frames a span's best moment is chosen from (a frame of the `a` or the `b`
/// episode, not of the gap between them). Without `THEN` that is where the score reaches
/// the minimum, and None is returned.
pub fn score_and_hold(
    plan: &Plan,
    series: &LogSeries,
    places: &dyn PlaceSource,
    min_score: f32,
) -> (Vec<f32>, Option<Vec<bool>>) {
    let hold = plan.has_then();
    let mut ctx = Ctx { hold, ..Ctx::new(plan, series, places, min_score, Mode::Bounded) };
    let (scores, held) = ctx.eval_held(&plan.root, 0);
    (scores, hold.then_some(held))
}

/// Every node's per-frame scores, in pre-order (the root first): for `--explain`. Per-place
/// nodes are evaluated exactly on every frame.
pub fn trace_frames(
    plan: &Plan,
    series: &LogSeries,
    places: &dyn PlaceSource,
    min_score: f32,
) -> Vec<(String, usize, Vec<f32>)> {
    let mut ctx = Ctx {
        trace: Some(Vec::new()),
        hold: false,
        ..Ctx::new(plan, series, places, min_score, Mode::Exact)
    };
    ctx.eval(&plan.root, 0);
    let mut out = ctx.trace.expect("set");
    // eval pushes in post-order; the root is last. Re-order by recorded pre-order index.
    out.sort_by_key(|(_, order, _, _)| *order);
    out.into_iter().map(|(label, _, depth, v)| (label, depth, v)).collect()
}

/// Where a composition holds at one frame: the place (its position in the frame's places)
/// where the first per-place node of the plan that holds there (in the order the query
/// reads, outside `NOT`) takes its maximum, and that value.
#[derive(Clone, Debug, PartialEq)]
pub struct Located {
    pub place: usize,
    pub score: f32,
    /// The composition's label.
    pub what: String,
}

/// The place where the plan holds at frame `i` of the series (None when no per-place
/// node holds there: a query of densities only, or a `NOT`).
pub fn locate(
    plan: &Plan,
    series: &LogSeries,
    places: &dyn PlaceSource,
    i: usize,
    min_score: f32,
) -> Option<Located> {
    fn walk<'a>(n: &'a Node, out: &mut Vec<&'a PlacesNode>) {
        match n {
            Node::Not(_) => {}
            Node::Places(p) => out.push(p),
            other => other.children().into_iter().for_each(|c| walk(c, out)),
        }
    }
    let mut nodes = Vec::new();
    walk(&plan.root, &mut nodes);
    let mut ctx = Ctx::new(plan, series, places, min_score, Mode::Exact);
    let mut rows = PlaceRows::default();
    places.places(i, &plan.place_attributes, &mut rows);
    let mut best: Option<Located> = None;
    for p in nodes {
        let factors: Vec<Vec<f32>> = p.factors.iter().map(|f| ctx.eval(f, 0)).collect();
        let top = (0..rows.len())
            .map(|k| (k, place_value(&p.expr, &rows, k, plan.place_attributes.len(), &factors, i)))
            .fold(None, |acc: Option<(usize, f32)>, (k, v)| match acc {
                Some((_, b)) if b >= v => acc,
                _ => Some((k, v)),
            });
        if let Some((k, v)) = top {
            let here = Located { place: k, score: v.clamp(0.0, 1.0), what: p.label.clone() };
            if v >= min_score {
                return Some(here);
            }
            if v > 0.0 && best.as_ref().is_none_or(|b| b.score < v) {
                best = Some(here);
            }
        }
    }
    best
}

type Trace = Option<Vec<(String, usize, usize, Vec<f32>)>>;

/// Where per-place nodes read places.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    /// Only where the bound allows a hit (searches).
    Bounded,
    /// Wherever the bound is above 0, so that every frame's value is exact (`--explain`).
    Exact,
    /// On every frame, bounds unused (the benches' baseline).
    BruteForce,
}

/// One evaluation: the series, its places, the minimum score and (for `--explain`) the
/// trace of every node's values.
struct Ctx<'a> {
    plan: &'a Plan,
    s: &'a LogSeries,
    places: &'a dyn PlaceSource,
    theta: f32,
    mode: Mode,
    /// Compute where each node holds ([`score_and_hold`]).
    hold: bool,
    trace: Trace,
    order: usize,
}

/// A per-place composition at place `k` of `rows` (frame `i`).
fn place_value(
    e: &PlaceExpr,
    rows: &PlaceRows,
    k: usize,
    width: usize,
    factors: &[Vec<f32>],
    i: usize,
) -> f32 {
    match e {
        PlaceExpr::Test { attr, slot, op, threshold, regions } => {
            let vehicle_only = !is_map_tag(*attr);
            if rows.regions[k] & regions != *regions || (vehicle_only && rows.kinds[k] != PlaceKind::Vehicle)
            {
                return 0.0;
            }
            test_score(*attr, *op, *threshold, rows.values[k * width + slot])
        }
        PlaceExpr::Region(bits) => f32::from(u8::from(rows.regions[k] & bits == *bits)),
        PlaceExpr::Not(x) => 1.0 - place_value(x, rows, k, width, factors, i),
        PlaceExpr::And(x, y) => {
            let a = place_value(x, rows, k, width, factors, i);
            if a == 0.0 {
                return 0.0;
            }
            a * place_value(y, rows, k, width, factors, i)
        }
        PlaceExpr::Or(x, y) => {
            let (a, b) =
                (place_value(x, rows, k, width, factors, i), place_value(y, rows, k, width, factors, i));
            a + b - a * b
        }
        PlaceExpr::Frame(f) => factors[*f][i],
    }
}

impl<'a> Ctx<'a> {
    fn new(plan: &'a Plan, s: &'a LogSeries, places: &'a dyn PlaceSource, theta: f32, mode: Mode) -> Ctx<'a> {
        Ctx { plan, s, places, theta, mode, hold: false, trace: None, order: 0 }
    }

    fn eval(&mut self, node: &Node, depth: usize) -> Vec<f32> {
        self.eval_held(node, depth).0
    }

    /// A node's scores and where it actually holds: at or above the minimum score, and for
    /// `THEN` only on the frames of the two episodes it joins (not the gap between them).
    fn eval_held(&mut self, node: &Node, depth: usize) -> (Vec<f32>, Vec<bool>) {
        let my_order = self.order;
        self.order += 1;
        let n = self.s.len();
        let (s, theta) = (self.s, self.theta);
        // Where each node holds is needed only to pick the best moments of `THEN` spans
        // (elsewhere it is where the root reaches the minimum score); skipped otherwise.
        let keep = self.hold;
        let at_least = |v: &[f32]| -> Vec<bool> {
            if keep {
                v.iter().map(|&x| x >= theta).collect()
            } else {
                Vec::new()
            }
        };
        let held = |f: &dyn Fn(usize) -> bool| -> Vec<bool> {
            if keep {
                (0..n).map(f).collect()
            } else {
                Vec::new()
            }
        };
        let (out, held) = match node {
            Node::Test { attr, op, threshold, columns, .. } => {
                let v: Vec<f32> = (0..n)
                    .map(|i| {
                        let v = columns.iter().map(|&c| s.values[c][i]).fold(f32::INFINITY, f32::min);
                        test_score(*attr, *op, *threshold, v)
                    })
                    .collect();
                let h = at_least(&v);
                (v, h)
            }
            Node::Present { columns, .. } => {
                let v: Vec<f32> = (0..n)
                    .map(|i| columns.iter().map(|&c| s.values[c][i]).fold(1.0f32, f32::min).clamp(0.0, 1.0))
                    .collect();
                let h = at_least(&v);
                (v, h)
            }
            Node::Not(a) => {
                let v: Vec<f32> = self.eval(a, depth + 1).into_iter().map(|x| 1.0 - x).collect();
                let h = at_least(&v);
                (v, h)
            }
            Node::And(a, b) => {
                let ((x, hx), (y, hy)) = (self.eval_held(a, depth + 1), self.eval_held(b, depth + 1));
                let v: Vec<f32> = x.iter().zip(&y).map(|(p, q)| p * q).collect();
                let h = held(&|i| v[i] >= theta && hx[i] && hy[i]);
                (v, h)
            }
            Node::Or(a, b) => {
                let (x, y) = (self.eval(a, depth + 1), self.eval(b, depth + 1));
                let v: Vec<f32> = x.iter().zip(&y).map(|(p, q)| p + q - p * q).collect();
                let h = at_least(&v);
                (v, h)
            }
            Node::For(a, ms) => {
                let (x, hx) = self.eval_held(a, depth + 1);
                let v = for_op(&x, s, theta, *ms);
                let h = held(&|i| v[i] >= theta && hx[i]);
                (v, h)
            }
            Node::Seq { op, lhs, rhs, within_ms } => {
                let ((x, hx), (y, hy)) = (self.eval_held(lhs, depth + 1), self.eval_held(rhs, depth + 1));
                let v = match op {
                    SeqOp::Then => then_op(&x, &y, s, theta, *within_ms),
                    SeqOp::Before => window_op(&x, &y, s, theta, *within_ms, true),
                    SeqOp::After => window_op(&x, &y, s, theta, *within_ms, false),
                };
                let h = match op {
                    SeqOp::Then => held(&|i| v[i] >= theta && (hx[i] || hy[i])),
                    _ => held(&|i| v[i] >= theta && hx[i]),
                };
                (v, h)
            }
            Node::During(a, b) => {
                let ((x, hx), y) = (self.eval_held(a, depth + 1), self.eval(b, depth + 1));
                let v = during_op(&x, &y, s, theta);
                let h = held(&|i| v[i] >= theta && hx[i]);
                (v, h)
            }
            Node::Places(p) => {
                let v = self.places_node(p, depth);
                let h = at_least(&v);
                (v, h)
            }
        };
        if let Some(t) = &mut self.trace {
            t.push((node.describe(), my_order, depth, out.clone()));
        }
        (out, held)
    }

    /// The maximum over each frame's places, read only where the bound allows it to matter.
    fn places_node(&mut self, p: &PlacesNode, depth: usize) -> Vec<f32> {
        let n = self.s.len();
        let factors: Vec<Vec<f32>> = p.factors.iter().map(|f| self.eval(f, depth + 1)).collect();
        // Brute force reads places wherever a place can matter: everywhere but where the
        // pooled column is itself the answer (one test alone).
        let bound = p.bound.as_ref().filter(|_| self.mode != Mode::BruteForce || p.bound_is_exact).map(|b| {
            let trace = self.trace.take();
            let v = self.eval(b, depth + 1);
            self.trace = trace;
            v
        });
        if p.bound_is_exact {
            return bound.unwrap_or_else(|| vec![0.0; n]);
        }
        let absent: Vec<Vec<f32>> = if self.mode == Mode::BruteForce {
            Vec::new()
        } else {
            p.absent
                .iter()
                .map(|b| {
                    let trace = self.trace.take();
                    let v = self.eval(b, depth + 1);
                    self.trace = trace;
                    v
                })
                .collect()
        };
        let width = self.plan.place_attributes.len();
        let mut rows = PlaceRows::default();
        (0..n)
            .map(|i| {
                let b = bound.as_ref().map_or(1.0, |b| b[i]);
                if b <= 0.0 {
                    return 0.0;
                }
                if self.mode == Mode::Bounded && p.cut_at_min_score && b < self.theta {
                    // Below the minimum score whatever the places say; the operators above
                    // keep it below (see `PlacesNode::cut_at_min_score`).
                    return b;
                }
                if !absent.is_empty() && absent.iter().all(|a| a[i] <= 0.0) {
                    // No place has any negated operand: the negations are 1 everywhere.
                    return b.clamp(0.0, 1.0);
                }
                self.places.places(i, &self.plan.place_attributes, &mut rows);
                (0..rows.len())
                    .map(|k| place_value(&p.expr, &rows, k, width, &factors, i))
                    .fold(0.0f32, f32::max)
                    .clamp(0.0, 1.0)
            })
            .collect()
    }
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
    spans_held(scores, None, series, opts)
}

/// [`spans`], with each span's best moment taken among the frames where the query holds
/// (`held`, from [`score_and_hold`]) when it has any.
pub fn spans_held(
    scores: &[f32],
    held: Option<&[bool]>,
    series: &LogSeries,
    opts: SpanOptions,
) -> Vec<HitSpan> {
    let mut out: Vec<HitSpan> = Vec::new();
    // The open span's hit frames: (frame in the log, score, whether the query holds there).
    let mut hits: Vec<(usize, f32, bool)> = Vec::new();
    // Score: the mean of the hit frames; best frame: the middle one of those with the top
    // score (a plateau of 1.0 shows its middle, not its first frame), among the frames
    // where the query holds.
    let close = |span: &mut HitSpan, hits: &[(usize, f32, bool)]| {
        span.score = hits.iter().map(|h| h.1).sum::<f32>() / hits.len() as f32;
        let any_held = hits.iter().any(|h| h.2);
        let candidates: Vec<&(usize, f32, bool)> = hits.iter().filter(|h| h.2 || !any_held).collect();
        let top = candidates.iter().map(|h| h.1).fold(f32::MIN, f32::max);
        let at_top: Vec<usize> = candidates.iter().filter(|h| h.1 >= top).map(|h| h.0).collect();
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
        hits.push((frame, v, held.is_none_or(|h| h[i])));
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
        // Per-place nodes look at their own frame only (their factors are checked below).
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
        score_frames(&plan, &s, &NoPlaces, 0.5)
    }

    /// A vehicle place with the given values, in `full` and `front`.
    fn vehicle(values: &[(Attribute, f32)], front: bool) -> Place {
        let mut v = vec![0.0; Attribute::COUNT];
        for &(a, x) in values {
            v[a.index()] = x;
        }
        let mut regions = crate::places::region_bit(crate::labels::Region::Full);
        if front {
            regions |= crate::places::region_bit(crate::labels::Region::Front);
        }
        Place {
            kind: PlaceKind::Vehicle,
            track_id: None,
            regions,
            values: v,
            x_m: 0.0,
            y_m: 0.0,
            map_x_m: 0.0,
            map_y_m: 0.0,
            length_m: 4.5,
            width_m: 1.8,
            yaw: 0.0,
        }
    }

    /// Scores of `q` over frames whose places are `frames`, with the pooled columns made
    /// from the places (a vehicle tag's column: the maximum over the vehicles in the region).
    fn run_places(q: &str, frames: &[Vec<Place>]) -> Vec<f32> {
        let plan = Plan::compile(&parse(q).unwrap());
        let values = plan
            .columns
            .iter()
            .map(|c| match *c {
                crate::pool::Column::Score(a, r) => frames
                    .iter()
                    .map(|ps| ps.iter().filter(|p| p.in_region(r)).map(|p| p.value(a)).fold(0.0, f32::max))
                    .collect(),
                crate::pool::Column::Presence(..) => vec![1.0; frames.len()],
            })
            .collect();
        let s = LogSeries::whole((0..frames.len() as u64).map(|i| i * 100).collect(), 100, values);
        let places = MemoryPlaces(frames.iter().map(Vec::as_slice).collect());
        let bounded = score_frames(&plan, &s, &places, 0.5);
        // The bounds only skip work: reading every frame's places gives the same scores
        // wherever a frame can be a hit.
        let brute = score_frames_brute_force(&plan, &s, &places, 0.5);
        for (b, x) in bounded.iter().zip(&brute) {
            assert!(
                (b >= &0.5) == (x >= &0.5) && (b < &0.5 || (b - x).abs() < 1e-6),
                "{q}: {bounded:?} {brute:?}"
            );
        }
        bounded
    }

    #[test]
    fn and_or_not_compose_per_place_and_while_per_frame() {
        use Attribute::{Braking, Parked, Stopped};
        let frames = vec![
            // Frame 0: one vehicle stopped, another braking.
            vec![vehicle(&[(Stopped, 0.9)], true), vehicle(&[(Braking, 0.8)], true)],
            // Frame 1: one vehicle stopped and braking.
            vec![vehicle(&[(Stopped, 0.9), (Braking, 0.8)], true)],
            // Frame 2: a parked (and stopped) vehicle in front, a stopped one behind.
            vec![vehicle(&[(Stopped, 1.0), (Parked, 1.0)], true), vehicle(&[(Stopped, 1.0)], false)],
            // Frame 3: traffic in front: stopped, not parked.
            vec![vehicle(&[(Stopped, 1.0)], true)],
        ];
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        let and = run_places("stopped AND braking", &frames);
        assert!(close(&and, &[0.0, 0.72, 0.0, 0.0]), "{and:?}");
        let while_ = run_places("stopped WHILE braking", &frames);
        assert!(close(&while_, &[0.72, 0.72, 0.0, 0.0]), "{while_:?}");
        let or = run_places("stopped OR braking", &frames);
        assert!(close(&or, &[0.9, 0.98, 1.0, 1.0]), "{or:?}");
        let traffic = run_places("(stopped AND NOT parked) IN front", &frames);
        assert!(close(&traffic, &[0.9, 0.9, 0.0, 1.0]), "{traffic:?}");
        // Alone, NOT is "no such vehicle": no stopped vehicle in front.
        let none = run_places("NOT stopped IN front", &frames);
        assert!(close(&none, &[0.1, 0.1, 0.0, 0.0]), "{none:?}");
        // IN anywhere in the AND scopes the one place.
        let a = run_places("stopped AND braking IN front", &frames);
        assert_eq!(a, and);
        // De Morgan's laws, per place.
        for (x, y) in [
            ("NOT (stopped AND braking)", "NOT stopped OR NOT braking"),
            ("NOT (stopped OR braking)", "NOT stopped AND NOT braking"),
            ("NOT (stopped AND NOT parked)", "NOT stopped OR parked"),
        ] {
            let (a, b) = (run_places(x, &frames), run_places(y, &frames));
            assert!(close(&a, &b), "{x}: {a:?}, {y}: {b:?}");
        }
        // A vehicle stopped and braking exists only in frame 1; "no such vehicle" elsewhere.
        let no_both = run_places("NOT (stopped AND braking)", &frames);
        assert!(close(&no_both, &[1.0, 0.28, 1.0, 1.0]), "{no_both:?}");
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
    fn a_then_span_is_shown_at_a_frame_where_a_side_holds() {
        let plan = Plan::compile(&parse("braking THEN stopped").unwrap());
        let a: &[f32] = &[0.9, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let b: &[f32] = &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let s = series(&plan, &[("braking@", a), ("stopped@", b)]);
        let (scores, held) = score_and_hold(&plan, &s, &NoPlaces, 0.5);
        let found = spans_held(&scores, held.as_deref(), &s, SpanOptions::default());
        assert_eq!(found.len(), 1);
        assert_eq!((found[0].first, found[0].end), (0, 8));
        // The plateau's middle (frame 4) is in the gap; the best moment is an episode frame.
        assert!([0, 1, 7].contains(&found[0].best), "{:?}", found[0]);
        // A plan without THEN needs no such frames.
        assert!(score_and_hold(&Plan::compile(&parse("braking").unwrap()), &s, &NoPlaces, 0.5).1.is_none());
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
        let scores = score_frames(&plan, &s, &NoPlaces, 0.5);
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
        let sub_scores = score_frames(&plan, &subset, &NoPlaces, 0.5);
        for gap in [500, 600] {
            let opts = SpanOptions { min_score: 0.5, max_gap_ms: gap };
            assert_eq!(spans(&sub_scores, &subset, opts), spans(&scores, &s, opts));
        }
    }
}
