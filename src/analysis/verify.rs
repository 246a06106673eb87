//! Every logged verdict re-checked from the logged stamps alone, with the same timing machine
//! the plant ran ([`check_verdicts`]), and the logged timeline as a [`Timeline`] for
//! `replay --resim`, which re-derives every fallback through that machine instead of reading
//! the decisions back.

use std::cell::Cell;
use std::collections::BTreeMap;
use std::rc::Rc;

use serde::Serialize;

use crate::config::Config;
use crate::log::{CycleRecords, LogReadError, LoggedState};
use crate::sim::{Taken, Timeline, TimelineError, Wait};
use crate::timing::cycle::measured_command_age_ns;
use crate::timing::first_arrival::AwaitedTorques;
use crate::timing::machine::{
    Arrival, ArrivalOutcome, CycleVerdict, FirstArrival, Streaks, Switch, TimingMachine,
    TimingRules,
};

/// One torque the plant took during a cycle's wait, as the log records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct LoggedArrival {
    cycle: u64,
    received_ns: u64,
    valid: bool,
}

/// The torques the plant took during the wait of the group's cycle, in the order it took them
/// (by receive stamp; torque k ends the wait, so it is last among equal stamps).
fn arrivals_of(group: &CycleRecords, out: &mut Vec<LoggedArrival>) {
    out.clear();
    for (late, _) in &group.late_torques {
        out.push(LoggedArrival {
            cycle: late.cycle,
            received_ns: late.received_ns,
            valid: late.valid,
        });
    }
    if let Some(timing) = &group.timing
        && let Some(received_ns) = timing.verdict.torque_received_ns
    {
        out.push(LoggedArrival {
            cycle: timing.cycle,
            received_ns,
            valid: timing.verdict.torque_valid,
        });
    }
    out.sort_by_key(|a| (a.received_ns, a.cycle));
}

/// The logged timeline, streamed: per cycle, the stamps and the torques taken during its wait
/// in the order the plant took them. It ends at the first cycle without a timing record (the
/// end of the log or of the slice, or a gap) or at a read error ([`Self::take_error`]).
pub struct LoggedTimeline<I> {
    records: I,
    /// The group of the cycle being run.
    current: Option<CycleRecords>,
    /// A group read ahead (a later cycle than the one asked for).
    ahead: Option<CycleRecords>,
    arrivals: Vec<LoggedArrival>,
    next_arrival: usize,
    /// The logged plant state of the cycle being run, for the observer.
    logged_state: Rc<Cell<Option<LoggedState>>>,
    error: Option<LogReadError>,
}

impl<I: Iterator<Item = Result<CycleRecords, LogReadError>>> LoggedTimeline<I> {
    pub fn new(records: I) -> Self {
        Self {
            records,
            current: None,
            ahead: None,
            arrivals: Vec::new(),
            next_arrival: 0,
            logged_state: Rc::new(Cell::new(None)),
            error: None,
        }
    }

    /// The logged state of the cycle the timeline is at, updated by every `start`.
    pub fn logged_state(&self) -> Rc<Cell<Option<LoggedState>>> {
        Rc::clone(&self.logged_state)
    }

    /// The read error that ended the timeline, if one did.
    pub fn take_error(&mut self) -> Option<LogReadError> {
        self.error.take()
    }

    /// The group of `cycle`, skipping earlier ones; None past it or at the end.
    fn group(&mut self, cycle: u64) -> Option<CycleRecords> {
        loop {
            let group = match self.ahead.take() {
                Some(group) => group,
                None => match self.records.next()? {
                    Ok(group) => group,
                    Err(error) => {
                        self.error = Some(error);
                        return None;
                    }
                },
            };
            if group.cycle < cycle {
                continue;
            }
            if group.cycle > cycle {
                self.ahead = Some(group);
                return None;
            }
            return Some(group);
        }
    }
}

impl<I: Iterator<Item = Result<CycleRecords, LogReadError>>> Timeline for LoggedTimeline<I> {
    fn start(&mut self, cycle: u64, _grid_ns: u64) -> Result<Option<(u64, u64)>, TimelineError> {
        self.current = self.group(cycle);
        self.logged_state
            .set(self.current.as_ref().and_then(|group| group.state));
        let Some(group) = &self.current else {
            return Ok(None);
        };
        let Some(timing) = &group.timing else {
            return Ok(None);
        };
        let stamps = (timing.stamps.scheduled_ns, timing.stamps.wake_ns);
        arrivals_of(group, &mut self.arrivals);
        self.next_arrival = 0;
        Ok(Some(stamps))
    }

    fn sent(&mut self, _cycle: u64, _wait: &Wait) {}

    fn next_arrival(&mut self, _cycle: u64, _wait: &Wait) -> Option<Taken> {
        let a = self.arrivals.get(self.next_arrival)?;
        self.next_arrival += 1;
        Some(Taken {
            cycle: a.cycle,
            received_ns: a.received_ns,
            valid: Some(a.valid),
        })
    }

    fn wait_end(&mut self, _cycle: u64, _wait: &Wait, _taken: Option<u64>) -> u64 {
        self.current
            .as_ref()
            .and_then(|group| group.timing.as_ref())
            .map_or(0, |timing| timing.verdict.wait_end_ns)
    }
}

/// The first logged verdict that the stamps do not support.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct VerdictDisagreement {
    pub cycle: u64,
    /// Which part of the record differs, e.g. `verdict`, `late_discarded`, `switches`.
    pub field: String,
    pub logged: String,
    pub recomputed: String,
    /// The stamps the recomputation used.
    pub scheduled_ns: u64,
    pub wake_ns: u64,
    pub deadline_ns: Option<u64>,
    pub torque_received_ns: Option<u64>,
    pub wait_end_ns: u64,
}

/// Totals of the verdicts over the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
pub struct VerdictTotals {
    pub deadline_misses: u64,
    pub late_discarded: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
}

impl From<crate::timing::machine::TimingCounters> for VerdictTotals {
    fn from(counters: crate::timing::machine::TimingCounters) -> Self {
        Self {
            deadline_misses: counters.deadline_misses,
            late_discarded: counters.late_discarded,
            late_applied: counters.late_applied,
            skipped_ticks: counters.skipped_ticks,
        }
    }
}

impl VerdictTotals {
    /// Adds one cycle's verdict: the one way every count of a run is summed from its records.
    pub fn count(&mut self, verdict: &CycleVerdict) {
        self.deadline_misses += u64::from(verdict.verdict.is_miss());
        self.late_discarded += u64::from(verdict.late_discarded);
        self.late_applied += u64::from(verdict.late_applied);
        self.skipped_ticks += verdict.skipped_ticks;
    }
}

/// The outcome of re-checking a log's verdicts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VerdictCheck {
    /// Cycle records whose verdict was recomputed and compared.
    pub checked: u64,
    pub disagreements: u64,
    pub first_disagreement: Option<VerdictDisagreement>,
    /// Where the check lost the thread (a missing record) and took up the logged history.
    pub resynchronised_at: Vec<u64>,
    /// Late-torque records missing from the log (gaps in their running index).
    pub late_records_missing: u64,
    pub recomputed: VerdictTotals,
    pub logged: VerdictTotals,
}

impl VerdictCheck {
    pub fn agrees(&self) -> bool {
        self.disagreements == 0
    }
}

fn switches_key(switches: &[Switch]) -> Vec<(u64, u32, Option<u64>)> {
    switches
        .iter()
        .map(|s| {
            (
                s.offset_ns,
                crate::ipc::messages::source_code(s.source),
                s.command_cycle,
            )
        })
        .collect()
}

/// Compares the parts of a verdict record that the stamps decide. The torque values are the
/// controller's (checked by replay), not the timing's.
fn compare(
    logged: &CycleVerdict,
    recomputed: &CycleVerdict,
) -> Option<(&'static str, String, String)> {
    let pairs: [(&'static str, String, String); 10] = [
        (
            "verdict",
            logged.verdict.name().to_owned(),
            recomputed.verdict.name().to_owned(),
        ),
        (
            "deadline_ns",
            format!("{:?}", logged.deadline_ns),
            format!("{:?}", recomputed.deadline_ns),
        ),
        (
            "late_discarded",
            logged.late_discarded.to_string(),
            recomputed.late_discarded.to_string(),
        ),
        (
            "late_applied",
            logged.late_applied.to_string(),
            recomputed.late_applied.to_string(),
        ),
        (
            "skipped_ticks",
            logged.skipped_ticks.to_string(),
            recomputed.skipped_ticks.to_string(),
        ),
        (
            "miss_streak",
            logged.miss_streak.to_string(),
            recomputed.miss_streak.to_string(),
        ),
        (
            "controller_lost",
            logged.controller_lost.to_string(),
            recomputed.controller_lost.to_string(),
        ),
        (
            "torque_source",
            format!("{:?}", logged.source),
            format!("{:?}", recomputed.source),
        ),
        (
            "deferred_switches",
            logged.deferred_switches.to_string(),
            recomputed.deferred_switches.to_string(),
        ),
        (
            "switches",
            format!("{:?}", switches_key(logged.switches.as_slice())),
            format!("{:?}", switches_key(recomputed.switches.as_slice())),
        ),
    ];
    pairs.into_iter().find(|(_, a, b)| a != b)
}

/// Recomputes every logged cycle's verdict from its logged stamps (tick, wake-up, the receive
/// stamps of the torques taken during its wait, the end of the wait) through the timing
/// machine, and compares it with the logged verdict record, one cycle at a time
/// ([`Self::feed`]). Where a record is missing the machine takes up the logged history (miss
/// streak, torque in force) at the next record, and says so.
pub struct VerdictChecker {
    rules: TimingRules,
    machine: TimingMachine,
    check: VerdictCheck,
    previous: Option<CycleVerdict>,
    /// The first cycle fed (a slice's start is taken up without counting as a gap).
    first: u64,
    /// The torque in force before `first`, from the record before the slice.
    in_force_before_first: Option<Switch>,
    expected_late_index: Option<u64>,
    arrivals: Vec<LoggedArrival>,
    /// The logged commands not yet taken, by cycle: a zero fallback switches only away from a
    /// torque in force that is not zero already, so the recomputation needs the values.
    command_tau: BTreeMap<u64, [f64; 2]>,
    /// Which late torque carries its cycle's round trip, recomputed from the records.
    awaited: AwaitedTorques,
    period_ns: u64,
    /// The previous cycle's logged state: its cycle and command age.
    previous_age: Option<(u64, u64)>,
}

/// Commands the plant never took stay in [`VerdictChecker::command_tau`]; it keeps this many.
const COMMANDS_KEPT: usize = 1 << 16;

impl VerdictChecker {
    /// A checker for a log of `config` whose records start at cycle `first` (0: the whole log).
    pub fn new(config: &Config, first: u64) -> Self {
        let rules = TimingRules::from_config(config);
        Self {
            machine: TimingMachine::new(rules, 0),
            rules,
            check: VerdictCheck {
                checked: 0,
                disagreements: 0,
                first_disagreement: None,
                resynchronised_at: Vec::new(),
                late_records_missing: 0,
                recomputed: VerdictTotals::default(),
                logged: VerdictTotals::default(),
            },
            previous: None,
            first,
            in_force_before_first: None,
            expected_late_index: (first == 0).then_some(0),
            arrivals: Vec::new(),
            command_tau: BTreeMap::new(),
            awaited: AwaitedTorques::new(),
            period_ns: config.period_ns(),
            previous_age: None,
        }
    }

    /// A slice starts after `before`, the logged verdict of the cycle before it: its torque in
    /// force is where the slice's first sample starts.
    pub fn take_up_after(&mut self, before: &CycleVerdict) {
        if before.cycle + 1 == self.first {
            self.in_force_before_first = Some(before.switches.last());
        }
    }

    /// Checks the cycle of `group` (groups in cycle order).
    pub fn feed(&mut self, group: &CycleRecords) {
        for (_, index) in &group.late_torques {
            // A slice does not know the running index before it: it starts at the first seen.
            let expected = *self.expected_late_index.get_or_insert(*index);
            self.check.late_records_missing += index.saturating_sub(expected);
            self.expected_late_index = Some(expected.max(index + 1));
        }
        let first_arrival_mismatch = self.check_first_arrivals(group);
        let command_age_mismatch = self.check_command_age(group);
        if let Some(command) = &group.command {
            let tau = command.output.tau;
            self.command_tau.insert(command.cycle, [tau[0], tau[1]]);
            if self.command_tau.len() > COMMANDS_KEPT
                && let Some((&oldest, _)) = self.command_tau.first_key_value()
            {
                self.command_tau.remove(&oldest);
            }
        }
        let Some(record) = &group.timing else {
            return;
        };
        let check = &mut self.check;
        let machine = &mut self.machine;
        let logged = CycleVerdict {
            source: group
                .state
                .map_or(record.verdict.source, |s| s.actuation.source),
            ..record.verdict
        };
        let continuous = match &self.previous {
            None => record.cycle == 0,
            Some(p) => p.cycle + 1 == record.cycle,
        };
        if !continuous {
            // A gap hides the history of the cycles in it: take up the record's own claim of
            // the streak before it, and the torque in force last seen.
            if self.previous.is_some() || record.cycle != self.first {
                check.resynchronised_at.push(record.cycle);
            }
            let streak = logged
                .miss_streak
                .saturating_sub(u64::from(logged.verdict.is_miss()));
            // The torque in force at the start of the record's sample is the first of its
            // switches (offset 0): across a gap, the record's own claim, like the streak.
            // What was in force at the last record before the gap may have changed in it.
            let in_force = match (self.previous, record.verdict.switches.as_slice().first()) {
                (Some(_), Some(&first)) => first,
                (Some(previous), None) => previous.switches.last(),
                (None, _) => self.in_force_before_first.unwrap_or_default(),
            };
            // The silent streak is not in the record: its claim is the lost flag, which a
            // silent cycle raises only one short of the limit.
            let silent = if logged.controller_lost && !logged.took_a_command() {
                machine.rules().max_consecutive_misses.saturating_sub(1)
            } else {
                0
            };
            let before = Streaks {
                misses: streak,
                silent,
            };
            machine.resume_at(record.cycle, record.stamps.scheduled_ns, before, in_force);
        } else if record.cycle == 0 {
            machine.resume_at(
                0,
                record.stamps.scheduled_ns,
                Streaks::default(),
                Switch::default(),
            );
        }
        let grid_ns = machine.next_scheduled_ns();
        let (scheduled, wake) = (record.stamps.scheduled_ns, record.stamps.wake_ns);
        machine.begin_cycle(scheduled, wake, record.stamps.state_published_ns);
        arrivals_of(group, &mut self.arrivals);
        for taken in &self.arrivals {
            // The values enter a verdict only through the zero fallback (no switch to zero from
            // zero): the logged command, else the value the plant logged switching to it.
            let logged_switch = || {
                (record.verdict.switches.as_slice().iter())
                    .find(|s| s.command_cycle == Some(taken.cycle))
                    .map(|s| s.tau)
            };
            let tau = (self.command_tau.get(&taken.cycle).copied())
                .or_else(logged_switch)
                .unwrap_or([0.0; 2]);
            let arrival = Arrival {
                cycle: taken.cycle,
                received_ns: taken.received_ns,
                tau,
                valid: taken.valid,
            };
            if let ArrivalOutcome::Future = machine.arrival(&arrival) {
                break;
            }
            // Commands come in cycle order: none up to this one is taken any more.
            self.command_tau = self.command_tau.split_off(&(taken.cycle + 1));
        }
        let recomputed = machine.end_cycle(record.verdict.wait_end_ns);
        check.checked += 1;
        check.logged.count(&logged);
        check.recomputed.count(&recomputed);
        let off_grid = (self.rules.paced && scheduled != grid_ns).then(|| {
            (
                "scheduled_ns",
                scheduled.to_string(),
                format!("{grid_ns} (the grid)"),
            )
        });
        if let Some((field, logged_value, recomputed_value)) = off_grid
            .or_else(|| compare(&logged, &recomputed))
            .or(first_arrival_mismatch)
            .or(command_age_mismatch)
        {
            check.disagreements += 1;
            if check.first_disagreement.is_none() {
                check.first_disagreement = Some(VerdictDisagreement {
                    cycle: record.cycle,
                    field: field.to_owned(),
                    logged: logged_value,
                    recomputed: recomputed_value,
                    scheduled_ns: scheduled,
                    wake_ns: wake,
                    deadline_ns: recomputed.deadline_ns,
                    torque_received_ns: record.verdict.torque_received_ns,
                    wait_end_ns: record.verdict.wait_end_ns,
                });
            }
        }
        self.previous = Some(record.verdict);
        self.awaited.end_cycle(
            record.cycle,
            record.stamps.state_published_ns,
            record.verdict.torque_received_ns.is_some(),
        );
    }

    /// Whether the group's state carries the command age that the previous cycle's logged
    /// switches give ([`measured_command_age_ns`]): the age a latency-aware controller was
    /// given. Judged only right after a logged state and timing record of the cycle before.
    fn check_command_age(
        &mut self,
        group: &CycleRecords,
    ) -> Option<(&'static str, String, String)> {
        let state = group.state.as_ref()?;
        let logged = state.sample.command_age_ns;
        let before = self.previous_age.replace((state.sample.cycle, logged));
        let previous = self.previous.as_ref()?;
        let (cycle, age_before) = before?;
        if cycle + 1 != state.sample.cycle || previous.cycle != cycle {
            return None;
        }
        let recomputed =
            measured_command_age_ns(cycle, &previous.switches, self.period_ns, age_before);
        (recomputed != logged)
            .then(|| ("command_age_ns", logged.to_string(), recomputed.to_string()))
    }

    /// Whether each late torque of the group says rightly if it carries its cycle's round trip
    /// (and from which state stamp): the first mismatch. A cycle the checker has no record of
    /// (before a slice, in a gap) is not judged.
    fn check_first_arrivals(
        &mut self,
        group: &CycleRecords,
    ) -> Option<(&'static str, String, String)> {
        let mut mismatch = None;
        for (late, _) in &group.late_torques {
            let judged = late.cycle >= self.first && self.awaited.holds(late.cycle);
            let published = late.first_arrival.map_or(0, |f| f.torque_published_ns);
            let recomputed = self.awaited.take(late.cycle, published);
            if judged && recomputed != late.first_arrival && mismatch.is_none() {
                let describe = |first: Option<FirstArrival>| match first {
                    Some(f) => format!(
                        "the round trip of cycle {} (state published at {} ns)",
                        late.cycle, f.state_published_ns
                    ),
                    None => format!("no round trip (a late torque of cycle {})", late.cycle),
                };
                mismatch = Some((
                    "first_arrival",
                    describe(late.first_arrival),
                    describe(recomputed),
                ));
            }
        }
        mismatch
    }

    pub fn finish(self) -> VerdictCheck {
        self.check
    }
}
