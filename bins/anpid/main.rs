//! `anpid`: the command-line front end. Subcommands wire the library to files and terminals;
//! none of them holds control logic.

mod sim_cmd;
mod table1_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "anpid",
    version,
    about = "Real-time control-loop testbed for the neural flexible PID (Nguyet & Ba)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run one scenario in-process, as fast as the CPU allows.
    Sim(sim_cmd::SimArgs),
    /// Reproduce the paper's Table 1: 4 scenarios x 3 controllers.
    Table1(table1_cmd::Table1Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(args) => sim_cmd::run(&args),
        Command::Table1(args) => table1_cmd::run(&args),
    };
    match result {
        Ok(code) => code,
        Err(error) => anpid::cli::report_error("anpid", &error),
    }
}
