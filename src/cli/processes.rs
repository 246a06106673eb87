//! The bodies of the three process commands, shared by their binaries (`anpid-plant`,
//! `anpid-controller`, `anpid-logger`, to deploy by hand) and the hidden subcommands of `anpid`
//! (how `anpid run` starts them, so that a `cargo run` that built only `anpid` still has all
//! three). Each writes its lines to the [`Console`] its binary hands in.
//!
//! A process started by the launcher outlives neither its terminal nor the launcher's pipes:
//! SIGPIPE is ignored and every line is best effort, so a dead launcher or a full disk never
//! kills it before it has finished its log and its summary. A process that was interrupted
//! exits with 128 + the signal, after writing its summary.

use std::io::Write;
use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;

use crate::config::Config;
use crate::ipc::RunNames;
use crate::log::summaries::ProcessInfo;
use crate::platform::signals;
use crate::process::{
    self, ProcessOptions, controller as controller_loop, logger as logger_loop, plant as plant_loop,
};

use super::args::{PlantArgs, ProcessArgs};
use super::exit::EXIT_FAILURE;

/// Where a process command's lines go: its summary line on `out`, errors and warnings on `err`.
pub struct Console<'a> {
    pub out: &'a mut dyn Write,
    pub err: &'a mut dyn Write,
}

/// The exit code of a process command: `body` runs with its lines going to `out` and `err`,
/// and its error, if any, is written to `err` as [`super::exit_code`] writes it.
pub fn exit_code_of(
    program: &str,
    out: &mut dyn Write,
    err: &mut dyn Write,
    body: impl FnOnce(&mut Console) -> anyhow::Result<ExitCode>,
) -> ExitCode {
    let result = body(&mut Console {
        out,
        err: &mut *err,
    });
    super::exit_code(program, result, err)
}

/// A line that never fails the process (the reader may be gone).
macro_rules! line {
    ($to:expr, $($arg:tt)*) => {{
        let _ = writeln!($to, $($arg)*);
    }};
}

fn start() {
    signals::ignore_sigpipe();
    signals::install_termination_handler();
}

/// Writes the RT warnings and the summary; then the exit code: 1 when the run ended in an
/// error, 128 + the signal when a signal cut it short (`interrupted`), 0 otherwise.
fn finish<T: serde::Serialize>(
    console: &mut Console,
    options: &ProcessOptions,
    name: &str,
    info: &ProcessInfo,
    summary: &T,
    failed: bool,
    interrupted: bool,
) -> ExitCode {
    for warning in &info.rt_warnings {
        line!(console.err, "anpid-{name}: RT warning: {warning}");
    }
    if let Err(error) = process::write_summary(options.out.as_deref(), name, summary) {
        line!(
            console.err,
            "anpid-{name}: error: cannot write the summary: {error}"
        );
    }
    match signals::termination_signal() {
        _ if failed => ExitCode::from(EXIT_FAILURE),
        Some(signal) if interrupted => ExitCode::from(signals::interrupted_exit_code(signal)),
        _ => ExitCode::SUCCESS,
    }
}

/// `anpid-plant` (and `anpid plant`).
pub fn plant(args: &PlantArgs, console: &mut Console) -> anyhow::Result<ExitCode> {
    let options = args.process.options();
    let config = options.load_config()?;
    config.check_real_time()?;
    let names = options.names()?;
    start();
    let run = plant_loop::run(&config, &names, !args.no_logger);
    let s = &run.summary;
    line!(
        console.out,
        "anpid-plant: {}/{} cycles, {} deadline misses, {} late torques, {:.1} Hz achieved, final q = ({:.6}, {:.6})",
        s.cycles_completed,
        s.cycles_planned,
        s.deadline_misses,
        s.late_torques,
        s.achieved_rate_hz,
        s.final_q[0],
        s.final_q[1]
    );
    if let Some(error) = &run.error {
        line!(
            console.err,
            "anpid-plant: error: {}",
            process::error_chain(error)
        );
    }
    Ok(finish(
        console,
        &options,
        "plant",
        &s.process,
        s,
        run.error.is_some(),
        s.interrupted,
    ))
}

/// `anpid-controller` (and `anpid controller`).
pub fn controller(args: &ProcessArgs, console: &mut Console) -> anyhow::Result<ExitCode> {
    let options = args.options();
    let config = options.load_config()?;
    config.check_real_time()?;
    let names = options.names()?;
    start();
    let run = controller_loop::run(&config, &names);
    let s = &run.summary;
    line!(
        console.out,
        "anpid-controller: {} ({}) processed {} states, {} skipped, {} non-finite outputs flagged",
        config.run.controller,
        s.process.sched,
        s.cycles_processed,
        s.states_skipped,
        s.non_finite_commands
    );
    if let Some(error) = &run.error {
        line!(
            console.err,
            "anpid-controller: error: {}",
            process::error_chain(error)
        );
    }
    Ok(finish(
        console,
        &options,
        "controller",
        &s.process,
        s,
        run.error.is_some(),
        s.interrupted,
    ))
}

fn log_to(
    console: &mut Console,
    dir: &Path,
    config: &Config,
    names: &RunNames,
) -> anyhow::Result<(logger_loop::LoggerRun, bool)> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the directory {}", dir.display()))?;
    let path = dir.join("run.mcap");
    let live = crate::tools::live::LiveFeed::start(config)?;
    if let Some(live) = &live {
        line!(
            console.out,
            "anpid-logger: live view on ws://{}",
            live.address()
        );
    }
    let mut sink = logger_loop::McapSink::create(&path, config)
        .with_context(|| format!("cannot create the log {}", path.display()))?
        .with_live(live);
    let mut run = logger_loop::run(config, names, &mut sink);
    let finished = match sink.finish(&run) {
        Ok(_) => true,
        Err(error) => {
            let why = format!(
                "cannot finish {}: {}",
                path.display(),
                process::error_chain(&error)
            );
            line!(console.err, "anpid-logger: error: {why}");
            // The end of the log failed to reach the disk: the log is cut at its last cycle.
            let s = &mut run.summary;
            s.log_write_failed_at.get_or_insert(s.cycles_logged);
            s.error.get_or_insert(why);
            false
        }
    };
    Ok((run, finished))
}

/// `anpid-logger` (and `anpid logger`).
pub fn logger(args: &ProcessArgs, console: &mut Console) -> anyhow::Result<ExitCode> {
    let options = args.options();
    let config = options.load_config()?;
    config.check_real_time()?;
    let names = options.names()?;
    start();
    let (run, finished) = match &options.out {
        Some(dir) => log_to(console, dir, &config, &names)?,
        None => (
            logger_loop::run(&config, &names, &mut logger_loop::NoSink),
            true,
        ),
    };
    let s = &run.summary;
    let round_trip = s.latency_us.get("round_trip");
    line!(
        console.out,
        "anpid-logger: {} cycles logged, {} lost records, {} cycles without their command, {} deadline misses, round trip p50 {:.1} us, p99 {:.1} us",
        s.cycles_logged,
        s.lost_records.total,
        s.cycles_without_command,
        s.deadline_misses,
        round_trip.map_or(f64::NAN, |r| r.p50),
        round_trip.map_or(f64::NAN, |r| r.p99)
    );
    if let Some(error) = &run.error {
        line!(
            console.err,
            "anpid-logger: error: {}",
            process::error_chain(error)
        );
    }
    Ok(finish(
        console,
        &options,
        "logger",
        &s.process,
        s,
        run.error.is_some() || !finished,
        s.interrupted,
    ))
}
