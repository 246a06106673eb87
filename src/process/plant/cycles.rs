//! The plant's loop, over any transport and any clock: each cycle it waits for the timing
//! machine's tick, publishes state_k, takes torques until the machine's limit, hands each to
//! the machine, integrates [`PlantSide`] with the switches the machine decides and sends the
//! cycle's record; at the end, the end or abort marker. The rules are
//! [`crate::timing::machine`]'s; the transport is a [`PlantPorts`] (iceoryx2 in a real run,
//! [`super::shm::ShmPlantPorts`]), the time a [`Clock`] and the stop request a [`StopToken`],
//! so that a test runs this very loop on a scripted clock.

use crate::config::Config;
use crate::ipc::TransferFailure;
use crate::log::summaries::PlantEnd;
use crate::timing::clock::{Clock, StopToken};
use crate::timing::cycle::PlantSide;
use crate::timing::machine::{
    Arrival, ArrivalOutcome, TimingCounters, TimingMachine, TimingRules, Verdict,
};
use crate::wire::{CommandMsg, CycleMsg, CycleStamps, LateTorqueMsg, ProgressMsg, StateMsg, kind};

use super::PlantError;

/// What the plant loop sends and receives. Every call is on the real-time path: no allocation.
pub trait PlantPorts {
    /// Publishes state_k (or an end marker) and wakes the controller (best effort: the
    /// controller also looks on its own timeout).
    fn send_state(&mut self, state: StateMsg) -> Result<(), TransferFailure>;

    /// The next command that arrived, waiting for one until `limit_ns` on `clock`; None at the
    /// limit, or earlier once `stop` says so.
    fn receive_command(
        &mut self,
        limit_ns: u64,
        clock: &impl Clock,
        stop: &impl StopToken,
    ) -> Result<Option<CommandMsg>, TransferFailure>;

    /// Reports a torque that came after its deadline to the logger.
    fn send_late(&mut self, late: LateTorqueMsg) -> Result<(), TransferFailure>;

    /// Sends a cycle's record (or the end marker's) to the logger.
    fn send_cycle(&mut self, record: CycleMsg) -> Result<(), TransferFailure>;

    /// Reports progress; best effort (nobody may be reading).
    fn send_progress(&mut self, progress: ProgressMsg);
}

/// What the loop counts beside the machine; plain integers, so that the loop stays
/// allocation-free.
#[derive(Debug, Default, Clone, Copy)]
pub struct PlantCounters {
    pub timing: TimingCounters,
    pub completed: u64,
    pub first_wake: u64,
    pub last_wake: u64,
}

/// A fault the plant injects on purpose, for tests of what a run reports (see
/// [`crate::process::test_fault`]): `nan_state_at=K` makes the arm's state non-finite before
/// cycle K's integration, as a diverging plant would.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct TestFault {
    pub nan_state_at: Option<u64>,
}

impl TestFault {
    pub fn from_env() -> Self {
        Self {
            nan_state_at: crate::process::test_fault("nan_state_at"),
        }
    }
}

fn transfer(operation: &'static str, cycle: u64) -> impl FnOnce(TransferFailure) -> PlantError {
    move |source| PlantError::Transfer {
        operation,
        cycle,
        source,
    }
}

/// Runs `config`'s cycles of `plant` over `ports`, then sends the end marker (or, after an
/// error, the abort marker, best effort). `counters` holds what was done when it returns,
/// whatever the outcome.
pub fn run_cycles(
    config: &Config,
    plant: &mut PlantSide,
    ports: &mut impl PlantPorts,
    clock: &impl Clock,
    stop: &impl StopToken,
    fault: TestFault,
    counters: &mut PlantCounters,
) -> Result<(), PlantError> {
    let period = config.period_ns();
    let spin = config.loop_.spin_us * 1000;
    let cycles = config.cycles();
    // About 20 progress reports per second of run time (every 4096 cycles when free-running).
    let progress_every = if config.loop_.paced {
        ((0.05 / config.run.ts_s) as u64).max(1)
    } else {
        4096
    };
    // Leave the peers a few periods to settle before the first tick.
    let t0 = clock.now_ns() + (10 * period).max(2_000_000);
    let mut machine = TimingMachine::new(TimingRules::from_config(config), t0);
    let mut late_index = 0u64;

    // RT path begins: from the first tick to the last cycle record.
    let outcome = (|| -> Result<(), PlantError> {
        for k in 0..cycles {
            if stop.stop_requested() {
                break;
            }
            let (scheduled, wake) = if config.loop_.paced {
                let scheduled = machine.next_scheduled_ns();
                (scheduled, clock.wait_until_ns(scheduled, spin))
            } else {
                let now = clock.now_ns();
                (now, now)
            };
            if k == 0 {
                counters.first_wake = wake;
            }
            counters.last_wake = wake;
            let sample = plant.sample();
            let mut state = StateMsg::from_sample(&sample);
            state.scheduled_ns = scheduled;
            state.wake_ns = wake;
            state.published_ns = clock.now_ns();
            ports
                .send_state(state)
                .map_err(transfer("send(state)", k))?;

            let limit = machine.begin_cycle(scheduled, wake, state.published_ns);
            let mut taken: Option<CommandMsg> = None;
            let wait_end = loop {
                let received = ports
                    .receive_command(limit, clock, stop)
                    .map_err(transfer("receive(command)", k))?;
                // The stamp is taken when the plant looked: whatever the wait did before.
                let received_ns = clock.now_ns();
                let Some(command) = received else {
                    break received_ns;
                };
                if command.kind != kind::SAMPLE {
                    return Err(PlantError::ControllerAborted {
                        cycle: command.cycle,
                    });
                }
                let arrival = Arrival {
                    cycle: command.cycle,
                    received_ns,
                    tau: command.tau(),
                    valid: command.is_valid(),
                };
                match machine.arrival(&arrival) {
                    ArrivalOutcome::Current { .. } => {
                        taken = Some(command);
                        break received_ns;
                    }
                    ArrivalOutcome::Late(late) => {
                        ports
                            .send_late(LateTorqueMsg::new(&late, late_index))
                            .map_err(transfer("send(late torque)", k))?;
                        late_index += 1;
                    }
                    ArrivalOutcome::Future => {
                        return Err(PlantError::CycleMismatch {
                            expected: k,
                            got: command.cycle,
                        });
                    }
                }
            };
            // The wait ended early for a stop request: stop before this cycle, which has no
            // verdict (neither on time nor missed).
            if taken.is_none() && wait_end < limit && stop.stop_requested() {
                break;
            }
            let verdict = machine.end_cycle(wait_end);
            match verdict.verdict {
                Verdict::Watchdog => {
                    return Err(PlantError::Watchdog {
                        cycle: k,
                        watchdog_ms: config.loop_.watchdog_ms,
                    });
                }
                Verdict::Invalid => return Err(PlantError::InvalidTorque { cycle: k }),
                _ => {}
            }
            if fault.nan_state_at == Some(k) {
                plant.inject_non_finite_state();
            }
            let actuation = plant.actuate(&verdict)?;
            let stamps = CycleStamps {
                scheduled_ns: scheduled,
                wake_ns: wake,
                state_published_ns: state.published_ns,
                state_received_ns: taken.map_or(0, |c| c.state_received_ns),
                torque_published_ns: taken.map_or(0, |c| c.published_ns),
                torque_received_ns: verdict.torque_received_ns.unwrap_or(0),
            };
            let record = CycleMsg::new(&sample, &actuation, &verdict, stamps)?;
            ports
                .send_cycle(record)
                .map_err(transfer("send(cycle)", k))?;
            // The counters cover the cycles whose records were sent: a cycle that ended the run
            // before its record (diverged, watchdog, invalid torque) is not in the log either.
            counters.timing = machine.counters();
            counters.completed = k + 1;
            if counters.completed.is_multiple_of(progress_every) {
                ports.send_progress(ProgressMsg {
                    cycles_completed: counters.completed,
                    deadline_misses: counters.timing.deadline_misses,
                    late_torques: counters.timing.late_discarded,
                    skipped_ticks: counters.timing.skipped_ticks,
                });
            }
            if verdict.controller_lost {
                return Err(PlantError::ControllerLost {
                    cycle: k,
                    misses: verdict.miss_streak,
                    limit: config.loop_.miss_limit(config.run.ts_s),
                });
            }
        }
        Ok(())
    })();
    // RT path ends.

    let final_state = *plant.state();
    match &outcome {
        Ok(()) => send_end(ports, kind::END, counters.completed, final_state, None)?,
        Err(error) => {
            let _ = send_end(
                ports,
                kind::ABORT,
                counters.completed,
                final_state,
                Some(error.end_kind()),
            );
        }
    }
    outcome
}

/// The end (or abort) marker after `cycle` cycles: a state, which tells the controller, and a
/// cycle record, which carries the final state (no per-cycle record holds it) and why the run
/// ended (its `verdict` field holds a [`PlantEnd::code`]).
fn send_end(
    ports: &mut impl PlantPorts,
    kind_code: u32,
    cycle: u64,
    final_state: crate::model::arm::ArmState,
    reason: Option<PlantEnd>,
) -> Result<(), PlantError> {
    let end_state = StateMsg {
        cycle,
        kind: kind_code,
        ..StateMsg::default()
    };
    let end_cycle = CycleMsg {
        cycle,
        kind: kind_code,
        verdict: PlantEnd::code(reason),
        q: final_state.q.into(),
        dq: final_state.dq.into(),
        ..CycleMsg::default()
    };
    ports
        .send_state(end_state)
        .map_err(transfer("send(end state)", cycle))?;
    ports
        .send_cycle(end_cycle)
        .map_err(transfer("send(end cycle)", cycle))
}

#[cfg(test)]
mod tests {
    //! The real plant loop, driven in-process on a scripted clock: a scripted controller
    //! answers each state after a delay on that clock, once too late; the run is stopped by
    //! request. Every stamp and verdict is exact, because no real clock is ever read.

    use super::*;
    use crate::ipc::messages::verdict_code;
    use crate::timing::clock::{ScriptedClock, StopAfter};
    use std::collections::VecDeque;

    const START_NS: u64 = 1_000_000_000;
    const REPLY_NS: u64 = 100_000;
    const LATE_CYCLE: u64 = 3;
    const LATE_REPLY_NS: u64 = 800_000;
    const OVERSLEPT_CYCLE: u64 = 7;
    const OVERSLEEP_NS: u64 = 200_000;
    const STOP_CYCLE: u64 = 10;

    /// A controller on the other end of the ports, on the scripted clock: it answers state k
    /// with τ = (k, −k) after [`REPLY_NS`] ([`LATE_REPLY_NS`] for [`LATE_CYCLE`]); it asks the
    /// loop to stop when it sees the state of [`STOP_CYCLE`].
    struct ScriptedPorts {
        clock: ScriptedClock,
        stop: StopAfter,
        /// Commands in flight, by arrival time.
        in_flight: VecDeque<(u64, CommandMsg)>,
        states: Vec<StateMsg>,
        records: Vec<CycleMsg>,
        late: Vec<LateTorqueMsg>,
        progress: Vec<ProgressMsg>,
    }

    impl ScriptedPorts {
        fn new(clock: ScriptedClock, stop: StopAfter) -> Self {
            Self {
                clock,
                stop,
                in_flight: VecDeque::new(),
                states: Vec::new(),
                records: Vec::new(),
                late: Vec::new(),
                progress: Vec::new(),
            }
        }
    }

    impl PlantPorts for ScriptedPorts {
        fn send_state(&mut self, state: StateMsg) -> Result<(), TransferFailure> {
            self.states.push(state);
            if state.kind != kind::SAMPLE {
                return Ok(());
            }
            // The oversleep applies to the next tick's wait only.
            self.clock.oversleep(if state.cycle + 1 == OVERSLEPT_CYCLE {
                OVERSLEEP_NS
            } else {
                0
            });
            if state.cycle == STOP_CYCLE {
                self.stop.request();
                return Ok(());
            }
            let k = state.cycle;
            let delay = if k == LATE_CYCLE {
                LATE_REPLY_NS
            } else {
                REPLY_NS
            };
            let mut command = CommandMsg {
                cycle: k,
                kind: kind::SAMPLE,
                ..CommandMsg::default()
            };
            command.signals[0] = [k as f64, -(k as f64)];
            command.state_published_ns = state.published_ns;
            command.state_received_ns = state.published_ns + 1_000;
            command.published_ns = state.published_ns + delay;
            self.in_flight
                .push_back((state.published_ns + delay, command));
            self.in_flight.make_contiguous().sort_by_key(|(at, _)| *at);
            Ok(())
        }

        fn receive_command(
            &mut self,
            limit_ns: u64,
            clock: &impl Clock,
            stop: &impl StopToken,
        ) -> Result<Option<CommandMsg>, TransferFailure> {
            if stop.stop_requested() {
                return Ok(None);
            }
            match self.in_flight.front() {
                Some(&(at, command)) if at <= limit_ns => {
                    self.in_flight.pop_front();
                    self.clock.set(at);
                    Ok(Some(command))
                }
                _ => {
                    self.clock.set(limit_ns);
                    assert_eq!(clock.now_ns(), limit_ns, "one time line");
                    Ok(None)
                }
            }
        }

        fn send_late(&mut self, late: LateTorqueMsg) -> Result<(), TransferFailure> {
            self.late.push(late);
            Ok(())
        }

        fn send_cycle(&mut self, record: CycleMsg) -> Result<(), TransferFailure> {
            self.records.push(record);
            Ok(())
        }

        fn send_progress(&mut self, progress: ProgressMsg) {
            self.progress.push(progress);
        }
    }

    #[test]
    fn the_plant_loop_on_a_scripted_clock_through_a_miss_a_late_torque_and_a_stop() {
        let config = Config::load(
            None,
            &[
                "run.duration_s=0.05".to_string(),
                "loop.mode=deadline".to_string(),
                "loop.fallback=hold".to_string(),
            ],
        )
        .unwrap();
        let period = config.period_ns();
        let deadline = config.deadline_ns();
        assert_eq!((period, deadline), (1_000_000, 500_000));
        let clock = ScriptedClock::at(START_NS);
        let stop = StopAfter::never();
        let mut ports = ScriptedPorts::new(clock.clone(), stop.clone());
        let mut plant = PlantSide::new(&config).unwrap();
        let mut counters = PlantCounters::default();

        let outcome = run_cycles(
            &config,
            &mut plant,
            &mut ports,
            &clock,
            &stop,
            TestFault::default(),
            &mut counters,
        );

        // Stopped on request before cycle 10's verdict: not a failure, 10 cycles done.
        assert!(outcome.is_ok(), "{outcome:?}");
        assert_eq!(counters.completed, STOP_CYCLE);
        assert_eq!(
            ports.records.len() as u64,
            STOP_CYCLE + 1,
            "10 records + end"
        );
        let t0 = START_NS + 10 * period;
        for (k, record) in ports.records[..STOP_CYCLE as usize].iter().enumerate() {
            let k = k as u64;
            let scheduled = t0 + k * period;
            let wake = scheduled
                + if k == OVERSLEPT_CYCLE {
                    OVERSLEEP_NS
                } else {
                    0
                };
            assert_eq!(record.cycle, k);
            assert_eq!(record.stamps.scheduled_ns, scheduled, "cycle {k}");
            assert_eq!(record.stamps.wake_ns, wake, "cycle {k}");
            // The deadline counts from the wake: the state goes out then.
            assert_eq!(record.deadline_ns, wake + deadline, "cycle {k}");
            if k == LATE_CYCLE {
                // No torque by the deadline: a miss, the wait ended at the deadline, the last
                // torque held.
                assert_eq!(record.verdict, verdict_code(Verdict::Missed), "cycle {k}");
                assert_eq!(record.wait_end_ns, scheduled + deadline);
                assert_eq!(record.stamps.torque_received_ns, 0);
                assert_eq!(record.miss_streak, 1);
            } else {
                assert_eq!(record.verdict, verdict_code(Verdict::OnTime), "cycle {k}");
                assert_eq!(
                    record.stamps.torque_received_ns,
                    wake + REPLY_NS,
                    "cycle {k}"
                );
                assert_eq!(record.wait_end_ns, wake + REPLY_NS, "cycle {k}");
                // The torque in force from its arrival on: the last switch of the sample.
                let last = record.switches[record.switch_count as usize - 1];
                assert_eq!(last.tau, [k as f64, -(k as f64)], "cycle {k}");
                assert_eq!(last.offset_ns, wake + REPLY_NS - scheduled, "cycle {k}");
            }
        }
        // Cycle 3's torque came during cycle 4's wait: reported late, not applied.
        assert_eq!(ports.late.len(), 1);
        let late = ports.late[0];
        assert_eq!(
            (late.cycle, late.received_in_cycle, late.applied),
            (LATE_CYCLE, LATE_CYCLE + 1, 0)
        );
        // It waited in the channel: the plant took it when it looked, at cycle 4's wake.
        assert_eq!(late.received_ns, t0 + (LATE_CYCLE + 1) * period);
        assert_eq!(ports.records[LATE_CYCLE as usize + 1].late_discarded, 1);
        assert_eq!(counters.timing.deadline_misses, 1);
        assert_eq!(counters.timing.late_discarded, 1);
        assert_eq!(counters.timing.longest_miss_streak, 1);
        // The end marker: a state and a record of kind END after 10 cycles.
        let end = ports.records.last().unwrap();
        assert_eq!((end.kind, end.cycle), (kind::END, STOP_CYCLE));
        let end_state = ports.states.last().unwrap();
        assert_eq!((end_state.kind, end_state.cycle), (kind::END, STOP_CYCLE));
        // One wait per tick on the scripted clock, the stopped cycle's included; nothing else.
        assert_eq!(clock.waits(), STOP_CYCLE + 1);
        assert_eq!(counters.first_wake, t0);
        assert_eq!(counters.last_wake, t0 + STOP_CYCLE * period);
    }
}
