//! Human-readable tables for stdout.

use std::fmt::Write;

use spectral_design::Integrator;
use spectral_design::design::CheckReport;
use spectral_design::design::realizability::Num;
use spectral_design::pipeline::{format_quantity, format_setting};

/// A list of numbers at a fixed precision, scientific beyond 10⁷ ([`Num`]).
pub fn numbers(v: &[f64], precision: usize) -> String {
    let parts: Vec<String> = v
        .iter()
        .map(|&x| format!("{:.precision$}", Num(x)))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// A length at a fixed precision, scientific below 10⁻³ and from 10⁷ on. Lengths live
/// on the target's scale `1/c`: at c = 10⁴ a formation is 10⁻⁴ wide, and a fixed six
/// decimals printed its distances as 0.000000.
struct Len(f64);

impl std::fmt::Display for Len {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = f.precision().unwrap_or(6);
        let x = self.0.abs();
        if self.0.is_finite() && x != 0.0 && !(1e-3..1e7).contains(&x) {
            write!(f, "{:.*e}", p, self.0)
        } else {
            write!(f, "{:.*}", p, self.0)
        }
    }
}

/// Whether the lengths `values` are on a scale below 10⁻³: their largest absolute value
/// is positive and below it (a formation on the scale of a large `c`).
fn below_milli<'a>(values: impl IntoIterator<Item = &'a f64>) -> bool {
    let largest = values.into_iter().fold(0.0f64, |m, x| m.max(x.abs()));
    largest > 0.0 && largest < 1e-3
}

/// Lengths on one scale, as [`numbers`], but all scientific when they are
/// [`below_milli`].
fn lengths(v: &[f64], precision: usize) -> String {
    if below_milli(v) {
        let parts: Vec<String> = v.iter().map(|&x| format!("{x:.precision$e}")).collect();
        format!("[{}]", parts.join(", "))
    } else {
        numbers(v, precision)
    }
}

/// A formation, one robot per line, under a heading, on the formation's own scale.
fn formation_rows(s: &mut String, heading: &str, rows: &[Vec<f64>]) {
    let _ = writeln!(s, "{heading}");
    let small = below_milli(rows.iter().flatten());
    for (i, row) in rows.iter().enumerate() {
        let text = if small {
            lengths(row, 6)
        } else {
            numbers(row, 6)
        };
        let _ = writeln!(s, "  {i:>3}  {text}");
    }
}

/// `n = 7`, or `n = 7, Laplacian L = D − A` when the spectrum is the Laplacian's.
fn network(n: usize, matrix: spectral_design::NetworkMatrix) -> String {
    match matrix {
        spectral_design::NetworkMatrix::Adjacency => format!("n = {n}"),
        spectral_design::NetworkMatrix::Laplacian => format!("n = {n}, Laplacian L = D − A"),
    }
}

/// The realizability report as text.
pub fn check_table(r: &CheckReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "target: {} ({})", r.target, network(r.n, r.matrix));
    match &r.eigenvalues {
        Some(l) => {
            let _ = writeln!(s, "eigenvalues: {}", numbers(l, 4));
        }
        None => {
            let _ = writeln!(s, "eigenvalues: not determined (truncated moments)");
        }
    }
    let _ = writeln!(s, "moments:     {}", numbers(&r.moments, 4));
    let _ = writeln!(s, "precision:   {}", r.precision);
    let _ = writeln!(s);
    let width = r
        .checks
        .iter()
        .map(|c| c.name.chars().count())
        .max()
        .unwrap_or(0);
    for c in &r.checks {
        let pad = width - c.name.chars().count();
        let _ = writeln!(
            s,
            "  {} {}{}  margin {:>10.3e}  {}",
            if c.passed { "pass" } else { "FAIL" },
            c.name,
            " ".repeat(pad),
            c.margin,
            c.detail
        );
    }
    let _ = writeln!(s);
    for note in &r.notes {
        let _ = writeln!(s, "note: {note}");
    }
    let _ = writeln!(s, "verdict: {}", r.verdict.name());
    s
}

/// A flow's summary as text.
///
/// `filter_available`: whether `--safety-radius` applies to this run (the decentralized
/// controller has no safety filter, so it is not suggested there).
pub fn flow_table(
    target: &spectral_design::Target,
    r: &spectral_design::control::FlowReport,
    filter_available: bool,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "gradient flow: {} ({})",
        target.display_name(),
        network(target.n, target.model.matrix)
    );
    let barrier = r
        .barrier_epsilon
        .map_or("no barrier".to_string(), |e| format!("barrier ε = {e:e}"));
    let _ = writeln!(
        s,
        "cost: {}, s = {} moments, {barrier}, moment scale σ = {}",
        r.cost.name(),
        r.moments_matched,
        r.moment_scale
    );
    if let Some(remedy) = &r.start.remedy {
        let _ = writeln!(s, "start: {remedy}");
    } else {
        let _ = writeln!(s, "start: inside the barrier's set F");
    }
    let _ = writeln!(s);
    formation_rows(&mut s, "final formation:", &r.final_formation);
    if let Some(t) = &r.target_eigenvalues {
        let _ = writeln!(s, "target eigenvalues: {}", numbers(t, 4));
    }
    let _ = writeln!(
        s,
        "final eigenvalues:  {}",
        numbers(&r.motion.outcome.final_eigenvalues, 4)
    );
    let _ = writeln!(s, "target moments:     {}", numbers(&r.target_moments, 4));
    let _ = writeln!(
        s,
        "final moments:      {}",
        numbers(&r.motion.outcome.final_moments[..r.target_moments.len()], 4)
    );
    if let Some(e) = r.motion.outcome.max_eigenvalue_error {
        let _ = writeln!(s, "max eigenvalue error: {e:.4}");
    }
    let worst = r
        .motion
        .outcome
        .moment_errors
        .iter()
        .fold(0.0f64, |a, b| a.max(b.abs()));
    let _ = writeln!(s, "max moment error:     {worst:.3e}");
    let _ = writeln!(
        s,
        "{} along path: {:.4}",
        target.model.metric.min_distance_label(),
        Len(r.motion.path.min_distance)
    );
    if let Some(f) = &r.motion.safety {
        let _ = writeln!(
            s,
            "safety filter: radius {}, gain {}, speed limit {}; closest pair {:.4}; {} QPs \
             solved, {} velocities passed unchanged",
            format_setting(f.filter.radius),
            format_setting(f.filter.gain),
            format_setting(f.filter.max_speed),
            Len(f.min_euclidean_distance),
            f.qp_solves,
            f.passed_unchanged
        );
        if let Some(failure) = &f.failure {
            let _ = writeln!(s, "SAFETY FILTER FAILED, robots stopped: {failure}");
        }
    }
    let (total, max) = (
        r.motion.path.total_path_length,
        r.motion.path.max_path_length,
    );
    let _ = writeln!(
        s,
        "path length per robot:   {} (total {:.4}, max {:.4})",
        lengths(&r.motion.path.path_length, 3),
        Len(total),
        Len(max)
    );
    let _ = writeln!(
        s,
        "stopped at t = {}: {} ({})",
        spectral_design::control::motion::Time(r.motion.t_final),
        r.motion.stop_reason,
        if r.motion.converged {
            "converged"
        } else {
            "not converged"
        }
    );
    if let Some(w) = &target.constraints.workspace {
        let (most, last) = (
            r.motion.path.max_workspace_violation,
            r.motion.path.final_workspace_violation,
        );
        // The limit the motion itself holds a filtered path to: rounding-level excursions
        // are not a robot leaving the box.
        let limit = spectral_design::control::safety::workspace_limit(w);
        if most > limit {
            let _ = writeln!(
                s,
                "WORKSPACE LEFT: robots went up to {} outside the workspace ({} at the end){}",
                format_quantity(most),
                format_quantity(last),
                if r.motion.safety.is_some() {
                    ""
                } else if filter_available {
                    "; the safety filter (--safety-radius) keeps them inside"
                } else {
                    "; the decentralized controller has no safety filter to keep them inside"
                }
            );
        } else if most > 0.0 {
            let _ = writeln!(
                s,
                "workspace: every robot stayed inside along the whole path, up to {most:.1e} \
                 (within the tolerance {limit:.1e})"
            );
        } else {
            let _ = writeln!(
                s,
                "workspace: every robot stayed inside along the whole path"
            );
        }
    }
    use spectral_design::control::Ending;
    if matches!(
        r.motion.ended_by,
        Ending::StepLimit | Ending::Blocked | Ending::IntegratorError
    ) && r.cost == spectral_design::control::CostKind::Moments
        && r.moments_matched > spectral_design::model::target::DEFAULT_FLOW_MOMENTS
    {
        let _ = writeln!(
            s,
            "note: the paper's full moment cost is dominated here by its highest moments and \
             pins the low ones against the barrier, too stiff for any error-controlled \
             integrator (docs/controller.md); --moments {} or --cost weighted reach the \
             horizon, and `spectral-design optimize` finds the formation offline",
            spectral_design::model::target::DEFAULT_FLOW_MOMENTS
        );
    }
    let method = match r.motion.switched_to_explicit_at {
        Some(t) => format!(
            "{}: BDF, then {} from t = {} (BDF stalled, its Newton iterations failing \
             step after step)",
            r.motion.integrator.name(),
            match r.motion.switched_to {
                Some(Integrator::ProjectedEuler) => "projected Euler",
                _ => "Dopri5",
            },
            spectral_design::control::motion::Time(t)
        ),
        None => r.motion.integrator.name().to_string(),
    };
    let _ = writeln!(
        s,
        "compute: {:.3} s with {method}, {} steps ({} rejected), {} right-hand-side evaluations \
         ({} Jacobians); {} trajectory samples",
        r.time_s,
        r.motion.steps,
        r.motion.rejected_steps,
        r.motion.rhs_evaluations,
        r.motion.jacobians,
        r.motion.samples
    );
    s
}

/// An optimizer run as text.
pub fn design_table(
    target: &spectral_design::Target,
    r: &spectral_design::design::DesignReport,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "offline design: {} ({})",
        target.display_name(),
        network(target.n, target.model.matrix)
    );
    let _ = writeln!(
        s,
        "cost: {:?}, {} starts{}, {} reached error ≤ 1e-8 with every constraint met",
        r.cost,
        r.starts,
        if r.stopped_early {
            " (stopped after the first wave with a success)"
        } else {
            ""
        },
        r.successes
    );
    if r.certificate {
        let _ = writeln!(
            s,
            "no start succeeded: the formation is the target's own, the check's certificate"
        );
    }
    let _ = writeln!(s);
    formation_rows(&mut s, "best formation:", &r.formation);
    if let Some(t) = &r.target_eigenvalues {
        let _ = writeln!(s, "target eigenvalues:   {}", numbers(t, 6));
    }
    let _ = writeln!(s, "achieved eigenvalues: {}", numbers(&r.eigenvalues, 6));
    let _ = writeln!(s, "{}: {:.3e}", r.error_measure.label(), r.max_error);
    let spacing = target.constraints.spacing;
    let _ = writeln!(
        s,
        "{}: {:.6}{}; constraint violation {:.1e}",
        target.model.metric.min_distance_label(),
        Len(r.min_distance),
        if spacing > 0.0 {
            format!(" (spacing {spacing})")
        } else {
            String::new()
        },
        r.violation
    );
    if r.solutions.len() > 1 {
        let _ = writeln!(s, "distinct solutions kept: {}", r.solutions.len());
    }
    let _ = writeln!(s, "compute: {:.3} s", r.time_s);
    for why in &r.unrealizable_because {
        let _ = writeln!(s, "unrealizable: {why}");
    }
    if !r.unrealizable_because.is_empty() && r.successes > 0 {
        // Both hold: the design's success is an absolute 1e-8 on its error measure, the
        // check's conditions allow a relative 1e-9, and a spectrum can lie between.
        let _ = writeln!(
            s,
            "note: the formation above meets the requested spectrum within the design's \
             tolerance ({:.1e} ≤ {:.0e}), but not within the check's tighter one: no \
             formation has it exactly",
            r.max_error,
            spectral_design::design::optimizer::SUCCESS_TOLERANCE
        );
    } else if !r.unrealizable_because.is_empty() {
        let _ = writeln!(
            s,
            "note: no formation has the requested spectrum; the formation above is the \
             nearest the search found"
        );
    }
    let _ = writeln!(s, "verdict: {}", r.verdict.name());
    s
}

/// The pipeline's report as text: one line per stage, then the comparison.
pub fn pipeline_table(r: &spectral_design::pipeline::PipelineReport) -> String {
    use spectral_design::pipeline::StageOutcome;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "target: {} ({}), seed {}",
        r.target,
        network(r.check.n, r.check.matrix),
        r.seed
    );
    let mut previous_reason: Option<&str> = None;
    for stage in &r.stages {
        let line = match (stage.stage.as_str(), stage.status) {
            ("check", StageOutcome::Ran) => r.check.verdict.name().to_string(),
            ("design", StageOutcome::Ran) => r
                .design
                .as_ref()
                .map(|d| {
                    format!(
                        "{} {:.3e}, violation {:.1e}, {} of {} starts succeeded{}, {:.3} s",
                        d.error_measure.label().trim_start_matches("max "),
                        d.max_error,
                        d.violation,
                        d.successes,
                        d.starts,
                        if d.certificate {
                            " (the target's own formation is used)"
                        } else {
                            ""
                        },
                        d.time_s
                    )
                })
                .unwrap_or_default(),
            ("flow", StageOutcome::Ran) => r
                .flow
                .as_ref()
                .map(|f| {
                    format!(
                        "s = {} moments, {}; {}",
                        f.moments_matched,
                        f.motion.stop_reason,
                        f.start.remedy.as_deref().unwrap_or("start inside F")
                    )
                })
                .unwrap_or_default(),
            ("direct", StageOutcome::Ran) => r
                .direct
                .as_ref()
                .map(|d| {
                    format!(
                        "total travel {:.4} after aligning ({} candidate isometries); {}",
                        Len(d.alignment.total_travel),
                        d.alignment.candidates,
                        d.motion.stop_reason
                    )
                })
                .unwrap_or_default(),
            ("comparison", StageOutcome::Ran) => continue,
            (_, status) => {
                // A reason shared with the stage before is said once.
                let reason = stage.reason.as_deref().unwrap_or("");
                let repeated = previous_reason == Some(reason);
                previous_reason = Some(reason);
                if repeated {
                    format!("{} (as above)", status.name().to_uppercase())
                } else {
                    format!("{}: {reason}", status.name().to_uppercase())
                }
            }
        };
        let _ = writeln!(s, "{:<7} {line}", format!("{}:", stage.stage));
    }
    let Some(c) = &r.comparison else {
        return s;
    };
    match c.safety_radius {
        Some(radius) => {
            let _ = writeln!(s, "safety: filter on, radius {}", format_setting(radius));
        }
        None => {
            let _ = writeln!(s, "safety: filter off");
        }
    }
    let _ = writeln!(s, "\nerrors against {}:", c.target_spectrum);
    let rows = c.rows();
    let width = rows.iter().map(|r| r.0.chars().count()).max().unwrap_or(0);
    let _ = writeln!(
        s,
        "  {:<width$}  {:>18}  {:>18}",
        "", "gradient flow", "design then go"
    );
    for (what, f, d) in rows {
        let pad = width - what.chars().count();
        let _ = writeln!(s, "  {what}{}  {f:>18}  {d:>18}", " ".repeat(pad));
    }
    for note in &c.notes {
        let _ = writeln!(s, "note: {note}");
    }
    s
}

/// A sweep's summary as text.
pub fn sweep_table(
    m: &spectral_design::pipeline::SweepSummary,
    metric: spectral_design::Metric,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "runs: {} ({} failed), success = final max eigenvalue error ≤ {}",
        m.runs, m.failed_runs, m.tolerance
    );
    let _ = writeln!(
        s,
        "  {:<26} {:>14} {:>14}",
        "", "gradient flow", "design then go"
    );
    let _ = writeln!(
        s,
        "  {:<26} {:>13.1}% {:>13.1}%",
        "success rate",
        100.0 * m.flow_success_rate,
        100.0 * m.direct_success_rate
    );
    let rows = [
        (
            "median eigenvalue error",
            m.median_flow_error,
            m.median_direct_error,
        ),
        (
            "median time to converge",
            m.median_flow_settling_time,
            m.median_direct_settling_time,
        ),
        (
            "median compute time (s)",
            m.median_flow_time_s,
            m.median_direct_time_s,
        ),
    ];
    for (what, f, d) in rows {
        let _ = writeln!(
            s,
            "  {what:<26} {:>14} {:>14}",
            format_quantity(f),
            format_quantity(d)
        );
    }
    let _ = if m.min_distance.is_finite() {
        writeln!(
            s,
            "{} along any path: {:.4}",
            metric.min_distance_label(),
            Len(m.min_distance)
        )
    } else {
        // No run moved (every one failed before its motions): "inf" read as a measurement.
        writeln!(
            s,
            "{} along any path: none (no motion ran)",
            metric.min_distance_label()
        )
    };
    let _ = writeln!(s, "runs stopped by the safety filter: {}", m.safety_stops);
    s
}

/// An objective target's check as text: what it asks for and whether the robots fit.
pub fn objective_check_table(
    t: &spectral_design::model::target::ObjectiveTarget,
    checks: &[spectral_design::design::Condition],
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "target: {} ({})",
        t.display_name(),
        network(t.n, t.model.matrix)
    );
    let _ = writeln!(
        s,
        "objective: maximize the algebraic connectivity λ₂ with every pair at least {} apart{}",
        t.constraints.spacing,
        if t.constraints.workspace.is_some() {
            " inside the workspace"
        } else {
            ""
        }
    );
    for c in checks {
        let _ = writeln!(
            s,
            "  {} {}  margin {:>10.3e}  {}",
            if c.passed { "pass" } else { "FAIL" },
            c.name,
            c.margin,
            c.detail
        );
    }
    let feasible = checks.iter().all(|c| c.passed);
    let _ = writeln!(
        s,
        "{}",
        if feasible {
            "note: the robots fit; `spectral-design optimize` finds the formation with the largest λ₂"
        } else {
            "note: the robots cannot all keep the spacing inside the workspace"
        }
    );
    let _ = writeln!(
        s,
        "verdict: {}",
        if feasible { "feasible" } else { "infeasible" }
    );
    s
}

/// The connectivity designer's report as text.
pub fn connectivity_table(
    t: &spectral_design::model::target::ObjectiveTarget,
    r: &spectral_design::design::connectivity::ConnectivityReport,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "connectivity design: {} ({})",
        t.display_name(),
        network(t.n, t.model.matrix)
    );
    let lattice_starts = r
        .runs
        .iter()
        .filter(|run| {
            matches!(
                run.origin,
                spectral_design::design::connectivity::StartOrigin::Lattice
            )
        })
        .count();
    let _ = writeln!(
        s,
        "method: iterated SDP (Kim–Mesbahi) with Clarabel's PSD cone, {} starts ({} from the best lattice patch)",
        r.runs.len(),
        lattice_starts
    );
    let _ = writeln!(s);
    formation_rows(&mut s, "best formation:", &r.formation);
    let _ = writeln!(s, "eigenvalues: {}", numbers(&r.eigenvalues, 6));
    let _ = writeln!(
        s,
        "algebraic connectivity λ₂: {:.10}{}",
        r.algebraic_connectivity,
        match r.found_by {
            spectral_design::design::connectivity::ConnectivityMethod::IteratedSdp => {
                String::new()
            }
            m => format!(
                " (found by {}; the iterated SDP's best {:.10})",
                m.name(),
                r.iterated_sdp_connectivity
            ),
        }
    );
    let _ = writeln!(
        s,
        "  its start: {:.10} (gain {:+.3e})",
        r.start_connectivity, r.gain_over_start
    );
    if let (Some(l), Some(g)) = (&r.lattice, r.gain_over_lattice) {
        let _ = writeln!(
            s,
            "  best lattice patch ({:?}, of {} that fit): {:.10} (gain {:+.3e})",
            l.kind, l.candidates, l.algebraic_connectivity, g
        );
    }
    if let Some(b) = &r.lbfgs {
        let _ = writeln!(
            s,
            "  L-BFGS on a smooth soft-min of λ₂..λ_n, same starts: {:.10}{}",
            b.algebraic_connectivity,
            if b.feasible { "" } else { " (infeasible)" }
        );
    }
    let _ = writeln!(
        s,
        "active constraints: {} pairs at the spacing, {} robots on a workspace face",
        r.active_constraints.pairs.len(),
        r.active_constraints.faces.len()
    );
    let _ = writeln!(
        s,
        "{}: {:.10} (spacing {}); constraint violation {:.1e}",
        t.model.metric.min_distance_label(),
        Len(r.min_distance),
        t.constraints.spacing,
        r.violation
    );
    let _ = writeln!(s, "compute: {:.3} s", r.time_s);
    s
}

/// The pipeline on an objective target as text.
pub fn objective_pipeline_table(
    t: &spectral_design::model::target::ObjectiveTarget,
    r: &spectral_design::pipeline::ObjectiveReport,
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "target: {} ({}), seed {}",
        t.display_name(),
        network(t.n, t.model.matrix),
        r.seed
    );
    let _ = writeln!(
        s,
        "design: λ₂ = {:.10} by {} in {:.3} s (best lattice patch {}; start {:.6})",
        r.design.algebraic_connectivity,
        r.design.found_by.name(),
        r.design.time_s,
        r.design
            .lattice
            .as_ref()
            .map_or("none fits".to_string(), |l| format!(
                "{:.10}",
                l.algebraic_connectivity
            )),
        r.design.start_connectivity
    );
    let path = &r.direct.motion.path;
    let _ = writeln!(
        s,
        "direct: {}; total travel {:.4}, max {:.4}",
        r.direct.motion.stop_reason,
        Len(path.total_path_length),
        Len(path.max_path_length)
    );
    let _ = writeln!(
        s,
        "safety: {}",
        match r.safety_radius {
            Some(radius) => format!("filter on, radius {}", format_setting(radius)),
            None => "filter off".into(),
        }
    );
    let _ = writeln!(
        s,
        "λ₂: start {:.6} → final {:.10} (designed {:.10})",
        r.start_connectivity, r.final_connectivity, r.design.algebraic_connectivity
    );
    let _ = writeln!(
        s,
        "{} along the path: {:.6} (spacing {})",
        t.model.metric.min_distance_label(),
        Len(path.min_distance),
        t.constraints.spacing
    );
    let _ = writeln!(
        s,
        "note: an objective names no spectrum, so the paper's gradient flow has nothing to descend to; only design-then-go runs"
    );
    s
}

/// The decentralized controller's communication and agreement, as text.
pub fn decentralized_table(
    d: &spectral_design::control::decentralized::DecentralizedStats,
) -> String {
    let mut s = String::new();
    let range = d
        .range
        .map_or("∞ (everyone talks to everyone)".to_string(), |r| {
            format!("{r}")
        });
    let _ = writeln!(
        s,
        "decentralized: range {range}, {} consensus rounds per step, control period {}, speed limit {}",
        d.consensus_rounds, d.control_period, d.max_speed
    );
    let _ = writeln!(
        s,
        "  control steps {}, {} rounds of messages per step",
        d.control_steps, d.rounds_per_step
    );
    let _ = writeln!(
        s,
        "  messages per robot per step {:.1} (max {}), bytes per robot per step {:.0} (max {})",
        d.messages_per_robot_per_step,
        d.max_messages_per_robot_per_step,
        d.bytes_per_robot_per_step,
        d.max_bytes_per_robot_per_step
    );
    let _ = writeln!(
        s,
        "  largest neighbourhood held {} robots, largest degree {}",
        d.largest_neighbourhood, d.max_degree
    );
    let last = d.consensus_error.last().map_or(0.0, |e| e.1);
    let _ = writeln!(
        s,
        "  consensus error of the moment estimates: max {:.2e}, at the end {:.2e}",
        d.max_consensus_error, last
    );
    let _ = writeln!(
        s,
        "  compute per robot per step {:.2} µs",
        d.compute_per_robot_per_step_us
    );
    if d.unbarred_robot_steps > 0 {
        let _ = writeln!(
            s,
            "note: in {} robot-steps a robot's estimates were outside F; it followed the cost without the barrier",
            d.unbarred_robot_steps
        );
    }
    if let Some(t) = d.disconnected_at {
        let _ = writeln!(
            s,
            "DISCONNECTED: the network was disconnected in {} steps, first at t = {t:.4}: the robots cannot agree on global moments and held their positions",
            d.disconnected_steps
        );
    }
    s
}
