//! The tool's main job: check → design → flow → direct → compare.
//!
//! - **check**: realizability of the requested spectrum ([`crate::design::realizability`]);
//! - **design**: the offline optimizer finds a feasible formation ([`crate::design::optimizer`]);
//! - **flow**: the paper's gradient controller drives the robots from the start to the
//!   *designed* formation's spectrum ([`crate::control::flow`]). When the requested spectrum is
//!   not met exactly, that is the nearest feasible one found, and the report says so;
//! - **direct**: the same robots drive straight to the designed formation, aligned and
//!   assigned for the least squared travel ([`crate::control::direct`]);
//! - **comparison**: both motions measured the same way.
//!
//! Both motions can pass through the safety filter ([`crate::control::safety`]).

use serde::Serialize;
use thiserror::Error;

use crate::control::direct::{Direct, DirectReport, drive};
use crate::control::flow::{Controller, Flow, FlowError, FlowReport, FlowSettings};
use crate::control::motion::{Integrator, MotionReport};
use crate::control::safety::{SafetyError, SafetyFilter};
use crate::design::optimizer::{
    DesignError, DesignReport, DesignSettings, Designer, SUCCESS_TOLERANCE,
};
use crate::design::realizability::{CheckReport, TargetSpectrum, Verdict, check_spectrum};
use crate::model::error::{SettingError, one_line};
use crate::model::network::{Formation, Metric, NetworkModel, uniform_in_box};
use crate::model::target::{Spec, Target, Workspace};

pub use crate::model::target::DEFAULT_FLOW_MOMENTS;

/// The default safety radius as a fraction of the target's spacing. Designed formations
/// usually have pairs exactly at the spacing; with the radius equal to it, the last
/// approach to such a pair obeys `ḣ ≥ −γh³/r⁴` with `h → 0` and never ends
/// (`h/r² ~ 1/√(2γt)`),
/// so the radius keeps a 10% margin below the spacing.
pub const SAFETY_MARGIN: f64 = 0.9;

/// Why the pipeline could not run.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PipelineError {
    /// The designer cannot run (infeasible constraints, bad settings).
    #[error(transparent)]
    Design(#[from] DesignError),
    /// The flow cannot run, or produced non-finite values.
    #[error(transparent)]
    Flow(#[from] FlowError),
    /// A safety setting is out of range.
    #[error(transparent)]
    Safety(#[from] SafetyError),
    /// No random start keeps the safety radius.
    #[error(transparent)]
    Start(#[from] StartError),
    /// The connectivity designer cannot run (an objective target).
    #[error(transparent)]
    Connectivity(#[from] crate::design::connectivity::ConnectivityError),
}

mod objective;
pub use objective::{
    ObjectiveCheck, ObjectiveReport, ObjectiveRun, check_objective, run_objective,
};

/// No random start could be drawn.
#[derive(Debug, Clone, PartialEq, Error)]
#[error(
    "cannot draw {n} robots {} apart at random in the {}; give a start formation",
    format_setting(*radius),
    if *in_workspace { "workspace" } else { "start box" }
)]
pub struct StartError {
    /// Robots.
    pub n: usize,
    /// The safety radius they must keep.
    pub radius: f64,
    /// Whether they were drawn in the target's workspace (else in a growing box).
    pub in_workspace: bool,
}

/// Settings of a pipeline run, validated by their `with_*` builders.
///
/// ```
/// use spectral_design::pipeline::PipelineSettings;
/// use spectral_design::Target;
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2", "spacing": 0.5,
///     "formation": [[0, 0], [1, 0], [0, 1]]}"#).unwrap();
/// let s = PipelineSettings::for_target(&t);
/// // A target with spacing turns the safety filter on, with a radius just below it.
/// assert_eq!(s.safety().unwrap().radius, 0.9 * 0.5);
/// assert!(s.clone().with_horizon(-1.0).is_err());
/// ```
#[derive(Debug, Clone)]
pub struct PipelineSettings {
    seed: u64,
    moments: Option<usize>,
    horizon: f64,
    starts: usize,
    safety: Option<SafetyFilter>,
    integrator: Integrator,
    samples: usize,
    max_steps: usize,
}

impl PipelineSettings {
    /// The defaults for `target`: seed 1, `s = min(4, moments_to_match)`, horizon 2000,
    /// 16 design starts, and the safety filter on exactly when the target asks for a
    /// spacing `r`, with radius [`SAFETY_MARGIN`]` · r` for ℓ2 and `SAFETY_MARGIN · r/√d`
    /// for ℓ1 (`r/√d` is the largest Euclidean radius every ℓ1-spaced formation keeps,
    /// since `‖z‖₁ ≤ √d ‖z‖₂`).
    pub fn for_target(target: &Target) -> PipelineSettings {
        Self::for_constraints(&target.model, &target.constraints)
    }

    /// [`PipelineSettings::for_target`] for any target's model and constraints (an
    /// objective target's too).
    pub fn for_constraints(
        model: &crate::NetworkModel,
        constraints: &crate::Constraints,
    ) -> PipelineSettings {
        let r = constraints.spacing;
        let radius = SAFETY_MARGIN
            * match model.metric {
                Metric::L2 => r,
                Metric::L1 => r / (model.dim as f64).sqrt(),
            };
        PipelineSettings {
            seed: 1,
            moments: None,
            horizon: 2000.0,
            starts: 16,
            safety: (r > 0.0)
                .then(|| SafetyFilter::new(radius, model.dim).ok())
                .flatten()
                .map(|f| match &constraints.workspace {
                    Some(w) => f.clone().with_workspace(w.clone()).unwrap_or(f),
                    None => f,
                }),
            integrator: Integrator::Auto,
            samples: crate::control::motion::DEFAULT_SAMPLES,
            max_steps: crate::control::motion::DEFAULT_MAX_STEPS,
        }
    }

    /// The integration method of both motions (default [`Integrator::Auto`]).
    pub fn with_integrator(mut self, integrator: Integrator) -> Self {
        self.integrator = integrator;
        self
    }

    /// How many trajectory samples each motion keeps (default
    /// [`crate::control::motion::DEFAULT_SAMPLES`], at least 1).
    pub fn with_samples(mut self, samples: usize) -> Result<Self, PipelineError> {
        FlowSettings::default().with_samples(samples)?;
        self.samples = samples;
        Ok(self)
    }

    /// The gradient flow's step limit (default [`crate::control::motion::DEFAULT_MAX_STEPS`],
    /// at least 1):
    /// a flow that reaches it stops there and says so. The direct motion, a linear
    /// go-to-goal field, needs no limit of its own.
    pub fn with_max_steps(mut self, steps: usize) -> Result<Self, PipelineError> {
        FlowSettings::default().with_max_steps(steps)?;
        self.max_steps = steps;
        Ok(self)
    }

    /// Seed of the random start and of the designer's starts.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Moments `s ≥ 1` the flow matches (checked against `n` when the run starts).
    pub fn with_moments(mut self, s: usize) -> Result<Self, PipelineError> {
        self.moments = Some(
            SettingError::at_least("the number of moments matched", s, 1)
                .map_err(FlowError::from)?,
        );
        Ok(self)
    }

    /// Time horizon `T > 0` of both motions.
    pub fn with_horizon(mut self, horizon: f64) -> Result<Self, PipelineError> {
        FlowSettings::default().with_horizon(horizon)?;
        self.horizon = horizon;
        Ok(self)
    }

    /// Number of design starts (≥ 1).
    pub fn with_starts(mut self, starts: usize) -> Result<Self, PipelineError> {
        DesignSettings::default().with_starts(starts)?;
        self.starts = starts;
        Ok(self)
    }

    /// The safety filter for both motions, or `None` for none.
    pub fn with_safety(mut self, safety: Option<SafetyFilter>) -> Self {
        self.safety = safety;
        self
    }

    /// The safety filter, when on.
    pub fn safety(&self) -> Option<&SafetyFilter> {
        self.safety.as_ref()
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The horizon of both motions.
    pub fn horizon(&self) -> f64 {
        self.horizon
    }
}

/// One motion summarised for the comparison.
#[derive(Debug, Clone, Serialize)]
pub struct MethodSummary {
    /// `gradient flow` or `design then go`.
    pub method: String,
    /// Final `max_i |λ_i − λ*_i|` against the spectrum both motions target.
    pub max_eigenvalue_error: f64,
    /// Final `max_k |m_k − m*_k|` over the matched moments.
    pub max_moment_error: f64,
    /// Final `m_k − m*_k` over the matched moments.
    pub moment_errors: Vec<f64>,
    /// Smallest distance between two robots along the path (target metric).
    pub min_distance: f64,
    /// Total path length of all robots.
    pub total_path_length: f64,
    /// Longest path of one robot.
    pub max_path_length: f64,
    /// Time to converge, in controller time: the settling time (no robot strays more than
    /// 0.1% of the formation's diameter from its final position afterwards).
    pub settling_time: f64,
    /// Controller time at the end of the motion.
    pub t_final: f64,
    /// Whether the controller's own stopping rule ended the motion.
    pub converged: bool,
    /// How the motion ended.
    pub ended_by: crate::control::motion::Ending,
    /// Wall-clock compute time (for design-then-go: the design plus the motion).
    pub compute_time_s: f64,
    /// Gradient evaluations of a spectral cost (the flow's right-hand sides; the
    /// designer's cost evaluations).
    pub gradient_evaluations: u64,
    /// A safety-filter failure that stopped the robots, if any.
    pub safety_failure: Option<String>,
    /// The farthest any robot was outside the workspace along the path (0 without one).
    pub max_workspace_violation: f64,
}

impl MethodSummary {
    fn of(method: &str, m: &MotionReport, compute_time_s: f64, evaluations: u64) -> Self {
        MethodSummary {
            method: method.into(),
            max_eigenvalue_error: m.outcome.max_eigenvalue_error.unwrap_or(f64::NAN),
            max_moment_error: worst(&m.outcome.moment_errors),
            moment_errors: m.outcome.moment_errors.clone(),
            min_distance: m.path.min_distance,
            total_path_length: m.path.total_path_length,
            max_path_length: m.path.max_path_length,
            settling_time: m.path.settling_time,
            t_final: m.t_final,
            converged: m.converged,
            ended_by: m.ended_by,
            compute_time_s,
            gradient_evaluations: evaluations,
            safety_failure: m.safety.as_ref().and_then(|r| r.failure.clone()),
            max_workspace_violation: m.path.max_workspace_violation,
        }
    }
}

/// Gradient flow against design-then-go.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// What the errors are measured against.
    pub target_spectrum: String,
    /// Whether the design met the requested spectrum exactly (to 1e-8).
    pub requested_met: bool,
    /// Moments matched by the flow.
    pub flow_moments: usize,
    /// The safety radius, when the filter was on.
    pub safety_radius: Option<f64>,
    /// Whether the target has a workspace (the comparison then reports how far the
    /// robots strayed outside it).
    pub has_workspace: bool,
    /// The target's metric, in which the distances between robots are measured.
    pub metric: Metric,
    /// The gradient flow.
    pub flow: MethodSummary,
    /// Design, then drive straight to the formation.
    pub direct: MethodSummary,
    /// Observations a user should read.
    pub notes: Vec<String>,
}

/// What became of one stage of the pipeline.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct StageStatus {
    /// `check`, `design`, `flow`, `direct` or `comparison`.
    pub stage: String,
    /// Whether it ran, failed or was skipped.
    pub status: StageOutcome,
    /// Why it failed or was skipped.
    pub reason: Option<String>,
}

/// How a stage ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
#[non_exhaustive]
pub enum StageOutcome {
    /// It ran and its report is in the pipeline report.
    Ran,
    /// It could not produce a result; `reason` says why. The other stages are kept.
    Failed,
    /// It was not run, because of an earlier stage's outcome.
    Skipped,
}

impl StageOutcome {
    /// `ran`, `failed` or `skipped`.
    pub fn name(self) -> &'static str {
        match self {
            StageOutcome::Ran => "ran",
            StageOutcome::Failed => "failed",
            StageOutcome::Skipped => "skipped",
        }
    }
}

impl StageStatus {
    fn ran(stage: &str, reason: Option<String>) -> Self {
        StageStatus {
            stage: stage.into(),
            status: StageOutcome::Ran,
            reason,
        }
    }

    fn failed(stage: &str, reason: &str) -> Self {
        StageStatus {
            stage: stage.into(),
            status: StageOutcome::Failed,
            reason: Some(reason.into()),
        }
    }

    fn skipped(stage: &str, reason: &str) -> Self {
        StageStatus {
            stage: stage.into(),
            status: StageOutcome::Skipped,
            reason: Some(reason.into()),
        }
    }
}

/// The report of one pipeline run; its JSON is what `spectral-design TARGET --json`
/// prints. A stage that did not run has `null` in its place, and [`Self::stages`] says
/// why.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineReport {
    /// The target's name.
    pub target: String,
    /// Seed of the start and of the design.
    pub seed: u64,
    /// The start formation, one row per robot.
    pub start: Vec<Vec<f64>>,
    /// Realizability of the requested spectrum.
    pub check: CheckReport,
    /// The offline design.
    pub design: Option<DesignReport>,
    /// The gradient flow.
    pub flow: Option<FlowReport>,
    /// The design-then-go motion.
    pub direct: Option<DirectReport>,
    /// Both measured the same way.
    pub comparison: Option<Comparison>,
    /// Every stage, in order, with what became of it.
    pub stages: Vec<StageStatus>,
}

impl PipelineReport {
    /// The first stage that failed, with its reason.
    pub fn failure(&self) -> Option<&StageStatus> {
        self.stages
            .iter()
            .find(|s| s.status == StageOutcome::Failed)
    }

    /// The first stage that failed or was skipped, with its reason.
    pub fn first_incomplete(&self) -> Option<&StageStatus> {
        self.stages.iter().find(|s| s.status != StageOutcome::Ran)
    }
}

/// A pipeline run with its trajectories, for plots and files.
#[derive(Debug, Clone)]
pub struct PipelineRun {
    /// The summary.
    pub report: PipelineReport,
    /// The flow with its trajectory, when it ran.
    pub flow: Option<Flow>,
    /// The design-then-go motion with its trajectory, when it ran.
    pub direct: Option<Direct>,
    /// The designed formation as a target (what both motions aim at), when designed.
    pub designed: Option<Target>,
}

/// The random start of the pipeline and of `flow`, from `seed`: uniform in the workspace
/// when the target has one, else in the unit square or cube as in the paper (beyond 10
/// robots the larger box of the paper's density,
/// [`start_box_side`](crate::model::network::start_box_side)), on the model's length
/// scale `1/c`. That scale makes the start what the paper's is at `c = 1`: the weights
/// `exp(−c‖x_i − x_j‖)` depend on `c·x` only. In the unit square a target with
/// `c = 10⁻⁸` started as a complete graph of weights `1 − 10⁻⁸` that barely moved, and
/// one with `c = 100` as a network of weights `e⁻³⁰`. With a safety radius `r` the
/// robots are at least `r` apart (Euclidean): the uniform draw when it already is, else
/// random sequential addition from the same seed; without a workspace, the box grows by
/// 25% steps until the robots fit. A workspace too tight for random addition gets `n`
/// points of a lattice in it (triangular, or close-packed in 3-D), as widely spaced as
/// `n` allow; it is refused only when not even that holds them.
///
/// ```
/// use spectral_design::pipeline::random_safe_start;
/// use spectral_design::{Metric, NetworkModel};
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let f = random_safe_start(&model, 7, 3, Some(0.2), None).unwrap();
/// assert!(spectral_design::control::safety::min_euclidean_distance(f.coords(), 2).0 >= 0.2);
/// // At c = 100 the start is the same network, in a box of side 0.01.
/// let fine = NetworkModel::new(2, 100.0, Metric::L2).unwrap();
/// let g = random_safe_start(&fine, 7, 3, None, None).unwrap();
/// assert!(g.coords().iter().all(|v| (0.0..0.01).contains(v)));
/// let line = NetworkModel::new(1, 1.0, Metric::L2).unwrap();
/// let w = spectral_design::Workspace::new(vec![0.0], vec![1.0]).unwrap();
/// assert!(random_safe_start(&line, 50, 3, Some(0.5), Some(&w)).is_err());
/// ```
pub fn random_safe_start(
    model: &NetworkModel,
    n: usize,
    seed: u64,
    radius: Option<f64>,
    workspace: Option<&Workspace>,
) -> Result<Formation, StartError> {
    use rand::SeedableRng;
    let dim = model.dim;
    let (lo, mut side): (Vec<f64>, Vec<f64>) = match workspace {
        Some(w) => (w.min.clone(), w.sides()),
        None => (
            vec![0.0; dim],
            vec![crate::model::network::start_box_side(n, dim) / model.c; dim],
        ),
    };
    let plain = uniform_in_box(
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        n,
        &lo,
        &side,
    );
    let Some(r) = radius else {
        return Ok(Formation::new(dim, plain).expect("n ≥ 2 robots of dim coordinates"));
    };
    if crate::control::safety::min_euclidean_distance(&plain, dim).0 >= r {
        return Ok(Formation::new(dim, plain).expect("n ≥ 2 robots of dim coordinates"));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..40 {
        for _attempt in 0..20 {
            let mut x: Vec<f64> = Vec::with_capacity(n * dim);
            'robots: for _ in 0..n {
                for _ in 0..20_000 {
                    let p = uniform_in_box(&mut rng, 1, &lo, &side);
                    if x.chunks(dim).all(|q| Metric::L2.distance(q, &p) >= r) {
                        x.extend(p);
                        continue 'robots;
                    }
                }
                break;
            }
            if x.len() == n * dim {
                return Ok(Formation::new(dim, x).expect("n ≥ 2 robots of dim coordinates"));
            }
        }
        if workspace.is_some() {
            break;
        }
        side.iter_mut().for_each(|s| *s *= 1.25);
    }
    // A workspace too tight for random addition may still hold a packing: the hexagon
    // with spacing 1 in its own bounding box (7 robots 0.9 apart in 2 × 1.73), which
    // random addition never filled, holds 8 points of a triangular lattice.
    if let Some(w) = workspace
        && let Some(x) = lattice_start(n, w, r, seed)
    {
        return Ok(Formation::new(dim, x).expect("n ≥ 2 robots of dim coordinates"));
    }
    Err(StartError {
        n,
        radius: r,
        in_workspace: workspace.is_some(),
    })
}

/// `n` points of the densest lattice in the workspace `w` (a line, the triangular
/// lattice, or hexagonal close packing, in either orientation along the box's first two
/// axes), at the largest spacing, at least `r`, at which `n` fit, a random subset from
/// `seed`; `None` when fewer than `n` fit at spacing `r`. The largest spacing leaves the
/// robots room: at spacing `r` every pair sits at the safety radius.
fn lattice_start(n: usize, w: &Workspace, r: f64, seed: u64) -> Option<Vec<f64>> {
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    // A hair over r, so that rounding cannot bring two points under it.
    let fits = |s: f64| lattice_points(w, s).len() >= n;
    let (mut lo, mut hi) = (r * (1.0 + 1e-9), w.diameter(Metric::L2).max(r) * 2.0);
    if !fits(lo) {
        return None;
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if fits(mid) { lo = mid } else { hi = mid }
    }
    let mut points = lattice_points(w, lo);
    points.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    Some(points[..n].concat())
}

/// The points of [`lattice_start`]'s lattice of spacing `s` in `w`, in the orientation
/// that holds more.
fn lattice_points(w: &Workspace, s: f64) -> Vec<Vec<f64>> {
    let d = w.min.len();
    let sides = w.sides();
    let points_with = |swap: bool| -> Vec<Vec<f64>> {
        // In box coordinates with axes 0 and 1 exchanged when `swap`.
        let mut sides = sides.clone();
        if swap && d >= 2 {
            sides.swap(0, 1);
        }
        let row = s * 3f64.sqrt() / 2.0;
        let layer = s * (2.0f64 / 3.0).sqrt();
        let count = |side: f64, step: f64| (side / step).floor() as usize + 1;
        let layers = if d == 3 { count(sides[2], layer) } else { 1 };
        let rows = if d >= 2 { count(sides[1], row) } else { 1 };
        let mut out = Vec::new();
        for k in 0..layers {
            // Hexagonal close packing: every other layer shifted onto the holes.
            let (sx, sy) = if k % 2 == 1 {
                (s / 2.0, s / (2.0 * 3f64.sqrt()))
            } else {
                (0.0, 0.0)
            };
            for j in 0..rows {
                let y = sy + j as f64 * row;
                let x0 = sx + if j % 2 == 1 { s / 2.0 } else { 0.0 };
                if d >= 2 && y > sides[1] {
                    continue;
                }
                let mut i = 0;
                while x0 + i as f64 * s <= sides[0] {
                    let mut p = vec![x0 + i as f64 * s];
                    if d >= 2 {
                        p.push(y);
                    }
                    if d == 3 {
                        p.push(k as f64 * layer);
                    }
                    if swap && d >= 2 {
                        p.swap(0, 1);
                    }
                    out.push(p.iter().zip(&w.min).map(|(v, lo)| v + lo).collect());
                    i += 1;
                }
            }
        }
        out
    };
    [false, true]
        .into_iter()
        .map(points_with)
        .max_by_key(Vec::len)
        .expect("two orientations")
}

/// Run the pipeline on `target` from `start` (default: a random start from the seed).
///
/// Bad input or settings (a start that does not fit, a moment count above `n`) is an
/// `Err`. Everything else is reported: every stage appears in
/// [`PipelineReport::stages`], a stage that fails is reported as that stage's failure
/// with the others kept, and after a verdict of `unrealizable` the run stops after the
/// check and says why.
///
/// ```
/// use spectral_design::Target;
/// use spectral_design::pipeline::{run, PipelineSettings};
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
///     "formation": [[0, 0], [1, 0], [0, 1]]}"#).unwrap();
/// let settings = PipelineSettings::for_target(&t).with_horizon(50.0).unwrap();
/// let r = run(&t, None, &settings).unwrap().report;
/// let c = r.comparison.unwrap();
/// assert!(c.requested_met);
/// assert!(c.direct.max_eigenvalue_error < 1e-9);
/// ```
pub fn run(
    target: &Target,
    start: Option<&Formation>,
    settings: &PipelineSettings,
) -> Result<PipelineRun, PipelineError> {
    run_with_progress(target, start, settings, &|_| {})
}

/// [`run`], calling `progress` with the flow's controller time after every accepted step
/// (for a progress bar).
pub fn run_with_progress(
    target: &Target,
    start: Option<&Formation>,
    settings: &PipelineSettings,
    progress: &dyn Fn(f64),
) -> Result<PipelineRun, PipelineError> {
    run_observed(target, start, settings, &|_| {}, progress)
}

/// [`run_with_progress`], also calling `design` after every finished design start
/// ([`Designer::run_with_progress`]).
pub fn run_observed(
    target: &Target,
    start: Option<&Formation>,
    settings: &PipelineSettings,
    design: &(dyn Fn(crate::design::DesignProgress) + Sync),
    progress: &dyn Fn(f64),
) -> Result<PipelineRun, PipelineError> {
    let spectrum = TargetSpectrum::resolve(target);
    let (s, flow_settings, design_settings) = stage_settings(target, settings)?;
    let start = match start {
        Some(f) => f.clone(),
        None => random_safe_start(
            &target.model,
            target.n,
            settings.seed,
            settings.safety.as_ref().map(|f| f.radius),
            target.constraints.workspace.as_ref(),
        )?,
    };
    // Refuse a bad start before any work: its shape, its coordinates, and the safety
    // radius and workspace when the filter is on.
    crate::control::flow::check_start(target, settings.safety.as_ref(), &start)?;

    let check = check_spectrum(target, &spectrum);
    let mut stages = vec![StageStatus::ran("check", None)];
    let mut run = PipelineRun {
        report: PipelineReport {
            target: target.display_name(),
            seed: settings.seed,
            start: start.rows(),
            check,
            design: None,
            flow: None,
            direct: None,
            comparison: None,
            stages: Vec::new(),
        },
        flow: None,
        direct: None,
        designed: None,
    };
    if run.report.check.verdict == Verdict::Unrealizable {
        let why = format!(
            "the check proves the requested spectrum unrealizable ({}); no formation can \
             have it, so nothing is designed or driven",
            failed_conditions(&run.report.check)
        );
        for stage in ["design", "flow", "direct", "comparison"] {
            stages.push(StageStatus::skipped(stage, &why));
        }
        run.report.stages = stages;
        return Ok(run);
    }

    let design = match Designer::new(target, &spectrum, design_settings) {
        Ok(designer) => designer.run_with_progress(&run.report.check, design),
        Err(e) => {
            stages.push(StageStatus::failed("design", &one_line(&e)));
            let why = "there is no designed formation to drive to";
            for stage in ["flow", "direct", "comparison"] {
                stages.push(StageStatus::skipped(stage, why));
            }
            run.report.stages = stages;
            return Ok(run);
        }
    };
    stages.push(StageStatus::ran("design", None));
    let designed_x: Vec<f64> = design.formation.concat();
    let designed = designed_target(target, &designed_x, s);
    let designed_spectrum = TargetSpectrum::resolve(&designed);
    let flow = Controller::new(&designed, &designed_spectrum, flow_settings)
        .and_then(|c| match &settings.safety {
            Some(f) => c.with_safety(f.clone()),
            None => Ok(c),
        })
        .and_then(|c| c.flow_with_progress(&start, progress));
    match &flow {
        Ok(_) => stages.push(StageStatus::ran("flow", None)),
        Err(e) => stages.push(StageStatus::failed("flow", &one_line(e))),
    }
    let direct = drive(
        &target.model,
        target.constraints.workspace.as_ref(),
        start.coords(),
        &designed_x,
        &designed_spectrum.moments[..s],
        settings.safety.as_ref(),
        settings.horizon,
        settings.integrator,
    );
    stages.push(StageStatus::ran("direct", None));
    match &flow {
        Ok(flow) => {
            run.report.comparison = Some(compare(
                target,
                &design,
                &flow.report,
                &direct.report,
                settings,
                s,
            ));
            stages.push(StageStatus::ran("comparison", None));
        }
        Err(_) => stages.push(StageStatus::skipped(
            "comparison",
            "the flow stage failed, so there is nothing to compare design-then-go with",
        )),
    }
    run.report.design = Some(design);
    run.report.flow = flow.as_ref().ok().map(|f| f.report.clone());
    run.report.direct = Some(direct.report.clone());
    run.report.stages = stages;
    run.flow = flow.ok();
    run.direct = Some(direct);
    run.designed = Some(designed);
    Ok(run)
}

/// The moments the flow matches, and the flow's and the designer's settings, from the
/// pipeline's.
/// Whether `settings` can run the pipeline on `target` (the moments it matches, the
/// stages' own settings), before any work: a sweep checks once rather than failing
/// every seed.
pub fn check_settings(target: &Target, settings: &PipelineSettings) -> Result<(), PipelineError> {
    stage_settings(target, settings).map(|_| ())
}

fn stage_settings(
    target: &Target,
    settings: &PipelineSettings,
) -> Result<(usize, FlowSettings, DesignSettings), PipelineError> {
    let s = settings.moments.unwrap_or(target.flow_moments());
    let flow = FlowSettings::default();
    // The pipeline's flow matches moments (its default cost), up to n of them.
    crate::control::flow::check_moments(target, s, target.n, flow.cost())?;
    let flow = flow
        .with_horizon(settings.horizon)?
        .with_moments(s)?
        .with_integrator(settings.integrator)
        .with_samples(settings.samples)?
        .with_max_steps(settings.max_steps)?;
    let design = DesignSettings::default()
        .with_starts(settings.starts)?
        .with_seed(settings.seed);
    Ok((s, flow, design))
}

/// The designed formation as a target of its own: what both motions drive to, matching
/// `s` moments.
fn designed_target(target: &Target, designed_x: &[f64], s: usize) -> Target {
    let formation =
        Formation::new(target.model.dim, designed_x.to_vec()).expect("the design keeps the shape");
    Target {
        name: Some(format!("{} — designed formation", target.display_name())),
        model: target.model,
        n: target.n,
        spec: Spec::Formation(formation),
        moments_to_match: Some(s),
        constraints: target.constraints.clone(),
        precision: crate::model::target::Precision::EXACT,
    }
}

/// The failed conditions of a check, named with their details, for a sentence.
fn failed_conditions(check: &CheckReport) -> String {
    let failed: Vec<String> = check
        .checks
        .iter()
        .filter(|c| !c.passed)
        .map(|c| format!("{} fails: {}", c.name, c.detail))
        .collect();
    failed.join("; ")
}

fn worst(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |a, b| a.max(b.abs()))
}

fn compare(
    target: &Target,
    design: &DesignReport,
    flow: &FlowReport,
    direct: &DirectReport,
    settings: &PipelineSettings,
    s: usize,
) -> Comparison {
    let requested_met = design.verdict == Verdict::Realizable
        && design.max_error <= SUCCESS_TOLERANCE
        && design.violation <= crate::design::optimizer::FEASIBILITY_TOLERANCE;
    let mut notes = Vec::new();
    if !requested_met {
        notes.push(format!(
            "the requested spectrum is not met exactly: the best designed formation misses it \
             by {:.3e} (constraint violation {:.1e}); both controllers target the designed \
             formation's spectrum instead",
            design.max_error, design.violation
        ));
    }
    if s < target.n {
        notes.push(format!(
            "the flow matches the first {s} of {} moments (the paper's relaxation; --moments {} \
             for the full cost)",
            target.n, target.n
        ));
    }
    if !direct.alignment.fits_workspace {
        notes.push(
            "the designed formation does not fit the workspace (its constraints were not \
             met), so design-then-go placed it without the workspace"
                .into(),
        );
    }
    let spacing = target.constraints.spacing;
    if spacing > 0.0 && flow.motion.path.min_distance < spacing - 1e-9 {
        notes.push(format!(
            "the flow's path comes closer ({:.4}) than the target's spacing {spacing}; {}",
            flow.motion.path.min_distance,
            match &settings.safety {
                Some(f) => format!(
                    "the safety filter keeps every pair at least {} apart (Euclidean)",
                    format_setting(f.radius)
                ),
                None => "the safety filter was off".into(),
            }
        ));
    }
    if let Some(w) = &target.constraints.workspace {
        let limit = crate::control::safety::workspace_limit(w);
        for (name, m) in [("flow", &flow.motion), ("design-then-go", &direct.motion)] {
            let out = m.path.max_workspace_violation;
            if out > limit {
                notes.push(format!(
                    "the {name} takes robots outside the workspace, by up to {out:.3e} ({} at \
                     the end){}",
                    format_quantity(m.path.final_workspace_violation),
                    if settings.safety.is_some() {
                        ""
                    } else {
                        "; the safety filter (--safety-radius R) keeps them inside"
                    }
                ));
            }
        }
    }
    if spacing > 0.0 && direct.motion.path.min_distance < spacing - 1e-9 {
        notes.push(format!(
            "design-then-go's straight paths bring two robots {:.4} apart, closer than the \
             spacing {spacing}{}",
            direct.motion.path.min_distance,
            if settings.safety.is_some() {
                ""
            } else {
                "; the safety filter was off"
            }
        ));
    }
    if let Some(f) = &settings.safety {
        let designed_gap = crate::control::safety::min_euclidean_distance(
            &design.formation.concat(),
            target.model.dim,
        )
        .0;
        if designed_gap < f.radius {
            notes.push(format!(
                "the designed formation has two robots {designed_gap:.4} apart, inside the \
                 safety radius {}; the filter keeps the robots from reaching it exactly",
                format_setting(f.radius)
            ));
        }
    }
    let flow_summary = MethodSummary::of(
        "gradient flow",
        &flow.motion,
        flow.time_s,
        flow.motion.rhs_evaluations,
    );
    let direct_summary = MethodSummary::of(
        "design then go",
        &direct.motion,
        design.time_s + direct.time_s,
        design.runs.iter().map(|r| r.evaluations).sum(),
    );
    Comparison {
        target_spectrum: if requested_met {
            "the requested spectrum (met exactly by the design)".into()
        } else {
            "the designed formation's spectrum (the nearest feasible found)".into()
        },
        requested_met,
        flow_moments: s,
        safety_radius: settings.safety.as_ref().map(|f| f.radius),
        has_workspace: target.constraints.workspace.is_some(),
        metric: target.model.metric,
        flow: flow_summary,
        direct: direct_summary,
        notes,
    }
}

/// A setting, or a quantity derived from settings, as it would be written: rounded to 12
/// significant digits, so that the default safety radius 0.9 × 0.4 reads `0.36`, not
/// `0.36000000000000004`.
///
/// ```
/// use spectral_design::pipeline::format_setting;
/// assert_eq!(format_setting(0.9 * 0.4), "0.36");
/// assert_eq!(format_setting(0.01), "0.01");
/// assert_eq!(format_setting(100.0), "100");
/// assert_eq!(format_setting(1.0 / 3.0), "0.333333333333");
/// ```
pub fn format_setting(v: f64) -> String {
    format!("{:.11e}", v)
        .parse::<f64>()
        .map_or_else(|_| v.to_string(), |r| r.to_string())
}

/// A quantity for a table: four decimals in `[1e-3, 1e4)`, else scientific.
///
/// ```
/// use spectral_design::pipeline::format_quantity;
/// assert_eq!(format_quantity(0.0621), "0.0621");
/// assert_eq!(format_quantity(2.5e-9), "2.50e-9");
/// ```
pub fn format_quantity(v: f64) -> String {
    if v == 0.0 || (1e-3..1e4).contains(&v.abs()) {
        format!("{v:.4}")
    } else {
        format!("{v:.2e}")
    }
}

impl Comparison {
    /// The comparison as labelled rows `(quantity, gradient flow, design then go)`, shared
    /// by the text table and the Markdown report.
    ///
    /// ```no_run
    /// # let run: spectral_design::pipeline::PipelineRun = unimplemented!();
    /// let comparison = run.report.comparison.as_ref().expect("both motions ran");
    /// for (what, flow, direct) in comparison.rows() {
    ///     println!("{what:<32} {flow:>14} {direct:>14}");
    /// }
    /// ```
    pub fn rows(&self) -> Vec<(String, String, String)> {
        let (f, d) = (&self.flow, &self.direct);
        let both =
            |what: &str, g: &dyn Fn(&MethodSummary) -> String| (what.to_string(), g(f), g(d));
        let mut rows = vec![
            both("max eigenvalue error", &|m| {
                format_quantity(m.max_eigenvalue_error)
            }),
            both(
                &format!("max moment error (k ≤ {})", self.flow_moments),
                &|m| format_quantity(m.max_moment_error),
            ),
            both(
                &format!("{} along path", self.metric.min_distance_label()),
                &|m| format_quantity(m.min_distance),
            ),
            both("total path length", &|m| {
                format_quantity(m.total_path_length)
            }),
            both("max path length", &|m| format_quantity(m.max_path_length)),
        ];
        if self.has_workspace {
            rows.push(both("max distance outside workspace", &|m| {
                format_quantity(m.max_workspace_violation)
            }));
        }
        rows.extend([
            both("time to converge (controller)", &|m| {
                format_quantity(m.settling_time)
            }),
            both("motion ended by", &|m| match m.ended_by {
                crate::control::motion::Ending::Converged => m.ended_by.describe().to_string(),
                other => format!("{} at t = {}", other.describe(), format_quantity(m.t_final)),
            }),
            both("compute time (s)", &|m| format_quantity(m.compute_time_s)),
            both("gradient evaluations", &|m| {
                m.gradient_evaluations.to_string()
            }),
        ]);
        rows
    }
}

/// One run of a sweep: a CSV row.
#[derive(Debug, Clone, Serialize)]
pub struct SweepRow {
    /// Seed of the start and the design.
    pub seed: u64,
    /// Why the run produced no result, if it did not.
    pub error: Option<String>,
    /// Final max eigenvalue error of the gradient flow.
    pub flow_error: f64,
    /// Final max eigenvalue error of design-then-go.
    pub direct_error: f64,
    /// Smallest distance along the flow's path (target metric).
    pub flow_min_distance: f64,
    /// Smallest distance along the direct path (target metric).
    pub direct_min_distance: f64,
    /// Total path length of the flow.
    pub flow_total_path: f64,
    /// Total path length of design-then-go.
    pub direct_total_path: f64,
    /// Settling time of the flow (controller time).
    pub flow_settling_time: f64,
    /// Settling time of design-then-go (controller time).
    pub direct_settling_time: f64,
    /// Compute time of the flow.
    pub flow_time_s: f64,
    /// Compute time of design plus motion.
    pub direct_time_s: f64,
    /// The flow's gradient evaluations.
    pub flow_evaluations: u64,
    /// The designer's cost evaluations.
    pub design_evaluations: u64,
    /// Whether the flow's stopping rule fired (rather than the horizon).
    pub flow_converged: bool,
    /// Whether every robot reached its goal.
    pub direct_converged: bool,
    /// Whether a safety-filter failure stopped either motion.
    pub safety_stop: bool,
}

impl SweepRow {
    /// The CSV header: the field names, in order (headers are written even when there are
    /// no rows, which serde cannot do by itself).
    pub const COLUMNS: [&'static str; 17] = [
        "seed",
        "error",
        "flow_error",
        "direct_error",
        "flow_min_distance",
        "direct_min_distance",
        "flow_total_path",
        "direct_total_path",
        "flow_settling_time",
        "direct_settling_time",
        "flow_time_s",
        "direct_time_s",
        "flow_evaluations",
        "design_evaluations",
        "flow_converged",
        "direct_converged",
        "safety_stop",
    ];

    fn of(seed: u64, result: Result<PipelineRun, PipelineError>) -> SweepRow {
        let empty = |error: String| SweepRow {
            seed,
            error: Some(error),
            flow_error: f64::NAN,
            direct_error: f64::NAN,
            flow_min_distance: f64::NAN,
            direct_min_distance: f64::NAN,
            flow_total_path: f64::NAN,
            direct_total_path: f64::NAN,
            flow_settling_time: f64::NAN,
            direct_settling_time: f64::NAN,
            flow_time_s: f64::NAN,
            direct_time_s: f64::NAN,
            flow_evaluations: 0,
            design_evaluations: 0,
            flow_converged: false,
            direct_converged: false,
            safety_stop: false,
        };
        let run = match result {
            Ok(run) => run,
            Err(e) => return empty(e.to_string()),
        };
        let Some(c) = &run.report.comparison else {
            let why = run
                .report
                .first_incomplete()
                .map(|s| format!("{}: {}", s.stage, s.reason.as_deref().unwrap_or("")))
                .unwrap_or_default();
            return empty(why);
        };
        SweepRow {
            seed,
            error: None,
            flow_error: c.flow.max_eigenvalue_error,
            direct_error: c.direct.max_eigenvalue_error,
            flow_min_distance: c.flow.min_distance,
            direct_min_distance: c.direct.min_distance,
            flow_total_path: c.flow.total_path_length,
            direct_total_path: c.direct.total_path_length,
            flow_settling_time: c.flow.settling_time,
            direct_settling_time: c.direct.settling_time,
            flow_time_s: c.flow.compute_time_s,
            direct_time_s: c.direct.compute_time_s,
            flow_evaluations: c.flow.gradient_evaluations,
            design_evaluations: c.direct.gradient_evaluations,
            flow_converged: c.flow.converged,
            direct_converged: c.direct.converged,
            safety_stop: c.flow.safety_failure.is_some() || c.direct.safety_failure.is_some(),
        }
    }
}

/// The summary of a sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    /// Runs attempted.
    pub runs: usize,
    /// Runs that produced no result.
    pub failed_runs: usize,
    /// A motion succeeds when its final max eigenvalue error is at most this.
    pub tolerance: f64,
    /// Fraction of runs whose flow succeeded.
    pub flow_success_rate: f64,
    /// Fraction of runs whose design-then-go succeeded.
    pub direct_success_rate: f64,
    /// Median final max eigenvalue error of the flow.
    pub median_flow_error: f64,
    /// Median final max eigenvalue error of design-then-go.
    pub median_direct_error: f64,
    /// Median settling time of the flow.
    pub median_flow_settling_time: f64,
    /// Median settling time of design-then-go.
    pub median_direct_settling_time: f64,
    /// Median compute time of the flow.
    pub median_flow_time_s: f64,
    /// Median compute time of design plus motion.
    pub median_direct_time_s: f64,
    /// Smallest distance along any path (both motions, target metric).
    pub min_distance: f64,
    /// Runs stopped by a safety-filter failure.
    pub safety_stops: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| !x.is_nan());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Run the pipeline once per seed of `seeds` in parallel, calling `progress` after each.
/// Each row is what `spectral-design TARGET --seed N` reports for its seed.
///
/// ```
/// use spectral_design::Target;
/// use spectral_design::pipeline::{sweep, PipelineSettings};
/// let t = Target::from_json(r#"{"dim": 1, "c": 1, "metric": "l2",
///     "formation": [[0], [1], [3]]}"#).unwrap();
/// let settings = PipelineSettings::for_target(&t).with_horizon(20.0).unwrap();
/// let (rows, summary) = sweep(&t, 1..=3, &settings, 0.15, &|| {});
/// assert_eq!((rows.len(), summary.runs), (3, 3));
/// assert_eq!(rows[1].seed, 2);
/// ```
pub fn sweep(
    target: &Target,
    seeds: std::ops::RangeInclusive<u64>,
    settings: &PipelineSettings,
    tolerance: f64,
    progress: &(dyn Fn() + Sync),
) -> (Vec<SweepRow>, SweepSummary) {
    use rayon::prelude::*;
    let seeds: Vec<u64> = seeds.collect();
    let rows: Vec<SweepRow> = seeds
        .par_iter()
        .map(|&seed| {
            let row = SweepRow::of(seed, run(target, None, &settings.clone().with_seed(seed)));
            progress();
            row
        })
        .collect();
    let ok: Vec<&SweepRow> = rows.iter().filter(|r| r.error.is_none()).collect();
    let rate = |f: &dyn Fn(&SweepRow) -> bool| {
        if rows.is_empty() {
            0.0
        } else {
            ok.iter().filter(|r| f(r)).count() as f64 / rows.len() as f64
        }
    };
    let col = |f: &dyn Fn(&SweepRow) -> f64| median(ok.iter().map(|r| f(r)).collect());
    let summary = SweepSummary {
        runs: rows.len(),
        failed_runs: rows.len() - ok.len(),
        tolerance,
        flow_success_rate: rate(&|r| r.flow_error <= tolerance && !r.safety_stop),
        direct_success_rate: rate(&|r| r.direct_error <= tolerance && !r.safety_stop),
        median_flow_error: col(&|r| r.flow_error),
        median_direct_error: col(&|r| r.direct_error),
        median_flow_settling_time: col(&|r| r.flow_settling_time),
        median_direct_settling_time: col(&|r| r.direct_settling_time),
        median_flow_time_s: col(&|r| r.flow_time_s),
        median_direct_time_s: col(&|r| r.direct_time_s),
        min_distance: ok
            .iter()
            .map(|r| r.flow_min_distance.min(r.direct_min_distance))
            .fold(f64::INFINITY, f64::min),
        safety_stops: ok.iter().filter(|r| r.safety_stop).count(),
    };
    (rows, summary)
}

/// A sweep's rows as CSV, one line per run, columns named as [`SweepRow`]'s fields, written
/// by the `csv` crate from the row's `Serialize` (fields quoted and escaped as RFC 4180
/// wants).
///
/// ```
/// use spectral_design::pipeline::sweep_csv;
/// let csv = sweep_csv(&[]).unwrap();
/// assert!(csv.starts_with("seed,error,flow_error"));
/// ```
pub fn sweep_csv(rows: &[SweepRow]) -> Result<String, csv::Error> {
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(Vec::new());
    w.write_record(SweepRow::COLUMNS)?;
    for r in rows {
        w.serialize(r)?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| csv::Error::from(e.into_error()))?;
    Ok(String::from_utf8(bytes).expect("the CSV of numbers and messages is UTF-8"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_columns_are_the_row_fields_in_order_and_messages_are_escaped() {
        let row = SweepRow::of(
            7,
            Err(PipelineError::Design(DesignError::Infeasible {
                n: 2,
                spacing: 1.0,
                detail: "a message, with \"quotes\", a comma\nand a newline".into(),
            })),
        );
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(&row).unwrap();
        let text = String::from_utf8(w.into_inner().unwrap()).unwrap();
        let header = text.lines().next().unwrap();
        assert_eq!(header, SweepRow::COLUMNS.join(","));
        let ours = sweep_csv(std::slice::from_ref(&row)).unwrap();
        let mut reader = csv::Reader::from_reader(ours.as_bytes());
        let record = reader.records().next().unwrap().unwrap();
        assert_eq!(
            &record[1],
            "infeasible constraints: 2 robots at spacing 1 do not fit in the workspace (a \
             message, with \"quotes\", a comma\nand a newline)"
        );
        assert_eq!(&record[0], "7");
    }
}
