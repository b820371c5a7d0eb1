//! Check a target built in code: is there any formation whose network has this spectrum?
//!
//! `cargo run --release --example check`
//!
//! Three targets: the spectrum of a formation (realizable by construction), a spectrum
//! whose largest eigenvalue is not the largest in magnitude (Perron–Frobenius fails), and
//! the first moments of a network denser than exp(−c‖x‖) < 1 allows.

use spectral_design::{Target, Verdict, check};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let targets = [
        // A unit square of robots: its own spectrum.
        r#"{"name": "unit square", "dim": 2, "c": 1, "metric": "l2",
            "formation": [[0, 0], [1, 0], [0, 1], [1, 1]]}"#,
        // λ_min = −1.2 is larger in magnitude than λ_max = 1.1.
        r#"{"name": "no Perron root", "dim": 2, "c": 1, "metric": "l2",
            "eigenvalues": [-1.2, 0.1, 1.1]}"#,
        // m_2 = (1/n) Σ a_ij² < n − 1 whenever every weight is below 1.
        r#"{"name": "too dense", "dim": 2, "c": 1, "metric": "l2", "n": 4,
            "moments": [0, 3.5]}"#,
    ];
    for text in targets {
        let target = Target::from_json(text)?;
        let report = check(&target);
        println!("{}: {:?}", target.display_name(), report.verdict);
        for c in report.checks.iter().filter(|c| !c.passed) {
            println!("    fails {}: {}", c.name, c.detail);
        }
        if report.verdict == Verdict::Realizable {
            println!("    every necessary condition holds, and a formation is known");
        }
    }
    Ok(())
}
