//! The paper's flow through the safety filter at scale: BDF against projected Euler in the
//! same run (`cargo bench -p benches --bench filtered_flow`; docs/safety.md, "Steps that hold a
//! velocity", has the numbers).
//!
//! For each n (`FILTERED_BENCH_SIZES`, default `30,50`; 200 takes minutes): the target of
//! `benches/common/density.rs`, radius 0.1, `s = 4`, horizon 2000, the safe random start
//! `pipeline::random_safe_start` (seed 1); each method with a budget of
//! `FILTERED_BENCH_STEPS` accepted steps (default 20 000), so that a crawling run is
//! reported with how far it got rather than timed for an hour.

#[path = "common/density.rs"]
mod density;

use std::time::Instant;

use spectral_design::control::Integrator;
use spectral_design::design::TargetSpectrum;
use spectral_design::pipeline::random_safe_start;
use spectral_design::{Controller, FlowSettings, SafetyFilter};

fn main() {
    let sizes: Vec<usize> = std::env::var("FILTERED_BENCH_SIZES")
        .unwrap_or_else(|_| "30,50".into())
        .split(',')
        .map(|s| {
            s.trim()
                .parse()
                .expect("FILTERED_BENCH_SIZES: robot counts")
        })
        .collect();
    let steps: usize = std::env::var("FILTERED_BENCH_STEPS").map_or(20_000, |s| {
        s.parse().expect("FILTERED_BENCH_STEPS: a count")
    });
    let radius = 0.1;
    let dir = tempfile::tempdir().unwrap();
    println!("| n | method | time | ended | t | steps | closest pair | final cost |");
    println!("|---|---|---|---|---|---|---|---|");
    for n in sizes {
        let (target, _) = density::target(n, dir.path());
        let spectrum = TargetSpectrum::resolve(&target);
        let start = random_safe_start(&target.model, n, 1, Some(radius), None).unwrap();
        for method in [Integrator::Bdf, Integrator::ProjectedEuler] {
            let settings = FlowSettings::default()
                .with_moments(4)
                .unwrap()
                .with_max_steps(steps)
                .unwrap()
                .with_integrator(method);
            let controller = Controller::new(&target, &spectrum, settings)
                .unwrap()
                .with_safety(SafetyFilter::new(radius, 2).unwrap())
                .unwrap();
            let clock = Instant::now();
            let flow = controller.flow(&start).unwrap();
            let time = clock.elapsed().as_secs_f64();
            let m = &flow.report.motion;
            println!(
                "| {n} | {} | {time:.2} s | {:?} | {:.1} | {} | {:.5} | {:.3e} |",
                method.name(),
                m.ended_by,
                m.t_final,
                m.steps,
                m.safety
                    .as_ref()
                    .map_or(f64::NAN, |s| s.min_euclidean_distance),
                flow.report.final_cost
            );
        }
    }
}
