//! `a2r train`: the Adapt2Reward trainer. Batches of B_h human videos, B_r successful and B_f
//! failed robot videos; CDC + VLC (+ failure texts as negatives) + fVLC (+ BCE for the
//! ablation); AdamW with parameter groups and a cosine schedule; failure clustering at every
//! epoch boundary, aligned across epochs; a checkpoint per epoch and resume; a metrics log; frame
//! features cached on disk when the frame encoder is frozen. The output is a model directory the
//! server loads as it is.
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
use super::losses::{bce_loss, cdc_loss, fvlc_loss, vlc_loss};
use super::optim::{cosine_with_warmup, AdamW, GroupConfig, ParamGroup};
use super::token_cache;
use crate::config::ModelConfig;
use crate::data::episodes::{EpisodeDataset, Frames};
use crate::data::splits::SplitSpec;
use crate::data::ssv2::{Ssv2Dataset, TaskText};
use crate::error::{Error, Result};
use crate::input::InputBuilder;
use crate::instruction::normalize;
use crate::manifest::{resolve, FileRef, Manifest, ModelFiles, FORMAT};
use crate::model::frame_encoder::FrameEncoder;
use crate::model::layers::l2_normalize;
use crate::model::text_encoder::{TextEncoder, TextTokenizer, IGNORED_KEYS};
use crate::model::{Adapter, RewardModel};
use crate::sampling::segment_random_indices;
use crate::weights::{load_tensors, save_tensors, verify_sha256, CheckedWeights};

/// Human videos in the SSv2 layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HumanData {
    pub root: PathBuf,
    pub labels: PathBuf,
    #[serde(default)]
    pub text: TaskText,
}

/// Loss weights (BCE off by default: it is the ablation the paper argues against).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    pub cdc: f64,
    pub vlc: f64,
    pub fvlc: f64,
    pub bce: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            cdc: 1.0,
            vlc: 1.0,
            fvlc: 1.0,
            bce: 0.0,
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
    /// Last N frame-encoder blocks to train (0: frozen, features cached on disk).
    pub train_frame_blocks: usize,
    /// Where the frozen encoder's frame tokens are cached (default: `out/cache`). Runs on the
    /// same data, backbone and image size can share one.
    pub cache_dir: Option<PathBuf>,
    /// Sample one random frame per segment (true) or always the frames inference uses, by the
    /// model's sampling rule (false; the frozen-encoder cache then holds only those T frames).
    pub temporal_jitter: bool,
    /// With a frozen (cached) encoder: augmented copies of each video to cache as well, drawn
    /// once per (video, copy) from `augment`; each training sample picks the clean video or one
    /// copy at random (0: augmentations are not applied to cached features).
    pub cached_augmentations: usize,
    /// Train on the robot failures at all (false: the "no failure data" ablation drops them).
    pub failure_data: bool,
    /// Learn failure prompts for the tasks with failures (false: no pools, as in the BCE
    /// ablation).
    pub failure_prompts: bool,
    pub losses: LossWeights,
    pub augment: AugmentConfig,
    pub cluster_iters: usize,
    pub seed: u64,
    pub model_id: Option<String>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            base_model: crate::paths::default_model_dir(),
            backbones: vec![crate::paths::backbones_dir()],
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
            augment: AugmentConfig::default(),
            cluster_iters: 50,
            seed: 0,
            model_id: None,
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
    /// Pool tasks (normalised) in prompt order.
    tasks: Vec<String>,
    /// All task texts (normalised) → label.
    labels: HashMap<String, u32>,
    pooled_text: HashMap<String, Tensor>,
    clusters: BTreeMap<String, Clustering>,
    failure_keys: BTreeMap<String, Vec<String>>,
    cache_dir: Option<PathBuf>,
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
    fn new(cfg: TrainConfig) -> Result<Self> {
        let device = Device::Cpu;
        let base = Manifest::read(&cfg.base_model)?;
        let mcfg: ModelConfig = base.config.clone();
        let robot = EpisodeDataset::open(&cfg.robot_data)?;
        let human = match &cfg.human_data {
            Some(h) => Some(Ssv2Dataset::open(&h.root, &h.labels, h.text)?),
            None => None,
        };
        let mut videos = Vec::new();
        let selected = robot
            .records()
            .iter()
            .enumerate()
            .filter(|(_, r)| cfg.robot_split.matches(r) && (cfg.failure_data || r.success));
        for (idx, r) in selected {
            videos.push(Video {
                key: format!("robot/{}", r.id),
                task: normalize(&r.instruction),
                success: r.success,
                human: false,
                source: VideoSource::Robot(idx),
            });
        }
        if let Some(h) = &human {
            for v in h.videos() {
                videos.push(Video {
                    key: format!("human/{}", v.id),
                    task: normalize(&v.text),
                    success: true,
                    human: true,
                    source: VideoSource::Human(v.id.clone()),
                });
            }
        }
        // Pools for the robot tasks that have failures; labels for every task text.
        let mut tasks: Vec<String> = videos
            .iter()
            .filter(|v| cfg.failure_prompts && !v.human && !v.success)
            .map(|v| v.task.clone())
            .collect();
        tasks.sort();
        tasks.dedup();
        let mut label_texts: Vec<String> = videos.iter().map(|v| v.task.clone()).collect();
        label_texts.sort();
        label_texts.dedup();
        let labels = label_texts
            .iter()
            .enumerate()
            .map(|(i, t)| (t.clone(), i as u32))
            .collect();

        let search = cfg.backbones.clone();
        let path_of = |f: &FileRef| -> Result<PathBuf> {
            let p = resolve(&cfg.base_model, &search, f)?;
            verify_sha256(&p, &f.sha256)?;
            Ok(p)
        };
        let frame_path = path_of(&base.files.frame_encoder)?;
        let text_path = path_of(&base.files.text_encoder)?;
        let tok_path = path_of(&base.files.tokenizer)?;
        let n_layers = mcfg.frame_encoder.num_hidden_layers;
        let train_blocks = cfg.train_frame_blocks.min(n_layers);
        let (frame_encoder, frame_vars) = if train_blocks == 0 {
            let f = CheckedWeights::open(&frame_path)?.load(&device, &[], |vb| {
                FrameEncoder::load(&mcfg.frame_encoder, mcfg.image_height, mcfg.image_width, vb)
            })?;
            (f, None)
        } else {
            let vm = varmap_from(load_tensors(&frame_path)?)?;
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &device);
            let f =
                FrameEncoder::load(&mcfg.frame_encoder, mcfg.image_height, mcfg.image_width, vb)?;
            (f, Some(vm))
        };
        let text_encoder = CheckedWeights::open(&text_path)?.load(&device, IGNORED_KEYS, |vb| {
            TextEncoder::load(&mcfg.text_encoder, vb)
        })?;
        let tokenizer = TextTokenizer::from_file(&tok_path, mcfg.max_text_tokens)?;
        let adapter_vars = varmap_from(
            crate::init::seeded_adapter(&mcfg, tasks.len(), cfg.seed)?
                .into_iter()
                .collect(),
        )?;
        let adapter = Adapter::load(
            &mcfg,
            tasks.len(),
            VarBuilder::from_varmap(&adapter_vars, DType::F32, &device),
        )?;
        let mut model = RewardModel::new(
            mcfg.clone(),
            frame_encoder,
            text_encoder,
            tokenizer,
            adapter,
            tasks.clone(),
            device.clone(),
        );
        model.frozen_frame_layers = n_layers - train_blocks;

        // Parameter groups.
        let mut new_vars = Vec::new();
        let mut prompt_vars = Vec::new();
        for (k, v) in vars_of(&adapter_vars)? {
            if k.starts_with("failure_prompts.") {
                prompt_vars.push((k, v));
            } else {
                new_vars.push((k, v));
            }
        }
        let mut groups = vec![
            ParamGroup {
                name: "new".into(),
                config: GroupConfig {
                    lr: cfg.lr_new,
                    weight_decay: cfg.weight_decay,
                },
                vars: new_vars,
            },
            ParamGroup {
                name: "prompts".into(),
                config: GroupConfig {
                    lr: cfg.lr_prompts,
                    weight_decay: 0.0,
                },
                vars: prompt_vars,
            },
        ];
        if let Some(vm) = &frame_vars {
            let first = n_layers - train_blocks;
            let trained: Vec<(String, Var)> = vars_of(vm)?
                .into_iter()
                .filter(|(k, _)| {
                    k.starts_with("layernorm.")
                        || k.strip_prefix("encoder.layer.")
                            .and_then(|r| r.split('.').next())
                            .and_then(|n| n.parse::<usize>().ok())
                            .is_some_and(|n| n >= first)
                })
                .collect();
            groups.push(ParamGroup {
                name: "frame_encoder".into(),
                config: GroupConfig {
                    lr: cfg.lr_pretrained,
                    weight_decay: cfg.weight_decay,
                },
                vars: trained,
            });
        }
        let opt = AdamW::new(groups, cfg.beta1, cfg.beta2);

        // Pooled (frozen-encoder) sentence features of every task text.
        let mut pooled_text = HashMap::new();
        for t in &label_texts {
            let ids = model.tokenizer.encode(t)?;
            pooled_text.insert(t.clone(), model.sentence_feature(&ids, None)?.detach());
        }
        let cache_root = cfg
            .cache_dir
            .clone()
            .unwrap_or_else(|| cfg.out.join("cache"));
        let cache_dir = (train_blocks == 0).then(|| {
            cache_root.join(format!(
                "frame-tokens-{}-{}x{}{}",
                &base.files.frame_encoder.sha256[..12],
                mcfg.image_width,
                mcfg.image_height,
                if cfg.temporal_jitter {
                    String::new()
                } else {
                    // `-mid{T}` for segment middles, as before the rule was a setting.
                    format!("-{}{}", mcfg.sampling.tag(), mcfg.frames)
                }
            ))
        });
        let input = InputBuilder::new(&mcfg);
        Ok(Self {
            cfg,
            model,
            base,
            adapter_vars,
            frame_vars,
            opt,
            robot,
            human,
            videos,
            tasks,
            labels,
            pooled_text,
            clusters: BTreeMap::new(),
            failure_keys: BTreeMap::new(),
            cache_dir,
            input,
            device,
        })
    }

    fn load_frames(&self, v: &Video) -> Result<Frames> {
        match &v.source {
            VideoSource::Robot(i) => self.robot.load_frames(&self.robot.records()[*i]),
            VideoSource::Human(id) => match &self.human {
                Some(h) => h.load_frames(id),
                None => Err(Error::InvalidInput("no human dataset".into())),
            },
        }
    }

    /// Frame tokens [n, P, D] of every frame of a video (or of augmented copy `copy` > 0), from
    /// the disk cache (frozen encoder).
    fn cached_tokens(&self, v: &Video, dir: &Path, copy: usize) -> Result<Tensor> {
        let (path, aug) = if copy == 0 {
            (token_cache::file(dir, &v.key, ""), None)
        } else {
            // The copy's draw depends only on the video, the copy and the augmentation config,
            // so runs sharing the cache see the same copies.
            let conf = serde_json::to_string(&self.cfg.augment).unwrap_or_default();
            let stem = v.key.replace('/', "__");
            let key = fnv1a(format!("{stem}|{copy}|{conf}").as_bytes());
            let mut r = rand::rngs::StdRng::seed_from_u64(key);
            (
                token_cache::file(dir, &v.key, &format!(".aug{copy}-{:08x}", key as u32)),
                Some(AugmentDraw::sample(&self.cfg.augment, &mut r)),
            )
        };
        let positions = self.model.config.temporal.positions_per_frame();
        if let Some(x) = token_cache::load(&path, positions) {
            return Ok(x);
        }
        let frames = self.load_frames(v)?;
        let idx = if self.cfg.temporal_jitter {
            (0..frames.t).collect::<Vec<_>>()
        } else {
            self.input.indices(frames.t)
        };
        let images = self.preprocess(&frames, &idx, aug)?;
        let tokens = self.model.frame_tokens(&images)?.detach();
        token_cache::store(&path, &tokens)?;
        Ok(tokens)
    }

    fn preprocess(&self, f: &Frames, idx: &[usize], aug: Option<AugmentDraw>) -> Result<Tensor> {
        let mut data = self.input.buffer(idx.len());
        let draw = aug.unwrap_or_else(AugmentDraw::identity);
        let pre = self.input.preprocessor();
        self.input
            .fill_with(idx, &mut data, |i, slot| {
                draw.apply(f.frame(i), f.w as u32, f.h as u32, pre, slot)
            })
            .map_err(|e| Error::InvalidInput(format!("{e}")))?;
        self.input.tensor(data, &self.device)
    }

    /// Frame tokens [T, P, D] of the sampled frames of a video.
    fn video_tokens<R: Rng>(&self, v: &Video, rng: Option<&mut R>) -> Result<Tensor> {
        let t = self.model.config.frames;
        if let Some(dir) = &self.cache_dir {
            let mut rng = rng;
            let copy = match (&mut rng, self.cfg.cached_augmentations) {
                (Some(r), a) if a > 0 => r.random_range(0..=a),
                _ => 0,
            };
            let all = self.cached_tokens(v, dir, copy)?;
            if !self.cfg.temporal_jitter {
                return Ok(all);
            }
            let n = all.dim(0)?;
            let idx = match rng {
                Some(r) => segment_random_indices(n, t, r),
                None => self.input.indices(n),
            };
            let idx: Vec<u32> = idx.into_iter().map(|i| i as u32).collect();
            return Ok(all.index_select(&Tensor::new(idx.as_slice(), &self.device)?, 0)?);
        }
        let frames = self.load_frames(v)?;
        let (idx, aug) = match rng {
            Some(r) => {
                let idx = if self.cfg.temporal_jitter {
                    segment_random_indices(frames.t, t, r)
                } else {
                    self.input.indices(frames.t)
                };
                (idx, Some(AugmentDraw::sample(&self.cfg.augment, r)))
            }
            None => (self.input.indices(frames.t), None),
        };
        let images = self.preprocess(&frames, &idx, aug)?;
        Ok(self.model.frame_tokens(&images)?)
    }

    fn video_features(&self, tokens: &[Tensor]) -> Result<Tensor> {
        Ok(self.model.video_features(&Tensor::cat(tokens, 0)?)?)
    }

    fn text_features(&self, task: &str) -> Result<Tensor> {
        let pooled = self
            .pooled_text
            .get(task)
            .ok_or_else(|| Error::InvalidInput(format!("no text feature for {task:?}")))?;
        Ok(l2_normalize(&candle_nn::Module::forward(
            &self.model.adapter.text_proj,
            pooled,
        )?)?)
    }

    fn failure_features(&self, task: &str) -> Result<Option<Tensor>> {
        let Some(ti) = self.tasks.iter().position(|t| t == task) else {
            return Ok(None);
        };
        let ids = self.model.tokenizer.encode(task)?;
        let feats = self
            .model
            .prompted_sentence_features(&ids, &self.model.adapter.prompts[ti])?;
        Ok(Some(l2_normalize(&candle_nn::Module::forward(
            &self.model.adapter.text_proj,
            &feats,
        )?)?))
    }

    /// Spherical k-means of each pool task's failure videos, aligned with the previous epoch.
    fn recluster(&mut self, epoch: usize) -> Result<()> {
        let k = self.model.config.prompts_per_task;
        let mut clusters = BTreeMap::new();
        let mut keys = BTreeMap::new();
        for task in self.tasks.clone() {
            let fails: Vec<Video> = self
                .videos
                .iter()
                .filter(|v| !v.human && !v.success && v.task == task)
                .cloned()
                .collect();
            let mut feats = Vec::with_capacity(fails.len());
            for chunk in fails.chunks(16) {
                let tokens = chunk
                    .iter()
                    .map(|v| self.video_tokens::<rand::rngs::StdRng>(v, None))
                    .collect::<Result<Vec<_>>>()?;
                let f: Vec<Vec<f32>> = self.video_features(&tokens)?.detach().to_vec2()?;
                feats.extend(f);
            }
            let c = spherical_kmeans(
                &feats,
                k,
                self.cfg.cluster_iters,
                self.cfg.seed ^ epoch as u64,
            );
            let c = match self.clusters.get(&task) {
                Some(prev) => align_to_previous(&prev.centres, c),
                None => c,
            };
            keys.insert(task.clone(), fails.iter().map(|v| v.key.clone()).collect());
            clusters.insert(task, c);
        }
        self.clusters = clusters;
        self.failure_keys = keys;
        Ok(())
    }

    fn cluster_of(&self, v: &Video) -> u32 {
        let (Some(c), Some(keys)) = (self.clusters.get(&v.task), self.failure_keys.get(&v.task))
        else {
            return 0;
        };
        keys.iter()
            .position(|k| *k == v.key)
            .and_then(|i| c.assignments.get(i))
            .map(|&a| a as u32)
            .unwrap_or(0)
    }

    fn steps_per_epoch(&self) -> usize {
        let succ = self.videos.iter().filter(|v| !v.human && v.success).count();
        self.cfg
            .steps_per_epoch
            .unwrap_or_else(|| succ.div_ceil(self.cfg.batch_success.max(1)))
            .max(1)
    }

    fn sample(pool: &[&Video], n: usize, rng: &mut impl Rng) -> Vec<Video> {
        if pool.is_empty() || n == 0 {
            return Vec::new();
        }
        let mut out: Vec<Video> = pool
            .choose_multiple(rng, n.min(pool.len()))
            .map(|v| (*v).clone())
            .collect();
        while out.len() < n {
            if let Some(v) = pool.choose(rng) {
                out.push((*v).clone());
            }
        }
        out
    }

    /// The weighted loss of one sampled batch, its parts (cdc, vlc, fvlc, bce) and its size.
    fn batch_loss(&self, rng: &mut rand::rngs::StdRng) -> Result<(Tensor, [Tensor; 4], usize)> {
        let humans: Vec<&Video> = self.videos.iter().filter(|v| v.human).collect();
        let succ: Vec<&Video> = self
            .videos
            .iter()
            .filter(|v| !v.human && v.success)
            .collect();
        let fail: Vec<&Video> = self
            .videos
            .iter()
            .filter(|v| !v.human && !v.success)
            .collect();
        let batch_h = Self::sample(&humans, self.cfg.batch_human, rng);
        let batch_s = Self::sample(&succ, self.cfg.batch_success, rng);
        let batch_f = Self::sample(&fail, self.cfg.batch_failure, rng);
        let positives: Vec<Video> = batch_h.into_iter().chain(batch_s).collect();
        let mut tokens = Vec::new();
        for v in positives.iter().chain(&batch_f) {
            tokens.push(self.video_tokens(v, Some(&mut *rng))?);
        }
        let all_v = self.video_features(&tokens)?;
        let n_pos = positives.len();
        let tau = self
            .model
            .adapter
            .temperature
            .clamp(
                self.model.config.temperature_min,
                self.model.config.temperature_max,
            )?
            .squeeze(0)?;
        let zero = Tensor::zeros((), DType::F32, &self.device)?;
        let w = self.cfg.losses.clone();

        // Distinct task texts of the batch.
        let mut batch_tasks: Vec<String> = positives
            .iter()
            .chain(&batch_f)
            .map(|v| v.task.clone())
            .collect();
        batch_tasks.sort();
        batch_tasks.dedup();
        let mut text_feats = HashMap::new();
        let mut fail_feats = HashMap::new();
        for t in &batch_tasks {
            text_feats.insert(t.clone(), self.text_features(t)?);
            if let Some(f) = self.failure_features(t)? {
                fail_feats.insert(t.clone(), f);
            }
        }
        let (mut cdc, mut vlc, mut fvlc, mut bce) =
            (zero.clone(), zero.clone(), zero.clone(), zero.clone());
        if n_pos > 0 {
            let v = all_v.narrow(0, 0, n_pos)?;
            let global: Vec<u32> = positives.iter().map(|p| self.labels[&p.task]).collect();
            if w.cdc != 0.0 {
                cdc = cdc_loss(&v, &global, &tau)?;
            }
            if w.vlc != 0.0 {
                let mut uniq: Vec<String> = positives.iter().map(|p| p.task.clone()).collect();
                uniq.sort();
                uniq.dedup();
                let local: Vec<u32> = positives
                    .iter()
                    .map(|p| uniq.iter().position(|u| *u == p.task).unwrap_or(0) as u32)
                    .collect();
                let texts = Tensor::cat(
                    &uniq
                        .iter()
                        .map(|u| text_feats[u].clone())
                        .collect::<Vec<_>>(),
                    0,
                )?;
                let pools: Vec<Option<Tensor>> =
                    uniq.iter().map(|u| fail_feats.get(u).cloned()).collect();
                vlc = vlc_loss(&v, &local, &texts, &pools, &tau)?;
            }
        }
        let with_pool: Vec<usize> = (0..batch_f.len())
            .filter(|&i| fail_feats.contains_key(&batch_f[i].task))
            .collect();
        if w.fvlc != 0.0 && !with_pool.is_empty() {
            let idx: Vec<u32> = with_pool.iter().map(|&i| (n_pos + i) as u32).collect();
            let vf = all_v.index_select(&Tensor::new(idx.as_slice(), &self.device)?, 0)?;
            let tt = Tensor::cat(
                &with_pool
                    .iter()
                    .map(|&i| text_feats[&batch_f[i].task].clone())
                    .collect::<Vec<_>>(),
                0,
            )?;
            let ff = Tensor::stack(
                &with_pool
                    .iter()
                    .map(|&i| fail_feats[&batch_f[i].task].clone())
                    .collect::<Vec<_>>(),
                0,
            )?;
            let ks: Vec<u32> = with_pool
                .iter()
                .map(|&i| self.cluster_of(&batch_f[i]))
                .collect();
            fvlc = fvlc_loss(&vf, &tt, &ff, &ks, &tau)?;
        }
        if w.bce != 0.0 {
            let robot: Vec<usize> = (0..n_pos + batch_f.len())
                .filter(|&i| i >= n_pos || !positives[i].human)
                .collect();
            if !robot.is_empty() {
                let vids: Vec<&Video> = robot
                    .iter()
                    .map(|&i| {
                        if i < n_pos {
                            &positives[i]
                        } else {
                            &batch_f[i - n_pos]
                        }
                    })
                    .collect();
                let idx: Vec<u32> = robot.iter().map(|&i| i as u32).collect();
                let vr = all_v.index_select(&Tensor::new(idx.as_slice(), &self.device)?, 0)?;
                let tr = Tensor::cat(
                    &vids
                        .iter()
                        .map(|v| text_feats[&v.task].clone())
                        .collect::<Vec<_>>(),
                    0,
                )?;
                let ys: Vec<bool> = vids.iter().map(|v| v.success).collect();
                bce = bce_loss(&vr, &tr, &ys)?;
            }
        }
        let total_loss =
            ((((&cdc * w.cdc)? + (&vlc * w.vlc)?)? + (&fvlc * w.fvlc)?)? + (&bce * w.bce)?)?;
        Ok((total_loss, [cdc, vlc, fvlc, bce], tokens.len()))
    }

    fn step(
        &mut self,
        epoch: usize,
        step: usize,
        total: usize,
        rng: &mut rand::rngs::StdRng,
    ) -> Result<StepLog> {
        let t0 = std::time::Instant::now();
        let (total_loss, [cdc, vlc, fvlc, bce], n_videos) = self.batch_loss(rng)?;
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
            temperature: self.model.temperature().unwrap_or(f64::NAN),
            seconds: t0.elapsed().as_secs_f64(),
            videos: n_videos,
        })
    }

    fn checkpoint_dir(&self, epoch: usize) -> PathBuf {
        self.cfg
            .out
            .join("checkpoints")
            .join(format!("epoch-{epoch:03}"))
    }

    fn save_checkpoint(&self, epoch: usize) -> Result<()> {
        let dir = self.checkpoint_dir(epoch);
        let tmp = dir.with_extension("part");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        self.adapter_vars.save(tmp.join("adapter.safetensors"))?;
        if let Some(vm) = &self.frame_vars {
            vm.save(tmp.join("frame_encoder.safetensors"))?;
        }
        save_tensors(&self.opt.state(), &tmp.join("optimizer.safetensors"))?;
        let state = CheckpointState {
            epoch,
            step: self.opt.step,
            tasks: self.tasks.clone(),
            clusters: self.clusters.clone(),
            failure_keys: self.failure_keys.clone(),
        };
        let p = tmp.join("state.json");
        std::fs::write(&p, serde_json::to_string_pretty(&state).unwrap_or_default())
            .map_err(|e| Error::io(&p, e))?;
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir).map_err(|e| Error::io(&dir, e))
    }

    /// Restores the latest checkpoint; returns the epoch to continue with.
    fn resume(&mut self) -> Result<usize> {
        let root = self.cfg.out.join("checkpoints");
        let Ok(rd) = std::fs::read_dir(&root) else {
            return Ok(0);
        };
        let mut dirs: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_dir()
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("epoch-") && !n.ends_with(".part"))
            })
            .collect();
        dirs.sort();
        let Some(dir) = dirs.last() else { return Ok(0) };
        let sp = dir.join("state.json");
        let state: CheckpointState =
            serde_json::from_str(&std::fs::read_to_string(&sp).map_err(|e| Error::io(&sp, e))?)
                .map_err(|e| Error::Json {
                    path: sp.clone(),
                    message: e.to_string(),
                })?;
        if state.tasks != self.tasks {
            return Err(Error::InvalidInput(format!(
                "{}: checkpoint tasks {:?} differ from the run's {:?}",
                sp.display(),
                state.tasks,
                self.tasks
            )));
        }
        for (name, t) in load_tensors(&dir.join("adapter.safetensors"))? {
            self.adapter_vars.set_one(&name, &t)?;
        }
        if let Some(vm) = &mut self.frame_vars {
            for (name, t) in load_tensors(&dir.join("frame_encoder.safetensors"))? {
                vm.set_one(&name, &t)?;
            }
        }
        self.opt.load_state(
            load_tensors(&dir.join("optimizer.safetensors"))?,
            state.step,
        );
        self.clusters = state.clusters;
        self.failure_keys = state.failure_keys;
        Ok(state.epoch + 1)
    }

    fn write_model(&self) -> Result<Manifest> {
        let out = self.cfg.out.join("model");
        std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
        let adapter = out.join("adapter.safetensors");
        self.adapter_vars.save(&adapter)?;
        let frame_encoder = match &self.frame_vars {
            Some(vm) => {
                let p = out.join("frame_encoder.safetensors");
                vm.save(&p)?;
                FileRef::of(&p)?
            }
            None => self.base.files.frame_encoder.clone(),
        };
        let (tokenizer, text_encoder) = (
            self.base.files.tokenizer.clone(),
            self.base.files.text_encoder.clone(),
        );
        // Backbone files the base model directory holds itself (tiny test models) are copied;
        // the others are found by the server in the backbone directory, checked by hash.
        let mut shared = vec![&tokenizer, &text_encoder];
        if self.frame_vars.is_none() {
            shared.push(&frame_encoder);
        }
        for f in shared {
            let src = self.cfg.base_model.join(&f.file);
            if src.is_file() {
                std::fs::copy(&src, out.join(&f.file)).map_err(|e| Error::io(&src, e))?;
            }
        }
        let manifest = Manifest {
            format: FORMAT.into(),
            model_id: self
                .cfg
                .model_id
                .clone()
                .unwrap_or_else(|| format!("a2r-trained-seed{}", self.cfg.seed)),
            adapter_trained: true,
            config: self.model.config.clone(),
            files: ModelFiles {
                frame_encoder,
                text_encoder,
                tokenizer,
                adapter: FileRef::of(&adapter)?,
            },
            failure_prompt_tasks: self.tasks.clone(),
            provenance: serde_json::json!({
                "trained_from": self.base.model_id,
                "config": self.cfg,
                "clusters": self.clusters.iter().map(|(k, c)| (k.clone(), c.sizes.clone())).collect::<BTreeMap<_, _>>(),
            }),
        };
        manifest.write(&out)?;
        Ok(manifest)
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
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::episodes::{write_synthetic, SynthOptions};
    use crate::init::{init_model, BackboneSource};

    /// A run on a tiny random model and 12 synthetic episodes (batches of 4 + 4), its
    /// failure clusters made; `tweak` adjusts the configuration first.
    fn tiny_run(dir: &std::path::Path, tweak: impl FnOnce(&mut TrainConfig)) -> Run {
        let base = dir.join("base");
        init_model(&base, BackboneSource::Tiny, &[], 1, None).expect("tiny");
        let data = dir.join("data");
        write_synthetic(
            &data,
            &SynthOptions {
                episodes: 12,
                seed: 1,
                frames: 8,
                height: 42,
                width: 56,
            },
        )
        .expect("synthetic data");
        let mut cfg = TrainConfig {
            base_model: base,
            backbones: vec![],
            robot_data: data,
            out: dir.join("run"),
            batch_human: 0,
            batch_success: 4,
            batch_failure: 4,
            ..TrainConfig::default()
        };
        tweak(&mut cfg);
        let mut run = Run::new(cfg).expect("run");
        run.recluster(0).expect("clusters");
        run
    }

    /// A training step moves the text projection (and the prompts): instruction features
    /// asked for after it must be recomputed, not served from the model's text cache.
    #[test]
    fn a_training_step_invalidates_cached_instruction_features() {
        let tmp = tempfile::tempdir().expect("tmp");
        let mut run = tiny_run(tmp.path(), |c| c.warmup_ratio = 0.0);
        let text = |run: &mut Run| -> Vec<f32> {
            run.model
                .instruction_features("closing drawer")
                .and_then(|f| Ok(f.text.to_vec1::<f32>()?))
                .expect("features")
        };
        let before = text(&mut run);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        run.step(0, 0, 10, &mut rng).expect("step");
        let after = text(&mut run);
        assert_ne!(
            before, after,
            "features after a step came from the stale cache"
        );
    }

    #[test]
    fn gradients_reach_what_trains_and_never_the_frozen_parts() {
        let tmp = tempfile::tempdir().expect("tmp");
        let run = tiny_run(tmp.path(), |c| {
            c.train_frame_blocks = 1;
            c.losses = LossWeights {
                cdc: 1.0,
                vlc: 1.0,
                fvlc: 1.0,
                bce: 1.0,
            };
        });
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let (loss, parts, _) = run.batch_loss(&mut rng).expect("loss");
        for p in &parts {
            assert!(scalar(p).is_finite());
        }
        let grads = loss.backward().expect("backward");
        let has = |t: &Tensor| grads.get(t).is_some();
        // Everything the optimiser trains gets a gradient …
        let missing: Vec<&String> = run
            .opt
            .groups
            .iter()
            .flat_map(|g| g.vars.iter())
            .filter(|(_, v)| !has(v.as_tensor()))
            .map(|(n, _)| n)
            .collect();
        assert!(missing.is_empty(), "no gradient for {missing:?}");
        // … the frozen first frame-encoder block and the patch embedding do not …
        let frame = vars_of(run.frame_vars.as_ref().expect("frame vars")).expect("vars");
        for (name, var) in &frame {
            if name.starts_with("encoder.layer.0.") || name.starts_with("embeddings.") {
                assert!(!has(var.as_tensor()), "frozen {name} got a gradient");
            }
        }
        // … and the text encoder is frozen: its weights are no variables and get none, though
        // the prompts' gradient flows through it.
        let emb = run.model.text_encoder.word_embedding_weight();
        assert!(!emb.is_variable());
        assert!(!has(emb));
    }
}
