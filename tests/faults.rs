//! Client faults against the real server (tiny model, ephemeral port): clients that give up
//! mid-request and mid-stream, a deadline that expires while the call is queued, a stream whose
//! client stops reading (back-pressure, nothing buffered without bound), and half-sent messages
//! written straight onto HTTP/2. After each,
//! the server answers the next caller with the same scores as before and has not panicked.
mod common;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use a2r_client::proto::reward_service_client::RewardServiceClient;
use a2r_client::proto::ScoreRequest;
use a2r_client::{RewardClient, Video};
use common::{
    deadline_passed, moving_square, rt_multi as rt, serving_client, tiny_model, ServerProc,
};
use tokio_stream::StreamExt;

async fn reference(c: &mut RewardClient, v: &Video) -> f32 {
    c.score("closing drawer", std::slice::from_ref(v))
        .await
        .expect("score")[0]
        .reward
}

fn assert_no_panic(server: &ServerProc) {
    let log = server.log_text();
    assert!(!log.contains("panicked"), "the server panicked:\n{log}");
}

fn request(v: &Video) -> ScoreRequest {
    ScoreRequest {
        instruction: "closing drawer".into(),
        trajectories: vec![v.to_trajectory()],
        ..Default::default()
    }
}

#[test]
fn clients_that_give_up_mid_request_and_mid_stream_cost_nothing() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 21);
    // A batching window keeps calls in flight long enough to be abandoned.
    let server = ServerProc::start(&model, &["--batch-max-wait-ms", "200"]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        let v = moving_square(16, 3);
        let before = reference(&mut c, &v).await;
        for _ in 0..10 {
            // Unary: the caller drops the call after 20 ms, while it waits in the batcher.
            let mut raw = c.raw();
            let call = raw.score_trajectories(c.request(request(&v)));
            assert!(tokio::time::timeout(Duration::from_millis(20), call)
                .await
                .is_err());
            // Stream: two requests sent, one answer read, then the caller goes away.
            let mut raw = c.raw();
            let msgs = tokio_stream::iter(vec![request(&v), request(&v)]);
            let mut answers = raw
                .stream_scores(c.request(msgs))
                .await
                .expect("stream")
                .into_inner();
            let first = answers.next().await.expect("an answer").expect("ok");
            assert_eq!(first.scores.len(), 1);
            drop(answers);
        }
        // The server still answers, with the same score.
        let after = reference(&mut c, &v).await;
        assert!((before - after).abs() < 1e-6, "{before} vs {after}");
    });
    assert_no_panic(&server);
}

#[test]
fn a_stream_whose_client_stops_reading_is_held_back_not_buffered() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 22);
    let server = ServerProc::start(&model, &[]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        // 253 KiB of raw frames per message: 2,000 of them would be 494 MiB.
        let v = moving_square(4, 5);
        let before = reference(&mut c, &v).await;
        let pulled = Arc::new(AtomicUsize::new(0));
        let total = 2000usize;
        let counter = pulled.clone();
        let req = request(&v);
        let msgs = tokio_stream::iter(0..total).map(move |_| {
            counter.fetch_add(1, Ordering::SeqCst);
            req.clone()
        });
        // A client that reads nothing: a receive window of 512 bytes holds a handful of
        // answers, and nothing else is read off the connection for this stream.
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr))
            .expect("endpoint")
            .initial_stream_window_size(512)
            .connect()
            .await
            .expect("connect");
        let mut raw = RewardServiceClient::new(channel);
        let answers = raw.stream_scores(msgs).await.expect("stream");
        // Never read the answers: the server's bounded queue fills, it stops reading, HTTP/2
        // flow control stops the client sending.
        tokio::time::sleep(Duration::from_secs(4)).await;
        let first = pulled.load(Ordering::SeqCst);
        tokio::time::sleep(Duration::from_secs(3)).await;
        let second = pulled.load(Ordering::SeqCst);
        assert!(
            first < 100,
            "{first} of {total} messages taken with nobody reading"
        );
        assert_eq!(
            first, second,
            "the client kept sending into a stalled stream"
        );
        // Meanwhile another caller is served, with the same score.
        let mut other = serving_client(&server.addr).await;
        let during = tokio::time::timeout(Duration::from_secs(30), reference(&mut other, &v))
            .await
            .expect("another caller is answered while the stream is stalled");
        assert!((before - during).abs() < 1e-6);
        // Reading again resumes the stream: answers keep coming, each the same score, and
        // the client is let send again.
        let mut answers = answers.into_inner();
        let resumed = tokio::time::timeout(Duration::from_secs(60), async {
            let mut read = 0;
            while pulled.load(Ordering::SeqCst) <= second + 10 {
                let a = answers.next().await.expect("answer").expect("ok");
                assert!((a.scores[0].reward - before).abs() < 1e-6);
                read += 1;
            }
            read
        })
        .await
        .expect("the stream resumes once its answers are read");
        assert!(resumed > 0);
    });
    assert_no_panic(&server);
    // The server never held the 512 MiB the client offered.
    let rss = common::rss_kib(server.child.id());
    assert!(rss < 400 * 1024, "server RSS {rss} KiB");
}

#[test]
fn a_deadline_that_expires_while_queued_drops_the_work_before_compute() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 24);
    // A 1.5 s batching window: a call with a 200 ms deadline expires while it waits in it.
    let server = ServerProc::start(&model, &["--batch-max-wait-ms", "1500"]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        let v = moving_square(8, 11);
        let before = reference(&mut c, &v).await;
        let mut req = c.request(request(&v));
        req.set_timeout(Duration::from_millis(200));
        let t0 = std::time::Instant::now();
        let err = c
            .raw()
            .score_trajectories(req)
            .await
            .expect_err("the deadline passes first");
        assert!(deadline_passed(err.code()), "{err:?}");
        assert!(
            t0.elapsed() < Duration::from_millis(1200),
            "{:?}",
            t0.elapsed()
        );
        // The queued job is skipped when its batch forms, never computed.
        assert!(
            server.wait_log(
                "skipping a job whose caller went away",
                Duration::from_secs(10)
            ),
            "{}",
            server.log_text()
        );
        let after = reference(&mut c, &v).await;
        assert!((before - after).abs() < 1e-6);
    });
    assert_no_panic(&server);
}

/// Sends `body` as the request body of `path` over a raw HTTP/2 connection, ending the stream
/// after it; returns the grpc-status of the answer (from the headers or the trailers).
async fn raw_call(addr: &str, path: &str, body: Vec<u8>, end: bool) -> Option<String> {
    let tcp = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let (h2, conn) = h2::client::handshake(tcp).await.expect("h2 handshake");
    tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut h2 = h2.ready().await.expect("ready");
    let req = http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .expect("request");
    let (resp, mut send) = h2.send_request(req, false).expect("send");
    send.send_data(body.into(), end).expect("data");
    if !end {
        // Half-sent and then gone: reset the stream instead of finishing it.
        tokio::time::sleep(Duration::from_millis(200)).await;
        send.send_reset(h2::Reason::CANCEL);
        return None;
    }
    let resp = tokio::time::timeout(Duration::from_secs(30), resp)
        .await
        .expect("an answer in time")
        .expect("response");
    if let Some(s) = resp.headers().get("grpc-status") {
        return Some(s.to_str().expect("ascii").to_string());
    }
    let mut body = resp.into_body();
    while let Some(chunk) = body.data().await {
        chunk.expect("data");
    }
    let trailers = body.trailers().await.expect("trailers").expect("some");
    trailers
        .get("grpc-status")
        .map(|s| s.to_str().expect("ascii").to_string())
}

#[test]
fn half_sent_messages_get_a_status_and_the_server_stays_up() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tiny_model(tmp.path(), 23);
    let server = ServerProc::start(&model, &[]);
    rt().block_on(async {
        let mut c = serving_client(&server.addr).await;
        let v = moving_square(8, 9);
        let before = reference(&mut c, &v).await;
        let unary = "/adapt2reward.v1.RewardService/ScoreTrajectories";
        let stream = "/adapt2reward.v1.RewardService/StreamScores";
        // A frame header announcing 1,000 bytes, followed by 10, then the end of the stream.
        let mut cut = vec![0u8, 0, 0, 0x03, 0xe8];
        cut.extend_from_slice(&[0x0a, 0x08, b'c', b'l', b'o', b's', b'i', b'n', b'g', b' ']);
        for path in [unary, stream] {
            let status = raw_call(&server.addr, path, cut.clone(), true).await;
            let code = status.expect("a grpc-status");
            assert_ne!(code, "0", "{path}: a truncated message was answered OK");
            // A body cut inside a message is the client's fault, not the server's.
            assert_eq!(
                code, "3",
                "{path}: grpc-status {code} for a truncated message"
            );
        }
        // Only part of the 5-byte frame header.
        let status = raw_call(&server.addr, unary, vec![0, 0, 0], true).await;
        assert_ne!(status.expect("a grpc-status"), "0");
        // Half a message, then the caller resets the stream.
        for path in [unary, stream] {
            assert!(raw_call(&server.addr, path, cut.clone(), false)
                .await
                .is_none());
        }
        let after = reference(&mut c, &v).await;
        assert!((before - after).abs() < 1e-6);
    });
    assert_no_panic(&server);
}
