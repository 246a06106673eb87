//! `anpid-plant`: the plant simulator process, the clock of the loop.

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::{ProcessArgs, exit_code};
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
    anpid::cli::default_sigpipe();
    exit_code("anpid-plant", run(&Args::parse()))
}

fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let run = plant::run(&config, &names, !args.no_logger);
    let s = &run.summary;
    args.process.publish_summary("plant", &s.process, s)?;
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
