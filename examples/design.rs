//! Design a formation with `Designer` and export it.
//!
//! `cargo run --release --example design [OUT_DIR]`
//!
//! The hexagon of the paper's first example, with a minimum spacing of 0.6 between
//! robots: sixteen random starts, the best formation kept, and the files `optimize --out`
//! writes (the formation as a target file, CSV, SVG) in OUT_DIR (default: a directory
//! under the system's temporary directory). The exported formation is checked again.

use spectral_design::output::export;
use spectral_design::{DesignSettings, Designer, Target, TargetSpectrum, check};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut target = Target::load("targets/hex.json".as_ref())?;
    target.constraints.spacing = 0.6;
    let spectrum = TargetSpectrum::of(&target)?;
    let settings = DesignSettings::default().with_starts(16)?.with_seed(3);
    let designer = Designer::new(&target, &spectrum, settings)?;
    let report = designer.run(&check(&target));
    println!(
        "{:?}: max eigenvalue error {:.1e}, min distance {:.3} (spacing 0.6), {} of {} starts succeeded",
        report.verdict, report.max_error, report.min_distance, report.successes, report.starts
    );
    for (i, p) in report.formation.iter().enumerate() {
        println!("    robot {i}: ({:+.4}, {:+.4})", p[0], p[1]);
    }

    let dir = std::env::args()
        .nth(1)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("spectral-design-example"));
    export::prepare_dir(&dir)?;
    for path in export::write_all(&dir, &export::design_files(&target, &report))? {
        println!("wrote {}", path.display());
    }
    // The exported file is an ordinary target: its spectrum is the designed one.
    let again = Target::load(&dir.join("formation.json"))?;
    println!("re-checked: {:?}", check(&again).verdict);
    Ok(())
}
