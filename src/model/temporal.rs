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

use super::kernels::layer_norm_into;
use super::layers::{gelu_erf, layer_norm, linear, weight_and_bias, LayerNorm, SelfAttention};
use super::onednn::{run_layers_with, LayerWeights, MatmulType, OnednnLayer, Scratch};
use crate::config::TemporalConfig;

/// Global token positions per frame ([CLS], mean patch); region tokens follow them.
pub const POSITIONS_PER_FRAME: usize = 2;

/// Rows (token positions × frames) per block of the inference path: whole trajectories whose
/// layer intermediates stay in cache (all 300 × 4 frames' 60,000 rows at once put 0.5 GB of
/// intermediates through memory per layer). Chosen by measurement
/// (`cargo bench --bench gemm_peak`, its temporal-encoder lines, 2026-12-16): in bf16 512,
/// 1,024, 2,048 and 4,096 rows took 0.91, 0.73, 0.63 and 0.64 s for 300 trajectories, all
/// at once 1.11 s; in f32 the block hardly matters (2.2-2.6 s). `A2R_TEMPORAL_ROWS` overrides it.
pub const INFERENCE_BLOCK_ROWS: usize = 2048;

fn inference_block_rows() -> usize {
    static B: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *B.get_or_init(|| {
        std::env::var("A2R_TEMPORAL_ROWS")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&v| v > 0)
            .unwrap_or(INFERENCE_BLOCK_ROWS)
    })
}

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

/// What the inference forward runs with, read out of the tensors once by
/// [`TemporalEncoder::prepare_inference`]: the layers on oneDNN, the time embeddings [T·D] and
/// the final LayerNorm.
#[derive(Debug)]
struct InferencePath {
    layers: Vec<OnednnLayer>,
    time: Vec<f32>,
    norm_weight: Vec<f32>,
    norm_bias: Vec<f32>,
    eps: f32,
}

/// Frames' tokens [N, T, P, D] → video feature [N, T·P·D] (outputs concatenated in time order);
/// P = `TemporalConfig::positions_per_frame`.
#[derive(Debug, Clone)]
pub struct TemporalEncoder {
    /// Set by [`TemporalEncoder::prepare_inference`]: what every later forward runs with.
    inference: Option<Arc<InferencePath>>,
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
        let values = |t: &Tensor| -> Result<Vec<f32>> { t.flatten_all()?.to_vec1() };
        let (weight, bias, eps) = self.norm.params();
        self.inference = Some(Arc::new(InferencePath {
            layers,
            time: values(&self.time_embeddings)?,
            norm_weight: values(weight)?,
            norm_bias: values(bias)?,
            eps: eps as f32,
        }));
        Ok(())
    }

    /// Whether [`Self::prepare_inference`] ran (the forward then runs on oneDNN).
    pub fn on_onednn(&self) -> bool {
        self.inference.is_some()
    }

    /// The inference forward on oneDNN's layers, `block` trajectories at a time (about
    /// [`INFERENCE_BLOCK_ROWS`] rows unless `block` is given): each block's rows are built
    /// straight from the frame tokens (region tokens relative to their mean, plus the time
    /// embeddings, in [position, time] order), run through the layers with one scratch kept
    /// across blocks, normed and written back in [time, position] order. The same operations
    /// as the generic path; every row's result is independent of the block it ran in. Public
    /// for the benchmark of the block size (`benches/gemm_peak.rs`); an error before
    /// [`Self::prepare_inference`].
    pub fn forward_inference(&self, tokens: &Tensor, block: Option<usize>) -> Result<Tensor> {
        match &self.inference {
            Some(path) => Self::forward_blocked(path, tokens, block),
            None => candle_core::bail!("the temporal encoder is not prepared for inference"),
        }
    }

    fn forward_blocked(
        path: &InferencePath,
        tokens: &Tensor,
        block: Option<usize>,
    ) -> Result<Tensor> {
        let (n, t, p, d) = tokens.dims4()?;
        let src: Vec<f32> = tokens.flatten_all()?.to_vec1()?;
        let per_trajectory = t * p * d;
        let block = block
            .unwrap_or_else(|| inference_block_rows() / (t * p))
            .clamp(1, n.max(1));
        let mut out = vec![0f32; n * per_trajectory];
        let mut x = vec![0f32; block * per_trajectory];
        let mut normed = vec![0f32; block * per_trajectory];
        let mut mean = vec![0f32; d];
        let mut scratch = Scratch::default();
        for b0 in (0..n).step_by(block) {
            let nb = block.min(n - b0);
            let rows = nb * per_trajectory;
            let (src, out) = (&src[b0 * per_trajectory..], &mut out[b0 * per_trajectory..]);
            let x = &mut x[..rows];
            for (traj, rows) in src
                .chunks_exact(per_trajectory)
                .zip(x.chunks_exact_mut(per_trajectory))
            {
                trajectory_rows(traj, &path.time, (t, p, d), &mut mean, rows);
            }
            run_layers_with(&path.layers, x, nb * p, t, &mut scratch)
                .map_err(candle_core::Error::Msg)?;
            let normed = &mut normed[..rows];
            layer_norm_into(x, &path.norm_weight, &path.norm_bias, path.eps, normed);
            for (rows, dst) in normed
                .chunks_exact(per_trajectory)
                .zip(out.chunks_exact_mut(per_trajectory))
            {
                time_major(rows, (t, p, d), dst);
            }
        }
        Tensor::from_vec(out, (n, t * p * d), tokens.device())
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
        if let Some(path) = &self.inference {
            if tokens.device().is_cpu() {
                return Self::forward_blocked(path, tokens, None);
            }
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

/// One trajectory's layer input rows from its frame tokens `traj` [T, P, D]: in [position, time]
/// order, each region token (positions from [`POSITIONS_PER_FRAME`] on) minus its mean over the
/// frames, plus the frame's time embedding (`time` [T, D]). `mean` is a D-long scratch.
fn trajectory_rows(
    traj: &[f32],
    time: &[f32],
    (t, p, d): (usize, usize, usize),
    mean: &mut [f32],
    rows: &mut [f32],
) {
    let token = |f: usize, q: usize| &traj[(f * p + q) * d..(f * p + q + 1) * d];
    let inv_t = 1.0 / t as f32;
    for q in 0..p {
        let relative = q >= POSITIONS_PER_FRAME;
        mean.fill(0.0);
        if relative {
            for f in 0..t {
                mean.iter_mut().zip(token(f, q)).for_each(|(m, v)| *m += v);
            }
            mean.iter_mut().for_each(|m| *m *= inv_t);
        }
        for f in 0..t {
            let row = &mut rows[(q * t + f) * d..(q * t + f + 1) * d];
            let e = &time[f * d..(f + 1) * d];
            for (((o, v), m), e) in row.iter_mut().zip(token(f, q)).zip(&*mean).zip(e) {
                *o = if relative { (v - m) + e } else { v + e };
            }
        }
    }
}

/// One trajectory's output rows, [position, time] order, written to `dst` in [time, position]
/// order.
fn time_major(rows: &[f32], (t, p, d): (usize, usize, usize), dst: &mut [f32]) {
    for q in 0..p {
        for f in 0..t {
            dst[(f * p + q) * d..(f * p + q + 1) * d]
                .copy_from_slice(&rows[(q * t + f) * d..(q * t + f + 1) * d]);
        }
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

    /// Two small layers with `columns` × 1 region tokens.
    fn small_config(columns: usize) -> TemporalConfig {
        TemporalConfig {
            num_layers: 2,
            num_heads: 2,
            mlp_ratio: 2,
            layer_norm_eps: 1e-6,
            region_grid: Some(RegionGrid { columns, rows: 1 }),
        }
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().expect("flat").to_vec1().expect("vec")
    }

    #[test]
    fn the_blocked_inference_path_gives_the_training_layers_features() {
        let cfg = small_config(2);
        let (n, t, d) = (5, 4, 16);
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let mut enc = TemporalEncoder::load(t, d, &cfg, vb).expect("encoder");
        // Random values everywhere (time embeddings and norms included, not their zero/one init).
        for (i, var) in vm.all_vars().iter().enumerate() {
            let r = Tensor::randn(0f32, 0.3, var.shape(), &Device::Cpu).expect("randn");
            let r = if i % 2 == 0 {
                (r + 1.0).expect("shift")
            } else {
                r
            };
            var.set(&r).expect("set");
        }
        let p = cfg.positions_per_frame();
        let x = Tensor::randn(0f32, 1.0, (n, t, p, d), &Device::Cpu).expect("tokens");
        let reference = values(&enc.forward(&x).expect("forward"));
        let prepared = enc.prepare_inference(MatmulType::F32);
        if let Err(why) = super::super::onednn::f32_support() {
            // Without oneDNN there is no inference path to compare, and preparing one says so.
            assert!(prepared.is_err(), "prepared without oneDNN ({why})");
            return;
        }
        prepared.expect("prepare");
        // One trajectory per block, two (the last block short), all at once, and the default.
        for block in [Some(1), Some(2), Some(n), None] {
            let got = values(&enc.forward_inference(&x, block).expect("blocked"));
            assert_eq!(got.len(), reference.len());
            let diff = got
                .iter()
                .zip(&reference)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(diff < 1e-4, "block {block:?}: differs by {diff}");
        }
        // And `forward` takes that path once prepared.
        let via_forward = values(&enc.forward(&x).expect("forward"));
        assert_ne!(
            via_forward, reference,
            "forward did not take the oneDNN path"
        );
        let spread = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(spread > 0.1, "features are all near zero: {spread}");
    }

    #[test]
    fn region_tokens_carry_change_not_static_content() {
        let cfg = small_config(1);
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
