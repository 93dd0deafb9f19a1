//! The int8 arithmetic of [`super::DnnlLinear`]'s int8 matmuls: the weights quantized once per
//! output channel, each input row quantized on the fly with its own scale and zero point, and
//! the int32 sums turned back into f32 with the bias, GELU and residual add in one pass.
//!
//! ```text
//! x[r, k] ≈ s_r · (q[r, k] − z_r)      q: u8, one scale s_r and zero point z_r per row
//! w[n, k] ≈ t_n · p[n, k]              p: s8 in [−63, 63], one scale t_n per output channel
//! y[r, n] = s_r · t_n · (Σ_k q p − z_r · Σ_k p[n, k]) + b[n]     (then GELU, or y += dst)
//! ```
//!
//! The weights use 7 bits: without VNNI (AVX2, AVX-512 without it) the u8 × s8 products are
//! summed in pairs into 16 bits with saturation (`vpmaddubsw`), and 2 · 255 · 63 < 2¹⁵ keeps every
//! pair exact, so the integer sums are exact wherever they run (`linear.rs`'s
//! `int8_sums_are_exact_and_close_to_f32` compares them with the integer products). A row's own
//! scale keeps DINOv2's few large tokens ([CLS], high-norm patches) from flattening the rest.
//!
//! [`knobs`] holds the settings the measurements varied (README § Measured), read once.
use crate::model::kernels::{isa, Isa};
use crate::model::layers::gelu_erf_f32_with;
use crate::model::parallel::{for_each_chunk_mut, for_each_chunk_pair_mut};

/// The largest weight code: 7 bits (see the module header).
pub const WEIGHT_LEVELS: f32 = 63.0;
/// The largest input code: 8 bits.
pub const INPUT_LEVELS: f32 = 255.0;
/// Rows per parallel task of the passes here.
const ROWS_PER_TASK: usize = 16;

/// The int8 path's measurement knobs, from the environment (none set: the defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct Int8Knobs {
    /// The largest weight and input codes: [`WEIGHT_LEVELS`] and [`INPUT_LEVELS`], or with
    /// `A2R_INT8_SPLIT=w8a7` 127 and 127 (8-bit weights, 7-bit inputs; the pairs' sums stay
    /// below 2¹⁵ too).
    pub weight_levels: f32,
    pub input_levels: f32,
    /// Fold each LayerNorm's scales into the matmul it feeds (`A2R_INT8_SMOOTH=0`: off).
    pub smooth: bool,
    /// Projections kept in f32 in every int8 layer (`A2R_INT8_F32=qkv,out,fc1,fc2`).
    pub f32_projections: Vec<String>,
    /// Layers kept in f32 in an int8 encoder (`A2R_INT8_F32_LAYERS=0,11`).
    pub f32_layers: Vec<usize>,
}

/// The knobs, read from the environment on first use.
pub fn knobs() -> &'static Int8Knobs {
    static K: std::sync::OnceLock<Int8Knobs> = std::sync::OnceLock::new();
    K.get_or_init(|| {
        let var = |name: &str| std::env::var(name).unwrap_or_default();
        let list = |name: &str| -> Vec<String> {
            var(name)
                .split(',')
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty())
                .collect()
        };
        let (weight_levels, input_levels) = match var("A2R_INT8_SPLIT").as_str() {
            "w8a7" => (127.0, 127.0),
            _ => (WEIGHT_LEVELS, INPUT_LEVELS),
        };
        Int8Knobs {
            weight_levels,
            input_levels,
            smooth: var("A2R_INT8_SMOOTH") != "0",
            f32_projections: list("A2R_INT8_F32"),
            f32_layers: list("A2R_INT8_F32_LAYERS")
                .iter()
                .filter_map(|i| i.parse().ok())
                .collect(),
        }
    })
}

/// What the finishing pass needs of each output channel: the weights' scale, the sum of its
/// weight codes (for the rows' zero points) and the bias.
#[derive(Debug, Clone)]
pub struct Channels {
    pub scale: Vec<f32>,
    pub code_sum: Vec<i32>,
    pub bias: Vec<f32>,
}

/// Quantizes `w` [N, K] per output channel (symmetric, `knobs().weight_levels`): the codes
/// [N, K] row-major (oneDNN's B [K, N] in `ba`) and the channels (with `bias` [N]).
pub fn quantize_weights(w: &[f32], bias: Vec<f32>, n: usize, k: usize) -> (Vec<i8>, Channels) {
    let levels = knobs().weight_levels;
    let mut codes = vec![0i8; n * k];
    let mut scale = vec![1f32; n];
    let mut code_sum = vec![0i32; n];
    for (j, row) in w.chunks_exact(k).enumerate().take(n) {
        let amax = row.iter().fold(0f32, |m, &x| m.max(x.abs()));
        if amax > 0.0 && amax.is_finite() {
            scale[j] = amax / levels;
        }
        let inv = 1.0 / scale[j];
        let mut sum = 0i32;
        for (c, &x) in codes[j * k..(j + 1) * k].iter_mut().zip(row) {
            let q = (x * inv).round_ties_even().clamp(-levels, levels) as i8;
            *c = q;
            sum += q as i32;
        }
        code_sum[j] = sum;
    }
    let channels = Channels {
        scale,
        code_sum,
        bias,
    };
    (codes, channels)
}

/// A row's scale and zero point: [min(x, 0), max(x, 0)] onto the input codes (0..=255).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RowParams {
    pub scale: f32,
    pub zero: i32,
}

#[inline(always)]
fn params_of(row: &[f32], top: f32) -> RowParams {
    let (mut lo, mut hi) = (0f32, 0f32);
    for &x in row {
        lo = if x < lo { x } else { lo };
        hi = if x > hi { x } else { hi };
    }
    let range = hi - lo;
    if !(range > 0.0 && range.is_finite()) {
        return RowParams {
            scale: 1.0,
            zero: 0,
        };
    }
    let scale = range / top;
    RowParams {
        scale,
        zero: (-lo / scale).round_ties_even().clamp(0.0, top) as i32,
    }
}

#[inline(always)]
fn quantize_row(row: &[f32], p: RowParams, top: f32, q: &mut [u8]) {
    let inv = 1.0 / p.scale;
    let z = p.zero as f32;
    for (q, &x) in q.iter_mut().zip(row) {
        // NaN clamps to 0 through the cast.
        *q = (x * inv + z).round_ties_even().clamp(0.0, top) as u8;
    }
}

#[inline(always)]
fn quantize_block(src: &[f32], k: usize, params: &mut [RowParams], q: &mut [u8]) {
    let top = knobs().input_levels;
    for ((row, p), q) in src
        .chunks_exact(k)
        .zip(params.iter_mut())
        .zip(q.chunks_exact_mut(k))
    {
        *p = params_of(row, top);
        quantize_row(row, *p, top, q);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn quantize_block_avx2(src: &[f32], k: usize, params: &mut [RowParams], q: &mut [u8]) {
    quantize_block(src, k, params, q)
}

/// Quantizes the rows of `src` [M, K] into `q` [M, K] and `params` [M], in parallel.
pub fn quantize_rows(src: &[f32], k: usize, params: &mut [RowParams], q: &mut [u8]) {
    let m = params.len();
    assert_eq!(src.len(), m * k, "int8 input");
    assert_eq!(q.len(), m * k, "int8 codes");
    let avx2 = isa() != Isa::Plain;
    // Task i: rows [16 i, 16 i + 16), their parameters and their codes.
    for_each_chunk_pair_mut(params, ROWS_PER_TASK, q, ROWS_PER_TASK * k, &|i, p, q| {
        let r0 = i * ROWS_PER_TASK;
        let s = &src[r0 * k..(r0 + p.len()) * k];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { quantize_block_avx2(s, k, p, q) };
            return;
        }
        let _ = avx2;
        quantize_block(s, k, p, q)
    });
}

/// What [`dequantize_rows`] does after the bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Finish {
    pub gelu: bool,
    /// Add to the destination (a residual) instead of overwriting it.
    pub accumulate: bool,
}

/// e^x for x ≤ 0, branch-free: 2^n · e^r with |r| ≤ ln2/2, degree-6 polynomial; relative error
/// below 3e-7; arguments below −87 give e^−87 (≈ 1.6e−38).
#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    let x = x.max(-87.0);
    let n = (x * std::f32::consts::LOG2_E).round_ties_even();
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_5 + r * (0.008_333_6 + r * 0.001_393_3)))));
    p * f32::from_bits((((n as i32) + 127) as u32) << 23)
}

/// GELU through the model's erf (`layers.rs`) with [`exp_neg`].
#[inline(always)]
fn gelu(x: f32) -> f32 {
    gelu_erf_f32_with(x, exp_neg)
}

#[inline(always)]
fn dequantize_block(
    acc: &[i32],
    params: &[RowParams],
    c: &Channels,
    finish: Finish,
    dst: &mut [f32],
) {
    let n = c.scale.len();
    for ((a, p), o) in acc.chunks_exact(n).zip(params).zip(dst.chunks_exact_mut(n)) {
        let z = p.zero;
        for ((((o, &a), &t), &cs), &b) in o
            .iter_mut()
            .zip(a)
            .zip(&c.scale)
            .zip(&c.code_sum)
            .zip(&c.bias)
        {
            let mut y = (p.scale * t) * (a - z * cs) as f32 + b;
            if finish.gelu {
                y = gelu(y);
            }
            *o = if finish.accumulate { *o + y } else { y };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dequantize_block_avx2(
    acc: &[i32],
    params: &[RowParams],
    c: &Channels,
    finish: Finish,
    dst: &mut [f32],
) {
    dequantize_block(acc, params, c, finish, dst)
}

/// `dst` [M, N] from the int32 sums `acc` [M, N] of the rows quantized with `params`.
pub fn dequantize_rows(
    acc: &[i32],
    params: &[RowParams],
    c: &Channels,
    finish: Finish,
    dst: &mut [f32],
) {
    let n = c.scale.len();
    let m = params.len();
    assert_eq!(acc.len(), m * n, "int8 sums");
    assert_eq!(dst.len(), m * n, "int8 output");
    assert_eq!(c.bias.len(), n, "int8 bias");
    let avx2 = isa() != Isa::Plain;
    for_each_chunk_mut(dst, ROWS_PER_TASK * n, &|i, o| {
        let r0 = i * ROWS_PER_TASK;
        let rows = o.len() / n;
        let a = &acc[r0 * n..(r0 + rows) * n];
        let p = &params[r0..r0 + rows];
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: AVX2 and FMA were detected at run time.
            unsafe { dequantize_block_avx2(a, p, c, finish, o) };
            return;
        }
        let _ = avx2;
        dequantize_block(a, p, c, finish, o)
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_within_half_a_step() {
        let (n, k) = (5, 37);
        let w: Vec<f32> = (0..n * k)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let (all_codes, q) = quantize_weights(&w, vec![0.0; n], n, k);
        for j in 0..n {
            let row = &w[j * k..(j + 1) * k];
            let amax = row.iter().fold(0f32, |m, &x| m.max(x.abs()));
            assert!((q.scale[j] - amax / 63.0).abs() < 1e-7);
            let codes = &all_codes[j * k..(j + 1) * k];
            assert!(codes.iter().all(|&c| (-63..=63).contains(&c)));
            assert_eq!(q.code_sum[j], codes.iter().map(|&c| c as i32).sum::<i32>());
            for (&x, &c) in row.iter().zip(codes) {
                assert!((x - q.scale[j] * c as f32).abs() <= q.scale[j] * 0.5 + 1e-6);
            }
        }
        let x: Vec<f32> = (0..3 * k)
            .map(|i| (i as f32 * 0.37).sin() * 4.0 + 1.0)
            .collect();
        let mut params = vec![RowParams::default(); 3];
        let mut codes = vec![0u8; 3 * k];
        quantize_rows(&x, k, &mut params, &mut codes);
        for r in 0..3 {
            let p = params[r];
            for i in 0..k {
                let back = p.scale * (codes[r * k + i] as f32 - p.zero as f32);
                assert!(
                    (back - x[r * k + i]).abs() <= p.scale * 0.5 + 1e-5,
                    "{r} {i}"
                );
            }
        }
        // A constant-zero row gets scale 1 and codes 0.
        let mut p1 = vec![RowParams::default(); 1];
        let mut c1 = vec![7u8; 4];
        quantize_rows(&[0.0; 4], 4, &mut p1, &mut c1);
        assert_eq!(
            (p1[0], c1.as_slice()),
            (
                RowParams {
                    scale: 1.0,
                    zero: 0
                },
                &[0u8; 4][..]
            )
        );
        // A NaN takes code 0 and leaves its row's parameters to the other values.
        let mut p2 = vec![RowParams::default(); 2];
        let mut c2 = vec![7u8; 8];
        quantize_rows(
            &[f32::NAN, 1.0, -1.0, 0.0, 0.0, 1.0, -1.0, 0.0],
            4,
            &mut p2,
            &mut c2,
        );
        assert_eq!(p2[0], p2[1]);
        assert_eq!(c2[0], 0);
        assert_eq!(&c2[1..4], &c2[5..8]);
    }

    #[test]
    fn exp_and_gelu_match_the_library() {
        for i in 0..1740 {
            let x = -(i as f32) * 0.05;
            let (a, b) = (exp_neg(x), x.exp());
            assert!((a - b).abs() <= 3e-7 * b + 1e-38, "exp({x}) {a} vs {b}");
        }
        for i in -800..800 {
            let x = i as f32 * 0.01;
            let exact = 0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2));
            assert!((gelu(x) - exact).abs() < 1e-6, "gelu({x})");
        }
    }

    #[test]
    fn dequantized_sums_are_the_product_of_the_decoded_values() {
        let (m, k, n) = (19, 24, 7);
        let x: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.11).cos() * 3.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.23).sin()).collect();
        let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.1).collect();
        let (wcodes, qw) = quantize_weights(&w, bias.clone(), n, k);
        let mut params = vec![RowParams::default(); m];
        let mut codes = vec![0u8; m * k];
        quantize_rows(&x, k, &mut params, &mut codes);
        let mut acc = vec![0i32; m * n];
        for r in 0..m {
            for j in 0..n {
                acc[r * n + j] = (0..k)
                    .map(|i| codes[r * k + i] as i32 * wcodes[j * k + i] as i32)
                    .sum();
            }
        }
        for finish in [
            Finish {
                gelu: false,
                accumulate: false,
            },
            Finish {
                gelu: true,
                accumulate: false,
            },
            Finish {
                gelu: false,
                accumulate: true,
            },
        ] {
            let mut dst = vec![0.5f32; m * n];
            dequantize_rows(&acc, &params, &qw, finish, &mut dst);
            for r in 0..m {
                for j in 0..n {
                    // The decoded values' product, in f64.
                    let p = params[r];
                    let mut y: f64 = (0..k)
                        .map(|i| {
                            let xv = p.scale as f64 * (codes[r * k + i] as f64 - p.zero as f64);
                            xv * qw.scale[j] as f64 * wcodes[j * k + i] as f64
                        })
                        .sum::<f64>()
                        + bias[j] as f64;
                    if finish.gelu {
                        y = 0.5 * y * (1.0 + libm::erf(y / std::f64::consts::SQRT_2));
                    }
                    if finish.accumulate {
                        y += 0.5;
                    }
                    let got = dst[r * n + j] as f64;
                    assert!(
                        (got - y).abs() < 1e-4 * (1.0 + y.abs()),
                        "{r},{j}: {got} vs {y}"
                    );
                }
            }
        }
    }
}
