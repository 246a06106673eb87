//! Every logged verdict re-checked from the logged stamps alone, with the same timing machine
//! the plant ran ([`check_verdicts`]), and the logged timeline as a [`Timeline`] for
//! `replay --resim`, which re-derives every fallback through that machine instead of reading
//! the decisions back.

use std::collections::BTreeMap;

use serde::Serialize;

use super::{LogContents, LoggedTiming};
use crate::sim::{Taken, Timeline, TimelineError, Wait};
use crate::timing::{Arrival, ArrivalOutcome, CycleVerdict, Switch, TimingMachine, TimingRules};

/// One torque the plant took during a cycle's wait, as the log records it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct LoggedArrival {
    cycle: u64,
    received_ns: u64,
    valid: bool,
}

/// The logged timeline: per cycle, the stamps and the torques taken during its wait in the
/// order the plant took them (by receive stamp).
pub struct LoggedTimeline<'a> {
    timing: BTreeMap<u64, &'a LoggedTiming>,
    arrivals: BTreeMap<u64, Vec<LoggedArrival>>,
    /// The arrivals of the current cycle still to hand out.
    pending: std::vec::IntoIter<LoggedArrival>,
}

impl<'a> LoggedTimeline<'a> {
    pub fn new(log: &'a LogContents) -> Self {
        let timing: BTreeMap<u64, &LoggedTiming> =
            log.timing.iter().map(|t| (t.cycle, t)).collect();
        let mut arrivals: BTreeMap<u64, Vec<LoggedArrival>> = BTreeMap::new();
        for (late, _) in &log.late_torques {
            arrivals
                .entry(late.received_in_cycle)
                .or_default()
                .push(LoggedArrival {
                    cycle: late.cycle,
                    received_ns: late.received_ns,
                    valid: late.valid,
                });
        }
        for t in &log.timing {
            if let Some(received_ns) = t.verdict.torque_received_ns {
                arrivals.entry(t.cycle).or_default().push(LoggedArrival {
                    cycle: t.cycle,
                    received_ns,
                    valid: t.verdict.torque_valid,
                });
            }
        }
        for list in arrivals.values_mut() {
            // The plant took them in stamp order; torque k ends the wait, so it is last among
            // equal stamps.
            list.sort_by_key(|a| (a.received_ns, a.cycle));
        }
        Self {
            timing,
            arrivals,
            pending: Vec::new().into_iter(),
        }
    }
}

impl Timeline for LoggedTimeline<'_> {
    fn start(&mut self, cycle: u64, _grid_ns: u64) -> Result<Option<(u64, u64)>, TimelineError> {
        let Some(record) = self.timing.get(&cycle) else {
            return Ok(None);
        };
        self.pending = self
            .arrivals
            .get(&cycle)
            .cloned()
            .unwrap_or_default()
            .into_iter();
        Ok(Some((record.stamps.scheduled_ns, record.stamps.wake_ns)))
    }

    fn sent(&mut self, _cycle: u64, _wait: &Wait) {}

    fn next_arrival(&mut self, _cycle: u64, _wait: &Wait) -> Option<Taken> {
        self.pending.next().map(|a| Taken {
            cycle: a.cycle,
            received_ns: a.received_ns,
            valid: Some(a.valid),
        })
    }

    fn wait_end(&mut self, cycle: u64, _wait: &Wait, _taken: Option<u64>) -> u64 {
        self.timing
            .get(&cycle)
            .map_or(0, |record| record.verdict.wait_end_ns)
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct VerdictTotals {
    pub deadline_misses: u64,
    pub late_discarded: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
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
/// machine, and compares it with the logged verdict record. Where a record is missing the
/// machine takes up the logged history (miss streak, torque in force) at the next record, and
/// says so.
pub fn check_verdicts(log: &LogContents) -> VerdictCheck {
    let rules = TimingRules::from_config(&log.config);
    let mut machine = TimingMachine::new(rules, 0);
    let mut timeline = LoggedTimeline::new(log);
    let mut check = VerdictCheck {
        checked: 0,
        disagreements: 0,
        first_disagreement: None,
        resynchronised_at: Vec::new(),
        late_records_missing: 0,
        recomputed: VerdictTotals::default(),
        logged: VerdictTotals::default(),
    };
    let mut expected_index = 0u64;
    for (_, index) in &log.late_torques {
        check.late_records_missing += index.saturating_sub(expected_index);
        expected_index = expected_index.max(index + 1);
    }
    let sources: BTreeMap<u64, crate::timing::TorqueSource> = log
        .states
        .iter()
        .map(|s| (s.sample.cycle, s.actuation.source))
        .collect();
    let mut previous: Option<&CycleVerdict> = None;
    for record in &log.timing {
        let logged = CycleVerdict {
            source: sources
                .get(&record.cycle)
                .copied()
                .unwrap_or(record.verdict.source),
            ..record.verdict
        };
        let continuous = match previous {
            None => record.cycle == 0,
            Some(p) => p.cycle + 1 == record.cycle,
        };
        if !continuous {
            // A gap hides the history of the cycles in it: take up the record's own claim of
            // the streak before it, and the torque in force last seen.
            check.resynchronised_at.push(record.cycle);
            let streak = logged
                .miss_streak
                .saturating_sub(u64::from(logged.verdict.is_miss()));
            let in_force = previous.map_or(Switch::default(), |p| p.switches.last());
            machine.resume_at(record.cycle, record.stamps.scheduled_ns, streak, in_force);
        } else if record.cycle == 0 {
            machine.resume_at(0, record.stamps.scheduled_ns, 0, Switch::default());
        }
        let grid_ns = machine.next_scheduled_ns();
        let Ok(Some((scheduled, wake))) = timeline.start(record.cycle, grid_ns) else {
            continue;
        };
        let limit = machine.begin_cycle(scheduled, wake, record.stamps.state_published_ns);
        let wait = Wait {
            scheduled_ns: scheduled,
            wake_ns: wake,
            limit_ns: limit,
            deadline_mode: rules.mode == crate::config::LoopMode::Deadline,
            next_tick_ns: machine.following_tick_ns(),
        };
        while let Some(taken) = timeline.next_arrival(record.cycle, &wait) {
            let arrival = Arrival {
                cycle: taken.cycle,
                received_ns: taken.received_ns,
                // The torque values do not enter a verdict; switches are compared without them.
                tau: [0.0; 2],
                valid: taken.valid.unwrap_or(true),
            };
            if let ArrivalOutcome::Future = machine.arrival(&arrival) {
                break;
            }
        }
        let recomputed = machine.end_cycle(timeline.wait_end(record.cycle, &wait, None));
        check.checked += 1;
        for (totals, verdict) in [
            (&mut check.logged, &logged),
            (&mut check.recomputed, &recomputed),
        ] {
            totals.deadline_misses += u64::from(verdict.verdict.is_miss());
            totals.late_discarded += u64::from(verdict.late_discarded);
            totals.late_applied += u64::from(verdict.late_applied);
            totals.skipped_ticks += verdict.skipped_ticks;
        }
        let off_grid = (rules.paced && scheduled != grid_ns).then(|| {
            (
                "scheduled_ns",
                scheduled.to_string(),
                format!("{grid_ns} (the grid)"),
            )
        });
        if let Some((field, logged_value, recomputed_value)) =
            off_grid.or_else(|| compare(&logged, &recomputed))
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
        previous = Some(&record.verdict);
    }
    check
}
