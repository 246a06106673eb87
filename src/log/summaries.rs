//! What each process of a run writes when it ends (`plant.json`, `controller.json`,
//! `logger.json`): its counts, how it ended and who it was. The run report reads them beside
//! the log.

use std::collections::BTreeMap;

use crate::model::metrics::TrackingMetrics;
use crate::platform::latency::PercentileSummary;
use crate::platform::rt::RtReport;
use serde::{Deserialize, Serialize};

/// Who a process is and how it was set up, for the run report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ProcessInfo {
    pub pid: u32,
    pub cpu: Option<usize>,
    pub sched: String,
    pub mlockall: bool,
    pub rt_steps: Vec<String>,
    pub rt_warnings: Vec<String>,
}

impl ProcessInfo {
    /// This process as it is, for a process whose RT setup failed before it ran.
    pub fn without_rt() -> Self {
        Self {
            pid: std::process::id(),
            cpu: crate::platform::rt::current_cpu(),
            sched: crate::platform::rt::current_sched(),
            mlockall: false,
            rt_steps: Vec::new(),
            rt_warnings: Vec::new(),
        }
    }

    pub fn new(rt: &RtReport) -> Self {
        Self {
            pid: std::process::id(),
            cpu: rt.cpu,
            sched: rt.sched.clone(),
            mlockall: rt.mlockall,
            rt_steps: rt.to_string().lines().map(str::to_owned).collect(),
            rt_warnings: rt
                .warnings()
                .map(|(step, reason)| format!("{step}: {reason}"))
                .collect(),
        }
    }
}

/// What the plant did, for the run report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlantSummary {
    pub process: ProcessInfo,
    pub cycles_planned: u64,
    pub cycles_completed: u64,
    pub deadline_misses: u64,
    /// Late torques discarded.
    pub late_torques: u64,
    /// Late torques that acted (`loop.late = "apply"`).
    #[serde(default)]
    pub late_applied: u64,
    pub longest_miss_streak: u64,
    /// Ticks of the grid dropped after wake-ups more than a period late (`loop.overrun = skip`).
    pub skipped_ticks: u64,
    pub interrupted: bool,
    /// The signal that interrupted the process, if one did.
    pub signal: Option<i32>,
    /// How the run ended when it ended in an error.
    pub end: Option<PlantEnd>,
    /// Cycles per second of wall time between the first and the last tick.
    #[serde(with = "crate::model::lossless::f64")]
    pub achieved_rate_hz: f64,
    pub target_rate_hz: Option<f64>,
    #[serde(with = "crate::model::lossless::array")]
    pub final_q: [f64; 2],
    #[serde(with = "crate::model::lossless::array")]
    pub final_dq: [f64; 2],
    /// Set when the run ended in an error; the summary is still written.
    pub error: Option<String>,
}

/// The kind of end of a plant run that did not complete, for the run's status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlantEnd {
    RtRequiredFailed,
    SetupFailed,
    ControllerLost,
    ControllerAborted,
    Watchdog,
    Diverged,
    ProtocolError,
}

impl PlantEnd {
    const ALL: [PlantEnd; 7] = [
        Self::RtRequiredFailed,
        Self::SetupFailed,
        Self::ControllerLost,
        Self::ControllerAborted,
        Self::Watchdog,
        Self::Diverged,
        Self::ProtocolError,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::RtRequiredFailed => "rt_required_failed",
            Self::SetupFailed => "setup_failed",
            Self::ControllerLost => "controller_lost",
            Self::ControllerAborted => "controller_aborted",
            Self::Watchdog => "watchdog",
            Self::Diverged => "diverged",
            Self::ProtocolError => "protocol_error",
        }
    }

    /// The code an end marker carries (0: the run completed).
    pub fn code(end: Option<Self>) -> u32 {
        end.and_then(|end| Self::ALL.iter().position(|e| *e == end))
            .map_or(0, |index| index as u32 + 1)
    }

    pub fn from_code(code: u32) -> Option<Self> {
        code.checked_sub(1)
            .and_then(|index| Self::ALL.get(index as usize).copied())
    }
}

/// How a run ended, as its log's summary says it (`plant_end`): the plant ran its plan, was
/// asked to stop, or ended for one of its own reasons. A word this build does not know (a log
/// of another build) is kept as written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LoggedEnd {
    Completed,
    /// Asked to stop (an interrupt) before its plan ran out.
    Stopped,
    Plant(PlantEnd),
    Other(String),
}

impl LoggedEnd {
    /// How a plant that reached its end marker after `completed` of `planned` cycles ended.
    pub fn of_plant(end: Option<PlantEnd>, completed: u64, planned: u64) -> Self {
        match end {
            Some(end) => Self::Plant(end),
            // Asked to stop before its plan ran out: "completed" would contradict the counts.
            None if completed < planned => Self::Stopped,
            None => Self::Completed,
        }
    }

    /// The word the log's summary holds.
    pub fn parse(word: &str) -> Self {
        match word {
            "completed" => Self::Completed,
            "stopped" => Self::Stopped,
            other => PlantEnd::ALL
                .into_iter()
                .find(|end| end.name() == other)
                .map_or_else(|| Self::Other(other.to_owned()), Self::Plant),
        }
    }

    pub fn name(&self) -> &str {
        match self {
            Self::Completed => "completed",
            Self::Stopped => "stopped",
            Self::Plant(end) => end.name(),
            Self::Other(word) => word,
        }
    }

    pub fn is_completed(&self) -> bool {
        *self == Self::Completed
    }
}

impl std::fmt::Display for LoggedEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// As the word the log holds (reports print it so).
impl Serialize for LoggedEnd {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ControllerSummary {
    pub process: ProcessInfo,
    pub cycles_processed: u64,
    /// States that never reached the controller (cycle gaps): each one breaks replay there.
    pub states_skipped: u64,
    /// Outputs that were not finite and went out as a flagged zero torque.
    pub non_finite_commands: u64,
    pub interrupted: bool,
    pub signal: Option<i32>,
    pub error: Option<String>,
    /// The controller's snapshots for the log (`log.snapshot_interval_s`): published, and
    /// why any due one was not.
    #[serde(default)]
    pub snapshots: crate::log::summaries::SnapshotCounts,
    /// The shell command of a foreign controller (`anpid run --controller-cmd`); None for the
    /// built-in one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub external_command: Option<String>,
}

/// Records missing from each channel (cycle gaps, or index gaps for late torques).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LostRecords {
    pub state: u64,
    pub command: u64,
    pub cycle: u64,
    pub late_torque: u64,
    /// Gaps in the controller's snapshot index (snapshots it published that never came).
    #[serde(default)]
    pub snapshot: u64,
    pub total: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoggerSummary {
    pub process: ProcessInfo,
    /// The configuration's plan.
    pub cycles_planned: u64,
    /// Cycles the plant completed, from its end marker (None: no end marker arrived).
    pub cycles_completed: Option<u64>,
    pub cycles_logged: u64,
    pub commands_logged: u64,
    /// Controller snapshots written to the log (`/controller/snapshot`).
    #[serde(default)]
    pub snapshots_logged: u64,
    /// Cycles whose command never reached the logger.
    pub cycles_without_command: u64,
    /// Of those, the commands the controller never sent (not lost: [`CommandLoss`]).
    #[serde(default)]
    pub commands_never_sent: u64,
    pub lost_records: LostRecords,
    /// Sums of the received verdict records.
    pub deadline_misses: u64,
    pub late_torques: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
    pub latency_us: BTreeMap<String, PercentileSummary>,
    pub tracking: Option<TrackingMetrics>,
    /// The plant's end marker arrived and said the run ended normally.
    pub run_ended: bool,
    /// No end marker came and the logger stopped once the plant had sent nothing for a while:
    /// the plant died (or never ran), so nothing after the last record was produced.
    #[serde(default)]
    pub plant_went_silent: bool,
    /// Why the plant ended the run early, from its end marker.
    pub plant_end: Option<crate::log::summaries::PlantEnd>,
    pub interrupted: bool,
    pub signal: Option<i32>,
    /// The first cycle whose record could not be written (a full disk, say); logging stopped
    /// there while the logger went on counting.
    pub log_write_failed_at: Option<u64>,
    /// Records received from that cycle on that the log does not hold (the records of the chunk
    /// being written when it failed are not counted: `anpid recover` says what it salvages).
    #[serde(default)]
    pub records_not_written: u64,
    /// The plant's state after the last cycle, from its end marker.
    #[serde(with = "crate::model::lossless::option_array")]
    pub final_q: Option<[f64; 2]>,
    #[serde(with = "crate::model::lossless::option_array")]
    pub final_dq: Option<[f64; 2]>,
    pub error: Option<String>,
}

/// What became of the snapshots the controller owed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SnapshotCounts {
    pub published: u64,
    /// Staged for a cycle whose state never reached the controller (a skipped state).
    pub skipped_state: u64,
    /// More values than a [`SnapshotMsg`] carries ([`SNAPSHOT_MAX_VALUES`]).
    pub too_large: u64,
    /// The loan or the send failed.
    pub send_failed: u64,
}

impl SnapshotCounts {
    /// Snapshots due that were not published.
    pub fn unpublished(&self) -> u64 {
        self.skipped_state + self.too_large + self.send_failed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_logged_end_reads_back_as_written_and_an_unknown_word_is_kept() {
        let mut ends = vec![LoggedEnd::Completed, LoggedEnd::Stopped];
        ends.extend(PlantEnd::ALL.map(LoggedEnd::Plant));
        for end in ends {
            assert_eq!(LoggedEnd::parse(end.name()), end);
        }
        let other = LoggedEnd::parse("exploded");
        assert_eq!(other, LoggedEnd::Other("exploded".into()));
        assert_eq!(other.to_string(), "exploded");
        assert_eq!(
            LoggedEnd::of_plant(None, 10, 11),
            LoggedEnd::Stopped,
            "an interrupted plant did not complete its plan"
        );
        assert!(LoggedEnd::of_plant(None, 11, 11).is_completed());
    }
}
