//! The network's CPU ops as candle custom ops with their backward passes: the
//! convolution ([`conv2d`], implemented in [`super::conv`]) and the header's multi-scale
//! sum ([`merge`]: nearest upsampling fused with the sum and the ReLU, and [`add_up2`]
//! for stages past the third; candle's own upsampling differentiates through a grouped
//! conv2d, [`BlockSum`] sums the blocks directly).
//!
//! Activations are laid out `(C, B, H, W)` ("channels, batch, rows, cols"), so that a
//! convolution is a `(C_out x C k k) @ (C k k x B H W)` product whose output is already in
//! that layout. The unit tests compare every op with candle's own result, forward and
//! backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::conv::geometry::SyncPtr;
use super::conv::matmul;

fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

/// Sums `factor x factor` blocks of the last two dimensions (the adjoint of nearest
/// upsampling); a size that is not a multiple of `factor` ends in partial blocks
/// (`ceil(h / factor) x ceil(w / factor)` out).
#[derive(Clone, Copy, Debug)]
pub struct BlockSum {
    pub factor: usize,
}

impl CustomOp1 for BlockSum {
    fn name(&self) -> &'static str {
        "sdvsearch-block-sum"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout, self.name())?;
        let dims = layout.dims();
        let [lead @ .., h, w] = dims else { candle_core::bail!("block sum: needs at least 2 dims") };
        let f = self.factor;
        if f == 0 {
            candle_core::bail!("block sum: factor 0");
        }
        let (ho, wo) = (h.div_ceil(f), w.div_ceil(f));
        let planes = x.len() / (h * w).max(1);
        let mut out = vec![0f32; planes * ho * wo];
        out.par_chunks_mut(ho * wo).zip(x.par_chunks(h * w)).for_each(|(dst, src)| {
            for y in 0..*h {
                for (xi, v) in src[y * w..][..*w].iter().enumerate() {
                    dst[(y / f) * wo + xi / f] += v;
                }
            }
        });
        let mut shape: Vec<usize> = lead.to_vec();
        shape.extend([ho, wo]);
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }
}

/// A convolution of a `(C, B, H, W)` input with weights `(C_out, C k k)` (tap order
/// `c k k + ky k + kx`) and a bias `(C_out)`, zero padding `kernel / 2`, optionally
/// followed by a ReLU: `(C_out, B, H', W')`. See [`super::conv::Conv`].
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    kernel: usize,
    stride: usize,
    relu: bool,
) -> Result<Tensor> {
    conv2d_on(x, weight, bias, kernel, stride, relu, super::conv::Path::Auto)
}

/// [`conv2d`] with the forward kernel chosen (tests and benches compare them).
pub fn conv2d_on(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    kernel: usize,
    stride: usize,
    relu: bool,
    path: super::conv::Path,
) -> Result<Tensor> {
    conv2d_with(x, weight, bias, super::conv::Conv { kernel, stride, relu, path, round_f16: false })
}

/// The convolution `op` (kernel, stride, ReLU, path, f16 rounding of the output) on a
/// `(C, B, H, W)` input, as [`conv2d`] describes.
pub fn conv2d_with(x: &Tensor, weight: &Tensor, bias: &Tensor, op: super::conv::Conv) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}

/// `relu(a + up2(b) + up4(c))` for `(C, B, H, W)`, `(C, B, H/2, W/2)` and
/// `(C, B, H/4, W/4)` tensors: the header's first layer summed over the three scales, in
/// one pass. Backward: the gradient through the ReLU, and its 2x2 and 4x4 block sums.
#[derive(Clone, Copy, Debug)]
pub struct Merge;

impl CustomOp3 for Merge {
    fn name(&self) -> &'static str {
        "sdvsearch-merge"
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
        let (a, b, c) = (
            contiguous_f32(s1, l1, self.name())?,
            contiguous_f32(s2, l2, self.name())?,
            contiguous_f32(s3, l3, self.name())?,
        );
        let [ch, n, h, w] = l1.dims() else { candle_core::bail!("merge: (C, B, H, W) inputs") };
        let (h, w) = (*h, *w);
        if l2.dims() != [*ch, *n, h / 2, w / 2]
            || l3.dims() != [*ch, *n, h / 4, w / 4]
            || h % 4 != 0
            || w % 4 != 0
        {
            candle_core::bail!(
                "merge: shapes {:?} {:?} {:?} are not 1, 1/2, 1/4",
                l1.dims(),
                l2.dims(),
                l3.dims()
            );
        }
        let mut out = vec![0f32; a.len()];
        let (p2, p4) = ((h / 2) * (w / 2), (h / 4) * (w / 4));
        out.par_chunks_mut(h * w).enumerate().for_each(|(i, dst)| {
            let (a, b, c) = (&a[i * h * w..][..h * w], &b[i * p2..][..p2], &c[i * p4..][..p4]);
            for y in 0..h {
                let (bl, cl) = (&b[(y / 2) * (w / 2)..][..w / 2], &c[(y / 4) * (w / 4)..][..w / 4]);
                for x in 0..w {
                    dst[y * w + x] = (a[y * w + x] + bl[x / 2] + cl[x / 4]).max(0.0);
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _c: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g, g2, g4) = merge_grads(res, grad_res)?;
        Ok((Some(g), Some(g2), Some(g4)))
    }
}

/// [`merge`]'s backward pass: the gradients of its three inputs, given its output `res`
/// and the output's gradient.
pub fn merge_grads(res: &Tensor, grad_res: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let &[ch, n, h, w] = res.dims() else { candle_core::bail!("merge: (C, B, H, W) output") };
    if grad_res.dims() != res.dims() {
        candle_core::bail!("merge: gradient {:?} for an output {:?}", grad_res.dims(), res.dims());
    }
    let grad_res = grad_res.contiguous()?;
    let (g, g2, g4) = {
        let (rs, rl) = res.storage_and_layout();
        let (gs, gl) = grad_res.storage_and_layout();
        let (candle_core::Storage::Cpu(rs), candle_core::Storage::Cpu(gs)) = (&*rs, &*gs) else {
            candle_core::bail!("merge: CPU tensors only");
        };
        merge_grad(contiguous_f32(rs, rl, "merge")?, contiguous_f32(gs, gl, "merge")?, h, w)
    };
    let dev = res.device();
    Ok((
        Tensor::from_vec(g, res.shape(), dev)?,
        Tensor::from_vec(g2, (ch, n, h / 2, w / 2), dev)?,
        Tensor::from_vec(g4, (ch, n, h / 4, w / 4), dev)?,
    ))
}

/// [`Merge`]'s backward pass in one pass over the planes: the gradient through the ReLU
/// (`res` is zero exactly where it clipped) and its 2x2 and 4x4 block sums, each block
/// summed in row-major order (as [`BlockSum`] does).
fn merge_grad(res: &[f32], grad: &[f32], h: usize, w: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (p1, p2, p4) = (h * w, (h / 2) * (w / 2), (h / 4) * (w / 4));
    let planes = res.len() / p1.max(1);
    let mut g = vec![0f32; res.len()];
    let (mut g2, mut g4) = (vec![0f32; planes * p2], vec![0f32; planes * p4]);
    g.par_chunks_mut(p1.max(1))
        .zip(g2.par_chunks_mut(p2.max(1)))
        .zip(g4.par_chunks_mut(p4.max(1)))
        .enumerate()
        .for_each(|(i, ((g, g2), g4))| {
            let (res, grad) = (&res[i * p1..][..p1], &grad[i * p1..][..p1]);
            for y in 0..h {
                let row = &mut g[y * w..][..w];
                for ((d, &r), &v) in row.iter_mut().zip(&res[y * w..][..w]).zip(&grad[y * w..][..w]) {
                    *d = if r > 0.0 { v } else { 0.0 };
                }
                // Each block's values are added left to right, row by row, as the plain
                // loop over pixels would (`w` is a multiple of 4).
                for (b, pair) in g2[(y / 2) * (w / 2)..][..w / 2].iter_mut().zip(row.chunks_exact(2)) {
                    *b = *b + pair[0] + pair[1];
                }
                for (b, quad) in g4[(y / 4) * (w / 4)..][..w / 4].iter_mut().zip(row.chunks_exact(4)) {
                    *b = *b + quad[0] + quad[1] + quad[2] + quad[3];
                }
            }
        });
    (g, g2, g4)
}

/// The backward pass of training's last step (`V = (A W) h + A b`, with h [`merge`]'s
/// output) and of the merge: given h `(C, B, H, W)` and dL/dV `(rows, B, H, W)`, returns
/// `dV h^T` `(rows, C)` and, given `(A W)^T` `(C, rows)`, the merge's three input
/// gradients for h's gradient `(A W)^T dV` (what [`merge_grads`] returns for it), with h's
/// gradient never written out. One by one these write and read h's gradient, 23 MB per
/// batch of 8 at the `paper` preset, and `gemm` runs `dV h^T` (12 x 64 outputs, a long
/// inner dimension) on one thread; here it runs per image in parallel. `dV h^T` is the
/// same to the bit with or without the merge's gradients.
#[allow(clippy::type_complexity)]
pub fn last_layer_and_merge_grads(
    hidden: &Tensor,
    grad_v: &Tensor,
    awt: Option<&Tensor>,
) -> Result<(Tensor, Option<(Tensor, Tensor, Tensor)>)> {
    let &[c, b, h, w] = hidden.dims() else { candle_core::bail!("header grads: (C, B, H, W) hidden layer") };
    let rows = grad_v.dim(0)?;
    if grad_v.dims() != [rows, b, h, w]
        || awt.is_some_and(|t| t.dims() != [c, rows])
        || h % 4 != 0
        || w % 4 != 0
    {
        candle_core::bail!(
            "header grads: hidden {:?}, dL/dV {:?} and (A W)^T {:?} do not fit",
            hidden.dims(),
            grad_v.dims(),
            awt.map(|t| t.dims().to_vec())
        );
    }
    let (hidden, grad_v) = (hidden.contiguous()?, grad_v.contiguous()?);
    let awt = awt.map(|t| t.contiguous()).transpose()?;
    let (gvh, merged) = with_f32(&hidden, |hs| {
        with_f32(&grad_v, |gs| match &awt {
            Some(awt) => with_f32(awt, |ws| header_grad(hs, gs, Some(ws), [c, rows, b, h, w])),
            None => Ok(header_grad(hs, gs, None, [c, rows, b, h, w])),
        })
    })???;
    let dev = hidden.device();
    let merged = match merged {
        Some((g, g2, g4)) => Some((
            Tensor::from_vec(g, (c, b, h, w), dev)?,
            Tensor::from_vec(g2, (c, b, h / 2, w / 2), dev)?,
            Tensor::from_vec(g4, (c, b, h / 4, w / 4), dev)?,
        )),
        None => None,
    };
    Ok((Tensor::from_vec(gvh, (rows, c), dev)?, merged))
}

/// [`last_layer_and_merge_grads`] on slices. `dV h^T` by `gemm` per image, the images'
/// products summed in order. Then a task is four rows of one image (one row of 4x4
/// blocks): per channel, each row's gradient `sum over rows r of (A W)^T[c, r] dV[r]` is
/// built in a buffer, masked by h's ReLU and block-summed as [`merge_grad`] does.
#[allow(clippy::type_complexity)]
fn header_grad(
    hid: &[f32],
    gv: &[f32],
    awt: Option<&[f32]>,
    [c, rows, b, h, w]: [usize; 5],
) -> (Vec<f32>, Option<(Vec<f32>, Vec<f32>, Vec<f32>)>) {
    let n = b * h * w;
    // dV h^T per image (`gemm` runs a product this thin on one thread), summed in image
    // order.
    let p1 = h * w;
    let partials: Vec<Vec<f32>> = (0..b)
        .into_par_iter()
        .map(|img| {
            let mut part = vec![0f32; rows * c];
            // SAFETY: dV's rows of this image (`rows x p1`, rows n apart) times h's
            // (`p1 x c` read transposed), into `rows x c`: live slices of those sizes.
            unsafe {
                matmul(
                    rows,
                    c,
                    p1,
                    part.as_mut_ptr(),
                    c,
                    1,
                    false,
                    gv.as_ptr().add(img * p1),
                    n,
                    1,
                    hid.as_ptr().add(img * p1),
                    1,
                    n,
                );
            }
            part
        })
        .collect();
    let mut gvh = vec![0f32; rows * c];
    for p in &partials {
        for (d, v) in gvh.iter_mut().zip(p) {
            *d += v;
        }
    }
    let Some(awt) = awt else { return (gvh, None) };
    let len = c * n;
    let (mut g, mut g2, mut g4) =
        (Vec::with_capacity(len), Vec::with_capacity(len / 4), Vec::with_capacity(len / 16));
    let task = HeaderGrad {
        hid,
        gv,
        awt,
        dims: [c, rows, b, h, w],
        out: [SyncPtr(g.as_mut_ptr()), SyncPtr(g2.as_mut_ptr()), SyncPtr(g4.as_mut_ptr())],
    };
    let tasks: Vec<(usize, usize)> = (0..b).flat_map(|img| (0..h / 4).map(move |q| (img, 4 * q))).collect();
    tasks.par_iter().for_each(|&(img, y0)| task.run(img, y0));
    // SAFETY: the tasks wrote every row of every plane: all rows of g, every second row's
    // 2x2 sums, every fourth row's 4x4 sums.
    unsafe {
        g.set_len(len);
        g2.set_len(len / 4);
        g4.set_len(len / 16);
    }
    (gvh, Some((g, g2, g4)))
}

/// What the tasks of [`header_grad`] share: h, dV, `(A W)^T`, `[C, rows, B, H, W]` and
/// where the gradients and their 2x2 and 4x4 block sums go.
struct HeaderGrad<'a> {
    hid: &'a [f32],
    gv: &'a [f32],
    awt: &'a [f32],
    dims: [usize; 5],
    out: [SyncPtr; 3],
}

impl HeaderGrad<'_> {
    /// Rows `y0..y0 + 4` of image `img`. Compiled for AVX-512 and for AVX2 + FMA behind
    /// run-time checks (16 or 8 lanes of fused multiply-adds, where the baseline build has
    /// 4 lanes and no FMA), else plain.
    fn run(&self, img: usize, y0: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            let fma = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
            if fma && is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked just above).
                return unsafe { self.run_avx512(img, y0) };
            }
            if fma {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                return unsafe { self.run_avx2(img, y0) };
            }
        }
        self.body::<false>(img, y0)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn run_avx512(&self, img: usize, y0: usize) {
        self.body::<true>(img, y0)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2(&self, img: usize, y0: usize) {
        self.body::<true>(img, y0)
    }

    #[inline(always)]
    fn body<const FMA: bool>(&self, img: usize, y0: usize) {
        let [c, rows, b, h, w] = self.dims;
        let n = b * h * w;
        let (p2, p4) = ((h / 2) * (w / 2), (h / 4) * (w / 4));
        let fma = |a: f32, x: f32, acc: f32| if FMA { a.mul_add(x, acc) } else { acc + a * x };
        let mut grad = vec![0f32; w];
        let (mut b2, mut b4) = (vec![0f32; w / 2], vec![0f32; w / 4]);
        for ch in 0..c {
            b4.fill(0.0);
            for y in y0..y0 + 4 {
                let at = (img * h + y) * w;
                let hrow = &self.hid[ch * n + at..][..w];
                grad.fill(0.0);
                for r in 0..rows {
                    let k = self.awt[ch * rows + r];
                    for (d, &v) in grad.iter_mut().zip(&self.gv[r * n + at..][..w]) {
                        *d = fma(k, v, *d);
                    }
                }
                for (d, &v) in grad.iter_mut().zip(hrow) {
                    *d = if v > 0.0 { *d } else { 0.0 };
                }
                let [g, g2, g4] = self.out;
                // SAFETY: row y of plane (ch, img): this task's alone.
                unsafe { std::ptr::copy_nonoverlapping(grad.as_ptr(), g.get().add(ch * n + at), w) };
                if y % 2 == 0 {
                    b2.fill(0.0);
                }
                for (s, pair) in b2.iter_mut().zip(grad.chunks_exact(2)) {
                    *s = *s + pair[0] + pair[1];
                }
                for (s, quad) in b4.iter_mut().zip(grad.chunks_exact(4)) {
                    *s = *s + quad[0] + quad[1] + quad[2] + quad[3];
                }
                if y % 2 == 1 {
                    let at2 = (ch * b + img) * p2 + (y / 2) * (w / 2);
                    // SAFETY: row y / 2 of the 2x2 sums of plane (ch, img): this task's.
                    unsafe { std::ptr::copy_nonoverlapping(b2.as_ptr(), g2.get().add(at2), w / 2) };
                }
                if y % 4 == 3 {
                    let at4 = (ch * b + img) * p4 + (y / 4) * (w / 4);
                    // SAFETY: row y / 4 of the 4x4 sums of plane (ch, img): this task's.
                    unsafe { std::ptr::copy_nonoverlapping(b4.as_ptr(), g4.get().add(at4), w / 4) };
                }
            }
        }
    }
}

/// [`Merge`] as a function.
pub fn merge(a: &Tensor, b: &Tensor, c: &Tensor) -> Result<Tensor> {
    a.contiguous()?.apply_op3(&b.contiguous()?, &c.contiguous()?, Merge)
}

/// `a + up2(b)` for `(C, B, h, w)` and `(C, B, ceil(h/2), ceil(w/2))` tensors: a stage past
/// the third added into the one before it (nearest upsampling, the last row and column
/// of `up2(b)` cut off where `h` or `w` is odd). Backward: the gradient, and its 2x2
/// block sums.
#[derive(Clone, Copy, Debug)]
pub struct AddUp2;

impl CustomOp2 for AddUp2 {
    fn name(&self) -> &'static str {
        "sdvsearch-add-up2"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (contiguous_f32(s1, l1, self.name())?, contiguous_f32(s2, l2, self.name())?);
        let [ch, n, h, w] = l1.dims() else { candle_core::bail!("add_up2: (C, B, H, W) inputs") };
        let (h, w) = (*h, *w);
        let (hb, wb) = (h.div_ceil(2), w.div_ceil(2));
        if l2.dims() != [*ch, *n, hb, wb] {
            candle_core::bail!(
                "add_up2: shapes {:?} {:?} are not 1 and 1/2 (rounded up)",
                l1.dims(),
                l2.dims()
            );
        }
        let mut out = a.to_vec();
        out.par_chunks_mut(h * w).zip(b.par_chunks(hb * wb)).for_each(|(dst, b)| {
            for y in 0..h {
                let bl = &b[(y / 2) * wb..][..wb];
                for (x, d) in dst[y * w..][..w].iter_mut().enumerate() {
                    *d += bl[x / 2];
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad_res.clone()), Some(add_up2_coarse_grad(grad_res)?)))
    }
}

/// [`add_up2`]'s backward pass for its coarse input, given the output's gradient (the
/// finer input's gradient is the output's).
pub fn add_up2_coarse_grad(grad_res: &Tensor) -> Result<Tensor> {
    grad_res.contiguous()?.apply_op1_no_bwd(&BlockSum { factor: 2 })
}

/// [`AddUp2`] as a function.
pub fn add_up2(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.contiguous()?.apply_op2(&b.contiguous()?, AddUp2)
}

/// Whether this CPU has the kernels [`fused_header`] runs on (else it returns `None`).
pub fn fused_header_available() -> bool {
    super::conv::header::available()
}

/// The header's full-resolution layers, fused, for inference (`conv::header`; no
/// backward pass; training's forward pass runs [`fused_header_training`]): `parts` are
/// each input's full-resolution features `(C, B, H, W)` with the weight `(hidden, C)` and
/// bias of its 1x1 part of the first header layer, `coarse`
/// the coarser stages' summed parts `(hidden, B, H/2, W/2)` and `(hidden, B, H/4, W/4)`,
/// `embedding` the last layer's weight `(De, hidden)` and bias. The result is what
/// [`conv2d`] of each part, their sum, [`merge`] and the embedding layer compute, E
/// `(De, B, H, W)`, rounded to f16 when `round_f16` is set, and with `attributes` (A,
/// `(attributes, De)`) V = E . a of that E, `(attributes, B, H, W)`; `None` where the CPU
/// has no kernel for it (the caller runs the layers one by one).
pub fn fused_header(
    parts: &[(&Tensor, &Tensor, &Tensor)],
    coarse: [&Tensor; 2],
    embedding: (&Tensor, &Tensor),
    attributes: Option<&Tensor>,
    round_f16: bool,
) -> Result<Option<(Tensor, Option<Tensor>)>> {
    let out = run_fused_header(parts, coarse, embedding, attributes, round_f16, false)?;
    Ok(out.map(|(e, v, _)| (e, v)))
}

/// The same pass for training: [`fused_header`] with the hidden layer kept (after its
/// ReLU, `(hidden, B, H, W)`: what [`merge`] returns, which the backward pass needs) and
/// `last` `(rows, hidden)` and its bias in place of the embedding layer. With `last` = (A
/// W, A b) for the last layer's weight W and bias b, the second tensor is V `(rows, B, H,
/// W)` without E being formed (`model::backprop`). `None` where the CPU has no kernel for
/// it.
pub fn fused_header_training(
    parts: &[(&Tensor, &Tensor, &Tensor)],
    coarse: [&Tensor; 2],
    last: (&Tensor, &Tensor),
) -> Result<Option<(Tensor, Tensor)>> {
    let out = run_fused_header(parts, coarse, last, None, false, true)?;
    Ok(out.map(|(v, _, hidden)| (hidden.expect("kept"), v)))
}

/// [`fused_header`] and [`fused_header_training`]: E (or V), V for `attributes`, and the
/// hidden layer when `keep_hidden`.
#[allow(clippy::type_complexity)]
fn run_fused_header(
    parts: &[(&Tensor, &Tensor, &Tensor)],
    coarse: [&Tensor; 2],
    embedding: (&Tensor, &Tensor),
    attributes: Option<&Tensor>,
    round_f16: bool,
    keep_hidden: bool,
) -> Result<Option<(Tensor, Option<Tensor>, Option<Tensor>)>> {
    let Some((first, ..)) = parts.first() else { candle_core::bail!("fused header: no inputs") };
    let [_, b, h, w] = first.dims() else { candle_core::bail!("fused header: (C, B, H, W) inputs") };
    let (b, h, w) = (*b, *h, *w);
    let (de, hidden) = embedding.0.dims2()?;
    // Every tensor contiguous, borrowed for the kernel's duration.
    let mut owned = Vec::new();
    for (x, weight, bias) in parts {
        owned.extend([x.contiguous()?, weight.contiguous()?, bias.contiguous()?]);
    }
    owned.extend([coarse[0].contiguous()?, coarse[1].contiguous()?]);
    owned.extend([embedding.0.contiguous()?, embedding.1.contiguous()?]);
    if let Some(a) = attributes {
        if a.dims2()?.1 != de {
            candle_core::bail!("fused header: A has shape {:?}, E has {de} channels", a.dims());
        }
        owned.push(a.contiguous()?);
    }
    let guards: Vec<_> = owned.iter().map(|t| t.storage_and_layout()).collect();
    let slices: Vec<&[f32]> = guards
        .iter()
        .map(|(s, l)| match (&**s, l.contiguous_offsets()) {
            (candle_core::Storage::Cpu(CpuStorage::F32(v)), Some((start, end))) => Ok(&v[start..end]),
            _ => candle_core::bail!("fused header: contiguous f32 CPU tensors only"),
        })
        .collect::<Result<_>>()?;
    let k = parts.len();
    let mut bias = vec![0f32; hidden];
    let mut kparts = Vec::with_capacity(k);
    for (i, (x, ..)) in parts.iter().enumerate() {
        let (x_s, w_s, b_s) = (slices[3 * i], slices[3 * i + 1], slices[3 * i + 2]);
        if x.dims()[1..] != [b, h, w] || b_s.len() != hidden {
            candle_core::bail!("fused header: part {i} has shape {:?}, bias {}", x.dims(), b_s.len());
        }
        for (acc, v) in bias.iter_mut().zip(b_s) {
            *acc += v;
        }
        kparts.push(super::conv::header::Part { x: x_s, channels: x.dims()[0], weight: w_s });
    }
    let hd = super::conv::header::Header {
        parts: &kparts,
        bias: &bias,
        coarse: [slices[3 * k], slices[3 * k + 1]],
        embedding: slices[3 * k + 2],
        embedding_bias: slices[3 * k + 3],
        attributes: slices.get(3 * k + 4).copied().unwrap_or(&[]),
        b,
        h,
        w,
        hidden,
        de,
        keep_hidden,
    };
    if !hd.is_consistent() {
        candle_core::bail!(
            "fused header: shapes do not match: parts {:?}, coarse {:?} {:?}, embedding {:?}",
            parts.iter().map(|p| (p.0.dims().to_vec(), p.1.dims().to_vec())).collect::<Vec<_>>(),
            coarse[0].dims(),
            coarse[1].dims(),
            embedding.0.dims()
        );
    }
    let Some(out) = super::conv::header::forward(&hd, round_f16) else { return Ok(None) };
    let dev = first.device();
    let e = Tensor::from_vec(out.e, (de, b, h, w), dev)?;
    let v = match attributes {
        Some(a) => Some(Tensor::from_vec(out.v, (a.dims()[0], b, h, w), dev)?),
        None => None,
    };
    let kept = if keep_hidden { Some(Tensor::from_vec(out.hidden, (hidden, b, h, w), dev)?) } else { None };
    Ok(Some((e, v, kept)))
}

/// Calls `f` with a contiguous f32 CPU tensor's values, borrowed (no copy).
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match (&*storage, layout.contiguous_offsets()) {
        (candle_core::Storage::Cpu(CpuStorage::F32(v)), Some((start, end))) => Ok(f(&v[start..end])),
        _ => candle_core::bail!("expected a contiguous f32 CPU tensor"),
    }
}

#[cfg(test)]
pub(crate) mod tests_support {
    use candle_core::{Device, Tensor};

    /// A tensor of uniform values in [-1, 1), the same for the same seed.
    pub fn random(shape: &[usize], seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::random;
    use super::*;
    use candle_core::Var;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    /// candle's `conv2d` (on `(B, C, H, W)`) plus the bias, for a `(C, B, H, W)` input.
    fn candle_conv(x: &Tensor, w4: &Tensor, bias: &Tensor, k: usize, s: usize) -> Tensor {
        x.permute((1, 0, 2, 3))
            .unwrap()
            .conv2d(w4, k / 2, s, 1, 1)
            .unwrap()
            .broadcast_add(&bias.reshape((1, bias.dim(0).unwrap(), 1, 1)).unwrap())
            .unwrap()
            .permute((1, 0, 2, 3))
            .unwrap()
    }

    /// Our conv on (C, B, H, W) against candle's conv2d on (B, C, H, W), forward and the
    /// three gradients, with and without the ReLU, for 3x3 stride 1 and 2 (odd and even
    /// sizes, partial tiles, rows on either side of where `Path::Auto` switches kernels) and
    /// 1x1, on every path.
    #[test]
    fn conv_matches_candle_forward_and_backward() {
        use crate::model::conv::Path;
        for (i, &(c, b, h, w, c_out, k, s)) in [
            (3, 2, 7, 9, 4, 3, 1),
            (5, 1, 8, 10, 3, 3, 2),
            (4, 2, 7, 5, 6, 3, 2),
            (6, 3, 4, 4, 2, 1, 1),
            (5, 2, 11, 53, 9, 3, 1),
            (9, 1, 6, 40, 13, 1, 1),
            (4, 2, 19, 71, 11, 3, 2),
            (3, 2, 5, 70, 7, 3, 1),
            // 1x1 without the ReLU (the header's parts), over several bands of rows of
            // `conv::pointwise_backward`, the last one partial.
            (3, 2, 90, 50, 5, 1, 1),
        ]
        .iter()
        .enumerate()
        {
            // With the ReLU on every other case: its backward masks the gradient.
            let relu = i % 2 == 1;
            let x_cbhw = Var::from_tensor(&random(&[c, b, h, w], i as u64)).unwrap();
            let w4 = random(&[c_out, c, k, k], 100 + i as u64);
            let w2 = Var::from_tensor(&w4.reshape((c_out, c * k * k)).unwrap()).unwrap();
            let bias = Var::from_tensor(&random(&[c_out], 200 + i as u64)).unwrap();
            let w4v = Var::from_tensor(&w4).unwrap();
            let mut theirs = candle_conv(x_cbhw.as_tensor(), w4v.as_tensor(), bias.as_tensor(), k, s);
            if relu {
                theirs = theirs.relu().unwrap();
            }
            // A loss that weights every output differently.
            let weights = random(theirs.dims(), 300 + i as u64);
            let g_theirs = (&theirs * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let gx_theirs = g_theirs.get(x_cbhw.as_tensor()).unwrap();
            let gw_theirs = g_theirs.get(w4v.as_tensor()).unwrap().reshape((c_out, c * k * k)).unwrap();
            let gb_theirs = g_theirs.get(bias.as_tensor()).unwrap();
            for path in [Path::Auto, Path::Direct, Path::Gemm] {
                let ours = conv2d_on(x_cbhw.as_tensor(), w2.as_tensor(), bias.as_tensor(), k, s, relu, path)
                    .unwrap();
                assert_eq!(ours.dims(), theirs.dims(), "case {i}");
                assert!(max_diff(&ours, &theirs) < 1e-4, "forward, case {i} {path:?}");
                let g_ours = (&ours * &weights).unwrap().sum_all().unwrap().backward().unwrap();
                let gx_ours = g_ours.get(x_cbhw.as_tensor()).unwrap();
                assert!(max_diff(gx_ours, gx_theirs) < 1e-4, "input gradient, case {i} {path:?}");
                let gw_ours = g_ours.get(w2.as_tensor()).unwrap();
                assert!(max_diff(gw_ours, &gw_theirs) < 1e-3, "weight gradient, case {i} {path:?}");
                let gb_ours = g_ours.get(bias.as_tensor()).unwrap();
                assert!(max_diff(gb_ours, gb_theirs) < 1e-3, "bias gradient, case {i} {path:?}");
            }
        }
    }

    /// Both forward kernels against candle, on shapes that cut into partial tiles (output
    /// widths around multiples of 16 and 48, output channels not multiples of 8, more
    /// rows than one task), with and without the ReLU.
    #[test]
    fn both_forward_kernels_match_candle() {
        use crate::model::conv::Path;
        let cases = [
            (3, 2, 19, 1, 5, 3, 1),
            (2, 1, 9, 15, 8, 3, 1),
            (4, 2, 17, 33, 13, 3, 2),
            (5, 1, 12, 97, 17, 3, 1),
            (3, 3, 21, 50, 9, 3, 2),
            (7, 2, 10, 49, 16, 1, 1),
            (2, 1, 5, 32, 3, 3, 2),
        ];
        for (i, &(c, b, h, w, c_out, k, s)) in cases.iter().enumerate() {
            let x = random(&[c, b, h, w], 10 + i as u64);
            let w4 = random(&[c_out, c, k, k], 110 + i as u64);
            let w2 = w4.reshape((c_out, c * k * k)).unwrap();
            let bias = random(&[c_out], 210 + i as u64);
            let theirs = candle_conv(&x, &w4, &bias, k, s);
            for relu in [false, true] {
                let theirs = if relu { theirs.relu().unwrap() } else { theirs.clone() };
                for path in [Path::Auto, Path::Direct, Path::Gemm] {
                    let ours = conv2d_on(&x, &w2, &bias, k, s, relu, path).unwrap();
                    assert_eq!(ours.dims(), theirs.dims(), "case {i} {path:?}");
                    assert!(max_diff(&ours, &theirs) < 1e-4, "case {i} {path:?} relu {relu}");
                }
            }
        }
    }

    /// The network's inputs are plain tensors: their gradient is skipped, the weights' is
    /// the same as with a variable input.
    #[test]
    fn a_plain_input_gets_no_gradient_and_the_weights_the_same_one() {
        let x = random(&[3, 2, 9, 8], 1);
        let xv = Var::from_tensor(&x).unwrap();
        let w = Var::from_tensor(&random(&[4, 27], 2)).unwrap();
        let bias = Var::from_tensor(&random(&[4], 3)).unwrap();
        let loss = |x: &Tensor| {
            conv2d(x, w.as_tensor(), bias.as_tensor(), 3, 2, true)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
        };
        let (plain, var) = (loss(&x), loss(xv.as_tensor()));
        assert!(plain.get(&x).is_none());
        assert!(var.get(xv.as_tensor()).is_some());
        assert_eq!(max_diff(plain.get(w.as_tensor()).unwrap(), var.get(w.as_tensor()).unwrap()), 0.0);
        assert_eq!(max_diff(plain.get(bias.as_tensor()).unwrap(), var.get(bias.as_tensor()).unwrap()), 0.0);
    }

    #[test]
    fn merge_is_relu_of_the_upsampled_sum_forward_and_backward() {
        let a = Var::from_tensor(&random(&[2, 1, 8, 12], 1)).unwrap();
        let b = Var::from_tensor(&random(&[2, 1, 4, 6], 2)).unwrap();
        let c = Var::from_tensor(&random(&[2, 1, 2, 3], 3)).unwrap();
        let ours = merge(a.as_tensor(), b.as_tensor(), c.as_tensor()).unwrap();
        let theirs = (a.as_tensor()
            + b.as_tensor().upsample_nearest2d(8, 12).unwrap()
            + c.as_tensor().upsample_nearest2d(8, 12).unwrap())
        .unwrap()
        .relu()
        .unwrap();
        assert!(max_diff(&ours, &theirs) < 1e-6);
        let weights = random(ours.dims(), 4);
        let g1 = (&ours * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&theirs * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&a, &b, &c] {
            assert!(max_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-5);
        }
    }

    /// The fused last-layer and merge backward against candle's products and
    /// [`merge_grads`], on a hidden layer with clipped (zero) values, with and without the
    /// merge's part.
    #[test]
    fn last_layer_and_merge_grads_are_the_products_and_merge_grads() {
        let (c, rows, b, h, w) = (5, 3, 2, 8, 20);
        let hidden = random(&[c, b, h, w], 1).relu().unwrap();
        let gv = random(&[rows, b, h, w], 2);
        let awt = random(&[c, rows], 3);
        let n = b * h * w;
        let (gvh, merged) = last_layer_and_merge_grads(&hidden, &gv, Some(&awt)).unwrap();
        let flat = |t: &Tensor, r: usize| t.reshape((r, n)).unwrap();
        let expected = flat(&gv, rows).matmul(&flat(&hidden, c).t().unwrap()).unwrap();
        assert!(max_diff(&gvh, &expected) < 1e-4);
        let grad_hidden = awt.matmul(&flat(&gv, rows)).unwrap().reshape((c, b, h, w)).unwrap();
        let (e0, e1, e2) = merge_grads(&hidden, &grad_hidden).unwrap();
        let (g0, g1, g2) = merged.unwrap();
        for (ours, theirs) in [(&g0, &e0), (&g1, &e1), (&g2, &e2)] {
            assert_eq!(ours.dims(), theirs.dims());
            assert!(max_diff(ours, theirs) < 1e-5);
        }
        let (alone, none) = last_layer_and_merge_grads(&hidden, &gv, None).unwrap();
        assert!(none.is_none());
        assert_eq!(max_diff(&alone, &gvh), 0.0, "the same bits without the merge's part");
        assert!(last_layer_and_merge_grads(&hidden, &gv, Some(&random(&[c, rows + 1], 4))).is_err());
    }

    /// Odd and even sizes: the cut-off last row and column get no gradient.
    #[test]
    fn add_up2_is_the_sum_with_the_upsampled_coarse_stage_forward_and_backward() {
        for (i, &(h, w)) in [(4usize, 6usize), (5, 7), (20, 35), (1, 1)].iter().enumerate() {
            let (hb, wb) = (h.div_ceil(2), w.div_ceil(2));
            let a = Var::from_tensor(&random(&[3, 2, h, w], 10 + i as u64)).unwrap();
            let b = Var::from_tensor(&random(&[3, 2, hb, wb], 20 + i as u64)).unwrap();
            let ours = add_up2(a.as_tensor(), b.as_tensor()).unwrap();
            let up = b.as_tensor().upsample_nearest2d(2 * hb, 2 * wb).unwrap();
            let theirs = (a.as_tensor() + up.narrow(2, 0, h).unwrap().narrow(3, 0, w).unwrap()).unwrap();
            assert!(max_diff(&ours, &theirs) < 1e-6, "{h} x {w}");
            let weights = random(ours.dims(), 30 + i as u64);
            let g1 = (&ours * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (&theirs * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&a, &b] {
                assert!(max_diff(g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap()) < 1e-5);
            }
        }
        let a = random(&[3, 2, 5, 7], 1);
        assert!(add_up2(&a, &random(&[3, 2, 2, 4], 2)).is_err(), "1/2 rounded down is refused");
    }

    #[test]
    fn f16_rounding_is_conv2d_through_candles_f16_round_trip() {
        let x = (random(&[3, 2, 70, 130], 5) * 1000.0).unwrap();
        let (w, b) = (random(&[5, 3], 6), random(&[5], 7));
        let op = crate::model::conv::Conv {
            kernel: 1,
            stride: 1,
            relu: false,
            path: crate::model::conv::Path::Auto,
            round_f16: true,
        };
        let ours = conv2d_with(&x, &w, &b, op).unwrap();
        let theirs = conv2d(&x, &w, &b, 1, 1, false)
            .unwrap()
            .to_dtype(candle_core::DType::F16)
            .unwrap()
            .to_dtype(candle_core::DType::F32)
            .unwrap();
        let (a, b): (Vec<f32>, Vec<f32>) = (
            ours.flatten_all().unwrap().to_vec1().unwrap(),
            theirs.flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert_eq!(a, b);
    }
}
