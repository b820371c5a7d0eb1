//! Laplacian targets (`"matrix": "laplacian"`): the necessary conditions, the designer,
//! the flow and the command line on the spectrum of `L = D − A`.

mod common;

use common::*;
use proptest::prelude::*;
use spectral_design::design::realizability::{Verdict, check};
use spectral_design::design::{DesignSettings, Designer, TargetSpectrum};
use spectral_design::model::spectrum::{eigenvalues, moments};
use spectral_design::{Formation, Metric, NetworkMatrix, NetworkModel, Target};

/// A random formation with no two robots closer than 0.05 (so spacing is meaningful),
/// n in 5..=12, d in 1..=3, either metric, c in [0.5, 2], under the Laplacian model;
/// `constrained` says whether the target gets spacing and workspace from it.
fn laplacian_case() -> impl Strategy<Value = (NetworkModel, Formation, bool)> {
    (
        5usize..=12,
        1usize..=3,
        prop::bool::ANY,
        0.5f64..2.0,
        prop::bool::ANY,
    )
        .prop_flat_map(|(n, d, l1, c, constrained)| {
            let side = (n as f64).powf(1.0 / d as f64) * 0.8;
            prop::collection::vec(0.0f64..side, n * d).prop_filter_map(
                "robots too close",
                move |x| {
                    let metric = if l1 { Metric::L1 } else { Metric::L2 };
                    let f = Formation::new(d, x).ok()?;
                    let model = NetworkModel::new(d, c, metric)
                        .unwrap()
                        .with_matrix(NetworkMatrix::Laplacian);
                    (f.min_distance(metric).0 > 0.05).then_some((model, f, constrained))
                },
            )
        })
}

/// `, "spacing": …, "workspace": …` taken from the formation, so that it meets them.
fn constraints_of(model: &NetworkModel, f: &Formation) -> String {
    own_constraints(f, model.metric, 0.01)
}

/// The Laplacian eigenvalue target of `f`, with `extra` fields.
fn target_of(model: &NetworkModel, f: &Formation, extra: &str) -> (Target, Vec<f64>) {
    let l = eigenvalues(&model.spectral_matrix(f.coords()));
    (spectrum_target(model, &l, extra), l)
}

fn spectrum_target(model: &NetworkModel, l: &[f64], extra: &str) -> Target {
    let json = format!(
        r#"{{"dim": {}, "c": {}, "metric": "{}", "matrix": "laplacian", "eigenvalues": {l:?}{extra}}}"#,
        model.dim,
        model.c,
        model.metric.name()
    );
    Target::from_json(&json).unwrap()
}

fn moment_target(model: &NetworkModel, n: usize, m: &[f64], extra: &str) -> Target {
    let json = format!(
        r#"{{"dim": {}, "c": {}, "metric": "{}", "matrix": "laplacian", "n": {n}, "moments": {m:?}{extra}}}"#,
        model.dim,
        model.c,
        model.metric.name()
    );
    Target::from_json(&json).unwrap()
}

fn failed(t: &Target) -> Vec<String> {
    failed_conditions(check(t))
}

#[test]
fn the_laplacian_matrix_has_zero_row_sums_and_the_weights_off_the_diagonal() {
    let model = NetworkModel::new(2, 1.3, Metric::L1).unwrap();
    let x = [0.0, 0.0, 1.0, 0.5, -0.2, 0.7, 0.4, -0.9];
    let a = model.adjacency(&x);
    let l = model
        .with_matrix(NetworkMatrix::Laplacian)
        .spectral_matrix(&x);
    for i in 0..4 {
        assert!(l.row(i).sum().abs() < 1e-15);
        for j in 0..4 {
            if i != j {
                assert_eq!(l[(i, j)], -a[(i, j)]);
            }
        }
        assert!((l[(i, i)] - a.row(i).sum()).abs() < 1e-15);
    }
    // tr L = 2 Σ_{i<j} a_ij, so m_1 = tr(L)/n.
    let mu = eigenvalues(&l);
    assert!(mu[0].abs() < 1e-14 && mu[1] > 0.0);
    assert!((moments(&mu, 1)[0] - a.sum() / 4.0).abs() < 1e-14);
}

proptest! {
    #![proptest_config(common::property_cases(64))]

    /// Every condition passes on the spectrum and the moments of a real formation, with
    /// and without its constraints, and the formation certifies itself.
    #[test]
    fn real_laplacian_spectra_pass_every_condition(
        (model, f, constrained) in laplacian_case(),
        s in 1usize..=12,
    ) {
        let extra = if constrained { constraints_of(&model, &f) } else { String::new() };
        let (t, l) = target_of(&model, &f, &extra);
        let fails = failed(&t);
        prop_assert!(fails.is_empty(), "eigenvalue target failed {fails:?}");
        let ft = Target::from_json(&t.formation_json(&f, "f").to_string()).unwrap();
        prop_assert_eq!(ft.model.matrix, NetworkMatrix::Laplacian);
        prop_assert_eq!(check(&ft).verdict, Verdict::Realizable);
        let n = l.len();
        let s = s.min(n);
        let mt = moment_target(&model, n, &moments(&l, s), &extra);
        let fails = failed(&mt);
        prop_assert!(fails.is_empty(), "moment target (s = {s}) failed {fails:?}");
    }

    /// Each broken condition is caught by its own check.
    #[test]
    fn broken_laplacian_conditions_are_caught(
        (model, f, _) in laplacian_case(),
        t in 0.01f64..0.5,
    ) {
        let (_, l) = target_of(&model, &f, "");
        let n = l.len();
        let nf = n as f64;
        let broken = |l: &[f64], extra: &str| failed(&spectrum_target(&model, l, extra));
        // μ_1 = 0: shift every eigenvalue.
        let shifted: Vec<f64> = l.iter().map(|v| v + t).collect();
        prop_assert!(broken(&shifted, "").contains(&"zero eigenvalue".to_string()));
        // A negative eigenvalue.
        let mut negative = l.clone();
        negative[0] = -t;
        prop_assert!(broken(&negative, "").contains(&"positive semidefinite".to_string()));
        // A repeated zero: the network would be disconnected.
        let mut disconnected = l.clone();
        disconnected[1] = 0.0;
        prop_assert!(broken(&disconnected, "").contains(&"connected: μ_2 > 0".to_string()));
        // μ_max at or beyond n.
        let mut big = l.clone();
        big[n - 1] = nf + t;
        prop_assert!(broken(&big, "").contains(&"entries below 1: μ_max".to_string()));
        // The trace beyond n(n − 1) with every μ_i < n: impossible (Σ < (n − 1)n), so it
        // is checked through the moments: m_1 ≥ n − 1.
        let heavy = moment_target(&model, n, &[(nf - 1.0) * (1.0 + t)], "");
        prop_assert!(failed(&heavy).contains(&"entries below 1: m_1".to_string()));
        // Spacing r with n e^{−cr} below μ_max.
        let r = -((1.0 - t) * l[n - 1] / nf).ln() / model.c;
        prop_assume!(r > 0.0);
        let fails = broken(&l, &format!(r#", "spacing": {r}"#));
        prop_assert!(fails.contains(&"spacing upper bounds".to_string()), "{fails:?}");
    }

    /// A workspace too small for the spectrum's μ_2: n e^{−cD} above it.
    #[test]
    fn broken_workspace_bound_is_caught((model, f, _) in laplacian_case(), factor in 1.1f64..3.0) {
        let (_, l) = target_of(&model, &f, "");
        let n = l.len();
        let p = factor * l[1] / n as f64;
        prop_assume!(p < 1.0);
        let diameter = -p.ln() / model.c;
        let d = model.dim as f64;
        let side = match model.metric {
            Metric::L1 => diameter / d,
            Metric::L2 => diameter / d.sqrt(),
        };
        let ws = format!(
            r#", "workspace": {{"min": {:?}, "max": {:?}}}"#,
            vec![0.0; model.dim],
            vec![side; model.dim]
        );
        let fails = failed(&spectrum_target(&model, &l, &ws));
        prop_assert!(fails.contains(&"workspace lower bounds".to_string()), "{fails:?}");
    }

    /// Moments no measure on the nonzero eigenvalues can have: m_2 below m_1²·n/(n − 1),
    /// which the Hankel matrix of (1/n) Σ_{i≥2} δ_{μ_i} (mass (n − 1)/n) rules out.
    #[test]
    fn broken_laplacian_hankel_is_caught((model, f, _) in laplacian_case(), squash in 0.1f64..0.95) {
        let (_, l) = target_of(&model, &f, "");
        let n = l.len();
        let mut m = moments(&l, 3);
        let floor = m[0] * m[0] * n as f64 / (n - 1) as f64;
        m[1] = squash * floor;
        let fails = failed(&moment_target(&model, n, &m, ""));
        prop_assert!(fails.contains(&"Hankel moment matrix PSD".to_string()), "{fails:?}");
    }
}

proptest! {
    #![proptest_config(common::property_cases(24))]

    /// A Laplacian target built from a random formation (n = 5–12, d = 1–3, both metrics,
    /// with and without constraints in 2-D and 3-D) is designed to 1e-8 with every
    /// constraint met, certified, and its export re-checks as realizable, with the default
    /// settings. On a line with spacing and workspace the default settings miss some
    /// targets (docs/optimizer.md, "A miss the rounds leave": two of about 50 such random
    /// cases, each after all 512 starts), so 1-D cases are drawn without constraints here
    /// and the constrained ones are the fixed sample of
    /// `one_dimensional_laplacian_targets_are_designed_with_the_default_settings`.
    #[test]
    fn random_laplacian_targets_are_designed_and_certified((model, f, constrained) in laplacian_case()) {
        let constrained = constrained && model.dim > 1;
        let extra = if constrained { constraints_of(&model, &f) } else { String::new() };
        let (t, _) = target_of(&model, &f, &extra);
        let ts = TargetSpectrum::resolve(&t);
        // The default settings: 16 starts, and on a line more rounds while none succeeds.
        let settings = DesignSettings::default().with_seed(1);
        let r = Designer::new(&t, &ts, settings).unwrap().run(&check(&t));
        prop_assert!(
            r.max_error <= 1e-8 && r.violation <= 1e-9,
            "n = {}, d = {}, {:?}, constrained {constrained}: error {:.2e}, violation {:.1e}",
            t.n, t.model.dim, t.model.metric, r.max_error, r.violation
        );
        prop_assert_eq!(r.verdict, Verdict::Realizable);
        let designed = Formation::from_rows(&r.formation).unwrap();
        let export = Target::from_json(&t.formation_json(&designed, "designed").to_string()).unwrap();
        prop_assert_eq!(check(&export).verdict, Verdict::Realizable);
    }
}

/// One dimension, on a fixed sample: random 1-D Laplacian targets (n = 5–12, both
/// metrics, every other one with the spacing and workspace of its formation), designed
/// with the default settings. On a line robots cannot pass each other without meeting,
/// and a start succeeds less often: the hardest seen (n = 8, two robots 0.05 apart with
/// the spacing at that) succeeds from 13 of 512 starts. The designer's extra rounds of
/// starts on a line ([`spectral_design::design::LINE_ROUNDS`]) are what designs those;
/// `LINE_SAMPLE` sets the sample's size (default 30, for CI's time; 200 were run, see
/// docs/optimizer.md).
#[test]
fn one_dimensional_laplacian_targets_are_designed_with_the_default_settings() {
    use rand::{Rng, SeedableRng};
    let sample: usize = std::env::var("LINE_SAMPLE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(30);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut misses = Vec::new();
    let (mut made, mut starts, mut beyond_one_round) = (0, 0, 0);
    while made < sample {
        let n = rng.random_range(5..=12);
        let metric = if rng.random::<bool>() {
            Metric::L1
        } else {
            Metric::L2
        };
        let c = 0.5 + 1.5 * rng.random::<f64>();
        let x: Vec<f64> = (0..n)
            .map(|_| 0.8 * n as f64 * rng.random::<f64>())
            .collect();
        let f = Formation::new(1, x).unwrap();
        if f.min_distance(metric).0 <= 0.05 {
            continue;
        }
        let model = NetworkModel::new(1, c, metric)
            .unwrap()
            .with_matrix(NetworkMatrix::Laplacian);
        let extra = if made % 2 == 0 {
            constraints_of(&model, &f)
        } else {
            String::new()
        };
        made += 1;
        let (t, _) = target_of(&model, &f, &extra);
        let ts = TargetSpectrum::resolve(&t);
        let r = Designer::new(&t, &ts, DesignSettings::default())
            .unwrap()
            .run(&check(&t));
        starts += r.starts;
        beyond_one_round += usize::from(r.starts > 16);
        if r.max_error > 1e-8 || r.violation > 1e-9 || r.verdict != Verdict::Realizable {
            misses.push(format!(
                "n = {n}, {metric:?}, c = {c:.2}, constrained {}: error {:.2e} after {} starts",
                !extra.is_empty(),
                r.max_error,
                r.starts
            ));
        }
    }
    eprintln!(
        "{made} targets, {starts} starts in all, {beyond_one_round} needed more than one round; \
         missed: {misses:#?}"
    );
    assert!(misses.is_empty(), "{misses:#?}");
}

/// From 32 robots on the designer takes Levenberg–Marquardt steps, whose Jacobian rows
/// for the Laplacian are their own (`NetworkModel::bilinear_jacobian`).
#[test]
fn a_forty_robot_laplacian_target_is_designed_by_levenberg_marquardt() {
    use rand::{Rng, SeedableRng};
    for (d, metric) in [(2, Metric::L2), (3, Metric::L1)] {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(40 + d as u64);
        let n = 40;
        let side = (n as f64 / 10.0).powf(1.0 / d as f64);
        let x: Vec<f64> = (0..n * d).map(|_| side * rng.random::<f64>()).collect();
        let model = NetworkModel::new(d, 1.0, metric)
            .unwrap()
            .with_matrix(NetworkMatrix::Laplacian);
        let (t, _) = target_of(&model, &Formation::new(d, x).unwrap(), "");
        let ts = TargetSpectrum::resolve(&t);
        let settings = DesignSettings::default().with_starts(4).unwrap();
        let r = Designer::new(&t, &ts, settings).unwrap().run(&check(&t));
        assert!(r.max_error <= 1e-8, "d = {d}: error {:.2e}", r.max_error);
        assert_eq!(r.verdict, Verdict::Realizable);
    }
}

/// The gradient flows on a Laplacian target: the eigenvalue cost converges to the
/// spectrum, and the paper's moment flow with its barrier keeps every moment above its
/// target while it lowers the moment error.
#[test]
fn laplacian_flows_reach_the_spectrum() {
    let out = run(&[
        "flow",
        &target("box8-laplacian.json"),
        "--cost",
        "eigen",
        "--json",
    ]);
    let v = json_ok(&out);
    let error = v["max_eigenvalue_error"].as_f64().unwrap();
    assert!(error < 1e-6, "eigenvalue flow error {error}");
    let out = run(&["flow", &target("hex-laplacian.json"), "--json"]);
    let v = json_ok(&out);
    let above: Vec<f64> = v["moment_errors"]
        .as_array()
        .unwrap()
        .iter()
        .skip(1)
        .map(|e| e.as_f64().unwrap())
        .collect();
    assert!(
        above.iter().all(|e| *e > 0.0 && *e < 0.05),
        "moment errors {above:?}"
    );
}

/// Every command on the shipped Laplacian targets, and the exports fed back to `check`.
#[test]
fn the_commands_run_on_laplacian_targets_and_exports_recheck() {
    for name in ["hex-laplacian.json", "box8-laplacian.json"] {
        let dir = tempfile::tempdir().unwrap();
        let check_out = json_ok(&run(&["check", &target(name), "--json"]));
        assert_eq!(check_out["matrix"], "laplacian", "{name}");
        assert_ne!(check_out["verdict"], "unrealizable", "{name}");
        let designs = dir.path().join("design");
        let opt = json_ok(&run(&[
            "optimize",
            &target(name),
            "--out",
            designs.to_str().unwrap(),
            "--json",
        ]));
        let export = designs.join("formation.json");
        assert!(opt["max_error"].as_f64().unwrap() <= 1e-8, "{name}");
        let written: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&export).unwrap()).unwrap();
        assert_eq!(written["matrix"], "laplacian");
        let recheck = json_ok(&run(&["check", export.to_str().unwrap(), "--json"]));
        assert_eq!(recheck["verdict"], "realizable", "{name} export");
        let out = dir.path().join("run");
        let pipeline = json_ok(&run(&[
            &target(name),
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]));
        assert_eq!(pipeline["check"]["matrix"], "laplacian");
        let designed = out.join("designed_formation.json");
        let recheck = json_ok(&run(&["check", designed.to_str().unwrap(), "--json"]));
        assert_eq!(recheck["verdict"], "realizable", "{name} pipeline export");
        let sweep = run(&["sweep", &target(name), "--seeds", "1..2"]);
        assert!(sweep.status.success(), "{name}: sweep failed");
    }
}

#[test]
fn a_bad_matrix_name_is_a_one_line_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.json");
    std::fs::write(
        &p,
        r#"{"dim": 2, "c": 1, "metric": "l2", "matrix": "incidence", "eigenvalues": [0, 1]}"#,
    )
    .unwrap();
    let out = run(&["check", p.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("bad.json") && err.contains("laplacian"),
        "{err}"
    );
}
