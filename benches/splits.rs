//! Search over an index of splits against one merged index of the same documents.
//!
//! `cargo bench --bench splits`: 8 splits of 4,000 synthetic logs x 250 timesteps each
//! (8 x 1,000,000 timesteps; the fleet of `benches/search.rs`, logs numbered on across the
//! splits), written as finished splits (`write_scored` with a shard), published into one
//! index (`index publish`: 9 parts, the empty generation and the 8 splits), and published
//! into a second index that is then merged (`index merge`: one part). Each query of the
//! search bench runs on both, round robin, the two alternating which goes first; p50/p99
//! of each and their ratio. The hits of the two must be identical (logs, spans, scores,
//! order). The first split alone (an index of 1,000,000 timesteps) runs in the same
//! round robin: how each query's time grows with the index.
//!
//! `SDVSEARCH_SPLIT_LOGS=N` sets the logs per split (default 4,000);
//! `SDVSEARCH_BENCH_DIR=DIR` keeps the indexes there and reuses them on the next run.

#[path = "common/synthetic.rs"]
mod synthetic;

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Instant;

use sdvsearch::index::{
    index_stats, merge, publish, write_scored, SearchOptions, SearchResult, Searcher, Shard,
};
use sdvsearch::labels::Attribute;
use sdvsearch::query::Plan;
use synthetic::{bench_root, env_count, generate, percentile, QUERIES, STEPS};

// The allocator of the `sdvsearch` binary, so that searches are timed as users run them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const SPLITS: u32 = 8;
const COMMIT_EVERY: usize = 200;
const WARMUP: usize = 3;
const REPS: usize = 30;

/// The hits as (log key, first frame, end frame, score), in ranked order.
fn hits(searcher: &Searcher, r: &SearchResult) -> Vec<(String, usize, usize, f32)> {
    r.hits
        .iter()
        .map(|h| (searcher.log(h.log).unwrap().key, h.span.first, h.span.end, h.span.score))
        .collect()
}

fn main() {
    let per_split = env_count("SDVSEARCH_SPLIT_LOGS", 4_000);
    let (_temp, root) = bench_root(&format!("splits-{per_split}"));
    let (parts, merged) = (root.join("parts"), root.join("merged"));
    let splits: Vec<PathBuf> = (0..SPLITS).map(|s| root.join(format!("split-{s}"))).collect();
    println!(
        "{SPLITS} splits of {per_split} logs x {STEPS} timesteps = {} timesteps each, {} in all, at {}",
        per_split * STEPS,
        SPLITS as usize * per_split * STEPS,
        root.display()
    );
    if sdvsearch::index::Manifest::read(&merged).unwrap().is_none() {
        let _ = std::fs::remove_dir_all(&root);
        let t = Instant::now();
        for (s, dir) in splits.iter().enumerate() {
            let logs = (s * per_split..(s + 1) * per_split).map(generate);
            let shard = Shard { index: s as u32, count: SPLITS };
            write_scored(dir, "track", Attribute::ALL, logs, COMMIT_EVERY, Some(shard)).unwrap();
        }
        println!("writing the splits: {:.1} s (generating the scores included)", t.elapsed().as_secs_f64());
        let t = Instant::now();
        publish(&parts, &splits).unwrap();
        println!("publishing {SPLITS} splits: {:.2} s", t.elapsed().as_secs_f64());
        publish(&merged, &splits).unwrap();
        let t = Instant::now();
        merge(&merged).unwrap();
        println!("merging {} parts into one: {:.1} s", SPLITS + 1, t.elapsed().as_secs_f64());
    } else {
        println!("reusing the indexes there");
    }
    for dir in [&parts, &merged] {
        let st = index_stats(dir).unwrap();
        println!(
            "{}: {} logs, {} timesteps, {} parts, {} segments, {:.1} MB = {:.2} B per timestep",
            dir.file_name().unwrap().to_string_lossy(),
            st.logs,
            st.timesteps,
            st.published_splits + 1,
            st.segments,
            st.disk_bytes as f64 / 1e6,
            st.disk_bytes_per_timestep
        );
    }

    let plans: Vec<Plan> =
        QUERIES.iter().map(|(_, q)| Plan::compile(&sdvsearch::query::parse(q).unwrap())).collect();
    let open = |d: &Path| Searcher::open(d).unwrap();
    let indexes = [open(&parts), open(&merged), open(&splits[0])];
    let (a, b) = (&indexes[0], &indexes[1]);
    let opts = SearchOptions::default();
    // times[q][index]
    let mut times = vec![vec![Vec::new(); indexes.len()]; plans.len()];
    for rep in 0..WARMUP + REPS {
        for (q, plan) in plans.iter().enumerate() {
            for k in 0..indexes.len() {
                // Rotate which goes first.
                let which = (k + rep) % indexes.len();
                let t = Instant::now();
                black_box(indexes[which].search(plan, &opts).unwrap());
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if rep >= WARMUP {
                    times[q][which].push(ms);
                }
            }
        }
    }
    println!(
        "\n{WARMUP} warm-up + {REPS} timed repetitions per query, round robin, the three indexes rotating; {} threads",
        rayon::current_num_threads()
    );
    println!(
        "| query | {SPLITS} splits p50 / p99 | merged p50 / p99 | splits / merged (p50) | one split ({} timesteps) p50 | merged / one split (p50) | hits | same hits |",
        per_split * STEPS
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---|");
    for (q, plan) in plans.iter().enumerate() {
        let (ra, rb) = (a.search(plan, &opts).unwrap(), b.search(plan, &opts).unwrap());
        let same = hits(a, &ra) == hits(b, &rb);
        let p = |k: usize, q50: f64| percentile(times[q][k].clone(), q50);
        let (a50, b50, c50) = (p(0, 0.5), p(1, 0.5), p(2, 0.5));
        println!(
            "| {} | {a50:.3} / {:.3} ms | {b50:.3} / {:.3} ms | {:.2}x | {c50:.3} ms | {:.2}x | {} | {} |",
            QUERIES[q].0,
            p(0, 0.99),
            p(1, 0.99),
            a50 / b50,
            b50 / c50,
            ra.hits.len(),
            if same { "yes" } else { "NO" }
        );
        assert!(same, "{}: the splits' hits differ from the merged index's", QUERIES[q].0);
    }
}
