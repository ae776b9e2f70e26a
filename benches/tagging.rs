//! Tagging a log end to end with the learned tagger at the `paper` preset, and retagging
//! it from stored embeddings.
//!
//! `cargo bench --bench tagging`. Simulates 3 logs of 25 s (VLP-32C, ~51,000 points per
//! sweep, 10 Hz) on a generated grid network with SUMO, then times, median of 3 each, on
//! the machine's default thread count:
//! - `index build` of one log with the built-in checkpoint and `--keep-embeddings`
//!   (read the MCAP, rasterize 250 frames, run the network, pool, write the index):
//!   target under 5 s per log;
//! - the same stages separately (read; rasterize + network + pool; rasterizing alone) for
//!   where time goes;
//! - `index retag` of one attribute of that log from its stored embeddings (read the
//!   embeddings file, score, rewrite the log's documents): target at least 100x faster
//!   than full tagging. Also prints the stored embeddings' bytes per log.
//! - the training set of the 3 logs (`train::Dataset`, every 5th frame): bytes per frame
//!   packed (zstd, what the trainer holds) and unpacked, and drawing a batch of 8 (unpack
//!   the frames into input tensors, targets and masks) beside a training step on that
//!   batch (forward, loss, backward), round robin with the shipped network's inference on
//!   that batch (as the tagger runs it, and on the training pass's layers) and a matmul,
//!   median of 11 rounds; the step's ratios to inference are the medians of each round's
//!   ratio.

use std::time::Instant;

use rayon::prelude::*;
use sdvsearch::index::retag::RetagAttribute;
use sdvsearch::index::{build::Quiet, BuildOptions};
use sdvsearch::labels::Attribute;
use sdvsearch::log::read::{read_log, ReadOptions};
use sdvsearch::model::Checkpoint;
use sdvsearch::raster::{rasterize_lidar, rasterize_map};
use sdvsearch::tagger::{LearnedTagger, Tagger};
use sdvsearch::train::Dataset;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;
use common::median;

fn main() {
    sdvsearch::keep_freed_memory();
    let dir = tempfile::tempdir().unwrap();
    let paths = common::grid_logs(dir.path(), 3, 25.0);
    let one = &paths[0];

    let ckpt = Checkpoint::default_model().expect("the built-in checkpoint");
    let tagger = LearnedTagger::new(ckpt);
    let net = &tagger.checkpoint.net;
    println!(
        "model: {} ({:.2} GFLOP per frame); log {} ({:.1} MB)",
        tagger.checkpoint.describe(),
        2.0 * net.macs_per_frame() as f64 / 1e9,
        one.display(),
        std::fs::metadata(one).unwrap().len() as f64 / 1e6
    );

    // Stages.
    let mut read_s = Vec::new();
    let mut raster_s = Vec::new();
    let mut tag_s = Vec::new();
    let mut frames = 0;
    for _ in 0..3 {
        let t = Instant::now();
        let log = read_log(one, &ReadOptions::default()).unwrap();
        read_s.push(t.elapsed().as_secs_f64());
        // Rasterization alone, in parallel over frames as the tagger does it.
        let t = Instant::now();
        let r = &net.raster;
        let map = log.map.as_ref().unwrap();
        LearnedTagger::times(&log).par_iter().for_each(|&time| {
            let sdv = log.ego_pose_at(time).unwrap().to_pose2();
            std::hint::black_box((rasterize_lidar(&log, time, r), rasterize_map(map, sdv, &r.input)));
        });
        raster_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let tagged = tagger.tag(&log).unwrap();
        let _ =
            sdvsearch::pool::pool_log(&tagger.grid(), &tagged, log.map.as_ref(), tagger.vehicle_threshold());
        tag_s.push(t.elapsed().as_secs_f64());
        frames = tagged.len();
    }
    println!(
        "stages: read {:.2} s; rasterize + network + pool {:.2} s for {frames} frames ({:.1} frames/s), of which rasterizing {:.2} s",
        median(read_s.clone()),
        median(tag_s.clone()),
        frames as f64 / median(tag_s),
        median(raster_s)
    );

    // End to end: index build of the one log, fresh index each time.
    let single = dir.path().join("single");
    std::fs::create_dir_all(&single).unwrap();
    std::fs::copy(one, single.join("log.mcap")).unwrap();
    let mut build_s = Vec::new();
    let mut index = dir.path().join("index-0");
    for i in 0..3 {
        index = dir.path().join(format!("index-{i}"));
        let opts = BuildOptions { logs: vec![single.clone()], keep_embeddings: true, ..Default::default() };
        let t = Instant::now();
        let report = sdvsearch::index::build(&index, &tagger, &opts, &Quiet).unwrap();
        build_s.push(t.elapsed().as_secs_f64());
        assert_eq!(report.added, 1);
    }
    let full = median(build_s);
    let emb = std::fs::read_dir(index.join(sdvsearch::index::EMBEDDINGS_DIR))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let emb_bytes = std::fs::metadata(&emb).unwrap().len();
    println!(
        "index build, one 25 s log, end to end: median {full:.2} s (target < 5 s); stored embeddings {:.2} MB per log ({:.0} B per timestep)",
        emb_bytes as f64 / 1e6,
        emb_bytes as f64 / frames as f64
    );

    training_set(&paths, net);

    // Retag one attribute from the stored embeddings.
    let row: Vec<f32> =
        net.attribute_matrix(&[Attribute::Stopped]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let id = tagger.checkpoint.meta.backbone_id.clone();
    let mut retag_s = Vec::new();
    let mut parts = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        let attr = RetagAttribute {
            attribute: Attribute::Stopped,
            row: row.clone(),
            logit_offset: net.logit_offset(Attribute::Stopped),
        };
        let r = sdvsearch::index::retag::retag(&index, &id, &[attr], tagger.vehicle_threshold(), 64).unwrap();
        retag_s.push(t.elapsed().as_secs_f64());
        assert_eq!(r.logs, 1);
        parts.push((r.read_s, r.score_s, r.write_s));
    }
    let retag = median(retag_s);
    let part = |f: fn(&(f64, f64, f64)) -> f64| median(parts.iter().map(f).collect()) * 1e3;
    println!(
        "index retag of one attribute, same log: median {:.1} ms, {:.0}x faster than full tagging (target >= 100x); \
         of which reading the embeddings and the log's columns {:.1} ms, scoring {:.1} ms, writing the index {:.1} ms",
        retag * 1e3,
        full / retag,
        part(|p| p.0),
        part(|p| p.1),
        part(|p| p.2),
    );
}

/// The training set of the simulated logs: memory per frame, and what drawing a batch costs
/// next to the training step it feeds.
fn training_set(paths: &[std::path::PathBuf], net: &sdvsearch::model::EmbeddingNet) {
    let data = Dataset::build(paths, &Default::default(), &net.raster, 5, 1, None, &|_| {});
    assert!(data.skipped.is_empty(), "{:?}", data.skipped);
    let n = data.samples.len();
    let attrs: Vec<Attribute> = Attribute::ALL.iter().copied().filter(|a| a.is_original()).collect();
    let batch: Vec<usize> = (0..8).map(|i| i * n / 8).collect();
    let draw = || {
        let (lidar, map) = data.inputs(&batch).unwrap();
        let (lidar, map) = (lidar.into_tensor().unwrap(), map.into_tensor().unwrap());
        let (t, m) = data.targets(&batch, &attrs).unwrap();
        (lidar, map, t, m)
    };
    let (lidar, map, targets, masks) = draw();
    // The step, and the time of its parts (forward with the trace kept, loss, backward).
    let parts = std::cell::RefCell::new(Vec::new());
    let step = || {
        let t = Instant::now();
        let trace = net.forward_traced(Some(&lidar), Some(&map), &attrs).unwrap();
        let t_fwd = t.elapsed().as_secs_f64();
        let (_, grad) = sdvsearch::model::loss::loss_and_grad(
            trace.values(),
            targets.clone(),
            masks.clone(),
            &attrs,
            &Default::default(),
        )
        .unwrap();
        let t_loss = t.elapsed().as_secs_f64() - t_fwd;
        let n = trace.backward(net, &grad, true).unwrap().len();
        parts.borrow_mut().push([t_fwd, t_loss, t.elapsed().as_secs_f64() - t_fwd - t_loss]);
        n
    };
    // The network on these real frames, as the tagger runs it (f16 E, the fused header, V
    // of every attribute), and a matmul for its rate, in the same rounds as the step: a
    // trained network's activations and gradients are sparse where a random one's are
    // not, and the convolutions' kernels are chosen by that sparsity.
    let all = net.attributes().to_vec();
    let infer = || net.embed_and_values_f16(Some(&lidar), Some(&map), &all).unwrap().1.elem_count();
    // And inference on the layers the training pass runs (E formed, no f16, the header one
    // layer at a time): the step's own forward layers.
    let infer_layers = || {
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        net.values(&e, &all).unwrap().elem_count()
    };
    let dev = candle_core::Device::Cpu;
    let a = candle_core::Tensor::randn(0f32, 1.0, (1024, 1024), &dev).unwrap();
    let b = candle_core::Tensor::randn(0f32, 1.0, (1024, 1024), &dev).unwrap();
    let mm = || a.matmul(&b).unwrap().elem_count();
    let mut times = [(); 5].map(|_| Vec::new());
    for round in 0..=11 {
        let mut clock = |i: usize, f: &dyn Fn() -> usize| {
            let t = Instant::now();
            std::hint::black_box(f());
            if round > 0 {
                times[i].push(t.elapsed().as_secs_f64()); // round 0 is the warm-up
            }
        };
        clock(0, &|| draw().0.elem_count());
        clock(1, &step);
        clock(2, &infer);
        clock(3, &mm);
        clock(4, &infer_layers);
    }
    // The step against the inference of its own round: the host's speed drifts between
    // rounds, less within one.
    let ratio = median(times[1].iter().zip(&times[2]).map(|(s, i)| s / i).collect());
    let ratio_layers = median(times[1].iter().zip(&times[4]).map(|(s, i)| s / i).collect());
    let [d, s, inf, mm_s, inf_layers] = times.map(median);
    let parts = parts.into_inner();
    let part = |i: usize| median(parts[1..].iter().map(|p| p[i]).collect());
    println!(
        "training set of the 3 logs: {n} frames, {:.1} kB per frame packed, {:.1} kB unpacked ({:.0}x); \
         drawing a batch of 8 {:.1} ms, {:.1} % of a training step on it ({:.0} ms)",
        data.memory_bytes() as f64 / n as f64 / 1e3,
        data.unpacked_bytes() as f64 / n as f64 / 1e3,
        data.unpacked_bytes() as f64 / data.memory_bytes() as f64,
        d * 1e3,
        100.0 * d / s,
        s * 1e3
    );
    let matmul = 2.0 * 1024f64.powi(3) / mm_s / 1e9;
    let gflops = 2.0 * net.macs_per_frame() as f64 * 8.0 / inf / 1e9;
    println!(
        "the shipped network on that batch of 8 real frames, in the same rounds: inference as the tagger runs it \
         {:.1} ms ({:.1} frames/s, {gflops:.1} GFLOP/s = {:.0} % of matmul at {matmul:.1} GFLOP/s); \
         the training step {:.1} ms, {:.2}x that inference (median of the rounds' ratios; its forward pass \
         keeping the trace {:.1} ms, loss {:.1} ms, backward {:.1} ms)",
        inf * 1e3,
        8.0 / inf,
        100.0 * gflops / matmul,
        s * 1e3,
        ratio,
        part(0) * 1e3,
        part(1) * 1e3,
        part(2) * 1e3,
    );
    println!(
        "  inference on the training pass's layers (E formed, the header a layer at a time) {:.1} ms; \
         the training step {:.2}x that (median of the rounds' ratios)",
        inf_layers * 1e3,
        ratio_layers
    );
}
