//! Aligning a new clustering to the previous epoch's: the permutation of the new clusters that
//! maximises the total centre similarity (Hungarian algorithm), applied to centres, sizes and
//! assignments, so that failure prompt `k` keeps meaning the same failure mode.
use super::{cosine, Clustering};

/// Relabels `c` so that new cluster `perm[i]` becomes cluster `i`. `perm` must be a permutation
/// of `0..c.k()`; assignments outside `0..k` are left as they are.
fn apply_permutation(c: Clustering, perm: &[usize]) -> Clustering {
    let k = c.centres.len();
    let mut inverse: Vec<usize> = (0..k).collect();
    for (i, &j) in perm.iter().enumerate() {
        if let Some(slot) = inverse.get_mut(j) {
            *slot = i;
        }
    }
    let centres = perm
        .iter()
        .map(|&j| c.centres.get(j).cloned().unwrap_or_default())
        .collect();
    let sizes = perm
        .iter()
        .map(|&j| c.sizes.get(j).copied().unwrap_or(0))
        .collect();
    let assignments = c
        .assignments
        .iter()
        .map(|&a| inverse.get(a).copied().unwrap_or(a))
        .collect();
    Clustering {
        centres,
        assignments,
        sizes,
        inertia: c.inertia,
    }
}

/// Relabels `new` so that its clusters match `prev_centres` (last epoch's centres, cluster `i` =
/// failure prompt `i`): the permutation maximising the total cosine similarity between
/// `prev_centres[i]` and the centre relabelled `i`, found exactly ([`best_permutation`]).
/// Assignments, sizes and centres are permuted together; the inertia is unchanged.
///
/// Empty clusters have zero centres (similarity 0), so they take whatever labels the real matches
/// leave. With no previous centres (first epoch) `new` is returned as it is; previous centres
/// beyond `new.k()` are ignored and missing ones count as zero vectors.
pub fn align_to_previous(prev_centres: &[Vec<f32>], new: Clustering) -> Clustering {
    let k = new.centres.len();
    if prev_centres.is_empty() || k == 0 {
        return new;
    }
    let similarity: Vec<Vec<f32>> = (0..k)
        .map(|i| {
            new.centres
                .iter()
                .map(|centre| {
                    prev_centres
                        .get(i)
                        .map_or(0.0, |p| cosine(p, centre) as f32)
                })
                .collect()
        })
        .collect();
    let perm = best_permutation(&similarity);
    apply_permutation(new, &perm)
}

/// Exact maximum-weight assignment: returns `perm` with `perm[row] = column`, a permutation
/// maximising `Σ similarity[row][perm[row]]` (Hungarian algorithm, O(n³)).
///
/// Ties (within about `1e-9` of the largest magnitude in the matrix) are broken towards keeping
/// rows on their own column, so an all-equal matrix gives the identity. A non-square (or ragged)
/// matrix is padded with zeros to a square of side `max(rows, columns)`, whose side is the length
/// of the result. NaN and -∞ count as less than every finite entry, +∞ as more.
pub fn best_permutation(similarity: &[Vec<f32>]) -> Vec<usize> {
    let n = similarity
        .iter()
        .map(Vec::len)
        .max()
        .unwrap_or(0)
        .max(similarity.len());
    if n == 0 {
        return Vec::new();
    }
    let entry = |i: usize, j: usize| -> f32 {
        similarity
            .get(i)
            .and_then(|row| row.get(j))
            .copied()
            .unwrap_or(0.0)
    };
    let (mut lo, mut hi) = (0.0f64, 0.0f64);
    for i in 0..n {
        for j in 0..n {
            let x = entry(i, j);
            if x.is_finite() {
                lo = lo.min(f64::from(x));
                hi = hi.max(f64::from(x));
            }
        }
    }
    let scale = lo.abs().max(hi.abs()).max(1.0);
    let tie = scale * 1e-9 / n as f64;
    let cost: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| {
                    let x = entry(i, j);
                    let s = if x.is_finite() {
                        f64::from(x)
                    } else if x == f32::INFINITY {
                        hi + 1.0
                    } else {
                        lo - 1.0
                    };
                    -s + if i == j { 0.0 } else { tie }
                })
                .collect()
        })
        .collect();
    let perm = hungarian_min(&cost);
    let mut seen = vec![false; n];
    let valid = perm.len() == n
        && perm
            .iter()
            .all(|&j| j < n && !std::mem::replace(&mut seen[j], true));
    if valid {
        perm
    } else {
        (0..n).collect()
    }
}

/// Minimum-cost perfect matching on a square matrix of finite costs (potentials/augmenting-path
/// Hungarian algorithm). Returns the column of each row.
#[allow(clippy::needless_range_loop)] // 1-based indices shared by several arrays
fn hungarian_min(cost: &[Vec<f64>]) -> Vec<usize> {
    let n = cost.len();
    // u: row potentials, v: column potentials, p[j]: row matched to column j (0 = none),
    // way[j]: previous column on the augmenting path. Index 0 is a virtual column.
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; n + 1];
    let mut p = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=n {
                if used[j] {
                    continue;
                }
                let cur = cost[i0 - 1][j - 1] - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            if j1 == 0 {
                // Only with non-finite costs; the caller falls back to the identity.
                return Vec::new();
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut row_to_col = vec![0usize; n];
    for j in 1..=n {
        if p[j] != 0 {
            row_to_col[p[j] - 1] = j - 1;
        }
    }
    row_to_col
}
