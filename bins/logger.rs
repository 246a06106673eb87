//! `anpid-logger`: drains every channel, counts every lost record, builds the histograms, and
//! (with `--out DIR`) writes every cycle to `DIR/run.mcap`.

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::ProcessArgs;
use anpid::cli::processes;
use anpid::platform::signals;

#[derive(Debug, Parser)]
#[command(
    name = "anpid-logger",
    version,
    about = "The logger process of the anpid loop: every cycle, every stamp, to DIR/run.mcap with --out DIR"
)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    signals::default_sigpipe();
    let args = Cli::parse().args;
    let (mut out, mut err) = (std::io::stdout(), std::io::stderr());
    processes::exit_code_of("anpid-logger", &mut out, &mut err, |console| {
        processes::logger(&args, console)
    })
}
