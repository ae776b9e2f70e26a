//! Tagging throughput of the Ray driver (`scripts/ray_index.py`) with 1 and 2 workers on
//! this machine, against the same shard builds run as plain processes, and the driver's
//! overhead per shard.
//!
//! `cargo bench --bench ray` (needs SUMO and Ray: `scripts/install-deps.sh`): 16 logs of
//! 8 s simulated on one grid network, tagged by the learned tagger (built-in checkpoint)
//! in 8 shards of one `--jobs 1` process each. A local cluster of two nodes with one CPU
//! each; "1 worker" is the driver with `--concurrency 1`, "2 workers" without a limit. The
//! baselines run the same 8 `index build --shard I/8` commands directly, one at a time
//! and two at a time. Every variant builds from nothing into fresh directories and ends
//! with one `index publish` (the direct ones too). Variants round robin, median of 3.
//! The overhead per shard is (Ray with 1 worker - direct one at a time) / 8.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

const LOGS: usize = 16;
const SECONDS: f64 = 8.0;
const SHARDS: u32 = 8;
const REPS: usize = 3;
const BIN: &str = env!("CARGO_BIN_EXE_sdvsearch");

fn ray(args: &[&str]) {
    let o = Command::new("ray").args(args).env("RAY_USAGE_STATS_ENABLED", "0").output().expect("ray runs");
    assert!(o.status.success(), "ray {args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

fn shard_build(logs: &Path, work: &Path, i: u32) -> Command {
    let mut c = Command::new(BIN);
    c.args(["index", "build", "--jobs", "1", "--shard", &format!("{i}/{SHARDS}"), "--logs"])
        .arg(logs)
        .arg("--index")
        .arg(work.join(format!("shard-{i:05}-of-{SHARDS:05}")))
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    c
}

fn publish(work: &Path, index: &Path) {
    let mut splits: Vec<PathBuf> =
        std::fs::read_dir(work).unwrap().flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
    splits.sort();
    let o =
        Command::new(BIN).args(["index", "publish", "--index"]).arg(index).args(&splits).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The 8 shard builds as plain processes, `parallel` at a time, then the publish.
fn direct(logs: &Path, root: &Path, parallel: usize) -> f64 {
    let work = root.join("work");
    let t = Instant::now();
    let mut next = 0;
    let mut running = Vec::new();
    while next < SHARDS || !running.is_empty() {
        while next < SHARDS && running.len() < parallel {
            running.push(shard_build(logs, &work, next).spawn().unwrap());
            next += 1;
        }
        let mut child: std::process::Child = running.remove(0);
        assert!(child.wait().unwrap().success());
    }
    publish(&work, &root.join("index"));
    t.elapsed().as_secs_f64()
}

/// The Ray driver, at most `concurrency` shards at a time (0: no limit).
fn driver(logs: &Path, root: &Path, address: &str, concurrency: usize) -> (f64, serde_json::Value) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/ray_index.py");
    let t = Instant::now();
    let o = Command::new("python3")
        .arg(script)
        .args(["--address", address, "--shards", &SHARDS.to_string(), "--bin", BIN])
        .args(["--concurrency", &concurrency.to_string()])
        .arg("--logs")
        .arg(logs)
        .arg("--index")
        .arg(root.join("index"))
        .arg("--work")
        .arg(root.join("work"))
        .env("RAY_USAGE_STATS_ENABLED", "0")
        .output()
        .unwrap();
    let wall = t.elapsed().as_secs_f64();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    (wall, serde_json::from_str(out.lines().last().unwrap()).unwrap())
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let logs_dir = dir.path().join("logs");
    let logs = common::grid_logs(dir.path(), LOGS, SECONDS);
    let log_seconds = LOGS as f64 * SECONDS;
    println!("{} logs of {SECONDS} s ({log_seconds} log-s), {SHARDS} shards, learned tagger", logs.len());

    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let address = format!("127.0.0.1:{port}");
    let temp = format!("/tmp/sdvray-bench-{}", std::process::id());
    let common_args = ["--num-cpus=1", "--object-store-memory=100000000", "--disable-usage-stats"];
    let t = Instant::now();
    let head = format!("--port={port}");
    let temp_dir = format!("--temp-dir={temp}");
    ray(&[&["start", "--head", &head, "--include-dashboard=false", &temp_dir][..], &common_args[..]].concat());
    let to = format!("--address={address}");
    ray(&[&["start", &to][..], &common_args[..]].concat());
    println!("starting the cluster (a head and a worker node): {:.1} s", t.elapsed().as_secs_f64());

    let names = ["direct, 1 at a time", "direct, 2 at a time", "Ray, 1 worker", "Ray, 2 workers"];
    let mut times = vec![Vec::new(); names.len()];
    let mut init = Vec::new();
    for rep in 0..REPS {
        for (v, _) in names.iter().enumerate() {
            let root = dir.path().join(format!("run-{rep}-{v}"));
            let wall = match v {
                0 => direct(&logs_dir, &root, 1),
                1 => direct(&logs_dir, &root, 2),
                _ => {
                    let (wall, summary) = driver(&logs_dir, &root, &address, if v == 2 { 1 } else { 0 });
                    init.push(summary["ray_init_s"].as_f64().unwrap());
                    wall
                }
            };
            times[v].push(wall);
            let _ = std::fs::remove_dir_all(&root);
        }
    }
    ray(&["stop", "--force"]);
    let _ = std::fs::remove_dir_all(&temp);

    let med: Vec<f64> = times.iter().map(|t| common::median(t.clone())).collect();
    println!("\n| variant | median wall | log-s per wall-s | runs |");
    println!("|---|---:|---:|---|");
    for (v, name) in names.iter().enumerate() {
        let runs: Vec<String> = times[v].iter().map(|t| format!("{t:.1}")).collect();
        println!("| {name} | {:.1} s | {:.2} | {} |", med[v], log_seconds / med[v], runs.join(", "));
    }
    println!("\nRay 2 workers / 1 worker throughput: {:.2}x", med[2] / med[3]);
    println!("direct 2 / 1 at a time throughput: {:.2}x", med[0] / med[1]);
    println!(
        "driver overhead per shard: {:.2} s ((Ray, 1 worker - direct, 1 at a time) / {SHARDS}); of it, reaching the cluster {:.2} s per run",
        (med[2] - med[0]) / SHARDS as f64,
        common::median(init)
    );
}
