//! The header's full-resolution layers in one pass, for inference: each input's 1x1 part
//! of the first header layer, the coarser stages' parts upsampled and added, the ReLU, and
//! the 1x1 embedding layer, on AVX-512F or AVX2 + FMA (`conv::direct`'s instruction sets
//! and tile shapes).
//!
//! Why: run one by one, these layers stream seven tensors of `hidden x B H W` floats (23
//! MB per batch of 8 at the `paper` preset) through memory: two convolutions' outputs,
//! their sum, the merge's output, the embedding's input and output. Their products are
//! thin (16-64 input channels), where `gemm` runs at a third of its rate. Here a task is
//! two output rows of one image: the coarser stages' rows, upsampled and added to the
//! bias, are where both rows' hidden layer starts; each row's input channels are copied
//! into a buffer; then a chunk of the row (one vector tile wide: 16 or 48 pixels) goes
//! through the hidden layer's tiles into a small buffer that stays in the L1 cache, and
//! through E's tiles into a third; that chunk of E is rounded to f16 there, copied out,
//! and multiplied with the attribute embeddings for V (the tagger's values), so that E
//! is not read back from memory for them. Only the inputs, E and V touch memory.
//!
//! Training runs the same pass with its hidden layer kept ([`Header::keep_hidden`]: the
//! backward pass needs it) and A W and A b as the embedding layer, so that its second
//! output is V itself (`model::backprop`: training never forms E). It has no backward
//! pass of its own; the model's unit tests compare it with the layers run one by one.

use super::direct::Isa;

/// One input's part: its full-resolution features `(channels, B, H, W)` and the weights
/// `(hidden, channels)` of its 1x1 part of the header's first layer.
pub(crate) struct Part<'a> {
    pub x: &'a [f32],
    pub channels: usize,
    pub weight: &'a [f32],
}

/// The header at an output grid of `b x h x w` pixels (`h` and `w` multiples of 4).
pub(crate) struct Header<'a> {
    pub parts: &'a [Part<'a>],
    /// The first layer's bias (`hidden`): the sum of the parts' biases.
    pub bias: &'a [f32],
    /// The coarser stages' summed parts of the first layer: `(hidden, B, H/2, W/2)`, and
    /// `(hidden, B, H/4, W/4)` with every stage past the third added in.
    pub coarse: [&'a [f32]; 2],
    /// The embedding layer: weights `(de, hidden)` and bias `(de)`.
    pub embedding: &'a [f32],
    pub embedding_bias: &'a [f32],
    /// The attribute embeddings A `(attributes, de)` whose V = E . a is wanted with E (none:
    /// E only).
    pub attributes: &'a [f32],
    pub b: usize,
    pub h: usize,
    pub w: usize,
    pub hidden: usize,
    pub de: usize,
    /// Also return the hidden layer `(hidden, B, H, W)` (after its ReLU), for training.
    pub keep_hidden: bool,
}

/// What [`forward`] returns.
pub(crate) struct Outputs {
    /// The embedding layer's output `(de, B, H, W)`: E (or, for training, V).
    pub e: Vec<f32>,
    /// V = E . a `(attributes, B, H, W)` for [`Header::attributes`] (empty without them).
    pub v: Vec<f32>,
    /// The hidden layer `(hidden, B, H, W)` where [`Header::keep_hidden`] (else empty).
    pub hidden: Vec<f32>,
}

impl Header<'_> {
    /// Whether the slices have the sizes the dimensions say.
    pub(crate) fn is_consistent(&self) -> bool {
        let n = self.b * self.h * self.w;
        self.h.is_multiple_of(4)
            && self.w.is_multiple_of(4)
            && self
                .parts
                .iter()
                .all(|p| p.x.len() == p.channels * n && p.weight.len() == self.hidden * p.channels)
            && self.bias.len() == self.hidden
            && self.coarse[0].len() == self.hidden * n / 4
            && self.coarse[1].len() == self.hidden * n / 16
            && self.embedding.len() == self.de * self.hidden
            && self.embedding_bias.len() == self.de
            && self.attributes.len().is_multiple_of(self.de.max(1))
    }

    /// Rows of A.
    fn num_attributes(&self) -> usize {
        self.attributes.len() / self.de.max(1)
    }
}

/// Whether this CPU runs the fused header ([`forward`] returns `Some`).
pub(crate) fn available() -> bool {
    Isa::detect().is_some()
}

/// E `(de, B, H, W)`, rounded to the nearest f16 when `round_f16` is set, V = E . a
/// `(attributes, B, H, W)` of that E for every row of [`Header::attributes`], and the
/// hidden layer if kept; `None` where the CPU has neither instruction set.
pub(crate) fn forward(hd: &Header, round_f16: bool) -> Option<Outputs> {
    forward_on(Isa::detect()?, hd, round_f16)
}

/// [`forward`] on a given instruction set (the caller checked the CPU has it).
pub(crate) fn forward_on(isa: Isa, hd: &Header, round_f16: bool) -> Option<Outputs> {
    assert!(hd.is_consistent(), "header: the slices do not match the dimensions");
    #[cfg(target_arch = "x86_64")]
    return Some(x86::forward(isa, hd, round_f16));
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (isa, hd, round_f16);
        None
    }
}

/// Weights `(rows, k)` (`at(row, col)`) packed as `[tile][col][nc]`, zero past `rows`.
fn pack(rows: usize, k: usize, nc: usize, at: impl Fn(usize, usize) -> f32) -> Vec<f32> {
    let tiles = rows.div_ceil(nc);
    let mut out = vec![0f32; tiles * k * nc];
    for r in 0..rows {
        for c in 0..k {
            out[((r / nc) * k + c) * nc + r % nc] = at(r, c);
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use half::slice::HalfFloatSliceExt;
    use rayon::prelude::*;

    use super::{pack, Header, Isa, Outputs};
    use crate::model::conv::geometry::SyncPtr;
    use crate::model::conv::simd::{store_tile, tile_step, Avx2, Avx512, Simd};

    pub(super) fn forward(isa: Isa, hd: &Header, round_f16: bool) -> Outputs {
        let (nc, nv, lanes) = (isa.channels(), isa.vectors(), isa.lanes());
        let chunk = nv * lanes;
        let (b, h, w, hidden, de) = (hd.b, hd.h, hd.w, hd.hidden, hd.de);
        let n = b * h * w;
        let k0: usize = hd.parts.iter().map(|p| p.channels).sum();
        // The parts' weights side by side, in the order their channels are copied below.
        let w0 = pack(hidden, k0, nc, |r, c| {
            let mut c = c;
            for p in hd.parts {
                if c < p.channels {
                    return p.weight[r * p.channels + c];
                }
                c -= p.channels;
            }
            unreachable!("column inside the parts")
        });
        let we = pack(de, hidden, nc, |r, c| hd.embedding[r * hidden + c]);
        let mut be = hd.embedding_bias.to_vec();
        let de_rows = de.div_ceil(nc) * nc;
        be.resize(de_rows, 0.0);
        let na = hd.num_attributes();
        let wa = pack(na, de, nc, |r, c| hd.attributes[r * de + c]);
        let zeros = vec![0f32; nc];
        let hidden_rows = hidden.div_ceil(nc) * nc;
        let (c1, c2) = (hd.coarse[0], hd.coarse[1]);
        let (h2, w2, h4, w4) = (h / 2, w / 2, h / 4, w / 4);

        let mut e: Vec<f32> = Vec::with_capacity(de * n);
        let ep = SyncPtr(e.as_mut_ptr());
        let mut v: Vec<f32> = Vec::with_capacity(na * n);
        let vp = SyncPtr(v.as_mut_ptr());
        let kept = if hd.keep_hidden { hidden * n } else { 0 };
        let mut hid: Vec<f32> = Vec::with_capacity(kept);
        let hp = SyncPtr(hid.as_mut_ptr());
        // Rows in the task buffers: whole chunks, zero past the row's end.
        let wpad = w.div_ceil(chunk) * chunk;
        // One task per two output rows of one image: they share the coarser stages' rows.
        (0..b * h / 2).into_par_iter().for_each_init(
            || {
                let xs = vec![0f32; k0 * wpad];
                let start = vec![0f32; hidden_rows * wpad];
                let (hb, eb) = (vec![0f32; hidden_rows * chunk], vec![0f32; de_rows * chunk]);
                (xs, start, hb, eb, vec![half::f16::ZERO; de_rows * chunk])
            },
            |(xs, start, hb, eb, half), pair| {
                let (img, y0) = (pair / (h / 2), 2 * (pair % (h / 2)));
                // The hidden layer starts from the bias and the coarser stages, upsampled.
                for c in 0..hidden {
                    let l1 = &c1[((c * b + img) * h2 + y0 / 2) * w2..][..w2];
                    let l2 = &c2[((c * b + img) * h4 + y0 / 4) * w4..][..w4];
                    let d = &mut start[c * wpad..][..w];
                    for (x2, (v, u)) in d.chunks_exact_mut(2).zip(l1).enumerate() {
                        let s = hd.bias[c] + u + l2[x2 / 2];
                        v[0] = s;
                        v[1] = s;
                    }
                }
                for y in y0..y0 + 2 {
                    let row = img * h + y;
                    // The row's input channels.
                    let mut r = 0;
                    for p in hd.parts {
                        for ci in 0..p.channels {
                            xs[r * wpad..][..w].copy_from_slice(&p.x[ci * n + row * w..][..w]);
                            r += 1;
                        }
                    }
                    for ox in (0..w).step_by(chunk) {
                        // SAFETY: the CPU has `isa` (`Isa::detect`, or the caller's check).
                        // Every tile reads `k` rows of `chunk` floats of `xs`, `hb` or `eb`,
                        // its packed weights (`k nc` floats) and its biases or starting rows
                        // in `start`; it writes its own rows of `hb` or `eb`, or its own rows
                        // of V at this row's pixels `ox..` (up to the row's end): no two
                        // tasks write one element.
                        unsafe {
                            for t in 0..hidden_rows / nc {
                                let args = (
                                    start.as_ptr().add(t * nc * wpad + ox),
                                    wpad,
                                    xs.as_ptr().add(ox),
                                    wpad,
                                    k0,
                                    w0.as_ptr().add(t * k0 * nc),
                                    hb.as_mut_ptr().add(t * nc * chunk),
                                    chunk,
                                    nc,
                                    true,
                                    chunk,
                                );
                                run(isa, args);
                            }
                            for t in 0..de_rows / nc {
                                let args = (
                                    be.as_ptr().add(t * nc),
                                    0,
                                    hb.as_ptr(),
                                    chunk,
                                    hidden,
                                    we.as_ptr().add(t * hidden * nc),
                                    eb.as_mut_ptr().add(t * nc * chunk),
                                    chunk,
                                    nc,
                                    false,
                                    chunk,
                                );
                                run(isa, args);
                            }
                        }
                        let valid = (w - ox).min(chunk);
                        if hd.keep_hidden {
                            for c in 0..hidden {
                                // SAFETY: this task's row, this chunk's pixels, of channel c:
                                // inside the hidden layer and written by no other task.
                                let dst = unsafe {
                                    std::slice::from_raw_parts_mut(hp.get().add(c * n + row * w + ox), valid)
                                };
                                dst.copy_from_slice(&hb[c * chunk..][..valid]);
                            }
                        }
                        // E's chunk rounded, then into E; V from the rounded values.
                        if round_f16 {
                            half.convert_from_f32_slice(eb);
                            half.convert_to_f32_slice(eb);
                        }
                        for c in 0..de {
                            // SAFETY: this task's row, this chunk's pixels, of channel c:
                            // inside E and written by no other task.
                            let dst = unsafe {
                                std::slice::from_raw_parts_mut(ep.get().add(c * n + row * w + ox), valid)
                            };
                            dst.copy_from_slice(&eb[c * chunk..][..valid]);
                        }
                        // SAFETY: as above; V's tiles read the `de` rows of `eb`.
                        unsafe {
                            for t in 0..na.div_ceil(nc) {
                                let args = (
                                    zeros.as_ptr(),
                                    0,
                                    eb.as_ptr(),
                                    chunk,
                                    de,
                                    wa.as_ptr().add(t * de * nc),
                                    vp.get().add(t * nc * n + row * w + ox),
                                    n,
                                    (na - t * nc).min(nc),
                                    false,
                                    w - ox,
                                );
                                run(isa, args);
                            }
                        }
                    }
                }
            },
        );
        // SAFETY: the tasks wrote every element: every pair of rows of every image, every
        // chunk of each row, every channel of E, every row of V and, if kept, every channel
        // of the hidden layer.
        unsafe {
            e.set_len(de * n);
            v.set_len(na * n);
            hid.set_len(kept);
        }
        Outputs { e, v, hidden: hid }
    }

    /// `(init, init stride: 0 for one value per channel, input, input stride, input rows,
    /// packed weights, output, output stride, output channels, relu, output pixels)`.
    type Args =
        (*const f32, usize, *const f32, usize, usize, *const f32, *mut f32, usize, usize, bool, usize);

    unsafe fn run(isa: Isa, args: Args) {
        match isa {
            Isa::Avx512 => tile_avx512(args),
            Isa::Avx2 => tile_avx2(args),
        }
    }

    // The tile shapes are `Isa::channels` x `Isa::vectors`.
    #[target_feature(enable = "avx512f")]
    unsafe fn tile_avx512(args: Args) {
        tile::<Avx512, 8, 3>(args)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile_avx2(args: Args) {
        tile::<Avx2, 6, 2>(args)
    }

    /// One tile of a 1x1 layer: `NC` output channels x `V` vectors of pixels, starting
    /// from the biases (init stride 0) or from rows of earlier sums, plus the weights times
    /// `k` input rows, each `V` whole vectors. The first `channels` rows are written, each
    /// up to `left` pixels (the last vector masked). Plain arguments, no early exit, as in
    /// `conv::direct`: LLVM keeps the accumulators in registers.
    #[inline(always)]
    unsafe fn tile<S: Simd, const NC: usize, const V: usize>(args: Args) {
        let (init, init_stride, mut x, x_stride, k, mut w, dst, dst_stride, channels, relu, left) = args;
        let mut acc = [[S::zero(); V]; NC];
        for (j, row) in acc.iter_mut().enumerate() {
            for (v, a) in row.iter_mut().enumerate() {
                *a = if init_stride == 0 {
                    S::splat(*init.add(j))
                } else {
                    S::load(init.add(j * init_stride + v * S::LANES))
                };
            }
        }
        for _ in 0..k {
            tile_step::<S, NC, V>(&mut acc, x, w);
            w = w.add(NC);
            x = x.add(x_stride);
        }
        store_tile::<S, NC, V>(&acc, dst, dst_stride, channels, relu, left);
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{close, values};
    use super::{forward_on, Header, Isa, Part};

    /// The header by plain loops: the hidden layer `relu(bias + sum of W x + up2(c1) +
    /// up4(c2))`, then E.
    fn reference(hd: &Header) -> (Vec<f32>, Vec<f32>) {
        let (b, h, w, hidden, de) = (hd.b, hd.h, hd.w, hd.hidden, hd.de);
        let n = b * h * w;
        let mut e = vec![0f32; de * n];
        let mut kept = vec![0f32; hidden * n];
        for img in 0..b {
            for y in 0..h {
                for x in 0..w {
                    let px = (img * h + y) * w + x;
                    let hid: Vec<f32> = (0..hidden)
                        .map(|c| {
                            let mut v = hd.bias[c]
                                + hd.coarse[0][((c * b + img) * (h / 2) + y / 2) * (w / 2) + x / 2]
                                + hd.coarse[1][((c * b + img) * (h / 4) + y / 4) * (w / 4) + x / 4];
                            for p in hd.parts {
                                for ci in 0..p.channels {
                                    v += p.weight[c * p.channels + ci] * p.x[ci * n + px];
                                }
                            }
                            v.max(0.0)
                        })
                        .collect();
                    for (c, &v) in hid.iter().enumerate() {
                        kept[c * n + px] = v;
                    }
                    for o in 0..de {
                        let row = &hd.embedding[o * hidden..][..hidden];
                        e[o * n + px] =
                            hd.embedding_bias[o] + row.iter().zip(&hid).map(|(a, b)| a * b).sum::<f32>();
                    }
                }
            }
        }
        (e, kept)
    }

    /// Each instruction set this CPU has against the plain loops, on rows that end in a
    /// partial vector, channel counts that are not whole tiles, one or two inputs. (The
    /// model's tests compare the fused header with the layers run one by one.)
    #[test]
    fn every_instruction_set_matches_the_loops() {
        let isas = Isa::all_present();
        // Never a silent pass: on a CPU without either, these kernels are not what runs,
        // and this test says so (skip it there with `--skip every_instruction_set`).
        assert!(!isas.is_empty(), "this CPU has neither AVX-512F nor AVX2 + FMA: no kernel to test");
        for (i, &(b, h, w, channels, hidden, de)) in
            [(2, 8, 36, &[5, 3][..], 6, 5), (1, 4, 100, &[7][..], 16, 8), (2, 12, 20, &[4, 9][..], 9, 12)]
                .iter()
                .enumerate()
        {
            let n = b * h * w;
            let seed = 10 * i as u32;
            let xs: Vec<Vec<f32>> =
                channels.iter().enumerate().map(|(j, &c)| values(c * n, 0.5, seed + j as u32)).collect();
            let ws: Vec<Vec<f32>> = channels
                .iter()
                .enumerate()
                .map(|(j, &c)| values(hidden * c, 1.0, seed + 3 + j as u32))
                .collect();
            let parts: Vec<Part> = channels
                .iter()
                .zip(&xs)
                .zip(&ws)
                .map(|((&c, x), w)| Part { x, channels: c, weight: w })
                .collect();
            let (bias, c1, c2) = (
                values(hidden, 1.0, seed + 6),
                values(hidden * n / 4, 1.0, seed + 7),
                values(hidden * n / 16, 1.0, seed + 8),
            );
            let (we, be) = (values(de * hidden, 1.0, seed + 9), values(de, 1.0, seed + 10));
            // Attribute rows: a partial tile, none at all, more than one tile.
            let na = [5, 0, 13][i];
            let attributes = values(na * de, 1.0, seed + 11);
            let hd = Header {
                parts: &parts,
                bias: &bias,
                coarse: [&c1, &c2],
                embedding: &we,
                embedding_bias: &be,
                attributes: &attributes,
                b,
                h,
                w,
                hidden,
                de,
                // Training's pass keeps it; the tagger's does not.
                keep_hidden: i != 1,
            };
            let (expected, expected_hidden) = reference(&hd);
            let v_of = |e: &[f32]| -> Vec<f32> {
                (0..na * n)
                    .map(|i| (0..de).map(|d| attributes[(i / n) * de + d] * e[d * n + i % n]).sum())
                    .collect()
            };
            for &isa in &isas {
                let what = format!("{isa:?} on {b}x{h}x{w}, inputs {channels:?}, hidden {hidden}, De {de}");
                let out = forward_on(isa, &hd, false).unwrap();
                close(&out.e, &expected, &what);
                close(&out.v, &v_of(&expected), &format!("{what}: V"));
                if hd.keep_hidden {
                    close(&out.hidden, &expected_hidden, &format!("{what}: hidden layer"));
                } else {
                    assert!(out.hidden.is_empty(), "{what}: hidden layer not asked for");
                }
                let rounded: Vec<f32> = expected.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
                let super::Outputs { e: got, v, .. } = forward_on(isa, &hd, true).unwrap();
                // V is the product with the rounded E the kernel returns.
                close(&v, &v_of(&got), &format!("{what}: V of the rounded E"));
                for (j, (g, r)) in got.iter().zip(&rounded).enumerate() {
                    assert!(
                        (g - r).abs() <= 1e-3 * r.abs() + 1e-6,
                        "{what}, rounded: element {j}: {g} against {r}"
                    );
                    assert_eq!(half::f16::from_f32(*g).to_f32(), *g, "{what}: element {j} is not an f16");
                }
            }
        }
    }
}
