//! Test-time views: the central fractions of each frame a model scores a trajectory at (1: the
//! whole frame; 0.7: the central 70% of each side, resized to the model's input, i.e. the
//! centre magnified), and the rule that a trajectory's scores are the means over its views.
//! A model setting (`views` in the manifest, advertised by `GetModelInfo`), applied by the
//! server and the evaluator through [`crate::input::InputBuilder`]; training always sees the
//! whole frame (its random crops are the augmentation's).
use serde::{Deserialize, Serialize};

/// The most views a model may score at.
pub const MAX_VIEWS: usize = 4;

/// A model's test-time views (1 to [`MAX_VIEWS`] distinct fractions in (0, 1]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<f64>", into = "Vec<f64>")]
pub struct Views {
    zooms: [f64; MAX_VIEWS],
    len: usize,
}

impl Views {
    /// The whole frame alone: what a manifest without the setting means.
    pub const WHOLE: Views = Views {
        zooms: [1.0; MAX_VIEWS],
        len: 1,
    };

    /// Views at `zooms`, checked: 1 to [`MAX_VIEWS`] distinct values, each in (0, 1].
    pub fn new(zooms: &[f64]) -> Result<Self, String> {
        if zooms.is_empty() || zooms.len() > MAX_VIEWS {
            return Err(format!(
                "views: {} given, 1 to {MAX_VIEWS} expected",
                zooms.len()
            ));
        }
        for (i, &z) in zooms.iter().enumerate() {
            if !(z > 0.0 && z <= 1.0) {
                return Err(format!("views[{i}] = {z}: each view must be in (0, 1]"));
            }
            if zooms[..i].contains(&z) {
                return Err(format!("views[{i}] = {z} is given twice"));
            }
        }
        let mut out = Views::WHOLE;
        out.zooms[..zooms.len()].copy_from_slice(zooms);
        out.len = zooms.len();
        Ok(out)
    }

    /// Parses a comma-separated list (`"1,0.7"`).
    pub fn parse(s: &str) -> Result<Self, String> {
        let zooms = s
            .split(',')
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .map_err(|e| format!("views: {v:?} is not a number ({e})"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Self::new(&zooms)
    }

    /// One view at `zoom`, checked as [`Views::new`] checks.
    pub fn single(zoom: f64) -> Result<Self, String> {
        Self::new(&[zoom])
    }

    pub fn as_slice(&self) -> &[f64] {
        &self.zooms[..self.len]
    }

    /// Views per frame (V).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never true: a model has at least one view (for clippy's `len` rule).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// True for the whole frame alone (the default; left out of manifests).
    pub fn is_whole(&self) -> bool {
        *self == Views::WHOLE
    }

    /// Comma-separated, as [`Views::parse`] reads it.
    pub fn label(&self) -> String {
        let v: Vec<String> = self.as_slice().iter().map(|z| format!("{z}")).collect();
        v.join(",")
    }
}

impl Default for Views {
    fn default() -> Self {
        Views::WHOLE
    }
}

impl TryFrom<Vec<f64>> for Views {
    type Error = String;
    fn try_from(v: Vec<f64>) -> Result<Self, String> {
        Views::new(&v)
    }
}

impl From<Views> for Vec<f64> {
    fn from(v: Views) -> Self {
        v.as_slice().to_vec()
    }
}

/// The centred crop of a `width` x `height` frame at `zoom`: (x0, y0, w, h), each side
/// `max(1, round(side · zoom))` with ties to even (as Python's `round`, so the Python tools'
/// crops are the same pixels), offset `(side − cut) / 2` rounded down.
pub fn centre_crop(width: u32, height: u32, zoom: f64) -> (u32, u32, u32, u32) {
    let cut = |side: u32| ((side as f64 * zoom).round_ties_even() as u32).clamp(1, side.max(1));
    let (w, h) = (cut(width), cut(height));
    ((width - w) / 2, (height - h) / 2, w, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_are_checked_and_round_trip() {
        let v = Views::parse("1, 0.7").expect("two views");
        assert_eq!(v.as_slice(), &[1.0, 0.7]);
        assert_eq!(v.len(), 2);
        assert!(!v.is_whole());
        assert_eq!(v.label(), "1,0.7");
        let json = serde_json::to_string(&v).expect("json");
        assert_eq!(json, "[1.0,0.7]");
        assert_eq!(serde_json::from_str::<Views>(&json).expect("back"), v);
        assert!(Views::default().is_whole());
        for bad in ["", "0", "1.2", "1,1", "-0.5", "x", "1,0.9,0.8,0.7,0.6"] {
            assert!(Views::parse(bad).is_err(), "{bad:?} accepted");
        }
        assert!(serde_json::from_str::<Views>("[]").is_err());
        assert!(serde_json::from_str::<Views>("[0.7, 1.5]").is_err());
    }

    #[test]
    fn crops_are_centred_and_round_half_to_even() {
        assert_eq!(centre_crop(180, 120, 1.0), (0, 0, 180, 120));
        assert_eq!(centre_crop(180, 120, 0.7), (27, 18, 126, 84));
        // 5 · 0.5 = 2.5 rounds to 2 (Python's round), 3 · 0.5 = 1.5 to 2.
        assert_eq!(centre_crop(5, 3, 0.5), (1, 0, 2, 2));
        assert_eq!(centre_crop(1, 1, 0.1), (0, 0, 1, 1));
    }
}
