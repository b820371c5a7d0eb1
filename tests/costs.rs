//! Costs and their analytic gradients: finite differences, invariances.

use proptest::prelude::*;
use spectral_design::costs::{Barrier, EigenvalueCost, MomentCost, SpectralCost, Sum, evaluate};
use spectral_design::spectrum::{eigenvalues, moments};
use spectral_design::{Metric, NetworkModel};

/// Random positions with every coordinate difference at least 1e-3 (so central
/// differences with h = 1e-5 never straddle an ℓ1 kink).
fn positions(n: usize, d: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(0.0f64..1.5, n * d).prop_filter("coordinates too close", move |x| {
        (0..n).all(|i| {
            ((i + 1)..n).all(|j| (0..d).all(|r| (x[i * d + r] - x[j * d + r]).abs() > 1e-3))
        })
    })
}

fn case() -> impl Strategy<Value = (NetworkModel, Vec<f64>, Vec<f64>)> {
    (3usize..=9, 1usize..=3, prop::bool::ANY, 0.5f64..2.0).prop_flat_map(|(n, d, l1, c)| {
        let metric = if l1 { Metric::L1 } else { Metric::L2 };
        let model = NetworkModel::new(d, c, metric).unwrap();
        (Just(model), positions(n, d), positions(n, d))
    })
}

/// Every cost of the crate, built against the spectrum of a second formation. The
/// barrier's targets lie 30% below the moments of `x` itself: the barrier is only ever
/// used inside its set F, and right at its wall (curvature ε/e⁴) finite differences
/// themselves stop being accurate.
fn costs(model: &NetworkModel, x: &[f64], other: &[f64]) -> Vec<(String, Box<dyn SpectralCost>)> {
    let l = eigenvalues(&model.adjacency(other));
    let n = l.len();
    let m = moments(&l, n);
    let inside: Vec<f64> = moments(&eigenvalues(&model.adjacency(x)), n)
        .iter()
        .map(|v| 0.7 * v)
        .collect();
    let s = (n / 2).max(2);
    vec![
        (
            "moments s = n".into(),
            Box::new(MomentCost::paper(m.clone())),
        ),
        (
            "moments s < n".into(),
            Box::new(MomentCost::paper(m[..s].to_vec())),
        ),
        (
            "weighted moments".into(),
            Box::new(MomentCost::relative(m.clone())),
        ),
        (
            "scaled moments".into(),
            Box::new(
                MomentCost::paper(m.clone())
                    .with_scale((n - 1) as f64)
                    .unwrap(),
            ),
        ),
        (
            "barrier s = n".into(),
            Box::new(Barrier::new(inside.clone(), 1e-3).unwrap()),
        ),
        (
            "moments + barrier s < n".into(),
            Box::new(Sum::new(vec![
                Box::new(MomentCost::paper(inside[..s].to_vec())),
                Box::new(Barrier::new(inside[..s].to_vec(), 1e-4).unwrap()),
            ])),
        ),
        ("eigenvalues".into(), Box::new(EigenvalueCost::new(l))),
    ]
}

fn finite_difference(model: &NetworkModel, x: &[f64], cost: &dyn SpectralCost) -> Vec<f64> {
    // Fourth-order central differences: the barrier's curvature ε/e⁴ makes the
    // second-order stencil's truncation error visible at the 1e-6 level.
    let h = 1e-5;
    let at = |k: usize, t: f64| {
        let mut p = x.to_vec();
        p[k] += t;
        evaluate(model, &p, cost).value
    };
    (0..x.len())
        .map(|k| (8.0 * (at(k, h) - at(k, -h)) - (at(k, 2.0 * h) - at(k, -2.0 * h))) / (12.0 * h))
        .collect()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|a| a * a).sum::<f64>().sqrt()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn gradients_match_central_differences((model, x, other) in case()) {
        for (name, cost) in costs(&model, &x, &other) {
            let g = evaluate(&model, &x, cost.as_ref()).gradient;
            let fd = finite_difference(&model, &x, cost.as_ref());
            let diff: Vec<f64> = g.iter().zip(&fd).map(|(a, b)| a - b).collect();
            let scale = norm(&g).max(1e-8);
            prop_assert!(
                norm(&diff) / scale <= 1e-6,
                "{name} ({:?}, d = {}): relative error {:.3e}", model.metric, model.dim, norm(&diff) / scale
            );
        }
    }

    #[test]
    fn gradients_are_translation_invariant_and_permutation_equivariant(
        (model, x, other) in case(), shift in prop::collection::vec(-2.0f64..2.0, 3)
    ) {
        let d = model.dim;
        let n = x.len() / d;
        let moved: Vec<f64> = x.iter().enumerate().map(|(k, v)| v + shift[k % d]).collect();
        // A cyclic relabelling of the robots.
        let perm: Vec<usize> = (0..n).map(|i| (i + 1) % n).collect();
        let mut permuted = vec![0.0; x.len()];
        for (i, &p) in perm.iter().enumerate() {
            permuted[i * d..(i + 1) * d].copy_from_slice(&x[p * d..(p + 1) * d]);
        }
        for (name, cost) in costs(&model, &x, &other) {
            let e = evaluate(&model, &x, cost.as_ref());
            let g = &e.gradient;
            let scale = norm(g).max(1e-300);
            // Σ_i u_i = 0: the cost depends on differences only.
            for r in 0..d {
                let total: f64 = (0..n).map(|i| g[i * d + r]).sum();
                prop_assert!(total.abs() <= 1e-10 * scale, "{name}: Σ u = {total:e}");
            }
            let t = evaluate(&model, &moved, cost.as_ref());
            prop_assert!((t.value - e.value).abs() <= 1e-10 * (1.0 + e.value.abs()), "{name}");
            for (a, b) in t.gradient.iter().zip(g) {
                prop_assert!((a - b).abs() <= 1e-9 * scale, "{name}: translated gradient");
            }
            let p = evaluate(&model, &permuted, cost.as_ref());
            for (i, &src) in perm.iter().enumerate() {
                for r in 0..d {
                    let (a, b) = (p.gradient[i * d + r], g[src * d + r]);
                    prop_assert!((a - b).abs() <= 1e-9 * scale, "{name}: permuted gradient");
                }
            }
        }
    }
}

#[test]
fn non_differentiable_points_give_finite_gradients() {
    // ℓ1 ties in a coordinate, and coincident robots under ℓ2.
    for metric in [Metric::L1, Metric::L2] {
        let model = NetworkModel::new(2, 1.0, metric).unwrap();
        let x = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0];
        let other = [0.0, 0.0, 2.0, 0.0, 0.0, 2.0, 2.0, 2.0];
        for (name, cost) in costs(&model, &x, &other) {
            let e = evaluate(&model, &x, cost.as_ref());
            assert!(e.value.is_finite(), "{name}");
            assert!(
                e.gradient.iter().all(|g| g.is_finite()),
                "{name} {metric:?}: {:?}",
                e.gradient
            );
        }
    }
}

#[test]
fn moment_gradient_is_the_papers_lemma() {
    // Lemma 3 with the ℓ1 chain rule, written out with explicit matrix powers.
    let model = NetworkModel::new(2, 1.3, Metric::L1).unwrap();
    let x = [0.1, 0.2, 0.9, 0.4, 0.3, 1.1, 1.4, 0.8, 0.6, 0.05];
    let target = [0.0, 0.3, 0.2, 0.25, 0.2];
    let n = 5;
    let a = model.adjacency(&x);
    let m = spectral_design::spectrum::moments_of_matrix(&a, n);
    let mut u = vec![0.0; 10];
    let mut power = nalgebra::DMatrix::<f64>::identity(n, n);
    for k in 1..=n {
        // [(A ∘ S_r) A^{k-1}]_ii with S_r = sgn(x_ir − x_jr)
        for i in 0..n {
            for r in 0..2 {
                let mut acc = 0.0;
                for j in 0..n {
                    let sgn =
                        (x[i * 2 + r] - x[j * 2 + r]).signum() * if i == j { 0.0 } else { 1.0 };
                    acc += a[(i, j)] * sgn * power[(j, i)];
                }
                u[i * 2 + r] += model.c / n as f64 * (m[k - 1] - target[k - 1]) * acc;
            }
        }
        power = &power * &a;
    }
    let g = evaluate(&model, &x, &MomentCost::paper(target.to_vec())).gradient;
    for (gi, ui) in g.iter().zip(&u) {
        assert!((gi + ui).abs() < 1e-12, "{gi} vs −{ui}");
    }
}

proptest! {
    #[test]
    fn powers_and_eigendecomposition_agree((model, x, other) in case()) {
        use spectral_design::costs::{by_eigendecomposition, by_powers, POWERS_UP_TO};
        let a = model.adjacency(&x);
        for (name, cost) in costs(&model, &x, &other) {
            let Some(s) = cost.moment_order() else { continue };
            if s > POWERS_UP_TO { continue; }
            let (v1, g1) = by_powers(&a, s, cost.as_ref());
            let (v2, g2) = by_eigendecomposition(&a, cost.as_ref());
            prop_assert!((v1 - v2).abs() <= 1e-10 * (1.0 + v1.abs()), "{name}: {v1} vs {v2}");
            prop_assert!((&g1 - &g2).norm() <= 1e-9 * (1.0 + g1.norm()), "{name}");
        }
    }
}
