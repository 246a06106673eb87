//! `anpid replay LOG`: bit-exact checks of a log against this build, and what-if re-runs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use anpid::analysis::json::to_sorted_json;
use anpid::analysis::replay::{self, ComparisonReport};
use anpid::analysis::replay_report::{self, WhatIfReport};
use anpid::model::control::ControllerKind;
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

fn print_comparison(what: &str, report: &ComparisonReport, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", to_sorted_json(&report.to_json(what))?);
    } else {
        print!("{}", report.text(what));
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
            .map_err(|e| anpid::cli::BadInput::of(&e))?;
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
        let config =
            replay::changed_config(&log, &overrides).map_err(|e| anpid::cli::BadInput::of(&e))?;
        replay_report::check_what_if_windows(&args.log, &log.config, &config, &overrides)?;
        let logged = replay::logged_tracking(&mut log).map_err(read_error)?;
        let changed = replay::what_if(&config).context("what-if re-simulation")?;
        let report = WhatIfReport::new(
            (log.config.run.controller, logged),
            (config.run.controller, changed),
            &overrides,
        );
        if args.json {
            println!("{}", to_sorted_json(&report)?);
        } else {
            print!("{}", report.text());
        }
        return Ok(ExitCode::SUCCESS);
    }
    let (what, report) = if args.resim {
        let report =
            replay::resimulate(&mut log, range).map_err(|error| match error.into_read_error() {
                Ok(read) => read_error(read),
                Err(error) => anyhow::Error::new(error).context("re-simulation"),
            })?;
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
    // Exit 0 only when every cycle the log (or the slice) should hold was compared and
    // matched: a mismatch, a log that lacks cycles the check needs, or nothing compared, exit 1.
    Ok(anpid::cli::success_if(report.is_verified()))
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
    if let Some(note) = external_replay::other_controller_note(&stream.config, command) {
        eprintln!("note: {note}");
    }
    let (what, report) = if args.resim {
        let mut log = stream;
        let report = external_replay::resimulate_through(&mut log, range, command, work.path())
            .map_err(|error| match error.into_read_error() {
                Ok(read) => read_error(read),
                Err(error) => anyhow::Error::new(error)
                    .context("re-simulation through the external controller"),
            })?;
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
    // Exit 0 only when every cycle the log (or the slice) should hold was compared and
    // matched: a mismatch, a log that lacks cycles the check needs, or nothing compared, exit 1.
    Ok(anpid::cli::success_if(report.is_verified()))
}
