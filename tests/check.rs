//! The realizability check (`spectral-design check`) on every target file and on bad
//! input.

mod common;

use common::*;
use spectral_design::Target;
use spectral_design::design::{Verdict, check};

#[test]
fn every_target_file_checks_in_text_and_json() {
    for file in target_files() {
        let path = file.to_string_lossy();
        let text = run(&["check", &path]);
        assert!(
            text.status.success(),
            "{path}: {}",
            String::from_utf8_lossy(&text.stderr)
        );
        let stdout = String::from_utf8_lossy(&text.stdout);
        assert!(stdout.contains("verdict: "), "{path}: {stdout}");

        let out = run(&["check", "--json", &path]);
        assert!(out.status.success(), "{path}");
        let v = json(&out);
        let verdict = v["verdict"].as_str().unwrap();
        assert!(["realizable", "unrealizable", "unknown"].contains(&verdict));
        // The shipped targets are all realizable in truth, so none may be rejected.
        assert_ne!(verdict, "unrealizable", "{path}: {v:#}");
        for c in v["checks"].as_array().unwrap() {
            assert!(c["name"].is_string() && c["passed"].is_boolean() && c["detail"].is_string());
        }
        assert!(v["moments"].is_array());
        assert!(v["eigenvalues"].is_array() || v["eigenvalues"].is_null());
    }
}

#[test]
fn bare_form_runs_the_check() {
    let out = run(&[&target("hex.json")]);
    assert!(out.status.success());
}

#[test]
fn hex_reproduces_the_papers_numbers() {
    let out = run(&["check", "--json", &target("hex.json")]);
    let v = json(&out);
    assert_eq!(v["verdict"], "realizable");
    let eig: Vec<f64> = serde_json::from_value(v["eigenvalues"].clone()).unwrap();
    let mom: Vec<f64> = serde_json::from_value(v["moments"].clone()).unwrap();
    let paper_eig = [-0.51, -0.47, -0.40, -0.40, 0.05, 0.05, 1.70];
    let paper_mom = [0.0, 0.53, 0.64, 1.22, 2.02, 3.47, 5.90];
    for (got, want) in eig.iter().zip(paper_eig) {
        assert!((truncate2(*got) - want).abs() < 1e-9, "{got} vs {want}");
    }
    for (got, want) in mom.iter().zip(paper_mom) {
        assert!((truncate2(*got) - want).abs() < 1e-9, "{got} vs {want}");
    }
    // And the four-decimal values the issue states.
    let four = [-0.5173, -0.4771, -0.4095, -0.4095, 0.0556, 0.0556, 1.7020];
    for (got, want) in eig.iter().zip(four) {
        assert!((got - want).abs() < 5e-5, "{got} vs {want}");
    }
    let three = [0.0, 0.533, 0.650, 1.225, 2.028, 3.479, 5.908];
    for (got, want) in mom.iter().zip(three) {
        assert!((got - want).abs() < 5e-4, "{got} vs {want}");
    }
}

#[test]
fn paper_printed_values_are_not_rejected() {
    for json in [
        r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7,
            "moments": [0, 0.53, 0.65, 1.23, 2.04, 3.50, 5.95]}"#,
        r#"{"dim": 2, "c": 1, "metric": "l2",
            "eigenvalues": [-0.52, -0.48, -0.42, -0.40, 0.02, 0.10, 1.70]}"#,
        r#"{"dim": 2, "c": 1, "metric": "l2", "n": 10, "moments": [0, 3.11, 13.45, 71.60]}"#,
    ] {
        let r = check(&Target::from_json(json).unwrap());
        assert_ne!(r.verdict, Verdict::Unrealizable, "{json}: {:#?}", r.checks);
    }
}

#[test]
fn an_impossible_spectrum_is_unrealizable_with_exit_zero() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad-spectrum.json");
    std::fs::write(
        &p,
        r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [-1.5, 0.5, 1.0]}"#,
    )
    .unwrap();
    let out = run(&["check", "--json", &p.to_string_lossy()]);
    assert_eq!(out.status.code(), Some(0));
    let v = json(&out);
    assert_eq!(v["verdict"], "unrealizable");
    let failed: Vec<&str> = v["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["passed"] == false)
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert!(failed.contains(&"I + A positive definite"), "{failed:?}");
    // An unnamed target is named by what it holds, and its n is given once: the header
    // read "target: spectrum target, n = 3 (n = 3)".
    let text = run(&["check", &p.to_string_lossy()]);
    let header = String::from_utf8_lossy(&text.stdout);
    assert_eq!(
        header.lines().next(),
        Some("target: spectrum target (n = 3)"),
        "{header}"
    );
}

#[test]
fn bad_input_exits_2_with_one_line_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let base = r#""dim": 2, "c": 1, "metric": "l2""#;
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "truncated.json",
            format!("{{{base}, \"eigenvalues\": [1, "),
            "EOF",
        ),
        ("malformed.json", "{dim: 2}".into(), "key must be a string"),
        ("empty.json", "".into(), "empty"),
        (
            "missing.json",
            r#"{"dim": 2, "c": 1, "eigenvalues": [1, -1]}"#.into(),
            "missing field `metric`",
        ),
        (
            "extra.json",
            format!("{{{base}, \"eigenvalues\": [1, -1], \"colour\": 1}}"),
            "unknown field `colour`",
        ),
        (
            "type.json",
            format!("{{{base}, \"eigenvalues\": [\"a\", 1]}}"),
            "invalid type",
        ),
        ("none.json", format!("{{{base}}}"), "exactly one of"),
        (
            "two.json",
            format!("{{{base}, \"eigenvalues\": [1, -1], \"moments\": [0], \"n\": 2}}"),
            "exactly one of",
        ),
        (
            "count.json",
            format!("{{{base}, \"eigenvalues\": [1, -1], \"n\": 3}}"),
            "disagrees",
        ),
        (
            "ragged.json",
            format!("{{{base}, \"formation\": [[0, 0], [1]]}}"),
            "robot 1 has 1 coordinates",
        ),
        (
            "huge.json",
            format!("{{{base}, \"eigenvalues\": [1e999, -1]}}"),
            "number out of range",
        ),
        (
            "c0.json",
            r#"{"dim": 2, "c": 0, "metric": "l2", "eigenvalues": [1, -1]}"#.into(),
            "c must be",
        ),
        (
            "cneg.json",
            r#"{"dim": 2, "c": -1, "metric": "l2", "eigenvalues": [1, -1]}"#.into(),
            "c must be",
        ),
        (
            "dim.json",
            r#"{"dim": 0, "c": 1, "metric": "l2", "eigenvalues": [1, -1]}"#.into(),
            "dim must be",
        ),
        (
            "dim4.json",
            r#"{"dim": 4, "c": 1, "metric": "l2", "eigenvalues": [1, -1]}"#.into(),
            "dim must be",
        ),
        (
            "n1.json",
            format!("{{{base}, \"eigenvalues\": [0]}}"),
            "at least 2",
        ),
        (
            "n1f.json",
            format!("{{{base}, \"formation\": [[0, 0]]}}"),
            "at least 2 robots",
        ),
        // It said "dim must be 1, 2 or 3, got 0", the empty list's rows giving the dim.
        (
            "n0f.json",
            format!("{{{base}, \"formation\": []}}"),
            "at least 2 robots, got 0",
        ),
        (
            "dup.json",
            format!("{{{base}, \"formation\": [[0, 0], [1, 1], [0, 0]]}}"),
            "same position",
        ),
        (
            "s0.json",
            format!("{{{base}, \"eigenvalues\": [1, -1], \"moments_to_match\": 0}}"),
            "outside 1..=2",
        ),
        (
            "s3.json",
            format!("{{{base}, \"eigenvalues\": [1, -1], \"moments_to_match\": 3}}"),
            "outside 1..=2",
        ),
        (
            "spacing.json",
            format!("{{{base}, \"eigenvalues\": [1, -1], \"spacing\": -0.1}}"),
            "spacing",
        ),
        (
            "inverted.json",
            format!(
                "{{{base}, \"eigenvalues\": [1, -1], \"workspace\": {{\"min\": [0, 1], \"max\": [1, 0]}}}}"
            ),
            "inverted",
        ),
        (
            "wsdim.json",
            format!(
                "{{{base}, \"eigenvalues\": [1, -1], \"workspace\": {{\"min\": [0], \"max\": [1]}}}}"
            ),
            "expected dim",
        ),
        (
            "moments-n.json",
            format!("{{{base}, \"moments\": [0, 1]}}"),
            "needs `n`",
        ),
        (
            "moments-long.json",
            format!("{{{base}, \"moments\": [0, 1, 0], \"n\": 2}}"),
            "at most n",
        ),
        (
            "negative-n.json",
            format!("{{{base}, \"moments\": [0, 1], \"n\": -2}}"),
            "invalid value",
        ),
    ];
    for (name, contents, needle) in cases {
        let p = dir.path().join(name);
        std::fs::write(&p, contents).unwrap();
        let path = p.to_string_lossy();
        assert_bad_input(&run(&["check", &path]), name, needle);
        // The bare form reports the same way.
        assert_bad_input(&run(&[&path]), name, needle);
    }
    let missing = dir.path().join("does-not-exist.json");
    assert_bad_input(
        &run(&["check", &missing.to_string_lossy()]),
        "does-not-exist.json",
        "cannot read",
    );
    assert_bad_input(
        &run(&["check", &dir.path().to_string_lossy()]),
        "",
        "is a directory",
    );
}

/// Found by a 20 000-case stress run (2026-12-13): a 12-robot line whose ten lower
/// eigenvalues crowd into [−0.99, −0.81] beside λ_max = 9.7. From its own moments the
/// inverse map returns λ_min = −1.005; checked with the moments' tolerance as if it were
/// an eigenvalue's, a real formation was called unrealizable.
#[test]
fn moments_of_a_real_formation_are_never_unrealizable_when_eigenvalues_are_clustered() {
    use spectral_design::design::TargetSpectrum;
    use spectral_design::model::spectrum::{eigenvalues, moments};
    use spectral_design::{Metric, NetworkModel};
    let c = 0.32838213718657994;
    let model = NetworkModel::new(1, c, Metric::L1).unwrap();
    let x = [
        0.5050683905227247,
        0.9065705793630854,
        0.6103631026865733,
        0.4167909136082178,
        0.0,
        0.1638980708099068,
        0.8672553828074065,
        0.3079764437598199,
        0.20731914470123755,
        0.9947745883659992,
        0.7675679691129129,
        0.7320624443894195,
    ];
    let l = eigenvalues(&model.adjacency(&x));
    let json = format!(
        r#"{{"dim": 1, "c": {c}, "metric": "l1", "n": 12, "moments": {:?}}}"#,
        moments(&l, 12)
    );
    let t = Target::from_json(&json).unwrap();
    let ts = TargetSpectrum::resolve(&t);
    let recovered = ts.eigenvalues.as_ref().unwrap();
    let tolerance = &ts.eigenvalues_tolerance;
    // λ_max is simple and well separated, so it stays sharply determined; every
    // eigenvalue the moments do determine comes back within its uncertainty.
    assert!(tolerance[11] < 1e-8, "{tolerance:?}");
    for j in 0..12 {
        if tolerance[j] < 0.01 {
            assert!(
                (recovered[j] - l[j]).abs() <= tolerance[j],
                "λ_{j}: {} vs {} ± {:e}",
                recovered[j],
                l[j],
                tolerance[j]
            );
        }
    }
    let report = check(&t);
    assert_ne!(report.verdict, Verdict::Unrealizable, "{:?}", report.checks);
    assert!(
        report.notes.iter().any(|n| n.contains("only loosely")),
        "{:?}",
        report.notes
    );
}

#[test]
fn eigenvalue_uncertainty_matches_perturbed_moments() {
    use spectral_design::design::realizability::eigenvalue_uncertainty;
    use spectral_design::model::spectrum::{moments, moments_to_eigenvalues};
    // Well-separated eigenvalues: moving one moment by δ moves λ_j by
    // |[t^{k−1}] L_j|·(n/k)·δ to first order; the reported uncertainty is twice the sum of
    // those over k.
    let l = [-0.9, -0.4, 0.1, 1.2];
    let m = moments(&l, 4);
    let delta = 1e-7;
    let mut bound = [0.0; 4];
    for k in 0..4 {
        let mut tol = vec![0.0; 4];
        tol[k] = delta;
        let single = eigenvalue_uncertainty(&l, &tol);
        let mut moved = m.clone();
        moved[k] += delta;
        let back = moments_to_eigenvalues(&moved).unwrap();
        for j in 0..4 {
            let shift = (back[j] - l[j]).abs();
            let first_order = single[j] / 2.0;
            // Equal up to O(δ²) and rounding.
            assert!(
                (shift - first_order).abs() <= 1e-3 * first_order + 1e-12,
                "m_{} λ_{j}: moved {shift:e}, predicted {first_order:e}",
                k + 1
            );
            bound[j] += single[j];
        }
    }
    let all = eigenvalue_uncertainty(&l, &[delta; 4]);
    for j in 0..4 {
        assert!((all[j] - bound[j]).abs() <= 1e-12 * bound[j]);
    }
}

#[test]
fn moment_conditions_still_reject_what_loose_eigenvalues_cannot() {
    // A double eigenvalue below −1: from the moments its first-order uncertainty is
    // infinite, so "I + A positive definite" cannot fail, but the localizing matrix for
    // λ > −1 still does.
    let failed = failed_as_moments(&[-1.2, -1.2, 0.4, 2.0]);
    assert_eq!(failed, ["localizing matrix for λ > −1"]);
}

/// The conditions that fail when the spectrum `l` is given as its full moments (the
/// verdict must then be "unrealizable").
fn failed_as_moments(l: &[f64]) -> Vec<String> {
    let n = l.len();
    let m: Vec<f64> = (1..=n as i32)
        .map(|k| l.iter().map(|v| v.powi(k)).sum::<f64>() / n as f64)
        .collect();
    let json = format!(r#"{{"dim": 2, "c": 1, "metric": "l2", "n": {n}, "moments": {m:?}}}"#);
    let report = check(&Target::from_json(&json).unwrap());
    assert_eq!(report.verdict, Verdict::Unrealizable, "{:?}", report.checks);
    failed_conditions(report)
}

/// nalgebra's unbounded `complex_eigenvalues` spun forever on the companion matrix of
/// t⁷(t² − 1.44); the check of these moments never returned.
#[test]
fn moments_with_a_sevenfold_root_are_checked_without_hanging() {
    let mut l = vec![-1.2f64];
    l.extend([0.0; 7]);
    l.push(1.2);
    let failed = failed_as_moments(&l);
    assert!(
        failed.iter().any(|c| c == "I + A positive definite"),
        "{failed:?}"
    );
}

/// A formation of `n` robots at the paper's density (c = 1, ℓ2) under `matrix`, drawn
/// with ChaCha8 from `seed`, written as the spectrum target of its eigenvalues with
/// `extra` fields; returns the JSON.
fn spectrum_json_at_density(n: usize, seed: u64, matrix: &str) -> String {
    use rand::{Rng, SeedableRng};
    use spectral_design::{Metric, NetworkMatrix, NetworkModel};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let side = (n as f64 / 10.0).sqrt();
    let x: Vec<f64> = (0..2 * n).map(|_| side * rng.random::<f64>()).collect();
    let mut model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
    if matrix == "laplacian" {
        model = model.with_matrix(NetworkMatrix::Laplacian);
    }
    let l = spectral_design::model::spectrum::eigenvalues(&model.spectral_matrix(&x));
    serde_json::json!({"dim": 2, "c": 1.0, "metric": "l2", "matrix": matrix, "eigenvalues": l})
        .to_string()
}

/// From a few hundred robots on the high moments of a real spectrum exceed the double
/// range (`m_k ≈ ρ^k/n`, ρ ≈ 50 for the Laplacian at the paper's density). The Laplacian's
/// "moments positive" read `m_181 = ∞` against a NaN tolerance and called a 300-robot
/// formation's own spectrum unrealizable; the report listed `∞` (JSON `null`) for 120 of
/// its moments. Now the sign of such a moment is judged on `(1/n)Σ(λ_i/ρ)^k`.
#[test]
fn spectra_whose_high_moments_overflow_are_checked_on_scaled_moments() {
    for matrix in ["laplacian", "adjacency"] {
        // ρ ≈ 50 (Laplacian, 300 robots), ρ ≈ 53 (adjacency, 1000 robots).
        let n = if matrix == "laplacian" { 300 } else { 1000 };
        let json = spectrum_json_at_density(n, 3, matrix);
        let t = Target::from_json(&json).unwrap();
        let ts = spectral_design::TargetSpectrum::resolve(&t);
        let finite = ts.finite_moments();
        assert!(
            finite < n,
            "{matrix}: every moment finite, the test needs overflow"
        );
        let r = check(&t);
        assert_eq!(r.verdict, Verdict::Unknown, "{matrix}: {:#?}", r.checks);
        assert!(
            r.checks.iter().all(|c| c.passed),
            "{matrix}: {:#?}",
            r.checks
        );
        assert_eq!(r.moments.len(), finite, "{matrix}");
        assert!(r.moments.iter().all(|m| m.is_finite()), "{matrix}");
        assert!(
            r.notes.iter().any(|s| s.contains(&format!(
                "m_{} to m_{n} exceed the double range",
                finite + 1
            ))),
            "{matrix}: {:?}",
            r.notes
        );
    }
}

/// The scaled moments still fail what the overflowed ones should: a spectrum whose most
/// negative eigenvalue dominates has odd moments `−∞`, which no matrix of positive
/// weights has (and no Laplacian, which is semidefinite).
#[test]
fn an_overflowed_negative_moment_still_fails_its_sign_condition() {
    let n = 300;
    let mut l: Vec<f64> = (0..n).map(|i| 1.0 + 40.0 * i as f64 / n as f64).collect();
    l[0] = -60.0;
    for (matrix, name) in [
        ("adjacency", "closed walks positive"),
        ("laplacian", "moments positive"),
    ] {
        let json = serde_json::json!({"dim": 2, "c": 1.0, "metric": "l2", "matrix": matrix,
            "eigenvalues": l})
        .to_string();
        let r = check(&Target::from_json(&json).unwrap());
        assert_eq!(r.verdict, Verdict::Unrealizable);
        let c = r.checks.iter().find(|c| c.name == name).unwrap();
        assert!(!c.passed, "{matrix}: {c:?}");
        assert!(c.detail.contains("beyond the double range"), "{c:?}");
    }
}

/// The command line on such a target: the check's JSON holds numbers only, its text no
/// 300-digit moments; a flow or a moment-cost design asking for moments beyond the
/// double range gets a one-line error, exit 2.
#[test]
fn the_command_line_reports_overflowing_moments_plainly() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("laplacian300.json");
    std::fs::write(&file, spectrum_json_at_density(300, 3, "laplacian")).unwrap();
    let path = file.to_string_lossy();
    let v = json_ok(&run(&["check", "--json", &path]));
    assert_eq!(v["verdict"], "unknown", "{v:#}");
    let moments = v["moments"].as_array().unwrap();
    assert!(
        moments.len() > 100 && moments.iter().all(|m| m.is_f64()),
        "{moments:?}"
    );
    let text = run(&["check", &path]);
    let stdout = String::from_utf8_lossy(&text.stdout);
    let line = stdout.lines().find(|l| l.starts_with("moments:")).unwrap();
    assert!(!line.contains("inf") && line.contains("e1"), "{line}");
    assert!(line.len() < 20 * moments.len(), "{} characters", line.len());
    let flow = run(&["flow", &path, "--moments", "250", "--horizon", "0.01"]);
    assert_bad_input(&flow, &path, "exceed the double range");
    let design = run(&["optimize", &path, "--cost", "moments"]);
    assert_bad_input(&design, &path, "exceed the double range");
}

/// The 40 full moments of a formation at the paper's density (uniform in a 2 × 2 square,
/// c = 1, ℓ2, NumPy's `default_rng(0)`, moments of NumPy's eigenvalues). The companion
/// matrix's roots reach 4.4·10⁴ in imaginary part, and the fit of a real spectrum on the
/// raw power sums stopped at 1.2 times the numerical tolerance: the formation's own
/// moments were called unrealizable. Fitted first on centred and scaled moments, and
/// accepted within the numerical tolerance, they pass.
#[test]
fn forty_full_moments_of_a_formation_are_not_unrealizable() {
    let m = [
        8.881784197001253e-17,
        7.218149235169673,
        94.67345032469214,
        1436.6785097227075,
        22052.154168454093,
        340083.9498162499,
        5251159.784832661,
        81111078.37873751,
        1252998120.8019025,
        19356818961.555042,
        299034634985.57294,
        4619661585605.197,
        71367285485945.3,
        1102524621824450.6,
        1.7032462688088176e+16,
        2.63127721178639e+17,
        4.064955218207327e+18,
        6.279787200886219e+19,
        9.701392805865015e+20,
        1.4987294852249706e+22,
        2.3153274121978544e+23,
        3.576856983598728e+24,
        5.525743708544954e+25,
        8.536501088126427e+26,
        1.3187700094545297e+28,
        2.0373151949291236e+29,
        3.147366996316535e+30,
        4.86224175530546e+31,
        7.511483381094191e+32,
        1.1604191116759814e+34,
        1.792685208000447e+35,
        2.769447885378295e+36,
        4.278409592268136e+37,
        6.609544355701657e+38,
        1.0210821485847523e+40,
        1.5774290904925364e+41,
        2.4369072938753636e+42,
        3.764680894206601e+43,
        5.815905377617162e+44,
        8.984760279004928e+45,
    ];
    let json = format!(r#"{{"dim": 2, "c": 1, "metric": "l2", "n": 40, "moments": {m:?}}}"#);
    let report = check(&Target::from_json(&json).unwrap());
    assert_ne!(report.verdict, Verdict::Unrealizable, "{:?}", report.checks);
    assert!(
        report.checks.iter().all(|c| c.passed),
        "{:?}",
        report.checks
    );
}

/// The full Laplacian moments of formations of 24 and 26 robots (uniform in a
/// `√(n/10)` square, c = 1, ℓ2), computed from their own eigenvalues. The characteristic
/// roots come out complex (imaginary parts near 5 on a spectrum within [0, 15]), and the
/// nearest real spectrum found missed the moments by 0.7–28 tolerances, where the
/// formation's own spectrum meets them to 10⁻¹⁴: they were called unrealizable. The same
/// search misses the moments of the real spectrum it finds just as far, so at this size
/// the miss is no proof, and `optimize` then designs a formation with those moments (run
/// on the first only, for time).
#[test]
fn full_laplacian_moments_of_two_dozen_robots_are_not_called_unrealizable() {
    use rand::{Rng, SeedableRng};
    use spectral_design::model::spectrum::{eigenvalues, moments};
    for (n, seed) in [(24, 1), (26, 3)] {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let side = (n as f64 / 10.0).sqrt();
        let x: Vec<f64> = (0..2 * n).map(|_| side * rng.random::<f64>()).collect();
        let model = spectral_design::NetworkModel::new(2, 1.0, spectral_design::Metric::L2)
            .unwrap()
            .with_matrix(spectral_design::NetworkMatrix::Laplacian);
        let m = moments(&eigenvalues(&model.spectral_matrix(&x)), n);
        let json = format!(
            r#"{{"dim": 2, "c": 1, "metric": "l2", "matrix": "laplacian", "n": {n}, "moments": {m:?}}}"#
        );
        let target = Target::from_json(&json).unwrap();
        let report = check(&target);
        assert_ne!(
            report.verdict,
            Verdict::Unrealizable,
            "n = {n}: {:?}",
            report.checks
        );
        if n != 24 {
            continue;
        }
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("moments.json");
        std::fs::write(&f, &json).unwrap();
        let v = json_ok(&run(&["optimize", f.to_str().unwrap(), "--json"]));
        assert_eq!(
            v["verdict"], "realizable",
            "n = {n}: {}",
            v["unrealizable_because"]
        );
    }
}
