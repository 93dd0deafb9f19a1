//! The on-disk cache of frozen frame-encoder tokens shared by the trainer and the evaluator:
//! one safetensors file (key `tokens`) per video, named after the video's key.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;

use crate::error::Result;
use crate::weights::{load_tensors, save_tensors};

/// The cache file of `key` in `dir`; `suffix` (e.g. `.aug1-…`) tells variants of one video apart.
pub fn file(dir: &Path, key: &str, suffix: &str) -> PathBuf {
    dir.join(format!("{}{suffix}.safetensors", key.replace('/', "__")))
}

/// The cached tokens [frames, positions, D], if the file exists, reads and holds `positions`
/// tokens per frame (an unreadable file, or one pooled for another temporal encoder, counts as
/// absent).
pub fn load(path: &Path, positions: usize) -> Option<Tensor> {
    if !path.is_file() {
        return None;
    }
    let t = load_tensors(path).ok()?.remove("tokens")?;
    (t.dims3().ok()?.1 == positions).then_some(t)
}

/// Writes `tokens` atomically (the directory is created as needed).
pub fn store(path: &Path, tokens: &Tensor) -> Result<()> {
    save_tensors(
        &HashMap::from([("tokens".to_string(), tokens.clone())]),
        path,
    )
}
