//! Failure clustering for the failure prompts (`docs/method.md`, "Failure clustering"): at the end of
//! every epoch each task's failure-video features are L2-normalised and grouped by spherical
//! k-means (cosine assignment, centres renormalised), and the new clusters are aligned to the
//! previous epoch's (exact assignment on centre similarity, Hungarian algorithm) so that failure
//! prompt `k` keeps meaning the same failure mode from epoch to epoch. Also cluster purity, to
//! check the clusters against known failure modes.
//!
//! Pure Rust on `f32` vectors; no tensors. This file holds the k-means and purity, `align.rs`
//! the alignment across epochs.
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
mod align;
#[cfg(test)]
mod tests;

pub use align::{align_to_previous, best_permutation};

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
