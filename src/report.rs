//! Human-readable tables for stdout.

use std::fmt::Write;

use spectral_design::design::CheckReport;

/// A list of numbers at a fixed precision.
pub fn numbers(v: &[f64], precision: usize) -> String {
    let parts: Vec<String> = v.iter().map(|x| format!("{x:.precision$}")).collect();
    format!("[{}]", parts.join(", "))
}

/// The realizability report as text.
pub fn check_table(r: &CheckReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "target: {} (n = {})", r.target, r.n);
    match &r.eigenvalues {
        Some(l) => {
            let _ = writeln!(s, "eigenvalues: {}", numbers(l, 4));
        }
        None => {
            let _ = writeln!(s, "eigenvalues: not determined (truncated moments)");
        }
    }
    let _ = writeln!(s, "moments:     {}", numbers(&r.moments, 4));
    let _ = writeln!(s, "precision:   {}", r.precision);
    let _ = writeln!(s);
    let width = r
        .checks
        .iter()
        .map(|c| c.name.chars().count())
        .max()
        .unwrap_or(0);
    for c in &r.checks {
        let pad = width - c.name.chars().count();
        let _ = writeln!(
            s,
            "  {} {}{}  margin {:>10.3e}  {}",
            if c.passed { "pass" } else { "FAIL" },
            c.name,
            " ".repeat(pad),
            c.margin,
            c.detail
        );
    }
    let _ = writeln!(s);
    for note in &r.notes {
        let _ = writeln!(s, "note: {note}");
    }
    let _ = writeln!(s, "verdict: {}", r.verdict.name());
    s
}
