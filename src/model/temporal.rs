//! Temporal encoder: pre-LN transformer layers that attend across the T frames of a trajectory
//! at each token position, with learnable (zero-initialised) temporal embeddings. Per frame it
//! sees tokens of the frame encoder: [CLS], the mean of the patch tokens and, with
//! `temporal.region_grid`, one token per image region (the mean of its patches) taken relative
//! to that region's mean over the trajectory's frames: the mean over all patches cancels where a
//! small object is, and the static scene dominates every token, so without the region tokens a
//! displacement barely changes the input. The video feature is the concatenation of every
//! frame's outputs in time order, so it depends on the order of the frames from the start
//! (success and failure often differ only in it).
use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

use super::layers::{gelu_erf, layer_norm, linear, weight_and_bias, LayerNorm, SelfAttention};
use super::onednn::{run_layers_on, LayerWeights, MatmulType, OnednnLayer};
use crate::config::TemporalConfig;

/// Global token positions per frame ([CLS], mean patch); region tokens follow them.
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

/// Frames' tokens [N, T, P, D] → video feature [N, T·P·D] (outputs concatenated in time order);
/// P = `TemporalConfig::positions_per_frame`.
#[derive(Debug, Clone)]
pub struct TemporalEncoder {
    /// Set by [`TemporalEncoder::prepare_inference`]: the layers on oneDNN used from then on.
    inference: Option<Arc<Vec<OnednnLayer>>>,
    time_embeddings: Tensor,
    layers: Vec<Layer>,
    norm: LayerNorm,
    frames: usize,
    positions: usize,
    hidden: usize,
}

impl TemporalEncoder {
    pub fn load(frames: usize, d: usize, cfg: &TemporalConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            inference: None,
            time_embeddings: vb.get((frames, d), "time_embeddings")?,
            layers: (0..cfg.num_layers)
                .map(|i| Layer::load(d, cfg, vb.pp("layer").pp(i)))
                .collect::<Result<Vec<_>>>()?,
            norm: layer_norm(d, cfg.layer_norm_eps, vb.pp("norm"))?,
            frames,
            positions: cfg.positions_per_frame(),
            hidden: d,
        })
    }

    /// Switches every later forward to the layers on oneDNN's matmuls (fused QKV, bias, GELU
    /// and the residual adds in the epilogues) in `ty`. No gradients reach the weights from then
    /// on: never call it on a model being trained.
    pub fn prepare_inference(&mut self, ty: MatmulType) -> Result<()> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                let w = LayerWeights {
                    norm1: l.norm1.params_owned(),
                    qkv: l.attention.fused_qkv()?,
                    out: weight_and_bias(l.attention.output())?,
                    norm2: l.norm2.params_owned(),
                    fc1: weight_and_bias(&l.fc1)?,
                    fc2: weight_and_bias(&l.fc2)?,
                    eps: l.norm1.params().2,
                    heads: l.attention.heads().0,
                };
                OnednnLayer::new(&w, ty).map_err(candle_core::Error::Msg)
            })
            .collect::<Result<Vec<_>>>()?;
        self.inference = Some(Arc::new(layers));
        Ok(())
    }

    /// Whether [`Self::prepare_inference`] ran (the forward then runs on oneDNN).
    pub fn on_onednn(&self) -> bool {
        self.inference.is_some()
    }

    /// Width of the output feature.
    pub fn output_size(&self) -> usize {
        self.frames * self.positions * self.hidden
    }

    pub fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        let (n, t, p, d) = tokens.dims4()?;
        if t != self.frames || p != self.positions || d != self.hidden {
            candle_core::bail!(
                "temporal encoder expects [N, {}, {}, {}], got {:?}",
                self.frames,
                self.positions,
                self.hidden,
                tokens.dims()
            );
        }
        let tokens = if p > POSITIONS_PER_FRAME {
            // Region tokens relative to their mean over the frames: what changed where.
            let global = tokens.narrow(2, 0, POSITIONS_PER_FRAME)?;
            let regions = tokens.narrow(2, POSITIONS_PER_FRAME, p - POSITIONS_PER_FRAME)?;
            let moved = regions.broadcast_sub(&regions.mean_keepdim(1)?)?;
            Tensor::cat(&[&global, &moved], 2)?
        } else {
            tokens.clone()
        };
        let x = tokens.broadcast_add(&self.time_embeddings.unsqueeze(1)?)?;
        // Attend across time at each position: [N·P, T, D].
        let mut x = x
            .permute((0, 2, 1, 3))?
            .contiguous()?
            .reshape((n * p, t, d))?;
        match &self.inference {
            Some(layers) if x.device().is_cpu() => x = run_layers_on(layers, &x)?,
            _ => {
                for layer in &self.layers {
                    x = layer.forward(&x)?;
                }
            }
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

#[cfg(test)]
mod tests {
    use std::path::Path;

    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    use super::*;
    use crate::config::RegionGrid;
    use crate::manifest::Manifest;
    use crate::model::reward_model::pool_frame_tokens_with_regions;
    use crate::model::Adapter;
    use crate::weights::CheckedWeights;

    #[test]
    fn the_paper_protocol_adapter_loads_without_region_tokens() {
        // The paper-protocol model predates the region grid: its manifest has none (and writes none
        // back, so its content hash is unchanged), and its adapter's keys and shapes load.
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/adapt2reward-metaworld-paper");
        let m = Manifest::read(&dir).expect("committed manifest");
        assert_eq!(m.config.temporal.region_grid, None);
        assert_eq!(m.config.temporal.positions_per_frame(), POSITIONS_PER_FRAME);
        let v = serde_json::to_value(&m).expect("json");
        assert!(v["config"]["temporal"].get("region_grid").is_none());
        let n_tasks = m.failure_prompt_tasks.len();
        let adapter = CheckedWeights::open(&dir.join(&m.files.adapter.file))
            .expect("adapter")
            .load(&Device::Cpu, &[], |vb| {
                Adapter::load(&m.config, n_tasks, vb)
            })
            .expect("adapter keys and shapes");
        let t = m.config.frames;
        assert_eq!(
            adapter.temporal.output_size(),
            t * 2 * m.config.frame_encoder.hidden_size
        );
    }

    #[test]
    fn region_pooling_by_hand() {
        // CLS = 100, patch i (row-major on a 4×2 grid) = i; 2×1 regions: left and right halves.
        let mut v = vec![100f32];
        v.extend((0..8).map(|i| i as f32));
        let tokens = Tensor::from_vec(v, (1, 9, 1), &Device::Cpu).expect("tokens");
        let grid = RegionGrid {
            columns: 2,
            rows: 1,
        };
        let out = pool_frame_tokens_with_regions(&tokens, (4, 2), Some(grid)).expect("pool");
        let got: Vec<f32> = out.flatten_all().expect("flat").to_vec1().expect("vec");
        // [CLS, mean of 0..8, mean of {0, 1, 4, 5}, mean of {2, 3, 6, 7}]
        assert_eq!(got, vec![100.0, 3.5, 2.5, 4.5]);
        let none = pool_frame_tokens_with_regions(&tokens, (4, 2), None).expect("pool");
        assert_eq!(none.dims(), &[1, 2, 1]);
        let too_fine = RegionGrid {
            columns: 5,
            rows: 1,
        };
        assert!(pool_frame_tokens_with_regions(&tokens, (4, 2), Some(too_fine)).is_err());
    }

    #[test]
    fn region_tokens_carry_change_not_static_content() {
        let cfg = TemporalConfig {
            num_layers: 2,
            num_heads: 2,
            mlp_ratio: 2,
            layer_norm_eps: 1e-6,
            region_grid: Some(RegionGrid {
                columns: 1,
                rows: 1,
            }),
        };
        let (t, d) = (4, 8);
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let enc = TemporalEncoder::load(t, d, &cfg, vb).expect("encoder");
        assert_eq!(enc.output_size(), t * 3 * d);
        let x = Tensor::randn(0f32, 1.0, (1, t, 3, d), &Device::Cpu).expect("tokens");
        let base = enc.forward(&x).expect("forward");
        let diff = |y: &Tensor| -> f32 {
            (enc.forward(y).expect("forward") - &base)
                .expect("sub")
                .abs()
                .expect("abs")
                .max_all()
                .expect("max")
                .to_scalar()
                .expect("scalar")
        };
        // The same offset at every frame on the region token: static content, no change.
        let mut offset = vec![0f32; t * 3 * d];
        for f in 0..t {
            for k in 0..d {
                offset[(f * 3 + 2) * d + k] = 3.0 + k as f32;
            }
        }
        let offset = Tensor::from_vec(offset, (1, t, 3, d), &Device::Cpu).expect("offset");
        assert!(diff(&(&x + &offset).expect("add")) < 1e-4);
        // The region token changing at one frame changes the feature (not by a shift along
        // every channel alike, which the layer norms remove).
        let mut moved = vec![0f32; t * 3 * d];
        for k in 0..d {
            moved[(3 * 3 + 2) * d + k] = k as f32 - 3.5;
        }
        let moved = Tensor::from_vec(moved, (1, t, 3, d), &Device::Cpu).expect("moved");
        assert!(diff(&(&x + &moved).expect("add")) > 1e-2);
    }
}
