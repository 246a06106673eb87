//! The run report: what `anpid run` prints and writes to `report.json`, assembled from the
//! three processes' summaries and the machine's steal time over the run.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::latency::{PercentileSummary, Stage, summary_rows};
use crate::metrics::AxisMetrics;
use crate::process::ProcessInfo;
use crate::process::controller::ControllerSummary;
use crate::process::logger::LoggerSummary;
use crate::process::plant::PlantSummary;
use crate::rt::MachineInfo;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RateReport {
    /// None when free-running.
    pub target: Option<f64>,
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
    pub q: [f64; 2],
    pub dq: [f64; 2],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunReport {
    pub run_id: String,
    pub scenario: String,
    pub controller: String,
    pub mode: String,
    pub succeeded: bool,
    pub errors: Vec<String>,
    pub cycles_planned: u64,
    pub cycles_completed: u64,
    pub deadline_misses: u64,
    pub late_torques: u64,
    /// Grid ticks the plant dropped after waking more than a period late (host stalls).
    pub skipped_ticks: u64,
    pub lost_records: u64,
    pub rate_hz: RateReport,
    pub latency_us: BTreeMap<String, PercentileSummary>,
    pub processes: BTreeMap<String, ProcessInfo>,
    pub machine: MachineInfo,
    pub tracking: Option<TrackingReport>,
    #[serde(rename = "final")]
    pub final_state: FinalState,
    /// The floor measured before the run (`--baseline`), if asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baseline: Option<serde_json::Value>,
}

/// The three summaries as read back from the run directory (any may be missing if a process
/// died before writing it).
pub struct Summaries {
    pub plant: Option<PlantSummary>,
    pub controller: Option<ControllerSummary>,
    pub logger: Option<LoggerSummary>,
}

impl RunReport {
    pub fn assemble(
        run_id: &str,
        config: &crate::config::Config,
        summaries: &Summaries,
        machine: MachineInfo,
        mut errors: Vec<String>,
    ) -> Self {
        let plant = summaries.plant.as_ref();
        let logger = summaries.logger.as_ref();
        let mut processes = BTreeMap::new();
        if let Some(p) = plant {
            processes.insert("plant".to_owned(), p.process.clone());
            errors.extend(p.error.iter().map(|e| format!("plant: {e}")));
        } else {
            errors.push("plant: wrote no summary".into());
        }
        if let Some(c) = &summaries.controller {
            processes.insert("controller".to_owned(), c.process.clone());
            errors.extend(c.error.iter().map(|e| format!("controller: {e}")));
        } else {
            errors.push("controller: wrote no summary".into());
        }
        if let Some(l) = logger {
            processes.insert("logger".to_owned(), l.process.clone());
            errors.extend(l.error.iter().map(|e| format!("logger: {e}")));
        } else {
            errors.push("logger: wrote no summary".into());
        }
        errors.dedup();
        Self {
            run_id: run_id.to_owned(),
            scenario: config.run.scenario.clone(),
            controller: config.run.controller.to_string(),
            mode: if config.loop_.paced {
                format!("{:?}", config.loop_.mode).to_lowercase()
            } else {
                "free-running lockstep".into()
            },
            succeeded: errors.is_empty(),
            errors,
            cycles_planned: config.cycles(),
            cycles_completed: plant.map_or(0, |p| p.cycles_completed),
            deadline_misses: plant.map_or(0, |p| p.deadline_misses),
            late_torques: plant.map_or(0, |p| p.late_torques),
            skipped_ticks: plant.map_or(0, |p| p.skipped_ticks),
            lost_records: logger.map_or(0, |l| l.lost_records.total),
            rate_hz: RateReport {
                target: config.loop_.paced.then(|| 1.0 / config.run.ts_s),
                achieved: plant.map_or(0.0, |p| p.achieved_rate_hz),
            },
            latency_us: logger.map(|l| l.latency_us.clone()).unwrap_or_default(),
            processes,
            machine,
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
            if self.succeeded { "OK" } else { "FAILED" }
        );
        let _ = writeln!(
            out,
            "cycles {}/{}  rate {} Hz target, {:.1} Hz achieved  deadline misses {}  late torques {}  skipped ticks {}  lost log records {}",
            self.cycles_completed,
            self.cycles_planned,
            self.rate_hz
                .target
                .map_or_else(|| "free".to_owned(), |t| format!("{t:.0}")),
            self.rate_hz.achieved,
            self.deadline_misses,
            self.late_torques,
            self.skipped_ticks,
            self.lost_records
        );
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
        for error in &self.errors {
            let _ = writeln!(out, "error: {error}");
        }
        out
    }
}
