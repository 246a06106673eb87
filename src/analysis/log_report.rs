//! `anpid report`'s analysis of a log: tracking metrics, lost records per channel, deadline
//! misses, and latency percentiles recomputed from the per-cycle stamps and checked against
//! the histograms the run stored.

use serde::Serialize;

use crate::analysis::verify::{VerdictCheck, VerdictChecker, VerdictTotals};
use crate::log::{CycleRange, CycleRecords, LogReadError, LogStream, topic};
use crate::model::metrics::TrackingMetrics;
use crate::platform::latency::{
    LatencyHistograms, PercentileSummary, PreviousWake, Stage, StageSample, add_clamped,
    decode_v2_deflate, late_arrival_samples, new_latency_histogram, stage_sample,
};
use crate::timing::clock_drift::{self, ClockCheck, ResidualTrack};
use crate::timing::cycle::TorqueSource;
use crate::wire::CycleStamps;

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
    /// Commands the controller never sent (`/controller/command` only): cycles without a
    /// command whose plant took none, on time or late. Not lost: there was nothing to log.
    pub never_sent: u64,
}

/// Counts one channel's records as they stream past, in cycle order.
struct GapCounter {
    gaps: ChannelGaps,
    next_expected: u64,
}

impl GapCounter {
    fn new(topic: &'static str, first: u64) -> Self {
        Self {
            gaps: ChannelGaps {
                topic,
                present: 0,
                missing: 0,
                duplicates: 0,
                first_gaps: Vec::new(),
                never_sent: 0,
            },
            next_expected: first,
        }
    }

    fn feed(&mut self, cycle: u64, duplicates: u64) {
        let gaps = &mut self.gaps;
        gaps.duplicates += duplicates;
        gaps.present += 1;
        if cycle > self.next_expected {
            gaps.missing += cycle - self.next_expected;
            if gaps.first_gaps.len() < LISTED_GAPS {
                gaps.first_gaps.push((self.next_expected, cycle - 1));
            }
        }
        self.next_expected = cycle + 1;
    }

    /// The gaps, with everything from the last record to `end` (exclusive) missing.
    fn finish(mut self, end: u64) -> ChannelGaps {
        let gaps = &mut self.gaps;
        if end > self.next_expected {
            gaps.missing += end - self.next_expected;
            if gaps.first_gaps.len() < LISTED_GAPS {
                gaps.first_gaps.push((self.next_expected, end - 1));
            }
        }
        self.gaps
    }
}

/// Which missing commands were lost: a cycle without its command lost it only when the
/// command existed, and the plant's own records say so: it took the command on time (the
/// cycle's timing record has a receive stamp) or late (a later cycle's late-torque record names
/// it). A cycle whose timing record is missing too counts as lost (nothing says the command was
/// not sent). What remains is a command the controller never sent (it was stopped, dead, or
/// skipped the state), not a record the log lost. The one rule of the logger's count and of
/// the log's analysis.
#[derive(Debug, Default)]
pub struct CommandLoss {
    pub lost: u64,
    /// The first lost ranges, inclusive, in the order found.
    pub first_lost: Vec<(u64, u64)>,
    /// Cycles without a command whose plant took none so far, as inclusive ranges by start:
    /// a later late-torque record can still show that the command was sent.
    unseen: std::collections::BTreeMap<u64, u64>,
}

impl CommandLoss {
    /// The commands of `first..=last` are lost.
    pub fn lose(&mut self, first: u64, last: u64) {
        self.lost += last - first + 1;
        let listed = self.first_lost.len();
        match self.first_lost.last_mut() {
            Some((_, end)) if *end + 1 == first => *end = last,
            _ if listed < LISTED_GAPS => self.first_lost.push((first, last)),
            _ => {}
        }
    }

    /// Cycle `cycle` has no command; `taken_on_time`: whether its timing record shows a torque
    /// received (None: no timing record either).
    pub fn without_command(&mut self, cycle: u64, taken_on_time: Option<bool>) {
        if taken_on_time != Some(false) {
            self.lose(cycle, cycle);
            return;
        }
        match self.unseen.last_entry() {
            Some(mut range) if *range.get() + 1 == cycle => *range.get_mut() = cycle,
            _ => {
                self.unseen.insert(cycle, cycle);
            }
        }
    }

    /// A late-torque record showed that the command of `cycle` was sent: if the cycle was
    /// counted without its command, the command was lost.
    pub fn sent_late(&mut self, cycle: u64) {
        let Some((&start, &end)) = self.unseen.range(..=cycle).next_back() else {
            return;
        };
        if end < cycle {
            return;
        }
        self.unseen.remove(&start);
        if start < cycle {
            self.unseen.insert(start, cycle - 1);
        }
        if cycle < end {
            self.unseen.insert(cycle + 1, end);
        }
        self.lose(cycle, cycle);
    }

    /// Commands the controller never sent.
    pub fn never_sent(&self) -> u64 {
        self.unseen.iter().map(|(start, end)| end - start + 1).sum()
    }
}

/// Counts the `/controller/command` records by [`CommandLoss`].
struct CommandCounter {
    gaps: ChannelGaps,
    next_cycle: u64,
    loss: CommandLoss,
}

impl CommandCounter {
    fn new(first: u64) -> Self {
        Self {
            gaps: GapCounter::new(topic::CONTROLLER_COMMAND, first).gaps,
            next_cycle: first,
            loss: CommandLoss::default(),
        }
    }

    /// One group of records, in cycle order.
    fn feed(&mut self, group: &CycleRecords) {
        for (late, _) in &group.late_torques {
            self.loss.sent_late(late.cycle);
        }
        if !group.has_cycle() {
            return;
        }
        let cycle = group.cycle;
        if cycle > self.next_cycle {
            // Nothing at all was logged of these cycles.
            self.loss.lose(self.next_cycle, cycle - 1);
        }
        if group.command.is_some() {
            self.gaps.present += 1;
            self.gaps.duplicates += group.duplicate_commands;
        } else {
            let taken = group
                .timing
                .as_ref()
                .map(|timing| timing.verdict.torque_received_ns.is_some());
            self.loss.without_command(cycle, taken);
        }
        self.next_cycle = self.next_cycle.max(cycle + 1);
    }

    fn finish(mut self, end: u64) -> ChannelGaps {
        if end > self.next_cycle {
            self.loss.lose(self.next_cycle, end - 1);
        }
        self.gaps.missing = self.loss.lost;
        self.gaps.never_sent = self.loss.never_sent();
        self.gaps.first_gaps = std::mem::take(&mut self.loss.first_lost);
        self.gaps.first_gaps.sort_unstable();
        self.gaps
    }
}

#[cfg(test)]
fn channel_gaps(
    topic: &'static str,
    cycles: impl Iterator<Item = u64>,
    expected: u64,
) -> ChannelGaps {
    let mut counter = GapCounter::new(topic, 0);
    let mut previous = None;
    for cycle in cycles {
        if previous == Some(cycle) {
            counter.gaps.duplicates += 1;
            continue;
        }
        previous = Some(cycle);
        counter.feed(cycle, 0);
    }
    counter.finish(expected)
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
    /// The cycle with this stage's largest value (the first of equals), exact rather than
    /// bucketed; None when the stage has no sample.
    pub worst: Option<WorstCycle>,
}

/// Where a stage's largest value happened.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WorstCycle {
    pub cycle: u64,
    pub value_us: f64,
    /// Time into the run: its scheduled instant minus the first logged cycle's, s.
    pub at_s: f64,
}

/// The worst cycle of every stage, from the stamps (the same stage formulas as the histograms).
#[derive(Debug, Default)]
struct WorstCycles {
    worst: [Option<(u64, u64, u64)>; Stage::ALL.len()],
    previous_wake: PreviousWake,
    first_scheduled_ns: Option<u64>,
}

impl WorstCycles {
    fn record(&mut self, cycle: u64, stamps: &CycleStamps) {
        let first = *self.first_scheduled_ns.get_or_insert(stamps.scheduled_ns);
        for stage in Stage::ALL {
            if let Some(StageSample::Value(value)) =
                stage_sample(stage, self.previous_wake.before(cycle), stamps)
            {
                let slot = &mut self.worst[stage.index()];
                if slot.is_none_or(|(_, worst, _)| value > worst) {
                    *slot = Some((cycle, value, stamps.scheduled_ns.saturating_sub(first)));
                }
            }
        }
        self.previous_wake.set(cycle, stamps.wake_ns);
    }

    /// The round trip and torque transfer a late torque carries for its own cycle
    /// ([`LatencyHistograms::record_late_arrival`]), placed in time by that cycle's state
    /// stamp (its wake, within µs of its tick).
    fn record_late(&mut self, late: &crate::timing::machine::LateTorque) {
        let (Some(first_arrival), Some(first)) = (late.first_arrival, self.first_scheduled_ns)
        else {
            return;
        };
        for (stage, sample) in late_arrival_samples(late).into_iter().flatten() {
            let StageSample::Value(value) = sample else {
                continue;
            };
            let slot = &mut self.worst[stage.index()];
            if slot.is_none_or(|(_, worst, _)| value > worst) {
                let at = first_arrival.state_published_ns.saturating_sub(first);
                *slot = Some((late.cycle, value, at));
            }
        }
    }

    fn of(&self, stage: Stage) -> Option<WorstCycle> {
        self.worst[stage.index()].map(|(cycle, value_ns, at_ns)| WorstCycle {
            cycle,
            value_us: value_ns as f64 / 1e3,
            at_s: at_ns as f64 / 1e9,
        })
    }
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
    /// Where `expected_cycles` came from: `plant` (its end marker), `last_record` (a finished
    /// log without the plant's end marker: the plant died, or never reached the logger) or
    /// `plan` (no summary, or no count in it). See [`ExpectedCycles`].
    ///
    /// [`ExpectedCycles`]: crate::analysis::replay::ExpectedCycles
    pub expected_from: &'static str,
    pub tracking: Option<TrackingMetrics>,
    pub deadline_misses: u64,
    pub fallback_hold: u64,
    pub fallback_zero: u64,
    pub late_discarded: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
    /// The per-cycle channels (state, command, timing), then `/controller/snapshot` when the
    /// log holds snapshots: a due cycle ([`crate::config::Config::snapshot_due`]) with a
    /// command but no snapshot is one missing (a controller that publishes none has none).
    pub channels: Vec<ChannelGaps>,
    /// Every logged record missing: a gap on a per-cycle channel, in the late torques or in
    /// the controller snapshots.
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
    pub plant_end: Option<crate::log::summaries::LoggedEnd>,
    /// Every logged verdict recomputed from the stamps.
    pub verdicts: VerdictCheck,
    /// The slice analysed (`--from-cycle/--to-cycle`, inclusive); None: the whole log. A slice
    /// is compared with nothing the run stored for the whole of it (summary counters, stored
    /// latency histograms).
    pub slice: Option<(u64, u64)>,
    /// Messages read (on every channel, inside the slice).
    pub messages: u64,
    pub counters: CounterCheck,
    #[serde(skip)]
    pub recomputed_latency: LatencyHistograms,
    /// Every cycle whose wake-up dropped grid ticks, from its stamps (what the RT throttle may
    /// explain, [`crate::config::layout::attribute_to_throttle`]).
    pub stalls: Vec<crate::config::layout::Stall>,
    /// A networked run's clock check: the connect offset held against the run's own cycles
    /// ([`crate::timing::clock_drift`]). None when the controller ran on the plant's machine.
    pub clock_check: Option<ClockCheck>,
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
        source: crate::platform::latency::DecodeError,
    },
    #[error("{path} holds no cycle records: there is nothing to analyse")]
    NoCycles { path: std::path::PathBuf },
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error("while analysing the records")]
    Visit(#[source] Box<dyn std::error::Error + Send + Sync>),
}

/// What [`analyse`] hands each group of records to, beside its own analysis (CSV, plots).
pub type Visitor<'a> =
    dyn FnMut(&CycleRecords) -> Result<(), Box<dyn std::error::Error + Send + Sync>> + 'a;

/// The `Total count` of a `.hgrm` footer.
fn hgrm_total_count(text: &str) -> Option<u64> {
    let line = text.lines().find(|line| line.contains("Total count"))?;
    let value = line.split('=').nth(2)?;
    value.trim().trim_end_matches(']').trim().parse().ok()
}

fn summary_number(stream: &LogStream, key: &str) -> Option<u64> {
    stream
        .run_summary()
        .and_then(|summary| summary.get(key))
        .and_then(|value| value.parse().ok())
}

/// Analyses the cycles of `range` in one streaming pass (memory flat in the log's length),
/// handing every group of records to `visit` as well.
pub fn analyse(
    stream: &mut LogStream,
    range: CycleRange,
    visit: &mut Visitor<'_>,
) -> Result<LogReport, ReportError> {
    let whole = range.is_all();
    let metadata = stream.metadata.clone();
    let mut last_cycle_seen: Option<u64> = None;
    let config = stream.config.clone();

    let mut recomputed = LatencyHistograms::new();
    // The stamps of the cycles the stored summaries cover (those before the last summary).
    let mut covered_recomputed = LatencyHistograms::new();
    let mut since_summary = LatencyHistograms::new();
    let mut worst = WorstCycles::default();
    let mut covered: Option<u64> = None;
    let mut last_timing_cycle: Option<u64> = None;
    let mut stored: Vec<Option<hdrhistogram::Histogram<u64>>> = vec![None; Stage::ALL.len()];
    let mut logged = VerdictTotals::default();
    let mut stalls = Vec::new();
    let (mut fallback_hold, mut fallback_zero) = (0, 0);
    let mut states = GapCounter::new(topic::PLANT_STATE, range.first);
    let mut commands = CommandCounter::new(range.first);
    let mut timings = GapCounter::new(topic::CYCLE_TIMING, range.first);
    let mut checker = VerdictChecker::new(&config, range.first);
    if let Some(before) = range.first.checked_sub(1) {
        for group in stream.records(CycleRange {
            first: before,
            last: before,
        }) {
            if let Some(timing) = group?.timing {
                checker.take_up_after(&timing.verdict);
            }
        }
    }
    let mut window = crate::sim::tracking_window(&config);
    let mut snapshots = (stream.channel_messages(topic::CONTROLLER_SNAPSHOT) > 0)
        .then(|| GapCounter::new(topic::CONTROLLER_SNAPSHOT, range.first).gaps);
    let mut clock_track = config.run.remote.as_ref().map(|remote| {
        ResidualTrack::new(clock_drift::WINDOW_NS, remote.clock_offset_uncertainty_ns)
    });
    let mut any_cycle = false;
    let mut records = stream.records(range);
    for group in records.by_ref() {
        let group = group?;
        if group.has_cycle() {
            last_cycle_seen = last_cycle_seen.max(Some(group.cycle));
        }
        for summary in &group.latency_summaries {
            if !whole {
                break;
            }
            for stage_latency in &summary.stages {
                let Some(index) = Stage::ALL
                    .iter()
                    .position(|stage| stage.name() == stage_latency.name)
                else {
                    continue;
                };
                let interval =
                    decode_v2_deflate(&stage_latency.hdr_v2_deflate).map_err(|source| {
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
            covered_recomputed.add(&since_summary);
            since_summary.reset();
            covered = Some((summary.t / config.run.ts_s).round() as u64);
        }
        if let Some(state) = &group.state {
            any_cycle = true;
            states.feed(state.sample.cycle, group.duplicate_states);
            match state.actuation.source {
                TorqueSource::Hold => fallback_hold += 1,
                TorqueSource::Zero => fallback_zero += 1,
                TorqueSource::Controller => {}
            }
        }
        commands.feed(&group);
        if let Some(command) = &group.command {
            window.record(command.cycle, command.output.e.into());
        }
        if let Some(timing) = &group.timing {
            any_cycle = true;
            timings.feed(timing.cycle, group.duplicate_timing);
            recomputed.record_cycle(timing.cycle, &timing.stamps);
            since_summary.record_cycle(timing.cycle, &timing.stamps);

            worst.record(timing.cycle, &timing.stamps);
            if let Some(track) = clock_track.as_mut() {
                let stamps = &timing.stamps;
                track.cycle(
                    stamps.state_published_ns,
                    stamps.state_received_ns,
                    stamps.torque_published_ns,
                    stamps.torque_received_ns,
                );
            }
            last_timing_cycle = Some(timing.cycle);
            logged.count(&timing.verdict);
            if timing.verdict.skipped_ticks > 0 {
                stalls.push(crate::config::layout::Stall {
                    cycle: timing.cycle,
                    late_ns: timing
                        .verdict
                        .wake_ns
                        .saturating_sub(timing.verdict.scheduled_ns),
                    skipped_ticks: timing.verdict.skipped_ticks,
                });
            }
        }
        // After the cycle, as the logger counts them: the round trips that the late torques
        // of its wait carry (also when its own record was lost).
        for (late, _) in &group.late_torques {
            recomputed.record_late_arrival(late);
            since_summary.record_late_arrival(late);
            worst.record_late(late);
            if let (Some(track), Some(first)) = (clock_track.as_mut(), late.first_arrival) {
                track.torque(
                    first.state_published_ns,
                    first.torque_published_ns,
                    late.received_ns,
                );
            }
        }
        if let Some(gaps) = snapshots.as_mut() {
            let commanded = group
                .command
                .as_ref()
                .is_some_and(|c| c.cycle == group.cycle);
            if group.snapshot.is_some() {
                gaps.present += 1;
            } else if commanded && config.snapshot_due(group.cycle) {
                gaps.missing += 1;
                if gaps.first_gaps.len() < LISTED_GAPS {
                    gaps.first_gaps.push((group.cycle, group.cycle));
                }
            }
        }
        checker.feed(&group);
        visit(&group).map_err(ReportError::Visit)?;
    }
    let messages = records.messages();
    drop(records);
    if !any_cycle {
        return Err(ReportError::NoCycles {
            path: stream.path().to_owned(),
        });
    }
    let verdicts = checker.finish();
    // What the plant never ran was never produced, not lost ([`ExpectedCycles`]).
    let expected =
        crate::analysis::replay::ExpectedCycles::of(&metadata, &config, || last_cycle_seen);
    let expected_from = expected.from;
    let end = expected.cycles.min(range.last.saturating_add(1));
    let expected_cycles = end.saturating_sub(range.first);
    let stored_summaries_cover =
        covered.filter(|&covered| last_timing_cycle.is_some_and(|last| last + 1 > covered));
    let mut latency = Vec::with_capacity(Stage::ALL.len());
    for (&stage, stored) in Stage::ALL.iter().zip(&stored) {
        let recomputed_summary = recomputed.summary(stage);
        let covered_summary = covered_recomputed.summary(stage);
        let stored_summary = stored.as_ref().map(PercentileSummary::of);
        let stored_hgrm_count = if whole {
            stream
                .attachment(&format!("latency/{}.hgrm", stage.name()))?
                .and_then(|a| String::from_utf8(a.data).ok())
                .and_then(|text| hgrm_total_count(&text))
        } else {
            None
        };
        let consistent = stored_summary.is_none_or(|s| s == covered_summary)
            && stored_hgrm_count.is_none_or(|count| count == recomputed_summary.count);
        latency.push(StageCheck {
            stage: stage.name(),
            recomputed: recomputed_summary,
            stored: stored_summary,
            stored_hgrm_count,
            consistent,
            worst: worst.of(stage),
        });
    }

    let mut channels = vec![
        states.finish(end),
        commands.finish(end),
        timings.finish(end),
    ];
    channels.extend(snapshots);
    let lost_records =
        channels.iter().map(|c| c.missing).sum::<u64>() + verdicts.late_records_missing;
    let summary = match (
        summary_number(stream, "deadline_misses"),
        summary_number(stream, "late_discarded"),
        summary_number(stream, "late_applied"),
        summary_number(stream, "skipped_ticks"),
    ) {
        (Some(deadline_misses), Some(late_discarded), late_applied, Some(skipped_ticks))
            if whole =>
        {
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

    let plant_end = stream
        .run_summary()
        .and_then(|summary| summary.get("plant_end"))
        .map(|word| crate::log::summaries::LoggedEnd::parse(word));
    let run_completed = summary_number(stream, "cycles_completed") == Some(config.cycles())
        && plant_end
            .as_ref()
            .is_none_or(crate::log::summaries::LoggedEnd::is_completed);
    Ok(LogReport {
        run_completed,
        plant_end,
        scenario: config.run.scenario.clone(),
        controller: config.run.controller_label(),
        expected_cycles,
        expected_from,
        tracking: window.result(),
        deadline_misses: logged.deadline_misses,
        fallback_hold,
        fallback_zero,
        late_discarded: logged.late_discarded,
        late_applied: logged.late_applied,
        skipped_ticks: logged.skipped_ticks,
        channels,
        lost_records,
        latency_consistent: latency.iter().all(|check| check.consistent),
        latency,
        stored_summaries_cover,
        verdicts,
        counters,
        slice: (!whole).then(|| (range.first, end.saturating_sub(1))),
        messages,
        recomputed_latency: recomputed,
        stalls,
        clock_check: clock_track.map(ResidualTrack::finish),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_worst_cycle_is_the_first_with_the_largest_exact_value() {
        let cycle = |k: u64, wake_late: u64, round_trip: u64| {
            let scheduled_ns = 1_000_000_000 + k * 1_000_000;
            let wake_ns = scheduled_ns + wake_late;
            CycleStamps {
                scheduled_ns,
                wake_ns,
                state_published_ns: wake_ns + 100,
                state_received_ns: wake_ns + 200,
                torque_published_ns: wake_ns + 300,
                torque_received_ns: wake_ns + 100 + round_trip,
            }
        };
        let mut worst = WorstCycles::default();
        for (k, wake_late, round_trip) in [
            (3, 500, 2_000),
            (4, 90_001, 1_999),
            (5, 90_001, 7_001),
            (6, 10, 7_001),
        ] {
            worst.record(k, &cycle(k, wake_late, round_trip));
        }
        let wake = worst.of(Stage::WakeLate).unwrap();
        assert_eq!((wake.cycle, wake.value_us, wake.at_s), (4, 90.001, 0.001));
        let round_trip = worst.of(Stage::RoundTrip).unwrap();
        assert_eq!((round_trip.cycle, round_trip.value_us), (5, 7.001));
        assert_eq!(WorstCycles::default().of(Stage::Compute), None);
    }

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
