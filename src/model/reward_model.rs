//! The Adapt2Reward model: frame encoder → temporal encoder → video projection, text encoder
//! (+ failure prompts) → text projection, temperature; and the reward computed from them.
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::{Device, Result, Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};

use super::frame_encoder::FrameEncoder;
use super::layers::{l2_normalize, linear};
use super::temporal::{TemporalEncoder, POSITIONS_PER_FRAME};
use super::text_cache::TextCache;
use super::text_encoder::{splice_prompt, splice_prompts, TextEncoder, TextTokenizer};
use crate::config::{ModelConfig, RegionGrid};

use crate::instruction::normalize;
use crate::reward_rule::RewardRule;

/// The adapter: everything that is not a pretrained backbone.
#[derive(Debug, Clone)]
pub struct Adapter {
    pub temporal: TemporalEncoder,
    pub video_proj: Linear,
    pub text_proj: Linear,
    /// Raw temperature parameter (clamped when used).
    pub temperature: Tensor,
    /// Failure prompts per task, in manifest order: [K, L_p, D_text].
    pub prompts: Vec<Tensor>,
}

impl Adapter {
    /// Loads the adapter for `num_tasks` failure-prompt pools.
    pub fn load(cfg: &ModelConfig, num_tasks: usize, vb: VarBuilder) -> Result<Self> {
        let dv = cfg.frame_encoder.hidden_size;
        let dt = cfg.text_encoder.hidden_size;
        let temporal = TemporalEncoder::load(cfg.frames, dv, &cfg.temporal, vb.pp("temporal"))?;
        let video_proj = linear(temporal.output_size(), cfg.embed_dim, vb.pp("video_proj"))?;
        let text_proj = linear(dt, cfg.embed_dim, vb.pp("text_proj"))?;
        let temperature = vb.get(1, "temperature")?;
        let prompts = (0..num_tasks)
            .map(|i| {
                vb.pp("failure_prompts")
                    .get((cfg.prompts_per_task, cfg.prompt_len, dt), &i.to_string())
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            temporal,
            video_proj,
            text_proj,
            temperature,
            prompts,
        })
    }
}

/// Text features of one instruction: its own and, where it has a pool, its failure prompts'.
#[derive(Debug, Clone)]
pub struct InstructionFeatures {
    /// [E], L2-normalised.
    pub text: Tensor,
    /// [K, E], L2-normalised.
    pub failures: Option<Tensor>,
}

/// Score of one trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryScore {
    /// The model's reward: the score its [`RewardRule`] names.
    pub reward: f32,
    /// Cosine similarity of video and instruction features.
    pub similarity: f32,
    pub success_probability: Option<f32>,
    pub failure_similarities: Vec<f32>,
}

impl TrajectoryScore {
    /// The score of a trajectory scored at several test-time views: each field's mean over
    /// `views` (one view: that score unchanged; the success probability only where every view
    /// has one).
    pub fn mean(views: &[TrajectoryScore]) -> TrajectoryScore {
        if let [one] = views {
            return one.clone();
        }
        let n = views.len().max(1) as f32;
        let avg = |f: &dyn Fn(&TrajectoryScore) -> f32| views.iter().map(f).sum::<f32>() / n;
        let prompts = views.first().map_or(0, |s| s.failure_similarities.len());
        TrajectoryScore {
            reward: avg(&|s| s.reward),
            similarity: avg(&|s| s.similarity),
            success_probability: views
                .iter()
                .map(|s| s.success_probability)
                .sum::<Option<f32>>()
                .map(|p| p / n),
            failure_similarities: (0..prompts)
                .map(|k| avg(&|s| s.failure_similarities.get(k).copied().unwrap_or(0.0)))
                .collect(),
        }
    }
}

/// The loaded model.
pub struct RewardModel {
    pub config: ModelConfig,
    pub frame_encoder: FrameEncoder,
    pub text_encoder: TextEncoder,
    pub tokenizer: TextTokenizer,
    pub adapter: Adapter,
    /// Normalised task instruction → index into `adapter.prompts`.
    tasks: HashMap<String, usize>,
    task_names: Vec<String>,
    cache: TextCache,
    /// Text-encoder forwards run so far (one per batch of sentences).
    text_forwards: AtomicU64,
    /// Temporal-encoder and video-projection passes run so far (`video_features` calls).
    video_passes: AtomicU64,
    device: Device,
    /// Frame-encoder layers run without gradient (all of them outside training).
    pub frozen_frame_layers: usize,
}

impl RewardModel {
    pub fn new(
        config: ModelConfig,
        frame_encoder: FrameEncoder,
        text_encoder: TextEncoder,
        tokenizer: TextTokenizer,
        adapter: Adapter,
        task_names: Vec<String>,
        device: Device,
    ) -> Self {
        let tasks = task_names
            .iter()
            .enumerate()
            .map(|(i, t)| (normalize(t), i))
            .collect();
        let frozen_frame_layers = frame_encoder.num_layers();
        Self {
            frozen_frame_layers,
            config,
            frame_encoder,
            text_encoder,
            tokenizer,
            adapter,
            tasks,
            task_names,
            cache: TextCache::default(),
            text_forwards: AtomicU64::new(0),
            video_passes: AtomicU64::new(0),
            device,
        }
    }

    /// Rewrites the frame encoder for inference at `precision` (fused projections; see
    /// [`FrameEncoder::prepare_inference`]), and, where oneDNN is here, the temporal encoder
    /// onto its matmuls in the same precision (bf16 inputs, f32 accumulation and residual
    /// stream; with region tokens its 2 layers over every position of every frame are about a
    /// sixth of a trajectory's FLOPs, a third of its time when they stayed in f32), and the
    /// video projection's weight into the layout its matmul reads (see
    /// [`transpose_storage`]). Never on a model being trained: later changes to the adapter's
    /// weights would not reach these copies.
    pub fn prepare_inference(&mut self, precision: crate::config::Precision) -> Result<()> {
        use super::onednn::MatmulType;
        self.frame_encoder.prepare_inference(precision)?;
        if super::onednn::f32_support().is_ok() {
            let ty = match precision {
                crate::config::Precision::Bf16 => MatmulType::Bf16,
                crate::config::Precision::Bf16x3 => MatmulType::Bf16x3,
                // The temporal encoder stays f32 beside an int8 frame encoder.
                crate::config::Precision::F32 | crate::config::Precision::Int8 => MatmulType::F32,
            };
            self.adapter.temporal.prepare_inference(ty)?;
        }
        self.adapter.video_proj = transpose_storage(&self.adapter.video_proj)?;
        Ok(())
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Task instructions that have failure-prompt pools (manifest order).
    pub fn failure_tasks(&self) -> &[String] {
        &self.task_names
    }

    /// The temperature τ, clamped to the configured range.
    pub fn temperature(&self) -> Result<f64> {
        let t = self.adapter.temperature.to_vec1::<f32>()?[0] as f64;
        Ok(t.clamp(self.config.temperature_min, self.config.temperature_max))
    }

    /// Index of the failure-prompt pool of `instruction`, if it has one.
    pub fn task_index(&self, instruction: &str) -> Option<usize> {
        self.tasks.get(&normalize(instruction)).copied()
    }

    /// Pooled sentence feature [1, D_text] (before projection), with an optional prompt
    /// [L_p, D_text] spliced in after [CLS].
    pub fn sentence_feature(&self, ids: &[u32], prompt: Option<&Tensor>) -> Result<Tensor> {
        let emb = splice_prompt(&self.text_encoder, ids, prompt, &self.device)?;
        self.encode_text(&emb)
    }

    /// Pooled sentence features [K, D_text] (before projection) of one text with each of the
    /// K prompts of `pool` ([K, L_p, D_text]) spliced in: one batched encoder forward.
    pub fn prompted_sentence_features(&self, ids: &[u32], pool: &Tensor) -> Result<Tensor> {
        let emb = splice_prompts(&self.text_encoder, ids, pool, &self.device)?;
        self.encode_text(&emb)
    }

    /// One text-encoder forward over unpadded embeddings [B, L, D] → pooled [B, D].
    fn encode_text(&self, emb: &Tensor) -> Result<Tensor> {
        self.text_forwards.fetch_add(1, Ordering::Relaxed);
        let hidden = self.text_encoder.forward_embeds(emb, None)?;
        TextEncoder::pool(&hidden, self.config.text_pooling)
    }

    /// Text-encoder forwards run so far (each batch of sentences counts once).
    pub fn text_forward_count(&self) -> u64 {
        self.text_forwards.load(Ordering::Relaxed)
    }

    /// Temporal-encoder passes (`video_features` calls) run so far.
    pub fn video_pass_count(&self) -> u64 {
        self.video_passes.load(Ordering::Relaxed)
    }

    /// The instruction-feature cache (its size and hit counts).
    pub fn text_cache(&self) -> &TextCache {
        &self.cache
    }

    /// Bounds the instruction-feature cache to `entries` instructions (0 turns it off).
    pub fn set_text_cache_entries(&mut self, entries: usize) {
        self.cache = TextCache::new(entries);
    }

    /// Forgets cached instruction features: call after the text side (text encoder, prompts,
    /// text projection) changed, as a training step does.
    pub fn clear_text_cache(&mut self) {
        self.cache.clear();
    }

    /// Text features of an instruction: computed with two text-encoder forwards (the
    /// instruction, and its failure prompts as one batch), then served from the LRU cache.
    pub fn instruction_features(
        &mut self,
        instruction: &str,
    ) -> crate::Result<InstructionFeatures> {
        let key = normalize(instruction);
        if let Some(f) = self.cache.get(&key) {
            return Ok(f);
        }
        let ids = self.tokenizer.encode(instruction)?;
        let text = self.sentence_feature(&ids, None)?;
        let text = l2_normalize(&self.adapter.text_proj.forward(&text)?)?.squeeze(0)?;
        let failures = match self.tasks.get(&key) {
            None => None,
            Some(&ti) => {
                let feats = self.prompted_sentence_features(&ids, &self.adapter.prompts[ti])?;
                Some(l2_normalize(&self.adapter.text_proj.forward(&feats)?)?)
            }
        };
        let features = InstructionFeatures { text, failures };
        self.cache.insert(key, features.clone());
        Ok(features)
    }

    /// Per-frame tokens for the temporal encoder: images [M, 3, H, W] → [M, P, D]
    /// ([CLS], mean of patches, then the regions of `temporal.region_grid`), in chunks of
    /// `max_batch_frames`.
    pub fn frame_tokens(&self, images: &Tensor) -> Result<Tensor> {
        self.frame_tokens_cancellable(images, &|| false)
    }

    /// As `frame_tokens`, checking `cancelled` before each chunk (and failing if it says so).
    pub fn frame_tokens_cancellable(
        &self,
        images: &Tensor,
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Tensor> {
        let m = images.dim(0)?;
        let chunk = self.config.max_batch_frames.max(1);
        let mut outs = Vec::with_capacity(m.div_ceil(chunk));
        let mut start = 0;
        while start < m {
            if cancelled() {
                candle_core::bail!("cancelled");
            }
            let len = chunk.min(m - start);
            outs.push(self.encode_chunk(&images.narrow(0, start, len)?)?);
            start += len;
        }
        Tensor::cat(&outs, 0)
    }

    /// Inference only (no gradient reaches the frame encoder): as `frame_tokens_cancellable`
    /// for frames given as slices of 3·H·W values each, wherever they lie (a batch's
    /// distinct frames). Only one chunk of frames is copied into a tensor at a time, and each
    /// chunk's tokens go straight into the one output buffer, so the frames are never copied
    /// whole and the tokens are not concatenated ([M, P, D] f32).
    pub fn frame_tokens_of(
        &self,
        frames: &[&[f32]],
        cancelled: &dyn Fn() -> bool,
    ) -> Result<Tensor> {
        let (h, w) = (self.config.image_height, self.config.image_width);
        let (p, d) = (
            self.config.temporal.positions_per_frame(),
            self.config.frame_encoder.hidden_size,
        );
        let mut out: Vec<f32> = Vec::with_capacity(frames.len() * p * d);
        for group in frames.chunks(self.config.max_batch_frames.max(1)) {
            if cancelled() {
                candle_core::bail!("cancelled");
            }
            let data: Vec<f32> = group.concat();
            let images = Tensor::from_vec(data, (group.len(), 3, h, w), self.device())?;
            let tokens = self.encode_chunk(&images)?;
            let tokens = tokens.to_dtype(candle_core::DType::F32)?.flatten_all()?;
            out.extend_from_slice(&tokens.to_vec1::<f32>()?);
        }
        Tensor::from_vec(out, (frames.len(), p, d), self.device())
    }

    /// Pooled tokens [N, P, D] from the frame encoder's hidden state after its
    /// `frozen_frame_layers` frozen layers ([N, 1 + patches, D], as
    /// [`FrameEncoder::forward_until`] gives it): the trained layers (with gradients), the final
    /// LayerNorm and the pooling. The trainer caches that hidden state when it trains the last
    /// blocks, so the frozen layers run once per video instead of once per step.
    pub fn frame_tokens_from_hidden(&self, hidden: &Tensor) -> Result<Tensor> {
        let tokens = self
            .frame_encoder
            .forward_from(hidden, self.frozen_frame_layers)?;
        self.pool_tokens(&tokens)
    }

    /// One chunk of frames [C, 3, H, W] → pooled tokens [C, P, D].
    fn encode_chunk(&self, images: &Tensor) -> Result<Tensor> {
        let split = self.frozen_frame_layers;
        if split >= self.frame_encoder.num_layers() {
            return self.pool_tokens(&self.frame_encoder.forward(images)?);
        }
        let hidden = self.frame_encoder.forward_until(images, split)?.detach();
        self.frame_tokens_from_hidden(&hidden)
    }

    /// The frame encoder's output [N, 1 + patches, D] pooled to the temporal encoder's
    /// positions [N, P, D] ([CLS, mean patch] and the region tokens).
    fn pool_tokens(&self, tokens: &Tensor) -> Result<Tensor> {
        pool_frame_tokens_with_regions(
            tokens,
            self.config.patch_grid(),
            self.config.temporal.region_grid,
        )
    }

    /// Video features [N, E] (L2-normalised) from frame tokens [N·T, P, D].
    pub fn video_features(&self, frame_tokens: &Tensor) -> Result<Tensor> {
        self.video_passes.fetch_add(1, Ordering::Relaxed);
        let (m, p, d) = frame_tokens.dims3()?;
        let t = self.config.frames;
        let x = frame_tokens.reshape((m / t, t, p, d))?;
        let v = self.adapter.temporal.forward(&x)?;
        l2_normalize(&self.adapter.video_proj.forward(&v)?)
    }

    /// Scores N trajectories of T preprocessed frames each, at one view: images [N·T, 3, H, W]
    /// (the model's test-time views are [`RewardModel::score_batch`]'s, which the server uses).
    pub fn score(
        &mut self,
        instruction: &str,
        images: &Tensor,
    ) -> crate::Result<Vec<TrajectoryScore>> {
        self.score_cancellable(instruction, images, &|| false)
    }

    /// As `score`, giving up between frame chunks once `cancelled` returns true.
    pub fn score_cancellable(
        &mut self,
        instruction: &str,
        images: &Tensor,
        cancelled: &dyn Fn() -> bool,
    ) -> crate::Result<Vec<TrajectoryScore>> {
        let feats = self.instruction_features(instruction)?;
        let tokens = self.frame_tokens_cancellable(images, cancelled)?;
        let video = self.video_features(&tokens)?;
        let tau = self.temperature()?;
        Ok(scores_from_features(
            &video,
            &feats,
            tau,
            self.config.reward,
        )?)
    }
}

/// `linear` with its weight stored as the transpose of a contiguous [K, E] matrix: the same
/// [E, K] weight to every reader, but the `weight.t()` that `Linear::forward` multiplies by is
/// then contiguous, where from the stored [E, K] layout candle's matmul repacks that transpose
/// (79 MB for the default's video projection) on every call: about 80 ms a block of 37 rows on
/// the AVX512-BF16 machine, against 12 ms from this layout (`cargo bench --bench gemm_peak`,
/// its `video projection` line). The new layout replaces the old one, so the weight is held
/// once.
pub fn transpose_storage(linear: &Linear) -> Result<Linear> {
    let weight = linear.weight().t()?.contiguous()?.t()?;
    Ok(Linear::new(weight, linear.bias().cloned()))
}

/// [M, 1 + P, D] → [M, 2, D]: [CLS] and the mean of the patch tokens.
pub fn pool_frame_tokens(tokens: &Tensor) -> Result<Tensor> {
    let (_, l, _) = tokens.dims3()?;
    let cls = tokens.narrow(1, 0, 1)?;
    let patches = tokens.narrow(1, 1, l - 1)?.mean_keepdim(1)?;
    let out = Tensor::cat(&[&cls, &patches], 1)?;
    debug_assert_eq!(out.dim(1)?, POSITIONS_PER_FRAME);
    Ok(out)
}

/// [M, 1 + gw·gh, D] → [M, 2 + R, D]: [CLS], the mean patch, and the mean of the patches of each
/// of the R = columns·rows regions of `regions` over the `patch_grid` (gw, gh), row by row (the
/// patches are in row-major order). Without a grid, as [`pool_frame_tokens`].
pub fn pool_frame_tokens_with_regions(
    tokens: &Tensor,
    patch_grid: (usize, usize),
    regions: Option<RegionGrid>,
) -> Result<Tensor> {
    let global = pool_frame_tokens(tokens)?;
    let Some(g) = regions else {
        return Ok(global);
    };
    let (m, l, d) = tokens.dims3()?;
    let (gw, gh) = patch_grid;
    if l != 1 + gw * gh || g.columns == 0 || g.rows == 0 || g.columns > gw || g.rows > gh {
        candle_core::bail!(
            "cannot pool {} tokens of a {gw}x{gh} patch grid into {}x{} regions",
            l,
            g.columns,
            g.rows
        );
    }
    // Averaging matrix [R, P]: region (r, c) covers rows [r·gh/R_h, (r+1)·gh/R_h) and columns
    // likewise, each patch weighted 1 / (patches in the region).
    let mut weights = vec![0f32; g.rows * g.columns * gw * gh];
    for r in 0..g.rows {
        let (y0, y1) = (r * gh / g.rows, (r + 1) * gh / g.rows);
        for c in 0..g.columns {
            let (x0, x1) = (c * gw / g.columns, (c + 1) * gw / g.columns);
            let w = 1.0 / ((y1 - y0) * (x1 - x0)) as f32;
            let row = (r * g.columns + c) * gw * gh;
            for y in y0..y1 {
                for x in x0..x1 {
                    weights[row + y * gw + x] = w;
                }
            }
        }
    }
    let pool = Tensor::from_vec(weights, (1, g.rows * g.columns, gw * gh), tokens.device())?;
    let patches = tokens.narrow(1, 1, l - 1)?.contiguous()?;
    let regions = pool.broadcast_matmul(&patches)?;
    debug_assert_eq!(regions.dims(), &[m, g.rows * g.columns, d]);
    Tensor::cat(&[&global, &regions], 1)
}

/// Scores from video features [N, E] and an instruction's features at temperature τ; the
/// reward is the score `rule` names.
pub fn scores_from_features(
    video: &Tensor,
    feats: &InstructionFeatures,
    tau: f64,
    rule: RewardRule,
) -> Result<Vec<TrajectoryScore>> {
    let r = video.matmul(&feats.text.unsqueeze(1)?)?;
    let similarity: Vec<f32> = r.squeeze(1)?.to_vec1()?;
    let Some(failures) = &feats.failures else {
        return Ok(similarity
            .into_iter()
            .map(|r| TrajectoryScore {
                reward: rule.reward(r, None),
                similarity: r,
                success_probability: None,
                failure_similarities: Vec::new(),
            })
            .collect());
    };
    let s = video.matmul(&failures.t()?)?;
    let all = Tensor::cat(&[&r, &s], 1)?;
    let probs: Vec<f32> = candle_nn::ops::softmax(&(all / tau)?, D::Minus1)?
        .narrow(1, 0, 1)?
        .squeeze(1)?
        .to_vec1()?;
    let sims: Vec<Vec<f32>> = s.to_vec2()?;
    Ok(similarity
        .into_iter()
        .zip(sims)
        .zip(probs)
        .map(|((r, s), p)| TrajectoryScore {
            reward: rule.reward(r, Some(p)),
            similarity: r,
            success_probability: Some(p),
            failure_similarities: s,
        })
        .collect())
}
