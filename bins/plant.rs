//! `anpid-plant`: the plant simulator process, the clock of the loop.

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::PlantArgs;
use anpid::cli::processes;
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
    processes::exit_code_of("anpid-plant", &mut out, &mut err, |console| {
        processes::plant(&args, console)
    })
}
