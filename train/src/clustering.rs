//! Failure clustering for the failure prompts (`docs/method.md`, "Failure clustering"): at the end of
//! every epoch each task's failure-video features are L2-normalised and grouped by spherical
//! k-means (cosine assignment, centres renormalised), and the new clusters are aligned to the
//! previous epoch's (exact assignment on centre similarity, Hungarian algorithm) so that failure
//! prompt `k` keeps meaning the same failure mode from epoch to epoch. Also cluster purity, to
//! check the clusters against known failure modes.
//!
//! Pure Rust on `f32` vectors; no tensors.
//!
//! Conventions:
//! - Empty clusters (fewer distinct failure directions than `k`, or no failures at all) are kept:
//!   there are always `k` centres; an empty cluster has size 0 and a **zero centre** (of the
//!   feature dimension; dimension 0 when there are no points). A zero centre has cosine 0 with
//!   everything, so it never attracts points and never outweighs a real match in alignment.
//! - Seeding is k-means++ with the cosine distance `1 - cos` (for unit vectors this is half the
//!   squared Euclidean distance, so it is exactly k-means++ on the sphere), driven by a
//!   [`StdRng`] seeded from `seed`: same inputs and seed, same result. [`spherical_kmeans`] keeps
//!   the best (least inertia) of [`DEFAULT_RESTARTS`] seedings drawn from that one generator,
//!   because a single k-means++ seeding occasionally puts two seeds in one true cluster and
//!   converges to a split-one-merge-two local minimum.
//! - Features whose norm is zero or not finite carry no direction: they are never seeds, add
//!   nothing to centres, count `1` each in the inertia, and are assigned to the first non-empty
//!   cluster (cluster 0 when every cluster is empty).
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Distances `1 - cos` at or below this count as zero (a point coinciding with a centre).
const DIST_EPS: f64 = 1e-6;

/// Result of [`spherical_kmeans`] (and of [`align_to_previous`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Clustering {
    /// `k` centres: unit vectors for non-empty clusters, zero vectors for empty ones.
    pub centres: Vec<Vec<f32>>,
    /// Cluster of each input point, in input order (each `< k`).
    pub assignments: Vec<usize>,
    /// Number of points in each cluster (`k` entries, summing to the number of points).
    pub sizes: Vec<usize>,
    /// Sum over points of `1 - cos(point, centre of its cluster)`.
    pub inertia: f64,
}

impl Clustering {
    /// Number of clusters `k` (empty ones included).
    pub fn k(&self) -> usize {
        self.centres.len()
    }

    /// Whether cluster `c` has no members (also true for `c >= k`).
    pub fn cluster_is_empty(&self, c: usize) -> bool {
        self.sizes.get(c).is_none_or(|&s| s == 0)
    }

    /// Indices of the points in cluster `c`, ascending.
    pub fn members(&self, c: usize) -> Vec<usize> {
        self.assignments
            .iter()
            .enumerate()
            .filter(|&(_, &a)| a == c)
            .map(|(i, _)| i)
            .collect()
    }
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| f64::from(x) * f64::from(y))
        .sum()
}

fn norm(a: &[f32]) -> f64 {
    dot(a, a).sqrt()
}

/// Cosine similarity of two arbitrary vectors (0 when either is zero or not finite); vectors of
/// different lengths are compared as if the shorter were zero-padded.
fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (na, nb) = (norm(a), norm(b));
    if !(na > 0.0 && nb > 0.0 && na.is_finite() && nb.is_finite()) {
        return 0.0;
    }
    let c = dot(a, b) / (na * nb);
    if c.is_finite() {
        c.clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

/// Scales `v` to unit norm in place, or zeroes it when its norm is zero or not finite. Returns
/// whether `v` is now a unit vector.
fn normalise_in_place(v: &mut [f32]) -> bool {
    let n = norm(v);
    if n > 0.0 && n.is_finite() {
        for x in v.iter_mut() {
            *x = (f64::from(*x) / n) as f32;
        }
        true
    } else {
        v.fill(0.0);
        false
    }
}

/// Cosine distance of a unit (or zero) point to a unit (or zero) centre.
fn distance(point: &[f32], centre: &[f32]) -> f64 {
    (1.0 - dot(point, centre)).max(0.0)
}

/// Index of the active centre most similar to `point` (lowest index on ties); 0 if none is active.
fn nearest(point: &[f32], centres: &[Vec<f32>], active: &[bool]) -> usize {
    let mut best: Option<(usize, f64)> = None;
    for (c, centre) in centres.iter().enumerate() {
        if !active[c] {
            continue;
        }
        let s = dot(point, centre);
        if best.is_none_or(|(_, bs)| s > bs) {
            best = Some((c, s));
        }
    }
    best.map_or(0, |(c, _)| c)
}

fn assign(points: &[Vec<f32>], centres: &[Vec<f32>], active: &[bool]) -> Vec<usize> {
    points.iter().map(|p| nearest(p, centres, active)).collect()
}

fn count_sizes(assignments: &[usize], k: usize) -> Vec<usize> {
    let mut sizes = vec![0; k];
    for &a in assignments {
        if let Some(s) = sizes.get_mut(a) {
            *s += 1;
        }
    }
    sizes
}

/// k-means++ seeding with the cosine distance. Centres that cannot be seeded (every remaining
/// point coincides with a seed) stay zero and inactive.
fn seed_centres(
    points: &[Vec<f32>],
    unit: &[bool],
    k: usize,
    dim: usize,
    rng: &mut StdRng,
) -> (Vec<Vec<f32>>, Vec<bool>) {
    let mut centres = vec![vec![0.0f32; dim]; k];
    let mut active = vec![false; k];
    let candidates: Vec<usize> = (0..points.len()).filter(|&i| unit[i]).collect();
    if candidates.is_empty() || k == 0 {
        return (centres, active);
    }
    let first = candidates[rng.random_range(0..candidates.len())];
    centres[0].clone_from(&points[first]);
    active[0] = true;
    let mut dist: Vec<f64> = points
        .iter()
        .zip(unit)
        .map(|(p, &u)| {
            let d = if u { distance(p, &centres[0]) } else { 0.0 };
            if d > DIST_EPS {
                d
            } else {
                0.0
            }
        })
        .collect();
    for c in 1..k {
        let total: f64 = dist.iter().sum();
        if total.is_nan() || total <= 0.0 {
            break;
        }
        let r = rng.random::<f64>() * total;
        let mut acc = 0.0;
        let mut pick = None;
        for (i, &d) in dist.iter().enumerate() {
            if d <= 0.0 {
                continue;
            }
            acc += d;
            pick = Some(i);
            if acc > r {
                break;
            }
        }
        let Some(pick) = pick else { break };
        centres[c].clone_from(&points[pick]);
        active[c] = true;
        for (i, d) in dist.iter_mut().enumerate() {
            if *d > 0.0 {
                let nd = distance(&points[i], &centres[c]);
                *d = if nd > DIST_EPS { d.min(nd) } else { 0.0 };
            }
        }
    }
    (centres, active)
}

/// Centres = normalised mean of members. A cluster without members gets a zero, inactive centre;
/// a cluster whose members cancel out (zero mean) keeps its previous centre.
fn update_centres(
    points: &[Vec<f32>],
    assignments: &[usize],
    prev: &[Vec<f32>],
    prev_active: &[bool],
    dim: usize,
) -> (Vec<Vec<f32>>, Vec<bool>) {
    let k = prev.len();
    let mut sums = vec![vec![0.0f64; dim]; k];
    let mut counts = vec![0usize; k];
    for (p, &a) in points.iter().zip(assignments) {
        if let (Some(sum), Some(count)) = (sums.get_mut(a), counts.get_mut(a)) {
            *count += 1;
            for (s, &x) in sum.iter_mut().zip(p) {
                *s += f64::from(x);
            }
        }
    }
    let mut centres = Vec::with_capacity(k);
    let mut active = Vec::with_capacity(k);
    for c in 0..k {
        if counts[c] == 0 {
            centres.push(vec![0.0; dim]);
            active.push(false);
            continue;
        }
        let mut v: Vec<f32> = sums[c].iter().map(|&s| s as f32).collect();
        if normalise_in_place(&mut v) {
            centres.push(v);
            active.push(true);
        } else {
            centres.push(prev[c].clone());
            active.push(prev_active[c]);
        }
    }
    (centres, active)
}

/// Re-seeds each empty cluster with the point farthest from its own centre, taken from a cluster
/// that keeps at least one member. Clusters for which no point is farther than [`DIST_EPS`] stay
/// empty. Returns whether any cluster was re-seeded.
fn reseed_empty(
    points: &[Vec<f32>],
    unit: &[bool],
    assignments: &mut [usize],
    centres: &mut [Vec<f32>],
    active: &mut [bool],
) -> bool {
    let k = centres.len();
    let mut sizes = count_sizes(assignments, k);
    let mut any = false;
    for c in 0..k {
        if sizes[c] > 0 {
            continue;
        }
        let mut best: Option<(usize, f64)> = None;
        for (i, p) in points.iter().enumerate() {
            let a = assignments[i];
            if !unit[i] || sizes[a] < 2 {
                continue;
            }
            let d = distance(p, &centres[a]);
            if d > DIST_EPS && best.is_none_or(|(_, bd)| d > bd) {
                best = Some((i, d));
            }
        }
        if let Some((i, _)) = best {
            let from = assignments[i];
            centres[c].clone_from(&points[i]);
            active[c] = true;
            sizes[from] -= 1;
            sizes[c] = 1;
            assignments[i] = c;
            any = true;
        } else {
            centres[c].fill(0.0);
            active[c] = false;
        }
    }
    any
}

/// Number of k-means++ seedings [`spherical_kmeans`] tries, keeping the one of least inertia.
/// One seeding lands in a split-one-merge-two local minimum a few percent of the time on
/// well-separated data; the best of several practically never does.
pub const DEFAULT_RESTARTS: usize = 4;

/// Spherical k-means of `features` into `k` clusters, best of [`DEFAULT_RESTARTS`] seedings
/// (see [`spherical_kmeans_with_restarts`]).
pub fn spherical_kmeans(features: &[Vec<f32>], k: usize, iters: usize, seed: u64) -> Clustering {
    spherical_kmeans_with_restarts(features, k, iters, seed, DEFAULT_RESTARTS)
}

/// Spherical k-means of `features` into `k` clusters.
///
/// Inputs are L2-normalised (vectors of different lengths are zero-padded to the longest);
/// centres are seeded k-means++-style with the cosine distance; each round assigns every point
/// to the centre of largest cosine similarity (lowest index on ties), sets each centre to the
/// normalised mean of its members and re-seeds empty clusters from the point farthest from its
/// centre. A run stops when the assignments no longer change or after `iters` rounds
/// (`iters = 0`: seeding and one assignment). The returned centres are the normalised means of
/// the returned assignments.
///
/// `restarts` runs (at least 1) are made one after the other from one [`StdRng`] seeded with
/// `seed`, and the run of least inertia is returned (the earliest on ties): deterministic for a
/// given input and seed.
///
/// Always returns `k` centres (`k = 0` is treated as 1, so that every point has a cluster);
/// with fewer distinct directions than `k` (fewer points, duplicates, or no points at all) the
/// surplus clusters are empty: size 0 and a zero centre.
pub fn spherical_kmeans_with_restarts(
    features: &[Vec<f32>],
    k: usize,
    iters: usize,
    seed: u64,
    restarts: usize,
) -> Clustering {
    let k = k.max(1);
    let dim = features.iter().map(Vec::len).max().unwrap_or(0);
    let mut unit = Vec::with_capacity(features.len());
    let points: Vec<Vec<f32>> = features
        .iter()
        .map(|f| {
            let mut v = f.clone();
            v.resize(dim, 0.0);
            unit.push(normalise_in_place(&mut v));
            v
        })
        .collect();

    let mut rng = StdRng::seed_from_u64(seed);
    let mut best = lloyd(&points, &unit, k, dim, iters, &mut rng);
    for _ in 1..restarts {
        let run = lloyd(&points, &unit, k, dim, iters, &mut rng);
        if run.inertia < best.inertia - 1e-9 {
            best = run;
        }
    }
    best
}

/// One seeded k-means run on normalised points.
fn lloyd(
    points: &[Vec<f32>],
    unit: &[bool],
    k: usize,
    dim: usize,
    iters: usize,
    rng: &mut StdRng,
) -> Clustering {
    let (mut centres, mut active) = seed_centres(points, unit, k, dim, rng);
    let mut assignments = assign(points, &centres, &active);
    for _ in 0..iters {
        let (mut new_centres, mut new_active) =
            update_centres(points, &assignments, &centres, &active, dim);
        let reseeded = reseed_empty(
            points,
            unit,
            &mut assignments,
            &mut new_centres,
            &mut new_active,
        );
        let new_assignments = assign(points, &new_centres, &new_active);
        let changed = new_assignments != assignments;
        centres = new_centres;
        active = new_active;
        assignments = new_assignments;
        if !changed && !reseeded {
            break;
        }
    }
    let (centres, _) = update_centres(points, &assignments, &centres, &active, dim);
    let sizes = count_sizes(&assignments, k);
    let inertia = points
        .iter()
        .zip(&assignments)
        .map(|(p, &a)| 1.0 - dot(p, &centres[a]))
        .sum();
    Clustering {
        centres,
        assignments,
        sizes,
        inertia,
    }
}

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

/// Cluster purity: the fraction of points whose cluster's majority true label is their own,
/// `Σ_clusters max_label |cluster ∩ label| / N`. Pairs beyond the shorter slice are ignored; with
/// no points the purity is 1 (vacuously pure).
pub fn purity(assignments: &[usize], truth: &[usize]) -> f64 {
    use std::collections::BTreeMap;
    let n = assignments.len().min(truth.len());
    if n == 0 {
        return 1.0;
    }
    let mut counts: BTreeMap<usize, BTreeMap<usize, usize>> = BTreeMap::new();
    for (&a, &t) in assignments.iter().zip(truth) {
        *counts.entry(a).or_default().entry(t).or_default() += 1;
    }
    let majority: usize = counts
        .values()
        .map(|labels| labels.values().copied().max().unwrap_or(0))
        .sum();
    majority as f64 / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn is_zero(a: &[f32]) -> bool {
        a.iter().all(|&x| x == 0.0)
    }

    fn gaussian(rng: &mut StdRng) -> f32 {
        // Box–Muller.
        let u1: f64 = rng.random::<f64>().max(1e-12);
        let u2: f64 = rng.random();
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
    }

    /// `m` orthonormal directions in `dim` dimensions (Gram–Schmidt on Gaussian vectors).
    fn orthonormal_directions(m: usize, dim: usize, rng: &mut StdRng) -> Vec<Vec<f32>> {
        let mut dirs: Vec<Vec<f32>> = Vec::new();
        while dirs.len() < m {
            let mut v: Vec<f32> = (0..dim).map(|_| gaussian(rng)).collect();
            for d in &dirs {
                let proj = dot(&v, d) as f32;
                for (x, y) in v.iter_mut().zip(d) {
                    *x -= proj * y;
                }
            }
            if normalise_in_place(&mut v) {
                dirs.push(v);
            }
        }
        dirs
    }

    /// `per` noisy points around each of `dirs`, interleaved, at random scales; with truth labels.
    fn mixture(
        dirs: &[Vec<f32>],
        per: usize,
        noise: f32,
        rng: &mut StdRng,
    ) -> (Vec<Vec<f32>>, Vec<usize>) {
        let mut points = Vec::new();
        let mut truth = Vec::new();
        for _ in 0..per {
            for (label, d) in dirs.iter().enumerate() {
                let scale = 0.5 + 2.5 * rng.random::<f32>();
                let p: Vec<f32> = d
                    .iter()
                    .map(|&x| scale * (x + noise * gaussian(rng)))
                    .collect();
                points.push(p);
                truth.push(label);
            }
        }
        (points, truth)
    }

    fn planted(seed: u64) -> (Vec<Vec<f32>>, Vec<usize>, Vec<Vec<f32>>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let dirs = orthonormal_directions(3, 16, &mut rng);
        let (points, truth) = mixture(&dirs, 60, 0.1, &mut rng);
        (points, truth, dirs)
    }

    fn assert_consistent(c: &Clustering, n: usize, k: usize) {
        assert_eq!(c.centres.len(), k);
        assert_eq!(c.sizes.len(), k);
        assert_eq!(c.assignments.len(), n);
        assert!(c.assignments.iter().all(|&a| a < k));
        assert_eq!(c.sizes, count_sizes(&c.assignments, k));
        for (centre, &size) in c.centres.iter().zip(&c.sizes) {
            if size == 0 {
                assert!(is_zero(centre), "empty cluster with non-zero centre");
            } else {
                assert!((norm(centre) - 1.0).abs() < 1e-5, "centre not unit");
            }
        }
        assert!(c.inertia.is_finite() && c.inertia >= -1e-6);
    }

    /// The label map `from -> to` if `b` is `a` relabelled by a bijection.
    fn relabelling(a: &[usize], b: &[usize]) -> Option<Vec<(usize, usize)>> {
        use std::collections::BTreeMap;
        let mut fwd = BTreeMap::new();
        let mut back = BTreeMap::new();
        for (&x, &y) in a.iter().zip(b) {
            if *fwd.entry(x).or_insert(y) != y || *back.entry(y).or_insert(x) != x {
                return None;
            }
        }
        Some(fwd.into_iter().collect())
    }

    #[test]
    fn recovers_planted_clusters() {
        let (points, truth, dirs) = planted(1);
        let c = spherical_kmeans(&points, 3, 50, 7);
        assert_consistent(&c, points.len(), 3);
        let p = purity(&c.assignments, &truth);
        assert!(p >= 0.95, "purity {p}");
        let mut sizes = c.sizes.clone();
        sizes.sort_unstable();
        assert_eq!(sizes, vec![60, 60, 60]);
        // Every planted direction is matched by a centre.
        for d in &dirs {
            let best = c
                .centres
                .iter()
                .map(|centre| dot(d, centre))
                .fold(f64::MIN, f64::max);
            assert!(best > 0.95, "direction recovered with cos {best}");
        }
        // Inertia: noise of norm ~0.4 gives 1 - cos ≈ 0.07 per point.
        assert!(
            c.inertia < 0.2 * points.len() as f64,
            "inertia {}",
            c.inertia
        );
    }

    #[test]
    fn recovers_planted_clusters_for_many_seeds() {
        let (points, truth, _) = planted(2);
        for seed in 0..50 {
            let c = spherical_kmeans(&points, 3, 50, seed);
            assert_consistent(&c, points.len(), 3);
            let p = purity(&c.assignments, &truth);
            assert!(p >= 0.95, "seed {seed}: purity {p}");
        }
    }

    #[test]
    fn restarts_keep_the_least_inertia() {
        let (points, truth, _) = planted(2);
        let mut single_failures = 0;
        for seed in 0..50 {
            let single = spherical_kmeans_with_restarts(&points, 3, 50, seed, 1);
            let best = spherical_kmeans(&points, 3, 50, seed);
            // The first restart is the single run, so the best can only be as good or better.
            assert!(best.inertia <= single.inertia);
            if purity(&single.assignments, &truth) < 0.95 {
                single_failures += 1;
                assert!(best.inertia < single.inertia);
            }
        }
        // restarts = 0 behaves as 1.
        assert_eq!(
            spherical_kmeans_with_restarts(&points, 3, 50, 3, 0),
            spherical_kmeans_with_restarts(&points, 3, 50, 3, 1)
        );
        assert!(
            (1..50).contains(&single_failures),
            "single-start failures: {single_failures}"
        );
    }

    #[test]
    fn deterministic_for_a_seed() {
        let (points, _, _) = planted(3);
        let a = spherical_kmeans(&points, 3, 50, 11);
        let b = spherical_kmeans(&points, 3, 50, 11);
        assert_eq!(a, b);
    }

    #[test]
    fn input_scale_does_not_matter() {
        let (points, _, _) = planted(4);
        let scaled: Vec<Vec<f32>> = points
            .iter()
            .enumerate()
            .map(|(i, p)| p.iter().map(|&x| x * (1.0 + i as f32)).collect())
            .collect();
        let a = spherical_kmeans(&points, 3, 50, 5);
        let b = spherical_kmeans(&scaled, 3, 50, 5);
        assert_eq!(a.assignments, b.assignments);
    }

    #[test]
    fn alignment_undoes_a_seed_permutation() {
        let (points, _, _) = planted(5);
        let first = spherical_kmeans(&points, 3, 50, 0);
        let mut found = false;
        for seed in 1..200 {
            let other = spherical_kmeans(&points, 3, 50, seed);
            let Some(map) = relabelling(&first.assignments, &other.assignments) else {
                continue;
            };
            if map.iter().all(|&(x, y)| x == y) {
                continue;
            }
            // Same partition, different labels: aligning must restore the first labelling.
            let aligned = align_to_previous(&first.centres, other);
            assert_eq!(aligned.assignments, first.assignments);
            assert_eq!(aligned.sizes, first.sizes);
            assert_eq!(aligned.centres, first.centres);
            found = true;
            break;
        }
        assert!(found, "no seed gave a permuted labelling");
    }

    #[test]
    fn alignment_maps_a_hand_made_permutation_back() {
        let original = Clustering {
            centres: vec![
                vec![1.0, 0.0, 0.0],
                vec![0.0, 1.0, 0.0],
                vec![0.0, 0.0, 1.0],
            ],
            assignments: vec![0, 1, 2, 2, 1, 0, 0],
            sizes: vec![3, 2, 2],
            inertia: 0.25,
        };
        // New cluster j is original cluster perm[j].
        let perm = [2usize, 0, 1];
        let permuted = Clustering {
            centres: perm.iter().map(|&o| original.centres[o].clone()).collect(),
            assignments: original
                .assignments
                .iter()
                .map(|&a| perm.iter().position(|&o| o == a).unwrap())
                .collect(),
            sizes: perm.iter().map(|&o| original.sizes[o]).collect(),
            inertia: 0.25,
        };
        assert_ne!(permuted.assignments, original.assignments);
        let aligned = align_to_previous(&original.centres, permuted);
        assert_eq!(aligned, original);
    }

    #[test]
    fn alignment_follows_drifting_centres() {
        // Previous centres, and new centres that drifted a little and came out in another order.
        let prev = vec![
            vec![1.0, 0.1, 0.0],
            vec![0.0, 1.0, 0.2],
            vec![0.1, 0.0, 1.0],
        ];
        let new = Clustering {
            centres: vec![
                vec![0.2, 0.0, 0.9],
                vec![0.9, 0.2, 0.1],
                vec![0.0, 0.95, 0.1],
            ],
            assignments: vec![0, 1, 2, 1],
            sizes: vec![1, 2, 1],
            inertia: 0.0,
        };
        let aligned = align_to_previous(&prev, new);
        assert_eq!(aligned.assignments, vec![2, 0, 1, 0]);
        assert_eq!(aligned.sizes, vec![2, 1, 1]);
        assert_eq!(aligned.centres[0], vec![0.9, 0.2, 0.1]);
    }

    #[test]
    fn alignment_with_empty_clusters() {
        let prev = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![-1.0, 0.0]];
        // New clustering: cluster 0 empty, cluster 1 ≈ prev 2, cluster 2 ≈ prev 0.
        let new = Clustering {
            centres: vec![vec![0.0, 0.0], vec![-1.0, 0.0], vec![1.0, 0.0]],
            assignments: vec![1, 2, 2],
            sizes: vec![0, 1, 2],
            inertia: 0.0,
        };
        let aligned = align_to_previous(&prev, new);
        assert_eq!(aligned.assignments, vec![2, 0, 0]);
        assert_eq!(aligned.sizes, vec![2, 0, 1]);
        assert!(is_zero(&aligned.centres[1]));

        // Previous epoch had an empty cluster too (zero centre): labels still match.
        let prev = vec![vec![0.0, 0.0], vec![0.0, 1.0], vec![1.0, 0.0]];
        let new = Clustering {
            centres: vec![vec![1.0, 0.0], vec![0.0, 0.0], vec![0.0, 1.0]],
            assignments: vec![0, 2],
            sizes: vec![1, 0, 1],
            inertia: 0.0,
        };
        let aligned = align_to_previous(&prev, new);
        assert_eq!(aligned.assignments, vec![2, 1]);
        assert_eq!(aligned.sizes, vec![0, 1, 1]);
    }

    #[test]
    fn alignment_without_previous_centres_is_identity() {
        let (points, _, _) = planted(6);
        let c = spherical_kmeans(&points, 3, 50, 1);
        assert_eq!(align_to_previous(&[], c.clone()), c);
    }

    #[test]
    fn fewer_points_than_k() {
        let features = vec![vec![3.0, 0.0, 0.0, 0.0], vec![0.0, 0.0, 2.0, 0.0]];
        for seed in 0..10 {
            let c = spherical_kmeans(&features, 3, 20, seed);
            assert_consistent(&c, 2, 3);
            let mut sizes = c.sizes.clone();
            sizes.sort_unstable();
            assert_eq!(sizes, vec![0, 1, 1]);
            assert_ne!(c.assignments[0], c.assignments[1]);
            assert_eq!(c.centres[c.assignments[0]], vec![1.0, 0.0, 0.0, 0.0]);
            assert_eq!(c.centres[c.assignments[1]], vec![0.0, 0.0, 1.0, 0.0]);
            assert!(c.inertia.abs() < 1e-6);
            // Aligning onto an earlier full clustering works and keeps the partition.
            let prev = vec![
                vec![0.0, 0.0, 1.0, 0.0],
                vec![0.0, 1.0, 0.0, 0.0],
                vec![1.0; 4],
            ];
            let aligned = align_to_previous(&prev, c);
            assert_eq!(aligned.assignments[1], 0);
            assert_consistent(&aligned, 2, 3);
        }
    }

    #[test]
    fn duplicate_points_leave_clusters_empty() {
        let features = vec![vec![1.0, 1.0]; 5];
        let c = spherical_kmeans(&features, 3, 20, 3);
        assert_consistent(&c, 5, 3);
        let mut sizes = c.sizes.clone();
        sizes.sort_unstable();
        assert_eq!(sizes, vec![0, 0, 5]);
    }

    #[test]
    fn no_points() {
        let c = spherical_kmeans(&[], 3, 20, 0);
        assert_consistent(&c, 0, 3);
        assert_eq!(c.sizes, vec![0, 0, 0]);
        assert!(c.assignments.is_empty());
        assert_eq!(c.inertia, 0.0);
        let prev = vec![vec![1.0, 0.0]; 3];
        let aligned = align_to_previous(&prev, c);
        assert_eq!(aligned.sizes, vec![0, 0, 0]);
        assert_eq!(aligned.centres.len(), 3);
    }

    #[test]
    fn degenerate_features_do_not_panic() {
        let features = vec![
            vec![0.0, 0.0, 0.0],
            vec![f32::NAN, 1.0, 0.0],
            vec![1.0, 0.0, 0.0],
            vec![0.0, 1.0],
            vec![f32::INFINITY, 0.0, 0.0],
        ];
        let c = spherical_kmeans(&features, 3, 20, 0);
        assert_consistent(&c, 5, 3);
        // The two real directions are separated; directionless points count 1 each.
        assert_ne!(c.assignments[2], c.assignments[3]);
        assert!((c.inertia - 3.0).abs() < 1e-6, "inertia {}", c.inertia);
        // All points directionless: everything in cluster 0, all centres zero.
        let c = spherical_kmeans(&vec![vec![0.0; 4]; 3], 2, 5, 0);
        assert_eq!(c.assignments, vec![0, 0, 0]);
        assert_eq!(c.sizes, vec![3, 0]);
        assert!(c
            .centres
            .iter()
            .all(|centre| centre.len() == 4 && is_zero(centre)));
        assert!((c.inertia - 3.0).abs() < 1e-9);
        // k = 0 is treated as 1.
        let c = spherical_kmeans(&features, 0, 5, 0);
        assert_consistent(&c, 5, 1);
    }

    #[test]
    fn empty_cluster_is_reseeded_from_the_farthest_point() {
        let points = vec![vec![1.0, 0.0], vec![0.8, 0.6], vec![0.0, 1.0]];
        let unit = vec![true; 3];
        let mut assignments = vec![0, 0, 0];
        let mut centres = vec![vec![1.0, 0.0], vec![0.0, 0.0]];
        let mut active = vec![true, false];
        assert!(reseed_empty(
            &points,
            &unit,
            &mut assignments,
            &mut centres,
            &mut active
        ));
        assert_eq!(assignments, vec![0, 0, 1]);
        assert_eq!(centres[1], vec![0.0, 1.0]);
        assert!(active[1]);
        // A cluster of coinciding points cannot give a member away.
        let points = vec![vec![1.0, 0.0]; 2];
        let mut assignments = vec![0, 0];
        let mut centres = vec![vec![1.0, 0.0], vec![0.0, 0.0]];
        let mut active = vec![true, false];
        assert!(!reseed_empty(
            &points,
            &unit[..2],
            &mut assignments,
            &mut centres,
            &mut active
        ));
        assert_eq!(assignments, vec![0, 0]);
        assert!(!active[1]);
    }

    #[test]
    fn kmeans_improves_on_seeding() {
        let (points, _, _) = planted(8);
        for seed in 0..5 {
            let seeded = spherical_kmeans(&points, 3, 0, seed);
            let run = spherical_kmeans(&points, 3, 50, seed);
            assert!(run.inertia <= seeded.inertia + 1e-9);
        }
    }

    #[test]
    fn best_permutation_hand_made_3x3() {
        // Greedy (row 0 takes column 0) would give 0.9 + 0.1 + 0.5; the optimum swaps rows 0, 1.
        let sim = vec![
            vec![0.9, 0.8, 0.0],
            vec![0.85, 0.1, 0.0],
            vec![0.0, 0.0, 0.5],
        ];
        assert_eq!(best_permutation(&sim), vec![1, 0, 2]);
        let sim = vec![
            vec![0.1, 0.2, 0.9],
            vec![0.8, 0.1, 0.2],
            vec![0.3, 0.7, 0.1],
        ];
        assert_eq!(best_permutation(&sim), vec![2, 0, 1]);
    }

    fn brute_force_best(sim: &[Vec<f32>]) -> f64 {
        fn rec(sim: &[Vec<f32>], row: usize, used: &mut Vec<bool>) -> f64 {
            if row == sim.len() {
                return 0.0;
            }
            let mut best = f64::MIN;
            for j in 0..sim.len() {
                if !used[j] {
                    used[j] = true;
                    best = best.max(f64::from(sim[row][j]) + rec(sim, row + 1, used));
                    used[j] = false;
                }
            }
            best
        }
        rec(sim, 0, &mut vec![false; sim.len()])
    }

    #[test]
    fn best_permutation_matches_brute_force() {
        let mut rng = StdRng::seed_from_u64(42);
        for n in 1..=7 {
            for _ in 0..30 {
                let sim: Vec<Vec<f32>> = (0..n)
                    .map(|_| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect())
                    .collect();
                let perm = best_permutation(&sim);
                let mut sorted = perm.clone();
                sorted.sort_unstable();
                assert_eq!(sorted, (0..n).collect::<Vec<_>>());
                let value: f64 = perm
                    .iter()
                    .enumerate()
                    .map(|(i, &j)| f64::from(sim[i][j]))
                    .sum();
                let best = brute_force_best(&sim);
                assert!((value - best).abs() < 1e-6, "n {n}: {value} vs {best}");
            }
        }
    }

    #[test]
    fn best_permutation_ties_and_edge_cases() {
        assert_eq!(best_permutation(&[]), Vec::<usize>::new());
        assert_eq!(best_permutation(&vec![vec![0.0; 4]; 4]), vec![0, 1, 2, 3]);
        // Rows 1 and 2 are zero (empty clusters): they keep their own columns.
        let sim = vec![
            vec![0.0, 0.0, 0.0, 1.0],
            vec![0.0; 4],
            vec![0.0; 4],
            vec![1.0, 0.0, 0.0, 0.0],
        ];
        assert_eq!(best_permutation(&sim), vec![3, 1, 2, 0]);
        // Non-finite entries are avoided, and do not break the algorithm.
        let sim = vec![vec![f32::NAN, 0.5], vec![0.5, f32::NEG_INFINITY]];
        assert_eq!(best_permutation(&sim), vec![1, 0]);
        let sim = vec![vec![0.0, f32::INFINITY], vec![0.0, 0.0]];
        assert_eq!(best_permutation(&sim), vec![1, 0]);
        // Rectangular input is padded to a square.
        let perm = best_permutation(&[vec![0.0, 1.0, 0.0]]);
        assert_eq!(perm.len(), 3);
        assert_eq!(perm[0], 1);
    }

    #[test]
    fn purity_values() {
        assert_eq!(purity(&[0, 0, 1, 1, 1], &[5, 5, 5, 7, 7]), 0.8);
        assert_eq!(purity(&[2, 2, 0, 0], &[1, 1, 0, 0]), 1.0);
        assert_eq!(purity(&[0, 0, 0, 0], &[0, 1, 2, 3]), 0.25);
        assert_eq!(purity(&[], &[]), 1.0);
        // Invariant to relabelling clusters.
        assert_eq!(
            purity(&[0, 1, 1, 2], &[0, 0, 1, 1]),
            purity(&[2, 0, 0, 1], &[0, 0, 1, 1])
        );
    }

    #[test]
    fn serde_round_trip() {
        let (points, _, _) = planted(9);
        let c = spherical_kmeans(&points, 3, 50, 2);
        let json = serde_json::to_string(&c).unwrap();
        let back: Clustering = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c);
        assert_eq!(c.k(), 3);
        assert!(!c.cluster_is_empty(0) && c.cluster_is_empty(3));
        assert_eq!(c.members(0).len(), c.sizes[0]);
    }
}
