//! What `anpid sim` leaves: the CSV file and the MCAP log of its cycles (written by an observer
//! of the in-process loop), the summary its log ends with, and its report, as JSON or text.

use std::fs::File;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::analysis::verify::VerdictTotals;
use crate::config::Config;
use crate::log::summaries::{LoggedEnd, PlantEnd};
use crate::log::{
    LogCreateError, LogFinishError, LoggedCycle, McapLogWriter, RunMetadata, RunSummary, columns,
};
use crate::model::arm::ArmState;
use crate::model::control::ControllerKind;
use crate::model::metrics::{AxisMetrics, TrackingMetrics};
use crate::platform::latency::LatencyHistograms;
use crate::sim::latency_model::TraceNote;
use crate::sim::{CycleRecord, ObserverError, SimEnd, SimError, SimObserver, SimOutcome};
use crate::timing::machine::LateTorque;

/// Why `sim`'s output files could not be created or finished.
#[derive(Debug, thiserror::Error)]
pub enum SimFilesError {
    #[error("--csv {}: cannot create it", path.display())]
    CreateCsv {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write CSV file {}", path.display())]
    WriteCsvHeader {
        path: PathBuf,
        #[source]
        source: csv::Error,
    },
    #[error("--mcap {}: cannot create it", path.display())]
    CreateLog {
        path: PathBuf,
        #[source]
        source: LogCreateError,
    },
    #[error("cannot write the CSV file")]
    FlushCsv(#[source] std::io::Error),
    #[error("cannot finish the MCAP log")]
    FinishLog(#[source] LogFinishError),
}

impl SimFilesError {
    /// Whether the error rejects a path of the command line (exit code 2): an output that
    /// cannot be created is found before anything runs.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::CreateCsv { .. } | Self::CreateLog { .. })
    }
}

/// Writes every cycle to the CSV file and the MCAP log that were asked for.
pub struct SimFiles {
    csv: Option<(csv::Writer<File>, Vec<String>)>,
    /// The log, and the simulated-time stamps' latencies stored with it like a real run's
    /// (allocated only for a log: their ~1.3 MB, touched page by page, were most of what `sim`
    /// spent starting up beyond a bare process).
    log: Option<(McapLogWriter, LatencyHistograms)>,
    late_index: u64,
    /// The totals of the cycles written, for the summary of a run that ended in a fault.
    written: VerdictTotals,
}

impl SimFiles {
    /// Creates the CSV file (with its header) and the log, each if its path is given.
    pub fn create(
        config: &Config,
        csv: Option<&Path>,
        mcap: Option<&Path>,
    ) -> Result<Self, SimFilesError> {
        let csv = match csv {
            Some(path) => {
                let file = File::create(path).map_err(|source| SimFilesError::CreateCsv {
                    path: path.to_owned(),
                    source,
                })?;
                let mut out = csv::Writer::from_writer(file);
                out.write_record(columns::header()).map_err(|source| {
                    SimFilesError::WriteCsvHeader {
                        path: path.to_owned(),
                        source,
                    }
                })?;
                Some((out, Vec::new()))
            }
            None => None,
        };
        let log = match mcap {
            Some(path) => Some((
                McapLogWriter::create(path, &RunMetadata::new(config)).map_err(|source| {
                    SimFilesError::CreateLog {
                        path: path.to_owned(),
                        source,
                    }
                })?,
                LatencyHistograms::new(),
            )),
            None => None,
        };
        Ok(Self {
            csv,
            log,
            late_index: 0,
            written: VerdictTotals::default(),
        })
    }

    /// Flushes the CSV file and finishes the log with the summary of how the run ended (the
    /// outputs keep what ran, also when the loop diverged: the log then ends with a summary that
    /// says so, where without one it would read as cut short). A run that failed for another
    /// reason closes its log without a summary.
    pub fn finish(
        self,
        config: &Config,
        result: &Result<SimOutcome, SimError>,
    ) -> Result<(), SimFilesError> {
        if let Some((mut out, _)) = self.csv {
            out.flush().map_err(SimFilesError::FlushCsv)?;
        }
        let Some((log, latency)) = self.log else {
            return Ok(());
        };
        let ended = match result {
            Ok(outcome) => Ended {
                cycles: outcome.cycles,
                how: match outcome.end {
                    SimEnd::ControllerLost { .. } => LoggedEnd::Plant(PlantEnd::ControllerLost),
                    // As the logger writes a plant that ended without a fault.
                    _ => LoggedEnd::Completed,
                },
                totals: outcome.timing.into(),
                tracking: outcome.tracking,
                state: outcome.final_state,
            },
            Err(SimError::Diverged(fault)) => Ended {
                cycles: fault.cycle(),
                how: LoggedEnd::Plant(PlantEnd::Diverged),
                totals: self.written,
                tracking: None,
                state: fault.before(),
            },
            Err(_) => return Ok(()),
        };
        let summary = RunSummary {
            cycles_planned: config.cycles(),
            cycles_completed: Some(ended.cycles),
            cycles_logged: ended.cycles,
            plant_end: Some(ended.how),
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
            .map_err(SimFilesError::FinishLog)?;
        Ok(())
    }
}

/// How a run ended, for its log's summary.
struct Ended {
    /// Cycles completed: those before the end.
    cycles: u64,
    how: LoggedEnd,
    totals: VerdictTotals,
    tracking: Option<TrackingMetrics>,
    /// The state the plant ended in (after a fault: the one before the failed sample).
    state: ArmState,
}

impl SimObserver for SimFiles {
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
        if let Some((log, latency)) = self.log.as_mut() {
            log.write_late_torque(late, self.late_index)?;
            latency.record_late_arrival(late);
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

/// The plant state at the end of the run.
#[derive(Debug, Serialize)]
pub struct FinalState {
    pub dq: [f64; 2],
    pub q: [f64; 2],
}

/// The window of the tracking metrics.
#[derive(Debug, Serialize)]
pub struct MetricWindow {
    pub first_sample: u64,
    pub last_sample: u64,
    pub samples: u64,
}

/// `anpid sim`'s report of a run that ended (completed, lost its controller or ran out of
/// timeline). Its fields are in the order `--json` has always printed them (alphabetical).
#[derive(Debug, Serialize)]
pub struct SimReport {
    pub controller: ControllerKind,
    pub deadline_misses: u64,
    pub end: &'static str,
    #[serde(rename = "final")]
    pub final_state: FinalState,
    pub late_applied: u64,
    pub late_discarded: u64,
    /// The `--latency` model as given.
    pub latency: Option<String>,
    pub longest_miss_streak: u64,
    pub lost_at_cycle: Option<u64>,
    pub realtime_factor: f64,
    pub samples: u64,
    pub scenario: String,
    pub trace_notes: Vec<serde_json::Value>,
    pub wall_s: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window: Option<MetricWindow>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub x: Option<AxisMetrics>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub y: Option<AxisMetrics>,
    /// For the text: the sample time, what late torques do, the notes, the metrics.
    #[serde(skip)]
    text: ReportText,
}

#[derive(Debug)]
struct ReportText {
    ts_s: f64,
    late_policy: &'static str,
    notes: Vec<String>,
    tracking: Option<TrackingMetrics>,
}

impl SimReport {
    /// The report of `outcome`, which took `wall_s` of wall time.
    pub fn new(
        config: &Config,
        latency: Option<&str>,
        trace_notes: &[TraceNote],
        outcome: &SimOutcome,
        wall_s: f64,
    ) -> Self {
        let (end, lost_at_cycle) = match outcome.end {
            SimEnd::Completed => ("completed", None),
            SimEnd::ControllerLost { cycle } => ("controller_lost", Some(cycle)),
            SimEnd::TimelineEnded { cycle } => ("timeline_ended", Some(cycle)),
        };
        let simulated = outcome.cycles as f64 * config.run.ts_s;
        let tracking = outcome.tracking;
        let timing = outcome.timing;
        Self {
            controller: config.run.controller,
            deadline_misses: timing.deadline_misses,
            end,
            final_state: FinalState {
                dq: outcome.final_state.dq.into(),
                q: outcome.final_state.q.into(),
            },
            late_applied: timing.late_applied,
            late_discarded: timing.late_discarded,
            latency: latency.map(str::to_owned),
            longest_miss_streak: timing.longest_miss_streak,
            lost_at_cycle,
            realtime_factor: simulated / wall_s,
            samples: outcome.cycles,
            scenario: config.run.scenario.to_string(),
            trace_notes: trace_notes.iter().map(TraceNote::to_json).collect(),
            wall_s,
            window: tracking.map(|m| MetricWindow {
                first_sample: m.first_sample,
                last_sample: m.last_sample,
                samples: m.samples,
            }),
            x: tracking.map(|m| m.x),
            y: tracking.map(|m| m.y),
            text: ReportText {
                ts_s: config.run.ts_s,
                late_policy: config.loop_.late.name(),
                notes: trace_notes.iter().map(ToString::to_string).collect(),
                tracking,
            },
        }
    }

    /// The report as the lines `anpid sim` prints without `--json`.
    pub fn text(&self) -> String {
        let t = &self.text;
        let simulated = self.samples as f64 * t.ts_s;
        let mut out = format!(
            "{} with {}: {} samples at Ts = {} s ({} s simulated)\n",
            self.scenario, self.controller, self.samples, t.ts_s, simulated
        );
        match t.tracking {
            Some(m) => out.push_str(&format!("{m}\n")),
            None => out.push_str("tracking: the run ends before the metric window starts\n"),
        }
        let (q, dq) = (self.final_state.q, self.final_state.dq);
        out.push_str(&format!(
            "final state: q = ({:.17}, {:.17}) rad, dq = ({:.17}, {:.17}) rad/s\n",
            q[0], q[1], dq[0], dq[1]
        ));
        if let Some(text) = &self.latency {
            out.push_str(&format!(
                "latency {text} (late torques: {}): {} deadline misses, {} late discarded, \
                 {} late applied, longest miss streak {}\n",
                t.late_policy,
                self.deadline_misses,
                self.late_discarded,
                self.late_applied,
                self.longest_miss_streak
            ));
        }
        for note in &t.notes {
            out.push_str(&format!("note: {note}\n"));
        }
        out.push_str(&format!(
            "wall time {:.3} s, {:.0}x faster than real time\n",
            self.wall_s, self.realtime_factor
        ));
        out
    }
}

/// `anpid sim --json`'s object for a run whose loop diverged (the sentence goes to stderr as
/// for every failure).
#[derive(Debug, Serialize)]
pub struct SimDivergedReport {
    pub controller: ControllerKind,
    pub diverged_at_cycle: u64,
    pub end: &'static str,
    pub error: String,
    pub latency: Option<String>,
    pub scenario: String,
}

impl SimDivergedReport {
    /// The object for `error`, if the loop diverged.
    pub fn of(config: &Config, latency: Option<&str>, error: &SimError) -> Option<Self> {
        let SimError::Diverged(fault) = error else {
            return None;
        };
        Some(Self {
            controller: config.run.controller,
            diverged_at_cycle: fault.cycle(),
            end: "diverged",
            error: crate::model::errors::error_chain_sentence(error),
            latency: latency.map(str::to_owned),
            scenario: config.run.scenario.to_string(),
        })
    }
}

/// The sentence for a run that lost its controller at `cycle`, naming the limit's key.
pub fn controller_lost_sentence(config: &Config, cycle: u64) -> String {
    let limit = config.loop_.miss_limit(config.run.ts_s);
    // The default is named by the count key, as before the time key existed (at 1 kHz the
    // default is the old 50 cycles, and this line is unchanged).
    let limit_key = match limit.source {
        crate::config::MissLimitSource::Time { ms } => format!(
            "loop.controller_lost_after_ms = {} ms",
            crate::config::ranges::number(ms)
        ),
        _ => "loop.max_consecutive_misses".to_owned(),
    };
    match config.loop_.late {
        crate::config::LatePolicy::Discard => format!(
            "the controller was lost at cycle {cycle}: {} deadline misses in a row ({}; 0 \
             disables the stop)",
            limit.cycles, limit_key
        ),
        crate::config::LatePolicy::Apply => format!(
            "the controller was lost at cycle {cycle}: no command arrived in {} cycles in a row \
             ({}; 0 disables the stop; with loop.late = \"apply\" late commands count as \
             arrived)",
            limit.cycles, limit_key
        ),
    }
}
