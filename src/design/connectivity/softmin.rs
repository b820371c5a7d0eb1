//! The comparison: L-BFGS on a smooth soft-min of the nonzero Laplacian eigenvalues.
//!
//! `λ_2` is not differentiable where it is repeated, and it is repeated at the symmetric
//! formations the maximization heads for, so L-BFGS on `λ_2` itself stalls on a kink. Its
//! smooth stand-in is the soft-min
//!
//! `S_t(x) = −(1/t) log Σ_{i≥2} exp(−t λ_i(x)),   λ_2 − (log(n−1))/t ≤ S_t ≤ λ_2,`
//!
//! a spectral function of the Laplacian on `1^⊥` that is smooth however the eigenvalues
//! cross: its gradient in `L` is `Σ_{i≥2} π_i v_i v_iᵀ` with the softmax weights
//! `π_i ∝ exp(−t λ_i)`, which spreads evenly over a repeated eigenvalue's eigenvectors, so
//! it does not depend on which basis of the eigenspace the decomposition returned. `t`
//! grows over rounds (`t = τ/λ_2` with `τ = 10, 10², …, 10⁵`), each round an L-BFGS run on
//! `n − S_t` plus the augmented-Lagrangian term of the constraints, the designer's
//! [`FormationProblem`]; between rounds the multipliers are updated and the point is
//! projected onto the constraints (the designer's Clarabel projection), and the last
//! point is judged by its exact `λ_2`.

use std::cell::{Cell, RefCell};
use std::time::Instant;

use crate::control::costs::SpectralCost;
use crate::design::connectivity::sdp::connectivity;
use crate::design::optimizer::{ConstraintSet, FormationProblem, lbfgs, project};
use crate::model::network::NetworkModel;
use crate::model::target::Constraints;

/// `n − S_t` as a function of the ascending Laplacian eigenvalues, `λ_1 = 0` left out.
///
/// The offset `n` bounds every Laplacian eigenvalue (`0 < a_ij < 1`), so the cost stays
/// positive: the shared L-BFGS driver stops at a cost of `1e-20`, which a cost of `−λ_2`
/// would pass at once.
struct SoftMin {
    t: f64,
    offset: f64,
}

impl SpectralCost for SoftMin {
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64 {
        derivative[0] = 0.0;
        let low = eigenvalues[1];
        // Shifted by the smallest so that no exponential overflows.
        let mut sum = 0.0;
        for (l, g) in eigenvalues[1..].iter().zip(&mut derivative[1..]) {
            *g = (-self.t * (l - low)).exp();
            sum += *g;
        }
        for g in &mut derivative[1..] {
            *g = -*g / sum;
        }
        self.offset - (low - sum.ln() / self.t)
    }
}

/// The rounds' sharpness, `t = τ/λ_2`: the soft-min lies within `λ_2 log(n−1)/τ` of `λ_2`.
const SHARPNESS: [f64; 5] = [1e1, 1e2, 1e3, 1e4, 1e5];

/// L-BFGS iterations per round.
const MAX_ITERS: u64 = 300;

/// What one L-BFGS start reached.
pub(crate) struct LbfgsOutcome {
    /// Final point, projected onto the constraints when the projection succeeded.
    pub(crate) x: Vec<f64>,
    /// Its exact `λ_2`.
    pub(crate) connectivity: f64,
    /// Whether it meets the constraints (with the search's acceptance margin).
    pub(crate) feasible: bool,
    /// Cost evaluations (eigendecompositions).
    pub(crate) evaluations: u64,
    /// Rounds that ended in a failed line search (argmin reports them as `Ok`).
    pub(crate) line_search_failures: usize,
    /// Wall-clock time.
    pub(crate) time_s: f64,
}

/// One L-BFGS start from `x0` in the search's units: `inner` are the tightened
/// constraints the penalty and the final projection use, `accept` judges feasibility.
pub(crate) fn run(
    model: &NetworkModel,
    inner: &Constraints,
    accept: impl Fn(&[f64]) -> bool,
    x0: &[f64],
) -> LbfgsOutcome {
    let clock = Instant::now();
    let d = model.dim;
    let n = x0.len() / d;
    let cs = || ConstraintSet::new(inner, model.metric, d, n);
    let mut x = x0.to_vec();
    let mut multipliers = vec![0.0; cs().count()];
    // The search's unit length is the spacing, so constraint values are of order one.
    // Gathering every robot at one point gains up to n in λ_2 and costs the penalty
    // about μ n²/4 at μ's first value: 10 n makes that 2.5 n³, so the first round cannot
    // collapse the formation (at μ = 10 λ_2 it did, in 1-D, and the zero subgradient of
    // coincident robots then flung them apart).
    let mut mu = 10.0 * n as f64;
    let mut evaluations = 0;
    let mut line_search_failures = 0;
    for tau in SHARPNESS {
        let cost = SoftMin {
            t: tau / connectivity(model, &x).max(f64::MIN_POSITIVE),
            offset: n as f64,
        };
        let used = Cell::new(0);
        let best = RefCell::new((f64::INFINITY, x.clone()));
        let problem = FormationProblem {
            model: *model,
            cost: &cost,
            constraints: cs(),
            multipliers: multipliers.clone(),
            mu,
            evaluations: &used,
            calls: Cell::new(0),
            budget: 4 * MAX_ITERS,
            best: &best,
            cache: RefCell::new(None),
        };
        let (xn, failed) = lbfgs(problem, &x, MAX_ITERS);
        evaluations += used.get();
        line_search_failures += usize::from(failed);
        // A run cut short by its budget still leaves its best point behind.
        x = xn.unwrap_or_else(|| best.borrow().1.clone());
        // First-order multiplier update, then back onto the constraints (as the
        // designer's rounds end), so that every round starts feasible.
        cs().for_each(&x, |j, g, _| {
            multipliers[j] = (multipliers[j] + mu * g).max(0.0);
        });
        if !accept(&x)
            && let Some(p) = project(&cs(), &x)
        {
            x = p;
        }
        mu *= 4.0;
    }
    LbfgsOutcome {
        connectivity: connectivity(model, &x),
        feasible: accept(&x),
        x,
        evaluations,
        line_search_failures,
        time_s: clock.elapsed().as_secs_f64(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The soft-min's derivative against central differences, at a repeated eigenvalue
    /// too.
    #[test]
    fn soft_min_derivative_matches_differences() {
        let cost = SoftMin {
            t: 7.0,
            offset: 4.0,
        };
        for l in [[0.0, 0.5, 0.9, 2.0], [0.0, 1.0, 1.0, 1.5]] {
            let mut g = [0.0; 4];
            let f = cost.value_and_derivative(&l, &mut g);
            assert!(f > 0.0);
            for i in 1..4 {
                let (mut lp, mut lm) = (l, l);
                lp[i] += 1e-6;
                lm[i] -= 1e-6;
                let mut scratch = [0.0; 4];
                let fd = (cost.value_and_derivative(&lp, &mut scratch)
                    - cost.value_and_derivative(&lm, &mut scratch))
                    / 2e-6;
                assert!((fd - g[i]).abs() < 1e-8, "{i}: {fd} vs {}", g[i]);
            }
            // The soft-min is below λ_2 by at most log(n − 1)/t.
            let soft = cost.offset - f;
            assert!(soft <= l[1] && soft >= l[1] - 3f64.ln() / cost.t);
        }
    }
}
