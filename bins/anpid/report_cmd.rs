//! `anpid report LOG`: tracking, lost records, deadline misses and latency of a logged run
//! (`anpid::analysis::log_report`): the log and outputs checked, the analysis printed.

use std::path::PathBuf;
use std::process::ExitCode;

use anpid::analysis::log_report::ReportError;
use anpid::analysis::log_report_output::{self as output, CsvSeries};
use anpid::analysis::run_report::exit_code;
use anpid::log::CycleRecords;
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
    let mut csv = args.csv.as_deref().map(CsvSeries::create).transpose()?;
    let mut plots = args
        .plot
        .as_ref()
        .map(|_| PlotCollector::new(&log.config, range.first, range.last));
    let feed_plots = |group: &CycleRecords| {
        if let Some(plots) = plots.as_mut() {
            plots.feed(group);
        }
    };
    let report = match output::analyse_with_outputs(&mut log, range, csv.as_mut(), feed_plots) {
        Ok(report) => report,
        Err(ReportError::Read(error)) => return Err(read_error(error)),
        Err(error) => {
            return Err(anyhow::Error::new(error)
                .context(format!("cannot analyse {}", log.path().display())));
        }
    };
    if let Some(csv) = csv {
        csv.finish()?;
    }
    if let (Some(dir), Some(plots)) = (&args.plot, plots) {
        crate::plot::write_plots(&log, &plots, &report, dir)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", output::text(&log, &report));
    }
    if outputs.wants_histogram() {
        outputs.write_histogram(&crate::log_input::read_log_input(&args.log)?)?;
    }
    let verdicts = outputs.evaluate(&anpid::analysis::gate::log_metrics(&report))?;
    if let Some(verdicts) = &verdicts {
        crate::deploy::print_gates(verdicts, args.json);
    }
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
