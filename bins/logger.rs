//! `anpid-logger`: drains every channel, counts every lost record, builds the histograms.

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

use anpid::cli::{ProcessArgs, report_error};
use anpid::process::{self, logger};

#[derive(Debug, Parser)]
#[command(
    name = "anpid-logger",
    version,
    about = "The logger process of the anpid loop: every cycle, every stamp"
)]
struct Args {
    #[command(flatten)]
    process: ProcessArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(code) => code,
        Err(error) => report_error("anpid-logger", &error),
    }
}

fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let mut sink = logger::NoSink;
    let run = logger::run(&config, &names, &mut sink);
    let s = &run.summary;
    if let Some(dir) = &args.process.out {
        process::write_summary(dir, "logger", s)
            .with_context(|| format!("cannot write the logger summary to {}", dir.display()))?;
    }
    let round_trip = s.latency_us.get("round_trip");
    println!(
        "anpid-logger: {} cycles logged, {} lost records, {} deadline misses, round trip p50 {:.1} us, p99 {:.1} us",
        s.cycles_logged,
        s.lost_records.total,
        s.deadline_misses,
        round_trip.map_or(f64::NAN, |r| r.p50),
        round_trip.map_or(f64::NAN, |r| r.p99)
    );
    match run.error {
        Some(error) => Err(error.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}
