//! The offline designer: one hexagon start, and the 24-target suite of tests/optimize.rs
//! (docs/performance.md records the numbers).

use criterion::{Criterion, criterion_group, criterion_main};
use spectral_design::Target;
use spectral_design::design::{DesignSettings, Designer};
use spectral_design::design::{TargetSpectrum, check};

fn bench(c: &mut Criterion) {
    let hex =
        Target::load(concat!(env!("CARGO_MANIFEST_DIR"), "/../targets/hex.json").as_ref()).unwrap();
    let ts = TargetSpectrum::of(&hex).unwrap();
    let designer = Designer::new(&hex, &ts, DesignSettings::default()).unwrap();
    let mut k = 0;
    c.bench_function("design/hex one start", |b| {
        b.iter(|| {
            k += 1;
            designer.run_start(k % 64)
        })
    });
    let report = check(&hex);
    let mut group = c.benchmark_group("design");
    group.sample_size(10);
    group.bench_function("hex 16 starts", |b| b.iter(|| designer.run(&report)));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
