//! Building a run: the base model and its trainable parts, the datasets and the split, the
//! text features, the optimiser and its parameter groups.
use super::*;
use adapt2reward::weights::CheckedWeights;

impl Run {
    pub(super) fn new(cfg: TrainConfig) -> Result<Self> {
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
        // With the ranking loss on, the episodes of a candidate set serve it alone.
        let mut by_set: BTreeMap<String, CandidateSet> = BTreeMap::new();
        for (idx, r) in selected {
            let v = Video {
                key: token_cache::episode_key(&r.id),
                task: normalize(&r.instruction),
                success: r.success,
                human: false,
                source: VideoSource::Robot(idx),
            };
            let set = r.metadata.get("candidate_set").and_then(|s| s.as_str());
            match set {
                Some(id) if cfg.losses.rank != 0.0 => {
                    let entry = by_set
                        .entry(id.to_string())
                        .or_insert_with(|| CandidateSet {
                            task: v.task.clone(),
                            successes: Vec::new(),
                            failures: Vec::new(),
                        });
                    if entry.task != v.task {
                        return Err(Error::InvalidInput(format!(
                            "candidate set {id:?} holds episodes of two tasks \
                             ({:?} and {:?}, episode {})",
                            entry.task, v.task, r.id
                        )));
                    }
                    if v.success {
                        entry.successes.push(v);
                    } else {
                        entry.failures.push(v);
                    }
                }
                _ => videos.push(v),
            }
        }
        let n_sets = by_set.len();
        let sets: Vec<CandidateSet> = by_set
            .into_values()
            .filter(|s| !s.successes.is_empty() && !s.failures.is_empty())
            .collect();
        if cfg.losses.rank != 0.0 {
            tracing::info!(
                sets = sets.len(),
                one_outcome = n_sets - sets.len(),
                "candidate sets for the ranking loss (sets with one outcome are left out)"
            );
            if sets.is_empty() {
                return Err(Error::InvalidInput(
                    "losses.rank > 0 but the data hold no candidate set with both a success \
                     and a failure (episode metadata `candidate_set`)"
                        .into(),
                ));
            }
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
        let mut label_texts: Vec<String> = videos
            .iter()
            .map(|v| v.task.clone())
            .chain(sets.iter().map(|s| s.task.clone()))
            .collect();
        label_texts.sort();
        label_texts.dedup();
        let labels = label_texts
            .iter()
            .enumerate()
            .map(|(i, t)| (t.clone(), i as u32))
            .collect();

        let backbones = BackbonePaths::find(&cfg.base_model, &cfg.backbones, &base.files)?;
        let n_layers = mcfg.frame_encoder.num_hidden_layers;
        let train_blocks = cfg.train_frame_blocks.min(n_layers);
        let split = n_layers - train_blocks;
        // What fills the cache: the frame encoder on its f32 inference layers (oneDNN where it
        // is loaded) rather than the training graph; `a2r bench --precision reference,f32`
        // compares the two (README § Measured).
        let frozen_f32 = || -> Result<FrameEncoder> {
            let mut f = backbones.load_frame_encoder(&mcfg, &device)?;
            f.prepare_inference(adapt2reward::config::Precision::F32)?;
            Ok(f)
        };
        // With trained blocks, a frozen copy runs the layers before them once per video and
        // copy; the cache holds its hidden states.
        let prefix = if train_blocks == 0 {
            None
        } else {
            Some(frozen_f32()?)
        };
        let (frame_encoder, frame_vars) = if train_blocks == 0 {
            // Frozen whole: its tokens are cached once.
            let f = frozen_f32()?;
            tracing::info!(
                backend = f.inference_backend().unwrap_or_default(),
                "frozen frame encoder on the f32 inference layers"
            );
            (f, None)
        } else {
            let vm = varmap_from(load_tensors(&backbones.frame_encoder)?)?;
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &device);
            let f =
                FrameEncoder::load(&mcfg.frame_encoder, mcfg.image_height, mcfg.image_width, vb)?;
            (f, Some(vm))
        };
        let (text_encoder, tokenizer) = backbones.load_text(&mcfg, &device)?;
        let seeded = adapt2reward::init::seeded_adapter(&mcfg, tasks.len(), cfg.seed)?;
        let initial = if cfg.init_adapter_from_base {
            base_adapter(
                &cfg.base_model,
                &cfg.backbones,
                &base,
                &tasks,
                &seeded,
                &device,
            )?
        } else {
            seeded.into_iter().collect()
        };
        let adapter_vars = varmap_from(initial)?;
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
        model.frozen_frame_layers = split;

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
        let sampled = (!cfg.temporal_jitter).then_some((mcfg.sampling, mcfg.frames));
        let sha = &base.files.frame_encoder.sha256;
        let (w, h) = (mcfg.image_width, mcfg.image_height);
        let cache_dir = match &prefix {
            None => token_cache::dir(&cache_root, sha, w, h, sampled, mcfg.temporal.region_grid),
            Some(_) => token_cache::hidden_dir(&cache_root, sha, w, h, sampled, split),
        };
        let input = InputBuilder::single_view(&mcfg);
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
            sets,
            tasks,
            labels,
            pooled_text,
            clusters: BTreeMap::new(),
            failure_keys: BTreeMap::new(),
            cache_dir,
            prefix,
            encoded: Default::default(),
            input,
            device,
        })
    }
}

/// The base model's trained adapter, found and hash-checked as a served model's is, and loaded
/// through the same checked reader against a seeded adapter of the run's shapes (`expected`):
/// a missing, extra or misshapen key is an error naming the file and the key. Its failure-prompt
/// tasks must be the run's, in the same order, so that fine-tuning starts from exactly what the
/// base model serves.
fn base_adapter(
    dir: &Path,
    search: &[PathBuf],
    base: &Manifest,
    tasks: &[String],
    expected: &BTreeMap<String, Tensor>,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    if !base.adapter_trained {
        return Err(Error::Manifest {
            path: dir.join(adapt2reward::manifest::MANIFEST),
            message: "init_adapter_from_base: the base model's adapter is untrained".into(),
        });
    }
    let base_tasks: Vec<String> = base
        .failure_prompt_tasks
        .iter()
        .map(|t| normalize(t))
        .collect();
    if base_tasks != tasks {
        return Err(Error::InvalidInput(format!(
            "init_adapter_from_base: the base model has failure prompts for {base_tasks:?}, \
             the run's data for {tasks:?}"
        )));
    }
    let path = adapt2reward::manifest::checked_path(dir, search, &base.files.adapter)?;
    CheckedWeights::open(&path)?.load(device, &[], |vb| {
        expected
            .iter()
            .map(|(key, t)| Ok((key.clone(), vb.get(t.shape().clone(), key)?)))
            .collect()
    })
}
