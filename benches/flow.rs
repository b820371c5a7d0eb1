//! The paper's gradient flow, integrated as the stiff system it is, against a SciPy
//! reference of the same law run in the same process tree (`cargo bench -p benches --bench flow`).
//!
//! For each case the bench builds the start once (a random start, contracted into the
//! barrier's set `F` when it is outside, so that both sides run from the same point), then
//! times
//! - this crate's flow with the default method (`auto`: BDF, Dopri5 where it stalls) and,
//!   where it finishes, with Dopri5 alone (median of repeated runs);
//! - `benches/reference/flow_scipy.py` with LSODA on the same start (best of three), when
//!   `python3` with NumPy and SciPy is available (`pip install -r
//!   benches/reference/requirements.txt`); otherwise its columns say "n/a".
//!
//! It prints a Markdown table (the one in docs/performance.md). Compute times exclude
//! process start-up on both sides. Set `FLOW_BENCH_QUICK=1` for one repetition.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use spectral_design::control::Integrator;
use spectral_design::control::flow::{Controller, FlowSettings, random_start};
use spectral_design::design::TargetSpectrum;
use spectral_design::{Formation, Target};

struct Case {
    label: String,
    target: Target,
    target_file: PathBuf,
    moments: usize,
    seed: u64,
    dopri5: bool,
}

fn root() -> PathBuf {
    // The workspace root: benches/ is a package of its own.
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `n` robots uniform in a √(n/10) square (about the paper's density), c = 1, ℓ2, as a
/// formation target written to `dir`.
fn random_target(n: usize, dir: &Path) -> (Target, PathBuf) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + n as u64);
    let side = (n as f64 / 10.0).sqrt();
    let rows: Vec<Vec<f64>> = (0..n)
        .map(|_| vec![side * rng.random::<f64>(), side * rng.random::<f64>()])
        .collect();
    let json = serde_json::json!({
        "name": format!("{n} random robots"),
        "dim": 2, "c": 1.0, "metric": "l2", "formation": rows,
    });
    let file = dir.join(format!("random{n}.json"));
    std::fs::write(&file, json.to_string()).unwrap();
    (Target::load(&file).unwrap(), file)
}

/// The start both sides use: the paper's random start, contracted by this crate's own
/// remedy when it lies outside `F` (the contraction is then part of neither timing).
fn start_in_f(case: &Case) -> Formation {
    let t = &case.target;
    let start = random_start(t.n, t.model.dim, case.seed);
    let ts = TargetSpectrum::of(t).unwrap();
    let settings = FlowSettings::default()
        .with_moments(case.moments)
        .unwrap()
        .with_horizon(1e-9)
        .unwrap();
    let c = Controller::new(t, &ts, settings).unwrap();
    if c.in_feasible_set(start.coords()) {
        return start;
    }
    let flow = c.flow(&start).unwrap();
    let t0 = flow.report.start.flow_started_at;
    let k = flow.times.iter().position(|&t| t >= t0).unwrap();
    Formation::new(t.model.dim, flow.states[k].clone()).unwrap()
}

struct Ours {
    time_s: f64,
    evaluations: u64,
    error: f64,
    reached: bool,
    ended: String,
}

fn ours(case: &Case, start: &Formation, integrator: Integrator, repeats: usize) -> Ours {
    let ts = TargetSpectrum::of(&case.target).unwrap();
    let settings = FlowSettings::default()
        .with_moments(case.moments)
        .unwrap()
        .with_integrator(integrator);
    let c = Controller::new(&case.target, &ts, settings).unwrap();
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..repeats {
        let clock = Instant::now();
        let flow = c.flow(start).unwrap();
        times.push(clock.elapsed().as_secs_f64());
        last = Some(flow.report);
    }
    times.sort_by(f64::total_cmp);
    let r = last.unwrap();
    Ours {
        time_s: times[times.len() / 2],
        evaluations: r.motion.rhs_evaluations,
        error: r.motion.outcome.max_eigenvalue_error.unwrap_or(f64::NAN),
        reached: r.motion.t_final >= 2000.0 - 1e-9 || r.motion.converged,
        ended: format!("{:?}", r.motion.ended_by).to_lowercase(),
    }
}

struct Reference {
    time_s: f64,
    evaluations: u64,
    error: f64,
    reached: bool,
}

fn scipy(case: &Case, start: &Formation, dir: &Path) -> Option<Reference> {
    let start_file = dir.join(format!("start-{}-{}.json", case.moments, case.seed));
    std::fs::write(
        &start_file,
        serde_json::json!({"formation": start.rows()}).to_string(),
    )
    .unwrap();
    let out = Command::new("python3")
        .arg(root().join("benches/reference/flow_scipy.py"))
        .args(["--target", case.target_file.to_str().unwrap()])
        .args(["--start", start_file.to_str().unwrap()])
        .args(["--moments", &case.moments.to_string()])
        .args(["--method", "LSODA", "--repeat", "3", "--outside", "big"])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let line = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(line.lines().next()?).ok()?;
    Some(Reference {
        time_s: v["wall_time_s"].as_f64()?,
        evaluations: v["gradient_evaluations"].as_u64()?,
        error: v["max_eigenvalue_error"].as_f64().unwrap_or(f64::NAN),
        reached: v["t_final"].as_f64()? >= 2000.0 - 1e-9 || v["ended_by"] == "converged",
    })
}

fn main() {
    // `cargo bench` passes `--bench`; nothing to parse.
    let quick = std::env::var_os("FLOW_BENCH_QUICK").is_some();
    let repeats = if quick { 1 } else { 5 };
    let dir = tempfile::tempdir().unwrap();
    let load = |name: &str| {
        let file = root().join("targets").join(name);
        (Target::load(&file).unwrap(), file)
    };
    let mut cases = Vec::new();
    let (hex, hex_file) = load("hex.json");
    for seed in 1..=8 {
        cases.push(Case {
            label: format!("hexagon, s = 7, seed {seed}"),
            target: hex.clone(),
            target_file: hex_file.clone(),
            moments: 7,
            seed,
            dopri5: seed <= 2,
        });
    }
    for seed in 1..=3 {
        cases.push(Case {
            label: format!("hexagon, s = 4, seed {seed}"),
            target: hex.clone(),
            target_file: hex_file.clone(),
            moments: 4,
            seed,
            dopri5: true,
        });
    }
    let (rgg, rgg_file) = load("rgg10.json");
    for seed in 1..=3 {
        cases.push(Case {
            label: format!("rgg10, s = 4, seed {seed}"),
            target: rgg.clone(),
            target_file: rgg_file.clone(),
            moments: 4,
            seed,
            dopri5: false,
        });
    }
    for n in [20, 50] {
        let (t, file) = random_target(n, dir.path());
        cases.push(Case {
            label: format!("{n} random robots, s = 4"),
            target: t,
            target_file: file,
            moments: 4,
            seed: 1,
            dopri5: false,
        });
    }
    cases.push(Case {
        label: "rgg10, s = 10 (the paper's full cost)".into(),
        target: rgg.clone(),
        target_file: rgg_file.clone(),
        moments: 10,
        seed: 1,
        dopri5: false,
    });

    println!(
        "| work | auto: time | auto: evaluations | auto: max eigenvalue error | Dopri5: time \
         | SciPy LSODA: time | LSODA: evaluations | LSODA: error | speed-up |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for case in &cases {
        let start = start_in_f(case);
        let a = ours(case, &start, Integrator::Auto, repeats);
        let d = case
            .dopri5
            .then(|| ours(case, &start, Integrator::Dopri5, 1));
        let r = scipy(case, &start, dir.path());
        let mark = |reached: bool| if reached { "" } else { " (not reached)" };
        println!(
            "| {} | {:.2} ms{} | {} | {:.4} ({}) | {} | {} | {} | {} | {} |",
            case.label,
            1e3 * a.time_s,
            mark(a.reached),
            a.evaluations,
            a.error,
            a.ended,
            d.map_or("—".into(), |d| format!(
                "{:.0} ms, {} evaluations{}",
                1e3 * d.time_s,
                d.evaluations,
                mark(d.reached)
            )),
            r.as_ref().map_or("n/a".into(), |r| format!(
                "{:.1} ms{}",
                1e3 * r.time_s,
                mark(r.reached)
            )),
            r.as_ref()
                .map_or("n/a".into(), |r| r.evaluations.to_string()),
            r.as_ref()
                .map_or("n/a".into(), |r| format!("{:.4}", r.error)),
            r.as_ref()
                .map_or("n/a".into(), |r| format!("{:.0}×", r.time_s / a.time_s)),
        );
    }
}
