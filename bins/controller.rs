//! `anpid-controller`: the controller process (cPID, aPID or anPID).

use std::process::ExitCode;

use clap::Parser;

// The options, error line and exit codes of every binary (not all used here).
#[allow(dead_code)]
mod cli;
// Each binary runs one of the three process bodies.
#[allow(dead_code)]
#[path = "process_entry.rs"]
mod entry;

use cli::ProcessArgs;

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
    cli::default_sigpipe();
    cli::exit_code("anpid-controller", entry::controller(&Cli::parse().args))
}
