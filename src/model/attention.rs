//! Fused multi-head attention for inference on the CPU: from the QKV projection's output
//! [B, L, 3, H, d] straight to the context [B, L, H·d], one frame per task and its heads in
//! turn, with each head's queries, keys, values and scores in a scratch buffer that stays in
//! cache: no per-head tensors, no score tensor, no separate scale or softmax pass. The query must already be
//! scaled by 1/√d (the inference layers fold it into the weights). AVX-512 or AVX2+FMA code is
//! chosen at run time.
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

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

/// A sum with 16 independent accumulators (vectorises; no long dependency chain).
#[inline(always)]
fn sum16(x: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let chunks = x.chunks_exact(16);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for t in 0..16 {
            acc[t] += c[t];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn max16(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let chunks = x.chunks_exact(16);
    let tail = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for c in chunks {
        for t in 0..16 {
            acc[t] = acc[t].max(c[t]);
        }
    }
    acc.iter().copied().fold(tail, f32::max)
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
fn head_body(
    src: &[f32],
    dst: &mut [f32],
    scratch: &mut [f32],
    l: usize,
    heads: usize,
    d: usize,
    h: usize,
) {
    let row = 3 * heads * d;
    let (lq, lk, _) = padded(l, d);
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
    for i0 in (0..lq).step_by(QB) {
        let qb = &q[i0 * d..(i0 + QB) * d];
        for j0 in (0..lk).step_by(LB) {
            let mut acc = [[0f32; LB]; QB];
            for (c, kcol) in kt.chunks_exact(lk).enumerate() {
                let kr = &kcol[j0..j0 + LB];
                for (r, a) in acc.iter_mut().enumerate() {
                    let qv = qb[r * d + c];
                    for (x, &k) in a.iter_mut().zip(kr) {
                        *x += qv * k;
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                p[(i0 + r) * lk + j0..][..LB].copy_from_slice(a);
            }
        }
    }
    // Softmax over the L real keys of each row (padding columns get probability 0).
    for prow in p.chunks_exact_mut(lk) {
        let (real, pad) = prow.split_at_mut(l);
        let max = max16(real);
        for s in real.iter_mut() {
            *s = exp_nonpositive(*s - max);
        }
        let inv = 1.0 / sum16(real);
        real.iter_mut().for_each(|s| *s *= inv);
        pad.iter_mut().for_each(|s| *s = 0.0);
    }
    // Context.
    for i0 in (0..lq).step_by(QB) {
        for c0 in (0..d).step_by(LB) {
            let mut acc = [[0f32; LB]; QB];
            let pb = &p[i0 * lk..(i0 + QB) * lk];
            for (j, vrow) in v.chunks_exact(d).enumerate() {
                let vr = &vrow[c0..c0 + LB];
                for (r, a) in acc.iter_mut().enumerate() {
                    let pv = pb[r * lk + j];
                    for (x, &w) in a.iter_mut().zip(vr) {
                        *x += pv * w;
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let i = i0 + r;
                if i < l {
                    dst[i * heads * d + h * d + c0..][..LB].copy_from_slice(a);
                }
            }
        }
    }
}

/// One frame: its heads in turn, through `scratch` (at least `padded(l, d).2` values).
#[inline(always)]
fn frame_body(src: &[f32], dst: &mut [f32], scratch: &mut [f32], shape: Shape3) {
    let (l, heads, d) = shape;
    for h in 0..heads {
        head_body(src, dst, scratch, l, heads, d, h);
    }
}

/// (tokens L, heads H, head size d).
type Shape3 = (usize, usize, usize);

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn frame_avx512(src: &[f32], dst: &mut [f32], scratch: &mut [f32], shape: Shape3) {
    frame_body(src, dst, scratch, shape)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn frame_avx2(src: &[f32], dst: &mut [f32], scratch: &mut [f32], shape: Shape3) {
    frame_body(src, dst, scratch, shape)
}

fn frame_plain(src: &[f32], dst: &mut [f32], scratch: &mut [f32], shape: Shape3) {
    frame_body(src, dst, scratch, shape)
}

#[derive(Clone, Copy)]
enum Isa {
    Avx512,
    Avx2,
    Plain,
}

fn isa() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Isa::Avx2;
        }
    }
    Isa::Plain
}

impl CustomOp1 for FusedAttention {
    fn name(&self) -> &'static str {
        "a2r-fused-attention"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        use rayon::prelude::*;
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
        if d == 0 || !d.is_multiple_of(LB) {
            candle_core::bail!("fused attention: head size {d} is not a multiple of {LB}");
        }
        let src = &all[start..end];
        let mut out = vec![0f32; b * l * heads * d];
        let (isa, shape) = (isa(), (l, heads, d));
        let scratch_len = padded(l, d).2;
        out.par_chunks_mut(l * heads * d)
            .zip(src.par_chunks(l * three_hd))
            .for_each_init(
                || vec![0f32; scratch_len],
                |scratch, (dst, src)| match isa {
                    // SAFETY: the features were detected at run time.
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx512 => unsafe { frame_avx512(src, dst, scratch, shape) },
                    #[cfg(target_arch = "x86_64")]
                    Isa::Avx2 => unsafe { frame_avx2(src, dst, scratch, shape) },
                    _ => frame_plain(src, dst, scratch, shape),
                },
            );
        Ok((CpuStorage::F32(out), Shape::from((b, l, heads * d))))
    }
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

    #[test]
    fn matches_the_unfused_composition() {
        let dev = Device::Cpu;
        let (b, l, h, d) = (3usize, 13usize, 2usize, 64usize);
        let qkv = Tensor::randn(0f32, 1.0, (b, l, 3 * h * d), &dev).expect("qkv");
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
        // A head size the register blocks do not divide is refused, not miscomputed.
        let odd = Tensor::randn(0f32, 1.0, (1, 5, 3 * 2 * 24), &dev).expect("odd");
        assert!(fused_attention(&odd, 2).is_err());
    }
}
