//! Which frames of a trajectory the model looks at.

/// Inference sampling: the middle of `t` equal segments of a trajectory of `n` frames,
/// `floor((2i + 1) * n / (2t))` for `i < t`. Clients reproduce it exactly (see the Python
/// client), so they can send only these frames. Empty when `n` or `t` is zero.
pub fn segment_middle_indices(n: usize, t: usize) -> Vec<usize> {
    if n == 0 || t == 0 {
        return Vec::new();
    }
    (0..t).map(|i| ((2 * i + 1) * n) / (2 * t)).collect()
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

    #[test]
    fn segment_middles() {
        assert_eq!(segment_middle_indices(60, 4), vec![7, 22, 37, 52]);
        assert_eq!(segment_middle_indices(4, 4), vec![0, 1, 2, 3]);
        assert_eq!(segment_middle_indices(1, 4), vec![0, 0, 0, 0]);
        assert_eq!(segment_middle_indices(2, 4), vec![0, 0, 1, 1]);
        assert_eq!(segment_middle_indices(5, 4), vec![0, 1, 3, 4]);
        assert!(segment_middle_indices(0, 4).is_empty());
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
