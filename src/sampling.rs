//! Which frames of a trajectory the model looks at: the model's inference rule
//! ([`SamplingRule`], stored in its config beside T) and the training-time random sampling.
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// How a model picks its `t` frames (T) from a trajectory of `n` frames at inference. Every
/// user (server, clients, trainer, evaluator) goes through [`sample_indices`]; the golden cases
/// in `tests/fixtures/frame_sampling.json` pin it for the other languages (Python client).
///
/// Every rule maps `n == t` to `0, 1, …, t − 1`, so a client that sends only the sampled frames
/// gets the same answer as one that sends them all: the server, sampling the `t` frames it is
/// sent, keeps every one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SamplingRule {
    /// The middle of `t` equal segments: frame `i` is `floor((2i + 1) · n / (2t))`.
    #[default]
    SegmentMiddle,
    /// The last frame of each of `t` equal segments: frame `i` is
    /// `max(floor((i + 1) · n / t) − 1, 0)` (the clamp only acts when `n < t`). The final
    /// frame `n − 1` is always included.
    SegmentEnd,
    /// The middles of `t − 1` equal segments of the first `n − 1` frames, then the final frame:
    /// frame `i < t − 1` is `floor((2i + 1) · (n − 1) / (2(t − 1)))`, frame `t − 1` is `n − 1`.
    SegmentMiddleWithLast,
}

impl SamplingRule {
    /// Every rule, in proto order.
    pub const ALL: [SamplingRule; 3] = [
        SamplingRule::SegmentMiddle,
        SamplingRule::SegmentEnd,
        SamplingRule::SegmentMiddleWithLast,
    ];

    /// The command-line name (`segment-middle`, `segment-end`, `segment-middle-with-last`).
    pub fn name(self) -> &'static str {
        match self {
            SamplingRule::SegmentMiddle => "segment-middle",
            SamplingRule::SegmentEnd => "segment-end",
            SamplingRule::SegmentMiddleWithLast => "segment-middle-with-last",
        }
    }

    /// A short tag for cache directory names (`mid`, `end`, `midlast`).
    pub fn tag(self) -> &'static str {
        match self {
            SamplingRule::SegmentMiddle => "mid",
            SamplingRule::SegmentEnd => "end",
            SamplingRule::SegmentMiddleWithLast => "midlast",
        }
    }
}

impl fmt::Display for SamplingRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A frame-sampling rule name that is not one of [`SamplingRule::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown frame sampling rule {0:?}; expected segment-middle, segment-end or \
     segment-middle-with-last"
)]
pub struct UnknownSamplingRule(pub String);

impl FromStr for SamplingRule {
    type Err = UnknownSamplingRule;

    /// Parses the command-line name; the manifest's snake_case spelling is accepted too.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let k = s.trim().to_ascii_lowercase().replace('_', "-");
        SamplingRule::ALL
            .into_iter()
            .find(|r| r.name() == k)
            .ok_or_else(|| UnknownSamplingRule(s.to_string()))
    }
}

/// Indices of the `t` frames that `rule` picks from a trajectory of `n` frames, in order (see
/// [`SamplingRule`] for the formulas). Empty when `n` or `t` is zero; every index is `< n`.
pub fn sample_indices(rule: SamplingRule, n: usize, t: usize) -> Vec<usize> {
    if n == 0 || t == 0 {
        return Vec::new();
    }
    match rule {
        SamplingRule::SegmentMiddle => (0..t).map(|i| ((2 * i + 1) * n) / (2 * t)).collect(),
        SamplingRule::SegmentEnd => (0..t)
            .map(|i| ((i + 1) * n / t).saturating_sub(1))
            .collect(),
        SamplingRule::SegmentMiddleWithLast => {
            let (m, head) = (t - 1, n - 1);
            (0..m)
                .map(|i| ((2 * i + 1) * head) / (2 * m))
                .chain(std::iter::once(n - 1))
                .collect()
        }
    }
}

/// Training sampling: one uniformly random frame from each of `t` equal segments.
pub fn segment_random_indices<R: rand::Rng>(n: usize, t: usize, rng: &mut R) -> Vec<usize> {
    if n == 0 || t == 0 {
        return Vec::new();
    }
    (0..t)
        .map(|i| {
            let lo = i * n / t;
            let hi = ((i + 1) * n / t).max(lo + 1);
            rng.random_range(lo..hi).min(n - 1)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use SamplingRule::*;

    #[test]
    fn segment_middles() {
        let s = |n, t| sample_indices(SegmentMiddle, n, t);
        assert_eq!(s(60, 4), vec![7, 22, 37, 52]);
        assert_eq!(s(4, 4), vec![0, 1, 2, 3]);
        assert_eq!(s(1, 4), vec![0, 0, 0, 0]);
        assert_eq!(s(2, 4), vec![0, 0, 1, 1]);
        assert_eq!(s(5, 4), vec![0, 1, 3, 4]);
        assert!(s(0, 4).is_empty());
        assert!(s(60, 0).is_empty());
    }

    #[test]
    fn segment_ends() {
        let s = |n, t| sample_indices(SegmentEnd, n, t);
        assert_eq!(s(60, 4), vec![14, 29, 44, 59]);
        assert_eq!(s(5, 4), vec![0, 1, 2, 4]);
        assert_eq!(s(2, 4), vec![0, 0, 0, 1]);
        assert_eq!(s(1, 4), vec![0, 0, 0, 0]);
        assert_eq!(s(60, 1), vec![59]);
        assert!(s(0, 4).is_empty());
    }

    #[test]
    fn segment_middles_with_last() {
        let s = |n, t| sample_indices(SegmentMiddleWithLast, n, t);
        assert_eq!(s(60, 4), vec![9, 29, 49, 59]);
        assert_eq!(s(61, 4), vec![10, 30, 50, 60]);
        assert_eq!(s(2, 4), vec![0, 0, 0, 1]);
        assert_eq!(s(1, 4), vec![0, 0, 0, 0]);
        assert_eq!(s(60, 1), vec![59]);
        assert!(s(0, 4).is_empty());
    }

    #[test]
    fn every_rule_is_sorted_in_range_and_keeps_t_of_t() {
        for rule in SamplingRule::ALL {
            for n in 1..=70 {
                for t in 1..=12 {
                    let idx = sample_indices(rule, n, t);
                    assert_eq!(idx.len(), t, "{rule} n={n} t={t}");
                    assert!(idx.windows(2).all(|w| w[0] <= w[1]), "{rule} n={n} t={t}");
                    assert!(idx.iter().all(|&i| i < n), "{rule} n={n} t={t}");
                    if rule != SegmentMiddle {
                        assert_eq!(idx.last(), Some(&(n - 1)), "{rule} n={n} t={t}");
                    }
                }
            }
            // Client-side sampling then server-side sampling of the t frames sent keeps them.
            for t in 1..=12 {
                assert_eq!(
                    sample_indices(rule, t, t),
                    (0..t).collect::<Vec<_>>(),
                    "{rule}"
                );
            }
        }
    }

    #[test]
    fn names_round_trip() {
        for rule in SamplingRule::ALL {
            assert_eq!(rule.name().parse::<SamplingRule>(), Ok(rule));
            let json = serde_json::to_string(&rule).expect("json");
            assert_eq!(json, format!("\"{}\"", rule.name().replace('-', "_")));
            assert_eq!(json.trim_matches('"').parse::<SamplingRule>(), Ok(rule));
        }
        let e = "segment-start".parse::<SamplingRule>().unwrap_err();
        assert!(e.to_string().contains("segment-start"));
        assert_eq!(SamplingRule::default(), SegmentMiddle);
    }

    /// One case of `tests/fixtures/frame_sampling.json`.
    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct GoldenCase {
        n: usize,
        t: usize,
        rule: SamplingRule,
        indices: Vec<usize>,
    }

    const GOLDEN_N: [usize; 11] = [1, 2, 3, 4, 5, 7, 12, 59, 60, 61, 100];
    const GOLDEN_T: [usize; 4] = [1, 4, 6, 8];

    /// The golden cases, shared with the Rust and Python clients' tests, reproduce exactly and
    /// cover every rule on the whole (n, t) grid. `A2R_WRITE_SAMPLING_FIXTURE=1` rewrites the
    /// file from [`sample_indices`] (only for a deliberate change of a rule).
    #[test]
    fn golden_fixture() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/frame_sampling.json");
        if std::env::var_os("A2R_WRITE_SAMPLING_FIXTURE").is_some() {
            let mut lines = Vec::new();
            for rule in SamplingRule::ALL {
                for n in GOLDEN_N {
                    for t in GOLDEN_T {
                        let case = GoldenCase {
                            n,
                            t,
                            rule,
                            indices: sample_indices(rule, n, t),
                        };
                        lines.push(format!("  {}", serde_json::to_string(&case).expect("json")));
                    }
                }
            }
            std::fs::write(&path, format!("[\n{}\n]\n", lines.join(",\n"))).expect("write");
        }
        let text = std::fs::read_to_string(&path).expect("tests/fixtures/frame_sampling.json");
        let cases: Vec<GoldenCase> = serde_json::from_str(&text).expect("fixture JSON");
        let mut grid = Vec::new();
        for case in &cases {
            assert_eq!(
                sample_indices(case.rule, case.n, case.t),
                case.indices,
                "{case:?}"
            );
            grid.push((case.rule.name(), case.n, case.t));
        }
        let mut want: Vec<_> = SamplingRule::ALL
            .iter()
            .flat_map(|r| {
                GOLDEN_N
                    .iter()
                    .flat_map(move |&n| GOLDEN_T.iter().map(move |&t| (r.name(), n, t)))
            })
            .collect();
        grid.sort();
        want.sort();
        assert_eq!(
            grid, want,
            "the fixture must cover every rule on the (n, t) grid once"
        );
    }

    #[test]
    fn random_indices_stay_in_their_segments() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for n in [1usize, 3, 4, 7, 60] {
            for _ in 0..50 {
                let idx = segment_random_indices(n, 4, &mut rng);
                assert_eq!(idx.len(), 4);
                for (i, &k) in idx.iter().enumerate() {
                    assert!(k < n);
                    if n >= 4 {
                        assert!(k >= i * n / 4 && k < (i + 1) * n / 4, "n={n} i={i} k={k}");
                    }
                }
            }
        }
    }
}
