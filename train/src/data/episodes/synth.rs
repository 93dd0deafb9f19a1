//! The project's synthetic task (`a2r dataset synth`): a displacement past a threshold from a
//! random start, with near misses and random failures, written in the episode format. Its own
//! small generator (SplitMix64) keeps the data identical across crate versions.
use std::path::Path;

use image::codecs::png::CompressionType;

use super::*;
use adapt2reward::error::Result;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SynthOptions {
    pub episodes: usize,
    pub seed: u64,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            episodes: 8,
            seed: 0,
            frames: 8,
            height: 32,
            width: 48,
        }
    }
}

/// The two instructions of the synthetic data.
pub const SYNTH_TASKS: [&str; 2] = [
    "pushing cup from left to right",
    "pushing cup from right to left",
];
/// The variants of the synthetic data (the background colour changes with the variant).
pub const SYNTH_VARIANTS: [&str; 2] = ["train", "test1"];

/// SplitMix64: a tiny deterministic generator (stable across crate versions).
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Writes a small synthetic dataset to `dir` (which must not hold episodes yet): a coloured
/// square on a plain background slides horizontally. Episode `i` has id `synth-<seed>-<i>`,
/// instruction [`SYNTH_TASKS`]`[i % 2]` and variant [`SYNTH_VARIANTS`]`[(i / 2) % 2]`; its
/// motion comes from a "scripted" expert (far, the right way), a "near_success" one (the right
/// way, not far enough) or a "random" one (`i % 3`). It is a success when the square moved at
/// least a quarter of its travel in the instructed direction. Deterministic in `seed`.
pub fn write_synthetic(dir: impl AsRef<Path>, opts: &SynthOptions) -> Result<Vec<EpisodeRecord>> {
    let (t, h, w) = (opts.frames, opts.height, opts.width);
    if t == 0 || h < 4 || w < 8 {
        return Err(Error::InvalidInput(format!(
            "synthetic episodes need >= 1 frame of at least 4x8 pixels (got {t} of {h}x{w})"
        )));
    }
    let mut writer = EpisodeWriter::create(dir)?.with_compression(CompressionType::Fast);
    let side = (h.min(w) / 4).max(2);
    let travel = (w - side) as f64;
    for i in 0..opts.episodes {
        let mut rng = SplitMix64(opts.seed ^ (i as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
        let rightwards = i % 2 == 0;
        let variant = SYNTH_VARIANTS[(i / 2) % 2];
        // Start position and displacement as fractions of the travel range.
        let kind = i % 3; // 0: success, 1: near success, 2: random
        let x0 = rng.next_f64();
        let dx = match kind {
            0 => 0.3 + 0.6 * rng.next_f64(),
            1 => 0.05 + 0.15 * rng.next_f64(),
            _ => -0.8 + 1.6 * rng.next_f64(),
        };
        let signed = if rightwards { dx } else { -dx };
        let start = if signed >= 0.0 {
            x0 * (1.0 - signed.min(1.0))
        } else {
            1.0 - x0 * (1.0 - (-signed).min(1.0))
        };
        let end = (start + signed).clamp(0.0, 1.0);
        let moved = if rightwards { end - start } else { start - end };
        let success = moved >= 0.25;
        let source = [SOURCE_SCRIPTED, SOURCE_NEAR_SUCCESS, SOURCE_RANDOM][kind];
        let bg: [u8; 3] = if variant == "train" {
            [200, 200, 200]
        } else {
            [90, 110, 160]
        };
        let colour = [
            (rng.next_u64() % 200) as u8 + 40,
            (rng.next_u64() % 200) as u8 + 40,
            (rng.next_u64() % 200) as u8 + 40,
        ];
        let top = (rng.next_u64() as usize) % (h - side + 1);
        let mut data = Vec::with_capacity(t * h * w * 3);
        for f in 0..t {
            let a = if t == 1 {
                1.0
            } else {
                f as f64 / (t - 1) as f64
            };
            let left = ((start + (end - start) * a) * travel).round() as usize;
            for y in 0..h {
                for x in 0..w {
                    let inside = (top..top + side).contains(&y) && (left..left + side).contains(&x);
                    // A faint deterministic texture keeps the PNG from being trivially small.
                    let noise = ((x * 7 + y * 13 + f * 3) % 5) as u8;
                    let px = if inside { colour } else { bg };
                    data.extend(px.iter().map(|c| c.saturating_add(noise)));
                }
            }
        }
        let mut metadata = serde_json::Map::new();
        metadata.insert("synthetic".into(), serde_json::Value::Bool(true));
        metadata.insert("start".into(), serde_json::json!(start));
        metadata.insert("end".into(), serde_json::json!(end));
        let info = EpisodeInfo {
            id: format!("synth-{}-{i}", opts.seed),
            instruction: SYNTH_TASKS[i % 2].to_string(),
            success,
            source: source.to_string(),
            variant: variant.to_string(),
            seed: opts.seed.wrapping_add(i as u64),
            metadata,
        };
        writer.write(info, &data, t, h, w)?;
    }
    Ok(writer.records().to_vec())
}
