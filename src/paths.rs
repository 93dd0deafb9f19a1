//! Where adapt2reward keeps its files: `$A2R_HOME`, else `$XDG_CACHE_HOME/adapt2reward`,
//! else `~/.cache/adapt2reward`. Backbones go in `backbones/`, models in `models/`.
use std::path::PathBuf;

/// The adapt2reward home directory.
pub fn home() -> PathBuf {
    if let Some(h) = std::env::var_os("A2R_HOME").filter(|v| !v.is_empty()) {
        return PathBuf::from(h);
    }
    if let Some(x) = std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()) {
        return PathBuf::from(x).join("adapt2reward");
    }
    let home = std::env::var_os("HOME").unwrap_or_else(|| ".".into());
    PathBuf::from(home).join(".cache").join("adapt2reward")
}

/// Directory of converted backbones.
pub fn backbones_dir() -> PathBuf {
    home().join("backbones")
}

/// The default model directory (real backbones + seeded adapter until one is trained).
pub fn default_model_dir() -> PathBuf {
    home().join("models").join("default")
}
