//! One frame, encoded (PNG/JPEG bytes) and raw (a 4-byte width/height header, then RGB8):
//! the header check, then decoding and preprocessing. Nothing may panic; a frame that passes
//! the check either preprocesses to finite values or fails as bad input.
#![no_main]
use adapt2reward::preprocess::{check_frame, decode_within, FrameLimits, FrameRef, Preprocessor};
use adapt2reward::Error;
use libfuzzer_sys::fuzz_target;

const LIMITS: FrameLimits = FrameLimits {
    max_pixels: 512 * 512,
    max_side: 1024,
};

fn through(frame: FrameRef<'_>) {
    if check_frame(frame, &LIMITS).is_err() {
        return;
    }
    let pre = Preprocessor::new(28, 21);
    let mut out = vec![0f32; pre.frame_len()];
    match pre.frame_into(frame, &mut out) {
        Ok(()) => assert!(out.iter().all(|v| v.is_finite())),
        Err(Error::InvalidInput(_)) => {}
        Err(e) => panic!("a checked frame failed with a non-input error: {e}"),
    }
}

fuzz_target!(|data: &[u8]| {
    through(FrameRef::Encoded(data));
    // The decoder on its own refuses what its limits do not allow, before allocating.
    if let Ok(img) = decode_within(data, &LIMITS) {
        assert!(LIMITS.check(img.width(), img.height()).is_ok());
    }
    if data.len() >= 4 {
        let width = u16::from_le_bytes([data[0], data[1]]) as u32 % 64;
        let height = u16::from_le_bytes([data[2], data[3]]) as u32 % 64;
        through(FrameRef::Raw {
            width,
            height,
            rgb: &data[4..],
        });
    }
});
