//! `anpid sim`: one scenario in-process; its files and report are
//! `anpid::analysis::sim_run`'s.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anpid::analysis::sim_run::{self, SimDivergedReport, SimFiles, SimReport};
use anpid::cli::{BadInput, ConfigArgs, check_input_file, check_output_file};
use anpid::sim::latency_model::{self, DelayLaw, Latency, LatencySpec};
use anpid::sim::{self, SimEnd, SimulatedTimeline};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Write every cycle (state, every controller signal, the torques that acted, the timing)
    /// to this CSV file.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
    /// Write every cycle to this MCAP log, with simulated stamps (the run reads no clock):
    /// tick k at k·Ts and, with --latency, the modelled arrivals.
    #[arg(long, value_name = "FILE")]
    pub mcap: Option<PathBuf>,
    /// Run deadline mode with torques arriving per this model: fixed:US,
    /// normal:MEAN_US,SD_US, lognormal:MEDIAN_US,SIGMA or trace:LOG[,scale=S], each optionally
    /// with ,drop=P.
    #[arg(long, value_name = "MODEL")]
    pub latency: Option<String>,
    /// Seed of the latency model's draws [default: derived from noise.seed, its own stream].
    #[arg(long, value_name = "N", requires = "latency")]
    pub latency_seed: Option<u64>,
}

pub fn run(args: &SimArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    let latency = match &args.latency {
        Some(text) => {
            let spec = LatencySpec::parse(text).map_err(|e| BadInput(format!("--latency: {e}")))?;
            if !config.loop_.deadline_mode() {
                return Err(BadInput(
                    "--latency runs deadline mode: it needs loop.mode = \"deadline\" and \
                     loop.paced = true"
                        .into(),
                )
                .into());
            }
            if let DelayLaw::Trace { path, .. } = &spec.law {
                check_input_file(path, "trace log")?;
                crate::log_input::check_trace_controller(
                    path,
                    "`sim --latency trace:`",
                    args.config.controller.is_some(),
                    "give --controller KIND to run a built-in controller on that run's timing anyway",
                )?;
            }
            let seed = args
                .latency_seed
                .unwrap_or_else(|| latency_model::default_seed(config.noise.seed));
            Some(Latency::from_spec(&spec, seed).map_err(|e| {
                BadInput(format!(
                    "--latency {text}: {}",
                    anpid::model::errors::error_chain_sentence(&e)
                ))
            })?)
        }
        None => None,
    };
    for (path, what) in [(&args.csv, "--csv"), (&args.mcap, "--mcap")] {
        if let Some(path) = path {
            check_output_file(path, what)?;
        }
    }
    // No output may be an input (the trace log, the config file) or the other output.
    let trace = args
        .latency
        .as_deref()
        .and_then(|text| match LatencySpec::parse(text).ok()?.law {
            DelayLaw::Trace { path, .. } => Some(path),
            _ => None,
        });
    anpid::cli::check_distinct_files(
        &[
            ("the trace log", trace.as_deref()),
            ("the config file", args.config.config.as_deref()),
        ],
        &[
            ("--csv", args.csv.as_deref()),
            ("--mcap", args.mcap.as_deref()),
        ],
    )?;
    let mut files = SimFiles::create(&config, args.csv.as_deref(), args.mcap.as_deref())?;
    let started = Instant::now();
    let trace_notes = latency.as_ref().map_or_else(Vec::new, |latency| {
        latency.trace_notes(config.run.ts_s, config.cycles())
    });
    let result = match latency {
        Some(model) => sim::run_on(&config, &mut SimulatedTimeline::new(model), &mut files),
        None => sim::run_with(&config, &mut files),
    };
    let wall = started.elapsed().as_secs_f64();
    files.finish(&config, &result)?;
    let outcome = match result {
        Ok(outcome) => outcome,
        Err(error) => {
            if let (true, Some(object)) = (
                args.json,
                SimDivergedReport::of(&config, args.latency.as_deref(), &error),
            ) {
                println!("{}", serde_json::to_string_pretty(&object)?);
            }
            return Err(error.into());
        }
    };
    let report = SimReport::new(
        &config,
        args.latency.as_deref(),
        &trace_notes,
        &outcome,
        wall,
    );
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.text());
    }
    if let SimEnd::ControllerLost { cycle } = outcome.end {
        eprintln!(
            "anpid: {}",
            sim_run::controller_lost_sentence(&config, cycle)
        );
        return Ok(ExitCode::from(
            anpid::analysis::run_report::exit_code::FAILED,
        ));
    }
    Ok(ExitCode::SUCCESS)
}
