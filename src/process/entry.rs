//! The bodies of the three process commands. Each runs either as its own binary
//! (`anpid-plant`, `anpid-controller`, `anpid-logger`, to deploy by hand) or as a hidden
//! subcommand of `anpid` (how `anpid run` starts them, so that a `cargo run` that built only
//! `anpid` still has all three).

use std::process::ExitCode;

use anyhow::Context;

use crate::cli::{EXIT_FAILURE, ProcessArgs};
use crate::process::{
    self, controller as controller_loop, logger as logger_loop, plant as plant_loop,
};

/// The plant's options: the common ones and whether to wait for a logger.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Start without waiting for a logger.
    #[arg(long)]
    pub no_logger: bool,
}

/// `anpid-plant` (and `anpid plant`).
pub fn plant(args: &PlantArgs) -> anyhow::Result<ExitCode> {
    let config = args.process.config.load(&[])?;
    let names = args.process.names()?;
    process::install_termination_handler();
    let run = plant_loop::run(&config, &names, !args.no_logger);
    let s = &run.summary;
    args.process.publish_summary("plant", &s.process, s)?;
    println!(
        "anpid-plant: {}/{} cycles, {} deadline misses, {} late torques, {:.1} Hz achieved, final q = ({:.6}, {:.6})",
        s.cycles_completed,
        s.cycles_planned,
        s.deadline_misses,
        s.late_torques,
        s.achieved_rate_hz,
        s.final_q[0],
        s.final_q[1]
    );
    match run.error {
        Some(error) => Err(error.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}

/// `anpid-controller` (and `anpid controller`).
pub fn controller(args: &ProcessArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    let names = args.names()?;
    process::install_termination_handler();
    let run = controller_loop::run(&config, &names);
    let s = &run.summary;
    args.publish_summary("controller", &s.process, s)?;
    println!(
        "anpid-controller: {} ({}) processed {} states, {} skipped",
        config.run.controller, s.process.sched, s.cycles_processed, s.states_skipped
    );
    match run.error {
        Some(error) => Err(error.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}

/// `anpid-logger` (and `anpid logger`).
pub fn logger(args: &ProcessArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    let names = args.names()?;
    process::install_termination_handler();
    let run = match &args.out {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create the directory {}", dir.display()))?;
            let path = dir.join("run.mcap");
            let live = crate::log::live::LiveFeed::start(&config)?;
            if let Some(live) = &live {
                println!("anpid-logger: live view on ws://{}", live.address());
            }
            let mut sink = logger_loop::McapSink::create(&path, &config)
                .with_context(|| format!("cannot create the log {}", path.display()))?
                .with_live(live);
            let run = logger_loop::run(&config, &names, &mut sink);
            let final_state = run.summary.final_q.zip(run.summary.final_dq);
            let finished = sink.finish(&run, final_state);
            if let Err(error) = finished {
                eprintln!(
                    "anpid-logger: error: cannot finish {}: {error}",
                    path.display()
                );
                return Ok(ExitCode::from(EXIT_FAILURE));
            }
            run
        }
        None => logger_loop::run(&config, &names, &mut logger_loop::NoSink),
    };
    let s = &run.summary;
    args.publish_summary("logger", &s.process, s)?;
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
