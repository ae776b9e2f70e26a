//! Direct convolution on AVX-512 or AVX2: the forward pass without a column matrix, for
//! x86-64 CPUs with AVX-512F, or AVX2 and FMA (detected at run time; elsewhere the banded
//! im2col + GEMM runs).
//!
//! Why: on this network's thin products (16-64 output channels, 16-64 input channels)
//! `gemm` reaches a third of its square-matrix rate, and the im2col writes and reads nine
//! copies of the input. Here a tile of output channels x output pixels of one row lives in
//! vector registers: on AVX-512, 8 channels x 48 pixels in 24 of its 32 registers; on AVX2,
//! 6 channels x 16 pixels in 12 of its 16. Each tap of each input channel loads the tile's
//! vectors of input pixels and adds them, times one broadcast weight per channel, into the
//! tile (24 FMAs per 3 loads and 8 broadcasts on AVX-512, 12 per 2 and 6 on AVX2). An FMA
//! takes 4-5 cycles and two issue per cycle, so about ten independent accumulators keep
//! the units busy: with 8 (4 channels x 16 pixels) the AVX2 tile was 10-20 % slower on
//! most layers (best of 25 runs, alternating builds); with 12 as 4 channels x 24 pixels
//! (3 input vectors live instead of 2) LLVM kept one on the stack and shuffled the rest
//! between registers every tap, 62-77 GFLOP/s against 100-155.
//!
//! Each task is a few output rows of one image. It first copies the input rows they read
//! into a per-thread buffer, with the zero padding and, for stride `s > 1`, split into
//! `s` phases (every s-th pixel), so that every tap of every output vector is one
//! unaligned load of consecutive floats. The buffer is a few hundred KB: it is read back
//! from the cache.
//!
//! The kernels are written once, generic over the instruction set ([`Isa`]; the `Simd`
//! trait of `conv::simd` is a handful of intrinsics per set, always inlined), and compiled per instruction
//! set behind `#[target_feature]` entry points. Every output is summed by one thread in a
//! fixed order (input channels, then taps): the result does not depend on the thread
//! count. It differs from the GEMM path (and the two instruction sets from each other) by
//! rounding only.

use super::geometry::Geo;

/// Floats per vector of the widest instruction set: rows in the task buffer are padded to
/// whole vectors of it, which are whole vectors of the narrower one too.
const PAD_LANES: usize = 16;
/// Output channels per weight-gradient tile.
const WG: usize = 4;
/// Output rows per task.
const ROWS: usize = 8;
/// Output rows per weight-gradient task: every call of its kernel sums a task's rows into
/// 12 vector accumulators and then reduces each to one value, so taller tasks spend less
/// of their time reducing. On AVX2, best of 12 backward passes, builds alternating: 16
/// rows took about 10 % less than 8 on the 64-channel 40 x 70 layer and were level on the
/// others; 4 rows lost on every layer, 32 won on none.
const WG_ROWS: usize = 16;
/// The largest kernel the direct path takes (3 x 3); larger ones run on the GEMM.
const MAX_TAPS: usize = 9;

/// The vector instruction sets the direct kernels are compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// AVX-512F: 16 floats per vector, tiles of 8 output channels.
    Avx512,
    /// AVX2 and FMA: 8 floats per vector, tiles of 6 output channels.
    Avx2,
}

impl Isa {
    /// The widest instruction set this CPU runs the direct kernels on, if any.
    pub(super) fn detect() -> Option<Isa> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Some(Isa::Avx512);
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return Some(Isa::Avx2);
            }
        }
        None
    }

    pub(super) fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "AVX-512",
            Isa::Avx2 => "AVX2",
        }
    }

    /// Whether the direct forward kernel beats the banded GEMM on a layer, by `cargo bench
    /// --bench model` (per layer, both paths side by side). On AVX-512 it does on every 1x1
    /// and 3x3 layer at least 32 output pixels wide: its tiles are 48 pixels of a row, and on
    /// the fourth stage's 10 x 18 layers it took 3.2-7.2 ms against the GEMM's 1.8-4.4; at
    /// 35 pixels the two were level. On AVX2 (16-pixel tiles of 4 channels, measured before
    /// the tiles became 6 channels; with 6 the per-layer bench still puts the line between 35
    /// and 70 pixels) it does on the 3x3 layers of 70 and 140 pixels (10.7 against 13.7 ms on the first stage's
    /// convolution), not at 35 (15.5 against 12.2 ms on the third's), nor on the 1x1 layers
    /// with 64 input channels, where the GEMM's wider tiles win (10.4 against 8.6 ms on the
    /// header's last one).
    pub(super) fn pays(self, kernel: usize, out_width: usize) -> bool {
        match self {
            Isa::Avx512 => kernel <= 3 && out_width >= 32,
            Isa::Avx2 => kernel == 3 && out_width >= 64,
        }
    }

    /// Every instruction set this CPU has (the tests run each).
    #[cfg(test)]
    pub(super) fn all_present() -> Vec<Isa> {
        [Isa::Avx512, Isa::Avx2].into_iter().filter(|i| i.present()).collect()
    }

    /// Whether this CPU has this instruction set.
    #[cfg(test)]
    fn present(self) -> bool {
        match Isa::detect() {
            Some(Isa::Avx512) => true,
            Some(Isa::Avx2) => self == Isa::Avx2,
            None => false,
        }
    }
}

/// `relu(conv(x, w) + b)` (or without the ReLU), `(C_out, B, H', W')`; `None` where the
/// CPU has neither instruction set or the kernel is larger than 3 x 3.
pub(super) fn forward(g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Option<Vec<f32>> {
    forward_on(Isa::detect()?, g, x, w, bias, relu)
}

/// [`forward`] on a given instruction set (the caller checked the CPU has it).
fn forward_on(isa: Isa, g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    if g.k * g.k <= MAX_TAPS {
        return Some(x86::forward(isa, g, x, w, bias, relu));
    }
    let _ = (isa, g, x, w, bias, relu);
    None
}

/// The weight gradient `(C_out, C k k)` of a 3x3 convolution from its input `x` and the
/// gradient `gz` of its output before the ReLU; `None` where the direct kernel does not
/// run (other kernel sizes, CPUs without either instruction set; on 1x1 layers, where each
/// input value meets one weight, it lost to the GEMM 1.5-2.6x).
pub(super) fn weight_grad(g: &Geo, x: &[f32], gz: &[f32]) -> Option<Vec<f32>> {
    weight_grad_on(Isa::detect()?, g, x, gz)
}

/// [`weight_grad`] on a given instruction set (the caller checked the CPU has it).
fn weight_grad_on(isa: Isa, g: &Geo, x: &[f32], gz: &[f32]) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    if g.k == 3 {
        return Some(x86::weight_grad(isa, g, x, gz));
    }
    let _ = (isa, g, x, gz);
    None
}

/// The tasks: (image, first output row) of every `rows` output rows.
fn tasks(g: &Geo, rows: usize) -> Vec<(usize, usize)> {
    (0..g.b).flat_map(|b| (0..g.ho).step_by(rows).map(move |oy| (b, oy))).collect()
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
    /// The buffer of a task of `rows` output rows.
    fn new(g: &Geo, rows: usize) -> Buffer {
        let len = g.wo.div_ceil(PAD_LANES) * PAD_LANES + (g.k - 1) / g.s;
        Buffer { len, rows: g.s * (rows - 1) + g.k }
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
    use rayon::prelude::*;

    use super::{tasks, Buffer, Geo, Isa, MAX_TAPS, PAD_LANES, ROWS, WG, WG_ROWS};
    use crate::model::conv::backward::sum_partials;
    use crate::model::conv::geometry::SyncPtr;
    use crate::model::conv::simd::{store_tile, tile_step, Avx2, Avx512, Simd};

    impl Isa {
        /// Output channels per forward tile.
        pub(in crate::model::conv) fn channels(self) -> usize {
            match self {
                Isa::Avx512 => 8,
                Isa::Avx2 => 6,
            }
        }

        /// Vectors of output pixels per forward tile.
        pub(in crate::model::conv) fn vectors(self) -> usize {
            match self {
                Isa::Avx512 => 3,
                Isa::Avx2 => 2,
            }
        }

        /// Floats per vector.
        pub(in crate::model::conv) fn lanes(self) -> usize {
            match self {
                Isa::Avx512 => Avx512::LANES,
                Isa::Avx2 => Avx2::LANES,
            }
        }
    }

    pub(super) fn forward(isa: Isa, g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
        let (nc, nv_max, lanes) = (isa.channels(), isa.vectors(), isa.lanes());
        let kk = g.k * g.k;
        let blocks = g.c_out.div_ceil(nc);
        // Weights as [tile][input channel][tap][nc output channels], zero past C_out.
        let mut wp = vec![0f32; blocks * g.c * kk * nc];
        let mut bp = vec![0f32; blocks * nc];
        for co in 0..g.c_out {
            let (tile, j) = (co / nc, co % nc);
            for ci in 0..g.c {
                for t in 0..kk {
                    wp[((tile * g.c + ci) * kk + t) * nc + j] = w[co * g.c * kk + ci * kk + t];
                }
            }
            bp[co] = bias[co];
        }
        let buf = Buffer::new(g, ROWS);
        let n = g.n();
        let mut y: Vec<f32> = Vec::with_capacity(g.c_out * n);
        let yp = SyncPtr(y.as_mut_ptr());
        tasks(g, ROWS).into_par_iter().for_each_init(Vec::new, |pad: &mut Vec<f32>, (b, oy0)| {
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
                    let nv = (g.wo - ox).div_ceil(lanes).min(nv_max);
                    for tile in 0..blocks {
                        let co = tile * nc;
                        // SAFETY: the CPU has `isa` (`Isa::detect`, or the caller's check).
                        // The kernel reads `pad` at `ox + taps + channels` up to `nv`
                        // vectors on, inside the buffer (`Buffer::len` covers the furthest
                        // tap of the last vector), the weights and biases of its tile, and
                        // writes only its own outputs, each exactly once.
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
                                (g.c_out - co).min(nc),
                                relu,
                                g.wo - ox,
                            );
                            match (isa, nv) {
                                (Isa::Avx512, 3) => tile_avx512::<3>(args),
                                (Isa::Avx512, 2) => tile_avx512::<2>(args),
                                (Isa::Avx512, _) => tile_avx512::<1>(args),
                                (Isa::Avx2, 2) => tile_avx2::<2>(args),
                                (Isa::Avx2, _) => tile_avx2::<1>(args),
                            }
                        }
                    }
                    ox += nv * lanes;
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

    #[target_feature(enable = "avx512f")]
    unsafe fn tile_avx512<const V: usize>(args: Args<'_>) {
        tile::<Avx512, 8, V>(args)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_avx2<const V: usize>(args: Args<'_>) {
        tile::<Avx2, 6, V>(args)
    }

    /// One tile: `channels` (at most `NC`) output channels x `V` vectors of output pixels of
    /// a row. `(input channels, tap offsets, floats per input channel, input at the tile's
    /// first column, the tile's packed weights, its biases, its first output, floats per
    /// output channel, channels, relu, output columns left in the row)`. Plain arguments
    /// and no early exit: LLVM then keeps the `NC V` accumulators in registers (through a
    /// struct and a `break`, it stored each to the stack after every FMA).
    #[inline(always)]
    unsafe fn tile<S: Simd, const NC: usize, const V: usize>(args: Args<'_>) {
        let (c, taps, channel, mut pad, mut w, bias, dst, n, channels, relu, left) = args;
        let mut acc = [[S::zero(); V]; NC];
        for (j, row) in acc.iter_mut().enumerate() {
            let b = S::splat(*bias.add(j));
            for a in row.iter_mut() {
                *a = b;
            }
        }
        for _ in 0..c {
            for &t in taps {
                tile_step::<S, NC, V>(&mut acc, pad.add(t), w);
                w = w.add(NC);
            }
            pad = pad.add(channel);
        }
        store_tile::<S, NC, V>(&acc, dst, n, channels, relu, left);
    }

    pub(super) fn weight_grad(isa: Isa, g: &Geo, x: &[f32], gz: &[f32]) -> Vec<f32> {
        let kk = 9;
        let buf = Buffer::new(g, WG_ROWS);
        let channel = buf.at(g, 1, 0, 0);
        // The kernel's calls per block of output gradient: (kernel row, the offsets in the
        // task buffer of the three taps of one input channel it sums against, the
        // weight-gradient column of each tap).
        let calls: Vec<(usize, [usize; 3], [usize; 3])> = (0..g.c)
            .flat_map(|c| {
                (0..3).map(move |ky| {
                    // Tap kx of output column ox reads phase kx % s at ox + kx / s.
                    let taps = std::array::from_fn(|kx| (kx % g.s) * buf.len + kx / g.s + c * channel);
                    (ky, taps, std::array::from_fn(|kx| c * kk + ky * 3 + kx))
                })
            })
            .collect();
        // Output columns in whole vectors of the widest set (the block's rows are padded
        // with zeros).
        let width = g.wo.div_ceil(PAD_LANES) * PAD_LANES;
        // One partial per task, summed in task order below: the same sums whatever the
        // thread count.
        let partials: Vec<Vec<f32>> = tasks(g, WG_ROWS)
            .into_par_iter()
            .map_init(
                || (Vec::new(), Vec::new()),
                |(pad, grad): &mut (Vec<f32>, Vec<f32>), (b, oy0)| {
                    pad.resize(g.c * buf.rows * g.s * buf.len, 0.0);
                    buf.fill(g, x, b, oy0, pad);
                    let rows = (oy0 + WG_ROWS).min(g.ho) - oy0;
                    // The block of output gradient one call reads, aligned to a cache line.
                    grad.resize(WG * WG_ROWS * width + PAD_LANES, 0.0);
                    let align = grad.as_ptr().align_offset(64).min(PAD_LANES);
                    let mut part = vec![0f32; g.c_out * g.c * kk];
                    for co in (0..g.c_out).step_by(WG) {
                        let channels = (g.c_out - co).min(WG);
                        let block = &mut grad[align..][..WG * rows * width];
                        copy_block(g, gz, (b, oy0, rows), (co, channels), width, block);
                        for &(ky, taps, dst) in &calls {
                            let at = RowSums { g, buf: &buf, pad, grad: block, rows, width, ky, taps };
                            // SAFETY: the CPU has `isa`; the reads stay inside `pad` (as in the
                            // forward kernel: `width` is the buffer's padded row) and inside
                            // `block`.
                            let sums = unsafe {
                                match isa {
                                    Isa::Avx512 => row_sums_avx512(&at),
                                    Isa::Avx2 => row_sums_avx2(&at),
                                }
                            };
                            for (j, per_tap) in sums.iter().enumerate().take(channels) {
                                for (&d, v) in dst.iter().zip(per_tap) {
                                    part[(co + j) * g.c * kk + d] = *v;
                                }
                            }
                        }
                    }
                    part
                },
            )
            .collect();
        sum_partials(&partials, g.c * kk)
    }

    /// Copies output channels `co..co + channels` of `gz`, rows `oy0..oy0 + rows` of image
    /// `b` into `block` as `[WG][rows][width]`, zero past the row's end and in the channels
    /// past `channels`: then every load of the kernel is a whole, aligned vector (the
    /// network's rows are not whole vectors), and the block (37 kB on the 80 x 140 layers)
    /// is read from the L1 cache while every input channel and kernel row is summed
    /// against it.
    fn copy_block(
        g: &Geo,
        gz: &[f32],
        (b, oy0, rows): (usize, usize, usize),
        (co, channels): (usize, usize),
        width: usize,
        block: &mut [f32],
    ) {
        let n = g.n();
        for (j, plane) in block.chunks_exact_mut(rows * width).enumerate() {
            for (r, dst) in plane.chunks_exact_mut(width).enumerate() {
                if j < channels {
                    let src = &gz[(co + j) * n + (b * g.ho + oy0 + r) * g.wo..][..g.wo];
                    dst[..g.wo].copy_from_slice(src);
                    dst[g.wo..].fill(0.0);
                } else {
                    dst.fill(0.0);
                }
            }
        }
    }

    /// What one call of `row_sums` sums over: the `WG` output channels of `grad` (a block
    /// from `copy_block`, `rows` x `width`) against the three taps of an input channel at
    /// kernel row `ky` (in `taps`: each tap's offset in `pad`).
    struct RowSums<'a> {
        g: &'a Geo,
        buf: &'a Buffer,
        pad: &'a [f32],
        grad: &'a [f32],
        rows: usize,
        width: usize,
        ky: usize,
        taps: [usize; 3],
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn row_sums_avx512(at: &RowSums<'_>) -> [[f32; 3]; WG] {
        row_sums::<Avx512>(at)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_sums_avx2(at: &RowSums<'_>) -> [[f32; 3]; WG] {
        row_sums::<Avx2>(at)
    }

    /// The sums over the pixels of `at` of the output gradient times the input each of the
    /// three taps `kx` reads. 12 accumulators (with 24 on AVX-512, LLVM spilled some to the
    /// stack in the pixel loop). The block's width is whole vectors: no partial loads.
    #[inline(always)]
    unsafe fn row_sums<S: Simd>(at: &RowSums<'_>) -> [[f32; 3]; WG] {
        let RowSums { g, buf, pad, grad, rows, width, ky, taps } = *at;
        let mut acc = [[S::zero(); 3]; WG];
        let (gp0, padp) = (grad.as_ptr(), pad.as_ptr());
        for r in 0..rows {
            let row = padp.add(buf.at(g, 0, g.s * r + ky, 0));
            let x = [row.add(taps[0]), row.add(taps[1]), row.add(taps[2])];
            let gp: [*const f32; WG] = std::array::from_fn(|j| gp0.add((j * rows + r) * width));
            for o in (0..width).step_by(S::LANES) {
                let xs = [S::load(x[0].add(o)), S::load(x[1].add(o)), S::load(x[2].add(o))];
                for (a, p) in acc.iter_mut().zip(&gp) {
                    let gv = S::load(p.add(o));
                    for (av, xv) in a.iter_mut().zip(&xs) {
                        *av = S::fmadd(gv, *xv, *av);
                    }
                }
            }
        }
        let mut sums = [[0f32; 3]; WG];
        for (s, a) in sums.iter_mut().zip(&acc) {
            for (v, av) in s.iter_mut().zip(a) {
                *v = S::sum(*av);
            }
        }
        sums
    }
}

#[cfg(test)]
mod tests {
    use super::super::backward::gemm_weight_grad;
    use super::super::forward::forward as conv_forward;
    use super::super::geometry::Geo;
    use super::super::test_support::{close, values};
    use super::super::Path;
    use super::{forward_on, weight_grad_on, Isa};

    /// Each instruction set this CPU has, against the banded GEMM, forward and 3x3 weight
    /// gradients, on shapes with partial channel tiles, partial vectors and both strides.
    /// (The network-level tests in `model::ops` run the widest one against candle.)
    #[test]
    fn every_instruction_set_matches_the_gemm() {
        let isas = Isa::all_present();
        // Never a silent pass: on a CPU without either, these kernels are not what runs,
        // and this test says so (skip it there with `--skip every_instruction_set`).
        assert!(!isas.is_empty(), "this CPU has neither AVX-512F nor AVX2 + FMA: no kernel to test");
        for (i, &(c, b, h, w, c_out, k, s)) in [
            (5, 2, 9, 37, 6, 3, 1),
            (3, 1, 11, 50, 13, 3, 2),
            (4, 2, 7, 33, 5, 1, 1),
            (2, 1, 6, 70, 9, 3, 2),
            // Weight-gradient tasks of 16, 16 and 5 rows per image.
            (3, 2, 37, 21, 5, 3, 1),
        ]
        .iter()
        .enumerate()
        {
            let g = Geo::new(&[c, b, h, w], c_out, k, s).unwrap();
            let x = values(c * b * h * w, 1.0, 3 * i as u32);
            let wt = values(c_out * c * k * k, 1.0, 3 * i as u32 + 1);
            let bias = values(c_out, 1.0, 3 * i as u32 + 2);
            let gz = values(c_out * g.n(), 1.0, 3 * i as u32 + 3);
            let y = conv_forward(&g, &x, &wt, &bias, true, Path::Gemm);
            let gw = gemm_weight_grad(&g, &x, &gz, &g.bands());
            for &isa in &isas {
                let what = format!("{isa:?} on {c}x{b}x{h}x{w} -> {c_out}, k {k}, s {s}");
                close(&forward_on(isa, &g, &x, &wt, &bias, true).unwrap(), &y, &format!("{what}: forward"));
                if k == 3 {
                    close(
                        &weight_grad_on(isa, &g, &x, &gz).unwrap(),
                        &gw,
                        &format!("{what}: weight gradient"),
                    );
                }
            }
        }
    }
}
