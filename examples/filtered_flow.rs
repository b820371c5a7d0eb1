//! The paper's gradient flow through the safety filter, from a random safe start: how it
//! ended, how long it took, the closest two robots came, and how far each moment stayed
//! above its target (the barrier's set F, which the filter keeps).
//!
//! `cargo run --release --example filtered_flow -- TARGET.json RADIUS [SEED]`
//! (without arguments: the hexagon at radius 0.3, seed 1)
//!
//! For instance, 50 robots at the paper's density:
//! `python3 scripts/random_target.py 50 1 > /tmp/rgg50.json` and then
//! `cargo run --release --example filtered_flow -- /tmp/rgg50.json 0.1`.

use spectral_design::design::realizability::TargetSpectrum;
use spectral_design::model::spectrum::moments_of_matrix;
use spectral_design::pipeline::random_safe_start;
use spectral_design::{Controller, FlowSettings, SafetyFilter, Target};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    if args.is_empty() {
        args = vec!["targets/hex.json".into(), "0.3".into()];
    }
    let [file, radius, rest @ ..] = args.as_slice() else {
        return Err("usage: filtered_flow TARGET.json RADIUS [SEED]".into());
    };
    let radius: f64 = radius.parse()?;
    let seed: u64 = rest.first().map_or(Ok(1), |s| s.parse())?;
    let target = Target::load(file.as_ref())?;
    let (n, dim) = (target.n, target.model.dim);
    let s = target.flow_moments();
    let controller = Controller::new(
        &target,
        &TargetSpectrum::resolve(&target),
        FlowSettings::default().with_moments(s)?,
    )?
    .with_safety(SafetyFilter::new(radius, dim)?)?;
    let start = random_safe_start(&target.model, n, seed, Some(radius), None)?;
    let flow = controller.flow(&start)?;
    let (report, m) = (&flow.report, &flow.report.motion);
    println!(
        "{n} robots, s = {s}, radius {radius}, seed {seed}: ended at t = {:.4} ({}) in {:.1} s",
        m.t_final, m.stop_reason, report.time_s
    );
    println!(
        "{} steps, {} QPs; closest pair {:.5}; final cost {:.3e}",
        m.steps,
        m.safety.as_ref().map_or(0, |f| f.qp_solves),
        m.safety
            .as_ref()
            .map_or(f64::NAN, |f| f.min_euclidean_distance),
        report.final_cost
    );
    let x: Vec<f64> = report.final_formation.concat();
    let moments = moments_of_matrix(&target.model.spectral_matrix(&x), s);
    for k in 2..=s {
        println!(
            "m_{k} − m*_{k} = {:.3e}",
            moments[k - 1] - report.target_moments[k - 1]
        );
    }
    Ok(())
}
