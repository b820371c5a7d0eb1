//! The paper's gradient controller: reproduction of its hexagon example, monotone cost,
//! the `flow` command and its bad input.

mod common;

use common::*;
use spectral_design::control::Integrator;
use spectral_design::control::flow::{Controller, CostKind, FlowSettings, random_start};
use spectral_design::design::TargetSpectrum;
use spectral_design::{Formation, Target};

fn hex() -> (Target, TargetSpectrum) {
    let t = Target::load(target("hex.json").as_ref()).unwrap();
    let s = TargetSpectrum::of(&t).unwrap();
    (t, s)
}

/// One run of the paper's setting: a random start in [0, 1]², the barrier, the hexagon's
/// first `s` moments. Returns the final max eigenvalue error after checking the moments.
fn hex_run(s: usize, horizon: f64, seed: u64) -> f64 {
    let (t, ts) = hex();
    let settings = FlowSettings::default()
        .with_moments(s)
        .unwrap()
        .with_horizon(horizon)
        .unwrap();
    let flow = Controller::new(&t, &ts, settings)
        .unwrap()
        .flow(&random_start(7, 2, seed))
        .unwrap();
    let r = &flow.report;
    assert!(r.start.in_feasible_set, "a unit-square start lies in F");
    for k in 2..=s {
        // The barrier keeps every moment just above its target ("slightly on the larger
        // side", as the paper observes); the paper's own final moments are within 0.04.
        let e = r.motion.outcome.final_moments[k - 1] - ts.moments[k - 1];
        assert!(
            e > 0.0 && e < 0.02,
            "s = {s}, seed {seed}: m_{k} error {e:.4}"
        );
    }
    r.motion.outcome.max_eigenvalue_error.unwrap()
}

/// Runs over `seeds` on both cores.
fn errors(s: usize, horizon: f64, seeds: std::ops::RangeInclusive<u64>) -> Vec<f64> {
    let seeds: Vec<u64> = seeds.collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .chunks(seeds.len().div_ceil(2))
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .iter()
                        .map(|&seed| hex_run(s, horizon, seed))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect()
    })
}

#[test]
fn reproduces_the_truncated_hexagon_run() {
    // The paper's s = 4 run ends within 0.146 of the target spectrum.
    let e = errors(4, 2000.0, 1..=8);
    assert!(e.iter().all(|v| *v <= 0.15), "max eigenvalue errors {e:?}");
}

#[test]
fn reproduces_the_full_hexagon_run() {
    // The paper's s = 7 run ends within 0.05; the full-moment flow fits the two
    // eigenvalues near zero poorly and slowly (docs/controller.md). Measured over eight
    // seeds: seven within 0.15 (docs/controller.md has every number).
    let e = errors(7, 2000.0, 1..=8);
    let within = e.iter().filter(|v| **v <= 0.15).count();
    assert!(within >= 7, "max eigenvalue errors {e:?}");
}

#[test]
fn cost_never_increases_along_the_flow() {
    let (t, ts) = hex();
    for (cost, s) in [
        (CostKind::Moments, 4),
        (CostKind::Moments, 7),
        (CostKind::Eigen, 7),
        (CostKind::Weighted, 5),
    ] {
        let settings = FlowSettings::default()
            .with_cost(cost)
            .with_moments(s)
            .unwrap()
            .with_horizon(50.0)
            .unwrap();
        let c = Controller::new(&t, &ts, settings).unwrap();
        let flow = c.flow(&random_start(7, 2, 3)).unwrap();
        let values: Vec<f64> = flow.states.iter().map(|x| c.evaluate(x).value).collect();
        assert!(values.len() > 10);
        for (k, w) in values.windows(2).enumerate() {
            // The integrator's relative tolerance is 1e-6 per step.
            assert!(
                w[1] <= w[0] + 1e-6 * w[0].abs().max(1e-12),
                "{cost:?} s = {s}: step {k}: {} → {}",
                w[0],
                w[1]
            );
        }
        assert!(values.last().unwrap() < &values[0]);
    }
}

#[test]
fn bdf_and_dopri5_reach_the_same_hexagon_state() {
    // The stiff integrator must not change where the paper's flow goes: on the hexagon
    // both methods end at the same spectrum (the eigenvalue error within 1e-3, the
    // formation within 1e-2), and BDF needs far fewer evaluations.
    let (t, ts) = hex();
    for (s, seed) in [(4, 1), (4, 2), (7, 3)] {
        let run = |integrator| {
            let settings = FlowSettings::default()
                .with_moments(s)
                .unwrap()
                .with_integrator(integrator);
            Controller::new(&t, &ts, settings)
                .unwrap()
                .flow(&random_start(7, 2, seed))
                .unwrap()
                .report
        };
        let (bdf, explicit) = (run(Integrator::Bdf), run(Integrator::Dopri5));
        let (a, b) = (
            bdf.motion.outcome.max_eigenvalue_error.unwrap(),
            explicit.motion.outcome.max_eigenvalue_error.unwrap(),
        );
        assert!((a - b).abs() < 1e-3, "s = {s}, seed {seed}: {a} vs {b}");
        let apart = bdf
            .final_formation
            .concat()
            .iter()
            .zip(explicit.final_formation.concat())
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(
            apart < 1e-2,
            "s = {s}, seed {seed}: formations {apart} apart"
        );
        assert!(
            bdf.motion.rhs_evaluations * 10 < explicit.motion.rhs_evaluations,
            "s = {s}: {} vs {}",
            bdf.motion.rhs_evaluations,
            explicit.motion.rhs_evaluations
        );
    }
}

#[test]
fn the_trajectory_is_bounded_by_the_sample_count() {
    let (t, ts) = hex();
    for samples in [1, 10, 500] {
        let settings = FlowSettings::default()
            .with_moments(7)
            .unwrap()
            .with_horizon(3.0)
            .unwrap()
            .with_samples(samples)
            .unwrap()
            .with_integrator(Integrator::Dopri5);
        let flow = Controller::new(&t, &ts, settings)
            .unwrap()
            .flow(&random_start(7, 2, 1))
            .unwrap();
        // Dopri5 takes tens of thousands of steps by t = 3 here (18 000 by t = 2; the
        // horizon was 300 and 147 000 steps, 8 s a run, for the same check); the
        // trajectory keeps the start, at most `samples` samples, and the end.
        assert!(flow.report.motion.steps > 10_000);
        assert!(
            flow.times.len() <= samples + 2,
            "{} > {samples} + 2",
            flow.times.len()
        );
        assert_eq!(flow.times.len(), flow.states.len());
        assert_eq!(flow.report.motion.samples, flow.times.len());
        assert!(flow.times.windows(2).all(|w| w[0] < w[1]));
    }
}

#[test]
fn a_sliding_l1_flow_slides_along_its_tie_at_a_short_horizon() {
    // The fuzz test's box8-laplacian with a duplicated line (ten eigenvalues): the seed-2
    // pipeline's gradient flow (ℓ1, safety filter on) slides along a tie of two robots'
    // coordinates. Following the sign that flips across the tie, BDF's Newton failed
    // every other step: at horizon 5 the stall test once missed the stall and BDF crawled
    // through the million-step limit, and later `auto` handed over to Dopri5 at t = 0.73
    // and took 4 376 steps. With the tied coordinate moving as the two robots' mean
    // (Filippov's sliding solution), BDF takes 215 steps to the same final spectrum.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("t.json");
    std::fs::write(&file, TEXT).unwrap();
    let file = file.to_string_lossy().into_owned();
    let out = run(&[
        &file,
        "--horizon",
        "5",
        "--starts",
        "2",
        "--seed",
        "2",
        "--json",
    ]);
    let v = json_ok(&out);
    let flow = &v["flow"];
    assert_eq!(flow["ended_by"], "horizon", "{flow:#}");
    assert!(flow["switched_to_explicit_at"].is_null(), "{flow:#}");
    assert!(flow["steps"].as_u64().unwrap() < 1_000, "{}", flow["steps"]);
    let error = flow["max_eigenvalue_error"].as_f64().unwrap();
    assert!((error - 0.2329).abs() < 1e-3, "{error}");
    const TEXT: &str = r#"{
  "name": "Laplacian spectrum of 8 robots, l1, spacing 0.4 in a 1.6 box",
  "dim": 2,
  "c": 1.5,
  "metric": "l1",
  "matrix": "laplacian",
  "eigenvalues": [
    0.0,
    1.0992187608190138,
    1.4491819120327583,
    1.87608190138,
    1.4491819120327583,
    1.7624276776426928,
    2.036262243207018,
    2.0835630755665795,
    2.3179648290294015,
    2.6128419951418653
  ],
  "spacing": 0.4,
  "workspace": {
    "min": [
      -0.05,
      -0.05
    ],
    "max": [
      1.55,
      1.55
    ]
  }
}
"#;
}

/// A 24-robot ℓ1 target in 3-D (a sweep of random targets found it): from the default
/// start the unfiltered flow brings two robots to a tie in one coordinate (`y`, 1.5·10⁻⁷
/// apart) and slides along it. Following the flipping sign, BDF stalled, Dopri5 took over
/// at t = 0.052 and its steps shrank to 4·10⁻⁸, and the pace test stopped the flow there;
/// sliding with the tied coordinate's mean, the flow converges.
#[test]
fn robots_tied_in_one_l1_coordinate_slide_along_the_tie() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("t.json");
    std::fs::write(&file, TEXT).unwrap();
    let v = json_ok(&run(&["flow", &file.to_string_lossy(), "--json"]));
    assert!(
        matches!(v["ended_by"].as_str(), Some("converged" | "horizon")),
        "{}",
        v["stop_reason"]
    );
    assert!(
        v["switched_to_explicit_at"].is_null(),
        "{}",
        v["stop_reason"]
    );
    assert!(v["steps"].as_u64().unwrap() < 20_000, "{}", v["steps"]);
    const TEXT: &str = r#"{"name": "sweep 25", "dim": 3, "c": 1.041, "metric": "l1", "formation": [[0.46051593407825747, 0.7580310642562331, 0.36282072969886997], [0.04380404836179704, 0.4277061949248385, 0.9754924582363291], [0.3304748047171378, 0.5225688946245576, 0.9752259429838857], [0.5253239699077394, 1.1459282467147942, 1.1859001412505916], [0.40112163676811297, 0.9506691434223083, 0.32695976802970583], [0.18022705685379387, 0.5656257516488418, 0.778234014152876], [1.2085344000443186, 0.1884659270069208, 0.9201829621837321], [0.614173582723982, 0.17013335457873888, 1.256415298213], [0.8987482839320571, 0.1664511099111558, 1.1699949098824936], [0.13317021417120806, 0.11969106750395435, 0.4282756350972501], [1.211593572116344, 0.04265883972387723, 1.1860793501126594], [0.7900393629293218, 0.0866128688683673, 0.7344691633909448], [0.5926354940982882, 0.728517917597784, 0.9522707486774811], [0.8765952409776385, 1.2881525533762046, 0.2023747285623878], [1.0499928378647838, 0.5310227157107104, 1.0118248190078667], [1.1519413217156267, 1.2813976120788504, 0.3436552495560571], [0.585075684572279, 1.2178198755788205, 1.2216422533971831], [0.4816537546669852, 1.214500353354454, 0.5243033338565113], [0.4840980458768392, 0.9773508642476727, 0.608680258679232], [0.5789531054038796, 0.498762963957218, 0.5590674777071588], [0.18060718296417422, 0.07884374784316628, 0.973958447535051], [0.7291836781312067, 0.867903875534157, 1.0364038411744463], [0.2972359130420766, 0.3019723983886455, 0.3589839808832956], [0.39259019082013247, 0.982610187670504, 0.4833430110131092]], "spacing": 0.08006466301394134, "workspace": {"min": [-0.15619595163820296, -0.15734116027612277, 0.0023747285623877956], "max": [1.411593572116344, 1.4881525533762046, 1.4564152982129999]}}"#;
}

/// Robots that meet move on together. 50 robots from the default random start, against
/// the spectrum of 50 others at the paper's density (s = 4): the flow brings robots
/// together (their weight's cone pulls them in finite time). Following the flipping pair
/// term, BDF crawled at steps the size of the gap (64 000 steps in one time unit from the
/// unit square, short of t = 20 after a minute); as a cluster moving with its mean
/// velocity, the flow reaches its end in a few thousand steps.
#[test]
fn robots_that_meet_move_on_together() {
    let n = 50;
    let (t, ts) = density_target(n, 7050);
    let settings = FlowSettings::default()
        .with_moments(4)
        .unwrap()
        .with_max_steps(20_000)
        .unwrap();
    let controller = Controller::new(&t, &ts, settings).unwrap();
    let mut met = 0;
    for seed in 1..=3 {
        let flow = controller.flow(&random_start(n, 2, seed)).unwrap();
        let m = &flow.report.motion;
        assert_reached_its_end(m, &format!("seed {seed}"));
        if m.path.min_distance < 1e-6 {
            met += 1;
        }
    }
    assert!(
        met >= 1,
        "no run brought two robots together: the test lost its case"
    );
}

#[test]
fn a_flow_that_hits_a_limit_says_so_in_plain_words() {
    let (t, ts) = hex();
    let settings = FlowSettings::default().with_max_steps(20).unwrap();
    let flow = Controller::new(&t, &ts, settings)
        .unwrap()
        .flow(&random_start(7, 2, 1))
        .unwrap();
    let m = &flow.report.motion;
    assert_eq!(m.ended_by, spectral_design::control::Ending::StepLimit);
    assert!(
        m.stop_reason
            .starts_with("the step limit (20 steps) was reached at t = "),
        "{}",
        m.stop_reason
    );
    assert!(
        !m.stop_reason.contains("Need more"),
        "raw solver text: {}",
        m.stop_reason
    );
    assert!(m.t_final < 2000.0);
    // The table says it too.
    let out = run(&[
        "flow",
        &target("rgg10.json"),
        "--moments",
        "10",
        "--horizon",
        "1",
    ]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("stopped at t = "), "{text}");
    assert!(
        !text.contains("Error") && !text.contains("OdeSolverError"),
        "{text}"
    );
}

#[test]
fn accepted_states_stay_in_the_barriers_set() {
    // Every recorded state of the barrier flow lies in F, for several seeds and both
    // integrators (the implicit one's Newton iterates do step outside F, where the
    // velocity is NaN: those steps are retried shorter, never accepted).
    //
    // Dopri5 runs to t = 10, not 100: on these seeds both paths come closest to the wall
    // (margin min_k (m_k − m*_k) of 5.0–6.2e-5) before t = 0.08 and stay within 6.0–8.6e-5
    // of it after t = 10, so the last 90 time units add no closer approach, only Dopri5's
    // stability-bound steps (seed 2: 159k steps to t = 10, 505k and 29 s to t = 100).
    let (t, ts) = hex();
    for (integrator, horizon) in [(Integrator::Bdf, 100.0), (Integrator::Dopri5, 10.0)] {
        for seed in 1..=3 {
            let settings = FlowSettings::default()
                .with_moments(7)
                .unwrap()
                .with_horizon(horizon)
                .unwrap()
                .with_integrator(integrator);
            let c = Controller::new(&t, &ts, settings).unwrap();
            let flow = c.flow(&random_start(7, 2, seed)).unwrap();
            assert!(flow.report.start.barrier_active);
            for (time, x) in flow.times.iter().zip(&flow.states) {
                assert!(
                    c.in_feasible_set(x),
                    "{integrator:?} seed {seed}: left F at {time}"
                );
            }
        }
    }
}

#[test]
fn a_start_outside_the_barrier_set_is_contracted_into_it() {
    let (t, ts) = hex();
    // Robots 3 apart: every weight tiny, every moment far below the hexagon's.
    let spread: Vec<f64> = random_start(7, 2, 5)
        .coords()
        .iter()
        .map(|v| v * 12.0)
        .collect();
    let start = Formation::new(2, spread).unwrap();
    let settings = FlowSettings::default()
        .with_moments(4)
        .unwrap()
        .with_horizon(200.0)
        .unwrap();
    let c = Controller::new(&t, &ts, settings).unwrap();
    assert!(!c.in_feasible_set(start.coords()));
    let flow = c.flow(&start).unwrap();
    assert!(!flow.report.start.in_feasible_set);
    assert!(
        flow.report
            .start
            .remedy
            .as_deref()
            .unwrap()
            .contains("contract")
    );
    // After the contraction phase the flow never leaves F, and the contraction itself
    // ends inside it.
    let t0 = flow.report.start.flow_started_at;
    assert!(t0 > 0.0 && flow.report.start.barrier_active);
    let mut checked = 0;
    for (time, x) in flow.times.iter().zip(&flow.states) {
        if *time >= t0 {
            assert!(c.in_feasible_set(x), "left F at t = {time}");
            checked += 1;
        }
    }
    assert!(checked > 100, "{checked} samples checked");
}

#[test]
fn flow_command_reports_json_and_writes_files() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("out");
    let base = [
        "flow",
        &target("hex.json"),
        "--moments",
        "4",
        "--horizon",
        "100",
        "--seed",
        "3",
        "--json",
    ];
    let out_arg = out_dir.to_string_lossy();
    let out = run(&[&base[..], &["--out", &out_arg]].concat());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = json(&out);
    for key in [
        "final_formation",
        "final_eigenvalues",
        "final_moments",
        "max_eigenvalue_error",
        "min_distance",
        "time_s",
        "rhs_evaluations",
        "converged",
    ] {
        assert!(!v[key].is_null(), "missing {key}");
    }
    assert_eq!(v["final_formation"].as_array().unwrap().len(), 7);
    for f in [
        "trajectory.csv",
        "final_formation.json",
        "moments.svg",
        "formation.svg",
    ] {
        let p = out_dir.join(f);
        assert!(p.metadata().unwrap().len() > 100, "{f}");
    }
    let csv = std::fs::read_to_string(out_dir.join("trajectory.csv")).unwrap();
    assert!(csv.starts_with("t,robot,x,y\n"));
    // The exported formation is a target `check` accepts, and it is its own certificate.
    let check = run(&[
        "check",
        "--json",
        &out_dir.join("final_formation.json").to_string_lossy(),
    ]);
    assert_eq!(json(&check)["verdict"], "realizable");
    // Same seed, same result.
    let again = run(&base);
    assert_eq!(json(&again)["final_formation"], v["final_formation"]);
    // --from takes a formation file.
    let start = dir.path().join("start.json");
    std::fs::write(
        &start,
        "[[0,0],[0.5,0],[1,0],[0,0.5],[0.5,0.5],[1,0.5],[0.2,0.9]]",
    )
    .unwrap();
    let from = run(&[
        "flow",
        &target("hex.json"),
        "--from",
        &start.to_string_lossy(),
        "--horizon",
        "20",
        "--cost",
        "eigen",
    ]);
    assert!(
        from.status.success(),
        "{}",
        String::from_utf8_lossy(&from.stderr)
    );
    assert!(String::from_utf8_lossy(&from.stdout).contains("max eigenvalue error"));
}

#[test]
fn flow_bad_input_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let hex = target("hex.json");
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.to_string_lossy().into_owned()
    };
    for (name, contents, needle) in [
        ("wrong-n.json", "[[0,0],[1,0],[0,1]]", "3 robots"),
        (
            "wrong-d.json",
            "[[0],[1],[2],[3],[4],[5],[6]]",
            "1 dimensions",
        ),
        (
            "same.json",
            r#"{"formation": [[0,0],[1,0],[0,1],[1,1],[2,2],[0,0],[3,3]]}"#,
            "same position",
        ),
        // 1e-300 apart: the squared ℓ2 distance underflows, the gradient vanished and the
        // flow stopped at once as "converged" at eigenvalue error 4.3.
        (
            "underflow.json",
            "[[0,0],[1,0],[0,1],[1,1],[2,2],[1e-300,0],[3,3]]",
            "same position (closer than 1e-150)",
        ),
        ("ragged.json", "[[0,0],[1]]", "robot 1"),
    ] {
        let start = write(name, contents);
        assert_bad_input(&run(&["flow", &hex, "--from", &start]), name, needle);
    }
    assert_bad_input(
        &run(&["flow", &hex, "--moments", "8"]),
        "hex.json",
        "outside 1..=7",
    );
    // m_1 = tr(A)/n is 0 for every formation: the flow had "converged" at once, with
    // nothing moved, at eigenvalue error 2.1.
    // The same for the pipeline and the sweep, whose flows match moments: the pipeline
    // had exited 1 after its design ("the flow stage failed"), the sweep 0 with every
    // row failed.
    for args in [
        vec!["flow", hex.as_str(), "--moments", "1"],
        vec![hex.as_str(), "--moments", "1"],
        vec!["sweep", hex.as_str(), "--seeds", "1..2", "--moments", "1"],
    ] {
        assert_bad_input(&run(&args), "hex.json", "match at least 2 moments");
    }
    for (flag, value, needle) in [
        ("--moments", "0", "at least 1"),
        ("--horizon", "0", "finite number > 0"),
        ("--horizon", "-5", "finite number > 0"),
        ("--epsilon", "-1", "finite number > 0"),
        ("--samples", "0", "at least 1"),
    ] {
        assert_flag_error(&run(&["flow", &hex, flag, value]), flag, needle);
    }
    let truncated = target("hex-moments4.json");
    assert_bad_input(
        &run(&["flow", &truncated, "--cost", "eigen"]),
        "hex-moments4.json",
        "full target spectrum",
    );
    let missing = dir.path().join("nope.json");
    assert_bad_input(
        &run(&["flow", &hex, "--from", &missing.to_string_lossy()]),
        "nope.json",
        "cannot read",
    );
}

/// `--max-steps N` is the gradient flow's step limit in `flow`, the pipeline and the
/// sweep: a flow that reaches it stops there, says so, and the run exits 0. The explicit
/// Dormand–Prince on rgg10 is the case it exists for (920 000 steps to t = 5 from the
/// sweep's seed 2; 300 steps reach t ≈ 0.002 here). 0 is refused.
#[test]
fn the_step_limit_flag_stops_the_flow_and_says_so() {
    let rgg10 = target("rgg10.json");
    let limited = ["--integrator", "dopri5", "--max-steps", "300"];
    let flow = json_ok(&run(&[&["flow", &rgg10, "--json"][..], &limited].concat()));
    assert_eq!(flow["ended_by"], "step_limit", "{flow}");
    assert_eq!(flow["steps"], 300);
    assert!(
        flow["stop_reason"]
            .as_str()
            .unwrap()
            .starts_with("the step limit (300 steps) was reached at t = ")
    );
    let pipeline = json_ok(&run(&[&[&rgg10[..], "--json"][..], &limited].concat()));
    assert_eq!(pipeline["flow"]["ended_by"], "step_limit");
    assert_eq!(pipeline["flow"]["steps"], 300);
    let sweep = run(&[
        &["sweep", &rgg10, "--seeds", "1..2", "--starts", "2"][..],
        &limited,
    ]
    .concat());
    assert_eq!(
        sweep.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&sweep.stderr)
    );
    assert_flag_error(
        &run(&["flow", &rgg10, "--max-steps", "0"]),
        "--max-steps",
        "at least 1",
    );
}

/// The hexagon with its centre, `scale` wide, as a formation target at `c = 1/scale`
/// (the paper's hexagon on another length scale), written into `dir`.
fn scaled_hexagon(dir: &std::path::Path, scale: f64) -> std::path::PathBuf {
    let hex: Vec<[f64; 2]> = (0..6)
        .map(|k| {
            let a = std::f64::consts::PI * k as f64 / 3.0;
            [scale * a.cos(), scale * a.sin()]
        })
        .chain([[0.0, 0.0]])
        .collect();
    let target = dir.join("hex-scaled.json");
    std::fs::write(
        &target,
        serde_json::json!({"dim": 2, "c": 1.0 / scale, "metric": "l2", "formation": hex})
            .to_string(),
    )
    .unwrap();
    target
}

/// A start is judged on its target's length scale `1/c`: the hexagon at c = 10⁻⁸ is
/// 10⁸ wide, and a start of that size was refused ("within ±1e6").
#[test]
fn a_start_on_the_scale_of_a_small_c_is_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let scale = 1e8;
    let target = scaled_hexagon(dir.path(), scale);
    let start: Vec<[f64; 2]> = random_start(7, 2, 1)
        .coords()
        .chunks(2)
        .map(|p| [scale * p[0], scale * p[1]])
        .collect();
    let from = dir.path().join("start.json");
    std::fs::write(&from, serde_json::json!(start).to_string()).unwrap();
    let (t, f) = (target.to_str().unwrap(), from.to_str().unwrap());
    let v = json_ok(&run(&["flow", t, "--from", f, "--horizon", "50", "--json"]));
    assert!(v["t_final"].as_f64().unwrap() > 0.0, "{v:#}");
    // Beyond 10⁶ lengths 1/c it is refused, naming the limit.
    let far: Vec<[f64; 2]> = start.iter().map(|p| [p[0] * 1e7, p[1]]).collect();
    std::fs::write(&from, serde_json::json!(far).to_string()).unwrap();
    assert_bad_input(
        &run(&["flow", t, "--from", f, "--horizon", "50"]),
        "start.json",
        "within ±1e14",
    );
}

/// The default start is drawn on the target's length scale `1/c`, where the weights
/// `exp(−c‖x_i − x_j‖)` are the paper's at `c = 1`. In the unit square the hexagon's
/// spectrum at c = 1000 started as a network of weights below e⁻¹⁰⁰, outside the
/// barrier's set, and the robots had to be contracted into it first.
#[test]
fn the_default_start_is_on_the_targets_length_scale() {
    let dir = tempfile::tempdir().unwrap();
    let c = 1000.0;
    let target = dir.path().join("hex-large-c.json");
    std::fs::write(
        &target,
        serde_json::json!({
            "dim": 2, "c": c, "metric": "l2", "tolerance": 1e-4,
            "eigenvalues": [-0.5173, -0.4771, -0.4095, -0.4095, 0.0556, 0.0556, 1.7020],
        })
        .to_string(),
    )
    .unwrap();
    let out_dir = dir.path().join("out");
    let (t, o) = (target.to_str().unwrap(), out_dir.to_str().unwrap());
    let v = json_ok(&run(&["flow", t, "--horizon", "5", "--out", o, "--json"]));
    assert_eq!(v["start"]["in_feasible_set"], true, "{:#}", v["start"]);
    // The start's rows of the trajectory: inside the box of side 1/c.
    let csv = std::fs::read_to_string(out_dir.join("trajectory.csv")).unwrap();
    let start: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .take_while(|f| f[0] == "0")
        .flat_map(|f| [f[2].parse::<f64>().unwrap(), f[3].parse().unwrap()])
        .collect();
    assert_eq!(start.len(), 14);
    assert!(
        start.iter().all(|v| (0.0..1.0 / c).contains(v)),
        "{start:?}"
    );
}

/// The gradient in x carries a factor c, so the convergence test is taken in units of
/// the target's scale below c = 1: the hexagon at c = 10⁻¹², from a start at its scale,
/// had a gradient of 2.5·10⁻¹⁰ and "converged" at t = 10⁻⁶ at eigenvalue error 2.1, where
/// it started.
#[test]
fn a_flow_at_a_small_c_does_not_converge_where_it_starts() {
    let dir = tempfile::tempdir().unwrap();
    let target = scaled_hexagon(dir.path(), 1e12);
    let v = json_ok(&run(&[
        "flow",
        target.to_str().unwrap(),
        "--horizon",
        "50",
        "--json",
    ]));
    assert_eq!(v["converged"], false, "{}", v["stop_reason"]);
    assert_eq!(v["ended_by"], "horizon", "{}", v["stop_reason"]);
}

/// A positive horizon within the integrator's rounding of the start time is reached at
/// once; it was reported as an integrator failure in diffsol's words ("Stop time is at
/// the current state time"). More samples than the outputs can hold are refused.
#[test]
fn a_horizon_below_the_rounding_is_reached_and_samples_are_bounded() {
    let hex = target("hex.json");
    for horizon in ["1e-30", "5e-324"] {
        let v = json_ok(&run(&["flow", &hex, "--horizon", horizon, "--json"]));
        assert_eq!(v["ended_by"], "horizon", "{horizon}: {}", v["stop_reason"]);
    }
    assert_bad_input(
        &run(&["flow", &hex, "--samples", "1000001"]),
        "hex.json",
        "trajectory samples must be in 1..=1000000",
    );
}

/// Below `c = 1` the flow's time runs as `1/c²`: a flow there that ends at its horizon
/// says so on stderr and names the horizon of the same motion at `c = 1`, and that
/// horizon does give the `c = 1` flow's result. At `c = 1` there is no such note.
#[test]
fn a_flow_out_of_time_below_c_one_names_the_horizon_of_the_same_motion() {
    let (small, unit) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (small, unit) = (
        scaled_hexagon(small.path(), 1e3),
        scaled_hexagon(unit.path(), 1.0),
    );
    let short = run(&["flow", small.to_str().unwrap(), "--horizon", "50", "--json"]);
    assert_eq!(json_ok(&short)["ended_by"], "horizon");
    let note = String::from_utf8_lossy(&short.stderr);
    assert!(
        note.contains("at c = 0.001 the horizon 50 is the c = 1 flow's 5e-5")
            && note.contains("--horizon 50000000 gives the c = 1 flow's 50"),
        "{note}"
    );
    let scaled = run(&[
        "flow",
        small.to_str().unwrap(),
        "--horizon",
        "50000000",
        "--json",
    ]);
    let at_one = run(&["flow", unit.to_str().unwrap(), "--horizon", "50", "--json"]);
    let (scaled_error, unit_error) = (
        json_ok(&scaled)["max_eigenvalue_error"].as_f64().unwrap(),
        json_ok(&at_one)["max_eigenvalue_error"].as_f64().unwrap(),
    );
    assert!(
        (scaled_error - unit_error).abs() <= 1e-3 * unit_error,
        "c = 0.001 over 5e7: {scaled_error}, c = 1 over 50: {unit_error}"
    );
    assert!(
        !String::from_utf8_lossy(&at_one.stderr).contains("note: the flow reached its horizon"),
        "no note at c = 1"
    );
}

/// The exported trajectory reproduces the path the report measures. This 8-robot 3-D ℓ1
/// flow moves 0.33 within its first 0.002 time units, the sample grid's first time at the
/// default horizon, and had no sample there: its trajectory.csv gave a closest ℓ1
/// approach of 0.262 and a total path of 0.889 against the reported 0.235 and 0.954.
#[test]
fn the_exported_trajectory_holds_the_early_transient() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("l1.json");
    std::fs::write(
        &target,
        r#"{"dim": 3, "c": 1.0, "metric": "l1", "eigenvalues": [-0.7568094203528924,
            -0.6476724439791993, -0.6247151797722871, -0.501844561932321,
            -0.315254681407378, -0.1566445522841387, 0.15112562872884347,
            2.8518152109993733]}"#,
    )
    .unwrap();
    let out = dir.path().join("out");
    let v = json_ok(&run(&[
        "flow",
        target.to_str().unwrap(),
        "--moments",
        "8",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]));
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
    // Rows `t,robot,x,y,z`, robot by robot within each time.
    let mut states: Vec<Vec<[f64; 3]>> = Vec::new();
    for line in csv.lines().skip(1) {
        let f: Vec<f64> = line.split(',').map(|s| s.parse().unwrap()).collect();
        if f[1] == 0.0 {
            states.push(Vec::new());
        }
        states.last_mut().unwrap().push([f[2], f[3], f[4]]);
    }
    let l1 = |a: &[f64; 3], b: &[f64; 3]| a.iter().zip(b).map(|(p, q)| (p - q).abs()).sum::<f64>();
    let l2 = |a: &[f64; 3], b: &[f64; 3]| {
        a.iter()
            .zip(b)
            .map(|(p, q)| (p - q) * (p - q))
            .sum::<f64>()
            .sqrt()
    };
    let closest = states
        .iter()
        .flat_map(|x| (0..8).flat_map(move |i| (i + 1..8).map(move |j| l1(&x[i], &x[j]))))
        .fold(f64::INFINITY, f64::min);
    let travel: f64 = states
        .windows(2)
        .map(|w| (0..8).map(|i| l2(&w[0][i], &w[1][i])).sum::<f64>())
        .sum();
    let (reported_closest, reported_travel) = (
        v["min_distance"].as_f64().unwrap(),
        v["total_path_length"].as_f64().unwrap(),
    );
    // The samples are points of the measured polygon, so the closest sampled pair is no
    // closer than the measured closest approach, and the sampled path no longer.
    assert!(
        closest >= reported_closest - 1e-12 && closest <= 1.01 * reported_closest,
        "sampled closest ℓ1 pair {closest}, reported {reported_closest}"
    );
    assert!(
        travel <= reported_travel + 1e-9 && travel >= 0.99 * reported_travel,
        "sampled path {travel}, reported {reported_travel}"
    );
}
