//! Rendering and reports: one 1000 x 1000 picture with three heat maps (target under
//! 100 ms), and a `--report` of 50 hits, thumbnails included (target under 10 s on 2
//! cores).
//!
//! `cargo bench --bench render`. Simulates 14 logs of 25 s with the default sensor
//! (VLP-32C, ~51,000 points per sweep) on one generated grid network with SUMO, indexes
//! them with the track tagger, and times:
//! - `render`: `moment_at` + `render` (+ PNG encoding separately), median of 20;
//! - the report of the first 50 hits of `pedestrian_density IN crosswalk` (spans not merged), median of 3,
//!   with the thread pool's default of one thread per core.

use std::time::Instant;

use sdvsearch::index::{build::Quiet, BuildOptions, SearchOptions, Searcher};
use sdvsearch::labels::Attribute;
use sdvsearch::log::read::{read_log, ReadOptions};
use sdvsearch::query::eval::SpanOptions;
use sdvsearch::query::{parse, Plan};
use sdvsearch::render::{moment_at, render, render_png};
use sdvsearch::report::{report_hits, write_report, ReportInput};
use sdvsearch::sim::fleet::{simulate_fleet, FleetConfig};
use sdvsearch::tagger::{Tagger, TrackTagger};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let mut cfg = FleetConfig::new("grid", 14, &logs);
    cfg.networks = Some(1);
    cfg.seconds = 25.0;
    let t = Instant::now();
    let outcomes = simulate_fleet(&cfg, &|_| {}).expect("SUMO is needed: run scripts/install-deps.sh");
    assert!(outcomes.iter().all(|o| o.result.is_ok()), "simulation failed");
    println!("fleet: 14 logs x 25 s (VLP-32C) simulated in {:.1} s", t.elapsed().as_secs_f64());

    // One picture.
    let path = sdvsearch::inspect::find_logs(&logs).unwrap().remove(0);
    let log = read_log(&path, &ReadOptions::default()).unwrap();
    let tagged = TrackTagger::default().tag(&log).unwrap();
    let at = log.actors[log.actors.len() / 2].time;
    let heat = [Attribute::VehicleDensity, Attribute::PedestrianDensity, Attribute::Stopped];
    let mut draw = Vec::new();
    let mut with_png = Vec::new();
    let mut bytes = 0;
    for _ in 0..20 {
        let t = Instant::now();
        let m = moment_at(&log, &tagged, at, &heat).unwrap();
        let pm = render(&m, 1000).unwrap();
        draw.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let m = moment_at(&log, &tagged, at, &heat).unwrap();
        bytes = render_png(&m, 1000).unwrap().len();
        with_png.push(t.elapsed().as_secs_f64() * 1e3);
        drop(pm);
    }
    println!(
        "render 1000 x 1000, 3 heat maps, {} LiDAR points, {} boxes: median {:.1} ms drawing, {:.1} ms with PNG encoding ({:.0} KB) (target 100 ms)",
        log.sweeps[log.sweeps.len() / 2].points.len(),
        log.actors[log.actors.len() / 2].actors.len(),
        median(draw),
        median(with_png),
        bytes as f64 / 1e3
    );

    // A report of 50 hits.
    let index = dir.path().join("index");
    let opts = BuildOptions { logs: vec![logs.clone()], ..Default::default() };
    sdvsearch::index::build(&index, &TrackTagger::default(), &opts, &Quiet).unwrap();
    let searcher = Searcher::open(&index).unwrap();
    let query = "pedestrian_density IN crosswalk";
    let plan = Plan::compile(&parse(query).unwrap());
    let spans = SpanOptions { min_score: 0.5, max_gap_ms: 0 };
    let result = searcher.search(&plan, &SearchOptions { spans }).unwrap();
    let shown: Vec<_> = result.hits.iter().take(50).collect();
    let mut times = Vec::new();
    for rep in 0..3 {
        let out = dir.path().join(format!("report-{rep}"));
        let t = Instant::now();
        let hits = report_hits(&searcher, &plan, &shown, 0.5).unwrap();
        let input = ReportInput {
            query: query.to_string(),
            canonical: plan.query.clone(),
            index: index.clone(),
            total_hits: result.hits.len(),
            hits,
            heat: plan.attributes(),
            thumb_size: 720,
            min_score: 0.5,
            tagger: searcher.manifest().tagger.clone(),
            model: searcher.manifest().model.clone(),
        };
        let written = write_report(&out, &input, &|| {}).unwrap();
        times.push(t.elapsed().as_secs_f64());
        assert_eq!(written.thumbnails, shown.len());
    }
    let logs_touched: std::collections::BTreeSet<_> = shown.iter().map(|h| h.log).collect();
    println!(
        "report of {} hits ({} logs read) with 720 px thumbnails on {} threads: median {:.2} s (runs {:.2?}) (target 10 s)",
        shown.len(),
        logs_touched.len(),
        rayon::current_num_threads(),
        median(times.clone()),
        times
    );
}
