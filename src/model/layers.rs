//! Building blocks shared by the encoders: multi-head self-attention and weight loaders.
use candle_core::{Result, Tensor, D};
use candle_nn::{LayerNorm, Linear, Module, VarBuilder};

/// Linear layer on HF names (`weight` [out, in], `bias` [out]).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    candle_nn::linear(in_dim, out_dim, vb)
}

/// LayerNorm on HF names (`weight`, `bias`).
pub fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    candle_nn::layer_norm(dim, eps, vb)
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

    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        x.reshape((b, l, self.heads, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `x`: [B, L, D]; `additive_mask`: optional [B, 1, 1, L] added to the scores.
    pub fn forward(&self, x: &Tensor, additive_mask: Option<&Tensor>) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let q = self.split_heads(&self.query.forward(x)?)?;
        let k = self.split_heads(&self.key.forward(x)?)?;
        let v = self.split_heads(&self.value.forward(x)?)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let mut scores = (q.matmul(&k.t()?)? * scale)?;
        if let Some(m) = additive_mask {
            scores = scores.broadcast_add(m)?;
        }
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, l, d))?;
        self.out.forward(&ctx)
    }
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
