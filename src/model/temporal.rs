//! Temporal encoder: pre-LN transformer layers that attend across the T frames of a trajectory
//! at each token position, with learnable (zero-initialised) temporal embeddings. Per frame it
//! sees two tokens of the frame encoder: [CLS] and the mean of the patch tokens. The video
//! feature is the concatenation of every frame's outputs in time order, so it depends on the
//! order of the frames from the start (success and failure often differ only in it).
use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

use super::layers::{gelu_erf, layer_norm, linear, LayerNorm, SelfAttention};
use crate::config::TemporalConfig;

/// Token positions per frame that the temporal encoder sees ([CLS], mean patch).
pub const POSITIONS_PER_FRAME: usize = 2;

#[derive(Debug, Clone)]
struct Layer {
    norm1: LayerNorm,
    attention: SelfAttention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Layer {
    fn load(d: usize, cfg: &TemporalConfig, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.layer_norm_eps;
        let att = vb.pp("attention");
        Ok(Self {
            norm1: layer_norm(d, eps, vb.pp("norm1"))?,
            attention: SelfAttention::load(d, cfg.num_heads, att.clone(), att.pp("out"))?,
            norm2: layer_norm(d, eps, vb.pp("norm2"))?,
            fc1: linear(d, d * cfg.mlp_ratio, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(d * cfg.mlp_ratio, d, vb.pp("mlp").pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.attention.forward(&self.norm1.forward(x)?, None)?)?;
        let h = gelu_erf(&self.fc1.forward(&self.norm2.forward(&x)?)?)?;
        x + self.fc2.forward(&h)?
    }
}

/// Frames' tokens [N, T, 2, D] → video feature [N, T·2·D] (outputs concatenated in time order).
#[derive(Debug, Clone)]
pub struct TemporalEncoder {
    time_embeddings: Tensor,
    layers: Vec<Layer>,
    norm: LayerNorm,
    frames: usize,
    hidden: usize,
}

impl TemporalEncoder {
    pub fn load(frames: usize, d: usize, cfg: &TemporalConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            time_embeddings: vb.get((frames, d), "time_embeddings")?,
            layers: (0..cfg.num_layers)
                .map(|i| Layer::load(d, cfg, vb.pp("layer").pp(i)))
                .collect::<Result<Vec<_>>>()?,
            norm: layer_norm(d, cfg.layer_norm_eps, vb.pp("norm"))?,
            frames,
            hidden: d,
        })
    }

    /// Width of the output feature.
    pub fn output_size(&self) -> usize {
        self.frames * POSITIONS_PER_FRAME * self.hidden
    }

    pub fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        let (n, t, p, d) = tokens.dims4()?;
        if t != self.frames || p != POSITIONS_PER_FRAME || d != self.hidden {
            candle_core::bail!(
                "temporal encoder expects [N, {}, {}, {}], got {:?}",
                self.frames,
                POSITIONS_PER_FRAME,
                self.hidden,
                tokens.dims()
            );
        }
        let x = tokens.broadcast_add(&self.time_embeddings.unsqueeze(1)?)?;
        // Attend across time at each position: [N·P, T, D].
        let mut x = x
            .permute((0, 2, 1, 3))?
            .contiguous()?
            .reshape((n * p, t, d))?;
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        // [N·P, T, D] → [N, P, T, D] → [N, T, P, D] → [N, T·P·D].
        let x = self
            .norm
            .forward(&x)?
            .reshape((n, p, t, d))?
            .permute((0, 2, 1, 3))?;
        x.contiguous()?.reshape((n, t * p * d))
    }
}
