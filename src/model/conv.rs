//! The convolution kernel: im2col + GEMM in cache-sized bands, bias and ReLU fused, with
//! its backward pass. On CPUs with AVX-512F, or AVX2 and FMA, the forward pass (of the layers
//! where it pays), the 3x3 weight gradients and the stride-1 input gradients run on the
//! direct kernel instead (`conv::direct`; [`Path`]).
//!
//! candle's CPU `conv2d` reaches 20-40 GFLOP/s on this network's layers and its backward
//! 4-9, where its matmul reaches 150-300; a plain im2col + candle matmul still streams a
//! ~100 MB column matrix through memory per layer. Here the output is cut into **bands**
//! of whole output rows of one image, each about 1 MB of columns: a band's columns are
//! built in a per-thread buffer and multiplied at once (the `gemm` crate, one thread per
//! band), so they never leave the cache.
//!
//! Backward, per band: the weight gradient `g @ cols^T` into a per-band partial (summed in
//! band order), and the input gradient `W^T @ g` scattered back onto the input (col2im).
//! Bands two apart never touch the same input rows, so the scatter runs in two phases
//! (even bands, then odd) with no two threads writing one pixel. Every sum is taken in a
//! fixed order, so results do not depend on the thread count.
//!
//! Layout: input `(C, B, H, W)`, weight `(C_out, C k k)` with tap order
//! `c k k + ky k + kx`, bias `(C_out)`, output `(C_out, B, H', W')`; padding `k / 2`.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

mod direct;
pub(super) mod header;
#[cfg(target_arch = "x86_64")]
mod simd;
mod sparse;

/// Target bytes of one band's column buffer.
const BAND_BYTES: usize = 1 << 20;

/// `relu(conv(x, w) + b)` (or without the ReLU).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv {
    pub kernel: usize,
    pub stride: usize,
    pub relu: bool,
    pub path: Path,
    /// Round the output to the nearest f16 (and back to f32), in place: the precision the
    /// learned tagger and stored embeddings keep E at. For inference: the backward pass
    /// ignores it.
    pub round_f16: bool,
}

/// Rounds every value to the nearest f16 and back, in place and in parallel (F16C where
/// the CPU has it, by the `half` crate's run-time check).
fn round_to_f16_in_place(y: &mut [f32]) {
    use half::slice::HalfFloatSliceExt;
    const CHUNK: usize = 1 << 12;
    y.par_chunks_mut(CHUNK).for_each(|v| {
        let mut h = [half::f16::ZERO; CHUNK];
        let h = &mut h[..v.len()];
        h.convert_from_f32_slice(v);
        h.convert_to_f32_slice(v);
    });
}

/// Which kernels run, forward and backward.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Path {
    /// The direct kernels (`conv::direct`, AVX-512 or AVX2) where the CPU has them (the
    /// forward pass, 3x3 weight gradients, stride-1 input gradients), else the banded GEMM;
    /// the forward pass on the GEMM where it is faster ([`Path::auto_runs_direct`]).
    #[default]
    Auto,
    /// The direct kernels wherever the CPU has them, whatever the width (tests, benches).
    Direct,
    /// The banded im2col + GEMM everywhere (what every CPU runs).
    Gemm,
}

impl Path {
    /// The instruction set the direct kernels run on with this CPU (`"AVX-512"`, `"AVX2"`),
    /// if any.
    pub fn direct_isa() -> Option<&'static str> {
        direct::Isa::detect().map(direct::Isa::name)
    }

    /// Whether `Auto` runs the forward pass of a `kernel x kernel` convolution with output
    /// rows `out_width` pixels wide on the direct kernel, on this CPU: on AVX-512 every 1x1
    /// and 3x3 layer whose rows are at least 32 pixels wide, on AVX2 the 3x3 layers at least
    /// 64 wide (see `direct::Isa::pays`).
    pub fn auto_runs_direct(kernel: usize, out_width: usize) -> bool {
        direct::Isa::detect().is_some_and(|isa| isa.pays(kernel, out_width))
    }
}

#[derive(Clone, Copy, Debug)]
struct Geo {
    c: usize,
    b: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    ho: usize,
    wo: usize,
    c_out: usize,
    /// Output rows per band.
    rows: usize,
}

impl Geo {
    fn new(dims: &[usize], c_out: usize, kernel: usize, stride: usize) -> Result<Geo> {
        let [c, b, h, w] = dims else { candle_core::bail!("conv: input must be (C, B, H, W), got {dims:?}") };
        let p = kernel / 2;
        if kernel == 0 || stride == 0 || h + 2 * p < kernel || w + 2 * p < kernel {
            candle_core::bail!("conv: kernel {kernel} stride {stride} does not fit {h} x {w}");
        }
        let (ho, wo) = ((h + 2 * p - kernel) / stride + 1, (w + 2 * p - kernel) / stride + 1);
        let kk = c * kernel * kernel;
        // At least 2 rows, so that bands two apart read disjoint input rows.
        let rows = (BAND_BYTES / (4 * kk.max(1) * wo)).clamp(2, ho.max(2));
        Ok(Geo { c: *c, b: *b, h: *h, w: *w, k: kernel, s: stride, p, ho, wo, c_out, rows })
    }

    fn kk(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Output pixels of the batch (columns of the output matrix).
    fn n(&self) -> usize {
        self.b * self.ho * self.wo
    }

    fn direct(&self) -> bool {
        self.k == 1 && self.s == 1
    }

    /// Every band: (image, first output row, end row).
    fn bands(&self) -> Vec<(usize, usize, usize)> {
        let mut out = Vec::new();
        for b in 0..self.b {
            let mut y = 0;
            while y < self.ho {
                out.push((b, y, (y + self.rows).min(self.ho)));
                y += self.rows;
            }
        }
        out
    }

    /// The valid output columns of tap `kx`: those reading inside the input row.
    fn valid_cols(&self, kx: usize) -> (usize, usize) {
        let lo = if kx < self.p { (self.p - kx).div_ceil(self.s) } else { 0 };
        let hi =
            if self.w + self.p > kx { ((self.w - 1 + self.p - kx) / self.s + 1).min(self.wo) } else { 0 };
        (lo, hi.max(lo))
    }

    /// The input row tap `ky` reads for output row `oy`, if inside.
    fn input_row(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.s + ky).checked_sub(self.p).filter(|&iy| iy < self.h)
    }

    /// Fills a band's column matrix (`kk x T`, row-major). For stride `s > 1` each input
    /// row is first split into its `s` phases (every s-th pixel), so that every tap is a
    /// contiguous copy.
    fn fill(&self, x: &[f32], band: (usize, usize, usize), cols: &mut [f32]) {
        let (b, y0, y1) = band;
        let t = (y1 - y0) * self.wo;
        let plane = self.h * self.w;
        let phase_len = self.w.div_ceil(self.s);
        let mut phases = vec![0f32; self.s * phase_len];
        for c in 0..self.c {
            let src = &x[(c * self.b + b) * plane..][..plane];
            for ky in 0..self.k {
                let rows = (c * self.k + ky) * self.k;
                for (i, oy) in (y0..y1).enumerate() {
                    let Some(iy) = self.input_row(oy, ky) else {
                        for kx in 0..self.k {
                            cols[(rows + kx) * t + i * self.wo..][..self.wo].fill(0.0);
                        }
                        continue;
                    };
                    let line = &src[iy * self.w..][..self.w];
                    if self.s == 2 {
                        let (even, odd) = phases.split_at_mut(phase_len);
                        for (j, pair) in line.chunks(2).enumerate() {
                            even[j] = pair[0];
                            if let Some(&v) = pair.get(1) {
                                odd[j] = v;
                            }
                        }
                    } else if self.s > 2 {
                        for (ix, &v) in line.iter().enumerate() {
                            phases[(ix % self.s) * phase_len + ix / self.s] = v;
                        }
                    }
                    for kx in 0..self.k {
                        let d = &mut cols[(rows + kx) * t + i * self.wo..][..self.wo];
                        let (lo, hi) = self.valid_cols(kx);
                        d[..lo].fill(0.0);
                        d[hi..].fill(0.0);
                        if lo == hi {
                            continue;
                        }
                        // Output column ox reads input column s ox + kx - p.
                        let first = lo * self.s + kx - self.p;
                        if self.s == 1 {
                            d[lo..hi].copy_from_slice(&line[first..first + (hi - lo)]);
                        } else {
                            let (q, at) = (first % self.s, first / self.s);
                            d[lo..hi].copy_from_slice(&phases[q * phase_len + at..][..hi - lo]);
                        }
                    }
                }
            }
        }
    }

    /// Adds a band's column-matrix gradient (`kk x T`) onto the input gradient.
    fn scatter(&self, gcols: &[f32], band: (usize, usize, usize), gx: SyncPtr) {
        if self.s == 2 {
            return self.scatter_s2(gcols, band, gx);
        }
        let (b, y0, y1) = band;
        let t = (y1 - y0) * self.wo;
        let plane = self.h * self.w;
        for c in 0..self.c {
            // SAFETY: bands scattered concurrently touch disjoint input rows (see `backward`).
            let dst =
                unsafe { std::slice::from_raw_parts_mut(gx.get().add((c * self.b + b) * plane), plane) };
            for ky in 0..self.k {
                for kx in 0..self.k {
                    let row = (c * self.k + ky) * self.k + kx;
                    let src = &gcols[row * t..][..t];
                    let (lo, hi) = self.valid_cols(kx);
                    for (i, oy) in (y0..y1).enumerate() {
                        let Some(iy) = self.input_row(oy, ky) else { continue };
                        let line = &mut dst[iy * self.w..][..self.w];
                        let from = &src[i * self.wo..][..self.wo];
                        for ox in lo..hi {
                            line[ox * self.s + kx - self.p] += from[ox];
                        }
                    }
                }
            }
        }
    }
}

impl Geo {
    /// [`Geo::scatter`] at stride 2. A tap's row of the column matrix lands on every other
    /// column of an input row (`2 ox + kx - p`), so it is added into that row's even or odd
    /// phase, contiguously, in a buffer of the band's input rows; then each row's two
    /// phases are interleaved into the input gradient once per channel, where adding
    /// every tap at a stride of two took nine strided passes.
    fn scatter_s2(&self, gcols: &[f32], band: (usize, usize, usize), gx: SyncPtr) {
        let (b, y0, y1) = band;
        let t = (y1 - y0) * self.wo;
        let plane = self.h * self.w;
        let half = self.w.div_ceil(2);
        // The input rows this band's taps reach.
        let iy_lo = (2 * y0).saturating_sub(self.p);
        let iy_hi = (2 * (y1 - 1) + self.k).saturating_sub(self.p).min(self.h);
        let rows = iy_hi.saturating_sub(iy_lo);
        let mut phases = vec![0f32; rows * 2 * half];
        for c in 0..self.c {
            phases.fill(0.0);
            for ky in 0..self.k {
                for kx in 0..self.k {
                    let src = &gcols[((c * self.k + ky) * self.k + kx) * t..][..t];
                    let (lo, hi) = self.valid_cols(kx);
                    if lo == hi {
                        continue;
                    }
                    // Output column lo reads input column 2 lo + kx - p (inside the row).
                    let first = 2 * lo + kx - self.p;
                    let (q, j0) = (first % 2, first / 2);
                    for (i, oy) in (y0..y1).enumerate() {
                        let Some(iy) = self.input_row(oy, ky) else { continue };
                        let dst = &mut phases[((iy - iy_lo) * 2 + q) * half + j0..][..hi - lo];
                        for (d, &v) in dst.iter_mut().zip(&src[i * self.wo + lo..][..hi - lo]) {
                            *d += v;
                        }
                    }
                }
            }
            // SAFETY: bands scattered concurrently touch disjoint input rows (see
            // `backward`); these are this band's rows of plane (c, b).
            let dst = unsafe {
                std::slice::from_raw_parts_mut(
                    gx.get().add((c * self.b + b) * plane + iy_lo * self.w),
                    rows * self.w,
                )
            };
            for (line, ph) in dst.chunks_exact_mut(self.w).zip(phases.chunks_exact(2 * half)) {
                let (even, odd) = ph.split_at(half);
                for ((pair, &e), &o) in line.chunks_mut(2).zip(even).zip(odd) {
                    pair[0] += e;
                    if let Some(v) = pair.get_mut(1) {
                        *v += o;
                    }
                }
            }
        }
    }
}

#[derive(Clone, Copy)]
pub(super) struct SyncPtr(pub(super) *mut f32);
// SAFETY: used only to write disjoint parts of one buffer from several threads.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so that closures capture the `Send` wrapper, not the field).
    pub(super) fn get(self) -> *mut f32 {
        self.0
    }
}

/// `dst (m x n) = [dst +] lhs (m x k) @ rhs (k x n)`, strides in elements (row, column).
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    dst_cs: usize,
    accumulate: bool,
    lhs: *const f32,
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: *const f32,
    rhs_rs: usize,
    rhs_cs: usize,
) {
    gemm(
        m,
        n,
        k,
        dst,
        dst_cs as isize,
        dst_rs as isize,
        accumulate,
        lhs,
        lhs_cs as isize,
        lhs_rs as isize,
        rhs,
        rhs_cs as isize,
        rhs_rs as isize,
        if accumulate { 1.0 } else { 0.0 },
        1.0,
        false,
        false,
        false,
        Parallelism::None,
    )
}

fn slice<'a>(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else { candle_core::bail!("conv: {what} must be f32") };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("conv: {what} must be contiguous"),
    }
}

/// The forward pass on raw slices.
fn forward(g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool, path: Path) -> Vec<f32> {
    if path != Path::Gemm && sparse::pays(g, x, sparse::Pass::Forward) {
        return sparse::forward(g, x, w, bias, relu);
    }
    if path == Path::Direct || (path == Path::Auto && Path::auto_runs_direct(g.k, g.wo)) {
        if let Some(y) = direct::forward(g, x, w, bias, relu) {
            return y;
        }
    }
    let (n, kk) = (g.n(), g.kk());
    let mut y = vec![0f32; g.c_out * n];
    let yp = SyncPtr(y.as_mut_ptr());
    g.bands().into_par_iter().for_each_init(Vec::new, |cols: &mut Vec<f32>, band| {
        let (b, y0, y1) = band;
        let t = (y1 - y0) * g.wo;
        let off = (b * g.ho + y0) * g.wo;
        // SAFETY: each band writes its own columns [off, off + t) of every output row.
        unsafe {
            for (co, &b) in bias.iter().enumerate().take(g.c_out) {
                std::slice::from_raw_parts_mut(yp.get().add(co * n + off), t).fill(b);
            }
            let (rhs, rhs_rs) = if g.direct() {
                (x.as_ptr().add(b * g.h * g.w + y0 * g.w), g.b * g.h * g.w)
            } else {
                cols.resize(kk * t, 0.0);
                g.fill(x, band, cols);
                (cols.as_ptr(), t)
            };
            matmul(g.c_out, t, kk, yp.get().add(off), n, 1, true, w.as_ptr(), kk, 1, rhs, rhs_rs, 1);
            if relu {
                for co in 0..g.c_out {
                    for v in std::slice::from_raw_parts_mut(yp.get().add(co * n + off), t) {
                        *v = v.max(0.0);
                    }
                }
            }
        }
    });
    y
}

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
fn backward(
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
fn dense_input_grad(g: &Geo, w: &[f32], gz: &[f32], bands: &[(usize, usize, usize)]) -> Vec<f32> {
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
fn gemm_weight_grad(g: &Geo, x: &[f32], gz: &[f32], bands: &[(usize, usize, usize)]) -> Vec<f32> {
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
fn sum_partials(partials: &[Vec<f32>], row: usize) -> Vec<f32> {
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
fn transposed(g: &Geo, w: &[f32], gz: &[f32], path: Path) -> Option<Vec<f32>> {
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

fn with_slice<T>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> T) -> Result<T> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else { candle_core::bail!("conv: CPU tensors only") };
    Ok(f(slice(cpu, layout, what)?))
}

impl CustomOp3 for Conv {
    fn name(&self) -> &'static str {
        "sdvsearch-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (c_out, kk) = match l2.dims() {
            [a, b] => (*a, *b),
            d => candle_core::bail!("conv: weight must be (C_out, C k k), got {d:?}"),
        };
        let g = Geo::new(l1.dims(), c_out, self.kernel, self.stride)?;
        if kk != g.kk() || l3.dims() != [c_out] {
            candle_core::bail!(
                "conv: weight {:?} / bias {:?} do not fit input {:?}",
                l2.dims(),
                l3.dims(),
                l1.dims()
            );
        }
        let mut y = forward(
            &g,
            slice(s1, l1, "input")?,
            slice(s2, l2, "weight")?,
            slice(s3, l3, "bias")?,
            self.relu,
            self.path,
        );
        if self.round_f16 {
            round_to_f16_in_place(&mut y);
        }
        Ok((CpuStorage::F32(y), Shape::from((c_out, g.b, g.ho, g.wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // An input that is neither a variable nor computed from one (the rasterized
        // frames) gets no gradient.
        let (gx, gw, gb) = self.grads(x, w, bias, Some(res), &[grad_res], x.track_op())?;
        Ok((gx, Some(gw), Some(gb)))
    }
}

impl Conv {
    /// The backward pass of `res = conv(x, w, bias)`: the gradients of the input (when
    /// `input_grad`), the weights and the bias, given the gradients of the output
    /// `grads_res` (summed: an output that two layers read has one from each) and the
    /// output itself (read for the ReLU's mask: `None` will do for a layer without one). The custom
    /// op's `bwd` and the network's own backward pass ([`crate::model::backprop`]) run it.
    pub fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: Option<&Tensor>,
        grads_res: &[&Tensor],
        input_grad: bool,
    ) -> Result<(Option<Tensor>, Tensor, Tensor)> {
        let g = Geo::new(x.dims(), w.dim(0)?, self.kernel, self.stride)?;
        if grads_res.is_empty() {
            candle_core::bail!("conv: no output gradient");
        }
        let out_dims = [g.c_out, g.b, g.ho, g.wo];
        let grads = grads_res.iter().map(|t| t.contiguous()).collect::<Result<Vec<_>>>()?;
        for t in grads.iter().chain(res) {
            if t.dims() != out_dims {
                candle_core::bail!("conv: output or its gradient {:?} for an output {out_dims:?}", t.dims());
            }
        }
        // The output is read only for the ReLU's mask.
        let res = match res {
            Some(r) => Some(r.contiguous()?),
            None if self.relu => candle_core::bail!("conv: a ReLU layer's backward pass needs its output"),
            None => None,
        };
        let guards: Vec<_> = grads.iter().map(|t| t.storage_and_layout()).collect();
        let gys = guards
            .iter()
            .map(|(storage, layout)| match &**storage {
                Storage::Cpu(cpu) => slice(cpu, layout, "gradient"),
                _ => candle_core::bail!("conv: CPU tensors only"),
            })
            .collect::<Result<Vec<&[f32]>>>()?;
        let (gx, gw, gb) = with_slice(x, "input", |xs| {
            with_slice(w, "weight", |ws| match &res {
                Some(res) => {
                    with_slice(res, "output", |ys| backward(&g, xs, ws, ys, &gys, *self, input_grad))
                }
                None => Ok(backward(&g, xs, ws, &[], &gys, *self, input_grad)),
            })
        })???;
        drop(gys);
        drop(guards);
        let dev = x.device();
        Ok((
            gx.map(|gx| Tensor::from_vec(gx, x.dims(), dev)).transpose()?,
            Tensor::from_vec(gw, w.dims(), dev)?,
            Tensor::from_vec(gb, bias.dims(), dev)?,
        ))
    }
}

#[cfg(test)]
mod test_support {
    /// Reproducible values in [-1, 1), about `density` of them non-zero (1.0: all).
    pub(super) fn values(len: usize, density: f64, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(7);
        let mut next = move || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f64 / (1u32 << 24) as f64
        };
        (0..len).map(|_| if next() < density { (2.0 * next() - 1.0) as f32 } else { 0.0 }).collect()
    }

    /// Asserts that two kernels' results agree up to rounding.
    pub(super) fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{what}: element {i}: {x} against {y}");
        }
    }
}
