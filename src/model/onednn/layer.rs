//! One DINOv2 layer at inference on raw buffers, its four projections on oneDNN (f32, bf16,
//! int8 or bf16x3; int8 and bf16x3 projections read and write f32 like the f32 ones): the hidden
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
            MatmulType::Bf16 => Output::Bf16,
            MatmulType::F32 | MatmulType::Int8 | MatmulType::Bf16x3 => Output::F32,
        };
        let gelu = Epilogue {
            gelu: true,
            accumulate: false,
            output: g_out,
        };
        let knobs = super::int8::knobs();
        let lin = |name: &str, (wt, b): &(Tensor, Tensor), e| {
            let ty = if ty == MatmulType::Int8 && knobs.f32_projections.iter().any(|k| k == name) {
                MatmulType::F32
            } else {
                ty
            };
            DnnlLinear::new(wt, b, ty, e)
        };
        // Int8: each LayerNorm's per-channel scale moves into the matmul it feeds (below).
        let smooth = ty == MatmulType::Int8 && knobs.smooth;
        let (norm1, qkv_w) = if smooth {
            smooth_into(&w.norm1, &w.qkv).map_err(|e| e.to_string())?
        } else {
            (w.norm1.clone(), w.qkv.clone())
        };
        let (norm2, fc1_w) = if smooth {
            smooth_into(&w.norm2, &w.fc1).map_err(|e| e.to_string())?
        } else {
            (w.norm2.clone(), w.fc1.clone())
        };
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
            ln1: (vec1(&norm1.0)?, vec1(&norm1.1)?),
            ln2: (vec1(&norm2.0)?, vec1(&norm2.1)?),
            eps: w.eps as f32,
            qkv: lin("qkv", &qkv_w, qkv_out)?,
            out: lin("out", &w.out, Epilogue::RESIDUAL)?,
            fc1: lin("fc1", &fc1_w, gelu)?,
            fc2: lin("fc2", &w.fc2, Epilogue::RESIDUAL)?,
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
            // Int8 and bf16x3 layers take and give f32 (they quantize or split inside).
            MatmulType::F32 | MatmulType::Int8 | MatmulType::Bf16x3 => {
                self.forward_typed::<f32>(x, frames, tokens, s)
            }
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

/// SmoothQuant's migration (Xiao et al., 2023) with the LayerNorm as the activations' scale:
/// a LayerNorm output's channel k is about |γ_k| + |β_k| in size, so its rows' few large
/// channels would take most of a u8 row's 256 levels. Dividing γ_k and β_k by
/// s_k = √((|γ_k| + |β_k|) / max_n |W[n, k]|) and multiplying W's column k by s_k gives the
/// same product in exact arithmetic, with the channels' sizes evened out between the
/// activations and the weights. Returns the new (γ, β) and (W, b).
#[allow(clippy::type_complexity)]
fn smooth_into(
    norm: &(Tensor, Tensor),
    linear: &(Tensor, Tensor),
) -> candle_core::Result<((Tensor, Tensor), (Tensor, Tensor))> {
    let (g, b) = norm;
    let (w, bias) = linear;
    let gv: Vec<f32> = g.flatten_all()?.to_vec1()?;
    let bv: Vec<f32> = b.flatten_all()?.to_vec1()?;
    let wmax: Vec<f32> = w.abs()?.max(0)?.to_vec1()?;
    let s: Vec<f32> = gv
        .iter()
        .zip(&bv)
        .zip(&wmax)
        .map(|((g, b), w)| {
            let a = g.abs() + b.abs();
            if a > 0.0 && *w > 0.0 && (a / w).is_finite() {
                (a / w).sqrt()
            } else {
                1.0
            }
        })
        .collect();
    let st = Tensor::from_vec(s, gv.len(), g.device())?;
    let g2 = g.flatten_all()?.div(&st)?.reshape(g.shape())?;
    let b2 = b.flatten_all()?.div(&st)?.reshape(b.shape())?;
    let w2 = w.broadcast_mul(&st.unsqueeze(0)?)?;
    Ok(((g2, b2), (w2, bias.clone())))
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The folded LayerNorm and weights give the same product as the originals (exact in real
    /// arithmetic), with the LayerNorm's channel sizes evened out.
    #[test]
    fn smoothing_keeps_the_product_and_evens_the_channels() {
        let dev = Device::Cpu;
        let (d, n, m) = (16usize, 24usize, 5usize);
        let mut gamma: Vec<f32> = (0..d).map(|i| 0.5 + (i % 3) as f32 * 0.25).collect();
        gamma[3] = 12.0; // an outlier channel
        let beta: Vec<f32> = (0..d).map(|i| (i as f32 - 8.0) * 0.02).collect();
        let g = Tensor::from_vec(gamma.clone(), d, &dev).expect("g");
        let b = Tensor::from_vec(beta, d, &dev).expect("b");
        let w = Tensor::randn(0f32, 0.1, (n, d), &dev).expect("w");
        let bias = Tensor::randn(0f32, 0.1, n, &dev).expect("bias");
        let ((g2, b2), (w2, bias2)) =
            smooth_into(&(g.clone(), b.clone()), &(w.clone(), bias.clone())).expect("smooth");
        let z = Tensor::randn(0f32, 1.0, (m, d), &dev).expect("normalized rows");
        let product = |g: &Tensor, b: &Tensor, w: &Tensor| -> Vec<f32> {
            z.broadcast_mul(g)
                .and_then(|h| h.broadcast_add(b))
                .and_then(|h| h.matmul(&w.t()?))
                .and_then(|y| y.flatten_all())
                .and_then(|y| y.to_vec1())
                .expect("product")
        };
        let (before, after) = (product(&g, &b, &w), product(&g2, &b2, &w2));
        let diff = before
            .iter()
            .zip(&after)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-4, "smoothing changed the product by {diff}");
        // The matmul's own bias is untouched (the migration scales its inputs' channels only).
        assert_eq!(bias2.to_vec1::<f32>().ok(), bias.to_vec1::<f32>().ok());
        // The outlier channel's share of the LayerNorm's largest scale fell.
        let g2v: Vec<f32> = g2.to_vec1().expect("g2");
        let spread = |v: &[f32]| {
            let max = v.iter().fold(0f32, |m, x| m.max(x.abs()));
            let min = v.iter().fold(f32::MAX, |m, x| m.min(x.abs()));
            max / min
        };
        assert!(spread(&g2v) < spread(&gamma) / 2.0, "{g2v:?}");
    }
}
