//! Unit tests of the trainer on a tiny random model.
use super::*;
use crate::data::episodes::{write_synthetic, SynthOptions};
use adapt2reward::init::{init_model, BackboneSource};

/// A run on a tiny random model and 12 synthetic episodes (batches of 4 + 4), its
/// failure clusters made; `tweak` adjusts the configuration first. The model and the data are
/// written into `dir` by the first run there.
fn tiny_run(dir: &std::path::Path, tweak: impl FnOnce(&mut TrainConfig)) -> Run {
    let base = dir.join("base");
    let data = dir.join("data");
    // A second run in the same directory reuses the model and the data (as they were left).
    if !base.exists() {
        init_model(&base, BackboneSource::Tiny, &[], 1, None).expect("tiny");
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
    }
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
            rank: 0.0,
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

/// The adapter's tensors by name, as plain values.
fn adapter_values(run: &Run) -> BTreeMap<String, Vec<f32>> {
    let data = run.adapter_vars.data().lock().expect("lock");
    data.iter()
        .map(|(k, v)| {
            let t = v.as_tensor().flatten_all().and_then(|t| t.to_vec1::<f32>());
            (k.clone(), t.expect("values"))
        })
        .collect()
}

/// The error with which `Run::new` refuses `cfg` (`what` names the refusal in the panic).
fn refusal(cfg: TrainConfig, what: &str) -> String {
    match Run::new(cfg) {
        Ok(_) => panic!("{what}: the run was built"),
        Err(e) => e.to_string(),
    }
}

/// A tiny model trained for `steps` steps in `dir`: its run's configuration and its model
/// directory.
fn trained_tiny_model(dir: &std::path::Path, steps: usize) -> (TrainConfig, PathBuf) {
    let first = tiny_run(dir, |c| {
        c.epochs = 1;
        c.steps_per_epoch = Some(steps);
    });
    let cfg = first.cfg.clone();
    drop(first);
    train(cfg.clone(), false, None, |_, _| {}).expect("train");
    let trained = cfg.out.join("model");
    (cfg, trained)
}

/// `init_adapter_from_base` starts from every tensor of the base model's trained adapter
/// (a seeded start has none of them), and refuses an untrained base.
#[test]
fn fine_tuning_starts_from_the_trained_adapter() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (cfg, trained) = trained_tiny_model(tmp.path(), 2);
    let saved = load_tensors(&trained.join("adapter.safetensors")).expect("adapter");
    let dir2 = tmp.path().join("second");
    let tuned = tiny_run(&dir2, |c| {
        c.base_model = trained.clone();
        c.init_adapter_from_base = true;
    });
    let seeded = tiny_run(&tmp.path().join("third"), |c| {
        c.base_model = trained.clone()
    });
    let (tuned, seeded) = (adapter_values(&tuned), adapter_values(&seeded));
    assert_eq!(tuned.len(), saved.len());
    let mut differs = 0;
    for (k, t) in &saved {
        let want: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("values");
        assert_eq!(tuned[k], want, "{k} is not the trained adapter's");
        differs += usize::from(seeded[k] != want);
    }
    assert!(
        differs * 2 > saved.len(),
        "a seeded start matched the trained adapter in most keys"
    );

    // An untrained base (init-model's) has nothing to fine-tune from.
    let base = tmp.path().join("untrained");
    init_model(&base, BackboneSource::Tiny, &[], 1, None).expect("tiny");
    let mut c = cfg.clone();
    c.base_model = base;
    c.init_adapter_from_base = true;
    let err = refusal(c, "an untrained base is refused");
    assert!(err.contains("untrained"), "{err}");
}

/// `init_adapter_from_base` refuses a base whose failure-prompt tasks are not the run's, and
/// one whose adapter file no longer matches its manifest's hash (the file is named).
#[test]
fn fine_tuning_refuses_other_tasks_and_a_changed_adapter() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (cfg, trained) = trained_tiny_model(tmp.path(), 1);
    let mut c = cfg.clone();
    c.base_model = trained.clone();
    c.init_adapter_from_base = true;

    // Without failure prompts the run has no prompt tasks; the base has some.
    let mut other = c.clone();
    other.failure_prompts = false;
    let err = refusal(other, "other tasks are refused");
    assert!(err.contains("failure prompts for"), "{err}");

    let adapter = trained.join("adapter.safetensors");
    let mut bytes = std::fs::read(&adapter).expect("read");
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&adapter, bytes).expect("write");
    let err = refusal(c, "a changed adapter is refused");
    assert!(
        err.contains("adapter.safetensors") && err.contains("sha256"),
        "{err}"
    );
}

/// Rewrites every record of the index of `dir/data` with `edit`.
fn edit_records(dir: &std::path::Path, mut edit: impl FnMut(&mut serde_json::Value)) {
    let index = dir.join("data").join(crate::data::episodes::INDEX_FILE);
    let text = std::fs::read_to_string(&index).expect("index");
    let out: String = text
        .lines()
        .map(|line| {
            let mut r: serde_json::Value = serde_json::from_str(line).expect("record");
            edit(&mut r);
            format!("{r}\n")
        })
        .collect();
    std::fs::write(&index, out).expect("write index");
}

/// Puts the synthetic episodes of `dir/data` into candidate sets of up to 4 episodes of one
/// task (metadata `candidate_set`, in index order), as `metaworld.mine` writes them; returns
/// each set's outcomes.
fn into_candidate_sets(dir: &std::path::Path) -> BTreeMap<String, Vec<bool>> {
    let mut per_task: HashMap<String, usize> = HashMap::new();
    let mut sets: BTreeMap<String, Vec<bool>> = BTreeMap::new();
    edit_records(dir, |r| {
        let task = r["instruction"].as_str().expect("instruction").to_string();
        let n = per_task.entry(task.clone()).or_default();
        let id = format!("{task}-{}", *n / 4);
        *n += 1;
        r["metadata"]["candidate_set"] = serde_json::json!(id);
        sets.entry(id)
            .or_default()
            .push(r["success"].as_bool().expect("success"));
    });
    sets
}

/// Loss weights of the ranking loss alone.
fn ranking_only() -> LossWeights {
    LossWeights {
        cdc: 0.0,
        vlc: 0.0,
        fvlc: 0.0,
        bce: 0.0,
        rank: 1.0,
    }
}

/// With the ranking loss on, a candidate set's episodes serve it alone (not the contrastive
/// pools); sets with one outcome are left out; with it off they stay ordinary episodes.
#[test]
fn candidate_sets_feed_the_ranking_loss_only() {
    let tmp = tempfile::tempdir().expect("tmp");
    // Off: every episode in the pools, the rank part zero.
    let off = tiny_run(tmp.path(), |_| {});
    assert_eq!(off.videos.len(), 12);
    let sets = into_candidate_sets(tmp.path());
    let off = tiny_run(tmp.path(), |_| {});
    assert!(off.sets.is_empty());
    assert_eq!(off.videos.len(), 12);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let (_, parts, _) = off.batch_loss(&mut rng).expect("loss");
    assert_eq!(scalar(&parts[4]), 0.0);

    // On: mixed sets go to `sets`, none of their episodes stay in the pools.
    let mixed: Vec<&Vec<bool>> = sets
        .values()
        .filter(|o| o.contains(&true) && o.contains(&false))
        .collect();
    assert!(!mixed.is_empty(), "the fixture has no mixed set");
    // Ranking alone (the pools are empty; every other loss weight 0).
    let on = tiny_run(tmp.path(), |c| {
        c.losses = ranking_only();
        c.ranking_sets_per_batch = 2;
    });
    assert_eq!(on.sets.len(), mixed.len());
    assert!(on.videos.is_empty());
    let in_sets: usize = on
        .sets
        .iter()
        .map(|s| s.successes.len() + s.failures.len())
        .sum();
    assert_eq!(in_sets, mixed.iter().map(|o| o.len()).sum::<usize>());
    let (loss, parts, n) = on.batch_loss(&mut rng).expect("loss");
    assert!(scalar(&parts[4]) > 0.0 && scalar(&parts[4]).is_finite());
    assert!((scalar(&loss) - scalar(&parts[4])).abs() < 1e-6);
    let two_largest: usize = {
        let mut n: Vec<usize> = mixed.iter().map(|o| o.len()).collect();
        n.sort_unstable_by(|a, b| b.cmp(a));
        n.iter().take(2).sum()
    };
    assert!(n <= two_largest && n >= 2, "two sets' videos, {n}");
    let grads = loss.backward().expect("backward");
    assert!(grads.get(&on.model.adapter.temperature).is_some());
}

/// Steps of the ranking loss alone rank every set's successes above its failures better than
/// the untrained adapter: the mean loss over all sets falls.
#[test]
fn the_ranking_loss_learns_to_rank_within_sets() {
    let tmp = tempfile::tempdir().expect("tmp");
    let _ = tiny_run(tmp.path(), |_| {});
    into_candidate_sets(tmp.path());
    let mut run = tiny_run(tmp.path(), |c| {
        c.losses = ranking_only();
        c.ranking_sets_per_batch = 8;
        c.warmup_ratio = 0.0;
        c.lr_new = 3e-3;
        c.lr_prompts = 3e-3;
        c.train_frame_blocks = 0;
    });
    let mean_over_sets = |run: &Run| -> f64 {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let tau = run.model.adapter.temperature.squeeze(0).expect("tau");
        scalar(&run.ranking_loss(&tau, &mut rng).expect("rank").0)
    };
    let before = mean_over_sets(&run);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    for s in 0..40 {
        run.step(0, s, 40, &mut rng).expect("step");
    }
    let after = mean_over_sets(&run);
    assert!(
        after < 0.5 * before,
        "ranking loss over the sets {before} -> {after}"
    );
}

/// `ranking_scores` picks what the ranking loss orders: on the same sets and videos the two
/// scores alone give different losses, and `both` is their mean.
#[test]
fn ranking_scores_pick_the_ranked_score() {
    let tmp = tempfile::tempdir().expect("tmp");
    let _ = tiny_run(tmp.path(), |_| {});
    // Each task's first set (4 episodes, both outcomes) stays a candidate set; the rest are
    // ordinary episodes, whose failures give the tasks failure prompts (pools come from the
    // contrastive data, as in a fine-tune).
    let sets = into_candidate_sets(tmp.path());
    assert!(sets
        .iter()
        .filter(|(id, _)| id.ends_with("-0"))
        .all(|(_, o)| o.contains(&true) && o.contains(&false)));
    edit_records(tmp.path(), |r| {
        let first = r["metadata"]["candidate_set"]
            .as_str()
            .is_some_and(|id| id.ends_with("-0"));
        if !first {
            if let Some(m) = r["metadata"].as_object_mut() {
                m.remove("candidate_set");
            }
        }
    });
    let loss_with = |which: RankingScores| -> f64 {
        let run = tiny_run(tmp.path(), |c| {
            c.losses = ranking_only();
            c.ranking_sets_per_batch = 8;
            c.ranking_scores = which;
        });
        assert!(
            !run.sets.is_empty() && run.sets.iter().all(|s| run.tasks.contains(&s.task)),
            "every set's task has failure prompts: sets {:?}, pools {:?}",
            run.sets.iter().map(|s| &s.task).collect::<Vec<_>>(),
            run.tasks
        );
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let tau = run.model.adapter.temperature.squeeze(0).expect("tau");
        scalar(&run.ranking_loss(&tau, &mut rng).expect("rank").0)
    };
    let both = loss_with(RankingScores::Both);
    let sim = loss_with(RankingScores::Similarity);
    let prob = loss_with(RankingScores::SuccessProbability);
    assert!(
        (sim - prob).abs() > 1e-4,
        "similarity {sim}, probability {prob}"
    );
    assert!(
        (both - 0.5 * (sim + prob)).abs() < 1e-5,
        "both {both} against the mean of {sim} and {prob}"
    );
}

/// A candidate set is one scene and start state of one task: a set id shared by two tasks is a
/// data error, named, not a silent merge.
#[test]
fn a_candidate_set_of_two_tasks_is_refused() {
    let tmp = tempfile::tempdir().expect("tmp");
    let _ = tiny_run(tmp.path(), |_| {});
    edit_records(tmp.path(), |r| {
        r["metadata"]["candidate_set"] = serde_json::json!("one-set");
    });
    let mut cfg = TrainConfig {
        base_model: tmp.path().join("base"),
        robot_data: tmp.path().join("data"),
        out: tmp.path().join("run2"),
        ..TrainConfig::default()
    };
    cfg.losses.rank = 1.0;
    let err = Run::new(cfg).err().expect("refused").to_string();
    assert!(
        err.contains("\"one-set\"") && err.contains("two tasks"),
        "{err}"
    );
}

/// One step computes each task's text and failure-prompt features once, shared by the
/// contrastive losses and the ranking loss: no more text-encoder forwards than pool tasks
/// (each pool task's prompted sentences are one forward).
#[test]
fn a_step_encodes_each_tasks_prompts_once() {
    let tmp = tempfile::tempdir().expect("tmp");
    let _ = tiny_run(tmp.path(), |_| {});
    // Half of each task's episodes in candidate sets of 2, the rest in the pools.
    let mut per_task: HashMap<String, usize> = HashMap::new();
    edit_records(tmp.path(), |r| {
        let task = r["instruction"].as_str().expect("instruction").to_string();
        let n = per_task.entry(task.clone()).or_default();
        if n.is_multiple_of(2) {
            r["metadata"]["candidate_set"] = serde_json::json!(format!("{task}-{}", *n / 4));
        }
        *n += 1;
    });
    let run = tiny_run(tmp.path(), |c| {
        c.losses.rank = 1.0;
        c.ranking_sets_per_batch = 16;
    });
    let before = run.model.text_forward_count();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let (_, parts, _) = run.batch_loss(&mut rng).expect("loss");
    let forwards = run.model.text_forward_count() - before;
    assert!(scalar(&parts[4]) > 0.0, "the ranking loss ran");
    assert!(
        forwards >= 1 && forwards as usize <= run.tasks.len(),
        "{forwards} text-encoder forwards for {} pool tasks",
        run.tasks.len()
    );
}

/// `fill_cache` writes one token file per video and copy (clean + each cached augmented
/// copy), the candidate sets' videos included; a second fill computes nothing; and a run's
/// training tokens are the filled ones (read, not recomputed: equal to the bit).
#[test]
fn fill_cache_caches_every_video_and_copy_once() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cache = tmp.path().join("cache");
    let tweak = |c: &mut TrainConfig| {
        c.cache_dir = Some(cache.clone());
        c.temporal_jitter = false;
        c.cached_augmentations = 2;
        c.losses.rank = 1.0;
    };
    // Writes the model and the data, then puts some episodes into candidate sets.
    drop(tiny_run(tmp.path(), |_| {}));
    into_candidate_sets(tmp.path());
    // Each task's first set back into the pools: videos of both kinds.
    edit_records(tmp.path(), |r| {
        let id = r["metadata"]["candidate_set"]
            .as_str()
            .unwrap_or("")
            .to_string();
        if id.ends_with("-0") {
            r["metadata"]
                .as_object_mut()
                .expect("metadata")
                .remove("candidate_set");
        }
    });
    let run = tiny_run(tmp.path(), tweak);
    let in_sets: usize = run
        .sets
        .iter()
        .map(|s| s.successes.len() + s.failures.len())
        .sum();
    assert!(in_sets > 0 && !run.videos.is_empty());
    let videos = run.videos.len() + in_sets;
    let mut cfg = fill_config(tmp.path());
    tweak(&mut cfg);
    let files = |d: &Path| {
        walk_files(d)
            .into_iter()
            .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
            .count()
    };
    // tiny_run's clustering cached the failures' clean tokens already.
    let before = files(&cache);
    let mut calls = 0;
    let first = fill_cache(cfg.clone(), |done, total| {
        calls += 1;
        assert_eq!(total, videos * 3);
        assert_eq!(done, calls);
    })
    .expect("fill");
    assert_eq!(calls, videos * 3);
    assert_eq!(first.computed + first.present, videos * 3);
    assert_eq!(first.present, before);
    assert_eq!(files(&cache), videos * 3);
    let second = fill_cache(cfg, |_, _| {}).expect("fill again");
    assert_eq!(
        second,
        CacheFill {
            computed: 0,
            present: videos * 3
        }
    );
    // The run reads what the fill wrote: the same tokens as computing them afresh.
    let dir = run.cache_dir.clone();
    let v = &run.videos[0];
    let (path, aug) = run.cache_entry(v, &dir, 2);
    let cached = run.cached_at(&path).expect("filled");
    let frames = run.load_frames(v).expect("frames");
    let idx = run.input.indices(frames.t);
    let fresh = run
        .model
        .frame_tokens(&run.preprocess(&frames, &idx, aug).expect("input"))
        .expect("tokens");
    let d = (cached - fresh).expect("diff").abs().expect("abs");
    assert_eq!(scalar(&d.max_all().expect("max")), 0.0);
}

/// `fill_cache`'s config for the model and data `tiny_run` wrote in `dir`.
fn fill_config(dir: &Path) -> TrainConfig {
    TrainConfig {
        base_model: dir.join("base"),
        backbones: vec![],
        robot_data: dir.join("data"),
        out: dir.join("run"),
        batch_human: 0,
        ..TrainConfig::default()
    }
}

fn walk_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk_files(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}

/// With trained frame blocks the cache holds the hidden state before them (its own directory,
/// `-h<split>`): the frozen layers run once per cached video, never once per step, while every
/// step's tokens come through the trained blocks, equal to the model's whole forward.
#[test]
fn trained_blocks_run_from_cached_hidden_states() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut run = tiny_run(tmp.path(), |c| {
        c.train_frame_blocks = 1;
        c.temporal_jitter = false;
        c.warmup_ratio = 0.0;
    });
    let n_layers = run.model.frame_encoder.num_layers();
    let split = n_layers - 1;
    assert!(run.prefix.is_some());
    assert_eq!(run.model.frozen_frame_layers, split);
    let name = run.cache_dir.file_name().expect("name").to_string_lossy();
    assert!(name.ends_with(&format!("-h{split}")), "{name}");
    let encoded = |run: &Run| run.encoded.load(std::sync::atomic::Ordering::Relaxed);
    // Tokens from the cache equal the whole forward of the model (trained blocks included).
    let v = run.videos[0].clone();
    let from_cache = run
        .video_tokens::<rand::rngs::StdRng>(&v, None)
        .expect("tokens");
    let frames = run.load_frames(&v).expect("frames");
    let idx = run.input.indices(frames.t);
    let whole = run
        .model
        .frame_tokens(&run.preprocess(&frames, &idx, None).expect("input"))
        .expect("tokens");
    let d = (&from_cache - &whole).expect("diff").abs().expect("abs");
    assert!(scalar(&d.max_all().expect("max")) < 1e-4);
    // Steps draw more videos than there are, yet each is encoded at most once.
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let steps = 4;
    for s in 0..steps {
        run.step(0, s, steps, &mut rng).expect("step");
    }
    let drawn = steps * (run.cfg.batch_success + run.cfg.batch_failure);
    assert!(drawn > run.videos.len());
    let files = walk_files(&run.cache_dir).len();
    assert_eq!(encoded(&run), files);
    assert!(
        files <= run.videos.len(),
        "{files} files for {} videos",
        run.videos.len()
    );
    // The trained block moved, and the cached hidden states feed the moved block: tokens
    // differ from the first ones and still equal the whole forward now.
    let after = run
        .video_tokens::<rand::rngs::StdRng>(&v, None)
        .expect("tokens");
    let max_diff = |a: &Tensor, b: &Tensor| {
        let d = (a - b).expect("diff").abs().expect("abs");
        scalar(&d.max_all().expect("max"))
    };
    assert!(
        max_diff(&after, &whole) > 0.0,
        "the trained block did not move"
    );
    let input = run.preprocess(&frames, &idx, None).expect("input");
    let whole_now = run.model.frame_tokens(&input).expect("tokens");
    assert!(max_diff(&after, &whole_now) < 1e-4);
    assert_eq!(encoded(&run), files, "a step re-encoded a cached video");
}

/// `fill_cache` fills a trained-block run's cache too: the hidden states of every video and
/// copy, once, in the `-h<split>` directory, and the run's steps then encode nothing.
#[test]
fn fill_cache_fills_the_hidden_states_of_trained_blocks() {
    let tmp = tempfile::tempdir().expect("tmp");
    let cache = tmp.path().join("cache");
    let tweak = |c: &mut TrainConfig| {
        c.cache_dir = Some(cache.clone());
        c.train_frame_blocks = 1;
        c.temporal_jitter = false;
        c.cached_augmentations = 1;
    };
    drop(tiny_run(tmp.path(), |_| {}));
    let mut cfg = fill_config(tmp.path());
    tweak(&mut cfg);
    let fill = fill_cache(cfg, |_, _| {}).expect("fill");
    let mut run = tiny_run(tmp.path(), tweak);
    let videos = run.videos.len();
    assert_eq!(fill.computed + fill.present, videos * 2);
    let name = run.cache_dir.file_name().expect("name").to_string_lossy();
    assert!(name.ends_with("-h1"), "{name}");
    assert_eq!(walk_files(&run.cache_dir).len(), videos * 2);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    for s in 0..3 {
        run.step(0, s, 3, &mut rng).expect("step");
    }
    assert_eq!(
        run.encoded.load(std::sync::atomic::Ordering::Relaxed),
        0,
        "a step encoded a video the fill had cached"
    );
}
