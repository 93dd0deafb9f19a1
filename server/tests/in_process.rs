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

fn args(model: &Path, extra: &[&str]) -> ServerArgs {
    let mut argv = vec![
        "a2r-server",
        "--model-dir",
        model.to_str().expect("utf-8 path"),
        "--precision",
        "f32",
        "--shutdown-grace-seconds",
        "10",
    ];
    argv.extend_from_slice(extra);
    ServerArgs::parse_from(argv)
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

/// A 56x42 RGB video of `frames` frames.
fn video(frames: usize) -> Video {
    packed(frames, 1)
}

/// A client certificate and its key (PEM).
type Pem<'a> = (&'a [u8], &'a [u8]);

/// A server running in this process on loopback, with its tiny model.
struct InProcess {
    addr: String,
    /// The metrics endpoint, where the test bound it.
    metrics_addr: Option<String>,
    client: RewardClient,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), ServeError>>,
    _tmp: tempfile::TempDir,
}

impl InProcess {
    /// Starts `run` (metrics off), or `run_with_metrics` on a listener of the test's, and waits
    /// for SERVING.
    async fn start(with_metrics: bool) -> InProcess {
        Self::start_with(with_metrics, &[]).await
    }

    /// As `start_with` for a server whose health needs a token: waits for SERVING with the
    /// first `--auth-tokens` value.
    async fn start_protected(extra: &[&str]) -> InProcess {
        let token = extra
            .iter()
            .position(|a| *a == "--auth-tokens")
            .and_then(|i| extra.get(i + 1))
            .expect("--auth-tokens given");
        Self::launch(false, extra, Some(token), None).await
    }

    /// As `start`, with more server flags.
    async fn start_with(with_metrics: bool, extra: &[&str]) -> InProcess {
        Self::launch(with_metrics, extra, None, None).await
    }

    /// A server with TLS flags, and a client that trusts `ca` (and shows `identity`).
    async fn start_tls(extra: &[&str], ca: &[u8], identity: Option<Pem<'_>>) -> InProcess {
        Self::launch(false, extra, None, Some((ca, identity))).await
    }

    async fn launch(
        with_metrics: bool,
        extra: &[&str],
        token: Option<&str>,
        tls: Option<(&[u8], Option<Pem<'_>>)>,
    ) -> InProcess {
        let tmp = tempfile::tempdir().expect("tmp");
        let model = tiny(tmp.path());
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
        let addr = listener.local_addr().expect("addr").to_string();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let shutdown = async {
            let _ = stopped.await;
        };
        let mut a = args(&model, extra);
        let (task, metrics_addr) = if with_metrics {
            let m = TcpListener::bind("127.0.0.1:0")
                .await
                .expect("bind metrics");
            let maddr = m.local_addr().expect("addr").to_string();
            let run = a2r_server::run_with_metrics(listener, Some(m), shutdown, a);
            (tokio::spawn(run), Some(maddr))
        } else {
            a.metrics_addr = a2r_server::config::MetricsAddr(None);
            (tokio::spawn(a2r_server::run(listener, shutdown, a)), None)
        };
        let mut client = match tls {
            Some((ca, identity)) => {
                RewardClient::connect_lazy_tls(&addr, ca, Some("localhost"), identity)
                    .expect("TLS client")
            }
            None => RewardClient::connect_lazy(&addr).expect("client"),
        };
        if let Some(t) = token {
            client = client.with_token(t).expect("token");
        }
        client
            .wait_for_health(Duration::from_secs(60))
            .await
            .expect("SERVING");
        if token.is_some() {
            client = RewardClient::connect_lazy(&addr).expect("anonymous client");
        }
        InProcess {
            addr,
            metrics_addr,
            client,
            stop,
            task,
            _tmp: tmp,
        }
    }

    /// Completes the shutdown future and checks that `run` returns Ok.
    async fn shutdown(self) {
        self.stop.send(()).expect("server still running");
        let ended = tokio::time::timeout(Duration::from_secs(30), self.task)
            .await
            .expect("run returns after shutdown")
            .expect("run task");
        assert!(ended.is_ok(), "{ended:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_serves_until_its_shutdown_future_completes() {
    let server = InProcess::start(false).await;
    let addr = server.addr.clone();
    let mut c = server.client.clone();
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
    still_scores(&c).await;

    server.shutdown().await;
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
        a2r_server::run(listener, std::future::pending::<()>(), args(&model, &[])),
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

/// `GET /metrics` over plain HTTP/1.1: the exposition text.
async fn scrape(addr: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr)
        .await
        .expect("metrics port");
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .expect("request");
    let mut out = String::new();
    s.read_to_string(&mut out).await.expect("response");
    assert!(out.starts_with("HTTP/1.1 200"), "{out}");
    out
}

/// The value of the sample `name` (with its labels, exactly as exposed), 0 when absent.
fn sample(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or(0.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_what_the_calls_did() {
    let server = InProcess::start(true).await;
    let metrics_addr = server.metrics_addr.clone().expect("metrics listener");
    let mut c = server.client.clone();
    let before = scrape(&metrics_addr).await;
    assert!(
        before.contains(r#"a2r_model_info{model_id="a2r-tiny-untrained-seed3""#),
        "{before}"
    );
    assert_eq!(sample(&before, "a2r_trajectories_scored_total"), 0.0);

    // Two calls with one instruction (3 trajectories, T = 4 each), one with a new
    // instruction, one bad call.
    c.score("closing drawer", &[video(8), video(12)])
        .await
        .expect("score");
    c.score("closing drawer", &[video(6)]).await.expect("score");
    c.score("opening a door", &[video(6)]).await.expect("score");
    let bad = ScoreRequest {
        instruction: String::new(),
        trajectories: vec![video(4).to_trajectory()],
        request_id: String::new(),
    };
    c.raw()
        .score_trajectories(bad)
        .await
        .expect_err("empty instruction");

    let after = scrape(&metrics_addr).await;
    let ok = r#"a2r_requests_total{rpc="ScoreTrajectories",code="Ok"}"#;
    let bad = r#"a2r_requests_total{rpc="ScoreTrajectories",code="InvalidArgument"}"#;
    assert_eq!(sample(&after, ok), 3.0, "{after}");
    assert_eq!(sample(&after, bad), 1.0, "{after}");
    assert_eq!(sample(&after, "a2r_trajectories_scored_total"), 4.0);
    assert_eq!(sample(&after, "a2r_frames_scored_total"), 16.0);
    assert_eq!(sample(&after, "a2r_compute_seconds_count"), 3.0);
    assert_eq!(sample(&after, "a2r_queue_seconds_count"), 3.0);
    assert_eq!(sample(&after, "a2r_batch_requests_count"), 3.0);
    assert_eq!(sample(&after, "a2r_batch_frames_sum"), 16.0);
    // "closing drawer" was warmed at start-up: hits for both of its calls; the new
    // instruction misses once.
    assert_eq!(sample(&after, "a2r_text_cache_hits_total"), 2.0, "{after}");
    assert_eq!(
        sample(&after, "a2r_text_cache_misses_total"),
        1.0,
        "{after}"
    );
    assert_eq!(sample(&after, "a2r_in_flight_requests"), 0.0);
    assert_eq!(sample(&after, "a2r_queued_jobs"), 0.0);

    server.shutdown().await;
}

/// The server still scores a call after what came before.
async fn still_scores(c: &RewardClient) {
    let mut c = c.clone();
    let scores = c.score("closing drawer", &[video(5)]).await.expect("score");
    assert_eq!(scores.len(), 1);
}

/// A packed 56x42 video of `frames` frames whose bytes vary with `seed`.
fn packed(frames: usize, seed: u8) -> Video {
    let (h, w) = (42, 56);
    let data = (0..frames * h * w * 3)
        .map(|i| (i as u8).wrapping_mul(seed))
        .collect();
    Video::Packed {
        frames,
        height: h,
        width: w,
        data,
    }
}

fn request(videos: &[Video]) -> ScoreRequest {
    ScoreRequest {
        instruction: "closing drawer".into(),
        trajectories: videos.iter().map(Video::to_trajectory).collect(),
        request_id: String::new(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_memory_budget_bounds_what_calls_hold_and_refuses_the_rest() {
    // 4 MiB: a trajectory's model input is 4 x 3 x 42 x 56 f32 = 113 KiB, a 60-frame packed
    // trajectory's message 423 KiB.
    let budget: u64 = 4 << 20;
    let server = InProcess::start_with(true, &["--memory-budget-bytes", &budget.to_string()]).await;
    let metrics = server.metrics_addr.clone().expect("metrics");
    let c = server.client.clone();

    // A message larger than the whole budget is refused while it is received.
    // Three 300-frame trajectories: a 6.1 MiB message.
    let big = request(&[packed(300, 3)]);
    let big = ScoreRequest {
        trajectories: [
            big.trajectories.clone(),
            big.trajectories.clone(),
            big.trajectories,
        ]
        .concat(),
        ..big
    };
    let err = c
        .raw()
        .score_trajectories(big)
        .await
        .expect_err("over budget");
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("memory budget"), "{}", err.message());

    // A small message whose model input alone passes the budget: refused before any work.
    let many: Vec<Video> = (0..40).map(|i| packed(1, i)).collect();
    let err = c
        .raw()
        .score_trajectories(request(&many))
        .await
        .expect_err("input over budget");
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert!(
        err.message().contains("this call (40 trajectories) needs"),
        "{}",
        err.message()
    );

    // Many concurrent calls of about 1.3 MiB each: every one is scored or refused with the
    // reason (none lost), the budget is never passed, and it is all given back.
    let mut calls = Vec::new();
    for i in 0..12u8 {
        let mut raw = c.raw();
        let req = request(&[packed(60, i + 1), packed(60, i + 2), packed(60, i + 3)]);
        calls.push(tokio::spawn(
            async move { raw.score_trajectories(req).await },
        ));
    }
    let (mut ok, mut refused) = (0, 0);
    for call in calls {
        match call.await.expect("task") {
            Ok(r) => {
                assert_eq!(r.into_inner().scores.len(), 3);
                ok += 1;
            }
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                assert!(s.message().contains("memory budget"), "{}", s.message());
                refused += 1;
            }
        }
    }
    assert_eq!(ok + refused, 12);
    assert!(ok >= 1, "no call fitted the budget");
    let text = scrape(&metrics).await;
    assert_eq!(sample(&text, "a2r_memory_budget_bytes"), budget as f64);
    assert_eq!(sample(&text, "a2r_memory_in_use_bytes"), 0.0, "{text}");
    let peak = sample(&text, "a2r_memory_in_use_peak_bytes");
    assert!(peak > 0.0 && peak <= budget as f64, "peak {peak}");
    assert!(sample(&text, "a2r_memory_budget_rejections_total") >= 2.0);
    // Health and the next call still answer.
    assert_eq!(
        c.health().await.expect("health"),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    still_scores(&c).await;
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_tokens_guard_the_reward_rpcs_and_leave_probes_open() {
    let server = InProcess::start_with(false, &["--auth-tokens", "s3cret-one, s3cret-two"]).await;
    // start_with waited for SERVING without a token: health stays open.
    let anonymous = server.client.clone();
    let mut c = anonymous.clone();
    let err = c.info().await.expect_err("no token");
    match err {
        a2r_client::ClientError::Status(s) => {
            assert_eq!(s.code(), Code::Unauthenticated, "{s:?}");
            assert!(s.message().contains("Bearer"), "{}", s.message());
        }
        other => panic!("expected UNAUTHENTICATED, got {other:?}"),
    }
    let mut wrong = anonymous.clone().with_token("s3cret-on").expect("token");
    let err = wrong
        .score("closing drawer", &[video(4)])
        .await
        .expect_err("wrong");
    assert!(err.to_string().contains("not accepted"), "{err}");
    for t in ["s3cret-one", "s3cret-two"] {
        let mut ok = anonymous.clone().with_token(t).expect("token");
        assert_eq!(
            ok.score("closing drawer", &[video(4)])
                .await
                .expect(t)
                .len(),
            1
        );
    }
    server.shutdown().await;

    // Health and reflection too, when asked.
    let guarded =
        InProcess::start_protected(&["--auth-tokens", "s3cret-one", "--auth-protect-health"]).await;
    match guarded.client.health().await {
        Err(a2r_client::ClientError::Status(s)) => {
            assert_eq!(s.code(), Code::Unauthenticated, "{s:?}")
        }
        other => panic!("health should need a token now, got {other:?}"),
    }
    let ok = guarded
        .client
        .clone()
        .with_token("s3cret-one")
        .expect("token");
    assert_eq!(
        ok.health().await.expect("health"),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    guarded.shutdown().await;

    // A tokens file that cannot protect the server stops it from starting.
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny(tmp.path());
    let empty = tmp.path().join("tokens");
    std::fs::write(&empty, "# none yet\n").expect("write");
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let empty = empty.to_str().expect("utf-8").to_string();
    let res = a2r_server::run(
        listener,
        std::future::pending::<()>(),
        args(
            &model,
            &["--auth-tokens-file", &empty, "--metrics-addr", "off"],
        ),
    )
    .await;
    match res {
        Err(ServeError::StartUp(msg)) => assert!(msg.contains("holds no token"), "{msg}"),
        other => panic!("expected a start-up error, got {other:?}"),
    }
}

/// A test CA and, signed by it, a server certificate for localhost/127.0.0.1 and a client
/// certificate, made with the openssl command line: (ca.pem, server.pem, server.key,
/// client.pem, client.key) in `dir`.
fn make_certs(dir: &Path) {
    let run = |args: &[&str]| {
        let out = std::process::Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .expect("run openssl");
        assert!(
            out.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let ec = [
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
    ];
    run(&[
        &["req", "-x509"][..],
        &ec,
        &[
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
            "-subj",
            "/CN=a2r test CA",
            "-days",
            "2",
        ],
    ]
    .concat());
    for (name, ext) in [
        ("server", "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n"),
        ("client", "basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n"),
    ] {
        std::fs::write(dir.join(format!("{name}.ext")), ext).expect("ext");
        let (key, csr, pem, extf) = (format!("{name}.key"), format!("{name}.csr"), format!("{name}.pem"), format!("{name}.ext"));
        run(&[&["req"][..], &ec, &["-keyout", &key, "-out", &csr, "-subj", &format!("/CN={name}")]].concat());
        run(&["x509", "-req", "-in", &csr, "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", &pem, "-days", "2", "-extfile", &extf]);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_mutual_tls_with_a_certificate_made_in_the_test() {
    let tmp = tempfile::tempdir().expect("tmp");
    make_certs(tmp.path());
    let p = |f: &str| tmp.path().join(f).to_str().expect("utf-8").to_string();
    let read = |f: &str| std::fs::read(tmp.path().join(f)).expect("pem");
    let (cert, key, ca) = (p("server.pem"), p("server.key"), p("ca.pem"));

    // TLS: a client that trusts the CA scores; a plaintext client gets nowhere.
    let server = InProcess::start_tls(
        &["--tls-cert", &cert, "--tls-key", &key],
        &read("ca.pem"),
        None,
    )
    .await;
    let mut tls = server.client.clone();
    assert_eq!(
        tls.score("closing drawer", &[video(4)])
            .await
            .expect("score over TLS")
            .len(),
        1
    );
    let mut plain = RewardClient::connect_lazy(&server.addr).expect("client");
    plain.retry = a2r_client::RetryPolicy::none();
    assert!(plain.info().await.is_err(), "a plaintext call was answered");
    server.shutdown().await;

    // Mutual TLS: only a client with a certificate from the CA gets in.
    let flags = [
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--tls-client-ca",
        &ca,
    ];
    let (client_pem, client_key) = (read("client.pem"), read("client.key"));
    let server =
        InProcess::start_tls(&flags, &read("ca.pem"), Some((&client_pem, &client_key))).await;
    let mut with_cert = server.client.clone();
    assert_eq!(
        with_cert
            .score("closing drawer", &[video(4)])
            .await
            .expect("mTLS")
            .len(),
        1
    );
    let mut without =
        RewardClient::connect_lazy_tls(&server.addr, &read("ca.pem"), Some("localhost"), None)
            .expect("client");
    without.retry = a2r_client::RetryPolicy::none();
    assert!(
        without.info().await.is_err(),
        "a client without a certificate was answered"
    );
    server.shutdown().await;
}

/// With `--pipeline-frames 8` (2 trajectories of the tiny model's T = 4), a request of 7
/// trajectories is preprocessed and scored in 4 pieces, each trajectory's score the one it
/// gets alone, in request order; a bad frame in a later piece is refused naming its
/// trajectory by its index in the request.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_request_is_scored_in_pieces_with_its_own_scores_in_order() {
    let server = InProcess::start_with(true, &["--pipeline-frames", "8"]).await;
    let metrics_addr = server.metrics_addr.clone().expect("metrics listener");
    let mut c = server.client.clone();
    let videos: Vec<Video> = (0..7).map(|i| packed(12, 3 + 2 * i as u8)).collect();
    let before = sample(&scrape(&metrics_addr).await, "a2r_pipeline_pieces_total");
    let resp = c
        .raw()
        .score_trajectories(request(&videos))
        .await
        .expect("score")
        .into_inner();
    let pieces = sample(&scrape(&metrics_addr).await, "a2r_pipeline_pieces_total") - before;
    assert_eq!(pieces, 4.0, "7 trajectories in pieces of 2");
    let meta = resp.metadata.expect("metadata");
    assert_eq!(meta.batch_frames, 28, "every piece's frames counted");
    assert_eq!(resp.scores.len(), 7);
    for (i, v) in videos.iter().enumerate() {
        let alone = c
            .score("closing drawer", std::slice::from_ref(v))
            .await
            .expect("alone");
        let d = (alone[0].reward - resp.scores[i].reward).abs();
        assert!(
            d < 1e-5,
            "trajectory {i}: {} alone, {} in pieces",
            alone[0].reward,
            resp.scores[i].reward
        );
    }
    // The rewards differ between trajectories (the order check is not between equals).
    assert!(resp
        .scores
        .iter()
        .any(|s| (s.reward - resp.scores[0].reward).abs() > 1e-4));

    let mut bad = request(&videos);
    bad.trajectories[5] = Trajectory {
        frames: vec![
            Frame {
                image: Some(frame::Image::Encoded(b"not an image".to_vec())),
            };
            4
        ],
        packed: None,
    };
    let err = c
        .raw()
        .score_trajectories(bad)
        .await
        .expect_err("bad frame");
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(
        err.message().starts_with("trajectory 5, frame"),
        "{}",
        err.message()
    );
    still_scores(&server.client).await;
    server.shutdown().await;
}
