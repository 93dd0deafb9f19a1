//! bf16x3's operands: each f32 value x split into a high bf16 part h = bf16(x) and a low one
//! l = bf16(x − h), so that h + l holds 16 significant bits of x (relative error ≤ 2⁻¹⁷ instead
//! of bf16's 2⁻⁹). A matmul of rows laid out as `[h(x) | l(x) | h(x)]` (3·K values) against
//! weights laid out as `[h(w) | h(w) | l(w)]` sums h·h + l·h + h·l in f32: x·w less the l·l term
//! (≤ 2⁻¹⁸ of it) and the parts' own rounding, on the bf16 matrix units (`linear.rs`, type
//! `Bf16x3`). Rounding is to nearest even, as in [`to_bf16`]; a non-finite x gives a NaN low
//! part (inputs here are LayerNorm and GELU outputs, finite).
use half::bf16;

use crate::model::kernels::to_bf16;
use crate::model::parallel::for_each_chunk_mut;

/// Which part goes in each third of a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `[h | l | h]`: a matmul input row.
    Input,
    /// `[h | h | l]`: a weights row (one output channel's K weights).
    Weights,
}

/// Rows per parallel task.
const ROWS_PER_TASK: usize = 16;

/// Splits each row of `x` [M, K] into `dst` [M, 3·K] laid out as `layout` says.
pub fn split_rows(x: &[f32], k: usize, layout: Layout, dst: &mut [bf16]) {
    assert!(k > 0, "bf16x3 split of rows of 0 values");
    assert_eq!(x.len() * 3, dst.len(), "bf16x3 split destination");
    let chunk = ROWS_PER_TASK * 3 * k;
    #[cfg(target_arch = "x86_64")]
    let avx512 = std::is_x86_feature_detected!("avx512f");
    for_each_chunk_mut(dst, chunk, &|i, o| {
        let rows = o.len() / (3 * k);
        let x = &x[i * ROWS_PER_TASK * k..(i * ROWS_PER_TASK + rows) * k];
        for (x, o) in x.chunks_exact(k).zip(o.chunks_exact_mut(3 * k)) {
            #[cfg(target_arch = "x86_64")]
            if avx512 {
                // SAFETY: AVX-512F was detected at run time; `o` holds 3·len(x) values.
                unsafe { split_row_avx512(x, layout, o) };
                continue;
            }
            split_row(x, layout, o);
        }
    });
}

/// The two parts of `x`.
#[inline(always)]
pub fn parts(x: f32) -> (bf16, bf16) {
    let h = to_bf16(x);
    (h, to_bf16(x - h.to_f32()))
}

fn split_row(x: &[f32], layout: Layout, dst: &mut [bf16]) {
    let (first, second, third) = thirds(dst, x.len());
    split_into(x, layout, first, second, third);
}

/// A row's three thirds of `k` values each.
fn thirds(dst: &mut [bf16], k: usize) -> (&mut [bf16], &mut [bf16], &mut [bf16]) {
    let (first, rest) = dst.split_at_mut(k);
    let (second, third) = rest.split_at_mut(k);
    (first, second, third)
}

/// The parts of `x` into the thirds: h into `first`, and l into `second` (input rows) or
/// `third` (weights rows), h into the other.
fn split_into(
    x: &[f32],
    layout: Layout,
    first: &mut [bf16],
    second: &mut [bf16],
    third: &mut [bf16],
) {
    for (i, &v) in x.iter().enumerate() {
        let (h, l) = parts(v);
        first[i] = h;
        (second[i], third[i]) = match layout {
            Layout::Input => (l, h),
            Layout::Weights => (h, l),
        };
    }
}

/// [`split_row`] 16 values at a time (the rest by [`split_into`]).
///
/// # Safety
/// AVX-512F must be available; `dst` must hold 3·`x.len()` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn split_row_avx512(x: &[f32], layout: Layout, dst: &mut [bf16]) {
    use crate::model::kernels::Elem;
    use std::arch::x86_64::*;
    let whole = x.len() / 16 * 16;
    let (first, second, third) = thirds(dst, x.len());
    // l goes to the second third of an input row, the third of a weights row; h elsewhere.
    let l_in_second = layout == Layout::Input;
    for i in (0..whole).step_by(16) {
        let v = _mm512_loadu_ps(x.as_ptr().add(i));
        let hp = first.as_mut_ptr().add(i);
        <half::bf16 as Elem>::store16_avx512(hp, v);
        // h back in f32 (its 16 bits in the high half of each lane), then l = bf16(x − h).
        let h16 = _mm256_loadu_si256(hp as *const __m256i);
        let h = _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h16)));
        let (lp, other) = if l_in_second {
            (second.as_mut_ptr().add(i), third.as_mut_ptr().add(i))
        } else {
            (third.as_mut_ptr().add(i), second.as_mut_ptr().add(i))
        };
        <half::bf16 as Elem>::store16_avx512(lp, _mm512_sub_ps(v, h));
        _mm256_storeu_si256(other as *mut __m256i, h16);
    }
    split_into(
        &x[whole..],
        layout,
        &mut first[whole..],
        &mut second[whole..],
        &mut third[whole..],
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values across magnitudes and signs, with ties and bf16-exact ones among them.
    fn values(n: usize) -> Vec<f32> {
        let mut bits = 0x2545_f491u32;
        let mut v = vec![
            1.0f32,
            -2.5,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
            0.0,
            -0.0,
            1e-30,
        ];
        while v.len() < n {
            bits = bits.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let mantissa = (bits >> 9) as f32 / (1u32 << 23) as f32; // [0, 1)
            let exponent = ((bits & 0xff) as i32 % 40) - 20;
            let sign = if bits & 0x100 != 0 { -1.0 } else { 1.0 };
            v.push(sign * (1.0 + mantissa) * 2f32.powi(exponent));
        }
        v.truncate(n);
        v
    }

    #[test]
    fn the_two_parts_hold_sixteen_bits() {
        for x in values(5000) {
            let (h, l) = parts(x);
            let back = h.to_f32() + l.to_f32();
            assert!(
                (back - x).abs() <= x.abs() * 2f32.powi(-17),
                "{x:e}: h + l = {back:e}"
            );
            assert_eq!(h, to_bf16(x));
        }
    }

    /// Both layouts, the vector path against the scalar one (K = 37: two 16-lane blocks and
    /// a tail of 5), over more rows than one parallel task.
    #[test]
    fn rows_are_laid_out_as_named() {
        let (m, k) = (40usize, 37usize);
        let x = values(m * k);
        for layout in [Layout::Input, Layout::Weights] {
            let mut got = vec![bf16::ZERO; 3 * m * k];
            split_rows(&x, k, layout, &mut got);
            let mut want = vec![bf16::ZERO; 3 * m * k];
            for (x, o) in x.chunks_exact(k).zip(want.chunks_exact_mut(3 * k)) {
                split_row(x, layout, o);
            }
            assert_eq!(got, want, "{layout:?}");
            let row = &got[3 * k..6 * k]; // row 1
            for j in 0..k {
                let (h, l) = parts(x[k + j]);
                let expect = match layout {
                    Layout::Input => [h, l, h],
                    Layout::Weights => [h, h, l],
                };
                assert_eq!(
                    [row[j], row[k + j], row[2 * k + j]],
                    expect,
                    "{layout:?} {j}"
                );
            }
        }
    }
}
