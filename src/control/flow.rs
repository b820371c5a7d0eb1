//! The control stage: the paper's closed loop `ẋ = u = −∇_x(f_s + b_s)` (its eq. (8)),
//! integrated as the stiff system it is, by default with variable-order BDF
//! ([`crate::control::motion`]).
//!
//! The problem (which cost, which target) is kept apart from the integration loop: a
//! [`Controller`] holds the model and the cost, [`Controller::flow`] runs it.

use std::cell::RefCell;
use std::time::Instant;

use nalgebra::DMatrix;
use serde::Serialize;
use thiserror::Error;

use crate::control::costs::{
    Barrier, EigenvalueCost, MomentCost, SpectralCost, Sum, evaluate, moment_scale_for,
};
use crate::control::motion::{
    DEFAULT_MAX_STEPS, DEFAULT_SAMPLES, Ending, Integration, Integrator, MAX_SAMPLES, Motion,
    MotionReport, Velocity, VelocityField, integrate,
};
use crate::control::safety::{HalfSpace, SafetyError, SafetyFilter};
use crate::design::realizability::TargetSpectrum;
use crate::model::error::{SettingError, SpectrumError};
use crate::model::network::{Formation, Metric, NetworkModel};
use crate::model::target::{Target, Workspace};

/// Which spectral cost the controller descends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
#[non_exhaustive]
pub enum CostKind {
    /// The paper's `f_s = Σ_{k≤s} (1/4k)(m_k − m*_k)²`, with its barrier `b_s`.
    Moments,
    /// Relative moment errors `Σ (1/4k)((m_k − m*_k)/m*_k)²`, with the barrier.
    Weighted,
    /// Eigenvalue matching `½ Σ (λ_i − λ*_i)²` (no barrier: it has no moment boundary).
    Eigen,
    /// A cost of the caller's, given to [`Controller::with_spectral_cost`] (no barrier).
    /// As a setting it stands for the eigenvalue cost until that call replaces it.
    Custom,
}

impl CostKind {
    /// The name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            CostKind::Moments => "moments",
            CostKind::Weighted => "weighted",
            CostKind::Eigen => "eigen",
            CostKind::Custom => "custom",
        }
    }
}

/// A flow that could not be set up or did not produce a usable result.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum FlowError {
    /// The start does not fit the target.
    #[error("start formation has {got_n} robots in {got_d} dimensions, the target has {n} in {d}")]
    StartShape {
        /// Robots in the start.
        got_n: usize,
        /// Dimension of the start.
        got_d: usize,
        /// Robots in the target.
        n: usize,
        /// Dimension of the target.
        d: usize,
    },
    /// Two robots of the start coincide.
    #[error("start formation has robots {0} and {1} at the same position (closer than 1e-150)")]
    Coincident(usize, usize),
    /// A setting is out of range.
    #[error(transparent)]
    Setting(#[from] SettingError),
    /// More moments asked for than the target determines.
    #[error(
        "{asked} moments asked for: outside 1..={available}, the moments the target determines (n = {n})"
    )]
    Moments {
        /// Moments asked for.
        asked: usize,
        /// Moments the target determines.
        available: usize,
        /// Robots.
        n: usize,
    },
    /// A moment cost of `m_1` alone on an adjacency target: `m_1 = tr(A)/n = 0` for every
    /// formation, so the flow "converges" at once and nothing moves.
    #[error(
        "1 moment asked for: the adjacency's m_1 = tr(A)/n is 0 for every formation, so \
         matching it alone moves nothing; match at least 2 moments"
    )]
    TrivialMoments,
    /// Moments asked for beyond the double range.
    #[error(transparent)]
    MomentOverflow(#[from] crate::design::realizability::MomentOverflow),
    /// A start coordinate too large for the model (the weights underflow to zero).
    #[error(
        "start formation: robot {robot} has coordinate {value:e}; coordinates must be within \
         ±{limit:e} (10⁶ lengths 1/c, and at least ±1e6)"
    )]
    FarStart {
        /// Robot index (0-based).
        robot: usize,
        /// The coordinate.
        value: f64,
        /// The largest coordinate accepted.
        limit: f64,
    },
    /// The start violates the safety radius.
    #[error(
        "start formation: {0}; the safety filter keeps safe robots safe but cannot repair an unsafe start"
    )]
    UnsafeStart(SafetyError),
    /// The eigenvalue cost needs a full spectrum.
    #[error("the eigenvalue cost needs the full target spectrum")]
    NoSpectrum(#[source] SpectrumError),
    /// The integration produced NaN or infinity.
    #[error("the flow produced non-finite values at t = {t}; no result is reported")]
    NonFinite {
        /// Time of the first non-finite state.
        t: f64,
    },
}

/// A safety filter built for the target's dimension.
fn same_dimension(filter: &SafetyFilter, dim: usize) -> Result<(), SettingError> {
    if filter.dim() == dim {
        Ok(())
    } else {
        Err(SettingError::Dimension {
            what: "the safety filter",
            got: filter.dim(),
            expected: dim,
        })
    }
}

/// Settings of a flow, validated by their `with_*` builders.
///
/// ```
/// use spectral_design::control::{CostKind, FlowSettings};
/// let s = FlowSettings::default().with_horizon(500.0).unwrap();
/// assert_eq!(s.horizon(), 500.0);
/// assert!(FlowSettings::default().with_horizon(0.0).is_err());
/// assert!(FlowSettings::default().with_epsilon(-1.0).is_err());
/// assert!(FlowSettings::default().with_samples(0).is_err());
/// assert!(FlowSettings::default().with_samples(2_000_000).is_err());
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct FlowSettings {
    cost: CostKind,
    moments: Option<usize>,
    epsilon: f64,
    horizon: f64,
    cost_tolerance: f64,
    gradient_tolerance: f64,
    rtol: f64,
    atol: f64,
    max_steps: usize,
    integrator: Integrator,
    samples: usize,
}

impl Default for FlowSettings {
    fn default() -> Self {
        FlowSettings {
            cost: CostKind::Moments,
            moments: None,
            epsilon: 1e-12,
            horizon: 2000.0,
            cost_tolerance: 1e-14,
            gradient_tolerance: 1e-9,
            rtol: 1e-6,
            atol: 1e-8,
            max_steps: DEFAULT_MAX_STEPS,
            integrator: Integrator::Auto,
            samples: DEFAULT_SAMPLES,
        }
    }
}

impl FlowSettings {
    /// The cost to descend (default: the paper's moments).
    pub fn with_cost(mut self, cost: CostKind) -> Self {
        self.cost = cost;
        self
    }

    /// Number of moments `s` matched (default: [`Target::flow_moments`]). Checked against
    /// `n` when the flow starts.
    pub fn with_moments(mut self, s: usize) -> Result<Self, FlowError> {
        self.moments = Some(SettingError::at_least(
            "the number of moments matched",
            s,
            1,
        )?);
        Ok(self)
    }

    /// Barrier constant `ε > 0` (default `1e-12`, so moments settle about
    /// `ε^{1/4} = 0.001` above target).
    pub fn with_epsilon(mut self, epsilon: f64) -> Result<Self, FlowError> {
        self.epsilon = SettingError::positive("the barrier constant ε", epsilon)?;
        Ok(self)
    }

    /// Time horizon `T > 0`.
    pub fn with_horizon(mut self, horizon: f64) -> Result<Self, FlowError> {
        self.horizon = SettingError::positive("the horizon", horizon)?;
        Ok(self)
    }

    /// Stop when the cost falls below `cost` or the gradient norm below `gradient`.
    pub fn with_tolerances(mut self, cost: f64, gradient: f64) -> Result<Self, FlowError> {
        self.cost_tolerance = SettingError::non_negative("the cost tolerance", cost)?;
        self.gradient_tolerance = SettingError::non_negative("the gradient tolerance", gradient)?;
        Ok(self)
    }

    /// Relative and absolute error tolerances of the integrator (default `1e-6`, `1e-8`;
    /// the relative one at most `1e-2`).
    pub fn with_integrator_tolerances(mut self, rtol: f64, atol: f64) -> Result<Self, FlowError> {
        SettingError::positive("the relative integrator tolerance", rtol)?;
        SettingError::positive("the absolute integrator tolerance", atol)?;
        if rtol > 1e-2 {
            return Err(SettingError::TooLarge {
                name: "the relative integrator tolerance",
                max: 1e-2,
                value: rtol,
            }
            .into());
        }
        self.rtol = rtol;
        self.atol = atol;
        Ok(self)
    }

    /// Largest number of accepted integration steps (default [`DEFAULT_MAX_STEPS`]).
    pub fn with_max_steps(mut self, steps: usize) -> Result<Self, FlowError> {
        self.max_steps = SettingError::at_least("the step limit", steps, 1)?;
        Ok(self)
    }

    /// The integration method (default [`Integrator::Auto`]).
    pub fn with_integrator(mut self, integrator: Integrator) -> Self {
        self.integrator = integrator;
        self
    }

    /// About how many trajectory samples to keep, the start and the end among them (default
    /// [`DEFAULT_SAMPLES`], from 1 to [`MAX_SAMPLES`]). Memory does not grow with the
    /// number of steps.
    pub fn with_samples(mut self, samples: usize) -> Result<Self, FlowError> {
        // Every sample holds the whole formation, and the outputs write each one: 10⁷
        // samples of 7 robots took 51 s and 1.6 GB, 10⁸ would need 16 GB.
        self.samples =
            SettingError::count("the number of trajectory samples", samples, 1, MAX_SAMPLES)?;
        Ok(self)
    }

    /// The horizon.
    pub fn horizon(&self) -> f64 {
        self.horizon
    }

    /// The cost kind.
    pub fn cost(&self) -> CostKind {
        self.cost
    }

    /// The integration settings of the flow.
    fn integration(&self) -> Integration {
        Integration {
            horizon: self.horizon,
            rtol: self.rtol,
            atol: self.atol,
            max_steps: self.max_steps,
            integrator: self.integrator,
            samples: self.samples,
        }
    }
}

/// The closed-loop system for one target: the model and the cost to descend.
pub struct Controller {
    model: NetworkModel,
    n: usize,
    workspace: Option<Workspace>,
    cost: Box<dyn SpectralCost>,
    /// The cost without its barrier, for starts that cannot be brought into `F`.
    unbarred: Box<dyn SpectralCost>,
    barrier: Option<Barrier>,
    target_moments: Vec<f64>,
    target_eigenvalues: Option<Vec<f64>>,
    s: usize,
    /// The scale `σ` of the moment costs (1 for the paper's).
    sigma: f64,
    settings: FlowSettings,
    safety: Option<SafetyFilter>,
}

/// Where the start stood relative to the barrier's set `F = {x : m_k(x) > m*_k, k = 2..s}`,
/// and what was done about it.
#[derive(Debug, Clone, Serialize)]
pub struct StartReport {
    /// Whether the given start lies in `F` (always true for the eigenvalue cost, which has
    /// no barrier).
    pub in_feasible_set: bool,
    /// The remedy applied, if any.
    pub remedy: Option<String>,
    /// Whether the barrier acts in this run.
    pub barrier_active: bool,
    /// When the robots contracted into `F` first: the time the flow itself began.
    pub flow_started_at: f64,
}

/// What a flow did.
#[derive(Debug, Clone, Serialize)]
pub struct FlowReport {
    /// Cost descended.
    pub cost: CostKind,
    /// Moments matched.
    pub moments_matched: usize,
    /// Barrier constant, when a barrier was used.
    pub barrier_epsilon: Option<f64>,
    /// Scale `σ` of the moments (1 = the paper's unscaled moments).
    pub moment_scale: f64,
    /// The start formation (after any remedy).
    pub start: StartReport,
    /// Final positions, one row per robot.
    pub final_formation: Vec<Vec<f64>>,
    /// Target eigenvalues, when known.
    pub target_eigenvalues: Option<Vec<f64>>,
    /// Target moments.
    pub target_moments: Vec<f64>,
    /// Final spectrum, path, stopping reason and counts.
    #[serde(flatten)]
    pub motion: MotionReport,
    /// Final value of the descended cost (with barrier, when it acted).
    pub final_cost: f64,
    /// Final gradient norm.
    pub final_gradient_norm: f64,
    /// Wall-clock compute time.
    pub time_s: f64,
}

/// A flow's report and its sampled trajectory.
#[derive(Debug, Clone)]
pub struct Flow {
    /// The summary.
    pub report: FlowReport,
    /// Sample times (the start, the samples reached and the end).
    pub times: Vec<f64>,
    /// Stacked positions at the sample times.
    pub states: Vec<Vec<f64>>,
}

/// The paper's controller as a velocity field: `u = −∇_x(f_s + b_s)`.
struct GradientField<'a> {
    controller: &'a Controller,
    cost: &'a dyn SpectralCost,
    /// Whether `cost` carries the barrier, so that the flow must stay in `F`.
    barred: bool,
    /// The last point evaluated: the step loop evaluates each accepted point last, so
    /// `done`, `invariance_rows` and `jacobian` find it here.
    last: RefCell<LastPoint>,
}

/// A point the field evaluated: its cost, gradient norm and the groups that move as one
/// there.
struct LastPoint {
    x: Vec<f64>,
    cost: f64,
    gradient_norm: f64,
    /// The norm of the controller's velocity (the groups averaged).
    push: f64,
    merged: Option<Merged>,
}

impl<'a> GradientField<'a> {
    /// The field of `controller` descending `cost` (`barred`: with its barrier), with
    /// nothing evaluated yet.
    fn new(controller: &'a Controller, cost: &'a dyn SpectralCost, barred: bool) -> Self {
        GradientField {
            controller,
            cost,
            barred,
            last: RefCell::new(LastPoint {
                x: Vec::new(),
                cost: f64::INFINITY,
                gradient_norm: f64::INFINITY,
                push: f64::INFINITY,
                merged: None,
            }),
        }
    }

    /// The rows that keep each of [`Merged`]'s groups at `x` moving as one through the
    /// filter: `u_a − u_b = 0` for each row `b` of a group against its first row `a`.
    fn group_rows(&self, x: &[f64]) -> Vec<HalfSpace> {
        let Some(merged) = self.merged_at(x) else {
            return Vec::new();
        };
        let mut rows = Vec::new();
        for group in &merged.groups {
            for &b in &group[1..] {
                let mut normal = vec![0.0; x.len()];
                normal[group[0]] = 1.0;
                normal[b] = -1.0;
                rows.push(HalfSpace {
                    normal,
                    bound: 0.0,
                    bound_gradient: vec![0.0; x.len()],
                    equality: true,
                });
            }
        }
        rows
    }

    /// The groups that move as one at `x` ([`Merged`]), from the cache when `x` was
    /// evaluated last; the gradient is evaluated only where robots have met.
    fn merged_at(&self, x: &[f64]) -> Option<Merged> {
        {
            let last = self.last.borrow();
            if last.x.as_slice() == x {
                return last.merged.clone();
            }
        }
        let model = &self.controller.model;
        let pairs = Merged::met_pairs(model, x, self.controller.merge_gap());
        if pairs.is_empty() {
            return None;
        }
        let u: Vec<f64> = evaluate(model, x, self.cost)
            .gradient
            .iter()
            .map(|g| -g)
            .collect();
        Merged::find(model.dim, x, &u, &pairs)
    }

    /// Cost, gradient norm and the controller's speed (its velocity's norm, after the
    /// groups that move as one are averaged) at `x`, from the cache when `x` was
    /// evaluated last.
    fn at(&self, x: &[f64]) -> (f64, f64, f64) {
        if self.last.borrow().x.as_slice() != x {
            self.velocity(x);
        }
        let last = self.last.borrow();
        (last.cost, last.gradient_norm, last.push)
    }
}

impl VelocityField for GradientField<'_> {
    fn velocity(&self, x: &[f64]) -> Velocity {
        let e = evaluate(&self.controller.model, x, self.cost);
        let norm = e.gradient.iter().map(|g| g * g).sum::<f64>().sqrt();
        let mut u: Vec<f64> = e.gradient.iter().map(|g| -g).collect();
        let model = &self.controller.model;
        let merged = e
            .value
            .is_finite()
            .then(|| {
                let pairs = Merged::met_pairs(model, x, self.controller.merge_gap());
                Merged::find(model.dim, x, &u, &pairs)
            })
            .flatten();
        if let Some(merged) = &merged {
            merged.average_rows(&mut u, 1);
        }
        *self.last.borrow_mut() = LastPoint {
            x: x.to_vec(),
            cost: e.value,
            gradient_norm: norm,
            push: u.iter().map(|v| v * v).sum::<f64>().sqrt(),
            merged,
        };
        if e.value.is_finite() {
            Velocity::Move(u)
        } else {
            Velocity::Outside
        }
    }

    fn done(&self, x: &[f64], applied: &[f64]) -> Option<(String, Ending)> {
        let settings = &self.controller.settings;
        let (cost, gradient_norm, push) = self.at(x);
        if cost < settings.cost_tolerance {
            return Some((
                format!("cost {cost:.3e} below tolerance"),
                Ending::Converged,
            ));
        }
        // The gradient in x carries a factor c (the weights depend on c·x): at c = 10⁻¹²
        // the hexagon's start had a gradient of 2.5·10⁻¹⁰ and "converged" at t = 10⁻⁶
        // where it started. Below c = 1 the tolerance is the scale-free gradient's,
        // `‖∇_x‖/c`; above, it stays absolute (stricter).
        let tolerance = settings.gradient_tolerance * self.controller.model.c.min(1.0);
        let speed = applied.iter().map(|v| v * v).sum::<f64>().sqrt();
        if speed >= tolerance {
            return None;
        }
        // Slow is not held: a flow that crosses the tolerance a little ahead of its
        // gradient (the filter trimming 8–22% of a push of 1.0–1.4·10⁻⁹, on four sweep
        // targets) is still converging, and goes on until its gradient is below the
        // tolerance too. The push is the controller's velocity, in which robots that move
        // as one share their mean, not the raw gradient.
        if gradient_norm >= tolerance && speed >= HELD * push {
            return None;
        }
        Some(if gradient_norm < tolerance {
            // Every weight is a factor of the cost's gradient, so a formation whose
            // links have all vanished (robots many times 1/c apart: a start far away, or
            // a safety radius the target's links cannot span) is stationary however far
            // its spectrum is from the target's. That is no convergence.
            let m2 = crate::model::spectrum::moments_of_matrix(
                &self.controller.model.spectral_matrix(x),
                2,
            )[1];
            let target = self
                .controller
                .target_moments
                .get(1)
                .copied()
                .unwrap_or(0.0);
            if m2 < VANISHED * target {
                (
                    format!(
                        "gradient norm {gradient_norm:.3e} below tolerance, but the network \
                         has vanished (m_2 = {m2:.1e} against the target's {target:.3e}): a \
                         stationary point of the cost, not its target"
                    ),
                    Ending::Stationary,
                )
            } else {
                (
                    format!("gradient norm {gradient_norm:.3e} below tolerance"),
                    Ending::Converged,
                )
            }
        } else {
            (
                format!(
                    "the safety filter holds the robots at rest (gradient norm \
                     {gradient_norm:.3e}): a deadlock"
                ),
                Ending::Deadlock,
            )
        })
    }

    fn contains(&self, x: &[f64]) -> bool {
        !self.barred || self.controller.in_feasible_set(x)
    }

    /// The barrier's curvature grows without bound towards the wall of `F`: along a
    /// filtered 200-robot flow its largest eigenvalues reach 10⁷ while the rest stay
    /// below 10² (docs/safety.md, "Steps that hold a velocity").
    fn stiff(&self) -> bool {
        true
    }

    /// The control-barrier rows of `F`: `−∇m_kᵀu ≤ γ_F (m_k − m*_k)` for `k = 2..s`, so
    /// that along the filtered flow every margin decays at most as `e^{−γ_F t}` and `F`
    /// stays invariant. The barrier alone keeps the unfiltered flow in `F`, but the filter
    /// cuts its push wherever that push would bring robots too close, and a 200-robot flow
    /// was driven onto the wall of `F` (margin 7·10⁻¹¹) within t = 0.05, from where every
    /// step left `F`.
    ///
    /// And an equality `u_a = u_b` for each pair of stacked coordinates that moves as one
    /// ([`Merged`]): the controller's velocity gives a group one mean velocity, but the
    /// filter would part it again (each robot's speed limit scales its own velocity), and
    /// an ℓ1 tie parted and closed at every step: a 24-robot flow crawled at steps of
    /// 10⁻⁶, its held and instantaneous velocities 1–2 apart however short the step.
    fn invariance_rows(&self, x: &[f64], gain: f64) -> Vec<HalfSpace> {
        let mut rows = self.group_rows(x);
        if !self.barred {
            return rows;
        }
        let c = self.controller;
        let (m, gradients) = crate::control::costs::moment_gradients(&c.model, x, c.s);
        for k in 2..=c.s {
            let margin = m[k - 1] - c.target_moments[k - 1];
            if margin <= 0.0 {
                // Outside F: the field refuses `x` anyway.
                return Vec::new();
            }
            let g = &gradients[k - 1];
            rows.push(HalfSpace {
                normal: g.iter().map(|v| -v).collect(),
                bound: gain * margin,
                bound_gradient: g.iter().map(|v| gain * v).collect(),
                equality: false,
            });
        }
        rows
    }

    /// `∂u/∂x = −∇²(f_s + b_s)`, in closed form for the moment costs
    /// ([`crate::control::costs::hessian`]); the eigenvalue cost falls back to finite differences.
    fn jacobian(&self, x: &[f64], out: &mut DMatrix<f64>) -> bool {
        let model = &self.controller.model;
        // The closed form for moment costs, else the Gauss–Newton matrix for eigenvalue
        // costs; with neither, the caller falls back to finite differences.
        let h = crate::control::costs::hessian(model, x, self.cost)
            .or_else(|| crate::control::costs::gauss_newton_hessian(model, x, self.cost));
        match h {
            Some(h) => {
                *out = -h;
                // The merged robots' velocity is their mean (`velocity`), so is its
                // derivative; the pairs' own cone terms, opposite in the two rows, cancel.
                if let Some(merged) = self.merged_at(x) {
                    let columns = out.ncols();
                    merged.average_rows(out.as_mut_slice(), columns);
                }
                true
            }
            None => false,
        }
    }
}

/// How small the network's second moment must be against the target's for a stationary
/// flow to count as one whose network has vanished ([`Ending::Stationary`]): `m_2` is the
/// mean squared weight, so at 10⁻⁶ of the target's the links are a thousandth as strong.
const VANISHED: f64 = 1e-6;

/// A flow at rest under the filter is held by it ([`Ending::Deadlock`]) when its speed is
/// below `HELD` times the controller's: the filter takes away more than half of its push.
const HELD: f64 = 0.5;

/// Robots that have met and move on as one.
///
/// Under ℓ2 (and ℓ1) the weight `exp(−c‖x_i − x_j‖)` has a cone at `x_i = x_j`: when the
/// cost gains from a stronger link, the pair's term pulls the two robots together at a
/// speed that does not vanish as they meet, so they meet in finite time, and from then on
/// the term's direction flips with every crossing. The paper's law is then Filippov's:
/// the two move together with the mean of their velocities (the pair's own term,
/// antisymmetric, cancels in the mean). An integrator that follows the flipping field
/// instead takes steps of the size of the gap: a 50-robot flow made 64 000 BDF steps in
/// one unit of time after two robots met at t = 12.6, and did not reach its horizon.
///
/// Under ℓ1 the kink is not only where robots meet: `∂‖x_i − x_j‖₁/∂x_ir = sgn(x_ir − x_jr)`
/// jumps wherever the two share coordinate `r`, and the jump is the pair's own term in
/// that coordinate alone, opposite for the two robots. Filippov's solution slides along
/// the tie with the mean of the two robots' `r`-velocities, the others untouched. A
/// 24-robot ℓ1 flow in 3-D slid along one such tie (two robots 1.5·10⁻⁷ apart in `y`) with
/// every integrator at steps of 10⁻⁶–10⁻⁸, until the pace test stopped it at t = 0.05.
///
/// So robots closer than a gap that the integration cannot resolve
/// ([`Controller::merge_gap`]), in distance under ℓ2 and in one coordinate under ℓ1, and
/// approaching each other there, are one group, and the group's rows of the velocity get
/// their mean. They stay at the gap they met at, and part again as soon as their
/// velocities would pull them apart.
#[derive(Clone)]
struct Merged {
    /// Groups of more than one stacked coordinate (row `i·d + r` for robot `i`,
    /// coordinate `r`), each of which moves with its mean: a cluster's robots in every
    /// coordinate under ℓ2, robots tied in one coordinate under ℓ1. Rows ascending.
    groups: Vec<Vec<usize>>,
}

/// Two robots that have met: in distance (`None`, ℓ2), or in coordinate `r` (`Some(r)`,
/// ℓ1).
type Tie = (usize, usize, Option<usize>);

impl Merged {
    /// The pairs of robots at most `gap` apart at `x`, in distance under ℓ2 and in each
    /// coordinate under ℓ1 (none for diffsol's sparsity probe, whose states are NaN).
    fn met_pairs(model: &NetworkModel, x: &[f64], gap: f64) -> Vec<Tie> {
        let d = model.dim;
        let mut pairs = Vec::new();
        if !x.iter().all(|v| v.is_finite()) {
            return pairs;
        }
        match model.metric {
            Metric::L2 => {
                crate::model::neighbours::for_each_pair_within(x, d, 2.0 * gap, |i, j| {
                    if model
                        .metric
                        .distance(&x[i * d..(i + 1) * d], &x[j * d..(j + 1) * d])
                        <= gap
                    {
                        pairs.push((i, j, None));
                    }
                });
            }
            Metric::L1 => {
                // Per coordinate, the robots sorted by it: a tie is a run of values
                // within `gap` of each other. Pairs listed with i < j, in no particular
                // order (the groups they form do not depend on it).
                let n = x.len() / d;
                let mut order: Vec<usize> = (0..n).collect();
                for r in 0..d {
                    order.sort_by(|&a, &b| x[a * d + r].total_cmp(&x[b * d + r]));
                    for (k, &a) in order.iter().enumerate() {
                        for &b in &order[k + 1..] {
                            if x[b * d + r] - x[a * d + r] > gap {
                                break;
                            }
                            pairs.push((a.min(b), a.max(b), Some(r)));
                        }
                    }
                }
            }
        }
        pairs
    }

    /// The groups that the met `pairs` form under the velocities `u`, or `None` when no
    /// pair is approaching.
    fn find(dim: usize, x: &[f64], u: &[f64], pairs: &[Tie]) -> Option<Self> {
        let d = dim;
        if !u.iter().all(|v| v.is_finite()) {
            return None;
        }
        // Union–find over the stacked coordinates.
        let mut parent: Vec<usize> = (0..x.len()).collect();
        fn root(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        let mut any = false;
        for &(i, j, coordinate) in pairs {
            let coordinates = match coordinate {
                Some(r) => r..r + 1,
                None => 0..d,
            };
            // Approaching (or at rest relative to each other): the pair's pull wins over
            // the rest of the field, which differs by O(gap) between them.
            let closing: f64 = coordinates
                .clone()
                .map(|r| (x[i * d + r] - x[j * d + r]) * (u[i * d + r] - u[j * d + r]))
                .sum();
            if closing <= 0.0 {
                for r in coordinates {
                    let (a, b) = (root(&mut parent, i * d + r), root(&mut parent, j * d + r));
                    parent[a.max(b)] = a.min(b);
                }
                any = true;
            }
        }
        if !any {
            return None;
        }
        let mut by_root: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for row in 0..x.len() {
            let r = root(&mut parent, row);
            by_root.entry(r).or_default().push(row);
        }
        Some(Merged {
            groups: by_root.into_values().filter(|g| g.len() > 1).collect(),
        })
    }

    /// Replaces, in a column-major matrix of `columns` columns whose rows are the stacked
    /// coordinates (a velocity: one column), each group's rows by their mean.
    fn average_rows(&self, m: &mut [f64], columns: usize) {
        let rows = m.len() / columns;
        for group in &self.groups {
            let k = group.len() as f64;
            for col in 0..columns {
                let mean = group.iter().map(|&row| m[col * rows + row]).sum::<f64>() / k;
                for &row in group {
                    m[col * rows + row] = mean;
                }
            }
        }
    }
}

/// The contraction that brings a start into the barrier's set: every robot heads for the
/// start's centroid, `u_i = −α(x_i − c)`, which scales the formation by `e^{−αt}`
/// (through the safety filter when it is on), until every moment is at least `margin`
/// above its target, relative to its size ([`Controller::relative_margin`]). Without a
/// speed limit `α = 1`; with one, `v` (the safety filter's or the decentralized
/// controller's), `α = min(1, v/ρ)`, `ρ` the farthest robot's distance from `c`: the
/// farthest robot runs at the limit and the formation keeps its shape. Clipping each
/// robot's speed instead would bring the near robots in first and hand the flow another
/// shape than the start's (a hexagon's start spread over a 100 × 100 square then ended
/// at eigenvalue error 0.41, against 0.033 from the scaled copy).
struct Contraction<'a> {
    controller: &'a Controller,
    centroid: Vec<f64>,
    margin: f64,
    max_speed: Option<f64>,
}

impl Contraction<'_> {
    /// `α`, and the farthest robot with its distance `ρ` where the speed limit binds.
    fn rate(&self, x: &[f64]) -> (f64, Option<(usize, f64)>) {
        let Some(v) = self.max_speed else {
            return (1.0, None);
        };
        let (far, rho) = farthest(x, &self.centroid);
        if rho > v {
            (v / rho, Some((far, rho)))
        } else {
            (1.0, None)
        }
    }
}

/// The robot of `x` farthest from `centroid`, and its distance.
fn farthest(x: &[f64], centroid: &[f64]) -> (usize, f64) {
    x.chunks(centroid.len())
        .map(|xi| Metric::L2.distance(xi, centroid))
        .enumerate()
        .fold(
            (0, 0.0),
            |best, (i, rho)| if rho > best.1 { (i, rho) } else { best },
        )
}

impl VelocityField for Contraction<'_> {
    fn velocity(&self, x: &[f64]) -> Velocity {
        let d = self.centroid.len();
        let (alpha, _) = self.rate(x);
        Velocity::Move(
            x.iter()
                .enumerate()
                .map(|(k, v)| alpha * (self.centroid[k % d] - v))
                .collect(),
        )
    }

    fn done(&self, _x: &[f64], applied: &[f64]) -> Option<(String, Ending)> {
        let speed = applied.iter().map(|v| v * v).sum::<f64>().sqrt();
        (speed < 1e-9).then(|| {
            (
                "the safety filter holds the contracting robots at rest outside F".into(),
                Ending::Deadlock,
            )
        })
    }

    fn arrived(&self, x: &[f64]) -> bool {
        self.controller.relative_margin(x) >= self.margin
    }

    fn jacobian(&self, x: &[f64], out: &mut DMatrix<f64>) -> bool {
        let (alpha, bound) = self.rate(x);
        out.fill_with_identity();
        *out *= -alpha;
        // Held to the limit, α = v/ρ_j with ρ_j the farthest robot j's distance:
        // ∂u_i/∂x_j = −(x_i − c)·∂α/∂x_j = (v/ρ_j³)(x_i − c)(x_j − c)ᵀ besides −αI.
        if let Some((j, rho)) = bound {
            let d = self.centroid.len();
            let v = alpha * rho;
            let offset = |i: usize, r: usize| x[i * d + r] - self.centroid[r];
            for i in 0..x.len() / d {
                for r in 0..d {
                    for k in 0..d {
                        out[(i * d + r, j * d + k)] +=
                            v / rho.powi(3) * offset(i, r) * offset(j, k);
                    }
                }
            }
        }
        true
    }
}

/// How long the contraction into `F` may take at unlimited speed: `e^{−25}` shrinks a
/// formation by 10¹¹, past which no realizable target's moments lie. Under a speed limit
/// `v` a robot at distance `ρ` from the centroid first closes in at speed `v`, which
/// takes up to `ρ/v` more ([`contraction_horizon`]).
const CONTRACTION_HORIZON: f64 = 25.0;

/// [`CONTRACTION_HORIZON`] plus the time the farthest robot of `x` (its distance from
/// `centroid`) needs at `max_speed` to come within `max_speed` of the centroid, where the
/// exponential phase begins.
fn contraction_horizon(x: &[f64], centroid: &[f64], max_speed: Option<f64>) -> f64 {
    CONTRACTION_HORIZON + max_speed.map_or(0.0, |v| farthest(x, centroid).1 / v)
}

/// What the decentralized controller shares with the centralized one
/// ([`crate::control::decentralized`]): the model, the robots, the cost and its parts.
pub(crate) struct Law<'a> {
    pub model: &'a NetworkModel,
    pub n: usize,
    pub workspace: Option<&'a Workspace>,
    /// The cost with its barrier, when it has one.
    pub cost: &'a dyn SpectralCost,
    /// The cost without its barrier.
    pub unbarred: &'a dyn SpectralCost,
    pub barred: bool,
    pub s: usize,
    pub target_moments: &'a [f64],
    pub target_eigenvalues: Option<&'a [f64]>,
    pub cost_kind: CostKind,
    pub barrier_epsilon: Option<f64>,
    pub horizon: f64,
    pub samples: usize,
    /// The step limit ([`FlowSettings::with_max_steps`]); for the decentralized
    /// controller, of its control steps.
    pub max_steps: usize,
    pub sigma: f64,
}

impl Controller {
    /// The control law's parts, for the decentralized controller.
    pub(crate) fn law(&self) -> Law<'_> {
        Law {
            model: &self.model,
            n: self.n,
            workspace: self.workspace.as_ref(),
            cost: self.cost.as_ref(),
            unbarred: self.unbarred.as_ref(),
            barred: self.barrier.is_some(),
            s: self.s,
            target_moments: &self.target_moments,
            target_eigenvalues: self.target_eigenvalues.as_deref(),
            cost_kind: self.settings.cost,
            barrier_epsilon: self.barrier.as_ref().map(Barrier::epsilon),
            horizon: self.settings.horizon,
            samples: self.settings.samples,
            max_steps: self.settings.max_steps,
            sigma: self.sigma,
        }
    }
}

impl Controller {
    /// The paper's controller for a target's resolved spectrum: the moment cost `f_s` on
    /// the first `s` moments (default [`Target::flow_moments`]) with the barrier `b_s`,
    /// or the cost [`FlowSettings::with_cost`] names.
    ///
    /// ```
    /// use spectral_design::{Controller, FlowSettings, Target, TargetSpectrum};
    /// use spectral_design::control::flow::random_start;
    /// let t = Target::load("targets/hex.json".as_ref()).unwrap();
    /// let spectrum = TargetSpectrum::of(&t).unwrap();
    /// let settings = FlowSettings::default().with_moments(4).unwrap();
    /// let controller = Controller::new(&t, &spectrum, settings).unwrap();
    /// // The paper's random start: 7 robots uniform in the unit square.
    /// let flow = controller.flow(&random_start(7, 2, 1)).unwrap();
    /// let r = &flow.report;
    /// // The barrier keeps m_2..m_4 above target; the flow ends close to it.
    /// let above = &r.motion.outcome.moment_errors[1..];
    /// assert!(above.iter().all(|e| *e > 0.0 && *e < 0.05), "{above:?}");
    /// assert!(r.motion.ended_by == spectral_design::control::Ending::Horizon);
    /// ```
    pub fn new(
        target: &Target,
        spectrum: &TargetSpectrum,
        settings: FlowSettings,
    ) -> Result<Controller, FlowError> {
        let n = target.n;
        let s = settings.moments.unwrap_or(target.flow_moments());
        check_moments(target, s, spectrum.moments.len(), settings.cost)?;
        let target_moments: Vec<f64> = spectrum.leading_moments(s)?.to_vec();
        // The Laplacian's eigenvalues sit near the weighted degrees, so its unscaled
        // moments grow like (mean degree)^k and the paper's cost makes the flow fast
        // and stiff: on a 10-robot target the explicit integrator needed 10⁵ steps for
        // t = 0.5 where the adjacency flow of the same formation takes 89. Matching the
        // moments of L/σ with σ the target's mean degree m*_1 keeps every moment O(1).
        let sigma = match target.model.matrix {
            crate::model::network::NetworkMatrix::Laplacian if target_moments[0] > 0.0 => {
                moment_scale_for(target.model.matrix, n, s).max(target_moments[0])
            }
            _ => moment_scale_for(target.model.matrix, n, s),
        };
        let (cost, unbarred, barrier): (
            Box<dyn SpectralCost>,
            Box<dyn SpectralCost>,
            Option<Barrier>,
        ) = match settings.cost {
            CostKind::Eigen | CostKind::Custom => {
                let l = spectrum
                    .eigenvalues_or_why()
                    .map_err(FlowError::NoSpectrum)?
                    .to_vec();
                (
                    Box::new(EigenvalueCost::new(l.clone())),
                    Box::new(EigenvalueCost::new(l)),
                    None,
                )
            }
            kind => {
                let base = match kind {
                    CostKind::Weighted => {
                        MomentCost::relative_for(target.model.matrix, target_moments.clone())
                    }
                    _ => MomentCost::paper(target_moments.clone()),
                }
                .with_scale(sigma)
                .map_err(FlowError::Setting)?;
                let barrier = (s >= 2)
                    .then(|| {
                        Barrier::new(target_moments.clone(), settings.epsilon)
                            .and_then(|b| b.with_scale(sigma))
                    })
                    .transpose()
                    .map_err(FlowError::Setting)?;
                let cost: Box<dyn SpectralCost> = match &barrier {
                    Some(b) => {
                        Box::new(Sum::new(vec![Box::new(base.clone()), Box::new(b.clone())]))
                    }
                    None => Box::new(base.clone()),
                };
                (cost, Box::new(base), barrier)
            }
        };
        Ok(Controller {
            model: target.model,
            n,
            workspace: target.constraints.workspace.clone(),
            cost,
            unbarred,
            barrier,
            target_moments,
            target_eigenvalues: spectrum.eigenvalues.clone(),
            s,
            sigma,
            settings,
            safety: None,
        })
    }

    /// Descend a cost of the caller's instead of the one [`FlowSettings::with_cost`]
    /// picked: any [`SpectralCost`], a function of the sorted eigenvalues (and, if it
    /// says so, of the moments). The paper's barrier belongs to its moment cost, so this
    /// flow runs without one; the target is still used for the report's errors.
    ///
    /// ```
    /// use spectral_design::control::costs::SpectralCost;
    /// use spectral_design::{Controller, FlowSettings, Target, TargetSpectrum};
    ///
    /// /// Only the largest eigenvalue, driven to 1.5.
    /// struct Perron;
    /// impl SpectralCost for Perron {
    ///     fn value_and_derivative(&self, l: &[f64], d: &mut [f64]) -> f64 {
    ///         d.fill(0.0);
    ///         let top = l.len() - 1;
    ///         d[top] = l[top] - 1.5;
    ///         0.5 * d[top] * d[top]
    ///     }
    /// }
    ///
    /// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
    ///     "formation": [[0, 0], [1, 0], [0, 1], [1, 1]]}"#).unwrap();
    /// let spectrum = TargetSpectrum::of(&t).unwrap();
    /// let settings = FlowSettings::default().with_horizon(200.0).unwrap();
    /// let controller = Controller::new(&t, &spectrum, settings)
    ///     .unwrap()
    ///     .with_spectral_cost(Box::new(Perron));
    /// let start = spectral_design::control::flow::random_start(4, 2, 1);
    /// let flow = controller.flow(&start).unwrap();
    /// let top = *flow.report.motion.outcome.final_eigenvalues.last().unwrap();
    /// assert!((top - 1.5).abs() < 1e-3, "{top}");
    /// ```
    pub fn with_spectral_cost(mut self, cost: Box<dyn SpectralCost>) -> Controller {
        // `unbarred` is only descended when a barrier exists: left as it is.
        self.cost = cost;
        self.barrier = None;
        self.settings.cost = CostKind::Custom;
        self
    }

    /// Pass the controller's velocities through a safety filter.
    pub fn with_safety(mut self, filter: SafetyFilter) -> Result<Controller, FlowError> {
        same_dimension(&filter, self.model.dim)?;
        self.safety = Some(filter);
        Ok(self)
    }

    /// The safety filter, when one is on.
    pub fn safety(&self) -> Option<&SafetyFilter> {
        self.safety.as_ref()
    }

    /// The descended cost and its gradient at stacked positions `x`.
    pub fn evaluate(&self, x: &[f64]) -> crate::control::costs::Evaluation {
        evaluate(&self.model, x, self.cost.as_ref())
    }

    /// Whether `x` lies in the barrier's set `F` (every `m_k(x) > m*_k`, `k = 2..s`).
    pub fn in_feasible_set(&self, x: &[f64]) -> bool {
        self.feasible_margin(x) > 0.0
    }

    /// `min_{k=2..s} (m_k(x) − m*_k)`: how far `x` is inside `F` (`+∞` for `s = 1`).
    fn feasible_margin(&self, x: &[f64]) -> f64 {
        self.margin_by(x, |_| 1.0)
    }

    /// `min_{k=2..s} (m_k(x) − m*_k)/size(m*_k)`.
    fn margin_by(&self, x: &[f64], size: impl Fn(f64) -> f64) -> f64 {
        let a = self.model.spectral_matrix(x);
        let m = crate::model::spectrum::moments_of_matrix(&a, self.s);
        (2..=self.s)
            .map(|k| (m[k - 1] - self.target_moments[k - 1]) / size(self.target_moments[k - 1]))
            .fold(f64::INFINITY, f64::min)
    }

    /// `min_{k=2..s} (m_k(x) − m*_k)/max(1, |m*_k|)`: how far `x` is inside `F`, relative
    /// to the size of the moments.
    ///
    /// The contraction into `F` stops at a relative margin: the moments grow with `n`
    /// (`m_4` is about 8700 for 200 robots at the paper's density), and an absolute margin
    /// of `ε^{1/4} = 10⁻³` on them is `10⁻⁷` relative, so close to the wall that the first
    /// implicit step's Newton iterates crossed it and the flow stopped at t = 0.011.
    fn relative_margin(&self, x: &[f64]) -> f64 {
        self.margin_by(x, |m| m.abs().max(1.0))
    }

    /// Whether `start` can be flowed: see [`check_start`].
    pub fn check_start(&self, start: &Formation) -> Result<(), FlowError> {
        check_start_shape(self.model, self.n, self.safety.as_ref(), start)
    }

    /// Run the flow from `start`.
    pub fn flow(&self, start: &Formation) -> Result<Flow, FlowError> {
        self.flow_with_progress(start, &|_| {})
    }

    /// Run the flow from `start`, calling `progress` with the controller time after every
    /// accepted step (for a progress bar).
    pub fn flow_with_progress(
        &self,
        start: &Formation,
        progress: &dyn Fn(f64),
    ) -> Result<Flow, FlowError> {
        let clock = Instant::now();
        self.check_start(start)?;
        let (entry, start_report) = self.enter_feasible_set(start, None);
        let x_start = entry.as_ref().map_or(start.coords(), |m| m.last()).to_vec();
        let t0 = start_report.flow_started_at;
        // A start that no contraction brings into F runs without the barrier, which would
        // be infinite along its whole path.
        let barred = start_report.barrier_active && self.barrier.is_some();
        let cost: &dyn SpectralCost = if barred || self.barrier.is_none() {
            self.cost.as_ref()
        } else {
            self.unbarred.as_ref()
        };
        let field = GradientField::new(self, cost, barred);
        let settings = &self.settings;
        let flow = integrate(
            &field,
            self.safety.as_ref(),
            &self.model,
            self.workspace.as_ref(),
            t0,
            &x_start,
            settings.integration(),
            progress,
        );
        let motion = match entry {
            Some(entry) => entry.then(flow),
            None => flow,
        };
        let x_final = motion.last();
        let final_eval = evaluate(&self.model, x_final, cost);
        if !final_eval.value.is_finite() || final_eval.gradient.iter().any(|g| !g.is_finite()) {
            return Err(FlowError::NonFinite {
                t: *motion.times.last().expect("a motion has a time"),
            });
        }
        let report = FlowReport {
            cost: self.settings.cost,
            moments_matched: self.s,
            barrier_epsilon: self.barrier.as_ref().map(Barrier::epsilon),
            moment_scale: self.sigma,
            start: start_report,
            final_formation: x_final
                .chunks(self.model.dim)
                .map(<[f64]>::to_vec)
                .collect(),
            target_eigenvalues: self.target_eigenvalues.clone(),
            target_moments: self.target_moments.clone(),
            motion: MotionReport::of(
                &self.model,
                &motion,
                self.target_eigenvalues.as_deref(),
                &self.target_moments,
            ),
            final_cost: final_eval.value,
            final_gradient_norm: final_eval
                .gradient
                .iter()
                .map(|g| g * g)
                .sum::<f64>()
                .sqrt(),
            time_s: clock.elapsed().as_secs_f64(),
        };
        Ok(Flow {
            report,
            times: motion.times,
            states: motion.states,
        })
    }

    /// Robots closer than this have met ([`Merged`]): 100 times the integrator's absolute
    /// tolerance. Where the pair's pull flips with every crossing, BDF's steps leave the
    /// two robots wherever its error test allows, which is `atol` and a little more (a
    /// 50-robot flow's pair chattered at 2–6·10⁻⁸ with `atol` = 10⁻⁸): a smaller gap is
    /// never entered. At the default `atol` the gap is 10⁻⁶, which moves the merged
    /// pair's weight from 1 by at most `10⁻⁶·c`.
    fn merge_gap(&self) -> f64 {
        100.0 * self.settings.atol
    }

    /// The barrier needs a start in `F`. Every `m_k`, `k ≥ 2`, increases strictly with
    /// every weight (closed walks have positive weight), and contracting a formation about
    /// its centroid increases every weight, towards the complete graph whose moments
    /// exceed any realizable target's. So contracting far enough always enters `F`. The
    /// robots make that contraction as a motion, `u_i = −(x_i − c)` (a straight line
    /// towards the centroid each, through the safety filter when it is on, so that they
    /// slide past each other rather than closer than the radius), recorded in the
    /// trajectory, until every moment is `ε^{1/4}·max(1, |m*_k|)` above its target: the
    /// distance at which the barrier's push balances the cost's pull, relative to the size
    /// of the moments ([`Controller::relative_margin`]), so that the flow does not start
    /// against the wall.
    ///
    /// `max_speed` limits each robot's speed (the decentralized controller's limit); with
    /// the safety filter on, its speed limit holds instead. Either way the contraction may
    /// take `ρ/v` longer, `ρ` the farthest robot's distance from the centroid.
    pub(crate) fn enter_feasible_set(
        &self,
        start: &Formation,
        max_speed: Option<f64>,
    ) -> (Option<Motion>, StartReport) {
        let x0 = start.coords();
        let margin = self.settings.epsilon.powf(0.25);
        if self.barrier.is_none() || self.feasible_margin(x0) > 0.0 {
            return (
                None,
                StartReport {
                    in_feasible_set: true,
                    remedy: None,
                    barrier_active: self.barrier.is_some(),
                    flow_started_at: 0.0,
                },
            );
        }
        let d = self.model.dim;
        let n = self.n;
        let mut centroid = vec![0.0; d];
        for i in 0..n {
            for r in 0..d {
                centroid[r] += x0[i * d + r] / n as f64;
            }
        }
        let limit = self.safety.as_ref().map(|f| f.max_speed).or(max_speed);
        let mut settings = self.settings.integration();
        settings.horizon = contraction_horizon(x0, &centroid, limit);
        let field = Contraction {
            controller: self,
            centroid,
            margin,
            max_speed: limit,
        };
        let motion = integrate(
            &field,
            self.safety.as_ref(),
            &self.model,
            self.workspace.as_ref(),
            0.0,
            x0,
            settings,
            &|_| {},
        );
        let t = *motion.times.last().expect("a motion has a time");
        let inside = self.feasible_margin(motion.last()) > 0.0;
        let s = self.s;
        let report = if motion.ending == Ending::Converged && inside {
            StartReport {
                in_feasible_set: false,
                remedy: Some(format!(
                    "the start is outside F = {{m_k > m*_k, k = 2..{s}}}; the robots first \
                     contract towards their centroid over t ∈ [0, {t:.4}]{}, until every \
                     moment m_k is ε^(1/4)·max(1, |m*_k|) above its target (ε^(1/4) = \
                     {margin:.1e})",
                    if self.safety.is_some() {
                        " through the safety filter"
                    } else {
                        ""
                    }
                )),
                barrier_active: true,
                flow_started_at: t,
            }
        } else {
            let why = if inside {
                "the contraction stopped just inside it"
            } else if self.safety.is_some() {
                "no contraction that keeps the safety radius enters it"
            } else {
                "no contraction enters it (the target moments are at least the complete graph's)"
            };
            StartReport {
                in_feasible_set: false,
                remedy: Some(format!(
                    "the start is outside F = {{m_k > m*_k, k = 2..{s}}} and {why}; the \
                     robots contracted over t ∈ [0, {t:.4}] and the flow runs from there \
                     without the barrier"
                )),
                barrier_active: false,
                flow_started_at: t,
            }
        };
        (Some(motion), report)
    }
}

/// Whether a flow of `cost` can match `s` moments of `target`, of the `available` ones
/// it determines: `1..=available`, and for a moment cost on an adjacency target more
/// than `m_1`, which is 0 at every formation. Checked by [`Controller::new`], and by the
/// pipeline before its design.
pub(crate) fn check_moments(
    target: &Target,
    s: usize,
    available: usize,
    cost: CostKind,
) -> Result<(), FlowError> {
    if s < 1 || s > available {
        return Err(FlowError::Moments {
            asked: s,
            available,
            n: target.n,
        });
    }
    if s == 1
        && target.model.matrix == crate::model::network::NetworkMatrix::Adjacency
        && matches!(cost, CostKind::Moments | CostKind::Weighted)
    {
        return Err(FlowError::TrivialMoments);
    }
    Ok(())
}

/// Whether `start` can be driven for `target`: the target's number of robots and
/// dimension, coordinates within ±10⁶·max(1, 1/c), no two robots at one position, and,
/// when a safety filter is on, the safety radius and the filter's workspace. The filter keeps a safe
/// formation safe; it cannot repair an unsafe one.
///
/// ```
/// use spectral_design::{control::flow::check_start, Formation, Target};
/// let t = Target::from_json(r#"{"dim": 1, "c": 1, "metric": "l2",
///     "formation": [[0], [1], [3]]}"#).unwrap();
/// let ok = Formation::new(1, vec![0.0, 0.5, 2.0]).unwrap();
/// assert!(check_start(&t, None, &ok).is_ok());
/// let wrong = Formation::new(1, vec![0.0, 0.5]).unwrap();
/// assert!(check_start(&t, None, &wrong).is_err());
/// ```
pub fn check_start(
    target: &Target,
    safety: Option<&SafetyFilter>,
    start: &Formation,
) -> Result<(), FlowError> {
    check_start_shape(target.model, target.n, safety, start)
}

/// The largest start coordinate [`check_start`] accepts: `10⁶·max(1, 1/c)`.
fn start_limit(model: &NetworkModel) -> f64 {
    1e6 * (1.0 / model.c).max(1.0)
}

pub(crate) fn check_start_shape(
    model: NetworkModel,
    n: usize,
    safety: Option<&SafetyFilter>,
    start: &Formation,
) -> Result<(), FlowError> {
    if start.dim() != model.dim || start.n() != n {
        return Err(FlowError::StartShape {
            got_n: start.n(),
            got_d: start.dim(),
            n,
            d: model.dim,
        });
    }
    // The target's own length scale is 1/c (its lengths may reach 1e100/c): a start on a
    // target with c = 1e-8 lies at 10⁸ and more.
    let limit = start_limit(&model);
    if let Some(k) = start.coords().iter().position(|v| v.abs() > limit) {
        return Err(FlowError::FarStart {
            robot: k / model.dim,
            value: start.coords()[k],
            limit,
        });
    }
    if let Some((i, j)) = start.coincident_pair() {
        return Err(FlowError::Coincident(i, j));
    }
    if let Some(f) = safety {
        same_dimension(f, model.dim)?;
        if let Some(e) = f.violation(start.coords()) {
            return Err(FlowError::UnsafeStart(e));
        }
    }
    Ok(())
}

/// A random start as in the paper: `n` robots uniform in the unit square (cube, segment),
/// reproducible from `seed`; beyond 10 robots in the larger box that keeps the paper's
/// density ([`start_box_side`](crate::model::network::start_box_side)).
///
/// ```
/// use spectral_design::control::flow::random_start;
/// let a = random_start(7, 2, 42);
/// assert_eq!(a, random_start(7, 2, 42));
/// assert!(a.coords().iter().all(|v| (0.0..1.0).contains(v)));
/// ```
pub fn random_start(n: usize, dim: usize, seed: u64) -> Formation {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let side = crate::model::network::start_box_side(n, dim);
    let coords =
        crate::model::network::uniform_in_box(&mut rng, n, &vec![0.0; dim], &vec![side; dim]);
    Formation::new(dim, coords).expect("n ≥ 2 and 1 ≤ dim ≤ 3 are the caller's to ensure")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::network::Metric;

    /// At rest under the filter: a speed below the tolerance is a deadlock only when the
    /// filter has taken away more than half of the push; a speed that trails a gradient
    /// just above the tolerance is a flow still converging, and it goes on.
    #[test]
    fn a_flow_is_held_only_when_the_filter_takes_most_of_its_push() {
        fn field(c: &Controller) -> GradientField<'_> {
            GradientField::new(c, c.cost.as_ref(), true)
        }
        let hexagon: Vec<[f64; 2]> = (0..6)
            .map(|k| f64::from(k) * std::f64::consts::FRAC_PI_3)
            .map(|a| [a.cos(), a.sin()])
            .chain([[0.0, 0.0]])
            .collect();
        let t = Target::from_json(
            &serde_json::json!({"dim": 2, "c": 1, "metric": "l2", "formation": hexagon})
                .to_string(),
        )
        .unwrap();
        let ts = TargetSpectrum::of(&t).unwrap();
        let with_tolerance = |gradient: f64| {
            let settings = FlowSettings::default()
                .with_tolerances(1e-300, gradient)
                .unwrap();
            Controller::new(&t, &ts, settings).unwrap()
        };
        // The hexagon shrunk by a tenth and jittered: every weight larger, so inside F,
        // and off the target, so the gradient does not vanish.
        let x: Vec<f64> = hexagon
            .iter()
            .flatten()
            .enumerate()
            .map(|(k, v)| 0.9 * v + 1e-2 * (k as f64).sin())
            .collect();
        let probe = with_tolerance(1e-9);
        assert!(probe.in_feasible_set(&x));
        let Velocity::Move(u) = field(&probe).velocity(&x) else {
            panic!("x is inside F");
        };
        let g = u.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(g > 1e-6, "{g}");
        let scaled = |k: f64| u.iter().map(|v| k * v).collect::<Vec<f64>>();
        // The gradient just above the tolerance, the speed below it.
        let above = with_tolerance(0.99 * g);
        let f = field(&above);
        assert_eq!(
            f.done(&x, &scaled(0.9)),
            None,
            "trimmed by 10%: still moving"
        );
        let held = f.done(&x, &scaled(0.3)).expect("trimmed by 70%: held");
        assert_eq!(held.1, Ending::Deadlock, "{}", held.0);
        // The gradient below the tolerance too: converged.
        let below = with_tolerance(1.01 * g);
        let done = field(&below).done(&x, &scaled(0.9)).expect("converged");
        assert_eq!(done.1, Ending::Converged, "{}", done.0);
    }

    /// Under ℓ1 two robots that share one coordinate and close in it move with the mean
    /// of that coordinate's velocities, and only that coordinate; under ℓ2 the same two
    /// robots, far apart, are no cluster.
    #[test]
    fn an_l1_tie_averages_only_its_coordinate() {
        let gap = 1e-6;
        // Robots 0 and 1 tied in x (2e-7 apart), 0.8 apart in y; robot 2 elsewhere.
        let x = [0.0, 0.0, 2e-7, 0.8, 0.5, 0.3];
        // Closing in x (robot 0 moves right, robot 1 left), parting in y.
        let u = [1.0, -0.5, -0.2, 0.7, 0.4, 0.1];
        let l1 = NetworkModel::new(2, 1.0, Metric::L1).unwrap();
        let pairs = Merged::met_pairs(&l1, &x, gap);
        assert_eq!(pairs, vec![(0, 1, Some(0))]);
        let merged = Merged::find(2, &x, &u, &pairs).expect("closing in x");
        let mut v = u;
        merged.average_rows(&mut v, 1);
        assert_eq!(v, [0.4, -0.5, 0.4, 0.7, 0.4, 0.1]);
        // Parting in x: no group, the velocities stay.
        let apart = [-1.0, -0.5, 0.2, 0.7, 0.4, 0.1];
        assert!(Merged::find(2, &x, &apart, &pairs).is_none());
        // Under ℓ2 the two are 0.8 apart: no tie.
        let l2 = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
        assert!(Merged::met_pairs(&l2, &x, gap).is_empty());
        // Coincident robots under ℓ2 merge in every coordinate.
        let y = [0.0, 0.0, 2e-7, 1e-7, 0.5, 0.3];
        let pairs = Merged::met_pairs(&l2, &y, gap);
        assert_eq!(pairs, vec![(0, 1, None)]);
        let mut w = u;
        Merged::find(2, &y, &u, &pairs)
            .expect("closing")
            .average_rows(&mut w, 1);
        let want = [0.4, 0.1, 0.4, 0.1, 0.4, 0.1];
        assert!(
            w.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-15),
            "{w:?}"
        );
    }
}
