//! One safety-filter QP at n = 50 (target: under 2 ms). Fifty robots on a jittered 10 × 5
//! grid with spacing 0.3 and safety radius 0.28 (`crowd::RADIUS`), all asked to run to the centroid at
//! twice the speed limit, so that every neighbouring pair's constraint binds.

use criterion::{Criterion, criterion_group, criterion_main};

#[path = "common/crowd.rs"]
mod crowd;
use crowd::crowd;
use spectral_design::control::safety::SafetyFilter;

fn bench(c: &mut Criterion) {
    let filter = SafetyFilter::new(crowd::RADIUS, 2).unwrap();
    let (x, u) = crowd(10, 5, 1);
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
