//! One DINOv2 layer at inference on raw buffers, its four projections on oneDNN: the hidden
//! state x [M, D] (f32) is updated in place, and every intermediate lives in a [`Scratch`]
//! reused by every layer of one forward ([`run_layers`]).
//!
//! ```text
//! h   = LN1(x)                       (written in the matmul's input type)
//! qkv = h Wqkvᵀ + b                  (1/√d folded into the query weights; bf16 out in the
//!                                     bf16 path where the CPU has AVX512-BF16)
//! h   = attention(qkv)               (fused kernel, written in the input type: `attention.rs`,
//!                                     or `attention_bf16.rs` on bf16 dot products)
//! x  += h Woᵀ + b                    (LayerScale folded; the add is the matmul's sum post-op)
//! h   = LN2(x)
//! g   = GELU(h W1ᵀ + b)              (GELU in the epilogue; bf16 out in the bf16 path)
//! x  += g W2ᵀ + b                    (LayerScale folded; sum post-op)
//! ```
use candle_core::Tensor;
use half::bf16;

use super::linear::{DnnlLinear, Dst, Epilogue, MatmulType, Output, Src};
use crate::model::attention::attention_into;
use crate::model::attention_bf16::{self, Bf16Attention};
use crate::model::kernels::{layer_norm_into, Elem};

/// The f32 weights of one layer, already rewritten for inference (fused QKV, folded scales).
pub struct LayerWeights {
    pub norm1: (Tensor, Tensor),
    pub qkv: (Tensor, Tensor),
    pub out: (Tensor, Tensor),
    pub norm2: (Tensor, Tensor),
    pub fc1: (Tensor, Tensor),
    pub fc2: (Tensor, Tensor),
    pub eps: f64,
    pub heads: usize,
}

#[derive(Debug)]
pub struct OnednnLayer {
    ln1: (Vec<f32>, Vec<f32>),
    ln2: (Vec<f32>, Vec<f32>),
    eps: f32,
    qkv: DnnlLinear,
    out: DnnlLinear,
    fc1: DnnlLinear,
    fc2: DnnlLinear,
    heads: usize,
    ty: MatmulType,
    /// The bf16 path's attention kernel on bf16 inputs (`attention_bf16`, chosen once here),
    /// the QKV projection writing bf16 for it; `None`: the f32 kernel.
    bf16_attention: Option<Bf16Attention>,
}

/// The intermediates of a forward through the layers, grown as needed and reused by every
/// layer (one set per forward, not one per operation; callers that run many blocks of rows
/// keep one across them, [`run_layers_with`]).
#[derive(Default)]
pub struct Scratch {
    h32: Vec<f32>,
    h16: Vec<bf16>,
    qkv: Vec<f32>,
    qkv16: Vec<bf16>,
    g32: Vec<f32>,
    g16: Vec<bf16>,
}

/// `v` with exactly `len` values (contents unspecified).
fn sized<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
    if v.len() < len {
        v.resize(len, T::default());
    }
    &mut v[..len]
}

fn vec1(t: &Tensor) -> Result<Vec<f32>, String> {
    t.flatten_all()
        .and_then(|t| t.to_vec1())
        .map_err(|e| e.to_string())
}

impl OnednnLayer {
    pub fn new(w: &LayerWeights, ty: MatmulType) -> Result<Self, String> {
        let g_out = match ty {
            MatmulType::F32 => Output::F32,
            MatmulType::Bf16 => Output::Bf16,
        };
        let gelu = Epilogue {
            gelu: true,
            accumulate: false,
            output: g_out,
        };
        let lin = |(wt, b): &(Tensor, Tensor), e| DnnlLinear::new(wt, b, ty, e);
        let d = w.norm1.0.elem_count();
        let bf16_attention = (ty == MatmulType::Bf16 && w.heads > 0 && d.is_multiple_of(w.heads))
            .then(|| Bf16Attention::choose(d / w.heads))
            .flatten();
        let qkv_out = Epilogue {
            output: if bf16_attention.is_some() {
                Output::Bf16
            } else {
                Output::F32
            },
            ..Epilogue::PLAIN
        };
        Ok(Self {
            ln1: (vec1(&w.norm1.0)?, vec1(&w.norm1.1)?),
            ln2: (vec1(&w.norm2.0)?, vec1(&w.norm2.1)?),
            eps: w.eps as f32,
            qkv: lin(&w.qkv, qkv_out)?,
            out: lin(&w.out, Epilogue::RESIDUAL)?,
            fc1: lin(&w.fc1, gelu)?,
            fc2: lin(&w.fc2, Epilogue::RESIDUAL)?,
            heads: w.heads,
            ty,
            bf16_attention,
        })
    }

    /// The matmul kernel oneDNN chose for the projections (e.g. `brg:avx512_core_amx_bf16`).
    pub fn implementation(&self) -> &str {
        self.qkv.implementation()
    }

    /// Updates `x` [frames · tokens, D] in place.
    fn forward(
        &self,
        x: &mut [f32],
        frames: usize,
        tokens: usize,
        s: &mut Scratch,
    ) -> Result<(), String> {
        match self.ty {
            MatmulType::F32 => self.forward_typed::<f32>(x, frames, tokens, s),
            MatmulType::Bf16 => self.forward_typed::<bf16>(x, frames, tokens, s),
        }
    }

    fn forward_typed<T: Elem + Typed>(
        &self,
        x: &mut [f32],
        frames: usize,
        tokens: usize,
        s: &mut Scratch,
    ) -> Result<(), String> {
        let m = frames * tokens;
        let d = self.ln1.0.len();
        let (_, n_qkv) = self.qkv.dims();
        let (_, n_mlp) = self.fc1.dims();
        if x.len() != m * d {
            return Err(format!("layer input of {} values for {m} × {d}", x.len()));
        }
        let Scratch {
            h32,
            h16,
            qkv,
            qkv16,
            g32,
            g16,
        } = s;
        if let Some(kernel) = self.bf16_attention {
            let qkv = sized(qkv16, m * n_qkv);
            let h = sized(h16, m * d);
            layer_norm_into(x, &self.ln1.0, &self.ln1.1, self.eps, h);
            self.qkv.run(Src::Bf16(h), m, Dst::Bf16(qkv))?;
            attention_bf16::attention_bf16_into(qkv, h, frames, tokens, self.heads, kernel);
            self.out.run(Src::Bf16(h), m, Dst::F32(x))?;
        } else {
            let qkv = sized(qkv, m * n_qkv);
            let h = sized(T::pick(h32, h16), m * d);
            layer_norm_into(x, &self.ln1.0, &self.ln1.1, self.eps, h);
            self.qkv.run(T::src(h), m, Dst::F32(qkv))?;
            attention_into(qkv, h, frames, tokens, self.heads);
            self.out.run(T::src(h), m, Dst::F32(x))?;
        }
        let h = sized(T::pick(h32, h16), m * d);
        let g = sized(T::pick(g32, g16), m * n_mlp);
        layer_norm_into(x, &self.ln2.0, &self.ln2.1, self.eps, h);
        self.fc1.run(T::src(h), m, T::dst(g))?;
        self.fc2.run(T::src(g), m, Dst::F32(x))?;
        Ok(())
    }
}

/// Runs `layers` in turn over `x` [frames · tokens, D], in place, with one [`Scratch`].
pub fn run_layers(
    layers: &[OnednnLayer],
    x: &mut [f32],
    frames: usize,
    tokens: usize,
) -> Result<(), String> {
    run_layers_with(layers, x, frames, tokens, &mut Scratch::default())
}

/// [`run_layers`] with the caller's `scratch` (kept across calls, so that running many blocks
/// of rows allocates, and page-faults, the intermediates once).
pub fn run_layers_with(
    layers: &[OnednnLayer],
    x: &mut [f32],
    frames: usize,
    tokens: usize,
    scratch: &mut Scratch,
) -> Result<(), String> {
    for layer in layers {
        layer.forward(x, frames, tokens, scratch)?;
    }
    Ok(())
}

/// [`run_layers`] over a [B, L, D] tensor (a copy in and a copy out).
pub fn run_layers_on(layers: &[OnednnLayer], x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, l, d) = x.dims3()?;
    let mut v: Vec<f32> = x.flatten_all()?.to_vec1()?;
    run_layers(layers, &mut v, b, l).map_err(candle_core::Error::Msg)?;
    Tensor::from_vec(v, (b, l, d), x.device())
}

/// The matmul input type of a path, and its buffer in a [`Scratch`].
trait Typed: Sized {
    fn src(v: &[Self]) -> Src<'_>;
    fn dst(v: &mut [Self]) -> Dst<'_>;
    /// Of a pair of buffers, the one in this type.
    fn pick<'a>(v32: &'a mut Vec<f32>, v16: &'a mut Vec<bf16>) -> &'a mut Vec<Self>;
}

/// `Typed` for `$t`, whose `Src`/`Dst` variant is `$variant` and whose buffer is the `$which`
/// (0: f32, 1: bf16) of the pair.
macro_rules! typed {
    ($t:ty, $variant:ident, $which:tt) => {
        impl Typed for $t {
            fn src(v: &[Self]) -> Src<'_> {
                Src::$variant(v)
            }
            fn dst(v: &mut [Self]) -> Dst<'_> {
                Dst::$variant(v)
            }
            fn pick<'a>(v32: &'a mut Vec<f32>, v16: &'a mut Vec<bf16>) -> &'a mut Vec<Self> {
                (v32, v16).$which
            }
        }
    };
}

typed!(f32, F32, 0);
typed!(bf16, Bf16, 1);
