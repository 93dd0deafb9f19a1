//! Tests on the real pretrained backbones (fetched by `a2r fetch-backbones`):
//! parity of the frame encoder with onnxruntime on the original ONNX graph, parity of the text
//! encoder with an independent numpy implementation, and the server end to end on the default
//! model (health transitions, scoring a 60-frame video, cancellation, draining on SIGTERM).
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use a2r_client::proto::ScoreRequest;
use a2r_client::{RewardClient, Video};
use adapt2reward::backbones::fetch::{BackboneFiles, DINO_WHEEL};
use adapt2reward::config::{FrameEncoderConfig, TextPooling};
use adapt2reward::model::frame_encoder::FrameEncoder;
use adapt2reward::model::layers::l2_normalize;
use adapt2reward::model::text_encoder::{TextEncoder, TextTokenizer, IGNORED_KEYS};
use adapt2reward::weights::CheckedWeights;
use candle_core::{Device, Tensor};
use common::{committed_model_dir, moving_square, rt_multi as rt, ServerProc};
use tonic_health::pb::health_check_response::ServingStatus;

fn backbones() -> (PathBuf, BackboneFiles) {
    let dir = adapt2reward::paths::backbones_dir();
    let files = BackboneFiles::read(&dir).unwrap_or_else(|e| {
        panic!(
            "no backbones in {} ({e}): run `a2r fetch-backbones` (CI does)",
            dir.display()
        )
    });
    (dir, files)
}

fn python() -> String {
    if let Ok(p) = std::env::var("A2R_PYTHON") {
        return p;
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if venv.is_file() {
        return venv.display().to_string();
    }
    "python3".into()
}

fn run_reference(script: &str, args: &[&str]) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scripts/reference")
        .join(script);
    let out = Command::new(python())
        .arg(&path)
        .args(args)
        .output()
        .expect("run python reference");
    assert!(
        out.status.success(),
        "{script} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn write_f32(path: &Path, v: &[f32]) {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).expect("write f32");
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .expect("read f32")
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += x as f64 * y as f64;
        aa += x as f64 * x as f64;
        bb += y as f64 * y as f64;
    }
    ab / (aa.sqrt() * bb.sqrt())
}

#[test]
fn frame_encoder_matches_onnxruntime_at_224() {
    let (dir, files) = backbones();
    let enc = CheckedWeights::open(&dir.join(&files.frame_encoder.file))
        .expect("open")
        .load(&Device::Cpu, &[], |vb| {
            FrameEncoder::load(&FrameEncoderConfig::dinov2_small(), 224, 224, vb)
        })
        .expect("load frame encoder");
    // Two inputs: a smooth colour pattern and seeded noise, normalised-range values.
    let n = 3 * 224 * 224;
    let mut input = Vec::with_capacity(2 * n);
    for i in 0..n {
        let (c, y, x) = (i / (224 * 224), (i / 224) % 224, i % 224);
        input.push(((x as f32 * 0.03 + c as f32).sin() + (y as f32 * 0.05).cos()) * 0.9);
    }
    let mut state = 12345u64;
    for _ in 0..n {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        input.push(((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0);
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let (inp, out) = (tmp.path().join("in.f32"), tmp.path().join("out.f32"));
    write_f32(&inp, &input);
    let wheel = dir.join("wheels").join(DINO_WHEEL.filename);
    run_reference(
        "dinov2_onnxruntime.py",
        &[
            wheel.to_str().expect("utf8"),
            inp.to_str().expect("utf8"),
            "2",
            out.to_str().expect("utf8"),
        ],
    );
    let reference = read_f32(&out);
    let x = Tensor::from_vec(input, (2, 3, 224, 224), &Device::Cpu).expect("tensor");
    let ours: Vec<f32> = enc
        .forward(&x)
        .expect("forward")
        .flatten_all()
        .expect("flat")
        .to_vec1()
        .expect("vec");
    assert_eq!(ours.len(), reference.len(), "token count (2 x 257 x 384)");
    let d = 384;
    let (mut min_cls, mut min_patch, mut max_abs) = (1f64, 1f64, 0f32);
    for (k, (a, b)) in ours.chunks(d).zip(reference.chunks(d)).enumerate() {
        let c = cosine(a, b);
        if k % 257 == 0 {
            min_cls = min_cls.min(c);
        } else {
            min_patch = min_patch.min(c);
        }
        for (x, y) in a.iter().zip(b) {
            max_abs = max_abs.max((x - y).abs());
        }
    }
    eprintln!(
        "DINOv2 parity vs onnxruntime @224: min cosine CLS {min_cls:.9} (1 - cos = {:.1e}), \
         patches {min_patch:.9} (1 - cos = {:.1e}), max |diff| {max_abs:.2e}",
        1.0 - min_cls,
        1.0 - min_patch
    );
    assert!(min_cls >= 0.9999, "CLS cosine {min_cls}");
    assert!(min_patch >= 0.9999, "patch cosine {min_patch}");
}

#[test]
fn text_encoder_matches_numpy_reference() {
    let (dir, files) = backbones();
    let cfg: adapt2reward::config::TextEncoderConfig = serde_json::from_str(
        &std::fs::read_to_string(dir.join(&files.text_config.file)).expect("config"),
    )
    .expect("config json");
    let weights = dir.join(&files.text_encoder.file);
    let enc = CheckedWeights::open(&weights)
        .expect("open")
        .load(&Device::Cpu, IGNORED_KEYS, |vb| TextEncoder::load(&cfg, vb))
        .expect("load text encoder");
    let tok_path = dir.join(&files.tokenizer.file);
    let tok = TextTokenizer::from_file(&tok_path, 128).expect("tokenizer");
    let sentences = [
        "a robot arm picks up the red cup",
        "the robot grasps a red mug",
        "close the drawer",
        "push the drawer shut",
        "poking cup so lightly that it doesn't or almost doesn't move",
        "Moving the handle of the faucet",
    ];
    let mut ours = Vec::new();
    for s in sentences {
        let ids = tok.encode(s).expect("encode");
        let emb = adapt2reward::model::text_encoder::splice_prompt(&enc, &ids, None, &Device::Cpu)
            .expect("embed");
        let h = enc.forward_embeds(&emb, None).expect("forward");
        let e =
            l2_normalize(&TextEncoder::pool(&h, TextPooling::Mean).expect("pool")).expect("norm");
        ours.extend(
            e.flatten_all()
                .expect("flat")
                .to_vec1::<f32>()
                .expect("vec"),
        );
    }
    let tmp = tempfile::tempdir().expect("tmp");
    let (js, out) = (tmp.path().join("s.json"), tmp.path().join("out.f32"));
    std::fs::write(&js, serde_json::to_string(&sentences).expect("json")).expect("write");
    run_reference(
        "minilm_numpy.py",
        &[
            weights.to_str().expect("utf8"),
            tok_path.to_str().expect("utf8"),
            js.to_str().expect("utf8"),
            out.to_str().expect("utf8"),
        ],
    );
    let reference = read_f32(&out);
    assert_eq!(ours.len(), reference.len());
    let max_abs = ours
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let row = |k: usize| &ours[k * 384..(k + 1) * 384];
    let (c01, c23) = (cosine(row(0), row(1)), cosine(row(2), row(3)));
    eprintln!("MiniLM parity vs numpy: max |diff| {max_abs:.2e}; cos(cup pair) {c01:.3}, cos(drawer pair) {c23:.3}");
    assert!(max_abs <= 1e-4, "max abs diff {max_abs}");
    // The sanity figures recorded in backbones.md.
    assert!((c01 - 0.768).abs() < 0.005, "{c01}");
    assert!((c23 - 0.855).abs() < 0.005, "{c23}");
}

async fn watch(addr: &str) -> tonic::Streaming<tonic_health::pb::HealthCheckResponse> {
    let ch = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("url")
        .connect()
        .await
        .expect("connect");
    tonic_health::pb::health_client::HealthClient::new(ch)
        .watch(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("watch")
        .into_inner()
}

async fn next_status(
    w: &mut tonic::Streaming<tonic_health::pb::HealthCheckResponse>,
) -> ServingStatus {
    let m = tokio::time::timeout(Duration::from_secs(120), w.message())
        .await
        .expect("health update in time")
        .expect("watch ok")
        .expect("watch open");
    ServingStatus::try_from(m.status).expect("status")
}

#[test]
fn default_model_serves_health_scores_cancels_and_drains() {
    let model = committed_model_dir();
    let mut server = ServerProc::start(&model, &[]);
    rt().block_on(async {
        // Health: NOT_SERVING while loading, then SERVING.
        let mut w = watch(&server.addr).await;
        assert_eq!(next_status(&mut w).await, ServingStatus::NotServing);
        assert_eq!(next_status(&mut w).await, ServingStatus::Serving);
        assert!(
            !server.log_text().contains("UNTRAINED"),
            "no untrained warning for the trained model"
        );

        let mut c = RewardClient::connect_lazy(&server.addr).expect("client");
        let info = c.info().await.expect("info");
        assert!(info.adapter_trained);
        assert_eq!(
            (
                info.image_width,
                info.image_height,
                info.frames_per_trajectory
            ),
            (112, 84, 4)
        );
        assert!(info
            .failure_prompt_instructions
            .iter()
            .any(|t| t == "closing drawer"));

        // A 60-frame 180x120 video, all frames sent, the server samples.
        c.sample_client_side = false;
        let videos = vec![moving_square(60, 0), moving_square(60, 90)];
        let s = c.score("closing drawer", &videos).await.expect("score");
        assert_eq!(s.len(), 2);
        // The default model serves the success probability as its reward (README, Results).
        assert_eq!(
            info.reward(),
            a2r_client::proto::RewardRule::SuccessProbability
        );
        for x in &s {
            assert!(x.similarity.is_finite() && x.similarity.abs() <= 1.0 + 1e-5);
            assert_eq!(Some(x.reward), x.success_probability);
            assert!((0.0..=1.0).contains(&x.reward));
            assert_eq!(x.failure_similarities.len(), 3);
        }
        assert_ne!(s[0].reward, s[1].reward);

        // Cancellation: a large call with a short deadline fails, and its work is dropped.
        // Small frames (quick to send), many of them (long to compute).
        let big: Vec<_> = (0..150)
            .map(|i| {
                Video::Packed {
                    frames: 4,
                    height: 14,
                    width: 14,
                    data: vec![i as u8; 4 * 14 * 14 * 3],
                }
                .to_trajectory()
            })
            .collect();
        let mut req = tonic::Request::new(ScoreRequest {
            instruction: "closing drawer".into(),
            trajectories: big,
            request_id: String::new(),
        });
        req.set_timeout(Duration::from_millis(400));
        let err = c.raw().score_trajectories(req).await.expect_err("deadline");
        assert!(common::deadline_passed(err.code()), "{err:?}");
        assert!(
            server.wait_log("caller went away", Duration::from_secs(120)),
            "the cancelled job was not dropped:\n{}",
            server.log_text()
        );
        assert!(
            !server.log_text().contains("scored trajectories=150"),
            "cancelled work was computed"
        );

        // Drain: a call in flight at SIGTERM completes; watchers see NOT_SERVING; exit 0.
        let before = server.log_text().matches("batch started").count();
        let mut c2 = c.clone();
        let inflight = tokio::spawn(async move {
            let v: Vec<Video> = (0..12).map(|i| moving_square(4, i as u8)).collect();
            c2.score("opening drawer", &v).await
        });
        let start = std::time::Instant::now();
        while server.log_text().matches("batch started").count() == before {
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "job never started:\n{}",
                server.log_text()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        server.sigterm();
        assert_eq!(next_status(&mut w).await, ServingStatus::NotServing);
        let res = inflight
            .await
            .expect("join")
            .expect("in-flight call completes during drain");
        assert_eq!(res.len(), 12);
    });
    let st = server.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "exit {st}:\n{}", server.log_text());
}
