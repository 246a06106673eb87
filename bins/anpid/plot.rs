//! `anpid report --plot`: PNG figures of a logged run.

use std::path::Path;

use anyhow::Context;

use anpid::analysis::log_report::LogReport;
use anpid::log::LogStream;
use anpid::platform::latency::{PercentileSummary, Stage};
use anpid::tools::plot::{FloorCurve, PlotCollector};

/// The floor measured by `anpid run --baseline`, from the `report.json` beside the log.
fn floor_beside(log: &Path) -> Vec<FloorCurve> {
    let Some(report) = log
        .parent()
        .map(|dir| dir.join("report.json"))
        .and_then(|path| std::fs::read_to_string(path).ok())
        .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
    else {
        return Vec::new();
    };
    let baseline = &report["baseline"];
    let summary = |key: &str| -> Option<PercentileSummary> {
        serde_json::from_value(baseline.get(key)?.clone()).ok()
    };
    let mut curves = Vec::new();
    if let Some(summary) = summary("timer_wake_late_us") {
        curves.push(FloorCurve {
            stage: Stage::WakeLate,
            label: "wake_late floor (timer, baseline)".to_owned(),
            summary,
        });
    }
    if let Some(summary) = summary("pingpong_round_trip_us") {
        curves.push(FloorCurve {
            stage: Stage::RoundTrip,
            label: "round_trip floor (ping-pong, baseline)".to_owned(),
            summary,
        });
    }
    curves
}

pub fn write_plots(
    log: &LogStream,
    plots: &PlotCollector,
    report: &LogReport,
    dir: &Path,
) -> anyhow::Result<()> {
    let floor = floor_beside(log.path());
    let written = plots
        .write(report, &floor, dir)
        .with_context(|| format!("cannot plot {}", log.path().display()))?;
    for path in written {
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
