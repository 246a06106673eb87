//! `anpid replay LOG --controller-cmd CMD`: feeds a log's states through a foreign controller
//! process, in lockstep over iceoryx2, and compares every command it publishes with the logged
//! one bit for bit — the foreign counterpart of [`crate::log::replay::replay_commands`].
//!
//! This process plays the plant: it creates the run's services in a fresh domain, starts CMD
//! exactly as `anpid run --controller-cmd` does (same arguments, environment, process group),
//! checks its handshake, publishes each logged state (cycle, t, q, dq; fresh stamps) and waits
//! for its command, then sends the end marker and reaps the process.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::config::WaitStrategy;
use crate::ipc::messages::{StateMsg, kind};
use crate::ipc::{self, IpcSetupError, Qos, RunNames, Services};
use crate::log::LogContents;
use crate::log::LoggedCommandOutput;
use crate::log::replay::{ComparisonReport, logged_output};
use crate::process::launcher::{self, Spawned};
use crate::rt;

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
    #[error("{0}")]
    Start(String),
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
    #[error("iceoryx2 {operation} failed at cycle {cycle}: {reason}")]
    Transfer {
        operation: &'static str,
        cycle: u64,
        reason: String,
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

fn transfer(operation: &'static str, cycle: u64) -> impl FnOnce(String) -> ExternalReplayError {
    move |reason| ExternalReplayError::Transfer {
        operation,
        cycle,
        reason,
    }
}

/// How long one command may take before the controller counts as silent.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(10);

/// Replays `log` through `shell_command`, working in `work_dir` (created; it receives the
/// configuration the controller reads and the controller's output, `controller.log`).
pub fn replay_through(
    log: &LogContents,
    shell_command: &str,
    work_dir: &Path,
) -> Result<ComparisonReport, ExternalReplayError> {
    std::fs::create_dir_all(work_dir).map_err(|source| ExternalReplayError::Directory {
        path: work_dir.to_owned(),
        source,
    })?;
    let config_path = work_dir.join("config.toml");
    std::fs::write(&config_path, &log.config_toml).map_err(|source| {
        ExternalReplayError::Directory {
            path: config_path.clone(),
            source,
        }
    })?;
    let names = RunNames::unique();
    let outcome = {
        let mut spawned = None;
        let result = drive(
            log,
            shell_command,
            work_dir,
            &config_path,
            &names,
            &mut spawned,
        );
        if let Some(spawned) = spawned.as_mut() {
            stop(spawned);
        }
        result
    };
    // Best effort: everything of the replay's domain is dead by now.
    let _ = ipc::remove_run_leftovers(&names);
    outcome
}

/// Waits for the controller to exit after the end marker; stops its group if it lingers.
fn stop(spawned: &mut Spawned) {
    let started = Instant::now();
    let mut signalled = None;
    loop {
        spawned.drain();
        if let Ok(Some(_)) = spawned.child.try_wait() {
            launcher::signal_group(&spawned.child, libc::SIGTERM);
            spawned.drain();
            return;
        }
        let waited = started.elapsed();
        if waited >= Duration::from_secs(2) && signalled.is_none() {
            launcher::signal_group(&spawned.child, libc::SIGTERM);
            signalled = Some(libc::SIGTERM);
        }
        if waited >= Duration::from_secs(5) && signalled == Some(libc::SIGTERM) {
            launcher::signal_group(&spawned.child, libc::SIGKILL);
            signalled = Some(libc::SIGKILL);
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

fn drive(
    log: &LogContents,
    shell_command: &str,
    dir: &Path,
    config_path: &Path,
    names: &RunNames,
    spawned: &mut Option<Spawned>,
) -> Result<ComparisonReport, ExternalReplayError> {
    use iceoryx2::service::port_factory::PortFactory as _;
    let node = ipc::create_node(names, "replay")?;
    let qos = Qos {
        max_buffer: ipc::PEER_BUFFER,
        lossless: true,
    };
    let services = Services::create(&node, names, qos)?;
    let state_publisher = ipc::publisher(&services.state)?;
    let state_notifier = ipc::notifier(&services.state_event)?;
    let command_subscriber = ipc::subscriber(&services.command, ipc::PEER_BUFFER)?;
    let command_listener = ipc::listener(&services.command_event)?;
    let hello_subscriber = ipc::subscriber(&services.hello, 2)?;
    let command = launcher::external_controller_command(shell_command, names, config_path, dir)
        .map_err(ExternalReplayError::Start)?;
    *spawned = Some(
        launcher::spawn_command("controller", command, dir).map_err(ExternalReplayError::Start)?,
    );

    // The handshake, then both ports of the controller.
    let timeout_ms = log.config.loop_.connect_timeout_ms;
    let started = Instant::now();
    let mut greeted = false;
    loop {
        while let Some(hello) = hello_subscriber
            .receive()
            .map_err(|e| transfer("receive(hello)", 0)(format!("{e:?}")))?
        {
            crate::ipc::contract::check_hello(&hello)?;
            greeted = true;
        }
        let connected = services.state.dynamic_config().number_of_subscribers() >= 1
            && services.command.dynamic_config().number_of_publishers() >= 1;
        if greeted && connected {
            break;
        }
        exited(spawned, dir, 0)?;
        if started.elapsed() >= Duration::from_millis(timeout_ms) {
            return Err(ExternalReplayError::ConnectTimeout {
                timeout_ms,
                what: if greeted {
                    "no state subscriber or command publisher"
                } else {
                    "no handshake"
                },
                output: output_tail(dir),
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    {
        use iceoryx2::port::update_connections::UpdateConnections;
        state_publisher
            .update_connections()
            .map_err(|e| transfer("connect", 0)(format!("{e:?}")))?;
        command_subscriber
            .update_connections()
            .map_err(|e| transfer("connect", 0)(format!("{e:?}")))?;
    }

    let mut report = ComparisonReport::new();
    let mut commands = log.commands.iter().peekable();
    let mut sent = 0u64;
    for (expected, state) in (0u64..).zip(&log.states) {
        let k = state.sample.cycle;
        if k != expected {
            report.stopped_at = Some(expected);
            break;
        }
        let mut message = StateMsg::from_sample(&state.sample);
        message.scheduled_ns = rt::now_ns();
        message.wake_ns = message.scheduled_ns;
        message.published_ns = rt::now_ns();
        state_publisher
            .send_copy(message)
            .map_err(|e| transfer("send(state)", k)(format!("{e:?}")))?;
        let _ = state_notifier.notify();
        sent = k + 1;
        let deadline = Instant::now() + COMMAND_TIMEOUT;
        let reply = loop {
            let slice = rt::now_ns() + 20_000_000;
            if let Some(reply) = ipc::receive_until(
                &command_subscriber,
                &command_listener,
                WaitStrategy::Event,
                slice,
            )
            .map_err(|e| transfer("receive(command)", k)(format!("{e:?}")))?
            {
                break reply;
            }
            exited(spawned, dir, k)?;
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
        while commands.next_if(|c| c.cycle < k).is_some() {}
        let Some(logged) = commands.next_if(|c| c.cycle == k) else {
            continue;
        };
        let recomputed = LoggedCommandOutput {
            output: reply.output(),
            flags: reply.flags,
        };
        report.compare_command(k, &logged_output(logged), &recomputed);
    }
    let end = StateMsg {
        cycle: sent,
        kind: kind::END,
        ..StateMsg::default()
    };
    state_publisher
        .send_copy(end)
        .map_err(|e| transfer("send(end)", sent)(format!("{e:?}")))?;
    let _ = state_notifier.notify();
    // The controller leaves on the end marker; the ports stay until it has.
    if let Some(spawned) = spawned.as_mut() {
        stop(spawned);
    }
    Ok(report)
}
