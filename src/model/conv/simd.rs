//! The vector instructions the hand-written kernels use (`conv::direct`, `conv::header`),
//! one implementation per instruction set. Every method is always inlined, so that a kernel
//! generic over [`Simd`] compiles, inside a `#[target_feature]` entry point, to the
//! intrinsics themselves.

use std::arch::x86_64::*;

/// The vector operations the kernels use, on one instruction set.
pub(super) trait Simd {
    /// Floats per vector.
    const LANES: usize;
    type V: Copy;
    unsafe fn zero() -> Self::V;
    unsafe fn splat(x: f32) -> Self::V;
    unsafe fn load(p: *const f32) -> Self::V;
    unsafe fn store(p: *mut f32, v: Self::V);
    /// Writes the first `n` (less than `LANES`) lanes of `v` at `p`, and nothing after.
    unsafe fn store_first(p: *mut f32, v: Self::V, n: usize);
    /// `a * b + c`.
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
    /// The sum of the lanes, in a fixed order.
    unsafe fn sum(v: Self::V) -> f32;
}

pub(super) struct Avx512;

impl Simd for Avx512 {
    const LANES: usize = 16;
    type V = __m512;
    #[inline(always)]
    unsafe fn zero() -> __m512 {
        _mm512_setzero_ps()
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m512 {
        _mm512_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m512) {
        _mm512_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn store_first(p: *mut f32, v: __m512, n: usize) {
        _mm512_mask_storeu_ps(p, ((1u32 << n) - 1) as __mmask16, v)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        _mm512_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sum(v: __m512) -> f32 {
        _mm512_reduce_add_ps(v)
    }
}

pub(super) struct Avx2;

impl Avx2 {
    /// The mask of the first `n` lanes.
    #[inline(always)]
    unsafe fn first(n: usize) -> __m256i {
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
    }
}

impl Simd for Avx2 {
    const LANES: usize = 8;
    type V = __m256;
    #[inline(always)]
    unsafe fn zero() -> __m256 {
        _mm256_setzero_ps()
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m256 {
        _mm256_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m256) {
        _mm256_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn store_first(p: *mut f32, v: __m256, n: usize) {
        _mm256_maskstore_ps(p, Avx2::first(n), v)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn max(a: __m256, b: __m256) -> __m256 {
        _mm256_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
    }
}

/// One input row of a register tile of `NC` output channels x `V` vectors of pixels:
/// `acc[j][v] += w[j] * x[v]`, with the `V` vectors loaded at `x` and the `NC` weights at
/// `w` broadcast. The tile kernels of `conv::direct` and `conv::header` are loops of it.
#[inline(always)]
pub(super) unsafe fn tile_step<S: Simd, const NC: usize, const V: usize>(
    acc: &mut [[S::V; V]; NC],
    x: *const f32,
    w: *const f32,
) {
    let mut xs = [S::zero(); V];
    for (v, xv) in xs.iter_mut().enumerate() {
        *xv = S::load(x.add(v * S::LANES));
    }
    for (j, row) in acc.iter_mut().enumerate() {
        let wv = S::splat(*w.add(j));
        for (a, xv) in row.iter_mut().zip(&xs) {
            *a = S::fmadd(wv, *xv, *a);
        }
    }
}

/// Writes the first `channels` rows of a register tile (through a ReLU if `relu`), rows
/// `stride` floats apart, each up to `left` pixels (the last vector masked, vectors past
/// `left` not written).
#[inline(always)]
pub(super) unsafe fn store_tile<S: Simd, const NC: usize, const V: usize>(
    acc: &[[S::V; V]; NC],
    dst: *mut f32,
    stride: usize,
    channels: usize,
    relu: bool,
    left: usize,
) {
    let zero = S::zero();
    for (j, row) in acc.iter().enumerate() {
        if j >= channels {
            continue;
        }
        for (v, &a) in row.iter().enumerate() {
            let r = if relu { S::max(a, zero) } else { a };
            let out = dst.add(j * stride + v * S::LANES);
            let rest = left.saturating_sub(v * S::LANES);
            if rest >= S::LANES {
                S::store(out, r);
            } else if rest > 0 {
                S::store_first(out, r, rest);
            }
        }
    }
}
