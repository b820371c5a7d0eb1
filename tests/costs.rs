//! Costs and their analytic gradients: finite differences, invariances.

mod common;

use proptest::prelude::*;
use spectral_design::control::costs::{
    Barrier, EigenvalueCost, MomentCost, SpectralCost, Sum, evaluate, hessian,
};
use spectral_design::model::spectrum::{eigenvalues, moments};
use spectral_design::{Metric, NetworkMatrix, NetworkModel};

/// Random positions with every coordinate difference at least 1e-3 (so central
/// differences with h = 1e-5 never straddle an ℓ1 kink).
fn positions(n: usize, d: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(0.0f64..1.5, n * d).prop_filter("coordinates too close", move |x| {
        (0..n).all(|i| {
            ((i + 1)..n).all(|j| (0..d).all(|r| (x[i * d + r] - x[j * d + r]).abs() > 1e-3))
        })
    })
}

/// A model (either metric, either spectral matrix, with or without a communication
/// range) and two formations.
fn case() -> impl Strategy<Value = (NetworkModel, Vec<f64>, Vec<f64>)> {
    (
        3usize..=9,
        1usize..=3,
        prop::bool::ANY,
        0.5f64..2.0,
        prop::bool::ANY,
        prop::option::of(0.6f64..3.0),
    )
        .prop_flat_map(|(n, d, l1, c, laplacian, range)| {
            let metric = if l1 { Metric::L1 } else { Metric::L2 };
            let matrix = if laplacian {
                NetworkMatrix::Laplacian
            } else {
                NetworkMatrix::Adjacency
            };
            let model = NetworkModel::new(d, c, metric)
                .unwrap()
                .with_matrix(matrix)
                .with_range(range)
                .unwrap();
            (Just(model), positions(n, d), positions(n, d))
        })
        .prop_filter("a pair near the cutoff", |(m, x, o)| {
            clear_of_cutoff(m, x) && clear_of_cutoff(m, o)
        })
}

/// Whether no pair lies in the last 20% of the range, where the weight is below 0.7% of
/// its uncut value and its relative curvature `~1/(R − d)²` makes finite differences and
/// relative comparisons measure rounding rather than the gradient.
fn clear_of_cutoff(model: &NetworkModel, x: &[f64]) -> bool {
    let Some(r) = model.range else {
        return true;
    };
    let d = model.dim;
    let n = x.len() / d;
    (0..n).all(|i| {
        ((i + 1)..n).all(|j| {
            let dist = model
                .metric
                .distance(&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
            !(0.8 * r..r).contains(&dist)
        })
    })
}

/// Both spectral matrices of one model.
fn both_matrices(model: NetworkModel) -> [NetworkModel; 2] {
    [NetworkMatrix::Adjacency, NetworkMatrix::Laplacian].map(|m| model.with_matrix(m))
}

/// Every cost of the crate, built against the spectrum of a second formation. The
/// barrier's targets lie 30% below the moments of `x` itself: the barrier is only ever
/// used inside its set F, and right at its wall (curvature ε/e⁴) finite differences
/// themselves stop being accurate.
fn costs(model: &NetworkModel, x: &[f64], other: &[f64]) -> Vec<(String, Box<dyn SpectralCost>)> {
    let l = eigenvalues(&model.spectral_matrix(other));
    let n = l.len();
    let m = moments(&l, n);
    // Within a communication range a moment can be 0 (no closed walk of that length
    // inside the range): its barrier target then sits a little below 0.
    let inside: Vec<f64> = moments(&eigenvalues(&model.spectral_matrix(x)), n)
        .iter()
        .map(|&v| if v > 1e-9 { 0.7 * v } else { v - 1e-3 })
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
            Box::new(MomentCost::relative_for(model.matrix, m.clone())),
        ),
        (
            "scaled moments".into(),
            Box::new(
                MomentCost::paper(m.clone())
                    .with_scale(model.matrix.spectral_bound(n))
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

fn finite_difference(model: &NetworkModel, x: &[f64], cost: &dyn SpectralCost, h: f64) -> Vec<f64> {
    // Fourth-order central differences: the barrier's curvature ε/e⁴ makes the
    // second-order stencil's truncation error visible at the 1e-6 level.
    let at = |k: usize, t: f64| {
        let mut p = x.to_vec();
        p[k] += t;
        evaluate(model, &p, cost).value
    };
    (0..x.len())
        .map(|k| (8.0 * (at(k, h) - at(k, -h)) - (at(k, 2.0 * h) - at(k, -2.0 * h))) / (12.0 * h))
        .collect()
}

/// The smallest distance between two eigenvalues of `M(x)`.
fn eigenvalue_gap(model: &NetworkModel, x: &[f64]) -> f64 {
    let l = eigenvalues(&model.spectral_matrix(x));
    l.windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min)
}

/// The step for central differences of `cost` at `x`, or `None` where no step resolves it.
///
/// Moment costs are polynomials in the weights and take h = 1e-5. The sorted-eigenvalue
/// cost is smooth only between eigenvalue crossings: near an avoided crossing with gap g
/// its derivatives grow like 1/g^k, so the stencil must stay well inside the gap
/// (h = g/100). Below g = 1e-5 that step would drown in rounding (ε·|F|/h), so such
/// points are left to the invariance tests.
fn step_for(name: &str, model: &NetworkModel, x: &[f64]) -> Option<f64> {
    // Within a range, a weight near the cutoff behaves like (1 − d/R)⁴, and a moment of
    // order k like its k-th power: curved on the scale (R − d)/4k, so the step must be
    // well below that for a central difference to be accurate (a pair 0.013 inside
    // R = 0.6 missed by 3e-5 with h = 1e-5). Pairs so close to the cutoff that no step
    // above rounding resolves them are not tested here.
    let edge = match model.range {
        Some(r) => {
            let d = model.dim;
            let n = x.len() / d;
            let mut gap = f64::INFINITY;
            for i in 0..n {
                for j in (i + 1)..n {
                    let dist = model
                        .metric
                        .distance(&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
                    if dist < r {
                        gap = gap.min(r - dist);
                    }
                }
            }
            gap / (4000.0 * n as f64)
        }
        None => f64::INFINITY,
    };
    if edge < 1e-9 {
        return None;
    }
    if name != "eigenvalues" {
        return Some(1e-5f64.min(edge));
    }
    let gap = eigenvalue_gap(model, x);
    (gap >= 1e-5).then(|| (gap / 100.0).min(1e-5).min(edge))
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|a| a * a).sum::<f64>().sqrt()
}

fn gradients_match(model: &NetworkModel, x: &[f64], other: &[f64]) -> Result<(), TestCaseError> {
    for (name, cost) in costs(model, x, other) {
        let Some(h) = step_for(&name, model, x) else {
            continue;
        };
        let g = evaluate(model, x, cost.as_ref()).gradient;
        let fd = finite_difference(model, x, cost.as_ref(), h);
        let diff: Vec<f64> = g.iter().zip(&fd).map(|(a, b)| a - b).collect();
        let scale = norm(&g).max(1e-8);
        prop_assert!(
            norm(&diff) / scale <= 1e-6,
            "{name} ({:?}, d = {}): relative error {:.3e} (h = {h:e})",
            model.metric,
            model.dim,
            norm(&diff) / scale
        );
    }
    Ok(())
}

/// Found by CI (2026-12-13): two eigenvalues 1.5e-5 apart. With h = 1e-5 the stencil
/// straddled the avoided crossing and missed by 1.1e-6; the analytic gradient was right
/// (h = 1e-6 agrees to 1e-9).
#[test]
fn eigenvalue_gradient_near_an_avoided_crossing() {
    let model = NetworkModel::new(1, 0.8837355480584289, Metric::L2).unwrap();
    let x = [
        0.9079842026814235,
        1.0052876352638387,
        0.67265436895745,
        1.4605549429504863,
        0.17280224170829903,
        0.9593943189686615,
        0.31511498093933815,
        0.2243270059457369,
        0.1246842422068889,
    ];
    let other = [
        0.0,
        0.9484568151963886,
        0.009874348471742938,
        1.3966412498300596,
        0.6831082986393722,
        0.6027148442172398,
        0.4673039417829269,
        0.6044029743102067,
        1.1353320515689265,
    ];
    let gap = eigenvalue_gap(&model, &x);
    assert!((1e-5..2e-5).contains(&gap), "gap {gap:e}");
    gradients_match(&model, &x, &other).unwrap();
}

proptest! {
    #![proptest_config(common::property_cases(200))]

    #[test]
    fn gradients_match_central_differences((model, x, other) in case()) {
        gradients_match(&model, &x, &other)?;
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
            // The translation changes A by rounding only: each distance by at most
            // 4ε(|x_i| + |x_j| + 2|shift|) per coordinate, each weight by c times that,
            // so ‖ΔA‖₂ ≤ n·max|Δa_ij|, plus the eigensolver's backward error (nε‖A‖,
            // ‖A‖ ≤ n). By Weyl every eigenvalue moves by at most that η, and F by at most
            // η·Σ|∂F/∂λ_i| to first order. With s = n the high moments make that far more
            // than 10⁻¹⁰·F: 9 robots, m_9 = 2·10⁵ against F = 12, moved F by 1.8·10⁻¹⁰ of
            // itself (found at PROPTEST_CASES=5000).
            let reach = x.iter().chain(&moved).fold(0.0f64, |m, v| m.max(v.abs()));
            let nf = n as f64;
            let eta = 4.0 * f64::EPSILON * nf * (model.c * d as f64 * 4.0 * reach + nf);
            let lam = eigenvalues(&model.spectral_matrix(&x));
            let mut dl = vec![0.0; n];
            cost.value_and_derivative(&lam, &mut dl);
            let sensitivity: f64 = dl.iter().map(|v| v.abs()).sum();
            let tolerance = 1e-10 * (1.0 + e.value.abs()) + eta * sensitivity;
            prop_assert!(
                (t.value - e.value).abs() <= tolerance,
                "{name}: translated value {} against {} (tolerance {tolerance:e})",
                t.value,
                e.value
            );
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
        for model in both_matrices(NetworkModel::new(2, 1.0, metric).unwrap()) {
            non_differentiable_point(&model, metric);
        }
    }
}

fn non_differentiable_point(model: &NetworkModel, metric: Metric) {
    {
        let x = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0];
        let other = [0.0, 0.0, 2.0, 0.0, 0.0, 2.0, 2.0, 2.0];
        for (name, cost) in costs(model, &x, &other) {
            let e = evaluate(model, &x, cost.as_ref());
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
    let m = spectral_design::model::spectrum::moments_of_matrix(&a, n);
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

/// How far apart the powers and eigen routes may honestly be for a moment cost.
///
/// A backward-stable eigensolver gets each eigenvalue to about u·ρ (ρ the spectral
/// radius, u the unit roundoff), so the eigen route's moments carry errors up to
/// δm_k ≈ k·u·ρ^k. Near the target the residuals m_k − m*_k are small differences of
/// large numbers, so these errors pass undamped into ∂F/∂m_k and are multiplied by
/// (k/n)‖A^{k−1}‖ in the gradient. The bound propagates δm_k (with a factor n for the
/// solver's constant) through the cost itself. It returns the propagated errors of the
/// value and of ∂F/∂A; the test adds the relative 1e-10 and 1e-9 it always allowed.
fn routes_tolerance(a: &nalgebra::DMatrix<f64>, s: usize, cost: &dyn SpectralCost) -> (f64, f64) {
    use spectral_design::model::spectrum::moments_of_matrix;
    let n = a.nrows();
    let u = f64::EPSILON / 2.0;
    let rho = eigenvalues(a).iter().fold(0.0f64, |r, l| r.max(l.abs()));
    let m = moments_of_matrix(a, s);
    let mut dm = vec![0.0; s];
    cost.value_and_moment_derivative(&m, &mut dm);
    // ‖A^{k−1}‖_F for k = 1..s.
    let mut power_norms = Vec::with_capacity(s);
    let mut power = nalgebra::DMatrix::<f64>::identity(n, n);
    for _ in 0..s {
        power_norms.push(power.norm());
        power = &power * a;
    }
    let gradient_scale = |d: &[f64]| -> f64 {
        d.iter()
            .enumerate()
            .map(|(j, v)| v.abs() * (j + 1) as f64 / n as f64 * power_norms[j])
            .sum()
    };
    let (mut value_error, mut gradient_error) = (0.0, 0.0);
    for k in 1..=s {
        let delta = n as f64 * k as f64 * u * rho.powi(k as i32);
        value_error += dm[k - 1].abs() * delta;
        let worst = [-1.0, 1.0].map(|sign| {
            let mut moved = m.clone();
            moved[k - 1] += sign * delta;
            let mut dm_moved = vec![0.0; s];
            cost.value_and_moment_derivative(&moved, &mut dm_moved);
            let change: Vec<f64> = dm_moved.iter().zip(&dm).map(|(p, q)| p - q).collect();
            gradient_scale(&change)
        });
        gradient_error += worst[0].max(worst[1]);
    }
    (value_error, gradient_error)
}

fn routes_agree(model: &NetworkModel, x: &[f64], other: &[f64]) -> Result<(), TestCaseError> {
    use spectral_design::control::costs::{POWERS_UP_TO, by_eigendecomposition, by_powers};
    let a = model.spectral_matrix(x);
    for (name, cost) in costs(model, x, other) {
        let Some(s) = cost.moment_order() else {
            continue;
        };
        if s > POWERS_UP_TO {
            continue;
        }
        let (v1, g1) = by_powers(&a, s, cost.as_ref());
        let (v2, g2) = by_eigendecomposition(&a, cost.as_ref());
        let (value_error, gradient_error) = routes_tolerance(&a, s, cost.as_ref());
        let value_bound = 1e-10 * (1.0 + v1.abs()) + value_error;
        let gradient_bound = 1e-9 * (1.0 + g1.norm()) + gradient_error;
        prop_assert!(
            (v1 - v2).abs() <= value_bound,
            "{name}: {v1} vs {v2}, bound {value_bound:e}"
        );
        let gap = (&g1 - &g2).norm();
        prop_assert!(
            gap <= gradient_bound,
            "{name}: ‖Δ∂F/∂A‖ = {gap:e}, bound {gradient_bound:e}"
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(common::property_cases(256))]

    #[test]
    fn powers_and_eigendecomposition_agree((model, x, other) in case()) {
        routes_agree(&model, &x, &other)?;
    }
}

/// Found by CI (2026-12-13): seven robots on a line, moments up to s = n = 7, with
/// λ_max = 4.34 so that ‖A⁶‖ ≈ 7·10³. The eigen route's gradient was 1.1e-8 off (checked
/// in 50-digit arithmetic; the powers route was 8e-11 off), above the plain 9e-9 bound.
#[test]
fn routes_agree_when_high_powers_amplify_eigenvalue_error() {
    let model = NetworkModel::new(1, 0.5313771569078041, Metric::L1).unwrap();
    let x = [
        1.3585527668849937,
        0.874851924310064,
        0.08688905783988014,
        1.4829094305329955,
        1.4125018464527423,
        0.05242619871126422,
        1.3609172651442378,
    ];
    let other = [
        0.1674019118781294,
        0.11325632051589701,
        1.2526305526648933,
        1.1510928021432927,
        0.8644564449482846,
        1.3784936209022924,
        0.18456368455941383,
    ];
    routes_agree(&model, &x, &other).unwrap();
}

/// The analytic Hessian of every moment cost (of order up to 8, where it exists) against
/// fourth-order central differences of the analytic gradient, relative to the Hessian's
/// norm; the eigenvalue cost has none.
fn hessians_match(model: &NetworkModel, x: &[f64], other: &[f64]) -> Result<(), TestCaseError> {
    let nd = x.len();
    for (name, cost) in costs(model, x, other) {
        let Some(h) = hessian(model, x, cost.as_ref()) else {
            // The closed form is the adjacency matrix's (costs::hessian).
            prop_assert!(
                name == "eigenvalues"
                    || cost.moment_order().is_some_and(|s| s > 8)
                    || model.matrix == NetworkMatrix::Laplacian
                    || model.range.is_some(),
                "{name}: no Hessian"
            );
            continue;
        };
        let step = 1e-5;
        let mut worst: f64 = 0.0;
        for j in 0..nd {
            let at = |t: f64| {
                let mut y = x.to_vec();
                y[j] += t;
                evaluate(model, &y, cost.as_ref()).gradient
            };
            let (p1, m1, p2, m2) = (at(step), at(-step), at(2.0 * step), at(-2.0 * step));
            for i in 0..nd {
                let fd = (8.0 * (p1[i] - m1[i]) - (p2[i] - m2[i])) / (12.0 * step);
                worst = worst.max((h[(i, j)] - fd).abs());
            }
        }
        let scale = h.norm().max(1e-8);
        prop_assert!(
            worst / scale <= 1e-6,
            "{name} ({:?}, d = {}): relative error {:.3e}",
            model.metric,
            model.dim,
            worst / scale
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(common::property_cases(128))]

    #[test]
    fn hessians_match_central_differences((model, x, other) in case()) {
        hessians_match(&model, &x, &other)?;
    }
}

#[test]
fn the_gauss_newton_matrix_is_the_hessian_where_the_eigenvalue_cost_vanishes() {
    // At a formation with exactly the target spectrum f' = 0, so the left-out term
    // Σ (f'_i − f'_j)/(λ_i − λ_j)(…)² and the weights' curvature term both vanish and
    // the Gauss–Newton matrix must equal the Hessian, here by central differences of
    // the analytic gradient. Away from it the two differ by the residual-weighted terms.
    use spectral_design::control::costs::gauss_newton_hessian;
    for d in 1..=3 {
        for (metric, matrix) in [Metric::L1, Metric::L2].into_iter().flat_map(|metric| {
            [NetworkMatrix::Adjacency, NetworkMatrix::Laplacian].map(|m| (metric, m))
        }) {
            let model = NetworkModel::new(d, 0.8, metric)
                .unwrap()
                .with_matrix(matrix);
            // Every eigenvalue gap of A and L at this formation is at least 0.02 for every
            // d and metric: near a crossing of gap g the gradient's third derivative grows
            // like 1/g², and central differences with this step would miss by h²/g².
            let x: Vec<f64> = (0..6 * d)
                .map(|k| ((k * 37 + 11) % 17) as f64 / 7.0 + 0.11 * k as f64)
                .collect();
            let l = spectral_design::model::spectrum::eigenvalues(&model.spectral_matrix(&x));
            let gap = l
                .windows(2)
                .map(|w| w[1] - w[0])
                .fold(f64::INFINITY, f64::min);
            assert!(gap > 0.02, "d = {d}, {metric:?}, {matrix:?}: gap {gap}");
            let cost = EigenvalueCost::new(l);
            let h = gauss_newton_hessian(&model, &x, &cost).unwrap();
            let step = 1e-6;
            for j in 0..x.len() {
                let (mut p, mut m) = (x.clone(), x.clone());
                p[j] += step;
                m[j] -= step;
                let (gp, gm) = (
                    evaluate(&model, &p, &cost).gradient,
                    evaluate(&model, &m, &cost).gradient,
                );
                for i in 0..x.len() {
                    let fd = (gp[i] - gm[i]) / (2.0 * step);
                    assert!(
                        (h[(i, j)] - fd).abs() <= 1e-6 * (1.0 + fd.abs()),
                        "d = {d}, {metric:?}, {matrix:?}: H[{i}, {j}] = {} against {fd}",
                        h[(i, j)]
                    );
                }
            }
            // Off the target the residual-weighted curvature is left out; the matrix
            // stays symmetric.
            let shifted: Vec<f64> = x
                .iter()
                .enumerate()
                .map(|(k, v)| v + 0.05 * (k % 3) as f64)
                .collect();
            let h2 = gauss_newton_hessian(&model, &shifted, &cost).unwrap();
            assert!((&h2 - h2.transpose()).amax() < 1e-10);
        }
    }
}

/// `evaluate` keeps its matrices per thread between calls: a run of evaluations at
/// changing sizes and positions (through faer at 40 robots, LAPACK at 650 on two or more
/// threads, twice in a row at each size, so that the second reuses the first's buffers,
/// and with the moment cost's powers in between) gives, bit for bit, what a fresh
/// computation of each gives.
#[test]
fn evaluations_that_reuse_their_buffers_carry_nothing_over() {
    use spectral_design::control::costs::by_eigendecomposition;
    let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
    // At the paper's density: the default random start.
    let crowd = |n: usize, seed: u64| -> Vec<f64> {
        spectral_design::control::flow::random_start(n, 2, seed)
            .coords()
            .to_vec()
    };
    for (n, seed) in [(650, 1), (650, 3), (40, 2), (40, 4), (650, 5), (40, 6)] {
        let x = crowd(n, seed);
        let target = eigenvalues(&model.adjacency(&crowd(n, seed + 10)));
        let powers = MomentCost::paper(moments(&target, 4));
        let _ = evaluate(&model, &crowd(n, seed + 20), &powers);
        let cost = EigenvalueCost::new(target);
        let got = evaluate(&model, &x, &cost);
        let a = model.spectral_matrix(&x);
        let (value, g) = by_eigendecomposition(&a, &cost);
        assert_eq!(got.value, value, "{n} robots, seed {seed}");
        assert_eq!(
            got.gradient,
            model.pull_back(&x, &a, &g),
            "{n} robots, seed {seed}"
        );
    }
}

/// From 64 robots the moment Hessian's products run side by side on rayon's threads, and
/// from 128 each product and pass over the pairs is split among them too: the Hessian and
/// the gradient are the same bits on one, two and three threads, and the Hessian is the
/// derivative of the gradient (a column against central differences) and symmetric, at
/// 70 robots in the plane and 150 in space.
#[test]
fn the_parallel_moment_hessian_is_the_same_on_any_thread_count() {
    use rand::{Rng, SeedableRng};
    use spectral_design::control::costs::{MomentCost, evaluate, hessian};
    // 70 robots: the products side by side; 150 in space: each product, the adjacency
    // matrix and the chain rule on the pool's threads as well (from 128).
    for (n, d, side) in [(70, 2, 2.6), (150, 3, 2.5)] {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let x: Vec<f64> = (0..d * n).map(|_| side * rng.random::<f64>()).collect();
        let model = NetworkModel::new(d, 1.0, Metric::L2).unwrap();
        let target = moments(&eigenvalues(&model.spectral_matrix(&x)), 4)
            .iter()
            .map(|m| 1.1 * m)
            .collect();
        let cost = MomentCost::paper(target);
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    (
                        hessian(&model, &x, &cost).unwrap(),
                        evaluate(&model, &x, &cost),
                    )
                })
        };
        let (one, gradient) = on(1);
        for threads in [2, 3] {
            let (other, other_gradient) = on(threads);
            assert!(
                one.iter()
                    .zip(other.iter())
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "n = {n}: the Hessian on {threads} threads is not the one on 1"
            );
            assert!(
                gradient
                    .gradient
                    .iter()
                    .zip(&other_gradient.gradient)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "n = {n}: the gradient on {threads} threads is not the one on 1"
            );
        }
        let step = 1e-6;
        let (mut p, mut m) = (x.clone(), x.clone());
        p[3] += step;
        m[3] -= step;
        let (gp, gm) = (
            evaluate(&model, &p, &cost).gradient,
            evaluate(&model, &m, &cost).gradient,
        );
        let scale = one.column(3).amax();
        for i in 0..d * n {
            let fd = (gp[i] - gm[i]) / (2.0 * step);
            assert!(
                (one[(i, 3)] - fd).abs() <= 1e-6 * scale,
                "n = {n}, entry ({i}, 3): {} against {fd}",
                one[(i, 3)]
            );
        }
        // The closed form is symmetric: its middle term is summed once per pair of
        // directions and mirrored.
        assert!(
            (&one - one.transpose()).amax() <= 1e-12 * one.amax(),
            "n = {n}: not symmetric"
        );
    }
}
