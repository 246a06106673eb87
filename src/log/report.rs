//! `anpid report`'s analysis of a log: tracking metrics, lost records per channel, deadline
//! misses, and latency percentiles recomputed from the per-cycle stamps and checked against
//! the histograms the run stored.

use serde::Serialize;

use super::replay::logged_tracking;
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

/// The analysis of one log.
#[derive(Debug, Clone, Serialize)]
pub struct LogReport {
    pub scenario: String,
    pub controller: String,
    /// Cycles the run should have logged (the summary's count, else the last cycle + 1).
    pub expected_cycles: u64,
    pub tracking: Option<TrackingMetrics>,
    pub deadline_misses: u64,
    pub fallback_hold: u64,
    pub fallback_zero: u64,
    pub late_discarded: u32,
    pub channels: Vec<ChannelGaps>,
    pub latency: Vec<StageCheck>,
    pub latency_consistent: bool,
    #[serde(skip)]
    pub recomputed_latency: LatencyHistograms,
}

/// Why a log could not be analysed.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("latency summary at t = {t} s, stage {stage}: {source}")]
    Histogram {
        t: f64,
        stage: String,
        #[source]
        source: crate::latency::DecodeError,
    },
}

/// The `Total count` of a `.hgrm` footer.
fn hgrm_total_count(text: &str) -> Option<u64> {
    let line = text.lines().find(|line| line.contains("Total count"))?;
    let value = line.split('=').nth(2)?;
    value.trim().trim_end_matches(']').trim().parse().ok()
}

pub fn analyse(log: &LogContents) -> Result<LogReport, ReportError> {
    let last_cycle = log.states.last().map(|s| s.sample.cycle);
    let expected_cycles = log
        .summary()
        .and_then(|summary| summary.get("cycles"))
        .and_then(|cycles| cycles.parse().ok())
        .or(last_cycle.map(|k| k + 1))
        .unwrap_or(0);

    let mut recomputed = LatencyHistograms::new();
    let mut deadline_misses = 0;
    let mut late_discarded = 0;
    for timing in &log.timing {
        recomputed.record_cycle(&timing.stamps);
        deadline_misses += u64::from(timing.deadline_missed);
        late_discarded = late_discarded.max(timing.late_discarded);
    }
    let count_source = |source| {
        log.states
            .iter()
            .filter(|s| s.actuation.source == source)
            .count() as u64
    };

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
    let latency: Vec<StageCheck> = Stage::ALL
        .iter()
        .zip(&stored)
        .map(|(&stage, stored)| {
            let recomputed_summary = recomputed.summary(stage);
            let stored_summary = stored.as_ref().map(PercentileSummary::of);
            let stored_hgrm_count = log
                .attachment(&format!("latency/{}.hgrm", stage.name()))
                .and_then(|a| std::str::from_utf8(&a.data).ok())
                .and_then(hgrm_total_count);
            let consistent = stored_summary.is_none_or(|s| s == recomputed_summary)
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

    Ok(LogReport {
        scenario: log.config.run.scenario.clone(),
        controller: log.config.run.controller.to_string(),
        expected_cycles,
        tracking: logged_tracking(log),
        deadline_misses,
        fallback_hold: count_source(TorqueSource::Hold),
        fallback_zero: count_source(TorqueSource::Zero),
        late_discarded,
        channels: vec![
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
        ],
        latency_consistent: latency.iter().all(|check| check.consistent),
        latency,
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
