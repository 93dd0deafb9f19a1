//! The encoders' fast inference path on oneDNN (2.x, Debian's `libdnnl2`, or 3.x, e.g. the
//! pinned `onednn-cpu-gomp` wheel; loaded at run time, so the binary builds and runs without
//! it): linear layers whose bias, GELU and residual add run in the matmul's epilogue
//! (`linear.rs`), in f32 or in bf16 on this CPU's matrix units (AMX-BF16 tiles, or
//! AVX512-BF16) or in int8 (`int8.rs`: u8 rows times 7-bit weights, exact int32 sums) or in
//! bf16x3 (`split.rs`: f32 values as two bf16 parts, f32 accuracy on the bf16 units), and the
//! transformer layer built from them on raw buffers (`layer.rs`).
//!
//! `ffi.rs` holds the oneDNN C API of both major versions; `openmp.rs` how its threads wait.
mod ffi;
mod int8;
mod layer;
mod linear;
pub mod openmp;
mod split;

pub use int8::{knobs as int8_knobs, Int8Knobs};
pub use layer::{run_layers, run_layers_on, run_layers_with, LayerWeights, OnednnLayer, Scratch};
pub use linear::{DnnlLinear, Dst, Epilogue, MatmulType, Output, Src, ROW_BLOCK, TAIL_ROWS};

/// Whether the bf16 path can run here; `Err` says why not (no library, old version, no bf16
/// units). `Ok` names the library and the matrix units used.
pub fn bf16_support() -> Result<String, String> {
    let d = ffi::dnnl()?;
    let units = d.bf16_units.clone()?;
    Ok(format!("{} ({units})", d.version))
}

/// Whether the f32 oneDNN path can run here (the library, 2.5–2.x or 3.x); `Ok` names it.
pub fn f32_support() -> Result<String, String> {
    ffi::dnnl().map(|d| d.version.clone())
}

/// The library, where it can run matmuls of type `ty`.
fn library(ty: MatmulType) -> Result<&'static ffi::Dnnl, String> {
    let d = ffi::dnnl()?;
    if matches!(ty, MatmulType::Bf16 | MatmulType::Bf16x3) {
        d.bf16_units.clone()?;
    }
    Ok(d)
}
