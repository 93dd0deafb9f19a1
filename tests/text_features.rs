//! The text side of scoring: instruction features are computed once (two text-encoder
//! forwards: the instruction, then its K failure prompts as one batch) and then served from a
//! bounded LRU cache, counted in text-encoder forwards. Tiny random-weight model (mechanics).
use adapt2reward::init::{init_model, BackboneSource};
use adapt2reward::load_model;
use adapt2reward::model::text_encoder::splice_prompt;
use candle_core::{DType, Device, Tensor};

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(0))
        .and_then(|d| d.to_scalar::<f32>())
        .expect("diff")
}

fn tiny(dir: &std::path::Path) -> adapt2reward::RewardModel {
    let out = dir.join("tiny");
    let tasks = vec!["closing drawer".to_string(), "opening drawer".to_string()];
    init_model(&out, BackboneSource::Tiny, &tasks, 3, None).expect("tiny model");
    load_model(&out, &[], &Device::Cpu).expect("load").model
}

#[test]
fn a_repeated_instruction_costs_no_text_forward() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny(tmp.path());
    assert_eq!(model.text_forward_count(), 0);
    let first = model
        .instruction_features("closing drawer")
        .expect("features");
    // The instruction, and its K failure prompts in one batch.
    assert_eq!(model.text_forward_count(), 2);
    assert_eq!(model.text_cache().len(), 1);
    let again = model
        .instruction_features("  Closing   DRAWER ")
        .expect("features");
    assert_eq!(model.text_forward_count(), 2, "a cache hit runs no forward");
    assert_eq!(model.text_cache().stats(), (1, 1));
    assert_eq!(max_diff(&first.text, &again.text), 0.0);
    // Scoring with a cached instruction runs no text forward either.
    let c = model.config.clone();
    let images = Tensor::zeros(
        (2 * c.frames, 3, c.image_height, c.image_width),
        DType::F32,
        &Device::Cpu,
    )
    .expect("images");
    model.score("closing drawer", &images).expect("score");
    model.score("closing drawer", &images).expect("score");
    assert_eq!(model.text_forward_count(), 2);
    // An instruction without a pool costs one forward.
    model
        .instruction_features("waving at the camera")
        .expect("features");
    assert_eq!(model.text_forward_count(), 3);
    // Clearing (as a training step does) makes the next request recompute.
    model.clear_text_cache();
    model
        .instruction_features("closing drawer")
        .expect("features");
    assert_eq!(model.text_forward_count(), 5);
}

#[test]
fn the_cache_is_bounded_least_recently_used() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny(tmp.path());
    model.set_text_cache_entries(2);
    for s in [
        "a robot waves",
        "a robot bows",
        "a robot waves",
        "a robot nods",
    ] {
        model.instruction_features(s).expect("features");
    }
    // Three distinct instructions, one repeat while cached: three forwards; "bows" was evicted.
    assert_eq!(model.text_forward_count(), 3);
    assert_eq!(model.text_cache().len(), 2);
    model
        .instruction_features("a robot waves")
        .expect("features");
    assert_eq!(model.text_forward_count(), 3);
    model
        .instruction_features("a robot bows")
        .expect("features");
    assert_eq!(model.text_forward_count(), 4);
}

#[test]
fn batched_prompts_match_one_at_a_time_and_no_mask_matches_an_all_ones_mask() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny(tmp.path());
    let ids = model.tokenizer.encode("closing drawer").expect("ids");
    let pool = &model.adapter.prompts[0];
    let batched = model
        .prompted_sentence_features(&ids, pool)
        .expect("batched");
    let k = pool.dim(0).expect("k");
    assert!(k > 1, "the tiny model has {k} prompts per task");
    let single = (0..k)
        .map(|i| {
            let p = pool.get(i).expect("prompt");
            model.sentence_feature(&ids, Some(&p)).expect("single")
        })
        .collect::<Vec<_>>();
    let single = Tensor::cat(&single, 0).expect("cat");
    assert!(max_diff(&batched, &single) < 1e-5);

    let emb = splice_prompt(&model.text_encoder, &ids, None, &Device::Cpu).expect("emb");
    let ones = Tensor::ones((1, emb.dim(1).expect("len")), DType::F32, &Device::Cpu).expect("1");
    let masked = model
        .text_encoder
        .forward_embeds(&emb, Some(&ones))
        .expect("masked");
    let unmasked = model.text_encoder.forward_embeds(&emb, None).expect("none");
    assert!(max_diff(&masked, &unmasked) < 1e-5);
}
