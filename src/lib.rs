//! adapt2reward engine: the Adapt2Reward video-language reward model (frame encoder, temporal
//! encoder, text encoder with failure prompts, heads), frame preprocessing, reward computation,
//! model directories and backbone conversion. No transport code lives here, and no training:
//! datasets, the trainer and the evaluator are the `adapt2reward-train` crate (`train/`), the
//! `a2r` command line the `a2r-cli` crate (`cli/`).
pub mod backbones;
pub mod config;
pub mod error;
pub mod init;
pub mod input;
pub mod instruction;
pub mod manifest;
pub mod model;
pub mod paths;
pub mod preprocess;
pub mod reward_rule;
pub mod sampling;
pub mod views;
pub mod weight_average;
pub mod weights;

pub use config::ModelConfig;
pub use error::{Error, Result};
pub use manifest::{load_model, LoadedModel, Manifest};
pub use model::{RewardModel, TrajectoryScore};
