//! `anpid-controller`: the controller process (cPID, aPID or anPID).

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::ProcessArgs;
// Each binary runs one of the three process bodies.
#[allow(dead_code)]
#[path = "process_entry.rs"]
mod entry;

#[derive(Debug, Parser)]
#[command(
    name = "anpid-controller",
    version,
    about = "The controller process of the anpid loop: state in, torque out"
)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    anpid::cli::default_sigpipe();
    anpid::cli::exit_code("anpid-controller", entry::controller(&Cli::parse().args))
}
