//! The decentralized controller: with R = ∞ and exact consensus it is the centralized
//! gradient; message passing gives the closed walks of tr(A^k); consensus converges at
//! the rate of the Metropolis matrix's spectral gap, which bounds the gradient error; a
//! disconnected network holds still; bad settings are refused.

mod common;

use common::*;
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use spectral_design::control::decentralized::{
    DecentralizedController, DecentralizedSettings, closed_walks, communication_links,
    metropolis_consensus, metropolis_matrix,
};
use spectral_design::control::flow::{Controller, CostKind, FlowSettings, random_start};
use spectral_design::design::TargetSpectrum;
use spectral_design::{Formation, Metric, NetworkModel, Target};

fn load(name: &str) -> Target {
    Target::load(target(name).as_ref()).unwrap()
}

/// A start in the barrier's set `F` (the first seed from 1 whose start is in it).
fn start_in_f(t: &Target, c: &Controller) -> Formation {
    (1..200)
        .map(|seed| random_start(t.n, t.model.dim, seed))
        .find(|f| c.in_feasible_set(f.coords()))
        .expect("some start is in F")
}

#[test]
fn with_infinite_range_every_velocity_is_the_centralized_gradient() {
    for (name, cost) in [
        ("hex.json", CostKind::Moments),
        ("hex.json", CostKind::Weighted),
        ("rgg10.json", CostKind::Moments),
        ("ring8.json", CostKind::Moments),
        ("cube-l1.json", CostKind::Moments),
        ("line5-l1.json", CostKind::Weighted),
    ] {
        let t = load(name);
        let ts = TargetSpectrum::resolve(&t);
        let settings = FlowSettings::default().with_cost(cost);
        let c = Controller::new(&t, &ts, settings).unwrap();
        let start = start_in_f(&t, &c);
        // One consensus round is exact on the complete network (W = 11ᵀ/n).
        let robots = DecentralizedController::new(
            &c,
            DecentralizedSettings::default()
                .with_consensus_rounds(1)
                .unwrap(),
        )
        .unwrap();
        let u = robots.velocity(start.coords()).expect("connected");
        let g = c.evaluate(start.coords()).gradient;
        let scale = g.iter().fold(0.0f64, |a, v| a.max(v.abs())).max(1.0);
        for (a, b) in u.iter().zip(&g) {
            assert!(
                (a + b).abs() <= 1e-9 * scale,
                "{name} {cost:?}: {a} vs {}",
                -b
            );
        }
    }
}

#[test]
fn message_passing_gives_the_closed_walks_of_tr_a_k() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for case in 0..40 {
        let n = rng.random_range(2..25);
        let d = rng.random_range(1..=3);
        let metric = if case % 2 == 0 {
            Metric::L2
        } else {
            Metric::L1
        };
        let side = (n as f64 / 5.0).powf(1.0 / d as f64);
        let x: Vec<f64> = (0..n * d).map(|_| rng.random_range(0.0..side)).collect();
        let range = [None, Some(0.5), Some(1.0), Some(2.0)][case % 4];
        let model = NetworkModel::new(d, rng.random_range(0.3..2.0), metric)
            .unwrap()
            .with_range(range)
            .unwrap();
        let a = model.adjacency(&x);
        let s = rng.random_range(1..=6);
        let walks = closed_walks(&communication_links(&model, &x), s);
        let mut power = DMatrix::identity(n, n);
        for k in 1..=s {
            power = &power * &a;
            for (i, w) in walks.iter().enumerate() {
                let want = power[(i, i)];
                assert!(
                    (w[k - 1] - want).abs() <= 1e-12 * (1.0 + want.abs()),
                    "case {case}, k = {k}, robot {i}: {} vs {want}",
                    w[k - 1]
                );
            }
            let trace: f64 = walks.iter().map(|w| w[k - 1]).sum();
            assert!((trace - power.trace()).abs() <= 1e-11 * (1.0 + power.trace().abs()));
        }
    }
}

/// The second largest `|λ|` of a Metropolis matrix.
fn rho(w: &DMatrix<f64>) -> f64 {
    let mut v = spectral_design::model::spectrum::eigenvalues(w);
    v.sort_by(|a, b| b.abs().total_cmp(&a.abs()));
    // The largest is the eigenvalue 1 of the constant vector.
    assert!((v[0] - 1.0).abs() < 1e-12);
    v[1].abs()
}

#[test]
fn consensus_converges_at_the_rate_of_the_spectral_gap() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut tested = 0;
    for _ in 0..60 {
        let n = rng.random_range(3..30);
        let x: Vec<f64> = (0..2 * n)
            .map(|_| rng.random_range(0.0..(n as f64 / 8.0).sqrt()))
            .collect();
        let model = NetworkModel::new(2, 1.0, Metric::L2)
            .unwrap()
            .with_range(Some(1.0))
            .unwrap();
        let links = communication_links(&model, &x);
        let w = metropolis_matrix(&links);
        let r = rho(&w);
        if r >= 1.0 - 1e-9 {
            continue; // disconnected: no convergence to the global average
        }
        tested += 1;
        let z0: Vec<Vec<f64>> = (0..n).map(|_| vec![rng.random_range(-1.0..1.0)]).collect();
        let mean = z0.iter().map(|z| z[0]).sum::<f64>() / n as f64;
        let spread = |z: &[Vec<f64>]| z.iter().map(|v| (v[0] - mean).powi(2)).sum::<f64>().sqrt();
        let e0 = spread(&z0);
        for k in [1, 3, 10, 30] {
            let mut z = z0.clone();
            metropolis_consensus(&mut z, &links, k);
            // The average is kept exactly, and the spread shrinks by ρ^K at least.
            let m = z.iter().map(|v| v[0]).sum::<f64>() / n as f64;
            assert!((m - mean).abs() < 1e-13);
            assert!(
                spread(&z) <= r.powi(k as i32) * e0 * (1.0 + 1e-9) + 1e-14,
                "K = {k}: {} > ρ^K e0 = {}",
                spread(&z),
                r.powi(k as i32) * e0
            );
        }
    }
    assert!(tested >= 20, "only {tested} connected cases");
}

#[test]
fn the_gradient_error_is_bounded_by_the_consensus_error() {
    // Ten robots within a range: after K rounds every robot's moment estimates are within
    // ρ^K·‖z⁰ − m̄‖ of the moments, and the velocity error within that times
    // Σ_k L_k ‖∂m_k/∂x‖ (docs/decentralized.md), where L_k bounds ∂²F/∂m_k².
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut checked = 0;
    for _ in 0..200 {
        let n = 10;
        let goal: Vec<f64> = (0..2 * n).map(|_| rng.random_range(0.0..2.0)).collect();
        let rows: Vec<Vec<f64>> = goal.chunks(2).map(<[f64]>::to_vec).collect();
        let t = Target::from_json(
            &serde_json::json!({"dim": 2, "c": 1, "metric": "l2", "range": 1.2,
                                "formation": rows})
            .to_string(),
        )
        .unwrap();
        let ts = TargetSpectrum::resolve(&t);
        let c = Controller::new(&t, &ts, FlowSettings::default()).unwrap();
        // A start a little contracted from the goal: every weight larger, so inside F.
        let x: Vec<f64> = goal
            .iter()
            .map(|v| 0.85 * v + rng.random_range(-0.02..0.02))
            .collect();
        if !c.in_feasible_set(&x) {
            continue;
        }
        let links = communication_links(&t.model, &x);
        let r = rho(&metropolis_matrix(&links));
        if r >= 1.0 - 1e-9 {
            continue;
        }
        let exact = c.evaluate(&x).gradient;
        let walks = closed_walks(&links, 4);
        let nf = n as f64;
        let mean: Vec<f64> = (0..4)
            .map(|q| walks.iter().map(|w| w[q]).sum::<f64>() / nf)
            .collect();
        let e0: f64 = walks
            .iter()
            .map(|w| (0..4).map(|q| (w[q] - mean[q]).powi(2)).sum::<f64>())
            .sum::<f64>()
            .sqrt();
        for k in [2, 5, 20] {
            let robots = DecentralizedController::new(
                &c,
                DecentralizedSettings::default()
                    .with_consensus_rounds(k)
                    .unwrap(),
            )
            .unwrap();
            let u = robots.velocity(&x).expect("connected");
            let err = r.powi(k as i32) * e0;
            let total: f64 = u
                .iter()
                .zip(&exact)
                .map(|(a, b)| (a + b).powi(2))
                .sum::<f64>()
                .sqrt();
            // L_k: the paper's cost has ∂²/∂m_k² = 1/(2k), the barrier ε/(m_k − m*_k)²
            // at its largest on the interval the estimates can reach.
            let model = &t.model;
            let a = model.adjacency(&x);
            // The bound holds while every estimate stays in F (outside, a robot follows
            // the cost without the barrier): the cases where it may not are skipped.
            if (2..=4).any(|km| mean[km - 1] - ts.moments[km - 1] - err <= 0.0) {
                continue;
            }
            let mut bound = 0.0;
            let mut power = DMatrix::identity(n, n);
            for km in 1..=4 {
                // ∂m_k/∂x through the chain rule with G = ∂m_k/∂A = k A^{k−1}/n.
                let g = &power * (km as f64 / nf);
                let grad = model.pull_back(&x, &a, &g);
                let norm = grad.iter().map(|v| v * v).sum::<f64>().sqrt();
                let gap = mean[km - 1] - ts.moments[km - 1] - err;
                let barrier = if km >= 2 { 1e-12 / (gap * gap) } else { 0.0 };
                bound += (1.0 / (2.0 * km as f64) + barrier) * err * norm;
                power = &power * &a;
            }
            assert!(
                total <= bound * (1.0 + 1e-6) + 1e-13,
                "K = {k}: ‖Δu‖ = {total:.3e} > bound {bound:.3e}"
            );
            checked += 1;
        }
        if checked >= 30 {
            break;
        }
    }
    assert!(checked >= 15, "only {checked} cases");
}

#[test]
fn a_disconnected_network_holds_still_and_says_so() {
    // Two far groups: within range 0.5 they cannot talk to each other.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("t.json");
    std::fs::write(
        &file,
        r#"{"dim": 2, "c": 1, "metric": "l2",
            "formation": [[0, 0], [0.3, 0], [0, 0.3], [5, 5], [5.3, 5], [5, 5.3]]}"#,
    )
    .unwrap();
    let start = dir.path().join("start.json");
    std::fs::write(
        &start,
        "[[0, 0], [0.25, 0.05], [0.05, 0.2], [5, 5], [5.2, 5.05], [5.1, 5.25]]",
    )
    .unwrap();
    let args = [
        "flow",
        file.to_str().unwrap(),
        "--from",
        start.to_str().unwrap(),
        "--decentralized",
        "--range",
        "0.5",
        "--horizon",
        "1",
    ];
    let v = json_ok(&run(&[&args[..], &["--json"]].concat()));
    let d = &v["decentralized"];
    assert_eq!(d["disconnected_at"], 0.0, "{d:#}");
    assert_eq!(d["disconnected_steps"], d["control_steps"]);
    // Nobody moved.
    assert_eq!(v["total_path_length"], 0.0);
    let table = run(&args);
    assert!(String::from_utf8_lossy(&table.stdout).contains("DISCONNECTED"));
}

#[test]
fn the_decentralized_flow_descends_like_the_centralized_one() {
    // The hexagon from the same start: the same law sampled every 0.002 time units ends
    // near the centralized flow's spectrum, and every robot learns every moment to 1e-12
    // (complete network).
    let o = run(&[
        "flow",
        &target("hex.json"),
        "--decentralized",
        "--control-period",
        "0.002",
        "--horizon",
        "50",
        "--json",
    ]);
    let v = json_ok(&o);
    let d = &v["decentralized"];
    assert!(d["max_consensus_error"].as_f64().unwrap() < 1e-12);
    assert_eq!(d["largest_neighbourhood"], 7);
    assert_eq!(d["rounds_per_step"], 1 + 3 + 20 + 20);
    // Every robot sends its position, three walk rows, 20 consensus messages on the
    // moments and 20 on the step's prediction to each of its six neighbours every step.
    assert_eq!(d["messages_per_robot_per_step"], 6.0 * 44.0);
    // It never leaves the barrier's set.
    assert_eq!(d["unbarred_robot_steps"], 0);
    let centralized = json_ok(&run(&[
        "flow",
        &target("hex.json"),
        "--horizon",
        "50",
        "--json",
    ]));
    let worst = |v: &serde_json::Value| {
        v["moment_errors"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e.as_f64().unwrap().abs())
            .fold(0.0, f64::max)
    };
    let (a, b) = (worst(&v), worst(&centralized));
    assert!(a < 0.2 && b < 0.2, "{a} vs {b}");
}

#[test]
fn bad_decentralized_settings_exit_2() {
    let hex = target("hex.json");
    for (flags, needle) in [
        (vec!["--range", "0"], "--range"),
        (vec!["--range", "-1"], "--range"),
        (vec!["--range", "nan"], "--range"),
        (vec!["--consensus-rounds", "0"], "--consensus-rounds"),
        (vec!["--consensus-rounds", "-2"], "--consensus-rounds"),
        (vec!["--control-period", "0"], "--control-period"),
        (vec!["--control-period", "inf"], "--control-period"),
        (vec!["--cost", "eigen"], "moments"),
    ] {
        let mut args = vec!["flow", hex.as_str(), "--decentralized"];
        args.extend(flags.iter().copied());
        let out = run(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("error: ") && err.trim_end().lines().count() == 1,
            "{err}"
        );
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    // The decentralized settings without --decentralized are a usage error.
    let out = run(&["flow", hex.as_str(), "--consensus-rounds", "3"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn a_start_outside_f_is_contracted_first() {
    // rgg10 within R = 0.8: the default start's moments are below the target's, so the
    // robots contract towards their centroid into F, then run the decentralized law, as
    // the centralized flow does; the trajectory is continuous across the two phases.
    let v = json_ok(&run(&[
        "flow",
        &target("rgg10.json"),
        "--decentralized",
        "--range",
        "0.8",
        "--horizon",
        "20",
        "--json",
    ]));
    let start = &v["start"];
    assert_eq!(start["in_feasible_set"], false, "{start:#}");
    assert!(start["remedy"].as_str().unwrap().contains("contract"));
    let t0 = start["flow_started_at"].as_f64().unwrap();
    assert!(t0 > 0.0);
    assert!((v["t_final"].as_f64().unwrap() - (t0 + 20.0)).abs() < 1e-9);
    assert_eq!(v["decentralized"]["unbarred_robot_steps"], 0);
}

/// `--max-steps` bounds the decentralized controller's control steps as it bounds the
/// centralized flow's integration steps; before, it was ignored with `--decentralized`
/// (the hexagon's horizon of 500 at the default period 0.01 is 50 000 control steps).
#[test]
fn the_step_limit_bounds_the_control_steps() {
    let hex = target("hex.json");
    let v = json_ok(&run(&[
        "flow",
        hex.as_str(),
        "--decentralized",
        "--max-steps",
        "40",
        "--json",
    ]));
    assert_eq!(
        v["decentralized"]["control_steps"], 40,
        "{}",
        v["decentralized"]
    );
    assert_eq!(v["ended_by"], "step_limit", "{}", v["stop_reason"]);
    let reason = v["stop_reason"].as_str().unwrap();
    assert!(
        reason.starts_with("the step limit (40 control steps) was reached at t = "),
        "{reason}"
    );
    // Forty steps of the default period 0.01 end at t = 0.4, far from the horizon.
    let t = v["t_final"].as_f64().unwrap();
    assert!((t - 0.4).abs() < 1e-9, "t_final {t}");
    assert_eq!(v["converged"], false);
}

/// Robots of the decentralized controller that leave the workspace are reported without
/// pointing at `--safety-radius`, which the decentralized controller refuses.
#[test]
fn a_decentralized_run_that_leaves_the_workspace_does_not_suggest_the_filter() {
    let out = run(&["flow", &target("line5-l1.json"), "--decentralized"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("WORKSPACE LEFT"))
        .unwrap_or_else(|| panic!("no workspace line: {text}"));
    assert!(
        line.ends_with("the decentralized controller has no safety filter to keep them inside"),
        "{line}"
    );
    assert!(!text.contains("--safety-radius"), "{text}");
}

/// A horizon the default step limit cannot reach is refused before the first step: at
/// `--control-period 1e-9` the default horizon 2000 is 2·10¹² control steps, and the run
/// had spent 174 s on a million of them before stopping at the limit. A limit the user
/// sets still bounds a run that stops there (above).
#[test]
fn a_horizon_beyond_the_default_step_limit_is_refused_up_front() {
    let hex = target("hex.json");
    let started = std::time::Instant::now();
    let out = run(&[
        "flow",
        hex.as_str(),
        "--decentralized",
        "--control-period",
        "1e-9",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("error: ") && err.trim_end().lines().count() == 1,
        "{err}"
    );
    assert!(
        err.contains(
            "the horizon 2000 at the control period 1e-9 takes 2e12 control steps, more than \
             the step limit 1000000"
        ),
        "{err}"
    );
    // Refused, not run: a million steps take minutes; the check takes the process start.
    assert!(started.elapsed().as_secs() < 60, "{:?}", started.elapsed());
    // Within the limit it runs: 1e-4 over a horizon of 1 is 10⁴ steps.
    let v = json_ok(&run(&[
        "flow",
        hex.as_str(),
        "--decentralized",
        "--control-period",
        "1e-4",
        "--horizon",
        "1",
        "--json",
    ]));
    assert_eq!(v["ended_by"], "horizon", "{}", v["stop_reason"]);
    assert_eq!(v["decentralized"]["control_steps"], 10_000);
}

/// A horizon of exactly as many control periods as the step limit is reached: the time
/// was a running sum of the period, which after 10⁵ sums of 0.003 fell short of 300 by
/// more than its rounding, and the run ended at the step limit "before the horizon".
#[test]
fn a_horizon_of_exactly_the_step_limit_is_reached() {
    let v = json_ok(&run(&[
        "flow",
        &target("hex.json"),
        "--decentralized",
        "--control-period",
        "0.003",
        "--horizon",
        "300",
        "--max-steps",
        "100000",
        "--json",
    ]));
    assert_eq!(v["ended_by"], "horizon", "{}", v["stop_reason"]);
    assert_eq!(v["decentralized"]["control_steps"], 100_000);
    assert_eq!(v["t_final"], 300.0);
}

/// The contraction into F keeps the decentralized controller's speed limit: robots
/// spread over a 100 × 100 square ran in at up to 55 under the stated limit of 1.
#[test]
fn a_contraction_from_far_apart_keeps_the_speed_limit() {
    let t = load("hex.json");
    let ts = TargetSpectrum::resolve(&t);
    let c = Controller::new(&t, &ts, FlowSettings::default().with_horizon(5.0).unwrap()).unwrap();
    let robots = DecentralizedController::new(&c, DecentralizedSettings::default()).unwrap();
    let run = robots.flow(&spread_hexagon_start(100.0)).unwrap();
    let entry = &run.report.flow.start;
    assert!(
        entry.barrier_active && entry.flow_started_at > 25.0,
        "{entry:?}"
    );
    let fastest = max_sampled_speed(&run.times, &run.states, 2, entry.flow_started_at);
    assert!(fastest <= 1.0 + 1e-6 && fastest > 0.99, "speed {fastest}");
}
