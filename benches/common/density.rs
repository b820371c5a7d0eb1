//! The benches' target at the paper's density, shared by `benches/scale.rs` and
//! `benches/filtered_flow.rs`: n robots uniform in a √(n/10) square, c = 1, ℓ2, given by
//! their eigenvalues.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use spectral_design::model::spectrum::eigenvalues;
use spectral_design::{Metric, NetworkModel, Target};

/// The eigenvalue target of `n` random robots, written to `dir`.
pub fn target(n: usize, dir: &Path) -> (Target, PathBuf) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7000 + n as u64);
    let side = (n as f64 / 10.0).sqrt();
    let x: Vec<f64> = (0..2 * n).map(|_| side * rng.random::<f64>()).collect();
    let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
    let l = eigenvalues(&model.adjacency(&x));
    let json = serde_json::json!({
        "name": format!("{n} random robots"), "dim": 2, "c": 1.0, "metric": "l2",
        "eigenvalues": l,
    });
    let file = dir.join(format!("target{n}.json"));
    std::fs::write(&file, json.to_string()).unwrap();
    (Target::load(&file).unwrap(), file)
}
