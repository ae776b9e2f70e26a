//! The network's speed at the `paper` preset, beside the machine's own matmul rate.
//!
//! `cargo bench --bench model [-- --quick]`. Times, median of N runs each:
//! - candle's f32 matmul on a 1024 x 1024 x 1024 product (GFLOP/s): the reference rate;
//! - the first layer (3x3 stride 2 over the 30 LiDAR channels) with this project's
//!   convolution kernel and with candle's `conv2d`;
//! - every layer alone, with the direct kernel (AVX-512 or AVX2, where the CPU has it)
//!   beside the banded GEMM (the network's `Path::Auto` takes the GEMM where
//!   `Path::auto_runs_direct` says so);
//! - inference: `embed` + `values` for a batch of 8 frames (frames/s, GFLOP/s, and the
//!   ratio to the matmul rate; target >= 50 %);
//! - a training step: forward, loss and backward for a batch of 8 frames (ratio to an
//!   inference step of the same batch; target <= 3x), by the network's own backward pass
//!   (`model::backprop`, what `train` runs) and by candle's autograd.
//!
//! The matmul, the two inference paths and the two training steps run round robin (one of
//! each per round), so that their ratios compare the same minutes of a shared machine.
//!
//! Inputs are random occupancy at the densities of the simulated fleet's frames: 3 % of the
//! LiDAR cells (2.6-3.1 % measured over the test logs of each network) and 8 % of the map's
//! (7-21 %). Speed depends on the values only through that density: the first LiDAR layer
//! takes the sparse kernels (`conv::sparse`, inputs at most 1/16 non-zero). In the per-layer
//! times that layer gets the LiDAR's density and every other layer the map's (the dense
//! kernels' speed does not depend on it). GFLOP/s are the dense layer's FLOPs over the time
//! taken, whichever kernel ran.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use sdvsearch::labels::Attribute;
use sdvsearch::model::conv::Path;
use sdvsearch::model::{EmbeddingNet, ModelConfig};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> f64 {
    f(); // warm-up
    median(
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(f());
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn main() {
    sdvsearch::keep_freed_memory();
    let quick = std::env::args().any(|a| a == "--quick");
    let runs = if quick { 3 } else { 7 };
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, (1024, 1024), &dev).unwrap();
    let t = time(runs, || a.matmul(&b).unwrap());
    let matmul_gflops = 2.0 * 1024f64.powi(3) / t / 1e9;
    println!("matmul 1024^3 f32: median {:.2} ms, {matmul_gflops:.1} GFLOP/s", t * 1e3);

    let net = EmbeddingNet::new(ModelConfig::paper(), Attribute::ALL, 1).unwrap();
    let r = net.raster.clone();
    let batch = 8;
    let occupancy = |c: usize, density: f64| {
        Tensor::rand(0f32, 1.0, (c, batch, r.input.rows, r.input.cols), &dev)
            .unwrap()
            .ge(1.0 - density)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
    };
    let lidar = occupancy(r.lidar_channels(), 0.03);
    let map = occupancy(15, 0.08);
    let flop = 2.0 * net.macs_per_frame() as f64;
    println!(
        "network (paper preset): {} parameters, {:.3} GFLOP per frame, batch {batch}",
        net.num_params(),
        flop / 1e9
    );

    // The first layer alone: our banded conv against candle's conv2d (on (B, C, H, W)).
    let w1 = Tensor::randn(0f32, 0.1, (32, r.lidar_channels() * 9), &dev).unwrap();
    let b1 = Tensor::zeros(32, DType::F32, &dev).unwrap();
    let t_ours = time(runs, || sdvsearch::model::ops::conv2d(&lidar, &w1, &b1, 3, 2, true).unwrap());
    let lidar_bchw = lidar.permute((1, 0, 2, 3)).unwrap().contiguous().unwrap();
    let w1_4 = w1.reshape((32, r.lidar_channels(), 3, 3)).unwrap();
    let t_candle = time(runs, || lidar_bchw.conv2d(&w1_4, 1, 2, 1, 1).unwrap());
    let layer_flop =
        2.0 * 32.0 * (r.lidar_channels() * 9) as f64 * (batch * r.output.rows * r.output.cols) as f64;
    println!(
        "forward kernel: {}",
        match Path::direct_isa() {
            Some(isa) => format!("direct {isa} (the banded GEMM beside it per layer)"),
            None => "banded GEMM".to_string(),
        }
    );
    println!(
        "first layer (3x3 stride 2, {} -> 32): ours {:.1} ms ({:.1} GFLOP/s), candle conv2d {:.1} ms ({:.1} GFLOP/s)",
        r.lidar_channels(),
        t_ours * 1e3,
        layer_flop / t_ours / 1e9,
        t_candle * 1e3,
        layer_flop / t_candle / 1e9
    );

    // Every convolution alone, forward (where inference time goes), on its real input size.
    let mut in_dims = std::collections::BTreeMap::new();
    let (mut sum_layers, mut sum_gemm, mut sum_auto) = (0.0, 0.0, 0.0);
    for l in net.layers() {
        let prefix = l.name.split('.').next().unwrap_or("");
        let (h, w) = if l.name.contains("header") && !l.name.starts_with("header") {
            // The header part of stage s runs at that stage's resolution.
            let s: u32 = l.name.chars().last().and_then(|c| c.to_digit(10)).unwrap_or(0);
            (r.output.rows.div_ceil(1 << s), r.output.cols.div_ceil(1 << s))
        } else if l.name.starts_with("header") {
            (r.output.rows, r.output.cols)
        } else {
            *in_dims.entry(prefix.to_string()).or_insert((r.input.rows, r.input.cols))
        };
        let density = if l.name == "lidar.stage0.down" { 0.03 } else { 0.08 };
        let x = occupancy(l.c_in, density)
            .narrow(2, 0, h)
            .unwrap()
            .narrow(3, 0, w)
            .unwrap()
            .contiguous()
            .unwrap();
        let wt = Tensor::randn(0f32, 0.1, (l.c_out, l.c_in * l.kernel * l.kernel), &dev).unwrap();
        let bias = Tensor::zeros(l.c_out, DType::F32, &dev).unwrap();
        let on = |path| {
            time(runs, || {
                sdvsearch::model::ops::conv2d_on(&x, &wt, &bias, l.kernel, l.stride, true, path).unwrap()
            })
        };
        let (t, t_gemm) = (on(Path::Direct), on(Path::Gemm));
        let (ho, wo) = (h.div_ceil(l.stride), w.div_ceil(l.stride));
        if l.kernel == 3 {
            in_dims.insert(prefix.to_string(), (ho, wo));
        }
        let f = 2.0 * (l.c_out * l.c_in * l.kernel * l.kernel * batch * ho * wo) as f64;
        sum_layers += t;
        sum_gemm += t_gemm;
        sum_auto += if Path::auto_runs_direct(l.kernel, wo) { t } else { t_gemm };
        println!(
            "  layer {:<20} {:>3} -> {:>3} at {ho:>3} x {wo:>3}: {:6.1} ms, {:6.1} GFLOP/s (banded GEMM {:6.1} ms, {:6.1} GFLOP/s)",
            l.name,
            l.c_in,
            l.c_out,
            t * 1e3,
            f / t / 1e9,
            t_gemm * 1e3,
            f / t_gemm / 1e9
        );
    }
    println!(
        "  sum of the layers: {:.1} ms per batch of {batch} (banded GEMM everywhere: {:.1} ms; the network's choice per layer: {:.1} ms)",
        sum_layers * 1e3,
        sum_gemm * 1e3,
        sum_auto * 1e3
    );

    // The header's full-resolution layers: one by one (training's path) and fused (the
    // tagger's), on the first stages' real shapes.
    {
        let (h, w) = (r.output.rows, r.output.cols);
        let feat = |c: usize, rows: usize, cols: usize| {
            occupancy(c, 0.5).narrow(2, 0, rows).unwrap().narrow(3, 0, cols).unwrap().contiguous().unwrap()
        };
        let param = |name: &str| net.params()[name].as_tensor().clone();
        let (l0, m0) = (feat(32, h, w), feat(16, h, w));
        let (c1, c2) = (feat(64, h / 2, w / 2), feat(64, h / 4, w / 4));
        let (lw, lb, mw, mb) = (
            param("lidar.header0.weight"),
            param("lidar.header0.bias"),
            param("map.header0.weight"),
            param("map.header0.bias"),
        );
        let (ew, eb) = (param("header.embedding.weight"), param("header.embedding.bias"));
        let ops = |x: &Tensor, w: &Tensor, b: &Tensor, relu| {
            sdvsearch::model::ops::conv2d(x, w, b, 1, 1, relu).unwrap()
        };
        let t_layers = time(runs, || {
            let s0 = (ops(&l0, &lw, &lb, false) + ops(&m0, &mw, &mb, false)).unwrap();
            let hidden = sdvsearch::model::ops::merge(&s0, &c1, &c2).unwrap();
            ops(&hidden, &ew, &eb, false)
        });
        let t_fused = time(runs, || {
            sdvsearch::model::ops::fused_header(
                &[(&l0, &lw, &lb), (&m0, &mw, &mb)],
                [&c1, &c2],
                (&ew, &eb),
                None,
                true,
            )
            .unwrap()
        });
        let f = 2.0 * ((32 + 16) * 64 + 64 * 64) as f64 * (batch * h * w) as f64;
        println!(
            "header at full resolution (two 1x1 parts, sum, merge, 1x1 embedding): layers one by one {:.1} ms ({:.1} GFLOP/s), fused {:.1} ms ({:.1} GFLOP/s){}",
            t_layers * 1e3,
            f / t_layers / 1e9,
            t_fused * 1e3,
            f / t_fused / 1e9,
            if Path::direct_isa().is_none() { " (no fused kernel on this CPU: the layers)" } else { "" }
        );
    }

    let attrs = &Attribute::ALL.iter().copied().filter(|a| a.is_original()).collect::<Vec<_>>();
    let pixels = r.output.rows * r.output.cols;
    let n = attrs.len() * batch * pixels;
    let targets: Vec<f32> = (0..n).map(|i| if i % 97 == 0 { 1.0 } else { 0.0 }).collect();
    let masks = vec![1f32; n];
    let vars = net.backbone_vars();
    let inference = || {
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        net.values(&e, Attribute::ALL).unwrap()
    };
    // What the tagger runs: E rounded to f16, the header's full-resolution layers fused
    // where the CPU has the kernels.
    let tagger = || net.embed_and_values_f16(Some(&lidar), Some(&map), Attribute::ALL).unwrap();
    // What `train` runs: the network's own backward pass.
    let step = || {
        let trace = net.forward_traced(Some(&lidar), Some(&map), attrs).unwrap();
        let (_, grad_v) = sdvsearch::model::loss::loss_and_grad(
            trace.values(),
            targets.clone(),
            masks.clone(),
            attrs,
            &Default::default(),
        )
        .unwrap();
        trace.backward(&net, &grad_v, true).unwrap().len()
    };
    // The same step through candle's autograd (what `train` ran before `model::backprop`).
    let autograd_step = || {
        let e = net.embed(Some(&lidar), Some(&map)).unwrap();
        let v = net.values(&e, attrs).unwrap();
        let (loss, _) =
            sdvsearch::model::loss::loss(&v, targets.clone(), masks.clone(), attrs, &Default::default())
                .unwrap();
        let grads = loss.backward().unwrap();
        vars.iter().filter(|v| grads.get(v.as_tensor()).is_some()).count()
    };
    // Round robin: each round runs all five once, so that every ratio below compares
    // times taken in the same minutes of a shared machine.
    let mut times = [(); 5].map(|_| Vec::new());
    for round in 0..=runs {
        let mut clock = |i: usize, f: &dyn Fn() -> usize| {
            let t = Instant::now();
            std::hint::black_box(f());
            if round > 0 {
                times[i].push(t.elapsed().as_secs_f64()); // round 0 is the warm-up
            }
        };
        clock(0, &|| a.matmul(&b).map(|t| t.elem_count()).unwrap());
        clock(1, &|| inference().elem_count());
        clock(2, &|| tagger().1.elem_count());
        clock(3, &step);
        clock(4, &autograd_step);
    }
    // The step against the inference of its own round (the host's speed drifts between
    // rounds, less within one).
    let per_round = |a: usize, b: usize| median(times[a].iter().zip(&times[b]).map(|(x, y)| x / y).collect());
    let (ratio_inf, ratio_tag) = (per_round(3, 1), per_round(3, 2));
    let [t_mm, t_inf, t_tag, t_train, t_autograd] = times.map(median);
    let matmul_gflops = 2.0 * 1024f64.powi(3) / t_mm / 1e9;
    println!("in the same rounds: matmul 1024^3 f32 median {:.2} ms, {matmul_gflops:.1} GFLOP/s", t_mm * 1e3);
    let gflops = flop * batch as f64 / t_inf / 1e9;
    println!(
        "inference: median {:.1} ms per batch of {batch}, {:.1} frames/s, {gflops:.1} GFLOP/s = {:.0} % of matmul",
        t_inf * 1e3,
        batch as f64 / t_inf,
        100.0 * gflops / matmul_gflops
    );
    let gflops_tag = flop * batch as f64 / t_tag / 1e9;
    println!(
        "inference as the tagger runs it (f16 E, fused header with V): median {:.1} ms per batch of {batch}, {:.1} frames/s, {gflops_tag:.1} GFLOP/s = {:.0} % of matmul",
        t_tag * 1e3,
        batch as f64 / t_tag,
        100.0 * gflops_tag / matmul_gflops
    );
    println!(
        "training step (forward, loss, backward by model::backprop): median {:.1} ms per batch of {batch}, {:.2}x inference, {:.2}x the tagger's (medians of the rounds' ratios)",
        t_train * 1e3,
        ratio_inf,
        ratio_tag
    );
    println!(
        "  the same step by candle's autograd: median {:.1} ms, {:.2}x inference ({:.0} % longer)",
        t_autograd * 1e3,
        t_autograd / t_inf,
        100.0 * (t_autograd / t_train - 1.0)
    );
}
