//! Robot episodes on disk: one index file plus one lossless PNG "filmstrip" per episode.
//!
//! # Format (version 1; the Python client's `adapt2reward_client.episodes` reads and writes the
//! same bytes, and `docs/datasets.md` is the reference)
//!
//! ```text
//! DIR/
//!   episodes.jsonl        one JSON object per line, one line per episode, in writing order
//!   frames/<id>.png       the episode's frames, stacked vertically
//! ```
//!
//! Each index line has these fields (all required except `metadata`):
//!
//! | field         | type          | meaning                                                       |
//! |---------------|---------------|---------------------------------------------------------------|
//! | `id`          | string        | unique in the file; `[A-Za-z0-9][A-Za-z0-9._-]*`, ≤ 200 bytes  |
//! | `instruction` | string        | task instruction, e.g. `"closing drawer"` (non-empty)         |
//! | `success`     | bool          | ground-truth success of the episode                           |
//! | `source`      | string        | `"scripted"`, `"random"`, `"near_success"` or any other name |
//! | `variant`     | string        | scene variant, e.g. `"train"`, `"test1"` (non-empty)          |
//! | `seed`        | u64           | seed the episode was generated with                           |
//! | `frames`      | integer ≥ 1   | number of frames T                                            |
//! | `height`      | integer ≥ 1   | frame height H in pixels                                      |
//! | `width`       | integer ≥ 1   | frame width W in pixels                                       |
//! | `path`        | string        | frames file, relative to DIR (`frames/<id>.png` when written) |
//! | `metadata`    | object        | free JSON object (absent = `{}`)                              |
//!
//! Unknown fields are ignored (extra information belongs in `metadata`). Blank lines are skipped.
//!
//! The frames file is a non-animated PNG, 8-bit RGB (colour type 2, bit depth 8, no alpha), `W`
//! wide and `T·H` high: frame `i` is rows `i·H .. (i+1)·H`. Its decoded bytes, row-major, are the
//! raw frames `uint8[T, H, W, 3]`, which is what [`Frames::data`] holds and what checksums hash.
//! PNG is lossless, compact on rendered scenes, and decodable by the `image` crate (pure Rust)
//! and by Pillow.
//!
//! Writing ([`EpisodeWriter`]) is crash-safe and resumable: the PNG is written to a temporary
//! file in `frames/`, synced and renamed into place, and only then is the index line appended
//! (one `write`, then synced). An episode is therefore complete exactly when its index line is;
//! [`EpisodeWriter::append`] reopens a directory, keeps every complete line, drops a torn last
//! line left by a crash, and [`EpisodeWriter::contains`] tells which ids are already done.
//! One writer per directory at a time.
//!
//! This file holds the format (records, frames, ids, the index parser); `writer.rs` the writer,
//! `reader.rs` the dataset reader and its summary, `synth.rs` the synthetic generator.
mod reader;
mod synth;
#[cfg(test)]
mod tests;
mod writer;

use std::collections::HashMap;
use std::path::{Component, Path};

use image::codecs::png::PngDecoder;
use image::{ColorType, ImageDecoder};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use adapt2reward::error::{Error, Result};

pub use reader::{Counts, EpisodeDataset, Summary};
pub use synth::{write_synthetic, SynthOptions, SYNTH_TASKS, SYNTH_VARIANTS};
pub use writer::EpisodeWriter;

/// Name of the index file inside a dataset directory.
pub const INDEX_FILE: &str = "episodes.jsonl";
/// Folder (relative to the dataset directory) that holds the frames files.
pub const FRAMES_DIR: &str = "frames";
/// `source` of episodes from a scripted (noisy) expert.
pub const SOURCE_SCRIPTED: &str = "scripted";
/// `source` of episodes from random action sequences.
pub const SOURCE_RANDOM: &str = "random";
/// `source` of near-success episodes (noisy or truncated experts, undoing policies).
pub const SOURCE_NEAR_SUCCESS: &str = "near_success";
/// Longest accepted episode id, in bytes.
pub const MAX_ID_LEN: usize = 200;

/// One line of `episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub id: String,
    pub instruction: String,
    pub success: bool,
    pub source: String,
    pub variant: String,
    pub seed: u64,
    /// Number of frames T.
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// Frames file, relative to the dataset directory.
    pub path: String,
    #[serde(default)]
    pub metadata: serde_json::Map<String, serde_json::Value>,
}

/// What the caller of [`EpisodeWriter::write`] says about an episode; the writer adds the frame
/// count, size and path.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeInfo {
    pub id: String,
    pub instruction: String,
    pub success: bool,
    pub source: String,
    pub variant: String,
    pub seed: u64,
    pub metadata: serde_json::Map<String, serde_json::Value>,
}

impl Default for EpisodeInfo {
    /// Empty id and instruction (both must be set), failure, source `"other"`, variant
    /// `"train"`, seed 0, no metadata.
    fn default() -> Self {
        EpisodeInfo {
            id: String::new(),
            instruction: String::new(),
            success: false,
            source: "other".into(),
            variant: "train".into(),
            seed: 0,
            metadata: serde_json::Map::new(),
        }
    }
}

/// Decoded frames of one episode or video: `t` frames of `h`×`w` RGB8, `data` is
/// `uint8[t, h, w, 3]` row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frames {
    pub t: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<u8>,
}

impl Frames {
    /// Wraps `data`, checking that it holds exactly `t·h·w·3` bytes.
    pub fn new(t: usize, h: usize, w: usize, data: Vec<u8>) -> Result<Self> {
        let expected = raw_len(t, h, w)?;
        if data.len() != expected {
            return Err(Error::InvalidInput(format!(
                "frames: {} bytes given, {t} frames of {h}x{w} RGB need {expected}",
                data.len()
            )));
        }
        Ok(Frames { t, h, w, data })
    }

    /// Bytes of one frame (`h·w·3`).
    pub fn frame_len(&self) -> usize {
        self.h * self.w * 3
    }

    /// Frame `i` as `uint8[h, w, 3]`.
    ///
    /// # Panics
    /// If `i >= self.t` (as slice indexing does); [`Frames::get`] is the checked form.
    pub fn frame(&self, i: usize) -> &[u8] {
        assert!(
            i < self.t,
            "frame index {i} out of range ({} frames)",
            self.t
        );
        let n = self.frame_len();
        &self.data[i * n..(i + 1) * n]
    }

    /// Frame `i`, or `None` if out of range.
    pub fn get(&self, i: usize) -> Option<&[u8]> {
        (i < self.t).then(|| self.frame(i))
    }

    /// A new `Frames` with the frames at `indices`, in that order (repeats allowed).
    pub fn select(&self, indices: &[usize]) -> Result<Frames> {
        let mut data = Vec::with_capacity(indices.len() * self.frame_len());
        for &i in indices {
            let f = self.get(i).ok_or_else(|| {
                Error::InvalidInput(format!("frame index {i} out of range ({} frames)", self.t))
            })?;
            data.extend_from_slice(f);
        }
        Ok(Frames {
            t: indices.len(),
            h: self.h,
            w: self.w,
            data,
        })
    }

    /// Lower-case hex sha256 of the raw bytes ([`Frames::data`]).
    pub fn sha256_hex(&self) -> String {
        hex::encode(Sha256::digest(&self.data))
    }
}

pub(crate) fn raw_len(t: usize, h: usize, w: usize) -> Result<usize> {
    t.checked_mul(h)
        .and_then(|x| x.checked_mul(w))
        .and_then(|x| x.checked_mul(3))
        .ok_or_else(|| Error::InvalidInput(format!("frames: {t}x{h}x{w}x3 overflows")))
}

/// Checks an episode id: non-empty, at most [`MAX_ID_LEN`] bytes, ASCII letters, digits, `.`,
/// `_` and `-`, not starting with `.`, `_` or `-` (ids name files).
pub fn validate_id(id: &str) -> Result<()> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-');
    let first_ok = id.chars().next().is_some_and(|c| c.is_ascii_alphanumeric());
    if !first_ok || id.len() > MAX_ID_LEN || !id.chars().all(ok_char) {
        return Err(Error::InvalidInput(format!(
            "episode id {id:?}: must match [A-Za-z0-9][A-Za-z0-9._-]* and be at most \
             {MAX_ID_LEN} bytes"
        )));
    }
    Ok(())
}

/// Checks the fields of a record read from an index (everything but uniqueness).
pub(crate) fn validate_record(r: &EpisodeRecord) -> std::result::Result<(), String> {
    validate_id(&r.id).map_err(|e| e.to_string())?;
    if r.instruction.trim().is_empty() {
        return Err(format!("episode {}: empty instruction", r.id));
    }
    if r.variant.trim().is_empty() {
        return Err(format!("episode {}: empty variant", r.id));
    }
    if r.source.trim().is_empty() {
        return Err(format!("episode {}: empty source", r.id));
    }
    if r.frames == 0 || r.height == 0 || r.width == 0 {
        return Err(format!(
            "episode {}: frames, height and width must be >= 1 (got {}, {}, {})",
            r.id, r.frames, r.height, r.width
        ));
    }
    let rel = Path::new(&r.path);
    let normal = !r.path.is_empty() && rel.components().all(|c| matches!(c, Component::Normal(_)));
    if !normal {
        return Err(format!(
            "episode {}: path {:?} must be relative to the dataset directory, without `..`",
            r.id, r.path
        ));
    }
    Ok(())
}

/// Parses index text. `path` is only used in messages.
pub(crate) fn parse_index(path: &Path, text: &str) -> Result<Vec<EpisodeRecord>> {
    let mut records = Vec::new();
    let mut first_line: HashMap<String, usize> = HashMap::new();
    let ends_with_newline = text.ends_with('\n');
    let n_lines = text.lines().count();
    for (i, line) in text.lines().enumerate() {
        let lineno = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let record: EpisodeRecord = serde_json::from_str(line).map_err(|e| {
            let hint = if lineno == n_lines && !ends_with_newline {
                " (a torn last line? `EpisodeWriter::append` drops it)"
            } else {
                ""
            };
            Error::Json {
                path: path.to_path_buf(),
                message: format!("line {lineno}: {e}{hint}"),
            }
        })?;
        validate_record(&record)
            .map_err(|m| Error::InvalidInput(format!("{}: line {lineno}: {m}", path.display())))?;
        if let Some(prev) = first_line.get(&record.id) {
            return Err(Error::InvalidInput(format!(
                "{}: line {lineno}: duplicate episode id {:?} (first on line {prev})",
                path.display(),
                record.id
            )));
        }
        first_line.insert(record.id.clone(), lineno);
        records.push(record);
    }
    Ok(records)
}

pub(crate) fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    String::from_utf8(bytes).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        message: format!("not UTF-8: {e}"),
    })
}

pub(crate) fn frames_rel_path(id: &str) -> String {
    format!("{FRAMES_DIR}/{id}.png")
}
