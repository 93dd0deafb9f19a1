//! Deterministic initial weights: the seeded adapter of an untrained model, and tiny random
//! backbones (with a character-level WordPiece tokenizer) for tests of the mechanics.
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};

use crate::config::{ModelConfig, RegionGrid};
use crate::error::{Error, Result};
use crate::manifest::{FileRef, Manifest, ModelFiles, FORMAT};
use crate::model::frame_encoder::FrameEncoder;
use crate::model::text_encoder::TextEncoder;
use crate::model::Adapter;
use crate::sampling::SamplingRule;

/// A backend that makes up every tensor asked for, deterministically from (seed, name), and
/// records it, so that building a module with it yields that module's full weight set.
struct RandomBackend {
    seed: u64,
    config: InitRules,
    made: Mutex<BTreeMap<String, Tensor>>,
}

#[derive(Clone, Copy)]
struct InitRules {
    temperature: f64,
}

fn name_rng(seed: u64, name: &str) -> rand::rngs::StdRng {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(name.as_bytes());
    let d = h.finalize();
    let mut b = [0u8; 32];
    b.copy_from_slice(&d);
    rand::rngs::StdRng::from_seed(b)
}

fn normal(rng: &mut impl Rng, std: f64) -> f32 {
    // Box–Muller.
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos() * std) as f32
}

impl RandomBackend {
    fn init_for(&self, name: &str, shape: &Shape, hint: Init) -> Init {
        let leaf = name.rsplit('.').next().unwrap_or(name);
        if name.ends_with("patch_embeddings.position_embeddings")
            || name == "embeddings.position_embeddings"
        {
            // Random (test) frame encoders: positions strong enough to be seen next to the
            // patch embeddings, so that where things are is visible to the model.
            return Init::Randn {
                mean: 0.0,
                stdev: 0.5,
            };
        }
        if name.starts_with("failure_prompts.")
            || name.ends_with("cls_token")
            || name.contains("embeddings.weight")
        {
            return Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            };
        }
        match leaf {
            "time_embeddings" => Init::Const(0.0),
            "temperature" => Init::Const(self.config.temperature),
            "lambda1" => Init::Const(1.0),
            // Matrices asked for without an init hint (e.g. the patch projection) and
            // Kaiming hints: uniform in ±1/sqrt(fan_in).
            "weight" if shape.rank() >= 2 && matches!(hint, Init::Const(_)) => {
                let fan_in: usize = shape.dims().iter().skip(1).product::<usize>().max(1);
                let b = 1.0 / (fan_in as f64).sqrt();
                Init::Uniform { lo: -b, up: b }
            }
            _ => match hint {
                Init::Kaiming { .. } => {
                    let fan_in: usize = shape.dims().iter().skip(1).product::<usize>().max(1);
                    let b = 1.0 / (fan_in as f64).sqrt();
                    Init::Uniform { lo: -b, up: b }
                }
                other => other,
            },
        }
    }
}

struct SharedRandom(Arc<RandomBackend>);

impl SimpleBackend for SharedRandom {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        _dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let n = s.elem_count();
        let mut rng = name_rng(self.0.seed, name);
        let values: Vec<f32> = match self.0.init_for(name, &s, h) {
            Init::Const(v) => vec![v as f32; n],
            Init::Randn { mean, stdev } => (0..n)
                .map(|_| mean as f32 + normal(&mut rng, stdev))
                .collect(),
            Init::Uniform { lo, up } => (0..n)
                .map(|_| rng.random_range(lo as f32..=up as f32))
                .collect(),
            Init::Kaiming { .. } => vec![0.0; n],
        };
        let t = Tensor::from_vec(values, s, dev)?;
        if let Ok(mut m) = self.0.made.lock() {
            m.insert(name.to_string(), t.clone());
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("random init needs a shape for {name}")
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Builds a module with made-up weights and returns them by name.
fn random_weights(
    seed: u64,
    rules: InitRules,
    build: impl FnOnce(VarBuilder) -> candle_core::Result<()>,
) -> Result<BTreeMap<String, Tensor>> {
    let backend = Arc::new(RandomBackend {
        seed,
        config: rules,
        made: Mutex::new(BTreeMap::new()),
    });
    let vb = VarBuilder::from_backend(
        Box::new(SharedRandom(backend.clone())),
        DType::F32,
        Device::Cpu,
    );
    build(vb)?;
    let made = backend
        .made
        .lock()
        .map_err(|_| Error::InvalidInput("poisoned".into()))?;
    Ok(made.clone())
}

/// Writes tensors to a safetensors file.
pub fn save_safetensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    let map = tensors
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    crate::weights::save_tensors(&map, path)
}

/// The seeded adapter of an untrained model: temporal encoder, heads, temperature, prompts.
pub fn seeded_adapter(
    cfg: &ModelConfig,
    num_tasks: usize,
    seed: u64,
) -> Result<BTreeMap<String, Tensor>> {
    let rules = InitRules {
        temperature: cfg.temperature_init,
    };
    random_weights(seed, rules, |vb| {
        Adapter::load(cfg, num_tasks, vb).map(|_| ())
    })
}

/// Random frame-encoder weights for `cfg` (tiny test models).
pub fn random_frame_encoder(cfg: &ModelConfig, seed: u64) -> Result<BTreeMap<String, Tensor>> {
    let rules = InitRules { temperature: 0.07 };
    random_weights(seed, rules, |vb| {
        FrameEncoder::load(&cfg.frame_encoder, cfg.image_height, cfg.image_width, vb).map(|_| ())
    })
}

/// Random text-encoder weights for `cfg` (tiny test models).
pub fn random_text_encoder(cfg: &ModelConfig, seed: u64) -> Result<BTreeMap<String, Tensor>> {
    let rules = InitRules { temperature: 0.07 };
    random_weights(seed, rules, |vb| {
        TextEncoder::load(&cfg.text_encoder, vb).map(|_| ())
    })
}

/// Vocabulary of the tiny tokenizer: specials, then a–z, 0–9 and punctuation, each also as a
/// `##` continuation, so every lower-case ASCII word tokenises into characters.
pub fn tiny_vocab() -> Vec<String> {
    let mut v: Vec<String> = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let chars: Vec<char> = ('a'..='z')
        .chain('0'..='9')
        .chain(".,;:!?'\"-()/".chars())
        .collect();
    v.extend(chars.iter().map(|c| c.to_string()));
    v.extend(chars.iter().map(|c| format!("##{c}")));
    v
}

/// A BERT-style `tokenizer.json` for `tiny_vocab()`.
pub fn tiny_tokenizer_json() -> serde_json::Value {
    let vocab = tiny_vocab();
    let ids: serde_json::Map<String, serde_json::Value> = vocab
        .iter()
        .enumerate()
        .map(|(i, t)| (t.clone(), serde_json::json!(i)))
        .collect();
    let special = |id: usize, tok: &str| {
        serde_json::json!({"id": id, "special": true, "content": tok, "single_word": false,
            "lstrip": false, "rstrip": false, "normalized": false})
    };
    serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(0, "[PAD]"), special(1, "[UNK]"), special(2, "[CLS]"),
            special(3, "[SEP]"), special(4, "[MASK]")],
        "normalizer": {"type": "BertNormalizer", "clean_text": true,
            "handle_chinese_chars": true, "strip_accents": null, "lowercase": true},
        "pre_tokenizer": {"type": "BertPreTokenizer"},
        "post_processor": {"type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "[CLS]", "type_id": 0}},
                {"Sequence": {"id": "A", "type_id": 0}},
                {"SpecialToken": {"id": "[SEP]", "type_id": 0}}],
            "pair": [{"SpecialToken": {"id": "[CLS]", "type_id": 0}},
                {"Sequence": {"id": "A", "type_id": 0}},
                {"SpecialToken": {"id": "[SEP]", "type_id": 0}},
                {"Sequence": {"id": "B", "type_id": 1}},
                {"SpecialToken": {"id": "[SEP]", "type_id": 1}}],
            "special_tokens": {"[CLS]": {"id": "[CLS]", "ids": [2], "tokens": ["[CLS]"]},
                "[SEP]": {"id": "[SEP]", "ids": [3], "tokens": ["[SEP]"]}}},
        "decoder": {"type": "WordPiece", "prefix": "##", "cleanup": true},
        "model": {"type": "WordPiece", "unk_token": "[UNK]", "continuing_subword_prefix": "##",
            "max_input_chars_per_word": 100, "vocab": ids}
    })
}

/// Where a new model's backbones come from.
pub enum BackboneSource {
    /// Already-converted backbone files in a directory (names and hashes from `backbones.json`).
    Files {
        frame_encoder: FileRef,
        text_encoder: FileRef,
        tokenizer: FileRef,
        config: Box<ModelConfig>,
    },
    /// Tiny random backbones written into the model directory.
    Tiny,
}

/// Frames per trajectory (T) and the rule that picks them, for a new model; `None` keeps the
/// source's default (T = 4, segment middles).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameSettings {
    pub frames: Option<usize>,
    pub sampling: Option<SamplingRule>,
    /// Region tokens for the temporal encoder (`temporal.region_grid`); None keeps the
    /// configuration's own (off for the real backbones, on for `--tiny`).
    pub region_grid: Option<RegionGrid>,
}

/// Writes a model directory with a seeded (untrained) adapter.
pub fn init_model(
    out: &Path,
    source: BackboneSource,
    failure_tasks: &[String],
    seed: u64,
    model_id: Option<String>,
) -> Result<Manifest> {
    init_model_with(
        out,
        source,
        failure_tasks,
        seed,
        model_id,
        FrameSettings::default(),
    )
}

/// As [`init_model`], with the model's T and frame-sampling rule chosen.
pub fn init_model_with(
    out: &Path,
    source: BackboneSource,
    failure_tasks: &[String],
    seed: u64,
    model_id: Option<String>,
    frames: FrameSettings,
) -> Result<Manifest> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let (mut config, frame_encoder, text_encoder, tokenizer, kind) = match source {
        BackboneSource::Files {
            frame_encoder,
            text_encoder,
            tokenizer,
            config,
        } => (
            *config,
            frame_encoder,
            text_encoder,
            tokenizer,
            "dinov2s-minilm",
        ),
        BackboneSource::Tiny => {
            let config = ModelConfig::tiny(tiny_vocab().len());
            save_safetensors(
                &random_frame_encoder(&config, seed ^ 0xf7a3)?,
                &out.join("frame_encoder.safetensors"),
            )?;
            save_safetensors(
                &random_text_encoder(&config, seed ^ 0x7e47)?,
                &out.join("text_encoder.safetensors"),
            )?;
            let tok_path = out.join("tokenizer.json");
            let text = serde_json::to_string(&tiny_tokenizer_json()).unwrap_or_default();
            std::fs::write(&tok_path, text).map_err(|e| Error::io(&tok_path, e))?;
            (
                config,
                FileRef::of(&out.join("frame_encoder.safetensors"))?,
                FileRef::of(&out.join("text_encoder.safetensors"))?,
                FileRef::of(&out.join("tokenizer.json"))?,
                "tiny",
            )
        }
    };
    config.frames = frames.frames.unwrap_or(config.frames);
    config.sampling = frames.sampling.unwrap_or(config.sampling);
    if let Some(g) = frames.region_grid {
        config.temporal.region_grid = Some(g);
    }
    config.validate().map_err(Error::InvalidInput)?;
    save_safetensors(
        &seeded_adapter(&config, failure_tasks.len(), seed)?,
        &out.join("adapter.safetensors"),
    )?;
    let manifest = Manifest {
        format: FORMAT.to_string(),
        model_id: model_id.unwrap_or_else(|| format!("a2r-{kind}-untrained-seed{seed}")),
        adapter_trained: false,
        config,
        files: ModelFiles {
            frame_encoder,
            text_encoder,
            tokenizer,
            adapter: FileRef::of(&out.join("adapter.safetensors"))?,
        },
        failure_prompt_tasks: failure_tasks.to_vec(),
        provenance: serde_json::json!({"adapter": "seeded initialisation", "seed": seed}),
    };
    manifest.write(out)?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_weights_are_deterministic_and_not_degenerate() {
        let cfg = ModelConfig::tiny(tiny_vocab().len());
        let a = random_frame_encoder(&cfg, 3).expect("weights");
        let b = random_frame_encoder(&cfg, 3).expect("weights");
        let c = random_frame_encoder(&cfg, 4).expect("weights");
        let w = "embeddings.patch_embeddings.projection.weight";
        let va: Vec<f32> = a[w].flatten_all().and_then(|t| t.to_vec1()).expect("vec");
        let vb: Vec<f32> = b[w].flatten_all().and_then(|t| t.to_vec1()).expect("vec");
        let vc: Vec<f32> = c[w].flatten_all().and_then(|t| t.to_vec1()).expect("vec");
        assert_eq!(va, vb);
        assert_ne!(va, vc);
        // Every matrix has spread (none is left at a constant).
        for (k, t) in &a {
            if t.rank() >= 2 {
                let v: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("vec");
                let (lo, hi) = v
                    .iter()
                    .fold((f32::MAX, f32::MIN), |(l, h), &x| (l.min(x), h.max(x)));
                assert!(hi - lo > 1e-4, "{k} is constant");
            }
        }
        let adapter = seeded_adapter(&cfg, 2, 0).expect("adapter");
        let t: Vec<f32> = adapter["temporal.time_embeddings"]
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("vec");
        assert!(
            t.iter().all(|&x| x == 0.0),
            "temporal embeddings start at zero"
        );
        let tau: Vec<f32> = adapter["temperature"].to_vec1().expect("vec");
        assert!((tau[0] - 0.07).abs() < 1e-6);
    }

    #[test]
    fn frames_sampling_rule_and_region_grid_are_chosen_at_init_and_stored() {
        let tmp = tempfile::tempdir().expect("tmp");
        let grid = RegionGrid {
            columns: 2,
            rows: 3,
        };
        let settings = FrameSettings {
            frames: Some(6),
            sampling: Some(SamplingRule::SegmentEnd),
            region_grid: Some(grid),
        };
        let m = init_model_with(tmp.path(), BackboneSource::Tiny, &[], 1, None, settings)
            .expect("init");
        let back = Manifest::read(tmp.path()).expect("read");
        assert_eq!(back, m);
        assert_eq!(
            (back.config.frames, back.config.sampling),
            (6, SamplingRule::SegmentEnd)
        );
        let loaded = crate::manifest::load_model(tmp.path(), &[], &candle_core::Device::Cpu)
            .expect("a T=6 model loads");
        assert_eq!(loaded.model.config.frames, 6);
        assert_eq!(loaded.model.config.temporal.region_grid, Some(grid));
        assert_eq!("2x3".parse::<RegionGrid>(), Ok(grid));
        assert!("2x0".parse::<RegionGrid>().is_err() && "23".parse::<RegionGrid>().is_err());
        let bad = FrameSettings {
            frames: Some(0),
            sampling: None,
            region_grid: None,
        };
        let e = init_model_with(tmp.path(), BackboneSource::Tiny, &[], 1, None, bad);
        assert!(e.is_err_and(|e| e.to_string().contains("frames")));
    }
}
