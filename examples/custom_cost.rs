//! The paper's gradient flow with a cost of your own.
//!
//! `cargo run --release --example custom_cost`
//!
//! Any `SpectralCost` (a function of the sorted eigenvalues and its derivative) can be
//! descended by the controller. This one matches the hexagon's eigenvalues, weighting each
//! error by 1/(|λ*_i| + 0.1): the small eigenvalues, which the paper's moment cost leaves
//! loosest, count most. It is compared with the plain eigenvalue cost from the same start.

use spectral_design::control::CostKind;
use spectral_design::control::costs::SpectralCost;
use spectral_design::control::flow::random_start;
use spectral_design::{Controller, FlowSettings, Target, TargetSpectrum};

/// `½ Σ w_i (λ_i − λ*_i)²` with `w_i = 1/(|λ*_i| + 0.1)`.
struct SmallEigenvaluesFirst {
    target: Vec<f64>,
    weights: Vec<f64>,
}

impl SmallEigenvaluesFirst {
    fn new(target: Vec<f64>) -> Self {
        let weights = target.iter().map(|l| 1.0 / (l.abs() + 0.1)).collect();
        SmallEigenvaluesFirst { target, weights }
    }
}

impl SpectralCost for SmallEigenvaluesFirst {
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64 {
        let mut value = 0.0;
        for i in 0..eigenvalues.len() {
            let e = eigenvalues[i] - self.target[i];
            derivative[i] = self.weights[i] * e;
            value += 0.5 * self.weights[i] * e * e;
        }
        value
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let target = Target::load("targets/hex.json".as_ref())?;
    let spectrum = TargetSpectrum::of(&target)?;
    let wanted = spectrum
        .eigenvalues
        .clone()
        .expect("the hexagon gives its eigenvalues");
    let start = random_start(target.n, target.model.dim, 4);
    let settings = FlowSettings::default().with_cost(CostKind::Eigen);

    let plain = Controller::new(&target, &spectrum, settings.clone())?.flow(&start)?;
    let custom = Controller::new(&target, &spectrum, settings)?
        .with_spectral_cost(Box::new(SmallEigenvaluesFirst::new(wanted.clone())))
        .flow(&start)?;

    println!("target      {}", row(&wanted));
    for (name, flow) in [("eigenvalues", &plain), ("small first", &custom)] {
        let o = &flow.report.motion.outcome;
        println!(
            "{name} {}   max error {:.2e}, {} evaluations",
            row(&o.final_eigenvalues),
            o.max_eigenvalue_error.unwrap_or(f64::NAN),
            flow.report.motion.rhs_evaluations
        );
    }
    Ok(())
}

fn row(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| format!("{v:+.4}"))
        .collect::<Vec<_>>()
        .join(" ")
}
