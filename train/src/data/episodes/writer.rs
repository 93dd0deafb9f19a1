//! Appending episodes to a dataset directory, crash-safe and resumable (the guarantees are in
//! the module header of `episodes`).
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};

use super::*;
use adapt2reward::error::{Error, Result};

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
