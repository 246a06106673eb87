//! `anpid-controller`: the controller process (cPID, aPID or anPID).

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

use anpid::cli::{ProcessArgs, report_error};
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
    let args = Args::parse();
    match run(&args) {
        Ok(code) => code,
        Err(error) => report_error("anpid-controller", &error),
    }
}

fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let run = controller::run(&config, &names);
    let s = &run.summary;
    for warning in &s.process.rt_warnings {
        eprintln!("anpid-controller: RT warning: {warning}");
    }
    if let Some(dir) = &args.process.out {
        process::write_summary(dir, "controller", s)
            .with_context(|| format!("cannot write the controller summary to {}", dir.display()))?;
    }
    println!(
        "anpid-controller: {} ({}) processed {} states, {} skipped",
        config.run.controller, s.process.sched, s.cycles_processed, s.states_skipped
    );
    match run.error {
        Some(error) => Err(error.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}
