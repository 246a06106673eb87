//! The bodies of the three process commands, shared by the binaries (`#[path]`-included). Each
//! runs either as its own binary (`anpid-plant`, `anpid-controller`, `anpid-logger`, to deploy
//! by hand) or as a hidden subcommand of `anpid` (how `anpid run` starts them, so that a
//! `cargo run` that built only `anpid` still has all three).
//!
//! A process started by the launcher outlives neither its terminal nor the launcher's pipes:
//! SIGPIPE is ignored and every line it prints is best effort, so a dead launcher or a full
//! disk never kills it before it has finished its log and its summary. A process that was
//! interrupted exits with 128 + the signal, after writing its summary.

use std::io::Write as _;
use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;

use anpid::log::summaries::ProcessInfo;
use anpid::platform::signals;
use anpid::process::{
    self, ProcessOptions, controller as controller_loop, logger as logger_loop, plant as plant_loop,
};

use crate::cli::{EXIT_FAILURE, ProcessArgs};

/// The plant's options: the common ones and whether to wait for a logger.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Start without waiting for a logger.
    #[arg(long)]
    pub no_logger: bool,
}

/// A line on stdout that never panics (the reader may be gone).
macro_rules! say {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// A line on stderr that never panics.
macro_rules! warn {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

fn start() {
    // SAFETY: ignoring SIGPIPE has no preconditions; writes to a closed pipe then fail with
    // EPIPE, which every write here tolerates.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_IGN) };
    signals::install_termination_handler();
}

/// Prints the RT warnings and writes the summary; then the exit code: 1 when the run ended in an
/// error, 128 + the signal when a signal cut it short (`interrupted`), 0 otherwise.
fn finish<T: serde::Serialize>(
    options: &ProcessOptions,
    name: &str,
    info: &ProcessInfo,
    summary: &T,
    failed: bool,
    interrupted: bool,
) -> ExitCode {
    for warning in &info.rt_warnings {
        warn!("anpid-{name}: RT warning: {warning}");
    }
    if let Err(error) = process::write_summary(options.out.as_deref(), name, summary) {
        warn!("anpid-{name}: error: cannot write the summary: {error}");
    }
    match signals::termination_signal() {
        _ if failed => ExitCode::from(EXIT_FAILURE),
        Some(signal) if interrupted => ExitCode::from(signals::interrupted_exit_code(signal)),
        _ => ExitCode::SUCCESS,
    }
}

/// `anpid-plant` (and `anpid plant`).
pub fn plant(args: &PlantArgs) -> anyhow::Result<ExitCode> {
    let options = args.process.options();
    let config = options.load_config()?;
    config.check_real_time()?;
    let names = options.names()?;
    start();
    let run = plant_loop::run(&config, &names, !args.no_logger);
    let s = &run.summary;
    say!(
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
        warn!("anpid-plant: error: {}", process::error_chain(error));
    }
    Ok(finish(
        &options,
        "plant",
        &s.process,
        s,
        run.error.is_some(),
        s.interrupted,
    ))
}

/// `anpid-controller` (and `anpid controller`).
pub fn controller(args: &ProcessArgs) -> anyhow::Result<ExitCode> {
    let options = args.options();
    let config = options.load_config()?;
    config.check_real_time()?;
    let names = options.names()?;
    start();
    let run = controller_loop::run(&config, &names);
    let s = &run.summary;
    say!(
        "anpid-controller: {} ({}) processed {} states, {} skipped, {} non-finite outputs flagged",
        config.run.controller,
        s.process.sched,
        s.cycles_processed,
        s.states_skipped,
        s.non_finite_commands
    );
    if let Some(error) = &run.error {
        warn!("anpid-controller: error: {}", process::error_chain(error));
    }
    Ok(finish(
        &options,
        "controller",
        &s.process,
        s,
        run.error.is_some(),
        s.interrupted,
    ))
}

fn log_to(
    dir: &Path,
    config: &anpid::config::Config,
    names: &anpid::ipc::RunNames,
) -> anyhow::Result<(logger_loop::LoggerRun, bool)> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the directory {}", dir.display()))?;
    let path = dir.join("run.mcap");
    let live = anpid::tools::live::LiveFeed::start(config)?;
    if let Some(live) = &live {
        println!("anpid-logger: live view on ws://{}", live.address());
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
            warn!("anpid-logger: error: {why}");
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
pub fn logger(args: &ProcessArgs) -> anyhow::Result<ExitCode> {
    let options = args.options();
    let config = options.load_config()?;
    config.check_real_time()?;
    let names = options.names()?;
    start();
    let (run, finished) = match &options.out {
        Some(dir) => log_to(dir, &config, &names)?,
        None => (
            logger_loop::run(&config, &names, &mut logger_loop::NoSink),
            true,
        ),
    };
    let s = &run.summary;
    let round_trip = s.latency_us.get("round_trip");
    say!(
        "anpid-logger: {} cycles logged, {} lost records, {} cycles without their command, {} deadline misses, round trip p50 {:.1} us, p99 {:.1} us",
        s.cycles_logged,
        s.lost_records.total,
        s.cycles_without_command,
        s.deadline_misses,
        round_trip.map_or(f64::NAN, |r| r.p50),
        round_trip.map_or(f64::NAN, |r| r.p99)
    );
    if let Some(error) = &run.error {
        warn!("anpid-logger: error: {}", process::error_chain(error));
    }
    Ok(finish(
        &options,
        "logger",
        &s.process,
        s,
        run.error.is_some() || !finished,
        s.interrupted,
    ))
}
