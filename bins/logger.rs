//! `anpid-logger`: drains every channel, counts every lost record, builds the histograms, and
//! (with `--out DIR`) writes every cycle to `DIR/run.mcap`.

use std::process::ExitCode;

use clap::Parser;

use anpid::cli::processes::{self, Console};
use anpid::cli::{self, ProcessArgs};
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
    let result = processes::logger(
        &args,
        &mut Console {
            out: &mut out,
            err: &mut err,
        },
    );
    cli::exit_code("anpid-logger", result, &mut err)
}
