//! The trainer learns: a synthetic video dataset generated here (a square that must reach an
//! edge; failures "never moves", "moves then comes back", "stops halfway"; two instructions),
//! human videos of the same tasks in the SSv2 layout, and a tiny random model. Held-out
//! success/failure AUC rises from about 0.5 to at least 0.9, the failure clusters recover the
//! planted modes, a reloaded model gives identical scores, and an interrupted run resumes to
//! exactly the result of an uninterrupted one; the trained model directory is served as it is.
//! The project's own `a2r dataset synth` task (a displacement past a threshold from a random
//! start, random colours, near misses and random failures) is learned too.
#[path = "../../tests/common/mod.rs"]
mod common;

use std::path::{Path, PathBuf};

use adapt2reward::init::{init_model, BackboneSource};
use adapt2reward::reward_rule::RewardRule;
use adapt2reward_train::clustering::purity;
use adapt2reward_train::data::episodes::{
    write_synthetic, EpisodeInfo, EpisodeWriter, SynthOptions,
};
use adapt2reward_train::data::splits::SplitSpec;
use adapt2reward_train::eval::{evaluate, EvalConfig};
use adapt2reward_train::trainer::{train, HumanData, TrainConfig};
use rand::{Rng, SeedableRng};

const TASKS: [&str; 2] = ["push it right", "go left now"];
const MODES: [&str; 3] = ["never moves", "moves then comes back", "stops halfway"];
const T: usize = 16;
const H: usize = 42;
const W: usize = 56;

/// Square position (0 = start edge, 1 = goal edge) at time fraction p.
fn progress(kind: usize, p: f64) -> f64 {
    match kind {
        0 => p.min(1.0),                  // success: reaches the goal
        1 => 0.0,                         // never moves
        2 => 1.0 - (2.0 * p - 1.0).abs(), // there and back
        _ => (2.0 * p).min(0.5),          // stops halfway
    }
}

fn video(task: usize, kind: usize, rng: &mut impl Rng, background: [u8; 3]) -> Vec<u8> {
    let mut data = vec![0u8; T * H * W * 3];
    let size = 12usize;
    let y0 = rng.random_range(8..H - size - 8);
    let colour = [
        rng.random_range(180..255u8),
        rng.random_range(0..60u8),
        rng.random_range(0..60u8),
    ];
    let travel = (W - size - 4) as f64;
    for t in 0..T {
        let q = progress(kind, t as f64 / (T - 1) as f64);
        let x = if task == 0 {
            2.0 + q * travel
        } else {
            2.0 + (1.0 - q) * travel
        } as usize;
        for y in 0..H {
            for xx in 0..W {
                let i = ((t * H + y) * W + xx) * 3;
                let inside = y >= y0 && y < y0 + size && xx >= x && xx < x + size;
                let px = if inside { colour } else { background };
                for c in 0..3 {
                    data[i + c] = px[c].saturating_add(rng.random_range(0..12u8));
                }
            }
        }
    }
    data
}

fn write_robot(dir: &Path, per_task: usize, seed: u64) -> PathBuf {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut w = EpisodeWriter::create(dir).expect("writer");
    for (ti, task) in TASKS.iter().enumerate() {
        for i in 0..per_task {
            // Half successes; failures cycle through the three modes.
            let kind = if i % 2 == 0 { 0 } else { 1 + (i / 2) % 3 };
            let frames = video(ti, kind, &mut rng, [40, 70, 40]);
            let mut metadata = serde_json::Map::new();
            if kind > 0 {
                metadata.insert("failure_mode".into(), MODES[kind - 1].into());
            }
            w.write(
                EpisodeInfo {
                    id: format!("t{ti}-s{seed}-{i:03}"),
                    instruction: task.to_string(),
                    success: kind == 0,
                    source: if kind == 0 {
                        "scripted".into()
                    } else {
                        "near_success".into()
                    },
                    variant: "train".into(),
                    seed,
                    metadata,
                },
                &frames,
                T,
                H,
                W,
            )
            .expect("write episode");
        }
    }
    dir.to_path_buf()
}

fn write_human(root: &Path, per_task: usize) -> PathBuf {
    let mut rng = rand::rngs::StdRng::seed_from_u64(99);
    let mut labels = Vec::new();
    for (ti, task) in TASKS.iter().enumerate() {
        for i in 0..per_task {
            let id = format!("{}", 1000 + ti * 100 + i);
            let frames = video(ti, 0, &mut rng, [50, 75, 45]);
            let dir = root.join("frames").join(&id);
            std::fs::create_dir_all(&dir).expect("dir");
            for t in 0..T {
                let img = image::RgbImage::from_raw(
                    W as u32,
                    H as u32,
                    frames[t * H * W * 3..(t + 1) * H * W * 3].to_vec(),
                )
                .expect("img");
                img.save(dir.join(format!("{:04}.jpg", t + 1)))
                    .expect("jpg");
            }
            labels.push(
                serde_json::json!({"id": id, "label": task, "template": task, "placeholders": []}),
            );
        }
    }
    let path = root.join("labels.json");
    std::fs::write(&path, serde_json::to_string(&labels).expect("json")).expect("labels");
    path
}

fn config(
    tmp: &Path,
    base: &Path,
    robot: &Path,
    human_root: &Path,
    labels: &Path,
    out: &str,
) -> TrainConfig {
    TrainConfig {
        base_model: base.to_path_buf(),
        backbones: vec![],
        robot_data: robot.to_path_buf(),
        robot_split: SplitSpec::all(),
        human_data: Some(HumanData {
            root: human_root.to_path_buf(),
            labels: labels.to_path_buf(),
            text: Default::default(),
        }),
        out: tmp.join(out),
        epochs: 6,
        steps_per_epoch: Some(20),
        batch_human: 4,
        batch_success: 8,
        batch_failure: 8,
        lr_pretrained: 5e-4,
        lr_new: 2e-3,
        lr_prompts: 1e-2,
        train_frame_blocks: 2,
        seed: 5,
        ..TrainConfig::default()
    }
}

/// A temporary directory holding a tiny base model, a synthetic robot dataset and human videos.
struct Fixture {
    tmp: tempfile::TempDir,
    base: PathBuf,
    robot: PathBuf,
    human_root: PathBuf,
    labels: PathBuf,
}

impl Fixture {
    fn new(model_seed: u64, robot_per_task: usize, robot_seed: u64, human_per_task: usize) -> Self {
        let tmp = tempfile::tempdir().expect("tmp");
        let t = tmp.path();
        let base = t.join("base");
        init_model(&base, BackboneSource::Tiny, &[], model_seed, None).expect("tiny model");
        let robot = write_robot(&t.join("robot"), robot_per_task, robot_seed);
        let human_root = t.join("human");
        let labels = write_human(&human_root, human_per_task);
        Self {
            tmp,
            base,
            robot,
            human_root,
            labels,
        }
    }

    fn dir(&self) -> &Path {
        self.tmp.path()
    }

    fn config(&self, out: &str) -> TrainConfig {
        config(
            self.dir(),
            &self.base,
            &self.robot,
            &self.human_root,
            &self.labels,
            out,
        )
    }
}

fn auc(model: &Path, data: &Path) -> f64 {
    evaluate(&EvalConfig {
        model_dir: model.to_path_buf(),
        backbones: vec![],
        data: data.to_path_buf(),
        split: SplitSpec::all(),
        cache_dir: None,
        precision: None,
    })
    .expect("evaluate")
    .mean_auc
    .expect("auc")
}

/// `a2r dataset synth` data: success = the square moved at least a quarter of its travel the
/// instructed way from a random start; failures are near misses and random motions; the square's
/// colour is random. Before the temporal encoder saw region tokens ([CLS] and the mean patch
/// only) this stayed at chance: held-out AUC 0.49 after the same 600 steps (0.52 after 4,000),
/// CDC at log(B - 1). With them: 0.88. The same run without the region grid must stay low, so
/// that the test tells the two apart.
#[test]
fn trainer_learns_the_synth_dataset() {
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    let base = t.join("base");
    init_model(&base, BackboneSource::Tiny, &[], 0, None).expect("tiny model");
    let synth = |dir: &str, episodes: usize, seed: u64| {
        let d = t.join(dir);
        let opts = SynthOptions {
            episodes,
            seed,
            ..SynthOptions::default()
        };
        write_synthetic(&d, &opts).expect("synthetic data");
        d
    };
    let robot = synth("train", 400, 3);
    let held_out = synth("held-out", 240, 7);
    let config = |base: &Path, out: &str| TrainConfig {
        base_model: base.to_path_buf(),
        backbones: vec![],
        robot_data: robot.clone(),
        robot_split: SplitSpec::all(),
        human_data: None,
        out: t.join(out),
        epochs: 3,
        steps_per_epoch: Some(200),
        lr_new: 2e-3,
        lr_prompts: 1e-2,
        train_frame_blocks: 0,
        seed: 0,
        ..TrainConfig::default()
    };
    let log = |l: &adapt2reward_train::trainer::StepLog, _: usize| {
        if l.step.is_multiple_of(100) {
            eprintln!(
                "step {} cdc {:.3} vlc {:.3} fvlc {:.3} tau {:.3}",
                l.step, l.cdc, l.vlc, l.fvlc, l.temperature
            )
        }
    };

    let before = auc(&base, &held_out);
    let summary = train(config(&base, "run"), false, None, log).expect("train");
    let after = auc(&summary.model_dir, &held_out);
    eprintln!("synth held-out AUC: untrained {before:.3} -> trained {after:.3}");
    assert!(before < 0.6, "untrained AUC {before} is already high");
    assert!(after >= 0.8, "trained AUC {after} < 0.8 on the synth task");

    // Without the region tokens (the same backbones; training starts from a fresh seeded
    // adapter, so the base's own adapter is not read) the same run stays near chance.
    let plain = t.join("plain");
    let mut manifest = adapt2reward::Manifest::read(&base).expect("manifest");
    manifest.config.temporal.region_grid = None;
    std::fs::create_dir_all(&plain).expect("dir");
    for f in [
        &manifest.files.frame_encoder,
        &manifest.files.text_encoder,
        &manifest.files.tokenizer,
    ] {
        std::fs::copy(base.join(&f.file), plain.join(&f.file)).expect("copy backbone");
    }
    manifest.write(&plain).expect("write manifest");
    let s = train(config(&plain, "run-plain"), false, None, |_, _| {}).expect("train plain");
    let plain_auc = auc(&s.model_dir, &held_out);
    eprintln!("synth held-out AUC without region tokens: {plain_auc:.3}");
    assert!(
        plain_auc < 0.7,
        "without region tokens AUC {plain_auc}: the test no longer shows their effect"
    );
}

#[test]
fn trainer_learns_clusters_reloads_and_resumes() {
    let fx = Fixture::new(3, 36, 1, 6);
    let (t, base, robot) = (fx.dir(), &fx.base, &fx.robot);
    let held_out = write_robot(&t.join("held-out"), 24, 2);

    let before = auc(base, &held_out);
    let cfg = fx.config("run");
    let summary = train(cfg.clone(), false, None, |l, _| {
        if l.step % 20 == 0 {
            eprintln!(
                "step {} loss {:.3} cdc {:.3} vlc {:.3} fvlc {:.3} tau {:.3}",
                l.step, l.loss, l.cdc, l.vlc, l.fvlc, l.temperature
            )
        }
    })
    .expect("train");
    assert_eq!(summary.epochs_run, 6);
    // Its last 2 frame blocks were trained: the training graph ran them, not inference layers.
    assert_eq!(summary.frame_encoder_backend, None);
    let after = auc(&summary.model_dir, &held_out);
    eprintln!("held-out AUC: untrained {before:.3} -> trained {after:.3}");
    assert!(
        before < 0.8,
        "untrained AUC {before} is already high: the test would prove nothing"
    );
    assert!(after >= 0.9, "trained AUC {after} < 0.9");

    // The failure clusters of the last epoch recover the planted failure modes.
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(cfg.out.join("checkpoints/epoch-005/state.json")).expect("state"),
    )
    .expect("json");
    let data = adapt2reward_train::data::episodes::EpisodeDataset::open(robot).expect("open");
    for task in TASKS {
        let keys = state["failure_keys"][task].as_array().expect("keys");
        let assign: Vec<usize> = state["clusters"][task]["assignments"]
            .as_array()
            .expect("assignments")
            .iter()
            .map(|v| v.as_u64().expect("u64") as usize)
            .collect();
        let truth: Vec<usize> = keys
            .iter()
            .map(|k| {
                let id = k.as_str().expect("key").trim_start_matches("robot/");
                let mode = data.get(id).expect("record").metadata["failure_mode"]
                    .as_str()
                    .expect("mode")
                    .to_string();
                MODES.iter().position(|m| *m == mode).expect("known mode")
            })
            .collect();
        let p = purity(&assign, &truth);
        eprintln!("{task}: failure-cluster purity {p:.3}");
        assert!(p >= 0.8, "{task}: purity {p}");
    }

    let plot = image::open(cfg.out.join("loss.png")).expect("loss.png decodes");
    assert!(plot.width() > 100 && plot.height() > 100);

    // A reloaded model gives identical scores; the model is the last checkpoint's adapter.
    let a = auc(&summary.model_dir, &held_out);
    assert_eq!(a, after);
    assert_eq!(
        std::fs::read(summary.model_dir.join("adapter.safetensors")).expect("model adapter"),
        std::fs::read(cfg.out.join("checkpoints/epoch-005/adapter.safetensors"))
            .expect("ckpt adapter"),
    );

    // Interrupted after 2 epochs, then resumed: the same model as the uninterrupted run.
    let cfg2 = fx.config("run2");
    let part = train(cfg2.clone(), false, Some(2), |_, _| {}).expect("first part");
    assert_eq!(part.epochs_run, 2);
    assert!(
        !cfg2.out.join("model").exists(),
        "an interrupted run writes no model"
    );
    let rest = train(cfg2.clone(), true, None, |_, _| {}).expect("resume");
    assert_eq!(rest.epochs_run, 4);
    assert_eq!(
        std::fs::read(rest.model_dir.join("adapter.safetensors")).expect("resumed"),
        std::fs::read(summary.model_dir.join("adapter.safetensors")).expect("uninterrupted"),
        "resumed run differs from the uninterrupted one"
    );
    let lines = std::fs::read_to_string(cfg2.out.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .count();
    assert_eq!(lines, cfg2.epochs * cfg2.steps_per_epoch.expect("steps"));
}

#[test]
fn frozen_encoder_caches_frame_features() {
    let fx = Fixture::new(4, 8, 3, 2);
    let (t, robot) = (fx.dir(), &fx.robot);
    let mut cfg = fx.config("frozen");
    cfg.train_frame_blocks = 0;
    cfg.epochs = 2;
    cfg.steps_per_epoch = Some(2);
    let s = train(cfg.clone(), false, None, |log, _| {
        assert!(log.loss.is_finite())
    })
    .expect("train");
    let cache = std::fs::read_dir(cfg.out.join("cache"))
        .expect("cache")
        .next()
        .expect("dir")
        .expect("entry")
        .path();
    let files = std::fs::read_dir(&cache).expect("cache dir").count();
    assert_eq!(files, 16 + 4, "one cached token file per video");
    // The frozen encoder ran on the f32 inference layers, not the training graph.
    let backend = s.frame_encoder_backend.clone().expect("inference layers");
    assert!(
        backend.starts_with("oneDNN") || backend == "candle",
        "{backend}"
    );
    // The model references the backbone frame encoder by hash and loads.
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(s.model_dir.join("model.json")).expect("manifest"),
    )
    .expect("json");
    assert_eq!(m["adapter_trained"], true);
    assert!(auc(&s.model_dir, robot).is_finite());

    // `a2r eval` writes its tables and the reward histograms.
    let report = t.join("report");
    common::run_a2r([
        std::ffi::OsStr::new("eval"),
        "--model-dir".as_ref(),
        s.model_dir.as_os_str(),
        "--data".as_ref(),
        robot.as_os_str(),
        "--out".as_ref(),
        report.as_os_str(),
    ]);
    let md = std::fs::read_to_string(report.join("report.md")).expect("report.md");
    assert!(md.contains("| task | variant |") && md.contains(TASKS[0]));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).expect("json"))
            .expect("json");
    assert_eq!(json["groups"].as_array().expect("groups").len(), 2);
    image::open(report.join("rewards.png")).expect("rewards.png decodes");

    // The server loads the trained model directory as it is.
    let server = common::ServerProc::start(&s.model_dir, &[]);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("rt");
    rt.block_on(async {
        let mut c = a2r_client::RewardClient::connect_lazy(&server.addr).expect("client");
        c.wait_for_health(std::time::Duration::from_secs(60))
            .await
            .expect("SERVING");
        let info = c.info().await.expect("info");
        assert!(info.adapter_trained);
        let mut pools = info.failure_prompt_instructions.clone();
        pools.sort();
        let mut want: Vec<String> = TASKS.iter().map(|t| t.to_string()).collect();
        want.sort();
        assert_eq!(pools, want);
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let v = a2r_client::Video::Packed {
            frames: T,
            height: H,
            width: W,
            data: video(0, 0, &mut rng, [40, 70, 40]),
        };
        let scores = c.score(TASKS[0], &[v]).await.expect("score");
        assert_eq!(scores[0].failure_similarities.len(), 3);
    });
}

/// Files in the only subdirectory of `dir` and the first dimension of one of its tensors.
fn cache_listing(dir: &Path, prefix: &str) -> (usize, usize) {
    let sub = std::fs::read_dir(dir)
        .expect("cache")
        .map(|e| e.expect("entry").path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(prefix))
        })
        .expect("cache subdirectory");
    let files: Vec<PathBuf> = std::fs::read_dir(&sub)
        .expect("dir")
        .map(|e| e.expect("entry").path())
        .collect();
    let t = adapt2reward::weights::load_tensors(&files[0]).expect("tokens")["tokens"]
        .dim(0)
        .expect("dim");
    (files.len(), t)
}

#[test]
fn ablation_switches_and_shared_caches() {
    use adapt2reward_train::trainer::LossWeights;
    let fx = Fixture::new(4, 8, 3, 2);
    let (t, robot) = (fx.dir(), &fx.robot);
    let shared = t.join("shared-cache");
    let prompt_tasks = |dir: &Path| -> usize {
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join("model.json")).expect("manifest"),
        )
        .expect("json");
        m["failure_prompt_tasks"].as_array().expect("array").len()
    };

    // The BCE ablation: no prompt pools, BCE on, fVLC off; middle frames only, shared cache.
    let mut cfg = fx.config("bce");
    cfg.train_frame_blocks = 0;
    cfg.epochs = 1;
    cfg.steps_per_epoch = Some(3);
    cfg.temporal_jitter = false;
    cfg.cache_dir = Some(shared.clone());
    cfg.failure_prompts = false;
    cfg.losses = LossWeights {
        cdc: 1.0,
        vlc: 1.0,
        fvlc: 0.0,
        bce: 1.0,
        rank: 0.0,
    };
    let mut logs = Vec::new();
    let s = train(cfg.clone(), false, None, |log, _| logs.push(log.clone())).expect("train");
    assert!(logs.iter().any(|l| l.bce > 0.0), "BCE is trained");
    assert!(
        logs.iter().all(|l| l.fvlc == 0.0),
        "no fVLC without prompts"
    );
    assert_eq!(prompt_tasks(&s.model_dir), 0, "no failure-prompt pools");
    assert!(!cfg.out.join("cache").exists(), "the shared cache is used");
    let (files, frames) = cache_listing(&shared, "frame-tokens-");
    assert_eq!(files, 16 + 4, "one file per video");
    assert_eq!(frames, 4, "only the T segment-middle frames are cached");

    // Cached augmentations: copies are drawn once per (video, copy) and stored beside the clean
    // tokens; they differ from them; a second run finds them (no new files).
    let mut cfg_aug = cfg.clone();
    cfg_aug.out = t.join("aug");
    cfg_aug.cached_augmentations = 2;
    cfg_aug.steps_per_epoch = Some(6);
    train(cfg_aug.clone(), false, None, |_, _| {}).expect("train with cached augmentations");
    let sub = std::fs::read_dir(&shared)
        .expect("cache")
        .map(|e| e.expect("entry").path())
        .find(|p| p.to_string_lossy().contains("frame-tokens-"))
        .expect("dir");
    let names: Vec<String> = std::fs::read_dir(&sub)
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    let aug: Vec<&String> = names.iter().filter(|n| n.contains(".aug")).collect();
    assert!(!aug.is_empty(), "augmented copies cached");
    let clean_name = format!("{}.safetensors", aug[0].split(".aug").next().expect("stem"));
    let load = |n: &str| {
        adapt2reward::weights::load_tensors(&sub.join(n)).expect("tokens")["tokens"]
            .flatten_all()
            .expect("flat")
            .to_vec1::<f32>()
            .expect("vec")
    };
    assert_ne!(load(aug[0]), load(&clean_name), "a copy is augmented");
    let before = names.len();
    cfg_aug.out = t.join("aug2");
    train(cfg_aug, false, None, |_, _| {}).expect("second run");
    assert_eq!(
        std::fs::read_dir(&sub).expect("dir").count(),
        before,
        "copies reused"
    );

    // No failure data: failures never enter the batches; the shared cache gains nothing.
    let mut cfg2 = fx.config("nofail");
    cfg2.train_frame_blocks = 0;
    cfg2.epochs = 1;
    cfg2.steps_per_epoch = Some(3);
    cfg2.temporal_jitter = false;
    cfg2.cache_dir = Some(shared.clone());
    cfg2.failure_data = false;
    let mut logs2 = Vec::new();
    let s2 = train(cfg2, false, None, |log, _| logs2.push(log.clone())).expect("train");
    assert!(logs2.iter().all(|l| l.fvlc == 0.0 && l.videos <= 8 + 4));
    assert_eq!(prompt_tasks(&s2.model_dir), 0, "no failures, no pools");
    assert_eq!(
        cache_listing(&shared, "frame-tokens-").0,
        before,
        "no new cache files"
    );

    // The evaluation cache gives the same report as computing the features afresh.
    let eval = |cache: Option<PathBuf>| {
        evaluate(&EvalConfig {
            model_dir: s.model_dir.clone(),
            backbones: vec![],
            data: robot.clone(),
            split: SplitSpec::all(),
            cache_dir: cache,
            precision: None,
        })
        .expect("evaluate")
    };
    let fresh = eval(None);
    let (files_before, _) = cache_listing(&shared, "frame-tokens-");
    let first = eval(Some(shared.clone()));
    let cached = eval(Some(shared.clone()));
    // One naming scheme: the evaluator finds every episode's tokens in the trainer's cache.
    assert_eq!(
        cache_listing(&shared, "frame-tokens-"),
        (files_before, 4),
        "evaluation reuses the training cache"
    );
    // Tokens computed in other batches (training's) agree to float rounding: the same AUCs,
    // rewards within 1e-5.
    let close = |a: &adapt2reward_train::eval::EvalReport,
                 b: &adapt2reward_train::eval::EvalReport| {
        assert_eq!(a.groups.len(), b.groups.len());
        for (x, y) in a.groups.iter().zip(&b.groups) {
            assert_eq!((&x.task, &x.variant, x.auc), (&y.task, &y.variant, y.auc));
            let d = |p: Option<f64>, q: Option<f64>| (p.unwrap_or(0.0) - q.unwrap_or(0.0)).abs();
            assert!(
                d(x.mean_reward_success, y.mean_reward_success) < 1e-5,
                "{x:?} vs {y:?}"
            );
            assert!(
                d(x.mean_reward_failure, y.mean_reward_failure) < 1e-5,
                "{x:?} vs {y:?}"
            );
        }
    };
    close(&fresh, &first);
    assert_eq!(first.groups, cached.groups);
}

/// The model's reward rule decides what the evaluator's AUC is of: under the success
/// probability each group's AUC is the success probability's, and `auc_similarity` is what the
/// similarity rule reports as its AUC (an untrained tiny model with pools for both tasks).
#[test]
fn the_evaluator_reports_the_auc_of_the_models_reward_rule() {
    let tmp = tempfile::tempdir().expect("tmp");
    let tasks: Vec<String> = TASKS.iter().map(|s| s.to_string()).collect();
    let model = tmp.path().join("model");
    init_model(&model, BackboneSource::Tiny, &tasks, 3, None).expect("tiny model");
    let data = write_robot(&tmp.path().join("robot"), 8, 5);
    let eval = || evaluate_all(&model, &data, None);
    let by_similarity = eval();
    let mut m = adapt2reward::Manifest::read(&model).expect("manifest");
    m.config.reward = RewardRule::SuccessProbability;
    m.write(&model).expect("write manifest");
    let by_p = eval();
    assert_eq!(by_similarity.reward, RewardRule::Similarity);
    assert_eq!(by_p.reward, RewardRule::SuccessProbability);
    assert_eq!(by_p.groups.len(), TASKS.len());
    for (x, y) in by_p.groups.iter().zip(&by_similarity.groups) {
        assert!(x.auc_success_probability.is_some(), "{x:?}");
        assert_eq!(x.auc, x.auc_success_probability);
        assert_eq!(y.auc, y.auc_similarity);
        assert_eq!(x.auc_similarity, y.auc);
        assert_eq!(x.auc_success_probability, y.auc_success_probability);
        // Which instruction a success matches best is judged by the similarity under both.
        assert_eq!(x.instruction_accuracy, y.instruction_accuracy);
    }
    assert!(
        by_p.groups.iter().any(|g| g.auc != g.auc_similarity),
        "the two scores rank these episodes alike: the test cannot tell the rules apart"
    );
    assert!(adapt2reward_train::eval::markdown(&by_p).contains("reward: success-probability"));
}

/// Test-time views in the evaluator: a model with views 1 and 0.6 is scored at both (one cache
/// file per episode and view, the whole frame's under its old name), its report records the
/// views and differs from the whole frame's, and a rerun from the warm cache gives the same
/// report.
#[test]
fn the_evaluator_scores_the_models_test_time_views() {
    use adapt2reward::views::Views;
    let tmp = tempfile::tempdir().expect("tmp");
    let tasks: Vec<String> = TASKS.iter().map(|s| s.to_string()).collect();
    let model = tmp.path().join("model");
    init_model(&model, BackboneSource::Tiny, &tasks, 3, None).expect("tiny model");
    let data = write_robot(&tmp.path().join("robot"), 8, 5);
    let cache = tmp.path().join("cache");
    let eval = |cache_dir: Option<PathBuf>| evaluate_all(&model, &data, cache_dir);
    // The token cache is one directory per encoder setting under the root.
    let cached_files = || {
        std::fs::read_dir(&cache)
            .into_iter()
            .flatten()
            .flatten()
            .flat_map(|d| std::fs::read_dir(d.path()).into_iter().flatten().flatten())
            .map(|f| f.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".safetensors"))
            .collect::<Vec<_>>()
    };
    let whole = eval(Some(cache.clone()));
    let episodes = whole.episodes;
    assert_eq!(cached_files().len(), episodes);
    let mut m = adapt2reward::Manifest::read(&model).expect("manifest");
    m.config.views = Views::parse("1,0.6").expect("views");
    m.write(&model).expect("write manifest");
    let two = eval(Some(cache.clone()));
    let files = cached_files();
    assert_eq!(files.len(), 2 * episodes, "{files:?}");
    assert_eq!(
        files.iter().filter(|f| f.contains("-zoom0.6")).count(),
        episodes
    );
    assert_eq!(two.views, m.config.views);
    assert!(whole.views.is_whole());
    assert!(adapt2reward_train::eval::markdown(&two).contains("views 1,0.6"));
    let rewards = |r: &adapt2reward_train::eval::EvalReport| -> Vec<f32> {
        r.rewards.iter().map(|x| x.3).collect()
    };
    assert_ne!(rewards(&two), rewards(&whole), "the views changed nothing");
    // Without a cache (everything recomputed) the same scores.
    let fresh = eval(None);
    for (a, b) in rewards(&fresh).iter().zip(rewards(&two)) {
        assert!((a - b).abs() < 1e-5, "{a} recomputed vs {b} cached");
    }
}

/// `evaluate` of every episode of `data` with `model`, no precision override.
fn evaluate_all(
    model: &Path,
    data: &Path,
    cache_dir: Option<PathBuf>,
) -> adapt2reward_train::eval::EvalReport {
    evaluate(&EvalConfig {
        model_dir: model.to_path_buf(),
        backbones: vec![],
        data: data.to_path_buf(),
        split: SplitSpec::all(),
        cache_dir,
        precision: None,
    })
    .expect("evaluate")
}
