//! Training augmentations: a random resized crop and colour jitter, drawn once per trajectory
//! and applied identically to each of its frames; then the usual resize and normalisation.
use image::imageops::FilterType;
use image::{ImageBuffer, Rgb};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::preprocess::{Preprocessor, IMAGENET_MEAN, IMAGENET_STD};

/// Augmentation strengths (0 disables a part).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    /// Smallest crop side as a fraction of the frame side (1 = no crop).
    pub crop_min_scale: f64,
    /// Brightness, contrast and saturation factors are drawn from [1 - x, 1 + x].
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            crop_min_scale: 0.8,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
        }
    }
}

impl AugmentConfig {
    /// No augmentation.
    pub fn none() -> Self {
        Self {
            crop_min_scale: 1.0,
            brightness: 0.0,
            contrast: 0.0,
            saturation: 0.0,
        }
    }
}

/// One draw of the augmentation, shared by all frames of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentDraw {
    /// Crop box as fractions of the frame: left, top, width, height.
    pub crop: [f64; 4],
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
}

impl AugmentDraw {
    pub fn identity() -> Self {
        Self {
            crop: [0.0, 0.0, 1.0, 1.0],
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
        }
    }

    pub fn sample<R: Rng>(cfg: &AugmentConfig, rng: &mut R) -> Self {
        let mut factor = |x: f64| {
            if x > 0.0 {
                rng.random_range(1.0 - x..=1.0 + x) as f32
            } else {
                1.0
            }
        };
        let (brightness, contrast, saturation) = (
            factor(cfg.brightness),
            factor(cfg.contrast),
            factor(cfg.saturation),
        );
        let lo = cfg.crop_min_scale.clamp(0.1, 1.0);
        let (cw, ch) = if lo < 1.0 {
            (rng.random_range(lo..=1.0), rng.random_range(lo..=1.0))
        } else {
            (1.0, 1.0)
        };
        let x0 = if cw < 1.0 {
            rng.random_range(0.0..=1.0 - cw)
        } else {
            0.0
        };
        let y0 = if ch < 1.0 {
            rng.random_range(0.0..=1.0 - ch)
        } else {
            0.0
        };
        Self {
            crop: [x0, y0, cw, ch],
            brightness,
            contrast,
            saturation,
        }
    }

    /// Crops, resizes, jitters and normalises one RGB8 frame into `out` ([3, H, W]).
    pub fn apply(
        &self,
        rgb: &[u8],
        width: u32,
        height: u32,
        pre: &Preprocessor,
        out: &mut [f32],
    ) -> Result<()> {
        let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(width, height, rgb.to_vec())
            .ok_or_else(|| Error::InvalidInput(format!("frame {width}x{height} too short")))?;
        let [fx, fy, fw, fh] = self.crop;
        let x0 = (fx * width as f64).floor() as u32;
        let y0 = (fy * height as f64).floor() as u32;
        let cw = ((fw * width as f64).round() as u32).clamp(1, width - x0.min(width - 1));
        let ch = ((fh * height as f64).round() as u32).clamp(1, height - y0.min(height - 1));
        let crop = image::imageops::crop_imm(&img, x0, y0, cw, ch).to_image();
        let resized = image::imageops::resize(&crop, pre.width, pre.height, FilterType::Triangle);
        let plane = (pre.width * pre.height) as usize;
        if out.len() != 3 * plane {
            return Err(Error::InvalidInput("augment output buffer size".into()));
        }
        let px = resized.as_raw();
        // Mean grey level for contrast.
        let mean: f32 = px.iter().map(|&v| v as f32).sum::<f32>() / px.len().max(1) as f32 / 255.0;
        for i in 0..plane {
            let mut c = [0f32; 3];
            for (k, v) in c.iter_mut().enumerate() {
                *v = px[3 * i + k] as f32 / 255.0 * self.brightness;
            }
            let grey = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
            for (k, v) in c.iter().enumerate() {
                let s = grey + (v - grey) * self.saturation;
                let x = (mean + (s - mean) * self.contrast).clamp(0.0, 1.0);
                out[k * plane + i] = (x - IMAGENET_MEAN[k]) / IMAGENET_STD[k];
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::FrameRef;
    use rand::SeedableRng;

    #[test]
    fn identity_matches_preprocessing_and_draws_vary() {
        let (w, h) = (30u32, 20u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let pre = Preprocessor::new(28, 14);
        let mut a = vec![0f32; pre.frame_len()];
        let mut b = vec![0f32; pre.frame_len()];
        AugmentDraw::identity()
            .apply(&rgb, w, h, &pre, &mut a)
            .expect("aug");
        pre.frame_into(
            FrameRef::Raw {
                width: w,
                height: h,
                rgb: &rgb,
            },
            &mut b,
        )
        .expect("pre");
        let max = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-5, "{max}");
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let d1 = AugmentDraw::sample(&AugmentConfig::default(), &mut rng);
        let d2 = AugmentDraw::sample(&AugmentConfig::default(), &mut rng);
        assert_ne!(d1, d2);
        assert!(d1.crop[0] + d1.crop[2] <= 1.0 + 1e-12 && d1.crop[2] >= 0.8);
        let mut c = vec![0f32; pre.frame_len()];
        d1.apply(&rgb, w, h, &pre, &mut c).expect("aug");
        assert!(c.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3));
    }
}
