//! One gradient evaluation of the controller's costs at n = 7, 100 and 1000, for s = 4
//! and s = n (docs/performance.md records the numbers).

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use spectral_design::control::costs::{
    Barrier, EigenvalueCost, MomentCost, SpectralCost, Sum, evaluate, moment_scale,
};
use spectral_design::control::flow::random_start;
use spectral_design::model::spectrum::{eigenvalues, moments};
use spectral_design::{Metric, NetworkModel};

/// Random positions spread over `[0, √n]²`, so the typical weight stays moderate as `n`
/// grows.
fn formation(n: usize, seed: u64) -> Vec<f64> {
    let spread = (n as f64).sqrt();
    random_start(n, 2, seed)
        .coords()
        .iter()
        .map(|v| v * spread)
        .collect()
}

fn bench(c: &mut Criterion) {
    let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
    let mut group = c.benchmark_group("gradient");
    for n in [7usize, 100, 1000] {
        if n == 1000 {
            group.sample_size(10);
        }
        let x = formation(n, 1);
        let l = eigenvalues(&model.adjacency(&formation(n, 2)));
        for s in [4, n] {
            let m = moments(&l, s);
            let sigma = moment_scale(n, s);
            let cost = Sum::new(vec![
                Box::new(MomentCost::paper(m.clone()).with_scale(sigma).unwrap()),
                Box::new(Barrier::new(m, 1e-12).unwrap().with_scale(sigma).unwrap()),
            ]);
            group.bench_with_input(BenchmarkId::new(format!("moments s={s}"), n), &x, |b, x| {
                b.iter(|| evaluate(&model, x, &cost as &dyn SpectralCost))
            });
        }
        let eig = EigenvalueCost::new(l.clone());
        group.bench_with_input(BenchmarkId::new("eigenvalues", n), &x, |b, x| {
            b.iter(|| evaluate(&model, x, &eig as &dyn SpectralCost))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
