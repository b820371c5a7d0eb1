//! The algebraic-connectivity designer: formations that maximize `λ_2` of the weighted
//! Laplacian `L(x)`, `a_ij = exp(−c‖x_i − x_j‖)`, with every pair at least the spacing
//! apart and, when given, every robot in the workspace box.
//!
//! The method is Kim and Mesbahi's (*On maximizing the second smallest eigenvalue of a
//! state-dependent graph Laplacian*, IEEE TAC 51(1), 2006): linearize `L` at the current
//! formation, solve the semidefinite program that maximizes the smallest eigenvalue of
//! the linearized Laplacian on `1^⊥` over a step in a trust region, with the spacing and
//! box constraints linearized conservatively, and accept or shrink as a trust-region
//! method does, judging every step by the exact `λ_2` at the new formation. The starts
//! are the best compact lattice patch at the spacing and seeded random feasible
//! formations; the best result is returned, checked exactly against the constraints.
//! For comparison the report carries the best lattice patch and L-BFGS on a smooth
//! soft-min of the eigenvalues from the same starts. docs/connectivity.md has the
//! derivation and measurements.
//!
//! `λ_2` is invariant under rigid motions (and, without a workspace, so are the
//! constraints), so a maximizer is never unique: the formation returned is one
//! representative, wherever its start and steps put it.
//!
//! ```
//! use spectral_design::design::connectivity::{ConnectivitySettings, maximize_connectivity};
//! use spectral_design::{Constraints, Metric, NetworkModel};
//! let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
//! let constraints = Constraints { spacing: 1.0, workspace: None };
//! let settings = ConnectivitySettings::default().with_random_starts(1).unwrap();
//! let report = maximize_connectivity(&model, 4, &constraints, &settings).unwrap();
//! assert_eq!(report.violation, 0.0);
//! assert!(report.min_distance >= 1.0);
//! assert!(report.algebraic_connectivity >= report.lattice.as_ref().unwrap().algebraic_connectivity);
//! ```

mod lattice;
mod sdp;
mod softmin;

use std::time::Instant;

use clarabel::solver::SolverStatus;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::Serialize;
use thiserror::Error;

pub use lattice::{LatticeKind, LatticePatch};

use crate::design::optimizer::{ConstraintSet, project};
use crate::design::realizability::packing_condition;
use crate::model::error::{ModelError, SettingError};
use crate::model::network::{Formation, Metric, NetworkMatrix, NetworkModel, min_pair_distance};
use crate::model::qp;
use crate::model::spectrum;
use crate::model::target::{Constraints, Workspace};
use sdp::{Linearization, StepConstraints, connectivity};

/// The most robots [`maximize_connectivity`] accepts. The SDP's PSD block is
/// `(n − 1) × (n − 1)`, and Clarabel factors the dense `n(n − 1)/2`-square scaling block
/// of that cone at every interior-point iteration, `O(n⁶)`: docs/connectivity.md measures
/// one SDP at 0.025 s for n = 19, 0.9 s for n = 37 and 15 s for n = 61, where a start of
/// about 20 SDPs takes 5 minutes; the growth (about `n^5.3`) extrapolates to over an hour
/// per start at n = 100.
pub const MAX_ROBOTS: usize = 64;

/// The products `c · spacing` accepted: below, every weight at the spacing is 1 to within
/// the rounding of the changes of `λ_2` a step can make; above, `exp(−c · spacing)`
/// approaches the bottom of the double range.
pub const SCALE_RANGE: std::ops::RangeInclusive<f64> = 1e-6..=600.0;

/// The search runs in units of the spacing, and keeps its iterates this far (relative)
/// inside the constraints: the linearized rows, the projection and the random starts use
/// the spacing `1 + MARGIN` and the workspace shrunk by `MARGIN` (times its scale), so
/// that the solver's tolerance (`1e-10` of a step) and the rounding of the change of units
/// can never put a returned formation outside the exact constraints.
const MARGIN: f64 = 1e-9;

/// The margin a trial point must keep to be accepted: above the rounding of scaling back
/// to the target's units, below [`MARGIN`] so that the projection's results pass.
const ACCEPT_MARGIN: f64 = 1e-11;

/// Trust-region ratio (actual over predicted gain) at or above which a step is accepted.
const ACCEPT_RATIO: f64 = 0.1;

/// Ratio above which a step that reached the trust region's edge doubles the radius.
const GROW_RATIO: f64 = 0.75;

/// Ratio below which an accepted step halves the radius.
const SHRINK_RATIO: f64 = 0.25;

/// The smallest trust-region radius, in units of the spacing: below it the search stops.
const MIN_RADIUS: f64 = 1e-7;

/// The largest trust-region radius, one spacing.
const MAX_RADIUS: f64 = 1.0;

/// Relative tolerance of the active-constraint report: pairs within `1e-6 · spacing` of
/// the spacing, robots within `1e-6 · spacing` of a face.
pub const ACTIVE_TOLERANCE: f64 = 1e-6;

/// Why the designer cannot run.
#[derive(Debug, Error)]
pub enum ConnectivityError {
    /// Fewer than two robots: `λ_2` needs two.
    #[error("the algebraic connectivity needs at least 2 robots, got {0}")]
    TooFewRobots(usize),
    /// More robots than [`MAX_ROBOTS`].
    #[error(
        "at most {max} robots: the SDP's PSD block is (n − 1) × (n − 1) and its cost grows as n⁶, got {n}"
    )]
    TooManyRobots {
        /// Robots asked for.
        n: usize,
        /// [`MAX_ROBOTS`].
        max: usize,
    },
    /// A spacing that is not a finite number > 0.
    #[error(
        "the spacing must be a finite number > 0, got {0}: without it λ_2 grows towards n as the robots gather at one point, and no formation attains it"
    )]
    NoSpacing(f64),
    /// `c · spacing` outside [`SCALE_RANGE`].
    #[error(
        "c · spacing = {0:e} is outside [1e-6, 600]: below, every weight at the spacing is 1 to rounding; above, the weights underflow"
    )]
    Scale(f64),
    /// A workspace or formation of another dimension than the model's.
    #[error("{what} is {got}-dimensional, the model is {expected}-dimensional")]
    Dimension {
        /// What has the wrong dimension.
        what: &'static str,
        /// Its dimension.
        got: usize,
        /// The model's.
        expected: usize,
    },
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
    /// The packing bound passes, but neither a lattice patch nor a random start could be
    /// placed (a workspace packed almost as tightly as the bound allows).
    #[error(
        "no feasible start: no lattice patch fits the workspace and no random start could be placed ({n} robots at spacing {spacing})"
    )]
    NoFeasibleStart {
        /// Robots.
        n: usize,
        /// The spacing.
        spacing: f64,
    },
    /// The step's SDP had no solution ([`connectivity_step`]).
    #[error("the step's SDP ended with status {0}")]
    Solver(String),
    /// A setting out of range.
    #[error(transparent)]
    Setting(#[from] SettingError),
    /// A formation that cannot exist.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Settings of a connectivity design, validated by their `with_*` builders.
///
/// ```
/// use spectral_design::design::connectivity::ConnectivitySettings;
/// let s = ConnectivitySettings::default();
/// assert_eq!((s.random_starts(), s.lattice_start()), (4, true));
/// assert!(s.clone().with_max_iterations(0).is_err());
/// assert!(s.clone().with_gain_tolerance(0.0).is_err());
/// assert_eq!(s.with_random_starts(0).unwrap().random_starts(), 0);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ConnectivitySettings {
    random_starts: usize,
    lattice_start: bool,
    seed: u64,
    max_iterations: usize,
    gain_tolerance: f64,
    compare_lbfgs: bool,
    l1_kink_model: bool,
}

impl Default for ConnectivitySettings {
    fn default() -> Self {
        ConnectivitySettings {
            random_starts: 4,
            lattice_start: true,
            seed: 1,
            max_iterations: 300,
            gain_tolerance: 1e-9,
            compare_lbfgs: true,
            l1_kink_model: false,
        }
    }
}

impl ConnectivitySettings {
    /// Random feasible starts besides the lattice start (default 4; at most 10 000).
    /// With the lattice start off, at least one.
    pub fn with_random_starts(mut self, starts: usize) -> Result<Self, ConnectivityError> {
        self.random_starts = SettingError::count("the number of random starts", starts, 0, 10_000)?;
        Ok(self)
    }

    /// Whether the best lattice patch is a start (default `true`).
    pub fn with_lattice_start(mut self, on: bool) -> Self {
        self.lattice_start = on;
        self
    }

    /// Seed of the random starts and the lattice centres (default 1).
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Most SDP steps per start (≥ 1, default 300).
    pub fn with_max_iterations(mut self, iterations: usize) -> Result<Self, ConnectivityError> {
        self.max_iterations =
            SettingError::at_least("the number of iterations per start", iterations, 1)?;
        Ok(self)
    }

    /// A start stops once the SDP predicts a gain below `tolerance · λ_2` (in `(0, 0.1]`,
    /// default `1e-9`).
    pub fn with_gain_tolerance(mut self, tolerance: f64) -> Result<Self, ConnectivityError> {
        let tolerance = SettingError::positive("the gain tolerance", tolerance)?;
        if tolerance > 0.1 {
            return Err(SettingError::TooLarge {
                name: "the gain tolerance",
                max: 0.1,
                value: tolerance,
            }
            .into());
        }
        self.gain_tolerance = tolerance;
        Ok(self)
    }

    /// Whether to run the L-BFGS comparison from the same starts (default `true`).
    pub fn with_lbfgs_comparison(mut self, on: bool) -> Self {
        self.compare_lbfgs = on;
        self
    }

    /// Whether, under ℓ1, the step models the coordinates it can carry through zero
    /// exactly (`|z + Δ|` by an auxiliary variable) instead of by the linearization's
    /// slope `sgn z`, which is 0 at a tie where the weight in fact falls both ways
    /// (default `false`). With it every stop is a stationary point of the ℓ1 problem; on
    /// random starts those stops came out worse (docs/connectivity.md: mean λ₂ over 8
    /// starts lower in all 6 cases measured), so the plain linearization is the default.
    /// No effect under ℓ2 or in 1-D.
    pub fn with_l1_kink_model(mut self, on: bool) -> Self {
        self.l1_kink_model = on;
        self
    }

    /// Random starts.
    pub fn random_starts(&self) -> usize {
        self.random_starts
    }

    /// Whether the lattice patch is a start.
    pub fn lattice_start(&self) -> bool {
        self.lattice_start
    }
}

/// Where a start came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StartOrigin {
    /// The best lattice patch.
    Lattice,
    /// A seeded random feasible formation.
    Random,
}

/// Why a start stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The SDP predicted a gain below the tolerance: a stationary point of the
    /// linearized problem.
    SmallGain,
    /// The trust region shrank below `1e-7` spacings.
    SmallRadius,
    /// The iteration limit.
    IterationLimit,
    /// The linearized constraints, with the search's margin, left no step (a start
    /// packed exactly as tight as the workspace allows).
    Jammed,
}

/// One start of the SDP search (and of the L-BFGS comparison).
#[derive(Debug, Clone, Serialize)]
pub struct StartRun {
    /// Index of the start (the lattice start, when on, is 0).
    pub start: usize,
    /// Where it came from.
    pub origin: StartOrigin,
    /// `λ_2` of the start.
    pub start_connectivity: f64,
    /// `λ_2` where the search ended.
    pub end_connectivity: f64,
    /// Trust-region iterations: `sdps + solver_failures`, plus one for a `jammed` stop.
    pub iterations: usize,
    /// SDPs solved to a step.
    pub sdps: usize,
    /// Steps accepted.
    pub accepted_steps: usize,
    /// SDPs that ended without a solution (`NumericalError`, `InsufficientProgress`, …):
    /// the radius is then shrunk.
    pub solver_failures: usize,
    /// Trial points that slipped outside the exact constraints and were projected back.
    pub repairs: usize,
    /// Why it stopped.
    pub stop: StopReason,
    /// The final trust-region radius, in the target's units.
    pub final_radius: f64,
    /// Wall-clock time of the SDP search.
    pub time_s: f64,
    /// L-BFGS from the same start, when the comparison runs.
    pub lbfgs: Option<LbfgsRun>,
}

/// One L-BFGS start of the comparison.
#[derive(Debug, Clone, Serialize)]
pub struct LbfgsRun {
    /// Exact `λ_2` at its final point.
    pub algebraic_connectivity: f64,
    /// Whether the final point meets the constraints exactly.
    pub feasible: bool,
    /// Cost evaluations (one eigendecomposition each).
    pub evaluations: u64,
    /// Rounds that ended in a failed line search.
    pub line_search_failures: usize,
    /// Wall-clock time.
    pub time_s: f64,
}

/// The best L-BFGS result over the starts.
#[derive(Debug, Clone, Serialize)]
pub struct LbfgsReport {
    /// Its exact `λ_2`: the best over the feasible results, or over all when none is.
    pub algebraic_connectivity: f64,
    /// Whether it meets the constraints exactly.
    pub feasible: bool,
    /// The start it came from.
    pub best_start: usize,
    /// Its formation, one row per robot.
    pub formation: Vec<Vec<f64>>,
    /// Total wall-clock time of the L-BFGS runs.
    pub time_s: f64,
}

/// The best lattice patch.
#[derive(Debug, Clone, Serialize)]
pub struct LatticeReport {
    /// The lattice.
    pub kind: LatticeKind,
    /// Its orientation, radians.
    pub angle: f64,
    /// `λ_2` of the patch.
    pub algebraic_connectivity: f64,
    /// The patch, one row per robot.
    pub formation: Vec<Vec<f64>>,
    /// Distinct patches that fit, among which it is the best.
    pub candidates: usize,
    /// Wall-clock time of the lattice search.
    pub time_s: f64,
}

/// A side of a box face.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The face `x_r = min_r`.
    Min,
    /// The face `x_r = max_r`.
    Max,
}

/// A robot on a face of the workspace.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BoxFace {
    /// The robot.
    pub robot: usize,
    /// The coordinate.
    pub coordinate: usize,
    /// Which face.
    pub side: Side,
}

/// The constraints a formation meets with equality, to [`ACTIVE_TOLERANCE`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActiveConstraints {
    /// The absolute tolerance used, `ACTIVE_TOLERANCE · spacing`.
    pub tolerance: f64,
    /// Pairs `(i, j)`, `i < j`, at the spacing.
    pub pairs: Vec<[usize; 2]>,
    /// Robots on a face of the workspace.
    pub faces: Vec<BoxFace>,
}

impl ActiveConstraints {
    /// The active constraints of `formation` (target units).
    pub fn of(formation: &Formation, metric: Metric, constraints: &Constraints) -> Self {
        let tolerance = ACTIVE_TOLERANCE * constraints.spacing;
        let n = formation.n();
        let mut pairs = Vec::new();
        for i in 0..n {
            for j in (i + 1)..n {
                let dist = metric.distance(formation.position(i), formation.position(j));
                if dist <= constraints.spacing + tolerance {
                    pairs.push([i, j]);
                }
            }
        }
        let mut faces = Vec::new();
        if let Some(w) = &constraints.workspace {
            for robot in 0..n {
                for (coordinate, &v) in formation.position(robot).iter().enumerate() {
                    if v - w.min[coordinate] <= tolerance {
                        faces.push(BoxFace {
                            robot,
                            coordinate,
                            side: Side::Min,
                        });
                    }
                    if w.max[coordinate] - v <= tolerance {
                        faces.push(BoxFace {
                            robot,
                            coordinate,
                            side: Side::Max,
                        });
                    }
                }
            }
        }
        ActiveConstraints {
            tolerance,
            pairs,
            faces,
        }
    }
}

/// Which search found a connectivity design.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ConnectivityMethod {
    /// The iterated SDP (Kim–Mesbahi) on Clarabel's PSD cone.
    IteratedSdp,
    /// The L-BFGS comparison on a smooth soft-min of `λ_2..λ_n`.
    Lbfgs,
}

impl ConnectivityMethod {
    /// A name for reports.
    pub fn name(self) -> &'static str {
        match self {
            ConnectivityMethod::IteratedSdp => "iterated SDP",
            ConnectivityMethod::Lbfgs => "L-BFGS",
        }
    }
}

/// The outcome of [`maximize_connectivity`].
#[derive(Debug, Clone, Serialize)]
pub struct ConnectivityReport {
    /// `λ_2` of the formation's Laplacian: the best exactly feasible formation either
    /// search found.
    pub algebraic_connectivity: f64,
    /// Which search found it. Neither is global: on a 10-robot ℓ1 box in 3-D the L-BFGS
    /// comparison reached 2.599 where the SDP's best was 2.527, and the design had
    /// returned the SDP's.
    pub found_by: ConnectivityMethod,
    /// The iterated SDP's best `λ_2` (equal to `algebraic_connectivity` when it found it).
    pub iterated_sdp_connectivity: f64,
    /// The formation, one row per robot, in the target's units.
    pub formation: Vec<Vec<f64>>,
    /// The full Laplacian spectrum, ascending (the first is 0 to rounding).
    pub eigenvalues: Vec<f64>,
    /// The constraints it meets with equality.
    pub active_constraints: ActiveConstraints,
    /// The start the formation came from.
    pub best_start: usize,
    /// `λ_2` of that start.
    pub start_connectivity: f64,
    /// `algebraic_connectivity − start_connectivity`.
    pub gain_over_start: f64,
    /// The best lattice patch that fits, if any.
    pub lattice: Option<LatticeReport>,
    /// `algebraic_connectivity − lattice λ_2`.
    pub gain_over_lattice: Option<f64>,
    /// The L-BFGS comparison, when it ran.
    pub lbfgs: Option<LbfgsReport>,
    /// Every start.
    pub runs: Vec<StartRun>,
    /// Random starts that could not be placed (a tightly packed workspace).
    pub starts_not_placed: usize,
    /// Smallest distance between two robots (target metric).
    pub min_distance: f64,
    /// Worst constraint violation ([`Constraints::violation`]): 0 by construction.
    pub violation: f64,
    /// Wall-clock time of the whole design.
    pub time_s: f64,
}

/// `λ_2` of the weighted Laplacian of a formation under `model` (whose `matrix` is not
/// consulted: the Laplacian is always used), computed on `1^⊥`.
///
/// ```
/// use spectral_design::design::connectivity::algebraic_connectivity;
/// use spectral_design::{Formation, Metric, NetworkModel};
/// let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
/// let pair = Formation::new(1, vec![0.0, 1.0]).unwrap();
/// // Two robots: λ_2 = 2 a_12.
/// assert!((algebraic_connectivity(&model, &pair) - 2.0 * (-1.0f64).exp()).abs() < 1e-15);
/// ```
pub fn algebraic_connectivity(model: &NetworkModel, formation: &Formation) -> f64 {
    connectivity(&laplacian(model), formation.coords())
}

fn laplacian(model: &NetworkModel) -> NetworkModel {
    model.with_matrix(NetworkMatrix::Laplacian)
}

/// The lattice patches of `n` robots at the spacing that fit the constraints, distinct up
/// to congruence, best `λ_2` first (empty when none fits the workspace). Every patch meets
/// the constraints exactly. `model`'s `matrix` is not consulted.
///
/// ```
/// use spectral_design::design::connectivity::{LatticeKind, lattice_patches};
/// use spectral_design::{Constraints, Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let c = Constraints { spacing: 1.0, workspace: None };
/// let patches = lattice_patches(&model, 7, &c, 1).unwrap();
/// assert_eq!(patches[0].kind, LatticeKind::Triangular); // the hexagon and its centre
/// assert!(patches.iter().all(|p| p.formation.min_distance(Metric::L2).0 >= 1.0));
/// ```
pub fn lattice_patches(
    model: &NetworkModel,
    n: usize,
    constraints: &Constraints,
    seed: u64,
) -> Result<Vec<LatticePatch>, ConnectivityError> {
    validate(model, n, constraints)?;
    Ok(lattice::patches(&laplacian(model), n, constraints, seed))
}

/// The problem in the search's units (lengths divided by the spacing).
struct Search {
    /// The Laplacian model with `c · spacing`.
    model: NetworkModel,
    /// The constraints tightened by [`MARGIN`].
    inner: Constraints,
    /// The constraints tightened by [`ACCEPT_MARGIN`].
    accept: Constraints,
    n: usize,
    /// The spacing: target units per search unit.
    unit: f64,
}

/// Checks the inputs shared by every entry point.
fn validate(
    model: &NetworkModel,
    n: usize,
    constraints: &Constraints,
) -> Result<(), ConnectivityError> {
    if n < 2 {
        return Err(ConnectivityError::TooFewRobots(n));
    }
    if n > MAX_ROBOTS {
        return Err(ConnectivityError::TooManyRobots { n, max: MAX_ROBOTS });
    }
    let r = constraints.spacing;
    if !(r.is_finite() && r > 0.0) {
        return Err(ConnectivityError::NoSpacing(r));
    }
    if !SCALE_RANGE.contains(&(model.c * r)) {
        return Err(ConnectivityError::Scale(model.c * r));
    }
    if let Some(w) = &constraints.workspace {
        if w.min.len() != model.dim {
            return Err(ConnectivityError::Dimension {
                what: "the workspace",
                got: w.min.len(),
                expected: model.dim,
            });
        }
        let cond = packing_condition(n, r, &w.sides(), model.metric);
        if !cond.passed {
            return Err(ConnectivityError::Infeasible {
                n,
                spacing: r,
                detail: cond.detail,
            });
        }
    }
    Ok(())
}

impl Search {
    fn new(
        model: &NetworkModel,
        n: usize,
        constraints: &Constraints,
    ) -> Result<Search, ConnectivityError> {
        validate(model, n, constraints)?;
        let unit = constraints.spacing;
        let scaled = NetworkModel::new(model.dim, model.c * unit, model.metric)?
            .with_matrix(NetworkMatrix::Laplacian);
        let workspace = constraints.workspace.as_ref().map(|w| Workspace {
            min: w.min.iter().map(|v| v / unit).collect(),
            max: w.max.iter().map(|v| v / unit).collect(),
        });
        let tightened = |margin: f64| Constraints {
            spacing: 1.0 + margin,
            workspace: workspace.as_ref().map(|w| {
                let shrink = margin * (1.0 + w.scale());
                let (mut min, mut max) = (w.min.clone(), w.max.clone());
                for r in 0..min.len() {
                    // A side thinner than the margin (robots on a line) keeps its middle.
                    let s = shrink.min(0.25 * (max[r] - min[r]));
                    min[r] += s;
                    max[r] -= s;
                }
                Workspace { min, max }
            }),
        };
        Ok(Search {
            model: scaled,
            inner: tightened(MARGIN),
            accept: tightened(ACCEPT_MARGIN),
            n,
            unit,
        })
    }

    fn dim(&self) -> usize {
        self.model.dim
    }

    /// Whether `x` (search units) meets the constraints with [`ACCEPT_MARGIN`] to spare.
    fn acceptable(&self, x: &[f64]) -> bool {
        let d = self.dim();
        if min_pair_distance(x, d, self.model.metric).0 < self.accept.spacing {
            return false;
        }
        match &self.accept.workspace {
            Some(w) => x
                .iter()
                .enumerate()
                .all(|(k, v)| (w.min[k % d]..=w.max[k % d]).contains(v)),
            None => true,
        }
    }

    fn constraint_set(&self) -> ConstraintSet<'_> {
        ConstraintSet::new(&self.inner, self.model.metric, self.dim(), self.n)
    }

    /// A random feasible start (search units): random sequential addition of robots,
    /// uniform in the tightened workspace or, without one, in a cube whose side gives
    /// each robot about `1.6^d` (in 1-D `2`) spacings of room; robots that find no room in
    /// 2000 tries restart the formation. A workspace too tight for that falls back to a
    /// uniform draw projected onto the constraints. `None` when that fails as well.
    fn random_start(&self, seed: u64, index: usize) -> Option<Vec<f64>> {
        let (n, d) = (self.n, self.dim());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(index as u64);
        let (lo, side) = match &self.inner.workspace {
            Some(w) => (w.min.clone(), w.sides()),
            None => {
                let room = if d == 1 { 2.0 } else { 1.6 };
                (
                    vec![0.0; d],
                    vec![room * (n as f64).powf(1.0 / d as f64); d],
                )
            }
        };
        let spacing = self.inner.spacing;
        'attempt: for _ in 0..20 {
            let mut x: Vec<f64> = Vec::with_capacity(n * d);
            for _ in 0..n {
                let mut placed = false;
                for _ in 0..2000 {
                    let p: Vec<f64> = (0..d)
                        .map(|r| lo[r] + side[r] * rng.random::<f64>())
                        .collect();
                    if x.chunks(d)
                        .all(|q| self.model.metric.distance(q, &p) >= spacing)
                    {
                        x.extend(p);
                        placed = true;
                        break;
                    }
                }
                if !placed {
                    continue 'attempt;
                }
            }
            return Some(x);
        }
        let x = crate::model::network::uniform_in_box(&mut rng, n, &lo, &side);
        project(&self.constraint_set(), &x).filter(|p| self.acceptable(p))
    }

    /// The trust-region SDP search from `x0` (search units).
    fn ascend(&self, x0: &[f64], settings: &ConnectivitySettings) -> Ascent {
        let clock = Instant::now();
        let step_constraints = StepConstraints {
            constraints: &self.inner,
            metric: self.model.metric,
            pin_centroid: self.inner.workspace.is_none(),
            kink_model: settings.l1_kink_model,
        };
        let gain_tolerance = settings.gain_tolerance;
        let mut x = x0.to_vec();
        let mut lin = Linearization::at(&self.model, &x);
        let start = lin.connectivity();
        let mut lambda = start;
        // Half a spacing is far outside where the linearization holds when 1/c is shorter
        // than the spacing: the radius starts at a quarter of the shorter length.
        let mut rho = 0.25 * (1.0f64).min(1.0 / self.model.c);
        let mut run = Ascent {
            x: Vec::new(),
            start_connectivity: start,
            end_connectivity: start,
            iterations: 0,
            sdps: 0,
            accepted: 0,
            failures: 0,
            repairs: 0,
            stop: StopReason::IterationLimit,
            rho,
            time_s: 0.0,
        };
        for _ in 0..settings.max_iterations {
            if rho < MIN_RADIUS {
                run.stop = StopReason::SmallRadius;
                break;
            }
            run.iterations += 1;
            let solution = match sdp::solve(&lin, &x, &step_constraints, rho) {
                Ok(s) => {
                    run.sdps += 1;
                    s
                }
                Err(qp::Failure::Unsolved(
                    SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible,
                )) => {
                    run.stop = StopReason::Jammed;
                    break;
                }
                Err(_) => {
                    run.failures += 1;
                    rho *= 0.25;
                    continue;
                }
            };
            let predicted = solution.model_connectivity - lambda;
            if predicted <= gain_tolerance * lambda.abs().max(f64::MIN_POSITIVE) {
                run.stop = StopReason::SmallGain;
                break;
            }
            let step_size = solution.delta.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let mut trial: Vec<f64> = x.iter().zip(&solution.delta).map(|(a, b)| a + b).collect();
            if !self.acceptable(&trial) {
                // The solver's tolerance let a linearized row slip: back onto the
                // tightened constraints, or reject.
                run.repairs += 1;
                match project(&self.constraint_set(), &trial) {
                    Some(p) if self.acceptable(&p) => trial = p,
                    _ => {
                        rho = 0.25 * step_size.min(rho);
                        continue;
                    }
                }
            }
            let actual = connectivity(&self.model, &trial) - lambda;
            let ratio = actual / predicted;
            if actual > 0.0 && ratio >= ACCEPT_RATIO {
                x = trial;
                lin = Linearization::at(&self.model, &x);
                lambda = lin.connectivity();
                run.accepted += 1;
                if ratio >= GROW_RATIO && step_size >= 0.9 * rho {
                    rho = (2.0 * rho).min(MAX_RADIUS);
                } else if ratio < SHRINK_RATIO {
                    rho *= 0.5;
                }
            } else {
                rho = 0.25 * step_size.min(rho);
            }
        }
        run.x = x;
        run.end_connectivity = lambda;
        run.rho = rho;
        run.time_s = clock.elapsed().as_secs_f64();
        run
    }
}

/// The result of one SDP search, in search units.
struct Ascent {
    x: Vec<f64>,
    start_connectivity: f64,
    end_connectivity: f64,
    iterations: usize,
    sdps: usize,
    accepted: usize,
    failures: usize,
    repairs: usize,
    stop: StopReason,
    rho: f64,
    time_s: f64,
}

/// One Kim–Mesbahi step at a formation, for inspection: the SDP's step, `λ_2` at the
/// formation, the linear model's `λ_2` after the step (the predicted value), and the SDP's
/// optimal `γ` (equal to the model's value up to the solver's tolerance).
#[derive(Debug, Clone, PartialEq)]
pub struct ConnectivityStep {
    /// The step `δ`, stacked like the formation, in its units.
    pub step: Vec<f64>,
    /// `λ_2` at the formation.
    pub connectivity: f64,
    /// `λ_min(Qᵀ(L + Σ_k δ_k ∂L/∂x_k)Q)`: the linearization's `λ_2` after the step
    /// (under ℓ1, with the coordinates the step carries through zero exact in the
    /// distance, docs/connectivity.md).
    pub predicted_connectivity: f64,
    /// The SDP's optimal value `γ`.
    pub sdp_value: f64,
}

/// Solve the SDP of one step at `formation` with the trust region `‖δ‖_∞ ≤ radius` (in
/// the formation's units), under the same linearized (and tightened) constraints as
/// [`maximize_connectivity`]. `model`'s `matrix` is not consulted.
///
/// ```
/// use spectral_design::design::connectivity::connectivity_step;
/// use spectral_design::{Constraints, Formation, Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let f = Formation::new(2, vec![0.0, 0.0, 2.0, 0.0, 0.0, 2.0]).unwrap();
/// let c = Constraints { spacing: 1.0, workspace: None };
/// let s = connectivity_step(&model, &f, &c, 0.01).unwrap();
/// // Moving the robots together raises λ_2, and no coordinate moves more than 0.01.
/// assert!(s.predicted_connectivity > s.connectivity);
/// assert!(s.step.iter().all(|v| v.abs() <= 0.01 * (1.0 + 1e-8)));
/// ```
pub fn connectivity_step(
    model: &NetworkModel,
    formation: &Formation,
    constraints: &Constraints,
    radius: f64,
) -> Result<ConnectivityStep, ConnectivityError> {
    if formation.dim() != model.dim {
        return Err(ConnectivityError::Dimension {
            what: "the formation",
            got: formation.dim(),
            expected: model.dim,
        });
    }
    let search = Search::new(model, formation.n(), constraints)?;
    let rho = SettingError::positive("the trust-region radius", radius)? / search.unit;
    let x: Vec<f64> = formation.coords().iter().map(|v| v / search.unit).collect();
    let lin = Linearization::at(&search.model, &x);
    let step_constraints = StepConstraints {
        constraints: &search.inner,
        metric: search.model.metric,
        pin_centroid: search.inner.workspace.is_none(),
        kink_model: false,
    };
    let solution = sdp::solve(&lin, &x, &step_constraints, rho).map_err(|e| {
        ConnectivityError::Solver(match e {
            qp::Failure::Setup(e) => format!("{e:?}"),
            qp::Failure::Unsolved(s) => format!("{s:?}"),
        })
    })?;
    Ok(ConnectivityStep {
        predicted_connectivity: solution.model_connectivity,
        connectivity: lin.connectivity(),
        sdp_value: solution.gamma,
        step: solution.delta.iter().map(|v| v * search.unit).collect(),
    })
}

/// Maximize the algebraic connectivity `λ_2` of the weighted Laplacian of `n` robots
/// under `model` (dimension, `c`, metric; its `matrix` is not consulted) subject to
/// `constraints`: every pair at least `spacing > 0` apart in the model's metric and,
/// when given, every robot in the workspace.
///
/// Runs the trust-region SDP search from the best lattice patch (when
/// [`ConnectivitySettings::with_lattice_start`] is on) and from seeded random feasible
/// starts, in parallel, and returns the best; with the comparison on, L-BFGS runs from
/// the same starts. The formation returned meets the constraints exactly
/// (`violation == 0`, checked in the target's units).
///
/// Fails on a spacing that is not positive, `c · spacing` outside [`SCALE_RANGE`], fewer
/// than 2 or more than [`MAX_ROBOTS`] robots, a workspace of another dimension, a spacing
/// that cannot fit in the workspace, or when no start could be placed.
///
/// ```
/// use spectral_design::design::connectivity::{ConnectivityError, ConnectivitySettings, maximize_connectivity};
/// use spectral_design::{Constraints, Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let none = Constraints { spacing: 0.0, workspace: None };
/// let err = maximize_connectivity(&model, 5, &none, &ConnectivitySettings::default());
/// assert!(matches!(err, Err(ConnectivityError::NoSpacing(_))));
/// ```
pub fn maximize_connectivity(
    model: &NetworkModel,
    n: usize,
    constraints: &Constraints,
    settings: &ConnectivitySettings,
) -> Result<ConnectivityReport, ConnectivityError> {
    let clock = Instant::now();
    let search = Search::new(model, n, constraints)?;
    if settings.random_starts == 0 && !settings.lattice_start {
        return Err(SettingError::Count {
            name: "the number of starts (random and lattice)",
            min: 1,
            max: usize::MAX,
            value: 0,
        }
        .into());
    }
    let full = laplacian(model);
    let lattice_clock = Instant::now();
    let patches = lattice::patches(&full, n, constraints, settings.seed);
    let lattice_report = patches.first().map(|p| LatticeReport {
        kind: p.kind,
        angle: p.angle,
        algebraic_connectivity: p.algebraic_connectivity,
        formation: p.formation.rows(),
        candidates: patches.len(),
        time_s: lattice_clock.elapsed().as_secs_f64(),
    });

    // Each start in the target's units (exactly feasible) and in search units.
    let mut starts: Vec<(StartOrigin, Vec<f64>, Vec<f64>)> = Vec::new();
    if settings.lattice_start
        && let Some(p) = patches.first()
    {
        let x = p.formation.coords().to_vec();
        let scaled = x.iter().map(|v| v / search.unit).collect();
        starts.push((StartOrigin::Lattice, x, scaled));
    }
    let random: Vec<Option<Vec<f64>>> = (0..settings.random_starts)
        .into_par_iter()
        .map(|i| search.random_start(settings.seed, i))
        .collect();
    let starts_not_placed = random.iter().filter(|s| s.is_none()).count();
    for scaled in random.into_iter().flatten() {
        let x = scaled.iter().map(|v| v * search.unit).collect();
        starts.push((StartOrigin::Random, x, scaled));
    }
    if starts.is_empty() {
        return Err(ConnectivityError::NoFeasibleStart {
            n,
            spacing: constraints.spacing,
        });
    }

    let outcomes: Vec<(Ascent, Option<softmin::LbfgsOutcome>)> = starts
        .par_iter()
        .map(|(_, _, scaled)| {
            let ascent = search.ascend(scaled, settings);
            let lbfgs = settings.compare_lbfgs.then(|| {
                softmin::run(
                    &search.model,
                    &search.inner,
                    |x| search.acceptable(x),
                    scaled,
                )
            });
            (ascent, lbfgs)
        })
        .collect();

    // Each result back in the target's units, checked exactly there; a search that never
    // moved returns its start as it was given.
    let d = model.dim;
    let exact = |x: Vec<f64>| -> Option<Formation> {
        let f = Formation::new(d, x).ok()?;
        (constraints.violation(&f, model.metric) == 0.0).then_some(f)
    };
    let mut best: Option<(usize, Formation, f64)> = None;
    for (k, ((_, original, _), (ascent, _))) in starts.iter().zip(&outcomes).enumerate() {
        let candidate = if ascent.accepted == 0 {
            original.clone()
        } else {
            ascent.x.iter().map(|v| v * search.unit).collect()
        };
        if let Some(f) = exact(candidate) {
            let lambda = connectivity(&full, f.coords());
            if best.as_ref().is_none_or(|b| lambda > b.2) {
                best = Some((k, f, lambda));
            }
        }
    }
    let Some((sdp_start, sdp_formation, sdp_lambda)) = best else {
        // Every start is exactly feasible and a search only moves to points that are, so
        // this cannot happen; it is an error rather than a formation that breaks a
        // constraint.
        return Err(ConnectivityError::NoFeasibleStart {
            n,
            spacing: constraints.spacing,
        });
    };

    // The L-BFGS results in the target's units, judged exactly there too.
    let lbfgs_results: Vec<Option<(Vec<f64>, bool)>> = outcomes
        .iter()
        .map(|(_, lb)| {
            lb.as_ref().map(|lb| {
                let x: Vec<f64> = lb.x.iter().map(|v| v * search.unit).collect();
                let feasible = lb.feasible && exact(x.clone()).is_some();
                (x, feasible)
            })
        })
        .collect();
    let mut lbfgs_best: Option<(usize, f64, bool)> = None;
    for (k, ((_, lb), result)) in outcomes.iter().zip(&lbfgs_results).enumerate() {
        let (Some(lb), Some((_, feasible))) = (lb, result) else {
            continue;
        };
        if lbfgs_best
            .as_ref()
            .is_none_or(|&(_, l, f)| (*feasible, lb.connectivity) > (f, l))
        {
            lbfgs_best = Some((k, lb.connectivity, *feasible));
        }
    }
    // The design is the better of the two searches' exactly feasible formations, each
    // judged by the same exact λ₂.
    let (mut best_start, mut formation, mut lambda, mut found_by) = (
        sdp_start,
        sdp_formation,
        sdp_lambda,
        ConnectivityMethod::IteratedSdp,
    );
    for (k, result) in lbfgs_results.iter().enumerate() {
        let Some(f) = result
            .as_ref()
            .filter(|(_, feasible)| *feasible)
            .and_then(|(x, _)| exact(x.clone()))
        else {
            continue;
        };
        let l = connectivity(&full, f.coords());
        if l > lambda {
            (best_start, formation, lambda, found_by) = (k, f, l, ConnectivityMethod::Lbfgs);
        }
    }
    let lbfgs_time: f64 = outcomes
        .iter()
        .filter_map(|(_, lb)| lb.as_ref().map(|lb| lb.time_s))
        .sum();
    let lbfgs_report = lbfgs_best.map(|(k, l, feasible)| LbfgsReport {
        algebraic_connectivity: l,
        feasible,
        best_start: k,
        formation: lbfgs_results[k]
            .as_ref()
            .map(|(x, _)| x.chunks(d).map(<[f64]>::to_vec).collect())
            .unwrap_or_default(),
        time_s: lbfgs_time,
    });

    let runs = starts
        .iter()
        .zip(outcomes)
        .zip(&lbfgs_results)
        .enumerate()
        .map(|(k, (((origin, _, _), (a, lb)), result))| StartRun {
            start: k,
            origin: *origin,
            start_connectivity: a.start_connectivity,
            end_connectivity: a.end_connectivity,
            iterations: a.iterations,
            sdps: a.sdps,
            accepted_steps: a.accepted,
            solver_failures: a.failures,
            repairs: a.repairs,
            stop: a.stop,
            final_radius: a.rho * search.unit,
            time_s: a.time_s,
            lbfgs: lb.map(|lb| LbfgsRun {
                algebraic_connectivity: lb.connectivity,
                feasible: result.as_ref().is_some_and(|r| r.1),
                evaluations: lb.evaluations,
                line_search_failures: lb.line_search_failures,
                time_s: lb.time_s,
            }),
        })
        .collect::<Vec<_>>();
    let start_connectivity = runs[best_start].start_connectivity;
    Ok(ConnectivityReport {
        algebraic_connectivity: lambda,
        found_by,
        iterated_sdp_connectivity: sdp_lambda,
        formation: formation.rows(),
        eigenvalues: spectrum::eigenvalues(&full.spectral_matrix(formation.coords())),
        active_constraints: ActiveConstraints::of(&formation, model.metric, constraints),
        best_start,
        start_connectivity,
        gain_over_start: lambda - start_connectivity,
        gain_over_lattice: lattice_report
            .as_ref()
            .map(|l| lambda - l.algebraic_connectivity),
        lattice: lattice_report,
        lbfgs: lbfgs_report,
        runs,
        starts_not_placed,
        min_distance: formation.min_distance(model.metric).0,
        violation: constraints.violation(&formation, model.metric),
        time_s: clock.elapsed().as_secs_f64(),
    })
}
