//! A foreign controller process driven in lockstep over iceoryx2 ([`ExternalController`]), for
//! the two offline checks of a log of one:
//!
//! - `anpid replay LOG --controller-cmd CMD` ([`replay_through`]) feeds the logged states
//!   through it and compares every command it publishes with the logged one bit for bit — the
//!   foreign counterpart of [`crate::analysis::replay::replay_commands`];
//! - `anpid replay LOG --resim --controller-cmd CMD` ([`resimulate_through`]) re-runs the
//!   closed loop with it in the loop, on the logged timeline through the timing machine, and
//!   compares the plant trajectory — the counterpart of [`crate::analysis::replay::resimulate`].
//!
//! This process plays the plant: it creates the run's services in a fresh domain, starts CMD
//! exactly as `anpid run --controller-cmd` does (same arguments, environment, process group),
//! checks its handshake, publishes each state (cycle, t, q, dq; fresh stamps) and waits for its
//! command, then sends the end marker and reaps the process.

use crate::platform::clock::{MonotonicClock, TerminationSignal};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use rustix::process::Signal;

use crate::analysis::replay::{
    ComparisonReport, ExpectedCycles, FOREIGN_NOT_RESUMED, Lack, ResimError, logged_output,
};
use crate::config::WaitStrategy;
use crate::ipc::{self, Ipc, IpcSetupError, Qos, RunNames, Services};
use crate::log::{CycleRange, LogContents, LogStream, LoggedCommandOutput};
use crate::model::control::ControllerOutput;
use crate::model::reference::ReferenceSample;
use crate::platform::rt;
use crate::process::launcher::{self, Spawned};
use crate::sim::ObserverError;
use crate::timing::cycle::CycleController;
use crate::timing::cycle::PlantSample;
use crate::wire::{CommandMsg, HelloMsg, StateMsg, kind};

/// Why a replay through a foreign controller could not be carried out.
#[derive(Debug, thiserror::Error)]
pub enum ExternalReplayError {
    #[error("cannot prepare the replay directory {path}")]
    Directory {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    #[error(transparent)]
    Start(#[from] launcher::SpawnError),
    #[error("controller refused at connect: {0}")]
    Contract(#[from] crate::ipc::contract::ContractMismatch),
    #[error(
        "the external controller did not connect within {timeout_ms} ms ({what}); its output: {output}"
    )]
    ConnectTimeout {
        timeout_ms: u64,
        what: &'static str,
        output: String,
    },
    #[error("the external controller exited ({status}) at cycle {cycle}; its output: {output}")]
    Exited {
        cycle: u64,
        status: String,
        output: String,
    },
    #[error("the external controller sent no command for cycle {cycle} within {timeout_ms} ms")]
    Silent { cycle: u64, timeout_ms: u64 },
    #[error("the external controller aborted at cycle {cycle}")]
    Aborted { cycle: u64 },
    #[error("the external controller sent cycle {got} while cycle {expected} was expected")]
    CycleMismatch { expected: u64, got: u64 },
    #[error("iceoryx2 {operation} failed at cycle {cycle}: {source}")]
    Transfer {
        operation: &'static str,
        cycle: u64,
        #[source]
        source: crate::ipc::TransferFailure,
    },
}

/// The last lines of what the controller printed (for error messages).
fn output_tail(dir: &Path) -> String {
    let text = std::fs::read_to_string(dir.join("controller.log")).unwrap_or_default();
    let lines: Vec<&str> = text.lines().rev().take(6).collect();
    if lines.is_empty() {
        return "(nothing)".into();
    }
    lines.into_iter().rev().collect::<Vec<_>>().join(" | ")
}

fn transfer<E: Into<crate::ipc::TransferFailure>>(
    operation: &'static str,
    cycle: u64,
) -> impl FnOnce(E) -> ExternalReplayError {
    move |error| ExternalReplayError::Transfer {
        operation,
        cycle,
        source: error.into(),
    }
}

/// How long one command may take before the controller counts as silent.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(10);

/// Waits for the controller to exit after the end marker; stops its group if it lingers.
fn stop(spawned: &mut Spawned) {
    let started = Instant::now();
    let mut signalled = None;
    loop {
        spawned.drain();
        if let Ok(Some(_)) = spawned.child.try_wait() {
            launcher::signal_group(&spawned.child, Signal::TERM);
            spawned.drain();
            return;
        }
        let waited = started.elapsed();
        if waited >= Duration::from_secs(2) && signalled.is_none() {
            launcher::signal_group(&spawned.child, Signal::TERM);
            signalled = Some(Signal::TERM);
        }
        if waited >= Duration::from_secs(5) && signalled == Some(Signal::TERM) {
            launcher::signal_group(&spawned.child, Signal::KILL);
            signalled = Some(Signal::KILL);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn exited(
    spawned: &mut Option<Spawned>,
    dir: &Path,
    cycle: u64,
) -> Result<(), ExternalReplayError> {
    if let Some(spawned) = spawned.as_mut() {
        spawned.drain();
        if let Ok(Some(status)) = spawned.child.try_wait() {
            spawned.drain();
            return Err(ExternalReplayError::Exited {
                cycle,
                status: status.to_string(),
                output: output_tail(dir),
            });
        }
    }
    Ok(())
}

/// The ports of this process, playing the plant (dropped before the domain is cleaned up).
struct Link {
    state_publisher: Publisher<Ipc, StateMsg, ()>,
    state_notifier: Notifier<Ipc>,
    command_subscriber: Subscriber<Ipc, CommandMsg, ()>,
    command_listener: Listener<Ipc>,
    hello_subscriber: Subscriber<Ipc, HelloMsg, ()>,
    services: Services,
    _node: Node<Ipc>,
}

/// A foreign controller process started for an offline check and driven in lockstep: one
/// state out, its command back. Dropping it sends the end marker (once), stops and reaps the
/// process and removes what the check left in shared memory.
pub struct ExternalController {
    link: Option<Link>,
    spawned: Option<Spawned>,
    names: RunNames,
    dir: PathBuf,
    /// The cycle of the next state: the end marker carries it.
    next_cycle: u64,
    ended: bool,
}

impl ExternalController {
    /// Starts `shell_command` for the run configuration `config_toml` (written to
    /// `work_dir/config.toml`, which the controller reads; its output goes to
    /// `work_dir/controller.log`) and waits for its handshake and ports, at most
    /// `connect_timeout_ms`.
    pub fn start(
        config_toml: &str,
        connect_timeout_ms: u64,
        shell_command: &str,
        work_dir: &Path,
    ) -> Result<Self, ExternalReplayError> {
        std::fs::create_dir_all(work_dir).map_err(|source| ExternalReplayError::Directory {
            path: work_dir.to_owned(),
            source,
        })?;
        let config_path = work_dir.join("config.toml");
        std::fs::write(&config_path, config_toml).map_err(|source| {
            ExternalReplayError::Directory {
                path: config_path.clone(),
                source,
            }
        })?;
        let mut controller = Self {
            link: None,
            spawned: None,
            names: RunNames::unique(),
            dir: work_dir.to_owned(),
            next_cycle: 0,
            ended: false,
        };
        // On an error the drop stops whatever started.
        controller.connect(shell_command, &config_path, connect_timeout_ms)?;
        Ok(controller)
    }

    fn connect(
        &mut self,
        shell_command: &str,
        config_path: &Path,
        timeout_ms: u64,
    ) -> Result<(), ExternalReplayError> {
        use iceoryx2::service::port_factory::PortFactory as _;
        let node = ipc::create_node(&self.names, "replay")?;
        let qos = Qos {
            max_buffer: crate::wire::PEER_BUFFER,
            lossless: true,
        };
        let services = Services::create(&node, &self.names, qos)?;
        let link = Link {
            state_publisher: ipc::publisher(&services.state)?,
            state_notifier: ipc::notifier(&services.state_event)?,
            command_subscriber: ipc::subscriber(&services.command, crate::wire::PEER_BUFFER)?,
            command_listener: ipc::listener(&services.command_event)?,
            hello_subscriber: ipc::subscriber(&services.hello, 2)?,
            services,
            _node: node,
        };
        let link = self.link.insert(link);
        let command = launcher::external_controller_command(
            shell_command,
            &self.names,
            config_path,
            &self.dir,
        )
        .map_err(ExternalReplayError::Start)?;
        self.spawned = Some(
            launcher::spawn_command("controller", command, &self.dir)
                .map_err(ExternalReplayError::Start)?,
        );

        // The handshake, then both ports of the controller.
        let started = Instant::now();
        let mut greeted = false;
        loop {
            while let Some(hello) = link
                .hello_subscriber
                .receive()
                .map_err(transfer("receive(hello)", 0))?
            {
                crate::ipc::contract::check_hello(&hello)?;
                greeted = true;
            }
            let connected = link.services.state.dynamic_config().number_of_subscribers() >= 1
                && link
                    .services
                    .command
                    .dynamic_config()
                    .number_of_publishers()
                    >= 1;
            if greeted && connected {
                break;
            }
            exited(&mut self.spawned, &self.dir, 0)?;
            if started.elapsed() >= Duration::from_millis(timeout_ms) {
                return Err(ExternalReplayError::ConnectTimeout {
                    timeout_ms,
                    what: if greeted {
                        "no state subscriber or command publisher"
                    } else {
                        "no handshake"
                    },
                    output: output_tail(&self.dir),
                });
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        use iceoryx2::port::update_connections::UpdateConnections;
        link.state_publisher
            .update_connections()
            .map_err(transfer("connect", 0))?;
        link.command_subscriber
            .update_connections()
            .map_err(transfer("connect", 0))?;
        Ok(())
    }

    /// Publishes the state `sample` (fresh stamps) and waits for the controller's command for
    /// it: an abort marker, a command for another cycle, an exit or
    /// [`COMMAND_TIMEOUT`] of silence is an error.
    pub fn step(&mut self, sample: &PlantSample) -> Result<CommandMsg, ExternalReplayError> {
        let k = sample.cycle;
        let link = self
            .link
            .as_ref()
            .ok_or(ExternalReplayError::Aborted { cycle: k })?;
        let mut message = StateMsg::from_sample(sample);
        message.scheduled_ns = rt::now_ns();
        message.wake_ns = message.scheduled_ns;
        message.published_ns = rt::now_ns();
        link.state_publisher
            .send_copy(message)
            .map_err(transfer("send(state)", k))?;
        let _ = link.state_notifier.notify();
        self.next_cycle = k + 1;
        let deadline = Instant::now() + COMMAND_TIMEOUT;
        let reply = loop {
            let slice = rt::now_ns() + 20_000_000;
            if let Some(reply) = ipc::receive_until(
                &link.command_subscriber,
                &link.command_listener,
                WaitStrategy::Event,
                slice,
                &MonotonicClock,
                &TerminationSignal,
            )
            .map_err(transfer("receive(command)", k))?
            {
                break reply;
            }
            exited(&mut self.spawned, &self.dir, k)?;
            if Instant::now() >= deadline {
                return Err(ExternalReplayError::Silent {
                    cycle: k,
                    timeout_ms: COMMAND_TIMEOUT.as_millis() as u64,
                });
            }
        };
        if reply.kind != kind::SAMPLE {
            return Err(ExternalReplayError::Aborted { cycle: reply.cycle });
        }
        if reply.cycle != k {
            return Err(ExternalReplayError::CycleMismatch {
                expected: k,
                got: reply.cycle,
            });
        }
        Ok(reply)
    }

    /// Sends the end marker (the controller leaves on it) and waits for the process to exit.
    pub fn finish(mut self) -> Result<(), ExternalReplayError> {
        self.end()
    }

    fn end(&mut self) -> Result<(), ExternalReplayError> {
        if self.ended {
            return Ok(());
        }
        self.ended = true;
        let mut sent = Ok(());
        if let Some(link) = self.link.as_ref() {
            let end = StateMsg {
                cycle: self.next_cycle,
                kind: kind::END,
                ..StateMsg::default()
            };
            sent = link
                .state_publisher
                .send_copy(end)
                .map(drop)
                .map_err(transfer("send(end)", self.next_cycle));
            let _ = link.state_notifier.notify();
        }
        // The ports stay until the controller has left.
        if let Some(spawned) = self.spawned.as_mut() {
            stop(spawned);
        }
        sent
    }
}

impl Drop for ExternalController {
    fn drop(&mut self) {
        let _ = self.end();
        self.link = None;
        // Best effort: everything of the check's domain is dead by now.
        let _ = ipc::remove_run_leftovers(&self.names);
    }
}

/// The foreign controller as the controller of the in-process loop (`replay --resim
/// --controller-cmd`): each cycle's state goes to the process, its command comes back; the
/// reference the tracking error is measured against is the run's own.
struct InTheLoop<'a> {
    controller: &'a mut ExternalController,
    reference: crate::model::reference::ReferenceSpec,
}

impl CycleController for InTheLoop<'_> {
    fn step_cycle(
        &mut self,
        sample: &PlantSample,
    ) -> Result<(ControllerOutput, ReferenceSample), ObserverError> {
        let command = self.controller.step(sample)?;
        Ok((command.output(), self.reference.sample(sample.t)))
    }
}

/// Replays `log` through `shell_command`, working in `work_dir` (created; it receives the
/// configuration the controller reads and the controller's output, `controller.log`). The
/// states go through from cycle 0 (a foreign controller has no snapshot to start from) up to
/// the end of `range`; the commands of `range` are compared. A lost state record stops the
/// comparison for good (the foreign controller cannot be taken up again after it), a lost
/// command record leaves its cycle uncompared; the report says where and why, and when the log
/// ends before the cycles it should hold.
pub fn replay_through(
    log: &LogContents,
    range: CycleRange,
    shell_command: &str,
    work_dir: &Path,
) -> Result<ComparisonReport, ExternalReplayError> {
    let mut controller = ExternalController::start(
        &log.config_toml,
        log.config.loop_.connect_timeout_ms,
        shell_command,
        work_dir,
    )?;
    let expected_cycles = ExpectedCycles::of(&log.metadata, &log.config, || {
        log.states.last().map(|state| state.sample.cycle)
    });
    let mut report = ComparisonReport::covering(range, expected_cycles.clone(), 0);
    let mut commands = log.commands.iter().peekable();
    let mut stopped = false;
    let mut expected = 0u64;
    for state in &log.states {
        let k = state.sample.cycle;
        if k > range.last {
            break;
        }
        if k != expected {
            let has_records = log
                .commands
                .iter()
                .any(|c| (expected..k).contains(&c.cycle))
                || log.timing.iter().any(|t| (expected..k).contains(&t.cycle));
            report.stop(
                expected,
                Lack::Cycles {
                    first: expected,
                    last: k - 1,
                    record: has_records.then_some("plant state"),
                },
                FOREIGN_NOT_RESUMED,
            );
            stopped = true;
            break;
        }
        expected += 1;
        let reply = controller.step(&state.sample)?;
        while commands.next_if(|c| c.cycle < k).is_some() {}
        let Some(logged) = commands.next_if(|c| c.cycle == k) else {
            report.hole(k, "command");
            continue;
        };
        if k < range.first {
            continue;
        }
        let recomputed = LoggedCommandOutput {
            output: reply.output(),
            flags: reply.flags,
        };
        report.compare_command(k, &logged_output(logged), &recomputed);
    }
    if !stopped && expected < report.end {
        // The log lacks the states from `expected` on, past the end of the slice or for good.
        let next = log
            .states
            .iter()
            .map(|s| s.sample.cycle)
            .find(|&c| c >= expected);
        let lack = match next {
            Some(next) => Lack::Cycles {
                first: expected,
                last: next - 1,
                record: None,
            },
            None => Lack::End {
                last_logged: (log.states.iter().map(|s| s.sample.cycle))
                    .chain(log.commands.iter().map(|c| c.cycle))
                    .chain(log.timing.iter().map(|t| t.cycle))
                    .max(),
                from: expected,
                to: report.end - 1,
                expected: expected_cycles,
            },
        };
        report.stop(expected, lack, "");
    }
    report.finish();
    controller.finish()?;
    Ok(report)
}

/// Why a re-simulation through a foreign controller could not be carried out.
#[derive(Debug, thiserror::Error)]
pub enum ExternalResimError {
    #[error(transparent)]
    Start(#[from] ExternalReplayError),
    #[error(transparent)]
    Resim(#[from] ResimError),
}

impl ExternalResimError {
    /// The log's read error, if reading the log is what failed, else the error itself.
    pub fn into_read_error(self) -> Result<crate::log::LogReadError, Self> {
        match self {
            Self::Resim(error) => error.into_read_error().map_err(Self::Resim),
            other => Err(other),
        }
    }
}

/// Re-simulates the run of `stream` with `shell_command` in the loop: the plant re-integrated
/// from the logged configuration, each cycle's state sent to the process and its command taken
/// back (lockstep over iceoryx2), and every tick, wake-up, receive stamp and end of wait as the
/// plant recorded them, through the timing machine — which re-derives every verdict and
/// fallback, as [`crate::analysis::replay::resimulate`] does for the built-in controller. Compares
/// the plant trajectory (q, dq, t, the applied torque) of the cycles of `range` bit for bit;
/// a foreign controller has no snapshot, so the loop always starts at cycle 0.
pub fn resimulate_through(
    stream: &mut LogStream,
    range: CycleRange,
    shell_command: &str,
    work_dir: &Path,
) -> Result<ComparisonReport, ExternalResimError> {
    // Before anything starts: a log of other physics cannot be re-simulated bit for bit.
    crate::analysis::replay::check_physics_version(stream)?;
    let mut controller = ExternalController::start(
        &stream.config_toml,
        stream.config.loop_.connect_timeout_ms,
        shell_command,
        work_dir,
    )?;
    let reference = stream.config.reference.clone();
    let report = crate::analysis::replay::resimulate_with(
        stream,
        range,
        InTheLoop {
            controller: &mut controller,
            reference,
        },
    )?;
    controller.finish()?;
    Ok(report)
}

/// Any command may check any log; one that is not the controller the log's torques came from
/// is worth a word (None: it is that one).
pub fn other_controller_note(logged: &crate::config::Config, command: &str) -> Option<String> {
    match logged.run.torque_source_command() {
        Some(cmd) if cmd != command => Some(format!(
            "the log's torques came from `{cmd}`; checking them with `{command}`"
        )),
        None => Some(format!(
            "the log's torques came from the built-in `{}`; checking them with `{command}`",
            logged.run.controller
        )),
        Some(_) => None,
    }
}
