//! The pipeline on an objective target: design the formation that maximizes the
//! objective, then drive the robots there by design-then-go (through the safety filter when
//! it is on). There is no gradient flow to compare: the objective names no spectrum for the
//! paper's controller to descend to.

use serde::Serialize;

use super::{PipelineError, PipelineSettings, random_safe_start};
use crate::control::direct::{DirectReport, drive};
use crate::design::connectivity::{
    ConnectivityReport, ConnectivitySettings, algebraic_connectivity, maximize_connectivity,
};
use crate::model::network::Formation;
use crate::model::target::{Objective, ObjectiveTarget};

/// The check of an objective target: it names no spectrum, so the one question is whether
/// the robots fit, at the spacing, in the workspace (always, without a workspace).
#[derive(Debug, Clone, Serialize)]
pub struct ObjectiveCheck {
    /// The target's name.
    pub target: String,
    /// The number of robots.
    pub n: usize,
    /// The matrix whose spectrum the objective is about.
    pub matrix: crate::model::network::NetworkMatrix,
    /// What is to be maximized.
    pub objective: Objective,
    /// `feasible` or `infeasible`.
    pub verdict: &'static str,
    /// The packing condition, when there is a workspace.
    pub checks: Vec<crate::design::Condition>,
}

/// Check an objective target.
///
/// ```
/// use spectral_design::model::target::Job;
/// use spectral_design::pipeline::check_objective;
/// let Job::Objective(t) = Job::from_json(r#"{"objective": "max_algebraic_connectivity",
///     "n": 50, "dim": 2, "c": 1, "metric": "l2", "spacing": 1,
///     "workspace": {"min": [0, 0], "max": [2, 2]}}"#).unwrap() else { panic!() };
/// assert_eq!(check_objective(&t).verdict, "infeasible");
/// ```
pub fn check_objective(t: &ObjectiveTarget) -> ObjectiveCheck {
    let checks: Vec<crate::design::Condition> = t
        .constraints
        .workspace
        .as_ref()
        .map(|w| {
            crate::design::realizability::packing_condition(
                t.n,
                t.constraints.spacing,
                &w.sides(),
                t.model.metric,
            )
        })
        .into_iter()
        .collect();
    ObjectiveCheck {
        target: t.display_name(),
        n: t.n,
        matrix: t.model.matrix,
        objective: t.objective,
        verdict: if checks.iter().all(|c| c.passed) {
            "feasible"
        } else {
            "infeasible"
        },
        checks,
    }
}

/// What the pipeline did on an objective target.
#[derive(Debug, Clone, Serialize)]
pub struct ObjectiveReport {
    /// The target's name.
    pub target: String,
    /// What was maximized.
    pub objective: Objective,
    /// Seed of the start and of the design.
    pub seed: u64,
    /// The start formation, one row per robot.
    pub start: Vec<Vec<f64>>,
    /// The design: the formation, its `λ₂`, the comparisons.
    pub design: ConnectivityReport,
    /// Design-then-go from the start to the designed formation.
    pub direct: DirectReport,
    /// `λ₂` of the start.
    pub start_connectivity: f64,
    /// `λ₂` where the robots stopped.
    pub final_connectivity: f64,
    /// The Euclidean safety radius the motion kept, when the filter was on.
    pub safety_radius: Option<f64>,
}

/// An objective run: the report, and the motion for the trajectory files.
#[derive(Debug, Clone)]
pub struct ObjectiveRun {
    /// The summary.
    pub report: ObjectiveReport,
    /// The design-then-go motion.
    pub direct: crate::control::direct::Direct,
    /// The designed formation.
    pub designed: Formation,
}

/// Run the pipeline on an objective target from `start` (default: a random start from the
/// seed, at least the safety radius apart, in the workspace when there is one).
///
/// ```
/// use spectral_design::model::target::{Job, ObjectiveTarget};
/// use spectral_design::pipeline::{run_objective, PipelineSettings};
/// use spectral_design::design::connectivity::ConnectivitySettings;
/// let Job::Objective(t) = Job::from_json(r#"{"objective": "max_algebraic_connectivity",
///     "n": 4, "dim": 2, "c": 1, "metric": "l2", "spacing": 1}"#).unwrap() else { panic!() };
/// let settings = PipelineSettings::for_constraints(&t.model, &t.constraints);
/// let design = ConnectivitySettings::default().with_random_starts(1).unwrap();
/// let run = run_objective(&t, None, &settings, &design).unwrap();
/// let r = &run.report;
/// assert!(r.design.violation == 0.0 && r.design.min_distance >= 1.0);
/// assert!((r.final_connectivity - r.design.algebraic_connectivity).abs() < 1e-6);
/// ```
pub fn run_objective(
    target: &ObjectiveTarget,
    start: Option<&Formation>,
    settings: &PipelineSettings,
    design: &ConnectivitySettings,
) -> Result<ObjectiveRun, PipelineError> {
    let model = target.model;
    let safety = settings.safety.as_ref();
    let start = match start {
        Some(f) => f.clone(),
        None => random_safe_start(
            &model,
            target.n,
            settings.seed,
            safety.map(|f| f.radius),
            target.constraints.workspace.as_ref(),
        )?,
    };
    crate::control::flow::check_start_shape(model, target.n, safety, &start)?;
    let report = match target.objective {
        Objective::MaxAlgebraicConnectivity => maximize_connectivity(
            &model,
            target.n,
            &target.constraints,
            &design.clone().with_seed(settings.seed),
        )?,
    };
    let designed =
        Formation::from_rows(&report.formation).expect("the designer returns n rows of dim");
    let moments = crate::model::spectrum::finite_moments(&report.eigenvalues, target.n);
    let direct = drive(
        &model,
        target.constraints.workspace.as_ref(),
        start.coords(),
        designed.coords(),
        &moments,
        safety,
        settings.horizon,
        settings.integrator,
    );
    let last = Formation::from_rows(&direct.report.final_formation)
        .expect("the motion keeps n robots of dim coordinates");
    Ok(ObjectiveRun {
        report: ObjectiveReport {
            target: target.display_name(),
            objective: target.objective,
            seed: settings.seed,
            start: start.rows(),
            start_connectivity: algebraic_connectivity(&model, &start),
            final_connectivity: algebraic_connectivity(&model, &last),
            design: report,
            direct: direct.report.clone(),
            safety_radius: safety.map(|f| f.radius),
        },
        direct,
        designed,
    })
}
