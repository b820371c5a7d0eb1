//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The built `spectral-design` binary.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_spectral-design"))
}

/// Run the binary with arguments.
pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("binary runs")
}

/// Every file in targets/.
pub fn target_files() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("targets");
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    files.sort();
    assert!(files.len() >= 7, "targets/ should hold at least 7 files");
    files
}

/// A path inside targets/.
pub fn target(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("targets")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

/// Assert a run that exited 0 (stderr shown if not), and parse its stdout as JSON.
pub fn json_ok(out: &Output) -> serde_json::Value {
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    json(out)
}

/// Parse stdout as JSON.
pub fn json(out: &Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}): {}\nstderr: {}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// A command line with a bad flag value: exit 2, one line that names the flag and says
/// what it must be.
pub fn assert_flag_error(out: &Output, flag: &str, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "exit code for {flag}: {err}");
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "one line expected: {err}"
    );
    assert!(
        err.contains(&format!("'{flag} ")),
        "error should name {flag}: {err}"
    );
    assert!(err.contains(needle), "error should say `{needle}`: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// Assert a bad-input failure: exit 2, one line on stderr naming `file` and containing
/// `needle`, no panic.
pub fn assert_bad_input(out: &Output, file: &str, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "exit code for {file}: stderr {err}"
    );
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "one line expected: {err}"
    );
    assert!(err.contains(file), "error should name {file}: {err}");
    assert!(err.contains(needle), "error should say `{needle}`: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

/// Truncate toward zero to two decimals, as the paper prints its numbers.
pub fn truncate2(x: f64) -> f64 {
    (x * 100.0).trunc() / 100.0
}

/// Property-test settings with `cases` cases, unless `PROPTEST_CASES` asks for more (for
/// stress runs: `PROPTEST_CASES=20000 cargo test --release --test costs`). The budget of
/// rejected inputs grows with the cases, so a stress run is not aborted for rejecting
/// the same fraction of inputs that a normal run rejects.
pub fn property_cases(cases: u32) -> proptest::test_runner::Config {
    let from_env = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse::<u32>().ok());
    let cases = from_env.map_or(cases, |e| e.max(cases));
    let mut config = proptest::test_runner::Config::with_cases(cases);
    config.max_global_rejects = config.max_global_rejects.max(4 * cases);
    config.max_local_rejects = config.max_local_rejects.max(16 * cases);
    config
}

/// The names of the conditions a check report failed.
pub fn failed_conditions(report: spectral_design::CheckReport) -> Vec<String> {
    report
        .checks
        .into_iter()
        .filter(|c| !c.passed)
        .map(|c| c.name)
        .collect()
}

/// `, "spacing": …, "workspace": …` fields that the formation `f` itself meets: the
/// spacing 0.999 times its closest pair (in `metric`), the box around it grown by `pad`.
pub fn own_constraints(
    f: &spectral_design::Formation,
    metric: spectral_design::Metric,
    pad: f64,
) -> String {
    let d = f.dim();
    let bound = |r: usize, pick: fn(f64, f64) -> f64, start: f64| {
        (0..f.n()).map(|i| f.position(i)[r]).fold(start, pick)
    };
    let lo: Vec<f64> = (0..d)
        .map(|r| bound(r, f64::min, f64::INFINITY) - pad)
        .collect();
    let hi: Vec<f64> = (0..d)
        .map(|r| bound(r, f64::max, f64::NEG_INFINITY) + pad)
        .collect();
    format!(
        r#", "spacing": {}, "workspace": {{"min": {lo:?}, "max": {hi:?}}}"#,
        0.999 * f.min_distance(metric).0
    )
}

/// An eigenvalue target from `n` robots uniform at the paper's density (a `√(n/10)` square,
/// c = 1, ℓ2, as `scripts/random_target.py` builds them), drawn with ChaCha8 from `seed`,
/// with its resolved spectrum.
pub fn density_target(
    n: usize,
    seed: u64,
) -> (
    spectral_design::Target,
    spectral_design::design::realizability::TargetSpectrum,
) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let side = (n as f64 / 10.0).sqrt();
    let x: Vec<f64> = (0..2 * n).map(|_| side * rng.random::<f64>()).collect();
    let model = spectral_design::NetworkModel::new(2, 1.0, spectral_design::Metric::L2).unwrap();
    let l = spectral_design::model::spectrum::eigenvalues(&model.adjacency(&x));
    let json = serde_json::json!({"dim": 2, "c": 1.0, "metric": "l2", "eigenvalues": l});
    let t = spectral_design::Target::from_json(&json.to_string()).unwrap();
    let ts = spectral_design::design::realizability::TargetSpectrum::of(&t).unwrap();
    (t, ts)
}

/// Asserts that a motion reached its horizon or its stopping rule, naming `what` and how
/// it ended otherwise.
pub fn assert_reached_its_end(m: &spectral_design::control::MotionReport, what: &str) {
    use spectral_design::control::Ending;
    assert!(
        matches!(m.ended_by, Ending::Horizon | Ending::Converged),
        "{what}: {} at t = {} after {} steps",
        m.stop_reason,
        m.t_final,
        m.steps
    );
}

/// The hexagon's robots spread over a square of side `side`: the default start's
/// positions scaled, so far apart that the network has (almost) vanished.
pub fn spread_hexagon_start(side: f64) -> spectral_design::Formation {
    let start = spectral_design::control::flow::random_start(7, 2, 3);
    let scale = side / start.coords().iter().fold(0.0f64, |a, v| a.max(v.abs()));
    spectral_design::Formation::new(2, start.coords().iter().map(|v| v * scale).collect()).unwrap()
}

/// The largest speed between consecutive samples of `states` at `times`, over the
/// samples up to `until`.
pub fn max_sampled_speed(times: &[f64], states: &[Vec<f64>], d: usize, until: f64) -> f64 {
    let mut fastest = 0.0f64;
    for k in 1..times.len() {
        if times[k] > until {
            break;
        }
        let dt = times[k] - times[k - 1];
        for (a, b) in states[k].chunks(d).zip(states[k - 1].chunks(d)) {
            let step = a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum::<f64>();
            fastest = fastest.max(step.sqrt() / dt);
        }
    }
    fastest
}

/// The paper's hexagon with its centre, stacked 2-D positions: six robots on the unit
/// circle and one at the origin.
pub fn hexagon() -> Vec<f64> {
    (0..6)
        .flat_map(|k| {
            let a = std::f64::consts::PI * k as f64 / 3.0;
            [a.cos(), a.sin()]
        })
        .chain([0.0, 0.0])
        .collect()
}
