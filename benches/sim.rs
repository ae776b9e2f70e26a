//! Simulation throughput: simulated log-seconds per wall-second for one log on one core,
//! SUMO, FCD parsing, LiDAR ray casting (default sensor), tagging and MCAP writing included.
//!
//! `cargo bench --bench sim`. The criterion "thrpt" line is log-seconds per second (one
//! element = one simulated second); the target is at least 20 per core.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use sdvsearch::sim::fleet::{plan_logs, prepare_networks, simulate_log, FleetConfig};
use sdvsearch::sim::sumo::SumoTools;

const SECONDS: f64 = 25.0;

fn bench(c: &mut Criterion) {
    let tools = SumoTools::locate().expect("SUMO is needed: run scripts/install-deps.sh");
    let dir = tempfile::tempdir().unwrap();
    let mut group = c.benchmark_group("sim");
    group.sample_size(10).throughput(Throughput::Elements(SECONDS as u64));
    for network in ["grid", "berlin"] {
        let mut cfg = FleetConfig::new(network, 1, &dir.path().join(network));
        cfg.seconds = SECONDS;
        cfg.networks = Some(1);
        cfg.jobs = 1;
        let work = dir.path().join(format!("work-{network}"));
        let set = prepare_networks(&tools, &cfg, &work).unwrap();
        let plan = plan_logs(&cfg, &set).remove(0);
        std::fs::create_dir_all(plan.path.parent().unwrap()).unwrap();
        let (prepared, map, _) = &set.networks[0];
        let mut last = None;
        group.bench_function(format!("{network}_25s_log_vlp32c"), |b| {
            b.iter(|| {
                last = Some(simulate_log(&tools, &cfg, &plan, prepared, map, &work.join("log")).unwrap())
            })
        });
        if let Some(f) = last {
            println!(
                "{network}: last run {:.2} s wall ({:.2} s in SUMO), {} frames, {:.0} points/sweep, {:.1} MB log; {:.1} log-s per wall-s",
                f.total_s,
                f.sumo_s,
                f.frames,
                f.points as f64 / f.frames as f64,
                f.bytes as f64 / 1e6,
                f.frames as f64 * 0.1 / f.total_s
            );
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
