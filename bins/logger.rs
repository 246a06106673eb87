//! `anpid-logger`: drains every channel, counts every lost record, builds the histograms, and
//! (with `--out DIR`) writes every cycle to `DIR/run.mcap`.

use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;

use anpid::cli::{ProcessArgs, exit_code};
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
    anpid::cli::default_sigpipe();
    exit_code("anpid-logger", run(&Args::parse()))
}

fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let run = match &args.process.out {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create the directory {}", dir.display()))?;
            let path = dir.join("run.mcap");
            let mut sink = logger::McapSink::create(&path, &config)
                .with_context(|| format!("cannot create the log {}", path.display()))?;
            let run = logger::run(&config, &names, &mut sink);
            let final_state = run.summary.final_q.zip(run.summary.final_dq);
            let finished = sink.finish(&run, final_state);
            if let Err(error) = finished {
                eprintln!(
                    "anpid-logger: error: cannot finish {}: {error}",
                    path.display()
                );
                return Ok(ExitCode::from(anpid::cli::EXIT_FAILURE));
            }
            run
        }
        None => logger::run(&config, &names, &mut logger::NoSink),
    };
    let s = &run.summary;
    args.process.publish_summary("logger", &s.process, s)?;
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
