//! Fused multi-head attention for the bf16 inference path, on AVX512-BF16 dot products
//! (`vdpbf16ps`: 32 multiply-adds of bf16 pairs into 16 f32 sums per instruction, twice the
//! f32 FMA's). The QKV projection writes bf16 [B, L, 3, H, d] (half the bytes of f32); per
//! frame and head:
//!
//! ```text
//! scores [Lq, Lk] (f32) = Q · Kᵀ     Q read in place as bf16 pairs along d; K's pairs
//!                                     transposed into [d/2, Lk] words once per head
//! P (bf16)              = softmax    f32 max, exponentials and sum; rounded once
//! context [L, d] (bf16) = P · V      P's pairs along the keys; V's rows interleaved in pairs
//! ```
//!
//! Where the CPU has AMX-BF16 the two products run on its tiles instead (`attention_amx.rs`,
//! the same layouts and roundings; [`Bf16Attention`]): on those cores `vdpbf16ps` does no more
//! multiply-adds per cycle than f32 FMAs.
//!
//! The only roundings beyond the f32 kernel (`attention.rs`) are Q, K, V (the projection's
//! output) and P to bf16; sums are f32. The query must already be scaled by 1/√d (folded into
//! the weights). Used where [`available`] (AVX-512F, BW and BF16, e.g. every CPU with AMX)
//! and the head size is a multiple of 32; the caller keeps the f32 kernel otherwise.
use half::bf16;

use crate::model::attention_amx;
use crate::model::parallel::for_each_chunk_mut;

/// Whether this CPU runs [`attention_bf16_into`].
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether [`attention_bf16_into`] takes heads of size `d`.
pub fn supports_head_size(d: usize) -> bool {
    d > 0 && d.is_multiple_of(32)
}

/// Rows of queries per register block.
const QB: usize = 4;
/// Keys (scores) or dimensions (context) per register block: two vectors of 16 f32 sums.
const LB: usize = 32;
/// Frames per parallel task (one scratch buffer per task).
const FRAMES_PER_TASK: usize = 4;

/// One frame's shape: L tokens (Lq queries padded to QB, Lk keys padded to LB, Lp key pairs),
/// H heads of size d.
#[derive(Clone, Copy, Debug)]
struct Shape {
    l: usize,
    lq: usize,
    lk: usize,
    lp: usize,
    heads: usize,
    d: usize,
}

impl Shape {
    fn new(l: usize, heads: usize, d: usize) -> Self {
        Shape {
            l,
            lq: l.div_ceil(QB) * QB,
            lk: l.div_ceil(LB) * LB,
            lp: l.div_ceil(2),
            heads,
            d,
        }
    }

    /// Scratch words (u32) of one task: transposed key pairs [d/2, Lk], scores [Lq, Lk] (f32
    /// bits), probabilities [Lq, Lk] (bf16, as Lk/2 words a row), value pairs [Lp, d].
    fn scratch_words(&self) -> usize {
        let Shape { lq, lk, lp, d, .. } = *self;
        (d / 2) * lk + lq * lk + lq * lk / 2 + lp * d
    }
}

/// Which bf16 attention kernel a layer runs: chosen once, when the layer is prepared
/// ([`Bf16Attention::choose`]), never per call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bf16Attention {
    tiles: bool,
}

impl Bf16Attention {
    /// The kernel for heads of size `d`: `None` (the f32 kernel serves) where the CPU lacks
    /// [`available`]'s features, the head size is not supported or `A2R_BF16_ATTENTION=0`;
    /// on AMX tiles where the CPU has them, unless `A2R_BF16_ATTENTION=vector` (the
    /// benchmark's knobs).
    pub fn choose(d: usize) -> Option<Self> {
        let knob = std::env::var("A2R_BF16_ATTENTION").unwrap_or_default();
        if !available() || !supports_head_size(d) || knob.trim() == "0" {
            return None;
        }
        Some(match Self::tiles() {
            Some(t) if knob.trim() != "vector" => t,
            _ => Self::vector(),
        })
    }

    /// The AVX512-BF16 vector kernel ([`available`] must hold to run it).
    pub fn vector() -> Self {
        Bf16Attention { tiles: false }
    }

    /// The AMX kernel, where the CPU and OS have the tiles.
    pub fn tiles() -> Option<Self> {
        attention_amx::available().then_some(Bf16Attention { tiles: true })
    }

    /// Whether sequences of `l` tokens run on the tiles (shorter ones than
    /// `attention_amx::MIN_TOKENS` take the vector kernel).
    pub fn uses_tiles(&self, l: usize) -> bool {
        self.tiles && l >= attention_amx::MIN_TOKENS
    }
}

/// Attention over `src` [B·L, 3·H·d] (bf16; q, k, v, each head-major; q scaled) into `dst`
/// [B·L, H·d] (bf16), frames in parallel, with `kernel`.
///
/// # Panics
/// Where the CPU lacks [`available`]'s features, the head size is not [`supported`]
/// (`supports_head_size`), or the buffers' sizes do not match (the callers check them first).
pub fn attention_bf16_into(
    src: &[bf16],
    dst: &mut [bf16],
    b: usize,
    l: usize,
    heads: usize,
    kernel: Bf16Attention,
) {
    assert!(available(), "bf16 attention needs AVX-512F, BW and BF16");
    assert!(b > 0 && l > 0 && heads > 0, "attention shape");
    let d = src.len() / (b * l * 3 * heads);
    assert!(supports_head_size(d), "bf16 attention: head size {d}");
    assert_eq!(src.len(), b * l * 3 * heads * d, "attention input");
    assert_eq!(dst.len(), b * l * heads * d, "attention output");
    let (out_frame, in_frame) = (l * heads * d, l * 3 * heads * d);
    #[cfg(target_arch = "x86_64")]
    if kernel.uses_tiles(l) {
        let shape = attention_amx::Shape::new(l, heads, d);
        for_each_chunk_mut(dst, FRAMES_PER_TASK * out_frame, &|i, dst| {
            let mut scratch = vec![0u32; shape.scratch_words()];
            let src = &src[i * FRAMES_PER_TASK * in_frame..];
            // SAFETY: a kernel with tiles exists only where `attention_amx::available`.
            let _tiles = unsafe { attention_amx::Tiles::load() };
            for (f, dst) in dst.chunks_exact_mut(out_frame).enumerate() {
                let src = &src[f * in_frame..(f + 1) * in_frame];
                for h in 0..heads {
                    // SAFETY: AMX is available and the tiles loaded on this thread; d is a
                    // multiple of 32; `head` checks the sizes.
                    unsafe { attention_amx::head(src, dst, &mut scratch, shape, h) };
                }
            }
        });
        return;
    }
    let shape = Shape::new(l, heads, d);
    for_each_chunk_mut(dst, FRAMES_PER_TASK * out_frame, &|i, dst| {
        let mut scratch = vec![0u32; shape.scratch_words()];
        let src = &src[i * FRAMES_PER_TASK * in_frame..];
        for (f, dst) in dst.chunks_exact_mut(out_frame).enumerate() {
            let src = &src[f * in_frame..(f + 1) * in_frame];
            for h in 0..heads {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `available` was checked above; the sizes were checked above and in
                // `head`.
                unsafe {
                    head(src, dst, &mut scratch, shape, h)
                };
            }
        }
    });
}

/// The lanes of 16-lane vector `v` of a row whose first `n` values are real.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn real_lanes(n: usize, v: usize) -> u16 {
    match n.saturating_sub(16 * v) {
        0 => 0,
        k if k >= 16 => u16::MAX,
        k => (1u16 << k) - 1,
    }
}

/// Where one head's keys or values are in a frame's [L, 3, H, d] block: token j's d values
/// start at `j · row + offset`.
#[derive(Clone, Copy)]
pub(crate) struct Rows {
    pub l: usize,
    pub row: usize,
    pub offset: usize,
    pub d: usize,
}

/// The keys' dimension pairs transposed: word w (dims 2w, 2w + 1) of key j to
/// `kp[w · stride + j]`, 16 keys per gather; columns ≥ L are left as they are.
///
/// # Safety
/// AVX-512F; `src` holds the L rows, `kp` d/2 rows of `stride` ≥ L words; 16 rows' bytes fit
/// an i32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gather_key_pairs(src: *const bf16, k: Rows, kp: *mut u32, stride: usize) {
    use std::arch::x86_64::*;
    let lanes: [i32; 16] = std::array::from_fn(|i| (i * k.row * 2) as i32);
    let index = _mm512_loadu_si512(lanes.as_ptr() as *const _);
    for j0 in (0..k.l).step_by(16) {
        let mask = real_lanes(k.l, j0 / 16);
        let keys = src.add(j0 * k.row + k.offset) as *const u8;
        for w in 0..k.d / 2 {
            let x = _mm512_mask_i32gather_epi32::<1>(
                _mm512_setzero_si512(),
                mask,
                index,
                keys.add(4 * w) as _,
            );
            _mm512_mask_storeu_epi32(kp.add(w * stride + j0) as *mut _, mask, x);
        }
    }
}

/// Softmax of rows 0..L of the scores `p` (row stride `ps`, `width` columns, a multiple of 16
/// and ≥ L) over their first L columns, rounded to bf16 into `p16` (row stride `qs`; columns
/// L..width become 0).
///
/// # Safety
/// AVX-512F and BF16; the buffers hold L rows of their strides.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn softmax_rows_bf16(
    p: *mut f32,
    ps: usize,
    width: usize,
    l: usize,
    p16: *mut u16,
    qs: usize,
) {
    use std::arch::x86_64::*;
    for r in 0..l {
        let x = p.add(r * ps);
        let mut m = _mm512_set1_ps(f32::NEG_INFINITY);
        for v in 0..width / 16 {
            m = _mm512_mask_max_ps(m, real_lanes(l, v), m, _mm512_loadu_ps(x.add(16 * v)));
        }
        let max = _mm512_set1_ps(_mm512_reduce_max_ps(m));
        let mut sum = _mm512_setzero_ps();
        for v in 0..width / 16 {
            let e = crate::model::attention::exp_nonpositive_avx512(_mm512_sub_ps(
                _mm512_loadu_ps(x.add(16 * v)),
                max,
            ));
            let e = _mm512_maskz_mov_ps(real_lanes(l, v), e);
            sum = _mm512_add_ps(sum, e);
            _mm512_storeu_ps(x.add(16 * v), e);
        }
        let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
        for v in 0..width / 16 {
            let e = _mm512_mul_ps(_mm512_loadu_ps(x.add(16 * v)), inv);
            let b: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(e));
            _mm256_storeu_si256(p16.add(r * qs + 16 * v) as *mut _, b);
        }
    }
}

/// The value rows 2j and 2j + 1 interleaved into `vp[j · d + c]` = (V[2j, c], V[2j + 1, c])
/// for j < ⌈L/2⌉; a missing last row is zeros (its probability is 0 too).
///
/// # Safety
/// AVX-512F and BW; d a multiple of 32; `src` holds the L rows, `vp` ⌈L/2⌉ · d words.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) unsafe fn interleave_values(src: *const bf16, v: Rows, vp: *mut u32) {
    use std::arch::x86_64::*;
    let Rows { l, row, offset, d } = v;
    let lo: [i16; 32] = std::array::from_fn(|i| ((i / 2) + 32 * (i % 2)) as i16);
    let hi: [i16; 32] = std::array::from_fn(|i| (16 + (i / 2) + 32 * (i % 2)) as i16);
    let (lo, hi) = (
        _mm512_loadu_si512(lo.as_ptr() as *const _),
        _mm512_loadu_si512(hi.as_ptr() as *const _),
    );
    let v_at = |j: usize| src.add(j * row + offset);
    for j in 0..l.div_ceil(2) {
        let (a, b) = (v_at(2 * j), (2 * j + 1 < l).then(|| v_at(2 * j + 1)));
        for c0 in (0..d).step_by(32) {
            let x = _mm512_loadu_si512(a.add(c0) as *const _);
            let y = match b {
                Some(b) => _mm512_loadu_si512(b.add(c0) as *const _),
                None => _mm512_setzero_si512(),
            };
            let o = vp.add(j * d + c0);
            _mm512_storeu_si512(o as *mut _, _mm512_permutex2var_epi16(x, lo, y));
            _mm512_storeu_si512(o.add(16) as *mut _, _mm512_permutex2var_epi16(x, hi, y));
        }
    }
}

/// One frame × head `h`: `src` the frame's [L, 3, H, d] block, `dst` its [L, H, d] block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn head(src: &[bf16], dst: &mut [bf16], scratch: &mut [u32], s: Shape, h: usize) {
    use std::arch::x86_64::*;
    let Shape {
        l,
        lq,
        lk,
        lp,
        heads,
        d,
    } = s;
    let row = 3 * heads * d;
    let words = d / 2;
    assert!(src.len() >= l * row && dst.len() >= l * heads * d);
    assert!(scratch.len() >= s.scratch_words() && 16 * row * 2 <= i32::MAX as usize);
    let (kp, rest) = scratch.split_at_mut(words * lk);
    let (p, rest) = rest.split_at_mut(lq * lk);
    let (p16, vp) = rest.split_at_mut(lq * lk / 2);
    let sp = src.as_ptr();
    let q_at = |i: usize| sp.add(i.min(l - 1) * row + h * d) as *const u32;

    // Keys: word w (dims 2w, 2w + 1) of key j to kp[w, j]. Columns ≥ L stay as the scratch
    // was made (zeros).
    let keys = Rows {
        l,
        row,
        offset: heads * d + h * d,
        d,
    };
    gather_key_pairs(src.as_ptr(), keys, kp.as_mut_ptr(), lk);

    // Scores: QB queries × LB keys in 8 accumulators; padding query rows repeat the last real
    // one (computed, never used).
    let pf = p.as_mut_ptr() as *mut f32;
    for i0 in (0..lq).step_by(QB) {
        let qs: [*const u32; QB] = std::array::from_fn(|r| q_at(i0 + r));
        for j0 in (0..lk).step_by(LB) {
            let mut a = [_mm512_setzero_ps(); 2 * QB];
            for w in 0..words {
                let k = kp.as_ptr().add(w * lk + j0);
                let k0: __m512bh = std::mem::transmute(_mm512_loadu_si512(k as *const _));
                let k1: __m512bh = std::mem::transmute(_mm512_loadu_si512(k.add(16) as *const _));
                for r in 0..QB {
                    let qv: __m512bh = std::mem::transmute(_mm512_set1_epi32(
                        qs[r].add(w).read_unaligned() as i32,
                    ));
                    a[2 * r] = _mm512_dpbf16_ps(a[2 * r], qv, k0);
                    a[2 * r + 1] = _mm512_dpbf16_ps(a[2 * r + 1], qv, k1);
                }
            }
            for r in 0..QB {
                let o = pf.add((i0 + r) * lk + j0);
                _mm512_storeu_ps(o, a[2 * r]);
                _mm512_storeu_ps(o.add(16), a[2 * r + 1]);
            }
        }
    }

    // Softmax of the L real rows over the L real keys, rounded to bf16 (padding keys 0).
    softmax_rows_bf16(pf, lk, lk, l, p16.as_mut_ptr() as *mut u16, lk);
    let values = Rows {
        l,
        row,
        offset: 2 * heads * d + h * d,
        d,
    };
    interleave_values(src.as_ptr(), values, vp.as_mut_ptr());

    // Context: QB queries × LB dimensions in 8 accumulators, key pairs along the sum.
    let dp = dst.as_mut_ptr();
    for i0 in (0..lq).step_by(QB) {
        for c0 in (0..d).step_by(LB) {
            let mut a = [_mm512_setzero_ps(); 2 * QB];
            for j in 0..lp {
                let v = vp.as_ptr().add(j * d + c0);
                let v0: __m512bh = std::mem::transmute(_mm512_loadu_si512(v as *const _));
                let v1: __m512bh = std::mem::transmute(_mm512_loadu_si512(v.add(16) as *const _));
                for r in 0..QB {
                    let w = *p16.as_ptr().add((i0 + r) * lk / 2 + j);
                    let pv: __m512bh = std::mem::transmute(_mm512_set1_epi32(w as i32));
                    a[2 * r] = _mm512_dpbf16_ps(a[2 * r], pv, v0);
                    a[2 * r + 1] = _mm512_dpbf16_ps(a[2 * r + 1], pv, v1);
                }
            }
            for r in 0..QB {
                let i = i0 + r;
                if i < l {
                    let o = dp.add(i * heads * d + h * d + c0);
                    let lo: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(a[2 * r]));
                    let hi: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(a[2 * r + 1]));
                    _mm256_storeu_si256(o as *mut _, lo);
                    _mm256_storeu_si256(o.add(16) as *mut _, hi);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::attention::attention_into;

    /// A deterministic pseudo-random value in [-1, 1).
    fn noise(i: usize, seed: u64) -> f32 {
        let mut x = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
        x ^= x >> 31;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^= x >> 29;
        (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }

    /// The f32 kernel's answer on the bf16-rounded input against `kernel`'s, for L tokens
    /// (odd and even, fewer than and more than 16/32), H heads of size d.
    fn matches_f32(b: usize, l: usize, heads: usize, d: usize, scale: f32, kernel: Bf16Attention) {
        let n = b * l * 3 * heads * d;
        let src16: Vec<bf16> = (0..n)
            .map(|i| bf16::from_f32(scale * noise(i, (l * 31 + d) as u64)))
            .collect();
        let src32: Vec<f32> = src16.iter().map(|x| x.to_f32()).collect();
        let mut want = vec![0f32; b * l * heads * d];
        attention_into(&src32, &mut want, b, l, heads);
        let mut got = vec![bf16::ZERO; b * l * heads * d];
        attention_bf16_into(&src16, &mut got, b, l, heads, kernel);
        let mut worst = 0f32;
        for (g, w) in got.iter().zip(&want) {
            worst = worst.max((g.to_f32() - w).abs() / (1.0 + w.abs()));
        }
        // bf16 has an 8-bit significand: P and the output each round by ≤ 2⁻⁹ relative.
        assert!(
            worst < 1.5e-2,
            "b {b} l {l} heads {heads} d {d} {kernel:?}: worst {worst}"
        );
        assert!(got.iter().all(|x| x.to_f32().is_finite()));
    }

    /// Where the CPU lacks the features, the bf16 layers must not choose this kernel (the
    /// f32 kernel serves them): what the tests below check on such CPUs instead.
    fn or_the_layers_keep_the_f32_kernel() -> bool {
        if available() {
            return true;
        }
        assert_eq!(Bf16Attention::choose(64), None);
        false
    }

    #[test]
    fn matches_the_f32_kernel_on_the_same_inputs() {
        if !or_the_layers_keep_the_f32_kernel() {
            return;
        }
        for (b, l, heads, d, scale) in [
            (1, 1, 1, 32, 1.0),
            (2, 7, 2, 32, 2.0),
            (5, 49, 6, 64, 1.0),
            (3, 50, 6, 64, 3.0),
            (2, 17, 3, 96, 1.0),
            (9, 33, 2, 64, 0.5),
            (1, 16, 2, 32, 1.0),
            (2, 64, 6, 64, 2.0),
        ] {
            // Both kernels where the CPU has the tiles, the vector one everywhere.
            for kernel in [Some(Bf16Attention::vector()), Bf16Attention::tiles()]
                .into_iter()
                .flatten()
            {
                matches_f32(b, l, heads, d, scale, kernel);
            }
        }
    }

    #[test]
    fn the_tiles_serve_frames_where_the_cpu_has_them() {
        let chosen = Bf16Attention::choose(64);
        assert_eq!(chosen.is_some(), available());
        if let Some(kernel) = chosen {
            assert_eq!(kernel.uses_tiles(49), attention_amx::available());
            assert!(!kernel.uses_tiles(attention_amx::MIN_TOKENS - 1));
        }
        if attention_amx::available() {
            assert!(available(), "AMX without AVX512-BF16");
        }
    }

    #[test]
    fn one_token_attends_to_itself() {
        if !or_the_layers_keep_the_f32_kernel() {
            return;
        }
        // L = 1: the context is the value row exactly (its probability is 1).
        let (heads, d) = (2, 32);
        let src: Vec<bf16> = (0..3 * heads * d)
            .map(|i| bf16::from_f32(noise(i, 5)))
            .collect();
        let mut out = vec![bf16::ZERO; heads * d];
        let kernel = Bf16Attention::choose(d).expect("available");
        attention_bf16_into(&src, &mut out, 1, 1, heads, kernel);
        assert_eq!(out, src[2 * heads * d..].to_vec());
    }
}
