//! Datasets: robot episodes (index + compact lossless frames), human videos in the
//! Something-Something-v2 layout, and splits by task and scene variant.
pub mod episodes;
pub mod splits;
pub mod ssv2;
