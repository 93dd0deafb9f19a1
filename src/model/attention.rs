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

/// e^x for x ≤ 0 (scores minus their maximum), to about 2 ulp: 2^n · p(r) with a degree-6
/// polynomial on |r| ≤ ln2/2; plain arithmetic, so the loops around it vectorise.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Below -80 the result (< 2e-35) is flushed to 0: no subnormal products downstream.
    let tiny = x < -80.0;
    let x = x.max(-87.0);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let y = p * f32::from_bits(((n as i32 + 127) << 23) as u32);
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

/// One frame × head: `src` the frame's [L, 3, H, d] block, `dst` its [L, H, d] block.
/// Register-blocked: QB queries × LB keys of scores, and QB queries × LB dimensions of context,
/// stay in registers across their inner loops. `d` must be a multiple of LB.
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
    // Queries [Lq, d] (zero padding rows), keys transposed [d, Lk] (zero padding columns),
    // values [L, d].
    q[l * d..].iter_mut().for_each(|x| *x = 0.0);
    kt.iter_mut().for_each(|x| *x = 0.0);
    for j in 0..l {
        let base = j * row + h * d;
        q[j * d..(j + 1) * d].copy_from_slice(&src[base..base + d]);
        for (c, &x) in src[base + heads * d..][..d].iter().enumerate() {
            kt[c * lk + j] = x;
        }
        v[j * d..(j + 1) * d].copy_from_slice(&src[base + 2 * heads * d..][..d]);
    }
    // Scores.
    #[cfg(target_arch = "x86_64")]
    if A512 {
        // SAFETY: A512 is set only by `frame_avx512`, which runs where AVX-512F was detected.
        unsafe { scores_avx512(q, kt, p, lq, lk, d) };
    } else {
        scores_plain::<F>(q, kt, p, lq, lk, d);
    }
    #[cfg(not(target_arch = "x86_64"))]
    scores_plain::<F>(q, kt, p, lq, lk, d);
    // Softmax over the L real keys of each row (padding columns get probability 0).
    for prow in p.chunks_exact_mut(lk) {
        let (real, pad) = prow.split_at_mut(l);
        let max = max16(real);
        for s in real.iter_mut() {
            *s = exp_nonpositive(*s - max);
        }
        let inv = 1.0 / sum16_of(real, |v| v);
        real.iter_mut().for_each(|s| *s *= inv);
        pad.iter_mut().for_each(|s| *s = 0.0);
    }
    // Context.
    #[cfg(target_arch = "x86_64")]
    if A512 {
        // SAFETY: as for the scores.
        unsafe { context_avx512(p, v, dst, at) };
        return;
    }
    context_plain::<T, F>(p, v, dst, at);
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
                    let mut tmp = [0f32; LB];
                    _mm512_storeu_ps(tmp.as_mut_ptr(), a[2 * r]);
                    _mm512_storeu_ps(tmp.as_mut_ptr().add(16), a[2 * r + 1]);
                    let o = &mut dst[i * heads * d + h * d + c0..][..LB];
                    for (o, &x) in o.iter_mut().zip(&tmp) {
                        *o = T::from_f32(x);
                    }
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

/// One frame: its heads in turn, through `scratch` (at least `padded(l, d).2` values).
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
    let three_hd = src.len() / (b * l).max(1);
    let d = three_hd / (3 * heads);
    assert_eq!(src.len(), b * l * 3 * heads * d, "attention input");
    assert_eq!(dst.len(), b * l * heads * d, "attention output");
    let (isa, shape) = (isa(), (l, heads, d));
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

    fn matches_unfused(d: usize) {
        let dev = Device::Cpu;
        let (b, l, h) = (3usize, 13usize, 2usize);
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
        let qkv = Tensor::from_vec(values, (b, l, 3 * h * d), &dev).expect("qkv");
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
        let diff = (ours - theirs)
            .and_then(|t| t.abs())
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.max(0))
            .and_then(|t| t.to_scalar::<f32>())
            .expect("diff");
        assert!(diff < 1e-5, "max diff {diff}");
    }

    /// Head sizes of 64 (register-blocked) and 24 (the plain loop) give the unfused result.
    #[test]
    fn matches_the_unfused_composition() {
        for d in [64usize, 24] {
            matches_unfused(d);
        }
    }
}
