//! The inference paths of the frame encoder and the batch scorer, on a tiny random-weight
//! model (mechanics): the fused f32 layers give the training layers' scores; bf16 (oneDNN)
//! runs wherever the CPU has bf16 units and stays close to f32, and says why where it cannot;
//! int8 (oneDNN) runs wherever the library is and stays close to f32; bf16x3 runs where bf16
//! does and gives f32's rewards to a hundredth of bf16's difference;
//! one batch over several requests gives each request's own scores, encoding identical frames
//! once.
mod common;

use adapt2reward::config::Precision;
use adapt2reward::init::{init_model, BackboneSource};
use adapt2reward::model::batch::BatchRequest;
use adapt2reward::{load_model, RewardModel};
use candle_core::{Device, Tensor};

fn tiny(dir: &std::path::Path) -> RewardModel {
    let out = dir.join("tiny");
    if !out.join("model.json").is_file() {
        let tasks = vec!["closing drawer".to_string()];
        init_model(&out, BackboneSource::Tiny, &tasks, 5, None).expect("tiny model");
    }
    load_model(&out, &[], &Device::Cpu).expect("load").model
}

/// The tiny model scoring at test-time `views` (e.g. "1,0.5").
fn tiny_at_views(dir: &std::path::Path, views: &str) -> RewardModel {
    let mut model = tiny(dir);
    model.config.views = adapt2reward::views::Views::parse(views).expect("views");
    model
}

/// One request's scores through `score_batch`, alone.
fn batch_alone(model: &mut RewardModel, images: &[f32]) -> Vec<adapt2reward::TrajectoryScore> {
    let request = [BatchRequest {
        instruction: "closing drawer",
        images,
    }];
    let (mut results, _) = model.score_batch(&request, &|_| false).expect("batch");
    results.remove(0).expect("scored").expect("ok")
}

/// Deterministic pseudo-random frames in [-1, 1]: [n, 3, H, W] values.
fn frames(model: &RewardModel, n: usize, seed: u32) -> Vec<f32> {
    let c = &model.config;
    common::pseudo_random_values(n * 3 * c.image_height * c.image_width, seed)
}

fn images(model: &RewardModel, data: Vec<f32>) -> Tensor {
    let c = &model.config;
    let n = data.len() / (3 * c.image_height * c.image_width);
    Tensor::from_vec(data, (n, 3, c.image_height, c.image_width), &Device::Cpu).expect("t")
}

fn rewards(model: &mut RewardModel, data: Vec<f32>) -> Vec<f32> {
    let imgs = images(model, data);
    model
        .score("closing drawer", &imgs)
        .expect("score")
        .iter()
        .map(|s| s.reward)
        .collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// The rewards of 8 trajectories of frames `seed` from the tiny model in f32 and from `model`
/// (prepared in another precision), and the frames.
fn against_f32(
    dir: &std::path::Path,
    model: &mut RewardModel,
    seed: u32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut f32_model = tiny(dir);
    f32_model.prepare_inference(Precision::F32).expect("f32");
    let data = frames(&f32_model, 8 * f32_model.config.frames, seed);
    let a = rewards(&mut f32_model, data.clone());
    let b = rewards(model, data.clone());
    (a, b, data)
}

fn cpu_has_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo")
        .map(|s| s.contains(" avx512_bf16") || s.contains(" amx_bf16"))
        .unwrap_or(false)
}

#[test]
fn fused_f32_layers_give_the_training_layers_scores() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut reference = tiny(tmp.path());
    let mut fused = tiny(tmp.path());
    fused.prepare_inference(Precision::F32).expect("f32");
    assert_eq!(fused.frame_encoder.precision(), Some(Precision::F32));
    assert_eq!(reference.frame_encoder.precision(), None);
    // With oneDNN here (CI installs libdnnl2) f32 runs on its matmuls, else on candle's.
    let backend = fused.frame_encoder.inference_backend().expect("backend");
    match adapt2reward::model::onednn::f32_support() {
        Ok(_) => assert!(backend.starts_with("oneDNN"), "{backend}"),
        Err(_) => assert_eq!(backend, "candle"),
    }
    // The temporal encoder runs on the same oneDNN layers where the library is here.
    assert_eq!(
        fused.adapter.temporal.on_onednn(),
        adapt2reward::model::onednn::f32_support().is_ok()
    );
    let t = reference.config.frames;
    let data = frames(&reference, 6 * t, 1);
    let a = rewards(&mut reference, data.clone());
    let b = rewards(&mut fused, data);
    let d = max_abs_diff(&a, &b);
    assert!(d < 1e-5, "fused f32 differs by {d}");
    // The rewards depend on the frames (the comparison is not between constants).
    assert!(a.iter().any(|r| (r - a[0]).abs() > 1e-4), "{a:?}");
}

#[test]
fn prepared_video_projection_reads_a_contiguous_transpose_of_the_same_weight() {
    let tmp = tempfile::tempdir().expect("tmp");
    let reference = tiny(tmp.path());
    let mut prepared = tiny(tmp.path());
    prepared.prepare_inference(Precision::F32).expect("f32");
    // Checkpoints load a contiguous [E, K] weight, whose transpose (what `Linear::forward`
    // multiplies by) candle's matmul would repack on every call; prepared, the adapter's own
    // `Linear` holds the same values laid out so that transpose is contiguous.
    let stored = reference.adapter.video_proj.weight();
    let laid_out = prepared.adapter.video_proj.weight();
    assert!(stored.is_contiguous() && !stored.t().expect("t").is_contiguous());
    assert!(laid_out.t().expect("t").is_contiguous());
    assert_eq!(stored.dims(), laid_out.dims());
    let diff = (stored - laid_out)
        .expect("diff")
        .abs()
        .expect("abs")
        .max_all()
        .expect("max")
        .to_scalar::<f32>()
        .expect("scalar");
    assert_eq!(diff, 0.0, "the prepared weight is the stored one");
}

#[test]
fn bf16_runs_where_the_cpu_has_bf16_and_stays_close_to_f32() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut bf16_model = tiny(tmp.path());
    let support = adapt2reward::model::onednn::bf16_support();
    if !cpu_has_bf16() {
        let why = support.expect_err("no bf16 units, yet bf16 is reported as supported");
        let err = bf16_model
            .prepare_inference(Precision::Bf16)
            .expect_err("bf16 must fail without bf16 units");
        assert!(err.to_string().contains(&why), "{err} / {why}");
        return;
    }
    let what =
        support.expect("this CPU has bf16 units: oneDNN (libdnnl2 or the wheel) must be installed");
    assert!(
        what.contains("oneDNN 2.") || what.contains("oneDNN 3."),
        "{what}"
    );
    bf16_model.prepare_inference(Precision::Bf16).expect("bf16");
    assert_eq!(bf16_model.frame_encoder.precision(), Some(Precision::Bf16));
    let (a, b, _) = against_f32(tmp.path(), &mut bf16_model, 2);
    let d = max_abs_diff(&a, &b);
    assert!(
        d > 0.0,
        "bf16 gave bit-identical rewards: the bf16 path did not run"
    );
    assert!(d < 2e-2, "bf16 differs from f32 by {d}");
}

/// bf16x3 runs where bf16 does, and its rewards are f32's to within a hundredth of bf16's
/// difference (measured on the same frames), but not bit-identical (its path ran).
#[test]
fn bf16x3_runs_where_bf16_does_and_gives_f32s_rewards() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut split_model = tiny(tmp.path());
    if !cpu_has_bf16() {
        let why = adapt2reward::model::onednn::bf16_support()
            .expect_err("no bf16 units, yet bf16 is reported as supported");
        let err = split_model
            .prepare_inference(Precision::Bf16x3)
            .expect_err("bf16x3 must fail without bf16 units");
        assert!(err.to_string().contains(&why), "{err} / {why}");
        return;
    }
    split_model
        .prepare_inference(Precision::Bf16x3)
        .expect("bf16x3");
    assert_eq!(
        split_model.frame_encoder.precision(),
        Some(Precision::Bf16x3)
    );
    let mut bf16_model = tiny(tmp.path());
    bf16_model.prepare_inference(Precision::Bf16).expect("bf16");
    let (a, b, _) = against_f32(tmp.path(), &mut split_model, 2);
    let (a2, c, _) = against_f32(tmp.path(), &mut bf16_model, 2);
    assert_eq!(a, a2, "f32 is deterministic");
    let (d_split, d_bf16) = (max_abs_diff(&a, &b), max_abs_diff(&a, &c));
    assert!(
        d_split > 0.0,
        "bf16x3 gave f32's bits: its path did not run"
    );
    assert!(
        d_split * 100.0 < d_bf16 && d_split < 1e-4,
        "bf16x3 differs from f32 by {d_split} (bf16 by {d_bf16})"
    );
}

#[test]
fn int8_runs_on_onednn_and_stays_close_to_f32() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut int8_model = tiny(tmp.path());
    // CI installs oneDNN (libdnnl2), so int8 must run; it needs nothing of the CPU.
    adapt2reward::model::onednn::f32_support().expect("oneDNN must be installed");
    int8_model.prepare_inference(Precision::Int8).expect("int8");
    assert_eq!(int8_model.frame_encoder.precision(), Some(Precision::Int8));
    let backend = int8_model
        .frame_encoder
        .inference_backend()
        .expect("backend");
    assert!(backend.starts_with("oneDNN"), "{backend}");
    let (a, b, data) = against_f32(tmp.path(), &mut int8_model, 2);
    let d = max_abs_diff(&a, &b);
    assert!(
        d > 0.0,
        "int8 gave bit-identical rewards: the int8 path did not run"
    );
    assert!(d < 2e-2, "int8 differs from f32 by {d}");
    // Integer sums: the same frames give the same bits again.
    assert_eq!(rewards(&mut int8_model, data), b);
}

#[test]
fn a_batch_scores_each_request_as_alone_and_encodes_shared_frames_once() {
    batch_matches_alone(Precision::F32);
    batch_matches_alone(Precision::Int8);
    if cpu_has_bf16() {
        batch_matches_alone(Precision::Bf16);
        batch_matches_alone(Precision::Bf16x3);
    }
}

fn batch_matches_alone(precision: Precision) {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny(tmp.path());
    model.prepare_inference(precision).expect("precision");
    let t = model.config.frames;
    let per = 3 * model.config.image_height * model.config.image_width;
    let a = frames(&model, 3 * t, 3);
    // The second request repeats the first request's first trajectory, and holds one frame
    // twice.
    let mut b = frames(&model, 2 * t, 4);
    b[..t * per].copy_from_slice(&a[..t * per]);
    let (f0, f1) = b.split_at_mut((t + 1) * per);
    f1[..per].copy_from_slice(&f0[t * per..(t + 1) * per]);
    let alone_a = model
        .score("closing drawer", &images(&model, a.clone()))
        .expect("a");
    let alone_b = model
        .score("waving at the camera", &images(&model, b.clone()))
        .expect("b");
    let requests = [
        BatchRequest {
            instruction: "closing drawer",
            images: &a,
        },
        BatchRequest {
            instruction: "waving at the camera",
            images: &b,
        },
    ];
    let passes = model.video_pass_count();
    let (results, stats) = model.score_batch(&requests, &|_| false).expect("batch");
    // Both requests' trajectories went through the temporal encoder in one pass.
    assert_eq!(model.video_pass_count() - passes, 1);
    assert_eq!(stats.requests, 2);
    assert_eq!(stats.frames, 5 * t);
    assert_eq!(stats.unique_frames, 5 * t - t - 1);
    let got_a = results[0].as_ref().expect("a scored").as_ref().expect("ok");
    let got_b = results[1].as_ref().expect("b scored").as_ref().expect("ok");
    for (x, y) in got_a.iter().zip(&alone_a).chain(got_b.iter().zip(&alone_b)) {
        assert!(
            (x.reward - y.reward).abs() < 1e-5,
            "{precision}: {} batched vs {} alone",
            x.reward,
            y.reward
        );
        assert_eq!(
            x.success_probability.is_some(),
            y.success_probability.is_some()
        );
    }
    assert_eq!((got_a.len(), got_b.len()), (3, 2));
    // A cancelled request is left out; a malformed one fails alone.
    let bad = vec![0f32; per + 1];
    let requests = [
        BatchRequest {
            instruction: "closing drawer",
            images: &a,
        },
        BatchRequest {
            instruction: "closing drawer",
            images: &bad,
        },
        BatchRequest {
            instruction: "closing drawer",
            images: &b,
        },
    ];
    let (results, stats) = model.score_batch(&requests, &|i| i == 2).expect("batch");
    assert_eq!((stats.requests, stats.frames), (1, 3 * t));
    assert!(results[0].as_ref().is_some_and(|r| r.is_ok()));
    assert!(results[1].as_ref().is_some_and(|r| r.is_err()));
    assert!(results[2].is_none());
}

#[test]
fn a_batch_stops_between_chunks_once_every_caller_is_gone() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny(tmp.path());
    model.config.max_batch_frames = 1;
    let t = model.config.frames;
    let a = frames(&model, 10 * t, 7);
    let requests = [BatchRequest {
        instruction: "closing drawer",
        images: &a,
    }];
    // The caller goes away after the third check: the pass must stop there, not after all
    // 10·T one-frame chunks.
    let checks = std::cell::Cell::new(0usize);
    let cancelled = |_: usize| {
        checks.set(checks.get() + 1);
        checks.get() > 3
    };
    let outcome = model.score_batch(&requests, &cancelled);
    assert!(
        outcome.is_err(),
        "a pass whose callers are gone must not finish"
    );
    assert!(
        checks.get() <= 5,
        "{} checks: the pass ran on",
        checks.get()
    );
}

#[test]
fn many_small_requests_share_one_temporal_pass_and_large_ones_run_in_blocks() {
    use adapt2reward::model::batch::TEMPORAL_BLOCK_ROWS;
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny_at_views(tmp.path(), "1,0.5");
    let t = model.config.frames;
    let per = 3 * model.config.image_height * model.config.image_width;
    // 16 requests of one trajectory at two views (each frame's views side by side).
    let data: Vec<Vec<f32>> = (0..16).map(|k| frames(&model, 2 * t, 10 + k)).collect();
    let requests: Vec<BatchRequest<'_>> = data
        .iter()
        .map(|d| BatchRequest {
            instruction: "closing drawer",
            images: d,
        })
        .collect();
    let passes = model.video_pass_count();
    let (results, _) = model.score_batch(&requests, &|_| false).expect("batch");
    assert_eq!(
        model.video_pass_count() - passes,
        1,
        "16 requests, one pass"
    );
    for (d, r) in data.iter().zip(&results) {
        let got = r.as_ref().expect("scored").as_ref().expect("ok");
        let alone = batch_alone(&mut model, d);
        assert!((got[0].reward - alone[0].reward).abs() < 1e-5);
    }
    // One request of more trajectory-views than a block holds runs in ceil(groups / block)
    // passes, each trajectory with its own score.
    let block = TEMPORAL_BLOCK_ROWS / (t * model.config.temporal.positions_per_frame());
    let n = block; // trajectories: 2n trajectory-views, so two passes
    let big = frames(&model, n * 2 * t, 99);
    let passes = model.video_pass_count();
    let (results, _) = model
        .score_batch(
            &[BatchRequest {
                instruction: "closing drawer",
                images: &big,
            }],
            &|_| false,
        )
        .expect("big");
    assert_eq!(model.video_pass_count() - passes, 2);
    let got = results[0].as_ref().expect("scored").as_ref().expect("ok");
    assert_eq!(got.len(), n);
    for j in [0, n / 2 - 1, n / 2, n - 1] {
        let one = &big[j * 2 * t * per..(j + 1) * 2 * t * per];
        let alone = batch_alone(&mut model, one);
        assert!(
            (got[j].reward - alone[0].reward).abs() < 1e-5,
            "trajectory {j}: {} in blocks, {} alone",
            got[j].reward,
            alone[0].reward
        );
    }
}

#[test]
fn a_batch_whose_callers_left_during_the_frame_pass_skips_the_temporal_encoder() {
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny(tmp.path());
    let t = model.config.frames;
    let data = frames(&model, 2 * t, 5);
    let requests = [BatchRequest {
        instruction: "closing drawer",
        images: &data,
    }];
    // Asked once when the batch is gathered and once before the frame pass's one chunk; gone
    // from the third question on, i.e. once the frames are encoded.
    let asked = std::cell::Cell::new(0);
    let cancelled = |_| {
        asked.set(asked.get() + 1);
        asked.get() > 2
    };
    let passes = model.video_pass_count();
    let (results, stats) = model.score_batch(&requests, &cancelled).expect("batch");
    assert_eq!(stats.unique_frames, 2 * t, "the frames were encoded");
    assert!(results[0].is_none(), "a caller that left gets nothing");
    assert_eq!(model.video_pass_count(), passes, "no temporal pass");
}

#[test]
fn test_time_views_score_each_view_and_average() {
    use adapt2reward::input::InputBuilder;
    use adapt2reward::preprocess::FrameRef;
    use adapt2reward::views::Views;
    let tmp = tempfile::tempdir().expect("tmp");
    let mut model = tiny_at_views(tmp.path(), "1,0.5");
    let t = model.config.frames;
    // 3 trajectories of 9 raw 40x30 frames with structure off-centre, so the views differ.
    let (w, h, n) = (40u32, 30u32, 9usize);
    let videos: Vec<Vec<Vec<u8>>> = (0..3u32)
        .map(|v| {
            (0..n as u32)
                .map(|f| {
                    (0..w * h * 3)
                        .map(|i| ((i / 3 % w) * (3 + v) + (i / 3 / w) * (5 + f) + i % 3 * 40) as u8)
                        .collect()
                })
                .collect()
        })
        .collect();
    let fill = |input: &InputBuilder| -> Vec<f32> {
        let mut buf = input.buffer(videos.len() * input.slots());
        for (video, slots) in videos
            .iter()
            .zip(buf.chunks_exact_mut(input.trajectory_len()))
        {
            let raw = |k: usize| {
                Ok(FrameRef::Raw {
                    width: w,
                    height: h,
                    rgb: &video[k],
                })
            };
            input.fill_trajectory(n, raw, slots).expect("fill");
        }
        buf
    };
    let both = InputBuilder::new(&model.config);
    assert_eq!((both.views().len(), both.slots()), (2, 2 * t));
    let data = fill(&both);
    let requests = [BatchRequest {
        instruction: "closing drawer",
        images: &data,
    }];
    let (results, stats) = model.score_batch(&requests, &|_| false).expect("batch");
    // Every picked frame went through the encoder once per view.
    assert_eq!(stats.frames, videos.len() * t * 2);
    let got = results[0].as_ref().expect("scored").as_ref().expect("ok");
    assert_eq!(got.len(), videos.len());
    let alone: Vec<Vec<adapt2reward::TrajectoryScore>> = [1.0, 0.5]
        .iter()
        .map(|&z| {
            let one = both.with_views(Views::single(z).expect("view"));
            let imgs = images(&model, fill(&one));
            model.score("closing drawer", &imgs).expect("score")
        })
        .collect();
    for (j, g) in got.iter().enumerate() {
        let (a, b) = (&alone[0][j], &alone[1][j]);
        assert!(
            (a.reward - b.reward).abs() > 1e-4,
            "the views score alike: {}",
            a.reward
        );
        assert!((g.reward - (a.reward + b.reward) / 2.0).abs() < 1e-5);
        assert!((g.similarity - (a.similarity + b.similarity) / 2.0).abs() < 1e-5);
        let (pa, pb, pg) = (
            a.success_probability.expect("p"),
            b.success_probability.expect("p"),
            g.success_probability.expect("p"),
        );
        assert!((pg - (pa + pb) / 2.0).abs() < 1e-5);
    }
    // One view alone is exactly the single-view score.
    let one = [alone[0][0].clone()];
    assert_eq!(adapt2reward::TrajectoryScore::mean(&one), alone[0][0]);
    // A buffer of whole frames but not whole views is refused.
    let short = vec![0f32; t * 3 * model.config.image_height * model.config.image_width];
    let requests = [BatchRequest {
        instruction: "closing drawer",
        images: &short,
    }];
    let (results, _) = model.score_batch(&requests, &|_| false).expect("batch");
    let err = results[0]
        .as_ref()
        .expect("answered")
        .as_ref()
        .expect_err("refused");
    assert!(err.to_string().contains("2 views"), "{err}");
}
