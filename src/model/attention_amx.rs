//! The bf16 attention's two products on AMX tiles (`tdpbf16ps`: a 16 × 16 f32 tile += a
//! 16 × 32 bf16 tile times a 32 × 16 bf16 tile, 8,192 multiply-adds per instruction), for CPUs
//! with AMX-BF16 (Sapphire Rapids and later). AVX512-BF16's `vdpbf16ps` (`attention_bf16.rs`)
//! does no more multiply-adds per cycle than f32 FMAs on these cores; the tiles do 16× more.
//!
//! Per frame and head, in a per-task scratch (padding rows and columns zero):
//!
//! ```text
//! q16 [Lq, d]      bf16   the queries copied out of the QKV rows (A tiles, 32 dims each)
//! kp  [d/2, Lk]    words  the keys' dim pairs transposed (B tiles, VNNI: 16 pairs × 16 keys)
//! p   [Lq, Lk]     f32    scores (C tiles stored), then the softmax
//! p16 [Lq, Lk2]    bf16   probabilities (A tiles, 32 keys each)
//! vp  [Lk2/2, d]   words  value rows interleaved in pairs (B tiles: 16 key pairs × 16 dims)
//! ```
//!
//! with Lq = Lk = L rounded up to 16 and Lk2 = L rounded up to 32. The tile instructions are
//! written as inline assembly (Rust's AMX intrinsics are not stable); each parallel task loads
//! its tile configuration and releases the tiles when it ends, so oneDNN's own AMX kernels,
//! which load theirs when they start, are unaffected. The permission to use the tile data
//! (Linux `arch_prctl(ARCH_REQ_XCOMP_PERM)`) is asked once.
use half::bf16;

use super::attention_bf16::{gather_key_pairs, interleave_values, softmax_rows_bf16, Rows};

/// Whether this CPU and OS run [`head`] (AMX-TILE and AMX-BF16, the tile state enabled by the
/// OS and permitted to this process, and `attention_bf16`'s AVX-512 features).
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid_count, _xgetbv};
    if !super::attention_bf16::available() {
        return false;
    }
    // CPUID leaf 7 exists on every CPU with AVX-512 (checked above).
    let leaf7 = __cpuid_count(7, 0);
    let (amx_bf16, amx_tile) = (leaf7.edx & (1 << 22) != 0, leaf7.edx & (1 << 24) != 0);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    // SAFETY: XGETBV is available where the OS enabled AVX-512 state (checked above).
    let xcr0 = unsafe { _xgetbv(0) };
    if xcr0 & (0b11 << 17) != (0b11 << 17) {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA) only changes this process's
    // permission to use the tile data; the syscall clobbers rcx and r11.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") 158i64 => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// Tokens at least this many take the tiles (shorter sequences, e.g. the temporal encoder's
/// 4 frames, would pad a 16-row tile mostly with zeros; the vector kernel serves them).
pub const MIN_TOKENS: usize = 16;

/// One frame's padded sizes (see the module's table).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Shape {
    pub l: usize,
    lq: usize,
    lk2: usize,
    pub heads: usize,
    pub d: usize,
}

impl Shape {
    pub fn new(l: usize, heads: usize, d: usize) -> Self {
        Shape {
            l,
            lq: l.div_ceil(16) * 16,
            lk2: l.div_ceil(32) * 32,
            heads,
            d,
        }
    }

    /// Scratch words (u32) of one task: q16, kp, p, p16, vp and one 16 × 16 f32 tile.
    pub fn scratch_words(&self) -> usize {
        let Shape { lq, lk2, d, .. } = *self;
        lq * d / 2 + (d / 2) * lq + lq * lq + lq * lk2 / 2 + (lk2 / 2) * d + 256
    }
}

/// The tile configuration (palette 1): tmm0 a C tile (16 rows × 16 f32), tmm1 an A tile, tmm2
/// a B tile (16 rows × 64 bytes each).
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// The tiles configured for [`head`] on this thread until dropped (then released).
pub(crate) struct Tiles(());

impl Tiles {
    /// # Safety
    /// [`available`] must be true.
    #[cfg(target_arch = "x86_64")]
    pub unsafe fn load() -> Self {
        std::arch::asm!("ldtilecfg [{0}]", in(reg) &CONFIG, options(nostack, readonly));
        Tiles(())
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the tiles were configured by `load`, which needed AMX.
        unsafe {
            std::arch::asm!("tilerelease", options(nostack, nomem))
        };
    }
}

/// C (tmm0) = 0.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn zero_c() {
    std::arch::asm!("tilezero tmm0", options(nostack, nomem));
}

/// C (tmm0) += A (16 rows at `a`, `a_stride` bytes apart) · B (16 rows at `b`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn mul_add(a: *const u8, a_stride: usize, b: *const u8, b_stride: usize) {
    std::arch::asm!(
        "tileloadd tmm1, [{a} + {sa}]",
        "tileloadd tmm2, [{b} + {sb}]",
        "tdpbf16ps tmm0, tmm1, tmm2",
        a = in(reg) a,
        sa = in(reg) a_stride,
        b = in(reg) b,
        sb = in(reg) b_stride,
        options(nostack, readonly),
    );
}

/// Stores C (tmm0) as 16 rows of 16 f32 at `c`, `stride` bytes apart.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store_c(c: *mut u8, stride: usize) {
    std::arch::asm!(
        "tilestored [{c} + {s}], tmm0",
        c = in(reg) c,
        s = in(reg) stride,
        options(nostack),
    );
}

/// One frame × head `h`: `src` the frame's [L, 3, H, d] block (bf16), `dst` its [L, H, d]
/// block. `scratch` (at least `s.scratch_words()`) must have been zeroed when made and used
/// only for frames of this shape (its padding is never written).
///
/// # Safety
/// [`available`] must be true, the tiles loaded on this thread ([`Tiles::load`]), `d` a
/// multiple of 32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn head(src: &[bf16], dst: &mut [bf16], scratch: &mut [u32], s: Shape, h: usize) {
    use std::arch::x86_64::*;
    let Shape {
        l,
        lq,
        lk2,
        heads,
        d,
    } = s;
    let row = 3 * heads * d;
    let words = d / 2;
    assert!(d.is_multiple_of(32) && l > 0 && src.len() >= l * row);
    assert!(dst.len() >= l * heads * d && scratch.len() >= s.scratch_words());
    assert!(16 * row * 2 <= i32::MAX as usize);
    let (q16, rest) = scratch.split_at_mut(lq * d / 2);
    let (kp, rest) = rest.split_at_mut(words * lq);
    let (p, rest) = rest.split_at_mut(lq * lq);
    let (p16, rest) = rest.split_at_mut(lq * lk2 / 2);
    let (vp, ctile) = rest.split_at_mut((lk2 / 2) * d);
    let sp = src.as_ptr();

    // Queries: rows < L copied (d bf16 each); rows ≥ L stay zero.
    for i in 0..l {
        std::ptr::copy_nonoverlapping(
            sp.add(i * row + h * d),
            (q16.as_mut_ptr() as *mut half::bf16).add(i * d),
            d,
        );
    }

    // Keys: word w (dims 2w, 2w + 1) of key j to kp[w, j]; columns ≥ L stay zero.
    let keys = Rows {
        l,
        row,
        offset: heads * d + h * d,
        d,
    };
    gather_key_pairs(sp, keys, kp.as_mut_ptr(), lq);

    // Scores [Lq, Lq] = Q · Kᵀ, 16 × 16 tiles, 32 dims per step.
    let (qb, kb, pb) = (
        q16.as_ptr() as *const u8,
        kp.as_ptr() as *const u8,
        p.as_mut_ptr() as *mut u8,
    );
    for qi in 0..lq / 16 {
        for n in 0..lq / 16 {
            zero_c();
            for st in 0..d / 32 {
                mul_add(
                    qb.add((qi * 16 * d + 32 * st) * 2),
                    d * 2,
                    kb.add((16 * st * lq + 16 * n) * 4),
                    lq * 4,
                );
            }
            store_c(pb.add((qi * 16 * lq + 16 * n) * 4), lq * 4);
        }
    }

    // Softmax of the L real rows over the L real keys, rounded to bf16 (padding keys 0);
    // values interleaved in pairs (pairs ≥ ⌈L/2⌉ stay zero).
    let pf = p.as_mut_ptr() as *mut f32;
    softmax_rows_bf16(pf, lq, lq, l, p16.as_mut_ptr() as *mut u16, lk2);
    let values = Rows {
        l,
        row,
        offset: 2 * heads * d + h * d,
        d,
    };
    interleave_values(sp, values, vp.as_mut_ptr());

    // Context [Lq, d] = P · V, 16 × 16 tiles, 32 keys per step; rows < L rounded into dst.
    let (p16b, vb, cb) = (
        p16.as_ptr() as *const u8,
        vp.as_ptr() as *const u8,
        ctile.as_mut_ptr() as *mut u8,
    );
    let dp = dst.as_mut_ptr();
    for qi in 0..lq / 16 {
        for c in 0..d / 16 {
            zero_c();
            for t in 0..lk2 / 32 {
                mul_add(
                    p16b.add((qi * 16 * lk2 + 32 * t) * 2),
                    lk2 * 2,
                    vb.add((16 * t * d + 16 * c) * 4),
                    d * 4,
                );
            }
            store_c(cb, 64);
            for r in 0..16 {
                let i = qi * 16 + r;
                if i < l {
                    let v = _mm512_loadu_ps((cb as *const f32).add(16 * r));
                    let o: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
                    _mm256_storeu_si256(dp.add(i * heads * d + h * d + 16 * c) as *mut _, o);
                }
            }
        }
    }
}
