//! `anpid report`'s analysis of a log: tracking metrics, lost records per channel, deadline
//! misses, and latency percentiles recomputed from the per-cycle stamps and checked against
//! the histograms the run stored.

use serde::Serialize;

use super::replay::logged_tracking;
use super::verify::{VerdictCheck, VerdictTotals, check_verdicts};
use super::{LogContents, topic};
use crate::cycle::TorqueSource;
use crate::latency::{
    LatencyHistograms, PercentileSummary, Stage, add_clamped, decode_v2_deflate,
    new_latency_histogram,
};
use crate::metrics::TrackingMetrics;

/// How many gap ranges a channel report lists.
const LISTED_GAPS: usize = 10;

/// Records missing from one per-cycle channel.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ChannelGaps {
    pub topic: &'static str,
    pub present: u64,
    pub missing: u64,
    pub duplicates: u64,
    /// The first missing ranges, inclusive.
    pub first_gaps: Vec<(u64, u64)>,
}

fn channel_gaps(
    topic: &'static str,
    cycles: impl Iterator<Item = u64>,
    expected: u64,
) -> ChannelGaps {
    let mut gaps = ChannelGaps {
        topic,
        present: 0,
        missing: 0,
        duplicates: 0,
        first_gaps: Vec::new(),
    };
    let mut next_expected = 0u64;
    let mut previous: Option<u64> = None;
    for cycle in cycles {
        if previous == Some(cycle) {
            gaps.duplicates += 1;
            continue;
        }
        previous = Some(cycle);
        gaps.present += 1;
        if cycle > next_expected {
            gaps.missing += cycle - next_expected;
            if gaps.first_gaps.len() < LISTED_GAPS {
                gaps.first_gaps.push((next_expected, cycle - 1));
            }
        }
        next_expected = cycle + 1;
    }
    if expected > next_expected {
        gaps.missing += expected - next_expected;
        if gaps.first_gaps.len() < LISTED_GAPS {
            gaps.first_gaps.push((next_expected, expected - 1));
        }
    }
    gaps
}

/// One stage: percentiles recomputed from the stamps beside those stored in the log.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageCheck {
    pub stage: &'static str,
    pub recomputed: PercentileSummary,
    /// Merged `/latency/summary` intervals; None when the log has none (in-process runs).
    pub stored: Option<PercentileSummary>,
    /// Sample count of the stored whole-run `.hgrm`, when present.
    pub stored_hgrm_count: Option<u64>,
    pub consistent: bool,
}

/// The run's counters as the log's summary states them, beside the same counters recomputed
/// from the stamps; compared only when no record was lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct CounterCheck {
    pub compared: bool,
    pub agree: bool,
    pub summary: Option<VerdictTotals>,
    pub recomputed: VerdictTotals,
}

/// The analysis of one log.
#[derive(Debug, Clone, Serialize)]
pub struct LogReport {
    pub scenario: String,
    pub controller: String,
    /// Cycles the run should have logged: the plant's count from its end marker when the log
    /// has it, else the configuration's plan.
    pub expected_cycles: u64,
    /// Where `expected_cycles` came from: `plant` or `plan`.
    pub expected_from: &'static str,
    pub tracking: Option<TrackingMetrics>,
    pub deadline_misses: u64,
    pub fallback_hold: u64,
    pub fallback_zero: u64,
    pub late_discarded: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
    pub channels: Vec<ChannelGaps>,
    /// Every logged record missing: a gap on a per-cycle channel or in the late torques.
    pub lost_records: u64,
    pub latency: Vec<StageCheck>,
    pub latency_consistent: bool,
    /// The stored latency summaries cover only the cycles before this one (a log cut short);
    /// they were compared with the stamps of those cycles.
    pub stored_summaries_cover: Option<u64>,
    /// The run carried out its plan: the plant completed every planned cycle and said so.
    pub run_completed: bool,
    /// How the plant ended the run, as the log's summary says (`completed`, `diverged`,
    /// `controller_lost`…; None when the log has no summary).
    pub plant_end: Option<String>,
    /// Every logged verdict recomputed from the stamps.
    pub verdicts: VerdictCheck,
    pub counters: CounterCheck,
    #[serde(skip)]
    pub recomputed_latency: LatencyHistograms,
}

impl LogReport {
    /// Everything the log claims is supported by what it holds, and nothing is missing.
    pub fn consistent(&self) -> bool {
        self.latency_consistent && self.verdicts.agrees() && self.counters.agree
    }

    pub fn complete(&self) -> bool {
        self.lost_records == 0
    }

    /// The log is complete, consistent, and the run it holds carried out its plan.
    pub fn ok(&self) -> bool {
        self.complete() && self.consistent() && self.run_completed
    }
}

/// Why a log could not be analysed.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("latency summary at t = {t} s, stage {stage}")]
    Histogram {
        t: f64,
        stage: String,
        #[source]
        source: crate::latency::DecodeError,
    },
    #[error("{path} holds no cycle records: there is nothing to analyse")]
    NoCycles { path: std::path::PathBuf },
}

/// The `Total count` of a `.hgrm` footer.
fn hgrm_total_count(text: &str) -> Option<u64> {
    let line = text.lines().find(|line| line.contains("Total count"))?;
    let value = line.split('=').nth(2)?;
    value.trim().trim_end_matches(']').trim().parse().ok()
}

fn summary_number(log: &LogContents, key: &str) -> Option<u64> {
    log.summary()
        .and_then(|summary| summary.get(key))
        .and_then(|value| value.parse().ok())
}

pub fn analyse(log: &LogContents) -> Result<LogReport, ReportError> {
    if log.timing.is_empty() && log.states.is_empty() {
        return Err(ReportError::NoCycles {
            path: log.path.clone(),
        });
    }
    let (expected_cycles, expected_from) = match summary_number(log, "cycles_completed") {
        Some(completed) => (completed, "plant"),
        None => (log.config.cycles(), "plan"),
    };

    let mut recomputed = LatencyHistograms::new();
    let mut deadline_misses = 0;
    let mut late_discarded = 0;
    let mut late_applied = 0;
    let mut skipped_ticks = 0;
    for timing in &log.timing {
        recomputed.record_cycle(&timing.stamps);
        deadline_misses += u64::from(timing.verdict.verdict.is_miss());
        late_discarded += u64::from(timing.verdict.late_discarded);
        late_applied += u64::from(timing.verdict.late_applied);
        skipped_ticks += timing.verdict.skipped_ticks;
    }
    let count_source = |source| {
        log.states
            .iter()
            .filter(|s| s.actuation.source == source)
            .count() as u64
    };
    let verdicts = check_verdicts(log);

    let mut stored: Vec<Option<hdrhistogram::Histogram<u64>>> = vec![None; Stage::ALL.len()];
    for summary in &log.latency_summaries {
        for stage_latency in &summary.stages {
            let Some(index) = Stage::ALL
                .iter()
                .position(|stage| stage.name() == stage_latency.name)
            else {
                continue;
            };
            let interval = decode_v2_deflate(&stage_latency.hdr_v2_deflate).map_err(|source| {
                ReportError::Histogram {
                    t: summary.t,
                    stage: stage_latency.name.clone(),
                    source,
                }
            })?;
            add_clamped(
                stored[index].get_or_insert_with(new_latency_histogram),
                &interval,
            );
        }
    }
    // The stored interval summaries cover the cycles before the last one's end; a log cut short
    // (and recovered) has fewer than its stamps: compare only what they cover.
    let covered = log
        .latency_summaries
        .last()
        .map(|last| (last.t / log.config.run.ts_s).round() as u64);
    let mut covered_recomputed = LatencyHistograms::new();
    for timing in &log.timing {
        if covered.is_some_and(|covered| timing.cycle < covered) {
            covered_recomputed.record_cycle(&timing.stamps);
        }
    }
    let stored_summaries_cover = covered.filter(|&covered| {
        log.timing
            .last()
            .is_some_and(|last| last.cycle + 1 > covered)
    });
    let latency: Vec<StageCheck> = Stage::ALL
        .iter()
        .zip(&stored)
        .map(|(&stage, stored)| {
            let recomputed_summary = recomputed.summary(stage);
            let covered_summary = covered_recomputed.summary(stage);
            let stored_summary = stored.as_ref().map(PercentileSummary::of);
            let stored_hgrm_count = log
                .attachment(&format!("latency/{}.hgrm", stage.name()))
                .and_then(|a| std::str::from_utf8(&a.data).ok())
                .and_then(hgrm_total_count);
            let consistent = stored_summary.is_none_or(|s| s == covered_summary)
                && stored_hgrm_count.is_none_or(|count| count == recomputed_summary.count);
            StageCheck {
                stage: stage.name(),
                recomputed: recomputed_summary,
                stored: stored_summary,
                stored_hgrm_count,
                consistent,
            }
        })
        .collect();

    let channels = vec![
        channel_gaps(
            topic::PLANT_STATE,
            log.states.iter().map(|s| s.sample.cycle),
            expected_cycles,
        ),
        channel_gaps(
            topic::CONTROLLER_COMMAND,
            log.commands.iter().map(|c| c.cycle),
            expected_cycles,
        ),
        channel_gaps(
            topic::CYCLE_TIMING,
            log.timing.iter().map(|t| t.cycle),
            expected_cycles,
        ),
    ];
    let lost_records =
        channels.iter().map(|c| c.missing).sum::<u64>() + verdicts.late_records_missing;
    let summary = match (
        summary_number(log, "deadline_misses"),
        summary_number(log, "late_discarded"),
        summary_number(log, "late_applied"),
        summary_number(log, "skipped_ticks"),
    ) {
        (Some(deadline_misses), Some(late_discarded), late_applied, Some(skipped_ticks)) => {
            Some(VerdictTotals {
                deadline_misses,
                late_discarded,
                late_applied: late_applied.unwrap_or(0),
                skipped_ticks,
            })
        }
        _ => None,
    };
    let compared = lost_records == 0 && summary.is_some();
    let counters = CounterCheck {
        compared,
        agree: !compared || summary == Some(verdicts.recomputed),
        summary,
        recomputed: verdicts.recomputed,
    };

    let plant_end = log
        .summary()
        .and_then(|summary| summary.get("plant_end"))
        .cloned();
    let run_completed = summary_number(log, "cycles_completed") == Some(log.config.cycles())
        && plant_end.as_deref().is_none_or(|end| end == "completed");
    Ok(LogReport {
        run_completed,
        plant_end,
        scenario: log.config.run.scenario.clone(),
        controller: log.config.run.controller.to_string(),
        expected_cycles,
        expected_from,
        tracking: logged_tracking(log),
        deadline_misses,
        fallback_hold: count_source(TorqueSource::Hold),
        fallback_zero: count_source(TorqueSource::Zero),
        late_discarded,
        late_applied,
        skipped_ticks,
        channels,
        lost_records,
        latency_consistent: latency.iter().all(|check| check.consistent),
        latency,
        stored_summaries_cover,
        verdicts,
        counters,
        recomputed_latency: recomputed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_are_listed_as_inclusive_ranges() {
        let gaps = channel_gaps("t", [0, 1, 4, 4, 5, 8].into_iter(), 10);
        assert_eq!(gaps.present, 5);
        assert_eq!(gaps.duplicates, 1);
        assert_eq!(gaps.missing, 2 + 2 + 1);
        assert_eq!(gaps.first_gaps, vec![(2, 3), (6, 7), (9, 9)]);
    }

    #[test]
    fn hgrm_footer_count_is_parsed() {
        let text = "#[Max     =        1.000, Total count    =           42]\n";
        assert_eq!(hgrm_total_count(text), Some(42));
    }
}
