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
use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{BufReader, BufWriter, Write};
use std::path::{Component, Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngDecoder, PngEncoder};
use image::{ColorType, ExtendedColorType, ImageDecoder, ImageEncoder};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::instruction::normalize;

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

fn raw_len(t: usize, h: usize, w: usize) -> Result<usize> {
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
fn validate_record(r: &EpisodeRecord) -> std::result::Result<(), String> {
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
fn parse_index(path: &Path, text: &str) -> Result<Vec<EpisodeRecord>> {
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

fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    String::from_utf8(bytes).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        message: format!("not UTF-8: {e}"),
    })
}

fn frames_rel_path(id: &str) -> String {
    format!("{FRAMES_DIR}/{id}.png")
}

/// Appends episodes to a dataset directory (see the module header for the guarantees).
#[derive(Debug)]
pub struct EpisodeWriter {
    dir: PathBuf,
    index_path: PathBuf,
    index: File,
    records: Vec<EpisodeRecord>,
    ids: HashMap<String, usize>,
    compression: CompressionType,
}

impl EpisodeWriter {
    /// Starts a new dataset in `dir` (created if needed). Fails if `dir` already has a non-empty
    /// index (use [`EpisodeWriter::append`] to add to it).
    pub fn create(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let index_path = dir.join(INDEX_FILE);
        if index_path.exists() {
            let text = read_text(&index_path)?;
            if !text.trim().is_empty() {
                return Err(Error::InvalidInput(format!(
                    "{} already holds episodes: use EpisodeWriter::append to add to it",
                    index_path.display()
                )));
            }
        }
        Self::prepare_dirs(&dir)?;
        let index = File::create(&index_path).map_err(|e| Error::io(&index_path, e))?;
        Ok(Self::new(dir, index_path, index, Vec::new()))
    }

    /// Opens `dir` for appending (creating a new dataset if it has no index): keeps the existing
    /// episodes, drops a torn (unterminated, unparsable) last line, and fails on any other bad
    /// line as [`EpisodeDataset::open`] does.
    pub fn append(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let index_path = dir.join(INDEX_FILE);
        if !index_path.exists() {
            return Self::create(&dir);
        }
        Self::prepare_dirs(&dir)?;
        let mut text = read_text(&index_path)?;
        let mut index = OpenOptions::new()
            .append(true)
            .open(&index_path)
            .map_err(|e| Error::io(&index_path, e))?;
        if !text.is_empty() && !text.ends_with('\n') {
            let start = text.rfind('\n').map_or(0, |i| i + 1);
            let last = &text[start..];
            let complete = last.trim().is_empty()
                || serde_json::from_str::<EpisodeRecord>(last)
                    .is_ok_and(|r| validate_record(&r).is_ok());
            if complete {
                index
                    .write_all(b"\n")
                    .map_err(|e| Error::io(&index_path, e))?;
                text.push('\n');
            } else {
                tracing::warn!(
                    path = %index_path.display(),
                    dropped = last,
                    "dropping a torn last index line (an interrupted write)"
                );
                index
                    .set_len(start as u64)
                    .map_err(|e| Error::io(&index_path, e))?;
                text.truncate(start);
            }
        }
        let records = parse_index(&index_path, &text)?;
        Ok(Self::new(dir, index_path, index, records))
    }

    fn prepare_dirs(dir: &Path) -> Result<()> {
        let frames = dir.join(FRAMES_DIR);
        std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))
    }

    fn new(dir: PathBuf, index_path: PathBuf, index: File, records: Vec<EpisodeRecord>) -> Self {
        let ids = records
            .iter()
            .enumerate()
            .map(|(i, r)| (r.id.clone(), i))
            .collect();
        EpisodeWriter {
            dir,
            index_path,
            index,
            records,
            ids,
            compression: CompressionType::Default,
        }
    }

    /// PNG compression (default: [`CompressionType::Default`]; `Fast` trades size for speed).
    pub fn with_compression(mut self, compression: CompressionType) -> Self {
        self.compression = compression;
        self
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether an episode with this id is already complete.
    pub fn contains(&self, id: &str) -> bool {
        self.ids.contains_key(id)
    }

    /// Complete episodes, in index order (those found on reopening first).
    pub fn records(&self) -> &[EpisodeRecord] {
        &self.records
    }

    /// Number of complete episodes.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    /// Whether there is no complete episode.
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Writes one episode: `frames` is `uint8[t, h, w, 3]` row-major. The PNG is written
    /// atomically first, then the index line is appended and synced. Returns the index record.
    pub fn write(
        &mut self,
        info: EpisodeInfo,
        frames: &[u8],
        t: usize,
        h: usize,
        w: usize,
    ) -> Result<EpisodeRecord> {
        validate_id(&info.id)?;
        if self.contains(&info.id) {
            return Err(Error::InvalidInput(format!(
                "{}: episode id {:?} is already written",
                self.index_path.display(),
                info.id
            )));
        }
        if t == 0 || h == 0 || w == 0 {
            return Err(Error::InvalidInput(format!(
                "episode {}: frames, height and width must be >= 1 (got {t}, {h}, {w})",
                info.id
            )));
        }
        let expected = raw_len(t, h, w)?;
        if frames.len() != expected {
            return Err(Error::InvalidInput(format!(
                "episode {}: {} frame bytes given, {t} frames of {h}x{w} RGB need {expected}",
                info.id,
                frames.len()
            )));
        }
        let strip_h = t
            .checked_mul(h)
            .and_then(|x| u32::try_from(x).ok())
            .ok_or_else(|| {
                Error::InvalidInput(format!(
                    "episode {}: {t} frames x {h} rows exceed the PNG height limit",
                    info.id
                ))
            })?;
        let strip_w = u32::try_from(w).map_err(|_| {
            Error::InvalidInput(format!("episode {}: width {w} too large", info.id))
        })?;
        let record = EpisodeRecord {
            path: frames_rel_path(&info.id),
            id: info.id,
            instruction: info.instruction,
            success: info.success,
            source: info.source,
            variant: info.variant,
            seed: info.seed,
            frames: t,
            height: h,
            width: w,
            metadata: info.metadata,
        };
        validate_record(&record).map_err(Error::InvalidInput)?;

        let final_path = self.dir.join(&record.path);
        let tmp_path = self
            .dir
            .join(FRAMES_DIR)
            .join(format!(".{}.png.tmp", record.id));
        if let Err(e) = self.write_png(&tmp_path, frames, strip_w, strip_h) {
            // Best effort: the error that matters is the write's.
            let _ = std::fs::remove_file(&tmp_path);
            return Err(e);
        }
        std::fs::rename(&tmp_path, &final_path).map_err(|e| Error::io(&final_path, e))?;

        let mut line = serde_json::to_string(&record).map_err(|e| Error::Json {
            path: self.index_path.clone(),
            message: e.to_string(),
        })?;
        line.push('\n');
        self.index
            .write_all(line.as_bytes())
            .and_then(|()| self.index.flush())
            .and_then(|()| self.index.sync_data())
            .map_err(|e| Error::io(&self.index_path, e))?;
        self.ids.insert(record.id.clone(), self.records.len());
        self.records.push(record.clone());
        Ok(record)
    }

    fn write_png(&self, path: &Path, data: &[u8], w: u32, h: u32) -> Result<()> {
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        let mut out = BufWriter::new(file);
        PngEncoder::new_with_quality(&mut out, self.compression, FilterType::Adaptive)
            .write_image(data, w, h, ExtendedColorType::Rgb8)
            .map_err(|e| Error::InvalidInput(format!("{}: PNG encoding: {e}", path.display())))?;
        let file = out
            .into_inner()
            .map_err(|e| Error::io(path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(path, e))
    }
}

/// Per-group episode counts of a [`Summary`].
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    pub episodes: usize,
    pub successes: usize,
    pub failures: usize,
}

impl Counts {
    fn add(&mut self, success: bool) {
        self.episodes += 1;
        if success {
            self.successes += 1;
        } else {
            self.failures += 1;
        }
    }
}

/// Counts of a dataset (or any set of records) per instruction, variant and source.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Summary {
    pub total: Counts,
    /// Sum of the frame counts.
    pub frames: usize,
    pub by_instruction: BTreeMap<String, Counts>,
    pub by_variant: BTreeMap<String, Counts>,
    pub by_source: BTreeMap<String, Counts>,
    /// instruction → variant → counts.
    pub by_instruction_variant: BTreeMap<String, BTreeMap<String, Counts>>,
}

impl Summary {
    /// Counts over `records`.
    pub fn of<'a>(records: impl IntoIterator<Item = &'a EpisodeRecord>) -> Summary {
        let mut s = Summary::default();
        for r in records {
            s.total.add(r.success);
            s.frames += r.frames;
            s.by_instruction
                .entry(r.instruction.clone())
                .or_default()
                .add(r.success);
            s.by_variant
                .entry(r.variant.clone())
                .or_default()
                .add(r.success);
            s.by_source
                .entry(r.source.clone())
                .or_default()
                .add(r.success);
            s.by_instruction_variant
                .entry(r.instruction.clone())
                .or_default()
                .entry(r.variant.clone())
                .or_default()
                .add(r.success);
        }
        s
    }
}

/// A dataset directory opened for reading: the parsed index; frames are decoded on demand.
#[derive(Debug, Clone)]
pub struct EpisodeDataset {
    dir: PathBuf,
    records: Vec<EpisodeRecord>,
    by_id: HashMap<String, usize>,
}

impl EpisodeDataset {
    /// Reads and checks `dir/episodes.jsonl`: errors name the file and line on bad JSON, a bad
    /// field or a duplicate id. Frames files are not touched (see [`EpisodeDataset::check_files`]).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let index_path = dir.join(INDEX_FILE);
        let text = read_text(&index_path)?;
        let records = parse_index(&index_path, &text)?;
        let by_id = records
            .iter()
            .enumerate()
            .map(|(i, r)| (r.id.clone(), i))
            .collect();
        Ok(EpisodeDataset {
            dir,
            records,
            by_id,
        })
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// All episodes, in index order.
    pub fn records(&self) -> &[EpisodeRecord] {
        &self.records
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// The episode with this id.
    pub fn get(&self, id: &str) -> Option<&EpisodeRecord> {
        self.by_id.get(id).map(|&i| &self.records[i])
    }

    /// Absolute-or-relative path (as `dir` was given) of a record's frames file.
    pub fn frames_path(&self, record: &EpisodeRecord) -> PathBuf {
        self.dir.join(&record.path)
    }

    /// Decodes a record's frames file, checking it against the record (8-bit RGB, `width` wide,
    /// `frames·height` high). A missing file is an [`Error::Io`] naming it.
    pub fn load_frames(&self, record: &EpisodeRecord) -> Result<Frames> {
        let path = self.frames_path(record);
        let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
        let bad = |m: String| Error::InvalidInput(format!("{}: {m}", path.display()));
        let decoder = PngDecoder::new(BufReader::new(file))
            .map_err(|e| bad(format!("cannot decode PNG: {e}")))?;
        if decoder.color_type() != ColorType::Rgb8 {
            return Err(bad(format!(
                "PNG is {:?}, the episode format needs 8-bit RGB",
                decoder.color_type()
            )));
        }
        let (w, h) = decoder.dimensions();
        let expected_h = record.frames.checked_mul(record.height);
        if Some(h as usize) != expected_h || w as usize != record.width {
            return Err(bad(format!(
                "PNG is {w}x{h}, episode {} says {} frames of {}x{} (so {}x{})",
                record.id,
                record.frames,
                record.width,
                record.height,
                record.width,
                record.frames.saturating_mul(record.height)
            )));
        }
        let mut data = vec![0u8; raw_len(record.frames, record.height, record.width)?];
        decoder
            .read_image(&mut data)
            .map_err(|e| bad(format!("cannot decode PNG: {e}")))?;
        Frames::new(record.frames, record.height, record.width, data)
    }

    /// Decodes the frames of the episode with this id.
    pub fn load_frames_by_id(&self, id: &str) -> Result<Frames> {
        let record = self.get(id).ok_or_else(|| {
            Error::InvalidInput(format!(
                "{}: no episode {id:?}",
                self.dir.join(INDEX_FILE).display()
            ))
        })?;
        self.load_frames(record)
    }

    /// Fails on the first record whose frames file does not exist (names it).
    pub fn check_files(&self) -> Result<()> {
        for r in &self.records {
            let path = self.frames_path(r);
            std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
        }
        Ok(())
    }

    /// Records that satisfy `pred`, in index order.
    pub fn filter<F: FnMut(&EpisodeRecord) -> bool>(&self, mut pred: F) -> Vec<&EpisodeRecord> {
        self.records.iter().filter(|r| pred(r)).collect()
    }

    /// Records of one task; instructions compare after [`normalize`] (case and spacing).
    pub fn by_instruction(&self, instruction: &str) -> Vec<&EpisodeRecord> {
        let want = normalize(instruction);
        self.filter(|r| normalize(&r.instruction) == want)
    }

    /// Records of one scene variant (exact match).
    pub fn by_variant(&self, variant: &str) -> Vec<&EpisodeRecord> {
        self.filter(|r| r.variant == variant)
    }

    /// Records of one source (exact match).
    pub fn by_source(&self, source: &str) -> Vec<&EpisodeRecord> {
        self.filter(|r| r.source == source)
    }

    /// Successful episodes.
    pub fn successes(&self) -> Vec<&EpisodeRecord> {
        self.filter(|r| r.success)
    }

    /// Failed episodes.
    pub fn failures(&self) -> Vec<&EpisodeRecord> {
        self.filter(|r| !r.success)
    }

    /// Distinct instructions (as written), sorted.
    pub fn instructions(&self) -> Vec<String> {
        let mut v: Vec<String> = self.records.iter().map(|r| r.instruction.clone()).collect();
        v.sort();
        v.dedup();
        v
    }

    /// Distinct variants, sorted.
    pub fn variants(&self) -> Vec<String> {
        let mut v: Vec<String> = self.records.iter().map(|r| r.variant.clone()).collect();
        v.sort();
        v.dedup();
        v
    }

    /// Counts per instruction, variant and source.
    pub fn summary(&self) -> Summary {
        Summary::of(&self.records)
    }
}

/// Options of [`write_synthetic`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SynthOptions {
    pub episodes: usize,
    pub seed: u64,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            episodes: 8,
            seed: 0,
            frames: 8,
            height: 32,
            width: 48,
        }
    }
}

/// The two instructions of the synthetic data.
pub const SYNTH_TASKS: [&str; 2] = [
    "pushing cup from left to right",
    "pushing cup from right to left",
];
/// The variants of the synthetic data (the background colour changes with the variant).
pub const SYNTH_VARIANTS: [&str; 2] = ["train", "test1"];

/// SplitMix64: a tiny deterministic generator (stable across crate versions).
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Writes a small synthetic dataset to `dir` (which must not hold episodes yet): a coloured
/// square on a plain background slides horizontally. Episode `i` has id `synth-<seed>-<i>`,
/// instruction [`SYNTH_TASKS`]`[i % 2]` and variant [`SYNTH_VARIANTS`]`[(i / 2) % 2]`; its
/// motion comes from a "scripted" expert (far, the right way), a "near_success" one (the right
/// way, not far enough) or a "random" one (`i % 3`). It is a success when the square moved at
/// least a quarter of its travel in the instructed direction. Deterministic in `seed`.
pub fn write_synthetic(dir: impl AsRef<Path>, opts: &SynthOptions) -> Result<Vec<EpisodeRecord>> {
    let (t, h, w) = (opts.frames, opts.height, opts.width);
    if t == 0 || h < 4 || w < 8 {
        return Err(Error::InvalidInput(format!(
            "synthetic episodes need >= 1 frame of at least 4x8 pixels (got {t} of {h}x{w})"
        )));
    }
    let mut writer = EpisodeWriter::create(dir)?.with_compression(CompressionType::Fast);
    let side = (h.min(w) / 4).max(2);
    let travel = (w - side) as f64;
    for i in 0..opts.episodes {
        let mut rng = SplitMix64(opts.seed ^ (i as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
        let rightwards = i % 2 == 0;
        let variant = SYNTH_VARIANTS[(i / 2) % 2];
        // Start position and displacement as fractions of the travel range.
        let kind = i % 3; // 0: success, 1: near success, 2: random
        let x0 = rng.next_f64();
        let dx = match kind {
            0 => 0.3 + 0.6 * rng.next_f64(),
            1 => 0.05 + 0.15 * rng.next_f64(),
            _ => -0.8 + 1.6 * rng.next_f64(),
        };
        let signed = if rightwards { dx } else { -dx };
        let start = if signed >= 0.0 {
            x0 * (1.0 - signed.min(1.0))
        } else {
            1.0 - x0 * (1.0 - (-signed).min(1.0))
        };
        let end = (start + signed).clamp(0.0, 1.0);
        let moved = if rightwards { end - start } else { start - end };
        let success = moved >= 0.25;
        let source = [SOURCE_SCRIPTED, SOURCE_NEAR_SUCCESS, SOURCE_RANDOM][kind];
        let bg: [u8; 3] = if variant == "train" {
            [200, 200, 200]
        } else {
            [90, 110, 160]
        };
        let colour = [
            (rng.next_u64() % 200) as u8 + 40,
            (rng.next_u64() % 200) as u8 + 40,
            (rng.next_u64() % 200) as u8 + 40,
        ];
        let top = (rng.next_u64() as usize) % (h - side + 1);
        let mut data = Vec::with_capacity(t * h * w * 3);
        for f in 0..t {
            let a = if t == 1 {
                1.0
            } else {
                f as f64 / (t - 1) as f64
            };
            let left = ((start + (end - start) * a) * travel).round() as usize;
            for y in 0..h {
                for x in 0..w {
                    let inside = (top..top + side).contains(&y) && (left..left + side).contains(&x);
                    // A faint deterministic texture keeps the PNG from being trivially small.
                    let noise = ((x * 7 + y * 13 + f * 3) % 5) as u8;
                    let px = if inside { colour } else { bg };
                    data.extend(px.iter().map(|c| c.saturating_add(noise)));
                }
            }
        }
        let mut metadata = serde_json::Map::new();
        metadata.insert("synthetic".into(), serde_json::Value::Bool(true));
        metadata.insert("start".into(), serde_json::json!(start));
        metadata.insert("end".into(), serde_json::json!(end));
        let info = EpisodeInfo {
            id: format!("synth-{}-{i}", opts.seed),
            instruction: SYNTH_TASKS[i % 2].to_string(),
            success,
            source: source.to_string(),
            variant: variant.to_string(),
            seed: opts.seed.wrapping_add(i as u64),
            metadata,
        };
        writer.write(info, &data, t, h, w)?;
    }
    Ok(writer.records().to_vec())
}

#[cfg(test)]
mod tests {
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
}
