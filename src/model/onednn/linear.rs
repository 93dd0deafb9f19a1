//! `y = act(x Wᵀ + b)` (optionally `y += …`, the residual) through oneDNN's matmul, on raw
//! row-major buffers: in f32, or with bf16 inputs and weights accumulated in f32 (AMX-BF16 tiles
//! where the CPU has them, AVX512-BF16 otherwise). Bias, GELU and the residual add run in the
//! matmul's epilogue (post-ops), so none of them is a pass of its own. In int8 (f32 in and out,
//! `int8.rs`) each block of rows is quantized, multiplied into int32 sums by oneDNN, and turned
//! back into f32 with the bias, GELU and residual in one pass, before the next block starts.
//! In bf16x3 (f32 in and out, `split.rs`) the rows are split into high and low bf16 parts and
//! multiplied, over 3·K, against the weights' parts by bf16 matmuls whose f32 epilogue is the
//! f32 layer's.
//!
//! Weights are converted and reordered once, at load, into the layout the kernel wants. Rows run
//! in blocks of [`ROW_BLOCK`] through one primitive built for that M, and the rest in one block
//! of the next multiple of [`TAIL_ROWS`] (its own primitive, built on first use; at most
//! ROW_BLOCK / TAIL_ROWS of them): runtime-M kernels are several times slower here, and padding
//! the rest to a whole block wasted up to a third of a chunk's work. Every block uses the
//! same weights layout and K loop, so a row's result does not depend on the rows around it.
use std::ffi::c_void;
use std::sync::{Arc, Mutex};

use candle_core::Tensor;
use half::bf16;

use super::ffi::*;
use super::int8::{self, Channels, Finish, RowParams};
use super::split;
use crate::model::kernels::to_bf16;

/// The number types of a [`DnnlLinear`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulType {
    /// f32 inputs, weights and accumulation.
    F32,
    /// bf16 inputs and weights, f32 accumulation.
    Bf16,
    /// f32 in and out; inside, u8 rows (a scale and zero point each) times s8 weights (7 bits,
    /// a scale per output channel), int32 sums (`int8.rs`).
    Int8,
    /// f32 in and out; inside, each row split into `[h | l | h]` bf16 parts against weights
    /// `[h | h | l]` (`split.rs`), one bf16 matmul over 3·K, f32 accumulation and epilogue.
    Bf16x3,
}

/// The output type of a [`DnnlLinear`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    F32,
    /// bf16, for a matmul whose only consumer is another bf16 matmul (no rounding on the way).
    Bf16,
}

/// What runs after the matmul and bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Epilogue {
    /// GELU (erf).
    pub gelu: bool,
    /// Add the result to the destination's values (a residual connection) instead of
    /// overwriting them; f32 output only.
    pub accumulate: bool,
    pub output: Output,
}

impl Epilogue {
    pub const PLAIN: Epilogue = Epilogue {
        gelu: false,
        accumulate: false,
        output: Output::F32,
    };
    pub const RESIDUAL: Epilogue = Epilogue {
        gelu: false,
        accumulate: true,
        output: Output::F32,
    };
}

/// Rows per full block. Chosen by measurement (`A2R_ROW_BLOCK=… a2r bench --precision f32,bf16
/// --trajectories 80 --chunk 32 --frame-encoder-only`, the default model, one session): 256,
/// 512, 1,024 and 2,048 rows gave 175, 243, 165 and 160 bf16 frames/s.
pub const ROW_BLOCK: usize = 512;
/// The rest of the rows after the full blocks is padded to a multiple of this.
pub const TAIL_ROWS: usize = 64;

/// The rows per full block: `A2R_ROW_BLOCK` (a multiple of TAIL_ROWS; the knob of the
/// measurement above) or [`ROW_BLOCK`].
pub fn row_block() -> usize {
    static B: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *B.get_or_init(|| {
        std::env::var("A2R_ROW_BLOCK")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&v| v > 0 && v % TAIL_ROWS == 0)
            .unwrap_or(ROW_BLOCK)
    })
}

/// A matmul input: [M, K] row-major.
#[derive(Clone, Copy)]
pub enum Src<'a> {
    F32(&'a [f32]),
    Bf16(&'a [bf16]),
}

/// A matmul output: [M, N] row-major.
pub enum Dst<'a> {
    F32(&'a mut [f32]),
    Bf16(&'a mut [bf16]),
}

/// One primitive, for blocks of `rows` rows.
struct Block {
    pd: PrimitiveDesc<'static>,
    prim: Handle,
    src_md: Md,
    dst_md: Md,
}

// SAFETY: a oneDNN primitive and its descriptors may be executed from any thread (each
// execution uses the calling thread's own stream).
unsafe impl Send for Block {}
unsafe impl Sync for Block {}

impl Drop for Block {
    fn drop(&mut self) {
        // SAFETY: created by primitive_create, destroyed once.
        unsafe {
            (self.pd.dnnl.api.primitive_destroy)(self.prim);
        }
    }
}

/// A linear layer on oneDNN. The `'static` lifetimes borrow the process-wide library, which is
/// never dropped.
pub struct DnnlLinear {
    k: usize,
    n: usize,
    ty: MatmulType,
    epilogue: Epilogue,
    /// The full blocks' primitive: its weights layout, chosen by oneDNN, is every block's.
    full: Arc<Block>,
    weights: Memory<'static>,
    finishing: Finishing,
    /// Index 0: full blocks; index i ≥ 1: blocks of i·TAIL_ROWS rows.
    blocks: Mutex<Vec<Option<Arc<Block>>>>,
    implementation: String,
}

/// How a layer's bias (and in int8 its weights' scales) reach the output.
enum Finishing {
    /// In oneDNN's epilogue (f32, bf16): the bias's descriptor, its memory, and the values the
    /// memory points into (kept alive for it).
    Onednn {
        md: Md,
        memory: Memory<'static>,
        _values: Vec<f32>,
    },
    /// In int8's own pass (`int8::dequantize_rows`; the codes themselves live in `weights`).
    Int8(Channels),
}

impl Finishing {
    /// The bias descriptor oneDNN's primitives take (null for int8: no bias there).
    fn bias_md(&self) -> MdPtr {
        match self {
            Finishing::Onednn { md, .. } => md.ptr(),
            Finishing::Int8(_) => std::ptr::null(),
        }
    }
}

// SAFETY: the handles are oneDNN objects usable from any thread; streams are per thread.
unsafe impl Send for DnnlLinear {}
unsafe impl Sync for DnnlLinear {}

impl std::fmt::Debug for DnnlLinear {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DnnlLinear")
            .field("k", &self.k)
            .field("n", &self.n)
            .field("type", &self.ty)
            .field("epilogue", &self.epilogue)
            .field("implementation", &self.implementation)
            .finish()
    }
}

/// The source type of the oneDNN matmul of `ty`.
fn src_dt(ty: MatmulType) -> std::ffi::c_int {
    match ty {
        MatmulType::F32 => DT_F32,
        MatmulType::Bf16 | MatmulType::Bf16x3 => DT_BF16,
        MatmulType::Int8 => DT_U8,
    }
}

/// The K of the oneDNN matmul of a layer of type `ty` with `k` input features.
fn kernel_k(ty: MatmulType, k: usize) -> usize {
    match ty {
        MatmulType::Bf16x3 => 3 * k,
        _ => k,
    }
}

/// The weights type of the oneDNN matmul of `ty`.
fn weights_dt(ty: MatmulType) -> std::ffi::c_int {
    match ty {
        MatmulType::Int8 => DT_S8,
        other => src_dt(other),
    }
}

/// The destination type of the oneDNN matmul of `ty` with epilogue `e`.
fn dst_dt(ty: MatmulType, e: Epilogue) -> std::ffi::c_int {
    match (ty, e.output) {
        (MatmulType::Int8, _) => DT_S32,
        (_, Output::F32) => DT_F32,
        (_, Output::Bf16) => DT_BF16,
    }
}

/// What oneDNN's own epilogue does for a layer of type `ty` (int8: nothing; its pass does it).
fn kernel_epilogue(ty: MatmulType, e: Epilogue) -> Epilogue {
    match ty {
        MatmulType::Int8 => Epilogue::PLAIN,
        _ => e,
    }
}

thread_local! {
    /// Int8's per-thread scratch: one block's codes, sums and row parameters.
    static INT8_SCRATCH: std::cell::RefCell<(Vec<u8>, Vec<i32>, Vec<RowParams>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
    /// Bf16x3's per-thread scratch: a call's split rows.
    static SPLIT_SCRATCH: std::cell::RefCell<Vec<bf16>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

impl DnnlLinear {
    /// From an f32 weight [N, K] (candle's `Linear` layout) and bias [N].
    pub fn new(
        weight: &Tensor,
        bias: &Tensor,
        ty: MatmulType,
        epilogue: Epilogue,
    ) -> Result<Self, String> {
        let d = super::library(ty)?;
        if epilogue.accumulate && epilogue.output != Output::F32 {
            return Err("a residual matmul writes f32".into());
        }
        if ty != MatmulType::Bf16 && epilogue.output != Output::F32 {
            return Err(format!("a {ty:?} matmul writes f32"));
        }
        let e = |e: candle_core::Error| e.to_string();
        let (n, k) = weight.dims2().map_err(e)?;
        let mut w: Vec<f32> = weight.flatten_all().and_then(|t| t.to_vec1()).map_err(e)?;
        let bias: Vec<f32> = bias.to_vec1().map_err(e)?;
        if bias.len() != n {
            return Err(format!("bias of {} for {n} outputs", bias.len()));
        }
        let mut w16: Vec<bf16> = match ty {
            MatmulType::Bf16 => w.iter().map(|&x| to_bf16(x)).collect(),
            MatmulType::Bf16x3 => {
                let mut parts = vec![bf16::ZERO; 3 * w.len()];
                split::split_rows(&w, k, split::Layout::Weights, &mut parts);
                parts
            }
            _ => Vec::new(),
        };
        // Int8: the codes go to oneDNN (below), the channels to the finishing pass.
        let (mut codes, channels) = match ty {
            MatmulType::Int8 => {
                let (codes, channels) = int8::quantize_weights(&w, bias.clone(), n, k);
                (codes, Some(channels))
            }
            _ => (Vec::new(), None),
        };
        let plain_ptr = match ty {
            MatmulType::Bf16 | MatmulType::Bf16x3 => w16.as_mut_ptr() as *mut c_void,
            MatmulType::Int8 => codes.as_mut_ptr() as *mut c_void,
            MatmulType::F32 => w.as_mut_ptr() as *mut c_void,
        };
        let (kk, nn) = (kernel_k(ty, k) as i64, n as i64);
        // The weights as oneDNN's B [K, N]: candle's [N, K] row-major is B column-major (`ba`).
        let plain = d.md(&[kk, nn], weights_dt(ty), d.tag_ba())?;
        let any = d.md(&[kk, nn], weights_dt(ty), TAG_ANY)?;
        let bias_md = match channels.is_some() {
            true => None,
            false => Some(d.md(&[1, nn], DT_F32, TAG_AB)?),
        };
        let bias_ptr = bias_md.as_ref().map_or(std::ptr::null(), |m| m.ptr());
        let full = Arc::new(block(
            d,
            row_block(),
            kernel_k(ty, k),
            n,
            ty,
            epilogue,
            any.ptr(),
            bias_ptr,
        )?);
        let implementation = full.pd.implementation();
        // The pd's weights descriptor lives as long as the pd, which `full` keeps.
        let weights_md = full.pd.weights_md();
        // Reorder the plain weights into the kernel's layout, once.
        let weights = d.memory(weights_md, usize::MAX as *mut c_void)?; // DNNL_MEMORY_ALLOCATE
        d.reorder(plain.ptr(), plain_ptr, weights_md, &weights)?;
        drop(codes); // reordered into `weights`
        let finishing = match (channels, bias_md) {
            (Some(c), _) => Finishing::Int8(c),
            (None, Some(md)) => Finishing::Onednn {
                memory: d.memory(md.ptr(), bias.as_ptr() as *mut c_void)?,
                md,
                _values: bias,
            },
            (None, None) => return Err("a matmul without bias descriptor or channels".into()),
        };
        let mut blocks: Vec<Option<Arc<Block>>> =
            (0..=row_block() / TAIL_ROWS).map(|_| None).collect();
        blocks[0] = Some(full.clone());
        Ok(Self {
            k,
            n,
            ty,
            epilogue,
            full,
            weights,
            finishing,
            blocks: Mutex::new(blocks),
            implementation,
        })
    }

    /// The oneDNN kernel chosen (e.g. `brg:avx512_core_amx_bf16`).
    pub fn implementation(&self) -> &str {
        &self.implementation
    }

    /// (K, N): input and output features.
    pub fn dims(&self) -> (usize, usize) {
        (self.k, self.n)
    }

    /// Primitives built so far: the full block's, and one per tail size met.
    pub fn primitives(&self) -> usize {
        self.blocks
            .lock()
            .map(|b| b.iter().filter(|b| b.is_some()).count())
            .unwrap_or(0)
    }

    /// The primitive for blocks of `rows` rows (ROW_BLOCK, or a multiple of TAIL_ROWS).
    fn block(&self, rows: usize) -> Result<Arc<Block>, String> {
        let index = if rows == row_block() {
            0
        } else {
            rows / TAIL_ROWS
        };
        let mut blocks = self
            .blocks
            .lock()
            .map_err(|_| "matmul blocks poisoned".to_string())?;
        if let Some(b) = &blocks[index] {
            return Ok(b.clone());
        }
        let d = super::library(self.ty)?;
        // The full block's pd, which owns this descriptor, lives as long as `self`.
        let weights_md = self.full.pd.weights_md();
        let b = Arc::new(block(
            d,
            rows,
            kernel_k(self.ty, self.k),
            self.n,
            self.ty,
            self.epilogue,
            weights_md,
            self.finishing.bias_md(),
        )?);
        blocks[index] = Some(b.clone());
        Ok(b)
    }

    fn run_block(&self, b: &Block, src: *const c_void, dst: *mut c_void) -> Result<(), String> {
        let d = b.pd.dnnl;
        let src_mem = d.memory(b.src_md.ptr(), src as *mut c_void)?;
        let dst_mem = d.memory(b.dst_md.ptr(), dst)?;
        let mut args = vec![
            ExecArg {
                arg: ARG_SRC,
                memory: src_mem.mem,
            },
            ExecArg {
                arg: ARG_WEIGHTS,
                memory: self.weights.mem,
            },
            ExecArg {
                arg: ARG_DST,
                memory: dst_mem.mem,
            },
        ];
        if let Finishing::Onednn { memory, .. } = &self.finishing {
            args.push(ExecArg {
                arg: ARG_BIAS,
                memory: memory.mem,
            });
        }
        d.execute(b.prim, &args)
    }

    /// Runs `m` rows of `src` into `dst` (which holds the residual when the epilogue
    /// accumulates). The input type must be the layer's; the output type its epilogue's.
    pub fn run(&self, src: Src<'_>, m: usize, dst: Dst<'_>) -> Result<(), String> {
        let (k, n) = (self.k, self.n);
        let src_len = match src {
            Src::F32(s) => s.len(),
            Src::Bf16(s) => s.len(),
        };
        let dst_len = match &dst {
            Dst::F32(s) => s.len(),
            Dst::Bf16(s) => s.len(),
        };
        if src_len != m * k || dst_len != m * n {
            return Err(format!(
                "matmul of {m} rows: input {src_len} values for K = {k}, output {dst_len} for N = {n}"
            ));
        }
        match (self.ty, src, self.epilogue.output, dst) {
            (MatmulType::F32, Src::F32(s), Output::F32, Dst::F32(o)) => self.rows(s, m, o),
            (MatmulType::Bf16, Src::Bf16(s), Output::F32, Dst::F32(o)) => self.rows(s, m, o),
            (MatmulType::Bf16, Src::Bf16(s), Output::Bf16, Dst::Bf16(o)) => self.rows(s, m, o),
            (MatmulType::Int8, Src::F32(s), Output::F32, Dst::F32(o)) => self.rows_int8(s, m, o),
            (MatmulType::Bf16x3, Src::F32(s), Output::F32, Dst::F32(o)) => self.rows_split(s, m, o),
            _ => Err(format!(
                "matmul {:?} with {:?}: wrong input or output type",
                self.ty, self.epilogue
            )),
        }
    }

    /// `m` rows of the kernel's input `src` (rows of [`kernel_k`] values: bf16x3's split
    /// parts) into `dst`, block by block, a padded block through padded copies.
    fn rows<S: Copy + Default, D: Copy + Default>(
        &self,
        src: &[S],
        m: usize,
        dst: &mut [D],
    ) -> Result<(), String> {
        let (k, n) = (kernel_k(self.ty, self.k), self.n);
        for (r0, rows, padded) in row_blocks(m) {
            let b = self.block(padded)?;
            let (src, dst) = (
                &src[r0 * k..(r0 + rows) * k],
                &mut dst[r0 * n..(r0 + rows) * n],
            );
            if rows == padded {
                self.run_block(
                    &b,
                    src.as_ptr() as *const c_void,
                    dst.as_mut_ptr() as *mut c_void,
                )?;
                continue;
            }
            let mut s = vec![S::default(); padded * k];
            s[..rows * k].copy_from_slice(src);
            let mut o = vec![D::default(); padded * n];
            if self.epilogue.accumulate {
                o[..rows * n].copy_from_slice(dst);
            }
            self.run_block(
                &b,
                s.as_ptr() as *const c_void,
                o.as_mut_ptr() as *mut c_void,
            )?;
            dst.copy_from_slice(&o[..rows * n]);
        }
        Ok(())
    }
}

/// The blocks `m` rows run in, as (first row, rows, rows of its primitive): full blocks of
/// [`row_block`] rows, then the rest in one block padded to a multiple of [`TAIL_ROWS`].
fn row_blocks(m: usize) -> impl Iterator<Item = (usize, usize, usize)> {
    let block = row_block();
    (0..m.div_ceil(block)).map(move |i| {
        let (r0, rows) = (i * block, block.min(m - i * block));
        let padded = if rows == block {
            block
        } else {
            rows.div_ceil(TAIL_ROWS) * TAIL_ROWS
        };
        (r0, rows, padded)
    })
}

impl DnnlLinear {
    /// Int8: each block of rows (as in [`Self::rows`]) quantized, multiplied into int32 sums
    /// and finished into `dst` before the next block starts.
    fn rows_int8(&self, src: &[f32], m: usize, dst: &mut [f32]) -> Result<(), String> {
        let Finishing::Int8(channels) = &self.finishing else {
            return Err("int8 matmul without quantized weights".into());
        };
        let (k, n) = (self.k, self.n);
        let finish = Finish {
            gelu: self.epilogue.gelu,
            accumulate: self.epilogue.accumulate,
        };
        INT8_SCRATCH.with(|scratch| {
            let mut scratch = scratch
                .try_borrow_mut()
                .map_err(|_| "int8 scratch in use".to_string())?;
            let (codes, sums, params) = &mut *scratch;
            for (r0, rows, padded) in row_blocks(m) {
                let b = self.block(padded)?;
                if codes.len() < padded * k {
                    codes.resize(padded * k, 0);
                }
                if sums.len() < padded * n {
                    sums.resize(padded * n, 0);
                }
                if params.len() < rows {
                    params.resize(rows, RowParams::default());
                }
                int8::quantize_rows(
                    &src[r0 * k..(r0 + rows) * k],
                    k,
                    &mut params[..rows],
                    &mut codes[..rows * k],
                );
                self.run_block(
                    &b,
                    codes.as_ptr() as *const c_void,
                    sums.as_mut_ptr() as *mut c_void,
                )?;
                int8::dequantize_rows(
                    &sums[..rows * n],
                    &params[..rows],
                    channels,
                    finish,
                    &mut dst[r0 * n..(r0 + rows) * n],
                );
            }
            Ok(())
        })
    }
}

impl DnnlLinear {
    /// Bf16x3: the rows split into their bf16 parts (in this thread's scratch), then
    /// multiplied over 3·K by [`Self::rows`].
    fn rows_split(&self, src: &[f32], m: usize, dst: &mut [f32]) -> Result<(), String> {
        let k = self.k;
        SPLIT_SCRATCH.with(|scratch| {
            let mut parts = scratch
                .try_borrow_mut()
                .map_err(|_| "bf16x3 scratch in use".to_string())?;
            if parts.len() < m * 3 * k {
                parts.resize(m * 3 * k, bf16::ZERO);
            }
            let parts = &mut parts[..m * 3 * k];
            split::split_rows(src, k, split::Layout::Input, parts);
            self.rows(parts, m, dst)
        })
    }
}

/// The matmul primitive for blocks of `rows` rows, with its source and destination layouts.
#[allow(clippy::too_many_arguments)]
fn block(
    d: &'static Dnnl,
    rows: usize,
    k: usize,
    n: usize,
    ty: MatmulType,
    epilogue: Epilogue,
    weights_md: MdPtr,
    bias_md: MdPtr,
) -> Result<Block, String> {
    let m = rows as i64;
    let src_md = d.md(&[m, k as i64], src_dt(ty), TAG_AB)?;
    let dst_md = d.md(&[m, n as i64], dst_dt(ty, epilogue), TAG_AB)?;
    let e = kernel_epilogue(ty, epilogue);
    let pd = d.matmul_pd(
        src_md.ptr(),
        weights_md,
        bias_md,
        dst_md.ptr(),
        e.gelu,
        e.accumulate,
    )?;
    let prim = pd.primitive()?;
    Ok(Block {
        pd,
        prim,
        src_md,
        dst_md,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn reference(x: &[f32], w: &Tensor, b: &Tensor, m: usize, epi: Epilogue) -> Vec<f32> {
        let (n, k) = w.dims2().expect("w");
        let x = Tensor::from_vec(x.to_vec(), (m, k), &Device::Cpu).expect("x");
        let y = x
            .matmul(&w.t().expect("t"))
            .and_then(|y| y.broadcast_add(b))
            .expect("y");
        let y = if epi.gelu {
            y.gelu_erf().expect("gelu")
        } else {
            y
        };
        let _ = n;
        y.flatten_all().and_then(|t| t.to_vec1()).expect("v")
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    }

    /// f32 through oneDNN gives candle's matmul; the residual epilogue adds to the destination;
    /// the rows that fill no whole block take a tail primitive, not a padded full block.
    #[test]
    fn f32_matches_candle_and_accumulates() {
        if super::super::f32_support().is_err() {
            return; // covered by tests/inference_paths.rs, which requires the library
        }
        let dev = Device::Cpu;
        let (n, k, m) = (96usize, 48usize, 700usize);
        let w = Tensor::randn(0f32, 0.2, (n, k), &dev).expect("w");
        let b = Tensor::randn(0f32, 0.2, n, &dev).expect("b");
        let x: Vec<f32> = Tensor::randn(0f32, 1.0, (m, k), &dev)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .expect("x");
        for epi in [
            Epilogue::PLAIN,
            Epilogue {
                gelu: true,
                ..Epilogue::PLAIN
            },
        ] {
            let lin = DnnlLinear::new(&w, &b, MatmulType::F32, epi).expect("linear");
            let mut y = vec![0f32; m * n];
            lin.run(Src::F32(&x), m, Dst::F32(&mut y)).expect("run");
            let want = reference(&x, &w, &b, m, epi);
            let d = max_diff(&y, &want);
            assert!(d < 1e-4, "{epi:?}: differs from candle by {d}");
            // 700 rows = one block of 512 + 188 rows in a block of 192.
            assert_eq!(lin.primitives(), 2);
        }
        let lin = DnnlLinear::new(&w, &b, MatmulType::F32, Epilogue::RESIDUAL).expect("res");
        let residual: Vec<f32> = (0..m * n).map(|i| (i % 7) as f32).collect();
        let mut y = residual.clone();
        lin.run(Src::F32(&x), m, Dst::F32(&mut y)).expect("run");
        let plain = reference(&x, &w, &b, m, Epilogue::PLAIN);
        let want: Vec<f32> = plain.iter().zip(&residual).map(|(p, r)| p + r).collect();
        let d = max_diff(&y, &want);
        assert!(d < 1e-4, "residual: differs by {d}");
        // Wrong types and sizes are refused, not run.
        let x16: Vec<bf16> = x.iter().map(|&v| to_bf16(v)).collect();
        assert!(lin.run(Src::Bf16(&x16), m, Dst::F32(&mut y)).is_err());
        assert!(lin.run(Src::F32(&x[..k]), m, Dst::F32(&mut y)).is_err());
    }

    /// A row's output must not depend on the rows around it (the batch it arrives in), in
    /// either type: full blocks and every tail size give the same bits.
    #[test]
    fn a_rows_result_does_not_depend_on_the_batch() {
        let dev = Device::Cpu;
        let (n, k) = (96usize, 48usize);
        let w = Tensor::randn(0f32, 0.2, (n, k), &dev).expect("w");
        let b = Tensor::randn(0f32, 0.2, n, &dev).expect("b");
        let x: Vec<f32> = Tensor::randn(0f32, 1.0, (700, k), &dev)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .expect("x");
        let x16: Vec<bf16> = x.iter().map(|&v| to_bf16(v)).collect();
        let cases = [
            (MatmulType::F32, Epilogue::PLAIN),
            (MatmulType::Int8, Epilogue::PLAIN),
            (MatmulType::Bf16x3, Epilogue::RESIDUAL),
            (MatmulType::Bf16, Epilogue::PLAIN),
            (
                MatmulType::Bf16,
                Epilogue {
                    gelu: true,
                    accumulate: false,
                    output: Output::Bf16,
                },
            ),
        ];
        for (ty, epi) in cases {
            if super::super::library(ty).is_err() {
                continue; // covered by tests/inference_paths.rs, which checks the CPU's flags
            }
            let lin = DnnlLinear::new(&w, &b, ty, epi).expect("linear");
            let run = |start: usize, len: usize| -> Vec<f32> {
                let src = match ty {
                    MatmulType::F32 | MatmulType::Int8 | MatmulType::Bf16x3 => {
                        Src::F32(&x[start * k..(start + len) * k])
                    }
                    MatmulType::Bf16 => Src::Bf16(&x16[start * k..(start + len) * k]),
                };
                match epi.output {
                    Output::F32 => {
                        let mut y = vec![0f32; len * n];
                        lin.run(src, len, Dst::F32(&mut y)).expect("run");
                        y
                    }
                    Output::Bf16 => {
                        let mut y = vec![bf16::ZERO; len * n];
                        lin.run(src, len, Dst::Bf16(&mut y)).expect("run");
                        y.iter().map(|v| v.to_f32()).collect()
                    }
                }
            };
            let all = run(0, 700);
            for (start, len) in [(0usize, 4usize), (300, 9), (5, 256), (650, 50), (100, 512)] {
                let part = run(start, len);
                let want = &all[start * n..(start + len) * n];
                let d = max_diff(&part, want);
                assert_eq!(d, 0.0, "{ty:?} {epi:?}: rows {start}..+{len} differ by {d}");
            }
            // Full blocks, and tails of 192, 64, 256 rows.
            assert_eq!(lin.primitives(), 4, "{ty:?}");
        }
    }

    /// Bf16x3 is f32-accurate: against sums in f64, its error is within a few times f32's and
    /// a small fraction of bf16's, in every epilogue (the residual added to the destination).
    #[test]
    fn bf16x3_is_as_accurate_as_f32() {
        if super::super::library(MatmulType::Bf16x3).is_err() {
            return; // covered by tests/inference_paths.rs, which checks the CPU's flags
        }
        let dev = Device::Cpu;
        let (n, k, m) = (96usize, 384usize, 700usize);
        let w = Tensor::randn(0f32, 0.2, (n, k), &dev).expect("w");
        let b = Tensor::randn(0f32, 0.2, n, &dev).expect("b");
        let x: Vec<f32> = Tensor::randn(0f32, 1.0, (m, k), &dev)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .expect("x");
        let wv: Vec<f32> = w.flatten_all().and_then(|t| t.to_vec1()).expect("wv");
        let bv: Vec<f32> = b.to_vec1().expect("bv");
        let exact: Vec<f64> = (0..m * n)
            .map(|i| {
                let (r, c) = (i / n, i % n);
                let dot: f64 = (0..k)
                    .map(|j| x[r * k + j] as f64 * wv[c * k + j] as f64)
                    .sum();
                dot + bv[c] as f64
            })
            .collect();
        let err = |y: &[f32], base: &[f32]| -> f64 {
            y.iter()
                .zip(base)
                .zip(&exact)
                .map(|((&y, &r), &e)| (y as f64 - r as f64 - e).abs())
                .fold(0f64, f64::max)
        };
        let residual: Vec<f32> = (0..m * n).map(|i| (i % 5) as f32 - 2.0).collect();
        let zeros = vec![0f32; m * n];
        let mut errors = Vec::new();
        for ty in [MatmulType::F32, MatmulType::Bf16x3, MatmulType::Bf16] {
            for epi in [Epilogue::PLAIN, Epilogue::RESIDUAL] {
                let lin = DnnlLinear::new(&w, &b, ty, epi).expect("linear");
                let base = if epi.accumulate { &residual } else { &zeros };
                let mut y = base.clone();
                match ty {
                    MatmulType::Bf16 => {
                        let x16: Vec<bf16> = x.iter().map(|&v| to_bf16(v)).collect();
                        lin.run(Src::Bf16(&x16), m, Dst::F32(&mut y)).expect("run")
                    }
                    _ => lin.run(Src::F32(&x), m, Dst::F32(&mut y)).expect("run"),
                }
                errors.push((ty, epi.accumulate, err(&y, base)));
            }
        }
        let of = |ty: MatmulType, acc: bool| {
            errors
                .iter()
                .find(|e| e.0 == ty && e.1 == acc)
                .map(|e| e.2)
                .expect("measured")
        };
        for acc in [false, true] {
            let (f, s, h) = (
                of(MatmulType::F32, acc),
                of(MatmulType::Bf16x3, acc),
                of(MatmulType::Bf16, acc),
            );
            eprintln!(
                "max error against f64, accumulate {acc}: f32 {f:e}, bf16x3 {s:e}, bf16 {h:e}"
            );
            // Sums of ~4 in size: f32 ≈ 1e-6, bf16 ≈ 1e-2, bf16x3 ≈ 2⁻¹⁶ of the products.
            assert!(
                s < 2e-4 && s < h / 50.0,
                "bf16x3 error {s:e}, f32 {f:e}, bf16 {h:e}"
            );
        }
    }

    /// Int8 through oneDNN gives exactly the integer sums of the codes, finished by the same
    /// pass (so no pair of u8 × s8 products saturated, even at codes 255 and ±63), and stays
    /// within the quantization's error of f32 in every epilogue.
    #[test]
    fn int8_sums_are_exact_and_close_to_f32() {
        use super::super::int8::{dequantize_rows, quantize_rows, quantize_weights};
        if super::super::f32_support().is_err() {
            return; // covered by tests/inference_paths.rs, which requires the library
        }
        let dev = Device::Cpu;
        let (n, k, m) = (96usize, 384usize, 700usize);
        let w = Tensor::randn(0f32, 0.2, (n, k), &dev).expect("w");
        let b = Tensor::randn(0f32, 0.2, n, &dev).expect("b");
        let mut x: Vec<f32> = Tensor::randn(0f32, 1.0, (m, k), &dev)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1())
            .expect("x");
        // Rows of large positive values (codes at 255 where the weights' are at ±63).
        for v in &mut x[..8 * k] {
            *v = v.abs() * 10.0;
        }
        let wv: Vec<f32> = w.flatten_all().and_then(|t| t.to_vec1()).expect("wv");
        let bv: Vec<f32> = b.to_vec1().expect("bv");
        let (wcodes, qw) = quantize_weights(&wv, bv, n, k);
        let mut params = vec![RowParams::default(); m];
        let mut codes = vec![0u8; m * k];
        quantize_rows(&x, k, &mut params, &mut codes);
        let acc: Vec<i32> = (0..m * n)
            .map(|i| {
                let (r, j) = (i / n, i % n);
                (0..k)
                    .map(|c| codes[r * k + c] as i32 * wcodes[j * k + c] as i32)
                    .sum()
            })
            .collect();
        let gelu = Epilogue {
            gelu: true,
            ..Epilogue::PLAIN
        };
        for epi in [Epilogue::PLAIN, gelu, Epilogue::RESIDUAL] {
            let lin = DnnlLinear::new(&w, &b, MatmulType::Int8, epi).expect("linear");
            let residual: Vec<f32> = (0..m * n).map(|i| (i % 7) as f32).collect();
            let mut y = residual.clone();
            lin.run(Src::F32(&x), m, Dst::F32(&mut y)).expect("run");
            let mut want = residual.clone();
            let finish = Finish {
                gelu: epi.gelu,
                accumulate: epi.accumulate,
            };
            dequantize_rows(&acc, &params, &qw, finish, &mut want);
            assert_eq!(
                max_diff(&y, &want),
                0.0,
                "{epi:?}: not the exact integer sums"
            );
            let mut f32_ref = reference(
                &x,
                &w,
                &b,
                m,
                Epilogue {
                    accumulate: false,
                    ..epi
                },
            );
            if epi.accumulate {
                for (v, r) in f32_ref.iter_mut().zip(&residual) {
                    *v += r;
                }
            }
            // Relative RMS error over the ordinary rows (quantization steps of about 1/255 of
            // a row's range and 1/63 of a channel's largest weight).
            let (mut se, mut ss) = (0f64, 0f64);
            for i in 8 * n..m * n {
                let e = (y[i] - f32_ref[i]) as f64;
                se += e * e;
                ss += (f32_ref[i] - if epi.accumulate { residual[i] } else { 0.0 }).powi(2) as f64;
            }
            let rel = (se / ss).sqrt();
            assert!(rel < 0.03, "{epi:?}: relative RMS error {rel} against f32");
        }
        // Wrong types are refused.
        let lin = DnnlLinear::new(&w, &b, MatmulType::Int8, Epilogue::PLAIN).expect("linear");
        let x16: Vec<bf16> = x.iter().map(|&v| to_bf16(v)).collect();
        let mut y = vec![0f32; m * n];
        assert!(lin.run(Src::Bf16(&x16), m, Dst::F32(&mut y)).is_err());
    }
}
