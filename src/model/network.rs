//! The position-dependent network of the paper: robots, their formation, and the
//! weighted adjacency matrix `a_ij = exp(-c‖x_i − x_j‖)`.
//!
//! Everything that depends on *how* positions become edge weights lives here, so that
//! the costs, the controller and the optimizer share one chain rule
//! ([`NetworkModel::pull_back`]).

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use crate::model::error::ModelError;

/// The distance used in the edge weights.
///
/// The paper's theory uses ℓ1 (its convexity argument needs it); its simulations use ℓ2.
///
/// ```
/// use spectral_design::Metric;
/// assert_eq!(Metric::L2.distance(&[0.0, 0.0], &[3.0, 4.0]), 5.0);
/// assert_eq!(Metric::L1.distance(&[0.0, 0.0], &[3.0, 4.0]), 7.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Manhattan distance, Σ_r |x_r − y_r|.
    L1,
    /// Euclidean distance.
    L2,
}

impl Metric {
    /// How tables name the smallest distance between two robots in this metric: under ℓ1
    /// it is not the Euclidean distance a reader would otherwise check it against.
    ///
    /// ```
    /// # use spectral_design::Metric;
    /// assert_eq!(Metric::L1.min_distance_label(), "min ℓ1 distance");
    /// ```
    pub fn min_distance_label(self) -> &'static str {
        match self {
            Metric::L1 => "min ℓ1 distance",
            Metric::L2 => "min distance",
        }
    }

    /// The distance between two points of equal dimension.
    ///
    /// ```
    /// # use spectral_design::Metric;
    /// assert_eq!(Metric::L1.distance(&[1.0], &[-1.0]), 2.0);
    /// ```
    pub fn distance(self, a: &[f64], b: &[f64]) -> f64 {
        self.length(a.iter().zip(b).map(|(p, q)| p - q))
    }

    /// The length of the vector with coordinates `v` (the distance of two points is the
    /// length of their difference).
    pub(crate) fn length(self, v: impl Iterator<Item = f64>) -> f64 {
        match self {
            Metric::L1 => v.map(f64::abs).sum(),
            Metric::L2 => v.map(|c| c * c).sum::<f64>().sqrt(),
        }
    }

    /// `∂‖x_i − x_j‖/∂x_i`, with the zero subgradient where it is not differentiable.
    pub(crate) fn distance_gradient(self, xi: &[f64], xj: &[f64], out: &mut [f64]) {
        match self {
            Metric::L1 => {
                for r in 0..out.len() {
                    let diff = xi[r] - xj[r];
                    out[r] = if diff > 0.0 {
                        1.0
                    } else if diff < 0.0 {
                        -1.0
                    } else {
                        0.0
                    };
                }
            }
            Metric::L2 => {
                let dist = Metric::L2.distance(xi, xj);
                for r in 0..out.len() {
                    out[r] = if dist > 0.0 {
                        (xi[r] - xj[r]) / dist
                    } else {
                        0.0
                    };
                }
            }
        }
    }

    /// The name used in target files, `"l1"` or `"l2"`.
    ///
    /// ```
    /// # use spectral_design::Metric;
    /// assert_eq!(Metric::L2.name(), "l2");
    /// ```
    pub fn name(self) -> &'static str {
        match self {
            Metric::L1 => "l1",
            Metric::L2 => "l2",
        }
    }
}

/// Which matrix of the network the spectrum is taken of.
///
/// The paper works with the adjacency matrix `A`; its conclusion names the Laplacian
/// `L = D − A` (`D = diag(Σ_j a_ij)`) as future work. `L` governs consensus directly: its
/// second-smallest eigenvalue, the algebraic connectivity, sets how fast consensus runs.
/// Adjacency eigenvalues are sorted ascending like Laplacian ones, so the Laplacian's
/// `μ_1 = 0` comes first.
///
/// ```
/// use spectral_design::{Metric, NetworkMatrix, NetworkModel};
/// let m = NetworkModel::new(1, 1.0, Metric::L2).unwrap().with_matrix(NetworkMatrix::Laplacian);
/// let l = m.spectral_matrix(&[0.0, 1.0]);
/// let w = (-1.0f64).exp();
/// assert!((l[(0, 0)] - w).abs() < 1e-15 && (l[(0, 1)] + w).abs() < 1e-15);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NetworkMatrix {
    /// The weighted adjacency matrix `A`, zero diagonal (the paper's).
    #[default]
    Adjacency,
    /// The weighted Laplacian `L = D − A`, rows summing to zero.
    Laplacian,
}

impl NetworkMatrix {
    /// The name used in target files, `"adjacency"` or `"laplacian"`.
    pub fn name(self) -> &'static str {
        match self {
            NetworkMatrix::Adjacency => "adjacency",
            NetworkMatrix::Laplacian => "laplacian",
        }
    }

    /// Whether this is the adjacency matrix (the default, left out of written files).
    pub fn is_adjacency(&self) -> bool {
        *self == NetworkMatrix::Adjacency
    }

    /// A bound on every eigenvalue's modulus for `n` robots, from `0 < a_ij < 1`:
    /// `n − 1` for `A` (the complete graph's `λ_max`), `n` for `L` (`L ⪯ nI − 11ᵀ`).
    pub fn spectral_bound(self, n: usize) -> f64 {
        match self {
            NetworkMatrix::Adjacency => (n.max(2) - 1) as f64,
            NetworkMatrix::Laplacian => n.max(2) as f64,
        }
    }
}

/// The communication model: dimension `d`, decay constant `c`, metric, and the matrix
/// whose spectrum is controlled.
///
/// ```
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// assert!(NetworkModel::new(4, 1.0, Metric::L2).is_err());
/// assert!(NetworkModel::new(2, 0.0, Metric::L2).is_err());
/// # let _ = model;
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NetworkModel {
    /// Dimension of the workspace, 1 to 3.
    pub dim: usize,
    /// Decay constant `c > 0` of the edge weights.
    pub c: f64,
    /// The distance in the edge weights.
    pub metric: Metric,
    /// The matrix whose spectrum is controlled: adjacency (the paper's, the default) or
    /// Laplacian.
    #[serde(default, skip_serializing_if = "NetworkMatrix::is_adjacency")]
    pub matrix: NetworkMatrix,
    /// The communication range `R`: robots farther apart than `R` have no link, and the
    /// weights are `exp(−c‖x_i − x_j‖)·φ(‖x_i − x_j‖/R)` with Wendland's cutoff
    /// [`cutoff`]. `None` (`R = ∞`) is the paper's model exactly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<f64>,
}

/// Wendland's compactly supported function `φ(s) = (1 − s)⁴(4s + 1)` for `s < 1`, and `0`
/// from `s = 1` on, with its derivative.
///
/// `φ(0) = 1` with zero slope, and `φ` is twice continuously differentiable, so truncated
/// flows stay smooth. Among such cutoffs this one is also a positive-definite radial
/// function on `R³` (Wendland 1995), so under ℓ2 the truncated kernel
/// `exp(−c‖·‖)·φ(‖·‖/R)` is a product of positive-definite kernels and `I + A ≻ 0` still
/// holds (docs/decentralized.md).
///
/// ```
/// use spectral_design::model::network::cutoff;
/// assert_eq!(cutoff(0.0), (1.0, 0.0));
/// assert_eq!(cutoff(1.0), (0.0, 0.0));
/// assert_eq!(cutoff(2.5), (0.0, 0.0));
/// let (p, dp) = cutoff(0.5);
/// assert!((p - 0.1875).abs() < 1e-15 && (dp + 1.25).abs() < 1e-15);
/// ```
pub fn cutoff(s: f64) -> (f64, f64) {
    if s >= 1.0 {
        return (0.0, 0.0);
    }
    let s = s.max(0.0);
    let u = 1.0 - s;
    let u3 = u * u * u;
    (u3 * u * (4.0 * s + 1.0), -20.0 * s * u3)
}

impl NetworkModel {
    /// The decay constants accepted. Formations live on the length scale 1/c, and the
    /// code squares distances (ℓ2 norms, the barrier); outside this range the squares of
    /// typical coordinates overflow or underflow a double.
    pub const C_RANGE: std::ops::RangeInclusive<f64> = 1e-100..=1e100;

    /// A validated model: `1 ≤ dim ≤ 3`, `c` in [`NetworkModel::C_RANGE`].
    pub fn new(dim: usize, c: f64, metric: Metric) -> Result<Self, ModelError> {
        if !(1..=3).contains(&dim) {
            return Err(ModelError::Dimension(dim));
        }
        if !Self::C_RANGE.contains(&c) {
            return Err(ModelError::DecayConstant(c));
        }
        Ok(NetworkModel {
            dim,
            c,
            metric,
            matrix: NetworkMatrix::Adjacency,
            range: None,
        })
    }

    /// The same model with the spectrum taken of `matrix`.
    pub fn with_matrix(mut self, matrix: NetworkMatrix) -> Self {
        self.matrix = matrix;
        self
    }

    /// The same model with the communication range `R` (finite, `> 0`), in the metric's
    /// distance; `None` removes it.
    ///
    /// ```
    /// # use spectral_design::{Metric, NetworkModel};
    /// let m = NetworkModel::new(2, 1.0, Metric::L2).unwrap().with_range(Some(1.0)).unwrap();
    /// assert_eq!(m.weight(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
    /// assert!(m.with_range(Some(-1.0)).is_err());
    /// ```
    pub fn with_range(mut self, range: Option<f64>) -> Result<Self, ModelError> {
        if let Some(r) = range
            && !(r.is_finite() && r > 0.0)
        {
            return Err(ModelError::Range(r));
        }
        self.range = range;
        Ok(self)
    }

    /// The weight at distance `dist`: `exp(−c·dist)`, times `φ(dist/R)` within a range.
    #[inline]
    pub fn weight_at(&self, dist: f64) -> f64 {
        let a = (-self.c * dist).exp();
        match self.range {
            None => a,
            Some(r) => a * cutoff(dist / r).0,
        }
    }

    /// `−(∂a/∂dist)/c` at distance `dist` for the weight `a` there: `a` itself without a
    /// range (`∂a/∂dist = −c·a`), so that every derivative `−c·a·∂dist/∂x` of the paper's
    /// model keeps its form with this factor in place of `a`. With a range,
    /// `exp(−c·dist)·(φ − φ'/(cR))`.
    #[inline]
    pub(crate) fn rate(&self, dist: f64, a: f64) -> f64 {
        match self.range {
            None => a,
            Some(r) => {
                let (p, dp) = cutoff(dist / r);
                (-self.c * dist).exp() * (p - dp / (self.c * r))
            }
        }
    }

    /// [`NetworkModel::rate`] for the pair `(i, j)` at `xi`, `xj`, its weight read off the
    /// spectral matrix `m`: the weight itself without a range, so that the paper's model
    /// takes no distance here.
    #[inline]
    fn rate_in(&self, m: &DMatrix<f64>, i: usize, j: usize, xi: &[f64], xj: &[f64]) -> f64 {
        let a = self.weight_in(m, i, j);
        match self.range {
            None => a,
            Some(_) => self.rate(self.metric.distance(xi, xj), a),
        }
    }

    /// The edge weight between two robots, `exp(-c‖x_i − x_j‖)` (times the cutoff within a
    /// communication range).
    ///
    /// ```
    /// # use spectral_design::{Metric, NetworkModel};
    /// let m = NetworkModel::new(1, 2.0, Metric::L1).unwrap();
    /// assert!((m.weight(&[0.0], &[0.5]) - (-1.0f64).exp()).abs() < 1e-15);
    /// ```
    pub fn weight(&self, xi: &[f64], xj: &[f64]) -> f64 {
        self.weight_at(self.metric.distance(xi, xj))
    }

    /// The weighted adjacency matrix of stacked positions `x` (robot `i` at
    /// `x[i*dim..(i+1)*dim]`), with zero diagonal.
    ///
    /// ```
    /// # use spectral_design::{Metric, NetworkModel};
    /// let m = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
    /// let a = m.adjacency(&[0.0, 1.0]);
    /// assert_eq!(a[(0, 0)], 0.0);
    /// assert!((a[(0, 1)] - (-1.0f64).exp()).abs() < 1e-15);
    /// ```
    pub fn adjacency(&self, x: &[f64]) -> DMatrix<f64> {
        let n = x.len() / self.dim;
        let mut a = DMatrix::zeros(n, n);
        self.adjacency_into(x, &mut a);
        a
    }

    /// [`NetworkModel::adjacency`] into an `n × n` matrix, every entry overwritten.
    fn adjacency_into(&self, x: &[f64], a: &mut DMatrix<f64>) {
        use rayon::prelude::*;
        let d = self.dim;
        let n = x.len() / d;
        if n >= PAIR_PASSES_PARALLEL_FROM {
            // The columns in parallel, each its entries below the diagonal (contiguous in
            // memory), then the upper triangle mirrored: the same weights as below.
            a.as_mut_slice()
                .par_chunks_mut(n)
                .enumerate()
                .for_each(|(j, column)| {
                    column[j] = 0.0;
                    let xj = &x[j * d..(j + 1) * d];
                    for (i, entry) in column.iter_mut().enumerate().skip(j + 1) {
                        *entry = self.weight(xj, &x[i * d..(i + 1) * d]);
                    }
                });
            crate::model::spectrum::mirror_lower(a);
            return;
        }
        for i in 0..n {
            a[(i, i)] = 0.0;
            for j in (i + 1)..n {
                let w = self.weight(&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
                a[(i, j)] = w;
                a[(j, i)] = w;
            }
        }
    }

    /// The matrix whose spectrum is controlled ([`NetworkModel::matrix`]): the adjacency
    /// matrix, or the Laplacian `L = D − A`.
    ///
    /// Every routine below that takes a matrix `m` expects this one: it reads the weights
    /// off it (`a_ij = m_ij`, or `−m_ij` for the Laplacian).
    pub fn spectral_matrix(&self, x: &[f64]) -> DMatrix<f64> {
        let mut m = DMatrix::zeros(0, 0);
        self.spectral_matrix_into(x, &mut m);
        m
    }

    /// [`NetworkModel::spectral_matrix`] into `m`, whose buffer is reused when it has the
    /// size already: at n = 1000 a fresh 8 MB matrix costs a few milliseconds of page
    /// faults on every call.
    pub(crate) fn spectral_matrix_into(&self, x: &[f64], m: &mut DMatrix<f64>) {
        let n = x.len() / self.dim;
        if m.shape() != (n, n) {
            *m = DMatrix::zeros(n, n);
        }
        self.adjacency_into(x, m);
        if self.matrix == NetworkMatrix::Laplacian {
            for i in 0..n {
                let degree: f64 = m.row(i).sum();
                m.row_mut(i).neg_mut();
                m[(i, i)] = degree;
            }
        }
    }

    /// The weight `a_ij` (`i ≠ j`) of the pair `(i, j)`, read off the spectral matrix `m`.
    #[inline]
    pub fn weight_in(&self, m: &DMatrix<f64>, i: usize, j: usize) -> f64 {
        match self.matrix {
            NetworkMatrix::Adjacency => m[(i, j)],
            NetworkMatrix::Laplacian => -m[(i, j)],
        }
    }

    /// `∂F/∂a_ij` for the pair `(i, j)`, one variable shared by both orders, from
    /// `G = ∂F/∂M` with the `n²` entries of the spectral matrix `M` taken as independent:
    /// `G_ij + G_ji` for `A` (the weight sits at `(i, j)` and `(j, i)`), and
    /// `G_ii + G_jj − G_ij − G_ji` for `L`, where `a_ij` also enters both degrees.
    #[inline]
    pub fn pair_derivative(&self, g: &DMatrix<f64>, i: usize, j: usize) -> f64 {
        match self.matrix {
            NetworkMatrix::Adjacency => g[(i, j)] + g[(j, i)],
            NetworkMatrix::Laplacian => g[(i, i)] + g[(j, j)] - g[(i, j)] - g[(j, i)],
        }
    }

    /// The chain rule from the spectral matrix back to positions.
    ///
    /// Given `G = ∂F/∂M`, the gradient of a cost `F` with respect to the spectral matrix
    /// `M` (`A` or `L`, [`NetworkModel::spectral_matrix`]) taken as `n²` independent
    /// entries (so `G` is symmetric whenever `F` depends on `M` only through a symmetric
    /// function such as a trace or an eigenvalue), returns `∇_x F`.
    ///
    /// Because `a_ij = a_ji` both depend on `x_i`, the `(i, j)` and `(j, i)` entries each
    /// contribute, which is where the paper's factor 2 in Lemma 2 goes:
    /// `∂F/∂x_i = Σ_j 2 G_ij · (−c a_ij) · ∂‖x_i − x_j‖/∂x_i`. For the Laplacian the
    /// pair's factor is `G_ii + G_jj − 2G_ij` instead ([`NetworkModel::pair_derivative`]).
    ///
    /// At non-differentiable points the zero subgradient is used (`sgn 0 = 0` for ℓ1, the
    /// zero direction for coincident robots under ℓ2), so the result is never NaN.
    ///
    /// ```
    /// # use spectral_design::{Metric, NetworkModel};
    /// // F = a_01 + a_10 for two robots: dF/dx_0 = 2 · (-c a_01) · sign(x_0 - x_1).
    /// let m = NetworkModel::new(1, 1.0, Metric::L1).unwrap();
    /// let x = [0.0, 1.0];
    /// let a = m.adjacency(&x);
    /// let g = nalgebra::DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 1.0, 0.0]);
    /// let grad = m.pull_back(&x, &a, &g);
    /// let e = (-1.0f64).exp();
    /// assert!((grad[0] - 2.0 * e).abs() < 1e-15 && (grad[1] + 2.0 * e).abs() < 1e-15);
    /// ```
    pub fn pull_back(&self, x: &[f64], m: &DMatrix<f64>, g: &DMatrix<f64>) -> Vec<f64> {
        use rayon::prelude::*;
        let n = m.nrows();
        if n < PAIR_PASSES_PARALLEL_FROM {
            return self.pull_back_rows(x, m, g, 0..n);
        }
        // Fixed blocks of rows with about equal numbers of pairs, each summed into a
        // vector of its own and the vectors added in block order: the result depends on
        // n alone, not on the threads or on rayon's scheduling.
        let parts: Vec<Vec<f64>> = balanced_row_blocks(n, PULL_BACK_BLOCKS)
            .into_par_iter()
            .map(|rows| self.pull_back_rows(x, m, g, rows))
            .collect();
        let mut parts = parts.into_iter();
        let mut grad = parts.next().unwrap_or_default();
        for part in parts {
            grad.iter_mut().zip(&part).for_each(|(s, p)| *s += p);
        }
        grad
    }

    /// The pair terms of [`NetworkModel::pull_back`] for the pairs `(i, j)`, `i < j`, with
    /// `i` in `rows`.
    fn pull_back_rows(
        &self,
        x: &[f64],
        m: &DMatrix<f64>,
        g: &DMatrix<f64>,
        rows: std::ops::Range<usize>,
    ) -> Vec<f64> {
        let d = self.dim;
        let n = m.nrows();
        let mut grad = vec![0.0; n * d];
        let mut dir = [0.0; 3];
        for i in rows {
            for j in (i + 1)..n {
                // The pair term is shared by i and j with opposite signs, so it is
                // computed once per unordered pair.
                let (xi, xj) = (&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
                let s = -self.c * self.rate_in(m, i, j, xi, xj) * self.pair_derivative(g, i, j);
                self.metric.distance_gradient(xi, xj, &mut dir[..d]);
                for r in 0..d {
                    grad[i * d + r] += s * dir[r];
                    grad[j * d + r] -= s * dir[r];
                }
            }
        }
        grad
    }
}

impl NetworkModel {
    /// The Jacobian of bilinear forms of the spectral matrix `M`, in blocks, one per
    /// coordinate `r`: column `t` of block `E_r` holds `∂(u_tᵀ M w_t)/∂x_pr = −2c E_r[p, t]`,
    /// for the eigenvector columns `V` of `M(x)`, with `(u_t, w_t) = (v_t, v_t)` for the
    /// first `n` columns (so that `∂λ_k/∂x_pr = −2c E_r[p, k]`, from `∂λ_k/∂M = v_k v_kᵀ`)
    /// and `(v_i, v_j)` for each entry `(i, j)` of `pairs` after them (the rows of the
    /// off-diagonal entries `v_iᵀ M v_j`).
    ///
    /// With `B_r[p, q] = a_pq ∂‖x_p − x_q‖/∂x_pr` (antisymmetric, as `D_qp = −D_pq`) and
    /// `∂a_pq/∂x_pr = −c B_r[p, q]`:
    /// - for `A`, `∂(uᵀAw)/∂x_pr = −c [u_p (B_r w)_p + w_p (B_r u)_p]`, so
    ///   `E_r[:, t] = ½ (u ∘ B_r w + w ∘ B_r u)` and the eigenvalue columns are
    ///   `V ∘ (B_r V)`;
    /// - for `L = Σ_{p<q} a_pq (e_p − e_q)(e_p − e_q)ᵀ`,
    ///   `∂(uᵀLw)/∂x_pr = −c Σ_q B_r[p, q] (u_p − u_q)(w_p − w_q)`, so
    ///   `E_r[:, t] = ½ [u ∘ w ∘ (B_r 1) + B_r (u ∘ w)] − ½ (u ∘ B_r w + w ∘ B_r u)`.
    ///
    /// `d` products `B_r V` (and for `L` `d` more, `B_r [V ∘ V | v_i ∘ v_j …]`), `O(d n³)`.
    pub(crate) fn bilinear_jacobian(
        &self,
        x: &[f64],
        m: &DMatrix<f64>,
        v: &DMatrix<f64>,
        pairs: &[(usize, usize)],
        parallelism: crate::model::spectrum::Parallelism,
    ) -> Vec<DMatrix<f64>> {
        let n = m.nrows();
        let columns = n + pairs.len();
        let pair_of = |t: usize| if t < n { (t, t) } else { pairs[t - n] };
        let product_with = crate::model::spectrum::product_with;
        self.weight_directions(x, m, 1.0)
            .iter()
            .map(|br| {
                let bv = product_with(br, v, parallelism);
                let adjacency_part = |p: usize, t: usize| {
                    let (i, j) = pair_of(t);
                    if i == j {
                        v[(p, i)] * bv[(p, i)]
                    } else {
                        0.5 * (v[(p, i)] * bv[(p, j)] + v[(p, j)] * bv[(p, i)])
                    }
                };
                match self.matrix {
                    NetworkMatrix::Adjacency => DMatrix::from_fn(n, columns, adjacency_part),
                    NetworkMatrix::Laplacian => {
                        let products = DMatrix::from_fn(n, columns, |p, t| {
                            let (i, j) = pair_of(t);
                            v[(p, i)] * v[(p, j)]
                        });
                        let spread = product_with(br, &products, parallelism);
                        let degree: Vec<f64> = (0..n).map(|p| br.row(p).sum()).collect();
                        DMatrix::from_fn(n, columns, |p, t| {
                            0.5 * (products[(p, t)] * degree[p] + spread[(p, t)])
                                - adjacency_part(p, t)
                        })
                    }
                }
            })
            .collect()
    }

    /// `scale · a_pq ∂‖x_p − x_q‖/∂x_pr` as one `n × n` matrix per coordinate `r`, the
    /// weights read off the spectral matrix `m`: with `scale = 1` the `B_r` of
    /// [`NetworkModel::bilinear_jacobian`], with `scale = −c` the weight derivatives
    /// `∂a_pq/∂x_pr` of the moment Hessian. Each is antisymmetric
    /// (`∂‖x_q − x_p‖/∂x_q = −∂‖x_p − x_q‖/∂x_p`), so every pair is visited once.
    pub(crate) fn weight_directions(
        &self,
        x: &[f64],
        m: &DMatrix<f64>,
        scale: f64,
    ) -> Vec<DMatrix<f64>> {
        let d = self.dim;
        let n = m.nrows();
        let mut b: Vec<DMatrix<f64>> = (0..d).map(|_| DMatrix::zeros(n, n)).collect();
        let mut dir = [0.0; 3];
        for j in 0..n {
            for i in (j + 1)..n {
                let (xi, xj) = (&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
                self.metric.distance_gradient(xi, xj, &mut dir[..d]);
                let w = scale * self.rate_in(m, i, j, xi, xj);
                for (r, br) in b.iter_mut().enumerate() {
                    br[(i, j)] = w * dir[r];
                    br[(j, i)] = -(w * dir[r]);
                }
            }
        }
        b
    }

    /// The eigenvalue Jacobian in blocks `N_r`, one per coordinate `r`, for the eigenvector
    /// columns `V` of the spectral matrix `m = M(x)`: `∂λ_k/∂x_pr = −2c N_r[p, k]`
    /// (the bilinear-form Jacobian of docs/controller.md without pairs; for `A`, `N_r = V ∘ (B_r V)`
    /// with `B_r[p, q] = a_pq ∂‖x_p − x_q‖/∂x_pr`).
    pub fn eigenvalue_jacobian(
        &self,
        x: &[f64],
        m: &DMatrix<f64>,
        v: &DMatrix<f64>,
    ) -> Vec<DMatrix<f64>> {
        self.bilinear_jacobian(x, m, v, &[], crate::model::spectrum::Parallelism::Auto)
    }
}

/// A formation: `n` robot positions in `R^d`, stored stacked as in the paper,
/// `x = [x_1ᵀ … x_nᵀ]ᵀ`.
///
/// ```
/// use spectral_design::Formation;
/// let f = Formation::from_rows(&[vec![0.0, 0.0], vec![1.0, 0.0]]).unwrap();
/// assert_eq!((f.n(), f.dim()), (2, 2));
/// assert_eq!(f.position(1), &[1.0, 0.0]);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Formation {
    dim: usize,
    coords: Vec<f64>,
}

impl Formation {
    /// A formation from stacked coordinates. Fails on a length that is not a multiple
    /// of `dim`, fewer than two robots, non-finite numbers or a bad dimension.
    ///
    /// ```
    /// # use spectral_design::Formation;
    /// assert!(Formation::new(2, vec![0.0, 0.0, 1.0, 1.0]).is_ok());
    /// assert!(Formation::new(2, vec![0.0, 0.0, 1.0]).is_err());
    /// ```
    pub fn new(dim: usize, coords: Vec<f64>) -> Result<Self, ModelError> {
        if !(1..=3).contains(&dim) {
            return Err(ModelError::Dimension(dim));
        }
        if !coords.len().is_multiple_of(dim) {
            return Err(ModelError::Ragged {
                len: coords.len(),
                dim,
            });
        }
        let n = coords.len() / dim;
        if n < 2 {
            return Err(ModelError::TooFewRobots(n));
        }
        if let Some(k) = coords.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::NonFinite {
                robot: k / dim,
                coordinate: k % dim,
            });
        }
        Ok(Formation { dim, coords })
    }

    /// A formation from one row per robot; every row must have the same length.
    ///
    /// ```
    /// # use spectral_design::Formation;
    /// assert!(Formation::from_rows(&[vec![0.0], vec![1.0, 2.0]]).is_err());
    /// ```
    pub fn from_rows(rows: &[Vec<f64>]) -> Result<Self, ModelError> {
        let dim = rows.first().map_or(0, Vec::len);
        if let Some(i) = rows.iter().position(|r| r.len() != dim) {
            return Err(ModelError::RaggedRow {
                robot: i,
                len: rows[i].len(),
                dim,
            });
        }
        Formation::new(dim, rows.concat())
    }

    /// Number of robots.
    pub fn n(&self) -> usize {
        self.coords.len() / self.dim
    }

    /// Dimension of the space the robots live in.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The stacked coordinates.
    pub fn coords(&self) -> &[f64] {
        &self.coords
    }

    /// Position of robot `i`.
    pub fn position(&self, i: usize) -> &[f64] {
        &self.coords[i * self.dim..(i + 1) * self.dim]
    }

    /// One row per robot, as written in target files.
    pub fn rows(&self) -> Vec<Vec<f64>> {
        self.coords.chunks(self.dim).map(<[f64]>::to_vec).collect()
    }

    /// The closest pair of robots under `metric`: `(distance, i, j)` with `i < j`.
    ///
    /// ```
    /// # use spectral_design::{Formation, Metric};
    /// let f = Formation::new(1, vec![0.0, 3.0, 1.0]).unwrap();
    /// assert_eq!(f.min_distance(Metric::L2), (1.0, 0, 2));
    /// ```
    pub fn min_distance(&self, metric: Metric) -> (f64, usize, usize) {
        min_pair_distance(&self.coords, self.dim, metric)
    }

    /// The first pair of robots at the same position, if any: closer than
    /// [`COINCIDENT`] in ℓ1.
    ///
    /// ```
    /// # use spectral_design::Formation;
    /// assert_eq!(Formation::new(1, vec![0.0, 1.0, 1e-300]).unwrap().coincident_pair(), Some((0, 2)));
    /// assert_eq!(Formation::new(1, vec![0.0, 1.0, 1e-100]).unwrap().coincident_pair(), None);
    /// ```
    pub fn coincident_pair(&self) -> Option<(usize, usize)> {
        let (dist, i, j) = self.min_distance(Metric::L1);
        (dist < COINCIDENT).then_some((i, j))
    }
}

/// Robots closer than this (in ℓ1) are at the same position. Below about 1.5·10⁻¹⁵⁴
/// the squared differences of an ℓ2 distance underflow to zero, so the distance and its
/// gradient vanish: robots 10⁻³⁰⁰ apart had a gradient of exactly zero, and the flow
/// stopped at once as "converged" at eigenvalue error 4.3. Nothing is lost: even at the
/// largest `c`, 10¹⁰⁰, robots 10⁻¹⁵⁰ apart have `c‖x_i − x_j‖ ≤ 10⁻⁵⁰`, a link weight of
/// 1 to the last bit.
pub const COINCIDENT: f64 = 1e-150;

/// The side of the default random start box for `n` robots in `dim` dimensions: the unit
/// square (cube, segment) of the paper, which places 10 robots in it, for up to 10 robots,
/// and beyond that the box that keeps the paper's density of 10 robots per unit volume,
/// `(n/10)^{1/dim}`.
///
/// Why not the unit box for every `n`: 200 robots in the unit square are 0.07 apart on
/// average, five times closer than the paper's. A safety radius of 0.1 then does not fit
/// at all, and at 0.01 each robot has about 70 neighbours within the filter's binding
/// distance, so each of its QPs had thousands of pair rows (100 ms each; a 200-robot
/// pipeline run had not reached t = 0.01 of its flow after 28 s).
///
/// ```
/// use spectral_design::model::network::start_box_side;
/// assert_eq!(start_box_side(7, 2), 1.0);
/// assert!((start_box_side(1000, 2) - 10.0).abs() < 1e-12);
/// assert!((start_box_side(80, 3) - 2.0).abs() < 1e-12);
/// ```
pub fn start_box_side(n: usize, dim: usize) -> f64 {
    (n as f64 / 10.0).powf(1.0 / dim as f64).max(1.0)
}

/// `n` points drawn uniformly from the box `[lo, lo + side)`, coordinate after coordinate
/// from `rng`: the one way random starts are drawn (the paper's unit square, the designer's
/// start boxes, a workspace).
pub(crate) fn uniform_in_box(
    rng: &mut impl rand::Rng,
    n: usize,
    lo: &[f64],
    side: &[f64],
) -> Vec<f64> {
    let d = lo.len();
    (0..n * d)
        .map(|k| lo[k % d] + side[k % d] * rng.random::<f64>())
        .collect()
}

/// The closest pair of robots of stacked positions `x` (`dim` coordinates each) under
/// `metric`: `(distance, i, j)` with `i < j`. For paths, where building a [`Formation`]
/// per state would copy every state.
///
/// ```
/// use spectral_design::model::network::{min_pair_distance, Metric};
/// assert_eq!(min_pair_distance(&[0.0, 3.0, 1.0], 1, Metric::L2), (1.0, 0, 2));
/// ```
pub fn min_pair_distance(x: &[f64], dim: usize, metric: Metric) -> (f64, usize, usize) {
    let n = x.len() / dim;
    let mut best = (f64::INFINITY, 0, 1);
    for i in 0..n {
        for j in (i + 1)..n {
            let dist = metric.distance(&x[i * dim..(i + 1) * dim], &x[j * dim..(j + 1) * dim]);
            if dist < best.0 {
                best = (dist, i, j);
            }
        }
    }
    best
}

/// From this many robots the passes over all pairs (the adjacency matrix,
/// [`NetworkModel::pull_back`]) run on rayon's threads. Each costs `O(n²)`, about 0.4 ms
/// at n = 200 on one thread, and a flow makes one of each per velocity evaluation, beside
/// matrix products that go parallel from the same size
/// ([`crate::model::spectrum::PRODUCT_PARALLEL_FROM`]).
pub(crate) const PAIR_PASSES_PARALLEL_FROM: usize = 128;

/// Row blocks for [`NetworkModel::pull_back`] from [`PAIR_PASSES_PARALLEL_FROM`] on:
/// enough for two to eight threads to share evenly.
const PULL_BACK_BLOCKS: usize = 16;

/// `blocks` consecutive ranges covering `0..n` with about equal numbers of pairs
/// `(i, j)`, `i < j`, for `i` in each (row `i` has `n − 1 − i`).
fn balanced_row_blocks(n: usize, blocks: usize) -> Vec<std::ops::Range<usize>> {
    let total = n * n.saturating_sub(1) / 2;
    let mut out = Vec::with_capacity(blocks);
    let (mut start, mut pairs) = (0, 0);
    for i in 0..n {
        pairs += n - 1 - i;
        if pairs * blocks >= total * (out.len() + 1) && out.len() + 1 < blocks {
            out.push(start..i + 1);
            start = i + 1;
        }
    }
    out.push(start..n);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::spectrum::PARALLEL_FROM;

    /// `n` robots at the paper's density (the default random start).
    fn crowd(n: usize, seed: u64) -> Vec<f64> {
        crate::control::flow::random_start(n, 2, seed)
            .coords()
            .to_vec()
    }

    /// From `PAIR_PASSES_PARALLEL_FROM` the matrix is built a column at a time on several
    /// threads: the same weights, bit for bit, as pair by pair.
    #[test]
    fn the_parallel_adjacency_has_the_pairwise_weights() {
        let n = PAIR_PASSES_PARALLEL_FROM + 13;
        let x = crowd(n, 3);
        for metric in [Metric::L1, Metric::L2] {
            let model = NetworkModel::new(2, 0.8, metric).unwrap();
            let a = model.adjacency(&x);
            for j in 0..n {
                for i in 0..n {
                    let want = if i == j {
                        0.0
                    } else {
                        model.weight(&x[2 * i..2 * i + 2], &x[2 * j..2 * j + 2])
                    };
                    assert_eq!(a[(i, j)], want, "entry ({i}, {j})");
                }
            }
        }
    }

    /// From `PAIR_PASSES_PARALLEL_FROM` the chain rule sums fixed blocks of rows: the single
    /// pass's gradient to rounding (a lost or doubled block would be off by O(1)), and the
    /// same bits on every call.
    #[test]
    fn the_blocked_pull_back_is_the_single_pass() {
        let n = PAIR_PASSES_PARALLEL_FROM + 13;
        let x = crowd(n, 4);
        // Not symmetric: `pull_back` takes the n² entries as independent.
        let g = DMatrix::from_fn(n, n, |i, j| ((7 * i + 3 * j) % 11) as f64 / 11.0 - 0.5);
        for matrix in [NetworkMatrix::Adjacency, NetworkMatrix::Laplacian] {
            let model = NetworkModel::new(2, 1.0, Metric::L2)
                .unwrap()
                .with_matrix(matrix);
            let m = model.spectral_matrix(&x);
            let blocked = model.pull_back(&x, &m, &g);
            let single = model.pull_back_rows(&x, &m, &g, 0..n);
            for (b, s) in blocked.iter().zip(&single) {
                assert!((b - s).abs() <= 1e-10 * (1.0 + s.abs()), "{b} against {s}");
            }
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let again = pool.install(|| model.pull_back(&x, &m, &g));
                assert_eq!(blocked, again, "{threads} threads");
            }
        }
    }

    /// The matrix built into a used buffer (NaN everywhere, as stale as it gets) is the
    /// one built afresh, on both paths and for both matrices: the Laplacian's diagonal
    /// must not keep the last call's degrees.
    #[test]
    fn the_spectral_matrix_overwrites_a_used_buffer() {
        for n in [40, PARALLEL_FROM + 13] {
            let x = crowd(n, 5);
            for matrix in [NetworkMatrix::Adjacency, NetworkMatrix::Laplacian] {
                let model = NetworkModel::new(2, 1.0, Metric::L1)
                    .unwrap()
                    .with_matrix(matrix);
                let mut m = DMatrix::from_element(n, n, f64::NAN);
                model.spectral_matrix_into(&x, &mut m);
                assert_eq!(m, model.spectral_matrix(&x), "{n} robots, {matrix:?}");
            }
        }
    }

    /// The blocks cover the rows in order, with pair counts within one row of even.
    #[test]
    fn row_blocks_are_consecutive_and_balanced() {
        for (n, blocks) in [(613, 16), (1000, 16), (40, 16), (17, 16), (3, 2)] {
            let ranges = balanced_row_blocks(n, blocks);
            assert_eq!(ranges.len(), blocks);
            assert_eq!(ranges[0].start, 0);
            assert_eq!(ranges[blocks - 1].end, n);
            for w in ranges.windows(2) {
                assert_eq!(w[0].end, w[1].start);
            }
            let total = n * (n - 1) / 2;
            for r in &ranges {
                let pairs: usize = r.clone().map(|i| n - 1 - i).sum();
                assert!(
                    pairs <= total / blocks + n,
                    "{n} robots, {blocks} blocks: {r:?}"
                );
            }
        }
    }
}
