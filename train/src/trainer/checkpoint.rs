//! Checkpoints at epoch ends, resuming from the latest, and writing the trained model
//! directory the server loads.
use super::*;

impl Run {
    pub(super) fn checkpoint_dir(&self, epoch: usize) -> PathBuf {
        self.cfg
            .out
            .join("checkpoints")
            .join(format!("epoch-{epoch:03}"))
    }

    pub(super) fn save_checkpoint(&self, epoch: usize) -> Result<()> {
        let dir = self.checkpoint_dir(epoch);
        let tmp = dir.with_extension("part");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        self.adapter_vars.save(tmp.join("adapter.safetensors"))?;
        if let Some(vm) = &self.frame_vars {
            vm.save(tmp.join("frame_encoder.safetensors"))?;
        }
        save_tensors(&self.opt.state()?, &tmp.join("optimizer.safetensors"))?;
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
    pub(super) fn resume(&mut self) -> Result<usize> {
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
        )?;
        self.clusters = state.clusters;
        self.failure_keys = state.failure_keys;
        Ok(state.epoch + 1)
    }

    pub(super) fn write_model(&self) -> Result<Manifest> {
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
