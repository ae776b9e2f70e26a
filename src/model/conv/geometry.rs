//! The convolution's geometry: [`Geo`] (shapes, padding, the output cut into bands of
//! whole rows), building a band's columns (im2col, `fill`) and adding column gradients back
//! onto the input (col2im, `scatter`), and [`SyncPtr`], the pointer that threads write
//! disjoint parts of one buffer through.

use candle_core::Result;

/// Target bytes of one band's column buffer.
const BAND_BYTES: usize = 1 << 20;

#[derive(Clone, Copy, Debug)]
pub(super) struct Geo {
    pub(super) c: usize,
    pub(super) b: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) k: usize,
    pub(super) s: usize,
    pub(super) p: usize,
    pub(super) ho: usize,
    pub(super) wo: usize,
    pub(super) c_out: usize,
    /// Output rows per band.
    pub(super) rows: usize,
}

impl Geo {
    pub(super) fn new(dims: &[usize], c_out: usize, kernel: usize, stride: usize) -> Result<Geo> {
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

    pub(super) fn kk(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Output pixels of the batch (columns of the output matrix).
    pub(super) fn n(&self) -> usize {
        self.b * self.ho * self.wo
    }

    pub(super) fn direct(&self) -> bool {
        self.k == 1 && self.s == 1
    }

    /// Every band: (image, first output row, end row).
    pub(super) fn bands(&self) -> Vec<(usize, usize, usize)> {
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
    pub(super) fn valid_cols(&self, kx: usize) -> (usize, usize) {
        let lo = if kx < self.p { (self.p - kx).div_ceil(self.s) } else { 0 };
        let hi =
            if self.w + self.p > kx { ((self.w - 1 + self.p - kx) / self.s + 1).min(self.wo) } else { 0 };
        (lo, hi.max(lo))
    }

    /// The input row tap `ky` reads for output row `oy`, if inside.
    pub(super) fn input_row(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.s + ky).checked_sub(self.p).filter(|&iy| iy < self.h)
    }

    /// Fills a band's column matrix (`kk x T`, row-major). For stride `s > 1` each input
    /// row is first split into its `s` phases (every s-th pixel), so that every tap is a
    /// contiguous copy.
    pub(super) fn fill(&self, x: &[f32], band: (usize, usize, usize), cols: &mut [f32]) {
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
    pub(super) fn scatter(&self, gcols: &[f32], band: (usize, usize, usize), gx: SyncPtr) {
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
    pub(super) fn scatter_s2(&self, gcols: &[f32], band: (usize, usize, usize), gx: SyncPtr) {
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
pub(in crate::model) struct SyncPtr(pub(in crate::model) *mut f32);
// SAFETY: used only to write disjoint parts of one buffer from several threads.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// The pointer (a method, so that closures capture the `Send` wrapper, not the field).
    pub(in crate::model) fn get(self) -> *mut f32 {
        self.0
    }
}
