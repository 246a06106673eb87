//! `anpid-controller`: the controller process (cPID, aPID or anPID).

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::ProcessArgs;
use anpid::cli::processes;
use anpid::platform::signals;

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
    signals::default_sigpipe();
    let args = Cli::parse().args;
    let (mut out, mut err) = (std::io::stdout(), std::io::stderr());
    processes::exit_code_of("anpid-controller", &mut out, &mut err, |console| {
        processes::controller(&args, console)
    })
}
