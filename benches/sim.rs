//! Simulation throughput: simulated log-seconds per wall-second on one core, SUMO (demand,
//! warm-up, recording), FCD parsing, LiDAR ray casting at the default sensor (VLP-32C),
//! tagging and MCAP writing all included.
//!
//! `cargo bench --bench sim`. One batch is one SUMO run with four SDVs, i.e. four 25 s
//! logs, the fleet's default; everything runs on a single thread. Prints the median of
//! three batches per network. The target is at least 20 log-s per wall-s per core.

use std::time::Instant;

use sdvsearch::sim::fleet::{plan_batches, plan_logs, prepare_networks, simulate_batch, FleetConfig};
use sdvsearch::sim::sumo::SumoTools;

const SECONDS: f64 = 25.0;
const LOGS: usize = 4;

fn main() {
    // `cargo bench` passes `--bench`; there are no other options.
    let tools = SumoTools::locate().expect("SUMO is needed: run scripts/install-deps.sh");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let dir = tempfile::tempdir().unwrap();
    for network in ["grid", "berlin"] {
        let mut cfg = FleetConfig::new(network, LOGS, &dir.path().join(network));
        cfg.seconds = SECONDS;
        cfg.networks = Some(1);
        cfg.jobs = 1;
        let work = dir.path().join(format!("work-{network}"));
        let set = prepare_networks(&tools, &cfg, &work).unwrap();
        let (prepared, map, _) = &set.networks[0];
        let mut runs = Vec::new();
        for seed in 1..=3 {
            cfg.seed = seed;
            let plans = plan_logs(&cfg, &set);
            let batch = plan_batches(&cfg, &plans).remove(0);
            for p in &batch {
                std::fs::create_dir_all(p.path.parent().unwrap()).unwrap();
            }
            let t = Instant::now();
            let results = pool.install(|| {
                simulate_batch(&tools, &cfg, &batch, prepared, map, &work.join("run"), &|_, _| {})
            });
            let wall = t.elapsed().as_secs_f64();
            let figures: Vec<_> = results.into_iter().map(|r| r.unwrap()).collect();
            let log_s: f64 = figures.iter().map(|f| f.frames as f64 * 0.1).sum();
            let sumo: f64 = figures.iter().map(|f| f.sumo_s).sum();
            let cast: f64 = figures.iter().map(|f| f.cast_s).sum();
            let write: f64 = figures.iter().map(|f| f.write_s).sum();
            let label: f64 = figures.iter().map(|f| f.label_s).sum();
            let mb: f64 = figures.iter().map(|f| f.bytes as f64 / 1e6).sum::<f64>() / figures.len() as f64;
            let points: f64 =
                figures.iter().map(|f| f.points as f64 / f.frames as f64).sum::<f64>() / figures.len() as f64;
            println!(
                "{network} seed {seed}: {log_s:.0} log-s in {wall:.2} s (SUMO {sumo:.2} s, ray casting {cast:.2} s, writing {write:.2} s, tags {label:.2} s) = {:.1} log-s per wall-s per core; {points:.0} points/sweep, {mb:.1} MB per log",
                log_s / wall
            );
            runs.push(log_s / wall);
        }
        runs.sort_by(f64::total_cmp);
        println!("{network}: median {:.1} log-s per wall-s per core (target 20)", runs[1]);
    }
}
