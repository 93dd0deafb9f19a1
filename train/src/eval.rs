//! `a2r eval`: how well a model's reward separates success from failure on a robot dataset.
//! Per task and scene variant: ROC-AUC of the reward (success against failure), mean reward
//! of successes and of failures, accuracy of picking the right instruction among the dataset's
//! tasks, and the failure-cluster sizes (failures by their most similar failure prompt).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::token_cache;
use crate::data::episodes::{EpisodeDataset, EpisodeRecord};
use crate::data::splits::SplitSpec;
use adapt2reward::error::{Error, Result};
use adapt2reward::input::InputBuilder;
use adapt2reward::instruction::normalize;
use adapt2reward::manifest::load_model;
use adapt2reward::model::reward_model::{scores_from_features, TrajectoryScore};
use adapt2reward::preprocess::FrameRef;
use adapt2reward::reward_rule::RewardRule;
use adapt2reward::views::Views;
use adapt2reward::RewardModel;

/// What to evaluate.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalConfig {
    pub model_dir: PathBuf,
    pub backbones: Vec<PathBuf>,
    pub data: PathBuf,
    pub split: SplitSpec,
    /// Cache of the sampled frames' tokens (keyed by frame-encoder hash, image size and T).
    #[serde(default)]
    pub cache_dir: Option<PathBuf>,
    /// Frame-encoder arithmetic (`None`: the training layers, f32). A token cache is keyed by
    /// the frame encoder, not the precision: give each precision its own cache directory.
    #[serde(default)]
    pub precision: Option<adapt2reward::config::Precision>,
}

/// One (task, variant) group.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GroupReport {
    pub task: String,
    pub variant: String,
    pub successes: usize,
    pub failures: usize,
    /// ROC-AUC of the reward, success vs failure (None without both).
    pub auc: Option<f64>,
    /// ROC-AUC of the success probability (softmax over the task text and its failure prompts;
    /// None where the task has no pool).
    #[serde(default)]
    pub auc_success_probability: Option<f64>,
    /// ROC-AUC of the video-instruction similarity (the reward itself under the similarity
    /// rule; reports written before the field: absent).
    #[serde(default)]
    pub auc_similarity: Option<f64>,
    pub mean_reward_success: Option<f64>,
    pub mean_reward_failure: Option<f64>,
    /// Successful videos whose best-scoring instruction (among the dataset's) is their own.
    pub instruction_accuracy: Option<f64>,
    /// Failures per most-similar failure prompt (empty where the task has no pool).
    pub cluster_sizes: Vec<usize>,
}

/// The whole evaluation.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EvalReport {
    pub model_id: String,
    pub adapter_trained: bool,
    /// The model's reward rule (which score the AUCs of `auc` and `rewards` are of).
    #[serde(default)]
    pub reward: RewardRule,
    /// The test-time views the scores are the means over (absent in older reports: whole).
    #[serde(default, skip_serializing_if = "Views::is_whole")]
    pub views: Views,
    pub episodes: usize,
    pub groups: Vec<GroupReport>,
    /// Mean of the groups' AUCs.
    pub mean_auc: Option<f64>,
    /// Per-episode rewards, for histograms: (task, variant, success, reward).
    pub rewards: Vec<(String, String, bool, f32)>,
}

/// ROC-AUC as the Mann–Whitney statistic (ties count half).
pub fn roc_auc(pos: &[f32], neg: &[f32]) -> Option<f64> {
    if pos.is_empty() || neg.is_empty() {
        return None;
    }
    let mut wins = 0f64;
    for &p in pos {
        for &n in neg {
            if p > n {
                wins += 1.0;
            } else if p == n {
                wins += 0.5;
            }
        }
    }
    Some(wins / (pos.len() * neg.len()) as f64)
}

fn mean(v: &[f32]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64)
}

/// The video features [N, E] of `records` at `input`'s (single) view, their frame tokens read
/// from and written to `cache` (file suffix `suffix`) where one is given, in chunks.
fn video_features(
    model: &mut RewardModel,
    data: &EpisodeDataset,
    records: &[EpisodeRecord],
    input: &InputBuilder,
    cache: Option<&Path>,
    suffix: &str,
) -> Result<Tensor> {
    let device = model.device().clone();
    let t = model.config.frames;
    let mut feats = Vec::with_capacity(records.len());
    for chunk in records.chunks(16) {
        let mut tokens = Vec::with_capacity(chunk.len());
        let mut todo = Vec::new();
        for (i, r) in chunk.iter().enumerate() {
            let cached = cache.and_then(|d| {
                let positions = model.config.temporal.positions_per_frame();
                token_cache::load(
                    &token_cache::file(d, &token_cache::episode_key(&r.id), suffix),
                    positions,
                )
            });
            if cached.is_none() {
                todo.push(i);
            }
            tokens.push(cached);
        }
        if !todo.is_empty() {
            let mut data_f = input.buffer(todo.len() * input.slots());
            for (&i, slots) in todo
                .iter()
                .zip(data_f.chunks_exact_mut(input.trajectory_len()))
            {
                let frames = data.load_frames(&chunk[i])?;
                let raw = |k: usize| {
                    Ok(FrameRef::Raw {
                        width: frames.w as u32,
                        height: frames.h as u32,
                        rgb: frames.frame(k),
                    })
                };
                input
                    .fill_trajectory(frames.t, raw, slots)
                    .map_err(|e| Error::InvalidInput(format!("episode {}: {e}", chunk[i].id)))?;
            }
            let images = input.tensor(data_f, &device)?;
            let computed = model.frame_tokens(&images)?;
            for (j, &i) in todo.iter().enumerate() {
                let tk = computed.narrow(0, j * t, t)?;
                if let Some(d) = cache {
                    token_cache::store(
                        &token_cache::file(d, &token_cache::episode_key(&chunk[i].id), suffix),
                        &tk,
                    )?;
                }
                tokens[i] = Some(tk);
            }
        }
        let tokens: Vec<Tensor> = tokens.into_iter().flatten().collect();
        feats.push(model.video_features(&Tensor::cat(&tokens, 0)?)?);
    }
    Ok(Tensor::cat(&feats, 0)?)
}

/// Scores every episode of the split with its own instruction (and every dataset instruction
/// for the accuracy) and reports per (task, variant).
pub fn evaluate(cfg: &EvalConfig) -> Result<EvalReport> {
    let device = Device::Cpu;
    let mut loaded = load_model(&cfg.model_dir, &cfg.backbones, &device)?;
    if let Some(p) = cfg.precision {
        loaded.model.prepare_inference(p)?;
    }
    let data = EpisodeDataset::open(&cfg.data)?;
    let records: Vec<EpisodeRecord> = cfg
        .split
        .apply(data.records())
        .into_iter()
        .cloned()
        .collect();
    if records.is_empty() {
        return Err(Error::InvalidInput(format!(
            "{}: the split selects no episodes",
            cfg.data.display()
        )));
    }
    let model = &mut loaded.model;
    let t = model.config.frames;
    let rule = model.config.sampling;
    let input = InputBuilder::new(&model.config);
    let pre = *input.preprocessor();
    let cache = cfg.cache_dir.as_ref().map(|d| {
        token_cache::dir(
            d,
            &loaded.manifest.files.frame_encoder.sha256,
            pre.width as usize,
            pre.height as usize,
            Some((rule, t)),
            model.config.temporal.region_grid,
        )
    });
    let tau = model.temperature()?;
    let reward_rule = model.config.reward;
    let mut tasks: Vec<String> = records.iter().map(|r| normalize(&r.instruction)).collect();
    tasks.sort();
    tasks.dedup();
    // Every episode scored with every task text (the model's own scoring: reward, success
    // probability, failure-prompt similarities), at each of the model's test-time views, the
    // views' scores averaged as the server does (`TrajectoryScore::mean`).
    let views = model.config.views;
    let mut videos = Vec::with_capacity(views.len());
    for &zoom in views.as_slice() {
        let single = Views::single(zoom).map_err(Error::InvalidInput)?;
        // The whole frame's tokens keep the cache's old file names; other views get a suffix.
        let suffix = if zoom == 1.0 {
            String::new()
        } else {
            format!("-zoom{zoom}")
        };
        let cache = cache.as_deref();
        let view_input = input.with_views(single);
        videos.push(video_features(
            model,
            &data,
            &records,
            &view_input,
            cache,
            &suffix,
        )?);
    }
    let mut per_task: BTreeMap<String, Vec<TrajectoryScore>> = BTreeMap::new();
    for task in &tasks {
        let f = model.instruction_features(task)?;
        let by_view = videos
            .iter()
            .map(|video| scores_from_features(video, &f, tau, reward_rule))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let scores = (0..records.len())
            .map(|i| {
                TrajectoryScore::mean(&by_view.iter().map(|s| s[i].clone()).collect::<Vec<_>>())
            })
            .collect();
        per_task.insert(task.clone(), scores);
    }
    let mut groups: BTreeMap<(String, String), Vec<usize>> = BTreeMap::new();
    for (i, r) in records.iter().enumerate() {
        groups
            .entry((normalize(&r.instruction), r.variant.clone()))
            .or_default()
            .push(i);
    }
    let mut out = Vec::new();
    let mut rewards = Vec::new();
    for ((task, variant), idx) in &groups {
        let scores = &per_task[task];
        let of = |want: bool, f: &dyn Fn(&TrajectoryScore) -> Option<f32>| -> Vec<f32> {
            idx.iter()
                .filter(|&&i| records[i].success == want)
                .filter_map(|&i| f(&scores[i]))
                .collect()
        };
        let succ = of(true, &|s| Some(s.reward));
        let fail = of(false, &|s| Some(s.reward));
        let auc_success_probability = roc_auc(
            &of(true, &|s| s.success_probability),
            &of(false, &|s| s.success_probability),
        );
        let auc_similarity = roc_auc(
            &of(true, &|s| Some(s.similarity)),
            &of(false, &|s| Some(s.similarity)),
        );
        let correct = idx
            .iter()
            .filter(|&&i| records[i].success)
            .filter(|&&i| {
                let best = tasks.iter().max_by(|a, b| {
                    per_task[*a][i]
                        .similarity
                        .total_cmp(&per_task[*b][i].similarity)
                });
                best == Some(task)
            })
            .count();
        let k = idx
            .first()
            .map_or(0, |&i| scores[i].failure_similarities.len());
        let mut cluster_sizes = vec![0usize; k];
        for &i in idx.iter().filter(|&&i| !records[i].success) {
            let sims = &scores[i].failure_similarities;
            if let Some((best, _)) = sims.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) {
                cluster_sizes[best] += 1;
            }
        }
        for &i in idx {
            rewards.push((
                task.clone(),
                variant.clone(),
                records[i].success,
                scores[i].reward,
            ));
        }
        out.push(GroupReport {
            task: task.clone(),
            variant: variant.clone(),
            successes: succ.len(),
            failures: fail.len(),
            auc: roc_auc(&succ, &fail),
            auc_success_probability,
            auc_similarity,
            mean_reward_success: mean(&succ),
            mean_reward_failure: mean(&fail),
            instruction_accuracy: (!succ.is_empty()).then(|| correct as f64 / succ.len() as f64),
            cluster_sizes,
        });
    }
    let aucs: Vec<f64> = out.iter().filter_map(|g| g.auc).collect();
    Ok(EvalReport {
        model_id: loaded.manifest.model_id.clone(),
        adapter_trained: loaded.manifest.adapter_trained,
        reward: reward_rule,
        views,
        episodes: records.len(),
        mean_auc: (!aucs.is_empty()).then(|| aucs.iter().sum::<f64>() / aucs.len() as f64),
        groups: out,
        rewards,
    })
}

fn fmt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "–".into())
}

/// The report as a markdown table.
pub fn markdown(r: &EvalReport) -> String {
    let mut s = format!(
        "model `{}` (adapter trained: {}; reward: {}{}), {} episodes, mean AUC {}\n\n\
         | task | variant | successes | failures | AUC | AUC (success probability) | AUC (similarity) | mean reward (success) | mean reward (failure) | instruction accuracy | failure clusters |\n\
         | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n",
        r.model_id,
        r.adapter_trained,
        r.reward,
        if r.views.is_whole() {
            String::new()
        } else {
            format!("; views {}", r.views.label())
        },
        r.episodes,
        fmt(r.mean_auc)
    );
    for g in &r.groups {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:?} |\n",
            g.task,
            g.variant,
            g.successes,
            g.failures,
            fmt(g.auc),
            fmt(g.auc_success_probability),
            fmt(g.auc_similarity),
            fmt(g.mean_reward_success),
            fmt(g.mean_reward_failure),
            fmt(g.instruction_accuracy),
            g.cluster_sizes
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_by_hand() {
        assert_eq!(roc_auc(&[3.0, 4.0], &[1.0, 2.0]), Some(1.0));
        assert_eq!(roc_auc(&[1.0], &[2.0]), Some(0.0));
        assert_eq!(roc_auc(&[1.0, 3.0], &[2.0, 2.0]), Some(0.5));
        assert_eq!(roc_auc(&[2.0], &[2.0]), Some(0.5));
        assert_eq!(roc_auc(&[], &[1.0]), None);
    }
}
