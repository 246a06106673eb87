//! `anpid report LOG`: tracking, lost records, deadline misses and latency of a logged run.

use std::fs::File;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use anpid::analysis::log_report::{LogReport, ReportError, analyse};
use anpid::log::{CycleRecords, LogStream, LoggedCycle, columns};
use anpid::platform::latency::percentile_table;
use anpid::tools::plot::PlotCollector;

use crate::log_input::{SliceArgs, open_log_input, read_error, slice_input};

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The MCAP log of the run.
    #[arg(value_name = "LOG")]
    pub log: PathBuf,
    /// Write PNG plots (paper Fig. 2 style, latency) into this directory.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Write the per-cycle series to this CSV file.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub gates: anpid::cli::GateArgs,
    #[command(flatten)]
    pub slice: SliceArgs,
}

/// The cycle of a group as `LogContents::cycles` joins it: None without a plant state.
fn joined_cycle(group: &CycleRecords) -> Option<LoggedCycle> {
    let state = group.state.as_ref()?;
    let k = state.sample.cycle;
    Some(anpid::log::join_cycle(
        state,
        group.command.as_ref().filter(|c| c.cycle == k),
        group.timing.as_ref().filter(|t| t.cycle == k),
    ))
}

fn print_text(log: &LogStream, report: &LogReport) {
    println!(
        "{}: {} with {}, {} cycles expected, {} messages",
        log.path().display(),
        report.scenario,
        report.controller,
        report.expected_cycles,
        report.messages
    );
    if let Some(load) = log.metadata.get(anpid::log::metadata::LOAD) {
        let field = |key: &str| load.get(key).map_or("?", String::as_str);
        println!(
            "under load: {} (stress-ng {})",
            field("spec"),
            field("version")
        );
    }
    if let Some((first, last)) = report.slice {
        println!(
            "slice: cycles {first}..={last} (the run's stored summaries and histograms cover the whole run and are not compared)"
        );
    }
    if let Some(build) = log.metadata.get("build") {
        let field = |key: &str| build.get(key).map_or("?", String::as_str);
        println!(
            "written by anpid {} ({}, {})",
            field("version"),
            field("git_revision"),
            field("profile")
        );
    }
    match &report.tracking {
        Some(m) => println!("{m}"),
        None => println!("tracking: no logged command inside the metric window"),
    }
    println!(
        "deadline misses: {} (hold {}, zero {}), late torques discarded: {}",
        report.deadline_misses, report.fallback_hold, report.fallback_zero, report.late_discarded
    );
    println!("records per channel:");
    for channel in &report.channels {
        print!(
            "  {:<22} {:>10} present, {:>8} missing, {:>6} duplicated",
            channel.topic, channel.present, channel.missing, channel.duplicates
        );
        if channel.never_sent > 0 {
            print!(
                ", {} never sent by the controller (not lost)",
                channel.never_sent
            );
        }
        if channel.first_gaps.is_empty() {
            println!();
        } else {
            let gaps: Vec<String> = channel
                .first_gaps
                .iter()
                .map(|(a, b)| {
                    if a == b {
                        a.to_string()
                    } else {
                        format!("{a}-{b}")
                    }
                })
                .collect();
            println!("  (gaps: {})", gaps.join(", "));
        }
    }
    println!("latency recomputed from the per-cycle stamps (µs):");
    print!("{}", percentile_table(&report.recomputed_latency));
    let worst: Vec<String> = report
        .latency
        .iter()
        .filter_map(|check| {
            check.worst.map(|w| {
                format!(
                    "{} {:.1} µs at cycle {} ({:.3} s)",
                    check.stage, w.value_us, w.cycle, w.at_s
                )
            })
        })
        .collect();
    if !worst.is_empty() {
        println!("worst cycle per stage: {}", worst.join("; "));
    }
    if let Some(covered) = report.stored_summaries_cover {
        println!(
            "the stored latency summaries cover cycles 0..{covered} only (the log was cut short): compared over those"
        );
    }
    if report.latency_consistent {
        println!("stored latency histograms agree with the stamps");
    } else {
        for check in report.latency.iter().filter(|c| !c.consistent) {
            println!(
                "MISMATCH {}: recomputed {:?}, stored {:?}, stored .hgrm count {:?}",
                check.stage, check.recomputed, check.stored, check.stored_hgrm_count
            );
        }
    }
    let v = &report.verdicts;
    println!(
        "verdicts recomputed from the stamps: {} checked, {} disagree{}",
        v.checked,
        v.disagreements,
        if v.resynchronised_at.is_empty() {
            String::new()
        } else {
            format!(
                " (records missing before cycles {:?}: the history there was taken as logged)",
                v.resynchronised_at
            )
        }
    );
    if let Some(first) = &v.first_disagreement {
        println!(
            "VERDICT MISMATCH at cycle {}: {} logged {}, recomputed {} (scheduled {} ns, wake {} ns, deadline {:?} ns, torque received {:?} ns, wait ended {} ns)",
            first.cycle,
            first.field,
            first.logged,
            first.recomputed,
            first.scheduled_ns,
            first.wake_ns,
            first.deadline_ns,
            first.torque_received_ns,
            first.wait_end_ns
        );
    }
    if v.late_records_missing > 0 {
        println!("late-torque records missing: {}", v.late_records_missing);
    }
    let c = &report.counters;
    match (c.compared, c.agree) {
        (true, true) => println!("the run's counters agree with the stamps"),
        (true, false) => println!(
            "COUNTER MISMATCH: the log's summary says {:?}, the stamps say {:?}",
            c.summary, c.recomputed
        ),
        (false, _) => {
            println!("the run's counters were not compared (records lost, or no summary)")
        }
    }
    match report.plant_end.as_deref() {
        Some("completed") if report.run_completed => println!("the run completed its plan"),
        Some(end) => println!(
            "the run did NOT complete its plan: it ended with `{end}` after {} cycles",
            report.expected_cycles
        ),
        None => println!("the log has no summary: the run did not finish its log"),
    }
    println!(
        "log: {}",
        if report.ok() {
            "ok"
        } else if !report.complete() {
            "INCOMPLETE"
        } else if !report.consistent() {
            "INCONSISTENT"
        } else {
            "the run failed"
        }
    );
}

pub fn run(args: &ReportArgs) -> anyhow::Result<ExitCode> {
    anpid::cli::check_distinct_files(
        &[
            ("the log", Some(&args.log)),
            ("the gate file", args.gates.gate.as_deref()),
        ],
        &[
            ("--csv", args.csv.as_deref()),
            ("--junit", args.gates.junit.as_deref()),
            ("--hist-cyclictest", args.gates.hist_cyclictest.as_deref()),
        ],
    )?;
    let mut outputs = args
        .gates
        .prepare(Err("a log does not hold (gate `anpid run --baseline`)"))?;
    let mut log = open_log_input(&args.log)?;
    let range = slice_input(&mut log, &args.slice)?;
    let mut csv = match &args.csv {
        Some(path) => {
            let file = File::create(path)
                .with_context(|| format!("cannot create CSV file {}", path.display()))?;
            let mut out = csv::Writer::from_writer(file);
            out.write_record(columns::header())
                .with_context(|| format!("cannot write CSV file {}", path.display()))?;
            Some((out, Vec::new()))
        }
        None => None,
    };
    let mut plots = args
        .plot
        .as_ref()
        .map(|_| PlotCollector::new(&log.config, range.first, range.last));
    let report = {
        let mut visit =
            |group: &CycleRecords| -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
                if let Some((out, row)) = csv.as_mut()
                    && let Some(cycle) = joined_cycle(group)
                {
                    columns::row(&cycle, row);
                    out.write_record(row.iter())?;
                }
                if let Some(plots) = plots.as_mut() {
                    plots.feed(group);
                }
                Ok(())
            };
        match analyse(&mut log, range, &mut visit) {
            Ok(report) => report,
            Err(ReportError::Read(error)) => return Err(read_error(error)),
            Err(error) => {
                return Err(anyhow::Error::new(error)
                    .context(format!("cannot analyse {}", log.path().display())));
            }
        }
    };
    if let (Some(path), Some((mut out, _))) = (&args.csv, csv) {
        out.flush()
            .with_context(|| format!("cannot write CSV file {}", path.display()))?;
    }
    if let (Some(dir), Some(plots)) = (&args.plot, plots) {
        crate::plot::write_plots(&log, &plots, &report, dir)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_text(&log, &report);
    }
    if outputs.wants_histogram() {
        outputs.write_histogram(&crate::log_input::read_log_input(&args.log)?)?;
    }
    let verdicts = outputs.evaluate(&anpid::analysis::gate::log_metrics(&report))?;
    if let Some(verdicts) = &verdicts {
        crate::deploy::print_gates(verdicts, args.json);
    }
    use anpid::analysis::run_report::exit_code;
    let own = if report.ok() {
        exit_code::OK
    } else {
        exit_code::FAILED
    };
    Ok(ExitCode::from(exit_code::with_gates(
        own,
        verdicts
            .as_ref()
            .map(anpid::analysis::gate::GateReport::passed),
    )))
}
