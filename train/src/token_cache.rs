//! The on-disk cache of frozen frame-encoder tokens shared by the trainer and the evaluator:
//! one safetensors file (key `tokens`) per video, named after the video's key.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;

use adapt2reward::error::Result;
use adapt2reward::weights::{load_tensors, save_tensors};

/// The one naming scheme of cache directories, shared by the trainer and the evaluator:
/// `frame-tokens-<frame encoder sha256, 12 hex>-<W>x<H>`, then `-<rule tag><T>` when the cache
/// holds only the T frames a sampling rule picks (e.g. `-mid4`), nothing when it holds every
/// frame of each video.
pub fn dir(
    root: &Path,
    frame_encoder_sha256: &str,
    width: usize,
    height: usize,
    sampled: Option<(adapt2reward::sampling::SamplingRule, usize)>,
) -> PathBuf {
    let sha = &frame_encoder_sha256[..frame_encoder_sha256.len().min(12)];
    let frames = match sampled {
        Some((rule, t)) => format!("-{}{t}", rule.tag()),
        None => String::new(),
    };
    root.join(format!("frame-tokens-{sha}-{width}x{height}{frames}"))
}

/// The cache key of a robot episode (the trainer's and the evaluator's, so that evaluating a
/// trained model reuses the tokens its training cached).
pub fn episode_key(id: &str) -> String {
    format!("robot/{id}")
}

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
