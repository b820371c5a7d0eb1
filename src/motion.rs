//! Moving robots: the integration loop shared by the gradient flow ([`crate::control`])
//! and the design-then-go controller ([`crate::direct`]), with the optional safety filter
//! ([`crate::safety`]) between the controller and the robots, and the path statistics
//! both report.
//!
//! A controller is a [`VelocityField`]; [`integrate`] runs it with the adaptive
//! Dormand–Prince 5(4) method of `ode_solvers`.

use std::cell::{Cell, RefCell};

use ode_solvers::{DVector, Dopri5, System};
use serde::Serialize;

use crate::network::{Metric, NetworkModel, min_pair_distance};
use crate::safety::{SafetyError, SafetyFilter, SafetyReport, min_euclidean_distance};

/// What a controller asks of the robots at one point.
pub enum Velocity {
    /// Move with these stacked velocities.
    Move(Vec<f64>),
    /// The point is outside the controller's domain (the barrier's set `F`); the step that
    /// reached it is rejected.
    Outside,
}

/// How a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Ending {
    /// The controller's own stopping rule: it reached its goal.
    Converged,
    /// The robots came to rest short of the goal because the safety filter holds them.
    Deadlock,
    /// The time horizon.
    Horizon,
    /// The integrator's step limit.
    StepLimit,
    /// A safety-QP failure: the robots stopped.
    SafetyStop,
    /// An accepted state left the controller's domain or the safe set. The rejection
    /// device cannot catch this with loose integrator tolerances; the motion is cut there.
    LeftDomain,
    /// The integrator gave up (step size underflow).
    IntegratorError,
    /// The state became NaN or infinite.
    NonFinite,
}

impl Ending {
    /// A short description for tables.
    pub fn describe(self) -> &'static str {
        match self {
            Ending::Converged => "its stopping rule",
            Ending::Deadlock => "deadlock (filter)",
            Ending::Horizon => "horizon",
            Ending::StepLimit => "step limit",
            Ending::SafetyStop => "safety stop",
            Ending::LeftDomain => "left its domain",
            Ending::IntegratorError => "integrator error",
            Ending::NonFinite => "non-finite state",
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
    /// Whether `x` lies in the controller's domain (checked at every accepted point).
    fn contains(&self, _x: &[f64]) -> bool {
        true
    }
}

/// Integration settings shared by every controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Integration {
    /// Time horizon (added to the start time).
    pub horizon: f64,
    /// Relative tolerance.
    pub rtol: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Largest number of steps, accepted or rejected.
    pub max_steps: u32,
    /// Largest step.
    pub max_step: f64,
}

/// A recorded motion.
#[derive(Debug, Clone)]
pub struct Motion {
    /// Times of the recorded states.
    pub times: Vec<f64>,
    /// Stacked positions at those times.
    pub states: Vec<Vec<f64>>,
    /// Why the integration stopped.
    pub stop_reason: String,
    /// Whether the controller's own rule ended it.
    pub converged: bool,
    /// How it ended.
    pub ending: Ending,
    /// Accepted steps.
    pub steps: u32,
    /// Velocity evaluations.
    pub evaluations: u64,
    /// What the safety filter did, when it was on.
    pub safety: Option<SafetyReport>,
}

/// The velocity reported for a stage outside the domain, or closer than the safety
/// radius: enormous but finite, so the error estimate rejects the step and the integrator
/// retries a shorter one. Accepted states therefore never leave the domain: the
/// Dormand–Prince step evaluates its new point (first-same-as-last) before accepting it.
const REJECT_VELOCITY: f64 = 1e30;

struct ClosedLoop<'a> {
    field: &'a dyn VelocityField,
    safety: Option<&'a SafetyFilter>,
    state: &'a LoopState,
}

/// Counters and outcomes of a run, outside the system that `Dopri5` takes by value.
#[derive(Default)]
struct LoopState {
    evaluations: Cell<u64>,
    qp_solves: Cell<u64>,
    passed: Cell<u64>,
    /// The first safety-QP failure: its time and message.
    failure: RefCell<Option<(f64, String)>>,
    stop: RefCell<Option<(String, Ending)>>,
}

impl System<f64, DVector<f64>> for ClosedLoop<'_> {
    fn system(&self, t: f64, y: &DVector<f64>, dy: &mut DVector<f64>) {
        let state = self.state;
        state.evaluations.set(state.evaluations.get() + 1);
        let x = y.as_slice();
        let u = match self.field.velocity(x) {
            Velocity::Outside => {
                dy.fill(REJECT_VELOCITY);
                return;
            }
            Velocity::Move(u) => u,
        };
        let Some(filter) = self.safety else {
            dy.copy_from_slice(&u);
            return;
        };
        match filter.filter_counted(x, &u) {
            Ok((v, solved)) => {
                let counter = if solved {
                    &state.qp_solves
                } else {
                    &state.passed
                };
                counter.set(counter.get() + 1);
                dy.copy_from_slice(&v);
            }
            // A stage closer than the radius: reject the step, like a stage outside F.
            Err(SafetyError::Unsafe { .. }) => dy.fill(REJECT_VELOCITY),
            Err(e) => {
                // The robots stop: zero velocity is always safe.
                state.failure.borrow_mut().get_or_insert((t, e.to_string()));
                dy.fill(0.0);
            }
        }
    }

    fn solout(&mut self, t: f64, y: &DVector<f64>, dy: &DVector<f64>) -> bool {
        let state = self.state;
        if !y.iter().chain(dy.iter()).all(|v| v.is_finite()) {
            *state.stop.borrow_mut() =
                Some((format!("non-finite state at t = {t}"), Ending::NonFinite));
            return true;
        }
        if let Some((tf, e)) = state.failure.borrow().as_ref() {
            *state.stop.borrow_mut() = Some((
                format!("safety filter failed at t = {tf:.6}: {e}; the robots stopped"),
                Ending::SafetyStop,
            ));
            return true;
        }
        // The rejection device should make these impossible; if loose tolerances let a
        // step through anyway, the motion ends rather than continue from a bad state.
        let outside = if !self.field.contains(y.as_slice()) {
            Some("the controller's domain".to_string())
        } else {
            self.safety
                .and_then(|f| f.violation(y.as_slice()))
                .map(|e| format!("the safe set ({e})"))
        };
        if let Some(what) = outside {
            *state.stop.borrow_mut() = Some((
                format!("an accepted step at t = {t} left {what}; the motion is cut there"),
                Ending::LeftDomain,
            ));
            return true;
        }
        if let Some(stop) = self.field.done(y.as_slice(), dy.as_slice()) {
            *state.stop.borrow_mut() = Some(stop);
            return true;
        }
        false
    }
}

/// Integrate `field` from `x0` at time `t0`, through `safety` when given.
///
/// Returns the recorded motion; its first state is `x0`. When the safety filter fails,
/// the motion ends at the last state recorded before the failure.
///
/// ```
/// use spectral_design::motion::{integrate, Ending, Integration, Velocity, VelocityField};
/// use spectral_design::safety::SafetyFilter;
/// // Two robots on a line driven into each other; the filter keeps them 0.5 apart.
/// struct Squeeze;
/// impl VelocityField for Squeeze {
///     fn velocity(&self, x: &[f64]) -> Velocity { Velocity::Move(vec![1.0, -1.0]) }
///     fn done(&self, _: &[f64], _: &[f64]) -> Option<(String, Ending)> { None }
/// }
/// let filter = SafetyFilter::new(0.5, 1).unwrap();
/// let settings = Integration { horizon: 5.0, rtol: 1e-6, atol: 1e-9, max_steps: 100_000, max_step: 0.1 };
/// let m = integrate(&Squeeze, Some(&filter), 0.0, &[0.0, 2.0], settings);
/// let last = m.states.last().unwrap();
/// assert!(last[1] - last[0] >= 0.5 && last[1] - last[0] < 0.6);
/// assert!(m.safety.unwrap().min_euclidean_distance >= 0.5);
/// ```
pub fn integrate(
    field: &dyn VelocityField,
    safety: Option<&SafetyFilter>,
    t0: f64,
    x0: &[f64],
    settings: Integration,
) -> Motion {
    let state = LoopState::default();
    let system = ClosedLoop {
        field,
        safety,
        state: &state,
    };
    let mut stepper = Dopri5::from_param(
        system,
        t0,
        t0 + settings.horizon,
        0.0,
        DVector::from_column_slice(x0),
        settings.rtol,
        settings.atol,
        0.9,
        0.04,
        0.2,
        10.0,
        settings.max_step,
        0.0,
        settings.max_steps,
        // Stiffness detection would abort the run; near the barrier's equilibrium the
        // flow is mildly stiff by nature, so the step limit governs instead.
        u32::MAX,
        ode_solvers::OutputType::Sparse,
    );
    let result = stepper.integrate();
    let mut times = stepper.x_out().clone();
    let mut states: Vec<Vec<f64>> = stepper
        .y_out()
        .iter()
        .map(|y| y.as_slice().to_vec())
        .collect();
    if times.is_empty() {
        times.push(t0);
        states.push(x0.to_vec());
    }
    let system = &state;
    let (stop_reason, ending) = match (&result, system.stop.borrow().clone()) {
        (_, Some(s)) => s,
        (Ok(_), None) => ("horizon reached".to_string(), Ending::Horizon),
        (Err(e @ ode_solvers::dop_shared::IntegrationError::MaxNumStepReached { .. }), None) => {
            (format!("integrator stopped: {e}"), Ending::StepLimit)
        }
        (Err(e), None) => (format!("integrator stopped: {e}"), Ending::IntegratorError),
    };
    if ending == Ending::LeftDomain {
        // Drop the offending state.
        times.pop();
        states.pop();
    }
    let steps = match &result {
        Ok(stats) => stats.accepted_steps,
        Err(_) => times.len().saturating_sub(1) as u32,
    };
    if let Some((tf, _)) = system.failure.borrow().as_ref() {
        // The step that met the failure used a zero velocity at one stage; keep only the
        // states reached before it.
        let keep = times.iter().take_while(|t| *t < tf).count().max(1);
        times.truncate(keep);
        states.truncate(keep);
    }
    let safety = safety.map(|f| SafetyReport {
        filter: f.clone(),
        min_euclidean_distance: states
            .iter()
            .map(|x| min_euclidean_distance(x, f.dim()).0)
            .fold(f64::INFINITY, f64::min),
        qp_solves: system.qp_solves.get(),
        passed_unchanged: system.passed.get(),
        failure: system.failure.borrow().as_ref().map(|(_, e)| e.clone()),
    });
    Motion {
        times,
        states,
        stop_reason,
        converged: ending == Ending::Converged,
        ending,
        steps,
        evaluations: system.evaluations.get(),
        safety,
    }
}

/// What every motion reports, whichever controller drove it.
#[derive(Debug, Clone, Serialize)]
pub struct MotionReport {
    /// Final eigenvalues and moments, and their errors.
    #[serde(flatten)]
    pub outcome: SpectralOutcome,
    /// Distances and path lengths along the recorded path.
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
    /// Accepted integration steps.
    pub steps: u32,
    /// Evaluations of the right-hand side (for the flow, one gradient each).
    pub rhs_evaluations: u64,
}

/// Distances and path lengths along a recorded motion.
#[derive(Debug, Clone, Serialize)]
pub struct PathStats {
    /// Smallest distance between two robots along the path, in the target's metric.
    pub min_distance: f64,
    /// Euclidean path length of each robot.
    pub path_length: Vec<f64>,
    /// Sum of the path lengths.
    pub total_path_length: f64,
    /// Largest path length.
    pub max_path_length: f64,
    /// Settling time: the first recorded time after which no robot strays more than 0.1%
    /// of the final formation's diameter from its final position.
    pub settling_time: f64,
}

impl PathStats {
    /// The statistics of `states` (at `times`) under `model`.
    ///
    /// ```
    /// use spectral_design::{Metric, NetworkModel};
    /// use spectral_design::motion::PathStats;
    /// let model = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
    /// let p = PathStats::of(&model, &[0.0, 1.0], &[vec![0.0, 3.0], vec![1.0, 3.0]]);
    /// assert_eq!((p.min_distance, p.total_path_length, p.settling_time), (2.0, 1.0, 1.0));
    /// ```
    pub fn of(model: &NetworkModel, times: &[f64], states: &[Vec<f64>]) -> PathStats {
        let d = model.dim;
        let n = states[0].len() / d;
        let mut min_distance = f64::INFINITY;
        let mut path_length = vec![0.0; n];
        for (k, state) in states.iter().enumerate() {
            min_distance = min_distance.min(min_pair_distance(state, d, model.metric).0);
            if k > 0 {
                let prev = &states[k - 1];
                for (i, len) in path_length.iter_mut().enumerate() {
                    *len +=
                        Metric::L2.distance(&state[i * d..(i + 1) * d], &prev[i * d..(i + 1) * d]);
                }
            }
        }
        let last = states.last().expect("a motion has a state");
        let mut diameter: f64 = 0.0;
        for i in 0..n {
            for j in (i + 1)..n {
                diameter = diameter
                    .max(Metric::L2.distance(&last[i * d..(i + 1) * d], &last[j * d..(j + 1) * d]));
            }
        }
        let band = 1e-3 * diameter;
        let far = |x: &Vec<f64>| {
            (0..n).any(|i| {
                Metric::L2.distance(&x[i * d..(i + 1) * d], &last[i * d..(i + 1) * d]) > band
            })
        };
        let settling_time = match states.iter().rposition(far) {
            Some(k) => times[(k + 1).min(times.len() - 1)],
            None => times[0],
        };
        PathStats {
            min_distance,
            total_path_length: path_length.iter().sum(),
            max_path_length: path_length.iter().copied().fold(0.0, f64::max),
            path_length,
            settling_time,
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
    /// use spectral_design::motion::SpectralOutcome;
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
        let l = crate::spectrum::eigenvalues(&model.adjacency(x));
        let m = crate::spectrum::moments(&l, l.len());
        SpectralOutcome {
            max_eigenvalue_error: target_eigenvalues.map(|t| {
                t.iter()
                    .zip(&l)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
            }),
            moment_errors: target_moments.iter().zip(&m).map(|(t, v)| v - t).collect(),
            final_eigenvalues: l,
            final_moments: m,
        }
    }
}
