//! Videos from disk for the client: a folder of PNG/JPEG frames (in name order) or a `.npy`
//! uint8 array of shape (T, H, W, 3), read with `ndarray-npy`; and the server's frame sampling rules.
use std::path::Path;

use adapt2reward_proto::v1::{frame, Frame, FrameSampling, PackedFrames, Trajectory};
use ndarray::ArrayView4;
use ndarray_npy::npy::header::Header;
use ndarray_npy::{ViewNpyError, ViewNpyExt};

use crate::ClientError;

/// Indices of the `t` frames that the model's `rule` (GetModelInfo's `sampling`) picks from a
/// trajectory of `n` frames, exactly as the server picks them (the formulas are in the proto;
/// the engine's `adapt2reward::sampling::sample_indices` is the reference, and both reproduce
/// `tests/fixtures/frame_sampling.json`). Empty when `n` or `t` is zero; `None` for
/// `FRAME_SAMPLING_UNSPECIFIED`, which a client must answer by sending every frame.
pub fn sample_indices(rule: FrameSampling, n: usize, t: usize) -> Option<Vec<usize>> {
    let idx = match rule {
        FrameSampling::Unspecified => return None,
        _ if n == 0 || t == 0 => Vec::new(),
        FrameSampling::SegmentMiddle => (0..t).map(|i| ((2 * i + 1) * n) / (2 * t)).collect(),
        FrameSampling::SegmentEnd => (0..t)
            .map(|i| ((i + 1) * n / t).saturating_sub(1))
            .collect(),
        FrameSampling::SegmentMiddleWithLast => {
            let (m, head) = (t - 1, n - 1);
            (0..m)
                .map(|i| ((2 * i + 1) * head) / (2 * m))
                .chain(std::iter::once(n - 1))
                .collect()
        }
    };
    Some(idx)
}

/// A video as the client holds it.
#[derive(Debug, Clone, PartialEq)]
pub enum Video {
    /// Encoded frames (PNG or JPEG bytes), in order.
    Encoded(Vec<Vec<u8>>),
    /// RGB8 frames of one size: `data` is T·H·W·3 bytes.
    Packed {
        frames: usize,
        height: usize,
        width: usize,
        data: Vec<u8>,
    },
}

impl Video {
    pub fn len(&self) -> usize {
        match self {
            Video::Encoded(f) => f.len(),
            Video::Packed { frames, .. } => *frames,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Payload bytes.
    pub fn byte_len(&self) -> usize {
        match self {
            Video::Encoded(f) => f.iter().map(Vec::len).sum(),
            Video::Packed { data, .. } => data.len(),
        }
    }

    /// Only the `t` frames the model's `rule` picks, in order (what the server would sample);
    /// `None` for a rule this client does not know (send the whole video then).
    pub fn sampled_by(&self, rule: FrameSampling, t: usize) -> Option<Video> {
        sample_indices(rule, self.len(), t).map(|idx| self.select(&idx))
    }

    /// The segment-middle frames (`FRAME_SAMPLING_SEGMENT_MIDDLE`, the default rule); for a
    /// served model use [`Video::sampled_by`] with its `sampling`.
    pub fn sampled(&self, t: usize) -> Video {
        self.sampled_by(FrameSampling::SegmentMiddle, t)
            .unwrap_or_else(|| self.clone())
    }

    /// The frames at `idx` (each `< self.len()`), in that order.
    fn select(&self, idx: &[usize]) -> Video {
        match self {
            Video::Encoded(f) => Video::Encoded(idx.iter().map(|&i| f[i].clone()).collect()),
            Video::Packed {
                height,
                width,
                data,
                ..
            } => {
                let size = height * width * 3;
                let mut out = Vec::with_capacity(idx.len() * size);
                for &i in idx {
                    out.extend_from_slice(&data[i * size..(i + 1) * size]);
                }
                Video::Packed {
                    frames: idx.len(),
                    height: *height,
                    width: *width,
                    data: out,
                }
            }
        }
    }

    /// The wire form.
    pub fn to_trajectory(&self) -> Trajectory {
        match self {
            Video::Encoded(f) => Trajectory {
                frames: f
                    .iter()
                    .map(|b| Frame {
                        image: Some(frame::Image::Encoded(b.clone())),
                    })
                    .collect(),
                packed: None,
            },
            Video::Packed {
                frames,
                height,
                width,
                data,
            } => Trajectory {
                frames: Vec::new(),
                packed: Some(PackedFrames {
                    frames: *frames as u32,
                    height: *height as u32,
                    width: *width as u32,
                    rgb8: data.clone(),
                }),
            },
        }
    }

    /// Loads a folder of PNG/JPEG frames or a `.npy` file.
    pub fn load(path: &Path) -> Result<Video, ClientError> {
        if path.is_dir() {
            load_dir(path)
        } else if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("npy"))
        {
            let bytes = std::fs::read(path)
                .map_err(|e| ClientError::Video(format!("{}: {e}", path.display())))?;
            parse_npy(&bytes).map_err(|m| ClientError::Video(format!("{}: {m}", path.display())))
        } else {
            Err(ClientError::Video(format!(
                "{}: expected a folder of PNG/JPEG frames or a .npy file",
                path.display()
            )))
        }
    }
}

fn load_dir(dir: &Path) -> Result<Video, ClientError> {
    let err = |m: String| ClientError::Video(format!("{}: {m}", dir.display()));
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| err(e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
                .unwrap_or(false)
        })
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(err("no .png/.jpg/.jpeg frames".into()));
    }
    let frames = names
        .iter()
        .map(|p| std::fs::read(p).map_err(|e| err(format!("{}: {e}", p.display()))))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Video::Encoded(frames))
}

/// Parses a `.npy` uint8 array of shape (T, H, W, 3) (C or Fortran order) with `ndarray-npy`.
///
/// The array is viewed in place (`ViewNpyExt`), never allocated from the header's shape, so a
/// header that claims more pixels than the file holds costs nothing; the pixels are then copied
/// out once, row-major.
pub fn parse_npy(bytes: &[u8]) -> Result<Video, String> {
    let shape = Header::from_reader(&mut &bytes[..])
        .map_err(|e| format!("not a .npy file: {e}"))?
        .shape;
    let [_, _, _, c] = shape.as_slice() else {
        return Err(format!("shape {shape:?}, expected (T, H, W, 3)"));
    };
    if *c != 3 {
        return Err(format!("shape {shape:?}: last dimension must be 3 (RGB)"));
    }
    let need = || {
        shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .unwrap_or(usize::MAX)
    };
    let view = ArrayView4::<u8>::view_npy(bytes).map_err(|e| match e {
        ViewNpyError::WrongDescriptor(d) => format!("dtype {d}, expected uint8 (|u1)"),
        // A header can claim any shape: its byte count must not overflow (the fuzzer found one).
        ViewNpyError::LengthOverflow => format!("shape {shape:?} is too large"),
        ViewNpyError::MissingBytes(n) => format!(
            "{} data bytes for shape {shape:?}, expected {}",
            need() - n,
            need()
        ),
        ViewNpyError::ExtraBytes(n) => format!(
            "{} data bytes for shape {shape:?}, expected {}",
            need() + n,
            need()
        ),
        other => other.to_string(),
    })?;
    let (frames, height, width, _) = view.dim();
    let data = match view.as_slice() {
        Some(row_major) => row_major.to_vec(),
        None => view.iter().copied().collect(),
    };
    Ok(Video::Packed {
        frames,
        height,
        width,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shape_whose_size_overflows_is_an_error_not_a_panic() {
        // Found by `scripts/fuzz.sh` (target `npy`): T·H·W·3 overflowed usize and panicked.
        let found = include_bytes!("../../tests/fixtures/fuzz/npy-shape-overflow.npy");
        assert!(parse_npy(found).is_err());
        let header =
            "{'descr': '|u1', 'fortran_order': False, 'shape': (4294967296, 4294967296, 2, 3), }\n";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        let e = parse_npy(&bytes).unwrap_err();
        assert!(e.contains("too large"), "{e}");
        // A shape of 3 TB that fits in usize, with no pixels: refused from the view, nothing
        // allocated (reading it into an owned array first would try to allocate 3 TB).
        let huge = npy("(100000, 100000, 100, 3)", "|u1", &[1, 2, 3]);
        let e = parse_npy(&huge).unwrap_err();
        assert!(
            e.contains("3 data bytes") && e.contains("expected 3000000000000"),
            "{e}"
        );
    }

    fn npy(shape: &str, descr: &str, data: &[u8]) -> Vec<u8> {
        let mut header =
            format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn npy_round_trip_and_errors() {
        let data: Vec<u8> = (0..2 * 3 * 4 * 3).map(|i| i as u8).collect();
        let v = parse_npy(&npy("(2, 3, 4, 3)", "|u1", &data)).expect("parse");
        assert_eq!(
            v,
            Video::Packed {
                frames: 2,
                height: 3,
                width: 4,
                data: data.clone()
            }
        );
        assert!(parse_npy(&npy("(2, 3, 4, 3)", "<f4", &data))
            .unwrap_err()
            .contains("uint8"));
        assert!(parse_npy(&npy("(2, 3, 4)", "|u1", &data[..24]))
            .unwrap_err()
            .contains("expected (T, H, W, 3)"));
        assert!(parse_npy(&npy("(2, 3, 4, 3)", "|u1", &data[..10]))
            .unwrap_err()
            .contains("expected 72"));
        let mut long = data.clone();
        long.push(0);
        assert!(parse_npy(&npy("(2, 3, 4, 3)", "|u1", &long))
            .unwrap_err()
            .contains("73 data bytes"));
        assert!(parse_npy(b"\x93NUMPZ\x01\x00")
            .unwrap_err()
            .contains("not a .npy file"));
    }

    #[test]
    fn fortran_order_arrays_come_out_row_major() {
        // numpy.asfortranarray(a).tofile order: the first axis varies fastest.
        let (t, h, w, c) = (2usize, 3usize, 4usize, 3usize);
        let value =
            |i: usize, j: usize, k: usize, l: usize| ((((i * h + j) * w + k) * c) + l) as u8;
        let mut fortran = Vec::new();
        for l in 0..c {
            for k in 0..w {
                for j in 0..h {
                    for i in 0..t {
                        fortran.push(value(i, j, k, l));
                    }
                }
            }
        }
        let mut header =
            "{'descr': '|u1', 'fortran_order': True, 'shape': (2, 3, 4, 3), }".to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&fortran);
        let Video::Packed { data, .. } = parse_npy(&bytes).expect("parse") else {
            panic!("packed")
        };
        assert_eq!(data, (0..(t * h * w * c) as u8).collect::<Vec<u8>>());
    }

    /// The golden cases the engine's `sample_indices` wrote (`tests/fixtures/frame_sampling.json`
    /// at the workspace root), with the rule's manifest name mapped onto the proto value.
    #[test]
    fn sampling_reproduces_the_golden_fixture() {
        let text = include_str!("../../tests/fixtures/frame_sampling.json");
        let cases: Vec<serde_json::Value> = serde_json::from_str(text).expect("fixture JSON");
        assert!(cases.len() >= 3 * 11 * 4, "{} cases", cases.len());
        let mut rules = std::collections::BTreeSet::new();
        for c in &cases {
            let name = c["rule"].as_str().expect("rule");
            let rule = FrameSampling::from_str_name(&format!(
                "FRAME_SAMPLING_{}",
                name.to_ascii_uppercase()
            ))
            .unwrap_or_else(|| panic!("no proto value for rule {name:?}"));
            let n = c["n"].as_u64().expect("n") as usize;
            let t = c["t"].as_u64().expect("t") as usize;
            let want: Vec<usize> = serde_json::from_value(c["indices"].clone()).expect("indices");
            assert_eq!(sample_indices(rule, n, t), Some(want), "{c}");
            rules.insert(rule as i32);
        }
        // Every rule the proto knows is in the fixture.
        assert_eq!(rules.into_iter().collect::<Vec<_>>(), vec![1, 2, 3]);
        assert_eq!(sample_indices(FrameSampling::Unspecified, 60, 4), None);
        assert_eq!(
            sample_indices(FrameSampling::SegmentEnd, 0, 4),
            Some(vec![])
        );
    }

    #[test]
    fn sampling_matches_the_server_rule() {
        assert_eq!(
            sample_indices(FrameSampling::SegmentMiddle, 60, 4),
            Some(vec![7, 22, 37, 52])
        );
        let data: Vec<u8> = (0..10u8).flat_map(|i| [i, i, i]).collect();
        let v = Video::Packed {
            frames: 10,
            height: 1,
            width: 1,
            data,
        };
        match v.sampled(4) {
            Video::Packed { frames, data, .. } => {
                assert_eq!(frames, 4);
                assert_eq!(data, vec![1, 1, 1, 3, 3, 3, 6, 6, 6, 8, 8, 8]);
            }
            other => panic!("unexpected {other:?}"),
        }
        match v.sampled_by(FrameSampling::SegmentEnd, 4) {
            Some(Video::Packed { frames, data, .. }) => {
                assert_eq!(frames, 4);
                assert_eq!(data, vec![1, 1, 1, 4, 4, 4, 6, 6, 6, 9, 9, 9]);
            }
            other => panic!("unexpected {other:?}"),
        }
        assert_eq!(v.sampled_by(FrameSampling::Unspecified, 4), None);
    }
}
