//! Reduced-precision linear layers on this CPU's matrix units: bf16 × bf16 → f32 matrix
//! multiplications through oneDNN (`libdnnl.so.2`, Debian's `libdnnl2`, loaded at run time, so
//! the binary builds and runs without it), which uses AMX-BF16 tiles where the CPU has them
//! and AVX512-BF16 otherwise. Bias and GELU run in the matmul's epilogue (post-op).
//!
//! Weights are converted to bf16 and reordered once, at load, into the layout the AMX kernel
//! wants; rows run in fixed blocks of [`ROW_BLOCK`] through one primitive built for that M
//! (runtime-M kernels are several times slower here). Activations are rounded to bf16 (round
//! to nearest even) on the way in.
//!
//! `ffi.rs` holds the oneDNN API; this file the layer built on it.
mod ffi;

use std::ffi::{c_int, c_void};
use std::sync::{Arc, OnceLock};

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use half::bf16;

use ffi::*;

/// Whether the bf16 path can run here; `Err` says why not (no library, old version, no bf16
/// units). `Ok` names the library and the matrix units used.
pub fn bf16_support() -> Result<String, String> {
    dnnl().map(|d| d.description.clone())
}

/// Round to nearest even, as the hardware conversions do (NaN stays NaN).
#[inline(always)]
fn to_bf16(x: f32) -> bf16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    let nan = ((b >> 16) as u16) | 0x40;
    bf16::from_bits(if x.is_nan() { nan } else { rounded })
}

/// f32 → bf16 over a slice, in parallel.
pub fn round_to_bf16(src: &[f32]) -> Vec<bf16> {
    use rayon::prelude::*;
    let mut out = vec![bf16::ZERO; src.len()];
    out.par_chunks_mut(1 << 15)
        .zip(src.par_chunks(1 << 15))
        .for_each(|(o, i)| {
            for (o, &x) in o.iter_mut().zip(i) {
                *o = to_bf16(x);
            }
        });
    out
}

/// The output type of a [`Bf16Linear`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    F32,
    /// bf16, for a matmul whose only consumer is another bf16 matmul (no rounding on the way).
    Bf16,
}

/// Rows per matmul call: the kernels are built for this M, and a fixed M makes each row's
/// result independent of the batch around it. Chosen by measurement (`a2r bench --precision
/// reference,bf16 --trajectories 40 --chunk 32`, the default model, one session): 256 rows
/// 2.07× the reference path, 512 rows 2.78×, 1024 rows 2.61×.
pub const ROW_BLOCK: usize = 512;

/// `y = act(x Wᵀ + b)` with W in bf16 in the AMX layout; x [.., K] f32 or bf16.
/// The `'static` lifetimes borrow the process-wide library in `DNNL`, which is never dropped.
pub struct Bf16Linear {
    k: usize,
    n: usize,
    gelu: bool,
    output: Output,
    /// The matmul for blocks of [`ROW_BLOCK`] rows, and its source and destination layouts.
    pd: PrimitiveDesc<'static>,
    src_md: Box<MemDesc>,
    dst_md: Box<MemDesc>,
    /// Its primitive, built on first use.
    prim: OnceLock<Handle>,
    weights: Memory<'static>,
    bias: Memory<'static>,
    /// The f32 bias `bias` points into (kept alive for it).
    _bias_values: Vec<f32>,
    implementation: String,
}

// SAFETY: the handles are oneDNN objects usable from any thread; streams are per thread.
unsafe impl Send for Bf16Linear {}
unsafe impl Sync for Bf16Linear {}

impl std::fmt::Debug for Bf16Linear {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bf16Linear")
            .field("k", &self.k)
            .field("n", &self.n)
            .field("gelu", &self.gelu)
            .field("output", &self.output)
            .field("implementation", &self.implementation)
            .finish()
    }
}

impl Bf16Linear {
    /// From an f32 weight [N, K] (candle's `Linear` layout) and bias [N], with GELU (erf) in
    /// the epilogue when `gelu`.
    pub fn new(weight: &Tensor, bias: &Tensor, gelu: bool, output: Output) -> Result<Self, String> {
        let d = dnnl()?;
        let e = |e: candle_core::Error| e.to_string();
        let (n, k) = weight.dims2().map_err(e)?;
        let w: Vec<f32> = weight.flatten_all().and_then(|t| t.to_vec1()).map_err(e)?;
        let bias: Vec<f32> = bias.to_vec1().map_err(e)?;
        if bias.len() != n {
            return Err(format!("bias of {} for {n} outputs", bias.len()));
        }
        let mut w16 = round_to_bf16(&w);
        let (kk, nn) = (k as i64, n as i64);
        // The weights as oneDNN's B [K, N]: candle's [N, K] row-major is B column-major (`ba`).
        let plain = d.md(&[kk, nn], DT_BF16, TAG_BA)?;
        let any = d.md(&[kk, nn], DT_BF16, TAG_ANY)?;
        let bias_md = d.md(&[1, nn], DT_F32, TAG_AB)?;
        let m = ROW_BLOCK as i64;
        let src_md = d.md(&[m, kk], DT_BF16, TAG_AB)?;
        let dst_md = d.md(&[m, nn], out_dt(output), TAG_AB)?;
        let pd = d.matmul_pd(&src_md, &any, &bias_md, &dst_md, gelu)?;
        let implementation = pd.implementation();
        let wmd = pd.weights_md();
        // Reorder the plain bf16 weights into the kernel's layout, once.
        let weights = d.memory(
            // SAFETY: the pd outlives this use of its descriptor.
            unsafe { &*wmd },
            usize::MAX as *mut c_void, // DNNL_MEMORY_ALLOCATE
        )?;
        {
            let src_mem = d.memory(&plain, w16.as_mut_ptr() as *mut c_void)?;
            let mut rpd: Handle = std::ptr::null_mut();
            // SAFETY: valid descriptors and engine.
            check("reorder_pd_create", unsafe {
                (d.api.reorder_pd_create)(
                    &mut rpd,
                    &*plain,
                    d.engine,
                    wmd,
                    d.engine,
                    std::ptr::null_mut(),
                )
            })?;
            let rpd = PrimitiveDesc { dnnl: d, pd: rpd };
            let prim = rpd.primitive()?;
            let r = d.execute(
                prim,
                &[
                    ExecArg {
                        arg: ARG_SRC,
                        memory: src_mem.mem,
                    },
                    ExecArg {
                        arg: ARG_DST,
                        memory: weights.mem,
                    },
                ],
            );
            // SAFETY: created above, destroyed once.
            unsafe {
                (d.api.primitive_destroy)(prim);
            }
            r?;
        }
        let bias_mem = d.memory(&bias_md, bias.as_ptr() as *mut c_void)?;
        Ok(Self {
            k,
            n,
            gelu,
            output,
            pd,
            src_md,
            dst_md,
            prim: OnceLock::new(),
            weights,
            bias: bias_mem,
            _bias_values: bias,
            implementation,
        })
    }

    /// The oneDNN kernel chosen (e.g. `brg:avx512_core_amx_bf16`).
    pub fn implementation(&self) -> &str {
        &self.implementation
    }

    /// Primitives built so far: one, for blocks of [`ROW_BLOCK`] rows, whatever the row counts.
    pub fn primitives(&self) -> usize {
        usize::from(self.prim.get().is_some())
    }

    /// The primitive for blocks of [`ROW_BLOCK`] rows, built on first use.
    fn block_primitive(&self) -> Result<Handle, String> {
        if let Some(&p) = self.prim.get() {
            return Ok(p);
        }
        let made = self.pd.primitive()?;
        if let Err(lost) = self.prim.set(made) {
            // Another thread built it first: keep theirs.
            // SAFETY: created just above, destroyed once.
            unsafe {
                (self.pd.dnnl.api.primitive_destroy)(lost);
            }
        }
        self.prim
            .get()
            .copied()
            .ok_or_else(|| "bf16 matmul primitive missing".to_string())
    }

    /// One block: `src` ROW_BLOCK·K bf16 values, `dst` ROW_BLOCK·N outputs.
    fn run_block(&self, prim: Handle, src: *const bf16, dst: *mut c_void) -> Result<(), String> {
        let d = self.pd.dnnl;
        let src_mem = d.memory(&self.src_md, src as *mut c_void)?;
        let dst_mem = d.memory(&self.dst_md, dst)?;
        d.execute(
            prim,
            &[
                ExecArg {
                    arg: ARG_SRC,
                    memory: src_mem.mem,
                },
                ExecArg {
                    arg: ARG_WEIGHTS,
                    memory: self.weights.mem,
                },
                ExecArg {
                    arg: ARG_BIAS,
                    memory: self.bias.mem,
                },
                ExecArg {
                    arg: ARG_DST,
                    memory: dst_mem.mem,
                },
            ],
        )
    }

    /// `m` rows in blocks of ROW_BLOCK (the last one zero-padded): every row goes through
    /// the same kernel whatever else is in the batch, so its result does not depend on it.
    fn run_rows<T: Copy + Default>(&self, src: &[bf16], m: usize) -> Result<Vec<T>, String> {
        let p = self.block_primitive()?;
        let (k, n) = (self.k, self.n);
        let mut out = vec![T::default(); m * n];
        let full = m / ROW_BLOCK;
        for b in 0..full {
            let s = src[b * ROW_BLOCK * k..(b + 1) * ROW_BLOCK * k].as_ptr();
            let o = out[b * ROW_BLOCK * n..(b + 1) * ROW_BLOCK * n].as_mut_ptr();
            self.run_block(p, s, o as *mut c_void)?;
        }
        let rest = m - full * ROW_BLOCK;
        if rest > 0 {
            let mut s = vec![bf16::ZERO; ROW_BLOCK * k];
            s[..rest * k].copy_from_slice(&src[full * ROW_BLOCK * k..]);
            let mut o = vec![T::default(); ROW_BLOCK * n];
            self.run_block(p, s.as_ptr(), o.as_mut_ptr() as *mut c_void)?;
            out[full * ROW_BLOCK * n..].copy_from_slice(&o[..rest * n]);
        }
        Ok(out)
    }

    fn run(&self, src: &[bf16], m: usize) -> Result<CpuStorage, String> {
        Ok(match self.output {
            Output::F32 => CpuStorage::F32(self.run_rows::<f32>(src, m)?),
            Output::Bf16 => CpuStorage::BF16(self.run_rows::<bf16>(src, m)?),
        })
    }

    /// Applies the layer to `x` [.., K] (f32 or bf16, on the CPU).
    pub fn forward(self: &Arc<Self>, x: &Tensor) -> candle_core::Result<Tensor> {
        x.apply_op1_no_bwd(&Bf16MatmulOp(self.clone()))
    }
}

impl Drop for Bf16Linear {
    fn drop(&mut self) {
        if let Some(&p) = self.prim.get() {
            // SAFETY: created by primitive_create, destroyed once.
            unsafe {
                (self.pd.dnnl.api.primitive_destroy)(p);
            }
        }
    }
}

fn out_dt(o: Output) -> c_int {
    match o {
        Output::F32 => DT_F32,
        Output::Bf16 => DT_BF16,
    }
}

struct Bf16MatmulOp(Arc<Bf16Linear>);

impl CustomOp1 for Bf16MatmulOp {
    fn name(&self) -> &'static str {
        "a2r-onednn-bf16-linear"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let lin = &self.0;
        let dims = layout.shape().dims();
        let Some(&k) = dims.last() else {
            candle_core::bail!("bf16 linear: scalar input");
        };
        if k != lin.k {
            candle_core::bail!("bf16 linear: input has {k} features, the layer {}", lin.k);
        }
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("bf16 linear: contiguous input only");
        };
        let m = (end - start) / k;
        let out = match storage {
            CpuStorage::F32(v) => lin.run(&round_to_bf16(&v[start..end]), m),
            CpuStorage::BF16(v) => lin.run(&v[start..end], m),
            _ => candle_core::bail!("bf16 linear: f32 or bf16 input only"),
        }
        .map_err(candle_core::Error::Msg)?;
        let mut out_dims = dims.to_vec();
        if let Some(last) = out_dims.last_mut() {
            *last = lin.n;
        }
        Ok((out, Shape::from(out_dims)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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

    /// A row's output must not depend on the rows around it (the batch it arrives in).
    #[test]
    fn a_rows_result_does_not_depend_on_the_batch() {
        if bf16_support().is_err() {
            return; // covered by tests/inference_paths.rs, which checks the CPU's flags
        }
        let dev = Device::Cpu;
        let (n, k) = (96usize, 48usize);
        let w = Tensor::randn(0f32, 0.2, (n, k), &dev).expect("w");
        let b = Tensor::randn(0f32, 0.2, n, &dev).expect("b");
        for (gelu, out) in [(false, Output::F32), (true, Output::Bf16)] {
            let lin = Arc::new(Bf16Linear::new(&w, &b, gelu, out).expect("linear"));
            let x = Tensor::randn(0f32, 1.0, (700, k), &dev).expect("x");
            let all = lin
                .forward(&x)
                .and_then(|t| t.to_dtype(candle_core::DType::F32))
                .expect("all");
            for (start, len) in [(0usize, 4usize), (300, 9), (5, 256), (650, 50)] {
                let part = lin
                    .forward(&x.narrow(0, start, len).expect("narrow"))
                    .and_then(|t| t.to_dtype(candle_core::DType::F32))
                    .expect("part");
                let want = all.narrow(0, start, len).expect("rows");
                let d = (part - want)
                    .and_then(|t| t.abs())
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.max(0))
                    .and_then(|t| t.to_scalar::<f32>())
                    .expect("diff");
                assert_eq!(d, 0.0, "rows {start}..+{len} (gelu {gelu}) differ by {d}");
            }
            assert_eq!(lin.primitives(), 1);
        }
    }
}
