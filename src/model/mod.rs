//! The model: frame encoder (DINOv2), text encoder (BERT/MiniLM) with failure prompts,
//! temporal encoder, heads, and the reward they give.
pub mod attention;
pub mod attention_amx;
pub mod attention_bf16;
pub mod batch;
pub mod frame_encoder;
pub mod kernels;
pub mod layers;
pub mod onednn;
pub mod parallel;
pub mod reward_model;
pub mod temporal;
pub mod text_cache;
pub mod text_encoder;

pub use reward_model::{Adapter, InstructionFeatures, RewardModel, TrajectoryScore};
