//! `anpid-logger`: drains every channel, counts every lost record, builds the histograms, and
//! (with `--out DIR`) writes every cycle to `DIR/run.mcap`.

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
    name = "anpid-logger",
    version,
    about = "The logger process of the anpid loop: every cycle, every stamp, to DIR/run.mcap with --out DIR"
)]
struct Cli {
    #[command(flatten)]
    args: ProcessArgs,
}

fn main() -> ExitCode {
    cli::default_sigpipe();
    cli::exit_code("anpid-logger", entry::logger(&Cli::parse().args))
}
