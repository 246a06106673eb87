//! What `anpid replay` prints: a bit-for-bit comparison ([`ComparisonReport`]) as JSON or text,
//! and a what-if run's tracking beside the logged run's.

use serde::Serialize;

use crate::analysis::replay::{ComparisonReport, Holes, Mismatch, Stop};
use crate::config::Config;
use crate::model::control::ControllerKind;
use crate::model::metrics::{AxisMetrics, TrackingMetrics};
use crate::sim::{EmptyWindow, check_tracking_window};

/// Inclusive cycle ranges as text: `601–999, 1500`, with `, …` when more were not listed.
pub fn ranges_text(ranges: &[(u64, u64)], listed_all: bool) -> String {
    let mut text: Vec<String> = ranges
        .iter()
        .map(|&(a, b)| {
            if a == b {
                a.to_string()
            } else {
                format!("{a}–{b}")
            }
        })
        .collect();
    if !listed_all {
        text.push("…".to_owned());
    }
    text.join(", ")
}

/// `replay --json`'s object: what was checked (`check`), whether it was bit-exact and
/// complete, and where it stopped.
#[derive(Debug, Serialize)]
pub struct ComparisonJson<'a> {
    pub check: &'a str,
    pub exact: bool,
    pub incomplete: bool,
    pub compared: u64,
    pub mismatched_cycles: u64,
    pub first_mismatch: &'a Option<Mismatch>,
    pub stopped_at: Option<u64>,
    pub stopped_reason: Option<String>,
    pub stops: &'a [Stop],
    pub resumed_at: Vec<u64>,
    pub missing_records: &'a Option<Holes>,
    pub started_at: u64,
    pub expected_cycles: u64,
    pub expected_from: &'a str,
    pub not_compared_cycles: u64,
    pub not_compared: &'a [(u64, u64)],
}

impl ComparisonReport {
    /// The report as `replay --json` prints it, `check` naming the comparison.
    pub fn to_json<'a>(&'a self, check: &'a str) -> ComparisonJson<'a> {
        ComparisonJson {
            check,
            exact: self.is_verified(),
            incomplete: !self.is_complete(),
            compared: self.compared,
            mismatched_cycles: self.mismatched_cycles,
            first_mismatch: &self.first_mismatch,
            stopped_at: self.stopped_at,
            stopped_reason: self.stopped_reason(),
            stops: &self.stops,
            resumed_at: self.stops.iter().filter_map(|s| s.resumed_at).collect(),
            missing_records: &self.holes,
            started_at: self.started_at,
            expected_cycles: self.expected_cycles(),
            expected_from: self.expected.from,
            not_compared_cycles: self.not_compared_cycles,
            not_compared: &self.not_compared,
        }
    }

    /// The report as the lines `replay` prints, `what` naming the comparison.
    pub fn text(&self, what: &str) -> String {
        let mut out = String::new();
        let mut line = |text: String| {
            out.push_str(&text);
            out.push('\n');
        };
        let expected = &self.expected;
        let listed_all = self
            .not_compared
            .iter()
            .map(|(a, b)| b - a + 1)
            .sum::<u64>()
            == self.not_compared_cycles;
        line(format!(
            "{what}: {} cycles compared, {} mismatched",
            self.compared, self.mismatched_cycles
        ));
        if self.started_at > 0 {
            line(format!(
                "started at the controller snapshot of cycle {}",
                self.started_at
            ));
        }
        for stop in &self.stops {
            line(stop.sentence());
        }
        if let Some(holes) = &self.holes {
            let all = holes.first.iter().map(|(a, b)| b - a + 1).sum::<u64>() == holes.cycles;
            line(format!(
                "not compared for want of their {} records (lost; `anpid report` lists them): cycles {} ({} in all)",
                holes.record,
                ranges_text(&holes.first, all),
                holes.cycles
            ));
        }
        if let Some(m) = &self.first_mismatch {
            line(format!(
                "first mismatch: cycle {} {}: logged {:e} (0x{:016x}), recomputed {:e} (0x{:016x})",
                m.cycle,
                m.field,
                m.logged,
                m.logged.to_bits(),
                m.recomputed,
                m.recomputed.to_bits()
            ));
        }
        if expected.from == "plant" && expected.cycles < expected.planned {
            let ended = match &expected.plant_end {
                Some(end) if !end.is_completed() => format!("ended `{end}`"),
                _ => "stopped".to_owned(),
            };
            line(format!(
                "note: the run {ended} after {} of its {} planned cycles (the plant's count, in the log's summary); the check covers the cycles it ran",
                expected.cycles, expected.planned
            ));
        } else if expected.from == "last_record" {
            line(format!(
                "note: the plant's end marker never reached the logger (the plant died, or stopped before the logger connected): the check covers the {} cycles up to the log's last record",
                expected.cycles
            ));
        } else if expected.from == "plan" && self.is_complete() {
            line(format!(
                "note: the log {}, but it holds every cycle the check covers",
                if expected.has_summary {
                    "has no count of the plant's (the logger was stopped before the plant's end marker reached it)"
                } else {
                    "has no summary (the run did not finish its log)"
                }
            ));
        }
        let not_compared = format!(
            "{} of the {} cycles {} were not compared ({})",
            self.not_compared_cycles,
            self.expected_cycles(),
            if self.first == 0 && self.end == expected.cycles {
                "the log should hold"
            } else {
                "of the slice"
            },
            ranges_text(&self.not_compared, listed_all)
        );
        match (self.is_complete(), self.first_mismatch.is_some()) {
            (true, false) if self.compared > 0 => line("bit-exact".to_owned()),
            (true, false) => line("nothing to compare".to_owned()),
            (true, true) => {}
            (false, false) if self.compared > 0 => line(format!(
                "INCOMPLETE: the {} cycles compared are bit-exact, but {not_compared}",
                self.compared
            )),
            (false, false) => line(format!("INCOMPLETE: nothing was compared: {not_compared}")),
            (false, true) => line(format!("INCOMPLETE as well: {not_compared}")),
        }
        out
    }
}

/// A run's tracking as `--what-if` compares it.
#[derive(Debug, Serialize)]
pub struct WhatIfTracking {
    pub x: AxisMetrics,
    pub y: AxisMetrics,
    pub samples: u64,
}

#[derive(Debug, Serialize)]
pub struct WhatIfSide {
    pub controller: ControllerKind,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overrides: Option<Vec<String>>,
    pub tracking: Option<WhatIfTracking>,
}

/// `replay --what-if`: the logged run and the changed one.
#[derive(Debug, Serialize)]
pub struct WhatIfReport {
    pub logged: WhatIfSide,
    pub what_if: WhatIfSide,
    #[serde(skip)]
    metrics: [Option<TrackingMetrics>; 2],
}

impl WhatIfReport {
    pub fn new(
        logged: (ControllerKind, Option<TrackingMetrics>),
        what_if: (ControllerKind, Option<TrackingMetrics>),
        overrides: &[String],
    ) -> Self {
        let tracking = |m: &Option<TrackingMetrics>| {
            m.map(|m| WhatIfTracking {
                x: m.x,
                y: m.y,
                samples: m.samples,
            })
        };
        Self {
            logged: WhatIfSide {
                controller: logged.0,
                overrides: None,
                tracking: tracking(&logged.1),
            },
            what_if: WhatIfSide {
                controller: what_if.0,
                overrides: Some(overrides.to_vec()),
                tracking: tracking(&what_if.1),
            },
            metrics: [logged.1, what_if.1],
        }
    }

    /// The two runs side by side, as `replay --what-if` prints them.
    pub fn text(&self) -> String {
        let mut out = format!("{:<28} {:>14} {:>14}\n", "", "logged", "what-if");
        out.push_str(&format!(
            "{:<28} {:>14} {:>14}\n",
            "controller",
            self.logged.controller.to_string(),
            self.what_if.controller.to_string()
        ));
        let [logged, changed] = &self.metrics;
        type Pick = fn(&TrackingMetrics) -> f64;
        let rows: [(&str, Pick); 4] = [
            ("MA x (m)", |m| m.x.ma),
            ("MA y (m)", |m| m.y.ma),
            ("RMS x (m)", |m| m.x.rms),
            ("RMS y (m)", |m| m.y.rms),
        ];
        for (name, pick) in rows {
            let cell = |m: &Option<TrackingMetrics>| {
                m.as_ref()
                    .map_or_else(|| "-".to_owned(), |m| format!("{:.6e}", pick(m)))
            };
            out.push_str(&format!(
                "{name:<28} {:>14} {:>14}\n",
                cell(logged),
                cell(changed)
            ));
        }
        if let Some(overrides) = self.what_if.overrides.as_ref().filter(|o| !o.is_empty()) {
            out.push_str(&format!("what-if changes: {}\n", overrides.join(", ")));
        }
        out
    }
}

/// A `--what-if` with no tracking to compare (exit code 2): the logged run or the changed one
/// ends before its metric window starts.
#[derive(Debug, thiserror::Error)]
pub enum WhatIfWindowError {
    #[error(
        "{log}: {empty}: --what-if compares tracking over that window, so this run has none to \
         compare"
    )]
    Logged { log: String, empty: EmptyWindow },
    #[error(
        "the what-if run ({overrides}): {empty}: --what-if compares tracking over that window, \
         so set metrics.window_start_s within run.duration_s"
    )]
    Changed {
        overrides: String,
        empty: EmptyWindow,
    },
}

/// Both columns are tracking over the metric window: a run shorter than its window has none
/// to compare (as `budget` refuses it). `logged` is the log's configuration (read from `log`),
/// `changed` the what-if run's with `overrides`.
pub fn check_what_if_windows(
    log: &std::path::Path,
    logged: &Config,
    changed: &Config,
    overrides: &[String],
) -> Result<(), WhatIfWindowError> {
    check_tracking_window(logged).map_err(|empty| WhatIfWindowError::Logged {
        log: log.display().to_string(),
        empty,
    })?;
    check_tracking_window(changed).map_err(|empty| WhatIfWindowError::Changed {
        overrides: overrides.join(", "),
        empty,
    })
}
