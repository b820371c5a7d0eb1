//! The `spectral-design` command line: a thin layer over the library. Data goes to stdout
//! (tables, or JSON with `--json`); diagnostics go to stderr. Bad input exits with code 2
//! and a one-line error naming the file.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use spectral_design::Target;
use spectral_design::control::{
    Controller, CostKind, FlowError, FlowSettings, Integrator, SafetyFilter,
};
use spectral_design::design::connectivity::{
    ConnectivityError, ConnectivitySettings, maximize_connectivity,
};
use spectral_design::design::{
    self, CheckReport, DesignError, DesignSettings, Designer, SearchCost, TargetSpectrum,
};
use spectral_design::model::error::one_line;
use spectral_design::model::target::{Job, ObjectiveTarget, load_formation};
use spectral_design::output::export;
use spectral_design::pipeline::{self, PipelineError, PipelineSettings, random_safe_start};

mod report;

/// Design starts when `--starts` is not given (spectrum targets).
const DEFAULT_STARTS: usize = 16;

#[derive(Parser)]
#[command(
    name = "spectral-design",
    version,
    about = "Design mobile-robot formations with a chosen adjacency or Laplacian spectrum, or the fastest-consensus formation",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Target file: check, design, drive the robots there by gradient flow and by
    /// design-then-go, and compare.
    #[arg(required = true)]
    target: Option<PathBuf>,
    #[command(flatten)]
    run: RunArgs,
    #[command(flatten)]
    pipeline: PipelineArgs,
    #[command(flatten)]
    output: Output,
}

/// Options of one pipeline run.
#[derive(Args, Clone)]
struct RunArgs {
    /// Seed of the random start (uniform in the workspace, else in the unit square/cube,
    /// beyond 10 robots in the box of the paper's density, in units of the target's length
    /// scale 1/c) and of the design.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Start formation (array of rows, or an object with `formation`); default: random.
    /// A start closer than the safety radius is refused.
    #[arg(long, value_name = "START.json")]
    from: Option<PathBuf>,
    /// Write report.json, comparison.md, plots and trajectories into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

/// Options shared by the pipeline and the sweep.
#[derive(Args, Clone)]
struct PipelineArgs {
    /// Moments the flow matches [default: min(4, the target's moments_to_match)].
    #[arg(long, value_name = "S", value_parser = count)]
    moments: Option<usize>,
    /// Time horizon of both motions [default: 2000]. A flow whose start is outside the
    /// barrier's set first contracts into it, and its horizon counts from there.
    #[arg(long, value_name = "T", allow_negative_numbers = true, value_parser = positive)]
    horizon: Option<f64>,
    /// Random starts of the design [default: 16; for a connectivity objective 4, besides
    /// the start from the best lattice patch]. On a line, up to 31 more rounds of as many
    /// run while none succeeds.
    #[arg(long, value_parser = count)]
    starts: Option<usize>,
    /// Turn the safety filter on with this Euclidean radius [default: on when the target
    /// has a spacing, at 0.9 × spacing (0.9 × spacing/√d for ℓ1)].
    #[arg(long, value_name = "R", allow_negative_numbers = true, value_parser = positive)]
    safety_radius: Option<f64>,
    /// Turn the safety filter off.
    #[arg(long, conflicts_with = "safety_radius")]
    no_safety: bool,
    #[command(flatten)]
    filter: FilterArgs,
    #[command(flatten)]
    motion: MotionArgs,
}

/// The safety filter's speed limit and gain, for the pipeline and the flow.
#[derive(Args, Clone)]
struct FilterArgs {
    /// Per-robot speed limit of the safety filter [default: 1].
    #[arg(long, value_name = "V", allow_negative_numbers = true, value_parser = positive)]
    max_speed: Option<f64>,
    /// Barrier gain γ of the safety filter [default: 100].
    #[arg(long, value_name = "GAMMA", allow_negative_numbers = true, value_parser = positive)]
    safety_gain: Option<f64>,
}

impl FilterArgs {
    /// A filter of radius `radius` (keeping the robots in `workspace`, if any) with these
    /// flags applied; errors name `path`.
    fn filter(
        &self,
        path: &std::path::Path,
        radius: f64,
        dim: usize,
        workspace: Option<&spectral_design::Workspace>,
    ) -> Result<SafetyFilter> {
        let f = SafetyFilter::new(radius, dim).and_then(|f| f.within(workspace));
        self.apply(path, f.map_err(|e| bad(path, e))?)
    }

    /// `filter` with the speed limit and gain these flags set.
    fn apply(&self, path: &std::path::Path, mut f: SafetyFilter) -> Result<SafetyFilter> {
        if let Some(v) = self.max_speed {
            f = f.with_max_speed(v).map_err(|e| bad(path, e))?;
        }
        if let Some(g) = self.safety_gain {
            f = f.with_gain(g).map_err(|e| bad(path, e))?;
        }
        Ok(f)
    }

    /// Whether either flag was given.
    fn any(&self) -> bool {
        self.max_speed.is_some() || self.safety_gain.is_some()
    }
}

/// How motions are integrated and recorded.
#[derive(Args, Clone)]
struct MotionArgs {
    /// Integration method of the motions: auto (BDF, handing over to Dormand–Prince where
    /// the velocity field is not smooth, or to projected Euler in a filtered flow;
    /// projected Euler throughout for filtered flows of 30 robots or more), BDF, ESDIRK34
    /// or TR-BDF2 (implicit), the explicit Dormand–Prince 5(4), or projected Euler (one
    /// safety QP per step, the velocity held over the step).
    #[arg(long, value_enum, default_value_t = IntegratorArg::Auto)]
    integrator: IntegratorArg,
    /// Trajectory samples kept per motion, the start and the end among them (log-spaced
    /// early, uniform later; fewer where the integrator's steps are longer than their
    /// spacing); at most 1000000.
    #[arg(long, value_name = "N", default_value_t = spectral_design::control::motion::DEFAULT_SAMPLES, value_parser = count)]
    samples: usize,
    /// Step limit of the gradient flow: a flow that reaches it stops there and says so
    /// (the explicit Dormand–Prince can need a million steps on a stiff flow, about a
    /// minute for 10 robots). With --decentralized it bounds the control steps, and a
    /// horizon beyond the default limit is refused before the first step
    /// [default: 1000000].
    #[arg(long, value_name = "N", value_parser = count)]
    max_steps: Option<usize>,
}

impl MotionArgs {
    /// The step limit, given or default.
    fn max_steps(&self) -> usize {
        self.max_steps
            .unwrap_or(spectral_design::control::motion::DEFAULT_MAX_STEPS)
    }
}

#[derive(clap::ValueEnum, Clone, Copy)]
enum IntegratorArg {
    Auto,
    Bdf,
    Esdirk34,
    TrBdf2,
    Dopri5,
    ProjectedEuler,
}

impl IntegratorArg {
    fn method(self) -> Integrator {
        match self {
            IntegratorArg::Auto => Integrator::Auto,
            IntegratorArg::Bdf => Integrator::Bdf,
            IntegratorArg::Esdirk34 => Integrator::Esdirk34,
            IntegratorArg::TrBdf2 => Integrator::TrBdf2,
            IntegratorArg::Dopri5 => Integrator::Dopri5,
            IntegratorArg::ProjectedEuler => Integrator::ProjectedEuler,
        }
    }
}

#[derive(Args, Clone, Copy)]
struct Output {
    /// Print machine-readable JSON on stdout instead of a table.
    #[arg(long, global = true)]
    json: bool,
    /// Threads for parallel starts, seeds and large matrix decompositions (default: one
    /// per core). Results do not depend on it, to the last digit: only how many design
    /// starts run before an early stop does, and the design is chosen among the starts up
    /// to the one that ended the search.
    #[arg(long, global = true, value_name = "N", value_parser = count)]
    threads: Option<usize>,
}

#[derive(Args, Clone)]
struct FlowArgs {
    /// Start formation (array of rows, or an object with `formation`); default: random.
    #[arg(long, value_name = "START.json")]
    from: Option<PathBuf>,
    /// Seed of the random start: uniform in the workspace, else in the unit square/cube as
    /// in the paper (beyond 10 robots in the box that keeps its density, 10 robots per
    /// unit area), in units of the target's length scale 1/c.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of moments matched, 1..=n [default: the target's `moments_to_match`, else
    /// min(4, n)].
    #[arg(long, value_name = "S", value_parser = count)]
    moments: Option<usize>,
    /// Cost descended: the paper's moments, relative (weighted) moments, or eigenvalues.
    #[arg(long, value_enum, default_value_t = CostArg::Moments)]
    cost: CostArg,
    /// Time horizon of the flow [default: 2000]. A start outside the barrier's set is
    /// first contracted into it, and the horizon counts from there.
    #[arg(long, value_name = "T", allow_negative_numbers = true, value_parser = positive)]
    horizon: Option<f64>,
    /// Barrier constant ε of the moment costs [default: 1e-12].
    #[arg(long, allow_negative_numbers = true, value_parser = positive)]
    epsilon: Option<f64>,
    /// Write the trajectory, final formation and plots into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Pass the velocities through the safety filter with this Euclidean radius, which
    /// also keeps the robots in the target's workspace [default: off]. The random start
    /// is then drawn with no two robots closer (and inside the workspace).
    #[arg(long, value_name = "R", allow_negative_numbers = true, value_parser = positive)]
    safety_radius: Option<f64>,
    #[command(flatten)]
    filter: FilterArgs,
    #[command(flatten)]
    motion: MotionArgs,
    /// Run the decentralized controller: every robot computes its velocity from messages
    /// of its neighbours (within the range) and consensus on the moments.
    #[arg(long)]
    decentralized: bool,
    /// Communication range R: no link beyond it, weights cut off smoothly before it
    /// (overrides the target's `range`; both controllers use it).
    #[arg(long, value_name = "R", allow_negative_numbers = true)]
    range: Option<f64>,
    /// Consensus rounds per control step of the decentralized controller [default: 20].
    #[arg(long, value_name = "K", allow_negative_numbers = true)]
    consensus_rounds: Option<i64>,
    /// Control period of the decentralized controller [default: 0.01].
    #[arg(long, value_name = "T", allow_negative_numbers = true)]
    control_period: Option<f64>,
}

#[derive(clap::ValueEnum, Clone, Copy)]
enum CostArg {
    Moments,
    Weighted,
    Eigen,
}

#[derive(Args, Clone)]
struct OptimizeArgs {
    /// Number of random starts, run in parallel [default: 16; for a connectivity
    /// objective 4, besides the start from the best lattice patch]. On a line (d = 1), up
    /// to 31 more rounds of as many run while none succeeds.
    #[arg(long, value_parser = count)]
    starts: Option<usize>,
    /// Seed of the random starts.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Export up to K distinct solutions (no rigid motion or relabelling maps one onto
    /// another).
    #[arg(long, default_value_t = 1, value_parser = count)]
    keep: usize,
    /// Search cost: eigenvalues (default when the spectrum is known), moments, weighted.
    #[arg(long, value_enum)]
    cost: Option<SearchArg>,
    /// Write the formation(s), CSV and plots into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

#[derive(clap::ValueEnum, Clone, Copy)]
enum SearchArg {
    Eigen,
    Moments,
    Weighted,
}

#[derive(Subcommand)]
enum Command {
    /// Check whether a target spectrum can be realized by any formation.
    Check {
        /// Target file (schema: docs/targets.md).
        target: PathBuf,
    },
    /// Find feasible formations with the target spectrum (multi-start: L-BFGS on small
    /// eigenvalue targets, Levenberg–Marquardt on large ones and on moment targets; Clarabel
    /// projections for spacing and workspace), or for an objective target the formation
    /// with the largest algebraic connectivity (iterated SDP, Clarabel's PSD cone).
    Optimize {
        /// Target file.
        target: PathBuf,
        #[command(flatten)]
        args: OptimizeArgs,
    },
    /// Drive robots to the target spectrum with the paper's gradient controller.
    Flow {
        /// Target file.
        target: PathBuf,
        #[command(flatten)]
        args: FlowArgs,
    },
    /// Run the pipeline for many seeds in parallel: one CSV row per run and a summary.
    Sweep {
        /// Target file.
        target: PathBuf,
        /// Seeds to run, `A..B` with both ends included (or one seed).
        #[arg(long, value_name = "A..B")]
        seeds: String,
        /// A motion succeeds when its final max eigenvalue error is at most this.
        #[arg(long, default_value_t = 0.15)]
        tolerance: f64,
        /// Write sweep.csv and summary.json into this directory (default: CSV on stdout,
        /// the summary on stderr).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        #[command(flatten)]
        pipeline: PipelineArgs,
    },
}

/// An error caused by the user's input: reported in one line, exit code 2.
#[derive(Debug)]
struct BadInput(String);

/// A count flag: a whole number ≥ 1 (clap names the flag when it is not).
fn count(text: &str) -> std::result::Result<usize, String> {
    match text.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(v) => Ok(v),
        Err(e) => Err(e.to_string()),
    }
}

/// A length, time, speed or constant flag: a finite number > 0.
fn positive(text: &str) -> std::result::Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(_) => Err("must be a finite number > 0".into()),
        Err(e) => Err(e.to_string()),
    }
}

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn load(path: &std::path::Path) -> Result<Target> {
    match load_job(path)? {
        Job::Spectrum(t) => Ok(*t),
        Job::Objective(_) => Err(bad(
            path,
            "this target asks for an `objective`, not a spectrum: `spectral-design optimize` \
             designs it and the bare command drives the robots there",
        )),
    }
}

fn load_job(path: &std::path::Path) -> Result<Job> {
    Job::load(path).map_err(|e| BadInput(one_line(&e)).into())
}

/// The connectivity designer's settings from the command line.
fn connectivity_settings(
    path: &std::path::Path,
    starts: Option<usize>,
    seed: u64,
) -> Result<ConnectivitySettings> {
    let settings = ConnectivitySettings::default().with_seed(seed);
    match starts {
        Some(k) => settings.with_random_starts(k).map_err(|e| bad(path, e)),
        None => Ok(settings),
    }
}

fn run_check(path: &std::path::Path, out: Output) -> Result<()> {
    let target = match load_job(path)? {
        Job::Spectrum(t) => *t,
        Job::Objective(t) => {
            let report = pipeline::check_objective(&t);
            if out.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report::objective_check_table(&t, &report.checks));
            }
            return Ok(());
        }
    };
    let report: CheckReport = design::check(&target);
    if out.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report::check_table(&report));
    }
    Ok(())
}

/// Bad input about `path`: the error and its causes on one line.
fn bad(path: &std::path::Path, e: impl Into<Box<dyn std::error::Error>>) -> anyhow::Error {
    let e = e.into();
    BadInput(format!("{}: {}", path.display(), one_line(e.as_ref()))).into()
}

/// Fail before any work when the output directory cannot be written.
fn prepare_output(dir: Option<&std::path::Path>) -> Result<()> {
    if let Some(dir) = dir {
        export::prepare_dir(dir)
            .map_err(|e| BadInput(format!("cannot write output: {}", one_line(&e))))?;
    }
    Ok(())
}

/// Write a command's output files together, listing them on stderr. `inputs` are the
/// files the run read (target, start): an earlier run's file among them is not removed.
fn write_output(
    dir: &std::path::Path,
    files: &[(String, Vec<u8>)],
    inputs: &[Option<&std::path::Path>],
) -> Result<()> {
    let inputs: Vec<&std::path::Path> = inputs.iter().flatten().copied().collect();
    let written = export::write_all_keeping(dir, files, &inputs)
        .map_err(|e| BadInput(format!("cannot write output: {}", one_line(&e))))?;
    for p in written {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn run_flow(path: &std::path::Path, args: &FlowArgs, out: Output) -> Result<()> {
    let mut target = load(path)?;
    if let Some(r) = args.range {
        target.model = target
            .model
            .with_range(Some(r))
            .map_err(|e| BadInput(format!("--range: {e}")))?;
    }
    if !args.decentralized && (args.consensus_rounds.is_some() || args.control_period.is_some()) {
        return Err(BadInput(
            "--consensus-rounds and --control-period are for the decentralized controller \
             (--decentralized)"
                .into(),
        )
        .into());
    }
    let spectrum = TargetSpectrum::resolve(&target);
    if let Some(why) = &spectrum.failure {
        // The moment costs need only the moments; the eigenvalue cost refuses below.
        eprintln!(
            "note: {}: {why}; the target is unrealizable, and the flow descends its moment \
             cost anyway",
            path.display()
        );
    }
    let cost = match args.cost {
        CostArg::Moments => CostKind::Moments,
        CostArg::Weighted => CostKind::Weighted,
        CostArg::Eigen => CostKind::Eigen,
    };
    let mut settings = FlowSettings::default()
        .with_cost(cost)
        .with_integrator(args.motion.integrator.method())
        .with_samples(args.motion.samples)
        .and_then(|s| s.with_max_steps(args.motion.max_steps()))
        .map_err(|e| bad(path, e))?;
    if let Some(h) = args.horizon {
        settings = settings.with_horizon(h).map_err(|e| bad(path, e))?;
    }
    if let Some(e) = args.epsilon {
        settings = settings.with_epsilon(e).map_err(|e| bad(path, e))?;
    }
    if let Some(s) = args.moments {
        settings = settings.with_moments(s).map_err(|e| bad(path, e))?;
    }
    let settings_horizon = settings.horizon();
    let mut controller = Controller::new(&target, &spectrum, settings).map_err(|e| bad(path, e))?;
    let workspace = target.constraints.workspace.as_ref();
    match args.safety_radius {
        Some(_) if args.decentralized => {
            return Err(BadInput(
                "--safety-radius is for the centralized flow: the decentralized controller \
                 has no safety filter"
                    .into(),
            )
            .into());
        }
        Some(r) => {
            let filter = args.filter.filter(path, r, target.model.dim, workspace)?;
            controller = controller.with_safety(filter).map_err(|e| bad(path, e))?;
        }
        None if args.filter.any() => {
            return Err(BadInput(
                "--max-speed and --safety-gain need the safety filter (--safety-radius R)".into(),
            )
            .into());
        }
        None => {}
    }
    let start = match &args.from {
        Some(p) => {
            let f = load_formation(p).map_err(|e| BadInput(one_line(&e)))?;
            controller.check_start(&f).map_err(|e| bad(p, e))?;
            f
        }
        None => random_safe_start(
            &target.model,
            target.n,
            args.seed,
            args.safety_radius,
            workspace,
        )
        .map_err(|e| bad(path, e))?,
    };
    if args.decentralized {
        return run_decentralized(
            path,
            &target,
            &controller,
            settings_horizon,
            &start,
            args,
            out,
        );
    }
    prepare_output(args.out.as_deref())?;
    let bar = FlowProgress::new(settings_horizon, out.json);
    let flow = controller
        .flow_with_progress(&start, &|t| bar.at(t))
        .map_err(|e| match (&e, &args.from) {
            // An unsafe start is the start file's fault.
            (FlowError::UnsafeStart(_), Some(p)) => bad(p, e),
            _ => bad(path, e),
        })?;
    bar.finish();
    if let Some(dir) = &args.out {
        write_output(
            dir,
            &export::flow_files(&target, &flow, ""),
            &[Some(path), args.from.as_deref()],
        )?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&flow.report)?);
    } else {
        print!("{}", report::flow_table(&target, &flow.report, true));
    }
    horizon_note(target.model.c, settings_horizon, &flow.report.motion);
    Ok(())
}

/// `flow --decentralized`: the robot-by-robot controller from the same start.
fn run_decentralized(
    path: &std::path::Path,
    target: &Target,
    controller: &Controller,
    horizon: f64,
    start: &spectral_design::Formation,
    args: &FlowArgs,
    out: Output,
) -> Result<()> {
    use spectral_design::control::decentralized::{DecentralizedController, DecentralizedSettings};
    let mut settings = DecentralizedSettings::default();
    if let Some(k) = args.consensus_rounds {
        let k = usize::try_from(k)
            .map_err(|_| BadInput(format!("--consensus-rounds must be at least 1, got {k}")))?;
        settings = settings
            .with_consensus_rounds(k)
            .map_err(|e| BadInput(format!("--consensus-rounds: {e}")))?;
    }
    if let Some(t) = args.control_period {
        settings = settings
            .with_control_period(t)
            .map_err(|e| BadInput(format!("--control-period: {e}")))?;
    }
    // A million control steps of message passing take minutes, so a horizon the default
    // step limit cannot reach is refused up front. A limit the user set is a bounded run
    // they asked for, and it stops at its limit as the centralized flow does.
    let period = settings.control_period();
    let steps = horizon / period;
    let limit = args.motion.max_steps();
    if args.motion.max_steps.is_none() && steps > limit as f64 * (1.0 + 1e-9) {
        return Err(bad(
            path,
            format!(
                "the horizon {} at the control period {} takes {} control steps, more than \
                 the step limit {limit}: raise --control-period or --max-steps, or shorten \
                 --horizon",
                plain(horizon),
                plain(period),
                plain(steps.ceil())
            ),
        ));
    }
    let robots = DecentralizedController::new(controller, settings).map_err(|e| bad(path, e))?;
    prepare_output(args.out.as_deref())?;
    let run = robots.flow(start).map_err(|e| bad(path, e))?;
    if let Some(dir) = &args.out {
        let flow = spectral_design::control::flow::Flow {
            report: run.report.flow.clone(),
            times: run.times.clone(),
            states: run.states.clone(),
        };
        write_output(
            dir,
            &export::flow_files(target, &flow, ""),
            &[Some(path), args.from.as_deref()],
        )?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&run.report)?);
    } else {
        print!("{}", report::flow_table(target, &run.report.flow, false));
        print!("{}", report::decentralized_table(&run.report.decentralized));
    }
    Ok(())
}

/// `optimize` on an objective target: the connectivity designer.
fn run_objective_optimize(
    path: &std::path::Path,
    t: &ObjectiveTarget,
    args: &OptimizeArgs,
    out: Output,
) -> Result<()> {
    if args.keep != 1 || args.cost.is_some() {
        return Err(bad(
            path,
            "--keep and --cost are for spectrum targets; an objective target takes --starts \
             and --seed",
        ));
    }
    let settings = connectivity_settings(path, args.starts, args.seed)?;
    prepare_output(args.out.as_deref())?;
    let report = match maximize_connectivity(&t.model, t.n, &t.constraints, &settings) {
        Ok(r) => r,
        // Robots that cannot all fit: a target that cannot be met, not bad input.
        Err(e @ ConnectivityError::Infeasible { .. }) => {
            let checks = pipeline::check_objective(t).checks;
            if out.json {
                let value = serde_json::json!({
                    "verdict": "infeasible",
                    "infeasible_because": [e.to_string()],
                    "checks": checks,
                });
                println!("{}", serde_json::to_string_pretty(&value)?);
            } else {
                print!("{}", report::objective_check_table(t, &checks));
                println!("optimize: nothing to search: {e}");
            }
            return Ok(());
        }
        Err(e) => return Err(bad(path, e)),
    };
    if let Some(dir) = &args.out {
        write_output(
            dir,
            &export::objective_design_files(t, &report),
            &[Some(path)],
        )?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report::connectivity_table(t, &report));
    }
    Ok(())
}

fn run_optimize(path: &std::path::Path, args: &OptimizeArgs, out: Output) -> Result<()> {
    let target = match load_job(path)? {
        Job::Spectrum(t) => *t,
        Job::Objective(t) => return run_objective_optimize(path, &t, args, out),
    };
    let spectrum = TargetSpectrum::resolve(&target);
    let mut settings = DesignSettings::default()
        .with_starts(args.starts.unwrap_or(DEFAULT_STARTS))
        .and_then(|s| s.with_keep(args.keep))
        .map_err(|e| bad(path, e))?
        .with_seed(args.seed);
    if let Some(c) = args.cost {
        settings = settings.with_cost(match c {
            SearchArg::Eigen => SearchCost::Eigen,
            SearchArg::Moments => SearchCost::Moments,
            SearchArg::Weighted => SearchCost::Weighted,
        });
    }
    let check = design::check_spectrum(&target, &spectrum);
    let designer = match Designer::new(&target, &spectrum, settings) {
        Ok(d) => d,
        // Robots that cannot all fit: a target that cannot be met, not bad input.
        Err(e @ DesignError::Infeasible { .. }) => {
            if out.json {
                let value = serde_json::json!({
                    "verdict": check.verdict,
                    "unrealizable_because": [e.to_string()],
                    "check": check,
                });
                println!("{}", serde_json::to_string_pretty(&value)?);
            } else {
                print!("{}", report::check_table(&check));
                println!("optimize: nothing to search: {e}");
            }
            return Ok(());
        }
        Err(e) => return Err(bad(path, e)),
    };
    prepare_output(args.out.as_deref())?;
    let line = DesignProgressLine::new(out.json);
    let report = designer.run_with_progress(&check, &|p| line.at(p));
    line.finish();
    if let Some(dir) = &args.out {
        write_output(dir, &export::design_files(&target, &report), &[Some(path)])?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report::design_table(&target, &report));
    }
    Ok(())
}

/// The pipeline settings the user asked for.
fn pipeline_settings(
    path: &std::path::Path,
    target: &Target,
    args: &PipelineArgs,
) -> Result<PipelineSettings> {
    let mut settings = pipeline_settings_for(path, &target.model, &target.constraints, args)?;
    if let Some(s) = args.moments {
        settings = settings.with_moments(s).map_err(|e| bad(path, e))?;
    }
    Ok(settings)
}

/// The pipeline settings for any target's model and constraints: starts, samples,
/// integrator, horizon and the safety filter.
fn pipeline_settings_for(
    path: &std::path::Path,
    model: &spectral_design::NetworkModel,
    constraints: &spectral_design::Constraints,
    args: &PipelineArgs,
) -> Result<PipelineSettings> {
    let mut settings = PipelineSettings::for_constraints(model, constraints)
        .with_starts(args.starts.unwrap_or(DEFAULT_STARTS))
        .and_then(|s| s.with_samples(args.motion.samples))
        .and_then(|s| s.with_max_steps(args.motion.max_steps()))
        .map_err(|e| bad(path, e))?
        .with_integrator(args.motion.integrator.method());
    if let Some(h) = args.horizon {
        settings = settings.with_horizon(h).map_err(|e| bad(path, e))?;
    }
    let wants_filter =
        args.safety_radius.is_some() || (!args.no_safety && settings.safety().is_some());
    let filter = if wants_filter {
        Some(match args.safety_radius {
            // The filter keeps the robots in the target's workspace too.
            Some(r) => args
                .filter
                .filter(path, r, model.dim, constraints.workspace.as_ref())?,
            None => {
                let on = settings.safety().expect("on by the target").clone();
                args.filter.apply(path, on)?
            }
        })
    } else {
        if args.filter.any() {
            return Err(bad(
                path,
                "--max-speed and --safety-gain need the safety filter (--safety-radius R, or a \
                 target with a spacing)",
            ));
        }
        None
    };
    Ok(settings.with_safety(filter))
}

fn run_pipeline(
    path: &std::path::Path,
    run: &RunArgs,
    args: &PipelineArgs,
    out: Output,
) -> Result<()> {
    let target = match load_job(path)? {
        Job::Spectrum(t) => *t,
        Job::Objective(t) => return run_objective_pipeline(path, &t, run, args, out),
    };
    let settings = pipeline_settings(path, &target, args)?.with_seed(run.seed);
    let start = match &run.from {
        Some(p) => Some(load_formation(p).map_err(|e| BadInput(one_line(&e)))?),
        None => None,
    };
    prepare_output(run.out.as_deref())?;
    let line = DesignProgressLine::new(out.json);
    let bar = FlowProgress::new(settings.horizon(), out.json);
    let result =
        pipeline::run_observed(&target, start.as_ref(), &settings, &|p| line.at(p), &|t| {
            line.finish();
            bar.at(t)
        });
    line.finish();
    bar.finish();
    let result = result.map_err(|e| {
        // A start the controller refuses is the start file's fault.
        let file = match (&e, &run.from) {
            (PipelineError::Flow(FlowError::StartShape { .. }), Some(p))
            | (PipelineError::Flow(FlowError::FarStart { .. }), Some(p))
            | (PipelineError::Flow(FlowError::Coincident(..)), Some(p))
            | (PipelineError::Flow(FlowError::UnsafeStart(_)), Some(p)) => p.as_path(),
            _ => path,
        };
        bad(file, e)
    })?;
    if let Some(dir) = &run.out {
        write_output(
            dir,
            &export::pipeline_files(&result),
            &[Some(path), run.from.as_deref()],
        )?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&result.report)?);
    } else {
        print!("{}", report::pipeline_table(&result.report));
    }
    if let Some(flow) = &result.report.flow {
        horizon_note(target.model.c, settings.horizon(), &flow.motion);
    }
    // Every stage is reported above; a stage that failed on its own (not because the
    // target cannot be met) is an internal failure, exit code 1.
    if let Some(stage) = result.report.failure() {
        return Err(anyhow::anyhow!(
            "{}: the {} stage failed: {}",
            path.display(),
            stage.stage,
            stage.reason.as_deref().unwrap_or("")
        ));
    }
    Ok(())
}

/// The bare command on an objective target: design, then drive the robots there.
fn run_objective_pipeline(
    path: &std::path::Path,
    t: &ObjectiveTarget,
    run: &RunArgs,
    args: &PipelineArgs,
    out: Output,
) -> Result<()> {
    if args.moments.is_some() {
        return Err(bad(
            path,
            "--moments is for spectrum targets: an objective target has no moments to match",
        ));
    }
    let settings = pipeline_settings_for(path, &t.model, &t.constraints, args)?.with_seed(run.seed);
    let design = connectivity_settings(path, args.starts, run.seed)?;
    let start = match &run.from {
        Some(p) => Some(load_formation(p).map_err(|e| BadInput(one_line(&e)))?),
        None => None,
    };
    prepare_output(run.out.as_deref())?;
    let result = pipeline::run_objective(t, start.as_ref(), &settings, &design).map_err(|e| {
        let file = match (&e, &run.from) {
            (PipelineError::Flow(_), Some(p)) => p.as_path(),
            _ => path,
        };
        bad(file, e)
    })?;
    if let Some(dir) = &run.out {
        write_output(
            dir,
            &export::objective_pipeline_files(t, &result),
            &[Some(path), run.from.as_deref()],
        )?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&result.report)?);
    } else {
        print!("{}", report::objective_pipeline_table(t, &result.report));
    }
    Ok(())
}

/// A number as a user would type it, to 12 significant digits (`50/c²` at `c = 0.001` is
/// 49999999.99999999 in doubles): plain where it reads plainly, scientific otherwise (a
/// period of 1e-300 is not 300 zeros).
fn plain(v: f64) -> String {
    let v: f64 = format!("{v:.11e}").parse().unwrap_or(v);
    if (1e-4..1e9).contains(&v.abs()) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// A flow that ran out of time below `c = 1` has probably run out of its own time scale:
/// the weights depend on `c·x`, so in `y = c·x` the flow is `ẏ = −c²∇_y` and a horizon
/// `T` is the `c = 1` flow's `c²T` (docs/controller.md, "Ending"). The note says so on
/// stderr and gives the horizon of the same motion.
fn horizon_note(c: f64, horizon: f64, motion: &spectral_design::control::MotionReport) {
    if motion.ended_by == spectral_design::control::Ending::Horizon && c * c < 0.5 {
        eprintln!(
            "note: the flow reached its horizon unconverged; its time runs as 1/c², so at \
             c = {} the horizon {} is the c = 1 flow's {}: --horizon {} gives the c = 1 \
             flow's {}",
            plain(c),
            plain(horizon),
            plain(horizon * c * c),
            plain(horizon / (c * c)),
            plain(horizon)
        );
    }
}

/// A progress bar for a flow on stderr: simulated time against the horizon. It appears
/// only once the flow has run for a second, and never under `--json` or when stderr is
/// not a terminal, so quick runs and pipes stay clean.
struct FlowProgress {
    bar: indicatif::ProgressBar,
    horizon: f64,
    clock: std::time::Instant,
    allowed: bool,
    shown: std::cell::Cell<bool>,
}

impl FlowProgress {
    fn new(horizon: f64, json: bool) -> FlowProgress {
        use std::io::IsTerminal;
        let bar = indicatif::ProgressBar::with_draw_target(
            Some(1000),
            indicatif::ProgressDrawTarget::hidden(),
        )
        .with_style(
            indicatif::ProgressStyle::with_template(
                "flow {bar:40} t = {msg} of {prefix}, {elapsed} elapsed",
            )
            .expect("a valid template"),
        )
        .with_prefix(format!("{horizon}"));
        FlowProgress {
            bar,
            horizon,
            clock: std::time::Instant::now(),
            allowed: !json && std::io::stderr().is_terminal(),
            shown: std::cell::Cell::new(false),
        }
    }

    /// The flow reached controller time `t` (the start of the flow may be after 0).
    fn at(&self, t: f64) {
        if !self.allowed {
            return;
        }
        if !self.shown.get() && self.clock.elapsed().as_secs_f64() > 1.0 {
            self.bar
                .set_draw_target(indicatif::ProgressDrawTarget::stderr());
            self.shown.set(true);
        }
        if self.shown.get() {
            self.bar
                .set_position((1000.0 * (t / self.horizon).clamp(0.0, 1.0)) as u64);
            self.bar.set_message(format!("{t:.3}"));
        }
    }

    fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// A progress line for a design on stderr: starts finished, successes and the best error
/// so far. Like [`FlowProgress`] it appears only once the design has run for a second,
/// and never under `--json` or when stderr is not a terminal. Called from the threads
/// that run the starts, hence atomics rather than cells.
struct DesignProgressLine {
    bar: indicatif::ProgressBar,
    clock: std::time::Instant,
    allowed: bool,
    shown: std::sync::atomic::AtomicBool,
    done: std::sync::atomic::AtomicBool,
}

impl DesignProgressLine {
    fn new(json: bool) -> DesignProgressLine {
        use std::io::IsTerminal;
        let bar =
            indicatif::ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::hidden())
                .with_style(
                    indicatif::ProgressStyle::with_template(
                        "design {spinner} {msg}, {elapsed} elapsed",
                    )
                    .expect("a valid template"),
                );
        DesignProgressLine {
            bar,
            clock: std::time::Instant::now(),
            allowed: !json && std::io::stderr().is_terminal(),
            shown: std::sync::atomic::AtomicBool::new(false),
            done: std::sync::atomic::AtomicBool::new(false),
        }
    }

    fn at(&self, p: spectral_design::design::DesignProgress) {
        use std::sync::atomic::Ordering::Relaxed;
        if !self.allowed || self.done.load(Relaxed) {
            return;
        }
        // The message first: the line's first draw must already carry it.
        self.bar.set_message(format!(
            "{} starts, {} succeeded, best error {:.1e}",
            p.starts, p.successes, p.best_error
        ));
        if !self.shown.load(Relaxed) && self.clock.elapsed().as_secs_f64() > 1.0 {
            self.bar
                .set_draw_target(indicatif::ProgressDrawTarget::stderr());
            // The spinner and the clock move between finished starts too.
            self.bar
                .enable_steady_tick(std::time::Duration::from_millis(250));
            self.shown.store(true, Relaxed);
        }
    }

    /// Clear the line (once the design is over: the flow's bar follows in the pipeline).
    fn finish(&self) {
        if !self.done.swap(true, std::sync::atomic::Ordering::Relaxed) {
            self.bar.finish_and_clear();
        }
    }
}

/// `A..B` (both ends included) or a single seed.
fn parse_seeds(text: &str) -> Result<std::ops::RangeInclusive<u64>, String> {
    let parse = |s: &str| {
        s.trim()
            .parse::<u64>()
            .map_err(|_| format!("--seeds: `{s}` is not a seed (a whole number ≥ 0)"))
    };
    let (a, b) = match text.split_once("..") {
        Some((a, b)) => (parse(a)?, parse(b.trim_start_matches('='))?),
        None => {
            let a = parse(text)?;
            (a, a)
        }
    };
    if a > b {
        return Err(format!("--seeds {text}: the range is empty ({a} > {b})"));
    }
    const MOST: u64 = 1_000_000;
    if b - a >= MOST {
        return Err(format!(
            "--seeds {text}: {} runs requested, at most {MOST} per sweep",
            (b - a).saturating_add(1)
        ));
    }
    Ok(a..=b)
}

fn run_sweep(
    path: &std::path::Path,
    seeds: &str,
    tolerance: f64,
    out_dir: Option<&std::path::Path>,
    args: &PipelineArgs,
    out: Output,
) -> Result<()> {
    let target = load(path)?;
    let seeds = parse_seeds(seeds).map_err(|e| bad(path, e))?;
    if !(tolerance.is_finite() && tolerance >= 0.0) {
        return Err(bad(
            path,
            format!("--tolerance must be ≥ 0, got {tolerance}"),
        ));
    }
    let settings = pipeline_settings(path, &target, args)?;
    // Fail on bad settings once, before the sweep.
    let spectrum = TargetSpectrum::resolve(&target);
    match Designer::new(&target, &spectrum, DesignSettings::default()) {
        Ok(_) | Err(DesignError::Infeasible { .. }) => {}
        Err(e) => return Err(bad(path, e)),
    }
    pipeline::check_settings(&target, &settings).map_err(|e| bad(path, e))?;
    prepare_output(out_dir)?;
    let bar = indicatif::ProgressBar::new(seeds.clone().count() as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} runs, {elapsed} elapsed, ETA {eta}",
        )
        .expect("a valid template"),
    );
    let (rows, summary) = pipeline::sweep(&target, seeds, &settings, tolerance, &|| bar.inc(1));
    bar.finish_and_clear();
    let csv = pipeline::sweep_csv(&rows)?;
    if let Some(dir) = out_dir {
        let summary_json = serde_json::to_value(&summary)?;
        write_output(
            dir,
            &[
                ("sweep.csv".into(), csv.clone().into_bytes()),
                (
                    "summary.json".into(),
                    export::to_json_pretty(&summary_json).into_bytes(),
                ),
                (
                    "errors.svg".into(),
                    export::sweep_errors_svg(&rows, tolerance).into_bytes(),
                ),
            ],
            &[Some(path)],
        )?;
    }
    if out.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"runs": rows, "summary": summary}))?
        );
    } else if out_dir.is_none() {
        // The CSV is the data and stdout stays parseable; the summary is for the reader.
        print!("{csv}");
        eprint!("{}", report::sweep_table(&summary, target.model.metric));
    } else {
        print!("{}", report::sweep_table(&summary, target.model.metric));
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return usage_error(e),
    };
    if let Some(threads) = cli.output.threads {
        // The one pool every parallel part uses: rayon's starts and seeds, and faer's
        // decompositions through `Parallelism::Auto`.
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
        {
            eprintln!("error: cannot start {threads} threads: {e}");
            return ExitCode::FAILURE;
        }
    }
    let result = match (&cli.command, &cli.target) {
        (Some(Command::Check { target }), _) => run_check(target, cli.output),
        (Some(Command::Flow { target, args }), _) => run_flow(target, args, cli.output),
        (Some(Command::Optimize { target, args }), _) => run_optimize(target, args, cli.output),
        (
            Some(Command::Sweep {
                target,
                seeds,
                tolerance,
                out,
                pipeline,
            }),
            _,
        ) => run_sweep(
            target,
            seeds,
            *tolerance,
            out.as_deref(),
            pipeline,
            cli.output,
        ),
        (None, Some(target)) => run_pipeline(target, &cli.run, &cli.pipeline, cli.output),
        (None, None) => unreachable!("clap requires a target or a subcommand"),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let bad = e.downcast_ref::<BadInput>().is_some();
            eprintln!("error: {}", one_line(e.as_ref()));
            if bad {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// Help and version go to stdout with exit 0; a command line clap cannot parse is bad
/// input: one line on stderr, exit 2.
fn usage_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) {
        let _ = e.print();
        return ExitCode::SUCCESS;
    }
    if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
        let _ = e.print();
        return ExitCode::from(2);
    }
    // clap's first paragraph, on one line: what is wrong, with the argument it names.
    let text = e.render().to_string();
    let first: Vec<&str> = text
        .lines()
        .take_while(|l| !l.trim().is_empty())
        .map(str::trim)
        .collect();
    let first = first.join(" ");
    let first = if first.starts_with("error:") {
        first
    } else {
        format!("error: invalid command line: {first}")
    };
    eprintln!("{first} (see spectral-design --help)");
    ExitCode::from(2)
}
