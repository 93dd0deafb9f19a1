//! `a2r train` and `a2r eval`: flags and a JSON config file over the engine's trainer and
//! evaluator, with a progress bar and the output files.
use std::path::PathBuf;

use adapt2reward_train::data::splits::SplitSpec;
use adapt2reward_train::eval::{evaluate, markdown, EvalConfig};
use adapt2reward_train::losses::RankingScores;
use adapt2reward_train::trainer::{fill_cache, train, HumanData, TrainConfig};
use anyhow::Context;
use clap::Args;

/// `a2r train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// JSON config file (fields of `TrainConfig`); flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Model directory to start from (backbones + config, T and the frame-sampling rule
    /// included: the trained model keeps them) [default: the default model].
    #[arg(long)]
    base_model: Option<PathBuf>,
    /// Robot-episode dataset.
    #[arg(long)]
    robot_data: Option<PathBuf>,
    /// Train on these task instructions only (repeat).
    #[arg(long = "task")]
    tasks: Vec<String>,
    /// Train on these scene variants only (repeat).
    #[arg(long = "variant")]
    variants: Vec<String>,
    /// Human videos in the SSv2 layout: root with frames/<id>/*.jpg …
    #[arg(long)]
    human_root: Option<PathBuf>,
    /// … and its labels JSON.
    #[arg(long)]
    human_labels: Option<PathBuf>,
    /// Task text of a human video: label, template, or template_generic.
    #[arg(long, default_value = "label")]
    human_text: String,
    /// Run directory (checkpoints, metrics, cache, model/).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    steps_per_epoch: Option<usize>,
    /// Last N frame-encoder blocks to train (0 = frozen, features cached; N > 0: the hidden
    /// states before those blocks cached).
    #[arg(long)]
    train_frame_blocks: Option<usize>,
    /// Always train on the frames inference uses, by the base model's sampling rule (no
    /// temporal jitter; a smaller cache).
    #[arg(long)]
    no_temporal_jitter: bool,
    /// Augmented copies of each video cached with a frozen encoder (0: none).
    #[arg(long)]
    cached_augmentations: Option<usize>,
    /// Train without the robot failures (the "no failure data" ablation).
    #[arg(long)]
    no_failure_data: bool,
    /// No failure prompts (the BCE ablation pairs this with `--loss-weights`).
    #[arg(long)]
    no_failure_prompts: bool,
    /// Loss weights as cdc,vlc,fvlc,bce (e.g. 1,1,0,1 for the BCE ablation).
    #[arg(long)]
    loss_weights: Option<String>,
    /// Weight of the ranking loss within candidate sets (episodes with `candidate_set` in their
    /// metadata, e.g. from `metaworld.mine`, then serve it alone) [default: 0, off].
    #[arg(long)]
    ranking_loss: Option<f64>,
    /// Candidate sets per batch for the ranking loss [default: 4].
    #[arg(long)]
    ranking_sets: Option<usize>,
    /// Which scores the ranking loss orders within a set: both (averaged), similarity or
    /// success-probability [default: both].
    #[arg(long)]
    ranking_scores: Option<RankingScores>,
    /// Frame-token cache shared between runs [default: OUT/cache].
    #[arg(long)]
    cache_dir: Option<PathBuf>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    model_id: Option<String>,
    /// Continue from the latest checkpoint in the run directory.
    #[arg(long)]
    resume: bool,
    /// Start from the base model's trained adapter instead of a seeded one (fine-tuning a
    /// trained model on more data; its failure-prompt tasks must be the run's).
    #[arg(long)]
    init_adapter_from_base: bool,
    /// Encode every training video (clean and each cached augmented copy) into the token
    /// cache, then stop without training: the run's later `a2r train` finds them on disk.
    /// Resumable. Prints how many files it computed and how many were cached already.
    #[arg(long)]
    fill_cache_only: bool,
}

/// `a2r eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[arg(long)]
    model_dir: PathBuf,
    #[arg(long)]
    data: PathBuf,
    #[arg(long = "task")]
    tasks: Vec<String>,
    #[arg(long = "variant")]
    variants: Vec<String>,
    /// Write report.json and report.md here (default: print JSON).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Cache of the sampled frames' tokens, shared by models with the same frame encoder.
    #[arg(long)]
    cache_dir: Option<PathBuf>,
    /// Frame-encoder arithmetic, as the server's --precision (default: the training layers).
    #[arg(long)]
    precision: Option<adapt2reward::config::Precision>,
}

fn split(tasks: Vec<String>, variants: Vec<String>) -> SplitSpec {
    let mut s = SplitSpec::all();
    if !tasks.is_empty() {
        s = s.with_tasks(tasks);
    }
    if !variants.is_empty() {
        s = s.with_variants(variants);
    }
    s
}

pub fn run_train(a: TrainArgs) -> anyhow::Result<()> {
    let mut cfg = match &a.config {
        Some(p) => serde_json::from_str::<TrainConfig>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => TrainConfig::default(),
    };
    if let Some(v) = a.base_model {
        cfg.base_model = v;
    }
    if let Some(v) = a.robot_data {
        cfg.robot_data = v;
    }
    if !a.tasks.is_empty() || !a.variants.is_empty() {
        cfg.robot_split = split(a.tasks, a.variants);
    }
    if let (Some(root), Some(labels)) = (a.human_root, a.human_labels) {
        let text = serde_json::from_value(serde_json::Value::String(a.human_text.clone()))
            .with_context(|| {
                format!(
                    "--human-text {:?}: expected label, template or template_generic",
                    a.human_text
                )
            })?;
        cfg.human_data = Some(HumanData { root, labels, text });
    }
    if let Some(v) = a.out {
        cfg.out = v;
    }
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if a.steps_per_epoch.is_some() {
        cfg.steps_per_epoch = a.steps_per_epoch;
    }
    if let Some(v) = a.train_frame_blocks {
        cfg.train_frame_blocks = v;
    }
    if a.no_temporal_jitter {
        cfg.temporal_jitter = false;
    }
    if let Some(n) = a.cached_augmentations {
        cfg.cached_augmentations = n;
    }
    if a.no_failure_data {
        cfg.failure_data = false;
    }
    if a.no_failure_prompts {
        cfg.failure_prompts = false;
    }
    if let Some(w) = &a.loss_weights {
        let v: Vec<f64> = w
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("--loss-weights {w:?}: expected four numbers"))?;
        anyhow::ensure!(
            v.len() == 4,
            "--loss-weights {w:?}: expected cdc,vlc,fvlc,bce"
        );
        cfg.losses = adapt2reward_train::trainer::LossWeights {
            cdc: v[0],
            vlc: v[1],
            fvlc: v[2],
            bce: v[3],
            rank: cfg.losses.rank,
        };
    }
    if let Some(w) = a.ranking_loss {
        anyhow::ensure!(
            w.is_finite() && w >= 0.0,
            "--ranking-loss {w}: expected a weight ≥ 0"
        );
        cfg.losses.rank = w;
    }
    if let Some(n) = a.ranking_sets {
        anyhow::ensure!(
            n > 0,
            "--ranking-sets 0: expected at least one set per batch"
        );
        cfg.ranking_sets_per_batch = n;
    }
    if let Some(r) = a.ranking_scores {
        cfg.ranking_scores = r;
    }
    if a.cache_dir.is_some() {
        cfg.cache_dir = a.cache_dir;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if a.model_id.is_some() {
        cfg.model_id = a.model_id;
    }
    if a.init_adapter_from_base {
        cfg.init_adapter_from_base = true;
    }
    anyhow::ensure!(
        !cfg.robot_data.as_os_str().is_empty(),
        "--robot-data (or robot_data in --config) is required"
    );
    if a.fill_cache_only {
        return fill_cache_only(cfg);
    }
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // Without a terminal (logs, CI) the bar is hidden: print a line every 10 steps instead.
    let plain = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let started = std::time::Instant::now();
    let summary = train(cfg, a.resume, None, |log, total| {
        let msg = format!(
            "epoch {} loss {:.3} (cdc {:.3} vlc {:.3} fvlc {:.3} bce {:.3}) τ {:.4}",
            log.epoch, log.loss, log.cdc, log.vlc, log.fvlc, log.bce, log.temperature
        );
        if plain && (log.step % 10 == 9 || log.step + 1 == total) {
            eprintln!(
                "step {}/{total} [{:.0} s] {msg}",
                log.step + 1,
                started.elapsed().as_secs_f64()
            );
        }
        bar.set_length(total as u64);
        bar.set_position(log.step as u64 + 1);
        bar.set_message(msg);
    })?;
    bar.finish();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

/// `a2r train --fill-cache-only`: the token cache of the run's videos, with progress.
fn fill_cache_only(cfg: TrainConfig) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let fill = fill_cache(cfg, |done, total| {
        if done % 200 == 0 || done == total {
            eprintln!(
                "cached {done}/{total} token files [{:.0} s]",
                started.elapsed().as_secs_f64()
            );
        }
    })?;
    println!("{}", serde_json::to_string_pretty(&fill)?);
    Ok(())
}

pub fn run_eval(a: EvalArgs) -> anyhow::Result<()> {
    let cfg = EvalConfig {
        model_dir: a.model_dir,
        backbones: vec![adapt2reward::paths::backbones_dir()],
        data: a.data,
        split: split(a.tasks, a.variants),
        cache_dir: a.cache_dir,
        precision: a.precision,
    };
    let report = evaluate(&cfg)?;
    match a.out {
        Some(dir) => {
            std::fs::create_dir_all(&dir)?;
            std::fs::write(
                dir.join("report.json"),
                serde_json::to_string_pretty(&report)?,
            )?;
            std::fs::write(dir.join("report.md"), markdown(&report))?;
            let mut groups: std::collections::BTreeMap<String, (Vec<f32>, Vec<f32>)> =
                Default::default();
            for (task, variant, success, reward) in &report.rewards {
                let g = groups.entry(format!("{variant}: {task}")).or_default();
                if *success {
                    g.0.push(*reward);
                } else {
                    g.1.push(*reward);
                }
            }
            let groups: Vec<(String, Vec<f32>, Vec<f32>)> =
                groups.into_iter().map(|(k, (s, f))| (k, s, f)).collect();
            adapt2reward_train::plot::histogram_panels(
                &dir.join("rewards.png"),
                &format!("reward of successes vs failures: {}", report.model_id),
                &groups,
            )?;
            print!("{}", markdown(&report));
        }
        None => println!("{}", serde_json::to_string_pretty(&report)?),
    }
    Ok(())
}
