//! Tests of the episode format, writer, reader and synthetic generator.
use std::fs::OpenOptions;
use std::io::Write;

use super::*;

fn info(id: &str, instruction: &str, success: bool, variant: &str) -> EpisodeInfo {
    EpisodeInfo {
        id: id.into(),
        instruction: instruction.into(),
        success,
        source: SOURCE_SCRIPTED.into(),
        variant: variant.into(),
        seed: 42,
        metadata: serde_json::Map::new(),
    }
}

fn pattern(t: usize, h: usize, w: usize, salt: u8) -> Vec<u8> {
    (0..t * h * w * 3)
        .map(|i| ((i * 31 + salt as usize * 7) % 256) as u8)
        .collect()
}

#[test]
fn round_trip_is_lossless() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = EpisodeWriter::create(dir.path()).unwrap();
    let a = pattern(5, 6, 7, 1);
    let b = pattern(1, 3, 2, 2);
    let mut meta = serde_json::Map::new();
    meta.insert("noise".into(), serde_json::json!(0.03));
    let mut ia = info("ep-0", "closing drawer", true, "train");
    ia.metadata = meta.clone();
    ia.seed = u64::MAX;
    let ra = w.write(ia, &a, 5, 6, 7).unwrap();
    assert_eq!(ra.path, "frames/ep-0.png");
    assert_eq!((ra.frames, ra.height, ra.width), (5, 6, 7));
    w.write(info("ep-1", "opening drawer", false, "test1"), &b, 1, 3, 2)
        .unwrap();
    drop(w);
    assert!(!dir.path().join("frames/.ep-0.png.tmp").exists());

    let ds = EpisodeDataset::open(dir.path()).unwrap();
    assert_eq!(ds.len(), 2);
    let r0 = ds.get("ep-0").unwrap();
    assert_eq!(r0.seed, u64::MAX);
    assert_eq!(r0.metadata, meta);
    assert!(r0.success);
    let f = ds.load_frames(r0).unwrap();
    assert_eq!((f.t, f.h, f.w), (5, 6, 7));
    assert_eq!(f.data, a);
    assert_eq!(f.frame(2), &a[2 * 126..3 * 126]);
    assert!(f.get(5).is_none());
    let sel = f.select(&[4, 0]).unwrap();
    assert_eq!(sel.frame(0), f.frame(4));
    assert_eq!(sel.frame(1), f.frame(0));
    let f1 = ds.load_frames_by_id("ep-1").unwrap();
    assert_eq!(f1.data, b);
    assert_eq!(
        f.sha256_hex(),
        hex::encode(sha2::Sha256::digest(&a)),
        "checksum is over raw bytes"
    );
    // The PNG is a plain RGB8 filmstrip W wide and T*H high.
    let img = image::open(dir.path().join("frames/ep-0.png")).unwrap();
    assert_eq!((img.width(), img.height()), (7, 30));
    assert_eq!(img.color(), ColorType::Rgb8);
    assert_eq!(img.into_rgb8().into_raw(), a);
}

#[test]
fn filters_and_summary() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = EpisodeWriter::create(dir.path()).unwrap();
    let px = pattern(1, 2, 2, 0);
    w.write(info("a", "Closing  drawer", true, "train"), &px, 1, 2, 2)
        .unwrap();
    let mut i = info("b", "closing drawer", false, "test1");
    i.source = SOURCE_RANDOM.into();
    w.write(i, &px, 1, 2, 2).unwrap();
    w.write(info("c", "opening drawer", false, "train"), &px, 1, 2, 2)
        .unwrap();
    let ds = EpisodeDataset::open(dir.path()).unwrap();
    assert_eq!(ds.by_instruction("closing drawer").len(), 2);
    assert_eq!(ds.by_variant("train").len(), 2);
    assert_eq!(ds.by_source(SOURCE_RANDOM).len(), 1);
    assert_eq!(ds.successes().len(), 1);
    assert_eq!(ds.failures().len(), 2);
    assert_eq!(
        ds.variants(),
        vec!["test1".to_string(), "train".to_string()]
    );
    let s = ds.summary();
    assert_eq!(s.total.episodes, 3);
    assert_eq!(s.frames, 3);
    assert_eq!(s.by_variant["train"].successes, 1);
    assert_eq!(s.by_instruction["opening drawer"].failures, 1);
    assert_eq!(
        s.by_instruction_variant["closing drawer"]["test1"].episodes,
        1
    );
    assert_eq!(s.by_source["scripted"].episodes, 2);
    ds.check_files().unwrap();
}

#[test]
fn append_resumes_and_drops_a_torn_line() {
    let dir = tempfile::tempdir().unwrap();
    let px = pattern(2, 2, 2, 3);
    {
        let mut w = EpisodeWriter::create(dir.path()).unwrap();
        w.write(info("e0", "closing drawer", true, "train"), &px, 2, 2, 2)
            .unwrap();
        w.write(info("e1", "closing drawer", true, "train"), &px, 2, 2, 2)
            .unwrap();
    }
    // create() refuses a directory that already holds episodes.
    let err = EpisodeWriter::create(dir.path()).unwrap_err().to_string();
    assert!(err.contains("append"), "{err}");
    // A crash mid-line leaves an unterminated partial record.
    let index = dir.path().join(INDEX_FILE);
    let mut f = OpenOptions::new().append(true).open(&index).unwrap();
    f.write_all(br#"{"id":"e2","instr"#).unwrap();
    drop(f);
    let err = EpisodeDataset::open(dir.path()).unwrap_err().to_string();
    assert!(err.contains("line 3") && err.contains("torn"), "{err}");

    let mut w = EpisodeWriter::append(dir.path()).unwrap();
    assert!(w.contains("e0") && w.contains("e1") && !w.contains("e2"));
    assert_eq!(w.len(), 2);
    w.write(info("e2", "closing drawer", false, "train"), &px, 2, 2, 2)
        .unwrap();
    let err = w
        .write(info("e2", "closing drawer", false, "train"), &px, 2, 2, 2)
        .unwrap_err()
        .to_string();
    assert!(err.contains("already written"), "{err}");
    drop(w);
    let ds = EpisodeDataset::open(dir.path()).unwrap();
    let ids: Vec<&str> = ds.records().iter().map(|r| r.id.as_str()).collect();
    assert_eq!(ids, ["e0", "e1", "e2"]);

    // A complete but unterminated last line is kept.
    let text = std::fs::read_to_string(&index).unwrap();
    std::fs::write(&index, text.trim_end()).unwrap();
    let w = EpisodeWriter::append(dir.path()).unwrap();
    assert_eq!(w.len(), 3);
    drop(w);
    assert!(std::fs::read_to_string(&index).unwrap().ends_with("}\n"));
    // append() on an empty directory starts a dataset.
    let fresh = tempfile::tempdir().unwrap();
    let w = EpisodeWriter::append(fresh.path().join("new")).unwrap();
    assert!(w.is_empty());
}

#[test]
fn bad_index_errors_name_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let index = dir.path().join(INDEX_FILE);
    let line = |id: &str| {
        format!(
            r#"{{"id":"{id}","instruction":"closing drawer","success":true,"source":"random","variant":"train","seed":1,"frames":2,"height":2,"width":2,"path":"frames/{id}.png"}}"#
        )
    };
    std::fs::write(&index, format!("{}\n\n{{not json\n", line("a"))).unwrap();
    let err = EpisodeDataset::open(dir.path()).unwrap_err();
    assert!(matches!(err, Error::Json { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("episodes.jsonl") && msg.contains("line 3"),
        "{msg}"
    );

    std::fs::write(
        &index,
        format!("{}\n{}\n{}\n", line("a"), line("b"), line("a")),
    )
    .unwrap();
    let msg = EpisodeDataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("episodes.jsonl") && msg.contains("line 3") && msg.contains("duplicate"),
        "{msg}"
    );
    assert!(msg.contains("first on line 1"), "{msg}");

    let escaping = line("a").replace("frames/a.png", "../a.png");
    std::fs::write(&index, format!("{escaping}\n")).unwrap();
    let msg = EpisodeDataset::open(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("line 1") && msg.contains("relative"), "{msg}");

    let missing = line("a").replace(r#""success":true,"#, "");
    std::fs::write(&index, format!("{missing}\n")).unwrap();
    let msg = EpisodeDataset::open(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("line 1") && msg.contains("success"), "{msg}");

    // Missing index: an Io error naming it.
    let empty = tempfile::tempdir().unwrap();
    let msg = EpisodeDataset::open(empty.path()).unwrap_err().to_string();
    assert!(msg.contains("episodes.jsonl"), "{msg}");
}

#[test]
fn missing_or_mismatched_frames_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = EpisodeWriter::create(dir.path()).unwrap();
    let px = pattern(3, 4, 5, 9);
    w.write(info("gone", "closing drawer", true, "train"), &px, 3, 4, 5)
        .unwrap();
    w.write(info("odd", "closing drawer", true, "train"), &px, 3, 4, 5)
        .unwrap();
    drop(w);
    std::fs::remove_file(dir.path().join("frames/gone.png")).unwrap();
    // Overwrite "odd" with an RGBA image of the right size.
    image::RgbaImage::new(5, 12)
        .save(dir.path().join("frames/odd.png"))
        .unwrap();
    let ds = EpisodeDataset::open(dir.path()).unwrap();
    let err = ds.load_frames_by_id("gone").unwrap_err();
    assert!(matches!(err, Error::Io { .. }));
    assert!(err.to_string().contains("gone.png"), "{err}");
    assert!(ds
        .check_files()
        .unwrap_err()
        .to_string()
        .contains("gone.png"));
    let msg = ds.load_frames_by_id("odd").unwrap_err().to_string();
    assert!(
        msg.contains("odd.png") && msg.contains("8-bit RGB"),
        "{msg}"
    );
    image::RgbImage::new(5, 11)
        .save(dir.path().join("frames/odd.png"))
        .unwrap();
    let msg = ds.load_frames_by_id("odd").unwrap_err().to_string();
    assert!(msg.contains("5x11"), "{msg}");
}

#[test]
fn writer_rejects_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = EpisodeWriter::create(dir.path()).unwrap();
    let px = pattern(2, 2, 2, 0);
    for bad in ["", "../x", "a/b", ".hidden", "sp ace", &"x".repeat(201)] {
        assert!(
            w.write(info(bad, "closing drawer", true, "train"), &px, 2, 2, 2)
                .is_err(),
            "{bad:?}"
        );
    }
    assert!(w
        .write(info("ok", "closing drawer", true, "train"), &px, 3, 2, 2)
        .is_err());
    assert!(w
        .write(info("ok", "closing drawer", true, "train"), &[], 0, 2, 2)
        .is_err());
    assert!(w
        .write(info("ok", "  ", true, "train"), &px, 2, 2, 2)
        .is_err());
    assert!(w.is_empty());
    assert!(Frames::new(2, 2, 2, vec![0; 5]).is_err());
}

#[test]
fn synthetic_dataset_is_deterministic_and_varied() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let opts = SynthOptions {
        episodes: 12,
        seed: 5,
        ..SynthOptions::default()
    };
    let ra = write_synthetic(a.path(), &opts).unwrap();
    let rb = write_synthetic(b.path(), &opts).unwrap();
    assert_eq!(ra, rb);
    assert_eq!(ra.len(), 12);
    let da = EpisodeDataset::open(a.path()).unwrap();
    let db = EpisodeDataset::open(b.path()).unwrap();
    for r in da.records() {
        let fa = da.load_frames(r).unwrap();
        let fb = db.load_frames_by_id(&r.id).unwrap();
        assert_eq!(fa.sha256_hex(), fb.sha256_hex());
        assert_ne!(fa.frame(0), fa.frame(fa.t - 1), "{} does not move", r.id);
    }
    let s = da.summary();
    assert!(s.total.successes > 0 && s.total.failures > 0, "{s:?}");
    assert_eq!(s.by_variant.len(), 2);
    assert_eq!(s.by_instruction.len(), 2);
    assert!(s.by_source.contains_key(SOURCE_NEAR_SUCCESS), "{s:?}");
    // Already holds episodes.
    assert!(write_synthetic(a.path(), &opts).is_err());
}
