//! Training Adapt2Reward: the paper's losses, failure-prompt clustering, the trainer.
pub mod augment;
pub mod clustering;
pub mod eval;
pub mod losses;
pub mod optim;
pub mod token_cache;
pub mod trainer;
