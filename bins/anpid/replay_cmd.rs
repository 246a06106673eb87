//! `anpid replay LOG`: bit-exact checks of a log against this build, and what-if re-runs.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use serde_json::json;

use anpid::control::ControllerKind;
use anpid::log::replay::{self, ComparisonReport};
use anpid::metrics::TrackingMetrics;

use crate::log_input::{SliceArgs, open_log_input, read_error, slice_input};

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
    /// With --what-if: the controller to run instead.
    #[arg(long, value_name = "KIND", requires = "what_if")]
    pub controller: Option<ControllerKind>,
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
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "check": what,
                "exact": report.is_exact(),
                "compared": report.compared,
                "mismatched_cycles": report.mismatched_cycles,
                "first_mismatch": report.first_mismatch,
                "stopped_at": report.stopped_at,
                "started_at": report.started_at,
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
    match &report.first_mismatch {
        Some(m) => println!(
            "first mismatch: cycle {} {}: logged {:e} (0x{:016x}), recomputed {:e} (0x{:016x})",
            m.cycle,
            m.field,
            m.logged,
            m.logged.to_bits(),
            m.recomputed,
            m.recomputed.to_bits()
        ),
        None if report.compared > 0 => println!("bit-exact"),
        None => println!("nothing to compare"),
    }
    Ok(())
}

fn metrics_json(metrics: &Option<TrackingMetrics>) -> serde_json::Value {
    match metrics {
        Some(m) => json!({"x": m.x, "y": m.y, "samples": m.samples}),
        None => serde_json::Value::Null,
    }
}

pub fn run(args: &ReplayArgs) -> anyhow::Result<ExitCode> {
    let mut log = open_log_input(&args.log)?;
    let range = slice_input(&mut log, &args.slice)?;
    if args.what_if {
        let mut overrides = args.overrides.clone();
        if let Some(kind) = args.controller {
            overrides.push(format!("run.controller={kind}"));
        }
        let config = replay::changed_config(&log, &overrides)
            .map_err(|e| anpid::cli::BadInput(e.to_string()))?;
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
    Ok(if report.is_exact() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(anpid::cli::EXIT_FAILURE)
    })
}
