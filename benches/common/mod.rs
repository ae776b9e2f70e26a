//! What several benches share.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::time::Instant;

use sdvsearch::sim::fleet::{simulate_fleet, FleetConfig};

/// The median of some timings.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `n` logs of `seconds` simulated with SUMO on one generated grid network under `dir`
/// (the paper's sensor), in path order.
pub fn grid_logs(dir: &Path, n: usize, seconds: f64) -> Vec<PathBuf> {
    let logs = dir.join("logs");
    let mut cfg = FleetConfig::new("grid", n, &logs);
    cfg.networks = Some(1);
    cfg.seconds = seconds;
    let outcomes = simulate_fleet(&cfg, &|_| {}).expect("SUMO is needed: run scripts/install-deps.sh");
    assert!(outcomes.iter().all(|o| o.result.is_ok()), "simulation failed");
    sdvsearch::inspect::find_logs(&logs).unwrap()
}

/// The median of 5 timed runs of `f`, in seconds.
pub fn median_of_5(f: &dyn Fn() -> usize) -> f64 {
    let mut t: Vec<f64> = (0..5)
        .map(|_| {
            let s = Instant::now();
            std::hint::black_box(f());
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[2]
}
