//! Offline checks of a log against the code: re-running the controller on the logged states
//! ([`replay_commands`]), re-running the closed loop on the logged timeline through the timing
//! machine ([`resimulate`]), and the same loop with a changed configuration ([`what_if`]).
//!
//! Both checks compare `f64::to_bits`: the core is deterministic, so any difference means the
//! code, the configuration or the log changed. Both also account for what they could not
//! compare: a log that lacks records a check needs, or ends before the cycles it should hold
//! ([`ExpectedCycles`]), makes the comparison incomplete ([`ComparisonReport::is_complete`]),
//! with every place it stopped, why, and where it took up again ([`Stop`]).

use serde::Serialize;

use crate::analysis::verify::LoggedTimeline;
use crate::config::{Config, ConfigError};
use crate::log::{
    CycleRange, CycleRecords, LogReadError, LogStream, LoggedCommandOutput, LoggedSnapshot, topic,
};
use crate::model::control::signals::SIGNALS;
use crate::model::metrics::TrackingMetrics;
use crate::sim::{self, CycleRecord, ObserverError, ResumePoint, SimEnd, SimError, TimelineError};
use crate::timing::cycle::{ControllerSide, CycleController};

/// A compared value's name: `t`, or `tau[1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    Named(&'static str),
    /// A 2-vector's element.
    Signal(&'static str, usize),
}

impl std::fmt::Display for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Named(name) => f.write_str(name),
            Self::Signal(name, axis) => write!(f, "{name}[{axis}]"),
        }
    }
}

impl Serialize for Field {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

/// The first value that differs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mismatch {
    pub cycle: u64,
    /// e.g. `tau[1]`.
    pub field: Field,
    pub logged: f64,
    pub recomputed: f64,
}

/// How many cycles a log should hold, counted as `anpid report` counts them: the plant's count
/// from the log's summary, or, when the log has none (the run did not finish its log), the
/// configuration's plan.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ExpectedCycles {
    pub cycles: u64,
    /// `plant` (the summary's count, from the plant's end marker), `last_record` (a summary
    /// without that count: the plant went silent without its end marker, or never reached
    /// the logger, so the cycles up to the last record are all the log was sent) or `plan`
    /// (no summary, or one that says neither: e.g. the logger alone was stopped while the
    /// plant ran on).
    pub from: &'static str,
    /// The configuration's plan.
    pub planned: u64,
    /// How the plant ended the run, as the summary says (None without a summary).
    pub plant_end: Option<crate::log::summaries::LoggedEnd>,
    /// The log has a summary (with `plan`: one without the plant's count).
    pub has_summary: bool,
}

impl ExpectedCycles {
    /// From a log's metadata records and configuration; `last_logged` finds the last cycle
    /// with a record, asked only for a summary without the plant's count.
    pub fn of(
        metadata: &std::collections::BTreeMap<String, std::collections::BTreeMap<String, String>>,
        config: &Config,
        last_logged: impl FnOnce() -> Option<u64>,
    ) -> Self {
        let summary = metadata.get(crate::log::metadata::SUMMARY);
        let planned = config.cycles();
        let plant_end = summary
            .and_then(|s| s.get("plant_end"))
            .map(|word| crate::log::summaries::LoggedEnd::parse(word));
        match summary
            .and_then(|s| s.get("cycles_completed"))
            .and_then(|v| v.parse().ok())
        {
            Some(cycles) => Self {
                cycles,
                from: "plant",
                planned,
                plant_end,
                has_summary: summary.is_some(),
            },
            None if summary.is_some_and(|s| {
                s.get(crate::log::metadata::PLANT_WENT_SILENT)
                    .is_some_and(|v| v == "true")
            }) =>
            {
                Self {
                    cycles: last_logged().map_or(0, |last| last + 1),
                    from: "last_record",
                    planned,
                    plant_end,
                    has_summary: true,
                }
            }
            None => Self {
                cycles: planned,
                from: "plan",
                planned,
                plant_end,
                has_summary: summary.is_some(),
            },
        }
    }
}

/// What the log lacks where a comparison stopped.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Lack {
    /// The cycles `first..=last`: every record of them (`record` None), or the record the check
    /// needs (`record`: e.g. `plant state`, `timing`).
    Cycles {
        first: u64,
        last: u64,
        record: Option<&'static str>,
    },
    /// The log ends (its last cycle with a record: `last_logged`) before the cycles it should
    /// hold do: it lacks `from..=to`.
    End {
        last_logged: Option<u64>,
        from: u64,
        to: u64,
        expected: ExpectedCycles,
    },
    /// A torque of `cycle`, whose command the log lacks, reaches the plant here
    /// (`replay --resim` taken up again after a gap).
    LostTorque { cycle: u64 },
    /// Cycle `cycle` has no command and the plant took none for it: the controller skipped
    /// its state (it fell more than its buffer behind) or the command was lost on its way,
    /// so the controller's state after it is unknown.
    NoCommand { cycle: u64 },
}

fn cycles_text(first: u64, last: u64) -> String {
    if first == last {
        format!("cycle {first}")
    } else {
        format!("cycles {first}–{last}")
    }
}

impl std::fmt::Display for Lack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        const LOST: &str = "(lost records; `anpid report` lists them)";
        match self {
            Self::Cycles {
                first,
                last,
                record: None,
            } => write!(f, "the log lacks {} {LOST}", cycles_text(*first, *last)),
            Self::Cycles {
                first,
                last,
                record: Some(record),
            } => write!(
                f,
                "the log lacks the {record} records of {} {LOST}",
                cycles_text(*first, *last)
            ),
            Self::End {
                last_logged,
                from,
                to,
                expected,
            } => {
                match last_logged {
                    Some(last) => write!(f, "the log ends after cycle {last}")?,
                    None => f.write_str("the log holds no cycle")?,
                }
                if expected.from == "plant" {
                    write!(
                        f,
                        ", but the plant completed {} cycles: it lacks {} {LOST}",
                        expected.cycles,
                        cycles_text(*from, *to)
                    )
                } else if expected.from == "last_record" {
                    write!(
                        f,
                        " (the plant's end marker never reached the logger): it lacks {}",
                        cycles_text(*from, *to)
                    )
                } else {
                    write!(
                        f,
                        " and {}: it lacks {} of the {} planned",
                        if expected.has_summary {
                            "its summary has no count of the plant's (the logger was stopped before the plant's end marker reached it)"
                        } else {
                            "has no summary (the run did not finish its log)"
                        },
                        cycles_text(*from, *to),
                        expected.planned
                    )
                }
            }
            Self::LostTorque { cycle } => write!(
                f,
                "the torque of cycle {cycle}, whose command the log lacks, reaches the plant there"
            ),
            Self::NoCommand { cycle } => write!(
                f,
                "cycle {cycle} has no command and the plant took none: the controller skipped its \
                 state (it fell behind) or the command never arrived, so its state after it is \
                 unknown"
            ),
        }
    }
}

/// Where a comparison stopped, why, and whether it took up again.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stop {
    /// The first cycle it could not check.
    pub at: u64,
    pub lack: Lack,
    /// The controller snapshot the comparison took up again from (None: it did not).
    pub resumed_at: Option<u64>,
    /// Why it did not take up again (empty when `lack` says it: the log ends).
    pub not_resumed: String,
}

impl Stop {
    /// One sentence: `stopped at cycle 601: the log lacks cycles 601–800 (…); taken up again at
    /// the controller snapshot of cycle 1000`.
    pub fn sentence(&self) -> String {
        let mut text = format!("stopped at cycle {}: {}", self.at, self.lack);
        match self.resumed_at {
            Some(cycle) => {
                text.push_str(&format!(
                    "; taken up again at the controller snapshot of cycle {cycle}"
                ));
            }
            None if !self.not_resumed.is_empty() => {
                text.push_str("; ");
                text.push_str(&self.not_resumed);
            }
            None => {}
        }
        text
    }
}

impl Serialize for Stop {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let mut out = serializer.serialize_struct("Stop", 3)?;
        out.serialize_field("at", &self.at)?;
        out.serialize_field("reason", &self.sentence())?;
        out.serialize_field("resumed_at", &self.resumed_at)?;
        out.end()
    }
}

/// Single cycles a comparison went past without checking: the log lacks the record it compares
/// (a command for `replay`, a plant state for `replay --resim`), while what the re-run needs to
/// go on was there.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Holes {
    /// The record the log lacks there.
    pub record: &'static str,
    pub cycles: u64,
    /// The first ranges, inclusive.
    pub first: Vec<(u64, u64)>,
}

/// How many cycle ranges a report lists.
const LISTED_RANGES: usize = 10;

/// Appends `first..=last` to inclusive `ranges`, joining it to the last one when they touch
/// (listing at most [`LISTED_RANGES`]).
fn push_range(ranges: &mut Vec<(u64, u64)>, first: u64, last: u64) {
    if let Some(previous) = ranges.last_mut()
        && previous.1 + 1 == first
    {
        previous.1 = last;
    } else if ranges.len() < LISTED_RANGES {
        ranges.push((first, last));
    }
}

/// The outcome of a bit-for-bit comparison, and how much of the log (or of the slice) it
/// covered: a comparison that could not check every cycle the log should hold is incomplete,
/// and says where and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ComparisonReport {
    /// Cycles compared.
    pub compared: u64,
    /// Cycles with at least one differing value.
    pub mismatched_cycles: u64,
    pub first_mismatch: Option<Mismatch>,
    /// The first cycle the comparison could not get past (the first of [`Self::stops`]).
    pub stopped_at: Option<u64>,
    /// Where the re-run started: the controller snapshot at or before the slice's first cycle
    /// (0: from the start of the run).
    pub started_at: u64,
    /// Every place the comparison stopped (a gap in the records it needs, the log's early end),
    /// in cycle order, and where it took up again.
    pub stops: Vec<Stop>,
    /// Cycles skipped because the log lacks only the record compared there.
    pub holes: Option<Holes>,
    /// What the log should hold.
    pub expected: ExpectedCycles,
    /// The cycles the comparison should cover: `first..end` (the slice, up to the expected end).
    pub first: u64,
    pub end: u64,
    /// The cycles of `first..end` that were not compared: their count, and the first ranges.
    pub not_compared_cycles: u64,
    pub not_compared: Vec<(u64, u64)>,
    /// The next cycle the comparison expects to compare.
    #[serde(skip)]
    next: u64,
    /// The cycle after the last one a re-simulation ran through.
    #[serde(skip)]
    reached: u64,
}

impl ComparisonReport {
    /// Every cycle compared matched (see [`Self::is_complete`] for whether every cycle was).
    pub fn is_exact(&self) -> bool {
        self.mismatched_cycles == 0
    }

    /// Every cycle the comparison should cover was compared.
    pub fn is_complete(&self) -> bool {
        self.not_compared_cycles == 0
    }

    /// The whole log (or slice) reproduced bit for bit: every cycle compared, none differing.
    pub fn is_verified(&self) -> bool {
        self.is_exact() && self.is_complete() && self.compared > 0
    }

    /// An empty comparison of the cycles of `range` that a log with `expected` should hold,
    /// starting (the re-run) at `started_at`.
    pub fn covering(range: CycleRange, expected: ExpectedCycles, started_at: u64) -> Self {
        let end = expected.cycles.min(range.last.saturating_add(1));
        Self {
            compared: 0,
            mismatched_cycles: 0,
            first_mismatch: None,
            stopped_at: None,
            started_at,
            stops: Vec::new(),
            holes: None,
            expected,
            first: range.first,
            end: end.max(range.first),
            not_compared_cycles: 0,
            not_compared: Vec::new(),
            next: range.first,
            reached: started_at,
        }
    }

    /// Cycles the comparison should cover.
    pub fn expected_cycles(&self) -> u64 {
        self.end - self.first
    }

    fn skip_to(&mut self, k: u64) {
        let until = k.min(self.end);
        if until > self.next {
            self.not_compared_cycles += until - self.next;
            push_range(&mut self.not_compared, self.next, until - 1);
        }
        self.next = self.next.max(k);
    }

    fn record(&mut self, cycle: u64, differences: &mut impl Iterator<Item = Mismatch>) {
        self.skip_to(cycle);
        self.next = self.next.max(cycle + 1);
        self.compared += 1;
        if let Some(first) = differences.next() {
            self.mismatched_cycles += 1;
            if self.first_mismatch.is_none() {
                self.first_mismatch = Some(Mismatch { cycle, ..first });
            }
        }
    }

    /// The comparison stops at `at` for want of `lack` (taken up again later, or not:
    /// [`Self::resumed_at`]).
    pub fn stop(&mut self, at: u64, lack: Lack, not_resumed: impl Into<String>) {
        self.stops.push(Stop {
            at,
            lack,
            resumed_at: None,
            not_resumed: not_resumed.into(),
        });
    }

    /// The last stop took up again at the controller snapshot of `cycle`. A stop that left no
    /// cycle of the range unchecked (taken up at or before its first cycle) is forgotten.
    pub fn resumed_at(&mut self, cycle: u64) {
        if cycle <= self.first {
            self.stops.pop();
        } else if let Some(stop) = self.stops.last_mut() {
            stop.resumed_at = Some(cycle);
        }
    }

    /// Cycle `k` is not compared: the log lacks its `record` (the re-run went on).
    pub fn hole(&mut self, k: u64, record: &'static str) {
        if !(self.first..self.end).contains(&k) {
            return;
        }
        let holes = self.holes.get_or_insert_with(|| Holes {
            record,
            cycles: 0,
            first: Vec::new(),
        });
        holes.cycles += 1;
        push_range(&mut holes.first, k, k);
    }

    /// Counts the cycles up to the end as not compared, and names the first stop.
    pub fn finish(&mut self) {
        self.skip_to(self.end);
        self.stopped_at = self.stops.first().map(|stop| stop.at);
    }

    /// The first stop's sentence.
    pub fn stopped_reason(&self) -> Option<String> {
        self.stops.first().map(Stop::sentence)
    }
}

fn differing<'a>(
    cycle: u64,
    pairs: impl IntoIterator<Item = (Field, f64, f64)> + 'a,
) -> impl Iterator<Item = Mismatch> + 'a {
    pairs
        .into_iter()
        .filter(|(_, logged, recomputed)| logged.to_bits() != recomputed.to_bits())
        .map(move |(field, logged, recomputed)| Mismatch {
            cycle,
            field,
            logged,
            recomputed,
        })
}

/// A `--from-cycle/--to-cycle` pair that does not name a slice of the log.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SliceError {
    #[error("--from-cycle {from} is after --to-cycle {to}: a slice runs from A to B with A <= B")]
    Reversed { from: u64, to: u64 },
    #[error("{which} {cycle} is beyond the log, whose last cycle is {last}")]
    BeyondLog {
        which: &'static str,
        cycle: u64,
        last: u64,
    },
    #[error("the log holds no cycle, so it has no slice")]
    Empty,
}

/// The slice `from..=to` of the log (either end open), checked against the cycles it holds.
pub fn slice(
    stream: &mut LogStream,
    from: Option<u64>,
    to: Option<u64>,
) -> Result<CycleRange, SliceErrorOrRead> {
    if from.is_none() && to.is_none() {
        return Ok(CycleRange::ALL);
    }
    if let (Some(from), Some(to)) = (from, to)
        && from > to
    {
        return Err(SliceError::Reversed { from, to }.into());
    }
    let last = stream.last_cycle()?.ok_or(SliceError::Empty)?;
    for (which, cycle) in [("--from-cycle", from), ("--to-cycle", to)] {
        if let Some(cycle) = cycle
            && cycle > last
        {
            return Err(SliceError::BeyondLog { which, cycle, last }.into());
        }
    }
    Ok(CycleRange {
        first: from.unwrap_or(0),
        last: to.unwrap_or(u64::MAX),
    })
}

/// Whether the log holds a record (plant state, command or timing) of a cycle in `range`: a
/// slice the log lost whole has nothing to compare.
pub fn holds_cycles(stream: &mut LogStream, range: CycleRange) -> Result<bool, LogReadError> {
    for group in stream.records(range) {
        if group?.has_cycle() {
            return Ok(true);
        }
    }
    Ok(false)
}

/// Why a slice could not be taken: bad arguments, or the log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum SliceErrorOrRead {
    #[error(transparent)]
    Slice(#[from] SliceError),
    #[error(transparent)]
    Read(#[from] LogReadError),
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error(
        "the controller snapshot of cycle {cycle} was written by `{logged}`, the log's controller is `{current}`"
    )]
    SnapshotController {
        cycle: u64,
        logged: String,
        current: String,
    },
    #[error(
        "the log was written by controller version {logged}, and `{controller}` in this build \
         (controller version {current}) does not compute as that version does: its torques \
         cannot be reproduced bit for bit (re-run the scenario with this build to get a log it \
         replays)"
    )]
    ControllerVersion {
        controller: &'static str,
        logged: String,
        current: u32,
    },
    #[error(
        "the log was written by controller version {logged}, newer than this build's \
         {current}: its torques can be reproduced only by a build of that version or later"
    )]
    NewerControllerVersion { logged: u32, current: u32 },
    #[error("the controller snapshot of cycle {cycle} does not fit the controller")]
    SnapshotShape {
        cycle: u64,
        #[source]
        source: crate::model::control::SnapshotLengthError,
    },
}

/// How many snapshot intervals back a sliced replay looks for a snapshot before it starts
/// from cycle 0 instead.
const SNAPSHOT_SEARCH: u64 = 8;

/// The controller snapshot at or before `cycle`: the log's snapshots lie on multiples of
/// `log.snapshot_interval_s`. None: the log has none before it (start from cycle 0).
pub fn snapshot_at_or_before(
    stream: &mut LogStream,
    cycle: u64,
) -> Result<Option<LoggedSnapshot>, LogReadError> {
    if cycle == 0 || stream.channel_messages(topic::CONTROLLER_SNAPSHOT) == 0 {
        return Ok(None);
    }
    let every = stream.config.snapshot_every_cycles();
    let mut candidate = cycle / every * every;
    for _ in 0..SNAPSHOT_SEARCH {
        if candidate == 0 {
            return Ok(None);
        }
        for group in stream.records(CycleRange {
            first: candidate,
            last: candidate,
        }) {
            if let Some(snapshot) = group?.snapshot {
                return Ok(Some(snapshot));
            }
        }
        candidate -= every;
    }
    Ok(None)
}

/// A version recorded in the log's `build` metadata under `key` (1 for logs from before it was
/// recorded): its number, if it is one, and how to show it in a message (a value that is not a
/// number quoted, and cut short).
pub fn logged_build_version(stream: &LogStream, key: &str) -> (String, Option<u32>) {
    let Some(text) = stream
        .metadata
        .get(crate::log::metadata::BUILD)
        .and_then(|build| build.get(key))
    else {
        return ("1".to_owned(), Some(1));
    };
    match text.parse() {
        Ok(number) => (text.clone(), Some(number)),
        Err(_) => (
            format!("{:?}", text.chars().take(40).collect::<String>()),
            None,
        ),
    }
}

/// A replay reproduces the log's built-in controller bit for bit only with the arithmetic that
/// wrote the log (see [`crate::model::control::CONTROLLER_VERSION`]).
pub fn check_controller_version(stream: &LogStream) -> Result<(), ReplayError> {
    let (logged, number) = logged_build_version(stream, "controller_version");
    let current = crate::model::control::CONTROLLER_VERSION;
    let kind = stream.config.run.controller;
    if let Some(logged) = number.filter(|&logged| logged > current) {
        return Err(ReplayError::NewerControllerVersion { logged, current });
    }
    if !number.is_some_and(|logged| (kind.arithmetic_changed_in()..=current).contains(&logged)) {
        return Err(ReplayError::ControllerVersion {
            controller: kind.name(),
            logged,
            current,
        });
    }
    Ok(())
}

/// The log's controller, restored from the snapshot at or before `range.first`; and the cycle
/// it starts at.
fn controller_for(
    stream: &mut LogStream,
    range: CycleRange,
) -> Result<(ControllerSide, u64), ReplayError> {
    check_controller_version(stream)?;
    let Some(snapshot) = snapshot_at_or_before(stream, range.first)? else {
        return Ok((ControllerSide::new(&stream.config), 0));
    };
    Ok((restored(&stream.config, &snapshot)?, snapshot.cycle))
}

/// The log's controller as `snapshot` holds it.
fn restored(config: &Config, snapshot: &LoggedSnapshot) -> Result<ControllerSide, ReplayError> {
    let current = config.run.controller.to_string();
    if snapshot.controller != current {
        return Err(ReplayError::SnapshotController {
            cycle: snapshot.cycle,
            logged: snapshot.controller.clone(),
            current,
        });
    }
    let mut controller = ControllerSide::new(config);
    controller
        .restore(&snapshot.state)
        .map_err(|source| ReplayError::SnapshotShape {
            cycle: snapshot.cycle,
            source,
        })?;
    Ok(controller)
}

/// Why a comparison stopped at a gap did not take up again: no later snapshot.
fn no_snapshot_after(range: CycleRange) -> String {
    if range.last == u64::MAX {
        "the log holds no controller snapshot after it to take up again from".to_owned()
    } else {
        format!(
            "the log holds no controller snapshot after it, up to cycle {}, to take up again from",
            range.last
        )
    }
}

/// Why a comparison of a foreign controller stopped at a gap did not take up again.
pub const FOREIGN_NOT_RESUMED: &str =
    "a foreign controller runs from cycle 0 and cannot be taken up again after a gap";

/// What the log holds from cycle `at` on, where a check found no `needed` record.
struct AfterGap {
    /// The first cycle from `at` on with the needed record (None: the log has none).
    next: Option<u64>,
    /// Whether any cycle of `at..next` holds a record at all.
    any_record: bool,
    /// The first controller snapshot after `next` a check can take up again from (with
    /// `resumable`), up to `last`.
    resume: Option<LoggedSnapshot>,
}

impl AfterGap {
    /// Reads from `at` on. `needed` says whether a group holds what the check needs;
    /// `resumable`, whether the check can take up at a snapshot in a group given the group
    /// before it (None: that cycle is not in the log); None for `resumable`: the check cannot
    /// take up again, only `next` is looked for.
    fn scan(
        stream: &mut LogStream,
        at: u64,
        last: u64,
        needed: fn(&CycleRecords) -> bool,
        resumable: Option<fn(&CycleRecords, Option<&CycleRecords>) -> bool>,
    ) -> Result<Self, LogReadError> {
        let mut found = Self {
            next: None,
            any_record: false,
            resume: None,
        };
        let mut previous: Option<CycleRecords> = None;
        for group in stream.records(CycleRange {
            first: at,
            last: u64::MAX,
        }) {
            let group = group?;
            if found.next.is_none() {
                if needed(&group) {
                    found.next = Some(group.cycle);
                } else {
                    found.any_record |= group.has_cycle();
                }
            }
            let Some(resumable) = resumable else {
                if found.next.is_some() {
                    break;
                }
                continue;
            };
            if found.next.is_some() {
                if group.cycle > last {
                    break;
                }
                let before = previous.as_ref().filter(|p| p.cycle + 1 == group.cycle);
                if group
                    .snapshot
                    .as_ref()
                    .is_some_and(|s| s.cycle == group.cycle)
                    && resumable(&group, before)
                {
                    found.resume = group.snapshot.clone();
                    break;
                }
            }
            previous = Some(group);
        }
        Ok(found)
    }

    /// What the log lacks from `at`: the cycles up to `next`, or everything up to `end`.
    fn lack(
        &self,
        stream: &mut LogStream,
        at: u64,
        end: u64,
        record: &'static str,
        expected: &ExpectedCycles,
    ) -> Result<Lack, LogReadError> {
        Ok(match self.next {
            Some(next) => Lack::Cycles {
                first: at,
                last: next - 1,
                record: self.any_record.then_some(record),
            },
            None => Lack::End {
                last_logged: stream.last_cycle()?,
                from: at,
                to: end.saturating_sub(1).max(at),
                expected: expected.clone(),
            },
        })
    }
}

/// Rebuilds the controller from the logged configuration and feeds it every logged plant state
/// in cycle order, as the controller process saw them: every state, late or not, so a lost
/// *command* record does not break the comparison after it (that cycle is not compared). Each
/// recomputed command, as the controller would have published it (a non-finite τ becomes a
/// flagged zero), is compared with the logged one bit for bit, signal by signal (τ first),
/// flags included. A lost *state* record stops the comparison there: the controller's state
/// beyond it is unknown, until the next controller snapshot in the log, where it takes up
/// again (the controller restored from it, as a slice starts). The cycles in between are not
/// compared, and the report says so ([`ComparisonReport::stops`]); so does it when the log
/// ends before the cycles it should hold ([`ExpectedCycles`]).
///
/// A slice starts at the controller snapshot at or before its first cycle and compares the
/// cycles of the slice; the log is streamed, only the chunks from the snapshot on are read.
pub fn replay_commands(
    stream: &mut LogStream,
    range: CycleRange,
) -> Result<ComparisonReport, ReplayError> {
    let (mut controller, start) = controller_for(stream, range)?;
    let metadata = stream.metadata.clone();
    let config = stream.config.clone();
    let expected_cycles =
        ExpectedCycles::of(&metadata, &config, || stream.last_cycle().ok().flatten());
    let mut report = ComparisonReport::covering(range, expected_cycles.clone(), start);
    let config = stream.config.clone();
    let mut expected = start;
    // Past a lost state: the controller's state is unknown until a snapshot restores it.
    let mut lost = false;
    let mut gap_has_records = false;
    for group in stream.records(CycleRange {
        first: start,
        last: range.last,
    }) {
        let group = group?;
        let Some(state) = group.state else {
            gap_has_records |= group.cycle >= expected && group.has_cycle();
            continue;
        };
        let k = state.sample.cycle;
        if k < expected {
            continue;
        }
        if k != expected && !lost {
            report.stop(
                expected,
                Lack::Cycles {
                    first: expected,
                    last: k - 1,
                    record: gap_has_records.then_some("plant state"),
                },
                no_snapshot_after(range),
            );
            lost = true;
        }
        gap_has_records = false;
        if lost {
            let Some(snapshot) = group.snapshot.as_ref().filter(|s| s.cycle == k) else {
                continue;
            };
            controller = restored(&config, snapshot)?;
            report.resumed_at(k);
            lost = false;
            expected = k;
        }
        let logged = group.command.filter(|c| c.cycle == k);
        let taken_on_time = group
            .timing
            .as_ref()
            .is_some_and(|timing| timing.verdict.torque_received_ns.is_some());
        if logged.is_none() && !taken_on_time {
            // Stepping on a state the controller may never have processed would compare the
            // rest against a controller that is not the one that ran.
            report.stop(k, Lack::NoCommand { cycle: k }, no_snapshot_after(range));
            lost = true;
            continue;
        }
        expected += 1;
        let published = LoggedCommandOutput::published(&controller.step(&state.sample));
        let Some(logged) = logged else {
            report.hole(k, "command");
            continue;
        };
        if k < range.first {
            continue;
        }
        report.compare_command(k, &logged_output(&logged), &published);
    }
    if !lost && expected < report.end {
        let end = report.end;
        let after = AfterGap::scan(stream, expected, range.last, |g| g.state.is_some(), None)?;
        // The gap runs past the end of the slice (the loop met no state after it), or the log
        // ends: nothing to take up again.
        let lack = after.lack(stream, expected, end, "plant state", &expected_cycles)?;
        report.stop(expected, lack, "");
    }
    report.finish();
    Ok(report)
}

/// A logged command as the controller published it.
pub fn logged_output(logged: &crate::log::LoggedCommand) -> LoggedCommandOutput {
    LoggedCommandOutput {
        output: logged.output,
        flags: logged.flags,
    }
}

impl ComparisonReport {
    /// Compares cycle `k`'s logged command with the recomputed one bit for bit: every signal
    /// (τ first), t, and the flags.
    pub fn compare_command(
        &mut self,
        k: u64,
        logged: &LoggedCommandOutput,
        recomputed: &LoggedCommandOutput,
    ) {
        let flags = [(
            Field::Named("flags"),
            f64::from(logged.flags),
            f64::from(recomputed.flags),
        )];
        let signals = logged
            .output
            .signals()
            .into_iter()
            .zip(recomputed.output.signals())
            .zip(SIGNALS)
            .flat_map(|((a, b), name)| {
                [
                    (Field::Signal(name, 0), a[0], b[0]),
                    (Field::Signal(name, 1), a[1], b[1]),
                ]
            });
        let time = [(Field::Named("t"), logged.output.t, recomputed.output.t)];
        self.record(k, &mut differing(k, signals.chain(time).chain(flags)));
    }
}

/// A log whose torques came from a foreign controller, given to a tool that would recompute
/// them with a built-in one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{path}: its torques came from the external controller `{command}` (run.controller_cmd), not from the built-in `{controller}`, so {tool} with the built-in controller would not reproduce that run; {remedy}"
)]
pub struct ExternalControllerLog {
    pub path: String,
    pub command: String,
    pub controller: String,
    pub tool: &'static str,
    pub remedy: &'static str,
}

/// How an offline tool was told to produce the torques of a log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControllerChoice {
    /// Nothing said: the log's own controller.
    Logged,
    /// A built-in controller named explicitly (`--controller KIND`).
    Builtin,
    /// A foreign controller (`--controller-cmd CMD`).
    External,
}

/// The check every offline tool that recomputes torques (`replay`, `replay --resim`, `sim
/// --latency trace:`, `budget`) makes first: a log of a foreign controller
/// (`run.controller_cmd` set) is refused unless the user named the controller to use —
/// `--controller-cmd` or a built-in one explicitly. `remedy` is the tool's sentence on what to
/// give instead.
pub fn check_controller_source(
    path: &std::path::Path,
    config: &crate::config::Config,
    tool: &'static str,
    choice: ControllerChoice,
    remedy: &'static str,
) -> Result<(), ExternalControllerLog> {
    match (config.run.torque_source_command(), choice) {
        (Some(command), ControllerChoice::Logged) => Err(ExternalControllerLog {
            path: path.display().to_string(),
            command: command.to_owned(),
            controller: config.run.controller.to_string(),
            tool,
            remedy,
        }),
        _ => Ok(()),
    }
}

/// Why a re-simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    #[error("the configuration with the what-if changes is not valid")]
    Config(#[from] ConfigError),
    #[error("the re-simulation failed")]
    Sim(#[from] SimError),
    #[error(
        "the log was written by physics version {logged} and this build is version {current}: \
         a re-simulation cannot be bit-exact (command replay, `anpid replay LOG`, still is)"
    )]
    PhysicsVersion { logged: String, current: u32 },
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error(
        "a sliced re-simulation starts at the snapshot of cycle {cycle}, but the log lacks its {what}"
    )]
    SliceStart { cycle: u64, what: &'static str },
}

impl ResimError {
    /// The log's read error, if reading the log is what failed (a broken log is the user's
    /// input; everything else is the re-simulation's), else the error itself.
    pub fn into_read_error(self) -> Result<LogReadError, Self> {
        match self {
            Self::Read(error) | Self::Replay(ReplayError::Read(error)) => Ok(error),
            other => Err(other),
        }
    }
}

/// Commands before a sliced re-simulation's first cycle kept for torques that arrive late.
const RESUME_COMMANDS: u64 = 4096;

/// Where a sliced re-simulation takes up at cycle `start`: the logged plant state and tick of
/// `start`, the miss streak and the torque in force after `start - 1`, and the commands before
/// it, from `known_from` on (a re-simulation taken up again after a gap knows none from before
/// the gap's end).
fn resume_point(
    stream: &mut LogStream,
    start: u64,
    known_from: u64,
) -> Result<ResumePoint, ResimError> {
    let missing = |what| ResimError::SliceStart { cycle: start, what };
    let commands_from = start.saturating_sub(RESUME_COMMANDS).max(known_from);
    let mut commands = Vec::new();
    let mut before = None;
    let mut silent_streak = 0;
    let mut at = None;
    for group in stream.records(CycleRange {
        first: commands_from,
        last: start,
    }) {
        let group = group?;
        if group.cycle < start {
            if let Some(command) = group.command {
                let tau: [f64; 2] = command.output.tau.into();
                let valid = command.flags == 0 && tau.iter().all(|v| v.is_finite());
                commands.push((command.cycle, tau, valid));
            }
            if let Some(timing) = &group.timing {
                silent_streak = if timing.verdict.took_a_command() {
                    0
                } else {
                    silent_streak + 1
                };
            }
            if group.cycle + 1 == start {
                before = group.timing.map(|t| t.verdict);
            }
        } else {
            at = Some(group);
        }
    }
    let at = at.ok_or_else(|| missing("records"))?;
    let sample = at.state.ok_or_else(|| missing("plant state"))?.sample;
    let timing = at.timing.ok_or_else(|| missing("timing record"))?;
    let before = before.ok_or_else(|| missing("timing record of the cycle before"))?;
    Ok(ResumePoint {
        sample,
        scheduled_ns: timing.stamps.scheduled_ns,
        miss_streak: before.miss_streak,
        silent_streak,
        in_force: before.switches.last(),
        commands,
        commands_from,
    })
}

/// Re-runs the closed loop in-process with the logged configuration on the logged timeline:
/// every tick, wake-up, receive stamp and end of wait as the plant recorded them, through the
/// timing machine, which re-derives every verdict and fallback. Compares the logged plant
/// trajectory (q, dq at every tick, and the torque in force at the end of every sample) bit
/// for bit. A cycle without a plant state record is not compared (the loop goes on: it
/// integrates the plant itself). The logged timeline stops where the log lacks a timing
/// record: the loop takes up again at the first controller snapshot after the gap whose
/// cycle has the plant's state and timing and whose cycle before has its timing (as a slice
/// starts), and the cycles in between are not compared; the report says where and why
/// ([`ComparisonReport::stops`]), and so when the log ends before the cycles it should hold.
///
/// A slice starts at the controller snapshot at or before its first cycle, with the plant's
/// logged state there and the logged timing history, and compares the cycles of the slice.
pub fn resimulate(
    stream: &mut LogStream,
    range: CycleRange,
) -> Result<ComparisonReport, ResimError> {
    check_physics_version(stream)?;
    let (mut controller, start) = controller_for(stream, range)?;
    let mut resume = if start > 0 {
        Some(resume_point(stream, start, 0)?)
    } else {
        None
    };
    let metadata = stream.metadata.clone();
    let expected = ExpectedCycles::of(&metadata, &stream.config.clone(), || {
        stream.last_cycle().ok().flatten()
    });
    let mut report = ComparisonReport::covering(range, expected.clone(), start);
    let config = stream.config.clone();
    let mut after_gap = false;
    loop {
        let after = match resimulate_from(stream, range, controller, resume.as_ref(), &mut report) {
            Ok(None) => break,
            Ok(Some(at)) => {
                let after = AfterGap::scan(
                    stream,
                    at,
                    range.last,
                    |g| g.timing.is_some(),
                    Some(resim_can_resume),
                )?;
                let lack = after.lack(stream, at, report.end, "timing", &expected)?;
                let not_resumed = match after.next {
                    Some(next) if next <= range.last => no_snapshot_after(range),
                    _ => String::new(),
                };
                report.stop(at, lack, not_resumed);
                after
            }
            // Taken up after a gap, the loop met a torque whose command the log lacks: it
            // stops in that cycle, and may take up again at a later snapshot.
            Err(ResimError::Sim(SimError::Timeline(TimelineError::BeforeHistory {
                cycle,
                ..
            }))) if after_gap => {
                let at = report.reached;
                report.stop(at, Lack::LostTorque { cycle }, no_snapshot_after(range));
                AfterGap::scan(stream, at + 1, range.last, |_| true, Some(resim_can_resume))?
            }
            Err(error) => return Err(error),
        };
        let Some(snapshot) = after.resume else {
            break;
        };
        let cycle = snapshot.cycle;
        controller = restored(&config, &snapshot)?;
        resume = Some(resume_point(stream, cycle, after.next.unwrap_or(cycle))?);
        report.resumed_at(cycle);
        after_gap = true;
    }
    report.finish();
    Ok(report)
}

/// Whether a re-simulation can take up at the snapshot in `group`: the plant's state and tick
/// there, and the timing of the cycle before.
fn resim_can_resume(group: &CycleRecords, before: Option<&CycleRecords>) -> bool {
    group.state.is_some()
        && group.timing.is_some()
        && before.is_some_and(|before| before.timing.is_some())
}

/// [`resimulate`] with `controller` in place of the log's own: from cycle 0 (a controller the
/// loop cannot restore from a snapshot), comparing the cycles of `range`; it does not take up
/// again after a gap. `anpid replay --resim --controller-cmd` passes a foreign controller
/// process here ([`crate::process::external_replay::resimulate_through`]).
pub fn resimulate_with(
    stream: &mut LogStream,
    range: CycleRange,
    controller: impl CycleController,
) -> Result<ComparisonReport, ResimError> {
    check_physics_version(stream)?;
    let metadata = stream.metadata.clone();
    let expected = ExpectedCycles::of(&metadata, &stream.config.clone(), || {
        stream.last_cycle().ok().flatten()
    });
    let mut report = ComparisonReport::covering(range, expected.clone(), 0);
    if let Some(at) = resimulate_from(stream, range, controller, None, &mut report)? {
        let after = AfterGap::scan(stream, at, range.last, |g| g.timing.is_some(), None)?;
        let lack = after.lack(stream, at, report.end, "timing", &expected)?;
        let not_resumed = match after.next {
            Some(next) if next <= range.last => FOREIGN_NOT_RESUMED,
            _ => "",
        };
        report.stop(at, lack, not_resumed);
    }
    report.finish();
    Ok(report)
}

/// A re-simulation is bit-exact only with the physics that wrote the log.
pub fn check_physics_version(stream: &LogStream) -> Result<(), ResimError> {
    let (logged, number) = logged_build_version(stream, "physics_version");
    if number != Some(crate::model::arm::PHYSICS_VERSION) {
        return Err(ResimError::PhysicsVersion {
            logged,
            current: crate::model::arm::PHYSICS_VERSION,
        });
    }
    Ok(())
}

/// Re-simulates from `resume` (None: cycle 0) into `report`, until the logged timeline ends:
/// Some(cycle) when it ended short of the cycles the report covers (a gap, or the log's end).
fn resimulate_from(
    stream: &mut LogStream,
    range: CycleRange,
    controller: impl CycleController,
    resume: Option<&ResumePoint>,
    report: &mut ComparisonReport,
) -> Result<Option<u64>, ResimError> {
    let start = resume.map_or(0, |resume| resume.sample.cycle);
    report.reached = start;
    let config = stream.config.clone();
    let mut timeline = LoggedTimeline::new(stream.records(CycleRange {
        first: start,
        last: range.last,
    }));
    let logged_state = timeline.logged_state();
    let first = range.first;
    let mut observer = |record: &CycleRecord<'_>| -> Result<(), ObserverError> {
        let k = record.sample.cycle;
        report.reached = k + 1;
        if k < first {
            return Ok(());
        }
        let Some(logged) = logged_state.get().filter(|s| s.sample.cycle == k) else {
            report.hole(k, "plant state");
            return Ok(());
        };
        let (ls, rs) = (&logged.sample, record.sample);
        let (la, ra) = (logged.actuation.applied(), record.actuation.applied());
        let pairs = [
            (Field::Signal("q", 0), ls.q[0], rs.q[0]),
            (Field::Signal("q", 1), ls.q[1], rs.q[1]),
            (Field::Signal("dq", 0), ls.dq[0], rs.dq[0]),
            (Field::Signal("dq", 1), ls.dq[1], rs.dq[1]),
            (Field::Named("t"), ls.t, rs.t),
            (Field::Signal("applied_torque", 0), la[0], ra[0]),
            (Field::Signal("applied_torque", 1), la[1], ra[1]),
        ];
        report.record(k, &mut differing(k, pairs));
        Ok(())
    };
    let outcome =
        sim::run_controller_from(&config, controller, resume, &mut timeline, &mut observer);
    if let Some(error) = timeline.take_error() {
        return Err(error.into());
    }
    let outcome = outcome?;
    Ok(match outcome.end {
        SimEnd::TimelineEnded { cycle } if cycle < report.end => Some(cycle),
        _ => None,
    })
}

/// The tracking metrics of the logged run, recomputed from the logged errors e over the
/// configured window (the whole log, streamed).
pub fn logged_tracking(stream: &mut LogStream) -> Result<Option<TrackingMetrics>, LogReadError> {
    let mut window = sim::tracking_window(&stream.config);
    for group in stream.records(CycleRange::ALL) {
        if let Some(command) = group?.command {
            window.record(command.cycle, command.output.e.into());
        }
    }
    Ok(window.result())
}

/// The logged configuration with `overrides` (`section.key=value`) applied.
pub fn changed_config(stream: &LogStream, overrides: &[String]) -> Result<Config, ConfigError> {
    let origin = format!("{} (config metadata)", stream.path().display());
    Config::from_text(&origin, &stream.config_toml, overrides)
}

/// The closed loop re-run in-process with `config` (every torque on time): its tracking.
pub fn what_if(config: &Config) -> Result<Option<TrackingMetrics>, ResimError> {
    Ok(sim::run(config)?.tracking)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn summary(pairs: &[(&str, &str)]) -> BTreeMap<String, BTreeMap<String, String>> {
        let fields = pairs
            .iter()
            .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
            .collect();
        BTreeMap::from([(crate::log::metadata::SUMMARY.to_owned(), fields)])
    }

    #[test]
    fn the_cycles_a_log_should_hold_come_from_the_plant_then_its_last_record_then_the_plan() {
        let config = Config::builtin_with("default", &["run.duration_s=3".into()]).unwrap();
        let planned = config.cycles();
        let of = |metadata| ExpectedCycles::of(&metadata, &config, || Some(41));
        let plant = of(summary(&[("cycles_completed", "7")]));
        assert_eq!((plant.cycles, plant.from), (7, "plant"));
        let silent = of(summary(&[("plant_went_silent", "true")]));
        assert_eq!((silent.cycles, silent.from), (42, "last_record"));
        // The logger alone was stopped while the plant ran on: how many cycles it ran is not
        // in the log, which is then measured against the plan.
        let plan = of(summary(&[("plant_went_silent", "false")]));
        assert_eq!(
            (plan.cycles, plan.from, plan.has_summary),
            (planned, "plan", true)
        );
        let nothing =
            ExpectedCycles::of(&summary(&[("plant_went_silent", "true")]), &config, || None);
        assert_eq!((nothing.cycles, nothing.from), (0, "last_record"));
        let unfinished = of(BTreeMap::new());
        assert_eq!(
            (unfinished.cycles, unfinished.from, unfinished.has_summary),
            (planned, "plan", false)
        );
    }
}
