//! Weight-space averaging of trained adapters (model soups, Wortsman et al. 2022; WiSE-FT,
//! Wortsman et al. 2022): the adapter of a fine-tuned model and of the model it was fine-tuned
//! from, mixed key by key with given weights, written as a new model directory. Only models of
//! one lineage average meaningfully; what can be checked is checked: the same configuration,
//! backbones and failure-prompt tasks, and each adapter passes the server's checked load.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde_json::json;

use crate::error::{Error, Result};
use crate::manifest::{checked_path, FileRef, Manifest, MANIFEST};
use crate::model::Adapter;
use crate::weights::{load_tensors, save_tensors, CheckedWeights};

/// One model of an average and its weight (weights are normalised to sum to 1).
#[derive(Debug, Clone)]
pub struct Ingredient {
    pub model_dir: PathBuf,
    pub weight: f64,
}

fn mismatch(dir: &Path, message: String) -> Error {
    Error::Manifest {
        path: dir.join(MANIFEST),
        message,
    }
}

/// Averages the adapters of `ingredients` into `out` (a model directory: `model.json` and
/// `adapter.safetensors`; the backbones are found as the first model's are, by file name and
/// hash). Returns the written manifest.
pub fn average_models(
    ingredients: &[Ingredient],
    search: &[PathBuf],
    out: &Path,
    model_id: &str,
) -> Result<Manifest> {
    let first = ingredients
        .first()
        .ok_or_else(|| Error::InvalidInput("no models to average".into()))?;
    let total: f64 = ingredients.iter().map(|i| i.weight).sum();
    if let Some(bad) = ingredients
        .iter()
        .find(|i| !i.weight.is_finite() || i.weight < 0.0)
    {
        return Err(Error::InvalidInput(format!(
            "weight {} of {}: weights must be finite and not negative",
            bad.weight,
            bad.model_dir.display()
        )));
    }
    if total <= 0.0 {
        return Err(Error::InvalidInput("the weights sum to 0".into()));
    }
    let base = Manifest::read(&first.model_dir)?;
    let mut sum: HashMap<String, Tensor> = HashMap::new();
    let mut sources = Vec::new();
    for ing in ingredients {
        let m = Manifest::read(&ing.model_dir)?;
        let dir = &ing.model_dir;
        if m.config != base.config {
            return Err(mismatch(
                dir,
                format!(
                    "its configuration differs from {}'s",
                    first.model_dir.display()
                ),
            ));
        }
        if m.failure_prompt_tasks != base.failure_prompt_tasks {
            return Err(mismatch(
                dir,
                format!(
                    "its failure-prompt tasks {:?} differ from {}'s {:?}",
                    m.failure_prompt_tasks,
                    first.model_dir.display(),
                    base.failure_prompt_tasks
                ),
            ));
        }
        let same_backbones = m.files.frame_encoder == base.files.frame_encoder
            && m.files.text_encoder == base.files.text_encoder
            && m.files.tokenizer == base.files.tokenizer;
        if !same_backbones {
            return Err(mismatch(
                dir,
                format!("its backbones differ from {}'s", first.model_dir.display()),
            ));
        }
        let path = checked_path(dir, search, &m.files.adapter)?;
        // The check the server makes at load: every key the configuration asks for, with its
        // shape and dtype, and no other (errors name the file and the key). All ingredients
        // share the configuration, so their adapters then share keys and shapes.
        CheckedWeights::open(&path)?.load(&Device::Cpu, &[], |vb| {
            Adapter::load(&base.config, base.failure_prompt_tasks.len(), vb)
        })?;
        let w = ing.weight / total;
        for (key, t) in load_tensors(&path)? {
            let scaled = t.affine(w, 0.0)?;
            let summed = match sum.remove(&key) {
                Some(acc) => (acc + scaled)?,
                None => scaled,
            };
            sum.insert(key, summed);
        }
        sources.push(json!({
            "model_dir": dir.display().to_string(),
            "model_id": m.model_id,
            "adapter_sha256": m.files.adapter.sha256,
            "weight": w,
        }));
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let adapter = out.join("adapter.safetensors");
    save_tensors(&sum, &adapter)?;
    let mut manifest = base;
    manifest.model_id = model_id.to_string();
    manifest.adapter_trained = true;
    manifest.files.adapter = FileRef::of(&adapter)?;
    manifest.provenance = json!({ "weight_average": sources });
    manifest.write(out)?;
    Ok(manifest)
}
