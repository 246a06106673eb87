//! `anpid replay LOG`: bit-exact checks of a log against this build, and what-if re-runs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use serde_json::json;

use anpid::analysis::replay::{self, ComparisonReport};
use anpid::model::control::ControllerKind;
use anpid::model::metrics::TrackingMetrics;
use anpid::process::external_replay;

use crate::log_input::{SliceArgs, open_log_input, read_error, read_log_input, slice_input};

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The MCAP log of the run.
    #[arg(value_name = "LOG")]
    pub log: PathBuf,
    /// Re-run the whole closed loop with the logged fallback decisions and check the plant
    /// trajectory (q, dq) instead of the controller's commands.
    #[arg(long, conflicts_with = "what_if")]
    pub resim: bool,
    /// Re-run the closed loop with a changed configuration and compare the tracking metrics.
    #[arg(long)]
    pub what_if: bool,
    /// The built-in controller to recompute the torques with (with --what-if: the one to run
    /// instead). Needed to replay a log of an external controller with a built-in one.
    #[arg(long, value_name = "KIND", conflicts_with = "controller_cmd")]
    pub controller: Option<ControllerKind>,
    /// Feed the logged states through this external controller process (lockstep over
    /// iceoryx2, started as `anpid run --controller-cmd` starts it) and compare every command
    /// it publishes with the logged one bit for bit. With --resim: re-simulate the loop with
    /// it in the loop and compare the plant trajectory.
    #[arg(long, value_name = "CMD", conflicts_with = "what_if")]
    pub controller_cmd: Option<String>,
    /// With --what-if: override a key of the logged configuration (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE", requires = "what_if")]
    pub overrides: Vec<String>,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub slice: SliceArgs,
}

/// Inclusive cycle ranges as text: `601–999, 1500`, with `, …` when more were not listed.
fn ranges_text(ranges: &[(u64, u64)], listed_all: bool) -> String {
    let mut text: Vec<String> = ranges
        .iter()
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}–{b}")
            }
        })
        .collect();
    if !listed_all {
        text.push("…".to_owned());
    }
    text.join(", ")
}

fn print_comparison(what: &str, report: &ComparisonReport, json: bool) -> anyhow::Result<()> {
    let expected = &report.expected;
    let listed_all = report
        .not_compared
        .iter()
        .map(|(a, b)| b - a + 1)
        .sum::<u64>()
        == report.not_compared_cycles;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "check": what,
                "exact": report.is_verified(),
                "incomplete": !report.is_complete(),
                "compared": report.compared,
                "mismatched_cycles": report.mismatched_cycles,
                "first_mismatch": report.first_mismatch,
                "stopped_at": report.stopped_at,
                "stopped_reason": report.stopped_reason(),
                "stops": report.stops,
                "resumed_at": report.stops.iter().filter_map(|s| s.resumed_at).collect::<Vec<_>>(),
                "missing_records": report.holes,
                "started_at": report.started_at,
                "expected_cycles": report.expected_cycles(),
                "expected_from": expected.from,
                "not_compared_cycles": report.not_compared_cycles,
                "not_compared": report.not_compared,
            }))?
        );
        return Ok(());
    }
    println!(
        "{what}: {} cycles compared, {} mismatched",
        report.compared, report.mismatched_cycles
    );
    if report.started_at > 0 {
        println!(
            "started at the controller snapshot of cycle {}",
            report.started_at
        );
    }
    for stop in &report.stops {
        println!("{}", stop.sentence());
    }
    if let Some(holes) = &report.holes {
        let all = holes.first.iter().map(|(a, b)| b - a + 1).sum::<u64>() == holes.cycles;
        println!(
            "not compared for want of their {} records (lost; `anpid report` lists them): cycles {} ({} in all)",
            holes.record,
            ranges_text(&holes.first, all),
            holes.cycles
        );
    }
    if let Some(m) = &report.first_mismatch {
        println!(
            "first mismatch: cycle {} {}: logged {:e} (0x{:016x}), recomputed {:e} (0x{:016x})",
            m.cycle,
            m.field,
            m.logged,
            m.logged.to_bits(),
            m.recomputed,
            m.recomputed.to_bits()
        );
    }
    if expected.from == "plant" && expected.cycles < expected.planned {
        let ended = match expected.plant_end.as_deref() {
            Some(end) if end != "completed" => format!("ended `{end}`"),
            _ => "stopped".to_owned(),
        };
        println!(
            "note: the run {ended} after {} of its {} planned cycles (the plant's count, in the log's summary); the check covers the cycles it ran",
            expected.cycles, expected.planned
        );
    } else if expected.from == "last_record" {
        println!(
            "note: the plant's end marker never reached the logger (the plant died, or stopped before the logger connected): the check covers the {} cycles up to the log's last record",
            expected.cycles
        );
    } else if expected.from == "plan" && report.is_complete() {
        println!(
            "note: the log has no summary (the run did not finish its log), but it holds every cycle the check covers"
        );
    }
    let not_compared = format!(
        "{} of the {} cycles {} were not compared ({})",
        report.not_compared_cycles,
        report.expected_cycles(),
        if report.first == 0 && report.end == expected.cycles {
            "the log should hold"
        } else {
            "of the slice"
        },
        ranges_text(&report.not_compared, listed_all)
    );
    match (report.is_complete(), report.first_mismatch.is_some()) {
        (true, false) if report.compared > 0 => println!("bit-exact"),
        (true, false) => println!("nothing to compare"),
        (true, true) => {}
        (false, false) if report.compared > 0 => println!(
            "INCOMPLETE: the {} cycles compared are bit-exact, but {not_compared}",
            report.compared
        ),
        (false, false) => println!("INCOMPLETE: nothing was compared: {not_compared}"),
        (false, true) => println!("INCOMPLETE as well: {not_compared}"),
    }
    Ok(())
}

/// A slice the log lost whole is bad input: there is nothing in it to compare.
fn check_slice_holds_cycles(
    log: &mut anpid::log::LogStream,
    range: anpid::log::CycleRange,
) -> anyhow::Result<()> {
    if range.is_all() || replay::holds_cycles(log, range).map_err(read_error)? {
        return Ok(());
    }
    let cycles = if range.last == u64::MAX {
        format!("from cycle {} on", range.first)
    } else {
        format!("of cycles {}–{}", range.first, range.last)
    };
    Err(anyhow::Error::new(anpid::cli::BadInput(format!(
        "{}: the log holds no record {cycles}, so the slice has nothing to compare (lost records; `anpid report` lists them)",
        log.path().display()
    ))))
}

fn metrics_json(metrics: &Option<TrackingMetrics>) -> serde_json::Value {
    match metrics {
        Some(m) => json!({"x": m.x, "y": m.y, "samples": m.samples}),
        None => serde_json::Value::Null,
    }
}

pub fn run(args: &ReplayArgs) -> anyhow::Result<ExitCode> {
    if let Some(command) = &args.controller_cmd {
        return external(args, command);
    }
    let mut log = open_log_input(&args.log)?;
    let range = slice_input(&mut log, &args.slice)?;
    if !args.what_if {
        check_slice_holds_cycles(&mut log, range)?;
    }
    let choice = if args.controller.is_some() {
        replay::ControllerChoice::Builtin
    } else {
        replay::ControllerChoice::Logged
    };
    if !args.what_if {
        let remedy = if args.resim {
            "give --controller-cmd \"CMD\" to re-simulate with that controller in the loop, or --controller KIND to re-simulate with a built-in one anyway"
        } else {
            "give --controller-cmd \"CMD\" to feed its states through that controller, or --controller KIND to recompute with a built-in one anyway"
        };
        let tool = if args.resim {
            "`replay --resim`"
        } else {
            "`replay`"
        };
        replay::check_controller_source(&args.log, &log.config, tool, choice, remedy)
            .map_err(|e| anpid::cli::BadInput(e.to_string()))?;
        if let Some(kind) = args.controller {
            log.config.run.controller = kind;
            log.config.run.controller_cmd = None;
        }
    }
    if args.what_if {
        let mut overrides = args.overrides.clone();
        if let Some(kind) = args.controller {
            overrides.push(format!("run.controller={kind}"));
        }
        let config = replay::changed_config(&log, &overrides)
            .map_err(|e| anpid::cli::BadInput(e.to_string()))?;
        // Both columns are tracking over the metric window: a run shorter than its window has
        // none to compare (as `budget` refuses it).
        anpid::sim::check_tracking_window(&log.config).map_err(|empty| {
            anpid::cli::BadInput(format!(
                "{}: {empty}: --what-if compares tracking over that window, so this run has \
                 none to compare",
                args.log.display()
            ))
        })?;
        anpid::sim::check_tracking_window(&config).map_err(|empty| {
            anpid::cli::BadInput(format!(
                "the what-if run ({}): {empty}: --what-if compares tracking over that window, \
                 so set metrics.window_start_s within run.duration_s",
                overrides.join(", ")
            ))
        })?;
        let logged = replay::logged_tracking(&mut log).map_err(read_error)?;
        let changed = replay::what_if(&config).context("what-if re-simulation")?;
        if args.json {
            println!(
                "{}",
                serde_json::to_string_pretty(&json!({
                    "logged": {"controller": log.config.run.controller, "tracking": metrics_json(&logged)},
                    "what_if": {"controller": config.run.controller, "overrides": overrides,
                                "tracking": metrics_json(&changed)},
                }))?
            );
        } else {
            println!("{:<28} {:>14} {:>14}", "", "logged", "what-if");
            println!(
                "{:<28} {:>14} {:>14}",
                "controller",
                log.config.run.controller.to_string(),
                config.run.controller.to_string()
            );
            let row = |name: &str, pick: fn(&TrackingMetrics) -> f64| {
                let cell = |m: &Option<TrackingMetrics>| {
                    m.as_ref()
                        .map_or_else(|| "-".to_owned(), |m| format!("{:.6e}", pick(m)))
                };
                println!("{name:<28} {:>14} {:>14}", cell(&logged), cell(&changed));
            };
            row("MA x (m)", |m| m.x.ma);
            row("MA y (m)", |m| m.y.ma);
            row("RMS x (m)", |m| m.x.rms);
            row("RMS y (m)", |m| m.y.rms);
            if !overrides.is_empty() {
                println!("what-if changes: {}", overrides.join(", "));
            }
        }
        return Ok(ExitCode::SUCCESS);
    }
    let (what, report) = if args.resim {
        let report = match replay::resimulate(&mut log, range) {
            Ok(report) => report,
            Err(replay::ResimError::Read(error))
            | Err(replay::ResimError::Replay(replay::ReplayError::Read(error))) => {
                return Err(read_error(error));
            }
            Err(error) => return Err(anyhow::Error::new(error).context("re-simulation")),
        };
        ("re-simulation of the plant trajectory", report)
    } else {
        let report = match replay::replay_commands(&mut log, range) {
            Ok(report) => report,
            Err(replay::ReplayError::Read(error)) => return Err(read_error(error)),
            Err(error) => return Err(anyhow::Error::new(error).context("replay")),
        };
        ("replay of the controller commands", report)
    };
    print_comparison(what, &report, args.json)?;
    Ok(exactness(&report))
}

/// `replay --controller-cmd CMD` (with --resim or without): through an external process, from
/// cycle 0 (a foreign controller has no snapshot), comparing the cycles of the slice.
fn external(args: &ReplayArgs, command: &str) -> anyhow::Result<ExitCode> {
    let work = tempfile::Builder::new()
        .prefix("anpid-replay-")
        .tempdir()
        .context("cannot create a directory for the replay")?;
    let mut stream = open_log_input(&args.log)?;
    let range = slice_input(&mut stream, &args.slice)?;
    check_slice_holds_cycles(&mut stream, range)?;
    // Any command may be checked against any log; a different one is worth a word.
    match &stream.config.run.controller_cmd {
        Some(logged) if logged != command => eprintln!(
            "note: the log's torques came from `{logged}`; checking them with `{command}`"
        ),
        None => eprintln!(
            "note: the log's torques came from the built-in `{}`; checking them with `{command}`",
            stream.config.run.controller
        ),
        Some(_) => {}
    }
    let (what, report) = if args.resim {
        let mut log = stream;
        let report =
            match external_replay::resimulate_through(&mut log, range, command, work.path()) {
                Ok(report) => report,
                Err(external_replay::ExternalResimError::Resim(replay::ResimError::Read(
                    error,
                )))
                | Err(external_replay::ExternalResimError::Resim(replay::ResimError::Replay(
                    replay::ReplayError::Read(error),
                ))) => return Err(read_error(error)),
                Err(error) => {
                    return Err(anyhow::Error::new(error)
                        .context("re-simulation through the external controller"));
                }
            };
        (
            "re-simulation of the plant trajectory through the external controller",
            report,
        )
    } else {
        // The whole log in memory.
        drop(stream);
        let log = read_log_input(&args.log)?;
        let report = external_replay::replay_through(&log, range, command, work.path())
            .context("replay through the external controller")?;
        (
            "replay of the controller commands through the external controller",
            report,
        )
    };
    print_comparison(what, &report, args.json)?;
    Ok(exactness(&report))
}

/// Exit 0 only when every cycle the log (or the slice) should hold was compared and matched:
/// a mismatch, a log that lacks cycles the check needs, or nothing compared, exit 1.
fn exactness(report: &ComparisonReport) -> ExitCode {
    if report.is_verified() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(anpid::cli::EXIT_FAILURE)
    }
}
