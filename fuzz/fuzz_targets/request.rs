//! A `ScoreRequest` as the server receives it: protobuf decode, validation, then every frame
//! the model would sample through preprocessing into model input. Nothing may panic; a request
//! that validates must not fail later for a reason validation could have seen, except a frame
//! whose pixel data is corrupt (only decoding finds that), which must then be an input error.
#![no_main]
use a2r_server::validate::{frame_at, trajectory_len, validate, RequestLimits};
use adapt2reward::preprocess::{FrameLimits, Preprocessor};
use adapt2reward::Error;
use adapt2reward_proto::v1::ScoreRequest;
use libfuzzer_sys::fuzz_target;
use prost::Message;

const LIMITS: RequestLimits = RequestLimits {
    max_trajectories: 64,
    max_frames_per_trajectory: 64,
    max_frames_per_request: 256,
    frame: FrameLimits {
        max_pixels: 512 * 512,
        max_side: 1024,
    },
};

fuzz_target!(|data: &[u8]| {
    let Ok(req) = ScoreRequest::decode(data) else {
        return;
    };
    if validate(&req, &LIMITS).is_err() {
        return;
    }
    let pre = Preprocessor::new(28, 21);
    let mut out = vec![0f32; pre.frame_len()];
    for t in &req.trajectories {
        for i in 0..trajectory_len(t).min(4) {
            let frame = frame_at(t, i).expect("validated trajectories have their frames");
            match pre.frame_into(frame, &mut out) {
                Ok(()) => assert!(out.iter().all(|v| v.is_finite())),
                Err(Error::InvalidInput(_)) => {}
                Err(e) => panic!("a validated frame failed with a non-input error: {e}"),
            }
        }
    }
});
