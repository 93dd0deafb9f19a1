//! `a2r average-models` (src/weight_average.rs) on tiny random-weight models (mechanics): the
//! written adapter is the weighted mean key by key, the averaged model loads and scores, and
//! models that cannot be averaged (other tasks, configuration or backbones; a missing key, a
//! wrong shape or dtype; bad weights) are refused with an error naming the file and what differs.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use adapt2reward::init::{init_model, save_safetensors, seeded_adapter, BackboneSource};
use adapt2reward::manifest::{FileRef, Manifest};
use adapt2reward::weight_average::{average_models, Ingredient};
use adapt2reward::weights::load_tensors;
use adapt2reward::{load_model, Error};
use candle_core::{Device, Tensor};

const TASKS: [&str; 2] = ["closing drawer", "opening drawer"];

fn tasks() -> Vec<String> {
    TASKS.iter().map(|s| s.to_string()).collect()
}

/// A tiny model in `dir/a`, and in `dir/b` the same backbones with another seed's adapter (as
/// a fine-tuned model shares its base's backbones and differs in its adapter).
fn two_models(dir: &Path) -> (PathBuf, PathBuf) {
    let a = dir.join("a");
    init_model(&a, BackboneSource::Tiny, &tasks(), 5, None).expect("tiny model");
    let b = dir.join("b");
    std::fs::create_dir_all(&b).expect("mkdir");
    for f in [
        "frame_encoder.safetensors",
        "text_encoder.safetensors",
        "tokenizer.json",
    ] {
        std::fs::copy(a.join(f), b.join(f)).expect("copy");
    }
    let mut m = Manifest::read(&a).expect("manifest");
    let adapter = seeded_adapter(&m.config, TASKS.len(), 9).expect("adapter");
    save_safetensors(&adapter, &b.join("adapter.safetensors")).expect("save");
    m.files.adapter = FileRef::of(&b.join("adapter.safetensors")).expect("hash");
    m.model_id = "b".into();
    m.write(&b).expect("write");
    (a, b)
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().and_then(|t| t.to_vec1()).expect("values")
}

fn adapter_of(dir: &Path) -> HashMap<String, Tensor> {
    load_tensors(&dir.join("adapter.safetensors")).expect("adapter")
}

/// Two trajectories of deterministic pseudo-random frames in [-1, 1]: [2·T, 3, H, W].
fn frames(c: &adapt2reward::ModelConfig) -> Tensor {
    let n = 2 * c.frames;
    let len = n * 3 * c.image_height * c.image_width;
    let mut x = 12345u32;
    let data: Vec<f32> = (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x % 2001) as f32 / 1000.0 - 1.0
        })
        .collect();
    Tensor::from_vec(data, (n, 3, c.image_height, c.image_width), &Device::Cpu).expect("frames")
}

fn ingredient(dir: &Path, weight: f64) -> Ingredient {
    Ingredient {
        model_dir: dir.to_path_buf(),
        weight,
    }
}

#[test]
fn the_average_is_the_weighted_mean_of_every_adapter_tensor_and_it_scores() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (a, b) = two_models(tmp.path());
    let out = tmp.path().join("avg");
    // Weights 1 and 3: normalised to 0.25 and 0.75.
    let m = average_models(
        &[ingredient(&a, 1.0), ingredient(&b, 3.0)],
        &[],
        &out,
        "avg",
    )
    .expect("average");
    assert_eq!(m.model_id, "avg");
    assert!(m.adapter_trained);
    let weights: Vec<f64> = m.provenance["weight_average"]
        .as_array()
        .expect("sources")
        .iter()
        .map(|s| s["weight"].as_f64().expect("weight"))
        .collect();
    assert_eq!(weights, vec![0.25, 0.75]);
    let (ta, tb, tavg) = (adapter_of(&a), adapter_of(&b), adapter_of(&out));
    assert_eq!(tavg.len(), ta.len());
    let mut differing = 0;
    for (key, t) in &tavg {
        let (va, vb, v) = (values(&ta[key]), values(&tb[key]), values(t));
        assert_eq!(t.dims(), ta[key].dims(), "{key}");
        for ((x, y), z) in va.iter().zip(&vb).zip(&v) {
            let want = 0.25 * x + 0.75 * y;
            assert!(
                (z - want).abs() <= 1e-6 * (1.0 + want.abs()),
                "{key}: {z} vs {want}"
            );
        }
        differing += usize::from(va != vb);
    }
    // The two adapters differ (else the test would show nothing).
    assert!(
        differing > tavg.len() / 2,
        "{differing} of {} differ",
        tavg.len()
    );

    // The averaged model loads (its backbones found in the first model's directory) and
    // scores; weights (1, 0) give back the first model's scores exactly.
    let dev = Device::Cpu;
    let mut avg = load_model(&out, std::slice::from_ref(&a), &dev)
        .expect("load average")
        .model;
    let frames = frames(&avg.config);
    let s = avg.score("closing drawer", &frames).expect("score");
    assert!(s[0].reward.is_finite());
    let only_a = tmp.path().join("only-a");
    average_models(
        &[ingredient(&a, 1.0), ingredient(&b, 0.0)],
        &[],
        &only_a,
        "a",
    )
    .expect("average");
    let mut ma = load_model(&a, &[], &dev).expect("a").model;
    let mut m1 = load_model(&only_a, std::slice::from_ref(&a), &dev)
        .expect("only a")
        .model;
    let ra = ma.score("closing drawer", &frames).expect("score a");
    let r1 = m1.score("closing drawer", &frames).expect("score only a");
    assert_eq!(ra[0].reward, r1[0].reward);
    assert_ne!(
        ra[0].reward, s[0].reward,
        "the average scores differently from a"
    );
}

#[test]
fn models_that_cannot_be_averaged_are_refused_naming_the_file() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (a, b) = two_models(tmp.path());
    let out = tmp.path().join("avg");

    // Other failure-prompt tasks (same seed, so the same tiny backbones).
    let c = tmp.path().join("c");
    init_model(
        &c,
        BackboneSource::Tiny,
        &["closing drawer".to_string()],
        5,
        None,
    )
    .expect("c");
    let e = average_models(&[ingredient(&a, 1.0), ingredient(&c, 1.0)], &[], &out, "x")
        .expect_err("other tasks");
    let msg = e.to_string();
    assert!(msg.contains("failure-prompt tasks"), "{msg}");
    assert!(
        msg.contains(&c.join("model.json").display().to_string()),
        "{msg}"
    );

    // A key missing from the second adapter.
    let mut tensors = adapter_of(&b);
    let key = tensors.keys().next().expect("a key").clone();
    tensors.remove(&key);
    adapt2reward::weights::save_tensors(&tensors, &b.join("adapter.safetensors")).expect("save");
    let mut m = Manifest::read(&b).expect("manifest");
    m.files.adapter = FileRef::of(&b.join("adapter.safetensors")).expect("hash");
    m.write(&b).expect("write");
    match average_models(&[ingredient(&a, 1.0), ingredient(&b, 1.0)], &[], &out, "x") {
        Err(Error::MissingKey { path, key: k }) => {
            assert_eq!(k, key);
            assert_eq!(path, b.join("adapter.safetensors"));
        }
        other => panic!("expected a missing key, got {other:?}"),
    }

    // Bad weights.
    let e = average_models(&[ingredient(&a, -1.0), ingredient(&b, 1.0)], &[], &out, "x")
        .expect_err("negative weight");
    assert!(e.to_string().contains("not negative"), "{e}");
    let e = average_models(&[ingredient(&a, 0.0)], &[], &out, "x").expect_err("zero sum");
    assert!(e.to_string().contains("sum to 0"), "{e}");
    assert!(!out.exists(), "nothing written on refusal");
}

/// Rewrites `dir`'s adapter with `edit` applied, and its manifest's hash.
fn edit_adapter(dir: &Path, edit: impl FnOnce(&mut HashMap<String, Tensor>)) {
    let mut tensors = adapter_of(dir);
    edit(&mut tensors);
    adapt2reward::weights::save_tensors(&tensors, &dir.join("adapter.safetensors")).expect("save");
    let mut m = Manifest::read(dir).expect("manifest");
    m.files.adapter = FileRef::of(&dir.join("adapter.safetensors")).expect("hash");
    m.write(dir).expect("write");
}

#[test]
fn configuration_backbones_shapes_and_dtypes_are_checked() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (a, b) = two_models(tmp.path());
    let out = tmp.path().join("avg");
    let avg = |other: &Path| {
        average_models(
            &[ingredient(&a, 1.0), ingredient(other, 1.0)],
            &[],
            &out,
            "x",
        )
    };

    // Another configuration (T = 2 frames), the same backbones.
    let c = tmp.path().join("c");
    adapt2reward::init::init_model_with(
        &c,
        BackboneSource::Tiny,
        &tasks(),
        5,
        None,
        adapt2reward::init::FrameSettings {
            frames: Some(2),
            ..Default::default()
        },
    )
    .expect("c");
    let e = avg(&c).expect_err("other configuration").to_string();
    assert!(e.contains("configuration differs"), "{e}");

    // Other backbones (another seed's tiny ones), the same configuration.
    let d = tmp.path().join("d");
    init_model(&d, BackboneSource::Tiny, &tasks(), 6, None).expect("d");
    let e = avg(&d).expect_err("other backbones").to_string();
    assert!(e.contains("backbones differ"), "{e}");

    // A tensor of the wrong shape, then of the wrong dtype: the checked load names the key.
    let key = adapter_of(&b).keys().min().expect("a key").clone();
    edit_adapter(&b, |t| {
        let wrong = Tensor::zeros(7, candle_core::DType::F32, &Device::Cpu).expect("t");
        t.insert(key.clone(), wrong);
    });
    match avg(&b) {
        Err(Error::ShapeMismatch { path, key: k, .. }) => {
            assert_eq!((path, k), (b.join("adapter.safetensors"), key.clone()))
        }
        other => panic!("expected a shape mismatch, got {other:?}"),
    }
    let good = adapter_of(&a)[&key].clone();
    edit_adapter(&b, |t| {
        let half = good.to_dtype(candle_core::DType::F16).expect("f16");
        t.insert(key.clone(), half);
    });
    match avg(&b) {
        Err(Error::DtypeMismatch { path, key: k, .. }) => {
            assert_eq!((path, k), (b.join("adapter.safetensors"), key.clone()))
        }
        other => panic!("expected a dtype mismatch, got {other:?}"),
    }
    assert!(!out.exists(), "nothing written on refusal");
}
