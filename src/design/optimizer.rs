//! The optimize stage: find formations whose spectrum matches the target while every pair
//! of robots keeps the target's spacing and every robot stays in its workspace.
//!
//! The problem (`FormationProblem`: spectral cost plus an augmented-Lagrangian term for
//! the constraints) is kept apart from the solver (argmin's L-BFGS with a More–Thuente line
//! search) and from the loop that runs it ([`Designer`]: multi-start, multiplier updates,
//! and Clarabel projections that make each iterate exactly feasible). Large targets and
//! truncated-moment targets take Levenberg–Marquardt instead (`design::levenberg`).
//! docs/optimizer.md explains the methods and why they were chosen.

use std::cell::{Cell, RefCell};
use std::time::Instant;

use argmin::core::{CostFunction, Executor, Gradient, State, TerminationReason, TerminationStatus};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use clarabel::algebra::CscMatrix;
use clarabel::solver::NonnegativeConeT;
use nalgebra::DVector;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

use crate::control::costs::{EigenvalueCost, MomentCost, SpectralCost, evaluate};
use crate::design::levenberg;
use crate::design::realizability::{TargetSpectrum, packing_condition};
use crate::model::error::{SettingError, SpectrumError};
use crate::model::network::{Formation, Metric, NetworkMatrix, NetworkModel, uniform_in_box};
use crate::model::spectrum::Parallelism;
use crate::model::target::{Constraints, Spec, Target};
use crate::model::{qp, spectrum};

/// The step limit of a Levenberg–Marquardt start on moment residuals: their steps can
/// converge only linearly (runs that reached 1e-11 took 300–800 steps), and a step costs
/// the `s` matrix powers, not an eigendecomposition with eigenvectors.
const MOMENT_STEPS: usize = 1000;

/// The step limit of a Levenberg–Marquardt start on eigenvalue residuals: converging runs
/// take 12–60 steps ([`levenberg`]).
const EIGEN_STEPS: usize = 200;

/// The steps each trial order of the gaps gets in the search on a line
/// ([`Designer::gap_search`]) before the most promising one is solved in full: with 3 or 5
/// a 100-robot target took 18–65 s where 8 took 11 s, and 20 was slower again.
const GAP_TRIAL_STEPS: usize = 8;

/// The factor by which an exchange of gaps must lower a start's error to be kept
/// ([`Designer::gap_search`]).
const GAP_GAIN: f64 = 0.9;

/// From this many robots on, targets with a known spectrum and no constraints are
/// designed by Levenberg–Marquardt on the eigenvalue residuals (docs/optimizer.md). Measured
/// on random formations (n robots uniform in a √(n/10) square, 3 targets per size, 16
/// starts): both methods solve every start at n = 20, Levenberg–Marquardt 3× faster; at
/// n = 32 it is 20× faster, and at n = 100 it solves 16 of 16 starts where L-BFGS solves
/// 8–12. Below 32, on the symmetric shipped targets (the hexagon's repeated eigenvalues,
/// the ℓ1 cube) L-BFGS solves more starts (docs/optimizer.md).
pub const LEVENBERG_FROM: usize = 32;

/// From this many robots on, a target with a spacing or a workspace is designed by
/// Levenberg–Marquardt steps projected onto the constraints ([`Designer::run_start`]);
/// below, by L-BFGS on the augmented Lagrangian (docs/optimizer.md, "Large formations
/// with constraints").
pub const CONSTRAINED_LEVENBERG_FROM: usize = NEAR_PAIRS_FROM;

/// From this many robots on, an eigenvalue target's Levenberg–Marquardt start runs its
/// decompositions and products on every thread (LAPACK's on the calling thread), and the
/// starts run one at a time ([`Designer::run`]). This is below the flows'
/// [`crate::model::spectrum::PARALLEL_FROM`]: a design ends at its first success, and two
/// starts side by side share the cores anyway. `optimize --json`, 2 cores, waves of two
/// against one start at a time on both threads: 300 robots 0.92 against 0.58 s (1.64
/// against 0.97 s with a spacing and a workspace), 400 robots 3.56 against 1.54 s (1.64
/// against 0.95 s constrained), 500 robots 8.07 against 4.80 s.
pub const DESIGN_PARALLEL_FROM: usize = 300;

/// The moment that measures the weights alone, as `(k, p)` with
/// `m_k = (2/n) Σ_{i<j} a_ij^p` for every formation: `m_2` of `A` (`p = 2`), or the trace
/// `m_1` of `L` (`p = 1`; the Laplacian's `m_2` mixes degrees and weights). The start boxes
/// and the kicks out of local minima are sized by it.
fn weight_moment(matrix: NetworkMatrix) -> (usize, i32) {
    match matrix {
        NetworkMatrix::Adjacency => (2, 2),
        NetworkMatrix::Laplacian => (1, 1),
    }
}

/// Spectral error at or below which a formation counts as matching the target.
pub const SUCCESS_TOLERANCE: f64 = 1e-8;

/// Spectral error below which the Gauss–Newton polish takes over from L-BFGS.
pub(crate) const POLISH_FROM: f64 = 3e-2;

/// Constraint violation at or below which a formation counts as feasible.
pub const FEASIBILITY_TOLERANCE: f64 = 1e-9;

/// Why the designer cannot run.
#[derive(Debug, Error)]
pub enum DesignError {
    /// The spacing and workspace cannot hold together.
    #[error(
        "infeasible constraints: {n} robots at spacing {spacing} do not fit in the workspace ({detail})"
    )]
    Infeasible {
        /// Robots.
        n: usize,
        /// The spacing.
        spacing: f64,
        /// The packing bound that fails, with its numbers.
        detail: String,
    },
    /// A setting is out of range.
    #[error(transparent)]
    Setting(#[from] SettingError),
    /// The eigenvalue cost on a target without real eigenvalues.
    #[error("the eigenvalue cost needs the full target spectrum")]
    NeedsSpectrum(#[source] SpectrumError),
    /// A moment cost on moments beyond the double range.
    #[error("the moment cost cannot be set up")]
    MomentOverflow(#[from] crate::design::realizability::MomentOverflow),
}

/// Which cost the spectral search minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SearchCost {
    /// `½ Σ (λ_i − λ*_i)²` (default when the spectrum is known).
    Eigen,
    /// The paper's moment cost on `m_1..m_s`.
    Moments,
    /// Relative moment errors.
    Weighted,
}

/// Settings of a design run, validated by their `with_*` builders.
///
/// ```
/// use spectral_design::design::DesignSettings;
/// assert!(DesignSettings::default().with_starts(0).is_err());
/// assert!(DesignSettings::default().with_keep(0).is_err());
/// assert_eq!(DesignSettings::default().with_starts(4).unwrap().starts(), 4);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct DesignSettings {
    starts: usize,
    seed: u64,
    keep: usize,
    cost: Option<SearchCost>,
    max_iters: u64,
    outer_rounds: usize,
    parallelism: Parallelism,
    line_rounds: usize,
}

/// On a line (`d = 1`), when none of a design's starts succeeds, up to this many rounds of
/// as many starts run in all, until one does ([`DesignSettings::with_line_rounds`]). A
/// formation target that meets its own constraints gets its own formation instead
/// ([`DesignReport::certificate`]).
///
/// Why on a line only: there robots cannot pass each other without meeting, so a start
/// keeps its order, and only starts near a right order succeed. Measured on random 1-D
/// Laplacian targets (docs/optimizer.md, "Laplacian targets"): the hardest seen succeeds
/// from 2.5–3% of its starts, so 16 starts miss it about half the time, and 512
/// (32 rounds) with probability below 10⁻⁵. In 2-D and 3-D 16 starts missed none of
/// 1000 random targets, and the rounds would only lengthen runs on targets that are not
/// realizable.
pub const LINE_ROUNDS: usize = 32;

impl Default for DesignSettings {
    fn default() -> Self {
        DesignSettings {
            starts: 16,
            seed: 1,
            keep: 1,
            cost: None,
            max_iters: 400,
            outer_rounds: 6,
            parallelism: Parallelism::Auto,
            line_rounds: LINE_ROUNDS,
        }
    }
}

impl DesignSettings {
    /// Number of random starts (≥ 1).
    pub fn with_starts(mut self, starts: usize) -> Result<Self, DesignError> {
        self.starts = SettingError::at_least("the number of starts", starts, 1)?;
        Ok(self)
    }

    /// On a line, the most rounds of [`DesignSettings::starts`] starts that run while none
    /// succeeds (≥ 1; 1 runs the starts once, as in 2-D and 3-D; default [`LINE_ROUNDS`]),
    /// unless the target's own formation is a certificate ([`DesignReport::certificate`]).
    ///
    /// ```
    /// use spectral_design::design::DesignSettings;
    /// assert!(DesignSettings::default().with_line_rounds(0).is_err());
    /// assert!(DesignSettings::default().with_line_rounds(1).is_ok());
    /// ```
    pub fn with_line_rounds(mut self, rounds: usize) -> Result<Self, DesignError> {
        self.line_rounds = SettingError::at_least("the number of rounds on a line", rounds, 1)?;
        Ok(self)
    }

    /// Seed of the random starts.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Number of distinct solutions to keep (≥ 1).
    pub fn with_keep(mut self, keep: usize) -> Result<Self, DesignError> {
        self.keep = SettingError::at_least("the number of solutions kept", keep, 1)?;
        Ok(self)
    }

    /// The search cost (default: eigenvalues when known, else moments).
    pub fn with_cost(mut self, cost: SearchCost) -> Self {
        self.cost = Some(cost);
        self
    }

    /// How many threads one evaluation's linear algebra may use (default
    /// [`Parallelism::Auto`]).
    pub fn with_parallelism(mut self, parallelism: Parallelism) -> Self {
        self.parallelism = parallelism;
        self
    }

    /// Number of starts.
    pub fn starts(&self) -> usize {
        self.starts
    }
}

/// From this many robots on, a QP over the constraints writes spacing rows only for the
/// pairs near each other ([`ConstraintSet::near`]), and the violation is found with the
/// neighbour index: at 300 robots the n(n − 1)/2 = 44 850 rows of every pair made each
/// projection a QP of 46 000 rows, nearly all of them pairs far beyond the spacing.
pub(crate) const NEAR_PAIRS_FROM: usize = 100;

/// The pairs [`ConstraintSet::near`] keeps: those closer than this many spacings.
const NEAR_REACH: f64 = 3.0;

/// The constraints as smooth functions `g_j(x) ≤ 0`: `r − ‖x_i − x_j‖` for the pairs (every
/// pair, or those of [`ConstraintSet::near`]) and the box faces.
pub(crate) struct ConstraintSet<'a> {
    pub(crate) constraints: &'a Constraints,
    pub(crate) metric: Metric,
    pub(crate) dim: usize,
    pub(crate) n: usize,
    /// The pairs with a spacing row; `None` for every pair.
    pub(crate) pairs: Option<Vec<(usize, usize)>>,
}

impl<'a> ConstraintSet<'a> {
    /// The constraints with a row for every pair.
    pub(crate) fn new(
        constraints: &'a Constraints,
        metric: Metric,
        dim: usize,
        n: usize,
    ) -> ConstraintSet<'a> {
        ConstraintSet {
            constraints,
            metric,
            dim,
            n,
            pairs: None,
        }
    }

    /// The same constraints with spacing rows only for the pairs closer than
    /// [`NEAR_REACH`] spacings at `x`, from [`NEAR_PAIRS_FROM`] robots on (every pair
    /// below). A pair further apart cannot bind in a move of less than a spacing per robot,
    /// and one that does come closer after a longer move is caught by
    /// [`ConstraintSet::violation`], which always sees every pair: [`project`] picks the
    /// pairs again at each of its iterates.
    pub(crate) fn near(&self, x: &[f64]) -> ConstraintSet<'a> {
        let r = self.constraints.spacing;
        let mut near = ConstraintSet::new(self.constraints, self.metric, self.dim, self.n);
        if self.n < NEAR_PAIRS_FROM || r <= 0.0 {
            return near;
        }
        let (d, reach) = (self.dim, NEAR_REACH * r);
        let mut pairs = Vec::new();
        // The index is Euclidean; ℓ1 distances are no shorter, so no ℓ1 pair is missed.
        crate::model::neighbours::for_each_pair_within(x, d, reach, |p, q| {
            let (xp, xq) = (&x[p * d..(p + 1) * d], &x[q * d..(q + 1) * d]);
            if self.metric.distance(xp, xq) < reach {
                pairs.push((p, q));
            }
        });
        near.pairs = Some(pairs);
        near
    }

    pub(crate) fn count(&self) -> usize {
        let pairs = if self.constraints.spacing > 0.0 {
            self.pairs
                .as_ref()
                .map_or(self.n * (self.n - 1) / 2, Vec::len)
        } else {
            0
        };
        let faces = if self.constraints.workspace.is_some() {
            2 * self.n * self.dim
        } else {
            0
        };
        pairs + faces
    }

    /// Calls `visit(j, g_j, ∇g_j as sparse (index, value) pairs)` for every constraint.
    pub(crate) fn for_each(&self, x: &[f64], mut visit: impl FnMut(usize, f64, &[(usize, f64)])) {
        let (d, n) = (self.dim, self.n);
        let mut j = 0;
        let mut grad: Vec<(usize, f64)> = Vec::with_capacity(2 * d);
        let r = self.constraints.spacing;
        let mut pair = |p: usize, q: usize, j: usize| {
            let (xp, xq) = (&x[p * d..(p + 1) * d], &x[q * d..(q + 1) * d]);
            let dist = self.metric.distance(xp, xq);
            let mut dir = [0.0; 3];
            self.metric.distance_gradient(xp, xq, &mut dir[..d]);
            grad.clear();
            for (k, dk) in dir[..d].iter().enumerate() {
                grad.push((p * d + k, -dk));
                grad.push((q * d + k, *dk));
            }
            visit(j, r - dist, &grad);
        };
        if r > 0.0 {
            match &self.pairs {
                None => {
                    for p in 0..n {
                        for q in (p + 1)..n {
                            pair(p, q, j);
                            j += 1;
                        }
                    }
                }
                Some(pairs) => {
                    for &(p, q) in pairs {
                        pair(p, q, j);
                        j += 1;
                    }
                }
            }
        }
        if let Some(w) = &self.constraints.workspace {
            for i in 0..n {
                for k in 0..d {
                    let idx = i * d + k;
                    visit(j, w.min[k] - x[idx], &[(idx, -1.0)]);
                    visit(j + 1, x[idx] - w.max[k], &[(idx, 1.0)]);
                    j += 2;
                }
            }
        }
    }

    /// The largest `g_j(x)` over every constraint, every pair included whatever
    /// [`ConstraintSet::pairs`] holds (0 when all hold).
    pub(crate) fn violation(&self, x: &[f64]) -> f64 {
        let r = self.constraints.spacing;
        if self.n < NEAR_PAIRS_FROM || r <= 0.0 {
            let mut worst: f64 = 0.0;
            self.for_each(x, |_, g, _| worst = worst.max(g));
            return worst;
        }
        // Only pairs closer than r can violate; the faces are as in the set without pairs.
        let near = ConstraintSet {
            pairs: Some(Vec::new()),
            ..ConstraintSet::new(self.constraints, self.metric, self.dim, self.n)
        };
        let mut worst: f64 = 0.0;
        near.for_each(x, |_, g, _| worst = worst.max(g));
        let d = self.dim;
        crate::model::neighbours::for_each_pair_within(x, d, r, |p, q| {
            let dist = self
                .metric
                .distance(&x[p * d..(p + 1) * d], &x[q * d..(q + 1) * d]);
            worst = worst.max(r - dist);
        });
        worst
    }
}

/// The spectral cost plus the augmented-Lagrangian term
/// `(μ/2) Σ_j max(0, g_j + λ_j/μ)²` of the constraints, as an argmin problem.
pub(crate) struct FormationProblem<'a> {
    pub(crate) model: NetworkModel,
    pub(crate) cost: &'a dyn SpectralCost,
    pub(crate) constraints: ConstraintSet<'a>,
    pub(crate) multipliers: Vec<f64>,
    pub(crate) mu: f64,
    pub(crate) evaluations: &'a Cell<u64>,
    pub(crate) calls: Cell<u64>,
    pub(crate) budget: u64,
    pub(crate) best: &'a RefCell<(f64, Vec<f64>)>,
    pub(crate) cache: RefCell<Option<Evaluated>>,
}

/// A point with its value and gradient.
pub(crate) type Evaluated = (Vec<f64>, f64, Vec<f64>);

impl FormationProblem<'_> {
    /// Value and gradient at `x`, computed once per point: argmin asks for the cost and
    /// the gradient separately, and both need the same eigendecomposition.
    fn value_and_gradient(&self, x: &[f64]) -> Result<(f64, Vec<f64>), argmin::core::Error> {
        // argmin runs its line search without an iteration limit; near machine precision
        // a More–Thuente search can cycle, so each L-BFGS run has an evaluation budget.
        // Calls answered from the cache count too: a search that cycles on one point (as
        // it does on an infinite cost) would otherwise never use the budget up.
        self.calls.set(self.calls.get() + 1);
        if self.evaluations.get() >= self.budget || self.calls.get() >= 4 * self.budget {
            return Err(argmin::core::Error::msg("evaluation budget exhausted"));
        }
        if let Some((cx, v, g)) = self.cache.borrow().as_ref()
            && cx.as_slice() == x
        {
            return Ok((*v, g.clone()));
        }
        self.evaluations.set(self.evaluations.get() + 1);
        let e = evaluate(&self.model, x, self.cost);
        let (mut value, mut grad) = (e.value, e.gradient);
        if !self.multipliers.is_empty() {
            let mu = self.mu;
            self.constraints.for_each(x, |j, g, dg| {
                let shifted = g + self.multipliers[j] / mu;
                if shifted > 0.0 {
                    value += 0.5 * mu * shifted * shifted;
                    for &(k, v) in dg {
                        grad[k] += mu * shifted * v;
                    }
                }
            });
        }
        if !value.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            // A target beyond floating point (an eigenvalue of 1e308, say) has no
            // meaningful descent direction: the run ends at its best point so far.
            return Err(argmin::core::Error::msg("the cost is not finite"));
        }
        *self.cache.borrow_mut() = Some((x.to_vec(), value, grad.clone()));
        let mut best = self.best.borrow_mut();
        if value < best.0 {
            *best = (value, x.to_vec());
        }
        Ok((value, grad))
    }
}

impl CostFunction for FormationProblem<'_> {
    type Param = DVector<f64>;
    type Output = f64;

    fn cost(&self, x: &Self::Param) -> Result<f64, argmin::core::Error> {
        Ok(self.value_and_gradient(x.as_slice())?.0)
    }
}

impl Gradient for FormationProblem<'_> {
    type Param = DVector<f64>;
    type Gradient = DVector<f64>;

    fn gradient(&self, x: &Self::Param) -> Result<DVector<f64>, argmin::core::Error> {
        Ok(DVector::from_vec(self.value_and_gradient(x.as_slice())?.1))
    }
}

/// The result of one start.
#[derive(Debug, Clone, Serialize)]
pub struct StartResult {
    /// Index of the start.
    pub start: usize,
    /// Final formation, stacked.
    #[serde(skip)]
    pub x: Vec<f64>,
    /// Largest eigenvalue error (or moment error for a truncated-moment target).
    pub error: f64,
    /// Worst constraint violation.
    pub violation: f64,
    /// Whether error and violation are within [`SUCCESS_TOLERANCE`] and
    /// [`FEASIBILITY_TOLERANCE`].
    pub success: bool,
    /// Cost evaluations (each one eigendecomposition or a few matrix products).
    pub evaluations: u64,
    /// L-BFGS runs that ended in a failed line search (argmin reports these as `Ok`).
    pub line_search_failures: usize,
    /// Wall-clock time of the start.
    pub time_s: f64,
}

impl StartResult {
    /// The order in which starts are preferred: feasible before infeasible, then the
    /// smaller error.
    fn rank(&self) -> (bool, f64) {
        (self.violation > FEASIBILITY_TOLERANCE, self.error)
    }

    /// [`StartResult::rank`] as a total order (errors by `f64::total_cmp`), for sorting.
    fn cmp_rank(&self, other: &Self) -> std::cmp::Ordering {
        let ((a, ea), (b, eb)) = (self.rank(), other.rank());
        a.cmp(&b).then(ea.total_cmp(&eb))
    }
}

/// How far a design run has come, for a progress display
/// ([`Designer::run_with_progress`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DesignProgress {
    /// Starts finished so far.
    pub starts: usize,
    /// How many of them succeeded.
    pub successes: usize,
    /// The smallest spectral error of a finished start (feasible or not), `∞` before any.
    pub best_error: f64,
}

/// The outcome of a design run.
#[derive(Debug, Clone, Serialize)]
pub struct DesignReport {
    /// The check's verdict, upgraded to `realizable` by a certificate.
    pub verdict: crate::design::realizability::Verdict,
    /// Best formation, one row per robot.
    pub formation: Vec<Vec<f64>>,
    /// Its eigenvalues, ascending.
    pub eigenvalues: Vec<f64>,
    /// Target eigenvalues, when known.
    pub target_eigenvalues: Option<Vec<f64>>,
    /// The spectral error of the best formation: `max |λ_i − λ*_i|`, or the largest scaled
    /// moment error `|m_k − m*_k| / max(1, |m*_k|)` for targets without a known spectrum
    /// (see `error_measure`).
    pub max_error: f64,
    /// What `max_error` measures.
    pub error_measure: crate::design::realizability::ErrorMeasure,
    /// When the check proves the target unrealizable: the conditions that fail. The
    /// formation is then the nearest the search found.
    pub unrealizable_because: Vec<String>,
    /// Its moments `m_1..m_n`, as far as they are within the double range
    /// ([`spectrum::finite_moments`]).
    pub moments: Vec<f64>,
    /// Smallest distance between two robots (target metric).
    pub min_distance: f64,
    /// Worst constraint violation.
    pub violation: f64,
    /// Number of starts that ran.
    pub starts: usize,
    /// Whether the run stopped before every requested start ran, after enough successes
    /// (the Levenberg–Marquardt path, [`Designer::run`]).
    pub stopped_early: bool,
    /// Starts that reached the tolerance with every constraint met.
    pub successes: usize,
    /// Whether no start succeeded and the formation is the check's certificate, the
    /// target's own formation (written only then). It is the last of `runs`, not counted
    /// in `starts`.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub certificate: bool,
    /// Cost searched.
    pub cost: SearchCost,
    /// Distinct solutions kept (the best first), one row per robot each.
    pub solutions: Vec<Vec<Vec<f64>>>,
    /// Every start, and last the certificate when it was used.
    pub runs: Vec<StartResult>,
    /// Wall-clock time of the whole run.
    pub time_s: f64,
}

/// Runs the multi-start design for one target.
pub struct Designer<'a> {
    /// The target in search units ([`Designer::SEARCH_C`]).
    target: Target,
    /// Lengths in search units per length in the target's units.
    unit: f64,
    spectrum: &'a TargetSpectrum,
    settings: DesignSettings,
    cost: Box<dyn SpectralCost>,
    kind: SearchCost,
    /// The moments the moment costs match, `m_1..m_s`.
    matched: usize,
}

impl<'a> Designer<'a> {
    /// The decay constants the search runs at. L-BFGS's first step is the raw gradient,
    /// which grows with c: on the hexagon's moments (4 starts, seeds 1–20) every seed
    /// solves the target at c ≤ 1, 14 at c = 2, 6 at c = 3 and none from c = 10 on,
    /// where the step overshoots until every weight underflows (docs/optimizer.md).
    pub const SEARCH_C: std::ops::RangeInclusive<f64> = 0.01..=1.0;

    /// A designer for a target. Fails on infeasible constraints (a spacing that does not
    /// fit in the workspace) and on a cost the target cannot support.
    ///
    /// ```
    /// use spectral_design::{DesignSettings, Designer, Target, TargetSpectrum, Verdict, check};
    /// // Four robots whose network has the spectrum of a unit square's.
    /// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
    ///     "formation": [[0, 0], [1, 0], [0, 1], [1, 1]], "spacing": 0.5}"#).unwrap();
    /// let spectrum = TargetSpectrum::of(&t).unwrap();
    /// let settings = DesignSettings::default().with_starts(4).unwrap().with_seed(7);
    /// let report = Designer::new(&t, &spectrum, settings).unwrap().run(&check(&t));
    /// assert_eq!(report.verdict, Verdict::Realizable);
    /// assert!(report.max_error <= 1e-8 && report.min_distance >= 0.5);
    /// assert_eq!(report.formation.len(), 4);
    /// ```
    pub fn new(
        target: &'a Target,
        spectrum: &'a TargetSpectrum,
        settings: DesignSettings,
    ) -> Result<Designer<'a>, DesignError> {
        let c = &target.constraints;
        if let (Some(w), true) = (&c.workspace, c.spacing > 0.0) {
            let cond = packing_condition(target.n, c.spacing, &w.sides(), target.model.metric);
            if !cond.passed {
                return Err(DesignError::Infeasible {
                    n: target.n,
                    spacing: c.spacing,
                    detail: cond.detail,
                });
            }
        }
        let kind = settings.cost.unwrap_or(if spectrum.eigenvalues.is_some() {
            SearchCost::Eigen
        } else {
            SearchCost::Moments
        });
        let s = target
            .moments_to_match
            .unwrap_or(target.moments_available())
            .min(spectrum.moments.len());
        let sigma = crate::control::costs::moment_scale_for(target.model.matrix, target.n, s);
        let moments = || spectrum.leading_moments(s).map(<[f64]>::to_vec);
        let cost: Box<dyn SpectralCost> = match kind {
            SearchCost::Eigen => Box::new(EigenvalueCost::new(
                spectrum
                    .eigenvalues_or_why()
                    .map_err(DesignError::NeedsSpectrum)?
                    .to_vec(),
            )),
            SearchCost::Moments => Box::new(MomentCost::paper(moments()?).with_scale(sigma)?),
            SearchCost::Weighted => Box::new(
                MomentCost::relative_for(target.model.matrix, moments()?).with_scale(sigma)?,
            ),
        };
        // The spectrum depends on positions only through c·x, so a target can be searched
        // at any scale and scaled back exactly. L-BFGS's first step (the raw gradient) and
        // the absolute tolerances are not scale-free, and they were tuned, and measured,
        // for c of order one: a target whose c lies outside that range is searched in
        // units that bring it to the nearest end.
        let search_c = target
            .model
            .c
            .clamp(*Self::SEARCH_C.start(), *Self::SEARCH_C.end());
        let unit = target.model.c / search_c;
        let mut target = target.clone();
        if unit != 1.0 {
            // Every length of the target scales, the communication range with the rest:
            // left in the target's units it was a range 1/unit times too short in the
            // search, and a target at c = 4 was "met" by a network of range R/4.
            target.model.c = search_c;
            target.model.range = target.model.range.map(|r| r * unit);
            target.constraints.spacing *= unit;
            if let Some(w) = &mut target.constraints.workspace {
                w.min
                    .iter_mut()
                    .chain(w.max.iter_mut())
                    .for_each(|v| *v *= unit);
            }
        }
        Ok(Designer {
            target,
            unit,
            spectrum,
            settings,
            cost,
            kind,
            matched: s,
        })
    }

    fn constraint_set(&self) -> ConstraintSet<'_> {
        ConstraintSet::new(
            &self.target.constraints,
            self.target.model.metric,
            self.target.model.dim,
            self.target.n,
        )
    }

    /// The spectral error of a formation, stacked positions in the target's units
    /// ([`TargetSpectrum::error`]).
    pub fn error(&self, x: &[f64]) -> f64 {
        let scaled: Vec<f64> = x.iter().map(|v| v * self.unit).collect();
        self.search_error(&scaled)
    }

    /// [`Designer::error`] of positions in search units.
    fn search_error(&self, x: &[f64]) -> f64 {
        self.spectrum.error(&spectrum::eigenvalues(
            &self.target.model.spectral_matrix(x),
        ))
    }

    /// Search units back to the target's.
    fn physical(&self, x: &[f64]) -> Vec<f64> {
        if self.unit == 1.0 {
            return x.to_vec();
        }
        x.iter().map(|v| v / self.unit).collect()
    }

    /// The scale of the kicks out of local minima: the typical distance at which the
    /// weight matches the target's root-mean-square weight `√(m_2/(n−1))` (for the
    /// Laplacian its mean weight `m_1/(n−1)`, as `m_1 = (2/n) Σ_{i<j} a_ij`), times 1.5.
    fn kick_side(&self) -> f64 {
        let n = self.target.n;
        let (order, power) = weight_moment(self.target.model.matrix);
        // (n/2) m_k/(n(n−1)/2) is the mean of a_ij^p over the pairs.
        let mean = self.spectrum.moments.get(order - 1).copied().unwrap_or(0.5) / (n - 1) as f64;
        let typical = if power == 2 { mean.sqrt() } else { mean };
        let rms = typical.clamp(1e-6, 0.99);
        1.5 * (-rms.ln()).max(0.1) / self.target.model.c
    }

    /// A random start at the target's density: robots uniform in a box of side `L`, found
    /// by bisection so that the start's second moment `m_2 = (1/n) Σ_{i≠j} a_ij²` equals
    /// the target's (for the Laplacian its trace `m_1 = (1/n) Σ_{i≠j} a_ij`). The start
    /// then has the target's overall density of strong links, and only their arrangement
    /// is left to the search. In a workspace the box's sides are capped at the
    /// workspace's, and the box lies at a uniform random place inside it; a workspace too
    /// small for the target's density is filled whole.
    ///
    /// Why not a fixed box or the whole workspace: a start much denser than the target has
    /// moments, and gradients, orders of magnitude too large, and L-BFGS's first step threw
    /// every robot beyond reach of the others, where the cost is flat (60 robots on a
    /// line, c = 5, moments to m_8: all 512 starts); a start much sparser has no links to
    /// pull on (the hexagon's spectrum in a 100 × 100 workspace: no start of 16).
    /// docs/optimizer.md, "Starts at the target's density", has the measurements.
    fn random_start(&self, index: usize) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.settings.seed);
        rng.set_stream(index as u64);
        let (n, d) = (self.target.n, self.target.model.dim);
        let unit = uniform_in_box(&mut rng, n, &vec![0.0; d], &vec![1.0; d]);
        let model = self.target.model;
        let workspace = self.target.constraints.workspace.as_ref();
        let caps = workspace.map_or(vec![f64::INFINITY; d], |w| w.sides());
        // The pair distances of the unit start and, in a workspace, their coordinate
        // differences, once: only the sides change below.
        let pairs = n * (n - 1) / 2;
        let mut distances = Vec::with_capacity(pairs);
        let mut differences = Vec::with_capacity(if workspace.is_some() { pairs * d } else { 0 });
        for i in 0..n {
            for j in (i + 1)..n {
                let (a, b) = (&unit[i * d..(i + 1) * d], &unit[j * d..(j + 1) * d]);
                distances.push(model.metric.distance(a, b));
                if workspace.is_some() {
                    differences.extend(a.iter().zip(b).map(|(p, q)| (p - q).abs()));
                }
            }
        }
        let (order, power) = weight_moment(model.matrix);
        let rate = power as f64 * model.c;
        let sides_at = |side: f64| -> Vec<f64> { caps.iter().map(|&w| side.min(w)).collect() };
        // `a^power` at a distance: within a communication range with its cutoff, which a
        // box matched to the untruncated weights ignored, so the starts were sparser than
        // the target by the links out of range (10 robots within R = 0.8: no start of 16
        // reached the spectrum of a formation). Without a range the untruncated
        // expression stays, so those boxes keep their bits.
        let weight_power = |dist: f64| -> f64 {
            match model.range {
                None => (-rate * dist).exp(),
                Some(_) => model.weight_at(dist).powi(power),
            }
        };
        let moment_at = |side: f64| -> f64 {
            let sides = sides_at(side);
            let sum: f64 = if sides.iter().all(|&s| s == side) {
                distances.iter().map(|dist| weight_power(side * dist)).sum()
            } else {
                differences
                    .chunks(d)
                    .map(|delta| {
                        let scaled = delta.iter().zip(&sides).map(|(t, s)| t * s);
                        weight_power(model.metric.length(scaled))
                    })
                    .sum()
            };
            2.0 * sum / n as f64
        };
        let want = self.spectrum.moments.get(order - 1).copied().unwrap_or(0.0);
        // The moment falls from n − 1 (side 0) towards its value at the workspace's sides
        // (0 without one); bisect log(side).
        let (mut lo, mut hi) = (-12.0f64, 12.0f64);
        for _ in 0..48 {
            let mid = 0.5 * (lo + hi);
            if moment_at(mid.exp() / model.c) > want {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let sides = sides_at((0.5 * (lo + hi)).exp() / model.c);
        let corner: Vec<f64> = match workspace {
            Some(w) => (0..d)
                .map(|k| w.min[k] + (caps[k] - sides[k]).max(0.0) * rng.random::<f64>())
                .collect(),
            None => vec![0.0; d],
        };
        unit.chunks(d)
            .flat_map(|u| {
                (0..d)
                    .map(|k| corner[k] + sides[k] * u[k])
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// One start: a feasible random start, then rounds of L-BFGS on the augmented
    /// Lagrangian with multiplier updates, each round ended by a Clarabel projection onto
    /// the constraints.
    pub fn run_start(&self, index: usize) -> StartResult {
        self.to_physical(self.search_start(index))
    }

    /// A start's result with its formation and violation in the target's units.
    fn to_physical(&self, mut r: StartResult) -> StartResult {
        r.x = self.physical(&r.x);
        r.violation /= self.unit;
        r
    }

    /// [`Designer::run_start`] in search units: a local search from a random start and,
    /// on a line, the search over the order of the gaps ([`Designer::gap_search`]).
    fn search_start(&self, index: usize) -> StartResult {
        let clock = Instant::now();
        let first = self.local_start(index, clock);
        let line = self.target.model.dim == 1 && self.target.n >= 3;
        if first.success || !line || !first.error.is_finite() {
            return first;
        }
        self.gap_search(first, clock)
    }

    /// On a line, a start that ended in a local minimum moves on by exchanging two
    /// neighbouring gaps between the robots: every exchange (`n − 2` of them) is tried
    /// with [`GAP_TRIAL_STEPS`] Levenberg–Marquardt steps, the one that ends with the
    /// smallest error is solved in full, and it replaces the start's formation if it
    /// lowers the error by a tenth at least ([`GAP_GAIN`]); this repeats while it helps. On a line the residuals are a square system
    /// (`n` eigenvalues, `n − 1` gaps) whose local minima are formations with their gaps
    /// in the wrong order, which no local step leaves: robots cannot pass each other.
    /// The exchange keeps the formation's span and every gap, so a spacing and a
    /// workspace the formation met stay met. docs/optimizer.md, "The order of the gaps",
    /// has the measurements.
    fn gap_search(&self, first: StartResult, clock: Instant) -> StartResult {
        let n = self.target.n;
        let mut best = first;
        let mut evaluations = best.evaluations;
        // Each kept exchange lowers the error by a tenth at least (GAP_GAIN); the cap only
        // bounds the search when a start's error is large.
        for _ in 0..n {
            if best.success {
                break;
            }
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&i, &j| best.x[i].total_cmp(&best.x[j]));
            let positions: Vec<f64> = order.iter().map(|&i| best.x[i]).collect();
            let trials: Vec<StartResult> = (0..n - 2)
                .into_par_iter()
                .map(|k| {
                    // Gaps k and k + 1 change places: robot k + 1 moves to its mirror
                    // image between robots k and k + 2.
                    let mut x = best.x.clone();
                    x[order[k + 1]] = positions[k] + positions[k + 2] - positions[k + 1];
                    self.levenberg_from(x, GAP_TRIAL_STEPS, best.start, clock)
                })
                .collect();
            evaluations += trials.iter().map(|t| t.evaluations).sum::<u64>();
            let Some(trial) = trials
                .into_iter()
                .filter(|t| t.error.is_finite())
                .min_by(|a, b| a.cmp_rank(b))
            else {
                break;
            };
            let solved = self.levenberg_from(trial.x, self.levenberg_steps(), best.start, clock);
            evaluations += solved.evaluations;
            // An exchange must cut the error by a tenth: on a target no formation on the
            // line realizes, exchanges go on finding gains of a percent (28 exchanges
            // from 0.16 to 0.15 on 40 robots), and every start would pay for them.
            let (infeasible, error) = best.rank();
            if solved.rank() >= (infeasible, GAP_GAIN * error) {
                break;
            }
            best = solved;
        }
        best.evaluations = evaluations;
        best.time_s = clock.elapsed().as_secs_f64();
        best
    }

    /// The local search of one start: L-BFGS or Levenberg–Marquardt (or both) from the
    /// random start `index`.
    fn local_start(&self, index: usize, clock: Instant) -> StartResult {
        if !self.uses_levenberg() {
            return self.lbfgs_start(index, clock);
        }
        let first = self.levenberg_start(index, clock);
        if first.success || self.spectrum.eigenvalues.is_some() || self.target.n >= LEVENBERG_FROM {
            return first;
        }
        // Below LEVENBERG_FROM robots a moment start that Levenberg–Marquardt did not
        // solve runs the L-BFGS search as well, from the same random start: there L-BFGS
        // solves some targets that Levenberg–Marquardt does not (a 12-robot Laplacian with
        // a spacing: 16 of 16 starts against 0), while from 32 robots on it solved none
        // that the other missed, and a start of it costs up to seconds (docs/optimizer.md,
        // "Moment targets"). The better of the two is kept.
        let second = self.lbfgs_start(index, clock);
        let evaluations = first.evaluations + second.evaluations;
        let mut kept = if second.rank() < first.rank() {
            second
        } else {
            first
        };
        kept.evaluations = evaluations;
        kept.time_s = clock.elapsed().as_secs_f64();
        kept
    }

    /// A start by L-BFGS on the spectral cost and the augmented Lagrangian, with
    /// projections, polish and kicks ([`Designer::run_start`]).
    fn lbfgs_start(&self, index: usize, clock: Instant) -> StartResult {
        let cs = self.constraint_set();
        let constrained = cs.count() > 0;
        let mut x = self.random_start(index);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.settings.seed ^ 0x5eed);
        rng.set_stream(index as u64);
        if constrained {
            x = project(&cs, &x).unwrap_or(x);
        }
        let mut multipliers = vec![0.0; cs.count()];
        let mut mu = 10.0;
        let mut evaluations = 0;
        let mut line_search_failures = 0;
        let mut best = (f64::INFINITY, f64::INFINITY, x.clone());
        for _ in 0..self.settings.outer_rounds.max(1) {
            let (xn, failed, used) = self.minimise(self.cost.as_ref(), &x, &multipliers, mu);
            evaluations += used;
            line_search_failures += usize::from(failed);
            let xn = if self.search_error(&xn) <= POLISH_FROM {
                let (polished, used) = self.polish(&xn);
                evaluations += used;
                polished
            } else {
                xn
            };
            x = xn;
            if constrained {
                // First-order multiplier update, then exact feasibility by projection.
                cs.for_each(&x, |j, g, _| {
                    multipliers[j] = (multipliers[j] + mu * g).max(0.0);
                });
                if let Some(p) = project(&cs, &x) {
                    x = p;
                }
                mu = (mu * 4.0).min(1e8);
            }
            let error = self.search_error(&x);
            let violation = cs.violation(&x);
            // Feasible beats infeasible; then the smaller error. A point that left the
            // doubles (NaN error, infinite coordinate) is never kept: the report must hold
            // a formation.
            let finite = !error.is_nan() && x.iter().all(|v| v.is_finite());
            if finite
                && (violation > FEASIBILITY_TOLERANCE, error)
                    < (best.1 > FEASIBILITY_TOLERANCE, best.0)
            {
                best = (error, violation, x.clone());
            }
            if error <= SUCCESS_TOLERANCE && violation <= FEASIBILITY_TOLERANCE {
                break;
            }
            if error > POLISH_FROM || (failed && error > SUCCESS_TOLERANCE) {
                // A local minimum (or a kink where two sorted eigenvalues cross, on which
                // the line search gives up): hop to a nearby basin with a random kick of up
                // to a quarter of the kick box per coordinate, from the best point so far.
                let scale = 0.5 * self.kick_side();
                x = best.2.clone();
                for v in x.iter_mut() {
                    *v += scale * (rng.random::<f64>() - 0.5);
                }
            } else if !constrained {
                break;
            }
        }
        let (error, violation, x) = best;
        StartResult {
            start: index,
            x,
            error,
            violation,
            success: error <= SUCCESS_TOLERANCE && violation <= FEASIBILITY_TOLERANCE,
            evaluations,
            line_search_failures,
            time_s: clock.elapsed().as_secs_f64(),
        }
    }

    /// The target's own formation as a successful run (index `index`, in search units),
    /// when it is the check's certificate: a formation target that meets its constraints.
    fn certificate(
        &self,
        check: &crate::design::realizability::CheckReport,
        index: usize,
    ) -> Option<StartResult> {
        let Spec::Formation(f) = &self.target.spec else {
            return None;
        };
        if check.verdict != crate::design::realizability::Verdict::Realizable {
            return None;
        }
        let clock = Instant::now();
        let x: Vec<f64> = f.coords().iter().map(|v| v * self.unit).collect();
        let (error, violation) = (self.search_error(&x), self.constraint_set().violation(&x));
        (error <= SUCCESS_TOLERANCE && violation <= FEASIBILITY_TOLERANCE).then(|| StartResult {
            start: index,
            x,
            error,
            violation,
            success: true,
            evaluations: 1,
            line_search_failures: 0,
            time_s: clock.elapsed().as_secs_f64(),
        })
    }

    /// The parallelism of one eigenvalue start's linear algebra: the setting, with
    /// [`Parallelism::Auto`] from [`DESIGN_PARALLEL_FROM`] robots.
    fn linear_algebra(&self) -> Parallelism {
        match self.settings.parallelism {
            Parallelism::Auto => Parallelism::AutoFrom(DESIGN_PARALLEL_FROM),
            other => other,
        }
    }

    /// Whether the starts run Levenberg–Marquardt. Targets with a known spectrum do from
    /// [`LEVENBERG_FROM`] robots on, and with a spacing or a workspace from
    /// [`CONSTRAINED_LEVENBERG_FROM`]; truncated-moment targets searched by their moments
    /// (the default) do at every size, with constraints or without (docs/optimizer.md,
    /// "Moment targets", says why).
    fn uses_levenberg(&self) -> bool {
        let constrained = self.constraint_set().count() > 0;
        let n = self.target.n;
        match self.spectrum.eigenvalues {
            Some(_) => {
                let from = if constrained {
                    CONSTRAINED_LEVENBERG_FROM
                } else {
                    LEVENBERG_FROM
                };
                self.kind == SearchCost::Eigen && n >= from
            }
            None => self.kind == SearchCost::Moments,
        }
    }

    /// A start by Levenberg–Marquardt ([`levenberg`]) on the eigenvalue residuals, or on
    /// the moment residuals of a truncated-moment target, from a uniform random start
    /// scaled so that its `m_2` matches the target's. With constraints the start and every
    /// trial point are projected onto them ([`project`]).
    fn levenberg_start(&self, index: usize, clock: Instant) -> StartResult {
        let cs = self.constraint_set();
        let mut x0 = self.random_start(index);
        if cs.count() > 0 {
            x0 = project(&cs, &x0).unwrap_or(x0);
        }
        self.levenberg_from(x0, self.levenberg_steps(), index, clock)
    }

    /// The step limit of a Levenberg–Marquardt start on this target's residuals.
    fn levenberg_steps(&self) -> usize {
        match self.spectrum.eigenvalues {
            Some(_) => EIGEN_STEPS,
            None => MOMENT_STEPS,
        }
    }

    /// Levenberg–Marquardt from `x0` for at most `steps` steps, as a start's result
    /// ([`Designer::levenberg_start`]).
    fn levenberg_from(
        &self,
        x0: Vec<f64>,
        steps: usize,
        index: usize,
        clock: Instant,
    ) -> StartResult {
        let cs = self.constraint_set();
        let constrained = cs.count() > 0;
        let feasible = |x: Vec<f64>| {
            if !constrained || cs.violation(&x) <= 0.0 {
                return Some(x);
            }
            let x = self.placed(x);
            if cs.violation(&x) <= 0.0 {
                Some(x)
            } else {
                project(&cs, &x)
            }
        };
        let tolerance = 1e-2 * SUCCESS_TOLERANCE;
        let outcome = match self.spectrum.eigenvalues.as_deref() {
            Some(target) => levenberg::EigenvalueResiduals {
                model: self.target.model,
                target,
            }
            .solve(
                x0.clone(),
                tolerance,
                steps,
                self.linear_algebra(),
                &feasible,
            ),
            // The residuals come from the matrix powers; the error reported is the
            // target's own measure, from the eigenvalues, as for every other start.
            None => levenberg::MomentResiduals {
                model: self.target.model,
                target: &self.spectrum.moments[..self.matched],
            }
            .solve(x0.clone(), tolerance, steps, &feasible)
            .map(|o| levenberg::Outcome {
                error: self.search_error(&o.x),
                ..o
            }),
        };
        let (x, error, evaluations) = match outcome {
            Some(o) => (o.x, o.error, o.evaluations),
            None => (x0, f64::NAN, 1),
        };
        let violation = cs.violation(&x);
        StartResult {
            start: index,
            success: error <= SUCCESS_TOLERANCE && violation <= FEASIBILITY_TOLERANCE,
            x,
            error,
            violation,
            evaluations,
            line_search_failures: 0,
            time_s: clock.elapsed().as_secs_f64(),
        }
    }

    /// `x` translated so that its bounding box is centred in the workspace (the spectrum
    /// does not change). Levenberg–Marquardt's minimum-norm steps never move the
    /// formation as a whole, so without this a formation that meets the spacing but sits
    /// off-centre in a tight box would only be deformed into it by the projection, step
    /// after step: 16 of 16 starts stalled at errors of 1e-3 to 1e-1 on 160 robots in
    /// their own bounding box grown by 0.05 (ℓ1 Laplacian), where without the box 2 of 2
    /// succeeded. Turning ℓ2 formations to the angle at which the box overflows least as
    /// well was tried and dropped: at 1000 robots 1 of 10 starts succeeded (552 s)
    /// against 2 of 2 with the translation alone (docs/optimizer.md).
    fn placed(&self, mut x: Vec<f64>) -> Vec<f64> {
        let Some(w) = &self.target.constraints.workspace else {
            return x;
        };
        let d = self.target.model.dim;
        for k in 0..d {
            let (lo, hi) = x
                .iter()
                .skip(k)
                .step_by(d)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            let shift = 0.5 * (w.min[k] + w.max[k]) - 0.5 * (lo + hi);
            x.iter_mut().skip(k).step_by(d).for_each(|v| *v += shift);
        }
        x
    }

    /// One L-BFGS run of `cost` (plus the augmented-Lagrangian term) from `x`: the best
    /// point, whether the line search failed, and the evaluations used.
    fn minimise(
        &self,
        cost: &dyn SpectralCost,
        x: &[f64],
        multipliers: &[f64],
        mu: f64,
    ) -> (Vec<f64>, bool, u64) {
        let evaluations = Cell::new(0);
        let best_seen = RefCell::new((f64::INFINITY, x.to_vec()));
        let problem = FormationProblem {
            model: self.target.model,
            cost,
            constraints: self.constraint_set(),
            multipliers: multipliers.to_vec(),
            mu,
            evaluations: &evaluations,
            calls: Cell::new(0),
            budget: 4 * self.settings.max_iters,
            best: &best_seen,
            cache: RefCell::new(None),
        };
        let (xn, failed) = lbfgs(problem, x, self.settings.max_iters);
        // A run cut short by its budget still leaves its best point behind.
        let xn = xn.unwrap_or_else(|| best_seen.borrow().1.clone());
        (xn, failed, evaluations.get())
    }

    /// Gauss–Newton on the eigenvalue residuals `r_i = λ_i(x) − λ*_i`, for the last digits
    /// L-BFGS approaches only linearly. Row `i` of the Jacobian is the chain rule applied
    /// to `∂λ_i/∂A = v_i v_iᵀ`. Without constraints the step is the minimum-norm
    /// least-squares solution by SVD (rigid motions make the Jacobian rank-deficient); with
    /// them it is a Clarabel QP, the same least squares subject to the linearised spacing
    /// and box rows ([`constrained_step`]). Steps are halved until the largest residual
    /// drops without adding violation. Returns the polished point (never worse) and the
    /// evaluations used.
    fn polish(&self, x: &[f64]) -> (Vec<f64>, u64) {
        let Some(target) = &self.spectrum.eigenvalues else {
            return (x.to_vec(), 0);
        };
        let model = self.target.model;
        let n = self.target.n;
        let residuals = |x: &[f64]| -> (Vec<f64>, crate::Spectrum, nalgebra::DMatrix<f64>) {
            let a = model.spectral_matrix(x);
            let s = crate::Spectrum::of(&a);
            let r = s.values.iter().zip(target).map(|(l, t)| l - t).collect();
            (r, s, a)
        };
        let worst = max_abs;
        let cs = self.constraint_set();
        let constrained = cs.count() > 0;
        let mut x = x.to_vec();
        let (mut r, mut spec, mut a) = residuals(&x);
        let mut used = 1;
        for _ in 0..12 {
            if worst(&r) <= 1e-14 {
                break;
            }
            let mut jac = nalgebra::DMatrix::zeros(n, x.len());
            for i in 0..n {
                let v = spec.vectors.column(i);
                let g = v * v.transpose();
                for (k, value) in model.pull_back(&x, &a, &g).into_iter().enumerate() {
                    jac[(i, k)] = value;
                }
            }
            let step = if constrained {
                match constrained_step(&cs, &x, &jac, &r) {
                    Some(step) => step,
                    None => break,
                }
            } else {
                let Some(svd) = crate::model::spectrum::bounded_svd(jac) else {
                    break;
                };
                let cutoff = 1e-10 * svd.singular_values.max();
                match svd.solve(&nalgebra::DVector::from_column_slice(&r), cutoff) {
                    Ok(step) => step,
                    Err(_) => break,
                }
            };
            let mut t = 1.0;
            let mut improved = false;
            for _ in 0..6 {
                let trial: Vec<f64> = x.iter().zip(step.iter()).map(|(p, s)| p - t * s).collect();
                let (rt, st, at) = residuals(&trial);
                used += 1;
                if worst(&rt) < worst(&r)
                    && cs.violation(&trial) <= cs.violation(&x).max(FEASIBILITY_TOLERANCE)
                {
                    (x, r, spec, a) = (trial, rt, st, at);
                    improved = true;
                    break;
                }
                t *= 0.5;
            }
            if !improved {
                break;
            }
        }
        (x, used)
    }

    /// Run the starts (in parallel) and collect the report.
    ///
    /// Every start runs below [`LEVENBERG_FROM`] robots on the eigenvalue path, where a
    /// start takes milliseconds. From there on (and at every size on the moment path),
    /// where a start at n = 1000 takes 10–25 s, the starts run in waves of as many as the
    /// rayon pool has threads (one at a time from [`DESIGN_PARALLEL_FROM`] robots on
    /// eigenvalue targets, where a start's linear algebra takes the threads), and the run
    /// stops after the first wave that brings the successes to the number of solutions to
    /// keep. When no start has succeeded, a
    /// formation target that meets its own constraints gets its own formation, the check's
    /// certificate ([`DesignReport::certificate`]). Otherwise, on a line, rounds of as many
    /// starts again follow while none has succeeded ([`LINE_ROUNDS`]), unless the check
    /// proved the target unrealizable. The report's `starts` says how many ran.
    pub fn run(&self, check: &crate::design::realizability::CheckReport) -> DesignReport {
        self.run_with_progress(check, &|_| {})
    }

    /// [`Designer::run`], calling `progress` after every finished start, for a progress
    /// display: on a line the rounds can run for minutes. The calls come from the threads
    /// that ran the starts, one at a time and in the order of their counts; `progress`
    /// should return quickly.
    pub fn run_with_progress(
        &self,
        check: &crate::design::realizability::CheckReport,
        progress: &(dyn Fn(DesignProgress) + Sync),
    ) -> DesignReport {
        let clock = Instant::now();
        let so_far = std::sync::Mutex::new(DesignProgress {
            starts: 0,
            successes: 0,
            best_error: f64::INFINITY,
        });
        let finished = |r: StartResult| {
            // The callback runs under the lock: calls never overlap and arrive in the
            // order of their counts, whichever threads finish the starts.
            let mut p = so_far.lock().unwrap_or_else(|e| e.into_inner());
            p.starts += 1;
            p.successes += usize::from(r.success);
            p.best_error = p.best_error.min(r.error);
            progress(*p);
            drop(p);
            r
        };
        let total = self.settings.starts;
        // Where one start's linear algebra runs on several threads (eigenvalue targets
        // from `DESIGN_PARALLEL_FROM` robots), the starts run one at a time on the calling
        // thread, which decomposes with LAPACK on all of them (`EigenWorkspace`: not from
        // inside a rayon task): the first success, which nearly every large run stops at,
        // comes sooner than from a wave of starts that share the cores. Measured
        // (`optimize --json`, 2 cores): rgg1000 37.6 s against 68.8 s, 600 and 800 robots
        // 8.5 and 28.0 s against 17.9 and 49.6 s, each at half the peak memory. The moment
        // path's powers are sequential: its starts keep the waves. On one thread too, so
        // that the decompositions take the same route, and give the same formation, as on
        // several (`Parallelism::par`).
        let one_at_a_time = self.uses_levenberg()
            && self.spectrum.eigenvalues.is_some()
            && self.linear_algebra().large(self.target.n);
        // From `LEVENBERG_FROM` robots the L-BFGS starts of a constrained target stop early
        // too: a 70-robot target with a tight spacing ran all 16 (4 solved) in 29.8 s, and
        // an 80-robot one 16 of 16 in 18.6 s, for one formation.
        let early = self.uses_levenberg() || self.target.n >= LEVENBERG_FROM;
        let wave = if !early {
            total
        } else if one_at_a_time {
            1
        } else {
            rayon::current_num_threads().max(1)
        };
        let mut runs: Vec<StartResult> = Vec::new();
        let mut next = 0;
        let run_until = |runs: &mut Vec<StartResult>, next: &mut usize, last: usize, keep| {
            while *next < last && runs.iter().filter(|r| r.success).count() < keep {
                let end = (*next + wave).min(last);
                if one_at_a_time {
                    runs.extend((*next..end).map(|i| finished(self.search_start(i))));
                } else {
                    runs.extend(
                        (*next..end)
                            .into_par_iter()
                            .map(|i| finished(self.search_start(i)))
                            .collect::<Vec<_>>(),
                    );
                }
                *next = end;
            }
        };
        run_until(&mut runs, &mut next, total, self.settings.keep);
        // A formation target that meets its own constraints is a solution the check
        // already holds: when no start found one it is the answer, and on a line it
        // spares the rounds below, which took 191 s (496 starts, one success) on 32
        // robots and 251 s on 40 (512 starts, none: best error 3.7e-5).
        let certificate = runs
            .iter()
            .all(|r| !r.success)
            .then(|| self.certificate(check, next))
            .flatten();
        let certified = certificate.is_some();
        runs.extend(certificate);
        if self.target.model.dim == 1
            && check.verdict != crate::design::realizability::Verdict::Unrealizable
        {
            // On a line, more rounds while none succeeds (LINE_ROUNDS says why), unless the
            // check has proved that none can; each start keeps its own index, so a run is
            // reproducible from its seed.
            run_until(&mut runs, &mut next, total * self.settings.line_rounds, 1);
        }
        runs.sort_by_key(|r| r.start);
        // The design is chosen among the starts that one start at a time would have run:
        // a wave runs past the start that ends the search, and how far depends on the
        // thread count. Without this the same seed gave other formations on other
        // machines (rgg200: start 0 alone on one thread, 3.9e-12; starts 0 and 1 on two,
        // and start 1's 2.8e-14 was chosen). Every run is still reported.
        let decisive = if early {
            decisive_starts(&runs, total, self.settings.keep)
        } else {
            runs.len()
        };
        let mut order: Vec<usize> = (0..decisive).collect();
        order.sort_by(|&a, &b| {
            let (ra, rb) = (&runs[a], &runs[b]);
            ra.cmp_rank(rb).then(ra.start.cmp(&rb.start))
        });
        let best = &runs[order[0]];
        let model = self.target.model;
        let d = model.dim;
        let eigenvalues = spectrum::eigenvalues(&model.spectral_matrix(&best.x));
        let formation = Formation::new(d, self.physical(&best.x)).expect("kept starts are finite");
        // The certificate is a run but not a start.
        let starts = runs.len() - usize::from(certified);
        let successes = runs.iter().filter(|r| r.success).count() - usize::from(certified);
        let mut verdict = check.verdict;
        if verdict == crate::design::realizability::Verdict::Unknown && best.success {
            verdict = crate::design::realizability::Verdict::Realizable;
        }
        let mut solutions: Vec<Vec<f64>> = Vec::new();
        for &k in &order {
            if solutions.len() >= self.settings.keep {
                break;
            }
            let r = &runs[k];
            if !(r.success || solutions.is_empty()) {
                continue;
            }
            if solutions.iter().all(|s| !congruent(s, &r.x, d)) {
                solutions.push(r.x.clone());
            }
        }
        let (best_error, best_violation) = (best.error, best.violation / self.unit);
        DesignReport {
            verdict,
            formation: formation.rows(),
            moments: spectrum::finite_moments(&eigenvalues, self.target.n),
            eigenvalues,
            target_eigenvalues: self.spectrum.eigenvalues.clone(),
            max_error: best_error,
            error_measure: self.spectrum.error_measure(),
            unrealizable_because: check
                .checks
                .iter()
                .filter(|c| !c.passed)
                .map(|c| format!("{}: {}", c.name, c.detail))
                .collect(),
            min_distance: formation.min_distance(model.metric).0,
            violation: best_violation,
            starts,
            stopped_early: starts < total,
            certificate: certified,
            successes,
            cost: self.kind,
            solutions: solutions
                .iter()
                .map(|x| self.physical(x).chunks(d).map(<[f64]>::to_vec).collect())
                .collect(),
            runs: runs.into_iter().map(|r| self.to_physical(r)).collect(),
            time_s: clock.elapsed().as_secs_f64(),
        }
    }
}

/// How many of `runs` (sorted by start) a search that stops early would have run had it
/// run one start at a time: up to the `keep`-th success among the first `total` starts,
/// or, when none of those succeeded and the rounds on a line ran, up to the first success
/// after them (the certificate among them); all of them when the search never stopped.
/// Every start's result depends on its index alone, so this prefix, and the design chosen
/// from it, does not depend on how many starts ran at once.
fn decisive_starts(runs: &[StartResult], total: usize, keep: usize) -> usize {
    let mut successes = 0;
    for (k, r) in runs.iter().enumerate() {
        successes += usize::from(r.success);
        let stops = if r.start < total {
            successes >= keep
        } else {
            successes >= 1
        };
        if stops {
            return k + 1;
        }
    }
    runs.len()
}

/// L-BFGS (memory 10) with a More–Thuente line search from `x0`. Returns the best point
/// (`None` when the run ended in an error) and whether the run ended in a line-search
/// failure, which argmin reports as `Ok` with a `SolverExit` status: the status is read,
/// never the `Ok` alone.
pub(crate) fn lbfgs(
    problem: FormationProblem<'_>,
    x0: &[f64],
    max_iters: u64,
) -> (Option<Vec<f64>>, bool) {
    let solver = LBFGS::new(MoreThuenteLineSearch::new(), 10)
        .with_tolerance_grad(1e-14)
        .and_then(|s| s.with_tolerance_cost(0.0))
        .expect("constant tolerances are valid");
    let start = DVector::from_column_slice(x0);
    let result = Executor::new(problem, solver)
        // ½Σ(λ − λ*)² < 1e-20 puts every eigenvalue within 1.5e-10: far inside the 1e-8
        // success tolerance, and above the noise floor where line searches cycle.
        .configure(|state| state.param(start).max_iters(max_iters).target_cost(1e-20))
        .run();
    match result {
        Ok(res) => {
            let failed = matches!(
                res.state.get_termination_status(),
                TerminationStatus::Terminated(TerminationReason::SolverExit(_))
            );
            let x = res.state.get_best_param().map(|p| p.as_slice().to_vec());
            (x, failed)
        }
        Err(_) => (None, true),
    }
}

/// The closest point to `x` that satisfies the constraints, by sequential convex
/// programming: linearise each spacing constraint at the current iterate,
/// `n_ijᵀ(x_i − x_j) ≥ r` with `n_ij` the (sub)gradient of the norm (conservative, since
/// `‖z‖ ≥ n_ijᵀz`), add the box rows, and solve `min ½‖y − x‖²` with Clarabel. `None` when
/// a QP is infeasible or fails.
pub(crate) fn project(cs: &ConstraintSet<'_>, x: &[f64]) -> Option<Vec<f64>> {
    if cs.violation(x) <= 0.0 {
        return Some(x.to_vec());
    }
    let dim = x.len();
    let mut y = x.to_vec();
    // Coincident robots have no direction; nudge them apart deterministically.
    let d = cs.dim;
    for i in 0..cs.n {
        for j in (i + 1)..cs.n {
            if cs
                .metric
                .distance(&y[i * d..(i + 1) * d], &y[j * d..(j + 1) * d])
                == 0.0
            {
                y[j * d] += 1e-6 * (1 + j) as f64;
            }
        }
    }
    for _ in 0..30 {
        let mut rows = qp::Rows::default();
        cs.near(&y).for_each(&y, |_, g, dg| {
            // g(y) + ∇g·(z − y) ≤ 0  ⇔  ∇g·z ≤ ∇g·y − g(y).
            let rhs: f64 = dg.iter().map(|&(k, v)| v * y[k]).sum::<f64>() - g;
            rows.push(dg.iter().copied(), rhs);
        });
        let m = rows.len();
        let (a, b) = rows.into_matrix(dim);
        let p = CscMatrix::identity(dim);
        let q: Vec<f64> = x.iter().map(|v| -v).collect();
        // A failed projection is not an error of the design: the caller keeps the point
        // it had (and its violation is reported).
        y = qp::solve(&p, &q, &a, &b, &[NonnegativeConeT(m)], qp::settings(None)).ok()?;
        if cs.violation(&y) <= FEASIBILITY_TOLERANCE * 1e-3 {
            return Some(y);
        }
    }
    (cs.violation(&y) <= FEASIBILITY_TOLERANCE).then_some(y)
}

/// `‖r‖_∞`, the polish's measure of its residuals (a NaN entry is passed over).
fn max_abs(r: &[f64]) -> f64 {
    r.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// The Gauss–Newton step `δ` (to subtract) that minimises `½‖r − Jδ‖² + (τ/2)‖δ‖²`
/// subject to the constraints linearised at `x`, `g_j(x) + ∇g_j·(−δ) ≤ 0`, by Clarabel.
/// `τ` is a small Levenberg damping for the rigid-motion null space.
fn constrained_step(
    cs: &ConstraintSet<'_>,
    x: &[f64],
    jac: &nalgebra::DMatrix<f64>,
    r: &[f64],
) -> Option<nalgebra::DVector<f64>> {
    let dim = x.len();
    let mut jtj = jac.transpose() * jac;
    let tau = 1e-10 * jtj.diagonal().max().max(1e-300);
    for i in 0..dim {
        jtj[(i, i)] += tau;
    }
    // The QP is solved for z/ρ, ρ = ‖r‖_∞: Clarabel's tolerances are absolute (about
    // 1e-8), and near a solution (residuals of 10⁻⁷, a cost of 10⁻¹⁴) the unscaled QP's
    // "optimal" step was any small step, which never improved the residuals.
    let rho = max_abs(r);
    if !(rho > 0.0 && rho.is_finite()) {
        return None;
    }
    let jtr =
        jac.transpose() * nalgebra::DVector::from_iterator(r.len(), r.iter().map(|v| v / rho));
    // Variable z = −δ/ρ: minimise ½ zᵀ(JᵀJ + τI)z + (Jᵀr/ρ)ᵀz; only the upper triangle of
    // P is read by Clarabel.
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..dim {
        for i in 0..=j {
            if jtj[(i, j)] != 0.0 {
                pi.push(i);
                pj.push(j);
                pv.push(jtj[(i, j)]);
            }
        }
    }
    let p = CscMatrix::new_from_triplets(dim, dim, pi, pj, pv);
    let q: Vec<f64> = jtr.iter().copied().collect();
    let mut rows = qp::Rows::default();
    // g + ∇g·ρz ≤ 0
    cs.near(x)
        .for_each(x, |_, g, dg| rows.push(dg.iter().copied(), -g / rho));
    let m = rows.len();
    let (a, b) = rows.into_matrix(dim);
    // A failed step ends the polish; the point before it is kept.
    let z = qp::solve(&p, &q, &a, &b, &[NonnegativeConeT(m)], qp::settings(None)).ok()?;
    Some(nalgebra::DVector::from_iterator(
        dim,
        z.iter().map(|z| -rho * z),
    ))
}

/// Whether two formations are the same up to a rigid motion and a relabelling, judged by
/// their sorted pairwise Euclidean distances (equal to a relative 1e-6). Rigid motions of
/// ℓ2 and the square's symmetries of ℓ1 preserve these; distinct formations with equal
/// distance multisets (homometric sets) are rare and would be merged.
pub(crate) fn congruent(a: &[f64], b: &[f64], dim: usize) -> bool {
    let distances = |x: &[f64]| {
        let n = x.len() / dim;
        let mut v = Vec::with_capacity(n * (n - 1) / 2);
        for i in 0..n {
            for j in (i + 1)..n {
                v.push(Metric::L2.distance(&x[i * dim..(i + 1) * dim], &x[j * dim..(j + 1) * dim]));
            }
        }
        v.sort_by(f64::total_cmp);
        v
    };
    let (da, db) = (distances(a), distances(b));
    let scale = da.last().copied().unwrap_or(1.0).max(1e-12);
    da.iter()
        .zip(&db)
        .all(|(p, q)| (p - q).abs() <= 1e-6 * scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runs(successes: &[bool]) -> Vec<StartResult> {
        successes
            .iter()
            .enumerate()
            .map(|(start, &success)| StartResult {
                start,
                x: Vec::new(),
                error: if success { 1e-12 } else { 1e-3 },
                violation: 0.0,
                success,
                evaluations: 1,
                line_search_failures: 0,
                time_s: 0.0,
            })
            .collect()
    }

    /// The prefix ends at the start that would have ended a one-at-a-time search, however
    /// far the last wave ran past it.
    #[test]
    fn the_decisive_starts_end_where_one_start_at_a_time_would_stop() {
        // keep 1: the first success; keep 2: the second.
        let r = runs(&[false, true, true, false]);
        assert_eq!(decisive_starts(&r, 16, 1), 2);
        assert_eq!(decisive_starts(&r, 16, 2), 3);
        // Fewer successes than kept among all 16 starts: every start decides.
        let mut r = runs(&[false; 16]);
        r[5].success = true;
        assert_eq!(decisive_starts(&r, 16, 2), 16);
        // None in the first round, so the rounds on a line ran: the first success after
        // them ends the search whatever `keep` is.
        let mut r = runs(&[false; 40]);
        r[33].success = true;
        r[35].success = true;
        assert_eq!(decisive_starts(&r, 16, 3), 34);
        // No success at all: every start.
        assert_eq!(decisive_starts(&runs(&[false; 8]), 4, 1), 8);
    }
}
