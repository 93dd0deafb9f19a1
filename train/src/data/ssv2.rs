//! Human videos in the Something-Something-v2 layout.
//!
//! ```text
//! ROOT/
//!   frames/<id>/*.jpg     the video's frames (extracted by the user, e.g. with ffmpeg)
//! LABELS.json             a JSON list of {"id", "label", "template", "placeholders"}
//! ```
//!
//! The labels file is SSv2's own `something-something-v2-{train,validation}.json`, e.g.
//! `{"id": "78687", "label": "holding potato next to vicks vaporub bottle",
//!   "template": "Holding [something] next to [something]",
//!   "placeholders": ["potato", "vicks vaporub bottle"]}`.
//! `id` may be a string or a non-negative integer; `placeholders` may be absent (= none). Ids
//! name folders, so they must be plain names (`[A-Za-z0-9][A-Za-z0-9._-]*`).
//!
//! The task text of a video ([`TaskText`]) is its `label` (e.g. "Closing drawer"), its template
//! with the slots filled from `placeholders` in order, or the generic template with the slots'
//! brackets dropped ("Closing something", the Concept2Robot style).
//!
//! A video's frames are the files in `frames/<id>/` ending in `.jpg` or `.jpeg` (any case),
//! in natural name order (digit runs compare as numbers, so `2.jpg` < `10.jpg`; zero-padded names
//! sort the same either way). All frames of a video must have the first frame's size. Users
//! bring the data; the unit tests build a small fixture in the same layout.
use std::cmp::Ordering;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::episodes::{validate_id, Frames};
use adapt2reward::error::{Error, Result};
use adapt2reward::instruction::normalize;

/// Folder under the root that holds one folder of frames per video.
pub const FRAMES_DIR: &str = "frames";

/// Which text describes a video's task.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskText {
    /// The `label` field, e.g. "Closing drawer" (the paper's task descriptors).
    #[default]
    Label,
    /// The template with its `[...]` slots filled from `placeholders`, in order.
    Template,
    /// The template with the slots' brackets dropped: "Closing something".
    TemplateGeneric,
}

/// One video of the labels file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ssv2Video {
    pub id: String,
    pub label: String,
    pub template: String,
    pub placeholders: Vec<String>,
    /// The task text chosen by the dataset's [`TaskText`].
    pub text: String,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum RawId {
    Text(String),
    Number(u64),
}

#[derive(Deserialize)]
struct RawEntry {
    id: RawId,
    label: String,
    template: String,
    #[serde(default)]
    placeholders: Vec<String>,
}

/// Slots of an SSv2 template: the byte ranges of each `[...]`, in order.
fn slots(template: &str) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut open = None;
    for (i, c) in template.char_indices() {
        match c {
            '[' => open = Some(i),
            ']' => {
                if let Some(s) = open.take() {
                    out.push((s, i + 1));
                }
            }
            _ => {}
        }
    }
    out
}

/// Fills the template's `[...]` slots with `placeholders`, in order; the counts must agree.
/// `fill_template("Pushing [something] from left to right", &["cup"])` is
/// `"Pushing cup from left to right"`.
pub fn fill_template(
    template: &str,
    placeholders: &[String],
) -> std::result::Result<String, String> {
    let slots = slots(template);
    if slots.len() != placeholders.len() {
        return Err(format!(
            "template {template:?} has {} slot(s) but {} placeholder(s) are given",
            slots.len(),
            placeholders.len()
        ));
    }
    let mut out = String::with_capacity(template.len());
    let mut last = 0;
    for ((start, end), p) in slots.iter().zip(placeholders) {
        out.push_str(&template[last..*start]);
        out.push_str(p);
        last = *end;
    }
    out.push_str(&template[last..]);
    Ok(out)
}

/// The template with the slots' brackets dropped: `"Closing [something]"` → `"Closing something"`.
pub fn generic_template(template: &str) -> String {
    let mut out = String::with_capacity(template.len());
    let mut last = 0;
    for (start, end) in slots(template) {
        out.push_str(&template[last..start]);
        out.push_str(&template[start + 1..end - 1]);
        last = end;
    }
    out.push_str(&template[last..]);
    out
}

/// Natural order of file names: digit runs compare by value, the rest byte-wise; ties by name.
fn natural_cmp(a: &str, b: &str) -> Ordering {
    fn runs(s: &str) -> Vec<(bool, &str)> {
        let mut out = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    let (ra, rb) = (runs(a), runs(b));
    for ((da, sa), (db, sb)) in ra.iter().zip(&rb) {
        let ord = if *da && *db {
            let (ta, tb) = (sa.trim_start_matches('0'), sb.trim_start_matches('0'));
            ta.len().cmp(&tb.len()).then_with(|| ta.cmp(tb))
        } else {
            sa.cmp(sb)
        };
        if ord != Ordering::Equal {
            return ord;
        }
    }
    ra.len().cmp(&rb.len()).then_with(|| a.cmp(b))
}

fn is_jpeg(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg"))
}

/// An SSv2-layout dataset: the parsed labels file; frames are decoded on demand.
#[derive(Debug, Clone)]
pub struct Ssv2Dataset {
    root: PathBuf,
    text: TaskText,
    videos: Vec<Ssv2Video>,
    by_id: HashMap<String, usize>,
}

impl Ssv2Dataset {
    /// Reads `labels_json` (a JSON list; errors name the file, and the entry on a bad id, a
    /// duplicate id or a template whose slots do not match its placeholders). Frames are not
    /// touched: see [`Ssv2Dataset::retain_with_frames`] when only some videos were extracted.
    pub fn open(root: impl AsRef<Path>, labels_json: &Path, text: TaskText) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let bytes = std::fs::read(labels_json).map_err(|e| Error::io(labels_json, e))?;
        let raw: Vec<RawEntry> = serde_json::from_slice(&bytes).map_err(|e| Error::Json {
            path: labels_json.to_path_buf(),
            message: format!("expected a list of {{id, label, template, placeholders}}: {e}"),
        })?;
        let bad = |i: usize, id: &str, m: String| {
            Error::InvalidInput(format!(
                "{}: entry {i} (id {id:?}): {m}",
                labels_json.display()
            ))
        };
        let mut videos = Vec::with_capacity(raw.len());
        let mut by_id = HashMap::with_capacity(raw.len());
        for (i, e) in raw.into_iter().enumerate() {
            let id = match e.id {
                RawId::Text(s) => s,
                RawId::Number(n) => n.to_string(),
            };
            if validate_id(&id).is_err() {
                return Err(bad(
                    i,
                    &id,
                    "ids name frame folders: they must match [A-Za-z0-9][A-Za-z0-9._-]*".into(),
                ));
            }
            let filled = fill_template(&e.template, &e.placeholders);
            let text_value = match text {
                TaskText::Label => e.label.clone(),
                TaskText::Template => filled.map_err(|m| bad(i, &id, m))?,
                TaskText::TemplateGeneric => generic_template(&e.template),
            };
            if text_value.trim().is_empty() {
                return Err(bad(i, &id, "empty task text".into()));
            }
            if let Some(prev) = by_id.insert(id.clone(), videos.len()) {
                return Err(bad(i, &id, format!("duplicate id (first as entry {prev})")));
            }
            videos.push(Ssv2Video {
                id,
                label: e.label,
                template: e.template,
                placeholders: e.placeholders,
                text: text_value,
            });
        }
        Ok(Ssv2Dataset {
            root,
            text,
            videos,
            by_id,
        })
    }

    /// The root folder (the one holding `frames/`).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// How task texts were chosen.
    pub fn task_text(&self) -> TaskText {
        self.text
    }

    /// All videos, in the labels file's order.
    pub fn videos(&self) -> &[Ssv2Video] {
        &self.videos
    }

    pub fn len(&self) -> usize {
        self.videos.len()
    }

    pub fn is_empty(&self) -> bool {
        self.videos.is_empty()
    }

    /// The video with this id.
    pub fn get(&self, id: &str) -> Option<&Ssv2Video> {
        self.by_id.get(id).map(|&i| &self.videos[i])
    }

    /// Videos whose task text equals `text` after [`normalize`].
    pub fn by_text(&self, text: &str) -> Vec<&Ssv2Video> {
        let want = normalize(text);
        self.videos
            .iter()
            .filter(|v| normalize(&v.text) == want)
            .collect()
    }

    /// Distinct task texts, sorted.
    pub fn texts(&self) -> Vec<String> {
        let mut v: Vec<String> = self.videos.iter().map(|v| v.text.clone()).collect();
        v.sort();
        v.dedup();
        v
    }

    /// `root/frames/<id>`.
    pub fn frames_dir(&self, id: &str) -> PathBuf {
        self.root.join(FRAMES_DIR).join(id)
    }

    /// Drops the videos that have no frames folder; returns how many were dropped.
    pub fn retain_with_frames(&mut self) -> usize {
        let before = self.videos.len();
        let root = self.root.join(FRAMES_DIR);
        self.videos.retain(|v| root.join(&v.id).is_dir());
        self.by_id = self
            .videos
            .iter()
            .enumerate()
            .map(|(i, v)| (v.id.clone(), i))
            .collect();
        before - self.videos.len()
    }

    /// The video's JPEG files in frame order; errors if the folder is missing or holds none.
    pub fn frame_paths(&self, id: &str) -> Result<Vec<PathBuf>> {
        let dir = self.frames_dir(id);
        let entries = std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
        let mut paths = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| Error::io(&dir, e))?;
            let path = entry.path();
            if is_jpeg(&path) && path.is_file() {
                paths.push(path);
            }
        }
        if paths.is_empty() {
            return Err(Error::InvalidInput(format!(
                "{}: no .jpg frames",
                dir.display()
            )));
        }
        paths.sort_by(|a, b| {
            let name = |p: &PathBuf| {
                p.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            };
            natural_cmp(&name(a), &name(b))
        });
        Ok(paths)
    }

    /// Number of frames of a video (counts files; decodes nothing).
    pub fn frame_count(&self, id: &str) -> Result<usize> {
        Ok(self.frame_paths(id)?.len())
    }

    /// Decodes all frames of a video to RGB8. All must have the first frame's size.
    pub fn load_frames(&self, id: &str) -> Result<Frames> {
        let paths = self.frame_paths(id)?;
        decode_all(&paths)
    }

    /// Decodes only the frames at `indices` (in that order, repeats allowed), e.g. the T frames
    /// a model samples; all must have the same size.
    pub fn load_frames_at(&self, id: &str, indices: &[usize]) -> Result<Frames> {
        let paths = self.frame_paths(id)?;
        let picked = indices
            .iter()
            .map(|&i| {
                paths.get(i).cloned().ok_or_else(|| {
                    Error::InvalidInput(format!(
                        "{}: frame index {i} out of range ({} frames)",
                        self.frames_dir(id).display(),
                        paths.len()
                    ))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if picked.is_empty() {
            return Ok(Frames {
                t: 0,
                h: 0,
                w: 0,
                data: Vec::new(),
            });
        }
        decode_all(&picked)
    }
}

fn decode_jpeg(path: &Path) -> Result<image::RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map_err(|e| Error::InvalidInput(format!("{}: cannot decode JPEG: {e}", path.display())))?;
    Ok(img.into_rgb8())
}

fn decode_all(paths: &[PathBuf]) -> Result<Frames> {
    let mut data = Vec::new();
    let mut size = None;
    for path in paths {
        let img = decode_jpeg(path)?;
        let (w, h) = img.dimensions();
        match size {
            None => {
                size = Some((w, h));
                data.reserve(paths.len() * img.as_raw().len());
            }
            Some((w0, h0)) if (w0, h0) != (w, h) => {
                return Err(Error::InvalidInput(format!(
                    "{}: frame is {w}x{h}, the video's first frame is {w0}x{h0}",
                    path.display()
                )));
            }
            Some(_) => {}
        }
        data.extend_from_slice(img.as_raw());
    }
    let (w, h) = size.unwrap_or((0, 0));
    Frames::new(paths.len(), h as usize, w as usize, data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::codecs::jpeg::JpegEncoder;

    /// Writes a flat-grey frame of value `v` as a JPEG.
    fn write_jpeg(path: &Path, w: u32, h: u32, v: u8) {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([v, v / 2, 255 - v]));
        let mut out = std::fs::File::create(path).unwrap();
        JpegEncoder::new_with_quality(&mut out, 95)
            .encode_image(&img)
            .unwrap();
    }

    /// Two videos of 5 frames (16x12): "11" zero-padded names, "22" unpadded 8..12 (natural
    /// order differs from byte order); plus a labels file.
    fn fixture() -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let f11 = dir.path().join("frames/11");
        let f22 = dir.path().join("frames/22");
        std::fs::create_dir_all(&f11).unwrap();
        std::fs::create_dir_all(&f22).unwrap();
        for k in 0..5u8 {
            write_jpeg(&f11.join(format!("{:06}.jpg", k + 1)), 16, 12, 40 * k + 20);
            write_jpeg(&f22.join(format!("{}.JPG", k + 8)), 16, 12, 200 - 40 * k);
        }
        std::fs::write(f22.join("notes.txt"), "not a frame").unwrap();
        let labels = dir.path().join("labels.json");
        std::fs::write(
            &labels,
            r#"[
              {"id": "11", "label": "Closing drawer", "template": "Closing [something]",
               "placeholders": ["drawer"]},
              {"id": 22, "label": "pushing cup from left to right",
               "template": "Pushing [something] from left to right", "placeholders": ["cup"]},
              {"id": "33", "label": "Opening box", "template": "Opening [something]",
               "placeholders": ["box"]}
            ]"#,
        )
        .unwrap();
        (dir, labels)
    }

    fn close(a: u8, b: u8) -> bool {
        a.abs_diff(b) <= 3
    }

    #[test]
    fn task_texts() {
        let (dir, labels) = fixture();
        let ds = Ssv2Dataset::open(dir.path(), &labels, TaskText::Label).unwrap();
        assert_eq!(ds.len(), 3);
        assert_eq!(ds.get("11").unwrap().text, "Closing drawer");
        assert_eq!(ds.get("22").unwrap().text, "pushing cup from left to right");
        assert_eq!(ds.by_text("closing  DRAWER").len(), 1);
        let ds = Ssv2Dataset::open(dir.path(), &labels, TaskText::Template).unwrap();
        assert_eq!(ds.get("22").unwrap().text, "Pushing cup from left to right");
        assert_eq!(ds.get("11").unwrap().text, "Closing drawer");
        let ds = Ssv2Dataset::open(dir.path(), &labels, TaskText::TemplateGeneric).unwrap();
        assert_eq!(ds.get("11").unwrap().text, "Closing something");
        assert_eq!(ds.task_text(), TaskText::TemplateGeneric);
        assert_eq!(
            serde_json::from_str::<TaskText>(r#""template""#).unwrap(),
            TaskText::Template
        );
    }

    #[test]
    fn template_filling() {
        let p = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(
            fill_template("Pushing [something] with [something]", &p(&["cup", "pen"])).unwrap(),
            "Pushing cup with pen"
        );
        assert_eq!(fill_template("Waving", &[]).unwrap(), "Waving");
        assert!(fill_template("Closing [something]", &[]).is_err());
        assert_eq!(
            generic_template("Putting [something] onto [something else]"),
            "Putting something onto something else"
        );
    }

    #[test]
    fn loads_frames_in_natural_order() {
        let (dir, labels) = fixture();
        let mut ds = Ssv2Dataset::open(dir.path(), &labels, TaskText::Label).unwrap();
        let f = ds.load_frames("11").unwrap();
        assert_eq!((f.t, f.h, f.w), (5, 12, 16));
        for k in 0..5 {
            assert!(
                close(f.frame(k)[0], 40 * k as u8 + 20),
                "frame {k}: {}",
                f.frame(k)[0]
            );
        }
        // "8.JPG" .. "12.JPG": natural order, upper-case extension, other files ignored.
        let paths = ds.frame_paths("22").unwrap();
        let names: Vec<String> = paths
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["8.JPG", "9.JPG", "10.JPG", "11.JPG", "12.JPG"]);
        let f = ds.load_frames("22").unwrap();
        for k in 0..5 {
            assert!(close(f.frame(k)[0], 200 - 40 * k as u8));
        }
        let some = ds.load_frames_at("22", &[4, 0, 0]).unwrap();
        assert_eq!(some.t, 3);
        assert_eq!(some.frame(0), f.frame(4));
        assert_eq!(some.frame(2), f.frame(0));
        assert!(ds.load_frames_at("22", &[5]).is_err());
        assert_eq!(ds.frame_count("22").unwrap(), 5);
        // "33" has no frames folder.
        let err = ds.load_frames("33").unwrap_err();
        assert!(err.to_string().contains("33"), "{err}");
        assert_eq!(ds.retain_with_frames(), 1);
        assert_eq!(ds.len(), 2);
        assert!(ds.get("33").is_none() && ds.get("22").is_some());
    }

    #[test]
    fn frame_size_mismatch_is_an_error() {
        let (dir, labels) = fixture();
        write_jpeg(&dir.path().join("frames/11/000003.jpg"), 20, 12, 0);
        let ds = Ssv2Dataset::open(dir.path(), &labels, TaskText::Label).unwrap();
        let msg = ds.load_frames("11").unwrap_err().to_string();
        assert!(msg.contains("000003.jpg") && msg.contains("20x12"), "{msg}");
        std::fs::create_dir_all(dir.path().join("frames/33")).unwrap();
        let msg = ds.load_frames("33").unwrap_err().to_string();
        assert!(msg.contains("no .jpg"), "{msg}");
    }

    #[test]
    fn bad_labels_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let labels = dir.path().join("labels.json");
        let open = |text: &str, mode: TaskText| {
            std::fs::write(&labels, text).unwrap();
            Ssv2Dataset::open(dir.path(), &labels, mode)
                .unwrap_err()
                .to_string()
        };
        let msg = open("{\"id\": 1}", TaskText::Label);
        assert!(msg.contains("labels.json") && msg.contains("list"), "{msg}");
        let entry = r#"{"id": "1", "label": "x", "template": "Closing [something]"}"#;
        let msg = open(&format!("[{entry}, {entry}]"), TaskText::Label);
        assert!(
            msg.contains("entry 1") && msg.contains("duplicate"),
            "{msg}"
        );
        // No placeholders: fine for labels, an error for filled templates.
        std::fs::write(&labels, format!("[{entry}]")).unwrap();
        assert!(Ssv2Dataset::open(dir.path(), &labels, TaskText::Label).is_ok());
        let msg = open(&format!("[{entry}]"), TaskText::Template);
        assert!(msg.contains("entry 0") && msg.contains("slot"), "{msg}");
        let msg = open(
            r#"[{"id": "../x", "label": "x", "template": "x"}]"#,
            TaskText::Label,
        );
        assert!(msg.contains("../x"), "{msg}");
        assert!(natural_cmp("a2", "a10") == Ordering::Less);
        assert!(natural_cmp("002", "2") != Ordering::Equal);
        assert!(natural_cmp("b", "a10") == Ordering::Greater);
    }
}
