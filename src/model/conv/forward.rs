//! The forward pass on raw slices: the sparse kernel on a sparse input, the direct kernel
//! where it pays, else im2col + GEMM band by band (bias and ReLU fused); and rounding E to
//! f16 in place.

use rayon::prelude::*;

use super::geometry::{Geo, SyncPtr};
use super::{direct, matmul, sparse, Path};

/// Rounds every value to the nearest f16 and back, in place and in parallel (F16C where
/// the CPU has it, by the `half` crate's run-time check).
pub(super) fn round_to_f16_in_place(y: &mut [f32]) {
    use half::slice::HalfFloatSliceExt;
    const CHUNK: usize = 1 << 12;
    y.par_chunks_mut(CHUNK).for_each(|v| {
        let mut h = [half::f16::ZERO; CHUNK];
        let h = &mut h[..v.len()];
        h.convert_from_f32_slice(v);
        h.convert_to_f32_slice(v);
    });
}

/// The forward pass on raw slices.
pub(super) fn forward(g: &Geo, x: &[f32], w: &[f32], bias: &[f32], relu: bool, path: Path) -> Vec<f32> {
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
