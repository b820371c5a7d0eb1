//! Scale: the design, the flow, one gradient and one safety QP for n = 50 … 1000 robots,
//! beside the SciPy reference of the same work run in the same process tree
//! (`cargo bench -p benches --bench scale`; docs/performance.md, "Scale", has the numbers).
//!
//! For each n:
//! - **target**: n robots uniform in a √(n/10) square (about the paper's density), c = 1,
//!   ℓ2, given by its eigenvalues;
//! - **design**: `Designer::run` with the default settings (16 starts, early stop);
//! - **flow**: the paper's flow, s = 4, horizon 2000, from the default random start
//!   (`random_start`, seed 1), with a budget of 5 000 steps; above 200 robots only with
//!   `SCALE_BENCH_FLOW=all`, since one run takes many minutes there;
//! - **gradient**: one evaluation of the eigenvalue cost (full spectrum) at that start,
//!   median of 7;
//! - **QP**: one safety-filter QP on a jittered grid of spacing 0.3, radius 0.28 (`crowd::RADIUS`), every
//!   robot asked to run to the centroid at twice the speed limit (as `benches/safety.rs`),
//!   median of 7.
//!
//! The SciPy side is `benches/reference/scale_scipy.py` on the same files, with a
//! wall-clock cap per item (`SCALE_BENCH_CAP` seconds, default 120), when `python3` with
//! NumPy, SciPy and clarabel is available; otherwise its columns say "n/a". Set
//! `SCALE_BENCH_SIZES=50,100` to choose the sizes and `SCALE_BENCH_THREADS=N` to size the
//! rayon pool (default: one thread per core; the SciPy side gets as many BLAS threads).

#[path = "common/crowd.rs"]
mod crowd;
#[path = "common/density.rs"]
mod density;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use spectral_design::control::costs::{EigenvalueCost, SpectralCost, evaluate};
use spectral_design::control::flow::{Controller, FlowSettings, random_start};
use spectral_design::control::safety::SafetyFilter;
use spectral_design::design::{DesignSettings, Designer, TargetSpectrum, check};

/// Step budget of the timed flows: the flows that reach the horizon take 600–2 800 steps;
/// one that needs more is crawling (see docs/performance.md) and is reported as such
/// rather than timed for many minutes.
const FLOW_STEPS: usize = 5_000;

fn root() -> PathBuf {
    // The workspace root: benches/ is a package of its own.
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The QP case: `n` robots on a jittered grid ([`crowd::crowd`]), as close to square as
/// `n` allows (50 = 10 × 5, 200 = 20 × 10, 500 = 25 × 20, 1000 = 40 × 25).
fn crowd_of(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut rows = (n as f64).sqrt() as usize;
    while !n.is_multiple_of(rows) {
        rows -= 1;
    }
    crowd::crowd(n / rows, rows, 1)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn timed<T>(repeats: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..repeats {
        let clock = Instant::now();
        last = Some(f());
        times.push(clock.elapsed().as_secs_f64());
    }
    (median(times), last.unwrap())
}

fn write_formation(file: &Path, coords: &[f64]) {
    let rows: Vec<Vec<f64>> = coords.chunks(2).map(<[f64]>::to_vec).collect();
    std::fs::write(file, serde_json::json!({ "formation": rows }).to_string()).unwrap();
}

fn scipy(target: &Path, start: &Path, work: &str, cap: f64, threads: usize) -> serde_json::Value {
    let out = Command::new("python3")
        .arg(root().join("benches/reference/scale_scipy.py"))
        .args(["--target", target.to_str().unwrap()])
        .args(["--start", start.to_str().unwrap()])
        .args(["--work", work])
        .args(["--max-seconds", &cap.to_string()])
        .args(["--blas-threads", &threads.to_string()])
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .output();
    match out {
        Ok(o) if o.status.success() => {
            serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null)
        }
        _ => serde_json::Value::Null,
    }
}

fn seconds(v: &serde_json::Value) -> String {
    v.as_f64().map_or("n/a".into(), |s| {
        if s < 1.0 {
            format!("{:.1} ms", 1e3 * s)
        } else {
            format!("{s:.2} s")
        }
    })
}

fn main() {
    let sizes: Vec<usize> = std::env::var("SCALE_BENCH_SIZES")
        .ok()
        .map(|v| v.split(',').filter_map(|s| s.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![50, 100, 200, 500, 1000]);
    let threads: usize = std::env::var("SCALE_BENCH_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .unwrap();
    let cap: f64 = std::env::var("SCALE_BENCH_CAP")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(120.0);
    let all_flows = std::env::var("SCALE_BENCH_FLOW").is_ok_and(|v| v == "all");
    let dir = tempfile::tempdir().unwrap();
    println!("{threads} threads; SciPy items capped at {cap} s\n");
    println!(
        "| n | design | design error | starts run | flow (s = 4) | flow ended | gradient | QP (pair rows) | SciPy design | SciPy flow | SciPy gradient | SciPy QP |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for n in sizes {
        let (t, target_file) = density::target(n, dir.path());
        let ts = TargetSpectrum::of(&t).unwrap();
        let report = check(&t);
        let (design_s, design) = timed(1, || {
            Designer::new(&t, &ts, DesignSettings::default())
                .unwrap()
                .run(&report)
        });
        let start = random_start(n, 2, 1);
        let start_file = dir.path().join(format!("start{n}.json"));
        write_formation(&start_file, start.coords());
        let flow = (n <= 200 || all_flows).then(|| {
            let settings = FlowSettings::default()
                .with_moments(4)
                .unwrap()
                .with_max_steps(FLOW_STEPS)
                .unwrap();
            let c = Controller::new(&t, &ts, settings).unwrap();
            timed(1, || c.flow(&start).unwrap().report)
        });
        let eig = EigenvalueCost::new(ts.eigenvalues.clone().unwrap());
        let (gradient_s, _) = timed(7, || {
            evaluate(&t.model, start.coords(), &eig as &dyn SpectralCost)
        });
        let (x, u) = crowd_of(n);
        let filter = SafetyFilter::new(crowd::RADIUS, 2).unwrap();
        let (_, solved) = filter.filter_counted(&x, &u).unwrap();
        assert!(solved, "the QP case must bind");
        let (qp_s, _) = timed(7, || filter.filter(&x, &u).unwrap());
        let crowd_file = dir.path().join(format!("crowd{n}.json"));
        write_formation(&crowd_file, &x);
        let work = if n <= 200 || all_flows {
            "gradient,design,flow"
        } else {
            "gradient,design"
        };
        let reference = scipy(&target_file, &start_file, work, cap, threads);
        let reference_qp = scipy(&target_file, &crowd_file, "qp", cap, threads);
        let capped = |v: &serde_json::Value| {
            if v["hit_cap"].as_bool() == Some(true) {
                format!(
                    " (cap; error {:.1e})",
                    v["max_eigenvalue_error"].as_f64().unwrap_or(f64::NAN)
                )
            } else if v.is_object() {
                format!(
                    " (error {:.1e})",
                    v["max_eigenvalue_error"].as_f64().unwrap_or(f64::NAN)
                )
            } else {
                String::new()
            }
        };
        let (flow_s, flow_end) = match &flow {
            Some((s, r)) => (
                format!("{s:.2} s"),
                format!(
                    "{:?} at t = {:.0}, error {:.3}",
                    r.motion.ended_by,
                    r.motion.t_final,
                    r.motion.outcome.max_eigenvalue_error.unwrap_or(f64::NAN)
                )
                .to_lowercase(),
            ),
            None => ("not run".into(), "—".into()),
        };
        println!(
            "| {n} | {design_s:.2} s | {:.1e} | {} of 16 | {flow_s} | {flow_end} | {:.1} ms | {:.1} ms ({}) | {}{} | {}{} | {} | {} |",
            design.max_error,
            design.starts,
            1e3 * gradient_s,
            1e3 * qp_s,
            reference_qp["qp"]["pair_rows"]
                .as_u64()
                .map_or("?".into(), |r| r.to_string()),
            seconds(&reference["design"]["wall_time_s"]),
            capped(&reference["design"]),
            seconds(&reference["flow"]["wall_time_s"]),
            capped(&reference["flow"]),
            seconds(&reference["gradient"]["wall_time_s"]),
            seconds(&reference_qp["qp"]["solve_and_setup_s"]),
        );
    }
}
