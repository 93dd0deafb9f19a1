//! The one path from a trajectory's frames to the model's input, shared by the server, the
//! trainer and the evaluator: the model's sampling rule picks T frame indices out of n, each
//! picked frame is preprocessed (decoded, resized, normalised; optionally augmented) into its
//! slot of a `[N·T, 3, H, W]` buffer, and the buffer becomes the frame encoder's tensor. A
//! model with several test-time views (`crate::views`) gets V slots per picked frame, the
//! frame's views in order: `[N·T·V, 3, H, W]`, trajectory-major, then frame, then view.
//! Errors name the trajectory frame they are about, so callers can report it.
use candle_core::{Device, Tensor};

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::preprocess::{FrameRef, Preprocessor};
use crate::sampling::{sample_indices, SamplingRule};
use crate::views::Views;

/// A frame that could not become model input: `frame` is its index in the trajectory.
#[derive(Debug, thiserror::Error)]
#[error("frame {frame}: {source}")]
pub struct FrameError {
    pub frame: usize,
    #[source]
    pub source: Error,
}

impl FrameError {
    /// The cause without the engine's "invalid input: " prefix, for messages that add context.
    pub fn reason(&self) -> String {
        self.source.reason()
    }
}

/// Builds the frame encoder's input for one model (its T, sampling rule, image size and
/// test-time views).
#[derive(Debug, Clone, Copy)]
pub struct InputBuilder {
    pre: Preprocessor,
    rule: SamplingRule,
    frames: usize,
    views: Views,
}

impl InputBuilder {
    /// The builder of `cfg`'s model, with its test-time views (the server's and evaluator's).
    pub fn new(cfg: &ModelConfig) -> Self {
        Self::single_view(cfg).with_views(cfg.views)
    }

    /// The builder of `cfg`'s model on the whole frame alone (the trainer's).
    pub fn single_view(cfg: &ModelConfig) -> Self {
        Self::with(
            Preprocessor::new(cfg.image_width, cfg.image_height),
            cfg.sampling,
            cfg.frames,
        )
    }

    /// A builder for T = `frames` frames picked by `rule`, preprocessed by `pre`, whole.
    pub fn with(pre: Preprocessor, rule: SamplingRule, frames: usize) -> Self {
        Self {
            pre,
            rule,
            frames,
            views: Views::WHOLE,
        }
    }

    /// This builder at `views` instead.
    pub fn with_views(self, views: Views) -> Self {
        Self { views, ..self }
    }

    /// The test-time views each picked frame is preprocessed at.
    pub fn views(&self) -> &Views {
        &self.views
    }

    /// Preprocessed frames per trajectory: T · V.
    pub fn slots(&self) -> usize {
        self.frames * self.views.len()
    }

    pub fn preprocessor(&self) -> &Preprocessor {
        &self.pre
    }

    /// The model's frames per trajectory (T).
    pub fn frames(&self) -> usize {
        self.frames
    }

    pub fn rule(&self) -> SamplingRule {
        self.rule
    }

    /// Values of one preprocessed frame (3 · H · W).
    pub fn frame_len(&self) -> usize {
        self.pre.frame_len()
    }

    /// Values of one trajectory's input (T · V · 3 · H · W).
    pub fn trajectory_len(&self) -> usize {
        self.slots() * self.pre.frame_len()
    }

    /// The indices of the frames the model looks at in a trajectory of `n` frames.
    pub fn indices(&self, n: usize) -> Vec<usize> {
        sample_indices(self.rule, n, self.frames)
    }

    /// Preprocesses frames `idx` of a trajectory into `out` (`idx.len()` · V frame slots: each
    /// frame's views in order), reading frame i with `frame(i)`.
    pub fn fill<'a>(
        &self,
        idx: &[usize],
        mut frame: impl FnMut(usize) -> Result<FrameRef<'a>>,
        out: &mut [f32],
    ) -> std::result::Result<(), FrameError> {
        let per = self.pre.frame_len() * self.views.len();
        self.fill_slots(idx, out, per, |i, slots| {
            self.pre.frame_views_into(frame(i)?, &self.views, slots)
        })
    }

    /// Writes frames `idx` into `out` with `write(i, slot)` (e.g. an augmentation), one slot per
    /// frame whatever the views, checking the layout and naming the frame an error is about.
    pub fn fill_with(
        &self,
        idx: &[usize],
        out: &mut [f32],
        write: impl FnMut(usize, &mut [f32]) -> Result<()>,
    ) -> std::result::Result<(), FrameError> {
        self.fill_slots(idx, out, self.pre.frame_len(), write)
    }

    fn fill_slots(
        &self,
        idx: &[usize],
        out: &mut [f32],
        per: usize,
        mut write: impl FnMut(usize, &mut [f32]) -> Result<()>,
    ) -> std::result::Result<(), FrameError> {
        if out.len() != idx.len() * per {
            return Err(FrameError {
                frame: idx.first().copied().unwrap_or(0),
                source: Error::InvalidInput(format!(
                    "input buffer of {} values for {} frames of {per}",
                    out.len(),
                    idx.len()
                )),
            });
        }
        for (&i, slot) in idx.iter().zip(out.chunks_exact_mut(per)) {
            write(i, slot).map_err(|source| FrameError { frame: i, source })?;
        }
        Ok(())
    }

    /// Preprocesses the model's frames of a trajectory of `n` frames into `out` (T · V slots).
    pub fn fill_trajectory<'a>(
        &self,
        n: usize,
        frame: impl FnMut(usize) -> Result<FrameRef<'a>>,
        out: &mut [f32],
    ) -> std::result::Result<(), FrameError> {
        self.fill(&self.indices(n), frame, out)
    }

    /// A zeroed buffer for `frames` preprocessed frames.
    pub fn buffer(&self, frames: usize) -> Vec<f32> {
        vec![0f32; frames * self.pre.frame_len()]
    }

    /// The frame encoder's tensor `[F, 3, H, W]` of a filled buffer.
    pub fn tensor(&self, values: Vec<f32>, device: &Device) -> Result<Tensor> {
        let per = self.pre.frame_len();
        if values.is_empty() || !values.len().is_multiple_of(per) {
            return Err(Error::InvalidInput(format!(
                "{} values are not whole frames of {per}",
                values.len()
            )));
        }
        let n = values.len() / per;
        let (h, w) = (self.pre.height as usize, self.pre.width as usize);
        Ok(Tensor::from_vec(values, (n, 3, h, w), device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn builder() -> InputBuilder {
        InputBuilder::with(Preprocessor::new(4, 2), SamplingRule::SegmentMiddle, 2)
    }

    #[test]
    fn a_trajectory_fills_the_sampled_frames_in_order() {
        let b = builder();
        let frames: Vec<Vec<u8>> = (0..8u8).map(|v| vec![v * 30; 4 * 2 * 3]).collect();
        let mut out = b.buffer(2);
        let mut asked = Vec::new();
        b.fill_trajectory(
            8,
            |i| {
                asked.push(i);
                Ok(FrameRef::Raw {
                    width: 4,
                    height: 2,
                    rgb: &frames[i],
                })
            },
            &mut out,
        )
        .expect("fills");
        assert_eq!(asked, b.indices(8));
        assert_eq!(asked, vec![2, 6]);
        let mut want = vec![0f32; b.frame_len()];
        b.preprocessor()
            .frame_into(
                FrameRef::Raw {
                    width: 4,
                    height: 2,
                    rgb: &frames[6],
                },
                &mut want,
            )
            .expect("preprocess");
        assert_eq!(&out[b.frame_len()..], &want[..]);
        let t = b.tensor(out, &Device::Cpu).expect("tensor");
        assert_eq!(t.dims(), &[2, 3, 2, 4]);
    }

    #[test]
    fn each_picked_frame_is_read_once_and_laid_out_view_by_view() {
        let views = Views::parse("1,0.5").expect("views");
        let b = builder().with_views(views);
        assert_eq!((b.slots(), b.trajectory_len()), (4, 4 * b.frame_len()));
        let frames: Vec<Vec<u8>> = (0..8u8)
            .map(|v| (0..8 * 4 * 3).map(|i| v * 30 + i as u8).collect())
            .collect();
        let raw = |i: usize| FrameRef::Raw {
            width: 8,
            height: 4,
            rgb: &frames[i],
        };
        let mut out = b.buffer(b.slots());
        let mut asked = Vec::new();
        b.fill_trajectory(
            8,
            |i| {
                asked.push(i);
                Ok(raw(i))
            },
            &mut out,
        )
        .expect("fills");
        // One read (and decode) per picked frame, whatever the views.
        assert_eq!(asked, vec![2, 6]);
        // Slots: frame 2 at each view, then frame 6 at each view.
        let per = b.frame_len();
        for (k, &(i, zoom)) in [(2usize, 1.0), (2, 0.5), (6, 1.0), (6, 0.5)]
            .iter()
            .enumerate()
        {
            let one = builder().with_views(Views::single(zoom).expect("view"));
            let mut want = one.buffer(1);
            one.fill(&[i], |j| Ok(raw(j)), &mut want).expect("one view");
            assert_eq!(&out[k * per..(k + 1) * per], &want[..], "slot {k}");
        }
        assert_ne!(&out[..per], &out[per..2 * per], "the views are alike");
    }

    #[test]
    fn an_error_names_the_trajectory_frame() {
        let b = builder();
        let mut out = b.buffer(2);
        let err = b
            .fill_trajectory(8, |_| Ok(FrameRef::Encoded(b"not an image")), &mut out)
            .expect_err("undecodable");
        assert_eq!(err.frame, 2);
        assert!(
            err.reason().starts_with("undecodable image"),
            "{}",
            err.reason()
        );
        let err = b
            .fill(&[0, 1, 2], |_| Ok(FrameRef::Encoded(b"")), &mut out)
            .expect_err("wrong buffer");
        assert!(err.reason().contains("input buffer"), "{}", err.reason());
        assert!(b.tensor(vec![0.0; 5], &Device::Cpu).is_err());
    }
}
