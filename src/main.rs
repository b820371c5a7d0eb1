//! The `spectral-design` command line: a thin layer over the library. Data goes to stdout
//! (tables, or JSON with `--json`); diagnostics go to stderr. Bad input exits with code 2
//! and a one-line error naming the file.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use spectral_design::Target;
use spectral_design::control::{Controller, CostKind, FlowSettings, random_start};
use spectral_design::design::{self, CheckReport, TargetSpectrum};
use spectral_design::export;
use spectral_design::optimize::{DesignSettings, Designer, SearchCost};
use spectral_design::target::load_formation;

mod report;

#[derive(Parser)]
#[command(
    name = "spectral-design",
    version,
    about = "Design mobile-robot formations with a chosen adjacency spectrum",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Target file for the whole pipeline (for now: the realizability check).
    #[arg(required = true)]
    target: Option<PathBuf>,
    #[command(flatten)]
    output: Output,
}

#[derive(Args, Clone, Copy)]
struct Output {
    /// Print machine-readable JSON on stdout instead of a table.
    #[arg(long, global = true)]
    json: bool,
}

#[derive(Args, Clone)]
struct FlowArgs {
    /// Start formation (array of rows, or an object with `formation`); default: random.
    #[arg(long, value_name = "START.json")]
    from: Option<PathBuf>,
    /// Seed of the random start, uniform in the unit square/cube as in the paper.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of moments matched, 1..=n (default: the target's `moments_to_match`).
    #[arg(long, value_name = "S")]
    moments: Option<usize>,
    /// Cost descended: the paper's moments, relative (weighted) moments, or eigenvalues.
    #[arg(long, value_enum, default_value_t = CostArg::Moments)]
    cost: CostArg,
    /// Time horizon of the flow [default: 2000].
    #[arg(long, value_name = "T", allow_negative_numbers = true)]
    horizon: Option<f64>,
    /// Barrier constant ε of the moment costs [default: 1e-12].
    #[arg(long, allow_negative_numbers = true)]
    epsilon: Option<f64>,
    /// Write the trajectory, final formation and plots into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

#[derive(clap::ValueEnum, Clone, Copy)]
enum CostArg {
    Moments,
    Weighted,
    Eigen,
}

#[derive(Args, Clone)]
struct OptimizeArgs {
    /// Number of random starts (run in parallel).
    #[arg(long, default_value_t = 16)]
    starts: usize,
    /// Seed of the random starts.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Export up to K distinct solutions (no rigid motion or relabelling maps one onto
    /// another).
    #[arg(long, default_value_t = 1)]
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
    /// Find feasible formations with the target spectrum (multi-start L-BFGS, Clarabel
    /// projections for spacing and workspace).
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
}

/// An error caused by the user's input: reported in one line, exit code 2.
#[derive(Debug)]
struct BadInput(String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn load(path: &std::path::Path) -> Result<Target> {
    Target::load(path).map_err(|e| BadInput(e.to_string()).into())
}

fn run_check(path: &std::path::Path, out: Output) -> Result<()> {
    let target = load(path)?;
    let report: CheckReport = design::check(&target);
    if out.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report::check_table(&report));
    }
    Ok(())
}

fn bad(path: &std::path::Path, e: impl std::fmt::Display) -> anyhow::Error {
    BadInput(format!("{}: {e}", path.display())).into()
}

/// Fail before any work when the output directory cannot be written.
fn prepare_output(dir: Option<&std::path::Path>) -> Result<()> {
    if let Some(dir) = dir {
        export::prepare_dir(dir).map_err(|e| BadInput(format!("cannot write output: {e}")))?;
    }
    Ok(())
}

/// Write a command's output files together, listing them on stderr.
fn write_output(dir: &std::path::Path, files: &[(String, Vec<u8>)]) -> Result<()> {
    let written =
        export::write_all(dir, files).map_err(|e| BadInput(format!("cannot write output: {e}")))?;
    for p in written {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn run_flow(path: &std::path::Path, args: &FlowArgs, out: Output) -> Result<()> {
    let target = load(path)?;
    let spectrum = TargetSpectrum::of(&target);
    if let Some(why) = &spectrum.failure {
        return Err(bad(path, why));
    }
    let cost = match args.cost {
        CostArg::Moments => CostKind::Moments,
        CostArg::Weighted => CostKind::Weighted,
        CostArg::Eigen => CostKind::Eigen,
    };
    let mut settings = FlowSettings::default().with_cost(cost);
    if let Some(h) = args.horizon {
        settings = settings.with_horizon(h).map_err(|e| bad(path, e))?;
    }
    if let Some(e) = args.epsilon {
        settings = settings.with_epsilon(e).map_err(|e| bad(path, e))?;
    }
    if let Some(s) = args.moments {
        settings = settings.with_moments(s).map_err(|e| bad(path, e))?;
    }
    let controller = Controller::new(&target, &spectrum, settings).map_err(|e| bad(path, e))?;
    let start = match &args.from {
        Some(p) => {
            let f = load_formation(p).map_err(|e| BadInput(e.to_string()))?;
            controller.check_start(&f).map_err(|e| bad(p, e))?;
            f
        }
        None => random_start(target.n, target.model.dim, args.seed),
    };
    prepare_output(args.out.as_deref())?;
    let flow = controller.flow(&start).map_err(|e| bad(path, e))?;
    if let Some(dir) = &args.out {
        write_output(dir, &export::flow_files(&target, &flow, ""))?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&flow.report)?);
    } else {
        print!("{}", report::flow_table(&target, &flow.report));
    }
    Ok(())
}

fn run_optimize(path: &std::path::Path, args: &OptimizeArgs, out: Output) -> Result<()> {
    let target = load(path)?;
    let spectrum = TargetSpectrum::of(&target);
    let mut settings = DesignSettings::default()
        .with_starts(args.starts)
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
    if let Some(why) = &spectrum.failure {
        return Err(bad(path, why));
    }
    let check = design::check_spectrum(&target, &spectrum);
    let designer = Designer::new(&target, &spectrum, settings).map_err(|e| bad(path, e))?;
    prepare_output(args.out.as_deref())?;
    let report = designer.run(&check);
    if let Some(dir) = &args.out {
        write_output(dir, &export::design_files(&target, &report))?;
    }
    if out.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report::design_table(&target, &report));
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match (&cli.command, &cli.target) {
        (Some(Command::Check { target }), _) => run_check(target, cli.output),
        (Some(Command::Flow { target, args }), _) => run_flow(target, args, cli.output),
        (Some(Command::Optimize { target, args }), _) => run_optimize(target, args, cli.output),
        (None, Some(target)) => run_check(target, cli.output),
        (None, None) => unreachable!("clap requires a target or a subcommand"),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let bad = e.downcast_ref::<BadInput>().is_some();
            eprintln!("error: {}", one_line(&e));
            if bad {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// The error and its causes on one line.
fn one_line(e: &anyhow::Error) -> String {
    e.chain()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(": ")
        .replace('\n', " ")
}
