//! What `anpid budget` shows of a [`BudgetReport`]: the JSON object ([`BudgetJson`]) and the
//! text ([`text`]), and the names the controllers have in both and in the plot.
//!
//! The JSON's keys are in alphabetical order, the order the command always printed them in
//! (a `serde_json` map sorts its keys): every struct below declares its fields so.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::Serialize;

use crate::analysis::budget::{BudgetReport, ControllerBudget, Point, divergence_bound_m};
use crate::analysis::table1::Contender;
use crate::config::{Config, LatePolicy};
use crate::model::control::ControllerKind;
use crate::model::metrics::AxisMetrics;
use crate::sim::latency_model::{TraceNote, TracePercentiles};

/// The name of a controller in the budget's output and plot (cPID, aPID, anPID, …).
pub fn label(kind: ControllerKind) -> &'static str {
    match kind {
        ControllerKind::Cpid => "cPID",
        ControllerKind::Apid => "aPID",
        ControllerKind::Anpid => "anPID",
        ControllerKind::Ct => "CT",
        ControllerKind::AnpidFf => "anPID+ff",
        ControllerKind::AnpidPlus => "anPID+",
        ControllerKind::AnpidLink => "anPID-link",
    }
}

/// The name of a built-in controller ([`label`]) or yours, in the budget's output and plot.
pub fn contender_label(contender: &Contender) -> String {
    match contender {
        Contender::Builtin(kind) => label(*kind).to_owned(),
        Contender::Custom { name, .. } => name.clone(),
    }
}

/// `budget --json`.
#[derive(Debug, Clone, Serialize)]
pub struct BudgetJson {
    /// By the controller's configuration name.
    pub controllers: BTreeMap<String, ControllerJson>,
    pub divergence_bound_m: f64,
    pub late: &'static str,
    pub resolution_us: f64,
    pub tolerance: f64,
    pub trace: Option<TraceJson>,
    pub trace_notes: Vec<TraceNoteJson>,
}

/// One controller's answer. Of each `_us`/`_scale` pair only the swept unit's is set.
#[derive(Debug, Clone, Serialize)]
pub struct ControllerJson {
    pub budget_open: bool,
    /// The budget's scale times the trace's p99.9 (with a trace).
    pub budget_p999_us: Option<f64>,
    pub budget_scale: Option<f64>,
    pub budget_us: Option<f64>,
    pub cliff_scale: Option<f64>,
    pub cliff_us: Option<f64>,
    pub points: Vec<PointJson>,
}

/// One evaluated point; `x` and `y` are null when it has no metrics.
#[derive(Debug, Clone, Serialize)]
pub struct PointJson {
    pub cycles: u64,
    pub diverged: bool,
    pub latency_us: Option<f64>,
    pub misses: u64,
    pub peak_tau: [f64; 2],
    pub scale: Option<f64>,
    pub swept: bool,
    pub x: Option<AxisJson>,
    pub y: Option<AxisJson>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct AxisJson {
    pub ma: f64,
    pub rms: f64,
}

impl From<AxisMetrics> for AxisJson {
    fn from(axis: AxisMetrics) -> Self {
        Self {
            ma: axis.ma,
            rms: axis.rms,
        }
    }
}

/// [`TracePercentiles`], its keys sorted.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TraceJson {
    pub cycles: u64,
    pub max_us: f64,
    pub never_arrived: u64,
    pub p50_us: f64,
    pub p999_us: f64,
    pub p99_us: f64,
}

/// A [`TraceNote`]: its kind as `note`, its fields, and the sentence as `text`, keys sorted.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "note", rename_all = "snake_case")]
pub enum TraceNoteJson {
    OtherRate {
        recorded_hz: f64,
        run_hz: f64,
        text: String,
    },
    FreeRunning {
        text: String,
    },
    Wraps {
        run_cycles: u64,
        text: String,
        trace_cycles: u64,
    },
}

impl From<&TraceNote> for TraceNoteJson {
    fn from(note: &TraceNote) -> Self {
        let text = note.to_string();
        match *note {
            TraceNote::OtherRate {
                recorded_hz,
                run_hz,
            } => Self::OtherRate {
                recorded_hz,
                run_hz,
                text,
            },
            TraceNote::FreeRunning => Self::FreeRunning { text },
            TraceNote::Wraps {
                trace_cycles,
                run_cycles,
            } => Self::Wraps {
                run_cycles,
                text,
                trace_cycles,
            },
        }
    }
}

impl From<TracePercentiles> for TraceJson {
    fn from(p: TracePercentiles) -> Self {
        Self {
            cycles: p.cycles,
            max_us: p.max_us,
            never_arrived: p.never_arrived,
            p50_us: p.p50_us,
            p999_us: p.p999_us,
            p99_us: p.p99_us,
        }
    }
}

impl PointJson {
    fn new(point: &Point, trace: bool) -> Self {
        let axis = |pick: fn(&crate::model::metrics::TrackingMetrics) -> AxisMetrics| {
            point.tracking.map(|m| AxisJson::from(pick(&m)))
        };
        Self {
            cycles: point.cycles,
            diverged: point.diverged,
            latency_us: (!trace).then_some(point.value),
            misses: point.misses,
            peak_tau: point.peak_tau,
            scale: trace.then_some(point.value),
            swept: point.swept,
            x: axis(|m| m.x),
            y: axis(|m| m.y),
        }
    }
}

impl BudgetJson {
    /// The report of a budget of `config` (its divergence bound).
    pub fn new(report: &BudgetReport, config: &Config) -> Self {
        let trace = report.trace.is_some();
        let p999 = report.trace.map(|p| p.p999_us);
        let in_unit = |value: Option<f64>| {
            if trace { (None, value) } else { (value, None) }
        };
        let controllers = report
            .controllers
            .iter()
            .map(|c| {
                let (budget_us, budget_scale) = in_unit(c.budget);
                let (cliff_us, cliff_scale) = in_unit(c.cliff);
                let json = ControllerJson {
                    budget_open: c.budget_open,
                    budget_p999_us: p999.zip(c.budget).map(|(p, s)| p * s),
                    budget_scale,
                    budget_us,
                    cliff_scale,
                    cliff_us,
                    points: c.points.iter().map(|p| PointJson::new(p, trace)).collect(),
                };
                (c.contender.name().to_owned(), json)
            })
            .collect();
        Self {
            controllers,
            divergence_bound_m: divergence_bound_m(config),
            late: report.late.name(),
            resolution_us: report.resolution_us,
            tolerance: report.tolerance,
            trace: report.trace.map(TraceJson::from),
            trace_notes: report.trace_notes.iter().map(TraceNoteJson::from).collect(),
        }
    }
}

/// `1.5 ms`, `250 µs`: at most three decimals, no trailing zeros.
fn ms(us: f64) -> String {
    let trimmed = |v: f64| {
        let text = format!("{v:.3}");
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    };
    if us >= 1000.0 {
        format!("{} ms", trimmed(us / 1e3))
    } else {
        format!("{} µs", trimmed(us))
    }
}

/// "aPID: within 10 % up to 6.2 ms, diverges at 6.5 ms".
fn answer(c: &ControllerBudget, report: &BudgetReport) -> String {
    let percent = format!("{} %", report.tolerance * 100.0);
    let name = contender_label(&c.contender);
    let value = |v: f64| match report.trace {
        Some(p) => format!("{v:.3}× this run's latency (p99.9 {})", ms(v * p.p999_us)),
        None => ms(v),
    };
    let within = match c.budget {
        None => format!("{name}: not within {percent} even at zero latency"),
        Some(b) if c.budget_open => {
            format!(
                "{name}: within {percent} over the whole sweep (up to {})",
                value(b)
            )
        }
        Some(b) if report.trace.is_some() => {
            format!("{name}: stays within {percent} up to {}", value(b))
        }
        Some(b) => format!("{name}: within {percent} up to {}", value(b)),
    };
    match c.cliff {
        Some(cliff) => format!("{within}, diverges at {}", value(cliff)),
        None => format!("{within}, does not diverge in the sweep"),
    }
}

/// The text of `budget`: the question, per controller a table of its points, then one answer
/// per controller. `trace_path` names the trace in the header (with a trace sweep).
pub fn text<'a>(
    report: &'a BudgetReport,
    config: &'a Config,
    trace_path: Option<&'a Path>,
) -> impl fmt::Display + 'a {
    BudgetText {
        report,
        config,
        trace_path,
    }
}

struct BudgetText<'a> {
    report: &'a BudgetReport,
    config: &'a Config,
    trace_path: Option<&'a Path>,
}

impl fmt::Display for BudgetText<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (report, config) = (self.report, self.config);
        let bound = divergence_bound_m(config);
        writeln!(
            f,
            "budget: {} for {} s at Ts = {} s, deadline {} × Ts",
            config.run.scenario,
            config.run.duration_s,
            config.run.ts_s,
            config.loop_.deadline_fraction
        )?;
        match report.late {
            LatePolicy::Apply => writeln!(
                f,
                "late torques: apply (transport delay: a late torque acts from its arrival; \
                 --late discard drops it)"
            )?,
            LatePolicy::Discard => writeln!(
                f,
                "late torques: discard (a late torque is counted and dropped)"
            )?,
        }
        writeln!(
            f,
            "within: every tracking metric (MA, RMS per axis) ≤ (1 + {}) × its zero-latency \
             value; diverged: a non-finite state or |e| > {bound} m",
            report.tolerance
        )?;
        if let (Some(p), Some(path)) = (report.trace, self.trace_path) {
            writeln!(
                f,
                "recorded offsets of {} (torque_received − tick, {} cycles, {} never arrived): \
                 p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs",
                path.display(),
                p.cycles,
                p.never_arrived,
                p.p50_us,
                p.p99_us,
                p.p999_us,
                p.max_us
            )?;
        }
        for note in &report.trace_notes {
            writeln!(f, "note: {note}")?;
        }
        let unit = if report.trace.is_some() {
            "scale"
        } else {
            "latency"
        };
        for c in &report.controllers {
            writeln!(f)?;
            writeln!(
                f,
                "{}:\n  {:>12} {:>7} {:>11} {:>11} {:>11} {:>11} {:>9} {:>9}",
                contender_label(&c.contender),
                unit,
                "misses",
                "x MA (m)",
                "x RMS (m)",
                "y MA (m)",
                "y RMS (m)",
                "|τ1|max",
                "|τ2|max"
            )?;
            for p in &c.points {
                point_row(f, p, report.trace.is_some())?;
            }
        }
        writeln!(f)?;
        for c in &report.controllers {
            writeln!(f, "{}", answer(c, report))?;
        }
        Ok(())
    }
}

fn point_row(f: &mut fmt::Formatter<'_>, p: &Point, trace: bool) -> fmt::Result {
    let shown = if trace {
        format!("{:.3}×", p.value)
    } else {
        ms(p.value)
    };
    let mark = if p.swept {
        ""
    } else if p.value == 0.0 {
        " (reference)"
    } else {
        " (bisection)"
    };
    match p.tracking {
        Some(m) => writeln!(
            f,
            "  {:>12} {:>7} {:>11.4e} {:>11.4e} {:>11.4e} {:>11.4e} {:>9.2} {:>9.2}{mark}",
            shown, p.misses, m.x.ma, m.x.rms, m.y.ma, m.y.rms, p.peak_tau[0], p.peak_tau[1]
        ),
        None => writeln!(
            f,
            "  {:>12} {:>7} {:>47} {:>9.2} {:>9.2}{mark}",
            shown,
            p.misses,
            if p.diverged {
                format!("diverged after {} cycles", p.cycles)
            } else {
                "no samples in the metric window".to_owned()
            },
            p.peak_tau[0],
            p.peak_tau[1]
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latencies_read_in_the_unit_that_fits() {
        assert_eq!(ms(0.0), "0 µs");
        assert_eq!(ms(250.5), "250.5 µs");
        assert_eq!(ms(1500.0), "1.5 ms");
        assert_eq!(ms(32000.0), "32 ms");
    }

    #[test]
    fn trace_notes_serialise_with_sorted_keys() {
        let note = TraceNote::Wraps {
            trace_cycles: 10,
            run_cycles: 20,
        };
        let json = serde_json::to_string(&TraceNoteJson::from(&note)).unwrap();
        assert_eq!(json, serde_json::to_string(&note.to_json()).unwrap());
    }
}
