//! The launcher of `anpid run`: starts the plant, the controller and the logger as three
//! processes (the same executable, hidden subcommands), supervises them, stops them in order,
//! reaps them, removes what the run left in shared memory, re-checks the log, and assembles
//! the run report with its status.
//!
//! Stopping: the plant alone first (SIGTERM) — it ends the run with its end marker, which the
//! controller and the logger follow, so the log gets every cycle the plant completed; SIGTERM to
//! all after 2 s, SIGKILL after 5 s. Each child runs in its own process group (a Ctrl-C reaches
//! only the launcher) and asks the kernel for SIGTERM when the launcher dies
//! (`PR_SET_PDEATHSIG`), so a killed launcher never leaves them running.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{PipeReader, Read, Write};
use std::os::fd::{AsFd, AsRawFd};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use rustix::process::{Pid, Signal};

use crate::analysis::log_report::analyse;
use crate::analysis::run_report::{
    LogCheck, ProcessExit, RunEnd, RunReport, Summaries, SummaryReadError,
};
use crate::config::Config;
use crate::ipc::{self, RunNames};
use crate::platform::rt::MachineSampler;
use crate::platform::signals::{self, termination_signal};
use crate::process;

/// The three processes of a run, in the order they start and stop.
pub const PROCESSES: [&str; 3] = ["plant", "controller", "logger"];

/// Why a run could not be started (nothing ran).
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    #[error("cannot create the run directory {path}")]
    RunDirectory {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot locate the anpid executable")]
    Executable(#[source] std::io::Error),
}

/// What the launcher reports while the run goes on (a progress display).
pub trait LaunchObserver {
    /// Called about every 200 ms while the processes run.
    fn running(&mut self, _names: &RunNames, _planned_cycles: u64) {}
}

/// No progress display.
pub struct Quiet;

impl LaunchObserver for Quiet {}

struct Peer {
    name: &'static str,
    child: Option<Spawned>,
    status: Option<ExitStatus>,
    /// The launcher had signalled it before it exited.
    stopped_by_launcher: bool,
}

/// A started process and the two pipes the launcher reads: its output (copied to
/// `<name>.log`) and its summary. Pipes rather than files, so that neither a full disk nor a
/// dead launcher's files can stop a process from finishing.
pub(crate) struct Spawned {
    pub(crate) child: Child,
    output: PipeReader,
    log: Option<File>,
    summary: PipeReader,
    summary_bytes: Vec<u8>,
}

impl Spawned {
    /// Copies whatever the pipes hold now (they are non-blocking); at the end, until EOF.
    pub(crate) fn drain(&mut self) {
        let mut buffer = [0u8; 8192];
        loop {
            match self.output.read(&mut buffer) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    // A full disk loses log lines, never the process.
                    if let Some(log) = self.log.as_mut()
                        && log.write_all(&buffer[..n]).is_err()
                    {
                        self.log = None;
                    }
                }
            }
        }
        loop {
            match self.summary.read(&mut buffer) {
                Ok(0) | Err(_) => break,
                Ok(n) => self.summary_bytes.extend_from_slice(&buffer[..n]),
            }
        }
    }
}

/// The summary descriptor in the child: the first one after stdin, stdout and stderr.
const SUMMARY_FD: i32 = 3;

fn set_nonblocking(fd: impl AsFd) -> std::io::Result<()> {
    let flags = rustix::fs::fcntl_getfl(&fd)?;
    rustix::fs::fcntl_setfl(&fd, flags | rustix::fs::OFlags::NONBLOCK)?;
    Ok(())
}

/// The run directory of `config` with id `names` under `out`: `SCENARIO-CONTROLLER-ID`, with
/// `external` for a foreign controller (`run.controller` did not run).
pub fn run_directory(out: &Path, config: &Config, names: &RunNames) -> PathBuf {
    let controller = match config.run.controller_cmd {
        Some(_) => "external".to_owned(),
        None => config.run.controller.to_string(),
    };
    out.join(format!(
        "{}-{}-{}",
        config.run.scenario, controller, names.run_id
    ))
}

/// The plant's progress channel as the launcher reads it: a history of one sample that drops
/// what a slow reader does not take, so a progress display never slows the loop.
pub struct ProgressFeed {
    _node: iceoryx2::node::Node<ipc::Ipc>,
    _services: ipc::Services,
    progress: iceoryx2::port::subscriber::Subscriber<ipc::Ipc, crate::wire::ProgressMsg, ()>,
    latest: crate::wire::ProgressMsg,
    last_draw: Instant,
    last_done: u64,
}

impl ProgressFeed {
    /// Opens the run's progress channel, once the plant's services exist (None: not yet).
    pub fn open(names: &RunNames) -> Option<Self> {
        let node = ipc::create_node(names, "launcher").ok()?;
        let services = ipc::Services::open(&node, names, Duration::from_millis(20)).ok()?;
        let progress = ipc::subscriber(&services.progress, 1).ok()?;
        Some(Self {
            _node: node,
            _services: services,
            progress,
            latest: crate::wire::ProgressMsg::default(),
            last_draw: Instant::now(),
            last_done: 0,
        })
    }

    /// The progress bar of the newest progress, with the rate achieved since the last bar:
    /// what the loop achieves now.
    pub fn bar(&mut self, planned: u64) -> String {
        let latest = self.latest();
        let done = latest.cycles_completed;
        let elapsed = self.last_draw.elapsed().as_secs_f64().max(1e-9);
        let rate = done.saturating_sub(self.last_done) as f64 / elapsed;
        (self.last_draw, self.last_done) = (Instant::now(), done);
        progress_bar(&latest, planned, rate)
    }

    /// The newest progress the plant published.
    pub fn latest(&mut self) -> crate::wire::ProgressMsg {
        while let Ok(Some(sample)) = self.progress.receive() {
            self.latest = *sample;
        }
        self.latest
    }
}

/// The progress bar `anpid run` draws on a terminal (redrawn in place: it starts with `\r`).
pub fn progress_bar(latest: &crate::wire::ProgressMsg, planned: u64, rate_hz: f64) -> String {
    let width = 30usize;
    let done = latest.cycles_completed;
    let filled = ((done as f64 / planned.max(1) as f64) * width as f64) as usize;
    let filled = filled.min(width);
    format!(
        "\r[{}{}] {}/{} cycles  {:.0} Hz  {} misses  {} skipped ticks ",
        "#".repeat(filled),
        " ".repeat(width - filled),
        done,
        planned,
        rate_hz,
        latest.deadline_misses,
        latest.skipped_ticks
    )
}

/// How long a load beside the run must last: the floor (`--baseline`), the loop, the
/// connection and a margin. stress-ng's own `--timeout` is a multiple of this, a safety net
/// only.
pub fn planned_duration(config: &Config, baseline: bool) -> Duration {
    let loop_s = if config.loop_.paced {
        config.cycles() as f64 * config.run.ts_s
    } else {
        config.cycles() as f64 * 1e-4
    };
    let floor_s = if baseline { 10.0 } else { 0.0 };
    Duration::from_secs_f64(
        loop_s.min(1e7) + floor_s + config.loop_.connect_timeout_ms as f64 / 1e3 + 10.0,
    )
}

/// Creates the run directory and writes the resolved configuration the processes read.
pub fn prepare(out: &Path, config: &Config) -> Result<(RunNames, PathBuf), LaunchError> {
    let names = RunNames::unique();
    let dir = run_directory(out, config, &names);
    std::fs::create_dir_all(&dir).map_err(|source| LaunchError::RunDirectory {
        path: dir.clone(),
        source,
    })?;
    let path = dir.join("config.toml");
    std::fs::write(&path, config.to_toml())
        .map_err(|source| LaunchError::Write { path, source })?;
    Ok((names, dir))
}

/// Why a process of the run could not be started. Its error chain reads as one sentence:
/// "cannot start the plant process: summary pipe: …".
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    #[error("cannot start the {name} process: {step}")]
    Start {
        name: &'static str,
        /// The step that failed: `output pipe`, `summary pipe`, `spawn`.
        step: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot prepare the run's domain for the external controller")]
    Domain(#[source] ipc::IpcSetupError),
}

/// Starts `anpid <name>`: the same executable, so the three processes are always of this very
/// build (the `anpid-<name>` binaries are the same code, for starting by hand).
fn spawn(name: &'static str, exe: &Path, dir: &Path, run_id: &str) -> Result<Spawned, SpawnError> {
    let mut command = Command::new(exe);
    command
        .arg(name)
        .arg("--config")
        .arg(dir.join("config.toml"))
        .args(["--run-id", run_id, "--out"])
        .arg(dir);
    // SAFETY: the closure runs in the child between fork and exec and only calls sigemptyset,
    // sigaddset and sigprocmask, which are async-signal-safe; it takes no lock and allocates
    // nothing.
    unsafe {
        command.pre_exec(|| {
            // A stop asked for before the process has its handler (a Ctrl-C right after `anpid
            // run` starts) waits, blocked, until `install_termination_handler` takes it, instead
            // of killing the process before it can write its summary. The mask survives exec.
            signals::block_termination_signals()
        });
    }
    spawn_command(name, command, dir)
}

/// The environment variables a foreign controller gets (also passed as arguments, see
/// [`external_controller_command`]).
pub mod external_env {
    /// The run id.
    pub const RUN_ID: &str = "ANPID_RUN_ID";
    /// The resolved configuration of the run (TOML).
    pub const CONFIG: &str = "ANPID_CONFIG";
    /// What every service name of the run starts with, `anpid/<run id>/`.
    pub const SERVICE_PREFIX: &str = "ANPID_SERVICE_PREFIX";
    /// The iceoryx2 `global.prefix` of the run's domain.
    pub const ICEORYX_PREFIX: &str = "ANPID_ICEORYX_PREFIX";
    /// The iceoryx2 `global.root-path` of the run's domain.
    pub const ICEORYX_ROOT: &str = "ANPID_ICEORYX_ROOT";
    /// The run directory.
    pub const RUN_DIR: &str = "ANPID_RUN_DIR";
}

/// The command that starts a foreign controller: `/bin/sh -c 'CMD "$@"'` with the run's
/// details appended as arguments (`--run-id ID --config PATH --service-prefix anpid/ID/
/// --iceoryx-prefix P --iceoryx-root DIR`) and in the environment ([`external_env`]).
pub fn external_controller_command(
    shell_command: &str,
    names: &RunNames,
    config_path: &Path,
    dir: &Path,
) -> Result<Command, SpawnError> {
    names.prepare_domain().map_err(SpawnError::Domain)?;
    let prefix = names.prefix().map_err(SpawnError::Domain)?;
    let root = names.iceoryx_root().map_err(SpawnError::Domain)?;
    let mut root_text = root.display().to_string();
    if !root_text.ends_with('/') {
        root_text.push('/');
    }
    let mut command = Command::new("/bin/sh");
    command
        .arg("-c")
        .arg(format!("{shell_command} \"$@\""))
        .arg("anpid-controller")
        .arg("--run-id")
        .arg(&names.run_id)
        .arg("--config")
        .arg(config_path)
        .arg("--service-prefix")
        .arg(names.service_prefix())
        .arg("--iceoryx-prefix")
        .arg(&prefix)
        .arg("--iceoryx-root")
        .arg(&root_text)
        .env(external_env::RUN_ID, &names.run_id)
        .env(external_env::CONFIG, config_path)
        .env(external_env::SERVICE_PREFIX, names.service_prefix())
        .env(external_env::ICEORYX_PREFIX, &prefix)
        .env(external_env::ICEORYX_ROOT, &root_text)
        .env(external_env::RUN_DIR, dir);
    Ok(command)
}

/// Starts the controller of a run served on a controller host (`anpid controller-host`): this
/// executable's `controller` process, or the foreign `controller_cmd`, on the run's local
/// services, its output in `controller.log` of `dir`.
pub fn spawn_remote_controller(
    names: &RunNames,
    dir: &Path,
    config_path: &Path,
    controller_cmd: Option<&str>,
) -> Result<Child, SpawnError> {
    let failed = |step: &'static str, source: std::io::Error| SpawnError::Start {
        name: "controller",
        step,
        source,
    };
    let mut command = match controller_cmd {
        Some(shell_command) => external_controller_command(shell_command, names, config_path, dir)?,
        None => {
            let exe = std::env::current_exe().map_err(|e| failed("spawn", e))?;
            let mut command = Command::new(exe);
            command
                .arg("controller")
                .arg("--config")
                .arg(config_path)
                .args(["--run-id", &names.run_id, "--out"])
                .arg(dir);
            command
        }
    };
    let log = File::create(dir.join("controller.log")).map_err(|e| failed("output pipe", e))?;
    let err = log.try_clone().map_err(|e| failed("output pipe", e))?;
    command
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .process_group(0);
    command.spawn().map_err(|e| failed("spawn", e))
}

/// Starts `command` as process `name` of the run: its own process group (a Ctrl-C reaches only
/// the launcher, and a signal to the group reaches a shell wrapper and its children
/// together), output to `<name>.log`, summary pipe on descriptor 3, SIGTERM when the launcher
/// dies.
pub(crate) fn spawn_command(
    name: &'static str,
    mut command: Command,
    dir: &Path,
) -> Result<Spawned, SpawnError> {
    let failed =
        |step: &'static str, source: std::io::Error| SpawnError::Start { name, step, source };
    let (output, output_writer) = std::io::pipe().map_err(|e| failed("output pipe", e))?;
    let (summary, summary_writer) = std::io::pipe().map_err(|e| failed("summary pipe", e))?;
    let stderr = output_writer
        .try_clone()
        .map_err(|e| failed("output pipe", e))?;
    let summary_fd = summary_writer.as_raw_fd();
    let launcher = std::process::id();
    command
        .env(process::SUMMARY_FD_VAR, SUMMARY_FD.to_string())
        .stdin(Stdio::null())
        // Their own process group: a Ctrl-C reaches only the launcher, which stops the run in
        // order (plant first) instead of every process at once.
        .process_group(0)
        .stdout(output_writer)
        .stderr(stderr);
    // SAFETY: the closure runs in the child between fork and exec and only makes
    // async-signal-safe calls (dup2, prctl, getppid, _exit; rustix's are raw syscalls); it
    // takes no lock and allocates nothing.
    unsafe {
        command.pre_exec(move || {
            // The summary pipe on a fixed descriptor (dup2 clears close-on-exec on it).
            // libc: rustix's dup2 needs the target as an OwnedFd, which descriptor 3 is not here.
            if libc::dup2(summary_fd, SUMMARY_FD) < 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The kernel sends SIGTERM to the child when the launcher dies...
            rustix::process::set_parent_process_death_signal(Some(Signal::TERM))?;
            // ...unless it died already, between fork and prctl.
            if Pid::as_raw(rustix::process::getppid()) as u32 != launcher {
                // libc: rustix has _exit only in its runtime module, which is not for programs
                // that have a libc.
                libc::_exit(1);
            }
            Ok(())
        });
    }
    let child = command.spawn().map_err(|e| failed("spawn", e))?;
    // The parent's copies of the write ends must close, or the pipes never reach EOF.
    drop(command);
    drop(summary_writer);
    set_nonblocking(&output).map_err(|e| failed("output pipe", e))?;
    set_nonblocking(&summary).map_err(|e| failed("summary pipe", e))?;
    Ok(Spawned {
        child,
        output,
        log: File::create(dir.join(format!("{name}.log"))).ok(),
        summary,
        summary_bytes: Vec::new(),
    })
}

fn signal(peer: &mut Peer, signal: Signal) {
    if let (None, Some(spawned)) = (peer.status, peer.child.as_ref()) {
        peer.stopped_by_launcher = true;
        signal_group(&spawned.child, signal);
    }
}

/// Signals the process group `child` leads (each child of the launcher leads its own): a
/// shell wrapper and everything it started.
pub(crate) fn signal_group(child: &Child, signal: Signal) {
    // kill(-pid, signal): the group is led by our own child (unreaped, or just reaped: a group
    // id is not reused while the group has members).
    let _ = rustix::process::kill_process_group(Pid::from_child(child), signal);
}

/// The plant's completed cycles, for a foreign controller's summary.
fn summaries_plant_cycles(dir: &Path, piped: &[u8]) -> u64 {
    read_summary::<crate::log::summaries::PlantSummary>(dir, "plant", piped)
        .map_or(0, |p| p.cycles_completed)
}

/// What the launcher knows of a foreign controller (it writes no summary of its own): its
/// command, its pid, and the plant's count of cycles, each of which it answered in lockstep.
fn external_summary(
    shell_command: &str,
    peer: Option<&Peer>,
    plant_cycles: u64,
) -> crate::log::summaries::ControllerSummary {
    let pid = peer
        .and_then(|p| p.child.as_ref())
        .map_or(0, |s| s.child.id());
    let status = peer.and_then(|p| p.status);
    crate::log::summaries::ControllerSummary {
        process: crate::log::summaries::ProcessInfo {
            pid,
            cpu: None,
            sched: "external".into(),
            mlockall: false,
            rt_steps: Vec::new(),
            rt_warnings: Vec::new(),
        },
        cycles_processed: plant_cycles,
        states_skipped: 0,
        non_finite_commands: 0,
        snapshots: Default::default(),
        interrupted: false,
        signal: status.and_then(|s| s.signal()),
        error: status.filter(|s| !s.success()).map(|s| {
            let output = if s.code().is_some() {
                " (its output is in controller.log)"
            } else {
                ""
            };
            format!(
                "the external controller `{shell_command}` {}{output}",
                exit_text(s)
            )
        }),
        external_command: Some(shell_command.to_owned()),
    }
}

/// How a process ended, as the end of a sentence about it: "exited with code 3", "was killed
/// by signal 9".
pub fn exit_text(status: std::process::ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exited with code {code}"),
        (None, Some(signal)) => format!("was killed by signal {signal}"),
        (None, None) => format!("ended as {status}"),
    }
}

/// A process's summary — from its pipe, else from its file — or why there is none.
fn read_summary<T: serde::de::DeserializeOwned>(
    dir: &Path,
    name: &str,
    piped: &[u8],
) -> Result<T, SummaryReadError> {
    if !piped.is_empty() {
        return serde_json::from_slice(piped).map_err(SummaryReadError::PipeUnreadable);
    }
    let path = dir.join(format!("{name}.json"));
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(SummaryReadError::Missing);
        }
        Err(source) => return Err(SummaryReadError::Read { path, source }),
    };
    serde_json::from_str(&text).map_err(|source| SummaryReadError::FileUnreadable { path, source })
}

/// Re-checks the run's log with the same analysis as `anpid report`: every verdict from the
/// stamps, every record accounted for, and the plant's counters against the stamps.
pub fn check_log(path: &Path, plant: Option<&crate::log::summaries::PlantSummary>) -> LogCheck {
    let unreadable = |why: String| LogCheck {
        cycles_logged: 0,
        lost_records: 0,
        verdicts_checked: 0,
        verdict_disagreements: 0,
        first_disagreement: None,
        counters_agree: None,
        counter_difference: None,
        recomputed: Default::default(),
        unreadable: Some(why),
        stalls: Vec::new(),
        clock_check: None,
    };
    let mut log = match crate::log::LogStream::open(path) {
        Ok(log) => log,
        Err(error) => return unreadable(process::error_chain(&error)),
    };
    let report = match analyse(&mut log, crate::log::CycleRange::ALL, &mut |_| Ok(())) {
        Ok(report) => report,
        // A run stopped before its first cycle has nothing to log: an empty log is its truth.
        Err(crate::analysis::log_report::ReportError::NoCycles { .. })
            if plant.is_some_and(|plant| plant.cycles_completed == 0) =>
        {
            return LogCheck {
                unreadable: None,
                ..unreadable(String::new())
            };
        }
        Err(error) => return unreadable(process::error_chain(&error)),
    };
    let recomputed = report.verdicts.recomputed;
    let (counters_agree, counter_difference) = match plant {
        Some(plant) if report.complete() => {
            let pairs = [
                (
                    "deadline misses",
                    plant.deadline_misses,
                    recomputed.deadline_misses,
                ),
                (
                    "late torques",
                    plant.late_torques,
                    recomputed.late_discarded,
                ),
                (
                    "late torques applied",
                    plant.late_applied,
                    recomputed.late_applied,
                ),
                (
                    "skipped ticks",
                    plant.skipped_ticks,
                    recomputed.skipped_ticks,
                ),
            ];
            let difference = pairs
                .iter()
                .find(|(_, a, b)| a != b)
                .map(|(what, a, b)| format!("{what}: plant {a}, stamps {b}"))
                .or_else(|| {
                    (!report.counters.agree).then(|| {
                        format!(
                            "the log's summary counters {:?} differ from its stamps {:?}",
                            report.counters.summary, report.counters.recomputed
                        )
                    })
                });
            (Some(difference.is_none()), difference)
        }
        _ => (None, None),
    };
    LogCheck {
        cycles_logged: report.channels[2].present,
        lost_records: report.lost_records,
        verdicts_checked: report.verdicts.checked,
        verdict_disagreements: report.verdicts.disagreements,
        first_disagreement: report.verdicts.first_disagreement.clone(),
        counters_agree,
        counter_difference,
        recomputed,
        unreadable: None,
        stalls: report.stalls,
        clock_check: report.clock_check,
    }
}

/// Runs `config` as three processes in `dir` (from [`prepare`]) and returns the report, also
/// written to `dir/report.json`. The caller installs the termination handler first
/// ([`signals::install_termination_handler`]) so that a Ctrl-C stops the run in order.
pub fn run(
    config: &Config,
    names: &RunNames,
    dir: &Path,
    observer: &mut dyn LaunchObserver,
) -> Result<RunReport, LaunchError> {
    let exe = std::env::current_exe().map_err(LaunchError::Executable)?;
    let machine = MachineSampler::start();
    let system = crate::analysis::run_report::RtSystem::read();
    let mut errors = Vec::new();
    let mut launcher_failed = false;
    let mut peers: Vec<Peer> = Vec::new();
    // A controller on another host: this executable's end of the link runs in the
    // controller's place, as a foreign controller does (it reads `[run.remote]`).
    let link_command = config.run.remote.as_ref().map(|_| {
        format!(
            "exec '{}' link-workstation",
            exe.display().to_string().replace('\'', "'\\''")
        )
    });
    let external = link_command
        .as_deref()
        .or(config.run.controller_cmd.as_deref());
    for name in PROCESSES {
        let spawned = match (name, external) {
            ("controller", Some(shell_command)) => {
                external_controller_command(shell_command, names, &dir.join("config.toml"), dir)
                    .and_then(|command| spawn_command(name, command, dir))
            }
            _ => spawn(name, &exe, dir, &names.run_id),
        };
        let child = match spawned {
            Ok(child) => Some(child),
            Err(why) => {
                errors.push(process::error_chain(&why));
                launcher_failed = true;
                None
            }
        };
        peers.push(Peer {
            name,
            child,
            status: None,
            stopped_by_launcher: false,
        });
    }

    let paced_s = if config.loop_.paced {
        config.cycles() as f64 * config.run.ts_s
    } else {
        config.cycles() as f64 * 1e-4
    };
    const LOGGER_AHEAD_GRACE: Duration = Duration::from_secs(5);
    let give_up = Duration::from_secs_f64(
        paced_s * 2.0 + config.loop_.connect_timeout_ms as f64 / 1e3 + 30.0,
    );
    let started = Instant::now();
    let mut stopping_since: Option<Instant> = None;
    let mut rest_told_to_stop = false;
    let mut logger_ended_at: Option<Instant> = None;
    let mut last_progress = Instant::now();
    while peers
        .iter()
        .any(|p| p.child.is_some() && p.status.is_none())
    {
        for peer in peers.iter_mut().filter(|p| p.status.is_none()) {
            if let Some(spawned) = peer.child.as_mut() {
                spawned.drain();
                if let Ok(Some(status)) = spawned.child.try_wait() {
                    peer.status = Some(status);
                    if peer.name == "controller" && external.is_some() {
                        // What a shell wrapper left running goes with it.
                        signal_group(&spawned.child, Signal::TERM);
                    }
                }
            }
        }
        // A failed process ends the run; so does a logger that ended well before the plant (it
        // ends after the plant's end marker, so the plant is normally exiting by then: allow it
        // LOGGER_AHEAD_GRACE to finish on a loaded machine).
        let failed = peers
            .iter()
            .any(|p| p.status.is_some_and(|status| !status.success()));
        if logger_ended_at.is_none()
            && peers
                .iter()
                .any(|p| p.name == "logger" && p.status.is_some())
        {
            logger_ended_at = Some(Instant::now());
        }
        let logger_far_ahead = logger_ended_at.is_some_and(|at| at.elapsed() >= LOGGER_AHEAD_GRACE);
        let one_ended_early = (failed || logger_far_ahead) && peers[0].status.is_none();
        let interrupted = signals::termination_requested();
        // A plant killed by a signal sent no end marker, and a run interrupted has no use for
        // the wait: once the plant is gone, the others are told to finish at once (the logger
        // still drains what the plant sent before it stops).
        let plant_gone_for_good = peers[0].status.is_some_and(|status| {
            use std::os::unix::process::ExitStatusExt as _;
            status.signal().is_some() || interrupted
        });
        if plant_gone_for_good && !rest_told_to_stop {
            rest_told_to_stop = true;
            for peer in peers.iter_mut().skip(1) {
                signal(peer, Signal::TERM);
            }
            stopping_since.get_or_insert_with(Instant::now);
        }
        let overdue = started.elapsed() >= give_up;
        if (one_ended_early || interrupted || overdue || launcher_failed)
            && stopping_since.is_none()
        {
            if overdue {
                errors.push(format!(
                    "the run did not finish within {:.0} s",
                    give_up.as_secs_f64()
                ));
                launcher_failed = true;
            }
            signal(&mut peers[0], Signal::TERM);
            stopping_since = Some(Instant::now());
        }
        let stopping_for = stopping_since.map(|since| since.elapsed());
        if stopping_for.is_some_and(|t| t >= Duration::from_secs(2)) {
            for peer in &mut peers {
                signal(peer, Signal::TERM);
            }
        }
        if stopping_for.is_some_and(|t| t >= Duration::from_secs(5)) {
            for peer in &mut peers {
                signal(peer, Signal::KILL);
            }
        }
        if last_progress.elapsed() >= Duration::from_millis(200) {
            last_progress = Instant::now();
            observer.running(names, config.cycles());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    // Every process is reaped: nothing of this run's domain is alive any more.
    if let Err(error) = ipc::remove_run_leftovers(names) {
        errors.push(format!(
            "cleaning up shared memory: {}",
            process::error_chain(&error)
        ));
    }
    let mut piped: BTreeMap<&str, Vec<u8>> = BTreeMap::new();
    for peer in &mut peers {
        if let Some(spawned) = peer.child.as_mut() {
            spawned.drain();
            piped.insert(peer.name, std::mem::take(&mut spawned.summary_bytes));
        }
    }
    // A process output file left empty (a full disk, a process that never started) holds
    // nothing to read: it goes, so that the run directory has no empty files.
    for peer in &peers {
        let path = dir.join(format!("{}.log", peer.name));
        if std::fs::metadata(&path).is_ok_and(|m| m.len() == 0) {
            let _ = std::fs::remove_file(&path);
        }
    }
    let summary_of = |name: &str| piped.get(name).map_or(&[][..], Vec::as_slice);
    let summaries = Summaries {
        plant: read_summary(dir, "plant", summary_of("plant")),
        controller: match external {
            // A controller served by the library ([`crate::process::controller::serve`]) pipes
            // its own summary; the launcher's view stands in for any other.
            Some(shell_command) => Ok(serde_json::from_slice::<
                crate::log::summaries::ControllerSummary,
            >(summary_of("controller"))
            .map(|mut summary| {
                summary.external_command = Some(shell_command.to_owned());
                summary
            })
            .unwrap_or_else(|_| {
                external_summary(
                    shell_command,
                    peers.iter().find(|p| p.name == "controller"),
                    summaries_plant_cycles(dir, summary_of("plant")),
                )
            })),
            None => read_summary(dir, "controller", summary_of("controller")),
        },
        logger: read_summary(dir, "logger", summary_of("logger")),
    };
    let exits: BTreeMap<String, ProcessExit> = peers
        .iter()
        .filter_map(|peer| {
            peer.status.map(|status| {
                (
                    peer.name.to_owned(),
                    ProcessExit {
                        code: status.code(),
                        signal: status.signal(),
                        stopped_by_launcher: peer.stopped_by_launcher,
                    },
                )
            })
        })
        .collect();
    let log_check = check_log(&dir.join("run.mcap"), summaries.plant.as_ref().ok());
    let report = RunReport::assemble(RunEnd {
        run_id: &names.run_id,
        config,
        summaries: &summaries,
        exits,
        launcher_signal: termination_signal(),
        log_check: Some(log_check),
        machine: machine.finish(),
        errors,
        launcher_failed,
        system,
    });
    Ok(report)
}

/// Writes `dir/report.json`. Separate from [`run`] so that the caller can show the report first:
/// on a full disk the report still reaches the user.
pub fn write_report(dir: &Path, report: &RunReport) -> Result<(), LaunchError> {
    let path = dir.join("report.json");
    let text = serde_json::to_string_pretty(report).map_err(|e| LaunchError::Write {
        path: path.clone(),
        source: std::io::Error::other(e),
    })?;
    process::write_whole_file(&path, text.as_bytes())
        .map_err(|source| LaunchError::Write { path, source })
}
