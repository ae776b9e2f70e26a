//! The backward pass on raw slices: the output gradients summed through the ReLU, the
//! bias gradient, the weight gradient (sparse, direct or banded GEMM, per-band partials
//! summed in band order) and the input gradient (the transposed convolution at stride 1,
//! the sparse kernel or GEMM and scatter otherwise); a 1x1 layer's three in one pass.

use rayon::prelude::*;

use super::forward::forward;
use super::geometry::{Geo, SyncPtr};
use super::{direct, matmul, sparse, Conv, Path};

/// The sum of `x` in 16 lanes (`x[i]` into lane `i % 16`), then the lanes in order: a
/// fixed order that vectorizes, where a single running sum waits on each addition.
fn lane_sum(x: &[f32]) -> f32 {
    let mut lanes = [0f32; 16];
    let chunks = x.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += v;
        }
    }
    for (l, &v) in lanes.iter_mut().zip(rest) {
        *l += v;
    }
    lanes.iter().sum()
}

/// Writes `dst[i] = sum of gys[..][at + i]`, zero where the ReLU's output `y[at + i]` is
/// not positive (with a ReLU), 16 values at a time while they are in registers, and
/// returns their sum in 16 lanes as [`lane_sum`] adds them (the same bits). One pass, and
/// the output buffer is not zeroed first.
fn sum_masked(dst: &mut [std::mem::MaybeUninit<f32>], gys: &[&[f32]], y: Option<&[f32]>, at: usize) -> f32 {
    // One block of up to 16 values at `o` (`N` a constant for whole blocks, so that the
    // block is a few vector moves rather than a call to `memcpy`).
    #[inline(always)]
    fn block<const N: usize>(
        d: &mut [std::mem::MaybeUninit<f32>],
        lanes: &mut [f32; 16],
        gys: &[&[f32]],
        y: Option<&[f32]>,
        o: usize,
        len: usize,
    ) {
        let mut v = [0f32; 16];
        let len = if N == 16 { 16 } else { len };
        for (a, &g) in v.iter_mut().zip(&gys[0][o..o + len]) {
            *a = g;
        }
        for gy in &gys[1..] {
            for (a, &g) in v.iter_mut().zip(&gy[o..o + len]) {
                *a += g;
            }
        }
        if let Some(y) = y {
            for (a, &out) in v.iter_mut().zip(&y[o..o + len]) {
                *a = if out > 0.0 { *a } else { 0.0 };
            }
        }
        for ((l, dd), &a) in lanes.iter_mut().zip(d.iter_mut()).zip(&v) {
            dd.write(a);
            *l += a;
        }
    }
    let mut lanes = [0f32; 16];
    let mut blocks = dst.chunks_exact_mut(16);
    let mut o = at;
    for d in &mut blocks {
        block::<16>(d, &mut lanes, gys, y, o, 16);
        o += 16;
    }
    let rest = blocks.into_remainder();
    let len = rest.len();
    block::<0>(rest, &mut lanes, gys, y, o, len);
    lanes.iter().sum()
}

/// The backward pass: gradients of the input (when `input_grad`: not for the network's
/// inputs, where it is the costliest part and unused), the weights and the bias. `gys`
/// are the gradients of the output, summed (an output that two layers read has one from
/// each); `y` is the output, read for the ReLU's mask only (empty without a ReLU).
pub(super) fn backward(
    g: &Geo,
    x: &[f32],
    w: &[f32],
    y: &[f32],
    gys: &[&[f32]],
    op: Conv,
    input_grad: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let n = g.n();
    // Per output channel, while its plane is in the cache: the sum of the output
    // gradients, through the ReLU (the output is zero exactly where it was clipped), and
    // the bias gradient; without a ReLU a single output gradient is used as it is.
    let (gz, gb): (std::borrow::Cow<[f32]>, Vec<f32>) = match gys {
        [gy] if !op.relu && input_grad && g.direct() => {
            let (gx, gw, gb) = pointwise_backward(g, x, w, gy);
            return (Some(gx), gw, gb);
        }
        [gy] if !op.relu => {
            (std::borrow::Cow::Borrowed(*gy), gy.par_chunks(n.max(1)).map(lane_sum).collect())
        }
        _ => {
            let len = gys[0].len();
            let mut gz: Vec<f32> = Vec::with_capacity(len);
            let relu_out = op.relu.then_some(y);
            let gb = gz.spare_capacity_mut()[..len]
                .par_chunks_mut(n.max(1))
                .enumerate()
                .map(|(co, dst)| sum_masked(dst, gys, relu_out, co * n))
                .collect();
            // SAFETY: `sum_masked` wrote every element of every channel's chunk.
            unsafe { gz.set_len(len) };
            (gz.into(), gb)
        }
    };
    let gz = &*gz;

    // The weight gradient: the sparse kernel on a sparse input, the direct one where its
    // forward pass pays (short rows lose to the GEMM here too: on AVX2, 22.2 against 30.7 ms
    // on the 128-channel 3x3 layer at 20 x 35), else the banded GEMM.
    let bands = g.bands();
    let direct_wg = match op.path {
        Path::Gemm => false,
        Path::Direct => true,
        Path::Auto => Path::auto_runs_direct(g.k, g.wo),
    };
    let gw = if op.path != Path::Gemm && sparse::pays(g, x, sparse::Pass::WeightGrad) {
        Some(sparse::weight_grad(g, x, gz))
    } else {
        direct_wg.then(|| direct::weight_grad(g, x, gz)).flatten()
    }
    .unwrap_or_else(|| gemm_weight_grad(g, x, gz, &bands));

    if !input_grad {
        return (None, gw, gb);
    }
    // Input gradient. At stride 1 it is the convolution of the output gradient with the
    // flipped, transposed kernel (same padding), on the forward pass's kernels.
    if g.s == 1 && op.path != Path::Gemm {
        if let Some(gx) = transposed(g, w, gz, op.path) {
            return (Some(gx), gw, gb);
        }
    }
    // A strided layer's from its output gradient where that is sparse (ReLU layers' are
    // as sparse as their outputs), else the GEMM and a scatter.
    if g.s != 1 && op.path != Path::Gemm && sparse::pays(g, gz, sparse::Pass::InputGrad) {
        return (Some(sparse::input_grad(g, w, gz)), gw, gb);
    }
    (Some(dense_input_grad(g, w, gz, &bands)), gw, gb)
}

/// Output pixels per band of [`pointwise_backward`]: a band's output gradient, input and
/// input gradient (64, 32 and 32 channels of the header's full-resolution parts: 2 MB,
/// the L2 cache of a core of the development host) stay in the cache between its
/// products. Measured inside training steps on real frames, both orders of the two paths
/// alternating, the header parts' backward passes took 15.0-17.8 ms per step with bands of
/// 4,096 pixels, 16.7-18.7 with 1,024 and 21.3-23.5 one product at a time.
const POINTWISE_BAND_PIXELS: usize = 4096;

/// A 1x1 layer's input, weight and bias gradients (without a ReLU) in one pass over its
/// output gradient `gz`: per band of rows, the band's `gz` is read from memory once and its
/// three products (`W^T gz` into the input gradient, `gz x^T` and `gz 1` into the band's
/// partials) run while it is in the cache. One by one, each product streamed the whole
/// `gz` (23 MB per batch of 8 for the header's full-resolution parts, which two backbones
/// read) through memory. The partials are summed in band order, whatever the thread count.
fn pointwise_backward(g: &Geo, x: &[f32], w: &[f32], gz: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (n, plane) = (g.n(), g.h * g.w);
    let rows = (POINTWISE_BAND_PIXELS / g.wo.max(1)).clamp(1, g.ho.max(1));
    let bands: Vec<(usize, usize, usize)> = (0..g.b)
        .flat_map(|b| (0..g.ho).step_by(rows).map(move |y0| (b, y0, (y0 + rows).min(g.ho))))
        .collect();
    // Zeroed, though every value is written: `gemm` is not documented never to read its
    // destination when told not to accumulate.
    let mut gx = vec![0f32; g.c * n];
    let gxp = SyncPtr(gx.as_mut_ptr());
    let (gws, gbs): (Vec<Vec<f32>>, Vec<Vec<f32>>) = bands
        .par_iter()
        .map(|&(b, y0, y1)| {
            let (t, off) = ((y1 - y0) * g.wo, b * plane + y0 * g.w);
            let mut gw = vec![0f32; g.c_out * g.c];
            let gb: Vec<f32> = (0..g.c_out).map(|co| lane_sum(&gz[co * n + off..][..t])).collect();
            // SAFETY: live slices of the stated sizes; each band writes its own pixels of
            // every channel of `gx`.
            unsafe {
                // gw (c_out x c) = gz_band (c_out x t) @ x_band^T (t x c)
                matmul(
                    g.c_out,
                    g.c,
                    t,
                    gw.as_mut_ptr(),
                    g.c,
                    1,
                    false,
                    gz.as_ptr().add(off),
                    n,
                    1,
                    x.as_ptr().add(off),
                    1,
                    n,
                );
                // gx_band (c x t) = W^T (c x c_out) @ gz_band (c_out x t)
                matmul(
                    g.c,
                    t,
                    g.c_out,
                    gxp.get().add(off),
                    n,
                    1,
                    false,
                    w.as_ptr(),
                    1,
                    g.c,
                    gz.as_ptr().add(off),
                    n,
                    1,
                );
            }
            (gw, gb)
        })
        .unzip();
    (gx, sum_partials(&gws, g.c), sum_partials(&gbs, 1))
}

/// The input gradient by the GEMM: at stride 1 of a 1x1 layer straight into the input's
/// layout, else into a column matrix per band, scattered onto the input pixels.
pub(super) fn dense_input_grad(g: &Geo, w: &[f32], gz: &[f32], bands: &[(usize, usize, usize)]) -> Vec<f32> {
    let (n, kk) = (g.n(), g.kk());
    let mut gx = vec![0f32; g.c * g.b * g.h * g.w];
    let gxp = SyncPtr(gx.as_mut_ptr());
    if g.direct() {
        bands.par_iter().for_each(|&(b, y0, y1)| {
            let t = (y1 - y0) * g.wo;
            let off = (b * g.ho + y0) * g.wo;
            // SAFETY: each band writes its own pixels of every channel.
            unsafe {
                matmul(
                    g.c,
                    t,
                    g.c_out,
                    gxp.get().add(b * g.h * g.w + y0 * g.w),
                    g.b * g.h * g.w,
                    1,
                    false,
                    w.as_ptr(),
                    1,
                    kk,
                    gz.as_ptr().add(off),
                    n,
                    1,
                );
            }
        });
    } else {
        // Bands of an image alternate between two phases; bands in one phase are two rows
        // of bands apart, which `Geo::rows >= 2` keeps from reading the same input rows.
        let per_image = g.ho.div_ceil(g.rows);
        for phase in 0..2 {
            bands.par_iter().enumerate().filter(|(i, _)| (i % per_image) % 2 == phase).for_each_init(
                Vec::new,
                |gcols: &mut Vec<f32>, (_, &band)| {
                    let (b, y0, y1) = band;
                    let t = (y1 - y0) * g.wo;
                    let off = (b * g.ho + y0) * g.wo;
                    gcols.resize(kk * t, 0.0);
                    // SAFETY: live slices of the stated sizes.
                    unsafe {
                        // gcols (kk x t) = W^T (kk x c_out) @ gz_band (c_out x t)
                        matmul(
                            kk,
                            t,
                            g.c_out,
                            gcols.as_mut_ptr(),
                            t,
                            1,
                            false,
                            w.as_ptr(),
                            1,
                            kk,
                            gz.as_ptr().add(off),
                            n,
                            1,
                        );
                    }
                    g.scatter(gcols, band, gxp);
                },
            );
        }
    }
    gx
}

/// The weight gradient by the banded GEMM: per band `gz_band @ cols^T`, one partial per
/// band, summed in band order.
pub(super) fn gemm_weight_grad(g: &Geo, x: &[f32], gz: &[f32], bands: &[(usize, usize, usize)]) -> Vec<f32> {
    let (n, kk) = (g.n(), g.kk());
    let partials: Vec<Vec<f32>> = bands
        .par_iter()
        .map_init(Vec::new, |cols: &mut Vec<f32>, &band| {
            let (b, y0, y1) = band;
            let t = (y1 - y0) * g.wo;
            let off = (b * g.ho + y0) * g.wo;
            let mut part = vec![0f32; g.c_out * kk];
            // SAFETY: all pointers address live slices of the stated sizes.
            unsafe {
                let (rhs, rhs_cs) = if g.direct() {
                    (x.as_ptr().add(b * g.h * g.w + y0 * g.w), g.b * g.h * g.w)
                } else {
                    cols.resize(kk * t, 0.0);
                    g.fill(x, band, cols);
                    (cols.as_ptr(), t)
                };
                // part (c_out x kk) = gz_band (c_out x t) @ cols^T (t x kk)
                matmul(
                    g.c_out,
                    kk,
                    t,
                    part.as_mut_ptr(),
                    kk,
                    1,
                    false,
                    gz.as_ptr().add(off),
                    n,
                    1,
                    rhs,
                    1,
                    rhs_cs,
                );
            }
            part
        })
        .collect();
    sum_partials(&partials, kk)
}

/// The sum of per-task partial weight gradients (`C_out x row`), added in task order (so
/// the same whatever the thread count), one output channel per thread.
pub(super) fn sum_partials(partials: &[Vec<f32>], row: usize) -> Vec<f32> {
    let len = partials.first().map_or(0, Vec::len);
    let mut sum = vec![0f32; len];
    sum.par_chunks_mut(row.max(1)).enumerate().for_each(|(co, dst)| {
        for p in partials {
            for (d, s) in dst.iter_mut().zip(&p[co * row..][..row]) {
                *d += s;
            }
        }
    });
    sum
}

/// The input gradient of a stride-1 convolution: `gz` convolved with
/// `w'[c][co, k-1-ky, k-1-kx] = w[co][c, ky, kx]`, by the forward pass on `path`. `None`
/// where the geometry does not fit.
pub(super) fn transposed(g: &Geo, w: &[f32], gz: &[f32], path: Path) -> Option<Vec<f32>> {
    let (k, kk) = (g.k, g.k * g.k);
    let gt = Geo::new(&[g.c_out, g.b, g.ho, g.wo], g.c, k, 1).ok()?;
    let mut wt = vec![0f32; g.c * g.c_out * kk];
    for co in 0..g.c_out {
        for c in 0..g.c {
            for t in 0..kk {
                wt[(c * g.c_out + co) * kk + (kk - 1 - t)] = w[(co * g.c + c) * kk + t];
            }
        }
    }
    Some(forward(&gt, gz, &wt, &vec![0f32; g.c], false, path))
}
