//! The plant process: the clock of the loop, a thin driver of the timing machine. Each cycle it
//! sleeps until the machine's tick, publishes state_k, waits until the machine's limit (deadline
//! or watchdog), stamps and hands every torque it takes to the machine, integrates
//! [`PlantSide`] with the switches the machine decides, and reports the cycle, its verdict and
//! every late torque to the logger. The rules themselves are [`crate::timing::machine`]'s.

use std::time::Duration;

use crate::config::Config;
use crate::ipc::messages::TooManySwitchesError;
use crate::ipc::{self, IpcSetupError, Qos, RunNames, Services};
use crate::log::summaries::ProcessInfo;
use crate::log::summaries::{PlantEnd, PlantSummary};
use crate::platform::rt::{self, RtSetupError};
use crate::platform::signals::termination_requested;
use crate::timing::cycle::{PlantFault, PlantSide};
use crate::timing::machine::{
    Arrival, ArrivalOutcome, TimingCounters, TimingMachine, TimingRules, Verdict,
};
use crate::wire::CycleStamps;
use crate::wire::{CommandMsg, CycleMsg, LateTorqueMsg, ProgressMsg, StateMsg, kind};
use iceoryx2::service::port_factory::PortFactory as _;

/// Why the plant ended the run.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("real-time setup: {0}")]
    Rt(#[from] RtSetupError),
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    #[error("initial state: {0}")]
    Initial(#[from] crate::model::arm::UnreachableError),
    #[error("the controller{logger} did not connect within {timeout_ms} ms", logger = if *.with_logger { " or the logger" } else { "" })]
    ConnectTimeout { timeout_ms: u64, with_logger: bool },
    #[error(
        "the controller did not connect within {timeout_ms} ms: no handshake on `{service}` (a controller publishes one anpid::HelloMsg.v1 before anything else; see docs/controller-contract.md)"
    )]
    NoHandshake { service: String, timeout_ms: u64 },
    /// A termination signal arrived before the run started: not a failure.
    #[error("interrupted while waiting for the {waiting_for} to connect")]
    Interrupted { waiting_for: &'static str },
    #[error("controller refused at connect: {0}")]
    Contract(#[from] crate::ipc::contract::ContractMismatch),
    #[error(
        "lockstep watchdog: no torque for cycle {cycle} within {watchdog_ms} ms (the controller is gone or stalled)"
    )]
    Watchdog { cycle: u64, watchdog_ms: u64 },
    #[error(
        "controller lost: {misses} consecutive deadline misses up to cycle {cycle} (limit {limit})"
    )]
    ControllerLost {
        cycle: u64,
        misses: u64,
        limit: crate::config::MissLimit,
    },
    #[error("the controller aborted at cycle {cycle}")]
    ControllerAborted { cycle: u64 },
    #[error("the controller sent torque for cycle {got} while the plant is at cycle {expected}")]
    CycleMismatch { expected: u64, got: u64 },
    #[error("lockstep: the controller's torque for cycle {cycle} is not finite or flagged")]
    InvalidTorque { cycle: u64 },
    #[error("the plant diverged")]
    Diverged(#[from] PlantFault),
    #[error("internal: a cycle record cannot carry the verdict")]
    Record(#[from] TooManySwitchesError),
    #[error("iceoryx2 {operation} failed at cycle {cycle}: {reason}")]
    Transfer {
        operation: &'static str,
        cycle: u64,
        reason: String,
    },
}

impl PlantError {
    pub fn end_kind(&self) -> PlantEnd {
        match self {
            Self::Rt(_) => PlantEnd::RtRequiredFailed,
            Self::Ipc(_)
            | Self::Initial(_)
            | Self::ConnectTimeout { .. }
            | Self::NoHandshake { .. }
            | Self::Contract(_) => PlantEnd::SetupFailed,
            // Not an end of its own: `run` counts it as a stop on request.
            Self::Interrupted { .. } => PlantEnd::SetupFailed,
            Self::ControllerLost { .. } => PlantEnd::ControllerLost,
            Self::ControllerAborted { .. } => PlantEnd::ControllerAborted,
            Self::Watchdog { .. } => PlantEnd::Watchdog,
            Self::InvalidTorque { .. } | Self::Diverged(_) => PlantEnd::Diverged,
            Self::CycleMismatch { .. } | Self::Transfer { .. } | Self::Record(_) => {
                PlantEnd::ProtocolError
            }
        }
    }
}

/// The plant's run: the summary always, and the error that ended the run, if any.
pub struct PlantRun {
    pub summary: PlantSummary,
    pub error: Option<PlantError>,
}

fn transfer(
    operation: &'static str,
    cycle: u64,
) -> impl FnOnce(&dyn std::fmt::Debug) -> PlantError {
    move |e| PlantError::Transfer {
        operation,
        cycle,
        reason: format!("{e:?}"),
    }
}

/// What the loop keeps beside the machine's counters; plain integers so that the RT path stays
/// allocation-free.
#[derive(Debug, Default, Clone, Copy)]
struct Counters {
    timing: TimingCounters,
    completed: u64,
    first_wake: u64,
    last_wake: u64,
}

/// A fault the plant injects on purpose, for tests of what a run reports (see
/// [`crate::process::test_fault`]): `nan_state_at=K` makes the arm's state non-finite before
/// cycle K's integration, as a diverging plant would.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct TestFault {
    nan_state_at: Option<u64>,
}

impl TestFault {
    fn from_env() -> Self {
        Self {
            nan_state_at: crate::process::test_fault("nan_state_at"),
        }
    }
}

/// Runs the plant side of the loop. `expect_logger` makes the start wait for the logger too.
pub fn run(config: &Config, names: &RunNames, expect_logger: bool) -> PlantRun {
    let rt_report = match rt::apply_rt_settings(&config.rt.plant) {
        Ok(report) => report,
        Err(error) => return failed_before_start(config, None, error.into()),
    };
    let info = ProcessInfo::new(&rt_report);
    let mut counters = Counters::default();
    let mut plant = match PlantSide::new(config) {
        Ok(plant) => plant,
        Err(error) => return failed_before_start(config, Some(info), error.into()),
    };
    // A few samples on copies, so that the first real cycle does not pay for the first calls
    // into libm (lazy symbol binding) and cold caches; the copies are dropped.
    let mut copy = plant.clone();
    for _ in 0..8 {
        let _ = std::hint::black_box(copy.actuate_whole([0.0; 2]));
    }
    // A signal before the first cycle asked the plant to stop: it did, and did not fail.
    let result =
        run_loop(config, names, expect_logger, &mut plant, &mut counters).or_else(|error| {
            match error {
                PlantError::Interrupted { .. } => Ok(()),
                PlantError::Ipc(ipc) if ipc.is_interruption() => Ok(()),
                error => Err(error),
            }
        });
    let state = plant.state();
    let elapsed_s = (counters.last_wake.saturating_sub(counters.first_wake)) as f64 / 1e9;
    let timing = counters.timing;
    let interrupted =
        termination_requested() && result.is_ok() && counters.completed < config.cycles();
    let summary = PlantSummary {
        process: info,
        cycles_planned: config.cycles(),
        cycles_completed: counters.completed,
        deadline_misses: timing.deadline_misses,
        late_torques: timing.late_discarded,
        longest_miss_streak: timing.longest_miss_streak,
        skipped_ticks: timing.skipped_ticks,
        // Interrupted: a signal cut the plan short. A signal that arrives after the last cycle
        // or after an error (the launcher stops everyone once one process has failed) did not.
        interrupted,
        signal: crate::platform::signals::termination_signal().filter(|_| interrupted),
        achieved_rate_hz: if counters.completed > 1 && elapsed_s > 0.0 {
            (counters.completed - 1) as f64 / elapsed_s
        } else {
            0.0
        },
        target_rate_hz: config.loop_.paced.then(|| 1.0 / config.run.ts_s),
        final_q: state.q.into(),
        final_dq: state.dq.into(),
        error: result
            .as_ref()
            .err()
            .map(|e| crate::process::error_chain(e)),
        end: result.as_ref().err().map(PlantError::end_kind),
    };
    PlantRun {
        summary,
        error: result.err(),
    }
}

fn failed_before_start(config: &Config, info: Option<ProcessInfo>, error: PlantError) -> PlantRun {
    let info = info.unwrap_or_else(ProcessInfo::without_rt);
    PlantRun {
        summary: PlantSummary {
            process: info,
            cycles_planned: config.cycles(),
            cycles_completed: 0,
            deadline_misses: 0,
            late_torques: 0,
            longest_miss_streak: 0,
            skipped_ticks: 0,
            interrupted: termination_requested(),
            signal: crate::platform::signals::termination_signal(),
            achieved_rate_hz: 0.0,
            target_rate_hz: None,
            final_q: [f64::NAN; 2],
            final_dq: [f64::NAN; 2],
            error: Some(crate::process::error_chain(&error)),
            end: Some(error.end_kind()),
        },
        error: Some(error),
    }
}

fn run_loop(
    config: &Config,
    names: &RunNames,
    expect_logger: bool,
    plant: &mut PlantSide,
    counters: &mut Counters,
) -> Result<(), PlantError> {
    let node = ipc::create_node(names, "plant")?;
    let services = Services::create(&node, names, Qos::for_config(config))?;
    let state_publisher = ipc::publisher(&services.state)?;
    let cycle_publisher = ipc::publisher(&services.cycle)?;
    let late_publisher = ipc::publisher(&services.late)?;
    let progress_publisher = ipc::publisher(&services.progress)?;
    let command_subscriber = ipc::subscriber(&services.command, crate::wire::PEER_BUFFER)?;
    let state_notifier = ipc::notifier(&services.state_event)?;
    let command_listener = ipc::listener(&services.command_event)?;
    let hello_subscriber = ipc::subscriber(&services.hello, 2)?;

    match wait_for_peers(config, names, &services, &hello_subscriber, expect_logger) {
        // Asked to stop before the start: the loop below stops before its first cycle, and the
        // end marker tells whoever did connect that the run ended after 0 cycles.
        Err(PlantError::Interrupted { .. }) => {}
        other => other?,
    }
    // Connect now, not on the first transfer of the loop: mapping a peer's segment costs ~1 ms.
    {
        use iceoryx2::port::update_connections::UpdateConnections;
        let connect = |e: &dyn std::fmt::Debug| transfer("connect", 0)(e);
        state_publisher
            .update_connections()
            .map_err(|e| connect(&e))?;
        cycle_publisher
            .update_connections()
            .map_err(|e| connect(&e))?;
        late_publisher
            .update_connections()
            .map_err(|e| connect(&e))?;
        progress_publisher
            .update_connections()
            .map_err(|e| connect(&e))?;
        command_subscriber
            .update_connections()
            .map_err(|e| connect(&e))?;
    }
    let period = config.period_ns();
    let spin = config.loop_.spin_us * 1000;
    let strategy = config.loop_.plant_wait;
    let cycles = config.cycles();
    // About 20 progress reports per second of run time (every 4096 cycles when free-running).
    let progress_every = if config.loop_.paced {
        ((0.05 / config.run.ts_s) as u64).max(1)
    } else {
        4096
    };
    // Leave the peers a few periods to settle before the first tick.
    let t0 = rt::now_ns() + (10 * period).max(2_000_000);
    let mut machine = TimingMachine::new(TimingRules::from_config(config), t0);
    let mut late_index = 0u64;
    let fault = TestFault::from_env();
    let end = |kind_code: u32,
               cycle: u64,
               final_state: crate::model::arm::ArmState,
               reason: Option<PlantEnd>|
     -> Result<(), PlantError> {
        let end_state = StateMsg {
            cycle,
            kind: kind_code,
            ..StateMsg::default()
        };
        // The end marker carries the final state, which no per-cycle record holds, and why
        // the run ended (the `verdict` field holds a [`PlantEnd::code`]).
        let end_cycle = CycleMsg {
            cycle,
            kind: kind_code,
            verdict: PlantEnd::code(reason),
            q: final_state.q.into(),
            dq: final_state.dq.into(),
            ..CycleMsg::default()
        };
        state_publisher
            .send_copy(end_state)
            .map_err(|e| transfer("send(end state)", cycle)(&e))?;
        // The notification is best effort: the controller also notices the end on its timeout.
        let _ = state_notifier.notify();
        cycle_publisher
            .send_copy(end_cycle)
            .map_err(|e| transfer("send(end cycle)", cycle)(&e))?;
        Ok(())
    };

    // RT path begins: from the first tick to the last cycle record.
    let outcome = (|| -> Result<(), PlantError> {
        for k in 0..cycles {
            if termination_requested() {
                break;
            }
            let (scheduled, wake) = if config.loop_.paced {
                let scheduled = machine.next_scheduled_ns();
                (scheduled, rt::wait_until_ns(scheduled, spin))
            } else {
                let now = rt::now_ns();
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
            state.published_ns = rt::now_ns();
            state_publisher
                .send_copy(state)
                .map_err(|e| transfer("send(state)", k)(&e))?;
            let _ = state_notifier.notify();

            let limit = machine.begin_cycle(scheduled, wake, state.published_ns);
            let mut taken: Option<CommandMsg> = None;
            let wait_end = loop {
                let received =
                    ipc::receive_until(&command_subscriber, &command_listener, strategy, limit)
                        .map_err(|e| transfer("receive(command)", k)(&e))?;
                // The stamp is taken when the plant looked: whatever the wait did before.
                let received_ns = rt::now_ns();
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
                        late_publisher
                            .send_copy(LateTorqueMsg::new(&late, late_index))
                            .map_err(|e| transfer("send(late torque)", k)(&e))?;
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
            // The wait ended early for a termination request: stop before this cycle, which
            // has no verdict (neither on time nor missed).
            if taken.is_none() && wait_end < limit && termination_requested() {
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
            cycle_publisher
                .send_copy(record)
                .map_err(|e| transfer("send(cycle)", k)(&e))?;
            // The counters cover the cycles whose records were sent: a cycle that ended the run
            // before its record (diverged, watchdog, invalid torque) is not in the log either.
            counters.timing = machine.counters();
            counters.completed = k + 1;
            if counters.completed.is_multiple_of(progress_every) {
                // Best effort: the progress channel drops what nobody reads.
                let _ = progress_publisher.send_copy(ProgressMsg {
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
        Ok(()) => end(kind::END, counters.completed, final_state, None)?,
        Err(error) => {
            let _ = end(
                kind::ABORT,
                counters.completed,
                final_state,
                Some(error.end_kind()),
            );
        }
    }
    // Give the subscribers a moment to take the end markers before the node goes away.
    std::thread::sleep(Duration::from_millis(20));
    outcome
}

/// Takes the controller's handshake if it has arrived: Ok(true) once an acceptable one did.
pub fn take_hello(
    subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Ipc, crate::wire::HelloMsg, ()>,
    accepted: &mut bool,
) -> Result<(), PlantError> {
    while let Some(sample) = subscriber
        .receive()
        .map_err(|e| transfer("receive(hello)", 0)(&e))?
    {
        crate::ipc::contract::check_hello(&sample)?;
        *accepted = true;
    }
    Ok(())
}

fn wait_for_peers(
    config: &Config,
    names: &RunNames,
    services: &Services,
    hello: &iceoryx2::port::subscriber::Subscriber<ipc::Ipc, crate::wire::HelloMsg, ()>,
    expect_logger: bool,
) -> Result<(), PlantError> {
    let needed_state_subscribers = if expect_logger { 2 } else { 1 };
    let needed_cycle_subscribers = usize::from(expect_logger);
    let timeout = Duration::from_millis(config.loop_.connect_timeout_ms);
    let started = std::time::Instant::now();
    let mut greeted = false;
    loop {
        // First, so that a refused controller is reported as such even when the launcher is
        // already stopping the run because that controller exited.
        take_hello(hello, &mut greeted)?;
        if termination_requested() {
            return Err(PlantError::Interrupted {
                waiting_for: if greeted { "logger" } else { "controller" },
            });
        }
        if !greeted {
            if started.elapsed() >= timeout {
                return Err(PlantError::NoHandshake {
                    service: names.hello(),
                    timeout_ms: config.loop_.connect_timeout_ms,
                });
            }
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let ready = services.state.dynamic_config().number_of_subscribers()
            >= needed_state_subscribers
            && services.command.dynamic_config().number_of_publishers() >= 1
            && services.cycle.dynamic_config().number_of_subscribers() >= needed_cycle_subscribers
            && services.late.dynamic_config().number_of_subscribers() >= needed_cycle_subscribers
            && services.command.dynamic_config().number_of_subscribers() > needed_cycle_subscribers;
        if ready {
            return Ok(());
        }
        if started.elapsed() >= timeout {
            return Err(PlantError::ConnectTimeout {
                timeout_ms: config.loop_.connect_timeout_ms,
                with_logger: expect_logger,
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}
