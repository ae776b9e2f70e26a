//! Index build throughput and query latency on a synthetic fleet of 1,000,000 timesteps
//! (4,000 logs x 250 timesteps: 25 s at 10 Hz), against a brute-force baseline that
//! evaluates the same plans on every log from scores held in memory.
//!
//! `cargo bench --bench search`. The scores are generated, not tagged: episodes of each
//! discrete attribute (a Poisson number per log, 1-6 s, in a consistent set of regions),
//! intersections as long episodes, densities as slowly varying counts, speed as a smooth
//! value; deterministic from [`SEED`]. The index goes to a temporary directory, or to
//! `SDVSEARCH_BENCH_DIR` (kept; an index already there is reused and the build is not
//! timed).
//!
//! Figures:
//! - build: timesteps/s of `write_scored` (storage alone: no tagging; generating the scores
//!   is timed separately and subtracted), score and disk bytes per timestep, segments;
//! - each query: `Searcher::search` p50/p99 over interleaved repetitions, hits and logs
//!   evaluated; brute force (`score_frames` + `spans` on every log, hits ranked the same
//!   way) p50/p99 and its ratio to the index; the two hit sets are compared.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

#[path = "common/synthetic.rs"]
mod synthetic;

use sdvsearch::index::{index_stats, write_scored, ScoredLog, SearchOptions, Searcher};
use sdvsearch::labels::Attribute;
use sdvsearch::pool::Column;
use sdvsearch::query::eval::{
    score_frames_brute_force, spans, HitSpan, LogSeries, PlaceRows, PlaceSource, SpanOptions,
};
use sdvsearch::query::Plan;
use synthetic::{generate, FRAME_NS, QUERIES, SEED, STEPS};

// The allocator of the `sdvsearch` binary, so that searches are timed as users run them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const LOGS: usize = 4_000;
const COMMIT_EVERY: usize = 200;
const WARMUP: usize = 5;
const REPS: usize = 100;
/// Where the index goes when set (kept after the run).
const DIR_ENV: &str = "SDVSEARCH_BENCH_DIR";

/// What brute force keeps of one log: `cols[k][frame]` for `columns[k]`, and each frame's
/// places with the values of `attributes`.
struct Kept {
    cols: Vec<Vec<f32>>,
    places: Vec<PlaceRows>,
}

fn keep(log: &ScoredLog, columns: &[Column], attributes: &[Attribute]) -> Kept {
    Kept {
        cols: columns.iter().map(|c| log.frames.iter().map(|f| f.get(*c)).collect()).collect(),
        places: log
            .frames
            .iter()
            .map(|f| {
                let mut rows = PlaceRows::default();
                for p in &f.places {
                    rows.push(p, attributes);
                }
                rows
            })
            .collect(),
    }
}

/// Kept places as a [`PlaceSource`]: the attributes asked for, picked out of the kept ones.
struct KeptPlaces<'a> {
    frames: &'a [PlaceRows],
    kept: &'a [Attribute],
}

impl PlaceSource for KeptPlaces<'_> {
    fn places(&self, i: usize, attributes: &[Attribute], out: &mut PlaceRows) {
        out.clear();
        let rows = &self.frames[i];
        let picks: Vec<usize> =
            attributes.iter().map(|a| self.kept.iter().position(|k| k == a).expect("kept")).collect();
        out.kinds.extend_from_slice(&rows.kinds);
        out.regions.extend_from_slice(&rows.regions);
        let width = self.kept.len();
        for p in 0..rows.len() {
            out.values.extend(picks.iter().map(|&k| rows.values[p * width + k]));
        }
    }
}

/// The series of a plan, from the kept columns of every log.
fn series_for(plan: &Plan, union: &[Column], kept: &[Kept]) -> Vec<LogSeries> {
    let times_ms: Vec<u64> = (0..STEPS as u64).map(|t| t * FRAME_NS / 1_000_000).collect();
    kept.iter()
        .map(|k| {
            LogSeries::whole(
                times_ms.clone(),
                FRAME_NS / 1_000_000,
                plan.columns
                    .iter()
                    .map(|c| k.cols[union.iter().position(|u| u == c).expect("in the union")].clone())
                    .collect(),
            )
        })
        .collect()
}

/// Every log evaluated, every frame's places read (no bound, no candidate filter), hits
/// ranked like the index ranks them.
fn brute_force(
    plan: &Plan,
    logs: &[LogSeries],
    kept: &[Kept],
    attributes: &[Attribute],
    opts: SpanOptions,
) -> Vec<(usize, HitSpan)> {
    let mut hits = Vec::new();
    for (i, s) in logs.iter().enumerate() {
        let places = KeptPlaces { frames: &kept[i].places, kept: attributes };
        let scores = score_frames_brute_force(plan, s, &places, opts.min_score);
        hits.extend(spans(&scores, s, opts).into_iter().map(|span| (i, span)));
    }
    hits.sort_by(|(la, a), (lb, b)| {
        b.score
            .total_cmp(&a.score)
            .then((b.end_ms - b.start_ms).cmp(&(a.end_ms - a.start_ms)))
            .then(la.cmp(lb))
            .then(a.start_ms.cmp(&b.start_ms))
    });
    hits
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

fn p50_p99(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (percentile(&v, 0.50), percentile(&v, 0.99))
}

fn log_number(key: &str) -> usize {
    key.trim_start_matches("/bench/log-").trim_end_matches(".mcap").parse().expect("a bench log key")
}

fn main() {
    // `cargo bench` passes `--bench`; there are no other options.
    let plans: Vec<Plan> =
        QUERIES.iter().map(|(_, q)| Plan::compile(&sdvsearch::query::parse(q).unwrap())).collect();
    let mut union: Vec<Column> = Vec::new();
    for c in plans.iter().flat_map(|p| p.columns.iter()) {
        if !union.contains(c) {
            union.push(*c);
        }
    }
    let mut place_union: Vec<Attribute> = Vec::new();
    for a in plans.iter().flat_map(|p| p.place_attributes.iter()) {
        if !place_union.contains(a) {
            place_union.push(*a);
        }
    }

    let temp;
    let dir: PathBuf = match std::env::var_os(DIR_ENV) {
        Some(d) => PathBuf::from(d),
        None => {
            temp = tempfile::tempdir().unwrap();
            temp.path().join("index")
        }
    };
    std::fs::create_dir_all(&dir).unwrap();
    let reuse = sdvsearch::index::Manifest::read(&dir).unwrap().is_some();
    println!(
        "synthetic index: {LOGS} logs x {STEPS} timesteps = {} timesteps ({} s per log at 10 Hz), {} columns, seed {SEED:#x}, at {}",
        LOGS * STEPS,
        STEPS as u64 * FRAME_NS / 1_000_000_000,
        Column::COUNT,
        dir.display()
    );

    // 1. Build.
    let mut gen_s = 0.0;
    let mut kept: Vec<Kept> = Vec::with_capacity(LOGS);
    if reuse {
        println!(
            "{DIR_ENV}: an index is already there; reusing it (build not timed), regenerating the scores"
        );
        for i in 0..LOGS {
            let t = Instant::now();
            kept.push(keep(&generate(i), &union, &place_union));
            gen_s += t.elapsed().as_secs_f64();
        }
        println!("generating the scores: {gen_s:.2} s");
    } else {
        let logs = (0..LOGS).map(|i| {
            let t = Instant::now();
            let log = generate(i);
            kept.push(keep(&log, &union, &place_union));
            gen_s += t.elapsed().as_secs_f64();
            log
        });
        let t = Instant::now();
        let steps = write_scored(&dir, "track", Attribute::ALL, logs, COMMIT_EVERY, None).unwrap();
        let wall = t.elapsed().as_secs_f64();
        let write = wall - gen_s;
        assert_eq!(steps, (LOGS * STEPS) as u64);
        println!(
            "build: write_scored {steps} timesteps in {wall:.2} s wall, of which generating the scores {gen_s:.2} s; storage alone {write:.2} s = {:.0} timesteps/s ({:.0} logs/s), commit every {COMMIT_EVERY} logs",
            steps as f64 / write,
            LOGS as f64 / write
        );
    }
    let st = index_stats(&dir).unwrap();
    println!(
        "index: {} logs, {} timesteps, {:.2} h, {} segments; disk {:.1} MB = {:.2} bytes/timestep; score columns {:.1} MB = {:.2} bytes/timestep; places {:.1} MB = {:.2} bytes/timestep ({:.1} places per timestep, {:.2} bytes per place; other fast fields {:.1} MB, terms+postings {:.1} MB, store {:.1} MB)",
        st.logs,
        st.timesteps,
        st.hours,
        st.segments,
        st.disk_bytes as f64 / 1e6,
        st.disk_bytes_per_timestep,
        st.score_bytes as f64 / 1e6,
        st.score_bytes_per_timestep,
        st.place_bytes as f64 / 1e6,
        st.place_bytes_per_timestep,
        st.places_per_timestep,
        st.place_bytes as f64 / st.places.max(1) as f64,
        st.other_fast_bytes as f64 / 1e6,
        st.terms_bytes as f64 / 1e6,
        st.store_bytes as f64 / 1e6
    );
    println!("generated data (share of timesteps above 0 / of logs with some):");
    for (k, c) in union.iter().enumerate() {
        let frames = kept.iter().flat_map(|kp| kp.cols[k].iter()).filter(|&&x| x > 0.0).count();
        let logs = kept.iter().filter(|kp| kp.cols[k].iter().any(|&x| x > 0.0)).count();
        println!(
            "  {:<24} {:5.1} % of timesteps, {:5.1} % of logs",
            sdvsearch::query::plan::column_name(*c),
            100.0 * frames as f64 / (LOGS * STEPS) as f64,
            100.0 * logs as f64 / LOGS as f64
        );
    }

    // 2 and 3. Queries: the index and brute force, interleaved.
    let places_per_frame = kept.iter().flat_map(|k| k.places.iter()).map(PlaceRows::len).sum::<usize>()
        as f64
        / (LOGS * STEPS) as f64;
    println!("places: {places_per_frame:.1} per timestep");
    let series: Vec<Vec<LogSeries>> = plans.iter().map(|p| series_for(p, &union, &kept)).collect();
    let searcher = Searcher::open(&dir).unwrap();
    let opts = SearchOptions::default();
    let mut index_ms = vec![Vec::with_capacity(REPS); plans.len()];
    let mut brute_ms = vec![Vec::with_capacity(REPS); plans.len()];
    let t_all = Instant::now();
    for rep in 0..WARMUP + REPS {
        for (q, plan) in plans.iter().enumerate() {
            // Alternate which of the two goes first.
            for which in [rep % 2, 1 - rep % 2] {
                let t = Instant::now();
                if which == 0 {
                    black_box(searcher.search(plan, &opts).unwrap());
                } else {
                    black_box(brute_force(plan, &series[q], &kept, &place_union, opts.spans));
                }
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if rep >= WARMUP {
                    if which == 0 { &mut index_ms[q] } else { &mut brute_ms[q] }.push(ms);
                }
            }
        }
    }
    println!(
        "timing: {WARMUP} warm-up + {REPS} timed repetitions per query, queries round-robin, index and brute force alternating, {:.1} s",
        t_all.elapsed().as_secs_f64()
    );

    let mut summary = Vec::new();
    for (q, plan) in plans.iter().enumerate() {
        let (name, text) = QUERIES[q];
        let result = searcher.search(plan, &opts).unwrap();
        let brute = brute_force(plan, &series[q], &kept, &place_union, opts.spans);
        // The same hits? Index hits name logs by reference; map them to log numbers.
        let mut keys = std::collections::HashMap::new();
        let mut from_index: Vec<(usize, usize, usize, u64, u64, f32)> = result
            .hits
            .iter()
            .map(|h| {
                let n = *keys.entry(h.log).or_insert_with(|| log_number(&searcher.log(h.log).unwrap().key));
                (n, h.span.first, h.span.end, h.span.start_ms, h.span.end_ms, h.span.score)
            })
            .collect();
        let mut from_brute: Vec<(usize, usize, usize, u64, u64, f32)> =
            brute.iter().map(|(n, s)| (*n, s.first, s.end, s.start_ms, s.end_ms, s.score)).collect();
        let by_place = |a: &(usize, usize, usize, u64, u64, f32),
                        b: &(usize, usize, usize, u64, u64, f32)| {
            (a.0, a.1, a.2).cmp(&(b.0, b.1, b.2))
        };
        from_index.sort_by(by_place);
        from_brute.sort_by(by_place);
        let same = from_index.len() == from_brute.len()
            && from_index
                .iter()
                .zip(&from_brute)
                .all(|(a, b)| by_place(a, b).is_eq() && (a.5 - b.5).abs() < 1e-5);
        let hit_logs = keys.len();
        let (ip50, ip99) = p50_p99(index_ms[q].clone());
        let (bp50, bp99) = p50_p99(brute_ms[q].clone());
        println!("\n{name}: {text}");
        println!("  plan: {}; support: {}", plan.query, result.support);
        println!(
            "  index: p50 {ip50:.3} ms, p99 {ip99:.3} ms; {} hits in {hit_logs} logs; {} of {} logs evaluated ({} timesteps)",
            result.hits.len(),
            result.logs_evaluated,
            result.logs_in_index,
            result.frames_evaluated
        );
        println!(
            "  brute force: p50 {bp50:.3} ms, p99 {bp99:.3} ms; {} hits; {LOGS} logs evaluated ({} timesteps)",
            brute.len(),
            LOGS * STEPS
        );
        println!("  ratio brute-force p50 / index p50: {:.2}x", bp50 / ip50);
        if same {
            println!(
                "  hits: the index and brute force agree ({} spans, same logs, frames and scores)",
                brute.len()
            );
        } else {
            println!(
                "  WARNING: hits differ: index {} spans, brute force {} spans",
                from_index.len(),
                from_brute.len()
            );
        }
        summary.push(format!(
            "{name} ({text}): index p50 {ip50:.3} ms p99 {ip99:.3} ms; brute force p50 {bp50:.3} ms p99 {bp99:.3} ms; ratio {:.2}x; {} hits, {}/{} logs evaluated{}",
            bp50 / ip50,
            result.hits.len(),
            result.logs_evaluated,
            result.logs_in_index,
            if same { "" } else { " (HITS DIFFER from brute force)" }
        ));
    }
    println!("\nsummary ({} timesteps, {} segments):", st.timesteps, st.segments);
    for line in summary {
        println!("  {line}");
    }
}
