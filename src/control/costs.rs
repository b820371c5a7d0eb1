//! Spectral costs and their analytic gradients with respect to robot positions.
//!
//! Every cost here is a function `F(λ)` of the sorted eigenvalues of the network's
//! spectral matrix `M`: the adjacency matrix `A` (the paper's) or the Laplacian `L = D − A`
//! ([`crate::NetworkMatrix`]). That one fact gives one gradient routine for all of them
//! ([`evaluate`]):
//!
//! 1. `∂F/∂M = V diag(∂F/∂λ_i) Vᵀ` (for simple eigenvalues `∂λ_i/∂M = v_i v_iᵀ`);
//! 2. the chain rule through `a_ij(x)` ([`NetworkModel::pull_back`]): `∂F/∂a_ij` is
//!    `2G_ij` for `A` and `G_ii + G_jj − 2G_ij` for `L`, with `G = ∂F/∂M`.
//!
//! For the paper's moment cost this is exactly its Lemma 3,
//! `∂f/∂a_ij = (1/n) Σ_k (m_k − m*_k)[A^{k−1}]_ij`, because
//! `Σ_k w_k A^{k−1} = V diag(Σ_k w_k λ^{k−1}) Vᵀ`: one symmetric eigendecomposition,
//! `O(n³)` whatever the number of moments `s`, where forming the powers `A^{k−1}` would
//! cost `O(s·n³)`. The derivations are in `docs/controller.md`.

use crate::model::error::SettingError;
use nalgebra::DMatrix;

use crate::model::network::{NetworkMatrix, NetworkModel};
use crate::model::spectrum::Spectrum;

/// A cost that depends on a formation only through the sorted eigenvalues of its spectral
/// matrix (adjacency or Laplacian).
///
/// Implementors give the value and the derivative with respect to each eigenvalue;
/// [`evaluate`] turns that into the gradient with respect to positions.
///
/// ```
/// use spectral_design::control::costs::{EigenvalueCost, SpectralCost};
/// let cost = EigenvalueCost::new(vec![-0.5, 0.5]);
/// let mut d = vec![0.0; 2];
/// let f = cost.value_and_derivative(&[-0.4, 0.4], &mut d);
/// assert!((f - 0.01).abs() < 1e-15);
/// assert!((d[0] - 0.1).abs() < 1e-15 && (d[1] + 0.1).abs() < 1e-15);
/// ```
pub trait SpectralCost: Send + Sync {
    /// `F(λ)` for ascending `eigenvalues`, writing `∂F/∂λ_i` into `derivative`.
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64;

    /// `Some(s)` when the cost depends on the spectrum only through the unscaled moments
    /// `m_1..m_s`; then [`SpectralCost::value_and_moment_derivative`] is available and a
    /// few matrix powers can replace the eigendecomposition.
    fn moment_order(&self) -> Option<usize> {
        None
    }

    /// `F` from the unscaled moments `m_1..m_s` (`s` = [`SpectralCost::moment_order`]),
    /// writing `∂F/∂m_k` into `derivative[k-1]`. Only called when `moment_order` is
    /// `Some`.
    fn value_and_moment_derivative(&self, moments: &[f64], derivative: &mut [f64]) -> f64 {
        let _ = (moments, derivative);
        unreachable!("value_and_moment_derivative called on a cost without a moment form")
    }

    /// The diagonal of `∂²F/∂m_k²` at the unscaled moments `m_1..m_s` into `second`, when
    /// the cost is a sum of terms in one moment each (the paper's costs are); `false`
    /// (the default) when it is not, and [`hessian`] is then unavailable for it.
    fn moment_second_derivative(&self, moments: &[f64], second: &mut [f64]) -> bool {
        let _ = (moments, second);
        false
    }

    /// `∂²F/∂λ_i²` at ascending `eigenvalues` into `second`, when the cost is a sum of
    /// terms in one eigenvalue each, `F = Σ f_i(λ_i)` (the eigenvalue cost is); `false`
    /// (the default) otherwise, and [`gauss_newton_hessian`] is then unavailable for it.
    fn eigenvalue_second_derivative(&self, eigenvalues: &[f64], second: &mut [f64]) -> bool {
        let _ = (eigenvalues, second);
        false
    }
}

/// The moments `m_1..m_s` of a spectrum scaled by `1/σ`: `m̃_k = m_k / σ^k`, computed
/// without ever forming `λ^k` unscaled, so they do not overflow for large `n`.
fn scaled_moments(eigenvalues: &[f64], s: usize, sigma: f64) -> Vec<f64> {
    let n = eigenvalues.len() as f64;
    let mut m = vec![0.0; s];
    for &l in eigenvalues {
        let t = l / sigma;
        let mut p = 1.0;
        for mk in m.iter_mut() {
            p *= t;
            *mk += p;
        }
    }
    m.iter_mut().for_each(|v| *v /= n);
    m
}

/// Adds `Σ_k c_k ∂m̃_k/∂λ_i = Σ_k c_k (k/(nσ)) (λ_i/σ)^{k−1}` to `derivative`.
fn add_moment_derivative(eigenvalues: &[f64], c: &[f64], sigma: f64, derivative: &mut [f64]) {
    let n = eigenvalues.len() as f64;
    for (d, &l) in derivative.iter_mut().zip(eigenvalues) {
        let t = l / sigma;
        let mut p = 1.0;
        let mut acc = 0.0;
        for (k, ck) in c.iter().enumerate() {
            acc += ck * (k + 1) as f64 * p;
            p *= t;
        }
        *d += acc / (n * sigma);
    }
}

/// The scale `σ` that keeps the moments of an `n`-robot network finite: 1 (the paper's
/// unscaled moments) when no moment up to order `s` can overflow, else `n − 1`, the bound
/// every `|λ_i|` obeys (`a_ij < 1`).
///
/// ```
/// use spectral_design::control::costs::moment_scale;
/// assert_eq!(moment_scale(7, 7), 1.0);
/// assert_eq!(moment_scale(1000, 1000), 999.0);
/// ```
pub fn moment_scale(n: usize, s: usize) -> f64 {
    moment_scale_for(NetworkMatrix::Adjacency, n, s)
}

/// [`moment_scale`] for the moments of either spectral matrix: the bound is
/// [`NetworkMatrix::spectral_bound`] (`n − 1` for `A`, `n` for `L`).
///
/// ```
/// use spectral_design::control::costs::moment_scale_for;
/// use spectral_design::NetworkMatrix;
/// assert_eq!(moment_scale_for(NetworkMatrix::Laplacian, 1000, 1000), 1000.0);
/// ```
pub fn moment_scale_for(matrix: NetworkMatrix, n: usize, s: usize) -> f64 {
    let bound = matrix.spectral_bound(n);
    if s as f64 * bound.log10() <= 100.0 {
        1.0
    } else {
        bound
    }
}

/// The relative size below which a target moment counts as zero in
/// [`MomentCost::relative`].
const ROUNDING_LEVEL: f64 = 1e-12;

/// The paper's moment cost `f_s = Σ_{k≤s} w_k (m̃_k − m̃*_k)²`, with `w_k = 1/(4k)` and
/// `σ = 1` by default (its eq. (3) and (6)); other weights give the weighted-moments
/// variant.
///
/// ```
/// use spectral_design::control::costs::{MomentCost, SpectralCost};
/// let cost = MomentCost::paper(vec![0.0, 0.25]);
/// let mut d = vec![0.0; 2];
/// // Eigenvalues ±0.6: m_2 = 0.36, f = (1/8)(0.36 − 0.25)².
/// let f = cost.value_and_derivative(&[-0.6, 0.6], &mut d);
/// assert!((f - 0.11f64.powi(2) / 8.0).abs() < 1e-15);
/// assert!(MomentCost::paper(vec![0.0, 0.25]).with_weights(vec![1.0]).is_err());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct MomentCost {
    target: Vec<f64>,
    weights: Vec<f64>,
    sigma: f64,
}

impl MomentCost {
    /// The paper's cost on the target moments `m*_1..m*_s` (unscaled).
    pub fn paper(target: Vec<f64>) -> MomentCost {
        let weights = (1..=target.len()).map(|k| 1.0 / (4.0 * k as f64)).collect();
        MomentCost {
            target,
            weights,
            sigma: 1.0,
        }
    }

    /// Relative moment errors, `w_k = 1/(4k m*_k²)` (`w_1 = 0`, as `m_1 ≡ 0`): the high
    /// moments, dominated by `λ_max^k`, no longer drown the low ones, which carry the small
    /// eigenvalues. The paper's suggested remedy for its neglect of small eigenvalues.
    ///
    /// A target moment at the level of rounding counts as zero, and gets no weight: the
    /// odd moments of a bipartite network are zero, but computed from eigenvalues they come
    /// out as ±10⁻¹⁹, whose weight `1/m*²` of 10³⁷ made the cost rounding noise (found by
    /// the property tests: the powers and eigenvalue routes disagreed by 0.2%). The level
    /// is `10⁻¹²·ρ̂^k`, with `ρ̂ = max_j (m*_{2j})^{1/(2j)}` the spectral radius's estimate
    /// from the even target moments.
    pub fn relative(target: Vec<f64>) -> MomentCost {
        let radius = target
            .iter()
            .enumerate()
            .skip(1)
            .step_by(2)
            .map(|(i, &m)| m.max(0.0).powf(1.0 / (i + 1) as f64))
            .fold(0.0f64, f64::max);
        let weights = target
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let k = (i + 1) as i32;
                if i == 0 || m.abs() <= ROUNDING_LEVEL * radius.powi(k) {
                    0.0
                } else {
                    1.0 / (4.0 * (i + 1) as f64 * m * m)
                }
            })
            .collect();
        MomentCost {
            target,
            weights,
            sigma: 1.0,
        }
    }

    /// [`MomentCost::relative`] for the moments of `matrix`: for the Laplacian the trace
    /// `m_1 = (2/n) Σ_{i<j} a_ij` varies with the formation, so it is matched too, with
    /// `w_1 = 1/(4 m*_1²)`.
    pub fn relative_for(matrix: NetworkMatrix, target: Vec<f64>) -> MomentCost {
        let m1 = target.first().copied().unwrap_or(0.0);
        let mut cost = MomentCost::relative(target);
        if matrix == NetworkMatrix::Laplacian && m1 != 0.0 {
            cost.weights[0] = 1.0 / (4.0 * m1 * m1);
        }
        cost
    }

    /// Replace the weights; one finite, non-negative weight per target moment.
    pub fn with_weights(mut self, weights: Vec<f64>) -> Result<MomentCost, SettingError> {
        if weights.len() != self.target.len() {
            return Err(SettingError::Length {
                name: "the moment weights",
                got: weights.len(),
                expected: self.target.len(),
            });
        }
        for w in &weights {
            SettingError::non_negative("a moment weight", *w)?;
        }
        self.weights = weights;
        Ok(self)
    }

    /// Match the moments of `A/σ` instead of `A` (see [`moment_scale`]); `σ > 0`. The
    /// target moments stay unscaled: they are rescaled here.
    pub fn with_scale(mut self, sigma: f64) -> Result<MomentCost, SettingError> {
        self.sigma = SettingError::positive("the moment scale σ", sigma)?;
        Ok(self)
    }

    /// Number of moments matched.
    pub fn order(&self) -> usize {
        self.target.len()
    }

    /// The scale `σ`.
    pub fn scale(&self) -> f64 {
        self.sigma
    }

    fn scaled_target(&self) -> impl Iterator<Item = f64> + '_ {
        self.target
            .iter()
            .enumerate()
            .map(|(k, m)| m / self.sigma.powi(k as i32 + 1))
    }
}

impl SpectralCost for MomentCost {
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64 {
        let s = self.order();
        let m = scaled_moments(eigenvalues, s, self.sigma);
        let mut c = vec![0.0; s];
        let mut f = 0.0;
        for (k, target) in self.scaled_target().enumerate() {
            let e = m[k] - target;
            f += self.weights[k] * e * e;
            c[k] = 2.0 * self.weights[k] * e;
        }
        derivative.iter_mut().for_each(|d| *d = 0.0);
        add_moment_derivative(eigenvalues, &c, self.sigma, derivative);
        f
    }

    fn moment_order(&self) -> Option<usize> {
        Some(self.order())
    }

    fn value_and_moment_derivative(&self, moments: &[f64], derivative: &mut [f64]) -> f64 {
        let mut f = 0.0;
        let mut scale = 1.0;
        for (k, target) in self.target.iter().enumerate() {
            scale /= self.sigma;
            let e = (moments[k] - target) * scale;
            f += self.weights[k] * e * e;
            derivative[k] = 2.0 * self.weights[k] * e * scale;
        }
        f
    }

    fn moment_second_derivative(&self, _moments: &[f64], second: &mut [f64]) -> bool {
        let mut scale = 1.0;
        for (k, w) in self.weights.iter().enumerate() {
            scale /= self.sigma;
            second[k] = 2.0 * w * scale * scale;
        }
        true
    }
}

/// The paper's barrier `b_s = Σ_{k=2..s} (ε_k/4k)(m̃_k − m̃*_k)^{−2}` (its eq. (7)), which
/// keeps the flow in `F = {x : m_k(x) > m*_k}`. `k = 1` is left out: `m_1 ≡ 0 = m*_1` for
/// every formation, so its term would be `1/0`.
///
/// Along one moment, `f + b` is smallest where `(m_k − m*_k)⁴ = ε_k`, so the flow settles
/// about `ε^{1/4}` above each target moment: the paper's "slightly on the larger side".
///
/// Outside `F` (some `m_k ≤ m*_k`) the value is `+∞` with a zero derivative: the formula
/// `1/e²` is symmetric in `e`, and its mirror image would let a finite step tunnel through
/// the wall.
///
/// ```
/// use spectral_design::control::costs::{Barrier, SpectralCost};
/// let b = Barrier::new(vec![0.0, 0.25], 1e-8).unwrap();
/// let mut d = vec![0.0; 2];
/// let v = b.value_and_derivative(&[-0.6, 0.6], &mut d);
/// assert!((v - 1e-8 / 8.0 / 0.11f64.powi(2)).abs() < 1e-20);
/// assert!(Barrier::new(vec![0.0, 0.25], 0.0).is_err());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Barrier {
    target: Vec<f64>,
    epsilon: f64,
    sigma: f64,
}

impl Barrier {
    /// A barrier on the target moments `m*_1..m*_s` with one constant `ε > 0` for every
    /// order.
    pub fn new(target: Vec<f64>, epsilon: f64) -> Result<Barrier, SettingError> {
        Ok(Barrier {
            target,
            epsilon: SettingError::positive("the barrier constant ε", epsilon)?,
            sigma: 1.0,
        })
    }

    /// Use the moments of `A/σ`, as [`MomentCost::with_scale`].
    pub fn with_scale(mut self, sigma: f64) -> Result<Barrier, SettingError> {
        self.sigma = SettingError::positive("the moment scale σ", sigma)?;
        Ok(self)
    }

    /// The barrier constant `ε`.
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }
}

impl SpectralCost for Barrier {
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64 {
        let s = self.target.len();
        let m = scaled_moments(eigenvalues, s, self.sigma);
        let mut c = vec![0.0; s];
        let mut b = 0.0;
        for k in 2..=s {
            let target = self.target[k - 1] / self.sigma.powi(k as i32);
            let e = m[k - 1] - target;
            if e <= 0.0 {
                // Outside F the barrier is +∞; its mirror image 1/e² is not a barrier.
                derivative.iter_mut().for_each(|d| *d = 0.0);
                return f64::INFINITY;
            }
            let w = self.epsilon / (4.0 * k as f64);
            b += w / (e * e);
            c[k - 1] = -2.0 * w / (e * e * e);
        }
        derivative.iter_mut().for_each(|d| *d = 0.0);
        add_moment_derivative(eigenvalues, &c, self.sigma, derivative);
        b
    }

    fn moment_order(&self) -> Option<usize> {
        Some(self.target.len())
    }

    fn value_and_moment_derivative(&self, moments: &[f64], derivative: &mut [f64]) -> f64 {
        let mut b = 0.0;
        let mut scale = 1.0;
        for (k, target) in self.target.iter().enumerate() {
            scale /= self.sigma;
            derivative[k] = 0.0;
            if k == 0 {
                continue;
            }
            let e = (moments[k] - target) * scale;
            if e <= 0.0 {
                derivative.iter_mut().for_each(|d| *d = 0.0);
                return f64::INFINITY;
            }
            let w = self.epsilon / (4.0 * (k + 1) as f64);
            b += w / (e * e);
            derivative[k] = -2.0 * w / (e * e * e) * scale;
        }
        b
    }

    fn moment_second_derivative(&self, moments: &[f64], second: &mut [f64]) -> bool {
        let mut scale = 1.0;
        for (k, target) in self.target.iter().enumerate() {
            scale /= self.sigma;
            second[k] = 0.0;
            if k == 0 {
                continue;
            }
            let e = (moments[k] - target) * scale;
            if e <= 0.0 {
                return false;
            }
            let w = self.epsilon / (4.0 * (k + 1) as f64);
            second[k] = 6.0 * w / (e * e * e * e) * scale * scale;
        }
        true
    }
}

/// Eigenvalue matching, `½ Σ_i (λ_i − λ*_i)²` over sorted eigenvalues: every eigenvalue
/// counts alike, where the moments favour the large ones.
///
/// ```
/// use spectral_design::control::costs::{EigenvalueCost, SpectralCost};
/// let mut d = vec![0.0; 2];
/// assert_eq!(EigenvalueCost::new(vec![0.5, -0.5]).value_and_derivative(&[-0.5, 0.5], &mut d), 0.0);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct EigenvalueCost {
    target: Vec<f64>,
}

impl EigenvalueCost {
    /// Match the target eigenvalues (sorted here).
    pub fn new(mut target: Vec<f64>) -> EigenvalueCost {
        target.sort_by(f64::total_cmp);
        EigenvalueCost { target }
    }
}

impl SpectralCost for EigenvalueCost {
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64 {
        let mut f = 0.0;
        for ((d, l), t) in derivative.iter_mut().zip(eigenvalues).zip(&self.target) {
            let e = l - t;
            f += 0.5 * e * e;
            *d = e;
        }
        f
    }

    fn eigenvalue_second_derivative(&self, _eigenvalues: &[f64], second: &mut [f64]) -> bool {
        second.fill(1.0);
        true
    }
}

/// The sum of several costs, such as the paper's `f_s + b_s`.
///
/// ```
/// use spectral_design::control::costs::{Barrier, MomentCost, SpectralCost, Sum};
/// let m = vec![0.0, 0.25];
/// let total = Sum::new(vec![
///     Box::new(MomentCost::paper(m.clone())),
///     Box::new(Barrier::new(m, 1e-8).unwrap()),
/// ]);
/// let mut d = vec![0.0; 2];
/// assert!(total.value_and_derivative(&[-0.6, 0.6], &mut d) > 0.0);
/// ```
pub struct Sum {
    parts: Vec<Box<dyn SpectralCost>>,
}

impl Sum {
    /// The sum of `parts`.
    pub fn new(parts: Vec<Box<dyn SpectralCost>>) -> Sum {
        Sum { parts }
    }
}

impl SpectralCost for Sum {
    fn value_and_derivative(&self, eigenvalues: &[f64], derivative: &mut [f64]) -> f64 {
        let mut part = vec![0.0; derivative.len()];
        derivative.iter_mut().for_each(|d| *d = 0.0);
        let mut total = 0.0;
        for p in &self.parts {
            total += p.value_and_derivative(eigenvalues, &mut part);
            derivative.iter_mut().zip(&part).for_each(|(d, q)| *d += q);
        }
        total
    }

    fn moment_order(&self) -> Option<usize> {
        self.parts
            .iter()
            .map(|p| p.moment_order())
            .try_fold(0, |acc, s| s.map(|s| acc.max(s)))
    }

    fn value_and_moment_derivative(&self, moments: &[f64], derivative: &mut [f64]) -> f64 {
        derivative.iter_mut().for_each(|d| *d = 0.0);
        let mut total = 0.0;
        for p in &self.parts {
            let s = p.moment_order().expect("every part has a moment form");
            let mut part = vec![0.0; s];
            total += p.value_and_moment_derivative(&moments[..s], &mut part);
            derivative.iter_mut().zip(&part).for_each(|(d, q)| *d += q);
        }
        total
    }

    fn moment_second_derivative(&self, moments: &[f64], second: &mut [f64]) -> bool {
        second.iter_mut().for_each(|d| *d = 0.0);
        for p in &self.parts {
            let Some(s) = p.moment_order() else {
                return false;
            };
            let mut part = vec![0.0; s];
            if !p.moment_second_derivative(&moments[..s], &mut part) {
                return false;
            }
            second.iter_mut().zip(&part).for_each(|(d, q)| *d += q);
        }
        true
    }
}

/// A cost evaluated at a formation.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The cost.
    pub value: f64,
    /// `∇_x F`, stacked like the positions.
    pub gradient: Vec<f64>,
}

/// Moment costs of order up to this use matrix powers instead of an eigendecomposition:
/// `s − 2` products of `n × n` matrices against one symmetric eigendecomposition and one
/// product `V diag(h) Vᵀ`. Chosen by measurement (docs/performance.md).
#[doc(hidden)] // Public for the route-agreement property test (tests/costs.rs) only.
pub const POWERS_UP_TO: usize = 8;

/// The cost and its gradient with respect to the stacked positions `x`.
///
/// Two routes give the same numbers:
/// - *eigen*: one symmetric eigendecomposition `A = V Λ Vᵀ`, `∂F/∂A = V diag(∂F/∂λ) Vᵀ`;
///   `O(n³)` for every cost and every `s`;
/// - *powers*, for moment costs with `s ≤` [`POWERS_UP_TO`]: `A², …, A^{s−1}`, the moments
///   as traces and `∂F/∂A = Σ_k (∂F/∂m_k)(k/n) A^{k−1}` (the paper's Lemma 3), which is
///   cheaper than the eigendecomposition for so few powers.
///
/// Both end in the same chain rule ([`NetworkModel::pull_back`]).
///
/// ```
/// use spectral_design::control::costs::{evaluate, EigenvalueCost};
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
/// let e = evaluate(&model, &[0.0, 1.0], &EigenvalueCost::new(vec![-0.5, 0.5]));
/// // The weight e^-1 is below the wanted 0.5, so descent (−gradient) pulls them together.
/// assert!(e.gradient[0] < 0.0 && e.gradient[1] > 0.0);
/// ```
pub fn evaluate(model: &NetworkModel, x: &[f64], cost: &dyn SpectralCost) -> Evaluation {
    thread_local! {
        static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::new());
    }
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => evaluate_with(model, x, cost, &mut scratch),
        // A cost that evaluates another one inside: that one gets buffers of its own.
        Err(_) => evaluate_with(model, x, cost, &mut Scratch::new()),
    })
}

/// The `n × n` matrices of one evaluation, kept per thread between calls ([`evaluate`]):
/// at n = 1000 each is 8 MB, and fresh ones cost their page faults on every call
/// (20 ms of a 150 ms gradient, docs/performance.md). They stay allocated until the
/// thread ends, at the size of the thread's last evaluation (the scaled columns at that
/// of its last one through OpenBLAS, [`weighted_outer_into`]).
struct Scratch {
    /// The spectral matrix `M`.
    m: DMatrix<f64>,
    spectrum: Spectrum,
    /// `V`'s columns scaled by `√|h|` ([`weighted_outer_into`]).
    columns: DMatrix<f64>,
    /// `∂F/∂M`.
    g: DMatrix<f64>,
}

impl Scratch {
    fn new() -> Self {
        Scratch {
            m: DMatrix::zeros(0, 0),
            spectrum: Spectrum::empty(),
            columns: DMatrix::zeros(0, 0),
            g: DMatrix::zeros(0, 0),
        }
    }
}

fn evaluate_with(
    model: &NetworkModel,
    x: &[f64],
    cost: &dyn SpectralCost,
    scratch: &mut Scratch,
) -> Evaluation {
    let Scratch {
        m,
        spectrum,
        columns,
        g,
    } = scratch;
    model.spectral_matrix_into(x, m);
    let value = match cost.moment_order() {
        Some(s) if s <= POWERS_UP_TO => {
            let (value, powers_g) = by_powers(m, s, cost);
            *g = powers_g;
            value
        }
        _ => by_eigendecomposition_into(m, cost, spectrum, columns, g),
    };
    Evaluation {
        value,
        gradient: model.pull_back(x, m, g),
    }
}

/// From this many robots the moment Hessian's matrix products run side by side on
/// rayon's threads ([`hessian`]): below, a task costs more than its product saves.
const HESSIAN_PARALLEL_FROM: usize = 64;

/// `f(0), …, f(count − 1)` in order, on rayon's threads when `parallel`.
fn map_in_order<T: Send>(
    count: usize,
    parallel: bool,
    f: impl Fn(usize) -> T + Sync + Send,
) -> Vec<T> {
    use rayon::prelude::*;
    if parallel {
        (0..count).into_par_iter().map(f).collect()
    } else {
        (0..count).map(f).collect()
    }
}

/// The Hessian `∇²_x F` of a moment cost at stacked positions `x`, in closed form, or
/// `None` when the cost has no moment form with a known second derivative (the
/// eigenvalue cost), its order exceeds [`POWERS_UP_TO`], the model's matrix is the
/// Laplacian (the closed form below is the adjacency matrix's), or `x` is outside its
/// domain (the barrier's `F`). The implicit integrator uses it as its Newton matrix; its
/// derivation is in docs/controller.md. With `G = ∂F/∂A = Σ_k φ_k (k/n) A^{k−1}` and
/// `g_k = ∇_x m_k`,
///
/// `∇²F = Σ_k φ_kk g_k g_kᵀ + Jᵀ (Σ_k φ_k ∇²_A m_k) J + Σ_{i<j} 2G_ij ∇²a_ij`,
///
/// where `J = ∂A/∂x`. A unit direction moves one robot, so `J` maps it to a matrix
/// `E = e_i ωᵀ + ω e_iᵀ` of rank two, and `d(A^{k−1})[E] = Σ_{r+q=k−2} A^r E A^q` is a
/// sum of rank-one terms `(A^r e_i)(A^q ω)ᵀ` that are pulled back without ever being
/// formed: `O(s n²d)` per direction, `O(s n³ d²)` for the whole matrix, where `nd`
/// gradients for finite differences cost `O(s n⁴ d)`.
///
/// ```
/// use spectral_design::control::costs::{evaluate, hessian, MomentCost};
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let x = [0.0, 0.0, 1.0, 0.2, 0.3, 0.9];
/// let cost = MomentCost::paper(vec![0.0, 0.2, 0.05]);
/// let h = hessian(&model, &x, &cost).unwrap();
/// // Column 0 against central differences of the gradient.
/// let step = 1e-6;
/// let (mut p, mut m) = (x, x);
/// p[0] += step;
/// m[0] -= step;
/// let (gp, gm) = (evaluate(&model, &p, &cost).gradient, evaluate(&model, &m, &cost).gradient);
/// for i in 0..6 {
///     assert!((h[(i, 0)] - (gp[i] - gm[i]) / (2.0 * step)).abs() < 1e-6);
/// }
/// ```
// The loops index several arrays by the same robot, coordinate and power at once.
#[allow(clippy::needless_range_loop)]
pub fn hessian(model: &NetworkModel, x: &[f64], cost: &dyn SpectralCost) -> Option<DMatrix<f64>> {
    let s = cost.moment_order()?;
    // The rank-two structure of a robot's move below is the adjacency matrix's; a move
    // changes the Laplacian's diagonal too. Laplacian flows get finite differences.
    // A communication range changes the weights' second derivatives too; truncated
    // flows get finite differences as well.
    if s > POWERS_UP_TO
        || model.matrix != crate::model::network::NetworkMatrix::Adjacency
        || model.range.is_some()
    {
        return None;
    }
    let d = model.dim;
    let a = model.spectral_matrix(x);
    let n = a.nrows();
    let nf = n as f64;
    // powers[r] = A^r, r = 0..s−1 (A is symmetric: triangle products).
    let mut powers: Vec<DMatrix<f64>> = vec![DMatrix::identity(n, n)];
    powers.extend(crate::model::spectrum::matrix_powers(
        &a,
        s.saturating_sub(1),
        true,
    ));
    let m: Vec<f64> = (1..=s).map(|k| powers[k - 1].dot(&a) / nf).collect();
    let mut first = vec![0.0; s];
    let value = cost.value_and_moment_derivative(&m, &mut first);
    let mut second = vec![0.0; s];
    if !value.is_finite() || !cost.moment_second_derivative(&m, &mut second) {
        return None;
    }
    // c_k = φ_k k/n: G = Σ_k c_k A^{k−1}; the first-order term needs it too.
    let c: Vec<f64> = (1..=s).map(|k| first[k - 1] * k as f64 / nf).collect();
    let mut g = DMatrix::zeros(n, n);
    for k in 1..=s {
        g.zip_apply(&powers[k - 1], |gij, pij| *gij += c[k - 1] * pij);
    }
    // W_r[i, j] = ∂a_ij/∂x_ir = −c a_ij u_ij,r, with u_ij = ∂‖x_i − x_j‖/∂x_i.
    let w = model.weight_directions(x, &a, -model.c);
    let nd = n * d;
    let mut h = DMatrix::zeros(nd, nd);
    // Σ_k φ_kk g_k g_kᵀ, g_k = P((k/n) A^{k−1}).
    for k in 1..=s {
        if second[k - 1] == 0.0 {
            continue;
        }
        // The pull-back is linear: the factor k/n goes into the rank-one update's weight,
        // not into a scaled copy of A^{k−1}.
        let gk = nalgebra::DVector::from_vec(model.pull_back(x, &a, &powers[k - 1]));
        let scale = k as f64 / nf;
        h.ger(second[k - 1] * scale * scale, &gk, &gk, 1.0);
    }
    // The middle term. Moving robot i along coordinate r perturbs A by a rank-two E, and
    // with α_p = A^p e_i, β_p = A^p ω (ω = row i of W_r) its pull-back is
    // P(D)_(l,ρ) = 2 Σ_k c_k Σ_{p+q=k−2} [α_p,l (W_ρ β_q)_l + β_p,l (W_ρ α_q)_l].
    // Over every i at once these vectors are columns of matrix products: α_p of A^p,
    // β_p of B_{p,r} = A^p W_rᵀ, W_ρ α_q of E_{q,ρ} = W_ρ A^q and W_ρ β_q of
    // C_{q,ρ,r} = W_ρ B_{q,r}. So the whole term is O(s d²) matrix products and
    // Hadamard sums, where direction by direction it was O(s d n²) scalar work per
    // direction (ten times slower at n = 200).
    let orders = s.saturating_sub(1);
    let product_t = crate::model::spectrum::product_transposed;
    let symmetric = crate::model::spectrum::symmetric_product;
    // The products are independent: from HESSIAN_PARALLEL_FROM robots they run side by
    // side on rayon's threads, and the result is the same bits on any number of them
    // (a product splits its output among threads, never a sum).
    let parallel = n >= HESSIAN_PARALLEL_FROM;
    // b[r][p] = B_{p,r} = A^p W_rᵀ. B_{0,r} = W_rᵀ needs no product, and
    // e[ρ][q] = E_{q,ρ} = W_ρ A^q is B_{q,ρ}ᵀ because A^q is symmetric: a transpose
    // where it was a product.
    let later = orders.saturating_sub(1);
    let mut products = map_in_order(d * later, parallel, |t| {
        let (r, p) = (t / later, 1 + t % later);
        product_t(&powers[p], &w[r])
    })
    .into_iter();
    let b: Vec<Vec<DMatrix<f64>>> = w
        .iter()
        .map(|w_r| {
            let first = (orders > 0).then(|| w_r.transpose());
            first
                .into_iter()
                .chain(products.by_ref().take(later))
                .collect()
        })
        .collect();
    let e: Vec<Vec<DMatrix<f64>>> = b
        .iter()
        .map(|b_r| b_r.iter().map(|m| m.transpose()).collect())
        .collect();
    // The middle term is symmetric, so S for the directions (ρ, r) is S for (r, ρ)
    // transposed: only the pairs r ≤ ρ are summed.
    let pairs: Vec<(usize, usize)> = (0..d)
        .flat_map(|r| (r..d).map(move |rho| (r, rho)))
        .collect();
    // S[l, i] for the pair of directions (r, ρ), as the loop below defines it.
    let sums = map_in_order(pairs.len(), parallel, |t| {
        let (r, rho) = pairs[t];
        let (b_r, e_rho) = (&b[r], &e[rho]);
        // C_{q,ρ,r} = W_ρ B_{q,r} = E_{q,ρ} W_rᵀ, symmetric when ρ = r.
        let c_q: Vec<DMatrix<f64>> = e_rho
            .iter()
            .map(|eq| {
                if r == rho {
                    symmetric(eq, &w[r])
                } else {
                    product_t(eq, &w[r])
                }
            })
            .collect();
        // S[l, i] = Σ_k 2c_k Σ_{p+q=k−2} (A^p ∘ C_q + B_p ∘ E_q)[l, i].
        let mut sum = DMatrix::<f64>::zeros(n, n);
        for k in 2..=s {
            let ck = 2.0 * c[k - 1];
            if ck == 0.0 {
                continue;
            }
            for p in 0..=(k - 2) {
                let q = k - 2 - p;
                let (ap, cq, bp, eq) = (
                    powers[p].as_slice(),
                    c_q[q].as_slice(),
                    b_r[p].as_slice(),
                    e_rho[q].as_slice(),
                );
                for (t, out) in sum.as_mut_slice().iter_mut().enumerate() {
                    *out += ck * (ap[t] * cq[t] + bp[t] * eq[t]);
                }
            }
        }
        sum
    });
    for (&(r, rho), sum) in pairs.iter().zip(&sums) {
        for i in 0..n {
            for l in 0..n {
                let v = sum[(l, i)];
                h[(l * d + rho, i * d + r)] += v;
                if r != rho {
                    h[(i * d + r, l * d + rho)] += v;
                }
            }
        }
    }
    add_weight_curvature(model, x, &a, &g, &mut h);
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// Adds `Σ_{i<j} (∂F/∂a_ij) ∇²a_ij` to `h` (`∂F/∂a_ij = 2G_ij` for `A`,
/// [`NetworkModel::pair_derivative`]): the part of `∇²F` that comes from the curvature of
/// the weights `a_ij(x)` themselves, for any cost with `G = ∂F/∂M`; `a` is the spectral
/// matrix.
fn add_weight_curvature(
    model: &NetworkModel,
    x: &[f64],
    a: &DMatrix<f64>,
    g: &DMatrix<f64>,
    h: &mut DMatrix<f64>,
) {
    let d = model.dim;
    let n = a.nrows();
    let mut dir = [0.0; 3];
    // Blocks [[M, −M], [−M, M]] with
    // M = c² a uuᵀ − c a ∂u/∂x_i, ∂u/∂x_i = (I − uuᵀ)/‖x_i − x_j‖ for ℓ2, 0 for ℓ1.
    for i in 0..n {
        for j in (i + 1)..n {
            let (xi, xj) = (&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d]);
            model.metric.distance_gradient(xi, xj, &mut dir[..d]);
            let aij = model.weight_in(a, i, j);
            let weight = model.pair_derivative(g, i, j);
            let dist = model.metric.distance(xi, xj);
            for p in 0..d {
                for q in 0..d {
                    let mut mpq = model.c * model.c * aij * dir[p] * dir[q];
                    if model.metric == crate::model::network::Metric::L2 && dist > 0.0 {
                        let identity = if p == q { 1.0 } else { 0.0 };
                        mpq -= model.c * aij * (identity - dir[p] * dir[q]) / dist;
                    }
                    let v = weight * mpq;
                    h[(i * d + p, i * d + q)] += v;
                    h[(j * d + p, j * d + q)] += v;
                    h[(i * d + p, j * d + q)] -= v;
                    h[(j * d + p, i * d + q)] -= v;
                }
            }
        }
    }
}

/// A Newton matrix for costs that are sums over single eigenvalues, `F = Σ f_i(λ_i)`
/// (the eigenvalue cost), where [`hessian`] has no closed form: the Gauss–Newton part
/// `Jᵀ diag(f'') J` with `J = ∂λ/∂x` (rows from the eigenvectors,
/// [`NetworkModel::eigenvalue_jacobian`]) plus the weights' own curvature
/// `Σ_{i<j} 2G_ij ∇²a_ij`. Left out is the eigenvalues' curvature,
/// `Σ_{i≠j} (f'_i − f'_j)/(λ_i − λ_j) (v_iᵀ E v_j)²` per direction, which costs `O(n⁴d²)`
/// and vanishes where the flow ends (`f' = 0` there). An implicit integrator only needs
/// its Newton matrix to be close: with this one a 200-robot eigenvalue flow needs no
/// finite-difference Jacobian, which cost `nd` gradients each. `None` for other costs
/// and outside the cost's domain.
///
/// ```
/// use spectral_design::control::costs::{gauss_newton_hessian, EigenvalueCost};
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let x = [0.0, 0.0, 1.0, 0.2, 0.3, 0.9];
/// let l = spectral_design::model::spectrum::eigenvalues(&model.adjacency(&x));
/// // At the target the left-out term is zero: the matrix is the exact Hessian, JᵀJ.
/// let h = gauss_newton_hessian(&model, &x, &EigenvalueCost::new(l)).unwrap();
/// assert!((&h - h.transpose()).amax() < 1e-12 && h[(0, 0)] > 0.0);
/// ```
pub fn gauss_newton_hessian(
    model: &NetworkModel,
    x: &[f64],
    cost: &dyn SpectralCost,
) -> Option<DMatrix<f64>> {
    let a = model.spectral_matrix(x);
    let n = a.nrows();
    let d = model.dim;
    let spectrum = Spectrum::of(&a);
    let l = spectrum.values.as_slice();
    let (mut first, mut second) = (vec![0.0; n], vec![0.0; n]);
    let value = cost.value_and_derivative(l, &mut first);
    if !value.is_finite() || !cost.eigenvalue_second_derivative(l, &mut second) {
        return None;
    }
    let g = weighted_outer(&spectrum.vectors, &first);
    // J[k, (q, r)] = −2c N_r[q, k], so (JᵀDJ)[(q, r), (q', r')] = 4c² (N_r D N_r'ᵀ)[q, q'].
    let blocks = model.eigenvalue_jacobian(x, &a, &spectrum.vectors);
    let scale = 4.0 * model.c * model.c;
    let mut h = DMatrix::zeros(n * d, n * d);
    for (r, nr) in blocks.iter().enumerate() {
        let mut weighted = nr.clone();
        for (k, fk) in second.iter().enumerate() {
            weighted.column_mut(k).scale_mut(scale * fk);
        }
        for (rr, nrr) in blocks.iter().enumerate() {
            let part = crate::model::spectrum::product_transposed(&weighted, nrr);
            for q2 in 0..n {
                for q in 0..n {
                    h[(q * d + r, q2 * d + rr)] = part[(q, q2)];
                }
            }
        }
    }
    add_weight_curvature(model, x, &a, &g, &mut h);
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// The moments `m_1..m_s` of the spectral matrix at stacked positions `x` and their
/// gradients `∇_x m_k`, by the same two routes as [`evaluate`]: `∂m_k/∂M = (k/n) M^{k−1}`
/// from the powers up to [`POWERS_UP_TO`] moments, `(k/n) V diag(λ^{k−1}) Vᵀ` beyond.
///
/// ```
/// use spectral_design::control::costs::moment_gradients;
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
/// let (m, g) = moment_gradients(&model, &[0.0, 1.0], 2);
/// // m_2 = 2a²/2 = e^-2, and moving robot 1 away (+x) lowers it at the rate 2e^-2.
/// let e2 = (-2.0f64).exp();
/// assert!((m[1] - e2).abs() < 1e-15 && (g[1][1] + 2.0 * e2).abs() < 1e-15);
/// ```
pub fn moment_gradients(model: &NetworkModel, x: &[f64], s: usize) -> (Vec<f64>, Vec<Vec<f64>>) {
    let a = model.spectral_matrix(x);
    let n = a.nrows();
    let nf = n as f64;
    let derivatives: Vec<DMatrix<f64>> = if s <= POWERS_UP_TO {
        let mut power = DMatrix::identity(n, n);
        let mut out = Vec::with_capacity(s);
        for k in 1..=s {
            if k > 1 {
                power = crate::model::spectrum::product(&power, &a);
            }
            out.push(&power * (k as f64 / nf));
        }
        out
    } else {
        let spectrum = Spectrum::of(&a);
        (1..=s)
            .map(|k| {
                let h: Vec<f64> = spectrum
                    .values
                    .iter()
                    .map(|l| k as f64 * l.powi(k as i32 - 1) / nf)
                    .collect();
                weighted_outer(&spectrum.vectors, &h)
            })
            .collect()
    };
    let gradients = derivatives
        .iter()
        .map(|g| model.pull_back(x, &a, g))
        .collect();
    (crate::model::spectrum::moments_of_matrix(&a, s), gradients)
}

/// `(F, ∂F/∂M)` through one symmetric eigendecomposition of the spectral matrix `M`.
#[doc(hidden)] // Public for the route-agreement property test only.
pub fn by_eigendecomposition(a: &DMatrix<f64>, cost: &dyn SpectralCost) -> (f64, DMatrix<f64>) {
    let mut g = DMatrix::zeros(0, 0);
    let value = by_eigendecomposition_into(
        a,
        cost,
        &mut Spectrum::empty(),
        &mut DMatrix::zeros(0, 0),
        &mut g,
    );
    (value, g)
}

/// [`by_eigendecomposition`] with its buffers passed in: `∂F/∂M` into `g`.
fn by_eigendecomposition_into(
    a: &DMatrix<f64>,
    cost: &dyn SpectralCost,
    spectrum: &mut Spectrum,
    columns: &mut DMatrix<f64>,
    g: &mut DMatrix<f64>,
) -> f64 {
    spectrum.recompute(a);
    let mut h = vec![0.0; a.nrows()];
    let value = cost.value_and_derivative(spectrum.values.as_slice(), &mut h);
    weighted_outer_into(&spectrum.vectors, &h, columns, g);
    value
}

/// `(F, ∂F/∂M)` for a moment cost through the powers `M^0..M^{s−1}` of the spectral
/// matrix `M` (`A` or `L`).
#[doc(hidden)] // Public for the route-agreement property test only.
pub fn by_powers(a: &DMatrix<f64>, s: usize, cost: &dyn SpectralCost) -> (f64, DMatrix<f64>) {
    let n = a.nrows();
    let nf = n as f64;
    // powers[j] = A^(j+1) for j + 1 ≤ max(1, s − 1); m_k = tr(A^k)/n = ⟨A^{k−1}, A⟩/n.
    let powers = crate::model::spectrum::matrix_powers(a, s.saturating_sub(1).max(1), true);
    let mut m = vec![0.0; s];
    for (k, mk) in m.iter_mut().enumerate() {
        *mk = match k {
            // tr(A) = 0; tr(L) = Σ degrees.
            0 => a.trace() / nf,
            _ => powers[k - 1].dot(a) / nf,
        };
    }
    let mut dm = vec![0.0; s];
    let value = cost.value_and_moment_derivative(&m, &mut dm);
    let mut g = DMatrix::identity(n, n) * (dm[0] / nf);
    for k in 2..=s {
        let coefficient = dm[k - 1] * k as f64 / nf;
        g.zip_apply(&powers[k - 2], |gij, pij| *gij += coefficient * pij);
    }
    (value, g)
}

use crate::model::spectrum::{weighted_outer, weighted_outer_into};
