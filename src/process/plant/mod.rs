//! The plant process: the clock of the loop, a thin driver of the timing machine. Each cycle it
//! sleeps until the machine's tick, publishes state_k, waits until the machine's limit (deadline
//! or watchdog), stamps and hands every torque it takes to the machine, integrates
//! [`PlantSide`] with the switches the machine decides, and reports the cycle, its verdict and
//! every late torque to the logger. The rules themselves are [`crate::timing::machine`]'s.
//!
//! Here: the process (real-time setup, the handshake, the summary); the loop over any
//! transport and clock in [`cycles`]; its iceoryx2 transport in [`shm`].

use std::time::Duration;

use crate::config::Config;
use crate::ipc::messages::TooManySwitchesError;
use crate::ipc::{self, IpcSetupError, Qos, RunNames, Services, TransferFailure};
use crate::log::summaries::ProcessInfo;
use crate::log::summaries::{PlantEnd, PlantSummary};
use crate::platform::clock::{MonotonicClock, TerminationSignal};
use crate::platform::rt::{self, RtSetupError};
use crate::timing::clock::StopToken;
use crate::timing::cycle::{PlantFault, PlantSide};
use iceoryx2::service::port_factory::PortFactory as _;

pub mod cycles;
pub mod shm;

use cycles::{PlantCounters, TestFault};
use shm::ShmPlantPorts;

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
    #[error(
        "controller lost: no command arrived in {silent} consecutive cycles up to cycle {cycle} (limit {limit}; with loop.late = \"apply\" late commands count as arrived)"
    )]
    ControllerSilent {
        cycle: u64,
        silent: u64,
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
    #[error("iceoryx2 {operation} failed at cycle {cycle}: {source}")]
    Transfer {
        operation: &'static str,
        cycle: u64,
        #[source]
        source: TransferFailure,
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
            Self::ControllerLost { .. } | Self::ControllerSilent { .. } => PlantEnd::ControllerLost,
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

/// Runs the plant side of the loop. `expect_logger` makes the start wait for the logger too.
pub fn run(config: &Config, names: &RunNames, expect_logger: bool) -> PlantRun {
    let rt_report = match rt::apply_rt_settings(&config.rt.plant) {
        Ok(report) => report,
        Err(error) => return failed_before_start(config, None, error.into()),
    };
    let info = ProcessInfo::new(&rt_report);
    let mut counters = PlantCounters::default();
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
    let interrupted = TerminationSignal.stop_requested()
        && result.is_ok()
        && counters.completed < config.cycles();
    let summary = PlantSummary {
        process: info,
        cycles_planned: config.cycles(),
        cycles_completed: counters.completed,
        deadline_misses: timing.deadline_misses,
        late_torques: timing.late_discarded,
        late_applied: timing.late_applied,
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
            late_applied: 0,
            longest_miss_streak: 0,
            skipped_ticks: 0,
            interrupted: TerminationSignal.stop_requested(),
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
    counters: &mut PlantCounters,
) -> Result<(), PlantError> {
    let node = ipc::create_node(names, "plant")?;
    let services = Services::create(&node, names, Qos::for_config(config))?;
    let mut ports = ShmPlantPorts::create(&services, config.loop_.plant_wait)?;
    match wait_for_peers(
        config,
        names,
        &services,
        &ports.hello,
        expect_logger,
        &TerminationSignal,
    ) {
        // Asked to stop before the start: the loop below stops before its first cycle, and the
        // end marker tells whoever did connect that the run ended after 0 cycles.
        Err(PlantError::Interrupted { .. }) => {}
        other => other?,
    }
    ports.connect().map_err(|source| PlantError::Transfer {
        operation: "connect",
        cycle: 0,
        source,
    })?;
    let outcome = cycles::run_cycles(
        config,
        plant,
        &mut ports,
        &MonotonicClock,
        &TerminationSignal,
        TestFault::from_env(),
        counters,
    );
    // Give the subscribers a moment to take the end markers before the node goes away.
    std::thread::sleep(Duration::from_millis(20));
    outcome
}

/// Takes the controller's handshake if it has arrived: Ok(true) once an acceptable one did.
pub fn take_hello(
    subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Ipc, crate::wire::HelloMsg, ()>,
    accepted: &mut bool,
) -> Result<(), PlantError> {
    while let Some(sample) = subscriber.receive().map_err(|e| PlantError::Transfer {
        operation: "receive(hello)",
        cycle: 0,
        source: e.into(),
    })? {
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
    stop: &impl StopToken,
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
        if stop.stop_requested() {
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
