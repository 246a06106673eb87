//! `anpid-controller`: the controller process (cPID, aPID or anPID).

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::{ProcessArgs, exit_code};
use anpid::process::{self, controller};

#[derive(Debug, Parser)]
#[command(
    name = "anpid-controller",
    version,
    about = "The controller process of the anpid loop: state in, torque out"
)]
struct Args {
    #[command(flatten)]
    process: ProcessArgs,
}

fn main() -> ExitCode {
    anpid::cli::default_sigpipe();
    exit_code("anpid-controller", run(&Args::parse()))
}

fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let run = controller::run(&config, &names);
    let s = &run.summary;
    args.process.publish_summary("controller", &s.process, s)?;
    println!(
        "anpid-controller: {} ({}) processed {} states, {} skipped",
        config.run.controller, s.process.sched, s.cycles_processed, s.states_skipped
    );
    match run.error {
        Some(error) => Err(error.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}
