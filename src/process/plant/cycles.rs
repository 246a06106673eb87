//! The plant's loop, over any transport and any clock: each cycle it waits for the timing
//! machine's tick, publishes state_k, takes torques until the machine's limit, hands each to
//! the machine, integrates [`PlantSide`] with the switches the machine decides and sends the
//! cycle's record; at the end, the end or abort marker. The rules are
//! [`crate::timing::machine`]'s; the transport is a [`PlantPorts`] (iceoryx2 in a real run,
//! [`super::shm::ShmPlantPorts`]), the time a [`Clock`] and the stop request a [`StopToken`],
//! so that a test runs this very loop on a scripted clock.

use crate::config::{Config, LatePolicy, LoopMode};
use crate::ipc::TransferFailure;
use crate::log::summaries::PlantEnd;
use crate::timing::clock::{Clock, StopToken};
use crate::timing::cycle::PlantSide;
use crate::timing::first_arrival::AwaitedTorques;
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
    let rules = TimingRules::from_config(config);
    let apply_late = rules.mode == LoopMode::Deadline && rules.late == LatePolicy::Apply;
    let mut machine = TimingMachine::new(rules, t0);
    let mut late_index = 0u64;
    // A torque taken at or after the next tick (`late = "apply"`), for the next cycle's wait.
    let mut carried: Option<(CommandMsg, u64)> = None;
    // Which late torque carries its cycle's round trip.
    let mut awaited = AwaitedTorques::new();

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
            // With late = "apply" the wait goes on after torque k or the deadline, to the next
            // tick: every arrival in the sample is stamped before the sample is integrated.
            let next_tick = apply_late.then(|| machine.following_tick_ns());
            let mut taken: Option<CommandMsg> = None;
            // When the wait for torque k ended: torque k taken, or the limit reached.
            let mut wait_end = None;
            loop {
                let (command, received_ns) = match carried.take() {
                    Some(carried) => carried,
                    None => {
                        let until = match (wait_end, next_tick) {
                            (Some(_), Some(next_tick)) => next_tick,
                            _ => limit,
                        };
                        let received = ports
                            .receive_command(until, clock, stop)
                            .map_err(transfer("receive(command)", k))?;
                        // The stamp is taken when the plant looked: whatever the wait did
                        // before.
                        let received_ns = clock.now_ns();
                        match received {
                            Some(command) => (command, received_ns),
                            None if wait_end.is_none() && next_tick.is_some() => {
                                wait_end = Some(received_ns);
                                if stop.stop_requested() {
                                    break;
                                }
                                continue;
                            }
                            None => {
                                wait_end.get_or_insert(received_ns);
                                break;
                            }
                        }
                    }
                };
                if command.kind != kind::SAMPLE {
                    return Err(PlantError::ControllerAborted {
                        cycle: command.cycle,
                    });
                }
                // At or after the next tick, a torque belongs to the next cycle's wait, but
                // torque k up to its deadline (the rule of simulated time).
                if let Some(next_tick) = next_tick
                    && received_ns >= next_tick
                    && !(command.cycle == k && wait_end.is_none() && received_ns <= limit)
                {
                    carried = Some((command, received_ns));
                    wait_end.get_or_insert(received_ns);
                    break;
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
                        wait_end.get_or_insert(received_ns);
                        if next_tick.is_none() {
                            break;
                        }
                    }
                    ArrivalOutcome::Late(mut late) => {
                        late.first_arrival = awaited.take(late.cycle, command.published_ns);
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
            }
            let wait_end = wait_end.unwrap_or(limit);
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
            awaited.end_cycle(k, state.published_ns, verdict.torque_received_ns.is_some());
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
            if verdict.controller_lost && apply_late {
                return Err(PlantError::ControllerSilent {
                    cycle: k,
                    silent: machine.silent_streak(),
                    limit: config.loop_.miss_limit(config.run.ts_s),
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
    use crate::timing::machine::CycleVerdict;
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
        // Cycle 3's wait took no torque: this record carries its round trip.
        let own = ports.records[LATE_CYCLE as usize].stamps;
        assert_eq!(late.first_arrival, 1);
        assert_eq!(late.state_published_ns, own.state_published_ns);
        assert_eq!(
            late.torque_published_ns,
            own.state_published_ns + LATE_REPLY_NS
        );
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

    /// A link on the scripted clock with the run's own controller at its far end: state k is
    /// answered with the controller's real torque, which arrives `delay(k)` after the state
    /// went out (None: lost on the way).
    struct LinkPorts {
        clock: ScriptedClock,
        controller: crate::timing::cycle::ControllerSide,
        delay: fn(u64) -> Option<u64>,
        /// Commands in flight, by (arrival, cycle): simulated time's order.
        in_flight: Vec<(u64, CommandMsg)>,
        records: Vec<CycleMsg>,
        late: Vec<LateTorqueMsg>,
    }

    impl LinkPorts {
        fn new(config: &Config, clock: ScriptedClock, delay: fn(u64) -> Option<u64>) -> Self {
            Self {
                clock,
                controller: crate::timing::cycle::ControllerSide::new(config),
                delay,
                in_flight: Vec::new(),
                records: Vec::new(),
                late: Vec::new(),
            }
        }
    }

    impl PlantPorts for LinkPorts {
        fn send_state(&mut self, state: StateMsg) -> Result<(), TransferFailure> {
            if state.kind != kind::SAMPLE {
                return Ok(());
            }
            use crate::timing::cycle::CycleController;
            let (output, _) = self.controller.step_cycle(&state.sample()).unwrap();
            if let Some(delay) = (self.delay)(state.cycle) {
                let command = CommandMsg::from_output(state.cycle, &output);
                self.in_flight.push((state.published_ns + delay, command));
                self.in_flight
                    .sort_by_key(|(at, command)| (*at, command.cycle));
            }
            Ok(())
        }

        fn receive_command(
            &mut self,
            limit_ns: u64,
            _clock: &impl Clock,
            _stop: &impl StopToken,
        ) -> Result<Option<CommandMsg>, TransferFailure> {
            match self.in_flight.first() {
                Some(&(at, command)) if at <= limit_ns => {
                    self.in_flight.remove(0);
                    self.clock.set(at.max(self.clock.now_ns()));
                    Ok(Some(command))
                }
                _ => {
                    self.clock.set(limit_ns);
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

        fn send_progress(&mut self, _progress: ProgressMsg) {}
    }

    /// Offsets that put torques in their own sample before and after the deadline, in the
    /// next one beside a newer one (three switches in a sample), two samples on behind a newer
    /// one (discarded), and lose five in a row.
    fn jittery_link(k: u64) -> Option<u64> {
        match k {
            20..=24 => None,
            _ => {
                Some([1_900_000, 1_200_000, 300_000, 700_000, 2_600_000, 1_500_000][k as usize % 6])
            }
        }
    }

    /// The same offsets as a latency model of simulated time.
    struct SameLink(fn(u64) -> Option<u64>);

    impl crate::sim::LatencyModel for SameLink {
        fn arrival_offset_ns(&mut self, cycle: u64) -> Option<u64> {
            (self.0)(cycle)
        }
    }

    fn apply_config(extra: &[&str]) -> Config {
        let mut overrides = vec![
            "run.duration_s=0.2".to_string(),
            "loop.mode=deadline".to_string(),
            "loop.late=apply".to_string(),
        ];
        overrides.extend(extra.iter().map(|s| s.to_string()));
        Config::load(None, &overrides).unwrap()
    }

    fn run_over_link(
        config: &Config,
        delay: fn(u64) -> Option<u64>,
    ) -> (Result<(), PlantError>, LinkPorts, PlantSide) {
        let clock = ScriptedClock::at(START_NS);
        let mut ports = LinkPorts::new(config, clock.clone(), delay);
        let mut plant = PlantSide::new(config).unwrap();
        let mut counters = PlantCounters::default();
        let outcome = run_cycles(
            config,
            &mut plant,
            &mut ports,
            &clock,
            &StopAfter::never(),
            TestFault::default(),
            &mut counters,
        );
        (outcome, ports, plant)
    }

    #[test]
    fn with_late_apply_the_plant_loop_decides_every_sample_as_simulated_time_does() {
        let config = apply_config(&[]);
        let (outcome, ports, plant) = run_over_link(&config, jittery_link);
        assert!(outcome.is_ok(), "{outcome:?}");

        let mut simulated = Vec::new();
        let mut observer =
            |record: &crate::sim::CycleRecord<'_>| -> Result<(), crate::sim::ObserverError> {
                simulated.push(*record.verdict);
                Ok(())
            };
        let sim = crate::sim::run_controller(
            &config,
            crate::timing::cycle::ControllerSide::new(&config),
            &mut crate::sim::SimulatedTimeline::new(SameLink(jittery_link)),
            &mut observer,
        )
        .unwrap();

        let cycles = config.cycles() as usize;
        assert_eq!(ports.records.len(), cycles + 1, "every cycle and the end");
        assert_eq!(simulated.len(), cycles);
        let t0 = START_NS + 10 * config.period_ns();
        for (record, sim) in ports.records.iter().zip(&simulated) {
            // The grid of simulated time starts at 0, the plant's at its first tick.
            let mut real = record.verdict();
            let shift = |ns: u64| ns - t0;
            real.scheduled_ns = shift(real.scheduled_ns);
            real.wake_ns = shift(real.wake_ns);
            real.deadline_ns = real.deadline_ns.map(shift);
            real.wait_end_ns = shift(real.wait_end_ns);
            real.torque_received_ns = real.torque_received_ns.map(shift);
            assert_eq!(real, *sim, "cycle {}", record.cycle);
        }
        // The same trajectory, bit for bit.
        assert_eq!(plant.state().q, sim.final_state.q);
        assert_eq!(plant.state().dq, sim.final_state.dq);
        // The link did what it was meant to: late torques acted, older ones behind newer
        // ones did not, and some samples took more arrivals than one.
        let counted = |f: fn(&CycleMsg) -> u32| ports.records.iter().map(f).sum::<u32>();
        let applied = counted(|r| r.late_applied);
        let discarded = counted(|r| r.late_discarded);
        let crowded = ports.records.iter().filter(|r| r.switch_count >= 3).count();
        eprintln!("applied {applied}, discarded {discarded}, samples with 3+ switches {crowded}");
        assert!(applied > 50 && discarded > 10 && crowded > 10);
        assert!(ports.late.iter().any(|late| late.applied == 1));
        assert_eq!(
            sim.timing.late_applied,
            u64::from(counted(|r| r.late_applied))
        );
        // Five lost torques in a row are not five silent cycles: late ones still came.
        assert_eq!(sim.end, crate::sim::SimEnd::Completed);
        // Every torque that reached the plant gives its cycle one round trip: from the cycle's
        // own record, or from the first late record of a cycle whose wait took none.
        let mut histograms = crate::platform::latency::LatencyHistograms::new();
        let mut arrived = std::collections::BTreeSet::new();
        for record in &ports.records {
            histograms.record_cycle(record.cycle, &record.stamps);
            if record.stamps.torque_received_ns != 0 {
                arrived.insert(record.cycle);
            }
        }
        for late in &ports.late {
            histograms.record_late_arrival(&late.late_torque());
            arrived.insert(late.cycle);
        }
        let carried = ports.late.iter().filter(|l| l.first_arrival == 1).count();
        assert!(carried > 10, "{carried} round trips from late records");
        let round_trip = crate::platform::latency::Stage::RoundTrip;
        assert_eq!(histograms.histogram(round_trip).len(), arrived.len() as u64);
        assert_eq!(
            histograms.missing(round_trip),
            ports.records.len() as u64 - arrived.len() as u64
        );
        // Each wait sent as many late records as its verdict counts.
        for record in &ports.records {
            let sent = ports
                .late
                .iter()
                .filter(|l| l.received_in_cycle == record.cycle)
                .count();
            assert_eq!(
                sent as u32,
                record.verdict().late_records(),
                "cycle {}",
                record.cycle
            );
        }
    }

    /// Every torque 1.3 ms late at 1 kHz, and none after cycle 9.
    fn late_then_gone(k: u64) -> Option<u64> {
        (k < 10).then_some(1_300_000)
    }

    #[test]
    fn with_late_apply_the_controller_is_lost_when_silent_not_when_late() {
        let config = apply_config(&["loop.max_consecutive_misses=5"]);
        let (outcome, ports, _) = run_over_link(&config, late_then_gone);
        // Every cycle missed its deadline, yet only the silence from cycle 11 on (torque 9
        // came in cycle 10's wait) loses the controller, at its fifth cycle.
        match outcome {
            Err(PlantError::ControllerSilent { cycle, silent, .. }) => {
                assert_eq!((cycle, silent), (15, 5));
            }
            other => panic!("{other:?}"),
        }
        let verdicts: Vec<CycleVerdict> = ports.records.iter().map(CycleMsg::verdict).collect();
        assert!(verdicts[..16].iter().all(|v| v.verdict.is_miss()));
        assert_eq!(verdicts[15].miss_streak, 16);
        assert!(verdicts[15].controller_lost && !verdicts[14].controller_lost);
        assert!(verdicts[1..=10].iter().all(CycleVerdict::took_a_command));
        // Discarding the same late torques loses it at the fifth miss.
        let discard = apply_config(&["loop.max_consecutive_misses=5", "loop.late=discard"]);
        match run_over_link(&discard, late_then_gone).0 {
            Err(PlantError::ControllerLost { cycle, misses, .. }) => {
                assert_eq!((cycle, misses), (4, 5));
            }
            other => panic!("{other:?}"),
        }
    }
}
