//! adapt2reward training: datasets (robot episodes, SSv2-layout human videos, splits), the
//! paper's losses, failure-prompt clustering, the trainer with its frame-token cache, the
//! offline evaluator, and the PNG charts they write. The server does not link this crate: it
//! serves with the engine (`adapt2reward`) alone.
pub mod augment;
pub mod clustering;
pub mod data;
pub mod eval;
pub mod losses;
pub mod optim;
pub mod plot;
pub mod token_cache;
pub mod trainer;
