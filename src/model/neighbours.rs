//! Pairs of robots within a Euclidean distance of each other: an R-tree (rstar) for large
//! formations, the plain double loop for small ones.
//!
//! The safety filter needs, at every velocity evaluation, the pairs that could reach the
//! safety radius within the barrier's reach. At n = 1000 that is a few thousand of the
//! 500 000 pairs, and an R-tree finds them in `O(n log n)`.

use rstar::RTree;
use rstar::primitives::GeomWithData;

/// From this many robots on, the R-tree replaces the double loop. Building the tree costs
/// about as much as the loop's `n²/2` distance tests at a few dozen robots.
pub const INDEX_FROM: usize = 64;

type Indexed = GeomWithData<[f64; 3], usize>;

/// Robot `i` of stacked positions `x` as a point in `R³` (zero-padded: the Euclidean
/// distances of 1-D and 2-D formations do not change).
fn point(x: &[f64], dim: usize, i: usize) -> [f64; 3] {
    let mut p = [0.0; 3];
    p[..dim].copy_from_slice(&x[i * dim..(i + 1) * dim]);
    p
}

/// Calls `visit(i, j)` for every pair `i < j` of robots at Euclidean distance below
/// `radius`, and possibly for some further apart (callers test the distance themselves):
/// every pair when `n <` [`INDEX_FROM`] or the radius is not finite.
///
/// ```
/// use spectral_design::model::neighbours::for_each_pair_within;
/// let x: Vec<f64> = (0..100).flat_map(|i| [i as f64, 0.0]).collect();
/// let mut close = Vec::new();
/// for_each_pair_within(&x, 2, 1.5, |i, j| if j - i < 2 { close.push((i, j)) });
/// assert_eq!(close.len(), 99);
/// ```
pub fn for_each_pair_within(
    x: &[f64],
    dim: usize,
    radius: f64,
    mut visit: impl FnMut(usize, usize),
) {
    let n = x.len() / dim;
    if n < INDEX_FROM || !radius.is_finite() {
        for i in 0..n {
            for j in (i + 1)..n {
                visit(i, j);
            }
        }
        return;
    }
    let tree = RTree::bulk_load((0..n).map(|i| Indexed::new(point(x, dim, i), i)).collect());
    let r2 = radius * radius;
    let mut found: Vec<usize> = Vec::new();
    for i in 0..n {
        found.clear();
        found.extend(
            tree.locate_within_distance(point(x, dim, i), r2)
                .map(|g| g.data)
                .filter(|&j| j > i),
        );
        // The tree's order is its own; pairs are visited in index order so that the
        // QP built from them does not depend on the tree's layout.
        found.sort_unstable();
        for &j in &found {
            visit(i, j);
        }
    }
}

/// The smallest Euclidean distance between two robots, with the pair `(i, j)`, `i < j`:
/// each robot's nearest neighbour in an R-tree from [`INDEX_FROM`] robots on.
///
/// ```
/// use spectral_design::model::neighbours::closest_pair;
/// // Gaps 1.01, 1.03, 1.05, …: robots 0 and 1 are the closest pair.
/// let x: Vec<f64> = (0..80).flat_map(|i| [i as f64 * (1.0 + 0.01 * i as f64), 0.0]).collect();
/// let (d, i, j) = closest_pair(&x, 2);
/// assert_eq!((i, j), (0, 1));
/// assert!((d - 1.01).abs() < 1e-12);
/// ```
pub fn closest_pair(x: &[f64], dim: usize) -> (f64, usize, usize) {
    let n = x.len() / dim;
    if n < INDEX_FROM {
        return crate::model::network::min_pair_distance(x, dim, crate::model::network::Metric::L2);
    }
    let tree = RTree::bulk_load((0..n).map(|i| Indexed::new(point(x, dim, i), i)).collect());
    let mut best = (f64::INFINITY, 0, 1);
    for i in 0..n {
        let p = point(x, dim, i);
        // The nearest point is robot i itself, or a robot at the same place.
        if let Some(g) = tree.nearest_neighbor_iter(&p).find(|g| g.data != i) {
            let q = g.geom();
            let d2: f64 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum();
            let pair = (i.min(g.data), i.max(g.data));
            if (d2, pair) < (best.0, (best.1, best.2)) {
                best = (d2, pair.0, pair.1);
            }
        }
    }
    (best.0.sqrt(), best.1, best.2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn cloud(n: usize, dim: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n * dim).map(|_| 10.0 * rng.random::<f64>()).collect()
    }

    #[test]
    fn the_tree_finds_the_same_pairs_as_the_double_loop() {
        for dim in 1..=3 {
            let x = cloud(300, dim, dim as u64);
            let radius = 0.8;
            let dist = |i: usize, j: usize| -> f64 {
                (0..dim)
                    .map(|k| (x[i * dim + k] - x[j * dim + k]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            };
            let mut by_tree = Vec::new();
            for_each_pair_within(&x, dim, radius, |i, j| {
                if dist(i, j) < radius {
                    by_tree.push((i, j));
                }
            });
            let mut by_loop = Vec::new();
            for i in 0..300 {
                for j in (i + 1)..300 {
                    if dist(i, j) < radius {
                        by_loop.push((i, j));
                    }
                }
            }
            assert!(!by_loop.is_empty());
            assert_eq!(by_tree, by_loop, "dim {dim}");
        }
    }

    #[test]
    fn the_tree_finds_the_closest_pair() {
        for dim in 1..=3 {
            let x = cloud(500, dim, 10 + dim as u64);
            let by_loop = crate::model::network::min_pair_distance(
                &x,
                dim,
                crate::model::network::Metric::L2,
            );
            assert_eq!(closest_pair(&x, dim), by_loop, "dim {dim}");
        }
    }
}
