//! The linearization of the Laplacian and the semidefinite program of one Kim–Mesbahi
//! step.
//!
//! At `x` the Laplacian is restricted to `1^⊥` (where its eigenvalues are `λ_2..λ_n`) by
//! an orthonormal basis `Q`, chosen as the eigenvectors of the restriction so that
//! `QᵀL(x)Q = diag(λ_2, …, λ_n)`. With `L_k = ∂L/∂x_k` the step solves
//!
//! ```text
//! maximize γ  over δ, γ
//! subject to QᵀL(x)Q + Σ_k δ_k QᵀL_kQ − γI ⪰ 0,
//!            the spacing and box rows linearized at x,  ‖δ‖_∞ ≤ ρ,
//! ```
//!
//! in Clarabel's PSD triangle cone. docs/connectivity.md has the derivation.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSettingsBuilder, SupportedConeT};
use nalgebra::{DMatrix, DVector};

use crate::design::optimizer::ConstraintSet;
use crate::model::network::{Metric, NetworkModel};
use crate::model::qp;
use crate::model::spectrum::{self, Spectrum};
use crate::model::target::Constraints;

/// An orthonormal basis of `1^⊥` in `R^n` (`n ≥ 2`): the first `n − 1` columns of the
/// Householder reflection that swaps `1/√n` and `e_n`. Exact up to rounding, whatever the
/// network: the basis does not come from an eigendecomposition, so the zero eigenvalue of
/// `L` never has to be told apart from a tiny `λ_2` of a nearly disconnected network.
pub(crate) fn complement_basis(n: usize) -> DMatrix<f64> {
    let u = 1.0 / (n as f64).sqrt();
    let mut w = DVector::from_element(n, u);
    w[n - 1] -= 1.0;
    let scale = 2.0 / w.norm_squared();
    DMatrix::from_fn(n, n - 1, |i, j| {
        f64::from(u8::from(i == j)) - scale * w[i] * w[j]
    })
}

/// `QᵀLQ` for the Laplacian `L` of `x` and the basis `Q` of [`complement_basis`]: the
/// Laplacian on `1^⊥`, whose eigenvalues are `λ_2..λ_n`.
pub(crate) fn reduced_laplacian(model: &NetworkModel, x: &[f64]) -> DMatrix<f64> {
    let l = model.spectral_matrix(x);
    let q0 = complement_basis(l.nrows());
    let lq = spectrum::product(&l, &q0);
    symmetrize(q0.transpose() * lq)
}

/// `λ_2(L(x))` for a model whose matrix is the Laplacian.
pub(crate) fn connectivity(model: &NetworkModel, x: &[f64]) -> f64 {
    spectrum::eigenvalues(&reduced_laplacian(model, x))[0]
}

/// The symmetric part of a matrix that is symmetric up to rounding: eigendecompositions
/// and the PSD cone read one triangle only, so both must see the same matrix.
fn symmetrize(m: DMatrix<f64>) -> DMatrix<f64> {
    (&m + m.transpose()) * 0.5
}

/// The Laplacian at `x` in the basis of its own eigenvectors on `1^⊥`, and the
/// derivative of every coordinate in the same basis.
pub(crate) struct Linearization {
    /// `λ_2, …, λ_n`, ascending.
    pub(crate) values: DVector<f64>,
    /// `QᵀL_kQ` for `k = p·d + r`, each `(n−1) × (n−1)`.
    pub(crate) derivatives: Vec<DMatrix<f64>>,
    /// The basis `Q`, `n × (n−1)`, row `p` being `q_p`.
    basis: DMatrix<f64>,
    /// The point, stacked.
    x: Vec<f64>,
    /// The weights `a_pq` at it (the Laplacian's off-diagonal, negated).
    weights: DMatrix<f64>,
    /// `c`, the dimension and the metric.
    c: f64,
    dim: usize,
    metric: Metric,
}

/// A coordinate `r` of an ℓ1 pair `(p, q)` whose difference `z = x_pr − x_qr` a step can
/// carry through zero, where `|z|` has its kink. The linearization's slope `sgn z` (0 at
/// `z = 0`) is then wrong on one side: the weight falls as `|z + Δ|` grows whichever way
/// `Δ = δ_pr − δ_qr` goes.
pub(crate) struct Kink {
    p: usize,
    q: usize,
    r: usize,
    z: f64,
    /// `a_pq`.
    weight: f64,
}

impl Linearization {
    /// The linearization of `L` at `x` (`model` must be the Laplacian model).
    ///
    /// `L = Σ_{p<q} a_pq (e_p − e_q)(e_p − e_q)ᵀ` and only the pairs of robot `p` depend
    /// on `x_p`, so with `W_r[p, q] = ∂a_pq/∂x_pr` (the model's weight directions at scale
    /// `−c`) and `q_p` the `p`-th row of `Q`,
    /// `QᵀL_{pr}Q = Σ_q W_r[p, q] (q_p − q_q)(q_p − q_q)ᵀ = Δ_pᵀ diag(W_r[p, :]) Δ_p`,
    /// `Δ_p = 1 q_pᵀ − Q`: `O(n³)` per robot, `O(n⁴)` in all.
    pub(crate) fn at(model: &NetworkModel, x: &[f64]) -> Linearization {
        let l = model.spectral_matrix(x);
        let n = l.nrows();
        let d = model.dim;
        let q0 = complement_basis(n);
        let reduced = symmetrize(q0.transpose() * spectrum::product(&l, &q0));
        let Spectrum { values, vectors } = Spectrum::of(&reduced);
        let q = spectrum::product(&q0, &vectors);
        let w = model.weight_directions(x, &l, -model.c);
        let mut derivatives = Vec::with_capacity(n * d);
        for p in 0..n {
            let delta = DMatrix::from_fn(n, n - 1, |row, col| q[(p, col)] - q[(row, col)]);
            for wr in &w {
                let mut weighted = delta.clone();
                for (row, mut line) in weighted.row_iter_mut().enumerate() {
                    line *= wr[(p, row)];
                }
                derivatives.push(symmetrize(delta.transpose() * weighted));
            }
        }
        let weights = DMatrix::from_fn(n, n, |i, j| if i == j { 0.0 } else { -l[(i, j)] });
        Linearization {
            values,
            derivatives,
            basis: q,
            x: x.to_vec(),
            weights,
            c: model.c,
            dim: d,
            metric: model.metric,
        }
    }

    /// The ℓ1 kinks a step with `‖δ‖_∞ ≤ ρ` can reach (`|z| < 2ρ`); none under ℓ2, whose
    /// norm is smooth away from coincident robots, nor in 1-D, where the spacing rows keep
    /// the sign of every difference.
    pub(crate) fn kinks(&self, rho: f64) -> Vec<Kink> {
        let d = self.dim;
        if self.metric == Metric::L2 || d == 1 {
            return Vec::new();
        }
        let n = self.weights.nrows();
        let mut kinks = Vec::new();
        for p in 0..n {
            for q in (p + 1)..n {
                for r in 0..d {
                    let z = self.x[p * d + r] - self.x[q * d + r];
                    if z.abs() < 2.0 * rho {
                        kinks.push(Kink {
                            p,
                            q,
                            r,
                            z,
                            weight: self.weights[(p, q)],
                        });
                    }
                }
            }
        }
        kinks
    }

    /// `(q_p − q_q)(q_p − q_q)ᵀ`: the pair's `(e_p − e_q)(e_p − e_q)ᵀ` in the basis.
    fn pair_matrix(&self, p: usize, q: usize) -> DMatrix<f64> {
        let v = self.basis.row(p) - self.basis.row(q);
        v.transpose() * v
    }

    /// `λ_2` at the point of linearization.
    pub(crate) fn connectivity(&self) -> f64 {
        self.values[0]
    }

    /// The model's `λ_2` after the step `δ`:
    /// `λ_min(diag(λ_2..λ_n) + Σ_k δ_k QᵀL_kQ)`, with the term of each kink's coordinate
    /// exact in the ℓ1 distance: `−c a_pq (|z + Δ| − |z|)` in place of the linear
    /// `−c a_pq sgn(z) Δ`.
    pub(crate) fn model_connectivity(&self, delta: &[f64], kinks: &[Kink]) -> f64 {
        let mut m = DMatrix::from_diagonal(&self.values);
        for (dk, lk) in delta.iter().zip(&self.derivatives) {
            if *dk != 0.0 {
                m += lk * *dk;
            }
        }
        let d = self.dim;
        for k in kinks {
            let change = delta[k.p * d + k.r] - delta[k.q * d + k.r];
            let exact = (k.z + change).abs() - k.z.abs();
            let linear = sign(k.z) * change;
            m -= self.pair_matrix(k.p, k.q) * (self.c * k.weight * (exact - linear));
        }
        spectrum::eigenvalues(&symmetrize(m))[0]
    }
}

/// The feasible set the step keeps, in the units the search runs in.
pub(crate) struct StepConstraints<'a> {
    /// Spacing and workspace, already tightened by the search's margin.
    pub(crate) constraints: &'a Constraints,
    /// The metric of the spacing.
    pub(crate) metric: Metric,
    /// Whether to pin the centroid (`Σ_i δ_i = 0`): without a workspace, translations
    /// leave both `λ_2` and the constraints unchanged, and pinning removes that direction
    /// from the SDP's solution set.
    pub(crate) pin_centroid: bool,
    /// Whether ℓ1 kinks are modelled exactly ([`Kink`]); otherwise the linearization's
    /// slope `sgn z`, 0 at a tie, is used throughout, as Kim and Mesbahi linearize.
    pub(crate) kink_model: bool,
}

/// The solution of one step's SDP.
pub(crate) struct SdpSolution {
    /// The step `δ`, stacked like `x`.
    pub(crate) delta: Vec<f64>,
    /// The SDP's optimal `γ`, in the units of `λ`.
    pub(crate) gamma: f64,
    /// The model's `λ_2` at the step ([`Linearization::model_connectivity`] with the
    /// step's kinks): the prediction the trust region judges.
    pub(crate) model_connectivity: f64,
}

/// Clarabel's settings for the step: quiet, with gap and feasibility tolerances of
/// `1e-10` (defaults `1e-8`). The SDP is scaled so that `γ ≈ 1` (below), so the optimal
/// gain `γ − λ_2` is resolved to about `1e-10 λ_2`, below the search's stopping gain, and
/// the linearized rows hold to `1e-10 ρ`, far inside the search's feasibility margin.
/// Near a maximizer, where the SDP's solution set is degenerate, Clarabel occasionally
/// ends in `NumericalError` or `InsufficientProgress` (2 of the 56 iterations of the
/// 19-robot design); the search then shrinks the radius. Retrying with the default
/// tolerances was tried and failed again in all 7 cases seen, so there is no retry.
fn settings() -> DefaultSettings<f64> {
    let mut s = DefaultSettingsBuilder::default();
    s.verbose(false)
        .tol_gap_abs(1e-10)
        .tol_gap_rel(1e-10)
        .tol_feas(1e-10);
    s.build().expect("constant settings are valid")
}

/// Index of entry `(i, j)`, `i ≤ j`, in Clarabel's PSD triangle slack: the upper
/// triangle column by column (`(0,0), (0,1), (1,1), (0,2), …`), off-diagonal entries
/// scaled by `√2` (clarabel `svec_to_mat`).
fn triangle_index(i: usize, j: usize) -> usize {
    j * (j + 1) / 2 + i
}

/// Limits OpenBLAS, which Clarabel's PSD cone calls for its eigendecompositions and
/// products, to one thread, unless `OPENBLAS_NUM_THREADS` says otherwise. The cone's
/// matrices are at most 63 × 63, too small for threads to pay, and the starts already
/// run in parallel: on the 2 shared cores the default 19-robot design took 2.0–2.4 s with
/// one OpenBLAS thread and 3.6 s with two (docs/connectivity.md). The setting is
/// process-wide and the large eigendecompositions set it too (to one, always:
/// [`crate::model::spectrum`]), so it is made before every solve.
fn single_threaded_blas() {
    if std::env::var_os("OPENBLAS_NUM_THREADS").is_none() {
        crate::model::spectrum::single_openblas_thread();
    }
}

/// `sgn z`, 0 at 0, as the model's distance gradient has it.
fn sign(z: f64) -> f64 {
    if z > 0.0 {
        1.0
    } else if z < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Solve the step's SDP at `x` with trust-region radius `rho`.
///
/// Variables `z = (u, σ, γ̂)` with `δ = ρu`, `γ = sγ̂`, `s = λ_2(x)`, and one `σ_t` per
/// ℓ1 kink ([`Kink`]) bounding `|z_t + Δ_t| ≤ ρσ_t`: all of order one whatever the length
/// and weight scales, which is what Clarabel's absolute tolerances need. The matrix is
/// `M(z) = C + Σ_j z_j G_j − γ̂I` with `C = Λ/s` and `G_k = ρL̃_k/s` for `u_k`; a kink
/// trades the linear term of its coordinate for `−c a_pq (ρσ_t − |z_t|) E_pq`
/// (`E_pq = (q_p − q_q)(q_p − q_q)ᵀ`): `+c a_pq |z_t| E_pq/s` in `C`,
/// `−c a_pq ρ E_pq/s` as `σ_t`'s `G`, and `±c a_pq sgn(z_t) ρ E_pq/s` back in `G_pr` and
/// `G_qr`. The optimum puts `σ_t` at `|z_t + Δ_t|/ρ`, as the weight only falls with it,
/// so the model is the exact ℓ1 distance with the exponential linearized. The rows, in
/// Clarabel's order of cones:
/// - zero cone: `Σ_i u_ir = 0` per coordinate, when the centroid is pinned;
/// - nonnegative cone: the spacing rows of the pairs the step can reach, the box rows it
///   can reach, `−1 ≤ u_k ≤ 1`, and `±(u_pr − u_qr) − σ_t ≤ ∓z_t/ρ`,
///   `σ_t ≤ |z_t|/ρ + 2` for the kinks;
/// - PSD triangle cone of order `n − 1`: `b − Az = svec(M(z))`.
pub(crate) fn solve(
    lin: &Linearization,
    x: &[f64],
    step: &StepConstraints<'_>,
    rho: f64,
) -> Result<SdpSolution, qp::Failure> {
    single_threaded_blas();
    let m = lin.values.len();
    let dims = x.len();
    let d = x.len() / (m + 1);
    let kinks = if step.kink_model {
        lin.kinks(rho)
    } else {
        Vec::new()
    };
    let gamma = dims + kinks.len();
    let columns = gamma + 1;
    let lambda2 = lin.connectivity();
    let s = if lambda2 > 0.0 { lambda2 } else { 1.0 };

    // C and the G_j of the matrix M(z).
    let mut constant = DMatrix::from_diagonal(&lin.values) / s;
    let mut generators: Vec<DMatrix<f64>> =
        lin.derivatives.iter().map(|lk| lk * (rho / s)).collect();
    for k in &kinks {
        let e = lin.pair_matrix(k.p, k.q);
        let ca = lin.c * k.weight;
        constant += &e * (ca * k.z.abs() / s);
        let slope = &e * (ca * sign(k.z) * rho / s);
        generators[k.p * d + k.r] += &slope;
        generators[k.q * d + k.r] -= &slope;
        generators.push(e * (-ca * rho / s));
    }

    let mut rows = qp::Rows::default();
    let mut cones = Vec::new();
    if step.pin_centroid {
        for r in 0..d {
            rows.push((0..=m).map(|i| (i * d + r, 1.0)), 0.0);
        }
        cones.push(SupportedConeT::ZeroConeT(d));
    }
    let linear_from = rows.len();
    // A coordinate moves at most ρ, so a pair's distance changes by at most 2dρ (ℓ1) or
    // 2√d ρ (ℓ2): pairs and faces further away than that cannot become active.
    let reach = 2.0
        * rho
        * match step.metric {
            Metric::L1 => d as f64,
            Metric::L2 => (d as f64).sqrt(),
        };
    let cs = ConstraintSet::new(step.constraints, step.metric, d, m + 1);
    cs.for_each(x, |_, g, dg| {
        // g + ∇g·δ ≤ 0 with δ = ρu: ∇g·u ≤ −g/ρ. For a pair, ∇g·δ is the change of the
        // supporting bound nᵀ(x_p − x_q) ≤ ‖x_p − x_q‖, so the row is conservative.
        if g >= -1.01 * reach {
            rows.push(dg.iter().copied(), -g / rho);
        }
    });
    for k in 0..dims {
        rows.push([(k, 1.0)], 1.0);
        rows.push([(k, -1.0)], 1.0);
    }
    for (t, k) in kinks.iter().enumerate() {
        let (pr, qr, sigma) = (k.p * d + k.r, k.q * d + k.r, dims + t);
        rows.push([(pr, 1.0), (qr, -1.0), (sigma, -1.0)], -k.z / rho);
        rows.push([(pr, -1.0), (qr, 1.0), (sigma, -1.0)], k.z / rho);
        // |z + Δ| ≤ |z| + 2ρ: the bound keeps the solution set bounded where σ_t does not
        // touch the smallest eigenvalue.
        rows.push([(sigma, 1.0)], k.z.abs() / rho + 2.0);
    }
    cones.push(SupportedConeT::NonnegativeConeT(rows.len() - linear_from));

    let psd_from = rows.len();
    for j in 0..m {
        for i in 0..=j {
            let factor = if i == j {
                1.0
            } else {
                std::f64::consts::SQRT_2
            };
            let entries = generators
                .iter()
                .enumerate()
                .map(|(k, g)| (k, -factor * g[(i, j)]))
                .filter(|&(_, v)| v != 0.0)
                .chain((i == j).then_some((gamma, 1.0)));
            debug_assert_eq!(rows.len() - psd_from, triangle_index(i, j));
            rows.push(entries, factor * constant[(i, j)]);
        }
    }
    cones.push(SupportedConeT::PSDTriangleConeT(m));

    let (a, b) = rows.into_matrix(columns);
    let p = CscMatrix::zeros((columns, columns));
    let mut q = vec![0.0; columns];
    q[gamma] = -1.0;
    let z = qp::solve(&p, &q, &a, &b, &cones, settings())?;
    let delta: Vec<f64> = z[..dims].iter().map(|u| rho * u).collect();
    Ok(SdpSolution {
        model_connectivity: lin.model_connectivity(&delta, &kinks),
        delta,
        gamma: s * z[gamma],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::network::NetworkMatrix;

    /// The PSD cone links and reads the triangle as documented: maximize t with
    /// [[1, t], [t, 1]] ⪰ 0 gives t = 1.
    #[test]
    fn psd_cone_solves_the_two_by_two_case() {
        // svec([[1, t], [t, 1]]) = (1, √2 t, 1) = b − A t.
        let a =
            CscMatrix::new_from_triplets(3, 1, vec![1], vec![0], vec![-std::f64::consts::SQRT_2]);
        let b = vec![1.0, 0.0, 1.0];
        let p = CscMatrix::zeros((1, 1));
        let z = qp::solve(
            &p,
            &[-1.0],
            &a,
            &b,
            &[SupportedConeT::PSDTriangleConeT(2)],
            settings(),
        )
        .unwrap();
        assert!((z[0] - 1.0).abs() < 1e-8, "t = {}", z[0]);
        assert_eq!(triangle_index(0, 1), 1);
        assert_eq!(triangle_index(1, 2), 4);
    }

    #[test]
    fn complement_basis_is_orthonormal_and_orthogonal_to_ones() {
        for n in [2, 3, 7] {
            let q = complement_basis(n);
            let gram = q.transpose() * &q;
            assert!((gram - DMatrix::identity(n - 1, n - 1)).amax() < 1e-14);
            let ones = DVector::from_element(n, 1.0);
            assert!((q.transpose() * ones).amax() < 1e-14);
        }
    }

    /// The derivatives of the linearization against central differences of `QᵀL(x)Q`.
    #[test]
    fn derivatives_match_finite_differences() {
        for metric in [Metric::L1, Metric::L2] {
            let model = NetworkModel::new(2, 0.8, metric)
                .unwrap()
                .with_matrix(NetworkMatrix::Laplacian);
            let x = [0.0, 0.1, 1.3, -0.2, 0.4, 1.1, -0.7, 0.9];
            let lin = Linearization::at(&model, &x);
            let q0 = complement_basis(4);
            let spec = Spectrum::of(&reduced_laplacian(&model, &x));
            let q = &q0 * &spec.vectors;
            let h = 1e-6;
            for k in 0..x.len() {
                let (mut xp, mut xm) = (x, x);
                xp[k] += h;
                xm[k] -= h;
                let lp = model.spectral_matrix(&xp);
                let lm = model.spectral_matrix(&xm);
                let fd = q.transpose() * (lp - lm) * &q / (2.0 * h);
                let err = (&fd - &lin.derivatives[k]).amax();
                assert!(err < 1e-8, "{metric:?} coordinate {k}: {err:e}");
            }
        }
    }

    /// Under ℓ1 a coordinate tie is a kink of the weight: the model with the kink is
    /// second-order accurate on both sides of it, the plain linearization (slope 0 at the
    /// tie) first-order wrong on both.
    #[test]
    fn the_l1_kink_model_follows_the_weight_on_both_sides() {
        let model = NetworkModel::new(2, 1.0, Metric::L1)
            .unwrap()
            .with_matrix(NetworkMatrix::Laplacian);
        // Two robots sharing their first coordinate: λ_2 = 2 a_01.
        let x = [0.0, 0.0, 0.0, 1.2];
        let lin = Linearization::at(&model, &x);
        let kinks = lin.kinks(0.1);
        assert_eq!(kinks.len(), 1);
        assert_eq!((kinks[0].p, kinks[0].q, kinks[0].r), (0, 1, 0));
        for h in [1e-3, -1e-3] {
            let mut delta = [0.0; 4];
            delta[0] = h;
            let moved: Vec<f64> = x.iter().zip(&delta).map(|(a, b)| a + b).collect();
            let exact = connectivity(&model, &moved);
            let with_kink = lin.model_connectivity(&delta, &kinks);
            let plain = lin.model_connectivity(&delta, &[]);
            assert!(
                (with_kink - exact).abs() < 10.0 * h * h,
                "{h}: {with_kink} vs {exact}"
            );
            assert!(
                (plain - exact).abs() > 0.1 * h.abs(),
                "{h}: {plain} vs {exact}"
            );
        }
    }
}
