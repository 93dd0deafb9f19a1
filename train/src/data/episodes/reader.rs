//! Reading a dataset directory: the parsed index, frames decoded on demand, selections by task
//! and variant, and the per-group counts of a summary.
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::*;
use adapt2reward::error::{Error, Result};
use adapt2reward::instruction::normalize;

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
