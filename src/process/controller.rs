//! The controller process: waits for state_k, runs its [`CycleController`] (a
//! [`ControllerSide`] for every built-in controller), publishes τ_k.
//! It processes every state in order, late or not, so that its adaptive state follows exactly
//! the sequence of states it was given — which is what makes a replay bit-exact.

use std::time::Duration;

use crate::config::Config;
use crate::ipc::{self, IpcSetupError, RunNames, Services};
use crate::log::summaries::ControllerSummary;
use crate::log::summaries::ProcessInfo;
use crate::platform::clock::{MonotonicClock, TerminationSignal};
use crate::platform::rt::{self, RtSetupError};
use crate::timing::clock::{Clock, StopToken};
use crate::timing::cycle::{ControllerSide, CycleController, StepError};
use crate::wire::{CommandMsg, kind};

#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error("real-time setup: {0}")]
    Rt(#[from] RtSetupError),
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    #[error(
        "the plant sent no state for {waited_ms} ms after cycle {last_cycle:?} (the plant is gone)"
    )]
    PlantSilent {
        last_cycle: Option<u64>,
        waited_ms: u64,
    },
    #[error("the plant aborted the run at cycle {cycle}")]
    PlantAborted { cycle: u64 },
    #[error("state of cycle {cycle} is not finite (q or dq is NaN or infinite)")]
    NonFiniteState { cycle: u64 },
    #[error("iceoryx2 {operation} failed at cycle {cycle}: {source}")]
    Transfer {
        operation: &'static str,
        cycle: u64,
        #[source]
        source: crate::ipc::TransferFailure,
    },
    #[error("iceoryx2 connect failed at cycle 0: send(hello): {0}")]
    Hello(#[source] crate::ipc::TransferFailure),
    #[error("the controller failed at cycle {cycle}")]
    Step {
        cycle: u64,
        #[source]
        source: StepError,
    },
}

fn transfer<E: Into<crate::ipc::TransferFailure>>(
    operation: &'static str,
    cycle: u64,
) -> impl FnOnce(E) -> ControllerError {
    move |error| ControllerError::Transfer {
        operation,
        cycle,
        source: error.into(),
    }
}

pub struct ControllerRun {
    pub summary: ControllerSummary,
    pub error: Option<ControllerError>,
}

/// What the loop counts.
#[derive(Debug, Default, Clone, Copy)]
struct Counters {
    processed: u64,
    skipped: u64,
    non_finite: u64,
    snapshots: crate::log::summaries::SnapshotCounts,
}

/// The built-in controller process: [`serve`] with the configured controller.
pub fn run(config: &Config, names: &RunNames) -> ControllerRun {
    serve(config, names, ControllerSide::new(config))
}

/// Why [`serve_process`] could not start the controller loop.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("the controller's configuration")]
    Config(#[from] crate::config::ConfigError),
    #[error("the run id")]
    RunId(#[source] crate::ipc::BadRunIdError),
    #[error("cannot write the controller's summary")]
    Summary(#[source] std::io::Error),
}

/// The controller process of a run with your controller, from your own binary: what
/// `anpid-controller` does (configuration and run id from `options`, e.g.
/// [`ProcessOptions::from_args`](crate::process::ProcessOptions::from_args), termination
/// handler, the loop, the summary where the launcher expects it) with `build(&config)` in place
/// of the built-in controller. The caller prints and picks the exit code (`run.error`).
pub fn serve_process(
    options: &crate::process::ProcessOptions,
    build: impl FnOnce(&Config) -> Box<dyn crate::model::control::Controller>,
) -> Result<ControllerRun, ServeError> {
    let config = options.load_config()?;
    let names = options.names().map_err(ServeError::RunId)?;
    // A write to a closed pipe fails with EPIPE, which the summary write reports.
    crate::platform::signals::ignore_sigpipe();
    crate::platform::signals::install_termination_handler();
    let side = ControllerSide::with_controller(build(&config), config.reference.clone());
    let run = serve(&config, &names, side);
    crate::process::write_summary(options.out.as_deref(), "controller", &run.summary)
        .map_err(ServeError::Summary)?;
    Ok(run)
}

/// Serves `controller` as the controller process of run `names`: the handshake, every state
/// in order, the stamps, the command and its notification, the end and abort markers — the
/// contract of docs/controller-contract.md. The built-in controller process and a user's own
/// binary started by `anpid run --controller-cmd` (see [`ExternalRun`]) both run this.
pub fn serve(config: &Config, names: &RunNames, controller: impl CycleController) -> ControllerRun {
    let mut counters = Counters::default();
    let (info, result) = match rt::apply_rt_settings(&config.rt.controller) {
        Ok(report) => {
            let info = ProcessInfo::new(&report);
            // A signal while waiting for the plant asked the controller to stop: not a failure.
            let result = run_loop(
                config,
                names,
                controller,
                &MonotonicClock,
                &TerminationSignal,
                &mut counters,
            )
            .or_else(|error| match error {
                ControllerError::Ipc(ipc) if ipc.is_interruption() => Ok(()),
                error => Err(error),
            });
            (info, result)
        }
        Err(error) => (ProcessInfo::without_rt(), Err(error.into())),
    };
    ControllerRun {
        summary: ControllerSummary {
            process: info,
            cycles_processed: counters.processed,
            states_skipped: counters.skipped,
            non_finite_commands: counters.non_finite,
            snapshots: counters.snapshots,
            interrupted: TerminationSignal.stop_requested(),
            signal: crate::platform::signals::termination_signal(),
            error: result
                .as_ref()
                .err()
                .map(|e| crate::process::error_chain(e)),
            external_command: None,
        },
        error: result.err(),
    }
}

/// Makes every connection of the controller's ports while waiting for the first state, polling.
/// The first transfer over a new connection maps the peer's segment (and, under `mlockall`,
/// faults it in): measured ~1.1 ms, which made cycle 0 of every run miss its deadline. The logger
/// may subscribe after the controller started, so the updates repeat until the first state.
fn connect_before_first_state(
    config: &Config,
    state_subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Ipc, crate::wire::StateMsg, ()>,
    command_publisher: &iceoryx2::port::publisher::Publisher<ipc::Ipc, CommandMsg, ()>,
    snapshots: &crate::process::snapshot::SnapshotSender,
    hello_publisher: &iceoryx2::port::publisher::Publisher<ipc::Ipc, crate::wire::HelloMsg, ()>,
    stop: &impl StopToken,
) -> Result<(), ControllerError> {
    use iceoryx2::port::update_connections::UpdateConnections;
    let hello = crate::ipc::contract::own_hello();
    let mut last_hello: Option<std::time::Instant> = None;
    let started = std::time::Instant::now();
    let limit = Duration::from_millis(config.loop_.connect_timeout_ms);
    loop {
        // The handshake again every 20 ms until the first state: the plant's subscriber may
        // not have existed at the first one (duplicates are harmless).
        if last_hello.is_none_or(|at| at.elapsed() >= Duration::from_millis(20)) {
            hello_publisher
                .send_copy(hello)
                .map_err(|e| ControllerError::Hello(e.into()))?;
            last_hello = Some(std::time::Instant::now());
        }
        command_publisher
            .update_connections()
            .map_err(transfer("connect", 0))?;
        snapshots
            .update_connections()
            .map_err(transfer("connect", 0))?;
        if state_subscriber
            .has_samples()
            .map_err(transfer("connect", 0))?
            || stop.stop_requested()
        {
            return Ok(());
        }
        if started.elapsed() >= limit {
            return Err(ControllerError::PlantSilent {
                last_cycle: None,
                waited_ms: config.loop_.connect_timeout_ms,
            });
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

fn run_loop(
    config: &Config,
    names: &RunNames,
    mut controller: impl CycleController,
    clock: &impl Clock,
    stop: &impl StopToken,
    counters: &mut Counters,
) -> Result<(), ControllerError> {
    let node = ipc::create_node(names, "controller")?;
    let services = Services::open(
        &node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    // The handshake first: the plant refuses a controller of another contract here.
    // The publisher lives as long as the run: a sample outlives its publisher only in part.
    // (Sent, and sent again until the first state, by `connect_before_first_state`.)
    let hello_publisher = ipc::publisher(&services.hello)?;
    let state_subscriber = ipc::subscriber(&services.state, crate::wire::PEER_BUFFER)?;
    let state_listener = ipc::listener(&services.state_event)?;
    let command_publisher = ipc::publisher(&services.command)?;
    let command_notifier = ipc::notifier(&services.command_event)?;
    let mut snapshots = crate::process::snapshot::SnapshotSender::new(config, &services.snapshot)?;
    controller.warm_up();
    let strategy = config.loop_.controller_wait;
    // The first state may take the whole start-up; later ones come every period.
    let first_wait = config.loop_.connect_timeout_ms * 1_000_000;
    let later_wait = config.loop_.watchdog_ms.max(100) * 1_000_000;
    connect_before_first_state(
        config,
        &state_subscriber,
        &command_publisher,
        &snapshots,
        &hello_publisher,
        stop,
    )?;
    snapshots.before_first_state(&controller);
    let mut expected = 0u64;
    let mut last_cycle = None;

    // Fault injection for the fault tests: a non-finite torque at this cycle.
    let nan_torque_at = crate::process::test_fault("nan_torque_at");
    // And a slow link's delay: every torque leaves this long after its state came.
    let delay_torque_ns =
        crate::process::test_fault("delay_torque_us").map(|us| us.saturating_mul(1000));
    // RT path begins: from the first state to the end marker.
    loop {
        if stop.stop_requested() {
            // Stopping cleanly: the abort marker ends the plant's run at once, instead of after
            // `loop.max_consecutive_misses` misses or the watchdog.
            let abort = CommandMsg {
                cycle: expected,
                kind: kind::ABORT,
                ..CommandMsg::default()
            };
            let _ = command_publisher.send_copy(abort);
            let _ = command_notifier.notify();
            return Ok(());
        }
        let wait = if last_cycle.is_none() {
            first_wait
        } else {
            later_wait
        };
        let deadline = clock.now_ns() + wait;
        let received = ipc::receive_until(
            &state_subscriber,
            &state_listener,
            strategy,
            deadline,
            clock,
            stop,
        )
        .map_err(transfer("receive(state)", expected))?;
        let Some(state) = received else {
            if stop.stop_requested() {
                // The top of the loop sends the abort marker.
                continue;
            }
            return Err(ControllerError::PlantSilent {
                last_cycle,
                waited_ms: wait / 1_000_000,
            });
        };
        let state_received_ns = clock.now_ns();
        match state.kind {
            kind::END => return Ok(()),
            kind::ABORT => return Err(ControllerError::PlantAborted { cycle: state.cycle }),
            _ => {}
        }
        let sample = state.sample();
        if !sample.is_finite() {
            return Err(ControllerError::NonFiniteState { cycle: state.cycle });
        }
        if state.cycle > expected {
            counters.skipped += state.cycle - expected;
        }
        expected = state.cycle + 1;
        last_cycle = Some(state.cycle);
        let (mut output, _) =
            controller
                .step_cycle(&sample)
                .map_err(|source| ControllerError::Step {
                    cycle: state.cycle,
                    source,
                })?;
        if nan_torque_at == Some(state.cycle) {
            output.tau.x = f64::NAN;
        }
        let mut command = CommandMsg::from_output(state.cycle, &output);
        counters.non_finite += u64::from(!command.is_valid());
        command.state_published_ns = state.published_ns;
        command.state_received_ns = state_received_ns;
        if let Some(delay_ns) = delay_torque_ns {
            clock.wait_until_ns(state_received_ns.saturating_add(delay_ns), 0);
        }
        command.published_ns = clock.now_ns();
        command_publisher
            .send_copy(command)
            .map_err(transfer("send(command)", state.cycle))?;
        let _ = command_notifier.notify();
        counters.processed += 1;
        // RT path edge: the command is out; the snapshot due (if any) goes after it.
        snapshots.after_command(state.cycle, &controller);
        counters.snapshots = snapshots.counts;
    }
    // RT path ends.
}

/// The run a controller binary was started for by `anpid run --controller-cmd` (or `anpid
/// replay --controller-cmd`): read from the environment the launcher sets
/// ([`crate::process::launcher::external_env`]). A Rust controller's `main` is then
///
/// ```no_run
/// # use anpid::process::controller::{ExternalRun, serve};
/// let run = ExternalRun::from_env().expect("started by anpid run --controller-cmd");
/// let outcome = serve(&run.config, &run.names, anpid::timing::cycle::ControllerSide::new(&run.config));
/// let _ = anpid::process::write_summary(None, "controller", &outcome.summary);
/// std::process::exit(i32::from(outcome.error.is_some()));
/// ```
#[derive(Debug, Clone)]
pub struct ExternalRun {
    pub names: RunNames,
    pub config: Config,
    pub config_path: std::path::PathBuf,
}

/// Why a controller binary cannot tell which run it serves.
#[derive(Debug, thiserror::Error)]
pub enum ExternalRunError {
    #[error("{0} is not set: start this controller with `anpid run --controller-cmd`")]
    Missing(&'static str),
    #[error(transparent)]
    RunId(#[from] crate::ipc::BadRunIdError),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
}

impl ExternalRun {
    pub fn from_env() -> Result<Self, ExternalRunError> {
        use crate::process::launcher::external_env;
        let var = |name: &'static str| {
            std::env::var(name)
                .ok()
                .filter(|v| !v.is_empty())
                .ok_or(ExternalRunError::Missing(name))
        };
        let names = RunNames::new(&var(external_env::RUN_ID)?)?;
        let config_path = std::path::PathBuf::from(var(external_env::CONFIG)?);
        let config = Config::load(Some(&config_path), &[])?;
        Ok(Self {
            names,
            config,
            config_path,
        })
    }
}
