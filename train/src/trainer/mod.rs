//! `a2r train`: the Adapt2Reward trainer. Batches of B_h human videos, B_r successful and B_f
//! failed robot videos; CDC + VLC (+ failure texts as negatives) + fVLC (+ BCE for the
//! ablation); AdamW with parameter groups and a cosine schedule; failure clustering at every
//! epoch boundary, aligned across epochs; a checkpoint per epoch and resume; a metrics log; frame
//! features cached on disk when the frame encoder is frozen. The output is a model directory the
//! server loads as it is.
//!
//! This file holds the configuration, the run's state and the training loop; `setup.rs` builds
//! a run (model, data, optimiser), `batch.rs` the batches, their losses and the failure
//! clusters, `checkpoint.rs` checkpoints, resume and the output model directory.
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::augment::{AugmentConfig, AugmentDraw};
use super::clustering::{align_to_previous, spherical_kmeans, Clustering};
use super::losses::{bce_loss, cdc_loss, fvlc_loss, set_ranking_loss, vlc_loss, RankingScores};
use super::optim::{cosine_with_warmup, AdamW, GroupConfig, ParamGroup};
use super::token_cache;
use crate::data::episodes::{EpisodeDataset, Frames};
use crate::data::splits::SplitSpec;
use crate::data::ssv2::{Ssv2Dataset, TaskText};
use adapt2reward::config::ModelConfig;
use adapt2reward::error::{Error, Result};
use adapt2reward::input::InputBuilder;
use adapt2reward::instruction::normalize;
use adapt2reward::manifest::{BackbonePaths, FileRef, Manifest, ModelFiles, FORMAT};
use adapt2reward::model::frame_encoder::FrameEncoder;
use adapt2reward::model::layers::l2_normalize;
use adapt2reward::model::{Adapter, RewardModel};
use adapt2reward::sampling::segment_random_indices;
use adapt2reward::weights::{load_tensors, save_tensors};

mod batch;
mod checkpoint;
mod setup;
#[cfg(test)]
mod tests;

/// Human videos in the SSv2 layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HumanData {
    pub root: PathBuf,
    pub labels: PathBuf,
    #[serde(default)]
    pub text: TaskText,
}

/// Loss weights (BCE off by default: it is the ablation the paper argues against; the ranking
/// loss off by default: it needs candidate sets in the data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossWeights {
    pub cdc: f64,
    pub vlc: f64,
    pub fvlc: f64,
    pub bce: f64,
    /// Ranking within candidate sets (`losses::set_ranking_loss`): every success of a set above
    /// every failure of the same set. Episodes with a `candidate_set` in their metadata then
    /// serve this loss only.
    pub rank: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            cdc: 1.0,
            vlc: 1.0,
            fvlc: 1.0,
            bce: 0.0,
            rank: 0.0,
        }
    }
}

/// Everything `a2r train` takes (a JSON file and/or flags).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// Model directory whose backbones and config the run starts from.
    pub base_model: PathBuf,
    /// Extra directories searched for backbone files.
    pub backbones: Vec<PathBuf>,
    pub robot_data: PathBuf,
    pub robot_split: SplitSpec,
    pub human_data: Option<HumanData>,
    /// Run directory: checkpoints, metrics, feature cache, and `model/` (the result).
    pub out: PathBuf,
    pub epochs: usize,
    pub batch_human: usize,
    pub batch_success: usize,
    pub batch_failure: usize,
    /// Steps per epoch (default: enough to see every successful robot video once).
    pub steps_per_epoch: Option<usize>,
    /// Learning rates: pretrained frame-encoder blocks, modules initialised at random
    /// (temporal encoder, projections, temperature), failure prompts.
    pub lr_pretrained: f64,
    pub lr_new: f64,
    pub lr_prompts: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub warmup_ratio: f64,
    /// Last N frame-encoder blocks to train (0: frozen, features cached on disk; otherwise the
    /// hidden state before those blocks is cached, computed once by a frozen copy).
    pub train_frame_blocks: usize,
    /// Where the frozen encoder's frame tokens (or the hidden states before the trained blocks)
    /// are cached (default: `out/cache`). Runs on the same data, backbone and image size can
    /// share one.
    pub cache_dir: Option<PathBuf>,
    /// Sample one random frame per segment (true) or always the frames inference uses, by the
    /// model's sampling rule (false; the frozen-encoder cache then holds only those T frames).
    pub temporal_jitter: bool,
    /// Augmented copies of each video to cache as well (tokens or hidden states), drawn
    /// once per (video, copy) from `augment`; each training sample picks the clean video or one
    /// copy at random (0: augmentations are not applied to cached features).
    pub cached_augmentations: usize,
    /// Train on the robot failures at all (false: the "no failure data" ablation drops them).
    pub failure_data: bool,
    /// Learn failure prompts for the tasks with failures (false: no pools, as in the BCE
    /// ablation).
    pub failure_prompts: bool,
    pub losses: LossWeights,
    /// Candidate sets per batch for the ranking loss (`losses.rank` > 0).
    pub ranking_sets_per_batch: usize,
    /// Which scores the ranking loss orders (both by default).
    pub ranking_scores: RankingScores,
    pub augment: AugmentConfig,
    pub cluster_iters: usize,
    pub seed: u64,
    pub model_id: Option<String>,
    /// Start from the base model's trained adapter (temporal encoder, projections, prompts,
    /// temperature) instead of a seeded one: fine-tuning a trained model on more data. The
    /// base's failure-prompt tasks must be the run's.
    pub init_adapter_from_base: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            base_model: adapt2reward::paths::default_model_dir(),
            backbones: vec![adapt2reward::paths::backbones_dir()],
            robot_data: PathBuf::new(),
            robot_split: SplitSpec::default(),
            human_data: None,
            out: PathBuf::from("runs/a2r"),
            epochs: 10,
            batch_human: 8,
            batch_success: 8,
            batch_failure: 8,
            steps_per_epoch: None,
            lr_pretrained: 5e-6,
            lr_new: 1e-4,
            lr_prompts: 1e-3,
            weight_decay: 0.02,
            beta1: 0.9,
            beta2: 0.999,
            warmup_ratio: 0.1,
            train_frame_blocks: 0,
            cache_dir: None,
            temporal_jitter: true,
            cached_augmentations: 0,
            failure_data: true,
            failure_prompts: true,
            losses: LossWeights::default(),
            ranking_sets_per_batch: 4,
            ranking_scores: RankingScores::Both,
            augment: AugmentConfig::default(),
            cluster_iters: 50,
            seed: 0,
            model_id: None,
            init_adapter_from_base: false,
        }
    }
}

/// One training video, from either domain.
#[derive(Debug, Clone)]
struct Video {
    key: String,
    task: String,
    success: bool,
    human: bool,
    source: VideoSource,
}

/// The episodes of one candidate set (metadata `candidate_set`: candidates a planner proposed
/// from one scene and start state), split by outcome; only sets with both are kept.
#[derive(Debug, Clone)]
struct CandidateSet {
    task: String,
    successes: Vec<Video>,
    failures: Vec<Video>,
}

#[derive(Debug, Clone)]
enum VideoSource {
    Robot(usize),
    Human(String),
}

/// Metrics of one step or epoch (one JSON line each in `metrics.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepLog {
    pub kind: String,
    pub epoch: usize,
    pub step: usize,
    pub lr_scale: f64,
    pub loss: f64,
    pub cdc: f64,
    pub vlc: f64,
    pub fvlc: f64,
    pub bce: f64,
    /// The ranking loss within candidate sets (0 when off).
    #[serde(default)]
    pub rank: f64,
    pub temperature: f64,
    /// Wall time of the step and videos in its batch (training throughput).
    #[serde(default)]
    pub seconds: f64,
    #[serde(default)]
    pub videos: usize,
}

/// What a checkpoint records besides tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointState {
    epoch: usize,
    step: usize,
    tasks: Vec<String>,
    clusters: BTreeMap<String, Clustering>,
    failure_keys: BTreeMap<String, Vec<String>>,
}

struct Run {
    cfg: TrainConfig,
    model: RewardModel,
    base: Manifest,
    adapter_vars: candle_nn::VarMap,
    frame_vars: Option<candle_nn::VarMap>,
    opt: AdamW,
    robot: EpisodeDataset,
    human: Option<Ssv2Dataset>,
    videos: Vec<Video>,
    /// Candidate sets for the ranking loss (empty unless `losses.rank` > 0).
    sets: Vec<CandidateSet>,
    /// Pool tasks (normalised) in prompt order.
    tasks: Vec<String>,
    /// All task texts (normalised) → label.
    labels: HashMap<String, u32>,
    pooled_text: HashMap<String, Tensor>,
    clusters: BTreeMap<String, Clustering>,
    failure_keys: BTreeMap<String, Vec<String>>,
    /// The frame-token cache (hidden states with trained frame blocks).
    cache_dir: PathBuf,
    /// With trained frame blocks: a frozen copy of the frame encoder on its f32 inference
    /// layers, which runs the model's `frozen_frame_layers`; the cache then holds its hidden
    /// states, and each step runs only the trained blocks from them.
    prefix: Option<FrameEncoder>,
    /// How many videos' frames went through a frozen encoder to fill the cache (a count the
    /// tests read: the frozen layers run once per cached file, never once per step).
    encoded: std::sync::atomic::AtomicUsize,
    /// The model's one path from frames to input (sampling rule, T, preprocessing).
    input: InputBuilder,
    device: Device,
}

fn varmap_from(tensors: HashMap<String, Tensor>) -> Result<candle_nn::VarMap> {
    let vm = candle_nn::VarMap::new();
    {
        let mut data = vm
            .data()
            .lock()
            .map_err(|_| Error::InvalidInput("var map lock".into()))?;
        for (k, t) in tensors {
            data.insert(k, Var::from_tensor(&t)?);
        }
    }
    Ok(vm)
}

fn vars_of(vm: &candle_nn::VarMap) -> Result<Vec<(String, Var)>> {
    let data = vm
        .data()
        .lock()
        .map_err(|_| Error::InvalidInput("var map lock".into()))?;
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// 64-bit FNV-1a (a stable hash: std's is salted per process).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f32>().map(|v| v as f64).unwrap_or(f64::NAN)
}

impl Run {
    fn step(
        &mut self,
        epoch: usize,
        step: usize,
        total: usize,
        rng: &mut rand::rngs::StdRng,
    ) -> Result<StepLog> {
        let t0 = std::time::Instant::now();
        let (total_loss, [cdc, vlc, fvlc, bce, rank], n_videos) = self.batch_loss(rng)?;
        let grads = total_loss.backward()?;
        let warmup = (self.cfg.warmup_ratio * total as f64).round() as usize;
        let global_step = epoch * self.steps_per_epoch() + step;
        let scale = cosine_with_warmup(global_step, warmup, total, 0.0);
        self.opt.step(&grads, scale)?;
        // The prompts and the text projection moved: cached instruction features are stale.
        self.model.clear_text_cache();
        // Keep τ in its range.
        let t = self.model.adapter.temperature.clamp(
            self.model.config.temperature_min,
            self.model.config.temperature_max,
        )?;
        if let Some(var) = self
            .adapter_vars
            .data()
            .lock()
            .ok()
            .and_then(|d| d.get("temperature").cloned())
        {
            var.set(&t)?;
        }
        Ok(StepLog {
            kind: "step".into(),
            epoch,
            step: global_step,
            lr_scale: scale,
            loss: scalar(&total_loss),
            cdc: scalar(&cdc),
            vlc: scalar(&vlc),
            fvlc: scalar(&fvlc),
            bce: scalar(&bce),
            rank: scalar(&rank),
            temperature: self.model.temperature().unwrap_or(f64::NAN),
            seconds: t0.elapsed().as_secs_f64(),
            videos: n_videos,
        })
    }
}

/// `loss.png`: the loss and its parts per step, from `metrics.jsonl`.
pub fn plot_losses(metrics: &Path, png: &Path) -> Result<()> {
    let text = std::fs::read_to_string(metrics).map_err(|e| Error::io(metrics, e))?;
    let logs: Vec<StepLog> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let series = |name: &str, f: fn(&StepLog) -> f64| crate::plot::Series {
        name: name.to_string(),
        points: logs.iter().map(|l| (l.step as f64, f(l))).collect(),
    };
    crate::plot::line_chart(
        png,
        "Adapt2Reward training loss",
        "step",
        "loss",
        &[
            series("total", |l| l.loss),
            series("CDC", |l| l.cdc),
            series("VLC", |l| l.vlc),
            series("fVLC", |l| l.fvlc),
            series("BCE", |l| l.bce),
            series("rank", |l| l.rank),
        ],
    )
}

/// What `train` reports.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub model_dir: PathBuf,
    pub model_id: String,
    pub epochs_run: usize,
    pub steps: usize,
    pub last: Option<StepLog>,
    /// What ran the frame encoder's layers: `oneDNN <kernel>` or `candle` for a frozen
    /// encoder (the f32 inference layers); None when its last blocks were trained.
    pub frame_encoder_backend: Option<String>,
}

/// What [`fill_cache`] did: token files computed and written, and those already cached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CacheFill {
    pub computed: usize,
    pub present: usize,
}

/// Encodes every training video (the contrastive pools' and the candidate sets'), clean and
/// each cached augmented copy, into the frozen-encoder token cache, without training: a run
/// started afterwards (or alongside another job, e.g. while its candidate sets are still being
/// mined) finds its tokens on disk and steps at a steady rate from the first step. Resumable:
/// files already cached are read, not recomputed. `progress(done, total)` after each file.
/// With trained frame blocks the files hold the hidden states before those blocks.
pub fn fill_cache(cfg: TrainConfig, mut progress: impl FnMut(usize, usize)) -> Result<CacheFill> {
    let run = Run::new(cfg)?;
    let dir = run.cache_dir.clone();
    let mut videos: Vec<&Video> = run.videos.iter().collect();
    for set in &run.sets {
        videos.extend(set.successes.iter().chain(&set.failures));
    }
    let copies = run.cfg.cached_augmentations + 1;
    let total = videos.len() * copies;
    let mut fill = CacheFill {
        computed: 0,
        present: 0,
    };
    for v in videos {
        let mut frames = None;
        for copy in 0..copies {
            let (path, aug) = run.cache_entry(v, &dir, copy);
            if run.cached_at(&path).is_some() {
                fill.present += 1;
            } else {
                let f = match frames.take() {
                    Some(f) => f,
                    None => run.load_frames(v)?,
                };
                run.encode_to_cache(&f, &path, aug)?;
                frames = Some(f);
                fill.computed += 1;
            }
            progress(fill.computed + fill.present, total);
        }
    }
    Ok(fill)
}

/// Trains; `resume` continues from the latest checkpoint in `cfg.out`. `stop_after_epochs`
/// ends the run early (after that many epochs of this invocation) without writing the model,
/// as an interruption would. `progress` sees every step.
pub fn train(
    cfg: TrainConfig,
    resume: bool,
    stop_after_epochs: Option<usize>,
    mut progress: impl FnMut(&StepLog, usize),
) -> Result<TrainSummary> {
    std::fs::create_dir_all(&cfg.out).map_err(|e| Error::io(&cfg.out, e))?;
    let mut run = Run::new(cfg)?;
    let start = if resume { run.resume()? } else { 0 };
    if run.clusters.is_empty() {
        run.recluster(0)?;
    }
    let spe = run.steps_per_epoch();
    let total = spe * run.cfg.epochs;
    let metrics_path = run.cfg.out.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|e| Error::io(&metrics_path, e))?;
    let mut last = None;
    let mut ran = 0;
    for epoch in start..run.cfg.epochs {
        if stop_after_epochs.is_some_and(|n| ran >= n) {
            return Ok(TrainSummary {
                model_dir: run.cfg.out.join("model"),
                model_id: String::new(),
                epochs_run: ran,
                steps: run.opt.step,
                last,
                frame_encoder_backend: run.model.frame_encoder.inference_backend(),
            });
        }
        // Deterministic per epoch, so a resumed run draws what the uninterrupted one would.
        let mut rng =
            rand::rngs::StdRng::seed_from_u64(run.cfg.seed.wrapping_mul(1_000_003) ^ epoch as u64);
        for s in 0..spe {
            let log = run.step(epoch, s, total, &mut rng)?;
            writeln!(
                metrics,
                "{}",
                serde_json::to_string(&log).unwrap_or_default()
            )
            .map_err(|e| Error::io(&metrics_path, e))?;
            progress(&log, total);
            last = Some(log);
        }
        run.recluster(epoch + 1)?;
        run.save_checkpoint(epoch)?;
        plot_losses(&metrics_path, &run.cfg.out.join("loss.png"))?;
        ran += 1;
    }
    let manifest = run.write_model()?;
    Ok(TrainSummary {
        model_dir: run.cfg.out.join("model"),
        model_id: manifest.model_id,
        epochs_run: ran,
        steps: run.opt.step,
        last,
        frame_encoder_backend: run.model.frame_encoder.inference_backend(),
    })
}
