//! Error type of the engine library.
use std::path::PathBuf;

/// Errors of the engine: model loading, preprocessing and inference.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {message}")]
    Json { path: PathBuf, message: String },
    #[error("weights file {path}: sha256 mismatch: expected {expected}, found {found}")]
    HashMismatch {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("weights file {path}: missing key `{key}`")]
    MissingKey { path: PathBuf, key: String },
    #[error("weights file {path}: unexpected key `{key}` (not used by the model)")]
    UnexpectedKey { path: PathBuf, key: String },
    #[error("weights file {path}: key `{key}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        path: PathBuf,
        key: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("weights file {path}: key `{key}` has dtype {found}, expected F32")]
    DtypeMismatch {
        path: PathBuf,
        key: String,
        found: String,
    },
    #[error("weights file {path}: cannot read safetensors: {message}")]
    Safetensors { path: PathBuf, message: String },
    #[error("manifest {path}: {message}")]
    Manifest { path: PathBuf, message: String },
    #[error("tokenizer {path}: {message}")]
    Tokenizer { path: PathBuf, message: String },
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("backbone download: {0}")]
    Fetch(String),
    #[error("onnx conversion: {0}")]
    Onnx(String),
    #[error("tensor computation: {0}")]
    Candle(#[from] candle_core::Error),
}

impl Error {
    /// The message without the "invalid input: " prefix of [`Error::InvalidInput`], for
    /// messages that add their own context (which trajectory, which frame).
    pub fn reason(&self) -> String {
        match self {
            Error::InvalidInput(m) => m.clone(),
            other => other.to_string(),
        }
    }

    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

/// Result alias of the engine.
pub type Result<T> = std::result::Result<T, Error>;
