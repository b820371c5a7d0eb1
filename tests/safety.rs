//! The safety filter: with it on, no pair comes closer than its radius along any path of
//! either controller, over many seeds; the filter changes velocities only when needed.

mod common;
#[path = "../benches/common/crowd.rs"]
mod crowd;

use common::*;
use spectral_design::Target;
use spectral_design::control::safety::{SafetyFilter, min_euclidean_distance};
use spectral_design::pipeline::{self, PipelineSettings};

fn min_along(states: &[Vec<f64>], d: usize) -> f64 {
    states
        .iter()
        .map(|x| min_euclidean_distance(x, d).0)
        .fold(f64::INFINITY, f64::min)
}

/// Runs the pipeline for `seeds` with the filter on and checks both motions: every stage
/// ran, no QP failed, and no pair came closer than the radius anywhere along either path
/// (the reports measure every straight segment between accepted steps, so they are at
/// most the sampled minimum). Returns the number of QPs solved, to show the filter acted.
fn check_seeds(file: &str, radius: Option<f64>, seeds: std::ops::RangeInclusive<u64>) -> u64 {
    let t = Target::load(target(file).as_ref()).unwrap();
    let mut settings = PipelineSettings::for_target(&t);
    if let Some(r) = radius {
        settings = settings.with_safety(Some(SafetyFilter::new(r, t.model.dim).unwrap()));
    }
    let r = settings.safety().expect("filter on").radius;
    let d = t.model.dim;
    let seeds: Vec<u64> = seeds.collect();
    let solves: Vec<u64> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .chunks(seeds.len().div_ceil(2))
            .map(|chunk| {
                let (t, settings) = (&t, &settings);
                scope.spawn(move || {
                    let mut solves = 0;
                    for &seed in chunk {
                        let run =
                            pipeline::run(t, None, &settings.clone().with_seed(seed)).unwrap();
                        let stages = &run.report.stages;
                        assert!(
                            run.report.first_incomplete().is_none(),
                            "{file} seed {seed}: {stages:?}"
                        );
                        let (flow, direct) = (run.flow.unwrap(), run.direct.unwrap());
                        for (name, states, report) in [
                            ("flow", &flow.states, flow.report.motion.safety.as_ref()),
                            (
                                "direct",
                                &direct.states,
                                direct.report.motion.safety.as_ref(),
                            ),
                        ] {
                            let report = report.expect("the filter reports");
                            assert!(report.failure.is_none(), "{:?}", report.failure);
                            let along = report.min_euclidean_distance;
                            assert!(along >= r, "{file} seed {seed} {name}: {along} < {r}");
                            assert!(along <= min_along(states, d) + 1e-12);
                            solves += report.qp_solves;
                        }
                    }
                    solves
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    solves.iter().sum()
}

#[test]
fn a_spaced_target_a_hundred_times_smaller_is_reached_as_at_unit_scale() {
    // grid9-spaced.json with every length divided by 100 (c times 100, so the spectrum is
    // the same): spacing 0.0045, radius 0.00405. With the pair barrier in absolute units
    // design-then-go crept at rates of 10⁻¹³ near its goals and ended at the horizon with
    // eigenvalue error 0.17 (147 s), the flow in a deadlock; in units of r² both motions
    // behave as at unit scale.
    let text = std::fs::read_to_string(target("grid9-spaced.json")).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let scale = 0.01;
    json["c"] = (json["c"].as_f64().unwrap() / scale).into();
    json["spacing"] = (json["spacing"].as_f64().unwrap() * scale).into();
    for side in ["min", "max"] {
        for v in json["workspace"][side].as_array_mut().unwrap() {
            *v = (v.as_f64().unwrap() * scale).into();
        }
    }
    let small = Target::from_json(&json.to_string()).unwrap();
    let unit = Target::load(target("grid9-spaced.json").as_ref()).unwrap();
    for (name, t) in [("unit", &unit), ("small", &small)] {
        let settings = PipelineSettings::for_target(t);
        let r = settings.safety().expect("filter on").radius;
        let run = pipeline::run(t, None, &settings).unwrap();
        let direct = run.direct.unwrap().report.motion;
        assert!(direct.converged, "{name}: {}", direct.stop_reason);
        let error = direct.outcome.max_eigenvalue_error.unwrap();
        assert!(error < 1e-8, "{name}: eigenvalue error {error}");
        for motion in [&direct, &run.flow.unwrap().report.motion] {
            let safety = motion.safety.as_ref().unwrap();
            assert!(safety.failure.is_none(), "{name}: {:?}", safety.failure);
            assert!(safety.min_euclidean_distance >= r, "{name}");
        }
    }
}

#[test]
fn hexagon_paths_keep_the_radius_over_many_seeds() {
    let solves = check_seeds("hex.json", Some(0.3), 1..=12);
    assert!(
        solves > 0,
        "the filter never acted: the test would prove nothing"
    );
}

#[test]
fn spaced_targets_keep_the_default_radius() {
    assert!(check_seeds("grid9-spaced.json", None, 1..=4) > 0);
    check_seeds("line5-l1.json", None, 1..=4);
}

/// Issue 9: with the filter on, runs died with "non-finite values at t = 2000" (28 of
/// 200 grid9 seeds, seed 6 among them; the hexagon at radius 0.9). The cause: a start the
/// contraction could not bring into F ran without the barrier, and its final cost was then
/// evaluated with the barrier. Now the contraction runs through the filter, and the final
/// cost is the one descended.
#[test]
fn stress_no_run_fails_with_the_filter_on() {
    check_seeds("grid9-spaced.json", None, 1..=40);
    check_seeds("hex.json", Some(0.9), 1..=24);
}

/// The 1000-seed version of the stress test, for stress runs
/// (`cargo test --release --test safety -- --ignored`); its result is in docs/safety.md.
#[test]
#[ignore]
fn stress_1000_seeds() {
    check_seeds("grid9-spaced.json", None, 1..=1000);
    check_seeds("hex.json", Some(0.9), 1..=1000);
}

#[test]
fn without_the_filter_the_same_runs_come_closer() {
    // The control for the test above: unfiltered, some hexagon run comes closer than 0.3.
    let t = Target::load(target("hex.json").as_ref()).unwrap();
    let settings = PipelineSettings::for_target(&t).with_safety(None);
    let closest = (1..=4)
        .map(|seed| {
            let run = pipeline::run(&t, None, &settings.clone().with_seed(seed)).unwrap();
            let r = &run.report;
            r.flow
                .as_ref()
                .unwrap()
                .motion
                .path
                .min_distance
                .min(r.direct.as_ref().unwrap().motion.path.min_distance)
        })
        .fold(f64::INFINITY, f64::min);
    assert!(closest < 0.3, "{closest}");
}

#[test]
fn the_filter_respects_the_speed_limit_and_changes_only_what_it_must() {
    let f = SafetyFilter::new(0.2, 2)
        .unwrap()
        .with_max_speed(0.5)
        .unwrap();
    // Three robots in a row, the outer two asked to squeeze the middle one.
    let x = [0.0, 0.0, 0.3, 0.0, 0.6, 0.0];
    let u_hat = [1.0, 0.0, 0.0, 0.1, -1.0, 0.0];
    let (u, solved) = f.filter_counted(&x, &u_hat).unwrap();
    assert!(solved);
    let feasible = |v: &[f64]| {
        let speeds = v.chunks(2).all(|w| w[0].hypot(w[1]) <= 0.5 + 1e-7);
        let pairs = [(0, 1), (1, 2), (0, 2)].iter().all(|&(i, j)| {
            let dx = [x[2 * i] - x[2 * j], x[2 * i + 1] - x[2 * j + 1]];
            let du = [v[2 * i] - v[2 * j], v[2 * i + 1] - v[2 * j + 1]];
            let h = dx[0] * dx[0] + dx[1] * dx[1] - 0.04;
            // The barrier in units of r²: ḣ ≥ −γr²(h/r²)³.
            2.0 * (dx[0] * du[0] + dx[1] * du[1]) >= -100.0 * 0.04 * (h / 0.04).powi(3) - 1e-7
        });
        speeds && pairs
    };
    assert!(feasible(&u), "{u:?}");
    // Optimal: no feasible velocity on a fine grid of blends between u, û, 0 and the
    // middle robot's request alone is closer to û.
    let dist = |v: &[f64]| {
        v.iter()
            .zip(&u_hat)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
    };
    let others = [
        vec![0.0; 6],
        vec![0.0, 0.0, 0.0, 0.1, 0.0, 0.0],
        u_hat.to_vec(),
    ];
    for other in &others {
        for k in 0..=100 {
            let s = k as f64 / 100.0;
            let v: Vec<f64> = u
                .iter()
                .zip(other)
                .map(|(a, b)| (1.0 - s) * a + s * b)
                .collect();
            if feasible(&v) {
                assert!(dist(&u) <= dist(&v) + 1e-7, "{v:?} is closer than {u:?}");
            }
        }
    }
    // The filter does not simply stop the robots: the middle one keeps its request.
    assert!((u[3] - 0.1).abs() < 1e-6, "{u:?}");
    // A request that is already safe passes through untouched.
    let calm = [0.01, 0.0, 0.0, 0.0, -0.01, 0.0];
    assert_eq!(f.filter_counted(&x, &calm).unwrap(), (calm.to_vec(), false));
}

#[test]
fn a_failed_qp_stops_the_robots_and_says_so() {
    // An iteration limit of 1 makes every binding QP fail: the robots must stop, safely,
    // and both reports must say why.
    let t = Target::load(target("hex.json").as_ref()).unwrap();
    let filter = SafetyFilter::new(0.3, 2)
        .unwrap()
        .with_max_iterations(1)
        .unwrap();
    let settings = PipelineSettings::for_target(&t)
        .with_safety(Some(filter))
        .with_horizon(200.0)
        .unwrap();
    let run = pipeline::run(&t, None, &settings).unwrap();
    let mut stopped = 0;
    let (flow, direct) = (run.flow.as_ref().unwrap(), run.direct.as_ref().unwrap());
    for (states, motion) in [
        (&flow.states, &flow.report.motion),
        (&direct.states, &direct.report.motion),
    ] {
        assert!(min_along(states, 2) >= 0.3);
        assert!(motion.safety.as_ref().unwrap().min_euclidean_distance >= 0.3);
        if let Some(failure) = &motion.safety.as_ref().unwrap().failure {
            stopped += 1;
            assert!(failure.contains("not solved"), "{failure}");
            assert!(
                motion.stop_reason.contains("safety filter failed"),
                "{}",
                motion.stop_reason
            );
            assert!(motion.stop_reason.contains("the robots stopped"));
            assert!(!motion.converged);
            assert!(
                motion.t_final < 200.0,
                "stopped early: t = {}",
                motion.t_final
            );
        }
    }
    assert!(stopped > 0, "no QP failed: the test would prove nothing");
    let c = run.report.comparison.as_ref().unwrap();
    assert!(c.flow.safety_failure.is_some() || c.direct.safety_failure.is_some());
    let text = c
        .rows()
        .iter()
        .map(|r| format!("{} {} {}", r.0, r.1, r.2))
        .collect::<String>();
    assert!(text.contains("safety stop"), "{text}");
}

#[test]
fn at_scale_the_nearby_pairs_give_a_velocity_safe_for_every_pair() {
    // 400 robots: the R-tree path. Every one of the 79 800 pair constraints is checked
    // on the returned velocity, not only the nearby ones the QP held.
    let (x, u_hat) = crowd::crowd(20, 20, 1);
    let filter = SafetyFilter::new(crowd::RADIUS, 2).unwrap();
    let (u, solved) = filter.filter_counted(&x, &u_hat).unwrap();
    assert!(solved);
    let n = 400;
    let (r2, gain) = (crowd::RADIUS * crowd::RADIUS, filter.gain);
    let mut binding = 0;
    for i in 0..n {
        let ui = &u[2 * i..2 * i + 2];
        assert!(ui[0].hypot(ui[1]) <= filter.max_speed * (1.0 + 1e-6));
        for j in (i + 1)..n {
            let xij = [x[2 * i] - x[2 * j], x[2 * i + 1] - x[2 * j + 1]];
            let h = xij[0] * xij[0] + xij[1] * xij[1] - r2;
            let rate =
                2.0 * (xij[0] * (u[2 * i] - u[2 * j]) + xij[1] * (u[2 * i + 1] - u[2 * j + 1]));
            let allowed = gain * r2 * (h / r2).powi(3);
            assert!(rate >= -allowed - 1e-6, "pair ({i}, {j}): rate {rate}");
            if rate <= -allowed + 1e-4 {
                binding += 1;
            }
        }
    }
    assert!(binding > 100, "only {binding} constraints bind");
    // Farther than the binding distance no pair can ever bind.
    let far = filter.binding_distance();
    assert!(far > crowd::RADIUS && far < 1.0, "binding distance {far}");
}

/// The paper's flow (`s = 4`) on `density_target(n, seed)` through a filter of radius
/// `r`, with the target's model.
fn filtered_controller(
    n: usize,
    seed: u64,
    r: f64,
) -> (spectral_design::Controller, spectral_design::NetworkModel) {
    use spectral_design::{Controller, FlowSettings, Metric, NetworkModel};
    let (t, ts) = density_target(n, seed);
    let controller = Controller::new(&t, &ts, FlowSettings::default().with_moments(4).unwrap())
        .unwrap()
        .with_safety(SafetyFilter::new(r, 2).unwrap())
        .unwrap();
    (controller, NetworkModel::new(2, 1.0, Metric::L2).unwrap())
}

/// Every recorded state of `flow` after its entry into F is inside it (`s = 4`).
fn assert_inside_f_after_entry(
    flow: &spectral_design::control::flow::Flow,
    model: &spectral_design::NetworkModel,
    what: &str,
) {
    use spectral_design::model::spectrum::moments_of_matrix;
    let target = &flow.report.target_moments;
    let entered = flow.report.start.flow_started_at;
    for (time, state) in flow.times.iter().zip(&flow.states) {
        if *time < entered {
            continue;
        }
        let moments = moments_of_matrix(&model.adjacency(state), 4);
        for k in 1..4 {
            assert!(
                moments[k] > target[k],
                "{what}: m_{} = {} not above {} at t = {time}",
                k + 1,
                moments[k],
                target[k]
            );
        }
    }
}

#[test]
fn filtered_flows_stay_in_the_barriers_set_and_reach_their_end() {
    // 30 robots at the paper's density, radius 0.1. The filter cuts the barrier's push
    // wherever it would bring robots too close; without the control-barrier rows of F in
    // its QP these flows were driven onto F's wall (margin 10⁻¹¹) within t = 0.2 and
    // stopped there, every step leaving F.
    let (n, r) = (30, 0.1);
    let (controller, model) = filtered_controller(n, 30, r);
    for seed in 1..=3 {
        let start = pipeline::random_safe_start(&model, n, seed, Some(r), None).unwrap();
        let flow = controller.flow(&start).unwrap();
        let m = &flow.report.motion;
        assert_reached_its_end(m, &format!("seed {seed}"));
        assert!(m.safety.as_ref().unwrap().min_euclidean_distance >= r);
        assert!(min_along(&flow.states, 2) >= r);
        assert_inside_f_after_entry(&flow, &model, &format!("seed {seed}"));
        assert!(
            flow.report.final_cost < 1e-3,
            "seed {seed}: cost {}",
            flow.report.final_cost
        );
    }
}

#[test]
fn a_controllers_row_is_kept_and_enters_the_jacobian() {
    use spectral_design::control::safety::HalfSpace;
    // Two robots far apart (no pair can bind), no speed limit in reach, and one row of the
    // controller's on robot 0, u_0x ≤ x_0/2, with the field û = M x.
    let f = SafetyFilter::new(0.1, 2)
        .unwrap()
        .with_max_speed(100.0)
        .unwrap();
    let m = nalgebra::DMatrix::from_row_slice(
        4,
        4,
        &[
            0.8, 0.1, 0.0, 0.0, //
            0.0, 0.3, 0.2, 0.0, //
            0.1, 0.0, -0.5, 0.0, //
            0.0, 0.0, 0.0, 0.2,
        ],
    );
    let row = |x: &[f64]| HalfSpace {
        normal: vec![1.0, 0.0, 0.0, 0.0],
        bound: 0.5 * x[0],
        bound_gradient: vec![0.5, 0.0, 0.0, 0.0],
        equality: false,
    };
    let field = |x: &[f64]| {
        let u_hat = (&m * nalgebra::DVector::from_column_slice(x))
            .as_slice()
            .to_vec();
        f.filter_keeping(x, &u_hat, &[row(x)]).unwrap()
    };
    let x = [0.6, 0.4, 5.0, 0.1];
    let (u, solved) = field(&x);
    // û_0x = 0.52 > 0.3: the row binds and only that coordinate changes.
    assert!(solved);
    assert!((u[0] - 0.3).abs() < 1e-7, "{u:?}");
    let u_hat = (&m * nalgebra::DVector::from_column_slice(&x))
        .as_slice()
        .to_vec();
    for k in 1..4 {
        assert!((u[k] - u_hat[k]).abs() < 1e-7, "{u:?} against {u_hat:?}");
    }
    // A row that holds at û changes nothing and solves no QP.
    let loose = HalfSpace {
        bound: 1.0,
        ..row(&x)
    };
    assert_eq!(
        f.filter_keeping(&x, &u_hat, &[loose]).unwrap(),
        (u_hat.clone(), false)
    );
    // The Jacobian on the active set, against central differences of the filtered field.
    let jac = f.jacobian_keeping(&x, &u_hat, &m, &[row(&x)]).unwrap();
    let step = 1e-5;
    for j in 0..4 {
        let (mut p, mut q) = (x, x);
        p[j] += step;
        q[j] -= step;
        let (up, uq) = (field(&p).0, field(&q).0);
        for i in 0..4 {
            let fd = (up[i] - uq[i]) / (2.0 * step);
            assert!(
                (jac[(i, j)] - fd).abs() < 1e-4,
                "∂u_{i}/∂x_{j}: {} against {fd}",
                jac[(i, j)]
            );
        }
    }
    assert!((jac[(0, 0)] - 0.5).abs() < 1e-9 && jac[(0, 1)].abs() < 1e-9);
    // Rows that do not fit are refused with a reason, not a panic.
    let short = HalfSpace {
        normal: vec![1.0; 3],
        ..row(&x)
    };
    let negative = HalfSpace {
        bound: -0.1,
        ..row(&x)
    };
    let equality = HalfSpace {
        equality: true,
        ..row(&x)
    };
    for (bad, says) in [
        (short, "3 normal"),
        (negative, "bound -0.1"),
        (equality, "an equality's bound 0.3"),
    ] {
        let e = f.filter_keeping(&x, &u_hat, &[row(&x), bad]).unwrap_err();
        assert!(
            e.to_string().starts_with("row 1 of") && e.to_string().contains(says),
            "{e}"
        );
    }
}

/// An equality row holds exactly through the filter, where each robot's speed limit
/// would part the two coordinates: robot 0 asks for (3, 0) and robot 1 for (3, 4), which
/// their speed limits alone cut to (1, 0) and (0.6, 0.8). Held equal in `x`, they share
/// one `x`-velocity, every speed within the limit, in the instantaneous filter and in a
/// held step; and an equality that `û` meets solves no QP.
#[test]
fn an_equality_row_keeps_two_coordinates_equal_through_the_speed_limits() {
    use spectral_design::control::safety::{Curvature, HalfSpace};
    let f = SafetyFilter::new(0.1, 2).unwrap();
    let x = [0.0, 0.0, 1.0, 0.5];
    let tie = HalfSpace {
        normal: vec![1.0, 0.0, -1.0, 0.0],
        bound: 0.0,
        bound_gradient: vec![0.0; 4],
        equality: true,
    };
    let u_hat = [3.0, 0.0, 3.0, 4.0];
    let alone = f.filter(&x, &u_hat).unwrap();
    assert!((alone[0] - alone[2]).abs() > 0.3, "{alone:?}");
    let held = f
        .step_keeping(
            &x,
            &u_hat,
            &Curvature::none(4),
            0.01,
            std::slice::from_ref(&tie),
            f64::INFINITY,
        )
        .unwrap()
        .0;
    for (u, what) in [
        (
            f.filter_keeping(&x, &u_hat, std::slice::from_ref(&tie))
                .unwrap()
                .0,
            "filter",
        ),
        (held, "held step"),
    ] {
        assert!((u[0] - u[2]).abs() < 1e-7, "{what}: {u:?}");
        assert!(u[0] > 0.5, "{what}: {u:?}");
        for ui in u.chunks(2) {
            let speed = ui.iter().map(|c| c * c).sum::<f64>().sqrt();
            assert!(speed <= 1.0 + 1e-7, "{what}: speed {speed}");
        }
    }
    let met = [0.5, 0.0, 0.5, 0.3];
    assert_eq!(
        f.filter_keeping(&x, &met, &[tie]).unwrap(),
        (met.to_vec(), false)
    );
}

#[test]
fn the_jacobian_weights_a_robot_held_by_its_speed_limit() {
    // Robot 0 is asked for 50 times its speed limit, past robot 1, which the pair row
    // stops; robot 1 is asked for little. The Newton matrix must say that moving robot 0
    // barely changes its velocity (the cone holds it) and that robot 1 takes up what the
    // pair row demands, as central differences of the filtered field do.
    let f = SafetyFilter::new(0.2, 2).unwrap();
    let m = nalgebra::DMatrix::from_row_slice(
        4,
        4,
        &[
            30.0, 5.0, -20.0, 0.0, //
            -4.0, 25.0, 0.0, 10.0, //
            0.5, 0.0, -0.4, 0.1, //
            0.0, 0.3, 0.2, -0.5,
        ],
    );
    let c = [3.0, 50.0, 0.1, 0.2];
    let u_hat = |x: &[f64]| -> Vec<f64> {
        let mx = &m * nalgebra::DVector::from_column_slice(x);
        (0..4).map(|k| mx[k] + c[k]).collect()
    };
    let x = [0.0, 0.0, 0.2, 0.05];
    let u = f.filter(&x, &u_hat(&x)).unwrap();
    let speed = |w: &[f64], i: usize| (w[2 * i].powi(2) + w[2 * i + 1].powi(2)).sqrt();
    assert!(
        (speed(&u, 0) - 1.0).abs() < 1e-6,
        "robot 0 at its limit: {u:?}"
    );
    assert!(speed(&u, 1) < 0.9, "robot 1 below it: {u:?}");
    let h: f64 = x[2].powi(2) + x[3].powi(2) - 0.04;
    let lhs = -2.0 * (-x[2] * (u[0] - u[2]) - x[3] * (u[1] - u[3]));
    // Binding, to the QP's accuracy at the scale of the velocity asked for (50).
    assert!(
        (lhs - 100.0 * 0.04 * (h / 0.04).powi(3)).abs() < 1e-4,
        "the pair row binds: {lhs}"
    );
    let jac = f.jacobian(&x, &u_hat(&x), &m).unwrap();
    let step = 1e-5;
    let mut worst = 0.0f64;
    for j in 0..4 {
        let (mut p, mut q) = (x, x);
        p[j] += step;
        q[j] -= step;
        let (up, uq) = (
            f.filter(&p, &u_hat(&p)).unwrap(),
            f.filter(&q, &u_hat(&q)).unwrap(),
        );
        for i in 0..4 {
            let fd = (up[i] - uq[i]) / (2.0 * step);
            worst = worst.max((jac[(i, j)] - fd).abs() / (1.0 + fd.abs()));
        }
    }
    // The interior-point solution leaves the pair row about 1% short of binding (slack
    // 1.5e-5 of 1.6e-3), so its derivatives differ from the active set's by about that:
    // 4.7e-3 here. Scaling robot 0's rows by v/‖û_0‖ after an unweighted projection was
    // 0.73 off.
    assert!(
        worst < 2e-2,
        "Newton matrix against central differences: {worst:.3e}\n{jac}"
    );
}

/// The smallest Euclidean distance between two robots along a step that moves `x` with
/// the velocity `u` held for `tau` (robots in `d` dimensions).
fn min_along_step(x: &[f64], u: &[f64], tau: f64, d: usize) -> f64 {
    use spectral_design::control::motion::segment_distance;
    let end: Vec<f64> = x.iter().zip(u).map(|(x, u)| x + tau * u).collect();
    let n = x.len() / d;
    let mut best = f64::INFINITY;
    for i in 0..n {
        for j in (i + 1)..n {
            let (a, b) = (i * d..(i + 1) * d, j * d..(j + 1) * d);
            best = best.min(segment_distance(
                spectral_design::Metric::L2,
                &x[a.clone()],
                &end[a],
                &x[b.clone()],
                &end[b],
            ));
        }
    }
    best
}

#[test]
fn a_held_step_keeps_the_radius_along_the_whole_step() {
    use spectral_design::control::safety::Curvature;
    // Two robots 0.3 apart, radius 0.2, driven into each other. The filter's velocity is
    // safe for an instant; held for τ = 5 it runs them through each other's radius. The
    // held step's velocity keeps the radius over the whole step.
    let f = SafetyFilter::new(0.2, 1).unwrap();
    let (x, u_hat, tau) = ([0.0, 0.3], [1.0, -1.0], 5.0);
    let instant = f.filter(&x, &u_hat).unwrap();
    assert!(min_along_step(&x, &instant, tau, 1) < 0.2);
    let (u, solved) = f
        .step_keeping(&x, &u_hat, &Curvature::none(2), tau, &[], f64::INFINITY)
        .unwrap();
    assert!(solved);
    assert!(min_along_step(&x, &u, tau, 1) >= 0.2, "{u:?}");
    // And it closes in as far as the radius allows: h/τ binds, not γh³.
    assert!(u[0] - u[1] > 0.0, "{u:?}");
    // Over a vanishing step it is the filter's velocity.
    let (short, _) = f
        .step_keeping(&x, &u_hat, &Curvature::none(2), 1e-12, &[], f64::INFINITY)
        .unwrap();
    for (a, b) in short.iter().zip(&instant) {
        assert!((a - b).abs() < 1e-7, "{short:?} against {instant:?}");
    }
}

#[test]
fn a_held_step_finds_the_pairs_beyond_its_speed_hint() {
    use spectral_design::control::safety::Curvature;
    // 400 robots on the crowd grid, and two more far off heading into each other at full
    // speed. A hint of 10⁻³ looks up only the pairs within the binding distance, which
    // leaves the far pair out; the solution moves faster than the hint, so the step is
    // solved again with the far pairs in. The result keeps every pair safe over the step
    // and is the same as with no hint.
    let (mut x, mut u_hat) = crowd::crowd(20, 20, 1);
    x.extend([20.0, 0.0, 21.0, 0.0]);
    u_hat.extend([1.0, 0.0, -1.0, 0.0]);
    let f = SafetyFilter::new(crowd::RADIUS, 2).unwrap();
    let curvature = Curvature::none(x.len());
    let tau = 0.5;
    let (hinted, _) = f
        .step_keeping(&x, &u_hat, &curvature, tau, &[], 1e-3)
        .unwrap();
    let (plain, _) = f
        .step_keeping(&x, &u_hat, &curvature, tau, &[], f64::INFINITY)
        .unwrap();
    for (a, b) in hinted.iter().zip(&plain) {
        assert!((a - b).abs() < 1e-6, "{a} against {b}");
    }
    assert!(min_along_step(&x, &plain, tau, 2) >= crowd::RADIUS);
    // Held unfiltered, the far pair would meet.
    let far = [20.0, 0.0, 21.0, 0.0];
    assert!(min_along_step(&far, &[1.0, 0.0, -1.0, 0.0], tau, 2) < crowd::RADIUS);
}

#[test]
fn a_held_step_at_an_equilibrium_the_filter_holds_stays_at_rest() {
    use nalgebra::DMatrix;
    use spectral_design::control::safety::Curvature;
    // Two robots exactly at the radius pushed together: the filtered flow is at rest.
    // The step projects in the metric I + τH of its curvature, so it rests too, for any
    // step. An implicit step followed by the filter's own projection would not: with the
    // anisotropic curvature below it damps the two pushes differently, and the projected
    // velocity moves the pair sideways.
    let r = 0.3;
    let f = SafetyFilter::new(r, 1).unwrap();
    let (x, u_hat) = ([0.0, r], [1.0, -1.0]);
    let curvature = Curvature::of(&DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![
        -100.0, -1.0,
    ])));
    for tau in [1e-3, 1.0, 100.0] {
        let (u, _) = f
            .step_keeping(&x, &u_hat, &curvature, tau, &[], f64::INFINITY)
            .unwrap();
        assert!(u.iter().all(|v| v.abs() < 1e-7), "τ = {tau}: {u:?}");
        let free = curvature.free_step(&u_hat, tau);
        let split = f.filter(&x, &free).unwrap();
        if tau >= 1.0 {
            assert!(split[0].abs() > 1e-3, "τ = {tau}: {split:?}");
        }
    }
}

#[test]
fn a_filtered_flow_of_fifty_robots_keeps_the_radius_and_f_with_the_default_method() {
    // From 30 robots `auto` integrates a filtered flow by projected Euler (one QP per
    // step, the velocity held over the step): the radius holds along the whole polygon,
    // every state after the entry is inside F, and the flow reaches its end.
    let (n, r) = (50, 0.1);
    let (controller, model) = filtered_controller(n, 50, r);
    let start = pipeline::random_safe_start(&model, n, 1, Some(r), None).unwrap();
    let flow = controller.flow(&start).unwrap();
    let m = &flow.report.motion;
    assert_reached_its_end(m, "50 robots");
    assert_eq!(
        m.integrator,
        spectral_design::control::Integrator::ProjectedEuler
    );
    assert!(m.safety.as_ref().unwrap().min_euclidean_distance >= r);
    assert!(min_along(&flow.states, 2) >= r);
    assert_inside_f_after_entry(&flow, &model, "50 robots");
    assert!(flow.report.final_cost < 1e-3, "{}", flow.report.final_cost);
}

/// A 24-robot ℓ1 target (a sweep of random targets found it), filtered at the pipeline's
/// default radius (0.9 × spacing/√2): right after the contraction into F two robots meet
/// in one coordinate (10⁻⁷ apart in `x`) and the barrier's push, hundreds of times the
/// speed limit, flips with the tie's sign. The controller moves the tied coordinate with
/// the two robots' mean, but each robot's speed limit scaled its own velocity, so the
/// filter parted the tie again: the flow crawled at steps of 10⁻⁶ (its held and
/// instantaneous velocities 1–2 apart however short the step), for about 40 minutes
/// before its step limit. With the tie kept through the filter it converges in about
/// 5 000 steps.
#[test]
fn an_l1_tie_moves_as_one_through_the_filter() {
    use spectral_design::{Controller, FlowSettings, TargetSpectrum};
    let t = Target::from_json(TEXT).unwrap();
    let ts = TargetSpectrum::resolve(&t);
    let r = 0.9 * t.constraints.spacing / 2f64.sqrt();
    let settings = FlowSettings::default().with_max_steps(20_000).unwrap();
    let controller = Controller::new(&t, &ts, settings)
        .unwrap()
        .with_safety(SafetyFilter::new(r, 2).unwrap())
        .unwrap();
    let start = pipeline::random_safe_start(&t.model, t.n, 1, Some(r), None).unwrap();
    let flow = controller.flow(&start).unwrap();
    let m = &flow.report.motion;
    assert_reached_its_end(m, "t023");
    assert!(m.safety.as_ref().unwrap().min_euclidean_distance >= r);
    assert!(min_along(&flow.states, 2) >= r);
    const TEXT: &str = r#"{"name": "sweep 23", "dim": 2, "c": 0.907, "metric": "l1", "formation": [[0.245527656143186, 0.5271313863202076], [0.7120058726425117, 0.39997285585681136], [0.18486508234693552, 0.10406573889398772], [0.28917984918955353, 0.18776473892583942], [0.5287653339847501, 0.957522828192731], [0.7875391634379012, 0.2233997844346168], [0.039382089490928585, 0.07432607743270415], [0.47903083802664104, 0.39967155336212734], [0.7501500784598772, 0.0922129930118329], [0.27980837468432423, 0.7538249616121329], [0.6244331581440895, 0.5679653006402761], [0.9911297431526627, 0.12457585946493277], [0.2148736013778453, 0.6216883495852419], [0.6214035998254606, 1.077351014728258], [1.0744085696551515, 0.6455411680666571], [0.8341633416121537, 0.7666150795511916], [0.14612369420174123, 0.6620532730243979], [0.3361033343419588, 0.3945798634953143], [0.17179118224225273, 0.009160565347763622], [0.938347887218087, 0.7882057315917403], [0.8268354776266174, 0.31660679306274375], [0.45880753172977323, 0.19357603502064585], [0.6619257147218626, 0.9224695623527326], [0.856101917929231, 1.0264536437094736]], "spacing": 0.06377900234263613}"#;
}

/// `n` robots uniform in the unit box of `d` dimensions, drawn from `seed`, their closest
/// Euclidean distance, and the generator for the property's further draws.
fn random_unit_formation(
    n: usize,
    d: usize,
    seed: u64,
) -> (Vec<f64>, f64, rand_chacha::ChaCha8Rng) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f64> = (0..n * d).map(|_| rng.random::<f64>()).collect();
    let (closest, _, _) = min_euclidean_distance(&x, d);
    (x, closest, rng)
}

proptest::proptest! {
    #![proptest_config(common::property_cases(64))]

    /// A held step from any safe formation keeps every pair at least `r` apart along the
    /// whole step (up to the QP's accuracy), keeps every speed limit, and does not depend
    /// on the speed hint: for random formations, velocities asked for, stiff curvatures
    /// and steps from 10⁻³ to 10.
    #[test]
    fn held_steps_keep_every_pair_safe_along_the_step(
        n in 2usize..=12,
        d in 1usize..=3,
        seed in 0u64..1_000_000,
        tau_log in -3.0f64..1.0,
        stiffness_log in 0.0f64..4.0,
    ) {
        use nalgebra::DMatrix;
        use rand::Rng;
        use spectral_design::control::safety::Curvature;
        let (x, closest, mut rng) = random_unit_formation(n, d, seed);
        proptest::prop_assume!(closest > 0.02);
        let r = 0.8 * closest;
        let u_hat: Vec<f64> = (0..n * d).map(|_| 10.0 * rng.random::<f64>() - 5.0).collect();
        let b = DMatrix::from_fn(n * d, 2, |_, _| rng.random::<f64>() - 0.5);
        let jacobian = -(&b * b.transpose()) * 10f64.powf(stiffness_log);
        let curvature = Curvature::of(&jacobian);
        let tau = 10f64.powf(tau_log);
        let f = SafetyFilter::new(r, d).unwrap();
        let (u, _) = f
            .step_keeping(&x, &u_hat, &curvature, tau, &[], f64::INFINITY)
            .unwrap();
        let along = min_along_step(&x, &u, tau, d);
        proptest::prop_assert!(along >= r * (1.0 - 1e-9), "{along} < {r}");
        for ui in u.chunks(d) {
            let speed = ui.iter().map(|c| c * c).sum::<f64>().sqrt();
            proptest::prop_assert!(speed <= f.max_speed * (1.0 + 1e-6), "speed {speed}");
        }
        let (hinted, _) = f
            .step_keeping(&x, &u_hat, &curvature, tau, &[], 1e-3)
            .unwrap();
        for (a, b) in hinted.iter().zip(&u) {
            proptest::prop_assert!((a - b).abs() < 1e-6, "{a} against {b}");
        }
    }

    /// The filter does not depend on the unit of length: positions, radius, speed limit
    /// and velocities asked for scaled by `α` (from 10⁻³ to 10³) give the velocities
    /// scaled by `α`. With the pair barrier in absolute units (`γh³`, before 2026-12-23)
    /// the allowed rates scaled by `α⁶` instead. (A workspace is left out: it is grown by
    /// the designer's absolute feasibility tolerance.)
    #[test]
    fn the_filter_is_the_same_at_every_scale(
        n in 2usize..=10,
        d in 1usize..=3,
        seed in 0u64..1_000_000,
        alpha_log in -3.0f64..3.0,
        fraction in 0.5f64..0.99,
    ) {
        use rand::Rng;
        let (x, closest, mut rng) = random_unit_formation(n, d, seed);
        proptest::prop_assume!(closest > 0.02);
        let r = fraction * closest;
        // Robots asked to run into each other at up to 3 times the speed limit.
        let u_hat: Vec<f64> = (0..n * d).map(|_| 6.0 * rng.random::<f64>() - 3.0).collect();
        let alpha = 10f64.powf(alpha_log);
        let filter = |scale: f64| {
            SafetyFilter::new(scale * r, d)
                .unwrap()
                .with_max_speed(scale)
                .unwrap()
        };
        let scaled = |v: &[f64]| v.iter().map(|c| alpha * c).collect::<Vec<f64>>();
        let (u, solved) = filter(1.0).filter_counted(&x, &u_hat).unwrap();
        let (ua, solved_a) = filter(alpha).filter_counted(&scaled(&x), &scaled(&u_hat)).unwrap();
        proptest::prop_assert_eq!(solved, solved_a);
        // The QPs' data are the same up to rounding, and their interior-point solutions
        // the same to the solver's accuracy (differences of up to 2·10⁻⁶ seen, against
        // 0.1–1 where the rates scaled as α⁶).
        for (a, b) in ua.iter().zip(&u) {
            proptest::prop_assert!(
                (a / alpha - b).abs() < 1e-4,
                "α = {alpha}: {} against {b}",
                a / alpha
            );
        }
    }
}

#[test]
fn a_start_spread_far_apart_contracts_at_the_speed_limit_into_f() {
    // The hexagon's robots over a 100 × 100 square, radius 0.05. The contraction into F
    // was given 25 time units, enough for e^{−t}, but held to speed 1 the robots close
    // in linearly (about 50 here): the flow then ran without its barrier from a vanished
    // network and ended at a stationary point, eigenvalue error 1.70, where the same
    // start without the filter ends at 0.033.
    use spectral_design::design::TargetSpectrum;
    use spectral_design::{Controller, FlowSettings};
    let t = Target::load(target("hex.json").as_ref()).unwrap();
    let ts = TargetSpectrum::resolve(&t);
    let start = spread_hexagon_start(100.0);
    let settings = FlowSettings::default().with_horizon(300.0).unwrap();
    let free = Controller::new(&t, &ts, settings.clone()).unwrap();
    let filtered = Controller::new(&t, &ts, settings)
        .unwrap()
        .with_safety(SafetyFilter::new(0.05, 2).unwrap())
        .unwrap();
    let (a, b) = (free.flow(&start).unwrap(), filtered.flow(&start).unwrap());
    let entry = &b.report.start;
    assert!(entry.barrier_active, "{:?}", entry.remedy);
    assert!(entry.flow_started_at > 25.0, "{}", entry.flow_started_at);
    let error = |f: &spectral_design::control::flow::Flow| {
        f.report.motion.outcome.max_eigenvalue_error.unwrap()
    };
    assert!(
        (error(&a) - error(&b)).abs() < 1e-3,
        "filtered {} against {} without the filter",
        error(&b),
        error(&a)
    );
    // The contraction keeps its shape at the speed limit: the farthest robot runs at 1,
    // to the integration's accuracy (relative tolerance 10⁻⁶ on positions of size 100,
    // over sample intervals of about 0.1; 1.4·10⁻⁵ over the limit measured).
    let fastest = max_sampled_speed(&b.times, &b.states, 2, entry.flow_started_at);
    assert!(fastest <= 1.0 + 1e-4 && fastest > 0.99, "speed {fastest}");
}

/// A speed limit far below what the controller asks for holds: the QP was scaled by
/// `‖û‖_∞`, its speed cones shrank below the solver's tolerance, and under a limit of
/// 10⁻⁹ the hexagon's robots travelled 3.1 times `v·T` (1.9 times under 10⁻⁷).
#[test]
fn a_speed_limit_far_below_the_asked_speeds_holds() {
    let hex = target("hex.json");
    for integrator in ["auto", "projected-euler"] {
        for limit in [1e-9, 1e-7, 1e-3] {
            let v = json_ok(&run(&[
                "flow",
                &hex,
                "--safety-radius",
                "0.3",
                "--horizon",
                "20",
                "--max-speed",
                &limit.to_string(),
                "--integrator",
                integrator,
                "--json",
            ]));
            assert_eq!(v["ended_by"], "horizon", "{}", v["stop_reason"]);
            let t = v["t_final"].as_f64().unwrap();
            let longest = v["max_path_length"].as_f64().unwrap();
            assert!(
                longest <= limit * t * (1.0 + 1e-6),
                "{integrator}, limit {limit:e}: path {longest:e} against v·T = {:e}",
                limit * t
            );
        }
    }
}
