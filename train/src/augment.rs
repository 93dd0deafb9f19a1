//! Training augmentations: a random perspective warp (corner jitter + rotation), a random
//! resized crop and colour jitter, drawn once per trajectory and applied identically to each of
//! its frames; then the usual resize and normalisation. The warp imitates small changes of
//! viewpoint that a fixed training camera never shows.
use image::imageops::FilterType;
use image::{ImageBuffer, Rgb};
use rand::Rng;
use serde::{Deserialize, Serialize};

use adapt2reward::error::{Error, Result};
use adapt2reward::preprocess::{Preprocessor, IMAGENET_MEAN, IMAGENET_STD};

/// Augmentation strengths (0 disables a part).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugmentConfig {
    /// Smallest crop side as a fraction of the frame side (1 = no crop).
    pub crop_min_scale: f64,
    /// Brightness, contrast and saturation factors are drawn from [1 - x, 1 + x].
    pub brightness: f64,
    pub contrast: f64,
    pub saturation: f64,
    /// Largest displacement of each image corner, as a fraction of the side (0 = no warp).
    #[serde(default)]
    pub perspective: f64,
    /// Largest rotation about the image centre, in degrees.
    #[serde(default)]
    pub rotation_degrees: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            crop_min_scale: 0.8,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            perspective: 0.12,
            rotation_degrees: 8.0,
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
            perspective: 0.0,
            rotation_degrees: 0.0,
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
    /// Where the output's corners (top-left, top-right, bottom-right, bottom-left) come from
    /// in the frame, as fractions (x, y); the unit square is no warp.
    pub corners: [[f64; 2]; 4],
}

const UNIT_CORNERS: [[f64; 2]; 4] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];

impl AugmentDraw {
    pub fn identity() -> Self {
        Self {
            crop: [0.0, 0.0, 1.0, 1.0],
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            corners: UNIT_CORNERS,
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
        let mut corners = UNIT_CORNERS;
        if cfg.perspective > 0.0 || cfg.rotation_degrees > 0.0 {
            let p = cfg.perspective.clamp(0.0, 0.4);
            let r = cfg.rotation_degrees.clamp(0.0, 45.0);
            let angle = if r > 0.0 {
                rng.random_range(-r..=r).to_radians()
            } else {
                0.0
            };
            let (sin, cos) = angle.sin_cos();
            for c in corners.iter_mut() {
                let (dx, dy) = if p > 0.0 {
                    (rng.random_range(-p..=p), rng.random_range(-p..=p))
                } else {
                    (0.0, 0.0)
                };
                let (x, y) = (c[0] - 0.5, c[1] - 0.5);
                *c = [0.5 + cos * x - sin * y + dx, 0.5 + sin * x + cos * y + dy];
            }
        }
        Self {
            crop: [x0, y0, cw, ch],
            brightness,
            contrast,
            saturation,
            corners,
        }
    }

    /// The frame warped so that output corner i shows frame point `corners[i]` (bilinear,
    /// edges replicated), at the frame's own size.
    fn warp(&self, img: &ImageBuffer<Rgb<u8>, Vec<u8>>) -> ImageBuffer<Rgb<u8>, Vec<u8>> {
        let (w, h) = img.dimensions();
        let Some(hm) = homography(&UNIT_CORNERS, &self.corners) else {
            return img.clone();
        };
        let src = img.as_raw();
        let mut out = vec![0u8; src.len()];
        let (wf, hf) = (w as f64, h as f64);
        for v in 0..h {
            for u in 0..w {
                let x = (u as f64 + 0.5) / wf;
                let y = (v as f64 + 0.5) / hf;
                let z = hm[6] * x + hm[7] * y + 1.0;
                let sx = ((hm[0] * x + hm[1] * y + hm[2]) / z * wf - 0.5).clamp(0.0, wf - 1.0);
                let sy = ((hm[3] * x + hm[4] * y + hm[5]) / z * hf - 0.5).clamp(0.0, hf - 1.0);
                let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w as usize - 1), (y0 + 1).min(h as usize - 1));
                let (ax, ay) = (sx - x0 as f64, sy - y0 as f64);
                let o = 3 * (v as usize * w as usize + u as usize);
                for k in 0..3 {
                    let at = |xx: usize, yy: usize| src[3 * (yy * w as usize + xx) + k] as f64;
                    let top = at(x0, y0) * (1.0 - ax) + at(x1, y0) * ax;
                    let bottom = at(x0, y1) * (1.0 - ax) + at(x1, y1) * ax;
                    out[o + k] = (top * (1.0 - ay) + bottom * ay).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        ImageBuffer::from_raw(w, h, out).unwrap_or_else(|| img.clone())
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
        let mut img: ImageBuffer<Rgb<u8>, Vec<u8>> =
            ImageBuffer::from_raw(width, height, rgb.to_vec())
                .ok_or_else(|| Error::InvalidInput(format!("frame {width}x{height} too short")))?;
        if self.corners != UNIT_CORNERS {
            img = self.warp(&img);
        }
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

/// The projective map [h0..h7] (h8 = 1) taking each `from[i]` to `to[i]`: the 8×8 linear
/// system of the four correspondences, solved by Gaussian elimination with partial pivoting.
/// None when the points are degenerate.
fn homography(from: &[[f64; 2]; 4], to: &[[f64; 2]; 4]) -> Option<[f64; 8]> {
    let mut a = [[0f64; 9]; 8];
    for i in 0..4 {
        let ([x, y], [u, v]) = (from[i], to[i]);
        a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
        a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
    }
    for col in 0..8 {
        let pivot = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        let pivot_row = a[col];
        for (r, row) in a.iter_mut().enumerate() {
            if r != col {
                let f = row[col] / pivot_row[col];
                for (x, p) in row.iter_mut().zip(pivot_row.iter()).skip(col) {
                    *x -= f * p;
                }
            }
        }
    }
    let mut h = [0f64; 8];
    for (i, v) in h.iter_mut().enumerate() {
        *v = a[i][8] / a[i][i];
    }
    Some(h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use adapt2reward::preprocess::FrameRef;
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
        assert_ne!(d1.corners, UNIT_CORNERS, "the default draws a warp");
    }

    #[test]
    fn homography_maps_the_corners_and_warps_move_pixels() {
        let to = [[0.1, 0.05], [0.95, 0.0], [0.9, 1.0], [0.0, 0.9]];
        let h = homography(&UNIT_CORNERS, &to).expect("solvable");
        for (f, t) in UNIT_CORNERS.iter().zip(&to) {
            let z = h[6] * f[0] + h[7] * f[1] + 1.0;
            let u = (h[0] * f[0] + h[1] * f[1] + h[2]) / z;
            let v = (h[3] * f[0] + h[4] * f[1] + h[5]) / z;
            assert!(
                (u - t[0]).abs() < 1e-9 && (v - t[1]).abs() < 1e-9,
                "{u} {v} vs {t:?}"
            );
        }
        // The identity warp reproduces the frame; a real one moves a bright dot.
        let (w, hgt) = (40u32, 30u32);
        let mut rgb = vec![0u8; (w * hgt * 3) as usize];
        let dot = 3 * (10 * w + 10) as usize;
        rgb[dot..dot + 3].copy_from_slice(&[255, 255, 255]);
        let img: ImageBuffer<Rgb<u8>, Vec<u8>> =
            ImageBuffer::from_raw(w, hgt, rgb.clone()).expect("img");
        assert_eq!(AugmentDraw::identity().warp(&img).as_raw(), &rgb);
        let mut d = AugmentDraw::identity();
        d.corners = [[0.2, 0.2], [1.2, 0.2], [1.2, 1.2], [0.2, 1.2]];
        let out = d.warp(&img);
        let brightest = out
            .as_raw()
            .chunks(3)
            .enumerate()
            .max_by_key(|(_, p)| p[0])
            .map(|(i, _)| (i as u32 % w, i as u32 / w))
            .expect("pixels");
        assert_eq!(
            brightest,
            (2, 4),
            "shifted by 0.2 of each side: (10 - 8, 10 - 6)"
        );
    }
}
