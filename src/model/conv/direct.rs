//! Direct convolution on AVX-512: the forward pass without a column matrix, for x86-64
//! CPUs with AVX-512F (detected at run time; elsewhere the banded im2col + GEMM runs).
//!
//! Why: on this network's thin products (16-64 output channels, 16-64 input channels)
//! `gemm` reaches a third of its square-matrix rate, and the im2col writes and reads nine
//! copies of the input. Here a tile of 8 output channels x 48 output pixels of one row
//! lives in 24 vector registers; each tap of each input channel loads 3 vectors of 16
//! input pixels and adds them, times 8 broadcast weights, into the tile: 24 FMAs per 3
//! loads and 8 broadcasts.
//!
//! Each task is a few output rows of one image. It first copies the input rows they read
//! into a per-thread buffer, with the zero padding and, for stride `s > 1`, split into
//! `s` phases (every s-th pixel), so that every tap of every output vector is one
//! unaligned load of consecutive floats. The buffer is a few hundred KB: it is read back
//! from the cache.
//!
//! Every output is summed by one thread in a fixed order (input channels, then taps): the
//! result does not depend on the thread count. It differs from the GEMM path by rounding.

use super::Geo;

/// Output channels per tile.
const NC: usize = 8;
/// Floats per vector.
const LANES: usize = 16;
/// Vectors (of 16 output pixels) per tile.
const NV: usize = 3;
/// Output channels per weight-gradient tile.
const WG: usize = 4;
/// Output rows per task.
const ROWS: usize = 8;
/// The largest kernel the direct path takes (3 x 3); larger ones run on the GEMM.
const MAX_TAPS: usize = 9;

/// Whether this CPU runs the direct kernel.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `relu(conv(x, w) + b)` (or without the ReLU), `(C_out, B, H', W')`; `None` where the
/// CPU lacks AVX-512F.
pub(super) fn forward(g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    if g.k * g.k <= MAX_TAPS && available() {
        return Some(x86::forward(g, x, w, bias, relu));
    }
    let _ = (g, x, w, bias, relu);
    None
}

/// The weight gradient `(C_out, C k k)` of a 3x3 convolution from its input `x` and the
/// gradient `gz` of its output before the ReLU; `None` where the direct kernel does not
/// run (other kernel sizes, CPUs without AVX-512F).
pub(super) fn weight_grad(g: &Geo, x: &[f32], gz: &[f32]) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    if g.k == 3 && available() {
        return Some(x86::weight_grad(g, x, gz));
    }
    let _ = (g, x, gz);
    None
}

/// The tasks: (image, first output row) of every `ROWS` output rows.
fn tasks(g: &Geo) -> Vec<(usize, usize)> {
    (0..g.b).flat_map(|b| (0..g.ho).step_by(ROWS).map(move |oy| (b, oy))).collect()
}

/// Where a task's input rows lie in its buffer.
#[derive(Clone, Copy, Debug)]
struct Buffer {
    /// Floats per phase row: the output width rounded up to whole vectors, plus the
    /// furthest tap's offset.
    len: usize,
    /// Padded input rows per channel.
    rows: usize,
}

impl Buffer {
    fn new(g: &Geo) -> Buffer {
        let len = g.wo.div_ceil(LANES) * LANES + (g.k - 1) / g.s;
        Buffer { len, rows: g.s * (ROWS - 1) + g.k }
    }

    /// Offset of channel `c`, local padded row `r`, phase `q`.
    fn at(&self, g: &Geo, c: usize, r: usize, q: usize) -> usize {
        ((c * self.rows + r) * g.s + q) * self.len
    }

    /// Copies the padded input rows that output rows `oy0..` of image `b` read, each split
    /// into its phases: padded column `s j + q` goes to phase `q`, position `j`.
    fn fill(&self, g: &Geo, x: &[f32], b: usize, oy0: usize, dst: &mut [f32]) {
        let plane = g.h * g.w;
        for c in 0..g.c {
            let src = &x[(c * g.b + b) * plane..][..plane];
            for r in 0..self.rows {
                // Padded row s oy0 + r is input row s oy0 + r - p.
                let line =
                    (g.s * oy0 + r).checked_sub(g.p).filter(|&iy| iy < g.h).map(|iy| &src[iy * g.w..][..g.w]);
                for q in 0..g.s {
                    let d = &mut dst[self.at(g, c, r, q)..][..self.len];
                    let Some(line) = line else {
                        d.fill(0.0);
                        continue;
                    };
                    // Position j holds input column s j + q - p.
                    let lo = (g.p.saturating_sub(q)).div_ceil(g.s).min(self.len);
                    let hi =
                        if g.w + g.p > q { (g.w + g.p - q).div_ceil(g.s).min(self.len) } else { 0 }.max(lo);
                    d[..lo].fill(0.0);
                    d[hi..].fill(0.0);
                    if g.s == 1 {
                        d[lo..hi].copy_from_slice(&line[lo + q - g.p..hi + q - g.p]);
                    } else {
                        let first = g.s * lo + q - g.p;
                        for (v, x) in d[lo..hi].iter_mut().zip(line[first..].iter().step_by(g.s)) {
                            *v = *x;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use rayon::prelude::*;

    use super::{tasks, Buffer, Geo, LANES, MAX_TAPS, NC, NV, ROWS, WG};
    use crate::model::conv::{sum_partials, SyncPtr};

    pub(super) fn forward(g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
        let kk = g.k * g.k;
        let blocks = g.c_out.div_ceil(NC);
        // Weights as [tile][input channel][tap][8 output channels], zero past C_out.
        let mut wp = vec![0f32; blocks * g.c * kk * NC];
        let mut bp = vec![0f32; blocks * NC];
        for co in 0..g.c_out {
            let (tile, j) = (co / NC, co % NC);
            for ci in 0..g.c {
                for t in 0..kk {
                    wp[((tile * g.c + ci) * kk + t) * NC + j] = w[co * g.c * kk + ci * kk + t];
                }
            }
            bp[co] = bias[co];
        }
        let buf = Buffer::new(g);
        let n = g.n();
        let mut y: Vec<f32> = Vec::with_capacity(g.c_out * n);
        let yp = SyncPtr(y.as_mut_ptr());
        tasks(g).into_par_iter().for_each_init(Vec::new, |pad: &mut Vec<f32>, (b, oy0)| {
            pad.resize(g.c * buf.rows * g.s * buf.len, 0.0);
            buf.fill(g, x, b, oy0, pad);
            let channel = buf.at(g, 1, 0, 0);
            for oy in oy0..(oy0 + ROWS).min(g.ho) {
                // Each tap's offset in a channel's rows, computed once per row: no
                // division in the kernel.
                let mut taps = [0usize; MAX_TAPS];
                for ky in 0..g.k {
                    let r = g.s * (oy - oy0) + ky;
                    for kx in 0..g.k {
                        taps[ky * g.k + kx] = buf.at(g, 0, r, kx % g.s) + kx / g.s;
                    }
                }
                let taps = &taps[..kk];
                let mut ox = 0;
                while ox < g.wo {
                    let nv = (g.wo - ox).div_ceil(LANES).min(NV);
                    for tile in 0..blocks {
                        let co = tile * NC;
                        // SAFETY: AVX-512F is present (`available`). The kernel reads
                        // `pad` at `ox + taps + channels` up to `nv` vectors on, inside
                        // the buffer (`Buffer::len` covers the furthest tap of the last
                        // vector), the weights and biases of its tile, and writes only
                        // its own outputs, each exactly once.
                        unsafe {
                            let args = (
                                g.c,
                                taps,
                                channel,
                                pad.as_ptr().add(ox),
                                wp.as_ptr().add(co * g.c * kk),
                                bp.as_ptr().add(co),
                                yp.get().add(co * n + (b * g.ho + oy) * g.wo + ox),
                                n,
                                (g.c_out - co).min(NC),
                                relu,
                                g.wo - ox,
                            );
                            match nv {
                                3 => tile_kernel::<3>(args),
                                2 => tile_kernel::<2>(args),
                                _ => tile_kernel::<1>(args),
                            }
                        }
                    }
                    ox += nv * LANES;
                }
            }
        });
        // SAFETY: the tasks above wrote every output element (every image, row, column and
        // output channel).
        unsafe { y.set_len(g.c_out * n) };
        y
    }

    type Args<'a> =
        (usize, &'a [usize], usize, *const f32, *const f32, *const f32, *mut f32, usize, usize, bool, usize);

    /// One tile: `channels` (at most 8) output channels x `16 V` output pixels of a row.
    /// `(input channels, tap offsets, floats per input channel, input at the tile's first
    /// column, the tile's packed weights, its biases, its first output, floats per output
    /// channel, channels, relu, output columns left in the row)`. Plain arguments and no
    /// early exit: LLVM then keeps the 8 V accumulators in registers (through a struct
    /// and a `break`, it stored each to the stack after every FMA).
    #[target_feature(enable = "avx512f")]
    unsafe fn tile_kernel<const V: usize>(args: Args<'_>) {
        let (c, taps, channel, mut pad, mut w, bias, dst, n, channels, relu, left) = args;
        let mut acc = [[_mm512_setzero_ps(); V]; NC];
        for (j, row) in acc.iter_mut().enumerate() {
            let b = _mm512_set1_ps(*bias.add(j));
            for a in row.iter_mut() {
                *a = b;
            }
        }
        for _ in 0..c {
            for &t in taps {
                let src = pad.add(t);
                let mut xs = [_mm512_setzero_ps(); V];
                for (v, xv) in xs.iter_mut().enumerate() {
                    *xv = _mm512_loadu_ps(src.add(v * LANES));
                }
                for (j, row) in acc.iter_mut().enumerate() {
                    let wv = _mm512_set1_ps(*w.add(j));
                    for (a, xv) in row.iter_mut().zip(&xs) {
                        *a = _mm512_fmadd_ps(wv, *xv, *a);
                    }
                }
                w = w.add(NC);
            }
            pad = pad.add(channel);
        }
        let zero = _mm512_setzero_ps();
        for (j, row) in acc.iter().enumerate() {
            if j >= channels {
                continue;
            }
            for (v, &a) in row.iter().enumerate() {
                let r = if relu { _mm512_max_ps(a, zero) } else { a };
                let out = dst.add(j * n + v * LANES);
                let rest = left - v * LANES;
                if rest >= LANES {
                    _mm512_storeu_ps(out, r);
                } else {
                    _mm512_mask_storeu_ps(out, ((1u32 << rest) - 1) as __mmask16, r);
                }
            }
        }
    }

    pub(super) fn weight_grad(g: &Geo, x: &[f32], gz: &[f32]) -> Vec<f32> {
        const K: usize = 3;
        let kk = K * K;
        let buf = Buffer::new(g);
        let n = g.n();
        let channel = buf.at(g, 1, 0, 0);
        // One partial per task, summed in task order below: the same sums whatever the
        // thread count.
        let partials: Vec<Vec<f32>> = tasks(g)
            .into_par_iter()
            .map_init(Vec::new, |pad: &mut Vec<f32>, (b, oy0)| {
                pad.resize(g.c * buf.rows * g.s * buf.len, 0.0);
                buf.fill(g, x, b, oy0, pad);
                let mut part = vec![0f32; g.c_out * g.c * kk];
                let rows = oy0..(oy0 + ROWS).min(g.ho);
                for co in (0..g.c_out).step_by(WG) {
                    let channels = (g.c_out - co).min(WG);
                    for c in 0..g.c {
                        for ky in 0..K {
                            // Tap kx of output column ox reads phase kx % s at ox + kx / s.
                            let taps: [usize; K] =
                                std::array::from_fn(|kx| (kx % g.s) * buf.len + kx / g.s + c * channel);
                            // SAFETY: AVX-512F is present (`available`); the reads stay
                            // inside `pad` (as in the forward kernel) and inside this
                            // task's rows of `gz` (the last vector of a row masked).
                            let sums = unsafe {
                                row_sums(g, &buf, pad, gz, n, b, rows.clone(), oy0, ky, co, channels, taps)
                            };
                            for (j, per_tap) in sums.iter().enumerate().take(channels) {
                                for (kx, v) in per_tap.iter().enumerate() {
                                    part[(co + j) * g.c * kk + c * kk + ky * K + kx] = *v;
                                }
                            }
                        }
                    }
                }
                part
            })
            .collect();
        sum_partials(&partials, g.c * kk)
    }

    /// For output channels `co..co + channels` (at most 4), input channel `c` (in `taps`)
    /// and kernel row `ky`: the sums over this task's output pixels of the output gradient
    /// times the input each of the three taps `kx` reads. 12 accumulators of 16 pixels
    /// (with 24, LLVM spilled some to the stack in the pixel loop).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn row_sums(
        g: &Geo,
        buf: &Buffer,
        pad: &[f32],
        gz: &[f32],
        n: usize,
        b: usize,
        rows: std::ops::Range<usize>,
        oy0: usize,
        ky: usize,
        co: usize,
        channels: usize,
        taps: [usize; 3],
    ) -> [[f32; 3]; WG] {
        let mut acc = [[_mm512_setzero_ps(); 3]; WG];
        let (gzp, padp) = (gz.as_ptr(), pad.as_ptr());
        let full = g.wo / LANES;
        let tail = g.wo % LANES;
        for oy in rows {
            let row = padp.add(buf.at(g, 0, g.s * (oy - oy0) + ky, 0));
            let x = [row.add(taps[0]), row.add(taps[1]), row.add(taps[2])];
            let out = (b * g.ho + oy) * g.wo;
            // Channels past `channels` read channel `co` again; their sums are dropped.
            let gp: [*const f32; WG] =
                std::array::from_fn(|j| gzp.add((co + if j < channels { j } else { 0 }) * n + out));
            for v in 0..full {
                let o = v * LANES;
                let xs = [
                    _mm512_loadu_ps(x[0].add(o)),
                    _mm512_loadu_ps(x[1].add(o)),
                    _mm512_loadu_ps(x[2].add(o)),
                ];
                for (a, p) in acc.iter_mut().zip(&gp) {
                    let gv = _mm512_loadu_ps(p.add(o));
                    for (av, xv) in a.iter_mut().zip(&xs) {
                        *av = _mm512_fmadd_ps(gv, *xv, *av);
                    }
                }
            }
            if tail > 0 {
                let (o, mask) = (full * LANES, ((1u32 << tail) - 1) as __mmask16);
                let xs = [
                    _mm512_loadu_ps(x[0].add(o)),
                    _mm512_loadu_ps(x[1].add(o)),
                    _mm512_loadu_ps(x[2].add(o)),
                ];
                for (a, p) in acc.iter_mut().zip(&gp) {
                    let gv = _mm512_maskz_loadu_ps(mask, p.add(o));
                    for (av, xv) in a.iter_mut().zip(&xs) {
                        *av = _mm512_fmadd_ps(gv, *xv, *av);
                    }
                }
            }
        }
        let mut sums = [[0f32; 3]; WG];
        for (s, a) in sums.iter_mut().zip(&acc) {
            for (v, av) in s.iter_mut().zip(a) {
                *v = _mm512_reduce_add_ps(*av);
            }
        }
        sums
    }
}
