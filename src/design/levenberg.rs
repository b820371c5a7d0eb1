//! Levenberg–Marquardt on the sorted eigenvalue residuals: the designer's method for large
//! formations without constraints (docs/optimizer.md, "Large formations").
//!
//! The residuals are `r_k(x) = λ_k(x) − λ*_k`, both spectra ascending: `n` equations in
//! `nd` unknowns, so the system is underdetermined and every step is the minimum-norm
//! one, `δ = Jᵀ (JJᵀ + μI)⁻¹ r`. Only `n × n` matrices are ever formed or factored.
//!
//! **The Jacobian from the eigenvectors** ([`NetworkModel::eigenvalue_jacobian`]):
//! `J[k, (p, r)] = ∂λ_k/∂x_pr = −2c V[p, k] (B_r V)[p, k]`, with `B_r[p, q] = a_pq D_pq,r`
//! and `D_pq = ∂‖x_p − x_q‖/∂x_p`, that is `J = −2c [N_1ᵀ … N_dᵀ]` (columns interleaved)
//! with `N_r = V ∘ (B_r V)`. Then
//! `JJᵀ = 4c² Σ_r N_rᵀ N_r` and `Jᵀy = −2c (N_r y)_r`: `d` products `B_r V`, `d` Gram
//! matrices and one Cholesky factorization per accepted step, `O(d n³)` like the
//! eigendecomposition itself.
//!
//! **Why not L-BFGS.** At n = 200 the L-BFGS search of the small-formation designer ends
//! at a max eigenvalue error of 3e-2 after 35 s; the residuals are nearly a square system
//! whose Gauss–Newton steps converge quadratically once the sorted eigenvalues stop
//! trading places, which a quasi-Newton method on `½‖r‖²` cannot exploit.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use nalgebra::DMatrix;

use crate::model::network::NetworkModel;
use crate::model::spectrum::{EigenWorkspace, Parallelism, Spectrum};

/// A pair of eigenvalues is close when its gap, current or target, is less than this
/// many times the largest residual ([`EigenvalueResiduals::close_pairs`]).
const CLOSE_RATIO: f64 = 1e4;

/// Pairs `(i, j)` up to this far apart in the ordering are candidates.
const PAIR_REACH: usize = 8;

/// Steps after which a run that has not halved its error gives up.
const STALL_STEPS: usize = 30;

/// How a Levenberg–Marquardt run ended.
#[derive(Debug, Clone)]
pub(crate) struct Outcome {
    /// The last accepted point, the one with the smallest residual norm (stacked
    /// positions).
    pub x: Vec<f64>,
    /// Its max eigenvalue error `max_k |λ_k − λ*_k|`.
    pub error: f64,
    /// Eigendecompositions made.
    pub evaluations: u64,
}

/// The residual problem: a network model and the target spectrum, ascending.
pub(crate) struct EigenvalueResiduals<'a> {
    pub model: NetworkModel,
    pub target: &'a [f64],
}

/// One evaluated point: residuals, eigenvectors, spectral matrix (`A` or `L`).
struct Point {
    x: Vec<f64>,
    r: Vec<f64>,
    spectrum: Spectrum,
    a: DMatrix<f64>,
}

impl Point {
    fn error(&self) -> f64 {
        crate::model::spectrum::worst(self.r.iter().map(|v| v.abs()))
    }

    fn squared_norm(&self) -> f64 {
        self.r.iter().map(|v| v * v).sum()
    }
}

impl EigenvalueResiduals<'_> {
    fn evaluate(&self, x: Vec<f64>, ws: &mut EigenWorkspace) -> Option<Point> {
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        let a = self.model.spectral_matrix(&x);
        let spectrum = ws.decompose(&a);
        let r: Vec<f64> = spectrum
            .values
            .iter()
            .zip(self.target)
            .map(|(l, t)| l - t)
            .collect();
        r.iter()
            .all(|v| v.is_finite())
            .then_some(Point { x, r, spectrum, a })
    }

    /// Pairs `(i, j)`, at most [`PAIR_REACH`] apart in the ordering, whose gap is small
    /// compared with the largest residual ([`CLOSE_RATIO`]). Their rows get the block
    /// treatment of [`Self::blocks`]. The closest are taken, up to `n/2` pairs, so that
    /// the system stays underdetermined; none in one dimension, where `n` equations
    /// already meet `n − 1` unknowns.
    fn close_pairs(&self, p: &Point) -> Vec<(usize, usize)> {
        let n = self.target.len();
        if self.model.dim == 1 {
            return Vec::new();
        }
        let l = p.spectrum.values.as_slice();
        // The step moves every eigenvalue at once, by up to about the largest residual,
        // and its components that rotate a pair's eigenvectors change the pair's gap at
        // second order, by (move)²/gap: the pairs at risk are those whose gap is small
        // compared with the largest residual, not just with their own.
        let travel = p.error();
        let ratio = |i: usize, j: usize| {
            let gap = (l[j] - l[i]).min(self.target[j] - self.target[i]);
            gap.max(0.0) / travel
        };
        // Every pair up to PAIR_REACH apart, not chained into clusters: a chain of
        // moderately close eigenvalues in the bulk of the spectrum can run to dozens,
        // and its pairs would use up the budget that the few nearly equal ones need.
        let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
        for i in 0..n - 1 {
            for j in (i + 1)..n.min(i + 1 + PAIR_REACH) {
                let q = ratio(i, j);
                if q < CLOSE_RATIO {
                    candidates.push((q, i, j));
                }
            }
        }
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        candidates.truncate(n / 2);
        candidates.into_iter().map(|(_, i, j)| (i, j)).collect()
    }

    /// The Jacobian in blocks, one per coordinate `r`: `E_r = [N_r | O_r]` with `N_r` the
    /// eigenvalue rows and, for each close pair `(i, j)`, the column of the off-diagonal
    /// entry `v_iᵀ M v_j` (zero at the current point), so that `J = −2c [E_1ᵀ … E_dᵀ]`
    /// still ([`NetworkModel::bilinear_jacobian`]; for `A`,
    /// `O_r[:, (i, j)] = ½ (v_i ∘ B_r v_j + v_j ∘ B_r v_i)`).
    fn blocks(
        &self,
        p: &Point,
        pairs: &[(usize, usize)],
        parallelism: Parallelism,
    ) -> Vec<Mat<f64>> {
        self.model
            .bilinear_jacobian(&p.x, &p.a, &p.spectrum.vectors, pairs, parallelism)
            .into_iter()
            .map(|e| Mat::from_fn(e.nrows(), e.ncols(), |q, col| e[(q, col)]))
            .collect()
    }

    /// Levenberg–Marquardt from `x0` until the max eigenvalue error is at most `tolerance`,
    /// the damping says no step can help, or `max_steps` steps were tried.
    ///
    /// Every trial point goes through `feasible` before it is evaluated: the identity
    /// without constraints, the projection onto them with ([`crate::design::optimizer`]'s
    /// constrained starts); `None` rejects the step as a worse point would be. A projected
    /// step is judged by the reduction it actually achieves, against the one predicted for
    /// the step before its projection.
    pub fn solve(
        &self,
        x0: Vec<f64>,
        tolerance: f64,
        max_steps: usize,
        parallelism: Parallelism,
        feasible: &dyn Fn(Vec<f64>) -> Option<Vec<f64>>,
    ) -> Option<Outcome> {
        let n = self.target.len();
        let c = self.model.c;
        let d = self.model.dim;
        let mut ws = EigenWorkspace::new(n, parallelism);
        let par = parallelism.par(n);
        let mut evaluations = 1;
        let mut p = self.evaluate(x0, &mut ws)?;
        let mut pairs = self.close_pairs(&p);
        let mut blocks = self.blocks(&p, &pairs, parallelism);
        let mut h = gram(&blocks, 4.0 * c * c, par);
        // Nielsen's damping schedule, μ relative to the largest diagonal entry of JJᵀ.
        let top = (0..n).map(|k| h[(k, k)]).fold(0.0f64, f64::max).max(1e-300);
        let mut mu = 1e-3 * top;
        let mut nu = 2.0;
        let mut mark = p.error();
        for step in 1..=max_steps {
            if p.error() <= tolerance || mu > 1e12 * top {
                break;
            }
            // Converging runs take 12–60 steps; one that has not halved its error in
            // STALL_STEPS steps sits at a kink of the sorted spectrum, and a new start is
            // cheaper than waiting (at n = 1000 a step takes half a second).
            if step % STALL_STEPS == 0 {
                if p.error() > 0.5 * mark {
                    break;
                }
                mark = p.error();
            }
            // The off-diagonal rows of close pairs have residual zero: their entries of
            // VᵀAV must stay zero while the pair's eigenvalues move.
            let mut r = p.r.clone();
            r.resize(n + pairs.len(), 0.0);
            let Some(y) = damped_solve(&h, mu, &r, par) else {
                mu *= nu;
                nu *= 2.0;
                continue;
            };
            // δ = Jᵀ y, coordinate (q, r) = −2c (N_r y)_q; the trial point is x − δ.
            let mut trial = p.x.clone();
            let yv = MatRef::from_column_major_slice(&y, y.len(), 1);
            for (r, nr) in blocks.iter().enumerate() {
                let mut ny = Mat::<f64>::zeros(n, 1);
                matmul(ny.as_mut(), Accum::Replace, nr.as_ref(), yv, 1.0, par);
                for q in 0..n {
                    trial[q * d + r] += 2.0 * c * ny[(q, 0)];
                }
            }
            // Predicted ‖r‖² − ‖r − Jδ‖², with Jδ = JJᵀy = r − μy.
            let predicted = p.squared_norm() - mu * mu * y.iter().map(|v| v * v).sum::<f64>();
            evaluations += 1;
            let next = feasible(trial).and_then(|t| self.evaluate(t, &mut ws));
            let rho = match &next {
                Some(q) if predicted > 0.0 => (p.squared_norm() - q.squared_norm()) / predicted,
                _ => -1.0,
            };
            if rho > 0.0 {
                p = next.expect("rho > 0 only for an evaluated point");
                pairs = self.close_pairs(&p);
                blocks = self.blocks(&p, &pairs, parallelism);
                h = gram(&blocks, 4.0 * c * c, par);
                mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                nu = 2.0;
            } else {
                mu *= nu;
                nu *= 2.0;
            }
        }
        Some(Outcome {
            error: p.error(),
            x: p.x,
            evaluations,
        })
    }
}

/// `scale · Σ_r N_rᵀ N_r`.
fn gram(blocks: &[Mat<f64>], scale: f64, par: Par) -> Mat<f64> {
    let m = blocks[0].ncols();
    let mut h = Mat::<f64>::zeros(m, m);
    for nr in blocks {
        matmul(
            h.as_mut(),
            Accum::Add,
            nr.as_ref().transpose(),
            nr.as_ref(),
            scale,
            par,
        );
    }
    h
}

/// `(H + μI)⁻¹ r` by Cholesky; `None` when the factorization fails.
fn damped_solve(h: &Mat<f64>, mu: f64, r: &[f64], par: Par) -> Option<Vec<f64>> {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::cholesky::llt::{factor, solve};
    let n = h.nrows();
    let mut l = h.clone();
    for k in 0..n {
        l[(k, k)] += mu;
    }
    let mut mem = MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
        n,
        par,
        Default::default(),
    ));
    factor::cholesky_in_place(
        l.as_mut(),
        Default::default(),
        par,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .ok()?;
    let mut y = Mat::from_fn(n, 1, |k, _| r[k]);
    solve::solve_in_place(l.as_ref(), y.as_mut(), par, MemStack::new(&mut []));
    let y: Vec<f64> = (0..n).map(|k| y[(k, 0)]).collect();
    y.iter().all(|v| v.is_finite()).then_some(y)
}
