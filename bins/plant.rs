//! `anpid-plant`: the plant simulator process, the clock of the loop.

use std::process::ExitCode;

use clap::Parser;

// The options, error line and exit codes of every binary (not all used here).
#[allow(dead_code)]
mod cli;
// Each binary runs one of the three process bodies.
#[allow(dead_code)]
#[path = "process_entry.rs"]
mod entry;

use entry::PlantArgs;

#[derive(Debug, Parser)]
#[command(
    name = "anpid-plant",
    version,
    about = "The plant process of the anpid loop: ticks, integrates the arm, publishes its state"
)]
struct Cli {
    #[command(flatten)]
    args: PlantArgs,
}

fn main() -> ExitCode {
    cli::default_sigpipe();
    cli::exit_code("anpid-plant", entry::plant(&Cli::parse().args))
}
