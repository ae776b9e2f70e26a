//! Convolution of a sparse input: the forward pass and the weight gradient computed from
//! the input's non-zero values alone, for the network's LiDAR occupancy (about 3 % of its
//! cells are set in the simulated fleet's logs), and the sparse activations and gradients of
//! a trained network ([`max_density`] decides); and a strided layer's input gradient from
//! the non-zero values of its output gradient alone (the transposed geometry).
//!
//! A dense kernel multiplies every input value by every weight that reads it; here each
//! non-zero value `v` at `(c, iy, ix)` adds `v` times the weights of each tap that reads it
//! (`C_out` of them, contiguous) onto that output pixel's accumulator: the same products,
//! the zero ones skipped. Accumulators are pixel-major (`C_out` floats per output pixel,
//! rounded up to whole vectors) in a per-task buffer of a few output rows, transposed into
//! the network's channel-major layout at the end. Plain Rust loops the compiler vectorizes,
//! compiled three times: for the baseline CPU and, behind run-time checks, with AVX2 and FMA
//! (fused multiply-adds; it differs from the baseline by rounding) and with AVX-512 (the
//! same fused multiply-adds per lane on vectors twice as wide: the same bits as AVX2).
//!
//! Every output (and every weight gradient) is summed in a fixed order: input channels,
//! input rows, input columns, taps; the weight gradient's per-task partials in task order.
//! The result does not depend on the thread count; it differs from the dense kernels by
//! rounding only.

use rayon::prelude::*;

use super::backward::sum_partials;
use super::geometry::Geo;

/// Which pass a sparse kernel would run: their costs differ, and so do their break-evens.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Pass {
    Forward,
    WeightGrad,
    /// The input gradient of a strided layer from its sparse output gradient (a stride-1
    /// layer's is a forward pass: [`super::backward::transposed`]).
    InputGrad,
}

/// The largest fraction of non-zero input values at which the sparse kernel of `pass` runs
/// on a 3x3 convolution with `c_out` output channels (for the input gradient, the layer's
/// input channels, which it updates; none on a 1x1 layer).
///
/// A non-zero value costs one accumulator update of `C_out` lanes per tap that reads it,
/// against a dense kernel's `C_out` products per value per tap at several times the rate,
/// so the break-even grows with `C_out`. Measured per layer inside a training step of the
/// shipped network on real frames (both kernels on the same call, best of two), the
/// forward pass broke even near 1/8 non-zero at 64 channels and near 1/5 at 128, and lost
/// 3x at 16 channels and 15 %; the weight gradient broke even near 1/8 at 32 channels,
/// won 1.5x at 1/4 at 128 and 2.5x at 1/10 at 64; a strided layer's input gradient
/// (against the GEMM and scatter; its lanes are the input channels) broke even near 1/10
/// at 32 input channels and 1/8 at 16, and won 1.4-1.9x at 6-14 % on 64 and 128. A 1x1
/// layer does one update per value: the sparse forward pass was 1.4-2.3x slower than the
/// dense one on every 1x1 layer, at 3-6 % non-zero.
pub(super) fn max_density(k: usize, c_out: usize, pass: Pass) -> f64 {
    if k != 3 {
        return 0.0;
    }
    let per_channel = match pass {
        Pass::Forward => 640.0,
        Pass::WeightGrad => 320.0,
        Pass::InputGrad => INPUT_GRAD_PER_CHANNEL,
    };
    (c_out as f64 / per_channel).min(0.25)
}

/// The input gradient's break-even, in non-zero output-gradient values per input channel
/// (see [`max_density`]).
const INPUT_GRAD_PER_CHANNEL: f64 = 320.0;

/// Output rows per task.
const ROWS: usize = 8;
/// Partial sums of a weight gradient, each over consecutive tasks' rows: enough to keep 2
/// to 4 threads busy, few enough that zeroing and summing them is small beside the work.
const WEIGHT_GRAD_PARTIALS: usize = 8;
/// Accumulators per output pixel are `C_out` rounded up to a multiple of this.
const CHUNK: usize = 8;
/// Input values per block when looking for non-zeros: a block's non-zeros are the set bits
/// of one mask.
const BLOCK: usize = 16;

/// Whether `v` is not zero (either sign; NaN counts as non-zero): its bits past the sign.
/// Integer arithmetic, so that loops over values vectorize.
fn nonzero(v: f32) -> bool {
    v.to_bits() << 1 != 0
}

/// Bit `j` set where `chunk[j]` (at most [`BLOCK`] values) is not zero. With `AVX2` (only
/// where the CPU has it: the caller is compiled for it), two vector comparisons.
#[inline(always)]
fn nonzero_mask<const AVX2: bool>(chunk: &[f32]) -> u32 {
    #[cfg(target_arch = "x86_64")]
    if AVX2 && chunk.len() == 16 {
        use std::arch::x86_64::*;
        // SAFETY: the CPU has AVX2 (`AVX2`); 16 floats are read from a slice of 16.
        unsafe {
            let z = _mm256_setzero_ps();
            let lo = _mm256_cmp_ps::<_CMP_NEQ_UQ>(_mm256_loadu_ps(chunk.as_ptr()), z);
            let hi = _mm256_cmp_ps::<_CMP_NEQ_UQ>(_mm256_loadu_ps(chunk.as_ptr().add(8)), z);
            return _mm256_movemask_ps(lo) as u32 | (_mm256_movemask_ps(hi) as u32) << 8;
        }
    }
    chunk.iter().enumerate().fold(0u32, |m, (j, &v)| m | u32::from(nonzero(v)) << j)
}

/// The non-zero values of `x` (at most 2^32 of them: callers pass pieces).
fn nonzeros(x: &[f32]) -> usize {
    x.iter().map(|&v| u32::from(nonzero(v))).sum::<u32>() as usize
}

/// Whether the sparse kernel of `pass` runs on input `x` of `g`: at most
/// [`max_density`] of it is non-zero, by a count over every eighth block of 4096 values
/// (the choice changes the speed only, and rounding; the same input always gets the same
/// choice). A few blocks are looked at first, so that dense inputs cost almost nothing to
/// turn down.
pub(super) fn pays(g: &Geo, x: &[f32], pass: Pass) -> bool {
    const SAMPLE: usize = 4096;
    // A value updates the accumulators of the pass's outputs: the layer's output channels,
    // or for the input gradient its input channels.
    let lanes = if pass == Pass::InputGrad { g.c } else { g.c_out };
    let max = max_density(g.k, lanes, pass);
    if max <= 0.0 {
        return false;
    }
    let blocks: Vec<&[f32]> = x.chunks(SAMPLE).step_by(8).collect();
    let first = &blocks[..blocks.len().min(4)];
    let seen: usize = first.iter().map(|b| nonzeros(b)).sum();
    let len: usize = first.iter().map(|b| b.len()).sum();
    if seen as f64 > 2.0 * max * len as f64 {
        return false;
    }
    let seen: usize = blocks.par_iter().map(|b| nonzeros(b)).sum();
    let len: usize = blocks.iter().map(|b| b.len()).sum();
    seen as f64 <= max * len as f64
}

/// The tasks: (image, first output row) of every `ROWS` output rows.
fn tasks(g: &Geo) -> Vec<(usize, usize)> {
    (0..g.b).flat_map(|b| (0..g.ho).step_by(ROWS).map(move |oy| (b, oy))).collect()
}

/// The taps that read each input position along one axis: for input index `i` (a row or
/// a column), every `(tap, output index)` with `s out + tap - p = i`, `out < outputs`.
/// Computed once per call, so that the loops over non-zeros do no division.
struct Hits {
    /// Entries of input `i`: `at[i]..at[i + 1]`.
    at: Vec<usize>,
    entries: Vec<(usize, usize)>,
}

impl Hits {
    fn new(inputs: usize, outputs: usize, g: &Geo) -> Hits {
        Hits::build(inputs, g.k, |i, tap| {
            let t = (i + g.p).checked_sub(tap)?;
            (t % g.s == 0 && t / g.s < outputs).then_some(t / g.s)
        })
    }

    /// The transposed map, for the input gradient: for output-gradient index `i`, every
    /// `(tap, input index u)` with `u = s i + tap - p`, `u < inputs` (`g` is the layer's
    /// own geometry).
    fn transposed(outputs: usize, inputs: usize, g: &Geo) -> Hits {
        Hits::build(outputs, g.k, |i, tap| (g.s * i + tap).checked_sub(g.p).filter(|&u| u < inputs))
    }

    /// The entries `(tap, target(i, tap))` of every index `i < n` and tap `< k` that has
    /// a target.
    fn build(n: usize, k: usize, target: impl Fn(usize, usize) -> Option<usize>) -> Hits {
        let mut at = Vec::with_capacity(n + 1);
        let mut entries = Vec::new();
        for i in 0..n {
            at.push(entries.len());
            entries.extend((0..k).filter_map(|tap| Some((tap, target(i, tap)?))));
        }
        at.push(entries.len());
        Hits { at, entries }
    }

    fn of(&self, i: usize) -> &[(usize, usize)] {
        &self.entries[self.at[i]..self.at[i + 1]]
    }
}

/// Calls `f(c, tap, v, pixel)` for every non-zero input value `v` of image `b` and every
/// tap that reads it for an output row in `rows`: `tap = ky k + kx`, `pixel` the output
/// pixel's index among those rows (`(oy - rows.start) W' + ox`). In the order input
/// channel, input row, input column, tap.
#[inline(always)]
fn visit<const AVX2: bool>(
    g: &Geo,
    (rows_hits, cols_hits): (&Hits, &Hits),
    x: &[f32],
    b: usize,
    rows: std::ops::Range<usize>,
    transposed: bool,
    mut f: impl FnMut(usize, usize, f32, usize),
) {
    let plane = g.h * g.w;
    let (iy_lo, iy_hi) = if transposed {
        // Input row iy of the transposed map lands on rows s iy - p .. s iy - p + k.
        ((rows.start + g.p).saturating_sub(g.k - 1).div_ceil(g.s), ((rows.end - 1 + g.p) / g.s + 1).min(g.h))
    } else {
        // Output row oy reads input rows s oy - p .. s oy - p + k.
        ((g.s * rows.start).saturating_sub(g.p), (g.s * (rows.end - 1) + g.k).saturating_sub(g.p).min(g.h))
    };
    let mut here = [(0usize, 0usize); 3];
    for c in 0..g.c {
        let src = &x[(c * g.b + b) * plane..][..plane];
        for iy in iy_lo..iy_hi {
            // The taps of this input row that land in `rows`: (ky k, first pixel of the row).
            let mut n = 0;
            for &(ky, oy) in rows_hits.of(iy) {
                if rows.contains(&oy) {
                    here[n] = (ky * g.k, (oy - rows.start) * g.wo);
                    n += 1;
                }
            }
            let here = &here[..n];
            let line = &src[iy * g.w..][..g.w];
            for (blk, chunk) in line.chunks(BLOCK).enumerate() {
                // One bit per non-zero value of the block, then each set bit in order.
                let mut set = nonzero_mask::<AVX2>(chunk);
                while set != 0 {
                    let j = set.trailing_zeros() as usize;
                    set &= set - 1;
                    let v = chunk[j];
                    let cols = cols_hits.of(blk * BLOCK + j);
                    for &(ky, row) in here {
                        for &(kx, ox) in cols {
                            f(c, ky + kx, v, row + ox);
                        }
                    }
                }
            }
        }
    }
}

/// What every task of one call shares.
struct Task<'a> {
    g: &'a Geo,
    hits: (&'a Hits, &'a Hits),
    x: &'a [f32],
    relu: bool,
    /// Accumulators per output pixel.
    cp: usize,
    /// `g` and `hits` are a layer's transposed geometry ([`input_grad`]).
    transposed: bool,
}

impl Task<'_> {
    /// Whether this CPU runs the AVX2 + FMA build of the tasks.
    fn fast() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// Whether this CPU runs the AVX-512 build of the tasks (the same loops, twice the
    /// vector width for the accumulator updates).
    fn wide() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            Task::fast() && std::arch::is_x86_feature_detected!("avx512f")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// Output rows `oy0..` of image `b`, channel-major over those rows.
    fn forward(&self, wt: &[f32], first: &[f32], b: usize, oy0: usize) -> Vec<f32> {
        #[cfg(target_arch = "x86_64")]
        if Task::wide() {
            // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked just above).
            return unsafe { self.forward_avx512(wt, first, b, oy0) };
        }
        #[cfg(target_arch = "x86_64")]
        if Task::fast() {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            return unsafe { self.forward_avx2(wt, first, b, oy0) };
        }
        self.forward_body::<false>(wt, first, b, oy0)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(&self, wt: &[f32], first: &[f32], b: usize, oy0: usize) -> Vec<f32> {
        self.forward_body::<true>(wt, first, b, oy0)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn forward_avx512(&self, wt: &[f32], first: &[f32], b: usize, oy0: usize) -> Vec<f32> {
        self.forward_body::<true>(wt, first, b, oy0)
    }

    /// With `FMA`, AVX2 comparisons and fused multiply-adds (compiled only where the CPU has
    /// them: without, a multiply-add is a library call).
    #[inline(always)]
    fn forward_body<const FMA: bool>(&self, wt: &[f32], first: &[f32], b: usize, oy0: usize) -> Vec<f32> {
        let (g, cp, kk) = (self.g, self.cp, self.g.k * self.g.k);
        let rows = oy0..(oy0 + ROWS).min(g.ho);
        let pixels = rows.len() * g.wo;
        let mut acc = first.repeat(pixels);
        visit::<FMA>(g, self.hits, self.x, b, rows, self.transposed, |c, tap, v, at| {
            let wr = &wt[(c * kk + tap) * cp..][..cp];
            for (a, &w) in acc[at * cp..][..cp].iter_mut().zip(wr) {
                *a = if FMA { v.mul_add(w, *a) } else { *a + v * w };
            }
        });
        // Channel-major, a block of pixels at a time: the block's accumulators (`BLOCK x
        // cp`) stay in the L1 cache while every channel's row of them is written.
        let mut out: Vec<f32> = Vec::with_capacity(g.c_out * pixels);
        let spare = &mut out.spare_capacity_mut()[..g.c_out * pixels];
        for (blk, a) in acc.chunks(BLOCK * cp).enumerate() {
            let p0 = blk * BLOCK;
            for co in 0..g.c_out {
                let dst = &mut spare[co * pixels + p0..][..a.len() / cp];
                for (d, a) in dst.iter_mut().zip(a.chunks_exact(cp)) {
                    let v = a[co];
                    d.write(if self.relu { v.max(0.0) } else { v });
                }
            }
        }
        // SAFETY: the blocks cover every pixel, and each writes every channel's row.
        unsafe { out.set_len(g.c_out * pixels) };
        out
    }

    /// The weight gradient's partial over `blocks`, each [`ROWS`] output rows `oy0..` of
    /// image `b`: `[input channel][tap][cp output channels]`.
    fn weight_grad(&self, gz: &[f32], blocks: &[(usize, usize)]) -> Vec<f32> {
        #[cfg(target_arch = "x86_64")]
        if Task::wide() {
            // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked just above).
            return unsafe { self.weight_grad_avx512(gz, blocks) };
        }
        #[cfg(target_arch = "x86_64")]
        if Task::fast() {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            return unsafe { self.weight_grad_avx2(gz, blocks) };
        }
        self.weight_grad_body::<false>(gz, blocks)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn weight_grad_avx2(&self, gz: &[f32], blocks: &[(usize, usize)]) -> Vec<f32> {
        self.weight_grad_body::<true>(gz, blocks)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn weight_grad_avx512(&self, gz: &[f32], blocks: &[(usize, usize)]) -> Vec<f32> {
        self.weight_grad_body::<true>(gz, blocks)
    }

    #[inline(always)]
    fn weight_grad_body<const FMA: bool>(&self, gz: &[f32], blocks: &[(usize, usize)]) -> Vec<f32> {
        let (g, cp, kk, n) = (self.g, self.cp, self.g.k * self.g.k, self.g.n());
        let mut gl = vec![0f32; ROWS * g.wo * cp];
        let mut part = vec![0f32; g.c * kk * cp];
        for &(b, oy0) in blocks {
            let rows = oy0..(oy0 + ROWS).min(g.ho);
            let pixels = rows.len() * g.wo;
            // This block's output gradient, pixel-major, 16 pixels at a time (their `16 x
            // cp` values stay in the L1 cache while every channel is read into them).
            let at = (b * g.ho + oy0) * g.wo;
            for (blk, dst) in gl[..pixels * cp].chunks_mut(BLOCK * cp).enumerate() {
                let (p0, len) = (blk * BLOCK, dst.len() / cp);
                for co in 0..g.c_out {
                    for (d, &v) in dst.chunks_exact_mut(cp).zip(&gz[co * n + at + p0..][..len]) {
                        d[co] = v;
                    }
                }
            }
            visit::<FMA>(g, self.hits, self.x, b, rows, self.transposed, |c, tap, v, at| {
                let gr = &gl[at * cp..][..cp];
                for (d, &gv) in part[(c * kk + tap) * cp..][..cp].iter_mut().zip(gr) {
                    *d = if FMA { v.mul_add(gv, *d) } else { *d + v * gv };
                }
            });
        }
        part
    }
}

/// `relu(conv(x, w) + b)` (or without the ReLU), `(C_out, B, H', W')`.
pub(super) fn forward(g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
    let (kk, cp) = (g.k * g.k, g.c_out.next_multiple_of(CHUNK));
    // Weights as [input channel][tap][cp output channels], zero past C_out.
    let mut wt = vec![0f32; g.c * kk * cp];
    for co in 0..g.c_out {
        for i in 0..g.c * kk {
            wt[i * cp + co] = w[co * g.c * kk + i];
        }
    }
    let mut first = vec![0f32; cp];
    first[..g.c_out].copy_from_slice(&bias[..g.c_out]);
    let hits = (&Hits::new(g.h, g.ho, g), &Hits::new(g.w, g.wo, g));
    run(&Task { g, hits, x, relu, cp, transposed: false }, &wt, &first)
}

/// The input gradient `(C, B, H, W)` of a 3x3 layer at any stride from its output
/// gradient `gz` before the ReLU, sparse: each non-zero `gz[o, i, j]` adds its value times
/// `w[o, :, ky, kx]` onto input pixel `(s i + ky - p, s j + kx - p)` for every tap that
/// lands inside the image. That is the forward pass's scheme on the transposed geometry
/// (`gz` the input, with `C_out` channels on `H' x W'`; the input gradient the output), so
/// it shares its tasks and its order of summation. For the strided layers, whose dense
/// input gradient is a GEMM into a column matrix and a scatter of it.
pub(super) fn input_grad(g: &Geo, w: &[f32], gz: &[f32]) -> Vec<f32> {
    let (kk, cp) = (g.k * g.k, g.c.next_multiple_of(CHUNK));
    let gt = Geo { c: g.c_out, h: g.ho, w: g.wo, ho: g.h, wo: g.w, c_out: g.c, ..*g };
    // Weights as [output channel][tap][cp input channels], zero past C.
    let mut wt = vec![0f32; g.c_out * kk * cp];
    for (o, wo) in w.chunks_exact(g.c * kk).enumerate() {
        for (c, wc) in wo.chunks_exact(kk).enumerate() {
            for (tap, &v) in wc.iter().enumerate() {
                wt[(o * kk + tap) * cp + c] = v;
            }
        }
    }
    let hits = (&Hits::transposed(g.ho, g.h, g), &Hits::transposed(g.wo, g.w, g));
    run(&Task { g: &gt, hits, x: gz, relu: false, cp, transposed: true }, &wt, &vec![0f32; cp])
}

/// Every task of a forward pass (or a transposed one) and their outputs gathered into the
/// network's channel-major layout.
fn run(task: &Task, wt: &[f32], first: &[f32]) -> Vec<f32> {
    let g = task.g;
    let n = g.n();
    let tasks = tasks(g);
    // Each task's outputs, channel-major over its rows: `C_out x rows W'`.
    let outs: Vec<Vec<f32>> = tasks.par_iter().map(|&(b, oy0)| task.forward(wt, first, b, oy0)).collect();
    let mut y: Vec<f32> = Vec::with_capacity(g.c_out * n);
    y.spare_capacity_mut()[..g.c_out * n].par_chunks_mut(n.max(1)).enumerate().for_each(|(co, plane)| {
        for (&(b, oy0), out) in tasks.iter().zip(&outs) {
            let pixels = out.len() / g.c_out;
            let dst = &mut plane[(b * g.ho + oy0) * g.wo..][..pixels];
            for (d, &v) in dst.iter_mut().zip(&out[co * pixels..][..pixels]) {
                d.write(v);
            }
        }
    });
    // SAFETY: the tasks' rows cover every image's output rows, in every channel's plane.
    unsafe { y.set_len(g.c_out * n) };
    y
}

/// The weight gradient `(C_out, C k k)` from the input `x` and the gradient `gz` of the
/// output before the ReLU.
pub(super) fn weight_grad(g: &Geo, x: &[f32], gz: &[f32]) -> Vec<f32> {
    let (kk, cp) = (g.k * g.k, g.c_out.next_multiple_of(CHUNK));
    let hits = (&Hits::new(g.h, g.ho, g), &Hits::new(g.w, g.wo, g));
    let task = Task { g, hits, x, relu: false, cp, transposed: false };
    // Consecutive blocks of rows share a partial: at most `WEIGHT_GRAD_PARTIALS` of
    // them to zero and sum (a partial of a 128-channel layer is 590 kB).
    let blocks = tasks(g);
    let per = blocks.len().div_ceil(WEIGHT_GRAD_PARTIALS).max(1);
    let partials: Vec<Vec<f32>> = blocks.par_chunks(per).map(|blocks| task.weight_grad(gz, blocks)).collect();
    let sum = sum_partials(&partials, cp);
    let mut gw = vec![0f32; g.c_out * g.c * kk];
    for (i, s) in sum.chunks_exact(cp).enumerate() {
        for (co, &v) in s[..g.c_out].iter().enumerate() {
            gw[co * g.c * kk + i] = v;
        }
    }
    gw
}

#[cfg(test)]
mod tests {
    use super::super::backward::{dense_input_grad, gemm_weight_grad};
    use super::super::forward::forward as conv_forward;
    use super::super::geometry::Geo;
    use super::super::test_support::{close, values as sparse_values};
    use super::super::Path;
    use super::{forward, input_grad, max_density, pays, weight_grad, Pass};

    /// The sparse kernels against the banded GEMM, forward, weight gradient and input
    /// gradient, for 3x3 kernels at strides 1 and 2 and 1x1 kernels, on shapes with
    /// partial tasks and partial accumulator vectors, and on inputs (and output gradients)
    /// with non-zeros at every border.
    #[test]
    fn sparse_kernels_match_the_gemm() {
        for (i, &(c, b, h, w, c_out, k, s)) in [
            (5, 2, 19, 37, 6, 3, 1),
            (30, 1, 21, 50, 32, 3, 2),
            (4, 2, 9, 33, 13, 1, 1),
            (3, 1, 6, 7, 9, 3, 2),
            // 3 x 9 blocks of rows: more than one per partial of the weight gradient.
            (6, 3, 70, 20, 16, 3, 1),
        ]
        .iter()
        .enumerate()
        {
            let g = Geo::new(&[c, b, h, w], c_out, k, s).unwrap();
            let mut x = sparse_values(c * b * h * w, 0.05, 4 * i as u32);
            // Corners and edges of every plane.
            for p in x.chunks_mut(h * w) {
                for at in [0, w - 1, (h - 1) * w, h * w - 1, w / 2, (h / 2) * w] {
                    p[at] = 0.75;
                }
            }
            let wt = sparse_values(c_out * c * k * k, 1.0, 4 * i as u32 + 1);
            let bias = sparse_values(c_out, 1.0, 4 * i as u32 + 2);
            let gz = sparse_values(c_out * g.n(), 1.0, 4 * i as u32 + 3);
            let what = format!("{c}x{b}x{h}x{w} -> {c_out}, k {k}, s {s}");
            for relu in [true, false] {
                close(
                    &forward(&g, &x, &wt, &bias, relu),
                    &conv_forward(&g, &x, &wt, &bias, relu, Path::Gemm),
                    &format!("{what}: forward, relu {relu}"),
                );
            }
            close(
                &weight_grad(&g, &x, &gz),
                &gemm_weight_grad(&g, &x, &gz, &g.bands()),
                &format!("{what}: weight gradient"),
            );
            // The input gradient from a sparse output gradient, non-zero at every border
            // too: at stride 2 the last input row and column are read by one tap only, or
            // (for an even size) by none.
            let mut gz = sparse_values(c_out * g.n(), 0.1, 4 * i as u32 + 3);
            for p in gz.chunks_mut(g.ho * g.wo) {
                for at in [0, g.wo - 1, (g.ho - 1) * g.wo, g.ho * g.wo - 1] {
                    p[at] = -0.5;
                }
            }
            close(
                &input_grad(&g, &wt, &gz),
                &dense_input_grad(&g, &wt, &gz, &g.bands()),
                &format!("{what}: input gradient"),
            );
        }
    }

    /// The AVX-512 build against the AVX2 one, where the CPU has both: the same fused
    /// multiply-adds lane by lane, so the same bits.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_build_gives_the_avx2_builds_bits() {
        use super::{Hits, Task};
        if !Task::wide() {
            return;
        }
        let g = Geo::new(&[30, 2, 21, 50], 32, 3, 2).unwrap();
        let x = sparse_values(30 * 2 * 21 * 50, 0.05, 9);
        let wt = sparse_values(30 * 9 * 32, 1.0, 10);
        let first = sparse_values(32, 1.0, 11);
        let gz = sparse_values(32 * g.n(), 1.0, 12);
        let hits = (&Hits::new(g.h, g.ho, &g), &Hits::new(g.w, g.wo, &g));
        let task = Task { g: &g, hits, x: &x, relu: true, cp: 32, transposed: false };
        let blocks = super::tasks(&g);
        for &(b, oy0) in &blocks {
            // SAFETY: the CPU has AVX-512F, AVX2 and FMA (`Task::wide`).
            unsafe {
                assert_eq!(task.forward_avx512(&wt, &first, b, oy0), task.forward_avx2(&wt, &first, b, oy0));
            }
        }
        // One block, and several into one partial.
        for blocks in [&blocks[..1], &blocks[..]] {
            // SAFETY: as above.
            unsafe {
                assert_eq!(task.weight_grad_avx512(&gz, blocks), task.weight_grad_avx2(&gz, blocks));
            }
        }
    }

    #[test]
    fn only_sparse_inputs_take_the_sparse_kernels() {
        use Pass::{Forward, WeightGrad};
        // The first LiDAR layer: 32 output channels, sparse below 1/20 forward, 1/10 back.
        let g = Geo::new(&[30, 2, 160, 280], 32, 3, 2).unwrap();
        let len = 30 * 2 * 160 * 280;
        let (fwd, wg) = (max_density(3, 32, Forward), max_density(3, 32, WeightGrad));
        assert_eq!((fwd, wg), (0.05, 0.1));
        for pass in [Forward, WeightGrad] {
            assert!(pays(&g, &sparse_values(len, 0.03, 1), pass));
            assert!(pays(&g, &vec![0f32; len], pass));
            assert!(!pays(&g, &sparse_values(len, 2.0 * wg, 2), pass));
            assert!(!pays(&g, &sparse_values(len, 0.5, 3), pass));
        }
        // Between the two: the weight gradient only.
        let between = sparse_values(len, 0.075, 5);
        assert!(!pays(&g, &between, Forward) && pays(&g, &between, WeightGrad));
        // Sparse where the first samples look, dense further on: the count decides.
        let mut x = sparse_values(len, 0.01, 4);
        x[len / 2..].iter_mut().for_each(|v| *v = 1.0);
        assert!(!pays(&g, &x, Forward));
        // More output channels, a higher break-even; none for a 1x1 layer, even all zero.
        let wide = Geo::new(&[64, 2, 40, 70], 128, 3, 1).unwrap();
        assert!(pays(&wide, &sparse_values(64 * 2 * 40 * 70, 0.15, 6), Forward));
        let one = Geo::new(&[64, 2, 40, 70], 128, 1, 1).unwrap();
        assert!(!pays(&one, &vec![0f32; 64 * 2 * 40 * 70], Forward));
        // The input gradient's break-even grows with the input channels, which it updates:
        // 1/10 for the 32 of the second LiDAR stage's strided layer.
        let down = Geo::new(&[32, 2, 80, 140], 64, 3, 2).unwrap();
        let gz_len = 64 * down.n();
        assert_eq!(max_density(3, 32, Pass::InputGrad), 0.1);
        assert!(pays(&down, &sparse_values(gz_len, 0.06, 7), Pass::InputGrad));
        assert!(!pays(&down, &sparse_values(gz_len, 0.2, 8), Pass::InputGrad));
    }
}
