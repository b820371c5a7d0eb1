//! The `spectral-design` command line: a thin layer over the library. Data goes to stdout
//! (tables, or JSON with `--json`); diagnostics go to stderr. Bad input exits with code 2
//! and a one-line error naming the file.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use spectral_design::Target;
use spectral_design::design::{self, CheckReport};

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

#[derive(Subcommand)]
enum Command {
    /// Check whether a target spectrum can be realized by any formation.
    Check {
        /// Target file (schema: docs/targets.md).
        target: PathBuf,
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match (&cli.command, &cli.target) {
        (Some(Command::Check { target }), _) => run_check(target, cli.output),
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
