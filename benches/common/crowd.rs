//! The safety filter's hard case, shared by `benches/safety.rs`, `benches/scale.rs` and
//! `tests/safety.rs`: robots on a jittered grid with spacing 0.3, each asked to run to the
//! centroid at twice the speed limit through a filter of radius [`RADIUS`], so that
//! (nearly) every neighbouring pair's constraint binds.

use rand::{Rng, SeedableRng};

/// The crowd's safety radius. Since the pair barrier is measured in units of `r²`
/// (docs/safety.md), the rate allowed at the grid's spacing 0.3 is `γr²(h/r²)³`: 0.53 at
/// the radius 0.25 used before, which let all but 3 of 1 935 neighbouring pairs of a
/// 40 × 25 crowd through, and 0.025 at 0.28, where 1 897 of them bind (the old barrier
/// bound 1 939 at 0.25). The jitter keeps every pair at least 0.29 apart.
#[allow(dead_code)]
pub const RADIUS: f64 = 0.28;

/// `columns × rows` robots (stacked 2-D positions) and their requested velocities.
pub fn crowd(columns: usize, rows: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut x = Vec::new();
    for i in 0..columns {
        for j in 0..rows {
            x.push(0.3 * i as f64 + 0.01 * rng.random::<f64>());
            x.push(0.3 * j as f64 + 0.01 * rng.random::<f64>());
        }
    }
    let n = x.len() / 2;
    let c = [
        x.iter().step_by(2).sum::<f64>() / n as f64,
        x.iter().skip(1).step_by(2).sum::<f64>() / n as f64,
    ];
    let u = x
        .chunks(2)
        .flat_map(|p| {
            let (dx, dy) = (c[0] - p[0], c[1] - p[1]);
            let norm = (dx * dx + dy * dy).sqrt().max(1e-9);
            [2.0 * dx / norm, 2.0 * dy / norm]
        })
        .collect();
    (x, u)
}
