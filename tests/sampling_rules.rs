//! End-to-end tests of a model with a non-default frame-sampling rule (tiny random weights,
//! mechanics only): `a2r init-model --frames T --sampling RULE` stores it, the server samples by
//! it and reports it in GetModelInfo, and the Rust client samples the same frames.
mod common;

use std::process::Command;
use std::time::Duration;

use a2r_client::proto::FrameSampling;
use a2r_client::{sample_indices, RewardClient, Video};
use adapt2reward::sampling::SamplingRule;
use common::{bin, moving_square, packed_parts, rt, ServerProc};

fn init_tiny(dir: &std::path::Path, extra: &[&str]) -> std::process::Output {
    Command::new(bin("a2r"))
        .args(["init-model", "--tiny", "--force", "--seed", "7", "--out"])
        .arg(dir)
        .args(extra)
        .output()
        .expect("run a2r init-model")
}

/// A copy of `v` (packed) with every frame outside `keep` blacked out.
fn only(v: &Video, keep: &[usize]) -> Video {
    let (frames, height, width, data) = packed_parts(v);
    let size = height * width * 3;
    let mut out = data.to_vec();
    for i in (0..frames).filter(|i| !keep.contains(i)) {
        out[i * size..(i + 1) * size].fill(0);
    }
    Video::Packed {
        frames,
        height,
        width,
        data: out,
    }
}

#[test]
fn a_model_with_another_rule_is_sampled_by_it_everywhere() {
    let cases = [
        (
            "segment-end",
            SamplingRule::SegmentEnd,
            FrameSampling::SegmentEnd,
            6,
        ),
        (
            "segment-middle-with-last",
            SamplingRule::SegmentMiddleWithLast,
            FrameSampling::SegmentMiddleWithLast,
            4,
        ),
    ];
    for (name, rule, proto, t) in cases {
        let tmp = tempfile::tempdir().expect("tmp");
        let model = tmp.path().join("tiny");
        let out = init_tiny(&model, &["--frames", &t.to_string(), "--sampling", name]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let manifest = adapt2reward::Manifest::read(&model).expect("manifest");
        assert_eq!(
            (manifest.config.frames, manifest.config.sampling),
            (t, rule)
        );

        let server = ServerProc::start(&model, &[]);
        rt().block_on(async {
            let mut c = RewardClient::connect_lazy(&server.addr).expect("client");
            c.wait_for_health(Duration::from_secs(60))
                .await
                .expect("SERVING");
            let info = c.info().await.expect("info");
            assert_eq!(info.sampling(), proto, "{name}");
            assert_eq!(info.frames_per_trajectory as usize, t);

            for n in [60usize, 1, 2, 7] {
                let v = moving_square(n, 3);
                c.sample_client_side = true;
                let sampled = c
                    .score("closing drawer", std::slice::from_ref(&v))
                    .await
                    .expect("score");
                c.sample_client_side = false;
                let all = c
                    .score("closing drawer", std::slice::from_ref(&v))
                    .await
                    .expect("score");
                assert!(
                    (sampled[0].reward - all[0].reward).abs() < 1e-5,
                    "{name} n={n}: client-side {} vs server-side {}",
                    sampled[0].reward,
                    all[0].reward
                );
                // The engine's rule and the client's agree.
                let idx = adapt2reward::sampling::sample_indices(rule, n, t);
                assert_eq!(sample_indices(proto, n, t), Some(idx));
            }
            // Only the rule's frames count: blacking out the others changes nothing.
            c.sample_client_side = false;
            let v = moving_square(60, 5);
            let keep = adapt2reward::sampling::sample_indices(rule, 60, t);
            assert_eq!(keep.last(), Some(&59), "{name} keeps the final frame");
            let a = c
                .score("closing drawer", std::slice::from_ref(&v))
                .await
                .expect("score");
            let b = c
                .score("closing drawer", &[only(&v, &keep)])
                .await
                .expect("score");
            assert!((a[0].reward - b[0].reward).abs() < 1e-5, "{name}");
        });
    }
}

#[test]
fn init_model_rejects_an_unknown_rule() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tmp.path().join("tiny");
    let out = init_tiny(&model, &["--sampling", "segment-start"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("segment-start") && err.contains("segment-middle-with-last"),
        "{err}"
    );
    assert!(!model.exists());
    let out = init_tiny(&model, &["--frames", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("frames"));
}

#[test]
fn init_model_tiny_refuses_an_image_size_it_cannot_apply() {
    let tmp = tempfile::tempdir().expect("tmp");
    let model = tmp.path().join("tiny");
    let out = init_tiny(&model, &["--image-width", "112", "--image-height", "84"]);
    assert!(!out.status.success(), "the size was silently ignored");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--image-width, --image-height cannot apply with --tiny"),
        "{err}"
    );
    assert!(!model.exists());
}
