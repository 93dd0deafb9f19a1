//! Row kernels of the inference layers on raw buffers: LayerNorm written straight into the next
//! matmul's input type (f32 or bf16), f32 → bf16 rounding, the 16-lane sums and maxima that
//! LayerNorm and the attention kernel share, and the run-time choice of vector code (`isa`).
//! Rows run in parallel (on oneDNN's OpenMP threads where it is loaded: `parallel.rs`).
use half::bf16;

use super::parallel::for_each_chunk_mut;

/// A matmul input element: f32, or bf16 rounded to nearest even.
pub trait Elem: Copy + Default + Send + Sync + 'static {
    fn from_f32(x: f32) -> Self;

    /// 16 lanes stored at `dst` in this type, rounded as `from_f32` rounds (unaligned).
    ///
    /// # Safety
    /// AVX-512F must be available and `dst` valid for 16 writes.
    #[cfg(target_arch = "x86_64")]
    unsafe fn store16_avx512(dst: *mut Self, v: std::arch::x86_64::__m512);
}

impl Elem for f32 {
    #[inline(always)]
    fn from_f32(x: f32) -> Self {
        x
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store16_avx512(dst: *mut Self, v: std::arch::x86_64::__m512) {
        std::arch::x86_64::_mm512_storeu_ps(dst, v)
    }
}

impl Elem for bf16 {
    #[inline(always)]
    fn from_f32(x: f32) -> Self {
        to_bf16(x)
    }

    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn store16_avx512(dst: *mut Self, v: std::arch::x86_64::__m512) {
        store_bf16_avx512(dst, v)
    }
}

/// Round to nearest even, as the hardware conversions do (NaN stays NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> bf16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    let nan = ((b >> 16) as u16) | 0x40;
    bf16::from_bits(if x.is_nan() { nan } else { rounded })
}

/// 16 lanes rounded to bf16 as [`to_bf16`] does, stored at `dst` (16 values, unaligned).
///
/// # Safety
/// AVX-512F must be available and `dst` valid for 16 writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn store_bf16_avx512(dst: *mut bf16, v: std::arch::x86_64::__m512) {
    use std::arch::x86_64::*;
    let b = _mm512_castps_si512(v);
    let high = _mm512_srli_epi32::<16>(b);
    let lsb = _mm512_and_si512(high, _mm512_set1_epi32(1));
    let rounded = _mm512_srli_epi32::<16>(_mm512_add_epi32(
        b,
        _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)),
    ));
    let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
    let quiet = _mm512_or_si512(high, _mm512_set1_epi32(0x40));
    let r = _mm512_mask_mov_epi32(rounded, nan, quiet);
    _mm256_storeu_si256(dst as *mut __m256i, _mm512_cvtepi32_epi16(r));
}

/// Rows per parallel task.
const ROWS_PER_TASK: usize = 16;

/// `f(v)` summed over `x` with 16 independent accumulators (vectorises; no long dependency
/// chain).
#[inline(always)]
pub(crate) fn sum16_of(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let chunks = x.chunks_exact(16);
    let tail: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The maximum of `x` with 16 independent accumulators.
#[inline(always)]
pub(crate) fn max16(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let chunks = x.chunks_exact(16);
    let tail = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    acc.iter().copied().fold(tail, f32::max)
}

#[inline(always)]
fn norm_row<T: Elem>(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, dst: &mut [T]) {
    let d = x.len() as f32;
    let mean = sum16_of(x, |v| v) / d;
    let var = sum16_of(x, |v| (v - mean) * (v - mean)) / d;
    let inv = 1.0 / (var + eps).sqrt();
    for (((o, &v), &g), &b) in dst.iter_mut().zip(x).zip(gamma).zip(beta) {
        *o = T::from_f32((v - mean) * inv * g + b);
    }
}

#[inline(always)]
fn norm_rows<T: Elem>(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, dst: &mut [T]) {
    let d = gamma.len();
    for (x, o) in x.chunks_exact(d).zip(dst.chunks_exact_mut(d)) {
        norm_row(x, gamma, beta, eps, o);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn norm_rows_avx512<T: Elem>(x: &[f32], g: &[f32], b: &[f32], eps: f32, dst: &mut [T]) {
    norm_rows(x, g, b, eps, dst)
}

/// The vector code the kernels run, chosen once per call from the CPU's features.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    Avx512,
    Avx2,
    Plain,
}

pub(crate) fn isa() -> Isa {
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

/// LayerNorm of each row of `x` [M, D] (D = `gamma.len()`) into `dst` [M, D].
pub fn layer_norm_into<T: Elem>(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, dst: &mut [T]) {
    let d = gamma.len();
    assert_eq!(beta.len(), d, "LayerNorm bias");
    assert_eq!(x.len(), dst.len(), "LayerNorm destination");
    let avx512 = isa() == Isa::Avx512;
    let chunk = ROWS_PER_TASK * d;
    for_each_chunk_mut(dst, chunk, &|i, o| {
        let x = &x[i * chunk..i * chunk + o.len()];
        #[cfg(target_arch = "x86_64")]
        if avx512 {
            // SAFETY: the features were detected at run time.
            unsafe { norm_rows_avx512(x, gamma, beta, eps, o) };
            return;
        }
        let _ = avx512;
        norm_rows(x, gamma, beta, eps, o)
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_to_bf16_is_to_nearest_even() {
        let cases = [
            1.0f32,
            -2.5,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            3.0e38,
            1e-40,
        ];
        for x in cases {
            assert_eq!(to_bf16(x), bf16::from_f32(x), "{x}");
        }
        assert!(to_bf16(f32::NAN).is_nan());
    }

    /// The 16-lane rounding gives `to_bf16`'s bits: ties both ways, overflow to infinity,
    /// subnormals, NaN, and a spread of other values.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_rounding_to_bf16_matches_the_scalar_one() {
        use std::arch::x86_64::*;
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let mut xs = vec![
            1.0f32,
            -2.5,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            3.0e38,
            f32::MAX,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-40,
            -0.0,
            f32::NAN,
            -f32::NAN,
        ];
        let mut bits = 0x1234_5678u32;
        while xs.len() < 16 * 64 {
            bits = bits.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            xs.push(f32::from_bits(bits));
        }
        for chunk in xs.chunks(16) {
            let mut out = [half::bf16::ZERO; 16];
            // SAFETY: AVX-512F was detected above; `out` holds 16 values.
            unsafe {
                half::bf16::store16_avx512(out.as_mut_ptr(), _mm512_loadu_ps(chunk.as_ptr()))
            };
            for (&x, o) in chunk.iter().zip(&out) {
                assert_eq!(
                    o.to_bits(),
                    to_bf16(x).to_bits(),
                    "{x:e} ({:#x})",
                    x.to_bits()
                );
            }
        }
    }

    #[test]
    fn layer_norm_matches_candles() {
        use candle_core::{Device, Tensor};
        let dev = Device::Cpu;
        // 37 rows: more than one task, the last one partial; D = 40 leaves a 16-lane tail.
        let (m, d) = (37usize, 40usize);
        let x = Tensor::randn(1f32, 3.0, (m, d), &dev).expect("x");
        let g = Tensor::randn(1f32, 0.5, d, &dev).expect("g");
        let b = Tensor::randn(0f32, 0.5, d, &dev).expect("b");
        let want: Vec<f32> = candle_nn::ops::layer_norm(&x, &g, &b, 1e-6)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .expect("candle");
        let xs: Vec<f32> = x.flatten_all().and_then(|t| t.to_vec1()).expect("xs");
        let gs: Vec<f32> = g.to_vec1().expect("gs");
        let bs: Vec<f32> = b.to_vec1().expect("bs");
        let mut ours = vec![0f32; m * d];
        layer_norm_into(&xs, &gs, &bs, 1e-6, &mut ours);
        let diff = ours
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-5, "f32 LayerNorm differs by {diff}");
        let mut half = vec![bf16::ZERO; m * d];
        layer_norm_into(&xs, &gs, &bs, 1e-6, &mut half);
        for (h, f) in half.iter().zip(&ours) {
            assert_eq!(*h, to_bf16(*f));
        }
    }
}
