//! The necessary conditions for a Laplacian spectrum `0 = μ_1 ≤ μ_2 ≤ … ≤ μ_n` of
//! `L = D − A` with weights `0 < a_ij < 1`: the counterparts of the adjacency conditions,
//! derived in docs/realizability.md ("The Laplacian").

use super::{
    Condition, NUMERICAL, Num, Support, TargetSpectrum, closest_to_failing, moment_text,
    sign_margin,
};
use crate::model::target::{Spec, Target};

/// `tr(L_K^k)/n` for the complete graph's Laplacian `L_K = nI − 11ᵀ` (unit weights): its
/// spectrum is `{0, n (n − 1 times)}`, so the moment is `(n − 1) n^{k−1}`.
pub(super) fn complete_graph_moment(n: usize, k: usize) -> f64 {
    (n - 1) as f64 * (n as f64).powi(k as i32 - 1)
}

/// Conditions on a full Laplacian spectrum `l` (ascending), `tolerance[i]` the uncertainty
/// of `l[i]`.
pub(super) fn spectrum_conditions(
    l: &[f64],
    tolerance: &[f64],
    n: usize,
    model: &crate::NetworkModel,
    checks: &mut Vec<Condition>,
) {
    let rho = l.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let num = NUMERICAL * (1.0 + rho);
    let nf = n as f64;
    checks.push(Condition::new(
        "zero eigenvalue",
        -l[0].abs(),
        tolerance[0] + num,
        format!(
            "every row of L sums to zero, so L1 = 0 and μ_1 = 0: μ_1 = {:.3e}",
            l[0]
        ),
    ));
    let candidates: Vec<(usize, f64, f64)> =
        (0..n).map(|i| (i, l[i], tolerance[i] + num)).collect();
    let (at, margin, slack) = closest_to_failing(&candidates);
    checks.push(Condition::new(
        "positive semidefinite",
        margin,
        slack,
        format!(
            "xᵀLx = Σ_(i<j) a_ij (x_i − x_j)² ≥ 0, so every μ_i ≥ 0 (μ_{} = {:.6})",
            at + 1,
            Num(l[at])
        ),
    ));
    // Within a range the network may be disconnected: μ_2 = 0 is then possible, and
    // μ_2 ≥ 0 is the semidefiniteness above.
    if model.range.is_none() {
        checks.push(Condition::new(
            "connected: μ_2 > 0",
            l[1] - num,
            tolerance[1],
            format!(
                "every a_ij > 0 links every pair, so the zero eigenvalue is simple: μ_2 = {:.6} \
             must be positive",
                Num(l[1])
            ),
        ));
    }
    checks.push(Condition::new(
        "entries below 1: μ_max",
        nf - l[n - 1] - num,
        tolerance[n - 1],
        format!(
            "0 < a_ij < 1 gives L ⪯ nI − 11ᵀ, so μ_max = {:.6} < n = {n}",
            Num(l[n - 1])
        ),
    ));
    let trace: f64 = l.iter().sum();
    checks.push(Condition::new(
        "entries below 1: trace",
        nf * (nf - 1.0) - trace - nf * num,
        tolerance.iter().sum::<f64>(),
        format!(
            "Σμ_i = tr L = 2Σ_(i<j) a_ij = {:.6} < n(n − 1) = {}",
            Num(trace),
            n * (n - 1)
        ),
    ));
}

/// Conditions on the moments `m_k = tr(L^k)/n`: positivity, the trace bound
/// `m_1 < n − 1`, and for a truncated-moment target the Hankel conditions of the measure
/// `(1/n) Σ_(i≥2) δ_(μ_i)` on the support the constraints allow.
pub(super) fn moment_conditions(target: &Target, ts: &TargetSpectrum, checks: &mut Vec<Condition>) {
    let n = target.n;
    let m = &ts.moments;
    let tol = &ts.moments_tolerance;
    if let Some(m1) = m.first() {
        checks.push(Condition::new(
            "entries below 1: m_1",
            (n - 1) as f64 - m1,
            tol[0],
            format!(
                "m_1 = (2/n)Σ_(i<j) a_ij = {:.6} < n − 1 = {}",
                Num(*m1),
                n - 1
            ),
        ));
    }
    // L ⪰ 0 and L ≠ 0 (every weight is positive): every moment is positive. Within a
    // range every weight may be 0: L ⪰ 0 alone gives m_k ≥ 0.
    let ranged = target.model.range.is_some();
    let signs: Vec<(f64, f64, Option<f64>)> = (1..=m.len()).map(|k| sign_margin(ts, k)).collect();
    let candidates: Vec<(usize, f64, f64)> = signs
        .iter()
        .enumerate()
        .map(|(k, &(margin, t, scaled))| {
            let weak = if ranged && scaled.is_none() {
                NUMERICAL * (1.0 + m[k].abs())
            } else {
                0.0
            };
            (k, margin, t + weak)
        })
        .collect();
    if !candidates.is_empty() {
        let (at, margin, slack) = closest_to_failing(&candidates);
        let (name, why) = if ranged {
            ("moments nonnegative", "L ⪰ 0, so every m_k ≥ 0")
        } else {
            ("moments positive", "L ⪰ 0 and L ≠ 0, so every m_k > 0")
        };
        checks.push(Condition::new(
            name,
            margin,
            slack,
            format!(
                "{why} (smallest {})",
                moment_text(at + 1, m[at], signs[at].2)
            ),
        ));
    }
    if matches!(target.spec, Spec::Moments(_)) {
        super::measure_conditions(m, tol, &support(target), checks);
    }
}

/// Where the nonzero Laplacian eigenvalues lie: in `[n e^{−cD}, n e^{−cr}]` with a
/// workspace of diameter `D` and spacing `r` (the Loewner bounds of the constraint
/// conditions), else in `(0, n)`. The measure `(1/n) Σ_(i≥2) δ_(μ_i)` has mass
/// `(n − 1)/n` and, since `μ_1 = 0`, the same moments `m_k` (`k ≥ 1`) as the spectrum.
fn support(target: &Target) -> Support {
    let n = target.n as f64;
    let spacing = target.constraints.spacing;
    let (hi, hi_name, hi_what) = if spacing > 0.0 {
        let hi = n * target.model.weight_at(spacing);
        (
            hi,
            "localizing matrix for μ ≤ n·e^(−cr)".to_string(),
            format!("matrix [{hi:.6} m_(i+j) − m_(i+j+1)]"),
        )
    } else {
        (
            n,
            "localizing matrix for μ < n".to_string(),
            "matrix [n m_(i+j) − m_(i+j+1)]".to_string(),
        )
    };
    let (lo, lo_name, lo_what) = match &target.constraints.workspace {
        Some(w) if target.model.weight_at(w.diameter(target.model.metric)) > 0.0 => {
            let lo = n * target.model.weight_at(w.diameter(target.model.metric));
            (
                lo,
                "localizing matrix for μ_(i≥2) ≥ n·e^(−cD)".to_string(),
                format!("matrix [m_(i+j+1) − {lo:.6} m_(i+j)]"),
            )
        }
        _ => (
            0.0,
            "localizing matrix for μ_(i≥2) > 0".to_string(),
            "matrix [m_(i+j+1)]".to_string(),
        ),
    };
    Support {
        mass: (n - 1.0) / n,
        lo,
        hi,
        lo_name,
        hi_name,
        lo_what,
        hi_what,
    }
}
