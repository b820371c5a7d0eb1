//! Moving robots: the integration loop shared by the gradient flow ([`crate::control::flow`])
//! and the design-then-go controller ([`crate::control::direct`]), with the optional safety filter
//! ([`crate::control::safety`]) between the controller and the robots, and the path statistics
//! both report.
//!
//! A controller is a [`VelocityField`]; [`integrate`] runs it with one of diffsol's
//! error-controlled methods ([`Integrator`]): by default variable-order BDF, which the
//! paper's flow needs because it is stiff (docs/controller.md). Every method runs through
//! the same step loop, which
//!
//! - rejects any step whose end point the controller refuses (outside the barrier's set
//!   `F`) or that brings two robots closer than the safety radius or out of the
//!   workspace, and retries it shorter;
//! - records at most a fixed number of samples from the dense output, so memory does not
//!   grow with the number of steps;
//! - measures the path (closest approach, path lengths, workspace) over every accepted
//!   step, with the closest approach of each pair on each straight segment in closed
//!   form.

use std::cell::{Cell, RefCell};

use diffsol::{
    FaerMat, OdeBuilder, OdeEquations, OdeSolverConfig, OdeSolverMethod, OdeSolverState,
    OdeSolverStopReason, Tableau, TableauMat, TableauVec, Vector,
};
use nalgebra::DMatrix;
use serde::Serialize;

use crate::control::safety::{
    Curvature, HalfSpace, SafetyError, SafetyFilter, SafetyReport, workspace_limit,
};
use crate::model::network::{Metric, NetworkModel};
use crate::model::target::Workspace;

/// What a controller asks of the robots at one point.
pub enum Velocity {
    /// Move with these stacked velocities.
    Move(Vec<f64>),
    /// The point is outside the controller's domain (the barrier's set `F`); a step that
    /// reaches it is rejected.
    Outside,
}

/// How a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Ending {
    /// The controller's own stopping rule: it reached its goal.
    Converged,
    /// The robots came to rest short of the goal because the safety filter holds them.
    Deadlock,
    /// The robots came to rest at a stationary point of the cost that is not its goal:
    /// every link of the network has vanished, and the cost's gradient with it.
    Stationary,
    /// The time horizon.
    Horizon,
    /// The step limit.
    StepLimit,
    /// A safety-QP failure: the robots stopped.
    SafetyStop,
    /// Every step from some point on left the controller's domain or the safe set, however
    /// short: the motion cannot go on from there.
    Blocked,
    /// The integrator gave up (steps too small, Newton iterations failing).
    IntegratorError,
}

impl Ending {
    /// A short description for tables.
    pub fn describe(self) -> &'static str {
        match self {
            Ending::Converged => "its stopping rule",
            Ending::Deadlock => "deadlock (filter)",
            Ending::Stationary => "stationary point (no links)",
            Ending::Horizon => "horizon",
            Ending::StepLimit => "step limit",
            Ending::SafetyStop => "safety stop",
            Ending::Blocked => "blocked",
            Ending::IntegratorError => "integrator failure",
        }
    }
}

/// A controller: a velocity for every formation, and a rule saying when it is done.
pub trait VelocityField {
    /// The velocity the controller asks for at stacked positions `x`.
    fn velocity(&self, x: &[f64]) -> Velocity;

    /// Called at each accepted point with the velocity actually applied; `Some` ends the
    /// motion, with its reason and how it ended.
    fn done(&self, x: &[f64], applied: &[f64]) -> Option<(String, Ending)>;

    /// Whether `x` lies in the controller's domain, for the samples the motion records
    /// inside a step (the end of each step is checked through [`Self::velocity`]): a
    /// cheaper test than a velocity where the controller has one. Everywhere by default.
    fn contains(&self, _x: &[f64]) -> bool {
        true
    }

    /// A region the motion ends on entering, located on the dense output between two
    /// accepted steps to a relative `1e-6` of the step (used to stop a contraction exactly
    /// where it enters the barrier's set). `false` everywhere by default.
    fn arrived(&self, _x: &[f64]) -> bool {
        false
    }

    /// The Jacobian `∂u/∂x` of the velocity at `x`, column-major into `out` (`nd × nd`),
    /// when the controller knows it in closed form; `false` (the default) lets the
    /// integrator take forward differences of [`VelocityField::velocity`].
    fn jacobian(&self, _x: &[f64], _out: &mut DMatrix<f64>) -> bool {
        false
    }

    /// Whether the field is stiff through the safety filter: its curvature spread over
    /// many orders of magnitude (the paper's barrier), so that the filtered field's kinks
    /// defeat Newton's iterations at scale and [`Integrator::Auto`] runs it by
    /// [`Integrator::ProjectedEuler`] from [`PROJECTED_FROM`] robots. `false` by default:
    /// a smooth field (go-to-goal) is integrated faster by BDF's higher orders.
    fn stiff(&self) -> bool {
        false
    }

    /// Rows the safety filter must add to its QP at `x` to keep the controller's own
    /// domain invariant ([`SafetyFilter::filter_keeping`]), given the filter's gain `γ`.
    /// The filter changes the velocity, and a field that keeps its domain by itself (a
    /// barrier's gradient) need not keep it once filtered. None by default.
    fn invariance_rows(&self, _x: &[f64], _gain: f64) -> Vec<HalfSpace> {
        Vec::new()
    }
}

/// The integration method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
#[non_exhaustive]
pub enum Integrator {
    /// [`Integrator::Bdf`], handing over to [`Integrator::Dopri5`] for the rest of the
    /// motion if BDF stalls (its Newton iterations failing step after step while the time
    /// barely advances): a velocity field that jumps, such as the ℓ1 gradient where two
    /// robots share a coordinate, has no implicit step that converges across the jump. A
    /// stiff motion ([`VelocityField::stiff`]) through the safety filter of
    /// [`PROJECTED_FROM`] robots or more runs with [`Integrator::ProjectedEuler`] instead.
    /// The default.
    Auto,
    /// diffsol's variable-order BDF (NDF variant, orders 1–5), Newton with a
    /// finite-difference or analytic Jacobian reused across steps. The default: the
    /// paper's flow is stiff.
    Bdf,
    /// diffsol's ESDIRK34 (L-stable, order 3, four implicit stages).
    Esdirk34,
    /// diffsol's TR-BDF2 (L-stable, order 2).
    TrBdf2,
    /// Dormand–Prince 5(4), explicit, with its order-4 dense output (Hairer's DOPRI5
    /// coefficients on diffsol's explicit Runge–Kutta driver). Kept for comparison: on
    /// the paper's stiff flow it needs orders of magnitude more steps.
    Dopri5,
    /// The decentralized controller's sampled data ([`crate::control::decentralized`]):
    /// each robot holds its velocity over a control period, so the positions advance by
    /// the period times the velocity. Not an ODE method: [`integrate`] runs it as
    /// [`Integrator::Dopri5`].
    SampledData,
    /// Linearly implicit Euler on the filtered flow, as robots with a control period run
    /// it: each step holds one velocity, the solution of one QP, the safety filter's with
    /// the controller's curvature over the step and rows that keep the radius along the
    /// whole step ([`SafetyFilter::step_keeping`]). First order, its step chosen from the
    /// difference between the held velocity and the filtered velocity at the step's
    /// start. The filtered field has a kink wherever a constraint becomes active, and a
    /// 200-robot field has them 10⁻⁷ apart: the QP takes each in its stride, where
    /// Newton's iterations on the field itself do not converge (docs/safety.md, "Steps
    /// that hold a velocity").
    ProjectedEuler,
}

impl Integrator {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Integrator::Auto => "auto",
            Integrator::Bdf => "bdf",
            Integrator::Esdirk34 => "esdirk34",
            Integrator::TrBdf2 => "tr-bdf2",
            Integrator::Dopri5 => "dopri5",
            Integrator::SampledData => "sampled-data",
            Integrator::ProjectedEuler => "projected-euler",
        }
    }

    /// Whether the method solves implicit stages (and so uses a Jacobian).
    pub fn is_implicit(self) -> bool {
        !matches!(self, Integrator::Dopri5 | Integrator::SampledData)
    }
}

/// The default number of trajectory samples.
pub const DEFAULT_SAMPLES: usize = 2000;

/// The most trajectory samples a motion keeps
/// ([`FlowSettings::with_samples`](crate::control::flow::FlowSettings::with_samples)).
pub const MAX_SAMPLES: usize = 1_000_000;

/// The default step limit of a motion: a motion that reaches it stops there and says so.
pub const DEFAULT_MAX_STEPS: usize = 1_000_000;

/// Integration settings shared by every controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Integration {
    /// Time horizon (added to the start time).
    pub horizon: f64,
    /// Relative tolerance.
    pub rtol: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Largest number of accepted steps.
    pub max_steps: usize,
    /// The method.
    pub integrator: Integrator,
    /// About how many trajectory samples to keep, the start and the end among them
    /// ([`sample_times`]).
    pub samples: usize,
}

impl Integration {
    /// Settings with the default method ([`Integrator::Auto`]), [`DEFAULT_MAX_STEPS`] and
    /// [`DEFAULT_SAMPLES`] samples.
    ///
    /// ```
    /// use spectral_design::control::motion::{Integration, Integrator};
    /// let s = Integration::new(10.0, 1e-6, 1e-9);
    /// assert_eq!(s.integrator, Integrator::Auto);
    /// ```
    pub fn new(horizon: f64, rtol: f64, atol: f64) -> Integration {
        Integration {
            horizon,
            rtol,
            atol,
            max_steps: DEFAULT_MAX_STEPS,
            integrator: Integrator::Auto,
            samples: DEFAULT_SAMPLES,
        }
    }
}

/// The sample times of a motion from `t0` over `horizon`: half of `count` spaced
/// logarithmically from `horizon·10⁻⁶` after `t0` (the fast transient, where the paper's
/// flow does its moving), half uniformly, merged, with `t0` first. Times beyond where the
/// motion ends are simply not reached. A motion whose first step is shorter than
/// `horizon·10⁻⁶` starts its logarithmic half there instead ([`sample_times_from`]).
///
/// ```
/// use spectral_design::control::motion::sample_times;
/// let t = sample_times(0.0, 2000.0, 2000);
/// assert_eq!(t[0], 0.0);
/// assert!(t.len() <= 2001 && *t.last().unwrap() == 2000.0);
/// // The early transient is resolved: more than a hundred samples before t = 1.
/// assert!(t.iter().filter(|&&v| v < 1.0).count() > 100);
/// ```
pub fn sample_times(t0: f64, horizon: f64, count: usize) -> Vec<f64> {
    sample_times_from(t0, horizon, count, horizon * 1e-6)
}

/// [`sample_times`] with the logarithmic half from `first` after `t0`.
///
/// ```
/// use spectral_design::control::motion::sample_times_from;
/// let t = sample_times_from(1.0, 2000.0, 2000, 1e-8);
/// assert_eq!((t[0], t[1]), (1.0, 1.0 + 1e-8));
/// assert!(t.iter().filter(|&&v| v < 1.002).count() > 200);
/// ```
pub fn sample_times_from(t0: f64, horizon: f64, count: usize, first: f64) -> Vec<f64> {
    let mut t = vec![t0];
    if count == 0 || horizon <= 0.0 {
        return t;
    }
    let logs = count / 2;
    let uniform = count - logs;
    for k in 0..logs {
        let f = if logs > 1 {
            k as f64 / (logs - 1) as f64
        } else {
            1.0
        };
        t.push(t0 + first * (horizon / first).powf(f));
    }
    for k in 1..=uniform {
        t.push(t0 + horizon * k as f64 / uniform as f64);
    }
    t.sort_by(f64::total_cmp);
    // Merge samples closer than a relative 1e-9 (the log and uniform grids share their
    // end point).
    t.dedup_by(|b, a| (*b - *a).abs() <= 1e-9 * (1.0 + a.abs()));
    t
}

/// Distances and path lengths along a motion, over every accepted step.
#[derive(Debug, Clone, Serialize)]
pub struct PathStats {
    /// Smallest distance between two robots along the path, in the target's metric: the
    /// exact closest approach of every pair on every straight segment between accepted
    /// states.
    pub min_distance: f64,
    /// Euclidean path length of each robot (the polygon through the accepted states).
    pub path_length: Vec<f64>,
    /// Sum of the path lengths.
    pub total_path_length: f64,
    /// Largest path length.
    pub max_path_length: f64,
    /// Settling time: the first sampled time after which no robot strays more than 0.1%
    /// of the final formation's diameter from its final position.
    pub settling_time: f64,
    /// The farthest any robot was outside the workspace along the path (0 when every
    /// robot stayed inside, or when the target has no workspace).
    pub max_workspace_violation: f64,
    /// The farthest a robot is outside the workspace at the end.
    pub final_workspace_violation: f64,
}

/// The closest approach of two points moving in straight lines, `p(s) = p0 + s·(p1 − p0)`
/// and `q(s) = q0 + s·(q1 − q0)` for `s ∈ [0, 1]`, under `metric`.
///
/// For ℓ2 the squared distance is a quadratic in `s`, minimised at
/// `s* = −r₀·Δr / |Δr|²` clamped to `[0, 1]`. For ℓ1 it is convex and piecewise linear,
/// so its minimum is at an end point or where one coordinate of the difference crosses
/// zero.
///
/// ```
/// use spectral_design::control::motion::segment_distance;
/// use spectral_design::Metric;
/// // Two robots swapping places on a line pass through each other.
/// assert_eq!(segment_distance(Metric::L2, &[0.0], &[1.0], &[1.0], &[0.0]), 0.0);
/// // Passing side by side one unit apart.
/// let d = segment_distance(Metric::L1, &[0.0, 0.0], &[2.0, 0.0], &[2.0, 1.0], &[0.0, 1.0]);
/// assert!((d - 1.0).abs() < 1e-15);
/// ```
pub fn segment_distance(metric: Metric, p0: &[f64], p1: &[f64], q0: &[f64], q1: &[f64]) -> f64 {
    let d = p0.len();
    let mut r0 = [0.0; 3];
    let mut dr = [0.0; 3];
    for k in 0..d {
        r0[k] = p0[k] - q0[k];
        dr[k] = (p1[k] - q1[k]) - r0[k];
    }
    let at = |s: f64| -> f64 {
        let mut v = [0.0; 3];
        for k in 0..d {
            v[k] = r0[k] + s * dr[k];
        }
        metric.distance(&v[..d], &[0.0; 3][..d])
    };
    match metric {
        Metric::L2 => {
            let dd: f64 = dr[..d].iter().map(|v| v * v).sum();
            if dd == 0.0 {
                return at(0.0);
            }
            let s = -(0..d).map(|k| r0[k] * dr[k]).sum::<f64>() / dd;
            at(s.clamp(0.0, 1.0))
        }
        Metric::L1 => {
            let mut best = at(0.0).min(at(1.0));
            for k in 0..d {
                if dr[k] != 0.0 {
                    let s = -r0[k] / dr[k];
                    if s > 0.0 && s < 1.0 {
                        best = best.min(at(s));
                    }
                }
            }
            best
        }
    }
}

/// Measures a path step by step: closest approaches on segments, path lengths and the
/// workspace, without keeping the states.
#[derive(Debug, Clone)]
struct PathMeter {
    dim: usize,
    metric: Metric,
    workspace: Option<Workspace>,
    min_distance: f64,
    min_euclidean: f64,
    path_length: Vec<f64>,
    max_outside: f64,
}

impl PathMeter {
    fn new(dim: usize, metric: Metric, workspace: Option<&Workspace>, x0: &[f64]) -> PathMeter {
        let n = x0.len() / dim;
        let mut meter = PathMeter {
            dim,
            metric,
            workspace: workspace.cloned(),
            min_distance: f64::INFINITY,
            min_euclidean: f64::INFINITY,
            path_length: vec![0.0; n],
            max_outside: 0.0,
        };
        meter.add_segment(x0, x0);
        meter
    }

    /// The closest approach of any pair on the straight segment from `a` to `b`, in the
    /// metric and in Euclidean distance.
    fn segment_minimum(&self, a: &[f64], b: &[f64]) -> (f64, f64) {
        let d = self.dim;
        let n = a.len() / d;
        let (mut metric_min, mut euclidean_min) = (f64::INFINITY, f64::INFINITY);
        for i in 0..n {
            let (pa, pb) = (&a[i * d..(i + 1) * d], &b[i * d..(i + 1) * d]);
            for j in (i + 1)..n {
                let (qa, qb) = (&a[j * d..(j + 1) * d], &b[j * d..(j + 1) * d]);
                let e = segment_distance(Metric::L2, pa, pb, qa, qb);
                euclidean_min = euclidean_min.min(e);
                metric_min = metric_min.min(match self.metric {
                    Metric::L2 => e,
                    Metric::L1 => segment_distance(Metric::L1, pa, pb, qa, qb),
                });
            }
        }
        (metric_min, euclidean_min)
    }

    fn add_segment(&mut self, a: &[f64], b: &[f64]) {
        let (m, e) = self.segment_minimum(a, b);
        self.min_distance = self.min_distance.min(m);
        self.min_euclidean = self.min_euclidean.min(e);
        let d = self.dim;
        for (i, len) in self.path_length.iter_mut().enumerate() {
            *len += Metric::L2.distance(&a[i * d..(i + 1) * d], &b[i * d..(i + 1) * d]);
        }
        if let Some(w) = &self.workspace {
            // A box is convex: a segment is furthest outside at an end point.
            self.max_outside = self.max_outside.max(w.furthest_outside(b).1);
        }
    }

    fn stats(&self, times: &[f64], states: &[Vec<f64>]) -> PathStats {
        let final_outside = match (&self.workspace, states.last()) {
            (Some(w), Some(x)) => w.furthest_outside(x).1.max(0.0),
            _ => 0.0,
        };
        PathStats {
            min_distance: self.min_distance,
            total_path_length: self.path_length.iter().sum(),
            max_path_length: self.path_length.iter().copied().fold(0.0, f64::max),
            path_length: self.path_length.clone(),
            settling_time: settling_time(self.dim, times, states),
            max_workspace_violation: self.max_outside.max(0.0),
            final_workspace_violation: final_outside,
        }
    }

    /// This path followed by `next` (which starts where this one ends).
    fn then(&mut self, next: &PathMeter) {
        self.min_distance = self.min_distance.min(next.min_distance);
        self.min_euclidean = self.min_euclidean.min(next.min_euclidean);
        for (a, b) in self.path_length.iter_mut().zip(&next.path_length) {
            *a += b;
        }
        self.max_outside = self.max_outside.max(next.max_outside);
    }
}

/// The first sampled time after which no robot strays more than 0.1% of the final
/// formation's diameter from its final position.
fn settling_time(d: usize, times: &[f64], states: &[Vec<f64>]) -> f64 {
    let Some(last) = states.last() else {
        return 0.0;
    };
    let n = last.len() / d;
    let mut diameter: f64 = 0.0;
    for i in 0..n {
        for j in (i + 1)..n {
            diameter = diameter
                .max(Metric::L2.distance(&last[i * d..(i + 1) * d], &last[j * d..(j + 1) * d]));
        }
    }
    let band = 1e-3 * diameter;
    let far = |x: &Vec<f64>| {
        (0..n)
            .any(|i| Metric::L2.distance(&x[i * d..(i + 1) * d], &last[i * d..(i + 1) * d]) > band)
    };
    match states.iter().rposition(far) {
        Some(k) => times[(k + 1).min(times.len() - 1)],
        None => times[0],
    }
}

/// A motion: sampled trajectory, how it ended, and what it cost.
#[derive(Debug, Clone)]
pub struct Motion {
    /// Sample times: the start, the samples reached, and the end.
    pub times: Vec<f64>,
    /// Stacked positions at those times.
    pub states: Vec<Vec<f64>>,
    /// Why the motion stopped, in plain words.
    pub stop_reason: String,
    /// How it ended.
    pub ending: Ending,
    /// Accepted steps.
    pub steps: usize,
    /// Steps the loop itself rejected and retried shorter: their end point was outside
    /// the controller's domain, unsafe or outside the workspace.
    pub rejected_steps: usize,
    /// Velocity evaluations, including those for finite-difference Jacobians.
    pub evaluations: u64,
    /// Jacobians computed.
    pub jacobians: u64,
    /// The integration method.
    pub integrator: Integrator,
    /// With [`Integrator::Auto`]: when BDF stalled and another method took over.
    pub switched_to_explicit_at: Option<f64>,
    /// The method that took over then: [`Integrator::Dopri5`], or
    /// [`Integrator::ProjectedEuler`] for a filtered stiff motion.
    pub switched_to: Option<Integrator>,
    /// What the safety filter did, when it was on.
    pub safety: Option<SafetyReport>,
    meter: PathMeter,
}

/// A motion recorded step by step by a loop of its own (the decentralized controller's
/// sampled data): every step is measured, and the states at the sample times are kept.
pub(crate) struct Recorder {
    meter: PathMeter,
    samples: Vec<f64>,
    next: usize,
    times: Vec<f64>,
    states: Vec<Vec<f64>>,
    last: (f64, Vec<f64>),
    steps: usize,
}

impl Recorder {
    /// A recording from `x0` at `t0` to the horizon, keeping about `samples` samples.
    pub(crate) fn new(
        model: &NetworkModel,
        workspace: Option<&Workspace>,
        t0: f64,
        x0: &[f64],
        horizon: f64,
        samples: usize,
    ) -> Recorder {
        let mut grid = sample_times(t0, horizon, samples);
        grid.remove(0);
        Recorder {
            meter: PathMeter::new(model.dim, model.metric, workspace, x0),
            samples: grid,
            next: 0,
            times: vec![t0],
            states: vec![x0.to_vec()],
            last: (t0, x0.to_vec()),
            steps: 0,
        }
    }

    /// The step to `x` at `t`, kept when it reaches the next sample time.
    pub(crate) fn step(&mut self, t: f64, x: &[f64]) {
        self.meter.add_segment(&self.last.1, x);
        self.steps += 1;
        if self.samples.get(self.next).is_some_and(|&ts| t >= ts) {
            while self.samples.get(self.next).is_some_and(|&ts| t >= ts) {
                self.next += 1;
            }
            self.times.push(t);
            self.states.push(x.to_vec());
        }
        self.last = (t, x.to_vec());
    }

    /// The motion, ended as said.
    pub(crate) fn finish(
        mut self,
        ending: Ending,
        stop_reason: String,
        evaluations: u64,
        integrator: Integrator,
    ) -> Motion {
        if self.times.last() != Some(&self.last.0) {
            self.times.push(self.last.0);
            self.states.push(self.last.1.clone());
        }
        Motion {
            times: self.times,
            states: self.states,
            stop_reason,
            ending,
            steps: self.steps,
            rejected_steps: 0,
            evaluations,
            jacobians: 0,
            integrator,
            switched_to_explicit_at: None,
            switched_to: None,
            safety: None,
            meter: self.meter,
        }
    }
}

impl Motion {
    /// The path statistics (closest approach, path lengths, workspace) over every accepted
    /// step, and the settling time over the samples.
    pub fn path(&self) -> PathStats {
        self.meter.stats(&self.times, &self.states)
    }

    /// Whether the controller's own rule ended the motion.
    pub fn converged(&self) -> bool {
        self.ending == Ending::Converged
    }

    /// The final state.
    pub fn last(&self) -> &[f64] {
        self.states.last().expect("a motion has a state")
    }

    /// This motion followed by `next`, which starts where this one ends: samples, counts
    /// and path statistics joined; `next`'s ending is the ending.
    pub fn then(mut self, next: Motion) -> Motion {
        self.times.extend(next.times.iter().skip(1));
        self.states.extend(next.states.iter().skip(1).cloned());
        self.meter.then(&next.meter);
        self.safety = match (self.safety, next.safety) {
            (Some(mut a), Some(b)) => {
                a.min_euclidean_distance = a.min_euclidean_distance.min(b.min_euclidean_distance);
                a.qp_solves += b.qp_solves;
                a.passed_unchanged += b.passed_unchanged;
                a.failure = a.failure.or(b.failure);
                Some(a)
            }
            (a, b) => a.or(b),
        };
        Motion {
            times: self.times,
            states: self.states,
            stop_reason: next.stop_reason,
            ending: next.ending,
            steps: self.steps + next.steps,
            rejected_steps: self.rejected_steps + next.rejected_steps,
            evaluations: self.evaluations + next.evaluations,
            jacobians: self.jacobians + next.jacobians,
            integrator: next.integrator,
            switched_to_explicit_at: next.switched_to_explicit_at,
            switched_to: next.switched_to,
            safety: self.safety,
            meter: self.meter,
        }
    }
}

/// The controller with the safety filter between it and the robots, and the counters of
/// one run.
struct ClosedLoop<'a> {
    field: &'a dyn VelocityField,
    safety: Option<&'a SafetyFilter>,
    evaluations: Cell<u64>,
    jacobians: Cell<u64>,
    qp_solves: Cell<u64>,
    passed: Cell<u64>,
    /// The first safety-QP failure at a state the robots reached: its message.
    failure: RefCell<Option<String>>,
    /// The last safety-QP failure at a trial point of a step.
    trial_failure: RefCell<Option<String>>,
    /// The Jacobian at the last point asked for, reused for every column diffsol requests
    /// there.
    jacobian: RefCell<(Vec<f64>, DMatrix<f64>)>,
    /// What the right-hand side returns where no step may end (see [`integrate`]).
    refused: Cell<f64>,
}

impl ClosedLoop<'_> {
    /// The applied velocity at `x`, or `None` where no step may end: outside the
    /// controller's domain, closer than the safety radius, outside the filter's
    /// workspace, or where the safety QP could not be solved. At a trial point of a step
    /// that only makes the step shorter (the QP is always feasible at a safe formation,
    /// but a trial point need not be one); [`Self::applied_at_state`] is for the states
    /// the robots actually reach.
    fn applied(&self, x: &[f64]) -> Option<Vec<f64>> {
        self.controller_velocity(x)
            .and_then(|u| self.filtered(x, u))
    }

    /// The controller's own velocity at `x`, counted as an evaluation; `None` outside its
    /// domain or where it is not finite.
    fn controller_velocity(&self, x: &[f64]) -> Option<Vec<f64>> {
        self.evaluations.set(self.evaluations.get() + 1);
        if x.iter().any(|v| !v.is_finite()) {
            return None;
        }
        match self.field.velocity(x) {
            Velocity::Move(u) if u.iter().all(|v| v.is_finite()) => Some(u),
            _ => None,
        }
    }

    /// The controller's velocity `u` at `x` through the safety filter, when there is one.
    fn filtered(&self, x: &[f64], u: Vec<f64>) -> Option<Vec<f64>> {
        let Some(filter) = self.safety else {
            return Some(u);
        };
        let keep = self.field.invariance_rows(x, filter.gain);
        self.counted(filter.filter_keeping(x, &u, &keep))
    }

    /// A filter's answer, counted: its velocity, or `None` with the failure kept for the
    /// report (a point closer than the radius or outside the workspace gets no velocity,
    /// but is no failure of the QP).
    fn counted(&self, answer: Result<(Vec<f64>, bool), SafetyError>) -> Option<Vec<f64>> {
        match answer {
            Ok((v, solved)) => {
                let counter = if solved {
                    &self.qp_solves
                } else {
                    &self.passed
                };
                counter.set(counter.get() + 1);
                Some(v)
            }
            Err(SafetyError::Unsafe { .. } | SafetyError::OutsideWorkspace { .. }) => None,
            Err(e) => {
                *self.trial_failure.borrow_mut() = Some(e.to_string());
                None
            }
        }
    }

    /// The applied velocity at an accepted state. A safety QP that fails there stops the
    /// robots (zero velocity is always safe), and the failure is recorded.
    fn applied_at_state(&self, x: &[f64]) -> Option<Vec<f64>> {
        self.at_state(x, || self.applied(x))
    }

    /// [`Self::applied_at_state`] with the applied velocity from `applied`.
    fn at_state(&self, x: &[f64], applied: impl FnOnce() -> Option<Vec<f64>>) -> Option<Vec<f64>> {
        self.trial_failure.borrow_mut().take();
        let u = applied();
        if u.is_none()
            && let Some(e) = self.trial_failure.borrow_mut().take()
        {
            self.failure.borrow_mut().get_or_insert(e);
            return Some(vec![0.0; x.len()]);
        }
        u
    }

    /// The Jacobian of the controller's velocity at `x` (the filter's projection left
    /// out: it serves as Newton's iteration matrix, which need not be exact, and the
    /// filtered field is only piecewise smooth), analytic when the controller has one,
    /// else by forward differences, backward where a forward point leaves the domain.
    fn jacobian_at(&self, x: &[f64]) {
        let mut cache = self.jacobian.borrow_mut();
        if cache.0.as_slice() == x {
            return;
        }
        let jac = &mut cache.1;
        self.controller_jacobian(x, jac);
        // Through the safety filter: its active constraints hold some directions still.
        if let Some(f) = self.safety
            && let Velocity::Move(u_hat) = self.field.velocity(x)
        {
            self.evaluations.set(self.evaluations.get() + 1);
            let keep = self.field.invariance_rows(x, f.gain);
            match f.jacobian_keeping(x, &u_hat, jac, &keep) {
                Some(filtered) => *jac = filtered,
                None => jac.fill(f64::NAN),
            }
        }
        cache.0 = x.to_vec();
    }

    /// The Jacobian of the controller's own velocity at `x` into `jac`: analytic when the
    /// controller has one, else by forward differences, backward where a forward point
    /// leaves the domain; NaN where neither is defined.
    fn controller_jacobian(&self, x: &[f64], jac: &mut DMatrix<f64>) {
        self.jacobians.set(self.jacobians.get() + 1);
        let nd = x.len();
        if jac.nrows() != nd {
            *jac = DMatrix::zeros(nd, nd);
        }
        if !self.field.jacobian(x, jac) {
            let velocity = |y: &[f64]| self.controller_velocity(y);
            match velocity(x) {
                None => jac.fill(f64::NAN),
                Some(u0) => {
                    let mut y = x.to_vec();
                    for j in 0..nd {
                        let h = 1e-7 * (1.0 + x[j].abs());
                        y[j] = x[j] + h;
                        let (uj, step) = match velocity(&y) {
                            Some(u) => (Some(u), h),
                            None => {
                                y[j] = x[j] - h;
                                (velocity(&y), -h)
                            }
                        };
                        y[j] = x[j];
                        match uj {
                            Some(uj) => {
                                for i in 0..nd {
                                    jac[(i, j)] = (uj[i] - u0[i]) / step;
                                }
                            }
                            None => jac.column_mut(j).fill(f64::NAN),
                        }
                    }
                }
            }
        }
    }
}

/// Integrate `field` from `x0` at time `t0`, through `safety` when given, measuring the
/// path with `model`'s metric and against `workspace`. `progress` is called with the time
/// after every accepted step.
///
/// Returns the sampled motion; its first state is `x0`. When the safety filter fails,
/// the motion ends at the last accepted state before the failure.
///
/// ```
/// use spectral_design::control::motion::{integrate, Ending, Integration, Velocity, VelocityField};
/// use spectral_design::control::safety::SafetyFilter;
/// use spectral_design::{Metric, NetworkModel};
/// // Two robots on a line driven into each other; the filter keeps them 0.5 apart.
/// struct Squeeze;
/// impl VelocityField for Squeeze {
///     fn velocity(&self, x: &[f64]) -> Velocity { Velocity::Move(vec![1.0, -1.0]) }
///     fn done(&self, _: &[f64], _: &[f64]) -> Option<(String, Ending)> { None }
/// }
/// let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
/// let filter = SafetyFilter::new(0.5, 1).unwrap();
/// let settings = Integration::new(5.0, 1e-6, 1e-9);
/// let m = integrate(&Squeeze, Some(&filter), &model, None, 0.0, &[0.0, 2.0], settings, &|_| {});
/// let last = m.last();
/// assert!(last[1] - last[0] >= 0.5 && last[1] - last[0] < 0.6);
/// assert!(m.path().min_distance >= 0.5);
/// assert!(m.safety.unwrap().min_euclidean_distance >= 0.5);
/// ```
#[allow(clippy::too_many_arguments)]
pub fn integrate(
    field: &dyn VelocityField,
    safety: Option<&SafetyFilter>,
    model: &NetworkModel,
    workspace: Option<&Workspace>,
    t0: f64,
    x0: &[f64],
    settings: Integration,
    progress: &dyn Fn(f64),
) -> Motion {
    let nd = x0.len();
    let loop_ = ClosedLoop {
        field,
        safety,
        evaluations: Cell::new(0),
        jacobians: Cell::new(0),
        qp_solves: Cell::new(0),
        passed: Cell::new(0),
        failure: RefCell::new(None),
        trial_failure: RefCell::new(None),
        jacobian: RefCell::new((Vec::new(), DMatrix::zeros(0, 0))),
        refused: Cell::new(f64::NAN),
    };
    // Where no step may end, the implicit methods get NaN, which fails their Newton
    // iteration and makes them retry a shorter step: a huge finite value instead can pass
    // Newton's test, scaled as it is by the iterate itself, and then wreck the step size.
    // diffsol's explicit driver keeps a NaN stage in its buffers after the rejection, so
    // it gets a huge finite velocity, which its error estimate rejects. Either way the
    // barrier's +∞ never enters the arithmetic, and the loop below re-checks every
    // accepted state.
    let rhs = |x: &[f64], _p: &[f64], _t: f64, y: &mut [f64]| match loop_.applied(x) {
        Some(u) => y.copy_from_slice(&u),
        None => y.fill(loop_.refused.get()),
    };
    let jac = |x: &[f64], _p: &[f64], _t: f64, v: &[f64], y: &mut [f64]| {
        // diffsol probes with NaN states when it looks for sparsity; NaN in, NaN out.
        if x.iter().any(|c| !c.is_finite()) {
            y.fill(f64::NAN);
            return;
        }
        loop_.jacobian_at(x);
        let cache = loop_.jacobian.borrow();
        // y = J v as a sum of columns (contiguous in column-major storage), skipping the
        // zeros of v: diffsol assembles its Newton matrix by calling this with the unit
        // vectors, and row-by-row dot products made that O((nd)³) per Jacobian, a third
        // of a 200-robot flow's time.
        y.fill(0.0);
        for (j, &vj) in v.iter().enumerate() {
            if vj == 0.0 {
                continue;
            }
            let column = &cache.1.as_slice()[j * nd..(j + 1) * nd];
            for (yi, cij) in y.iter_mut().zip(column) {
                *yi += cij * vj;
            }
        }
    };
    let rhs = &rhs;
    let jac = &jac;
    // The problem from a state: the start, or where a switch of method takes over.
    let problem_from = |t: f64, x: &[f64]| {
        let start = x.to_vec();
        // The first step: a millionth of the horizon, or less where the robots start
        // fast, so that it moves them by about 1% of the formation's size (Hairer's
        // rule of thumb); the controller grows it from there.
        let speed = loop_
            .applied(x)
            .map_or(0.0, |u| u.iter().map(|v| v * v).sum::<f64>().sqrt());
        let size = 1.0 + x.iter().map(|v| v * v).sum::<f64>().sqrt();
        let h0 = (settings.horizon * 1e-6).min(1e-2 * size / speed.max(1e-300));
        OdeBuilder::<FaerMat<f64>>::new()
            .t0(t)
            .rtol(settings.rtol)
            .atol([settings.atol])
            .h0(h0.max(1e-300))
            .rhs_implicit(
                move |x: &[f64], p: &[f64], t: f64, y: &mut [f64]| rhs(x, p, t, y),
                move |x: &[f64], p: &[f64], t: f64, v: &[f64], y: &mut [f64]| jac(x, p, t, v, y),
            )
            .init(move |_p, _t, y| y.copy_from_slice(&start), nd)
            .build()
            .map(|mut p| {
                p.ode_options.max_nonlinear_solver_failures = NEWTON_FAILURES;
                p
            })
    };
    // A filtered motion of a stiff field is projected Euler's: from the start at scale,
    // and after a stall of BDF at any size.
    let filtered_stiff = safety.is_some() && field.stiff();
    let method = match settings.integrator {
        Integrator::Auto if filtered_stiff && nd / model.dim >= PROJECTED_FROM => {
            Integrator::ProjectedEuler
        }
        Integrator::Auto => Integrator::Bdf,
        Integrator::SampledData => Integrator::Dopri5,
        other => other,
    };
    // The report names the method that ran where `auto` chose projected Euler (BDF with
    // its fallback stays `auto`).
    let recorded = Integration {
        integrator: if method == Integrator::ProjectedEuler {
            method
        } else {
            settings.integrator
        },
        ..settings
    };
    let mut run = Run::new(&loop_, model, workspace, t0, x0, recorded);
    let stalled = run.drive_with(
        &problem_from,
        method,
        settings.integrator == Integrator::Auto,
        progress,
    );
    if stalled {
        // BDF's Newton iterations keep failing: the field is not smooth where the robots
        // are (ℓ1 distances between robots that share a coordinate are the usual cause),
        // and no implicit step can converge across such a jump. Dopri5 takes it from here,
        // unless the motion is filtered and stiff: the filter's kinks stalled BDF, and the
        // barrier's stiffness is still there, so an explicit method's steps stay at the
        // stiffness's scale. Ten robots on a line at radius 1.1e-3 (a flow that projected
        // Euler finishes in 1.3 s) crawled with Dopri5 for more than five minutes.
        // Projected Euler holds one filtered velocity per step and takes the stiff
        // directions implicitly.
        let next = if filtered_stiff {
            Integrator::ProjectedEuler
        } else {
            Integrator::Dopri5
        };
        run.switched = Some((run.t, next));
        run.pace_from = (run.steps, run.t);
        run.drive_with(&problem_from, next, false, progress);
    }
    run.finish(safety)
}

/// Newton failures within one implicit step before the integrator gives up (diffsol's
/// default is 10). Each failure cuts the step by 0.3, so 10 end at 6·10⁻⁶ of the step
/// that failed first, and a filtered 50-robot flow gave up at t = 1.33 with steps of 10⁻⁸
/// where its field changes by 10⁷ per unit of length (the barrier near its equilibrium,
/// held by the filter). At 40 (`0.3⁴⁰ ≈ 10⁻²¹`) a step shrinks below the resolution of the
/// time axis before the integrator gives up, so this loop's own test says where a motion
/// is blocked; that flow now converges at t = 293.
const NEWTON_FAILURES: usize = 40;

/// From this many robots [`Integrator::Auto`] runs a stiff filtered motion with
/// [`Integrator::ProjectedEuler`] instead of BDF. Measured on filtered flows at the
/// paper's density (radius 0.1; `benches/filtered_flow.rs` and docs/safety.md): at 20
/// robots BDF is 1.3–3× faster; at 30 the two are on par on three targets and projected
/// Euler 2.9× faster on a fourth; at 50 BDF has outliers (46 s, and 112 s stopped by its
/// step limit, where projected Euler took 10.6 and 10.4 s); at 200 BDF does not reach its
/// horizon, where projected Euler takes 74–82 s.
pub const PROJECTED_FROM: usize = 30;

/// The share of each of the controller's own margins (the moments' above their targets)
/// that one [`Integrator::ProjectedEuler`] step may use up at first order: its rows over
/// a step of `τ` get the gain `min(γ, KEEP_SHARE/τ)`, and the rest of the margin is left
/// for the moments' curvature, which the rows leave out. A step that leaves `F` anyway is
/// rejected and retried shorter.
const KEEP_SHARE: f64 = 0.5;

/// The relative accuracy to which [`Integrator::ProjectedEuler`]'s error test takes the
/// filter's velocities as resolved: ten times the tolerance (`1e-8`) to which Clarabel
/// solves the filter's QP in its scale.
const QP_RESOLUTION: f64 = 1e-7;

/// How often (in accepted steps) the loop projects how many steps the horizon is away.
const PACE_CHECK: usize = 20_000;

/// Consecutive rejected retries after which a motion counts as blocked: each retry
/// quarters the step, so 30 of them shrink it by 10¹⁸.
const MAX_RETRIES: usize = 30;

/// The state of one run of the step loop.
struct Run<'a, 'b> {
    loop_: &'b ClosedLoop<'a>,
    settings: Integration,
    t_start: f64,
    t_end: f64,
    samples: Vec<f64>,
    next_sample: usize,
    times: Vec<f64>,
    states: Vec<Vec<f64>>,
    meter: PathMeter,
    t: f64,
    x: Vec<f64>,
    steps: usize,
    rejected: usize,
    ending: Option<(Ending, String)>,
    /// When an automatic switch from BDF happened, and to which method.
    switched: Option<(f64, Integrator)>,
    /// Accepted steps and time where the present method began: the pace test measures
    /// each method's own pace.
    pace_from: (usize, f64),
}

/// A BDF run counts as stalled when over its last `STALL_WINDOW` accepted steps the time
/// advanced so little that, at that pace, the rest of the horizon would take more steps
/// than the step limit leaves, and by less than 1% of the time already elapsed (in a
/// filtered stiff flow, or so little that the horizon is a thousand step limits away),
/// while Newton failed at least once every four steps. 1000 steps, not fewer: a 200-robot flow
/// slows down for a few hundred steps near t = 0.005 and recovers.
const STALL_WINDOW: usize = 1000;

impl<'a, 'b> Run<'a, 'b> {
    fn new(
        loop_: &'b ClosedLoop<'a>,
        model: &NetworkModel,
        workspace: Option<&Workspace>,
        t0: f64,
        x0: &[f64],
        settings: Integration,
    ) -> Self {
        let mut samples = sample_times(t0, settings.horizon, settings.samples);
        samples.remove(0);
        Run {
            loop_,
            settings,
            t_start: t0,
            t_end: t0 + settings.horizon,
            samples,
            next_sample: 0,
            times: vec![t0],
            states: vec![x0.to_vec()],
            meter: PathMeter::new(model.dim, model.metric, workspace, x0),
            t: t0,
            x: x0.to_vec(),
            steps: 0,
            rejected: 0,
            ending: None,
            switched: None,
            pace_from: (0, t0),
        }
    }

    /// Drive the motion with `method` on the problem from the current state. With
    /// `watch_stall`, returns `true` (and leaves the motion open) when BDF stalls.
    fn drive_with<'p, P, Eqn>(
        &mut self,
        problem_from: &P,
        method: Integrator,
        watch_stall: bool,
        progress: &dyn Fn(f64),
    ) -> bool
    where
        P: Fn(f64, &[f64]) -> Result<diffsol::OdeSolverProblem<Eqn>, diffsol::DiffsolError>,
        Eqn: diffsol::OdeEquationsImplicit<
                T = f64,
                V = diffsol::FaerVec<f64>,
                M = FaerMat<f64>,
                C = diffsol::FaerContext,
            > + 'p,
    {
        if method == Integrator::ProjectedEuler {
            self.drive_projected(progress);
            return false;
        }
        self.loop_
            .refused
            .set(if method.is_implicit() { f64::NAN } else { 1e30 });
        let problem = match problem_from(self.t, &self.x) {
            Ok(p) => p,
            Err(e) => {
                self.fail(
                    Ending::IntegratorError,
                    format!("the integrator could not be set up ({e})"),
                );
                return false;
            }
        };
        // Every implicit method factors its Newton matrices by row pivoting (lu.rs).
        type Lu = super::lu::PartialPivotingLu;
        match method {
            Integrator::Bdf | Integrator::Auto | Integrator::ProjectedEuler => {
                self.drive(problem.bdf::<Lu>(), watch_stall, progress)
            }
            Integrator::Esdirk34 => self.drive(problem.esdirk34::<Lu>(), false, progress),
            Integrator::TrBdf2 => self.drive(problem.tr_bdf2::<Lu>(), false, progress),
            Integrator::Dopri5 | Integrator::SampledData => {
                let tableau = dopri5_tableau();
                let solver = problem
                    .rk_state(&tableau)
                    .and_then(|state| problem.explicit_rk_solver(state, tableau));
                self.drive(solver, false, progress)
            }
        }
    }

    fn fail(&mut self, ending: Ending, why: String) {
        self.ending = Some((ending, why));
    }

    /// Why a step along the polygon `path` (from the last accepted state, through the
    /// samples inside the step, to its end) cannot be accepted.
    fn refuse(&self, path: &[Vec<f64>]) -> Option<&'static str> {
        if path.iter().flatten().any(|v| !v.is_finite()) {
            return Some("non-finite");
        }
        if path[..path.len() - 1]
            .iter()
            .any(|x| !self.loop_.field.contains(x))
        {
            return Some("outside the domain");
        }
        if let Some(f) = self.loop_.safety {
            let mut from = &self.x;
            for to in path {
                let (_, euclidean) = self.meter.segment_minimum(from, to);
                if euclidean < f.radius {
                    return Some("unsafe");
                }
                from = to;
            }
            if let Some(w) = &f.workspace {
                let limit = workspace_limit(w);
                if path.iter().any(|y| w.furthest_outside(y).1 > limit) {
                    return Some("outside the workspace");
                }
            }
        }
        None
    }

    fn drive<'s, Eqn, S>(
        &mut self,
        solver: Result<S, diffsol::DiffsolError>,
        watch_stall: bool,
        progress: &dyn Fn(f64),
    ) -> bool
    where
        Eqn: OdeEquations<T = f64, V = diffsol::FaerVec<f64>> + 's,
        S: OdeSolverMethod<'s, Eqn>,
    {
        let mut solver = match solver {
            Ok(s) => s,
            Err(e) => {
                self.fail(
                    Ending::IntegratorError,
                    format!("the integrator could not start ({e})"),
                );
                return false;
            }
        };
        let mut history: std::collections::VecDeque<(f64, usize)> =
            std::collections::VecDeque::with_capacity(STALL_WINDOW + 1);
        {
            let config = solver.config_mut();
            let base = config.as_base_mut();
            *base.maximum_number_timesteps = usize::MAX;
            // diffsol's floor is an absolute ε; the paper's flows start with transients of
            // 10⁻¹² time units (velocities of 10¹¹), which need steps below it. Steps too
            // small to advance the time are caught below instead.
            *base.minimum_timestep = f64::MIN_POSITIVE;
        }
        match solver.set_stop_time(self.t_end) {
            Ok(()) => {}
            // A horizon within the solver's rounding of the start time (100ε(|t| + |h|),
            // a positive horizon of 10⁻³⁰ from t = 0): the motion is at its end already.
            Err(diffsol::DiffsolError::OdeSolverError(
                diffsol::error::OdeSolverError::StopTimeAtCurrentTime,
            )) => {
                let x = self.x.clone();
                self.accept(self.t_end, x);
                self.fail(
                    Ending::Horizon,
                    "horizon reached (it is within the integrator's rounding of the start \
                     time)"
                        .into(),
                );
                return false;
            }
            Err(e) => {
                self.fail(
                    Ending::IntegratorError,
                    format!("the horizon is invalid ({e})"),
                );
                return false;
            }
        }
        // The first accepted point's velocity: the start must be a valid point.
        if self.loop_.applied_at_state(&self.x).is_none() {
            self.fail(
                Ending::Blocked,
                format!(
                    "the start at t = {} is outside the controller's domain or the safe set",
                    self.t
                ),
            );
            return false;
        }
        let mut retries = 0;
        let mut y = diffsol::FaerVec::zeros(self.x.len(), Default::default());
        // A filtered stiff motion whose BDF steps shrink where the stall test below does
        // not see it goes to projected Euler when the pace test would stop it, rather
        // than stopping: projected Euler holds the filter's velocity over its steps.
        let to_projected = watch_stall && self.loop_.safety.is_some() && self.loop_.field.stiff();
        while self.ending.is_none() {
            if to_projected && self.pace_exhausted().is_some() {
                return true;
            }
            if self.halted() {
                break;
            }
            let saved = solver.state_clone();
            self.loop_.trial_failure.borrow_mut().take();
            let result = solver.step();
            let reason = match result {
                Ok(reason) => reason,
                Err(e) => {
                    let why = plain_words(&e, self.t);
                    self.fail(Ending::IntegratorError, why);
                    break;
                }
            };
            let state = solver.state();
            let t_new = state.t;
            let x_new: Vec<f64> = state.y.clone_as_vec();
            // The samples inside the step, from the dense output, before the next step
            // moves it: they are points of the motion too, so they are checked and
            // measured with it.
            let mut inside: Vec<(f64, Vec<f64>)> = Vec::new();
            for &ts in self.samples[self.next_sample..]
                .iter()
                .take_while(|&&ts| ts < t_new)
            {
                if solver.interpolate_inplace(ts, &mut y).is_ok() {
                    inside.push((ts, y.clone_as_vec()));
                }
            }
            let mut path: Vec<Vec<f64>> = inside.iter().map(|(_, x)| x.clone()).collect();
            path.push(x_new.clone());
            let applied = match self.refuse(&path) {
                None => self.loop_.applied_at_state(&x_new),
                Some(_) => None,
            };
            let Some(applied) = applied.filter(|_| t_new > self.t) else {
                // Roll back to the last accepted state and retry a quarter of the step (a
                // step that did not advance the time is a failed one too).
                if self.retry(&mut retries, t_new) {
                    break;
                }
                let h = saved.as_ref().h;
                solver.set_state(saved);
                *solver.state_mut().h = 0.25 * h;
                continue;
            };
            retries = 0;
            self.steps += 1;
            let arrival = self
                .loop_
                .field
                .arrived(&x_new)
                .then(|| self.locate_arrival(&solver, t_new, &x_new));
            let stop = matches!(reason, OdeSolverStopReason::TstopReached);
            if self.record(t_new, x_new, inside, arrival, &applied, stop, progress) {
                break;
            }
            if watch_stall {
                let fails = solver.get_statistics().number_of_nonlinear_solver_fails;
                history.push_back((t_new, fails));
                if history.len() > STALL_WINDOW {
                    let (t_old, fails_old) = history.pop_front().expect("a full window");
                    // A stiff transient makes short steps too, with Newton failures as
                    // the step grows, but each window of them adds a good part of the
                    // elapsed time; a stall adds almost nothing to it (cube-l1: 2e-5 of
                    // it). Without that test 200-robot flows switched at t = 3e-4 or
                    // 5e-3 and crawled from there, where BDF alone reaches the horizon.
                    // The pace test is relative to what is left, not to the horizon: an
                    // ℓ1 flow sliding along a tie of two coordinates (box8-laplacian
                    // mutated, horizon 5) crawled at 2e-3 per window, under 1% of the
                    // elapsed time but above 1e-4 of that short horizon, through the
                    // million-step limit in three minutes; Dopri5 finishes it in 1.4 s.
                    //
                    // A filtered stiff flow goes to projected Euler without the 1% test
                    // once the window's pace puts the horizon beyond reach (the pace
                    // test's rule): its creep can begin right where the flow does, at
                    // the end of the contraction into F, so that the window is a large
                    // share of the elapsed time. A 24-robot ℓ1 flow in 3-D crept there
                    // at 7·10⁻⁸ per step with Newton failing at every second one, and
                    // reached the pace test after 20 000 steps (150 s).
                    let left = self.settings.max_steps.saturating_sub(self.steps) as f64;
                    let window = STALL_WINDOW as f64;
                    if (t_new - t_old) * left < window * (self.t_end - t_new)
                        && (t_new - t_old < 0.01 * (t_old - self.t_start)
                            || to_projected
                                && self.beyond_reach(STALL_WINDOW, t_new - t_old).is_some())
                        && fails - fails_old >= STALL_WINDOW / 4
                    {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Whether the motion must stop before its next step: the step limit, a pace that
    /// will not reach the horizon, or a safety failure at an accepted state.
    fn halted(&mut self) -> bool {
        if self.steps >= self.settings.max_steps {
            let why = format!(
                "the step limit ({} steps) was reached at t = {} before the horizon",
                self.settings.max_steps,
                Time(self.t)
            );
            self.fail(Ending::StepLimit, why);
            return true;
        }
        if let Some(why) = self.pace_exhausted() {
            self.fail(Ending::StepLimit, why);
            return true;
        }
        if let Some(e) = self.loop_.failure.borrow().clone() {
            let why = format!(
                "the safety filter failed at t = {}: {e}; the robots stopped",
                Time(self.t)
            );
            self.fail(Ending::SafetyStop, why);
            return true;
        }
        false
    }

    /// A motion whose steps have shrunk so far that the horizon lies a thousand step
    /// limits away at the present pace is stopped now rather than after the limit: it
    /// would not get there anyway. Checked every [`PACE_CHECK`] steps; the reason, if so.
    fn pace_exhausted(&self) -> Option<String> {
        let (from_steps, from_t) = self.pace_from;
        let steps = self.steps - from_steps;
        if steps == 0 || !steps.is_multiple_of(PACE_CHECK) {
            return None;
        }
        let done = self.t - from_t;
        self.beyond_reach(steps, done).map(|ahead| {
            format!(
                "the steps have shrunk to about {:.1e} time units at t = {}: at this pace \
                 the horizon is about {ahead:.0e} steps away, beyond any step limit, so \
                 the flow stops here",
                done / steps as f64,
                Time(self.t)
            )
        })
    }

    /// The steps still needed to the horizon, if at the pace of `steps` steps over
    /// `done` time units that is more than a thousand step limits.
    fn beyond_reach(&self, steps: usize, done: f64) -> Option<f64> {
        let pace = steps as f64 / done.max(f64::MIN_POSITIVE);
        let ahead = pace * (self.t_end - self.t);
        (ahead > 1e3 * self.settings.max_steps as f64).then_some(ahead)
    }

    /// Give up after `MAX_RETRIES` rejected retries in a row, saying why.
    fn give_up(&mut self, t_new: f64) {
        if let Some(e) = self.loop_.trial_failure.borrow().clone() {
            let why = format!(
                "the safety filter could not be solved near t = {}: {e}; the robots stopped",
                Time(self.t)
            );
            self.loop_.failure.borrow_mut().get_or_insert(e);
            self.fail(Ending::SafetyStop, why);
            return;
        }
        let why = if t_new <= self.t {
            format!(
                "the steps fell below the resolution of the time axis at t = {}",
                Time(self.t)
            )
        } else {
            format!(
                "every step from t = {} left the controller's domain or the safe set, \
                 however short: the motion cannot go on from there",
                Time(self.t)
            )
        };
        self.fail(Ending::Blocked, why);
    }

    /// Record an accepted step to `(t_new, x_new)` with the samples `inside` it, cut at
    /// `arrival` when the field arrived within it; `applied` is the velocity at `x_new`,
    /// `stop` whether the integrator reached its stop time. Returns whether the motion
    /// ended.
    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        t_new: f64,
        x_new: Vec<f64>,
        inside: Vec<(f64, Vec<f64>)>,
        arrival: Option<(f64, Vec<f64>)>,
        applied: &[f64],
        stop: bool,
        progress: &dyn Fn(f64),
    ) -> bool {
        // The first step measures the motion's own time scale. A flow that moved 0.33
        // within its first 0.002 (the grid's first time at the default horizon) had no
        // sample there, and its export could not reproduce the path it reported; the
        // paper's flows can begin with transients of 10⁻¹² time units. The logarithmic
        // grid then starts at the first step (not below 10⁻¹² of the horizon), and the
        // step's end is the first sample after the start.
        let mut keep_end = false;
        if self.times.len() == 1 && self.t == self.t_start {
            let (h, horizon) = (t_new - self.t_start, self.settings.horizon);
            if h > 0.0 && self.samples.first().is_some_and(|&t1| t_new < t1) {
                let first = h.max(horizon * 1e-12);
                self.samples =
                    sample_times_from(self.t_start, horizon, self.settings.samples, first);
                self.samples.remove(0);
                self.next_sample = 0;
                keep_end = first == h && arrival.is_none();
            }
        }
        let t_end = arrival.as_ref().map_or(t_new, |a| a.0);
        while self
            .samples
            .get(self.next_sample)
            .is_some_and(|&ts| ts <= t_new)
        {
            self.next_sample += 1;
        }
        for (ts, xs) in inside.into_iter().filter(|(ts, _)| *ts < t_end) {
            self.meter.add_segment(&self.x, &xs);
            self.x = xs.clone();
            self.times.push(ts);
            self.states.push(xs);
        }
        if let Some((ta, xa)) = arrival {
            self.accept(ta, xa);
            self.fail(Ending::Converged, format!("arrived at t = {}", Time(ta)));
            return true;
        }
        self.accept(t_new, x_new.clone());
        if keep_end {
            self.times.push(t_new);
            self.states.push(x_new.clone());
        }
        progress(t_new);
        if let Some((why, ending)) = self.loop_.field.done(&x_new, applied) {
            self.fail(ending, why);
            return true;
        }
        if stop || t_new >= self.t_end {
            self.fail(Ending::Horizon, "horizon reached".into());
            return true;
        }
        false
    }

    /// [`Integrator::ProjectedEuler`]: each step holds the velocity of one QP
    /// ([`SafetyFilter::step_keeping`], or the unconstrained step `(I + τH₊)⁻¹û` without
    /// a filter) over `τ`, so the path is a polygon, checked and measured segment by
    /// segment. The local error of a first-order step is about `τ/2` times the change of
    /// velocity over it; here that is the held velocity against the filtered one at the
    /// step's start, in the integrator's weighted RMS norm.
    fn drive_projected(&mut self, progress: &dyn Fn(f64)) {
        let loop_ = self.loop_;
        let field = loop_.field;
        // The controller's velocity and the applied one at the current state: the first
        // is what the step's QP starts from, the second what its error is measured
        // against. The controller's velocity is evaluated once per state.
        let start = loop_.controller_velocity(&self.x).and_then(|u_hat| {
            loop_
                .at_state(&self.x, || loop_.filtered(&self.x, u_hat.clone()))
                .map(|applied| (u_hat, applied))
        });
        let Some((mut u_hat, mut applied)) = start else {
            self.fail(
                Ending::Blocked,
                format!(
                    "the start at t = {} is outside the controller's domain or the safe set",
                    self.t
                ),
            );
            return;
        };
        let nd = self.x.len();
        let norm = |w: &[f64]| w.iter().map(|v| v * v).sum::<f64>().sqrt();
        // The first step as for the other methods: it moves the robots by about 1% of
        // the formation's size.
        let size = 1.0 + norm(&self.x);
        let mut tau = (self.settings.horizon * 1e-6)
            .min(1e-2 * size / norm(&applied).max(1e-300))
            .max(1e-300);
        let (rtol, atol) = (self.settings.rtol, self.settings.atol);
        // The controller's curvature at the current state, kept across the retries from it.
        let mut curvature_here: Option<Curvature> = None;
        let mut jac = DMatrix::zeros(nd, nd);
        let mut speed_hint = f64::INFINITY;
        let mut retries = 0;
        while self.ending.is_none() {
            if self.halted() {
                break;
            }
            let curvature = curvature_here.get_or_insert_with(|| {
                loop_.controller_jacobian(&self.x, &mut jac);
                Curvature::of(&jac)
            });
            let left = self.t_end - self.t;
            let step = tau.min(left);
            // The last step ends exactly at the horizon, whatever the rounding of t + left.
            let t_new = if step == left {
                self.t_end
            } else {
                self.t + step
            };
            loop_.trial_failure.borrow_mut().take();
            let held = match loop_.safety {
                None => Some(curvature.free_step(&u_hat, step)),
                Some(f) => {
                    let keep = field.invariance_rows(&self.x, f.gain.min(KEEP_SHARE / step));
                    loop_.counted(
                        f.step_keeping(&self.x, &u_hat, curvature, step, &keep, speed_hint),
                    )
                }
            };
            let Some(u) = held.filter(|_| t_new > self.t) else {
                if self.retry(&mut retries, t_new) {
                    break;
                }
                tau = 0.25 * step;
                continue;
            };
            let x_new: Vec<f64> = self.x.iter().zip(&u).map(|(x, u)| x + step * u).collect();
            // The error test first: it is the cheapest. Both velocities come from QPs
            // solved to about 1e-8 of their scale σ = ‖û‖_∞, and a difference below ten
            // times that is the solver's, not the method's: a robot held 10⁻⁹ from a face
            // got held and instantaneous velocities 10⁻⁸ apart, which against a go-to-goal
            // motion's absolute tolerance of 10⁻¹² cut the steps to 10⁻⁴ for good.
            let floor = match loop_.safety {
                Some(_) => QP_RESOLUTION * u_hat.iter().fold(0.0f64, |m, v| m.max(v.abs())),
                None => 0.0,
            };
            let sum: f64 = (0..nd)
                .map(|k| {
                    let e = 0.5 * step * ((u[k] - applied[k]).abs() - floor).max(0.0);
                    let scale = atol + rtol * self.x[k].abs().max(x_new[k].abs());
                    (e / scale).powi(2)
                })
                .sum();
            let error = (sum / nd as f64).sqrt();
            if error > 1.0 {
                self.rejected += 1;
                tau = step * (0.9 / error.sqrt()).clamp(0.1, 0.9);
                continue;
            }
            let inside: Vec<(f64, Vec<f64>)> = self.samples[self.next_sample..]
                .iter()
                .take_while(|&&ts| ts < t_new)
                .map(|&ts| {
                    let dt = ts - self.t;
                    (ts, self.x.iter().zip(&u).map(|(x, u)| x + dt * u).collect())
                })
                .collect();
            let mut path: Vec<Vec<f64>> = inside.iter().map(|(_, x)| x.clone()).collect();
            path.push(x_new.clone());
            // The new state's velocities, where the step may end there.
            let reached = match self.refuse(&path) {
                None => loop_.controller_velocity(&x_new).and_then(|u_hat| {
                    loop_
                        .at_state(&x_new, || loop_.filtered(&x_new, u_hat.clone()))
                        .map(|applied| (u_hat, applied))
                }),
                Some(_) => None,
            };
            let Some((u_hat_new, applied_new)) = reached else {
                if self.retry(&mut retries, t_new) {
                    break;
                }
                tau = 0.25 * step;
                continue;
            };
            retries = 0;
            self.steps += 1;
            speed_hint = 2.0
                * u.chunks(self.meter.dim)
                    .fold(0.0f64, |t, ui| t.max(norm(ui)));
            let arrival = field
                .arrived(&x_new)
                .then(|| self.locate_arrival_on_segment(&u, t_new, &x_new));
            (u_hat, applied) = (u_hat_new, applied_new);
            curvature_here = None;
            tau = step * (0.9 / error.max(1e-10).sqrt()).clamp(0.2, 5.0);
            if self.record(t_new, x_new, inside, arrival, &applied, false, progress) {
                break;
            }
        }
    }

    /// A rejected step that must be retried shorter: counted, and `true` (with the reason
    /// recorded) once `MAX_RETRIES` of them in a row have failed.
    fn retry(&mut self, retries: &mut usize, t_new: f64) -> bool {
        *retries += 1;
        self.rejected += 1;
        if *retries > MAX_RETRIES {
            self.give_up(t_new);
            return true;
        }
        false
    }

    /// [`Self::locate_arrival`] on a segment that holds velocity `u` from the last
    /// accepted state to `(t_new, x_new)`.
    fn locate_arrival_on_segment(&self, u: &[f64], t_new: f64, x_new: &[f64]) -> (f64, Vec<f64>) {
        self.bisect_arrival(t_new, x_new, |t| {
            Some(
                self.x
                    .iter()
                    .zip(u)
                    .map(|(x, u)| x + (t - self.t) * u)
                    .collect(),
            )
        })
    }

    /// The first time in `(t, t_new]` where the field counts as arrived, by bisection on
    /// the dense output.
    fn locate_arrival<'s, Eqn, S>(&self, solver: &S, t_new: f64, x_new: &[f64]) -> (f64, Vec<f64>)
    where
        Eqn: OdeEquations<T = f64, V = diffsol::FaerVec<f64>> + 's,
        S: OdeSolverMethod<'s, Eqn>,
    {
        let mut y = diffsol::FaerVec::zeros(x_new.len(), Default::default());
        self.bisect_arrival(t_new, x_new, |t| {
            solver
                .interpolate_inplace(t, &mut y)
                .ok()
                .map(|_| y.clone_as_vec())
        })
    }

    /// The bisection of the arrival locators over `(t, t_new]`, with the state at a time
    /// from `at` (`None` ends the search).
    fn bisect_arrival(
        &self,
        t_new: f64,
        x_new: &[f64],
        mut at: impl FnMut(f64) -> Option<Vec<f64>>,
    ) -> (f64, Vec<f64>) {
        let (mut lo, mut hi) = (self.t, t_new);
        let mut best = x_new.to_vec();
        while hi - lo > 1e-6 * (t_new - self.t) {
            let mid = 0.5 * (lo + hi);
            let Some(xm) = at(mid) else {
                break;
            };
            if self.loop_.field.arrived(&xm) && self.refuse(std::slice::from_ref(&xm)).is_none() {
                hi = mid;
                best = xm;
            } else {
                lo = mid;
            }
        }
        (hi, best)
    }

    fn accept(&mut self, t: f64, x: Vec<f64>) {
        self.meter.add_segment(&self.x, &x);
        self.t = t;
        self.x = x;
    }

    fn finish(mut self, safety: Option<&SafetyFilter>) -> Motion {
        if self.times.last() != Some(&self.t) {
            self.times.push(self.t);
            self.states.push(self.x.clone());
        }
        let (ending, stop_reason) = self
            .ending
            .take()
            .unwrap_or((Ending::Horizon, "horizon reached".into()));
        let l = self.loop_;
        Motion {
            times: self.times,
            states: self.states,
            stop_reason,
            ending,
            steps: self.steps,
            rejected_steps: self.rejected,
            evaluations: l.evaluations.get(),
            jacobians: l.jacobians.get(),
            integrator: self.settings.integrator,
            switched_to_explicit_at: self.switched.map(|(t, _)| t),
            switched_to: self.switched.map(|(_, m)| m),
            safety: safety.map(|f| SafetyReport {
                filter: f.clone(),
                min_euclidean_distance: self.meter.min_euclidean,
                qp_solves: l.qp_solves.get(),
                passed_unchanged: l.passed.get(),
                failure: l.failure.borrow().clone(),
            }),
            meter: self.meter,
        }
    }
}

/// A time for a message: six decimals, or scientific where that would show only zeros
/// (the paper's flows can fail within 10⁻¹² of their start).
///
/// ```
/// use spectral_design::control::motion::Time;
/// assert_eq!(Time(12.5).to_string(), "12.500000");
/// assert_eq!(Time(2.9e-12).to_string(), "2.900e-12");
/// ```
pub struct Time(pub f64);

impl std::fmt::Display for Time {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.0 != 0.0 && self.0.abs() < 1e-4 {
            write!(f, "{:.3e}", self.0)
        } else {
            write!(f, "{:.6}", self.0)
        }
    }
}

/// An integrator failure in plain words, with the time it happened.
fn plain_words(e: &diffsol::DiffsolError, t: f64) -> String {
    use diffsol::error::OdeSolverError as E;
    let what = match e {
        diffsol::DiffsolError::OdeSolverError(E::StepSizeTooSmall { .. }) => {
            "its steps shrank below the smallest it allows: the flow is too stiff there for \
             the error tolerance, or every step leaves the barrier's set"
        }
        diffsol::DiffsolError::OdeSolverError(E::TooManyNonlinearSolverFailures { .. }) => {
            "the Newton iteration of its implicit steps kept failing however short the step"
        }
        diffsol::DiffsolError::OdeSolverError(E::TooManyErrorTestFailures { .. }) => {
            "its error test kept failing however short the step"
        }
        diffsol::DiffsolError::LaError(_) => {
            "a linear solve in its Newton iteration failed (a singular iteration matrix)"
        }
        _ => "it reported an internal error",
    };
    format!(
        "the integrator could not continue past t = {}: {what}",
        Time(t)
    )
}

/// The Dormand–Prince 5(4) tableau with its order-4 continuous extension (Hairer and
/// Wanner's DOPRI5), in diffsol's layout: `d = b − b̂` are the error weights and
/// `beta[i, k]` the coefficient of `θ^(k+1)` in stage `i`'s dense-output weight `b_i(θ)`.
fn dopri5_tableau() -> Tableau<f64> {
    let c = [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
    let b = [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
        0.0,
    ];
    let d = [
        71.0 / 57600.0,
        0.0,
        -71.0 / 16695.0,
        71.0 / 1920.0,
        -17253.0 / 339200.0,
        22.0 / 525.0,
        -1.0 / 40.0,
    ];
    let rows: [&[f64]; 7] = [
        &[],
        &[0.2],
        &[3.0 / 40.0, 9.0 / 40.0],
        &[44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0],
        &[
            19372.0 / 6561.0,
            -25360.0 / 2187.0,
            64448.0 / 6561.0,
            -212.0 / 729.0,
        ],
        &[
            9017.0 / 3168.0,
            -355.0 / 33.0,
            46732.0 / 5247.0,
            49.0 / 176.0,
            -5103.0 / 18656.0,
        ],
        &b[..6],
    ];
    let mut a = TableauMat::zeros(7, 7);
    for (i, row) in rows.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            a[(i, j)] = *v;
        }
    }
    // b_i(θ) = Σ_k beta[i, k] θ^(k+1), from Hairer's contd5 (exact rationals, rounded).
    let beta_rows: [[f64; 4]; 7] = [
        [
            1.0,
            -8048581381.0 / 2820520608.0,
            8663915743.0 / 2820520608.0,
            -12715105075.0 / 11282082432.0,
        ],
        [0.0; 4],
        [
            0.0,
            131558114200.0 / 32700410799.0,
            -68118460800.0 / 10900136933.0,
            87487479700.0 / 32700410799.0,
        ],
        [
            0.0,
            -1754552775.0 / 470086768.0,
            14199869525.0 / 1410260304.0,
            -10690763975.0 / 1880347072.0,
        ],
        [
            0.0,
            127303824393.0 / 49829197408.0,
            -318862633887.0 / 49829197408.0,
            701980252875.0 / 199316789632.0,
        ],
        [
            0.0,
            -282668133.0 / 205662961.0,
            2019193451.0 / 616988883.0,
            -1453857185.0 / 822651844.0,
        ],
        [
            0.0,
            40617522.0 / 29380423.0,
            -110615467.0 / 29380423.0,
            69997945.0 / 29380423.0,
        ],
    ];
    let mut beta = TableauMat::zeros(7, 4);
    for (i, row) in beta_rows.iter().enumerate() {
        for (k, v) in row.iter().enumerate() {
            beta[(i, k)] = *v;
        }
    }
    Tableau::new(
        a,
        TableauVec::from_slice(&b),
        TableauVec::from_slice(&c),
        TableauVec::from_slice(&d),
        5,
        Some(beta),
    )
}

/// What every motion reports, whichever controller drove it.
#[derive(Debug, Clone, Serialize)]
pub struct MotionReport {
    /// Final eigenvalues and moments, and their errors.
    #[serde(flatten)]
    pub outcome: SpectralOutcome,
    /// Distances and path lengths along the path.
    #[serde(flatten)]
    pub path: PathStats,
    /// What the safety filter did, when it was on.
    pub safety: Option<SafetyReport>,
    /// Controller time reached.
    pub t_final: f64,
    /// Why the motion stopped.
    pub stop_reason: String,
    /// Whether the controller's own stopping rule ended it (rather than the horizon, the
    /// step limit, a deadlock or a safety stop).
    pub converged: bool,
    /// How it ended.
    pub ended_by: Ending,
    /// The integration method.
    pub integrator: Integrator,
    /// With the automatic method: when BDF stalled and another method took over.
    pub switched_to_explicit_at: Option<f64>,
    /// The method that took over then (`dopri5`, or `projected-euler` for a filtered
    /// stiff motion).
    pub switched_to: Option<Integrator>,
    /// Accepted integration steps.
    pub steps: usize,
    /// Steps rejected because their end point was outside the domain or unsafe.
    pub rejected_steps: usize,
    /// Evaluations of the right-hand side (for the flow, one gradient each), including
    /// those for finite-difference Jacobians.
    pub rhs_evaluations: u64,
    /// Jacobians computed (implicit methods).
    pub jacobians: u64,
    /// Trajectory samples kept.
    pub samples: usize,
}

impl MotionReport {
    /// The report of `motion` under `model`, its final spectrum measured against the
    /// target eigenvalues (when known) and moments.
    pub fn of(
        model: &NetworkModel,
        motion: &Motion,
        target_eigenvalues: Option<&[f64]>,
        target_moments: &[f64],
    ) -> MotionReport {
        MotionReport {
            outcome: SpectralOutcome::of(model, motion.last(), target_eigenvalues, target_moments),
            path: motion.path(),
            safety: motion.safety.clone(),
            t_final: *motion.times.last().expect("a motion has a time"),
            stop_reason: motion.stop_reason.clone(),
            converged: motion.converged(),
            ended_by: motion.ending,
            integrator: motion.integrator,
            switched_to_explicit_at: motion.switched_to_explicit_at,
            switched_to: motion.switched_to,
            steps: motion.steps,
            rejected_steps: motion.rejected_steps,
            rhs_evaluations: motion.evaluations,
            jacobians: motion.jacobians,
            samples: motion.times.len(),
        }
    }
}

/// The spectrum a motion ended with, measured against a target.
#[derive(Debug, Clone, Serialize)]
pub struct SpectralOutcome {
    /// Final eigenvalues, ascending.
    pub final_eigenvalues: Vec<f64>,
    /// Final moments `m_1..m_n`.
    pub final_moments: Vec<f64>,
    /// `max_i |λ_i − λ*_i|` over sorted eigenvalues, when the target spectrum is known.
    pub max_eigenvalue_error: Option<f64>,
    /// `m_k − m*_k` for the target's moments.
    pub moment_errors: Vec<f64>,
}

impl SpectralOutcome {
    /// The outcome of stacked positions `x` against target eigenvalues (when known) and
    /// target moments `m*_1..m*_s`.
    ///
    /// ```
    /// use spectral_design::{Metric, NetworkModel};
    /// use spectral_design::control::motion::SpectralOutcome;
    /// let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
    /// // Two robots 1 apart: eigenvalues ±e⁻¹.
    /// let e = (-1.0f64).exp();
    /// let o = SpectralOutcome::of(&model, &[0.0, 1.0], Some(&[-e, e]), &[0.0, e * e]);
    /// assert!(o.max_eigenvalue_error.unwrap() < 1e-15 && o.moment_errors[1].abs() < 1e-15);
    /// ```
    pub fn of(
        model: &NetworkModel,
        x: &[f64],
        target_eigenvalues: Option<&[f64]>,
        target_moments: &[f64],
    ) -> SpectralOutcome {
        let l = crate::model::spectrum::eigenvalues(&model.spectral_matrix(x));
        let m = crate::model::spectrum::moments(&l, l.len());
        SpectralOutcome {
            max_eigenvalue_error: target_eigenvalues.map(|t| {
                crate::model::spectrum::worst(t.iter().zip(&l).map(|(a, b)| (a - b).abs()))
            }),
            moment_errors: target_moments.iter().zip(&m).map(|(t, v)| v - t).collect(),
            final_eigenvalues: l,
            final_moments: m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dopri5_dense_output_reproduces_the_step_and_its_weights() {
        let t = dopri5_tableau();
        // b_i(1) = b_i.
        let beta = t.beta_t().unwrap();
        for i in 0..7 {
            let at_one: f64 = (0..4).map(|k| beta[(k, i)]).sum();
            assert!((at_one - t.b()[i]).abs() < 1e-14, "stage {i}: {at_one}");
        }
        // Row sums of a are c.
        for i in 0..7 {
            let s: f64 = (0..7).map(|j| t.a(i, j)).sum();
            assert!((s - t.c()[i]).abs() < 1e-14);
        }
    }

    #[test]
    fn segment_distance_finds_the_closest_approach_inside_the_segment() {
        // Crossing at right angles through the same point at s = 0.5.
        let d = segment_distance(
            Metric::L2,
            &[-1.0, 0.0],
            &[1.0, 0.0],
            &[0.0, -1.0],
            &[0.0, 1.0],
        );
        assert!(d < 1e-15);
        // Parallel, one unit apart.
        let d = segment_distance(
            Metric::L2,
            &[0.0, 0.0],
            &[3.0, 0.0],
            &[0.0, 1.0],
            &[3.0, 1.0],
        );
        assert!((d - 1.0).abs() < 1e-15);
        // Closest at an end point.
        let d = segment_distance(Metric::L2, &[0.0], &[1.0], &[3.0], &[3.5]);
        assert!((d - 2.5).abs() < 1e-15);
    }

    #[test]
    fn samples_are_bounded_and_resolve_the_transient() {
        for count in [0, 1, 2, 10, 2000] {
            let t = sample_times(5.0, 100.0, count);
            assert!(t.len() <= count + 1);
            assert!(t.windows(2).all(|w| w[0] < w[1]));
            assert_eq!(t[0], 5.0);
        }
    }
}
