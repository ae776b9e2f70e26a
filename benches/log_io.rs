//! Log IO on a real simulated log (25 s on a generated grid network, default sensor):
//! - writing it with each chunk compression (time and file size: the log-size figure and the
//!   basis for the default compression);
//! - reading `/lidar` (MB/s of sweep payload and sweeps/s) beside a raw read of the same
//!   file in the same run.
//!
//! `cargo bench --bench log_io`.

use std::path::Path;
use std::time::Instant;

mod common;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use sdvsearch::log::read::{read_log, read_log_detailed, ReadOptions};
use sdvsearch::log::write::{write_log, Compression, WriteOptions};
use sdvsearch::sim::fleet::{plan_logs, prepare_networks, simulate_log, FleetConfig};
use sdvsearch::sim::sumo::SumoTools;

fn simulated_log(dir: &Path) -> std::path::PathBuf {
    let tools = SumoTools::locate().expect("SUMO is needed: run scripts/install-deps.sh");
    let mut cfg = FleetConfig::new("grid", 1, &dir.join("fleet"));
    cfg.networks = Some(1);
    let set = prepare_networks(&tools, &cfg, &dir.join("work")).unwrap();
    let plan = plan_logs(&cfg, &set).remove(0);
    std::fs::create_dir_all(plan.path.parent().unwrap()).unwrap();
    let (prepared, map, _) = &set.networks[0];
    simulate_log(&tools, &cfg, &plan, prepared, map, &dir.join("work/log")).unwrap();
    plan.path
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let source = simulated_log(dir.path());
    let log = read_log(&source, &ReadOptions::default()).unwrap();
    let seconds = log.meta.duration as f64 * 1e-9 + 0.1;
    let raw_points: usize = log.sweeps.iter().map(|s| s.points.len() * 16).sum();
    println!(
        "log: {:.1} s, {} sweeps, {:.0} points/sweep, {:.1} MB of raw point data",
        seconds,
        log.sweeps.len(),
        raw_points as f64 / 16.0 / log.sweeps.len() as f64,
        raw_points as f64 / 1e6
    );

    // Compression: one timed write each (writes take seconds; criterion's repetition adds
    // little here), sizes scaled to a 25 s log.
    let variants = [
        ("zstd-1", Compression::Zstd, 1),
        ("zstd-3", Compression::Zstd, 3),
        ("lz4", Compression::Lz4, 0),
        ("none", Compression::None, 0),
    ];
    for (name, compression, level) in variants {
        let path = dir.path().join(format!("{name}.mcap"));
        let options = WriteOptions { compression, zstd_level: level.max(1), ..WriteOptions::default() };
        let mut times = Vec::new();
        let mut size = 0;
        for _ in 0..3 {
            let t = Instant::now();
            size = write_log(&path, &log, &options).unwrap();
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let t = Instant::now();
        read_log(&path, &ReadOptions::default()).unwrap();
        let read_s = t.elapsed().as_secs_f64();
        println!(
            "write {name:>6}: {:.1} MB per 25 s log ({:.0}% of uncompressed points), write {:.2} s median of 3, read {:.2} s",
            size as f64 / 1e6 * 25.0 / seconds,
            100.0 * size as f64 / raw_points as f64,
            times[1],
            read_s
        );
    }

    let mut group = c.benchmark_group("log_io");
    group.sample_size(10);
    let bytes = std::fs::metadata(&source).unwrap().len();
    group.throughput(Throughput::Bytes(bytes));
    group.bench_function("raw_file_read", |b| b.iter(|| std::fs::read(&source).unwrap().len()));
    group.bench_function("read_log_with_lidar", |b| {
        b.iter(|| read_log(&source, &ReadOptions::default()).unwrap().sweeps.len())
    });
    group.bench_function("read_log_without_lidar", |b| {
        b.iter(|| read_log(&source, &ReadOptions::without_lidar()).unwrap().actors.len())
    });
    group.finish();

    // Sweeps/s and payload MB/s from a median of 5 reads, beside the raw read.
    let median = common::median_of_5;
    let raw = median(&|| std::fs::read(&source).unwrap().len());
    let full = median(&|| read_log(&source, &ReadOptions::default()).unwrap().sweeps.len());
    let lidar = read_log_detailed(&source, &ReadOptions::default()).unwrap();
    let payload = lidar.topics.iter().find(|t| t.topic == "/lidar").map_or(0, |t| t.bytes);
    println!(
        "read /lidar: {:.0} sweeps/s, {:.0} MB/s of sweep payload ({:.0} MB/s of file); raw file read {:.0} MB/s; ratio {:.2}",
        lidar.log.sweeps.len() as f64 / full,
        payload as f64 / 1e6 / full,
        bytes as f64 / 1e6 / full,
        bytes as f64 / 1e6 / raw,
        raw / full
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
