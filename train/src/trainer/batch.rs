//! One training batch: sampling videos, their frame tokens (cached or computed, augmented),
//! video and text features, the losses (the ranking loss over sampled candidate sets among
//! them); and the failure clusters the fVLC loss needs.
use super::*;

impl Run {
    pub(super) fn load_frames(&self, v: &Video) -> Result<Frames> {
        match &v.source {
            VideoSource::Robot(i) => self.robot.load_frames(&self.robot.records()[*i]),
            VideoSource::Human(id) => match &self.human {
                Some(h) => h.load_frames(id),
                None => Err(Error::InvalidInput("no human dataset".into())),
            },
        }
    }

    /// Frame tokens [n, P, D] (or hidden states before the trained blocks) of every frame of a
    /// video (or of augmented copy `copy` > 0), from the disk cache, computed and stored there
    /// first if absent.
    pub(super) fn cached_tokens(&self, v: &Video, dir: &Path, copy: usize) -> Result<Tensor> {
        let (path, aug) = self.cache_entry(v, dir, copy);
        match self.cached_at(&path) {
            Some(x) => Ok(x),
            None => self.encode_to_cache(&self.load_frames(v)?, &path, aug),
        }
    }

    /// The tokens cached at `path`, if it holds tokens for this model's temporal encoder (or,
    /// with trained frame blocks, hidden states of the frozen layers before them).
    pub(super) fn cached_at(&self, path: &Path) -> Option<Tensor> {
        let positions = match &self.prefix {
            Some(f) => f.tokens_per_image(),
            None => self.model.config.temporal.positions_per_frame(),
        };
        token_cache::load(path, positions)
    }

    /// Encodes a video's frames (those the cache holds: all, or the sampled ones without
    /// temporal jitter) under `aug` with the frozen encoder (or the frozen layers before the
    /// trained blocks) and stores the tokens (hidden states) at `path`.
    pub(super) fn encode_to_cache(
        &self,
        frames: &Frames,
        path: &Path,
        aug: Option<AugmentDraw>,
    ) -> Result<Tensor> {
        let idx = if self.cfg.temporal_jitter {
            (0..frames.t).collect::<Vec<_>>()
        } else {
            self.input.indices(frames.t)
        };
        let images = self.preprocess(frames, &idx, aug)?;
        let tokens = match &self.prefix {
            Some(f) => {
                let (chunk, split) = (
                    self.model.config.max_batch_frames.max(1),
                    self.model.frozen_frame_layers,
                );
                let parts = (0..idx.len())
                    .step_by(chunk)
                    .map(|s| {
                        let n = chunk.min(idx.len() - s);
                        f.forward_until(&images.narrow(0, s, n)?, split)
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Tensor::cat(&parts, 0)?
            }
            None => self.model.frame_tokens(&images)?.detach(),
        };
        self.encoded
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        token_cache::store(path, &tokens)?;
        Ok(tokens)
    }

    /// The cache file of a video's clean tokens (`copy` 0) or of augmented copy `copy`, with
    /// that copy's augmentation draw.
    pub(super) fn cache_entry(
        &self,
        v: &Video,
        dir: &Path,
        copy: usize,
    ) -> (PathBuf, Option<AugmentDraw>) {
        if copy == 0 {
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
        }
    }

    pub(super) fn preprocess(
        &self,
        f: &Frames,
        idx: &[usize],
        aug: Option<AugmentDraw>,
    ) -> Result<Tensor> {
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

    /// Frame tokens [T, P, D] of the sampled frames of a video, from the disk cache: the clean
    /// tokens or (training, with `cached_augmentations`) one augmented copy drawn at random;
    /// with trained frame blocks, the cached hidden states through those blocks.
    pub(super) fn video_tokens<R: Rng>(
        &self,
        v: &Video,
        mut rng: Option<&mut R>,
    ) -> Result<Tensor> {
        let t = self.model.config.frames;
        let copy = match (&mut rng, self.cfg.cached_augmentations) {
            (Some(r), a) if a > 0 => r.random_range(0..=a),
            _ => 0,
        };
        let mut x = self.cached_tokens(v, &self.cache_dir, copy)?;
        if self.cfg.temporal_jitter {
            let n = x.dim(0)?;
            let idx = match rng {
                Some(r) => segment_random_indices(n, t, r),
                None => self.input.indices(n),
            };
            let idx: Vec<u32> = idx.into_iter().map(|i| i as u32).collect();
            x = x.index_select(&Tensor::new(idx.as_slice(), &self.device)?, 0)?;
        }
        match &self.prefix {
            Some(_) => Ok(self.model.frame_tokens_from_hidden(&x)?),
            None => Ok(x),
        }
    }

    pub(super) fn video_features(&self, tokens: &[Tensor]) -> Result<Tensor> {
        Ok(self.model.video_features(&Tensor::cat(tokens, 0)?)?)
    }

    pub(super) fn text_features(&self, task: &str) -> Result<Tensor> {
        let pooled = self
            .pooled_text
            .get(task)
            .ok_or_else(|| Error::InvalidInput(format!("no text feature for {task:?}")))?;
        Ok(l2_normalize(&candle_nn::Module::forward(
            &self.model.adapter.text_proj,
            pooled,
        )?)?)
    }

    pub(super) fn failure_features(&self, task: &str) -> Result<Option<Tensor>> {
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
    pub(super) fn recluster(&mut self, epoch: usize) -> Result<()> {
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

    pub(super) fn cluster_of(&self, v: &Video) -> u32 {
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

    pub(super) fn steps_per_epoch(&self) -> usize {
        let succ = self.videos.iter().filter(|v| !v.human && v.success).count();
        self.cfg
            .steps_per_epoch
            .unwrap_or_else(|| succ.div_ceil(self.cfg.batch_success.max(1)))
            .max(1)
    }

    pub(super) fn sample(pool: &[&Video], n: usize, rng: &mut impl Rng) -> Vec<Video> {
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

    /// The weighted loss of one sampled batch, its parts (cdc, vlc, fvlc, bce, rank) and its
    /// size in videos.
    pub(super) fn batch_loss(
        &self,
        rng: &mut rand::rngs::StdRng,
    ) -> Result<(Tensor, [Tensor; 5], usize)> {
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
        // Each task's text and failure-prompt features once per step, for both paths.
        let mut features = TaskFeatures::default();
        let (rank, n_ranked) = if w.rank != 0.0 {
            self.ranking_loss_with(&tau, rng, &mut features)?
        } else {
            (zero.clone(), 0)
        };
        if tokens.is_empty() {
            // Only candidate sets (every episode serves the ranking loss).
            let total_loss = (&rank * w.rank)?;
            return Ok((
                total_loss,
                [zero.clone(), zero.clone(), zero.clone(), zero, rank],
                n_ranked,
            ));
        }
        let all_v = self.video_features(&tokens)?;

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
            let (text, failures) = features.of(self, t)?;
            text_feats.insert(t.clone(), text);
            if let Some(f) = failures {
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
        let total_loss = (((((&cdc * w.cdc)? + (&vlc * w.vlc)?)? + (&fvlc * w.fvlc)?)?
            + (&bce * w.bce)?)?
            + (&rank * w.rank)?)?;
        Ok((
            total_loss,
            [cdc, vlc, fvlc, bce, rank],
            tokens.len() + n_ranked,
        ))
    }

    /// The ranking loss over `ranking_sets_per_batch` candidate sets drawn at random (each with
    /// all its episodes; the same cached augmented copies as every video), averaged over the
    /// sets, and the number of videos it saw.
    #[cfg(test)]
    pub(super) fn ranking_loss(
        &self,
        tau: &Tensor,
        rng: &mut rand::rngs::StdRng,
    ) -> Result<(Tensor, usize)> {
        self.ranking_loss_with(tau, rng, &mut TaskFeatures::default())
    }

    /// [`Run::ranking_loss`] with the step's task features (computed once per task).
    fn ranking_loss_with(
        &self,
        tau: &Tensor,
        rng: &mut rand::rngs::StdRng,
        features: &mut TaskFeatures,
    ) -> Result<(Tensor, usize)> {
        let picked: Vec<&CandidateSet> = self
            .sets
            .choose_multiple(rng, self.cfg.ranking_sets_per_batch.max(1))
            .collect();
        let mut tokens = Vec::new();
        for set in &picked {
            for v in set.successes.iter().chain(&set.failures) {
                tokens.push(self.video_tokens(v, Some(&mut *rng))?);
            }
        }
        if tokens.is_empty() {
            return Ok((Tensor::zeros((), DType::F32, &self.device)?, 0));
        }
        let feats = self.video_features(&tokens)?;
        let mut losses = Vec::with_capacity(picked.len());
        let mut at = 0;
        for set in &picked {
            let (ns, nf) = (set.successes.len(), set.failures.len());
            let (text, prompts) = features.of(self, &set.task)?;
            losses.push(set_ranking_loss(
                &feats.narrow(0, at, ns)?,
                &feats.narrow(0, at + ns, nf)?,
                &text,
                prompts.as_ref(),
                tau,
                self.cfg.ranking_scores,
            )?);
            at += ns + nf;
        }
        Ok((Tensor::stack(&losses, 0)?.mean_all()?, tokens.len()))
    }
}

/// The text features and failure-prompt features (None: the task has no pool) of the tasks one
/// step needs, each computed once: the contrastive losses and the ranking loss share them.
#[derive(Default)]
pub(super) struct TaskFeatures {
    of: HashMap<String, (Tensor, Option<Tensor>)>,
}

impl TaskFeatures {
    fn of(&mut self, run: &Run, task: &str) -> Result<(Tensor, Option<Tensor>)> {
        if let Some(f) = self.of.get(task) {
            return Ok(f.clone());
        }
        let f = (run.text_features(task)?, run.failure_features(task)?);
        self.of.insert(task.to_string(), f.clone());
        Ok(f)
    }
}
