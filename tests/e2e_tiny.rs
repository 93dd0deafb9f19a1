//! End-to-end tests of the real server on an ephemeral port with a tiny random-weight model
//! (mechanics only): every RPC through the real Rust client, reflection, every bad-input case
//! with its status code and message, start-up failures on bad weights, shutdown.
mod common;

use std::time::Duration;

use a2r_client::proto::{frame, Frame, PackedFrames, RawImage, ScoreRequest, Trajectory};
use a2r_client::{RewardClient, Video};
use common::{moving_square, png_frame, rt, serving_client, tiny_model, ServerProc};
use tonic::Code;

fn packed_traj(v: &Video) -> Trajectory {
    v.to_trajectory()
}

#[test]
fn rpcs_scores_and_stream() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 7);
    // f32: the exact-equality checks below compare one rollout scored in different batches.
    let server = ServerProc::start(&model, &["--precision", "f32"]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        let info = c.info().await.expect("info");
        assert_eq!(info.model_id, "a2r-tiny-untrained-seed7");
        assert_eq!(info.precision, "f32");
        assert!(!info.adapter_trained);
        assert_eq!(info.frames_per_trajectory, 4);
        assert_eq!((info.image_width, info.image_height), (56, 42));
        assert_eq!(
            info.failure_prompt_instructions,
            vec!["closing drawer", "opening drawer"]
        );
        assert_eq!(info.content_hash.len(), 64);
        let limits = info.limits.expect("limits");
        // The default limits take 300 rollouts of 4 raw 180x120 frames in one message.
        assert!(limits.max_message_bytes >= 300 * 4 * 180 * 120 * 3 + 1_000_000);
        assert!(limits.max_trajectories_per_request >= 300);

        let videos: Vec<Video> = (0..3).map(|i| moving_square(60, 40 * i)).collect();
        let batch = c
            .score_batch("closing drawer", &videos)
            .await
            .expect("score");
        assert_eq!(batch.scores.len(), 3);
        for s in &batch.scores {
            assert!(s.reward.is_finite() && s.reward.abs() <= 1.0 + 1e-5);
            let p = s
                .success_probability
                .expect("pool instruction has a probability");
            assert!((0.0..=1.0).contains(&p));
            assert_eq!(s.failure_similarities.len(), 3);
        }
        assert_ne!(
            batch.scores[0].reward, batch.scores[1].reward,
            "reward must depend on the video"
        );
        assert_eq!(batch.model_id, "a2r-tiny-untrained-seed7");
        // Order: each alone gives the same score as in the batch.
        for (i, v) in videos.iter().enumerate() {
            let alone = c
                .score("closing drawer", std::slice::from_ref(v))
                .await
                .expect("score");
            assert!((alone[0].reward - batch.scores[i].reward).abs() < 1e-5);
        }
        // Client-side sampling equals server-side sampling of all 60 frames.
        c.sample_client_side = false;
        let all = c
            .score("closing drawer", &videos)
            .await
            .expect("score all frames");
        for (a, b) in all.iter().zip(&batch.scores) {
            assert!((a.reward - b.reward).abs() < 1e-5);
        }
        // Encoded PNG frames give the same score as the raw frames.
        let png = Video::Encoded((0..60).map(|t| png_frame(&videos[0], t)).collect());
        let s_png = c.score("closing drawer", &[png]).await.expect("png");
        assert!((s_png[0].reward - batch.scores[0].reward).abs() < 1e-5);
        // An instruction without a pool: no probability, no failure similarities.
        let other = c
            .score("wiping the table", &videos[..1])
            .await
            .expect("score");
        assert!(other[0].success_probability.is_none());
        assert!(other[0].failure_similarities.is_empty());

        // StreamScores: answers in order, request ids echoed.
        let reqs: Vec<ScoreRequest> = (0..3)
            .map(|i| ScoreRequest {
                instruction: if i == 1 {
                    "opening drawer".into()
                } else {
                    "closing drawer".into()
                },
                trajectories: vec![packed_traj(&videos[i].sampled(4))],
                request_id: format!("req-{i}"),
            })
            .collect();
        let mut raw = c.raw();
        let mut stream = raw
            .stream_scores(tokio_stream::iter(reqs))
            .await
            .expect("stream")
            .into_inner();
        let mut got = Vec::new();
        while let Some(r) = stream.message().await.expect("stream message") {
            got.push(r);
        }
        assert_eq!(
            got.iter()
                .map(|r| r.request_id.as_str())
                .collect::<Vec<_>>(),
            vec!["req-0", "req-1", "req-2"]
        );
        assert!((got[0].scores[0].reward - batch.scores[0].reward).abs() < 1e-5);
        assert!((got[2].scores[0].reward - batch.scores[2].reward).abs() < 1e-5);
    });
}

#[test]
fn reflection_lists_services_in_both_versions() {
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient as V1;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest as M1;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse as R1;
    use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient as V1a;
    use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest as M1a;
    use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse as R1a;
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 1);
    let server = ServerProc::start(&model, &[]);
    rt().block_on(async {
        let _ = serving_client(&server.addr).await;
        let url = format!("http://{}", server.addr);
        let channel = tonic::transport::Endpoint::from_shared(url)
            .expect("url")
            .connect()
            .await
            .expect("connect");
        let mut v1 = V1::new(channel.clone());
        let req = tonic_reflection::pb::v1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(M1::ListServices(String::new())),
        };
        let mut resp = v1
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .expect("v1")
            .into_inner();
        let Some(R1::ListServicesResponse(list)) = resp
            .message()
            .await
            .expect("msg")
            .and_then(|m| m.message_response)
        else {
            panic!("no list response")
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for want in [
            "adapt2reward.v1.RewardService",
            "grpc.health.v1.Health",
            "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection",
        ] {
            assert!(
                names.iter().any(|n| n == want),
                "v1 list lacks {want}: {names:?}"
            );
        }
        let mut va = V1a::new(channel);
        let req = tonic_reflection::pb::v1alpha::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(M1a::FileContainingSymbol(
                "adapt2reward.v1.RewardService".into(),
            )),
        };
        let mut resp = va
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .expect("v1alpha")
            .into_inner();
        let Some(R1a::FileDescriptorResponse(fd)) = resp
            .message()
            .await
            .expect("msg")
            .and_then(|m| m.message_response)
        else {
            panic!("no file descriptor response")
        };
        assert!(!fd.file_descriptor_proto.is_empty());
    });
}

fn raw_frame(w: u32, h: u32, bytes: usize) -> Frame {
    Frame {
        image: Some(frame::Image::Raw(RawImage {
            width: w,
            height: h,
            rgb8: vec![7; bytes],
        })),
    }
}

fn encoded(bytes: Vec<u8>) -> Frame {
    Frame {
        image: Some(frame::Image::Encoded(bytes)),
    }
}

/// A `w`x`h` image encoded as `format`.
fn image_bytes(w: u32, h: u32, format: image::ImageFormat) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 77]));
    let mut buf = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut buf), format)
        .expect("encode");
    buf
}

#[test]
fn bad_inputs_get_invalid_argument_and_the_server_stays_up() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 2);
    let server = ServerProc::start(
        &model,
        &[
            "--max-trajectories",
            "3",
            "--max-frames-per-trajectory",
            "10",
            "--max-frames-per-request",
            "20",
            "--max-frame-side",
            "500",
            "--max-message-bytes",
            "2000000",
        ],
    );
    rt().block_on(async {
        let c = serving_client(&server.addr).await;
        let mut raw = c.raw();
        let good = Trajectory {
            frames: vec![raw_frame(20, 10, 600)],
            packed: None,
        };
        let req = |instruction: &str, trajectories: Vec<Trajectory>| ScoreRequest {
            instruction: instruction.into(),
            trajectories,
            request_id: String::new(),
        };
        let one = |f: Frame| Trajectory {
            frames: vec![f],
            packed: None,
        };
        let packed = |frames: u32, height: u32, width: u32, bytes: usize| Trajectory {
            frames: vec![],
            packed: Some(PackedFrames {
                frames,
                height,
                width,
                rgb8: vec![3; bytes],
            }),
        };
        let png = image_bytes(40, 30, image::ImageFormat::Png);
        let jpeg = image_bytes(160, 120, image::ImageFormat::Jpeg);
        let cases: Vec<(&str, ScoreRequest, Code, &str)> = vec![
            (
                "empty instruction",
                req("  ", vec![good.clone()]),
                Code::InvalidArgument,
                "instruction is empty",
            ),
            (
                "no trajectories",
                req("closing drawer", vec![]),
                Code::InvalidArgument,
                "no trajectories",
            ),
            (
                "trajectory without frames",
                req(
                    "closing drawer",
                    vec![
                        good.clone(),
                        Trajectory {
                            frames: vec![],
                            packed: None,
                        },
                    ],
                ),
                Code::InvalidArgument,
                "trajectory 1: has no frames",
            ),
            (
                "raw size mismatch",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![raw_frame(20, 10, 599)],
                        packed: None,
                    }],
                ),
                Code::InvalidArgument,
                "trajectory 0, frame 0: raw frame of 20x10 needs 600 bytes of RGB8, got 599",
            ),
            (
                "packed size mismatch",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![],
                        packed: Some(PackedFrames {
                            frames: 2,
                            height: 10,
                            width: 20,
                            rgb8: vec![0; 1000],
                        }),
                    }],
                ),
                Code::InvalidArgument,
                "packed buffer of shape (T=2, H=10, W=20) needs 1200 bytes of RGB8, got 1000",
            ),
            (
                "undecodable image",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![
                            raw_frame(20, 10, 600),
                            Frame {
                                image: Some(frame::Image::Encoded(b"GIF89a-nope".to_vec())),
                            },
                        ],
                        packed: None,
                    }],
                ),
                Code::InvalidArgument,
                "trajectory 0, frame 1:",
            ),
            (
                "frame without image",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![Frame { image: None }],
                        packed: None,
                    }],
                ),
                Code::InvalidArgument,
                "frame has neither",
            ),
            (
                "frame over the size limit",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![raw_frame(600, 2, 3600)],
                        packed: None,
                    }],
                ),
                Code::InvalidArgument,
                "exceeds the limit of 500 pixels per side",
            ),
            (
                "too many trajectories",
                req("closing drawer", vec![good.clone(); 4]),
                Code::InvalidArgument,
                "4 trajectories, more than the limit of 3",
            ),
            (
                "too many frames in a trajectory",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![raw_frame(20, 10, 600); 11],
                        packed: None,
                    }],
                ),
                Code::InvalidArgument,
                "has 11 frames, more than the limit of 10",
            ),
            (
                "too many frames in the request",
                req(
                    "closing drawer",
                    vec![
                        Trajectory {
                            frames: vec![raw_frame(20, 10, 600); 8],
                            packed: None
                        };
                        3
                    ],
                ),
                Code::InvalidArgument,
                "limit of 20 frames in all",
            ),
            (
                "frames and packed both set",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![raw_frame(20, 10, 600)],
                        packed: Some(PackedFrames {
                            frames: 1,
                            height: 10,
                            width: 20,
                            rgb8: vec![0; 600],
                        }),
                    }],
                ),
                Code::InvalidArgument,
                "has both `frames` and `packed`",
            ),
            (
                "zero-width raw frame",
                req("closing drawer", vec![one(raw_frame(0, 10, 0))]),
                Code::InvalidArgument,
                "frame has zero size (0x10)",
            ),
            (
                "zero-height raw frame",
                req("closing drawer", vec![one(raw_frame(20, 0, 0))]),
                Code::InvalidArgument,
                "frame has zero size (20x0)",
            ),
            (
                "raw frame with too many bytes",
                req("closing drawer", vec![one(raw_frame(20, 10, 601))]),
                Code::InvalidArgument,
                "needs 600 bytes of RGB8, got 601",
            ),
            (
                "raw frame far larger than its bytes",
                req("closing drawer", vec![one(raw_frame(500, 500, 10))]),
                Code::InvalidArgument,
                "raw frame of 500x500 needs 750000 bytes of RGB8, got 10",
            ),
            (
                "packed trajectory of zero frames",
                req("closing drawer", vec![packed(0, 10, 20, 0)]),
                Code::InvalidArgument,
                "trajectory 0: has no frames",
            ),
            (
                "packed frames over the side limit",
                req("closing drawer", vec![packed(1, 2, 600, 3600)]),
                Code::InvalidArgument,
                "packed frames: frame of 600x2 exceeds the limit of 500 pixels per side",
            ),
            (
                "packed buffer too long",
                req("closing drawer", vec![packed(2, 10, 20, 1300)]),
                Code::InvalidArgument,
                "needs 1200 bytes of RGB8, got 1300",
            ),
            (
                "packed zero-width frames",
                req("closing drawer", vec![packed(2, 10, 0, 0)]),
                Code::InvalidArgument,
                "frame has zero size",
            ),
            (
                "empty encoded frame",
                req("closing drawer", vec![one(encoded(Vec::new()))]),
                Code::InvalidArgument,
                "encoded frame is empty",
            ),
            (
                "PNG signature only",
                req("closing drawer", vec![one(encoded(png[..8].to_vec()))]),
                Code::InvalidArgument,
                "trajectory 0, frame 0: undecodable Png image",
            ),
            (
                "PNG cut before its end",
                req(
                    "closing drawer",
                    vec![one(encoded(png[..png.len() - 20].to_vec()))],
                ),
                Code::InvalidArgument,
                "truncated PNG",
            ),
            (
                "JPEG cut in its image data",
                req(
                    "closing drawer",
                    vec![one(encoded(jpeg[..jpeg.len() * 3 / 4].to_vec()))],
                ),
                Code::InvalidArgument,
                "truncated JPEG",
            ),
            (
                "JPEG start marker then junk",
                req(
                    "closing drawer",
                    vec![one(encoded(b"\xff\xd8\xff\xe0 junk".to_vec()))],
                ),
                Code::InvalidArgument,
                "trajectory 0, frame 0:",
            ),
            (
                "a BMP image",
                req(
                    "closing drawer",
                    vec![one(encoded(
                        b"BM\x46\0\0\0\0\0\0\0\x36\0\0\0(\0\0\0".to_vec(),
                    ))],
                ),
                Code::InvalidArgument,
                "PNG or JPEG",
            ),
            (
                "PNG over the side limit (from its header)",
                req(
                    "closing drawer",
                    vec![one(encoded(image_bytes(600, 2, image::ImageFormat::Png)))],
                ),
                Code::InvalidArgument,
                "frame of 600x2 exceeds the limit of 500 pixels per side",
            ),
            (
                "bad frame in the second trajectory",
                req(
                    "closing drawer",
                    vec![good.clone(), one(raw_frame(20, 10, 5))],
                ),
                Code::InvalidArgument,
                "trajectory 1, frame 0:",
            ),
            (
                "bad frame the model would not sample",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: (0..9)
                            .map(|i| {
                                if i == 7 {
                                    raw_frame(20, 10, 1)
                                } else {
                                    raw_frame(20, 10, 600)
                                }
                            })
                            .collect(),
                        packed: None,
                    }],
                ),
                Code::InvalidArgument,
                "trajectory 0, frame 7:",
            ),
            (
                "instruction of tabs and newlines",
                req("\t\n ", vec![good.clone()]),
                Code::InvalidArgument,
                "instruction is empty",
            ),
            (
                "oversized message",
                req(
                    "closing drawer",
                    vec![Trajectory {
                        frames: vec![raw_frame(400, 400, 480_000); 5],
                        packed: None,
                    }],
                ),
                Code::OutOfRange,
                "message",
            ),
        ];
        assert!(cases.len() >= 30, "{} cases", cases.len());
        for (name, request, code, needle) in cases {
            let err = raw.score_trajectories(request).await.expect_err(name);
            assert_eq!(err.code(), code, "{name}: {err:?}");
            assert!(
                err.message().contains(needle),
                "{name}: message {:?} lacks {needle:?}",
                err.message()
            );
        }
        // Still up and scoring.
        let ok = raw
            .score_trajectories(req("closing drawer", vec![good]))
            .await
            .expect("good request after bad ones");
        assert_eq!(ok.into_inner().scores.len(), 1);
        assert_eq!(
            c.health().await.expect("health"),
            tonic_health::pb::health_check_response::ServingStatus::Serving
        );
    });
}

fn rewrite_adapter(model: &std::path::Path, drop_key: Option<&str>, reshape_key: Option<&str>) {
    use candle_core::{Device, Tensor};
    let path = model.join("adapter.safetensors");
    let mut tensors = candle_core::safetensors::load(&path, &Device::Cpu).expect("load");
    if let Some(k) = drop_key {
        tensors.remove(k).expect("key present");
    }
    if let Some(k) = reshape_key {
        let t = tensors.get(k).expect("key").flatten_all().expect("flat");
        let n = t.dim(0).expect("dim");
        let t = Tensor::cat(&[&t, &t], 0)
            .expect("cat")
            .reshape((2, n))
            .expect("reshape");
        tensors.insert(k.to_string(), t);
    }
    candle_core::safetensors::save(&tensors, &path).expect("save");
    // Keep the manifest's hash true, so that the key check (not the hash check) fires.
    let manifest_path = model.join("model.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest_path).expect("read"))
            .expect("json");
    m["files"]["adapter"]["sha256"] =
        serde_json::Value::String(adapt2reward::weights::sha256_file(&path).expect("sha"));
    std::fs::write(
        &manifest_path,
        serde_json::to_string_pretty(&m).expect("json"),
    )
    .expect("write");
}

fn expect_startup_failure(model: &std::path::Path, needles: &[&str]) {
    let mut server = ServerProc::spawn(model, &[], false);
    let status = server.wait_exit(Duration::from_secs(60));
    assert!(!status.success(), "server must not start");
    let log = server.log_text();
    for n in needles {
        assert!(log.contains(n), "start-up error lacks {n:?}:\n{log}");
    }
}

#[test]
fn bad_weights_stop_startup_naming_file_and_key() {
    let tmp = tempfile::tempdir().expect("tmp");
    // Missing key.
    let m = tiny_model(tmp.path(), 11);
    rewrite_adapter(&m, Some("video_proj.weight"), None);
    expect_startup_failure(
        &m,
        &["adapter.safetensors", "missing key `video_proj.weight`"],
    );
    // Wrong shape.
    let m = tiny_model(tmp.path(), 12);
    rewrite_adapter(&m, None, Some("text_proj.bias"));
    expect_startup_failure(&m, &["adapter.safetensors", "`text_proj.bias`", "shape"]);
    // Corrupt file (hash no longer matches the manifest).
    let m = tiny_model(tmp.path(), 13);
    let f = m.join("frame_encoder.safetensors");
    let mut bytes = std::fs::read(&f).expect("read");
    let n = bytes.len();
    bytes[n - 5] ^= 0xff;
    std::fs::write(&f, bytes).expect("write");
    expect_startup_failure(&m, &["frame_encoder.safetensors", "sha256 mismatch"]);
    // Unexpected key.
    let m = tiny_model(tmp.path(), 14);
    {
        use candle_core::{Device, Tensor};
        let path = m.join("adapter.safetensors");
        let mut t = candle_core::safetensors::load(&path, &Device::Cpu).expect("load");
        t.insert(
            "stray.weight".into(),
            Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).expect("zeros"),
        );
        candle_core::safetensors::save(&t, &path).expect("save");
    }
    rewrite_adapter(&m, None, None);
    expect_startup_failure(
        &m,
        &["adapter.safetensors", "unexpected key `stray.weight`"],
    );
}

#[test]
fn sigterm_exits_cleanly() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 3);
    let mut server = ServerProc::start(&model, &[]);
    rt().block_on(async {
        let _ = serving_client(&server.addr).await;
    });
    server.sigterm();
    let st = server.wait_exit(Duration::from_secs(30));
    assert!(st.success(), "exit status {st}:\n{}", server.log_text());
    assert!(server.log_text().contains("drained"));
}

#[test]
fn concurrent_requests_share_a_frame_encoder_batch_and_shared_frames_are_encoded_once() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 11);
    // A long batching window, so that the concurrent requests below surely meet.
    let server = ServerProc::start(&model, &["--batch-max-wait-ms", "400"]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        let info = c.info().await.expect("info");
        assert!(
            info.precision == "f32" || info.precision == "bf16",
            "{}",
            info.precision
        );
        let t = info.frames_per_trajectory;
        // Alone: one request, its own batch; two identical trajectories are encoded once.
        let v = moving_square(12, 3);
        let alone = c
            .score_batch("closing drawer", &[v.clone(), v.clone()])
            .await
            .expect("score");
        let m = &alone.metadata[0];
        assert_eq!((m.batch_requests, m.batch_frames), (1, 2 * t));
        assert_eq!(m.batch_unique_frames, t);
        assert!((alone.scores[0].reward - alone.scores[1].reward).abs() < 1e-6);

        // Six concurrent single-rollout requests, different instructions.
        let videos: Vec<Video> = (0..6).map(|i| moving_square(12, 20 * i as u8)).collect();
        let calls = videos.iter().enumerate().map(|(i, v)| {
            let mut c = c.clone();
            let v = v.clone();
            let instr = if i % 2 == 0 {
                "closing drawer"
            } else {
                "opening drawer"
            };
            async move { c.score_batch(instr, &[v]).await.expect("score") }
        });
        let answers = futures::future::join_all(calls).await;
        let most = answers
            .iter()
            .map(|a| a.metadata[0].batch_requests)
            .max()
            .unwrap_or(0);
        assert!(
            most >= 2,
            "no two of six concurrent requests shared a batch"
        );
        // Each answer is the request's own: the same as scoring it alone.
        for (i, (a, v)) in answers.iter().zip(&videos).enumerate() {
            let instr = if i % 2 == 0 {
                "closing drawer"
            } else {
                "opening drawer"
            };
            let own = c
                .score(instr, std::slice::from_ref(v))
                .await
                .expect("alone");
            // f32 matmuls round differently with the batch's row count (at 1e-7); in bf16 such
            // a difference can flip a rounding, so a reward may move in the 4th decimal.
            let tol = if info.precision == "bf16" { 2e-3 } else { 1e-5 };
            let d = (own[0].reward - a.scores[0].reward).abs();
            assert!(
                d < tol,
                "request {i}: {} alone vs {} batched",
                own[0].reward,
                a.scores[0].reward
            );
        }
    });
}

#[test]
fn without_onednn_the_server_serves_in_f32_and_says_why() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 12);
    let missing = tmp.path().join("no-such-libdnnl.so.2");
    let missing = missing.to_str().expect("utf8");
    let server = ServerProc::start_with_env(&model, &[], &[("A2R_DNNL_LIBRARY", missing)]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        assert_eq!(c.info().await.expect("info").precision, "f32");
        let scores = c
            .score("closing drawer", &[moving_square(8, 1)])
            .await
            .expect("score");
        assert!(scores[0].reward.is_finite());
    });
    let log = server.log_text();
    assert!(
        log.contains("bf16 unavailable") && log.contains(missing),
        "no reason logged:\n{log}"
    );
    // Without the library the f32 layers run on candle's ops, and the log says so.
    assert!(
        log.contains("backend=\"candle\"") || log.contains("backend=candle"),
        "{log}"
    );
}

#[test]
fn without_onednn_an_int8_server_serves_in_f32_and_says_why() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 12);
    let missing = tmp.path().join("no-such-libdnnl.so.2");
    let missing = missing.to_str().expect("utf8");
    let server = ServerProc::start_with_env(
        &model,
        &["--precision", "int8"],
        &[("A2R_DNNL_LIBRARY", missing)],
    );
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        assert_eq!(c.info().await.expect("info").precision, "f32");
    });
    let log = server.log_text();
    assert!(
        log.contains("int8 unavailable") && log.contains(missing),
        "no reason logged:\n{log}"
    );
}

/// A server at `--precision precision` beside an f32 one on `model`: what it advertises, and
/// its rewards' |difference| from the f32 server's on three moving-square videos.
fn scored_beside_f32(model: &std::path::Path, precision: &str) -> (ServerProc, String, Vec<f32>) {
    let server = ServerProc::start(model, &["--precision", precision]);
    let f32_server = ServerProc::start(model, &["--precision", "f32"]);
    let videos: Vec<Video> = (0..3).map(|i| moving_square(12, 40 * i)).collect();
    let (advertised, d) = rt().block_on(async {
        let mut a = serving_client(&server.addr).await;
        let mut b = serving_client(&f32_server.addr).await;
        assert_eq!(b.info().await.expect("info").precision, "f32");
        let advertised = a.info().await.expect("info").precision;
        let ra = a.score("closing drawer", &videos).await.expect(precision);
        let rb = b.score("closing drawer", &videos).await.expect("f32");
        let d: Vec<f32> = ra
            .iter()
            .zip(&rb)
            .map(|(x, y)| (x.reward - y.reward).abs())
            .collect();
        (advertised, d)
    });
    (server, advertised, d)
}

#[test]
fn an_int8_server_says_so_and_scores_close_to_an_f32_one() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 12);
    let (int8, advertised, d) = scored_beside_f32(&model, "int8");
    // CI installs oneDNN, so int8 runs (it needs nothing of the CPU).
    assert_eq!(advertised, "int8");
    // A reward is a cosine; int8's error on the default model's held-out episodes is 1.8e-2
    // on average (README § Measured).
    assert!(d.iter().all(|&d| d < 5e-2), "int8 vs f32: {d:?}");
    assert!(
        d.iter().any(|&d| d > 0.0),
        "int8 gave f32's bits: it did not run"
    );
    let log = int8.log_text();
    assert!(log.contains("int8 frame encoder on oneDNN"), "{log}");
}

/// `--precision bf16x3` serves f32-accurate rewards where the CPU has bf16 units (advertised
/// as bf16x3), and f32 with the reason logged where it has not.
#[test]
fn a_bf16x3_server_gives_f32s_rewards_or_says_why_not() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 12);
    let has_bf16 = adapt2reward::model::onednn::bf16_support().is_ok();
    let (split, advertised, d) = scored_beside_f32(&model, "bf16x3");
    assert_eq!(advertised, if has_bf16 { "bf16x3" } else { "f32" });
    let d = d.iter().copied().fold(0f32, f32::max);
    // On the default model's 768 held-out episodes bf16x3's rewards are f32's to 9e-5 at
    // most (bf16's: 4.6e-2; README § Measured).
    assert!(d < 1e-4, "bf16x3 vs f32: {d}");
    let log = split.log_text();
    if has_bf16 {
        assert!(log.contains("bf16x3 frame encoder on oneDNN"), "{log}");
    } else {
        assert!(
            log.contains("bf16x3 unavailable"),
            "no reason logged:\n{log}"
        );
    }
}

/// A model set (`a2r set-reward`) to serve the success probability as its reward says so in
/// `GetModelInfo` and serves it; the similarity is in every score either way, and it stays
/// the reward of an instruction without a failure pool.
#[test]
fn a_success_probability_model_serves_it_as_the_reward_and_says_so() {
    use a2r_client::proto::RewardRule;
    let tmp = tempfile::tempdir().expect("tmp");
    let similarity = tiny_model(&tmp.path().join("similarity"), 12);
    let probability = tiny_model(&tmp.path().join("probability"), 12);
    let out = common::run_a2r([
        std::ffi::OsStr::new("set-reward"),
        "--reward".as_ref(),
        "success-probability".as_ref(),
        "--model-dir".as_ref(),
        probability.as_os_str(),
    ]);
    assert!(out.contains("similarity -> success-probability"), "{out}");
    let a = ServerProc::start(&similarity, &["--precision", "f32"]);
    let b = ServerProc::start(&probability, &["--precision", "f32"]);
    let videos: Vec<Video> = (0..3).map(|i| moving_square(12, 40 * i)).collect();
    rt().block_on(async {
        let mut ca = serving_client(&a.addr).await;
        let mut cb = serving_client(&b.addr).await;
        let (ia, ib) = (
            ca.info().await.expect("info"),
            cb.info().await.expect("info"),
        );
        assert_eq!(ia.reward(), RewardRule::Similarity);
        assert_eq!(ib.reward(), RewardRule::SuccessProbability);
        assert_ne!(
            ia.content_hash, ib.content_hash,
            "the rule is part of the model"
        );
        let sa = ca.score_batch("closing drawer", &videos).await.expect("a");
        let sb = cb.score_batch("closing drawer", &videos).await.expect("b");
        for (x, y) in sa.scores.iter().zip(&sb.scores) {
            assert_eq!(x.reward, x.similarity);
            let p = y.success_probability.expect("a pool instruction");
            assert_eq!(y.reward, p);
            assert_ne!(y.reward, y.similarity);
            // Same weights: the same two scores, only the reward differs.
            assert_eq!(y.similarity, x.similarity);
            assert_eq!(y.success_probability, x.success_probability);
        }
        let rewards: Vec<f32> = sb.scores.iter().map(|s| s.reward).collect();
        assert!(
            rewards.iter().all(|r| (0.0..=1.0).contains(r)),
            "{rewards:?}"
        );
        let unpooled = cb
            .score_batch("pushing cup from left to right", &videos)
            .await;
        for s in unpooled.expect("no pool").scores {
            assert_eq!(s.success_probability, None);
            assert_eq!(s.reward, s.similarity);
        }
    });
}

#[test]
fn the_rust_client_retries_through_a_server_killed_and_restarted() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 5);
    let mut first = ServerProc::start(&model, &["--precision", "f32"]);
    let addr = first.addr.clone();
    let videos: Vec<Video> = (0..2).map(|i| moving_square(12, 50 * i)).collect();
    rt().block_on(async {
        let mut patient = serving_client(&addr).await;
        patient.retry = a2r_client::RetryPolicy {
            attempts: 60,
            initial_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_millis(500),
            multiplier: 2.0,
        };
        let before = patient
            .score("closing drawer", &videos)
            .await
            .expect("score");
        let mut impatient = patient.clone();
        impatient.retry = a2r_client::RetryPolicy::none();

        first.child.kill().expect("SIGKILL"); // no drain: the port just goes away
        first.child.wait().expect("reaped");
        let err = impatient
            .score("closing drawer", &videos)
            .await
            .expect_err("nothing listens");
        match err {
            a2r_client::ClientError::Status(s) => {
                assert!(a2r_client::is_unreachable(&s), "{s:?}");
                assert!(
                    matches!(s.code(), Code::Unavailable | Code::Unknown),
                    "{s:?}"
                );
            }
            other => panic!("expected an unreachable server, got {other:?}"),
        }

        let videos2 = videos.clone();
        let call = tokio::spawn(async move { patient.score("closing drawer", &videos2).await });
        tokio::time::sleep(Duration::from_millis(800)).await;
        assert!(!call.is_finished(), "the call did not wait for the server");
        let second = ServerProc::start_at(&model, &addr, &["--precision", "f32"]);
        let after = tokio::time::timeout(Duration::from_secs(60), call)
            .await
            .expect("the retried call finishes")
            .expect("task")
            .expect("scored after the restart");
        for (a, b) in before.iter().zip(&after) {
            assert!(
                (a.reward - b.reward).abs() < 1e-6,
                "{} vs {}",
                a.reward,
                b.reward
            );
        }
        drop(second);
    });
}

#[test]
fn sigterm_under_load_finishes_in_flight_calls_and_refuses_new_ones() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 13);
    // A long batching window keeps the calls below in flight when SIGTERM arrives.
    let mut server = ServerProc::start(&model, &["--batch-max-wait-ms", "1500"]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        c.retry = a2r_client::RetryPolicy::none();
        c.info().await.expect("info");
        let calls: Vec<_> = (0..6u8)
            .map(|i| {
                let mut c = c.clone();
                tokio::spawn(async move {
                    c.score("closing drawer", &[moving_square(12, 30 * i)])
                        .await
                })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(400)).await;
        assert!(
            calls.iter().all(|h| !h.is_finished()),
            "calls finished before SIGTERM"
        );
        server.sigterm();
        tokio::time::sleep(Duration::from_millis(300)).await;
        // A new caller is refused: the server no longer accepts connections.
        let mut late = RewardClient::connect_lazy(&server.addr).expect("client");
        late.retry = a2r_client::RetryPolicy::none();
        match late.score("closing drawer", &[moving_square(12, 1)]).await {
            Err(a2r_client::ClientError::Status(s)) => {
                assert!(a2r_client::is_unreachable(&s), "{s:?}")
            }
            other => panic!("a call after SIGTERM was not refused: {other:?}"),
        }
        // Every call in flight at SIGTERM is answered.
        for h in calls {
            let scores = h.await.expect("task").expect("in-flight call answered");
            assert_eq!(scores.len(), 1);
        }
    });
    let st = server.wait_exit(Duration::from_secs(30));
    assert!(st.success(), "exit status {st}:\n{}", server.log_text());
    assert!(server.log_text().contains("drained"));
}

/// Test-time views end to end: `a2r set-views` writes the setting, `GetModelInfo` advertises
/// it, every picked frame goes through the encoder once per view (the batch metadata counts
/// them), and the scores are the means of what the model scores at each view alone.
#[test]
fn test_time_views_are_served_as_the_mean_of_their_views() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 13);
    let copies: Vec<std::path::PathBuf> = ["1,0.6", "1", "0.6"]
        .iter()
        .enumerate()
        .map(|(i, views)| {
            let dir = tmp.path().join(format!("views-{i}"));
            std::fs::create_dir_all(&dir).expect("dir");
            for f in std::fs::read_dir(&model).expect("model dir").flatten() {
                std::fs::copy(f.path(), dir.join(f.file_name())).expect("copy");
            }
            let said = common::run_a2r([
                "set-views".as_ref(),
                "--model-dir".as_ref(),
                dir.as_os_str(),
                "--views".as_ref(),
                std::ffi::OsStr::new(views),
            ]);
            assert!(said.contains(&format!("-> {views} ")), "{said}");
            dir
        })
        .collect();
    let videos: Vec<Video> = (0..3).map(|i| moving_square(10, 30 * i)).collect();
    let scored: Vec<(Vec<f64>, a2r_client::ScoreBatch)> = copies
        .iter()
        .map(|dir| {
            let server = ServerProc::start(dir, &["--precision", "f32"]);
            let (views, batch) = rt().block_on(async {
                let mut c = serving_client(&server.addr).await;
                let info = c.info().await.expect("info");
                let batch = c
                    .score_batch("closing drawer", &videos)
                    .await
                    .expect("score");
                (info.views, batch)
            });
            // The client CLI's `info` shows them too.
            let out = common::run_bin("a2r-client", ["--addr", &server.addr, "info"]);
            let json: serde_json::Value = serde_json::from_str(&out).expect("info json");
            assert_eq!(json["views"], serde_json::json!(views));
            (views, batch)
        })
        .collect();
    assert_eq!(scored[0].0, vec![1.0, 0.6]);
    assert_eq!(scored[1].0, vec![1.0]);
    assert_eq!(scored[2].0, vec![0.6]);
    let t = 4;
    assert_eq!(scored[0].1.metadata[0].batch_frames, 3 * t * 2);
    assert_eq!(scored[1].1.metadata[0].batch_frames, 3 * t);
    let (both, whole, centre) = (
        &scored[0].1.scores,
        &scored[1].1.scores,
        &scored[2].1.scores,
    );
    for ((b, w), c) in both.iter().zip(whole).zip(centre) {
        assert!((w.reward - c.reward).abs() > 1e-4, "the views score alike");
        assert!((b.reward - (w.reward + c.reward) / 2.0).abs() < 1e-5);
        let p = |s: &a2r_client::proto::TrajectoryScore| s.success_probability.expect("p");
        assert!((p(b) - (p(w) + p(c)) / 2.0).abs() < 1e-5);
    }
}
