//! The hexagon pipeline end to end (target: under 1 s): check, design (16 starts), the
//! gradient flow (s = 4, T = 2000) and design-then-go, as `spectral-design
//! targets/hex.json` runs them, without writing files.

use criterion::{Criterion, criterion_group, criterion_main};
use spectral_design::Target;
use spectral_design::pipeline::{PipelineSettings, run};

fn bench(c: &mut Criterion) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../targets/hex.json");
    let target = Target::load(&path).unwrap();
    let settings = PipelineSettings::for_target(&target);
    let mut group = c.benchmark_group("pipeline");
    group.sample_size(10);
    group.bench_function("hex, seed 1", |b| {
        b.iter(|| run(&target, None, &settings).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
