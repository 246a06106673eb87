//! The run report: what `anpid run` prints and writes to `report.json`, assembled from the
//! three processes' summaries, how each process ended, the re-check of the log, and the
//! machine's steal time over the run — and the run's [`RunStatus`], the one verdict on the run.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::analysis::verify::VerdictDisagreement;
use crate::log::summaries::ControllerSummary;
use crate::log::summaries::LoggerSummary;
use crate::log::summaries::ProcessInfo;
use crate::log::summaries::{PlantEnd, PlantSummary};
use crate::model::metrics::AxisMetrics;
use crate::platform::latency::{PercentileSummary, Stage, summary_rows};
use crate::platform::rt::MachineInfo;

/// How a run ended. When several apply, the first in this order wins (the order of the
/// variants, documented in the README): the cause nearest the user first, the log last.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// A termination signal (SIGINT, SIGTERM, SIGHUP) reached the launcher, or the plant from
    /// outside the launcher. Exit code 128 + the signal (130, 143, 129).
    Interrupted,
    /// A process's real-time setup failed while `require_rt = true`.
    RtRequiredFailed,
    /// The load generator (`--stress`) ended before the run did: the run was not measured
    /// under the load it was asked for.
    LoadFailed,
    /// The plant or the controller crashed (killed by a signal, or exited without a summary),
    /// could not start or connect, or the run overran its time limit.
    ProcessFailed,
    /// The arm's state became non-finite, or a lockstep torque was not finite.
    Diverged,
    /// The controller sent its abort marker (it stopped on a signal, or gave up).
    ControllerAborted,
    /// The controller-lost limit's deadline misses in a row (`loop.max_consecutive_misses` or
    /// `loop.controller_lost_after_ms`).
    ControllerLost,
    /// Lockstep: no torque within `loop.watchdog_ms`.
    Watchdog,
    /// The logger could not write the log (a full disk, say) from some cycle on.
    LogWriteFailed,
    /// The log lacks cycles the plant completed (the logger died, or records were lost).
    LogIncomplete,
    /// A logged verdict is not what its stamps say, or the run's counters disagree with them.
    VerdictsDisagree,
    /// Every planned cycle ran, the log holds every one, every verdict checks out, and every
    /// process exited normally.
    Ok,
}

impl RunStatus {
    pub fn name(self) -> &'static str {
        match self {
            Self::Interrupted => "interrupted",
            Self::RtRequiredFailed => "rt_required_failed",
            Self::LoadFailed => "load_failed",
            Self::ProcessFailed => "process_failed",
            Self::Diverged => "diverged",
            Self::ControllerAborted => "controller_aborted",
            Self::ControllerLost => "controller_lost",
            Self::Watchdog => "watchdog",
            Self::LogWriteFailed => "log_write_failed",
            Self::LogIncomplete => "log_incomplete",
            Self::VerdictsDisagree => "verdicts_disagree",
            Self::Ok => "ok",
        }
    }
}

/// The exit codes of the tool, documented once (README: "Exit codes").
pub mod exit_code {
    /// Ok.
    pub const OK: u8 = 0;
    /// A run or a check that failed.
    pub const FAILED: u8 = 1;
    /// Bad input, rejected before anything ran.
    pub const BAD_INPUT: u8 = 2;
    /// The run (or log) is fine but a CI gate (`--gate`) failed.
    pub const GATE_FAILED: u8 = 3;

    /// The exit code of a result whose own code is `code` (0 only when it is ok) and whose
    /// gates passed or not (`None`: no gates): a result that failed keeps its code whatever its
    /// gates say; a good one that fails a gate is [`GATE_FAILED`].
    pub fn with_gates(code: u8, gates_passed: Option<bool>) -> u8 {
        if code == OK && gates_passed == Some(false) {
            GATE_FAILED
        } else {
            code
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RateReport {
    /// None when free-running.
    pub target: Option<f64>,
    #[serde(with = "crate::model::lossless::f64")]
    pub achieved: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrackingReport {
    pub x: AxisMetrics,
    pub y: AxisMetrics,
    pub samples: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FinalState {
    #[serde(with = "crate::model::lossless::array")]
    pub q: [f64; 2],
    #[serde(with = "crate::model::lossless::array")]
    pub dq: [f64; 2],
}

/// How one process ended, as the launcher saw it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProcessExit {
    /// Its exit code, if it exited.
    pub code: Option<i32>,
    /// The signal that killed it, if one did.
    pub signal: Option<i32>,
    /// The launcher had already asked it to stop.
    pub stopped_by_launcher: bool,
}

impl ProcessExit {
    pub fn success(&self) -> bool {
        self.code == Some(0)
    }

    /// It exited on a termination signal it caught (exit code 128 + the signal).
    pub fn caught_signal(&self) -> Option<i32> {
        self.code
            .filter(|code| (129..=159).contains(code))
            .map(|code| code - 128)
    }

    /// Killed outright, or exited on an unexplained failure: not an end the process itself
    /// reported.
    pub fn crashed(&self, wrote_summary: bool) -> bool {
        self.signal.is_some() || (!self.success() && !wrote_summary)
    }
}

/// The re-check of the run's log, done by the launcher once the logger finished it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogCheck {
    /// Cycle records in the log.
    pub cycles_logged: u64,
    /// Records missing from the log (per-cycle channels, late torques).
    pub lost_records: u64,
    /// Verdict records recomputed from the stamps.
    pub verdicts_checked: u64,
    pub verdict_disagreements: u64,
    pub first_disagreement: Option<VerdictDisagreement>,
    /// The run's counters (the plant's) equal those recomputed from the log's stamps; None when
    /// not comparable (a record was lost).
    pub counters_agree: Option<bool>,
    /// Where the counters differ, e.g. "deadline misses: plant 4, stamps 465".
    pub counter_difference: Option<String>,
    /// The totals recomputed from the logged stamps: the report's counts when the plant left
    /// no summary of its own.
    #[serde(default)]
    pub recomputed: crate::analysis::verify::VerdictTotals,
    /// Why the log could not be checked at all.
    pub unreadable: Option<String>,
    /// The cycles whose wake-up dropped grid ticks (from the stamps; not stored in the report,
    /// the log has them).
    #[serde(skip)]
    pub stalls: Vec<crate::config::layout::Stall>,
    /// A networked run's clock check, from the log ([`crate::timing::clock_drift`]).
    #[serde(default)]
    pub clock_check: Option<crate::timing::clock_drift::ClockCheck>,
}

impl LogCheck {
    pub fn passed(&self) -> bool {
        self.unreadable.is_none()
            && self.verdict_disagreements == 0
            && self.counters_agree != Some(false)
    }
}

/// The source of a run report's cycle counts. The plant's own summary is the first choice; a
/// plant that died without one leaves the log, whose stamps give the same counts for the
/// cycles it reported (they are recomputed, not copied, as in [`LogCheck`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CountedFrom {
    #[default]
    PlantSummary,
    Log,
    /// Neither the plant nor a readable log: the counts are 0 and say nothing.
    Nothing,
}

/// The counts of a report, and where they come from.
struct Counts {
    from: CountedFrom,
    cycles: u64,
    deadline_misses: u64,
    late_torques: u64,
    late_applied: u64,
    skipped_ticks: u64,
}

impl Counts {
    fn of(plant: Option<&PlantSummary>, log_check: Option<&LogCheck>) -> Self {
        match (plant, log_check.filter(|check| check.unreadable.is_none())) {
            (Some(plant), _) => Self {
                from: CountedFrom::PlantSummary,
                cycles: plant.cycles_completed,
                deadline_misses: plant.deadline_misses,
                late_torques: plant.late_torques,
                late_applied: plant.late_applied,
                skipped_ticks: plant.skipped_ticks,
            },
            (None, Some(check)) => Self {
                from: CountedFrom::Log,
                cycles: check.cycles_logged,
                deadline_misses: check.recomputed.deadline_misses,
                late_torques: check.recomputed.late_discarded,
                late_applied: check.recomputed.late_applied,
                skipped_ticks: check.recomputed.skipped_ticks,
            },
            (None, None) => Self {
                from: CountedFrom::Nothing,
                cycles: 0,
                deadline_misses: 0,
                late_torques: 0,
                late_applied: 0,
                skipped_ticks: 0,
            },
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunReport {
    pub run_id: String,
    pub scenario: String,
    pub controller: String,
    pub mode: String,
    pub status: RunStatus,
    /// True only for `status: ok`.
    pub succeeded: bool,
    /// The exit code `anpid run` ends with.
    pub exit_code: u8,
    pub errors: Vec<String>,
    pub cycles_planned: u64,
    pub cycles_completed: u64,
    /// Where `cycles_completed`, `deadline_misses`, `late_torques` and `skipped_ticks` come
    /// from.
    #[serde(default)]
    pub counted_from: CountedFrom,
    pub deadline_misses: u64,
    /// Late torques discarded.
    pub late_torques: u64,
    /// Late torques that acted (`loop.late = "apply"`).
    #[serde(default)]
    pub late_applied: u64,
    /// Grid ticks the plant dropped after waking more than a period late (host stalls).
    pub skipped_ticks: u64,
    pub lost_records: u64,
    /// The cycle at which writing the log failed (a full disk): the log ends before it.
    pub log_write_failed_at: Option<u64>,
    /// Every logged verdict was recomputed from the logged stamps and agreed.
    pub verdicts_checked: bool,
    pub log_check: Option<LogCheck>,
    pub rate_hz: RateReport,
    pub latency_us: BTreeMap<String, PercentileSummary>,
    pub processes: BTreeMap<String, ProcessInfo>,
    pub exits: BTreeMap<String, ProcessExit>,
    pub machine: MachineInfo,
    pub tracking: Option<TrackingReport>,
    #[serde(rename = "final")]
    pub final_state: FinalState,
    /// The floor measured before the run (`--baseline`), if asked for.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        serialize_with = "crate::analysis::json::serialize_sorted"
    )]
    pub baseline: Option<crate::analysis::floor::Floor>,
    /// The load generator beside the run (`--stress`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load: Option<crate::platform::load::LoadRecord>,
    /// The CI gates' verdicts (`--gate`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gates: Option<crate::analysis::gate::GateReport>,
    /// The controller's snapshots (`log.snapshot_interval_s`), when it took any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub snapshots: Option<SnapshotReport>,
    /// What hurts in the run's layout (a starved logger, no CPU left free), one sentence each.
    #[serde(default)]
    pub warnings: Vec<String>,
    /// The machine's real-time settings as read at the start, the run's layout, and the
    /// skipped ticks the RT throttle explains.
    #[serde(default)]
    pub rt: Option<RtSystemReport>,
}

impl RtSystemReport {
    /// The RT throttle line, and what it explains of the run's `skipped_ticks`.
    pub fn render(&self, skipped_ticks: u64) -> String {
        let mut out = String::new();
        match self.system.throttle {
            Some(throttle) => {
                let _ = write!(
                    out,
                    "RT throttle: sched_rt_runtime_us {} of sched_rt_period_us {}",
                    throttle.runtime_us, throttle.period_us
                );
                match throttle.gap_ns() {
                    Some(gap) => {
                        let _ = writeln!(
                            out,
                            " (up to {:.1} ms per period taken from busy real-time tasks)",
                            gap as f64 / 1e6
                        );
                    }
                    None => out.push_str(" (no throttle)\n"),
                }
            }
            None => {
                out.push_str("RT throttle: unknown (the /proc/sys/kernel files are unreadable)\n")
            }
        }
        if let Some(a) = &self.throttle_attribution {
            let _ = writeln!(
                out,
                "{} of the {skipped_ticks} skipped ticks ({} of {} stalls, each at most {:.1} ms) coincide with the RT throttle: a SCHED_FIFO busy-wait on the plant's CPU leaves it to other tasks only when the kernel throttles real-time tasks",
                a.skipped_ticks, a.stalls, self.stalls, a.gap_ms
            );
        }
        out
    }
}

/// What the machine's scheduler allowed the run, read by the launcher before it started.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct RtSystem {
    /// `/proc/sys/kernel/sched_rt_runtime_us` and `sched_rt_period_us`; None: unreadable.
    pub throttle: Option<crate::config::layout::RtThrottle>,
    /// The CPUs the run may use (the launcher's affinity mask).
    pub cpus: Vec<usize>,
}

impl RtSystem {
    /// Reads the throttle and the affinity mask.
    pub fn read() -> Self {
        Self {
            throttle: crate::platform::rt::read_rt_throttle(),
            cpus: core_affinity::get_core_ids()
                .map(|ids| ids.into_iter().map(|core| core.id).collect())
                .unwrap_or_default(),
        }
    }
}

/// The report's RT section: the machine's settings, the run's layout, and the stalls of the
/// plant the RT throttle explains (recomputable: the stalls are in the log's stamps).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RtSystemReport {
    #[serde(flatten)]
    pub system: RtSystem,
    pub layout: crate::config::layout::Layout,
    /// Stalls (cycles whose wake-up dropped ticks) in the log.
    pub stalls: u64,
    /// The stalls and skipped ticks that coincide with the RT throttle; None: it explains none.
    pub throttle_attribution: Option<crate::config::layout::ThrottleAttribution>,
}

/// What became of the controller's snapshots: published by the controller, written by the
/// logger (one published but not logged is also in `lost_records`, through the log check).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SnapshotReport {
    pub published: u64,
    pub logged: u64,
    /// Due but not published: staged for a state the controller never got, too large for
    /// the message, or a failed send.
    pub not_published: u64,
}

/// The three summaries as read back from the run directory: each may be missing (the process
/// died before writing it) or unreadable (the reason is kept).
pub struct Summaries {
    pub plant: Result<PlantSummary, SummaryReadError>,
    pub controller: Result<ControllerSummary, SummaryReadError>,
    pub logger: Result<LoggerSummary, SummaryReadError>,
}

/// Why a process's summary could not be read back (the report says `NAME: ` before it).
#[derive(Debug, thiserror::Error)]
pub enum SummaryReadError {
    /// What the process piped to the launcher is not its summary.
    #[error("its summary is unreadable: {0}")]
    PipeUnreadable(#[source] serde_json::Error),
    /// It piped nothing and left no summary file.
    #[error("wrote no summary")]
    Missing,
    #[error("cannot read its summary {}: {source}", path.display())]
    Read {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("its summary {} is unreadable: {source}", path.display())]
    FileUnreadable {
        path: std::path::PathBuf,
        #[source]
        source: serde_json::Error,
    },
}

/// Everything the launcher knows at the end of a run.
pub struct RunEnd<'a> {
    pub run_id: &'a str,
    pub config: &'a crate::config::Config,
    pub summaries: &'a Summaries,
    pub exits: BTreeMap<String, ProcessExit>,
    /// The termination signal the launcher itself received.
    pub launcher_signal: Option<i32>,
    pub log_check: Option<LogCheck>,
    pub machine: MachineInfo,
    /// The launcher's own findings (a process that did not start, a time limit…).
    pub errors: Vec<String>,
    /// The run overran its time limit or a process could not start.
    pub launcher_failed: bool,
    /// The machine's RT settings read before the run.
    pub system: RtSystem,
}

/// The status and the exit code of a run, by the documented precedence.
fn decide_status(end: &RunEnd<'_>, errors: &[String]) -> (RunStatus, u8) {
    let plant = end.summaries.plant.as_ref().ok();
    let logger = end.summaries.logger.as_ref().ok();
    let exit = |name: &str| end.exits.get(name);
    let wrote = |name: &str| match name {
        "plant" => end.summaries.plant.is_ok(),
        "controller" => end.summaries.controller.is_ok(),
        _ => end.summaries.logger.is_ok(),
    };
    // A signal from outside: to the launcher, or to the plant before the launcher stopped it.
    let plant_signal = exit("plant")
        .filter(|e| !e.stopped_by_launcher)
        .and_then(|e| e.caught_signal().or(e.signal))
        .filter(|signal| crate::platform::signals::TERMINATION_SIGNALS.contains(signal));
    if let Some(signal) = end.launcher_signal.or(plant_signal) {
        return (
            RunStatus::Interrupted,
            crate::platform::signals::interrupted_exit_code(signal),
        );
    }
    let failed = |status| (status, exit_code::FAILED);
    let plant_end = plant.and_then(|p| p.end);
    let rt_failed = plant_end == Some(PlantEnd::RtRequiredFailed)
        || errors.iter().any(|e| e.contains("require_rt"));
    if rt_failed {
        return failed(RunStatus::RtRequiredFailed);
    }
    let crashed = ["plant", "controller"]
        .iter()
        .any(|name| exit(name).is_some_and(|e| !e.stopped_by_launcher && e.crashed(wrote(name))));
    if end.launcher_failed
        || crashed
        || matches!(
            plant_end,
            Some(PlantEnd::SetupFailed | PlantEnd::ProtocolError)
        )
        || plant.is_none()
    {
        return failed(RunStatus::ProcessFailed);
    }
    match plant_end {
        Some(PlantEnd::Diverged) => return failed(RunStatus::Diverged),
        Some(PlantEnd::ControllerAborted) => return failed(RunStatus::ControllerAborted),
        Some(PlantEnd::ControllerLost) => return failed(RunStatus::ControllerLost),
        Some(PlantEnd::Watchdog) => return failed(RunStatus::Watchdog),
        _ => {}
    }
    if logger.is_some_and(|l| l.log_write_failed_at.is_some()) {
        return failed(RunStatus::LogWriteFailed);
    }
    let completed = plant.map_or(0, |p| p.cycles_completed);
    let log_complete = end.log_check.as_ref().is_some_and(|check| {
        check.unreadable.is_none() && check.lost_records == 0 && check.cycles_logged == completed
    });
    let logger_ok = exit("logger").is_none_or(ProcessExit::success) && logger.is_some();
    if !log_complete || !logger_ok {
        return failed(RunStatus::LogIncomplete);
    }
    if !end.log_check.as_ref().is_some_and(LogCheck::passed) {
        return failed(RunStatus::VerdictsDisagree);
    }
    let all_ran = plant.is_some_and(|p| p.cycles_completed == p.cycles_planned);
    let all_exited = end.exits.values().all(ProcessExit::success);
    if !all_ran || !all_exited || !errors.is_empty() {
        return failed(RunStatus::ProcessFailed);
    }
    (RunStatus::Ok, exit_code::OK)
}

impl RunReport {
    pub fn assemble(end: RunEnd<'_>) -> Self {
        let summaries = end.summaries;
        let config = end.config;
        let plant = summaries.plant.as_ref().ok();
        let logger = summaries.logger.as_ref().ok();
        let mut errors = end.errors.clone();
        let mut processes = BTreeMap::new();
        let mut note = |name: &str,
                        info: Option<&ProcessInfo>,
                        error: Result<Option<&String>, &SummaryReadError>| {
            if let Some(info) = info {
                processes.insert(name.to_owned(), info.clone());
            }
            match error {
                Ok(Some(error)) => errors.push(format!("{name}: {error}")),
                Ok(None) => {}
                Err(why) => errors.push(format!("{name}: {why}")),
            }
        };
        note(
            "plant",
            plant.map(|p| &p.process),
            summaries.plant.as_ref().map(|p| p.error.as_ref()),
        );
        note(
            "controller",
            summaries.controller.as_ref().ok().map(|c| &c.process),
            summaries.controller.as_ref().map(|c| c.error.as_ref()),
        );
        note(
            "logger",
            logger.map(|l| &l.process),
            summaries.logger.as_ref().map(|l| l.error.as_ref()),
        );
        for (name, exit) in &end.exits {
            if let Some(signal) = exit.signal.filter(|_| !exit.stopped_by_launcher) {
                errors.push(format!("{name}: killed by signal {signal}"));
            }
        }
        if let Some(check) = &end.log_check {
            if let Some(why) = &check.unreadable {
                errors.push(format!("log: {why}"));
            }
            if let Some(first) = &check.first_disagreement {
                errors.push(format!(
                    "log: {} verdicts disagree with their stamps; the first at cycle {}: {} logged {}, recomputed {}",
                    check.verdict_disagreements, first.cycle, first.field, first.logged, first.recomputed
                ));
            }
            if let Some(difference) = &check.counter_difference {
                errors.push(format!("log: {difference}"));
            }
        }
        errors.dedup();
        let (status, exit_code) = decide_status(&end, &errors);
        let layout = crate::config::layout::Layout::of(config);
        let stalls: &[crate::config::layout::Stall] =
            end.log_check.as_ref().map_or(&[], |check| &check.stalls);
        let rt = RtSystemReport {
            system: end.system.clone(),
            layout,
            stalls: stalls.len() as u64,
            throttle_attribution: crate::config::layout::attribute_to_throttle(
                &layout,
                end.system.throttle,
                stalls,
            ),
        };
        let counts = Counts::of(plant, end.log_check.as_ref());
        Self {
            run_id: end.run_id.to_owned(),
            scenario: config.run.scenario.clone(),
            controller: config.run.controller_label(),
            mode: if config.loop_.paced {
                format!("{:?}", config.loop_.mode).to_lowercase()
            } else {
                "free-running lockstep".into()
            },
            status,
            succeeded: status == RunStatus::Ok,
            exit_code,
            errors,
            cycles_planned: config.cycles(),
            cycles_completed: counts.cycles,
            counted_from: counts.from,
            deadline_misses: counts.deadline_misses,
            late_torques: counts.late_torques,
            late_applied: counts.late_applied,
            skipped_ticks: counts.skipped_ticks,
            // Counted from the log when it could be read; else the logger's own count, with
            // what it received but could not write (a full disk).
            lost_records: end
                .log_check
                .as_ref()
                .filter(|check| check.unreadable.is_none())
                .map(|c| c.lost_records)
                .or(logger.map(|l| l.lost_records.total + l.records_not_written))
                .unwrap_or(0),
            log_write_failed_at: logger.and_then(|l| l.log_write_failed_at),
            verdicts_checked: end.log_check.as_ref().is_some_and(LogCheck::passed),
            log_check: end.log_check.clone(),
            rate_hz: RateReport {
                target: config.loop_.paced.then(|| 1.0 / config.run.ts_s),
                achieved: plant.map_or(0.0, |p| p.achieved_rate_hz),
            },
            latency_us: logger.map(|l| l.latency_us.clone()).unwrap_or_default(),
            processes,
            exits: end.exits.clone(),
            machine: end.machine,
            tracking: logger.and_then(|l| l.tracking).map(|t| TrackingReport {
                x: t.x,
                y: t.y,
                samples: t.samples,
            }),
            final_state: FinalState {
                q: plant.map_or([f64::NAN; 2], |p| p.final_q),
                dq: plant.map_or([f64::NAN; 2], |p| p.final_dq),
            },
            baseline: None,
            load: None,
            gates: None,
            snapshots: summaries
                .controller
                .as_ref()
                .ok()
                .map(|c| c.snapshots)
                .filter(|s| s.published + s.unpublished() > 0)
                .map(|s| SnapshotReport {
                    published: s.published,
                    logged: logger.map_or(0, |l| l.snapshots_logged),
                    not_published: s.unpublished(),
                }),
            warnings: layout.warnings(&end.system.cpus),
            rt: Some(rt),
        }
    }

    /// Records the load that ran beside the run (`--stress`). A load that ended before the run
    /// did makes the run fail with [`RunStatus::LoadFailed`], unless a cause earlier in the
    /// precedence already decided it.
    pub fn record_load(&mut self, record: crate::platform::load::LoadRecord) {
        if !record.lasted {
            for reason in &record.ended_early {
                self.errors.push(format!(
                    "load: {reason}, so the run was not all measured under load"
                ));
            }
            self.degrade(RunStatus::LoadFailed, exit_code::FAILED);
        }
        self.load = Some(record);
    }

    /// Records the gates' verdicts (`--gate`): a run that is `ok` but fails a gate exits with
    /// [`exit_code::GATE_FAILED`] (its status stays `ok`: the run itself is sound).
    pub fn record_gates(&mut self, gates: crate::analysis::gate::GateReport) {
        self.exit_code = exit_code::with_gates(self.exit_code, Some(gates.passed()));
        self.gates = Some(gates);
    }

    /// Output files the run was asked for that could not be written: each an error, and the
    /// run fails (exit code at least 1) whatever its status.
    pub fn record_output_errors(&mut self, errors: &[String]) {
        if errors.is_empty() {
            return;
        }
        self.errors.extend(errors.iter().cloned());
        self.exit_code = self.exit_code.max(exit_code::FAILED);
    }

    /// What `anpid run` prints after the loop: the report, the loop beside the floor (with
    /// `--baseline`), the run directory and, in deadline mode, how often the fallback acted.
    pub fn closing_text(&self, config: &crate::config::Config, dir: &std::path::Path) -> String {
        let mut out = self.render();
        if let Some(remote) = &config.run.remote {
            out.push_str(&remote_clock_note(remote));
            out.push('\n');
        }
        if let Some(check) = self.log_check.as_ref().and_then(|c| c.clock_check.as_ref()) {
            for line in clock_check_lines(check) {
                out.push_str(&line);
                out.push('\n');
            }
        }
        if let Some(floor) = &self.baseline {
            out.push_str(&crate::analysis::floor::compare_text(
                floor,
                &self.latency_us,
            ));
        }
        let _ = writeln!(out, "run directory: {}", dir.display());
        if config.loop_.mode == crate::config::LoopMode::Deadline && self.deadline_misses > 0 {
            let _ = writeln!(
                out,
                "note: {} deadline misses ({:.4} % of cycles) used the `{:?}` fallback",
                self.deadline_misses,
                100.0 * self.deadline_misses as f64 / self.cycles_completed.max(1) as f64,
                config.loop_.fallback
            );
        }
        out
    }

    /// Takes `status` if it comes before the current one in the precedence.
    fn degrade(&mut self, status: RunStatus, code: u8) {
        if status < self.status {
            self.status = status;
            self.exit_code = code;
            self.succeeded = false;
        }
    }

    /// The human-readable report: headline numbers and the percentile table.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "run {} — {} with {}, {} — {}",
            self.run_id,
            self.scenario,
            self.controller,
            self.mode,
            self.status.name().to_uppercase()
        );
        let achieved = match self.counted_from {
            CountedFrom::PlantSummary => format!("{:.1} Hz achieved", self.rate_hz.achieved),
            CountedFrom::Log | CountedFrom::Nothing => "achieved rate unknown".to_owned(),
        };
        let _ = writeln!(
            out,
            "cycles {}/{}  rate {} Hz target, {achieved}  deadline misses {}  late torques {}  skipped ticks {}  lost log records {}",
            self.cycles_completed,
            self.cycles_planned,
            self.rate_hz
                .target
                .map_or_else(|| "free".to_owned(), |t| format!("{t:.0}")),
            self.deadline_misses,
            self.late_torques,
            self.skipped_ticks,
            self.lost_records
        );
        if self.late_applied > 0 {
            let _ = writeln!(
                out,
                "late torques applied {} (loop.late = \"apply\": each acted from its arrival)",
                self.late_applied
            );
        }
        match self.counted_from {
            CountedFrom::PlantSummary => {}
            CountedFrom::Log => {
                let _ = writeln!(
                    out,
                    "the plant left no summary: its counts are recomputed from the stamps of the cycles it logged, and the log's records are counted as lost against the whole plan"
                );
            }
            CountedFrom::Nothing => {
                let _ = writeln!(
                    out,
                    "the plant left no summary and the log is unreadable: nothing is counted"
                );
            }
        }
        match &self.log_check {
            Some(check) if check.unreadable.is_none() => {
                let _ = writeln!(
                    out,
                    "log re-checked: {} verdicts recomputed from the stamps, {} disagree{}",
                    check.verdicts_checked,
                    check.verdict_disagreements,
                    match check.counters_agree {
                        Some(true) => "; the run's counters agree with the stamps",
                        Some(false) => "; the run's counters DISAGREE with the stamps",
                        None => "; counters not comparable (records lost)",
                    }
                );
            }
            _ => {
                let _ = writeln!(out, "log not re-checked");
            }
        }
        if let Some(s) = &self.snapshots {
            let _ = writeln!(
                out,
                "controller snapshots: {} published, {} logged, {} due but not published",
                s.published, s.logged, s.not_published
            );
        }
        out.push('\n');
        out.push_str(&summary_rows(Stage::ALL.iter().filter_map(|stage| {
            self.latency_us
                .get(stage.name())
                .map(|summary| (stage.name(), summary))
        })));
        if let Some(t) = &self.tracking {
            let _ = writeln!(
                out,
                "\ntracking over {} samples: x MA {:.4e} RMS {:.4e}  y MA {:.4e} RMS {:.4e} (m)",
                t.samples, t.x.ma, t.x.rms, t.y.ma, t.y.rms
            );
        }
        let _ = writeln!(
            out,
            "final q = ({:.9}, {:.9}) rad, dq = ({:.9}, {:.9}) rad/s",
            self.final_state.q[0],
            self.final_state.q[1],
            self.final_state.dq[0],
            self.final_state.dq[1]
        );
        for (name, p) in &self.processes {
            let _ = writeln!(
                out,
                "{name:<10} pid {:<7} cpu {:<4} {:<14} mlockall {}{}",
                p.pid,
                p.cpu.map_or_else(|| "-".to_owned(), |c| c.to_string()),
                p.sched,
                p.mlockall,
                if p.rt_warnings.is_empty() {
                    String::new()
                } else {
                    format!("  ({})", p.rt_warnings.join("; "))
                }
            );
        }
        let _ = writeln!(
            out,
            "machine: host steal {:.1} ms over the run, load average {:.2} {:.2} {:.2}",
            self.machine.steal_ms,
            self.machine.loadavg[0],
            self.machine.loadavg[1],
            self.machine.loadavg[2]
        );
        if let Some(load) = &self.load {
            let _ = writeln!(
                out,
                "load: `{}` (stress-ng {}){}",
                load.description.spec,
                load.description.version,
                if load.lasted {
                    ", running the whole run"
                } else {
                    ", ENDED EARLY"
                }
            );
            for instance in &load.description.instances {
                let _ = writeln!(out, "  {}", instance.command_line);
            }
        }
        if let Some(rt) = &self.rt {
            out.push_str(&rt.render(self.skipped_ticks));
        }
        for warning in &self.warnings {
            let _ = writeln!(out, "warning: {warning}");
        }
        for error in &self.errors {
            let _ = writeln!(out, "error: {error}");
        }
        let _ = writeln!(out, "status: {}", self.status.name());
        out
    }
}

/// The clock check of a networked run ([`crate::timing::clock_drift`]), as lines: what the
/// run's own cycles allow the host's moved stamps to be off by, and a `warning:` line for each
/// way in which they contradict the connect offset's stated uncertainty.
pub fn clock_check_lines(check: &crate::timing::clock_drift::ClockCheck) -> Vec<String> {
    use crate::timing::clock_drift::ResidualWindow;
    let us = |ns: i64| ns as f64 / 1e3;
    let at = |window: &ResidualWindow| window.index as f64 * check.window_ns as f64 / 1e9;
    let interval = |window: &ResidualWindow| match (window.low_ns, window.high_ns) {
        (Some(low), Some(high)) => format!("[{:.1}, {:.1}] µs", us(low), us(high)),
        (Some(low), None) => format!("≥ {:.1} µs", us(low)),
        (None, Some(high)) => format!("≤ {:.1} µs", us(high)),
        (None, None) => "unbounded".to_owned(),
    };
    let window_ms = check.window_ns as f64 / 1e6;
    let u = check.uncertainty_ns as f64 / 1e3;
    let mut lines = Vec::new();
    match (check.first, check.last) {
        (Some(first), Some(last)) => {
            let drift = check.drift_ppm().map_or(String::new(), |(low, high)| {
                format!(", so the clocks' rates differ by {low:.1} to {high:.1} ppm")
            });
            lines.push(format!(
                "clock check from the run's own stamps ({} windows of {window_ms:.0} ms): after the connect offset the host's stamps are off the plant's clock by {} in the first window and {} in the last{drift}; {}",
                check.windows,
                interval(&first),
                interval(&last),
                if check.agrees() {
                    format!("every window is within the connect offset's ± {u:.1} µs")
                } else {
                    "not every window agrees with the connect offset (below)".to_owned()
                }
            ));
        }
        _ => lines.push(format!(
            "clock check from the run's own stamps: no window of {window_ms:.0} ms had both a state's and a torque's transfer stamped, so the connect offset could not be checked"
        )),
    }
    if let Some(first) = check.first_beyond {
        lines.push(format!(
            "warning: in {} windows the run's own stamps put the host's clock beyond the connect offset's ± {u:.1} µs (the first at {:.2} s: {}; by up to {:.1} µs more): the one-way figures there are off by more than stated",
            check.beyond,
            at(&first),
            interval(&first),
            check.worst_excess_ns as f64 / 1e3,
        ));
    }
    if let Some(first) = check.first_contradictory {
        lines.push(format!(
            "warning: in {} windows the host's stamps fit no constant offset (the first at {:.2} s: {}): its clock stepped, or drifted more than the transfers' width within {window_ms:.0} ms",
            check.contradictory,
            at(&first),
            interval(&first),
        ));
    }
    lines
}

/// How a run whose controller ran on another host reads (`anpid run` and `anpid report`): where
/// it ran, and that its one-way figures rest on the clock offset measured at connect.
pub fn remote_clock_note(remote: &crate::config::RemoteController) -> String {
    let us = |ns: f64| ns / 1e3;
    format!(
        "controller on host `{}` at {} (anpid {}): its stamps are on the plant's clock through an offset of {:.1} µs measured at connect ({} exchanges, best round trip {:.1} µs), so state_transfer and torque_transfer are offset-corrected ± {:.1} µs; verdicts and round_trip use the plant's clock alone",
        remote.host_name,
        remote.endpoint,
        remote.host_version,
        us(remote.clock_offset_ns as f64),
        remote.clock_exchanges,
        us(remote.clock_round_trip_ns as f64),
        us(remote.clock_offset_uncertainty_ns as f64),
    )
}
