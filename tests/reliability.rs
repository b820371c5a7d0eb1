//! Issue 9's regressions, one test each: numbers read as written, verdicts instead of
//! errors for targets that cannot be met, honest labels, collisions measured on the whole
//! path, the workspace kept or reported, and the limit on the number of robots.

mod common;

use common::*;
use spectral_design::control::motion::{Ending, Integration, Velocity, VelocityField, integrate};
use spectral_design::design::{Verdict, check};
use spectral_design::{Metric, NetworkModel, SafetyFilter, Target};

fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> String {
    let p = dir.path().join(name);
    std::fs::write(&p, text).unwrap();
    p.to_string_lossy().into_owned()
}

#[test]
fn decimals_are_read_from_the_text_as_written() {
    // 0.500000 parses to 0.5, which prints as "0.5": the precision must come from the
    // text. Written to six decimals these moments are known to ±1e-6, and their Hankel
    // matrix [[1, 0, 0.5], [0, 0.5, 0], [0.5, 0, 0.1]] has a negative eigenvalue.
    let t = Target::from_json(
        r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7,
            "moments": [0.000000, 0.500000, 0.000000, 0.100000]}"#,
    )
    .unwrap();
    assert_eq!(t.precision.decimals, Some(6));
    let r = check(&t);
    assert_eq!(r.verdict, Verdict::Unrealizable, "{:#?}", r.checks);
    assert!(
        r.checks
            .iter()
            .any(|c| c.name == "Hankel moment matrix PSD" && !c.passed)
    );
    // The same numbers written to one decimal are known only to ±0.1, which covers a PSD
    // Hankel matrix: the check cannot decide.
    let loose = Target::from_json(
        r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7, "moments": [0, 0.5, 0, 0.1]}"#,
    )
    .unwrap();
    assert_eq!(loose.precision.decimals, Some(1));
    assert_eq!(check(&loose).verdict, Verdict::Unknown);
}

#[test]
fn exponents_and_integers_count_their_decimals() {
    let cases = [
        (r#"[-1, 1]"#, Some(0)),
        (r#"[-0.25, 0.25]"#, Some(2)),
        (r#"[-2.5e-1, 2.5e-1]"#, Some(2)),
        (r#"[-25E-2, 0.25]"#, Some(2)),
        (r#"[-0.5557399277918137, 0.5557399277918137]"#, None),
    ];
    for (values, decimals) in cases {
        let t = Target::from_json(&format!(
            r#"{{"dim": 1, "c": 1, "metric": "l2", "eigenvalues": {values}}}"#
        ))
        .unwrap();
        assert_eq!(t.precision.decimals, decimals, "{values}");
    }
}

#[test]
fn a_tolerance_field_overrides_the_inference() {
    let base = r#""dim": 2, "c": 1, "metric": "l2", "n": 7, "moments": [0, 0.5, 0, 0.1]"#;
    let exact = Target::from_json(&format!("{{{base}, \"tolerance\": 0}}")).unwrap();
    assert_eq!(exact.precision.delta, 0.0);
    assert_eq!(check(&exact).verdict, Verdict::Unrealizable);
    let loose = Target::from_json(&format!("{{{base}, \"tolerance\": 0.2}}")).unwrap();
    assert_eq!(loose.precision.delta, 0.2);
    assert!(check(&loose).precision.contains("tolerance"));
    // Bad tolerances are bad input, with the file named.
    let dir = tempfile::tempdir().unwrap();
    for (text, needle) in [
        (
            format!("{{{base}, \"tolerance\": -1}}"),
            "`tolerance` must be",
        ),
        (format!("{{{base}, \"tolerance\": \"x\"}}"), "invalid type"),
        (
            r#"{"dim": 1, "c": 1, "metric": "l2", "formation": [[0], [1]], "tolerance": 0.1}"#
                .to_string(),
            "a formation is exact",
        ),
    ] {
        let f = write(&dir, "tol.json", &text);
        assert_bad_input(&run(&["check", &f]), "tol.json", needle);
    }
}

#[test]
fn optimize_gives_a_verdict_for_moments_with_no_real_spectrum() {
    // m_2 < 0 for a real spectrum is impossible: the characteristic polynomial has
    // complex roots. The command ran, so it exits 0 and says unrealizable, with why.
    // Exact moments (`tolerance` 0): the complex roots are the proof. Written to one
    // decimal, the local search for a real spectrum within the rounding proves nothing,
    // and the Hankel matrix [m_(i+j)] (m_2 < m_1²) rules the target out.
    let dir = tempfile::tempdir().unwrap();
    for (moments, reason) in [
        (
            r#""moments": [0, -0.5, 0.1], "tolerance": 0"#,
            "real spectrum",
        ),
        (r#""moments": [0, -0.5, 0.1]"#, "Hankel moment matrix PSD"),
    ] {
        let f = write(
            &dir,
            "complex.json",
            &format!(r#"{{"dim": 2, "c": 1, "metric": "l2", "n": 3, {moments}}}"#),
        );
        let out = run(&["optimize", &f, "--json", "--starts", "2"]);
        let v = json_ok(&out);
        assert_eq!(v["verdict"], "unrealizable");
        let why = v["unrealizable_because"].to_string();
        assert!(why.contains(reason), "{moments}: {why}");
        let text = run(&["optimize", &f, "--starts", "2"]);
        assert_eq!(text.status.code(), Some(0));
        let text = String::from_utf8_lossy(&text.stdout);
        assert!(text.contains("verdict: unrealizable"), "{text}");
        assert!(text.contains(&format!("unrealizable: {reason}")), "{text}");
    }
}

/// Rounded full moments whose characteristic polynomial has complex roots are not ruled
/// out by the failed search for a real spectrum near them: these are the Laplacian
/// moments of a real 7-robot formation (3-D, ℓ2, c = 0.3934) written to two decimals,
/// each within 0.0043 of the formation's, and were called unrealizable.
#[test]
fn rounded_moments_of_a_formation_are_not_called_unrealizable() {
    let dir = tempfile::tempdir().unwrap();
    let f = write(
        &dir,
        "lap7.json",
        r#"{"dim": 3, "c": 0.39343307003681455, "metric": "l2", "matrix": "laplacian",
            "n": 7, "moments": [3.20, 12.28, 48.36, 194.56, 796.22, 3304.13, 13867.77]}"#,
    );
    let v = json_ok(&run(&["check", &f, "--json"]));
    assert_eq!(v["verdict"], "unknown", "{v:#}");
    let real = v["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "real spectrum")
        .expect("the condition is reported");
    assert_eq!(real["passed"], true);
    assert!(
        real["detail"].as_str().unwrap().contains("not a proof"),
        "{real}"
    );
}

/// A formation target is its own certificate: two robots 10⁻¹⁰ apart give
/// λ_min = −1 + 10⁻¹⁰, short of the numerical tolerance of the strict I + A ≻ 0, and the
/// target was called unrealizable.
#[test]
fn a_formation_with_two_robots_very_close_is_realizable() {
    let dir = tempfile::tempdir().unwrap();
    let f = write(
        &dir,
        "close.json",
        r#"{"dim": 2, "c": 1, "metric": "l2", "formation": [[0, 0], [1e-10, 0], [1, 0]]}"#,
    );
    let v = json_ok(&run(&["check", &f, "--json"]));
    assert_eq!(v["verdict"], "realizable", "{v:#}");
}

#[test]
fn a_moments_target_reports_a_moment_error() {
    let out = run(&["optimize", &target("hex-moments4.json"), "--starts", "2"]);
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("max scaled moment error:"), "{text}");
    assert!(!text.contains("max eigenvalue error"), "{text}");
    let v = json(&run(&[
        "optimize",
        &target("hex-moments4.json"),
        "--starts",
        "2",
        "--json",
    ]));
    assert_eq!(v["error_measure"], "moments");
    let v = json(&run(&[
        "optimize",
        &target("hex.json"),
        "--starts",
        "2",
        "--json",
    ]));
    assert_eq!(v["error_measure"], "eigenvalues");
}

/// Two robots on a line swapping places: they pass through each other half-way.
struct Swap;

impl VelocityField for Swap {
    fn velocity(&self, x: &[f64]) -> Velocity {
        Velocity::Move(vec![1.0 - x[0], -x[1]])
    }
    fn done(&self, _: &[f64], _: &[f64]) -> Option<(String, Ending)> {
        None
    }
}

#[test]
fn collisions_between_recorded_states_are_measured() {
    // With one sample, the recorded trajectory holds no state near the crossing: only the
    // closed-form closest approach on each step's segment finds it.
    let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
    let mut settings = Integration::new(20.0, 1e-6, 1e-9);
    settings.samples = 1;
    let m = integrate(
        &Swap,
        None,
        &model,
        None,
        0.0,
        &[0.0, 1.0],
        settings,
        &|_| {},
    );
    let recorded = m
        .states
        .iter()
        .map(|x| (x[0] - x[1]).abs())
        .fold(f64::INFINITY, f64::min);
    assert!(recorded > 0.1, "{recorded}: the test needs coarse samples");
    assert!(m.path().min_distance < 1e-6, "{}", m.path().min_distance);
}

#[test]
fn the_flow_reports_leaving_the_workspace_and_the_filter_keeps_robots_in() {
    // `flow` without `--safety-radius` has no safety filter: line5-l1's flow leaves
    // [0, 3.5], and says so.
    let v = json(&run(&["flow", &target("line5-l1.json"), "--json"]));
    let out = v["max_workspace_violation"].as_f64().unwrap();
    assert!(out > 1e-3, "{out}");
    let text = run(&["flow", &target("line5-l1.json")]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("WORKSPACE LEFT"));
    // The pipeline's filter (on for a target with a spacing) carries the box: both
    // motions stay inside on every seed.
    for seed in ["1", "2", "3"] {
        let v = json(&run(&[&target("line5-l1.json"), "--seed", seed, "--json"]));
        for motion in ["flow", "direct"] {
            let out = v[motion]["max_workspace_violation"].as_f64().unwrap();
            assert!(out <= 1e-8, "seed {seed} {motion}: {out}");
        }
        assert!(v["comparison"]["has_workspace"].as_bool().unwrap());
    }
}

#[test]
fn flow_with_a_safety_radius_keeps_the_radius_and_the_workspace() {
    // The same flows as above through the filter: the robots stay in the box, and no two
    // come closer than the radius along the whole path, on every seed.
    for seed in ["1", "2", "3"] {
        let args = ["flow", &target("line5-l1.json"), "--safety-radius", "0.5"];
        let v = json_ok(&run(&[&args[..], &["--seed", seed, "--json"]].concat()));
        let what = format!("seed {seed}");
        assert!(
            v["max_workspace_violation"].as_f64().unwrap() <= 1e-8,
            "{what}"
        );
        let safety = &v["safety"];
        assert!(safety["failure"].is_null(), "{what}: {safety}");
        assert_eq!(safety["filter"]["radius"], 0.5, "{what}");
        assert_eq!(safety["filter"]["workspace"]["max"][0], 3.5, "{what}");
        for d in [&v["min_distance"], &safety["min_euclidean_distance"]] {
            assert!(d.as_f64().unwrap() >= 0.5, "{what}: {d}");
        }
        assert!(
            matches!(v["ended_by"].as_str(), Some("horizon" | "converged")),
            "{what}"
        );
    }
    // The table says what the filter did.
    let out = run(&[
        "flow",
        &target("hex.json"),
        "--safety-radius",
        "0.3",
        "--max-speed",
        "0.5",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("safety filter: radius 0.3, gain 100, speed limit 0.5"),
        "{text}"
    );
}

#[test]
fn a_filtered_flow_within_the_filters_tolerance_is_reported_inside_the_workspace() {
    // grid9-spaced's filtered flow ends steps up to 2.4e-9 outside its box: the filter
    // keeps the box grown by 2.1e-9 and a step may end slightly beyond that. The motion
    // accepts such steps, and the report called the same path "WORKSPACE LEFT: robots went
    // up to 0.0000 outside", with the filter on and telling the user to turn it on.
    let file = target("grid9-spaced.json");
    let args = ["flow", &file, "--horizon", "5", "--safety-radius", "0.01"];
    let v = json_ok(&run(&[&args[..], &["--json"]].concat()));
    let w = Target::from_json(&std::fs::read_to_string(&file).unwrap())
        .unwrap()
        .constraints
        .workspace
        .unwrap();
    let limit = spectral_design::control::safety::workspace_limit(&w);
    let out = v["max_workspace_violation"].as_f64().unwrap();
    assert!(out <= limit, "{out} > {limit}");
    let text = String::from_utf8_lossy(&run(&args).stdout).into_owned();
    assert!(!text.contains("WORKSPACE LEFT"), "{text}");
    assert!(
        text.contains("workspace: every robot stayed inside along the whole path"),
        "{text}"
    );
}

#[test]
fn a_filtered_flow_by_projected_euler_ends_where_bdf_ends() {
    // `--integrator projected-euler`: one safety QP per step, its velocity held over the
    // step. The hexagon through the filter ends at the same state as with BDF (the
    // barrier's equilibrium) and keeps the radius along the whole polygon.
    let hex = target("hex.json");
    let args = ["flow", &hex, "--safety-radius", "0.3", "--json"];
    let bdf = json_ok(&run(&[&args[..], &["--integrator", "bdf"]].concat()));
    let pe = json_ok(&run(
        &[&args[..], &["--integrator", "projected-euler"]].concat()
    ));
    assert_eq!(pe["integrator"], "projected-euler", "{pe}");
    for v in [&bdf, &pe] {
        assert!(
            matches!(v["ended_by"].as_str(), Some("horizon" | "converged")),
            "{v}"
        );
        assert!(v["safety"]["min_euclidean_distance"].as_f64().unwrap() >= 0.3);
        assert!(v["safety"]["failure"].is_null());
    }
    let (a, b) = (
        bdf["final_cost"].as_f64().unwrap(),
        pe["final_cost"].as_f64().unwrap(),
    );
    assert!((a - b).abs() <= 0.05 * a, "BDF {a}, projected Euler {b}");
    let (fa, fb) = (&bdf["final_formation"], &pe["final_formation"]);
    let gap = fa
        .as_array()
        .unwrap()
        .iter()
        .zip(fb.as_array().unwrap())
        .flat_map(|(p, q)| {
            let (p, q) = (p.as_array().unwrap(), q.as_array().unwrap());
            (0..p.len()).map(move |k| (p[k].as_f64().unwrap() - q[k].as_f64().unwrap()).abs())
        })
        .fold(0.0, f64::max);
    assert!(gap < 1e-2, "the two final formations differ by {gap}");
}

#[test]
fn a_filtered_flow_whose_bdf_stalls_hands_over_to_projected_euler() {
    // Ten robots on a line, two of them 1.6e-3 apart, the filter at 0.9 of the spacing:
    // the filter's kinks stall BDF (at t ≈ 180), and the barrier's stiffness is still
    // there. Dopri5, which `auto` used to hand over to, crawled at the stiffness's step
    // size for more than five minutes (a sweep of random targets found it); projected
    // Euler converges in about 3 000 steps. The step budget below is 30 times that.
    use spectral_design::FlowSettings;
    let t = Target::from_json(
        r#"{"name": "ten on a line", "dim": 1, "c": 2.791, "metric": "l2", "spacing": 0.0012680100759284608,
            "formation": [[0.20312352142992948], [0.11168007718564688], [0.029527029694899072],
                          [0.4500382797214869], [0.1100950645907363], [0.15763554639308153],
                          [0.7693601298386036], [0.43296642521200807], [0.16425120197328863],
                          [0.5989327722094856]]}"#,
    )
    .unwrap();
    let radius = 0.9 * 0.0012680100759284608;
    let settings = FlowSettings::default()
        .with_moments(t.flow_moments())
        .unwrap()
        .with_max_steps(100_000)
        .unwrap();
    // The barrier as it was when the sweep found this flow, in absolute units (γh³):
    // γr²(h/r²)³ with γ·r⁴ in place of γ. In units of r² (the default since 2026-12-23)
    // the same flow converges by BDF alone, below.
    let absolute = SafetyFilter::new(radius, 1)
        .unwrap()
        .with_gain(spectral_design::control::safety::DEFAULT_GAIN * radius.powi(4))
        .unwrap();
    let r = handed_to_projected_euler(&t, absolute, settings.clone());
    assert!(r.motion.converged, "{}", r.motion.stop_reason);
    let r = filtered_flow(&t, SafetyFilter::new(radius, 1).unwrap(), settings);
    assert!(r.motion.converged, "{}", r.motion.stop_reason);
    assert!(r.motion.safety.as_ref().unwrap().min_euclidean_distance >= radius);
}

/// The flow of `t` through `filter` from the seeded safe start on the unit length scale
/// (as `c = 1` draws it): the starts the sweeps that found these flows ran from, before
/// the default start moved to the target's scale `1/c`.
fn filtered_flow(
    t: &Target,
    filter: SafetyFilter,
    settings: spectral_design::FlowSettings,
) -> spectral_design::FlowReport {
    use spectral_design::Controller;
    use spectral_design::design::realizability::TargetSpectrum;
    use spectral_design::pipeline::random_safe_start;
    let radius = filter.radius;
    let controller = Controller::new(t, &TargetSpectrum::resolve(t), settings)
        .unwrap()
        .with_safety(filter)
        .unwrap();
    let unit = spectral_design::NetworkModel::new(t.model.dim, 1.0, t.model.metric).unwrap();
    let start = random_safe_start(&unit, t.n, 1, Some(radius), None).unwrap();
    controller.flow(&start).unwrap().report
}

/// The filtered flow of `t` from the seeded safe start, which must hand BDF's flow over
/// to projected Euler and keep the radius.
fn handed_to_projected_euler(
    t: &Target,
    filter: SafetyFilter,
    settings: spectral_design::FlowSettings,
) -> spectral_design::FlowReport {
    use spectral_design::Integrator;
    let radius = filter.radius;
    let r = filtered_flow(t, filter, settings);
    assert_eq!(
        r.motion.switched_to,
        Some(Integrator::ProjectedEuler),
        "{}",
        r.motion.stop_reason
    );
    let closest = r.motion.safety.as_ref().unwrap().min_euclidean_distance;
    assert!(closest >= radius, "{closest} < {radius}");
    r
}

#[test]
fn a_filtered_flow_that_creeps_from_the_start_hands_over_to_projected_euler() {
    // 24 robots, ℓ1, 3-D, five target moments, the pipeline's radius (a sweep of random
    // targets found it): right where the contraction into F ends, BDF crept at 7·10⁻⁸ per
    // step with Newton failing at every second one. The stall test's "under 1% of the
    // elapsed time" could not hold so close to the start, and the pace test stopped the
    // flow after 20 000 steps (150 s). With the window's pace tested instead, projected
    // Euler takes over within the first 2 000 steps; under this step budget BDF alone
    // ends at its step limit near t = 1.13.
    use spectral_design::FlowSettings;
    let t = Target::from_json(
        r#"{"name": "sweep 5", "dim": 3, "c": 2.84, "metric": "l1", "n": 24,
            "moments": [-9.251858538542972e-17, 0.9582273746867495, 2.29423011089963,
                        8.168607639299285, 28.665887958180743],
            "spacing": 0.06447049789971544}"#,
    )
    .unwrap();
    let radius = 0.9 * t.constraints.spacing / 3f64.sqrt();
    let settings = FlowSettings::default()
        .with_horizon(0.5)
        .unwrap()
        .with_max_steps(5_000)
        .unwrap();
    let r = handed_to_projected_euler(&t, SafetyFilter::new(radius, 3).unwrap(), settings);
    assert_eq!(
        r.motion.ended_by,
        Ending::Horizon,
        "{}",
        r.motion.stop_reason
    );
}

#[test]
fn a_flow_whose_links_all_vanish_is_stationary_not_converged() {
    // A radius of 30 keeps the hexagon's robots so far apart that every weight is below
    // 10⁻¹³: the cost's gradient vanishes with them, far from the target (eigenvalue error
    // 1.7). That was reported as converged.
    let hex = target("hex.json");
    let v = json_ok(&run(&["flow", &hex, "--safety-radius", "30", "--json"]));
    assert_eq!(v["ended_by"], "stationary", "{}", v["stop_reason"]);
    assert_eq!(v["converged"], false);
    assert!(v["max_eigenvalue_error"].as_f64().unwrap() > 1.0);
    let text =
        String::from_utf8_lossy(&run(&["flow", &hex, "--safety-radius", "30"]).stdout).to_string();
    assert!(
        text.contains("the network has vanished") && text.contains("(not converged)"),
        "{text}"
    );
    // The same flow at a radius the links span still converges or reaches its horizon.
    let v = json_ok(&run(&["flow", &hex, "--safety-radius", "0.3", "--json"]));
    assert!(matches!(
        v["ended_by"].as_str(),
        Some("horizon" | "converged")
    ));
}

#[test]
fn flow_safety_flags_that_do_not_fit_are_refused() {
    let hex = target("hex.json");
    let out = run(&["flow", &hex, "--max-speed", "2"]);
    assert_bad_input(
        &out,
        "--max-speed",
        "need the safety filter (--safety-radius R)",
    );
    let out = run(&["flow", &hex, "--safety-radius", "0.3", "--decentralized"]);
    assert_bad_input(&out, "--safety-radius", "has no safety filter");
    let out = run(&["flow", &hex, "--safety-radius", "0"]);
    assert_flag_error(&out, "--safety-radius", "must be a finite number > 0");
    // A start closer than the radius names the start file, not the target.
    let dir = tempfile::tempdir().unwrap();
    let start = write(
        &dir,
        "close.json",
        "[[0, 0], [0.1, 0], [1, 0], [0, 1], [1, 1], [2, 0], [0, 2]]",
    );
    let out = run(&["flow", &hex, "--safety-radius", "0.3", "--from", &start]);
    assert_bad_input(&out, "close.json", "closer than the safety radius 0.3");
}

#[test]
fn too_many_robots_are_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let f = write(
        &dir,
        "huge.json",
        r#"{"dim": 2, "c": 1, "metric": "l2", "n": 1000000, "moments": [0, 1]}"#,
    );
    for args in [vec!["check", &f], vec![&f], vec!["optimize", &f]] {
        let out = run(&args);
        assert_bad_input(&out, "huge.json", "at most 10000 robots");
    }
}
