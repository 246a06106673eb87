//! Per-cycle timestamps and the latency histograms built from them.
//!
//! Every cycle carries a [`CycleStamps`] through the plant → controller → plant round trip; the
//! stages ([`Stage`]) are differences of those stamps, recorded into one HdrHistogram each
//! (constant relative precision from 1 ns to 60 s). Reports come as percentile summaries in µs,
//! the Java/wrk `.hgrm` text, V2-deflate blobs and HdrHistogram interval logs, the formats the
//! stock HdrHistogram tools and the Python `hdrh` package read.
//!
//! Real-time safety: [`LatencyHistograms::record_cycle`], [`LatencyHistograms::record_late_arrival`]
//! and [`Stage::name`] are **RT-safe** (no
//! allocation, lock, formatting or syscall). Everything else allocates or formats.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, SystemTime};

use crate::timing::machine::LateTorque;
use crate::wire::CycleStamps;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::interval_log::{
    IntervalLogWriterBuilder, IntervalLogWriterError, Tag,
};
use hdrhistogram::serialization::{
    DeserializeError, Deserializer, Serializer, V2DeflateSerializeError, V2DeflateSerializer,
};
use serde::{Deserialize, Serialize};

const _: () = assert!(std::mem::size_of::<CycleStamps>() == 6 * std::mem::size_of::<u64>());

/// A measured interval of the cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    /// wake − scheduled: how late the plant's wait returned.
    WakeLate,
    /// wake − previous wake: the achieved period.
    Period,
    /// state_received − state_published: plant → controller transport.
    StateTransfer,
    /// torque_published − state_received: controller compute.
    Compute,
    /// torque_received − torque_published: controller → plant transport.
    TorqueTransfer,
    /// torque_received − state_published: the whole state → torque round trip.
    RoundTrip,
}

impl Stage {
    pub const ALL: [Stage; 6] = [
        Stage::WakeLate,
        Stage::Period,
        Stage::StateTransfer,
        Stage::Compute,
        Stage::TorqueTransfer,
        Stage::RoundTrip,
    ];

    /// Snake-case name, used as the interval-log tag and summary key. **RT-safe**.
    pub fn name(self) -> &'static str {
        match self {
            Stage::WakeLate => "wake_late",
            Stage::Period => "period",
            Stage::StateTransfer => "state_transfer",
            Stage::Compute => "compute",
            Stage::TorqueTransfer => "torque_transfer",
            Stage::RoundTrip => "round_trip",
        }
    }

    pub(crate) fn index(self) -> usize {
        self as usize
    }
}

const STAGE_COUNT: usize = Stage::ALL.len();

/// Histogram bounds: 1 ns resolution floor up to one minute, 3 significant digits.
pub const LOWEST_DISCERNIBLE_NS: u64 = 1;
pub const HIGHEST_TRACKABLE_NS: u64 = 60_000_000_000;
pub const SIGNIFICANT_DIGITS: u8 = 3;

/// A histogram with the bounds every anpid latency histogram uses.
pub fn new_latency_histogram() -> Histogram<u64> {
    match Histogram::new_with_bounds(
        LOWEST_DISCERNIBLE_NS,
        HIGHEST_TRACKABLE_NS,
        SIGNIFICANT_DIGITS,
    ) {
        Ok(histogram) => histogram,
        // The bounds are constants that satisfy every precondition (low ≥ 1, high ≥ 2·low,
        // digits ≤ 5), so creation cannot fail.
        Err(error) => unreachable!("constant histogram bounds rejected: {error}"),
    }
}

/// One stage of one cycle, from its stamps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageSample {
    /// The stage's duration in ns.
    Value(u64),
    /// A stamp needed by the stage is 0.
    Missing,
    /// The later stamp is before the earlier one.
    ClockOrderViolation,
}

impl StageSample {
    /// The value in µs, 0 when missing or out of order (for plots; the histograms count those
    /// cases).
    pub fn micros_or_zero(self) -> f64 {
        match self {
            Self::Value(ns) => ns as f64 / NANOS_PER_MICRO,
            Self::Missing | Self::ClockOrderViolation => 0.0,
        }
    }
}

impl CycleStamps {
    /// The stage's value for this cycle. The period needs the previous cycle and is `Missing`
    /// here: [`LatencyHistograms::record_cycle`] computes it.
    pub fn stage(&self, stage: Stage) -> StageSample {
        match stage {
            Stage::WakeLate => difference(self.scheduled_ns, self.wake_ns),
            Stage::Period => StageSample::Missing,
            Stage::StateTransfer => difference(self.state_published_ns, self.state_received_ns),
            Stage::Compute => difference(self.state_received_ns, self.torque_published_ns),
            Stage::TorqueTransfer => difference(self.torque_published_ns, self.torque_received_ns),
            Stage::RoundTrip => difference(self.state_published_ns, self.torque_received_ns),
        }
    }
}

/// The stages a late torque's record gives its own cycle when it is that cycle's first arrival
/// ([`crate::timing::machine::FirstArrival`]): the torque transfer and the round trip, which
/// that cycle's record could not hold. `None` for any other late torque. **RT-safe**.
pub fn late_arrival_samples(late: &LateTorque) -> Option<[(Stage, StageSample); 2]> {
    let first = late.first_arrival?;
    Some([
        (
            Stage::TorqueTransfer,
            difference(first.torque_published_ns, late.received_ns),
        ),
        (
            Stage::RoundTrip,
            difference(first.state_published_ns, late.received_ns),
        ),
    ])
}

fn difference(earlier_ns: u64, later_ns: u64) -> StageSample {
    if earlier_ns == 0 || later_ns == 0 {
        StageSample::Missing
    } else {
        match later_ns.checked_sub(earlier_ns) {
            Some(value) => StageSample::Value(value),
            None => StageSample::ClockOrderViolation,
        }
    }
}

/// What `stamps` give for `stage`, the one definition of every stage's formula; `None` for the
/// period of the first cycle (`previous_wake_ns` unknown), which has none. **RT-safe**.
pub fn stage_sample(
    stage: Stage,
    previous_wake_ns: Option<u64>,
    stamps: &CycleStamps,
) -> Option<StageSample> {
    Some(match stage {
        Stage::Period => difference(previous_wake_ns?, stamps.wake_ns),
        _ => stamps.stage(stage),
    })
}

/// The wake stamp of the cycle before, for the period stage: known only when that cycle was
/// recorded, so that a gap in the records (a log that lost some) makes no period of its own.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PreviousWake(Option<(u64, u64)>);

impl PreviousWake {
    /// The previous cycle's wake stamp if it was `cycle − 1`.
    pub fn before(&self, cycle: u64) -> Option<u64> {
        self.0
            .and_then(|(previous, wake_ns)| (previous + 1 == cycle).then_some(wake_ns))
    }

    pub fn set(&mut self, cycle: u64, wake_ns: u64) {
        self.0 = Some((cycle, wake_ns));
    }
}

/// One histogram per [`Stage`], fed one [`CycleStamps`] per cycle.
///
/// Stages whose stamps are missing (0) or out of order are not recorded but counted, per stage
/// ([`Self::missing`], [`Self::clock_order_violations`]), so recorded + missing + violations is
/// the number of cycles (one less for the period, which the first cycle lacks). Values above 60 s are recorded as 60 s,
/// so recording never fails.
#[derive(Clone)]
pub struct LatencyHistograms {
    histograms: [Histogram<u64>; STAGE_COUNT],
    missing: [u64; STAGE_COUNT],
    clock_order_violations: [u64; STAGE_COUNT],
    /// Stages of earlier cycles recorded from a late torque's record
    /// ([`Self::record_late_arrival`]): each takes one back from `missing`.
    late_arrivals: [u64; STAGE_COUNT],
    /// Wake stamp of the previous cycle (0 if it had none).
    previous_wake: PreviousWake,
}

impl std::fmt::Debug for LatencyHistograms {
    /// Counts per stage only: the derived form would dump ~165 000 bucket counts.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut map = f.debug_map();
        for stage in Stage::ALL {
            map.entry(
                &stage.name(),
                &format_args!(
                    "recorded {}, missing {}, out of order {}",
                    self.histogram(stage).len(),
                    self.missing(stage),
                    self.clock_order_violations(stage)
                ),
            );
        }
        map.finish()
    }
}

impl Default for LatencyHistograms {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistograms {
    /// Allocates the histograms (~1.3 MB). Not RT-safe: create it before the loop starts.
    pub fn new() -> Self {
        let mut histograms = std::array::from_fn(|_| new_latency_histogram());
        // The counts start as lazily mapped zero pages; writing them now moves the page faults
        // out of the first cycles that hit each bucket.
        for histogram in &mut histograms {
            histogram.reset();
        }
        Self {
            histograms,
            missing: [0; STAGE_COUNT],
            clock_order_violations: [0; STAGE_COUNT],
            late_arrivals: [0; STAGE_COUNT],
            previous_wake: PreviousWake::default(),
        }
    }

    /// Records every stage of one cycle. **RT-safe**: no allocation, lock or syscall.
    pub fn record_cycle(&mut self, cycle: u64, stamps: &CycleStamps) {
        let previous_wake_ns = self.previous_wake.before(cycle);
        for stage in Stage::ALL {
            if let Some(sample) = stage_sample(stage, previous_wake_ns, stamps) {
                self.record_sample(stage, sample);
            }
        }
        self.previous_wake.set(cycle, stamps.wake_ns);
    }

    /// Records the torque transfer and the round trip of a cycle whose torque first reached
    /// the plant during a later cycle's wait (`late = "apply"`: after the next tick), from the
    /// late torque's record; that cycle's own record counted both as missing. Without it the
    /// round trip would hold only the torques that came in time, the slow ones left out.
    /// A late torque that is not a first arrival records nothing. **RT-safe**.
    pub fn record_late_arrival(&mut self, late: &LateTorque) {
        for (stage, sample) in late_arrival_samples(late).into_iter().flatten() {
            if sample != StageSample::Missing {
                self.late_arrivals[stage.index()] += 1;
                self.record_sample(stage, sample);
            }
        }
    }

    fn record_sample(&mut self, stage: Stage, sample: StageSample) {
        let index = stage.index();
        match sample {
            StageSample::Value(value_ns) => {
                // Saturating: a value beyond 60 s lands in the top bucket instead of failing,
                // so the outlier still shows up as the max.
                self.histograms[index].saturating_record(value_ns);
            }
            StageSample::Missing => self.missing[index] += 1,
            StageSample::ClockOrderViolation => self.clock_order_violations[index] += 1,
        }
    }

    pub fn histogram(&self, stage: Stage) -> &Histogram<u64> {
        &self.histograms[stage.index()]
    }

    /// Cycles where this stage was not recorded because a stamp was 0 (and no late torque's
    /// record gave it later).
    pub fn missing(&self, stage: Stage) -> u64 {
        self.missing[stage.index()].saturating_sub(self.late_arrivals[stage.index()])
    }

    /// Cycles where this stage was not recorded because its stamps were out of order.
    pub fn clock_order_violations(&self, stage: Stage) -> u64 {
        self.clock_order_violations[stage.index()]
    }

    /// Empties the histograms and counters, e.g. at the start of each reporting interval. The
    /// previous wake is kept, so the period stage continues across intervals without a gap.
    pub fn reset(&mut self) {
        for histogram in &mut self.histograms {
            histogram.reset();
        }
        self.missing = [0; STAGE_COUNT];
        self.clock_order_violations = [0; STAGE_COUNT];
        self.late_arrivals = [0; STAGE_COUNT];
    }

    /// Adds `other`'s histograms and counters into `self` (e.g. an interval into the run total).
    pub fn add(&mut self, other: &LatencyHistograms) {
        for (into, from) in self.histograms.iter_mut().zip(&other.histograms) {
            add_clamped(into, from);
        }
        for index in 0..STAGE_COUNT {
            self.missing[index] += other.missing[index];
            self.clock_order_violations[index] += other.clock_order_violations[index];
            self.late_arrivals[index] += other.late_arrivals[index];
        }
    }

    pub fn summary(&self, stage: Stage) -> PercentileSummary {
        PercentileSummary::of(self.histogram(stage))
    }

    /// Summaries of all stages keyed by [`Stage::name`].
    pub fn summaries(&self) -> BTreeMap<&'static str, PercentileSummary> {
        Stage::ALL
            .iter()
            .map(|&stage| (stage.name(), self.summary(stage)))
            .collect()
    }
}

/// Adds `from` into `into`, clamping values beyond `into`'s range instead of failing, so adding
/// histograms with other bounds (e.g. decoded from a file) cannot error.
pub fn add_clamped(into: &mut Histogram<u64>, from: &Histogram<u64>) {
    if into.add(from).is_ok() {
        return;
    }
    for value in from.iter_recorded() {
        into.saturating_record_n(value.value_iterated_to(), value.count_at_value());
    }
}

const NANOS_PER_MICRO: f64 = 1_000.0;

/// Percentiles of one histogram in µs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PercentileSummary {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub p9999: f64,
    pub max: f64,
    pub count: u64,
}

impl PercentileSummary {
    /// Summary of a histogram of ns values; all zeros for an empty histogram.
    pub fn of(histogram: &Histogram<u64>) -> Self {
        let micros = |ns: u64| ns as f64 / NANOS_PER_MICRO;
        Self {
            p50: micros(histogram.value_at_quantile(0.5)),
            p90: micros(histogram.value_at_quantile(0.9)),
            p99: micros(histogram.value_at_quantile(0.99)),
            p999: micros(histogram.value_at_quantile(0.999)),
            p9999: micros(histogram.value_at_quantile(0.9999)),
            max: micros(histogram.max()),
            count: histogram.len(),
        }
    }
}

/// Header and rows of a percentile table (µs), one row per named summary: the one format of
/// every latency table the tools print.
pub fn summary_rows<'a>(
    rows: impl IntoIterator<Item = (&'a str, &'a PercentileSummary)>,
) -> String {
    let mut table = String::new();
    // Writing into a String cannot fail, so the fmt::Results below carry no information.
    let _ = writeln!(
        table,
        "{:<20} {:>11} {:>11} {:>11} {:>11} {:>11} {:>11} {:>10}",
        "latency (µs)", "p50", "p90", "p99", "p99.9", "p99.99", "max", "count"
    );
    for (name, s) in rows {
        let _ = writeln!(
            table,
            "{:<20} {:>11.3} {:>11.3} {:>11.3} {:>11.3} {:>11.3} {:>11.3} {:>10}",
            name, s.p50, s.p90, s.p99, s.p999, s.p9999, s.max, s.count
        );
    }
    table
}

/// A text table of all stages: p50 … max in µs and the sample count, plus the skipped-cycle
/// counters when any cycle was skipped.
pub fn percentile_table(hists: &LatencyHistograms) -> String {
    let summaries: Vec<(&str, PercentileSummary)> = Stage::ALL
        .iter()
        .map(|stage| (stage.name(), hists.summary(*stage)))
        .collect();
    let mut table = summary_rows(summaries.iter().map(|(name, s)| (*name, s)));
    for stage in Stage::ALL {
        let missing = hists.missing(stage);
        let out_of_order = hists.clock_order_violations(stage);
        if missing > 0 || out_of_order > 0 {
            let _ = writeln!(
                table,
                "{}: {missing} cycles without stamps, {out_of_order} with stamps out of order",
                stage.name()
            );
        }
    }
    table
}

/// The percentile distribution in the Java `outputPercentileDistribution` / wrk `.hgrm` format,
/// values converted from ns to µs; readable by HdrHistogram's "Plot histogram file(s)" page.
pub fn hgrm(hist: &Histogram<u64>) -> String {
    // Java prints as many decimals as the histogram has significant digits.
    let decimals = usize::from(hist.sigfig());
    let mut text = String::new();
    // Writing into a String cannot fail, so the fmt::Results below carry no information.
    let _ = writeln!(
        text,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    let mut total_count = 0u64;
    for value in hist.iter_quantiles(5) {
        total_count += value.count_since_last_iteration();
        let quantile = value.quantile_iterated_to();
        let micros = value.value_iterated_to() as f64 / NANOS_PER_MICRO;
        if quantile < 1.0 {
            let _ = writeln!(
                text,
                "{micros:12.decimals$} {quantile:2.12} {total_count:10} {:14.2}",
                1.0 / (1.0 - quantile)
            );
        } else {
            let _ = writeln!(
                text,
                "{micros:12.decimals$} {quantile:2.12} {total_count:10}"
            );
        }
    }
    let _ = writeln!(
        text,
        "#[Mean    = {:12.decimals$}, StdDeviation   = {:12.decimals$}]",
        hist.mean() / NANOS_PER_MICRO,
        hist.stdev() / NANOS_PER_MICRO
    );
    let _ = writeln!(
        text,
        "#[Max     = {:12.decimals$}, Total count    = {:12}]",
        hist.max() as f64 / NANOS_PER_MICRO,
        hist.len()
    );
    let _ = writeln!(
        text,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        hist.buckets(),
        sub_bucket_count(hist.sigfig())
    );
    text
}

/// Java's `subBucketCount`: the power of two covering 2·10^digits, the largest value kept at
/// unit resolution. The Rust crate keeps it private, so the `.hgrm` footer recomputes it.
fn sub_bucket_count(significant_digits: u8) -> u64 {
    let single_unit_resolution_limit = 2 * 10u64.pow(u32::from(significant_digits));
    single_unit_resolution_limit.next_power_of_two()
}

/// Why a histogram could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    #[error("cannot encode histogram as V2 deflate: {0}")]
    V2Deflate(#[from] V2DeflateSerializeError),
}

/// The histogram as HdrHistogram V2 + deflate bytes, the encoding Java and Python `hdrh` decode
/// (`HdrHistogram.decode(base64(bytes))`); plain V2 is not accepted by `hdrh`.
///
/// Fails only on counts above `i64::MAX`, which the format cannot represent.
pub fn encode_v2_deflate(hist: &Histogram<u64>) -> Result<Vec<u8>, EncodeError> {
    let mut bytes = Vec::new();
    V2DeflateSerializer::new().serialize(hist, &mut bytes)?;
    Ok(bytes)
}

/// Why bytes could not be decoded into a histogram.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("not a valid HdrHistogram V2 (deflate) encoding: {0}")]
    Malformed(#[from] DeserializeError),
}

/// Decodes bytes from [`encode_v2_deflate`] (plain V2 is accepted too).
pub fn decode_v2_deflate(bytes: &[u8]) -> Result<Histogram<u64>, DecodeError> {
    let mut reader = bytes;
    Ok(Deserializer::new().deserialize(&mut reader)?)
}

/// Why an [`IntervalLog`] could not be started.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntervalLogStartError {
    #[error("base time {0} s is not a finite, non-negative number of seconds since the epoch")]
    InvalidBaseTime(f64),
}

/// Why a histogram could not be appended to an [`IntervalLog`].
#[derive(Debug, thiserror::Error)]
pub enum IntervalLogAppendError {
    #[error("tag {0:?} contains a comma, space or line break")]
    InvalidTag(String),
    #[error("{what} {value} s is not a finite, non-negative number of seconds")]
    InvalidTime { what: &'static str, value: f64 },
    #[error("cannot write interval histogram: {0}")]
    Write(#[from] IntervalLogWriterError<V2DeflateSerializeError>),
    #[error("interval log line is not UTF-8: {0}")]
    NotUtf8(#[from] std::string::FromUtf8Error),
}

/// Java's default divisor for the informational max column: ns values then read in ms.
const INTERVAL_MAX_DIVISOR: f64 = 1e6;

/// A text HdrHistogram interval log (`.hlog`) built in memory, for HistogramLogProcessor,
/// HistogramLogAnalyzer and Python `hdrh.log`. Interval start times are offsets from the base
/// time; several stages may share one log, told apart by their tag.
pub struct IntervalLog {
    text: String,
    serializer: V2DeflateSerializer,
    line_buffer: Vec<u8>,
}

impl IntervalLog {
    /// Starts a log whose `StartTime` and `BaseTime` are `base_time_s` (seconds since the Unix
    /// epoch, typically the run start).
    pub fn new(base_time_s: f64) -> Result<Self, IntervalLogStartError> {
        let base_offset = Duration::try_from_secs_f64(base_time_s)
            .map_err(|_| IntervalLogStartError::InvalidBaseTime(base_time_s))?;
        let base_time = SystemTime::UNIX_EPOCH
            .checked_add(base_offset)
            .ok_or(IntervalLogStartError::InvalidBaseTime(base_time_s))?;
        let mut serializer = V2DeflateSerializer::new();
        let mut header = Vec::new();
        let mut builder = IntervalLogWriterBuilder::new();
        builder
            .add_comment("[Histogram log format version 1.3]")
            .add_comment("anpid latency, values in ns")
            .with_start_time(base_time)
            .with_base_time(base_time)
            .with_max_value_divisor(INTERVAL_MAX_DIVISOR);
        // Writing into a Vec cannot fail.
        let _ = builder.begin_log_with(&mut header, &mut serializer);
        // The header is made of ASCII literals and formatted numbers only.
        let text = String::from_utf8_lossy(&header).into_owned();
        Ok(Self {
            text,
            serializer,
            line_buffer: Vec::new(),
        })
    }

    /// Appends one interval histogram tagged `stage_tag` (e.g. [`Stage::name`]), covering
    /// `duration_s` seconds from `start_offset_s` after the base time.
    pub fn append(
        &mut self,
        stage_tag: &str,
        hist: &Histogram<u64>,
        start_offset_s: f64,
        duration_s: f64,
    ) -> Result<(), IntervalLogAppendError> {
        let tag = Tag::new(stage_tag)
            .ok_or_else(|| IntervalLogAppendError::InvalidTag(stage_tag.into()))?;
        let start = Duration::try_from_secs_f64(start_offset_s).map_err(|_| {
            IntervalLogAppendError::InvalidTime {
                what: "start offset",
                value: start_offset_s,
            }
        })?;
        let duration = Duration::try_from_secs_f64(duration_s).map_err(|_| {
            IntervalLogAppendError::InvalidTime {
                what: "duration",
                value: duration_s,
            }
        })?;
        self.line_buffer.clear();
        // A fresh writer per line: the builder writes no header unless asked, and the writer
        // borrows the buffer only for this call.
        IntervalLogWriterBuilder::new()
            .with_max_value_divisor(INTERVAL_MAX_DIVISOR)
            .begin_log_with(&mut self.line_buffer, &mut self.serializer)
            .map_err(IntervalLogWriterError::IoError)?
            .write_histogram(hist, start, duration, Some(tag))?;
        // The divisor header line is not wanted again: keep only the interval line.
        let line_start = find_interval_line(&self.line_buffer);
        let line = String::from_utf8(self.line_buffer[line_start..].to_vec())?;
        self.text.push_str(&line);
        Ok(())
    }

    pub fn text(&self) -> &str {
        &self.text
    }
}

/// Offset of the first line that is not a `#` comment.
fn find_interval_line(lines: &[u8]) -> usize {
    let mut offset = 0;
    while lines.get(offset) == Some(&b'#') {
        match lines[offset..].iter().position(|&byte| byte == b'\n') {
            Some(end) => offset += end + 1,
            None => return lines.len(),
        }
    }
    offset
}

#[cfg(test)]
mod tests {
    use super::*;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};

    /// One cycle whose stages are all below 2048 ns, which 3 significant digits store exactly.
    fn complete_cycle(scheduled_ns: u64) -> CycleStamps {
        CycleStamps {
            scheduled_ns,
            wake_ns: scheduled_ns + 500,
            state_published_ns: scheduled_ns + 700,
            state_received_ns: scheduled_ns + 1_000,
            torque_published_ns: scheduled_ns + 1_900,
            torque_received_ns: scheduled_ns + 2_300,
        }
    }

    fn only_value(histogram: &Histogram<u64>) -> u64 {
        assert_eq!(histogram.len(), 1);
        histogram.max()
    }

    #[test]
    fn stamps_have_no_padding() {
        assert_eq!(std::mem::size_of::<CycleStamps>(), 48);
        assert_eq!(std::mem::align_of::<CycleStamps>(), 8);
    }

    #[test]
    fn stage_names_are_snake_case_and_ordered() {
        let names: Vec<_> = Stage::ALL.iter().map(|stage| stage.name()).collect();
        assert_eq!(
            names,
            [
                "wake_late",
                "period",
                "state_transfer",
                "compute",
                "torque_transfer",
                "round_trip"
            ]
        );
    }

    #[test]
    fn every_stage_is_computed_from_the_stamps() {
        let mut hists = LatencyHistograms::new();
        hists.record_cycle(0, &complete_cycle(1_000_000));
        assert_eq!(hists.histogram(Stage::Period).len(), 0);
        assert_eq!(hists.missing(Stage::Period), 0);
        hists.reset();
        hists.record_cycle(1, &complete_cycle(1_001_000));

        assert_eq!(only_value(hists.histogram(Stage::WakeLate)), 500);
        assert_eq!(only_value(hists.histogram(Stage::Period)), 1_000);
        assert_eq!(only_value(hists.histogram(Stage::StateTransfer)), 300);
        assert_eq!(only_value(hists.histogram(Stage::Compute)), 900);
        assert_eq!(only_value(hists.histogram(Stage::TorqueTransfer)), 400);
        assert_eq!(only_value(hists.histogram(Stage::RoundTrip)), 1_600);
        for stage in Stage::ALL {
            assert_eq!(hists.missing(stage), 0, "{}", stage.name());
            assert_eq!(hists.clock_order_violations(stage), 0, "{}", stage.name());
        }
    }

    #[test]
    fn a_long_period_is_recorded_within_precision() {
        let mut hists = LatencyHistograms::new();
        hists.record_cycle(0, &complete_cycle(1_000_000));
        hists.record_cycle(1, &complete_cycle(2_000_123));
        let period = hists.histogram(Stage::Period);
        assert!(period.equivalent(period.max(), 1_000_123));
    }

    #[test]
    fn missing_stamps_skip_their_stages_and_are_counted() {
        let mut hists = LatencyHistograms::new();
        let lost_torque = CycleStamps {
            torque_received_ns: 0,
            ..complete_cycle(1_000_000)
        };
        hists.record_cycle(0, &lost_torque);
        assert_eq!(hists.histogram(Stage::TorqueTransfer).len(), 0);
        assert_eq!(hists.histogram(Stage::RoundTrip).len(), 0);
        assert_eq!(hists.missing(Stage::TorqueTransfer), 1);
        assert_eq!(hists.missing(Stage::RoundTrip), 1);
        assert_eq!(hists.histogram(Stage::Compute).len(), 1);
        assert_eq!(hists.missing(Stage::Compute), 0);

        hists.record_cycle(1, &CycleStamps::default());
        for stage in Stage::ALL {
            assert!(hists.missing(stage) >= 1, "{}", stage.name());
        }
        // The period after a cycle without wake stamp is missing too, not a double period.
        hists.record_cycle(2, &complete_cycle(3_000_000));
        hists.record_cycle(3, &complete_cycle(3_001_000));
        let period = hists.histogram(Stage::Period);
        assert_eq!(only_value(period), 1_000);
        assert_eq!(hists.missing(Stage::Period), 2);
        for stage in Stage::ALL {
            let accounted = hists.histogram(stage).len()
                + hists.missing(stage)
                + hists.clock_order_violations(stage);
            let expected = if stage == Stage::Period { 3 } else { 4 };
            assert_eq!(accounted, expected, "{}", stage.name());
        }
    }

    #[test]
    fn out_of_order_stamps_are_skipped_and_counted() {
        let mut hists = LatencyHistograms::new();
        let reordered = CycleStamps {
            state_received_ns: 1_000_600,
            ..complete_cycle(1_000_000)
        };
        hists.record_cycle(0, &reordered);
        assert_eq!(hists.histogram(Stage::StateTransfer).len(), 0);
        assert_eq!(hists.clock_order_violations(Stage::StateTransfer), 1);
        assert_eq!(hists.histogram(Stage::Compute).len(), 1);
        assert!(percentile_table(&hists).contains("1 with stamps out of order"));
    }

    #[test]
    fn values_beyond_a_minute_are_clamped_not_dropped() {
        let mut hists = LatencyHistograms::new();
        hists.record_cycle(
            0,
            &CycleStamps {
                scheduled_ns: 1,
                wake_ns: 1 + 100 * 1_000_000_000,
                ..CycleStamps::default()
            },
        );
        let wake_late = hists.histogram(Stage::WakeLate);
        assert_eq!(wake_late.len(), 1);
        assert!(wake_late.equivalent(wake_late.max(), HIGHEST_TRACKABLE_NS));
    }

    #[test]
    fn summaries_are_in_microseconds() {
        let mut hists = LatencyHistograms::new();
        hists.record_cycle(0, &complete_cycle(1_000_000));
        let wake_late = hists.summary(Stage::WakeLate);
        assert_eq!(
            wake_late,
            PercentileSummary {
                p50: 0.5,
                p90: 0.5,
                p99: 0.5,
                p999: 0.5,
                p9999: 0.5,
                max: 0.5,
                count: 1
            }
        );
        let summaries = hists.summaries();
        assert_eq!(summaries.len(), 6);
        assert_eq!(summaries["round_trip"].max, 1.6);
        assert_eq!(summaries["period"].count, 0);
        assert_eq!(summaries["period"].max, 0.0);
    }

    #[test]
    fn summary_serializes_with_the_agreed_field_names() {
        let json = serde_json::to_value(PercentileSummary::of(&new_latency_histogram()))
            .expect("summary serializes");
        let mut keys: Vec<_> = json
            .as_object()
            .expect("an object")
            .keys()
            .cloned()
            .collect();
        keys.sort();
        assert_eq!(keys, ["count", "max", "p50", "p90", "p99", "p999", "p9999"]);
    }

    #[test]
    fn add_merges_and_reset_clears_but_keeps_the_period_going() {
        let mut total = LatencyHistograms::new();
        let mut interval = LatencyHistograms::new();
        interval.record_cycle(0, &complete_cycle(1_000_000));
        interval.record_cycle(1, &CycleStamps::default());
        total.add(&interval);
        total.add(&interval);
        assert_eq!(total.histogram(Stage::WakeLate).len(), 2);
        assert_eq!(total.missing(Stage::WakeLate), 2);

        interval.record_cycle(2, &complete_cycle(2_000_000));
        interval.reset();
        for stage in Stage::ALL {
            assert_eq!(interval.histogram(stage).len(), 0);
            assert_eq!(interval.missing(stage), 0);
        }
        interval.record_cycle(3, &complete_cycle(2_001_000));
        assert_eq!(only_value(interval.histogram(Stage::Period)), 1_000);
    }

    #[test]
    fn add_clamped_accepts_a_histogram_with_a_wider_range() {
        let mut wide = Histogram::<u64>::new_with_bounds(1, 3_600_000_000_000, 3).expect("bounds");
        wide.record(10).expect("in range");
        wide.record(3_000_000_000_000).expect("in range");
        let mut narrow = new_latency_histogram();
        add_clamped(&mut narrow, &wide);
        assert_eq!(narrow.len(), 2);
        assert!(narrow.equivalent(narrow.max(), HIGHEST_TRACKABLE_NS));
    }

    #[test]
    fn percentile_table_lists_every_stage() {
        let mut hists = LatencyHistograms::new();
        hists.record_cycle(0, &complete_cycle(1_000_000));
        let table = percentile_table(&hists);
        assert!(table.lines().next().expect("header").contains("p99.99"));
        for stage in Stage::ALL {
            assert!(table.contains(stage.name()), "{table}");
        }
        assert_eq!(table.lines().count(), 1 + 6, "{table}");
    }

    fn histogram_of(values_ns: impl IntoIterator<Item = u64>) -> Histogram<u64> {
        let mut histogram = new_latency_histogram();
        for value in values_ns {
            histogram.record(value).expect("value within bounds");
        }
        histogram
    }

    #[test]
    fn v2_deflate_round_trips() {
        let original = histogram_of((1..=10_000).map(|i| i * 997));
        let bytes = encode_v2_deflate(&original).expect("encodes");
        // 0x1c849314 is the V2 compressed cookie the Java and Python decoders look for.
        assert_eq!(bytes[..4], [0x1c, 0x84, 0x93, 0x14]);
        let decoded = decode_v2_deflate(&bytes).expect("decodes");
        assert_eq!(decoded, original);
        assert_eq!(decoded.len(), 10_000);
        assert_eq!(
            decoded.value_at_quantile(0.99),
            original.value_at_quantile(0.99)
        );
    }

    #[test]
    fn decoding_garbage_is_an_error() {
        assert!(decode_v2_deflate(b"not a histogram").is_err());
        assert!(decode_v2_deflate(&[]).is_err());
        let bytes = encode_v2_deflate(&histogram_of([5, 6, 7])).expect("encodes");
        assert!(decode_v2_deflate(&bytes[..bytes.len() / 2]).is_err());
    }

    #[test]
    fn hgrm_has_header_rows_and_footer() {
        let histogram = histogram_of((1..=1_000).map(|i| i * 1_000));
        let text = hgrm(&histogram);
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("       Value     Percentile TotalCount 1/(1-Percentile)")
        );
        assert_eq!(lines.next(), Some(""));
        let first_row = lines.next().expect("a first row");
        assert!(
            first_row.starts_with("       1.000 0.000000000000"),
            "{first_row}"
        );

        let last_row = text
            .lines()
            .rfind(|line| !line.starts_with('#'))
            .expect("a last row");
        let columns: Vec<_> = last_row.split_whitespace().collect();
        assert_eq!(columns.len(), 3, "{last_row}");
        assert_eq!(columns[1], "1.000000000000");
        assert_eq!(columns[2], "1000");

        let max_line = text
            .lines()
            .find(|line| line.starts_with("#[Max"))
            .expect("a Max line");
        assert_eq!(
            max_line,
            format!(
                "#[Max     = {:12.3}, Total count    = {:12}]",
                histogram.max() as f64 / 1000.0,
                1000
            )
        );
        assert!(text.contains("#[Mean    = "));
        assert!(
            text.ends_with("#[Buckets =           26, SubBuckets     =         2048]\n"),
            "{text}"
        );
    }

    #[test]
    fn hgrm_of_an_empty_histogram_has_only_header_and_footer() {
        let text = hgrm(&new_latency_histogram());
        assert!(text.contains("Total count    =            0]"));
        assert_eq!(text.lines().count(), 2 + 3, "{text}");
    }

    #[test]
    fn interval_log_parses_back() {
        let base_time_s = 1_700_000_000.25;
        let mut log = IntervalLog::new(base_time_s).expect("valid base time");
        let first = histogram_of([1_000, 2_000, 3_000]);
        let second = histogram_of([5_000_000]);
        log.append("round_trip", &first, 0.0, 1.0).expect("append");
        log.append("wake_late", &second, 1.0, 1.0).expect("append");

        let mut start_times = Vec::new();
        let mut base_times = Vec::new();
        let mut intervals = Vec::new();
        for entry in IntervalLogIterator::new(log.text().as_bytes()) {
            match entry.expect("the log parses") {
                LogEntry::StartTime(time) => start_times.push(time),
                LogEntry::BaseTime(time) => base_times.push(time),
                LogEntry::Interval(interval) => intervals.push((
                    interval.tag().map(|tag| tag.as_str().to_owned()),
                    interval.start_timestamp(),
                    interval.duration(),
                    interval.max(),
                    interval.encoded_histogram().len(),
                )),
            }
        }
        assert_eq!(start_times, [Duration::from_millis(1_700_000_000_250)]);
        assert_eq!(base_times, start_times);
        assert_eq!(intervals.len(), 2, "{}", log.text());
        assert_eq!(intervals[0].0.as_deref(), Some("round_trip"));
        assert_eq!(intervals[0].1, Duration::ZERO);
        assert_eq!(intervals[0].2, Duration::from_secs(1));
        assert_eq!(intervals[1].0.as_deref(), Some("wake_late"));
        assert_eq!(intervals[1].1, Duration::from_secs(1));
        // The max column is in ms (Java's default divisor), rounded to 3 decimals.
        assert!((intervals[1].3 - second.max() as f64 / 1e6).abs() < 1e-3);
        assert!(intervals.iter().all(|interval| interval.4 > 0));
        assert_eq!(log.text().matches("MaxValueDivisor").count(), 1);
    }

    #[test]
    fn interval_log_rejects_bad_input() {
        assert!(IntervalLog::new(f64::NAN).is_err());
        assert!(IntervalLog::new(-1.0).is_err());
        let mut log = IntervalLog::new(0.0).expect("epoch is valid");
        let histogram = histogram_of([1]);
        assert!(matches!(
            log.append("round trip", &histogram, 0.0, 1.0),
            Err(IntervalLogAppendError::InvalidTag(_))
        ));
        assert!(matches!(
            log.append("round_trip", &histogram, -1.0, 1.0),
            Err(IntervalLogAppendError::InvalidTime { .. })
        ));
        assert!(matches!(
            log.append("round_trip", &histogram, 0.0, f64::INFINITY),
            Err(IntervalLogAppendError::InvalidTime { .. })
        ));
    }
}
