//! `anpid-plant`: the plant simulator process, the clock of the loop.

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::processes::{self, Console};
use anpid::cli::{self, PlantArgs};
use anpid::platform::signals;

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
    signals::default_sigpipe();
    let args = Cli::parse().args;
    let (mut out, mut err) = (std::io::stdout(), std::io::stderr());
    let result = processes::plant(
        &args,
        &mut Console {
            out: &mut out,
            err: &mut err,
        },
    );
    cli::exit_code("anpid-plant", result, &mut err)
}
