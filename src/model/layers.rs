//! Building blocks shared by the encoders: multi-head self-attention and weight loaders.
use candle_core::{Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

/// Linear layer on HF names (`weight` [out, in], `bias` [out]).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    candle_nn::linear(in_dim, out_dim, vb)
}

/// LayerNorm on HF names (`weight`, `bias`): candle's fused kernel at inference, and the
/// differentiable composition when gradients are tracked (the fused kernel has no backward).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !(x.track_op() || self.weight.track_op() || self.bias.track_op()) && x.is_contiguous() {
            return candle_nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        y.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

impl LayerNorm {
    /// (weight, bias, epsilon).
    pub fn params(&self) -> (&Tensor, &Tensor, f64) {
        (&self.weight, &self.bias, self.eps)
    }

    /// (weight, bias), cloned (tensors share their storage).
    pub fn params_owned(&self) -> (Tensor, Tensor) {
        (self.weight.clone(), self.bias.clone())
    }
}

/// A linear layer's (weight, bias) for the inference rewrites; an error if it has no bias.
pub fn weight_and_bias(l: &Linear) -> Result<(Tensor, Tensor)> {
    let bias = l
        .bias()
        .cloned()
        .ok_or_else(|| candle_core::Error::Msg("linear layer without bias".into()))?;
    Ok((l.weight().clone(), bias))
}

/// LayerNorm on HF names (`weight`, `bias`).
pub fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?,
        bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?,
        eps,
    })
}

/// Softmax over the last dimension: the fused kernel at inference, differentiable in training.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// Multi-head self-attention with separate query/key/value projections and an output dense.
#[derive(Debug, Clone)]
pub struct SelfAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    out: Linear,
    heads: usize,
    head_dim: usize,
}

impl SelfAttention {
    /// `qkv` holds `query`, `key`, `value`; `out` is the output projection itself.
    pub fn load(dim: usize, heads: usize, qkv: VarBuilder, out: VarBuilder) -> Result<Self> {
        Ok(Self {
            query: linear(dim, dim, qkv.pp("query"))?,
            key: linear(dim, dim, qkv.pp("key"))?,
            value: linear(dim, dim, qkv.pp("value"))?,
            out: linear(dim, dim, out)?,
            heads,
            head_dim: dim / heads,
        })
    }

    /// (heads, head size).
    pub fn heads(&self) -> (usize, usize) {
        (self.heads, self.head_dim)
    }

    /// The query, key and value projections as one (weight [3D, D], bias [3D]), the query's
    /// scaled by 1/√d so that the scores need no scaling (for inference).
    pub fn fused_qkv(&self) -> Result<(Tensor, Tensor)> {
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let (qw, qb) = weight_and_bias(&self.query)?;
        let (kw, kb) = weight_and_bias(&self.key)?;
        let (vw, vb) = weight_and_bias(&self.value)?;
        let w = Tensor::cat(&[&(qw * scale)?, &kw, &vw], 0)?;
        let b = Tensor::cat(&[&(qb * scale)?, &kb, &vb], 0)?;
        Ok((w, b))
    }

    /// The output projection (weight, bias).
    pub fn output(&self) -> &Linear {
        &self.out
    }

    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        x.reshape((b, l, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `x`: [B, L, D]; `additive_mask`: optional [B, 1, 1, L] added to the scores.
    pub fn forward(&self, x: &Tensor, additive_mask: Option<&Tensor>) -> Result<Tensor> {
        let q = self.split_heads(&self.query.forward(x)?)?;
        let k = self.split_heads(&self.key.forward(x)?)?;
        let v = self.split_heads(&self.value.forward(x)?)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        self.out
            .forward(&attend(&q, &k, &v, Some(scale), additive_mask)?)
    }
}

/// Scaled dot-product attention over heads: q, k, v [B, H, L, d] → context [B, L, H·d].
/// `scale` multiplies the scores (`None`: already folded into q); `additive_mask` [B, 1, 1, L]
/// is added to them.
pub fn attend(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: Option<f64>,
    additive_mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, h, l, d) = q.dims4()?;
    let mut scores = q.matmul(&k.t()?)?;
    if let Some(s) = scale {
        scores = (scores * s)?;
    }
    if let Some(m) = additive_mask {
        scores = scores.broadcast_add(m)?;
    }
    let probs = softmax_last_dim(&scores)?;
    probs.matmul(v)?.transpose(1, 2)?.reshape((b, l, h * d))
}

/// L2-normalises the last dimension.
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let norm = x
        .sqr()?
        .sum_keepdim(D::Minus1)?
        .sqrt()?
        .clamp(1e-12, f64::MAX)?;
    x.broadcast_div(&norm)
}

/// erf(x) for f32 (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7), with the exponential `exp`
/// (`f32::exp`, or a vector-friendly one: the int8 layers' `int8::exp_neg`).
#[inline(always)]
fn erf_f32_with(x: f32, exp: impl Fn(f32) -> f32) -> f32 {
    let s = x.signum();
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let y = 1.0
        - (((((1.061_405_4 * t - 1.453_152_1) * t) + 1.421_413_8) * t - 0.284_496_74) * t
            + 0.254_829_6)
            * t
            * exp(-a * a);
    s * y
}

/// Exact GELU, x Φ(x) with Φ through [`erf_f32_with`] and `exp`.
#[inline(always)]
pub(crate) fn gelu_erf_f32_with(x: f32, exp: impl Fn(f32) -> f32) -> f32 {
    0.5 * x * (1.0 + erf_f32_with(x * std::f32::consts::FRAC_1_SQRT_2, exp))
}

/// Exact (erf) GELU, multi-threaded on CPU, with a backward pass.
struct GeluErf;

impl candle_core::CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "a2r-gelu-erf"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let candle_core::CpuStorage::F32(v) = storage else {
            candle_core::bail!("gelu_erf: f32 only");
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("gelu_erf: contiguous input only");
        };
        let src = &v[start..end];
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(1 << 14)
            .zip(src.par_chunks(1 << 14))
            .for_each(|(o, i)| {
                for (o, &x) in o.iter_mut().zip(i) {
                    *o = gelu_erf_f32_with(x, f32::exp);
                }
            });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        // d/dx [x Φ(x)] = Φ(x) + x φ(x).
        let cdf = ((arg / std::f64::consts::SQRT_2)?.erf()? + 1.0)? * 0.5;
        let pdf = (arg.sqr()? * -0.5)?.exp()? * (1.0 / (2.0 * std::f64::consts::PI).sqrt());
        let local = (cdf? + (arg * pdf?)?)?;
        Ok(Some(grad_res.mul(&local)?))
    }
}

/// Exact GELU: the fast multi-threaded kernel for contiguous f32 on CPU, candle's otherwise.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(GeluErf)
    } else {
        x.gelu_erf()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fast_gelu_matches_candle_and_has_a_gradient() {
        let x = Tensor::arange(-600i64, 600, &Device::Cpu)
            .and_then(|t| t.to_dtype(candle_core::DType::F32))
            .and_then(|t| t / 100.0)
            .expect("x");
        let ours: Vec<f32> = gelu_erf(&x).and_then(|t| t.to_vec1()).expect("ours");
        let theirs: Vec<f32> = x.gelu_erf().and_then(|t| t.to_vec1()).expect("theirs");
        let max = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-6, "max diff {max}");
        let v = candle_core::Var::from_tensor(&x).expect("var");
        let g = gelu_erf(v.as_tensor())
            .and_then(|y| y.sum_all())
            .and_then(|s| s.backward())
            .expect("backward");
        let grad: Vec<f32> = g.get(v.as_tensor()).expect("grad").to_vec1().expect("vec");
        // Numerical derivative at a few points.
        for &i in &[100usize, 550, 600, 900] {
            let xi = x.get(i).and_then(|t| t.to_scalar::<f32>()).expect("xi") as f64;
            let f = |z: f64| {
                let e = Tensor::new(z / std::f64::consts::SQRT_2, &Device::Cpu)
                    .and_then(|t| t.erf())
                    .and_then(|t| t.to_scalar::<f64>())
                    .expect("erf");
                0.5 * z * (1.0 + e)
            };
            let num = (f(xi + 1e-4) - f(xi - 1e-4)) / 2e-4;
            assert!(
                (grad[i] as f64 - num).abs() < 1e-4,
                "x={xi}: {} vs {num}",
                grad[i]
            );
        }
    }
}
