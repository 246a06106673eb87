//! What `anpid report` makes of a [`LogReport`] besides its JSON (the report itself is
//! `Serialize`): the text, and the per-cycle series as CSV written while the log streams past
//! the analysis.

use std::fmt;
use std::fs::File;
use std::path::{Path, PathBuf};

use crate::analysis::log_report::{LogReport, ReportError, analyse};
use crate::log::{CycleRange, CycleRecords, LogStream, LoggedCycle, columns};
use crate::platform::latency::percentile_table;

/// Why the CSV series could not be written.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    #[error("cannot create CSV file {}", path.display())]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write CSV file {}", path.display())]
    Header {
        path: PathBuf,
        #[source]
        source: csv::Error,
    },
    #[error("cannot write CSV file {}", path.display())]
    Flush {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// `report --csv FILE`: one row per cycle that has a plant state, the columns of
/// [`columns::header`].
pub struct CsvSeries {
    path: PathBuf,
    out: csv::Writer<File>,
    row: Vec<String>,
}

impl CsvSeries {
    /// Creates `path` and writes the header.
    pub fn create(path: &Path) -> Result<Self, CsvError> {
        let file = File::create(path).map_err(|source| CsvError::Create {
            path: path.to_owned(),
            source,
        })?;
        let mut out = csv::Writer::from_writer(file);
        out.write_record(columns::header())
            .map_err(|source| CsvError::Header {
                path: path.to_owned(),
                source,
            })?;
        Ok(Self {
            path: path.to_owned(),
            out,
            row: Vec::new(),
        })
    }

    fn write(&mut self, group: &CycleRecords) -> Result<(), csv::Error> {
        match joined_cycle(group) {
            Some(cycle) => {
                columns::row(&cycle, &mut self.row);
                self.out.write_record(self.row.iter())
            }
            None => Ok(()),
        }
    }

    /// Flushes what is buffered: the file is complete only after this.
    pub fn finish(mut self) -> Result<(), CsvError> {
        self.out.flush().map_err(|source| CsvError::Flush {
            path: self.path,
            source,
        })
    }
}

/// The cycle of a group as `LogContents::cycles` joins it: None without a plant state.
fn joined_cycle(group: &CycleRecords) -> Option<LoggedCycle> {
    let state = group.state.as_ref()?;
    let k = state.sample.cycle;
    Some(crate::log::join_cycle(
        state,
        group.command.as_ref().filter(|c| c.cycle == k),
        group.timing.as_ref().filter(|t| t.cycle == k),
    ))
}

/// [`analyse`], each cycle's group also written to `csv` (when given) and then handed to
/// `also` (a plot collector): one pass over the log for all of them.
pub fn analyse_with_outputs(
    log: &mut LogStream,
    range: CycleRange,
    mut csv: Option<&mut CsvSeries>,
    mut also: impl FnMut(&CycleRecords),
) -> Result<LogReport, ReportError> {
    let mut visit = |group: &CycleRecords| -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        if let Some(csv) = csv.as_mut() {
            csv.write(group)?;
        }
        also(group);
        Ok(())
    };
    analyse(log, range, &mut visit)
}

/// The text of `anpid report` for `report`, the analysis of `log`.
pub fn text<'a>(log: &'a LogStream, report: &'a LogReport) -> impl fmt::Display + 'a {
    ReportText { log, report }
}

struct ReportText<'a> {
    log: &'a LogStream,
    report: &'a LogReport,
}

impl fmt::Display for ReportText<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (log, report) = (self.log, self.report);
        writeln!(
            f,
            "{}: {} with {}, {} cycles expected, {} messages",
            log.path().display(),
            report.scenario,
            report.controller,
            report.expected_cycles,
            report.messages
        )?;
        if let Some(load) = log.metadata.get(crate::log::metadata::LOAD) {
            let field = |key: &str| load.get(key).map_or("?", String::as_str);
            writeln!(
                f,
                "under load: {} (stress-ng {})",
                field("spec"),
                field("version")
            )?;
        }
        if let Some((first, last)) = report.slice {
            writeln!(
                f,
                "slice: cycles {first}..={last} (the run's stored summaries and histograms cover the whole run and are not compared)"
            )?;
        }
        if let Some(build) = log.metadata.get("build") {
            let field = |key: &str| build.get(key).map_or("?", String::as_str);
            writeln!(
                f,
                "written by anpid {} ({}, {})",
                field("version"),
                field("git_revision"),
                field("profile")
            )?;
        }
        match &report.tracking {
            Some(m) => writeln!(f, "{m}")?,
            None => writeln!(f, "tracking: no logged command inside the metric window")?,
        }
        writeln!(
            f,
            "deadline misses: {} (hold {}, zero {}), late torques discarded: {}{}",
            report.deadline_misses,
            report.fallback_hold,
            report.fallback_zero,
            report.late_discarded,
            if report.late_applied > 0 {
                format!(", applied: {} (each from its arrival)", report.late_applied)
            } else {
                String::new()
            }
        )?;
        channels(f, report)?;
        if let Some(remote) = &log.config.run.remote {
            writeln!(
                f,
                "{}",
                crate::analysis::run_report::remote_clock_note(remote)
            )?;
        }
        if let Some(check) = &report.clock_check {
            for line in crate::analysis::run_report::clock_check_lines(check) {
                writeln!(f, "{line}")?;
            }
        }
        latency(f, report)?;
        verdicts(f, report)?;
        ending(f, report)
    }
}

fn channels(f: &mut fmt::Formatter<'_>, report: &LogReport) -> fmt::Result {
    writeln!(f, "records per channel:")?;
    for channel in &report.channels {
        write!(
            f,
            "  {:<22} {:>10} present, {:>8} missing, {:>6} duplicated",
            channel.topic, channel.present, channel.missing, channel.duplicates
        )?;
        if channel.never_sent > 0 {
            write!(
                f,
                ", {} never sent by the controller (not lost)",
                channel.never_sent
            )?;
        }
        if channel.first_gaps.is_empty() {
            writeln!(f)?;
        } else {
            let gaps: Vec<String> = channel
                .first_gaps
                .iter()
                .map(|(a, b)| {
                    if a == b {
                        a.to_string()
                    } else {
                        format!("{a}-{b}")
                    }
                })
                .collect();
            writeln!(f, "  (gaps: {})", gaps.join(", "))?;
        }
    }
    Ok(())
}

fn latency(f: &mut fmt::Formatter<'_>, report: &LogReport) -> fmt::Result {
    writeln!(f, "latency recomputed from the per-cycle stamps (µs):")?;
    write!(f, "{}", percentile_table(&report.recomputed_latency))?;
    let worst: Vec<String> = report
        .latency
        .iter()
        .filter_map(|check| {
            check.worst.map(|w| {
                format!(
                    "{} {:.1} µs at cycle {} ({:.3} s)",
                    check.stage, w.value_us, w.cycle, w.at_s
                )
            })
        })
        .collect();
    if !worst.is_empty() {
        writeln!(f, "worst cycle per stage: {}", worst.join("; "))?;
    }
    if let Some(covered) = report.stored_summaries_cover {
        writeln!(
            f,
            "the stored latency summaries cover cycles 0..{covered} only (the log was cut short): compared over those"
        )?;
    }
    if report.latency_consistent {
        writeln!(f, "stored latency histograms agree with the stamps")?;
    } else {
        for check in report.latency.iter().filter(|c| !c.consistent) {
            writeln!(
                f,
                "MISMATCH {}: recomputed {:?}, stored {:?}, stored .hgrm count {:?}",
                check.stage, check.recomputed, check.stored, check.stored_hgrm_count
            )?;
        }
    }
    Ok(())
}

fn verdicts(f: &mut fmt::Formatter<'_>, report: &LogReport) -> fmt::Result {
    let v = &report.verdicts;
    writeln!(
        f,
        "verdicts recomputed from the stamps: {} checked, {} disagree{}",
        v.checked,
        v.disagreements,
        if v.resynchronised_at.is_empty() {
            String::new()
        } else {
            format!(
                " (records missing before cycles {:?}: the history there was taken as logged)",
                v.resynchronised_at
            )
        }
    )?;
    if let Some(first) = &v.first_disagreement {
        writeln!(
            f,
            "VERDICT MISMATCH at cycle {}: {} logged {}, recomputed {} (scheduled {} ns, wake {} ns, deadline {:?} ns, torque received {:?} ns, wait ended {} ns)",
            first.cycle,
            first.field,
            first.logged,
            first.recomputed,
            first.scheduled_ns,
            first.wake_ns,
            first.deadline_ns,
            first.torque_received_ns,
            first.wait_end_ns
        )?;
    }
    if v.late_records_missing > 0 {
        writeln!(f, "late-torque records missing: {}", v.late_records_missing)?;
    }
    Ok(())
}

fn ending(f: &mut fmt::Formatter<'_>, report: &LogReport) -> fmt::Result {
    let c = &report.counters;
    match (c.compared, c.agree) {
        (true, true) => writeln!(f, "the run's counters agree with the stamps")?,
        (true, false) => writeln!(
            f,
            "COUNTER MISMATCH: the log's summary says {:?}, the stamps say {:?}",
            c.summary, c.recomputed
        )?,
        (false, _) => writeln!(
            f,
            "the run's counters were not compared (records lost, or no summary)"
        )?,
    }
    match &report.plant_end {
        Some(end) if end.is_completed() && report.run_completed => {
            writeln!(f, "the run completed its plan")?
        }
        Some(end) => writeln!(
            f,
            "the run did NOT complete its plan: it ended with `{end}` after {} cycles",
            report.expected_cycles
        )?,
        None => writeln!(f, "the log has no summary: the run did not finish its log")?,
    }
    writeln!(
        f,
        "log: {}",
        if report.ok() {
            "ok"
        } else if !report.complete() {
            "INCOMPLETE"
        } else if !report.consistent() {
            "INCONSISTENT"
        } else {
            "the run failed"
        }
    )
}
