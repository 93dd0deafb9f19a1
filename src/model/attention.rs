//! Fused multi-head attention for inference on the CPU: from the QKV projection's output
//! [B, L, 3, H, d] straight to the context [B, L, H·d], a few frames per parallel task and each
//! frame's heads in turn, with each head's queries, keys, values and scores in a scratch buffer that stays in
//! cache: no per-head tensors, no score tensor, no separate scale or softmax pass. The query must already be
//! scaled by 1/√d (the inference layers fold it into the weights). The context is written in
//! the next matmul's input type (f32 or bf16). AVX-512 or AVX2+FMA code is chosen at run time;
//! head sizes that are not a multiple of [`LB`] take a plain loop.
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use super::kernels::{isa, max16, sum16_of, Elem, Isa};
use super::parallel::for_each_chunk_mut;

/// Fused attention over `qkv` [B, L, 3·H·d] (q, k, v, each head-major) → [B, L, H·d].
pub fn fused_attention(qkv: &Tensor, heads: usize) -> Result<Tensor> {
    qkv.apply_op1_no_bwd(&FusedAttention { heads })
}

struct FusedAttention {
    heads: usize,
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// ln 2 in two parts (the high part exact in few bits), for the range reduction.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Below this the result (< 2e-35) is flushed to 0: no subnormal products downstream.
const EXP_FLUSH_BELOW: f32 = -80.0;
/// Inputs are clamped here first, so that 2^n stays a normal number.
const EXP_CLAMP: f32 = -87.0;
/// 127 + 2^23: added to the integer n, it leaves n + 127 in the low mantissa bits.
const POW2_BIAS: f32 = 127.0 + 8_388_608.0;

/// e^x for x ≤ 0 (scores minus their maximum), to about 2 ulp: 2^n · p(r) with a degree-6
/// polynomial on |r| ≤ ln2/2; plain arithmetic, so the loops around it vectorise.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    let tiny = x < EXP_FLUSH_BELOW;
    let x = x.max(EXP_CLAMP);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // 2^n without a float → int conversion (Rust's saturating `as i32` kept the loop scalar):
    // n + 127 + 2^23 (exact: n is an integer in [-126, 0]) holds n + 127 in its low mantissa
    // bits, which the shift moves into the exponent field.
    let y = p * f32::from_bits((n + POW2_BIAS).to_bits() << 23);
    if tiny {
        0.0
    } else {
        y
    }
}

/// `a·b + c`, fused (one rounding, one instruction) where the caller's code has FMA units
/// (`F`); without them `mul_add` would be a library call, so the two operations stay apart.
#[inline(always)]
fn fmadd<const F: bool>(a: f32, b: f32, c: f32) -> f32 {
    if F {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Rows of queries per register block.
const QB: usize = 4;
/// Lanes per register block (two AVX-512 vectors of f32: 2·QB independent accumulators).
pub const LB: usize = 32;

/// Scratch sizes for L tokens of d dimensions: (queries padded, keys padded, values total).
fn padded(l: usize, d: usize) -> (usize, usize, usize) {
    let lq = l.div_ceil(QB) * QB;
    let lk = l.div_ceil(LB) * LB;
    (lq, lk, lq * d + d * lk + l * d + lq * lk)
}

/// `$avx512` (a call of an AVX-512 function) where `$a512` is set, `$plain` otherwise (and
/// always off x86-64).
macro_rules! avx512_or {
    ($a512:expr, $avx512:expr, $plain:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if $a512 {
                // SAFETY: A512 is set only by `frame_avx512`, which runs where AVX-512F was
                // detected.
                unsafe { $avx512 }
            } else {
                $plain
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $plain
        }
    }};
}

/// One frame × head: `src` the frame's [L, 3, H, d] block, `dst` its [L, H, d] block.
/// Register-blocked: QB queries × LB keys of scores, and QB queries × LB dimensions of context,
/// stay in registers across their inner loops. `d` must be a multiple of LB. `scratch` must
/// have been zeroed when made (its padding is only ever read).
#[inline(always)]
fn head_body<T: Elem, const F: bool, const A512: bool>(
    src: &[f32],
    dst: &mut [T],
    scratch: &mut [f32],
    at: Head,
) {
    let Head {
        l,
        lq,
        lk,
        heads,
        d,
        h,
    } = at;
    let row = 3 * heads * d;
    let (q, rest) = scratch.split_at_mut(lq * d);
    let (kt, rest) = rest.split_at_mut(d * lk);
    let (v, rest) = rest.split_at_mut(l * d);
    let p = &mut rest[..lq * lk];
    // Queries [Lq, d], keys transposed [d, Lk], values [L, d]. The padding rows of the
    // queries and columns of the keys are never written: they hold the zeros the scratch
    // buffer was made with, for every head and frame of the same shape.
    for j in 0..l {
        let base = j * row + h * d;
        q[j * d..(j + 1) * d].copy_from_slice(&src[base..base + d]);
        v[j * d..(j + 1) * d].copy_from_slice(&src[base + 2 * heads * d..][..d]);
    }
    let keys = Keys {
        l,
        lk,
        row,
        offset: heads * d + h * d,
        d,
    };
    avx512_or!(
        A512,
        transpose_keys_avx512(src, kt, keys),
        transpose_keys(src, kt, keys)
    );
    avx512_or!(
        A512,
        scores_avx512(q, kt, p, lq, lk, d),
        scores_plain::<F>(q, kt, p, lq, lk, d)
    );
    // Softmax over the L real keys of each real row (padding columns get probability 0; the
    // padding rows' context is never stored).
    avx512_or!(A512, softmax_rows_avx512(p, l, lk), softmax_rows(p, l, lk));
    avx512_or!(
        A512,
        context_avx512(p, v, dst, at),
        context_plain::<T, F>(p, v, dst, at)
    );
}

/// One head of a frame: L tokens (Lq, Lk padded), head `h` of `heads` of size d.
#[derive(Clone, Copy)]
struct Head {
    l: usize,
    lq: usize,
    lk: usize,
    heads: usize,
    d: usize,
    h: usize,
}

impl Head {
    fn new((l, heads, d): Shape3, h: usize) -> Self {
        let (lq, lk, _) = padded(l, d);
        Head {
            l,
            lq,
            lk,
            heads,
            d,
            h,
        }
    }
}

/// Softmax of the first `l` rows of `p` [·, Lk] over their first `l` columns; the other
/// columns become 0.
#[inline(always)]
fn softmax_rows(p: &mut [f32], l: usize, lk: usize) {
    for prow in p.chunks_exact_mut(lk).take(l) {
        let (real, pad) = prow.split_at_mut(l);
        let max = max16(real);
        for s in real.iter_mut() {
            *s = exp_nonpositive(*s - max);
        }
        let inv = 1.0 / sum16_of(real, |v| v);
        real.iter_mut().for_each(|s| *s *= inv);
        pad.iter_mut().for_each(|s| *s = 0.0);
    }
}

/// The lanes of 16-lane vector `v` of a row whose first `l` values are real.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn real_lanes(l: usize, v: usize) -> u16 {
    match l.saturating_sub(16 * v) {
        0 => 0,
        n if n >= 16 => u16::MAX,
        n => (1u16 << n) - 1,
    }
}

/// [`exp_nonpositive`] on 16 lanes (the same polynomial, with fused multiply-adds).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp_nonpositive_avx512(
    x: std::arch::x86_64::__m512,
) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let tiny = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_set1_ps(EXP_FLUSH_BELOW));
    let x = _mm512_max_ps(x, _mm512_set1_ps(EXP_CLAMP));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(_mm512_fmadd_ps(
        x,
        _mm512_set1_ps(LOG2E),
        _mm512_set1_ps(0.5),
    ));
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
    let mut p = _mm512_set1_ps(1.0 / 720.0);
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    let pow2 = _mm512_slli_epi32::<23>(_mm512_castps_si512(_mm512_add_ps(
        n,
        _mm512_set1_ps(POW2_BIAS),
    )));
    _mm512_maskz_mul_ps(!tiny, p, _mm512_castsi512_ps(pow2))
}

/// [`softmax_rows`] on whole 16-lane vectors of each row (`lk` a multiple of 16), the
/// padding lanes masked.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn softmax_rows_avx512(p: &mut [f32], l: usize, lk: usize) {
    use std::arch::x86_64::*;
    assert!(lk.is_multiple_of(16) && l <= lk && p.len() >= l * lk);
    let vecs = lk / 16;
    for r in 0..l {
        let row = p.as_mut_ptr().add(r * lk);
        let mut m = _mm512_set1_ps(f32::NEG_INFINITY);
        for v in 0..vecs {
            m = _mm512_mask_max_ps(m, real_lanes(l, v), m, _mm512_loadu_ps(row.add(16 * v)));
        }
        let max = _mm512_set1_ps(_mm512_reduce_max_ps(m));
        let mut sum = _mm512_setzero_ps();
        for v in 0..vecs {
            let x = _mm512_sub_ps(_mm512_loadu_ps(row.add(16 * v)), max);
            let e = _mm512_maskz_mov_ps(real_lanes(l, v), exp_nonpositive_avx512(x));
            sum = _mm512_add_ps(sum, e);
            _mm512_storeu_ps(row.add(16 * v), e);
        }
        let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
        for v in 0..vecs {
            let o = row.add(16 * v);
            _mm512_storeu_ps(o, _mm512_mul_ps(_mm512_loadu_ps(o), inv));
        }
    }
}

/// Where one head's keys are in a frame's [L, 3, H, d] block: key j's d values start at
/// `j · row + offset`; transposed into [d, Lk].
#[derive(Clone, Copy)]
struct Keys {
    l: usize,
    lk: usize,
    row: usize,
    offset: usize,
    d: usize,
}

/// The keys transposed into `kt` [d, Lk] (columns ≥ L untouched), column by column: strided
/// loads, contiguous stores.
#[inline(always)]
fn transpose_keys(src: &[f32], kt: &mut [f32], at: Keys) {
    let Keys {
        l,
        lk,
        row,
        offset,
        d,
    } = at;
    for (c, col) in kt.chunks_exact_mut(lk).take(d).enumerate() {
        for (x, k) in col[..l]
            .iter_mut()
            .zip(src[offset + c..].iter().step_by(row))
        {
            *x = *k;
        }
    }
}

/// [`transpose_keys`] with AVX-512 gathers: 16 keys' value c per instruction.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_keys_avx512(src: &[f32], kt: &mut [f32], at: Keys) {
    use std::arch::x86_64::*;
    let Keys {
        l,
        lk,
        row,
        offset,
        d,
    } = at;
    assert!(l > 0 && (l - 1) * row + offset + d <= src.len() && lk >= l && kt.len() >= d * lk);
    assert!(16 * row <= i32::MAX as usize);
    let lanes: [i32; 16] = std::array::from_fn(|i| (i * row) as i32);
    let index = _mm512_loadu_si512(lanes.as_ptr() as *const _);
    for j0 in (0..l).step_by(16) {
        let mask = real_lanes(l, j0 / 16);
        let keys = src.as_ptr().add(j0 * row + offset);
        for c in 0..d {
            let x =
                _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, index, keys.add(c) as _);
            _mm512_mask_storeu_ps(kt.as_mut_ptr().add(c * lk + j0), mask, x);
        }
    }
}

/// Scores `p` [Lq, Lk] = `q` [Lq, d] · `kt` [d, Lk], QB × LB blocks in registers.
#[inline(always)]
fn scores_plain<const F: bool>(
    q: &[f32],
    kt: &[f32],
    p: &mut [f32],
    lq: usize,
    lk: usize,
    d: usize,
) {
    for i0 in (0..lq).step_by(QB) {
        let qb = &q[i0 * d..(i0 + QB) * d];
        for j0 in (0..lk).step_by(LB) {
            let mut acc = [[0f32; LB]; QB];
            for (c, kcol) in kt.chunks_exact(lk).enumerate() {
                let kr = &kcol[j0..j0 + LB];
                for (r, a) in acc.iter_mut().enumerate() {
                    let qv = qb[r * d + c];
                    for (x, &k) in a.iter_mut().zip(kr) {
                        *x = fmadd::<F>(qv, k, *x);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                p[(i0 + r) * lk + j0..][..LB].copy_from_slice(a);
            }
        }
    }
}

/// Context rows of `dst` (head `h`) = `p` [Lq, Lk] · `v` [L, d], QB × LB blocks in registers.
#[inline(always)]
fn context_plain<T: Elem, const F: bool>(p: &[f32], v: &[f32], dst: &mut [T], at: Head) {
    let Head {
        l,
        lq,
        lk,
        heads,
        d,
        h,
    } = at;
    for i0 in (0..lq).step_by(QB) {
        for c0 in (0..d).step_by(LB) {
            let mut acc = [[0f32; LB]; QB];
            let pb = &p[i0 * lk..(i0 + QB) * lk];
            for (j, vrow) in v.chunks_exact(d).enumerate() {
                let vr = &vrow[c0..c0 + LB];
                for (r, a) in acc.iter_mut().enumerate() {
                    let pv = pb[r * lk + j];
                    for (x, &w) in a.iter_mut().zip(vr) {
                        *x = fmadd::<F>(pv, w, *x);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let i = i0 + r;
                if i < l {
                    let o = &mut dst[i * heads * d + h * d + c0..][..LB];
                    for (o, &x) in o.iter_mut().zip(a) {
                        *o = T::from_f32(x);
                    }
                }
            }
        }
    }
}

/// [`scores_plain`] in AVX-512 registers: 4 queries × 32 keys in 8 accumulators.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn scores_avx512(q: &[f32], kt: &[f32], p: &mut [f32], lq: usize, lk: usize, d: usize) {
    use std::arch::x86_64::*;
    assert!(q.len() >= lq * d && kt.len() >= d * lk && p.len() >= lq * lk);
    let (q, kt, p) = (q.as_ptr(), kt.as_ptr(), p.as_mut_ptr());
    for i0 in (0..lq).step_by(QB) {
        for j0 in (0..lk).step_by(LB) {
            let mut a = [_mm512_setzero_ps(); 2 * QB];
            for c in 0..d {
                let k0 = _mm512_loadu_ps(kt.add(c * lk + j0));
                let k1 = _mm512_loadu_ps(kt.add(c * lk + j0 + 16));
                for r in 0..QB {
                    let qv = _mm512_set1_ps(*q.add((i0 + r) * d + c));
                    a[2 * r] = _mm512_fmadd_ps(qv, k0, a[2 * r]);
                    a[2 * r + 1] = _mm512_fmadd_ps(qv, k1, a[2 * r + 1]);
                }
            }
            for r in 0..QB {
                let o = p.add((i0 + r) * lk + j0);
                _mm512_storeu_ps(o, a[2 * r]);
                _mm512_storeu_ps(o.add(16), a[2 * r + 1]);
            }
        }
    }
}

/// [`context_plain`] in AVX-512 registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn context_avx512<T: Elem>(p: &[f32], v: &[f32], dst: &mut [T], at: Head) {
    let Head {
        l,
        lq,
        lk,
        heads,
        d,
        h,
    } = at;
    use std::arch::x86_64::*;
    assert!(p.len() >= lq * lk && v.len() >= l * d && dst.len() >= l * heads * d);
    let (pp, vp) = (p.as_ptr(), v.as_ptr());
    for i0 in (0..lq).step_by(QB) {
        for c0 in (0..d).step_by(LB) {
            let mut a = [_mm512_setzero_ps(); 2 * QB];
            for j in 0..l {
                let v0 = _mm512_loadu_ps(vp.add(j * d + c0));
                let v1 = _mm512_loadu_ps(vp.add(j * d + c0 + 16));
                for r in 0..QB {
                    let pv = _mm512_set1_ps(*pp.add((i0 + r) * lk + j));
                    a[2 * r] = _mm512_fmadd_ps(pv, v0, a[2 * r]);
                    a[2 * r + 1] = _mm512_fmadd_ps(pv, v1, a[2 * r + 1]);
                }
            }
            for r in 0..QB {
                let i = i0 + r;
                if i < l {
                    let o = dst[i * heads * d + h * d + c0..][..LB].as_mut_ptr();
                    T::store16_avx512(o, a[2 * r]);
                    T::store16_avx512(o.add(16), a[2 * r + 1]);
                }
            }
        }
    }
}

/// One frame × head for any head size: scores, softmax and context row by row.
fn head_plain<T: Elem, const F: bool>(
    src: &[f32],
    dst: &mut [T],
    scores: &mut [f32],
    shape: Shape3,
    h: usize,
) {
    let (l, heads, d) = shape;
    let row = 3 * heads * d;
    let scores = &mut scores[..l];
    for i in 0..l {
        let q = &src[i * row + h * d..][..d];
        for (j, s) in scores.iter_mut().enumerate() {
            let k = &src[j * row + heads * d + h * d..][..d];
            *s = q
                .iter()
                .zip(k)
                .fold(0.0, |acc, (a, b)| fmadd::<F>(*a, *b, acc));
        }
        let max = max16(scores);
        for s in scores.iter_mut() {
            *s = exp_nonpositive(*s - max);
        }
        let inv = 1.0 / sum16_of(scores, |v| v);
        let o = &mut dst[i * heads * d + h * d..][..d];
        for (c, o) in o.iter_mut().enumerate() {
            let mut acc = 0f32;
            for (j, &p) in scores.iter().enumerate() {
                acc = fmadd::<F>(p, src[j * row + 2 * heads * d + h * d + c], acc);
            }
            *o = T::from_f32(acc * inv);
        }
    }
}

/// One frame: its heads in turn, through `scratch` (at least `padded(l, d).2` values, made
/// zeroed and used only for frames of this shape).
#[inline(always)]
fn frame_body<T: Elem, const F: bool, const A512: bool>(
    src: &[f32],
    dst: &mut [T],
    scratch: &mut [f32],
    shape: Shape3,
) {
    let (_, heads, d) = shape;
    for h in 0..heads {
        if d.is_multiple_of(LB) {
            head_body::<T, F, A512>(src, dst, scratch, Head::new(shape, h));
        } else {
            head_plain::<T, F>(src, dst, scratch, shape, h);
        }
    }
}

/// (tokens L, heads H, head size d).
type Shape3 = (usize, usize, usize);

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn frame_avx512<T: Elem>(src: &[f32], dst: &mut [T], scratch: &mut [f32], shape: Shape3) {
    frame_body::<T, true, true>(src, dst, scratch, shape)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn frame_avx2<T: Elem>(src: &[f32], dst: &mut [T], scratch: &mut [f32], shape: Shape3) {
    frame_body::<T, true, false>(src, dst, scratch, shape)
}

fn frame_plain<T: Elem>(src: &[f32], dst: &mut [T], scratch: &mut [f32], shape: Shape3) {
    frame_body::<T, false, false>(src, dst, scratch, shape)
}

impl CustomOp1 for FusedAttention {
    fn name(&self) -> &'static str {
        "a2r-fused-attention"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(all) = storage else {
            candle_core::bail!("fused attention: f32 only");
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("fused attention: contiguous input only");
        };
        let (b, l, three_hd) = layout.shape().dims3()?;
        let heads = self.heads;
        if heads == 0 || three_hd % (3 * heads) != 0 {
            candle_core::bail!("fused attention: {three_hd} features for {heads} heads");
        }
        let d = three_hd / (3 * heads);
        if d == 0 {
            candle_core::bail!("fused attention: head size 0");
        }
        let src = &all[start..end];
        let mut out = vec![0f32; b * l * heads * d];
        attention_into(src, &mut out, b, l, heads);
        Ok((CpuStorage::F32(out), Shape::from((b, l, heads * d))))
    }
}

/// Attention over `src` [B·L, 3·H·d] (q, k, v, each head-major; q scaled) into `dst`
/// [B·L, H·d], frames in parallel.
pub fn attention_into<T: Elem>(src: &[f32], dst: &mut [T], b: usize, l: usize, heads: usize) {
    attention_with(isa(), src, dst, b, l, heads)
}

/// [`attention_into`] with the vector code `isa` (which the CPU must have).
fn attention_with<T: Elem>(isa: Isa, src: &[f32], dst: &mut [T], b: usize, l: usize, heads: usize) {
    let three_hd = src.len() / (b * l).max(1);
    let d = three_hd / (3 * heads);
    assert_eq!(src.len(), b * l * 3 * heads * d, "attention input");
    assert_eq!(dst.len(), b * l * heads * d, "attention output");
    let shape = (l, heads, d);
    let scratch_len = padded(l, d).2.max(l);
    // A few frames per task, one scratch buffer per task.
    const FRAMES_PER_TASK: usize = 4;
    let (out_frame, in_frame) = (l * heads * d, l * three_hd);
    for_each_chunk_mut(dst, FRAMES_PER_TASK * out_frame, &|i, dst| {
        let mut scratch = vec![0f32; scratch_len];
        let src = &src[i * FRAMES_PER_TASK * in_frame..];
        for (f, dst) in dst.chunks_exact_mut(out_frame).enumerate() {
            let src = &src[f * in_frame..(f + 1) * in_frame];
            match isa {
                // SAFETY: the features were detected at run time.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => unsafe { frame_avx512(src, dst, &mut scratch, shape) },
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2 => unsafe { frame_avx2(src, dst, &mut scratch, shape) },
                _ => frame_plain(src, dst, &mut scratch, shape),
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::to_bf16;
    use candle_core::{Device, D};

    #[test]
    fn the_exponential_is_accurate() {
        for i in 0..2000 {
            let x = -(i as f32) * 0.05;
            let (ours, exact) = (exp_nonpositive(x), x.exp());
            assert!(
                (ours - exact).abs() <= 4e-7 * exact + 2e-35,
                "{x}: {ours} vs {exact}"
            );
        }
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
    }

    /// The 16-lane exponential against the exact one, on the same grid.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_exponential_is_accurate() {
        use std::arch::x86_64::*;
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let xs: Vec<f32> = (0..2000)
            .map(|i| -(i as f32) * 0.05)
            .chain([f32::NEG_INFINITY; 16])
            .collect();
        for chunk in xs.chunks(16) {
            let mut lanes = [0f32; 16];
            lanes[..chunk.len()].copy_from_slice(chunk);
            let mut out = [0f32; 16];
            // SAFETY: AVX-512F was detected above.
            unsafe {
                let y = exp_nonpositive_avx512(_mm512_loadu_ps(lanes.as_ptr()));
                _mm512_storeu_ps(out.as_mut_ptr(), y);
            }
            for (&x, &ours) in lanes.iter().zip(&out) {
                let exact = x.exp();
                assert!(
                    (ours - exact).abs() <= 4e-7 * exact + 2e-35,
                    "{x}: {ours} vs {exact}"
                );
            }
        }
    }

    fn matches_unfused(d: usize, l: usize) {
        let dev = Device::Cpu;
        let (b, h) = (3usize, 2usize);
        // Fixed values of unit scale, the query scaled by 1/√d as the inference layers do (a
        // random draw with unscaled queries gave near-one-hot softmaxes whose rounding once
        // passed the bound).
        let mut seed = 0x2545_f491u32;
        let values: Vec<f32> = (0..b * l * 3 * h * d)
            .map(|i| {
                seed ^= seed << 13;
                seed ^= seed >> 17;
                seed ^= seed << 5;
                let v = (seed % 20_001) as f32 / 10_000.0 - 1.0;
                if (i % (3 * h * d)) < h * d {
                    v / (d as f32).sqrt()
                } else {
                    v
                }
            })
            .collect();
        let qkv = Tensor::from_vec(values.clone(), (b, l, 3 * h * d), &dev).expect("qkv");
        let ours = fused_attention(&qkv, h).expect("fused");
        let p = qkv
            .reshape((b, l, 3, h, d))
            .and_then(|t| t.permute((2, 0, 3, 1, 4)))
            .and_then(|t| t.contiguous())
            .expect("split");
        let (q, k, v) = (
            p.get(0).expect("q"),
            p.get(1).expect("k"),
            p.get(2).expect("v"),
        );
        let probs = q
            .matmul(&k.t().expect("kt"))
            .and_then(|s| candle_nn::ops::softmax(&s, D::Minus1))
            .expect("probs");
        let theirs = probs
            .matmul(&v)
            .and_then(|c| c.transpose(1, 2))
            .and_then(|c| c.reshape((b, l, h * d)))
            .expect("ctx");
        let diff = (ours - &theirs)
            .and_then(|t| t.abs())
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.max(0))
            .and_then(|t| t.to_scalar::<f32>())
            .expect("diff");
        assert!(diff < 1e-5, "max diff {diff}");
        // Each vector code this CPU has, not only the one chosen at run time.
        let theirs: Vec<f32> = theirs.flatten_all().and_then(|t| t.to_vec1()).expect("v");
        let mut codes = vec![Isa::Plain];
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                codes.push(Isa::Avx2);
            }
            if std::is_x86_feature_detected!("avx512f") {
                codes.push(Isa::Avx512);
            }
        }
        for code in codes {
            let mut out = vec![0f32; b * l * h * d];
            attention_with(code, &values, &mut out, b, l, h);
            let diff = out
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(diff < 1e-5, "{code:?}, d = {d}, L = {l}: max diff {diff}");
            // bf16 output: the same values, rounded as `to_bf16` rounds.
            let mut out16 = vec![half::bf16::ZERO; b * l * h * d];
            attention_with(code, &values, &mut out16, b, l, h);
            let rounded: Vec<u16> = out.iter().map(|&x| to_bf16(x).to_bits()).collect();
            let got: Vec<u16> = out16.iter().map(|x| x.to_bits()).collect();
            assert_eq!(got, rounded, "{code:?}, d = {d}, L = {l}: bf16 output");
        }
    }

    /// Head sizes of 64 (register-blocked) and 24 (the plain loop) give the unfused result,
    /// with a partial block of keys (13, 17: under and just over one 16-key gather) and the
    /// frame encoder's 49 tokens.
    #[test]
    fn matches_the_unfused_composition() {
        for d in [64usize, 24] {
            for l in [13usize, 17, 49] {
                matches_unfused(d, l);
            }
        }
    }
}
