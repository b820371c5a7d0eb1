//! One safety-filter QP at n = 50 (target: under 2 ms). Fifty robots on a jittered 10 × 5
//! grid with spacing 0.3 and safety radius 0.25, all asked to run to the centroid at
//! twice the speed limit, so that every neighbouring pair's constraint binds.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use spectral_design::control::safety::SafetyFilter;

fn crowd(n_side: (usize, usize), seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut x = Vec::new();
    for i in 0..n_side.0 {
        for j in 0..n_side.1 {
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

fn bench(c: &mut Criterion) {
    let filter = SafetyFilter::new(0.25, 2).unwrap();
    let (x, u) = crowd((10, 5), 1);
    // Make sure the benchmark measures a real QP, not the pass-through.
    let (_, solved) = filter.filter_counted(&x, &u).unwrap();
    assert!(solved);
    c.bench_function("safety QP, n = 50", |b| {
        b.iter(|| {
            filter
                .filter(std::hint::black_box(&x), std::hint::black_box(&u))
                .unwrap()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
