//! The on-disk cache of frozen frame-encoder tokens shared by the trainer and the evaluator:
//! one safetensors file (key `tokens`) per video, named after the video's key; and, for runs
//! that train the encoder's last blocks, of the hidden state before them ([`hidden_dir`]).
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::Tensor;

use adapt2reward::error::Result;
use adapt2reward::weights::{load_tensors, save_tensors};

/// The one naming scheme of cache directories, shared by the trainer and the evaluator:
/// `frame-tokens-<frame encoder sha256, 12 hex>-<W>x<H>`, then `-<rule tag><T>` when the cache
/// holds only the T frames a sampling rule picks (e.g. `-mid4`), nothing when it holds every
/// frame of each video; then `-r<C>x<R>` when the tokens are pooled into a region grid
/// (`temporal.region_grid`): grids with as many regions (4x3, 3x4, 6x2) hold different tokens
/// of the same shape, which the loader's shape check cannot tell apart.
pub fn dir(
    root: &Path,
    frame_encoder_sha256: &str,
    width: usize,
    height: usize,
    sampled: Option<(adapt2reward::sampling::SamplingRule, usize)>,
    regions: Option<adapt2reward::config::RegionGrid>,
) -> PathBuf {
    let sha = &frame_encoder_sha256[..frame_encoder_sha256.len().min(12)];
    let frames = match sampled {
        Some((rule, t)) => format!("-{}{t}", rule.tag()),
        None => String::new(),
    };
    let grid = match regions {
        Some(g) => format!("-r{}x{}", g.columns, g.rows),
        None => String::new(),
    };
    root.join(format!("frame-tokens-{sha}-{width}x{height}{frames}{grid}"))
}

/// The directory of a cache of hidden states: the frame encoder's output after its first
/// `split` layers, unpooled ([frames, 1 + patches, D]), which a run that trains the last
/// blocks caches instead of tokens. Named as [`dir`]'s without a region grid (the hidden state
/// precedes the pooling), then `-h<split>`.
pub fn hidden_dir(
    root: &Path,
    frame_encoder_sha256: &str,
    width: usize,
    height: usize,
    sampled: Option<(adapt2reward::sampling::SamplingRule, usize)>,
    split: usize,
) -> PathBuf {
    let tokens = dir(root, frame_encoder_sha256, width, height, sampled, None);
    let mut name = tokens.file_name().unwrap_or_default().to_os_string();
    name.push(format!("-h{split}"));
    tokens.with_file_name(name)
}

/// The cache key of a robot episode (the trainer's and the evaluator's, so that evaluating a
/// trained model reuses the tokens its training cached).
pub fn episode_key(id: &str) -> String {
    format!("robot/{id}")
}

/// The cache file of `key` in `dir`; `suffix` (e.g. `.aug1-…`) tells variants of one video apart.
pub fn file(dir: &Path, key: &str, suffix: &str) -> PathBuf {
    dir.join(format!("{}{suffix}.safetensors", key.replace('/', "__")))
}

/// The cached tokens [frames, positions, D], if the file exists, reads and holds `positions`
/// tokens per frame (an unreadable file, or one pooled for another temporal encoder, counts as
/// absent).
pub fn load(path: &Path, positions: usize) -> Option<Tensor> {
    if !path.is_file() {
        return None;
    }
    let t = load_tensors(path).ok()?.remove("tokens")?;
    (t.dims3().ok()?.1 == positions).then_some(t)
}

/// Writes `tokens` atomically (the directory is created as needed).
pub fn store(path: &Path, tokens: &Tensor) -> Result<()> {
    save_tensors(
        &HashMap::from([("tokens".to_string(), tokens.clone())]),
        path,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use adapt2reward::config::RegionGrid;
    use adapt2reward::sampling::SamplingRule;

    /// Region grids with the same number of regions get their own directories; no grid keeps
    /// the name of caches written before grids were named.
    #[test]
    fn region_grids_of_equal_size_do_not_share_a_cache() {
        let g = |columns, rows| Some(RegionGrid { columns, rows });
        let d = |r| {
            dir(
                Path::new("c"),
                "0123456789abcdef",
                112,
                84,
                Some((SamplingRule::SegmentMiddle, 4)),
                r,
            )
        };
        let names: Vec<PathBuf> = [g(4, 3), g(3, 4), g(6, 2), None]
            .into_iter()
            .map(d)
            .collect();
        for (i, a) in names.iter().enumerate() {
            for b in &names[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_eq!(
            names[3],
            Path::new("c/frame-tokens-0123456789ab-112x84-mid4")
        );
        assert_eq!(
            names[0],
            Path::new("c/frame-tokens-0123456789ab-112x84-mid4-r4x3")
        );
    }

    /// Hidden states after different layers, and tokens, never share a directory.
    #[test]
    fn hidden_states_of_each_split_have_their_own_directory() {
        let sampled = Some((SamplingRule::SegmentMiddle, 4));
        let h = |split| hidden_dir(Path::new("c"), "0123456789abcdef", 112, 84, sampled, split);
        assert_eq!(
            h(10),
            Path::new("c/frame-tokens-0123456789ab-112x84-mid4-h10")
        );
        assert_ne!(h(10), h(11));
        assert_ne!(
            h(11),
            dir(Path::new("c"), "0123456789abcdef", 112, 84, sampled, None)
        );
    }
}
