//! Argoverse 2 import throughput: MB/s of input for `import av2` of one log, beside the raw
//! cost of reading the same files in the same run (the bytes alone, and the feather files
//! decoded into Arrow arrays), so the ratio says what the conversion and the MCAP writing
//! cost on top of reading.
//!
//! The log is written by `tests/scripts/write_av2_log.py` (pyarrow, the AV2 schema): by
//! default 150 sweeps of 90,000 points (15 s; an AV2 sensor log has about 150 sweeps of
//! 90,000 to 100,000 points). `AV2_BENCH_SWEEPS` and `AV2_BENCH_POINTS` change that.
//!
//! `cargo bench --bench av2_import`.

use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use sdvsearch::import::av2::{import_log, ImportOptions};
use sdvsearch::import::feather::Table;

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Every input file of the log (what `import` reads), recursively.
fn input_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

fn bench(c: &mut Criterion) {
    let tmp = tempfile::tempdir().unwrap();
    let (sweeps, points) = (env_or("AV2_BENCH_SWEEPS", 150), env_or("AV2_BENCH_POINTS", 90_000));
    let log = tmp.path().join("0b1e2c3d-bench-av2-log");
    let writer = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/scripts/write_av2_log.py");
    let o = Command::new("python3")
        .arg(&writer)
        .arg(&log)
        .args(["--sweeps", &sweeps.to_string(), "--points", &points.to_string()])
        .output()
        .expect("python3 runs");
    assert!(
        o.status.success(),
        "pyarrow is needed (scripts/install-deps.sh): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let files = input_files(&log);
    let feathers: Vec<&PathBuf> =
        files.iter().filter(|p| p.extension().is_some_and(|e| e == "feather")).collect();
    let bytes: u64 = files.iter().map(|p| std::fs::metadata(p).unwrap().len()).sum();
    println!(
        "av2 log: {sweeps} sweeps of {points} points, {} files, {:.1} MB of input",
        files.len(),
        bytes as f64 / 1e6
    );
    let out = tmp.path().join("out");
    let opts = ImportOptions::default();

    let raw_read = || files.iter().map(|p| std::fs::read(p).unwrap().len()).sum::<usize>();
    let decode = || feathers.iter().map(|p| Table::read(p).unwrap().rows()).sum::<usize>();
    let import = || import_log(&log, &out, &opts).unwrap().sweeps;

    let mut group = c.benchmark_group("av2_import");
    group.sample_size(10);
    group.throughput(Throughput::Bytes(bytes));
    group.bench_function("raw_file_read", |b| b.iter(raw_read));
    group.bench_function("feather_decode", |b| b.iter(decode));
    group.bench_function("import", |b| b.iter(import));
    group.finish();

    // Medians of 5, side by side.
    let median = common::median_of_5;
    let (raw, dec, imp) = (median(&raw_read), median(&decode), median(&import));
    let mbs = |s: f64| bytes as f64 / 1e6 / s;
    let out_bytes = std::fs::metadata(out.join("0b1e2c3d-bench-av2-log.mcap")).unwrap().len();
    println!(
        "import {:.0} MB/s ({imp:.2} s), feather decode {:.0} MB/s ({dec:.2} s), raw file read {:.0} MB/s ({raw:.3} s); \
         import / decode {:.1}x; output {:.1} MB",
        mbs(imp),
        mbs(dec),
        mbs(raw),
        imp / dec,
        out_bytes as f64 / 1e6
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
