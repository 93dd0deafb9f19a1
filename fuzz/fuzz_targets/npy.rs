//! The client's `.npy` video reader (uint8 (T, H, W, 3), C order). Nothing may panic; what it
//! accepts holds exactly T·H·W·3 bytes of pixels.
#![no_main]
use a2r_client::video::{parse_npy, Video};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(Video::Packed {
        frames,
        height,
        width,
        data: px,
    }) = parse_npy(data)
    {
        assert_eq!(px.len(), frames * height * width * 3);
    }
});
