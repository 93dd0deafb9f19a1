//! Scoring several requests in one frame-encoder pass: the preprocessed frames of every live
//! request (any instructions) are pooled, identical frames are encoded once, and the frame
//! tokens are split back per request for its temporal encoder and reward.
use std::collections::HashMap;
use std::hash::{Hash, Hasher};

use candle_core::Tensor;

use super::reward_model::{scores_from_features, RewardModel, TrajectoryScore};

/// Token rows (trajectory-views × T frames × token positions) the temporal encoder and video
/// projection take at once in [`RewardModel::score_batch`]: the default model's 300 × 2-view
/// request runs in blocks of 40 trajectory-views instead of all 600 at once, and 16 requests
/// of one rollout each in one block instead of 16.
pub const TEMPORAL_BLOCK_ROWS: usize = 8192;

/// One request of a batch: N trajectories of T preprocessed frames at the model's V test-time
/// views ([N·T·V, 3, H, W] values, laid out as `crate::input` fills them).
pub struct BatchRequest<'a> {
    pub instruction: &'a str,
    pub images: &'a [f32],
}

/// What a batch did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BatchStats {
    /// Requests scored (cancelled ones excluded).
    pub requests: usize,
    /// Frames of those requests.
    pub frames: usize,
    /// Distinct frames among them: the frames the encoder ran on.
    pub unique_frames: usize,
}

/// Per request: its scores, or why it has none (`None`: cancelled before it was scored).
pub type BatchResults = Vec<Option<crate::Result<Vec<TrajectoryScore>>>>;

fn frame_hash(frame: &[f32]) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for v in frame {
        v.to_bits().hash(&mut h);
    }
    h.finish()
}

/// For each frame of `frames` (each `len` values), the index of its first bit-identical copy
/// among the distinct frames, and the distinct frames' positions.
pub fn dedup_frames(frames: &[&[f32]]) -> (Vec<usize>, Vec<usize>) {
    use rayon::prelude::*;
    let hashes: Vec<u64> = frames.par_iter().map(|f| frame_hash(f)).collect();
    let mut by_hash: HashMap<u64, Vec<usize>> = HashMap::new();
    let mut unique: Vec<usize> = Vec::new();
    let mut index = Vec::with_capacity(frames.len());
    for (i, (f, h)) in frames.iter().zip(&hashes).enumerate() {
        let slots = by_hash.entry(*h).or_default();
        let same = |u: usize| {
            let g: &[f32] = frames[unique[u]];
            g.len() == f.len()
                && g.iter()
                    .zip(f.iter())
                    .all(|(a, b)| a.to_bits() == b.to_bits())
        };
        let found = slots.iter().copied().find(|&u| same(u));
        match found {
            Some(u) => index.push(u),
            None => {
                slots.push(unique.len());
                index.push(unique.len());
                unique.push(i);
            }
        }
    }
    (index, unique)
}

impl RewardModel {
    /// Scores `requests` with one frame-encoder pass over their distinct frames. With V > 1
    /// test-time views, each trajectory is scored at each view and its scores are the means
    /// over the views ([`TrajectoryScore::mean`]).
    /// `cancelled(i)` says request i's caller went away: it is left out before the pass, and
    /// the pass stops between chunks once every request is cancelled.
    pub fn score_batch(
        &mut self,
        requests: &[BatchRequest<'_>],
        cancelled: &dyn Fn(usize) -> bool,
    ) -> crate::Result<(BatchResults, BatchStats)> {
        let c = &self.config;
        let (t, v, per) = (c.frames, c.views.len(), 3 * c.image_height * c.image_width);
        let (h, w) = (c.image_height, c.image_width);
        let mut results: BatchResults = (0..requests.len()).map(|_| None).collect();
        let mut live = Vec::new();
        let mut frames: Vec<&[f32]> = Vec::new();
        for (i, r) in requests.iter().enumerate() {
            if cancelled(i) {
                continue;
            }
            if r.images.is_empty() || r.images.len() % (t * v * per) != 0 {
                results[i] = Some(Err(crate::Error::InvalidInput(format!(
                    "{} values are not whole trajectories of {t} frames x {v} views of 3x{h}x{w}",
                    r.images.len()
                ))));
                continue;
            }
            // The request lays its frames out trajectory-, frame-, then view-major (each
            // picked frame's views side by side, `crate::input`); the encoder's input per
            // (trajectory, view) is that view's T frames, so they are listed in that order.
            let laid: Vec<&[f32]> = r.images.chunks_exact(per).collect();
            live.push((i, frames.len(), laid.len()));
            for j in 0..laid.len() / (t * v) {
                for k in 0..v {
                    frames.extend((0..t).map(|f| laid[(j * t + f) * v + k]));
                }
            }
        }
        let (index, unique) = dedup_frames(&frames);
        let stats = BatchStats {
            requests: live.len(),
            frames: frames.len(),
            unique_frames: unique.len(),
        };
        if live.is_empty() {
            return Ok((results, stats));
        }
        let device = self.device().clone();
        let distinct: Vec<&[f32]> = unique.iter().map(|&u| frames[u]).collect();
        let all_cancelled = || live.iter().all(|&(i, _, _)| cancelled(i));
        let tokens = self.frame_tokens_of(&distinct, &all_cancelled)?;
        drop(distinct);
        if all_cancelled() {
            return Ok((results, stats));
        }
        let tau = self.temperature()?;
        let rule = self.config.reward;
        // The temporal encoder and video projection run on blocks of trajectory-views taken
        // across the requests (many small requests make one block: the projection's large
        // weight is read once per block, not once per request), so what they allocate is
        // bounded by a block whatever the batch's size. `index` lists the live requests'
        // frames in order, T per trajectory-view.
        let group_rows = t * tokens.dim(1)?;
        let block = (TEMPORAL_BLOCK_ROWS / group_rows).max(1);
        let mut videos = Vec::with_capacity(index.len().div_ceil(block * t));
        for part in index.chunks(block * t) {
            let idx: Vec<u32> = part.iter().map(|&s| s as u32).collect();
            let idx = Tensor::from_vec(idx, part.len(), &device)?;
            videos.push(self.video_features(&tokens.index_select(&idx, 0)?)?);
        }
        let video = Tensor::cat(&videos, 0)?;
        for &(i, first, n) in &live {
            if cancelled(i) {
                continue;
            }
            let scored = (|| -> crate::Result<Vec<TrajectoryScore>> {
                let feats = self.instruction_features(requests[i].instruction)?;
                let own = video.narrow(0, first / t, n / t)?;
                let per_view = scores_from_features(&own, &feats, tau, rule)?;
                Ok(per_view.chunks(v).map(TrajectoryScore::mean).collect())
            })();
            results[i] = Some(scored);
        }
        Ok((results, stats))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_frames_map_to_one() {
        let a = vec![1.0f32, 2.0, 3.0];
        let b = vec![1.0f32, 2.0, 4.0];
        let z = vec![0.0f32, 0.0, 0.0];
        let nz = vec![-0.0f32, 0.0, 0.0];
        let frames: Vec<&[f32]> = vec![&a, &b, &a, &z, &nz, &b];
        let (index, unique) = dedup_frames(&frames);
        assert_eq!(unique, vec![0, 1, 3, 4]);
        assert_eq!(index, vec![0, 1, 0, 2, 3, 1]);
    }
}
