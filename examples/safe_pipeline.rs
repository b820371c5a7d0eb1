//! The whole pipeline with the safety filter on: check, design, then both motions
//! (the paper's gradient flow and design-then-go) kept at least a radius apart.
//!
//! `cargo run --release --example safe_pipeline`

use spectral_design::pipeline::run;
use spectral_design::{PipelineSettings, SafetyFilter, Target};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let target = Target::load("targets/hex.json".as_ref())?;
    let radius = 0.3;
    let filter = SafetyFilter::new(radius, target.model.dim)?;
    let settings = PipelineSettings::for_target(&target)
        .with_seed(2)
        .with_safety(Some(filter));
    let report = run(&target, None, &settings)?.report;

    for stage in &report.stages {
        println!("{:<8} {:?}", stage.stage, stage.status);
    }
    let c = report.comparison.expect("a realizable target is compared");
    for (name, m) in [("gradient flow", &c.flow), ("design-then-go", &c.direct)] {
        println!(
            "{name:<15} max eigenvalue error {:.2e}, min distance on the path {:.4} (radius {radius}), path length {:.3}",
            m.max_eigenvalue_error, m.min_distance, m.total_path_length
        );
        assert!(m.min_distance >= radius * (1.0 - 1e-6));
    }
    Ok(())
}
