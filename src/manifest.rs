//! Model directories: `model.json` (config, each weights file with its sha256, the adapter,
//! the failure-prompt tasks) beside safetensors files. Loading verifies hashes, keys and shapes,
//! and a mismatch stops with an error naming the file and the key.
use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::model::frame_encoder::FrameEncoder;
use crate::model::text_encoder::{TextEncoder, TextTokenizer, IGNORED_KEYS};
use crate::model::{Adapter, RewardModel};
use crate::weights::{verify_sha256, CheckedWeights};

/// Manifest format tag.
pub const FORMAT: &str = "adapt2reward-model/1";
/// Manifest file name inside a model directory.
pub const MANIFEST: &str = "model.json";

/// One file the model needs, pinned by hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileRef {
    /// File name: looked up in the model directory, then in the backbone directories.
    pub file: String,
    pub sha256: String,
}

impl FileRef {
    /// A reference to `path` by its file name and sha256.
    pub fn of(path: &Path) -> Result<Self> {
        Ok(Self {
            file: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            sha256: crate::weights::sha256_file(path)?,
        })
    }
}

/// The files of a model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelFiles {
    pub frame_encoder: FileRef,
    pub text_encoder: FileRef,
    pub tokenizer: FileRef,
    pub adapter: FileRef,
}

/// `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub model_id: String,
    /// False while the adapter is the seeded initialisation.
    pub adapter_trained: bool,
    pub config: ModelConfig,
    pub files: ModelFiles,
    /// Task instructions with a failure-prompt pool; pool i is `failure_prompts.i`.
    pub failure_prompt_tasks: Vec<String>,
    /// Free-form provenance (seed, training run, …).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

impl Manifest {
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        Self::parse(&text, path)
    }

    /// Parses and checks a manifest's text; `path` names it in errors.
    pub fn parse(text: &str, path: PathBuf) -> Result<Self> {
        let m: Manifest = serde_json::from_str(text).map_err(|e| Error::Json {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if m.format != FORMAT {
            return Err(Error::Manifest {
                path,
                message: format!("format {:?}, expected {FORMAT:?}", m.format),
            });
        }
        m.config.validate().map_err(|message| Error::Manifest {
            path: path.clone(),
            message,
        })?;
        Ok(m)
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let path = dir.join(MANIFEST);
        let text = serde_json::to_string_pretty(self).map_err(|e| Error::Json {
            path: path.clone(),
            message: e.to_string(),
        })?;
        std::fs::write(&path, text + "\n").map_err(|e| Error::io(&path, e))
    }

    /// sha256 over the canonical manifest JSON (which holds every file's sha256).
    pub fn content_hash(&self) -> String {
        let canonical = serde_json::to_vec(self).unwrap_or_default();
        hex::encode(Sha256::digest(&canonical))
    }
}

/// Finds `file` in the model directory, then in `search` directories.
pub fn resolve(model_dir: &Path, search: &[PathBuf], f: &FileRef) -> Result<PathBuf> {
    let candidates: Vec<PathBuf> = std::iter::once(model_dir.to_path_buf())
        .chain(search.iter().cloned())
        .map(|d| d.join(&f.file))
        .collect();
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| Error::Manifest {
            path: model_dir.join(MANIFEST),
            message: format!(
                "file {:?} (sha256 {}) not found; looked in {}",
                f.file,
                f.sha256,
                candidates
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })
}

/// Finds `f` (see [`resolve`]) and checks its sha256.
pub fn checked_path(model_dir: &Path, search: &[PathBuf], f: &FileRef) -> Result<PathBuf> {
    let p = resolve(model_dir, search, f)?;
    verify_sha256(&p, &f.sha256)?;
    Ok(p)
}

/// A model directory's backbone files, found and hash-checked.
#[derive(Debug, Clone)]
pub struct BackbonePaths {
    pub frame_encoder: PathBuf,
    pub text_encoder: PathBuf,
    pub tokenizer: PathBuf,
}

impl BackbonePaths {
    /// The backbone files of `files` for the model in `dir`, looked up as [`resolve`] does.
    pub fn find(dir: &Path, search: &[PathBuf], files: &ModelFiles) -> Result<Self> {
        Ok(BackbonePaths {
            frame_encoder: checked_path(dir, search, &files.frame_encoder)?,
            text_encoder: checked_path(dir, search, &files.text_encoder)?,
            tokenizer: checked_path(dir, search, &files.tokenizer)?,
        })
    }

    /// The frame encoder (DINOv2), every key and shape checked.
    pub fn load_frame_encoder(&self, cfg: &ModelConfig, device: &Device) -> Result<FrameEncoder> {
        CheckedWeights::open(&self.frame_encoder)?.load(device, &[], |vb| {
            FrameEncoder::load(&cfg.frame_encoder, cfg.image_height, cfg.image_width, vb)
        })
    }

    /// The text encoder (MiniLM) and its tokenizer.
    pub fn load_text(
        &self,
        cfg: &ModelConfig,
        device: &Device,
    ) -> Result<(TextEncoder, TextTokenizer)> {
        let encoder =
            CheckedWeights::open(&self.text_encoder)?.load(device, IGNORED_KEYS, |vb| {
                TextEncoder::load(&cfg.text_encoder, vb)
            })?;
        let tokenizer = TextTokenizer::from_file(&self.tokenizer, cfg.max_text_tokens)?;
        Ok((encoder, tokenizer))
    }
}

/// A model loaded from its directory.
pub struct LoadedModel {
    pub manifest: Manifest,
    pub content_hash: String,
    pub model: RewardModel,
}

/// Loads and checks a model directory. `search` lists backbone directories for files that are
/// not in the model directory itself. The trainer builds its models from the same
/// [`BackbonePaths`].
pub fn load_model(dir: &Path, search: &[PathBuf], device: &Device) -> Result<LoadedModel> {
    let manifest = Manifest::read(dir)?;
    let cfg = manifest.config.clone();
    let backbones = BackbonePaths::find(dir, search, &manifest.files)?;
    let adapter_path = checked_path(dir, search, &manifest.files.adapter)?;
    let frame_encoder = backbones.load_frame_encoder(&cfg, device)?;
    let (text_encoder, tokenizer) = backbones.load_text(&cfg, device)?;
    let n_tasks = manifest.failure_prompt_tasks.len();
    let adapter = CheckedWeights::open(&adapter_path)?
        .load(device, &[], |vb| Adapter::load(&cfg, n_tasks, vb))?;
    let model = RewardModel::new(
        cfg,
        frame_encoder,
        text_encoder,
        tokenizer,
        adapter,
        manifest.failure_prompt_tasks.clone(),
        device.clone(),
    );
    Ok(LoadedModel {
        content_hash: manifest.content_hash(),
        manifest,
        model,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_parsed_manifest_writes_back_to_the_same_content() {
        // Found by `scripts/fuzz.sh` (target `manifest`): its "layer_norm_eps": 1e-24 parsed to
        // 1.0000000000000001e-24 (serde_json's default float parsing is not correctly
        // rounded), so writing the manifest back changed its content hash. Fixed by serde_json's
        // `float_roundtrip` feature.
        let text = include_str!("../tests/fixtures/fuzz/manifest-round-trip.json");
        let m = Manifest::parse(text, PathBuf::from("model.json")).expect("parses");
        let again = serde_json::to_string(&m).expect("serialises");
        let m2 = Manifest::parse(&again, PathBuf::from("model.json")).expect("round trip");
        assert_eq!(m, m2);
        assert_eq!(m.content_hash(), m2.content_hash());
        assert_eq!(m.config.text_encoder.layer_norm_eps, 1e-24);
    }
}
