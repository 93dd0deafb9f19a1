//! A model directory's `model.json`: parsing and the config's checks. Nothing may panic; what
//! parses must describe a model whose sizes are consistent enough to build (checked by
//! `ModelConfig::validate` inside `parse`).
#![no_main]
use adapt2reward::manifest::Manifest;
use libfuzzer_sys::fuzz_target;
use std::path::PathBuf;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(m) = Manifest::parse(text, PathBuf::from("model.json")) {
        // A manifest that parses writes back to JSON that parses to the same content hash.
        let again = serde_json::to_string(&m).expect("a parsed manifest serialises");
        let m2 = Manifest::parse(&again, PathBuf::from("model.json")).expect("round trip");
        assert_eq!(m.content_hash(), m2.content_hash());
    }
});
