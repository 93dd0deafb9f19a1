//! Tests of the spherical k-means, the alignment and purity.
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
