//! The built-in checkpoint against the one it replaced, tagging the same real-city log.
//!
//! `cargo bench --bench shipped_model`. Simulates one 25 s log on SUMO's Berlin network
//! (a real city's map: more intersection polygons to paint than a generated grid), then
//! times `index build` of it end to end (read, rasterize, network, pool, write), round
//! robin (each round starting with the next tagger), 5 rounds, on the machine's default
//! thread count, with:
//! - the built-in checkpoint, map tags off the map (`--map-tags rule`, the default);
//! - the built-in checkpoint, map tags from the network (`--map-tags learned`);
//! - `assets/models/generated`, the checkpoint it replaced (trained on generated networks;
//!   the built-in one is that network continued on real cities, the same layers and sizes),
//!   map tags off the map;
//! - `assets/models/real-cities`, the step between the two, map tags off the map.
//!
//! Reports each one's median wall time, log-seconds per wall-second, and its ratio to the
//! first (the medians of each round's ratio); then, on the log read once, the same for the
//! tagger alone (rasterize + network) and for pooling: where a difference is.

use std::path::PathBuf;
use std::time::Instant;

use sdvsearch::index::{build::Quiet, BuildOptions};
use sdvsearch::log::read::{read_log, ReadOptions};
use sdvsearch::model::Checkpoint;
use sdvsearch::sim::fleet::{simulate_fleet, FleetConfig};
use sdvsearch::tagger::{LearnedTagger, MapTags, Tagger};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;
use common::median;

fn main() {
    sdvsearch::keep_freed_memory();
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let mut cfg = FleetConfig::new("berlin", 1, &logs);
    cfg.seconds = 25.0;
    let outcomes = simulate_fleet(&cfg, &|_| {}).expect("SUMO is needed: run scripts/install-deps.sh");
    assert!(outcomes.iter().all(|o| o.result.is_ok()), "simulation failed");
    let log: PathBuf = sdvsearch::inspect::find_logs(&logs).unwrap().remove(0);
    let single = dir.path().join("single");
    std::fs::create_dir_all(&single).unwrap();
    std::fs::copy(&log, single.join("log.mcap")).unwrap();
    let shipped =
        |name: &str| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/models").join(name);
    let taggers = [
        ("built-in, map tags by rule", LearnedTagger::new(Checkpoint::default_model().unwrap())),
        (
            "built-in, map tags learned",
            LearnedTagger::new(Checkpoint::default_model().unwrap()).with_map_tags(MapTags::Learned),
        ),
        ("generated, map tags by rule", LearnedTagger::new(Checkpoint::load(&shipped("generated")).unwrap())),
        (
            "real-cities, map tags by rule",
            LearnedTagger::new(Checkpoint::load(&shipped("real-cities")).unwrap()),
        ),
    ];
    for (name, t) in &taggers {
        println!("{name}: {}", t.checkpoint.describe());
    }
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); taggers.len()];
    for round in 0..5 {
        // Each round starts with another tagger, so that none always runs first.
        for j in 0..taggers.len() {
            let k = (j + round) % taggers.len();
            let tagger = &taggers[k].1;
            let index = dir.path().join(format!("index-{round}-{k}"));
            let opts = BuildOptions { logs: vec![single.clone()], ..Default::default() };
            let t = Instant::now();
            let report = sdvsearch::index::build(&index, tagger, &opts, &Quiet).unwrap();
            times[k].push(t.elapsed().as_secs_f64());
            assert_eq!(report.added, 1);
            std::fs::remove_dir_all(&index).unwrap();
        }
    }
    for (k, (name, _)) in taggers.iter().enumerate() {
        let ratio = median(times[k].iter().zip(&times[0]).map(|(a, b)| a / b).collect());
        let m = median(times[k].clone());
        println!(
            "index build, one 25 s Berlin log, {name}: median {m:.2} s ({:.1} log-s per wall-s), {ratio:.2}x the first",
            25.0 / m
        );
    }

    // Where the time goes: the tagger alone (rasterize + network, in memory) and pooling,
    // on the log read once, round robin as above.
    let read = read_log(&log, &ReadOptions::default()).unwrap();
    let mut tag_s: Vec<Vec<f64>> = vec![Vec::new(); taggers.len()];
    let mut pool_s: Vec<Vec<f64>> = vec![Vec::new(); taggers.len()];
    for round in 0..5 {
        for j in 0..taggers.len() {
            let k = (j + round) % taggers.len();
            let tagger = &taggers[k].1;
            let t = Instant::now();
            let tagged = tagger.tag(&read).unwrap();
            tag_s[k].push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            std::hint::black_box(sdvsearch::pool::pool_log(
                &tagger.grid(),
                &tagged,
                read.map.as_ref(),
                tagger.vehicle_threshold(),
            ));
            pool_s[k].push(t.elapsed().as_secs_f64());
        }
    }
    for (k, (name, _)) in taggers.iter().enumerate() {
        let ratio = median(tag_s[k].iter().zip(&tag_s[0]).map(|(a, b)| a / b).collect());
        println!(
            "{name}: rasterize + network median {:.2} s ({ratio:.2}x the first), pooling {:.3} s",
            median(tag_s[k].clone()),
            median(pool_s[k].clone())
        );
    }
}
