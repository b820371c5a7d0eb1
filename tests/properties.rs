//! Property tests of the spectral mathematics and the necessary conditions.

mod common;

use nalgebra::DMatrix;
use proptest::prelude::*;
use spectral_design::design::realizability::{Verdict, check, eigenvalue_uncertainty};
use spectral_design::model::spectrum::{
    eigenvalues, elementary_from_moments, moments, moments_of_matrix, moments_to_eigenvalues,
};
use spectral_design::{Formation, Metric, NetworkMatrix, NetworkModel, Target};

/// A random formation in the unit cube with no two robots closer than 0.02, with a random
/// model: n in 2..=12, d in 1..=3, either metric, c in [0.3, 4].
fn formation_case() -> impl Strategy<Value = (NetworkModel, Formation)> {
    (2usize..=12, 1usize..=3, prop::bool::ANY, 0.3f64..4.0).prop_flat_map(|(n, d, l1, c)| {
        prop::collection::vec(0.0f64..1.0, n * d).prop_filter_map("robots too close", move |x| {
            let metric = if l1 { Metric::L1 } else { Metric::L2 };
            let f = Formation::new(d, x).ok()?;
            (f.min_distance(metric).0 > 0.02).then(|| (NetworkModel::new(d, c, metric).unwrap(), f))
        })
    })
}

/// The target JSON for a formation's exact spectrum, with spacing and workspace taken
/// from the formation itself so that it is a certificate.
fn eigen_target(model: &NetworkModel, f: &Formation, extra: &str) -> (Target, Vec<f64>) {
    let l = eigenvalues(&model.adjacency(f.coords()));
    let json = format!(
        r#"{{"dim": {}, "c": {}, "metric": "{}", "eigenvalues": {:?}{extra}}}"#,
        model.dim,
        model.c,
        model.metric.name(),
        l
    );
    (Target::from_json(&json).unwrap(), l)
}

fn constraints_of(model: &NetworkModel, f: &Formation) -> String {
    common::own_constraints(f, model.metric, 1e-3)
}

fn failed(t: &Target) -> Vec<String> {
    common::failed_conditions(check(t))
}

proptest! {
    #![proptest_config(common::property_cases(200))]

    #[test]
    fn moments_round_trip(mut l in prop::collection::vec(-1.0f64..3.0, 2..9)) {
        l.sort_by(f64::total_cmp);
        prop_assume!(l.windows(2).all(|w| w[1] - w[0] > 0.05));
        let back = moments_to_eigenvalues(&moments(&l, l.len())).unwrap();
        for (a, b) in back.iter().zip(&l) {
            prop_assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn formation_spectra_round_trip((model, f) in formation_case()) {
        // Clustered eigenvalues are the hard case for the characteristic polynomial:
        // the moments must still come back to full relative precision.
        let l = eigenvalues(&model.adjacency(f.coords()));
        let n = l.len();
        let m = moments(&l, n);
        let back = moments_to_eigenvalues(&m).unwrap();
        let again = moments(&back, n);
        for k in 0..n {
            let scale = 1.0 + moments(&l.iter().map(|v| v.abs()).collect::<Vec<_>>(), n)[k];
            prop_assert!((again[k] - m[k]).abs() / scale < 1e-9);
        }
    }

    #[test]
    fn power_sum_identities((model, f) in formation_case()) {
        let a = model.adjacency(f.coords());
        let n = a.nrows();
        let l = eigenvalues(&a);
        let from_eigs = moments(&l, n);
        let from_matrix = moments_of_matrix(&a, n);
        for k in 0..n {
            let scale = 1.0 + from_matrix[k].abs();
            prop_assert!((from_eigs[k] - from_matrix[k]).abs() / scale < 1e-10);
        }
        // Newton's identities reproduce the elementary symmetric polynomials of the
        // eigenvalues, expanded directly from Π (t − λ_i).
        let expand = |values: &[f64]| {
            let mut coeffs = vec![1.0];
            for &li in values {
                let mut next = vec![0.0; coeffs.len() + 1];
                for (k, c) in coeffs.iter().enumerate() {
                    next[k] += c;
                    next[k + 1] -= c * li;
                }
                coeffs = next;
            }
            coeffs
        };
        let coeffs = expand(&l);
        // Newton's recursion run on |λ| with every sign positive bounds the size of every
        // term it sums, hence its rounding error.
        let abs_m = moments(&l.iter().map(|v| v.abs()).collect::<Vec<_>>(), n);
        let mut scale = vec![1.0; n + 1];
        for k in 1..=n {
            scale[k] = (1..=k).map(|i| scale[k - i] * n as f64 * abs_m[i - 1]).sum::<f64>() / k as f64;
        }
        let e = elementary_from_moments(&from_eigs);
        for k in 0..=n {
            let direct = if k % 2 == 0 { coeffs[k] } else { -coeffs[k] };
            prop_assert!((e[k] - direct).abs() < 1e-10 * (1.0 + scale[k].abs()), "e_{k}: {} vs {direct}", e[k]);
        }
        // m_1 = 0 always: a_ii = 0.
        prop_assert!(from_matrix[0] == 0.0);
    }

    #[test]
    fn random_formations_pass_every_condition((model, f) in formation_case(), s in 1usize..=12) {
        let extra = constraints_of(&model, &f);
        let (t, l) = eigen_target(&model, &f, &extra);
        let fails = failed(&t);
        prop_assert!(fails.is_empty(), "eigenvalue target failed {fails:?}");
        prop_assert_eq!(check(&t).verdict, Verdict::Unknown);

        // The same formation as a formation target is its own certificate.
        let ft = Target::from_json(&t.formation_json(&f, "f").to_string()).unwrap();
        prop_assert_eq!(check(&ft).verdict, Verdict::Realizable);

        // And its (possibly truncated) moments as a moment target.
        let n = l.len();
        let s = s.min(n);
        let json = format!(
            r#"{{"dim": {}, "c": {}, "metric": "{}", "n": {n}, "moments": {:?}{extra}}}"#,
            model.dim, model.c, model.metric.name(), moments(&l, s)
        );
        let mt = Target::from_json(&json).unwrap();
        let fails = failed(&mt);
        prop_assert!(fails.is_empty(), "moment target (s = {s}) failed {fails:?}");
    }

    #[test]
    fn truncated_formations_pass_every_condition(
        (model, f) in formation_case(),
        range in 0.1f64..2.0,
        laplacian in prop::bool::ANY,
        s in 1usize..=12,
    ) {
        // Within a communication range some weights are 0 and the network may even be
        // disconnected: the conditions re-derived for truncation must still hold for
        // every formation (docs/decentralized.md).
        let matrix = if laplacian { NetworkMatrix::Laplacian } else { NetworkMatrix::Adjacency };
        let model = model.with_matrix(matrix).with_range(Some(range)).unwrap();
        let l = eigenvalues(&model.spectral_matrix(f.coords()));
        let extra = format!(
            r#", "range": {range}, "matrix": "{}"{}"#,
            if laplacian { "laplacian" } else { "adjacency" },
            constraints_of(&model, &f)
        );
        let head = format!(
            r#""dim": {}, "c": {}, "metric": "{}""#,
            model.dim, model.c, model.metric.name()
        );
        let t = Target::from_json(&format!(r#"{{{head}, "eigenvalues": {l:?}{extra}}}"#)).unwrap();
        let fails = failed(&t);
        prop_assert!(fails.is_empty(), "eigenvalue target failed {fails:?}");
        let ft = Target::from_json(&t.formation_json(&f, "f").to_string()).unwrap();
        prop_assert_eq!(ft.model.range, Some(range));
        prop_assert_eq!(check(&ft).verdict, Verdict::Realizable);
        let s = s.min(l.len());
        let json = format!(
            r#"{{{head}, "n": {}, "moments": {:?}{extra}}}"#,
            l.len(),
            moments(&l, s)
        );
        let fails = failed(&Target::from_json(&json).unwrap());
        prop_assert!(fails.is_empty(), "moment target (s = {s}) failed {fails:?}");
    }

    #[test]
    fn broken_trace_is_caught((model, f) in formation_case(), shift in 0.01f64..0.5) {
        let (_, l) = eigen_target(&model, &f, "");
        let shifted: Vec<f64> = l.iter().map(|v| v + shift).collect();
        let t = spectrum_target(&model, &shifted, "");
        prop_assert!(failed(&t).contains(&"trace zero".to_string()));
    }

    #[test]
    fn broken_perron_frobenius_is_caught((model, f) in formation_case()) {
        prop_assume!(f.n() >= 3);
        let (_, mut l) = eigen_target(&model, &f, "");
        // Make the most negative eigenvalue dominate; the trace may break too, but the
        // Perron–Frobenius condition must be among the failures.
        let n = l.len();
        l[0] = -(l[n - 1] + 0.05);
        let t = spectrum_target(&model, &l, "");
        prop_assert!(failed(&t).contains(&"Perron–Frobenius".to_string()), "{l:?}");
        // Given as its moments, the violation is just as clear: λ_1 and λ_n are simple and
        // well separated, so the moments determine both sharply.
        let t = moment_target(&model, &l);
        prop_assert!(failed(&t).contains(&"Perron–Frobenius".to_string()), "moments of {l:?}");
    }

    #[test]
    fn broken_kernel_positivity_is_caught(n in 3usize..10, excess in 0.01f64..0.5) {
        // λ_min below −1, the rest spread so the trace stays zero.
        let lmin = -1.0 - excess;
        let mut l = vec![lmin];
        l.extend(std::iter::repeat_n(0.0, n - 2));
        l.push(-lmin);
        let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
        let t = spectrum_target(&model, &l, "");
        prop_assert!(failed(&t).contains(&"I + A positive definite".to_string()));
        // As moments the n − 2 zeros come back as a loose cluster, but λ_min is simple.
        let t = moment_target(&model, &l);
        prop_assert!(failed(&t).contains(&"I + A positive definite".to_string()), "moments of {l:?}");
    }

    #[test]
    fn eigenvalue_uncertainty_covers_perturbed_moments(
        (model, f) in formation_case(),
        relative in -12.0f64..-5.0,
        signs in prop::collection::vec(prop::bool::ANY, 12),
    ) {
        // Move every moment of a real spectrum by its full tolerance, with random signs, and
        // recover the eigenvalues: each one whose uncertainty is finite must stay within it.
        let l = eigenvalues(&model.adjacency(f.coords()));
        let n = l.len();
        let m = moments(&l, n);
        let tol: Vec<f64> = m.iter().map(|v| 10f64.powf(relative) * (1.0 + v.abs())).collect();
        let moved: Vec<f64> = (0..n)
            .map(|k| m[k] + if signs[k] { tol[k] } else { -tol[k] })
            .collect();
        let Ok(back) = moments_to_eigenvalues(&moved) else { return Ok(()) };
        // The inverse map reproduces `moved` only to its own residual; count that as well.
        let residual: Vec<f64> = moments(&back, n)
            .iter()
            .zip(&moved)
            .zip(&tol)
            .map(|((got, want), t)| t + (got - want).abs())
            .collect();
        let bound = eigenvalue_uncertainty(&l, &residual);
        for j in 0..n {
            prop_assert!(
                (back[j] - l[j]).abs() <= bound[j],
                "λ_{j} = {}: recovered {} from moments moved by 1e{relative:.1}, bound {:e}",
                l[j], back[j], bound[j]
            );
        }
    }

    #[test]
    fn broken_entry_bound_is_caught(n in 3usize..10, excess in 0.01f64..1.0) {
        let lmax = (n - 1) as f64 + excess;
        let mut l = vec![-lmax / (n - 1) as f64; n - 1];
        l.push(lmax);
        let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
        let t = spectrum_target(&model, &l, "");
        prop_assert!(failed(&t).contains(&"entries below 1: λ_max".to_string()));
    }

    #[test]
    fn broken_walk_positivity_is_caught(t in 0.05f64..0.3) {
        // {t, t, −2t}: trace 0, m_3 = −2t³ < 0.
        let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
        let target = spectrum_target(&model, &[-2.0 * t, t, t], "");
        prop_assert!(failed(&target).contains(&"closed walks positive".to_string()));
    }

    #[test]
    fn broken_spacing_bound_is_caught((model, f) in formation_case(), factor in 0.3f64..0.9) {
        let (_, l) = eigen_target(&model, &f, "");
        let n = l.len();
        // Choose r so that (n − 1) e^{−cr} = factor · λ_max.
        let r = -((factor * l[n - 1]) / (n - 1) as f64).ln() / model.c;
        prop_assume!(r > 0.0);
        let t = spectrum_target(&model, &l, &format!(r#", "spacing": {r}"#));
        prop_assert!(failed(&t).contains(&"spacing upper bounds".to_string()));
    }

    #[test]
    fn broken_workspace_bound_is_caught((model, f) in formation_case(), factor in 1.1f64..3.0) {
        let (_, l) = eigen_target(&model, &f, "");
        let n = l.len();
        // A box whose diameter D gives (n − 1) e^{−cD} = factor · λ_max.
        let p = factor * l[n - 1] / (n - 1) as f64;
        prop_assume!(p < 1.0);
        let diameter = -p.ln() / model.c;
        let d = model.dim as f64;
        let side = match model.metric { Metric::L1 => diameter / d, Metric::L2 => diameter / d.sqrt() };
        let ws = format!(
            r#", "workspace": {{"min": {:?}, "max": {:?}}}"#,
            vec![0.0; model.dim], vec![side; model.dim]
        );
        let t = spectrum_target(&model, &l, &ws);
        prop_assert!(failed(&t).contains(&"workspace lower bounds".to_string()));
    }

    #[test]
    fn broken_hankel_is_caught((model, f) in formation_case(), squash in 0.1f64..0.9) {
        prop_assume!(f.n() >= 4);
        let (_, l) = eigen_target(&model, &f, "");
        let mut m = moments(&l, 4);
        // m_4 ≥ m_2² for any real measure; push it below.
        m[3] = squash * m[1] * m[1];
        let json = format!(
            r#"{{"dim": {}, "c": {}, "metric": "{}", "n": {}, "moments": {m:?}}}"#,
            model.dim, model.c, model.metric.name(), f.n()
        );
        let t = Target::from_json(&json).unwrap();
        prop_assert!(failed(&t).contains(&"Hankel moment matrix PSD".to_string()));
    }
}

/// A full-moment target (`s = n`) for the spectrum `l`, its moments to full precision.
fn moment_target(model: &NetworkModel, l: &[f64]) -> Target {
    let json = format!(
        r#"{{"dim": {}, "c": {}, "metric": "{}", "n": {}, "moments": {:?}}}"#,
        model.dim,
        model.c,
        model.metric.name(),
        l.len(),
        moments(l, l.len())
    );
    Target::from_json(&json).unwrap()
}

fn spectrum_target(model: &NetworkModel, l: &[f64], extra: &str) -> Target {
    let json = format!(
        r#"{{"dim": {}, "c": {}, "metric": "{}", "eigenvalues": {l:?}{extra}}}"#,
        model.dim,
        model.c,
        model.metric.name()
    );
    Target::from_json(&json).unwrap()
}

#[test]
fn complex_moments_give_a_clear_failure() {
    let t = Target::from_json(
        r#"{"dim": 2, "c": 1, "metric": "l2", "n": 3,
        "moments": [0, 0.3, -0.9]}"#,
    )
    .unwrap();
    let r = check(&t);
    assert_eq!(r.verdict, Verdict::Unrealizable);
    let _ = DMatrix::<f64>::zeros(1, 1);
}
