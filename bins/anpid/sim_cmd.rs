//! `anpid sim`: one scenario in-process.

use std::fs::File;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use serde_json::json;

use anpid::analysis::verify::VerdictTotals;
use anpid::cli::{BadInput, ConfigArgs, check_input_file, check_output_file};
use anpid::config::Config;
use anpid::log::summaries::PlantEnd;
use anpid::log::{LoggedCycle, McapLogWriter, RunMetadata, RunSummary, columns};
use anpid::model::arm::ArmState;
use anpid::model::metrics::TrackingMetrics;
use anpid::platform::latency::LatencyHistograms;
use anpid::sim::latency_model::{self, DelayLaw, Latency, LatencySpec};
use anpid::sim::{self, CycleRecord, ObserverError, SimEnd, SimObserver, SimulatedTimeline};
use anpid::timing::machine::LateTorque;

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

/// Writes every cycle to the CSV file and the MCAP log that were asked for.
struct Outputs {
    csv: Option<(csv::Writer<File>, Vec<String>)>,
    /// The log, and the simulated-time stamps' latencies stored with it like a real run's
    /// (allocated only for a log: their ~1.3 MB, touched page by page, were most of what `sim`
    /// spent starting up beyond a bare process).
    log: Option<(McapLogWriter, LatencyHistograms)>,
    late_index: u64,
    /// The totals of the cycles written, for the summary of a run that ended in a fault.
    written: VerdictTotals,
}

impl SimObserver for Outputs {
    fn snapshot_due(&mut self, cycle: u64) -> bool {
        self.log
            .as_ref()
            .is_some_and(|(log, _)| log.snapshot_due(cycle))
    }

    fn snapshot(&mut self, cycle: u64, values: &[f64]) -> Result<(), ObserverError> {
        if let Some((log, _)) = self.log.as_mut() {
            log.write_snapshot(cycle, values)?;
        }
        Ok(())
    }

    fn late_torque(&mut self, late: &LateTorque) -> Result<(), ObserverError> {
        if let Some((log, _)) = self.log.as_mut() {
            log.write_late_torque(late, self.late_index)?;
        }
        self.late_index += 1;
        Ok(())
    }

    fn cycle(&mut self, record: &CycleRecord<'_>) -> Result<(), ObserverError> {
        if self.csv.is_none() && self.log.is_none() {
            return Ok(());
        }
        let logged = LoggedCycle::in_process(record);
        if let Some((out, row)) = self.csv.as_mut() {
            columns::row(&logged, row);
            out.write_record(row.iter())?;
        }
        if let Some((log, latency)) = self.log.as_mut() {
            log.write_cycle(&logged)?;
            latency.record_cycle(logged.sample.cycle, &logged.stamps);
        }
        self.written.count(record.verdict);
        Ok(())
    }
}

/// How a run ended, for its log's summary.
struct Ended {
    /// Cycles completed: those before the end.
    cycles: u64,
    how: &'static str,
    totals: VerdictTotals,
    tracking: Option<TrackingMetrics>,
    /// The state the plant ended in (after a fault: the one before the failed sample).
    state: ArmState,
}

impl Outputs {
    /// Flushes the CSV file, and finishes the log with the summary of `ended` (None: an error
    /// the log cannot describe; the writer then closes it without one).
    fn finish(self, config: &Config, ended: Option<&Ended>) -> anyhow::Result<()> {
        if let Some((mut out, _)) = self.csv {
            out.flush().context("cannot write the CSV file")?;
        }
        if let (Some((log, latency)), Some(ended)) = (self.log, ended) {
            let summary = RunSummary {
                cycles_planned: config.cycles(),
                cycles_completed: Some(ended.cycles),
                cycles_logged: ended.cycles,
                plant_end: Some(ended.how.to_owned()),
                deadline_misses: ended.totals.deadline_misses,
                late_discarded: ended.totals.late_discarded,
                late_applied: ended.totals.late_applied,
                skipped_ticks: ended.totals.skipped_ticks,
                lost_commands: 0,
                tracking: ended.tracking,
                final_q: ended.state.q.into(),
                final_dq: ended.state.dq.into(),
                extra: Default::default(),
            };
            log.finish(&summary, &latency)
                .context("cannot finish the MCAP log")?;
        }
        Ok(())
    }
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
    let csv = match &args.csv {
        Some(path) => {
            let file = File::create(path).map_err(|e| {
                BadInput(format!("--csv {}: cannot create it: {e}", path.display()))
            })?;
            let mut out = csv::Writer::from_writer(file);
            out.write_record(columns::header())
                .with_context(|| format!("cannot write CSV file {}", path.display()))?;
            Some((out, Vec::new()))
        }
        None => None,
    };
    let log = match &args.mcap {
        Some(path) => Some((
            McapLogWriter::create(path, &RunMetadata::new(&config)).map_err(|e| {
                BadInput(format!(
                    "--mcap {}: cannot create it: {}",
                    path.display(),
                    anpid::model::errors::error_chain_sentence(&e)
                ))
            })?,
            LatencyHistograms::new(),
        )),
        None => None,
    };
    let mut outputs = Outputs {
        csv,
        log,
        late_index: 0,
        written: VerdictTotals::default(),
    };
    let started = Instant::now();
    let trace_notes = latency.as_ref().map_or_else(Vec::new, |latency| {
        latency.trace_notes(config.run.ts_s, config.cycles())
    });
    let result = match latency {
        Some(model) => sim::run_on(&config, &mut SimulatedTimeline::new(model), &mut outputs),
        None => sim::run_with(&config, &mut outputs),
    };
    let wall = started.elapsed().as_secs_f64();
    // The outputs keep what ran, also when the loop diverged: the log then ends with a summary
    // that says so (without one it would read as cut short).
    let ended = match &result {
        Ok(outcome) => Some(Ended {
            cycles: outcome.cycles,
            how: match outcome.end {
                SimEnd::ControllerLost { .. } => PlantEnd::ControllerLost.name(),
                // As the logger writes a plant that ended without a fault.
                _ => "completed",
            },
            totals: outcome.timing.into(),
            tracking: outcome.tracking,
            state: outcome.final_state,
        }),
        Err(sim::SimError::Diverged(fault)) => Some(Ended {
            cycles: fault.cycle(),
            how: PlantEnd::Diverged.name(),
            totals: outputs.written,
            tracking: None,
            state: fault.before(),
        }),
        Err(_) => None,
    };
    outputs.finish(&config, ended.as_ref())?;
    let outcome = match result {
        Ok(outcome) => outcome,
        Err(error) => {
            if let (true, sim::SimError::Diverged(fault)) = (args.json, &error) {
                // A JSON reader gets its object for a diverged run too; the sentence goes to
                // stderr as for every failure.
                let object = json!({
                    "scenario": config.run.scenario,
                    "controller": config.run.controller,
                    "latency": args.latency,
                    "end": "diverged",
                    "diverged_at_cycle": fault.cycle(),
                    "error": anpid::model::errors::error_chain_sentence(&error),
                });
                println!("{}", serde_json::to_string_pretty(&object)?);
            }
            return Err(error.into());
        }
    };
    let simulated = outcome.cycles as f64 * config.run.ts_s;
    let (end_name, lost_at) = match outcome.end {
        SimEnd::Completed => ("completed", None),
        SimEnd::ControllerLost { cycle } => ("controller_lost", Some(cycle)),
        SimEnd::TimelineEnded { cycle } => ("timeline_ended", Some(cycle)),
    };
    let realtime_factor = simulated / wall;
    let final_q: [f64; 2] = outcome.final_state.q.into();
    let final_dq: [f64; 2] = outcome.final_state.dq.into();

    if args.json {
        let tracking = outcome.tracking.map(|m| {
            json!({"x": m.x, "y": m.y, "window": {"first_sample": m.first_sample,
                   "last_sample": m.last_sample, "samples": m.samples}})
        });
        let mut object = json!({
            "scenario": config.run.scenario,
            "controller": config.run.controller,
            "samples": outcome.cycles,
            "final": {"q": final_q, "dq": final_dq},
            "wall_s": wall,
            "realtime_factor": realtime_factor,
            "latency": args.latency,
            "deadline_misses": outcome.timing.deadline_misses,
            "late_discarded": outcome.timing.late_discarded,
            "late_applied": outcome.timing.late_applied,
            "longest_miss_streak": outcome.timing.longest_miss_streak,
            "end": end_name,
            "lost_at_cycle": lost_at,
            "trace_notes": trace_notes
                .iter()
                .map(latency_model::TraceNote::to_json)
                .collect::<Vec<_>>(),
        });
        if let Some(tracking) = tracking {
            object["x"] = tracking["x"].clone();
            object["y"] = tracking["y"].clone();
            object["window"] = tracking["window"].clone();
        }
        println!("{}", serde_json::to_string_pretty(&object)?);
    } else {
        println!(
            "{} with {}: {} samples at Ts = {} s ({} s simulated)",
            config.run.scenario, config.run.controller, outcome.cycles, config.run.ts_s, simulated
        );
        match outcome.tracking {
            Some(m) => println!("{m}"),
            None => println!("tracking: the run ends before the metric window starts"),
        }
        println!(
            "final state: q = ({:.17}, {:.17}) rad, dq = ({:.17}, {:.17}) rad/s",
            final_q[0], final_q[1], final_dq[0], final_dq[1]
        );
        if let Some(text) = &args.latency {
            let t = outcome.timing;
            println!(
                "latency {text} (late torques: {}): {} deadline misses, {} late discarded, \
                 {} late applied, longest miss streak {}",
                config.loop_.late.name(),
                t.deadline_misses,
                t.late_discarded,
                t.late_applied,
                t.longest_miss_streak
            );
        }
        for note in &trace_notes {
            println!("note: {note}");
        }
        println!(
            "wall time {:.3} s, {:.0}x faster than real time",
            wall, realtime_factor
        );
    }
    if let SimEnd::ControllerLost { cycle } = outcome.end {
        let limit = config.loop_.miss_limit(config.run.ts_s);
        // The default is named by the count key, as before the time key existed (at 1 kHz the
        // default is the old 50 cycles, and this line is unchanged).
        let limit_key = match limit.source {
            anpid::config::MissLimitSource::Time { ms } => format!(
                "loop.controller_lost_after_ms = {} ms",
                anpid::config::ranges::number(ms)
            ),
            _ => "loop.max_consecutive_misses".to_owned(),
        };
        eprintln!(
            "anpid: the controller was lost at cycle {cycle}: {} deadline misses in a row \
             ({}; 0 disables the stop)",
            limit.cycles, limit_key
        );
        return Ok(ExitCode::from(
            anpid::analysis::run_report::exit_code::FAILED,
        ));
    }
    Ok(ExitCode::SUCCESS)
}
