//! `anpid-plant`: the plant simulator process, the clock of the loop.

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

use anpid::cli::{ProcessArgs, report_error};
use anpid::process::{self, plant};

#[derive(Debug, Parser)]
#[command(
    name = "anpid-plant",
    version,
    about = "The plant process of the anpid loop: ticks, integrates the arm, publishes its state"
)]
struct Args {
    #[command(flatten)]
    process: ProcessArgs,
    /// Start without waiting for a logger.
    #[arg(long)]
    no_logger: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(code) => code,
        Err(error) => report_error("anpid-plant", &error),
    }
}

fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let run = plant::run(&config, &names, !args.no_logger);
    let s = &run.summary;
    for warning in &s.process.rt_warnings {
        eprintln!("anpid-plant: RT warning: {warning}");
    }
    if let Some(dir) = &args.process.out {
        process::write_summary(dir, "plant", s)
            .with_context(|| format!("cannot write the plant summary to {}", dir.display()))?;
    }
    println!(
        "anpid-plant: {}/{} cycles, {} deadline misses, {} late torques, {:.1} Hz achieved, final q = ({:.6}, {:.6})",
        s.cycles_completed,
        s.cycles_planned,
        s.deadline_misses,
        s.late_torques,
        s.achieved_rate_hz,
        s.final_q[0],
        s.final_q[1]
    );
    match run.error {
        Some(error) => Err(error.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}
