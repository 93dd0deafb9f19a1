//! The server library in-process (no child process): `a2r_server::run` on a loopback listener
//! with a tiny random-weight model (mechanics only) serves until its shutdown future
//! completes, maps bad input to INVALID_ARGUMENT naming the frame, and turns a model that
//! cannot load into a start-up error naming the file.
use std::path::Path;
use std::time::Duration;

use a2r_client::proto::{frame, Frame, ScoreRequest, Trajectory};
use a2r_client::{RewardClient, Video};
use a2r_server::{ServeError, ServerArgs};
use adapt2reward::init::{init_model, BackboneSource};
use clap::Parser;
use tokio::net::TcpListener;
use tonic::Code;

/// A request whose field 1 (`instruction`, a proto `string`) holds `instruction` as raw bytes.
#[derive(Clone, PartialEq, prost::Message)]
struct RawInstruction {
    #[prost(bytes = "vec", tag = "1")]
    instruction: Vec<u8>,
}

/// A generic gRPC client to `addr`, ready for a call.
async fn grpc_to(addr: &str) -> tonic::client::Grpc<tonic::transport::Channel> {
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .expect("endpoint")
        .connect()
        .await
        .expect("connect");
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.expect("ready");
    grpc
}

/// Calls `method` of the reward service with a request carrying arbitrary instruction bytes.
async fn raw_call(addr: &str, method: &str, instruction: &[u8]) -> tonic::Status {
    let mut grpc = grpc_to(addr).await;
    let path = format!("/adapt2reward.v1.RewardService/{method}");
    let path = http::uri::PathAndQuery::try_from(path).expect("path");
    let codec =
        tonic_prost::ProstCodec::<RawInstruction, a2r_client::proto::ScoreResponse>::default();
    let msg = RawInstruction {
        instruction: instruction.to_vec(),
    };
    grpc.unary(tonic::Request::new(msg), path, codec)
        .await
        .expect_err("a message that does not decode")
}

/// As `raw_call`, one message on `StreamScores`: the error the stream ends with.
async fn raw_stream(addr: &str, instruction: &[u8]) -> tonic::Status {
    let mut grpc = grpc_to(addr).await;
    let path = http::uri::PathAndQuery::from_static("/adapt2reward.v1.RewardService/StreamScores");
    let codec =
        tonic_prost::ProstCodec::<RawInstruction, a2r_client::proto::ScoreResponse>::default();
    let msg = RawInstruction {
        instruction: instruction.to_vec(),
    };
    let req = tonic::Request::new(tokio_stream::iter(vec![msg]));
    match grpc.streaming(req, path, codec).await {
        Err(status) => status,
        Ok(resp) => resp
            .into_inner()
            .message()
            .await
            .expect_err("a message that does not decode"),
    }
}

fn args(model: &Path) -> ServerArgs {
    ServerArgs::parse_from([
        "a2r-server",
        "--model-dir",
        model.to_str().expect("utf-8 path"),
        "--precision",
        "f32",
        "--shutdown-grace-seconds",
        "10",
    ])
}

fn tiny(dir: &Path) -> std::path::PathBuf {
    let out = dir.join("tiny");
    init_model(
        &out,
        BackboneSource::Tiny,
        &["closing drawer".into()],
        3,
        None,
    )
    .expect("tiny model");
    out
}

/// A 56x42 RGB video of `frames` frames whose brightness grows with the frame index.
fn video(frames: usize) -> Video {
    let (h, w) = (42, 56);
    let data = (0..frames)
        .flat_map(|t| std::iter::repeat_n((t * 4) as u8, h * w * 3))
        .collect();
    Video::Packed {
        frames,
        height: h,
        width: w,
        data,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_serves_until_its_shutdown_future_completes() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny(tmp.path());
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let addr = listener.local_addr().expect("addr").to_string();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(a2r_server::run(
        listener,
        async {
            let _ = stopped.await;
        },
        args(&model),
    ));

    let mut c = RewardClient::connect_lazy(&addr).expect("client");
    c.wait_for_health(Duration::from_secs(60))
        .await
        .expect("SERVING");
    let info = c.info().await.expect("info");
    assert_eq!(info.model_id, "a2r-tiny-untrained-seed3");
    assert_eq!(info.precision, "f32");

    let scores = c
        .score("closing drawer", &[video(60), video(9)])
        .await
        .expect("score");
    assert_eq!(scores.len(), 2);
    assert!(scores.iter().all(|s| s.reward.is_finite()));
    assert!(scores[0].success_probability.is_some());

    // A JPEG cut off in its image data (which the image decoder alone would fill in and
    // score) is bad input naming its trajectory and frame.
    let jpeg = {
        let img =
            image::RgbImage::from_fn(56, 42, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 9]));
        let mut buf = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut buf),
            image::ImageFormat::Jpeg,
        )
        .expect("jpeg");
        buf
    };
    let whole = Frame {
        image: Some(frame::Image::Encoded(jpeg.clone())),
    };
    let cut = Frame {
        image: Some(frame::Image::Encoded(jpeg[..jpeg.len() * 2 / 3].to_vec())),
    };
    let req = ScoreRequest {
        instruction: "closing drawer".into(),
        trajectories: vec![
            video(4).to_trajectory(),
            Trajectory {
                frames: vec![whole.clone(), whole.clone(), cut, whole],
                packed: None,
            },
        ],
        request_id: String::new(),
    };
    let err = c
        .raw()
        .score_trajectories(req)
        .await
        .expect_err("truncated jpeg");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(
        err.message()
            .starts_with("trajectory 1, frame 2: truncated JPEG"),
        "{}",
        err.message()
    );

    // A message that does not decode (an instruction that is not UTF-8) is bad input too, not
    // an INTERNAL error, on the unary call and on the stream.
    let err = raw_call(&addr, "ScoreTrajectories", b"\xff\xfe closing").await;
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(
        err.message().contains("failed to decode Protobuf message"),
        "{}",
        err.message()
    );
    let err = raw_stream(&addr, b"\xff\xfe closing").await;
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(
        err.message().contains("failed to decode Protobuf message"),
        "{}",
        err.message()
    );
    // The server still answers.
    assert_eq!(
        c.score("closing drawer", &[video(5)])
            .await
            .expect("score")
            .len(),
        1
    );

    stop.send(()).expect("server still running");
    let ended = tokio::time::timeout(Duration::from_secs(30), server)
        .await
        .expect("run returns after shutdown")
        .expect("run task");
    assert!(ended.is_ok(), "{ended:?}");
    // The port is closed once run has returned.
    assert!(tokio::net::TcpStream::connect(&addr).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_that_cannot_load_is_a_start_up_error_naming_the_file() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny(tmp.path());
    let weights = model.join("frame_encoder.safetensors");
    std::fs::write(&weights, b"not safetensors").expect("corrupt the weights");
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let res = tokio::time::timeout(
        Duration::from_secs(60),
        a2r_server::run(listener, std::future::pending::<()>(), args(&model)),
    )
    .await
    .expect("start-up ends");
    match res {
        Err(ServeError::StartUp(msg)) => {
            assert!(msg.contains("frame_encoder.safetensors"), "{msg}")
        }
        other => panic!("expected a start-up error, got {other:?}"),
    }
}
