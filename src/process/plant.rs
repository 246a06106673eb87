//! The plant process: the clock of the loop. It ticks on the absolute grid t0 + k·T, publishes
//! state_k, waits for torque_k (lockstep: bounded by the watchdog; deadline: until t_k + D, then
//! the fallback), integrates [`PlantSide`] over the sample, and reports cycle k to the logger.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::config::{Config, LoopMode, Overrun};
use crate::cycle::{NonFiniteTorqueError, PlantSide};
use crate::ipc::messages::{CommandMsg, CycleMsg, ProgressMsg, StateMsg, kind};
use crate::ipc::{self, IpcSetupError, Qos, RunNames, Services};
use crate::latency::CycleStamps;
use crate::process::{ProcessInfo, termination_requested};
use crate::rt::{self, RtSetupError};
use iceoryx2::service::port_factory::PortFactory as _;

/// What the plant did, for the run report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlantSummary {
    pub process: ProcessInfo,
    pub cycles_planned: u64,
    pub cycles_completed: u64,
    pub deadline_misses: u64,
    pub late_torques: u64,
    pub longest_miss_streak: u64,
    /// Ticks of the grid dropped after wake-ups more than a period late (`loop.overrun = skip`).
    pub skipped_ticks: u64,
    pub interrupted: bool,
    /// Cycles per second of wall time between the first and the last tick.
    pub achieved_rate_hz: f64,
    pub target_rate_hz: Option<f64>,
    pub final_q: [f64; 2],
    pub final_dq: [f64; 2],
    /// Set when the run ended in an error; the summary is still written.
    pub error: Option<String>,
}

/// Why the plant ended the run.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    #[error("real-time setup: {0}")]
    Rt(#[from] RtSetupError),
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    #[error("initial state: {0}")]
    Initial(#[from] crate::arm::UnreachableError),
    #[error("the controller{logger} did not connect within {timeout_ms} ms", logger = if *.with_logger { " or the logger" } else { "" })]
    ConnectTimeout { timeout_ms: u64, with_logger: bool },
    #[error(
        "lockstep watchdog: no torque for cycle {cycle} within {watchdog_ms} ms (the controller is gone or stalled)"
    )]
    Watchdog { cycle: u64, watchdog_ms: u64 },
    #[error(
        "controller lost: {misses} consecutive deadline misses up to cycle {cycle} (limit loop.max_consecutive_misses)"
    )]
    ControllerLost { cycle: u64, misses: u64 },
    #[error("the controller aborted at cycle {cycle}")]
    ControllerAborted { cycle: u64 },
    #[error("the controller sent torque for cycle {got} while the plant is at cycle {expected}")]
    CycleMismatch { expected: u64, got: u64 },
    #[error("controller torque rejected: {0}")]
    NonFinite(#[from] NonFiniteTorqueError),
    #[error("iceoryx2 {operation} failed at cycle {cycle}: {reason}")]
    Transfer {
        operation: &'static str,
        cycle: u64,
        reason: String,
    },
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

/// Counters the loop keeps; plain integers so that the RT path stays allocation-free.
#[derive(Debug, Default, Clone, Copy)]
struct Counters {
    completed: u64,
    misses: u64,
    late: u64,
    streak: u64,
    longest_streak: u64,
    first_wake: u64,
    last_wake: u64,
    /// Grid ticks dropped after late wake-ups (overrun = skip).
    skipped_ticks: u64,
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
    // A few samples on a copy, so that the first real cycle does not pay for the first calls
    // into libm (lazy symbol binding) and cold caches; the copy is dropped.
    let mut copy = plant.clone();
    for _ in 0..8 {
        let _ = std::hint::black_box(copy.actuate(Some([0.0; 2])));
    }
    let result = run_loop(config, names, expect_logger, &mut plant, &mut counters);
    let state = plant.state();
    let elapsed_s = (counters.last_wake.saturating_sub(counters.first_wake)) as f64 / 1e9;
    let summary = PlantSummary {
        process: info,
        cycles_planned: config.cycles(),
        cycles_completed: counters.completed,
        deadline_misses: counters.misses,
        late_torques: counters.late,
        longest_miss_streak: counters.longest_streak,
        skipped_ticks: counters.skipped_ticks,
        interrupted: termination_requested(),
        achieved_rate_hz: if counters.completed > 1 && elapsed_s > 0.0 {
            (counters.completed - 1) as f64 / elapsed_s
        } else {
            0.0
        },
        target_rate_hz: config.loop_.paced.then(|| 1.0 / config.run.ts_s),
        final_q: state.q.into(),
        final_dq: state.dq.into(),
        error: result.as_ref().err().map(|e| e.to_string()),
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
            interrupted: false,
            achieved_rate_hz: 0.0,
            target_rate_hz: None,
            final_q: [f64::NAN; 2],
            final_dq: [f64::NAN; 2],
            error: Some(error.to_string()),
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
    let progress_publisher = ipc::publisher(&services.progress)?;
    let command_subscriber = ipc::subscriber(&services.command, ipc::PEER_BUFFER)?;
    let state_notifier = ipc::notifier(&services.state_event)?;
    let command_listener = ipc::listener(&services.command_event)?;

    wait_for_peers(config, &services, expect_logger)?;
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
        progress_publisher
            .update_connections()
            .map_err(|e| connect(&e))?;
        command_subscriber
            .update_connections()
            .map_err(|e| connect(&e))?;
    }
    let period = config.period_ns();
    let spin = config.loop_.spin_us * 1000;
    let watchdog = config.loop_.watchdog_ms * 1_000_000;
    let deadline_mode = config.loop_.mode == LoopMode::Deadline && config.loop_.paced;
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
    let end =
        |kind_code: u32, cycle: u64, final_state: crate::arm::ArmState| -> Result<(), PlantError> {
            let end_state = StateMsg {
                cycle,
                kind: kind_code,
                ..StateMsg::default()
            };
            // The end marker carries the final state, which no per-cycle record holds.
            let end_cycle = CycleMsg {
                cycle,
                kind: kind_code,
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
                let scheduled = t0 + (k + counters.skipped_ticks) * period;
                let wake = rt::wait_until_ns(scheduled, spin);
                let behind = (wake - scheduled) / period;
                if behind > 0 && config.loop_.overrun == Overrun::Skip {
                    counters.skipped_ticks += behind;
                }
                (scheduled, wake)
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

            // The controller's budget starts when its state was published: a tick the plant
            // itself woke late for (a host stall) is the plant's lateness, shown in wake_late,
            // not a miss of the controller's.
            let deadline = if deadline_mode {
                scheduled.max(wake) + config.deadline_ns()
            } else {
                state.published_ns + watchdog
            };
            let mut late_here = 0u32;
            let mut on_time: Option<(CommandMsg, u64)> = None;
            loop {
                let received =
                    ipc::receive_until(&command_subscriber, &command_listener, strategy, deadline)
                        .map_err(|e| transfer("receive(command)", k)(&e))?;
                let Some(command) = received else { break };
                if command.kind != kind::SAMPLE {
                    return Err(PlantError::ControllerAborted {
                        cycle: command.cycle,
                    });
                }
                if command.cycle < k {
                    late_here += 1;
                    continue;
                }
                if command.cycle > k {
                    return Err(PlantError::CycleMismatch {
                        expected: k,
                        got: command.cycle,
                    });
                }
                on_time = Some((command, rt::now_ns()));
                break;
            }
            counters.late += u64::from(late_here);

            let mut stamps = CycleStamps {
                scheduled_ns: scheduled,
                wake_ns: wake,
                state_published_ns: state.published_ns,
                ..CycleStamps::default()
            };
            let actuation = match on_time {
                Some((command, received_ns)) => {
                    stamps.state_received_ns = command.state_received_ns;
                    stamps.torque_published_ns = command.published_ns;
                    stamps.torque_received_ns = received_ns;
                    counters.streak = 0;
                    plant.actuate(Some(command.tau))?
                }
                // The wait ended early for a termination request: stop before this cycle.
                None if termination_requested() => break,
                None if deadline_mode => {
                    counters.misses += 1;
                    counters.streak += 1;
                    counters.longest_streak = counters.longest_streak.max(counters.streak);
                    if counters.streak >= u64::from(config.loop_.max_consecutive_misses) {
                        return Err(PlantError::ControllerLost {
                            cycle: k,
                            misses: counters.streak,
                        });
                    }
                    plant.actuate(None)?
                }
                None => {
                    return Err(PlantError::Watchdog {
                        cycle: k,
                        watchdog_ms: config.loop_.watchdog_ms,
                    });
                }
            };
            let mut record = CycleMsg::new(&sample, &actuation, stamps);
            record.late_discarded = late_here;
            cycle_publisher
                .send_copy(record)
                .map_err(|e| transfer("send(cycle)", k)(&e))?;
            counters.completed = k + 1;
            if counters.completed.is_multiple_of(progress_every) {
                // Best effort: the progress channel drops what nobody reads.
                let _ = progress_publisher.send_copy(ProgressMsg {
                    cycles_completed: counters.completed,
                    deadline_misses: counters.misses,
                    late_torques: counters.late,
                    skipped_ticks: counters.skipped_ticks,
                });
            }
        }
        Ok(())
    })();
    // RT path ends.

    let final_state = *plant.state();
    match &outcome {
        Ok(()) => end(kind::END, counters.completed, final_state)?,
        Err(_) => {
            let _ = end(kind::ABORT, counters.completed, final_state);
        }
    }
    // Give the subscribers a moment to take the end markers before the node goes away.
    std::thread::sleep(Duration::from_millis(20));
    outcome
}

fn wait_for_peers(
    config: &Config,
    services: &Services,
    expect_logger: bool,
) -> Result<(), PlantError> {
    let needed_state_subscribers = if expect_logger { 2 } else { 1 };
    let needed_cycle_subscribers = usize::from(expect_logger);
    let timeout = Duration::from_millis(config.loop_.connect_timeout_ms);
    let started = std::time::Instant::now();
    loop {
        let ready = services.state.dynamic_config().number_of_subscribers()
            >= needed_state_subscribers
            && services.command.dynamic_config().number_of_publishers() >= 1
            && services.cycle.dynamic_config().number_of_subscribers() >= needed_cycle_subscribers
            && services.command.dynamic_config().number_of_subscribers() > needed_cycle_subscribers;
        if ready {
            return Ok(());
        }
        if started.elapsed() >= timeout || termination_requested() {
            return Err(PlantError::ConnectTimeout {
                timeout_ms: config.loop_.connect_timeout_ms,
                with_logger: expect_logger,
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}
