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

mod backward;
mod direct;
mod forward;
pub(super) mod geometry;
pub(super) mod header;
#[cfg(target_arch = "x86_64")]
mod simd;
mod sparse;

use backward::backward;
use forward::{forward, round_to_f16_in_place};
use geometry::Geo;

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
