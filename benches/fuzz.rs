//! The fuzz targets of `tests/fuzz_targets/mod.rs`, each for a given time (default 10 minutes):
//!
//! ```text
//! cargo bench --bench fuzz                # 600 s per target
//! SDVSEARCH_FUZZ_SECS=60 cargo bench --bench fuzz
//! ```
//!
//! Prints the cases run, the rate, and every failure with the case seed that replays it.

#[path = "../tests/fuzz_targets/mod.rs"]
mod fuzz;

use std::time::{Duration, Instant};

fn main() {
    let secs: u64 = std::env::var("SDVSEARCH_FUZZ_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(600);
    let seed: u64 = std::env::var("SDVSEARCH_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(7);
    // Panics are counted as failures by the targets; their default report would flood the
    // output.
    std::panic::set_hook(Box::new(|_| {}));
    let work = tempfile::tempdir().expect("a temporary directory");
    let mut failed = false;
    for target in ["query", "mcap", "feather"] {
        let started = Instant::now();
        let deadline = Some(started + Duration::from_secs(secs));
        let run = match target {
            "query" => fuzz::run_queries(seed, u64::MAX, deadline),
            "mcap" => fuzz::run_mcap(seed, u64::MAX, deadline, work.path()),
            _ => fuzz::run_feather(seed, u64::MAX, deadline),
        };
        let s = started.elapsed().as_secs_f64();
        println!(
            "fuzz {target}: {} cases in {s:.0} s ({:.0} cases/s), {} accepted, {} failures",
            run.cases,
            run.cases as f64 / s,
            run.accepted,
            run.failures.len()
        );
        for f in run.failures.iter().take(20) {
            println!("  {f}");
        }
        failed |= !run.failures.is_empty();
    }
    if failed {
        std::process::exit(1);
    }
}
