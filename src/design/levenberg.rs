//! Levenberg–Marquardt on spectral residuals: the designer's method for large formations
//! (docs/optimizer.md, "Large formations") and for truncated-moment targets ("Moment
//! targets").
//!
//! One loop ([`solve`]) serves two residual problems ([`Residuals`]):
//! - [`EigenvalueResiduals`], `r_k(x) = λ_k(x) − λ*_k`, both spectra ascending;
//! - [`MomentResiduals`], `r_k(x) = (m_k(x) − m*_k)/max(1, |m*_k|)`.
//!
//! Both have fewer equations than the `nd` unknowns, so every step is the minimum-norm
//! one, `δ = Jᵀ (JJᵀ + μI)⁻¹ r`: only square matrices of the residuals' count are ever
//! formed or factored.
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

/// [`STALL_STEPS`] of the moment residuals.
const MOMENT_STALL_STEPS: usize = 200;

/// How a Levenberg–Marquardt run ended.
#[derive(Debug, Clone)]
pub(crate) struct Outcome {
    /// The last accepted point, the one with the smallest residual norm (stacked
    /// positions).
    pub x: Vec<f64>,
    /// Its largest residual (the max eigenvalue error `max_k |λ_k − λ*_k|` of
    /// [`EigenvalueResiduals`]).
    pub error: f64,
    /// Eigendecompositions made.
    pub evaluations: u64,
}

/// The residual problem: a network model and the target spectrum, ascending.
pub(crate) struct EigenvalueResiduals<'a> {
    pub model: NetworkModel,
    pub target: &'a [f64],
}

/// A least-squares problem for [`solve`]: residuals `r(x)` with fewer rows than
/// unknowns, linearised at accepted points.
pub(crate) trait Residuals {
    /// What an evaluation keeps for the linearisation.
    type Point: Evaluated;

    /// The residuals at `x`; `None` when they are not finite.
    fn evaluate(&mut self, x: Vec<f64>) -> Option<Self::Point>;

    /// Linearise at `p` and return `JJᵀ`. Its size may exceed the residuals' count: the
    /// extra rows have residual zero (the eigenvalue problem's close pairs).
    fn linearise(&mut self, p: &Self::Point) -> Mat<f64>;

    /// The trial point `x − Jᵀy` of the last linearisation.
    fn step(&self, p: &Self::Point, y: &[f64]) -> Vec<f64>;

    /// The parallelism of the damped solves.
    fn par(&self) -> Par {
        Par::Seq
    }

    /// Steps after which a run that has not halved its error gives up.
    fn stall_steps(&self) -> usize {
        STALL_STEPS
    }
}

/// An evaluated point: its position and residuals.
pub(crate) trait Evaluated {
    /// The residuals.
    fn r(&self) -> &[f64];
    /// Taken apart, the positions.
    fn into_x(self) -> Vec<f64>;

    /// The largest residual.
    fn error(&self) -> f64 {
        crate::model::spectrum::worst(self.r().iter().map(|v| v.abs()))
    }

    /// `‖r‖²`.
    fn squared_norm(&self) -> f64 {
        self.r().iter().map(|v| v * v).sum()
    }
}

/// One evaluated point: residuals, eigenvectors, spectral matrix (`A` or `L`).
pub(crate) struct Point {
    x: Vec<f64>,
    r: Vec<f64>,
    spectrum: Spectrum,
    a: DMatrix<f64>,
}

impl Evaluated for Point {
    fn r(&self) -> &[f64] {
        &self.r
    }
    fn into_x(self) -> Vec<f64> {
        self.x
    }
}

/// [`EigenvalueResiduals`] with its scratch memory and the current linearisation.
struct EigenvalueProblem<'p, 'a> {
    residuals: &'p EigenvalueResiduals<'a>,
    parallelism: Parallelism,
    ws: EigenWorkspace,
    blocks: Vec<Mat<f64>>,
}

impl Residuals for EigenvalueProblem<'_, '_> {
    type Point = Point;

    fn evaluate(&mut self, x: Vec<f64>) -> Option<Point> {
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        let a = self.residuals.model.spectral_matrix(&x);
        let spectrum = self.ws.decompose(&a);
        let r: Vec<f64> = spectrum
            .values
            .iter()
            .zip(self.residuals.target)
            .map(|(l, t)| l - t)
            .collect();
        r.iter()
            .all(|v| v.is_finite())
            .then_some(Point { x, r, spectrum, a })
    }

    fn linearise(&mut self, p: &Point) -> Mat<f64> {
        let pairs = self.residuals.close_pairs(p);
        self.blocks = self.residuals.blocks(p, &pairs, self.parallelism);
        let c = self.residuals.model.c;
        gram(&self.blocks, 4.0 * c * c, self.parallelism.par(p.r.len()))
    }

    fn step(&self, p: &Point, y: &[f64]) -> Vec<f64> {
        // δ = Jᵀ y, coordinate (q, r) = −2c (N_r y)_q; the trial point is x − δ.
        let n = p.r.len();
        let (c, d) = (self.residuals.model.c, self.residuals.model.dim);
        let mut trial = p.x.clone();
        let yv = MatRef::from_column_major_slice(y, y.len(), 1);
        for (r, nr) in self.blocks.iter().enumerate() {
            let mut ny = Mat::<f64>::zeros(n, 1);
            // Sequential: faer splits a matrix–vector product's sum over the threads, so
            // its last bits, and the design, depended on the thread count; the product is
            // O(n²) beside the step's O(n³) Gram matrix and Cholesky factor.
            matmul(ny.as_mut(), Accum::Replace, nr.as_ref(), yv, 1.0, Par::Seq);
            for q in 0..n {
                trial[q * d + r] += 2.0 * c * ny[(q, 0)];
            }
        }
        trial
    }

    fn par(&self) -> Par {
        self.parallelism.par(self.residuals.target.len())
    }
}

impl EigenvalueResiduals<'_> {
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

    /// Levenberg–Marquardt from `x0` ([`solve`]) until the max eigenvalue error is at
    /// most `tolerance`.
    pub fn solve(
        &self,
        x0: Vec<f64>,
        tolerance: f64,
        max_steps: usize,
        parallelism: Parallelism,
        feasible: &dyn Fn(Vec<f64>) -> Option<Vec<f64>>,
    ) -> Option<Outcome> {
        let mut problem = EigenvalueProblem {
            residuals: self,
            parallelism,
            ws: EigenWorkspace::new(self.target.len(), parallelism),
            blocks: Vec::new(),
        };
        solve(&mut problem, x0, tolerance, max_steps, feasible)
    }
}

/// The moment residuals `r_k(x) = (m_k(x) − m*_k)/max(1, |m*_k|)` of a truncated-moment
/// target, `k = 2..s` for the adjacency matrix (`m_1 = 0` always, a constant residual
/// with no gradient) and `k = 1..s` for the Laplacian; the largest is the designer's
/// moment error ([`crate::design::TargetSpectrum::error`]), which also counts the
/// adjacency matrix's `m_1` against a target's (nonzero only for an impossible target).
/// The scale makes the rows comparable: the moments of a target grow like `ρ^k`
/// (`m_6 ≈ 5·10⁶` for 150 robots at the paper's density), and `m_k` is known to about
/// `10⁻¹⁵ m_k` only.
///
/// Row `k` of the Jacobian is `∇_x m_k = (k/n) ∂tr(M^k)/∂x`, through
/// [`crate::control::costs::moment_gradients`]: `s` rows whatever `n`, so `JJᵀ` is
/// `s × s` and a step costs the matrix powers `M², …, M^{s−1}`.
pub(crate) struct MomentResiduals<'a> {
    pub model: NetworkModel,
    /// `m*_1..m*_s`.
    pub target: &'a [f64],
}

impl MomentResiduals<'_> {
    /// The first moment matched: `m_2` for the adjacency matrix, `m_1` for the Laplacian.
    fn first(&self) -> usize {
        usize::from(self.model.matrix.is_adjacency())
    }

    /// Levenberg–Marquardt from `x0` ([`solve`]) until every moment residual is at most
    /// `tolerance`.
    pub fn solve(
        &self,
        x0: Vec<f64>,
        tolerance: f64,
        max_steps: usize,
        feasible: &dyn Fn(Vec<f64>) -> Option<Vec<f64>>,
    ) -> Option<Outcome> {
        solve(&mut MomentProblem(self), x0, tolerance, max_steps, feasible)
    }
}

/// A point of [`MomentResiduals`]: residuals and their gradients (scaled alike).
pub(crate) struct MomentPoint {
    x: Vec<f64>,
    r: Vec<f64>,
    rows: Vec<Vec<f64>>,
}

impl Evaluated for MomentPoint {
    fn r(&self) -> &[f64] {
        &self.r
    }
    fn into_x(self) -> Vec<f64> {
        self.x
    }
}

struct MomentProblem<'p, 'a>(&'p MomentResiduals<'a>);

impl Residuals for MomentProblem<'_, '_> {
    type Point = MomentPoint;

    /// The moment rows of high order are nearly parallel (all lean on the extreme
    /// eigenvalues' eigenvectors), and on Laplacian targets with moments up to `m_8` the
    /// steps converge only linearly: runs that reached 1e-11 took 300–800 steps and did
    /// not halve their error in 30 (docs/optimizer.md, "Moment targets").
    fn stall_steps(&self) -> usize {
        MOMENT_STALL_STEPS
    }

    fn evaluate(&mut self, x: Vec<f64>) -> Option<MomentPoint> {
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        let target = self.0.target;
        let (m, gradients) =
            crate::control::costs::moment_gradients(&self.0.model, &x, target.len());
        let mut r = Vec::with_capacity(target.len());
        let mut rows = Vec::with_capacity(target.len());
        for (k, g) in gradients.into_iter().enumerate().skip(self.0.first()) {
            let scale = target[k].abs().max(1.0);
            r.push((m[k] - target[k]) / scale);
            rows.push(g.into_iter().map(|v| v / scale).collect::<Vec<f64>>());
        }
        (r.iter().all(|v| v.is_finite()) && rows.iter().flatten().all(|v| v.is_finite()))
            .then_some(MomentPoint { x, r, rows })
    }

    fn linearise(&mut self, p: &MomentPoint) -> Mat<f64> {
        let q = p.rows.len();
        Mat::from_fn(q, q, |a, b| {
            p.rows[a].iter().zip(&p.rows[b]).map(|(u, v)| u * v).sum()
        })
    }

    fn step(&self, p: &MomentPoint, y: &[f64]) -> Vec<f64> {
        let mut trial = p.x.clone();
        for (row, yk) in p.rows.iter().zip(y) {
            trial.iter_mut().zip(row).for_each(|(t, g)| *t -= yk * g);
        }
        trial
    }
}

/// Levenberg–Marquardt from `x0` until the largest residual is at most `tolerance`, the
/// damping says no step can help, or `max_steps` steps were tried.
///
/// Every trial point goes through `feasible` before it is evaluated: the identity
/// without constraints, the projection onto them with ([`crate::design::optimizer`]'s
/// constrained starts); `None` rejects the step as a worse point would be. A projected
/// step is judged by the reduction it actually achieves, against the one predicted for
/// the step before its projection.
pub(crate) fn solve<R: Residuals>(
    problem: &mut R,
    x0: Vec<f64>,
    tolerance: f64,
    max_steps: usize,
    feasible: &dyn Fn(Vec<f64>) -> Option<Vec<f64>>,
) -> Option<Outcome> {
    let mut evaluations = 1;
    let mut p = problem.evaluate(x0)?;
    let mut h = problem.linearise(&p);
    // Nielsen's damping schedule, μ relative to the largest diagonal entry of JJᵀ (of
    // the residuals' rows).
    let top = (0..p.r().len())
        .map(|k| h[(k, k)])
        .fold(0.0f64, f64::max)
        .max(1e-300);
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
        if step % problem.stall_steps() == 0 {
            if p.error() > 0.5 * mark {
                break;
            }
            mark = p.error();
        }
        // The extra rows (close pairs) have residual zero: their entries of VᵀAV must
        // stay zero while the pair's eigenvalues move.
        let mut r = p.r().to_vec();
        r.resize(h.nrows(), 0.0);
        let Some(y) = damped_solve(&h, mu, &r, problem.par()) else {
            mu *= nu;
            nu *= 2.0;
            continue;
        };
        let trial = problem.step(&p, &y);
        // Predicted ‖r‖² − ‖r − Jδ‖², with Jδ = JJᵀy = r − μy.
        let predicted = p.squared_norm() - mu * mu * y.iter().map(|v| v * v).sum::<f64>();
        evaluations += 1;
        let next = feasible(trial).and_then(|t| problem.evaluate(t));
        let rho = match &next {
            Some(q) if predicted > 0.0 => (p.squared_norm() - q.squared_norm()) / predicted,
            _ => -1.0,
        };
        if rho > 0.0 {
            p = next.expect("rho > 0 only for an evaluated point");
            h = problem.linearise(&p);
            mu *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
            nu = 2.0;
        } else {
            mu *= nu;
            nu *= 2.0;
        }
    }
    Some(Outcome {
        error: p.error(),
        evaluations,
        x: p.into_x(),
    })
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
    // Sequential, as the product in `step`: a triangular solve of one vector on several
    // threads gave other bits than on one (the factor itself does not).
    solve::solve_in_place(l.as_ref(), y.as_mut(), Par::Seq, MemStack::new(&mut []));
    let y: Vec<f64> = (0..n).map(|k| y[(k, 0)]).collect();
    y.iter().all(|v| v.is_finite()).then_some(y)
}
