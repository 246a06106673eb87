//! Load during a measurement: a real `stress-ng` beside the loop (or the floor measurement),
//! started before the first tick and stopped and reaped after the last one.
//!
//! A load is named by a [`LoadSpec`]: a preset, or raw stress-ng options. Presets pin their
//! workers by *role*: the **RT core** is the plant's CPU (`rt.plant.cpu`, which the controller
//! shares in the shipped configurations), the **non-RT core** is the logger's CPU
//! (`rt.logger.cpu`; when it is unset or the same as the plant's, the first other CPU this
//! process may use). On the project's 2-vCPU VM that is CPU 0 and CPU 1:
//!
//! | preset | RT core (plant + controller) | non-RT core (logger) | what it shows |
//! |---|---|---|---|
//! | `cpu` | `--cpu 1` | `--cpu 1` | a busy neighbour on every core: the FIFO threads preempt it, but it owns the caches between their wake-ups |
//! | `memory` | — | `--vm 1 --vm-bytes 256M --vm-keep --cache 1` | memory bandwidth and last-level cache taken from the other core; no CPU time taken from the RT core |
//! | `io` | — | `--hdd 1 --hdd-bytes 64M --hdd-opts direct` | direct (unbuffered) disk writes beside the logger, on the same file system as the run's log |
//! | `scheduler` | `--switch 1 --mq 1` | `--switch 1 --mq 1` | context switches, wake-ups and POSIX message queues on both cores (run-queue, timer and IPI traffic the loop's wake-ups share) |
//! | `all` | `cpu` + `scheduler` | `cpu` + `memory` + `io` + `scheduler` | everything at once |
//!
//! Each core's workers are one stress-ng instance with `--taskset CPU`; all instances share one
//! process group. `stress-ng:OPTIONS` runs one instance with exactly those options, unpinned
//! unless they say `--taskset`. Every instance also gets `--timeout` (a safety net: a launcher
//! killed with SIGKILL cannot stop it) and `--temp-path` (its files go into the run's scratch
//! directory, never the working directory).
//!
//! [`LoadGuard`] owns the instances: dropping it (also on an error or a panic) sends SIGTERM to
//! the process group, escalates to SIGKILL after [`STOP_GRACE`], and reaps every member. The
//! instances get SIGTERM from the kernel if the launcher dies first (`PR_SET_PDEATHSIG`).

use std::fmt;
use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::str::FromStr;
use std::time::{Duration, Instant};

use rustix::process::{Pid, Signal, WaitOptions};
use serde::{Deserialize, Serialize};

/// The load generator's executable, looked up on `PATH`.
pub const STRESS_NG: &str = "stress-ng";
/// The prefix of a raw [`LoadSpec`].
pub const RAW_PREFIX: &str = "stress-ng:";
/// How long the instances get to stop after SIGTERM before SIGKILL.
pub const STOP_GRACE: Duration = Duration::from_secs(5);
/// How long an instance may take to start its first worker.
pub const START_TIMEOUT: Duration = Duration::from_secs(10);
/// Settling time after every instance has a worker, before the measurement starts.
const SETTLE: Duration = Duration::from_millis(300);
/// The `load.json` a launcher writes beside the run's files for the logger process.
pub const RUN_DIR_FILE: &str = "load.json";

/// A load preset; see the module documentation for what each puts on which core.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    Cpu,
    Memory,
    Io,
    Scheduler,
    All,
}

const CPU_WORKERS: &[&str] = &["--cpu", "1"];
const MEMORY_WORKERS: &[&str] = &[
    "--vm",
    "1",
    "--vm-bytes",
    "256M",
    "--vm-keep",
    "--cache",
    "1",
];
/// O_DIRECT: the writes load the disk without piling up dirty pages, whose writeback stalled every
/// file creation on the machine (iceoryx2's start-up included) for minutes on the project VM.
const IO_WORKERS: &[&str] = &["--hdd", "1", "--hdd-bytes", "64M", "--hdd-opts", "direct"];
const SCHEDULER_WORKERS: &[&str] = &["--switch", "1", "--mq", "1"];

impl Preset {
    pub const ALL: [Preset; 5] = [
        Preset::Cpu,
        Preset::Memory,
        Preset::Io,
        Preset::Scheduler,
        Preset::All,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Cpu => "cpu",
            Preset::Memory => "memory",
            Preset::Io => "io",
            Preset::Scheduler => "scheduler",
            Preset::All => "all",
        }
    }

    /// The stress-ng options of each core role; a role without options gets no instance.
    fn workers(self, role: CoreRole) -> Vec<&'static str> {
        let groups: &[&[&str]] = match (self, role) {
            (Preset::Cpu, _) => &[CPU_WORKERS],
            (Preset::Memory, CoreRole::NonRt) => &[MEMORY_WORKERS],
            (Preset::Io, CoreRole::NonRt) => &[IO_WORKERS],
            (Preset::Memory | Preset::Io, _) => &[],
            (Preset::Scheduler, _) => &[SCHEDULER_WORKERS],
            (Preset::All, CoreRole::NonRt) => {
                &[CPU_WORKERS, MEMORY_WORKERS, IO_WORKERS, SCHEDULER_WORKERS]
            }
            (Preset::All, _) => &[CPU_WORKERS, SCHEDULER_WORKERS],
        };
        groups
            .iter()
            .flat_map(|group| group.iter().copied())
            .collect()
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Which core an instance loads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CoreRole {
    /// The plant's (and controller's) CPU.
    Rt,
    /// The logger's CPU.
    NonRt,
    /// Raw options, or a process without pinning: wherever the scheduler puts it.
    Unpinned,
}

/// What `--stress` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LoadSpec {
    Preset(Preset),
    /// stress-ng options, split at whitespace (no shell quoting).
    Raw(Vec<String>),
}

/// Why a `--stress` value is not a load.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LoadSpecError {
    #[error("`{0}` is not a load preset (cpu, memory, io, scheduler, all) nor `stress-ng:OPTIONS`")]
    UnknownPreset(String),
    #[error("`stress-ng:` needs options after the colon, e.g. `stress-ng:--cpu 1 --cpu-load 50`")]
    EmptyRaw,
}

impl FromStr for LoadSpec {
    type Err = LoadSpecError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let text = text.trim();
        if let Some(raw) = text.strip_prefix(RAW_PREFIX) {
            let options: Vec<String> = raw.split_whitespace().map(str::to_owned).collect();
            if options.is_empty() {
                return Err(LoadSpecError::EmptyRaw);
            }
            return Ok(LoadSpec::Raw(options));
        }
        Preset::ALL
            .into_iter()
            .find(|preset| preset.name() == text)
            .map(LoadSpec::Preset)
            .ok_or_else(|| LoadSpecError::UnknownPreset(text.to_owned()))
    }
}

impl fmt::Display for LoadSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LoadSpec::Preset(preset) => write!(f, "{preset}"),
            LoadSpec::Raw(options) => write!(f, "{RAW_PREFIX}{}", options.join(" ")),
        }
    }
}

/// The CPUs behind the two roles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CorePlacement {
    pub rt_cpu: Option<usize>,
    pub non_rt_cpu: Option<usize>,
}

impl CorePlacement {
    /// The roles from the plant's and the logger's pinning. An unpinned plant leaves both roles
    /// unpinned; a logger that is unpinned or shares the plant's CPU gets the first other CPU
    /// in `allowed` (the same CPU on a one-CPU machine).
    pub fn from_pinning(plant: Option<usize>, logger: Option<usize>, allowed: &[usize]) -> Self {
        let Some(rt_cpu) = plant else {
            return Self {
                rt_cpu: None,
                non_rt_cpu: None,
            };
        };
        let non_rt_cpu = logger
            .filter(|&cpu| cpu != rt_cpu)
            .or_else(|| allowed.iter().copied().find(|&cpu| cpu != rt_cpu))
            .unwrap_or(rt_cpu);
        Self {
            rt_cpu: Some(rt_cpu),
            non_rt_cpu: Some(non_rt_cpu),
        }
    }

    /// [`Self::from_pinning`] with the CPUs this process may use.
    pub fn for_this_machine(plant: Option<usize>, logger: Option<usize>) -> Self {
        let allowed: Vec<usize> = core_affinity::get_core_ids()
            .unwrap_or_default()
            .into_iter()
            .map(|core| core.id)
            .collect();
        Self::from_pinning(plant, logger, &allowed)
    }
}

/// One stress-ng instance to run: its role, CPU and options (without the scratch and timeout
/// options [`LoadGuard::start`] adds).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlannedInstance {
    pub role: CoreRole,
    pub cpu: Option<usize>,
    pub options: Vec<String>,
}

/// The instances `spec` runs with `placement`.
pub fn plan(spec: &LoadSpec, placement: &CorePlacement) -> Vec<PlannedInstance> {
    match spec {
        LoadSpec::Raw(options) => vec![PlannedInstance {
            role: CoreRole::Unpinned,
            cpu: None,
            options: options.clone(),
        }],
        LoadSpec::Preset(preset) => {
            let roles = match (placement.rt_cpu, placement.non_rt_cpu) {
                (Some(rt), Some(non_rt)) => {
                    vec![(CoreRole::Rt, Some(rt)), (CoreRole::NonRt, Some(non_rt))]
                }
                // Unpinned: both roles' workers in one unpinned instance.
                _ => vec![(CoreRole::Unpinned, None)],
            };
            roles
                .into_iter()
                .filter_map(|(role, cpu)| {
                    let workers = match role {
                        CoreRole::Unpinned => {
                            let mut all = preset.workers(CoreRole::Rt);
                            all.extend(preset.workers(CoreRole::NonRt));
                            all
                        }
                        role => preset.workers(role),
                    };
                    if workers.is_empty() {
                        return None;
                    }
                    let mut options = Vec::new();
                    if let Some(cpu) = cpu {
                        options.extend(["--taskset".to_owned(), cpu.to_string()]);
                    }
                    options.extend(workers.into_iter().map(str::to_owned));
                    Some(PlannedInstance { role, cpu, options })
                })
                .collect()
        }
    }
}

/// One running instance, as recorded in `report.json` and the log's `load` metadata.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoadInstance {
    pub role: CoreRole,
    pub cpu: Option<usize>,
    /// The exact command line, shell-quoted where needed.
    pub command_line: String,
}

/// What ran beside the measurement.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoadDescription {
    /// The `--stress` value.
    pub spec: String,
    pub generator: String,
    /// `stress-ng --version`'s version number, e.g. `0.15.06`.
    pub version: String,
    pub instances: Vec<LoadInstance>,
}

impl LoadDescription {
    /// The `load` metadata record of an MCAP log: flat string pairs.
    pub fn to_metadata(&self) -> std::collections::BTreeMap<String, String> {
        let mut map = std::collections::BTreeMap::from([
            ("spec".to_owned(), self.spec.clone()),
            ("generator".to_owned(), self.generator.clone()),
            ("version".to_owned(), self.version.clone()),
            ("instances".to_owned(), self.instances.len().to_string()),
        ]);
        for (index, instance) in self.instances.iter().enumerate() {
            let role = serde_json::to_value(instance.role)
                .ok()
                .and_then(|value| value.as_str().map(str::to_owned))
                .unwrap_or_default();
            map.insert(format!("instance.{index}.role"), role);
            map.insert(
                format!("instance.{index}.cpu"),
                instance
                    .cpu
                    .map_or_else(|| "unpinned".to_owned(), |cpu| cpu.to_string()),
            );
            map.insert(
                format!("instance.{index}.command_line"),
                instance.command_line.clone(),
            );
        }
        map
    }
}

/// A load after it was stopped: what ran and whether it lasted the whole measurement.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoadRecord {
    #[serde(flatten)]
    pub description: LoadDescription,
    /// True when every instance was still running when the measurement ended.
    pub lasted: bool,
    /// Why not, per instance that ended early.
    pub ended_early: Vec<String>,
    /// Members of the process group that needed SIGKILL after [`STOP_GRACE`].
    pub killed: bool,
}

/// Why a load could not be started.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(
        "{STRESS_NG} is not installed (no `{STRESS_NG}` on PATH); --stress needs it, e.g. \
         `apt-get install stress-ng`"
    )]
    NotInstalled(#[source] std::io::Error),
    #[error("cannot run `{command}`")]
    Run {
        command: String,
        #[source]
        source: std::io::Error,
    },
    #[error("stress-ng rejected `{command}`: {message}")]
    Rejected { command: String, message: String },
    #[error("cannot prepare the scratch directory {path}")]
    Scratch {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("`{command}` exited at start-up ({status}); its output is in {log}")]
    ExitedAtStart {
        command: String,
        status: String,
        log: PathBuf,
    },
    #[error("`{command}` started no worker within {timeout_s} s")]
    NoWorkers { command: String, timeout_s: u64 },
}

impl LoadError {
    /// True for a spec the machine cannot run at all (missing tool, options stress-ng refuses):
    /// bad input, reported before anything ran.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            LoadError::NotInstalled(_) | LoadError::Rejected { .. }
        )
    }
}

/// Where a load keeps its files and how long it may live.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Parent of the scratch directory (`stress-ng-tmp`, removed at the stop) and of the log
    /// file `stress-ng.log` (kept).
    pub dir: PathBuf,
    /// stress-ng's own `--timeout`: the load ends by itself after this even if nobody stops it.
    pub safety_timeout: Duration,
}

/// A `--timeout` that outlasts a measurement of `planned` by a wide margin.
pub fn safety_timeout_for(planned: Duration) -> Duration {
    planned * 2 + Duration::from_secs(120)
}

fn shell_quote(arg: &str) -> String {
    let plain = !arg.is_empty()
        && arg
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./:=,+%@".contains(c));
    if plain {
        arg.to_owned()
    } else {
        format!("'{}'", arg.replace('\'', r"'\''"))
    }
}

/// A command line as one string, quoted for a POSIX shell where needed.
pub fn command_line(program: &str, args: &[String]) -> String {
    std::iter::once(program.to_owned())
        .chain(args.iter().map(|arg| shell_quote(arg)))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The version number from `stress-ng --version` (`stress-ng, version 0.15.06 (gcc …)`).
pub fn parse_version(output: &str) -> Option<String> {
    let rest = output.split("version").nth(1)?;
    rest.split_whitespace().next().map(str::to_owned)
}

/// `stress-ng --version`: the installed version, or [`LoadError::NotInstalled`].
pub fn stress_ng_version() -> Result<String, LoadError> {
    let output = Command::new(STRESS_NG)
        .arg("--version")
        .stdin(Stdio::null())
        .output()
        .map_err(|source| match source.kind() {
            std::io::ErrorKind::NotFound => LoadError::NotInstalled(source),
            _ => LoadError::Run {
                command: format!("{STRESS_NG} --version"),
                source,
            },
        })?;
    let text = String::from_utf8_lossy(&output.stdout);
    Ok(parse_version(&text).unwrap_or_else(|| text.trim().to_owned()))
}

/// Checks that stress-ng is installed and accepts every instance's options (`--dry-run`), so a
/// bad spec is rejected before anything runs. Returns the version.
pub fn probe(instances: &[PlannedInstance]) -> Result<String, LoadError> {
    let version = stress_ng_version()?;
    for instance in instances {
        let mut args = vec!["--dry-run".to_owned()];
        args.extend(instance.options.iter().cloned());
        let command = command_line(STRESS_NG, &args);
        let output = Command::new(STRESS_NG)
            .args(&args)
            .stdin(Stdio::null())
            .output()
            .map_err(|source| LoadError::Run {
                command: command.clone(),
                source,
            })?;
        if !output.status.success() {
            let mut message = String::from_utf8_lossy(&output.stderr).trim().to_owned();
            if message.is_empty() {
                message = String::from_utf8_lossy(&output.stdout).trim().to_owned();
            }
            return Err(LoadError::Rejected {
                command: command_line(STRESS_NG, &instance.options),
                message: message
                    .lines()
                    .next()
                    .unwrap_or("it exited with an error")
                    .to_owned(),
            });
        }
    }
    Ok(version)
}

/// The running load. Dropping it stops and reaps every stress-ng process it started.
#[derive(Debug)]
pub struct LoadGuard {
    description: LoadDescription,
    children: Vec<Child>,
    process_group: i32,
    scratch: PathBuf,
    stopped: bool,
}

impl LoadGuard {
    /// Probes stress-ng, starts one instance per [`plan`] entry in one new process group, and
    /// returns once every instance runs a worker (plus a short settling time).
    pub fn start(
        spec: &LoadSpec,
        placement: &CorePlacement,
        options: &LoadOptions,
    ) -> Result<Self, LoadError> {
        let instances = plan(spec, placement);
        let version = probe(&instances)?;
        let scratch = options.dir.join("stress-ng-tmp");
        std::fs::create_dir_all(&scratch).map_err(|source| LoadError::Scratch {
            path: scratch.clone(),
            source,
        })?;
        let log_path = options.dir.join("stress-ng.log");
        let log = File::options()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(|source| LoadError::Scratch {
                path: log_path.clone(),
                source,
            })?;
        become_subreaper();
        let mut guard = LoadGuard {
            description: LoadDescription {
                spec: spec.to_string(),
                generator: STRESS_NG.to_owned(),
                version,
                instances: Vec::new(),
            },
            children: Vec::new(),
            process_group: 0,
            scratch: scratch.clone(),
            stopped: false,
        };
        let timeout_s = options.safety_timeout.as_secs().max(1);
        for instance in &instances {
            // Ours first, so that a raw spec's own --timeout or --temp-path wins.
            let mut args = vec![
                "--timeout".to_owned(),
                format!("{timeout_s}s"),
                "--temp-path".to_owned(),
                scratch.display().to_string(),
            ];
            args.extend(instance.options.iter().cloned());
            let command = command_line(STRESS_NG, &args);
            let mut builder = Command::new(STRESS_NG);
            builder
                .args(&args)
                .stdin(Stdio::null())
                .stdout(log.try_clone().map_err(|source| LoadError::Scratch {
                    path: log_path.clone(),
                    source,
                })?)
                .stderr(log.try_clone().map_err(|source| LoadError::Scratch {
                    path: log_path.clone(),
                    source,
                })?)
                // One group for every instance: the first one's pid names it.
                .process_group(guard.process_group);
            // SAFETY: the closure runs in the forked child before exec and only makes two
            // async-signal-safe syscalls on the calling process (rustix's is a raw syscall),
            // touching no shared memory.
            unsafe {
                builder.pre_exec(|| {
                    // A load never inherits the launcher's real-time priority (the baseline
                    // takes SCHED_FIFO in-process): it would starve everything else.
                    // libc: rustix has no sched_setscheduler.
                    let param: libc::sched_param = std::mem::zeroed();
                    libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
                    // If the launcher dies without stopping the load, stress-ng stops too.
                    let _ = rustix::process::set_parent_process_death_signal(Some(Signal::TERM));
                    Ok(())
                });
            }
            let child = builder.spawn().map_err(|source| LoadError::Run {
                command: command.clone(),
                source,
            })?;
            if guard.process_group == 0 {
                guard.process_group = child.id() as i32;
            }
            guard.children.push(child);
            guard.description.instances.push(LoadInstance {
                role: instance.role,
                cpu: instance.cpu,
                command_line: command,
            });
        }
        guard.wait_for_workers(&log_path)?;
        std::thread::sleep(SETTLE);
        Ok(guard)
    }

    fn wait_for_workers(&mut self, log_path: &Path) -> Result<(), LoadError> {
        let started = Instant::now();
        loop {
            let mut all_working = true;
            for (child, instance) in self.children.iter_mut().zip(&self.description.instances) {
                if let Ok(Some(status)) = child.try_wait() {
                    return Err(LoadError::ExitedAtStart {
                        command: instance.command_line.clone(),
                        status: status.to_string(),
                        log: log_path.to_owned(),
                    });
                }
                all_working &= !children_of(child.id()).is_empty();
            }
            if all_working {
                return Ok(());
            }
            if started.elapsed() > START_TIMEOUT {
                let waiting = self
                    .children
                    .iter()
                    .zip(&self.description.instances)
                    .find(|(child, _)| children_of(child.id()).is_empty())
                    .map(|(_, instance)| instance.command_line.clone())
                    .unwrap_or_default();
                return Err(LoadError::NoWorkers {
                    command: waiting,
                    timeout_s: START_TIMEOUT.as_secs(),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    pub fn description(&self) -> &LoadDescription {
        &self.description
    }

    /// The process group of every stress-ng process of this load.
    pub fn process_group(&self) -> i32 {
        self.process_group
    }

    /// Stops the load and says whether it ran for the whole measurement.
    pub fn stop(mut self) -> LoadRecord {
        let ended_early: Vec<String> = self
            .children
            .iter_mut()
            .zip(&self.description.instances)
            .filter_map(|(child, instance)| match child.try_wait() {
                Ok(Some(status)) => Some(format!(
                    "`{}` ended during the measurement ({status})",
                    instance.command_line
                )),
                _ => None,
            })
            .collect();
        let killed = self.terminate();
        LoadRecord {
            description: self.description.clone(),
            lasted: ended_early.is_empty(),
            ended_early,
            killed,
        }
    }

    /// SIGTERM to the group, SIGKILL after the grace period, every member reaped, scratch
    /// removed. Returns whether SIGKILL was needed.
    fn terminate(&mut self) -> bool {
        if self.stopped {
            return false;
        }
        self.stopped = true;
        let mut killed = false;
        if self.process_group > 0 {
            signal_group(self.process_group, Signal::TERM);
            if !self.reap_group(STOP_GRACE) {
                killed = true;
                signal_group(self.process_group, Signal::KILL);
                self.reap_group(STOP_GRACE);
            }
        }
        let _ = std::fs::remove_dir_all(&self.scratch);
        killed
    }

    /// Waits until no member of the group is left, reaping our children and (as subreaper)
    /// orphaned workers. False if some are still there after `limit`.
    fn reap_group(&mut self, limit: Duration) -> bool {
        let started = Instant::now();
        loop {
            for child in &mut self.children {
                let _ = child.try_wait();
            }
            // waitpid(-group, WNOHANG): only children of this process, none waited for.
            if let Some(group) = Pid::from_raw(self.process_group) {
                while let Ok(Some(_)) = rustix::process::waitpgid(group, WaitOptions::NOHANG) {}
            }
            if !group_exists(self.process_group) {
                return true;
            }
            if started.elapsed() > limit {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for LoadGuard {
    fn drop(&mut self) {
        self.terminate();
    }
}

/// `kill(-group, signal)`: the group this guard created, which holds only stress-ng processes.
fn signal_group(group: i32, signal: Signal) {
    if let Some(group) = Pid::from_raw(group) {
        let _ = rustix::process::kill_process_group(group, signal);
    }
}

/// True while any process (zombies included) is in `group` (> 0; anything else names no group).
pub fn group_exists(group: i32) -> bool {
    let Some(group) = Pid::from_raw(group.max(0)) else {
        return false;
    };
    // kill(-group, 0) only checks for existence and permission.
    rustix::process::test_kill_process_group(group) != Err(rustix::io::Errno::SRCH)
}

/// Orphaned stress-ng workers are re-parented to this process rather than to init, so that
/// [`LoadGuard`] can reap them after a SIGKILL.
fn become_subreaper() {
    // prctl(PR_SET_CHILD_SUBREAPER, 1): rustix takes the flag as an optional pid, 1 for "on".
    let _ = rustix::process::set_child_subreaper(Some(Pid::INIT));
}

/// `(pid, parent pid, process group, command name)` of one `/proc/<pid>/stat`.
pub fn parse_proc_stat(text: &str) -> Option<(u32, u32, i32, String)> {
    let pid = text.split_whitespace().next()?.parse().ok()?;
    // The command name is in parentheses and may itself contain spaces or parentheses.
    let open = text.find('(')?;
    let close = text.rfind(')')?;
    let name = text.get(open + 1..close)?.to_owned();
    let mut rest = text.get(close + 1..)?.split_whitespace();
    let _state = rest.next()?;
    let parent = rest.next()?.parse().ok()?;
    let group = rest.next()?.parse().ok()?;
    Some((pid, parent, group, name))
}

/// Every process as `(pid, parent pid, process group, command name)`, from `/proc`.
pub fn processes() -> Vec<(u32, u32, i32, String)> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .filter_map(Result::ok)
        .filter(|entry| {
            entry
                .file_name()
                .to_string_lossy()
                .bytes()
                .all(|b| b.is_ascii_digit())
        })
        .filter_map(|entry| std::fs::read_to_string(entry.path().join("stat")).ok())
        .filter_map(|text| parse_proc_stat(&text))
        .collect()
}

fn children_of(parent: u32) -> Vec<u32> {
    processes()
        .into_iter()
        .filter(|&(_, ppid, _, _)| ppid == parent)
        .map(|(pid, ..)| pid)
        .collect()
}

/// Writes `description` as `dir/load.json`, where the logger process finds it.
pub fn write_run_description(dir: &Path, description: &LoadDescription) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(description).map_err(std::io::Error::other)?;
    std::fs::write(dir.join(RUN_DIR_FILE), text)
}

/// The `load` metadata record for a log written into `dir`: from `dir/load.json` when a
/// launcher ran a load beside the run, else empty (the writer then writes no record).
pub fn run_metadata(dir: Option<&Path>) -> std::collections::BTreeMap<String, String> {
    dir.and_then(|dir| std::fs::read_to_string(dir.join(RUN_DIR_FILE)).ok())
        .and_then(|text| serde_json::from_str::<LoadDescription>(&text).ok())
        .map(|description| description.to_metadata())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_print_back() {
        for preset in Preset::ALL {
            let spec: LoadSpec = preset.name().parse().expect("preset parses");
            assert_eq!(spec, LoadSpec::Preset(preset));
            assert_eq!(spec.to_string(), preset.name());
        }
        let raw: LoadSpec = "stress-ng:--cpu 1  --cpu-load 50".parse().expect("raw");
        assert_eq!(
            raw,
            LoadSpec::Raw(vec![
                "--cpu".into(),
                "1".into(),
                "--cpu-load".into(),
                "50".into()
            ])
        );
        assert_eq!(raw.to_string(), "stress-ng:--cpu 1 --cpu-load 50");
        assert_eq!(
            "stress-ng:  ".parse::<LoadSpec>(),
            Err(LoadSpecError::EmptyRaw)
        );
        let error = "cpus".parse::<LoadSpec>().expect_err("typo");
        assert!(error.to_string().contains("`cpus`"), "{error}");
    }

    #[test]
    fn placement_follows_the_plant_and_the_logger() {
        let two = [0, 1];
        assert_eq!(
            CorePlacement::from_pinning(Some(0), Some(1), &two),
            CorePlacement {
                rt_cpu: Some(0),
                non_rt_cpu: Some(1)
            }
        );
        // A logger on the plant's CPU or unpinned: the other core is the first other one.
        for logger in [Some(0), None] {
            assert_eq!(
                CorePlacement::from_pinning(Some(0), logger, &two).non_rt_cpu,
                Some(1)
            );
        }
        assert_eq!(
            CorePlacement::from_pinning(Some(0), None, &[0]).non_rt_cpu,
            Some(0)
        );
        assert_eq!(
            CorePlacement::from_pinning(None, Some(1), &two),
            CorePlacement {
                rt_cpu: None,
                non_rt_cpu: None
            }
        );
    }

    #[test]
    fn presets_pin_each_role_to_its_core() {
        let placement = CorePlacement {
            rt_cpu: Some(0),
            non_rt_cpu: Some(1),
        };
        let options = |spec: &str| -> Vec<(CoreRole, String)> {
            plan(&spec.parse().unwrap(), &placement)
                .into_iter()
                .map(|instance| (instance.role, instance.options.join(" ")))
                .collect()
        };
        assert_eq!(
            options("cpu"),
            vec![
                (CoreRole::Rt, "--taskset 0 --cpu 1".to_owned()),
                (CoreRole::NonRt, "--taskset 1 --cpu 1".to_owned())
            ]
        );
        assert_eq!(
            options("io"),
            vec![(
                CoreRole::NonRt,
                "--taskset 1 --hdd 1 --hdd-bytes 64M --hdd-opts direct".to_owned()
            )]
        );
        let memory = options("memory");
        assert_eq!(memory.len(), 1);
        assert_eq!(memory[0].0, CoreRole::NonRt);
        let all = options("all");
        assert_eq!(all.len(), 2);
        assert!(all[0].1.contains("--cpu 1") && all[0].1.contains("--switch 1"));
        assert!(!all[0].1.contains("--hdd") && !all[0].1.contains("--vm"));
        assert!(all[1].1.contains("--hdd 1") && all[1].1.contains("--vm 1"));
        let raw = plan(&"stress-ng:--cpu 2".parse().unwrap(), &placement);
        assert_eq!(raw[0].role, CoreRole::Unpinned);
        assert_eq!(raw[0].options, vec!["--cpu", "2"]);
        let unpinned = plan(
            &"all".parse().unwrap(),
            &CorePlacement {
                rt_cpu: None,
                non_rt_cpu: None,
            },
        );
        assert_eq!(unpinned.len(), 1);
        assert!(!unpinned[0].options.contains(&"--taskset".to_owned()));
    }

    #[test]
    fn version_and_proc_stat_parse() {
        assert_eq!(
            parse_version("stress-ng, version 0.15.06 (gcc 12.2.0, x86_64 Linux 6.18)\n"),
            Some("0.15.06".to_owned())
        );
        assert_eq!(parse_version("nothing here"), None);
        assert_eq!(
            parse_proc_stat("123 (stress-ng (x)) S 45 67 67 0 -1"),
            Some((123, 45, 67, "stress-ng (x)".to_owned()))
        );
        assert_eq!(parse_proc_stat("garbage"), None);
    }

    #[test]
    fn command_lines_quote_what_a_shell_would_split() {
        let args = vec![
            "--temp-path".to_owned(),
            "/tmp/a b".to_owned(),
            "it's".to_owned(),
        ];
        assert_eq!(
            command_line("stress-ng", &args),
            r"stress-ng --temp-path '/tmp/a b' 'it'\''s'"
        );
    }

    #[test]
    fn metadata_is_flat_and_complete() {
        let description = LoadDescription {
            spec: "cpu".into(),
            generator: STRESS_NG.into(),
            version: "0.15.06".into(),
            instances: vec![LoadInstance {
                role: CoreRole::NonRt,
                cpu: Some(1),
                command_line: "stress-ng --taskset 1 --cpu 1".into(),
            }],
        };
        let map = description.to_metadata();
        assert_eq!(map["instance.0.role"], "non_rt");
        assert_eq!(map["instance.0.cpu"], "1");
        assert_eq!(map["version"], "0.15.06");
        let dir = std::env::temp_dir().join(format!("anpid-load-meta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(run_metadata(Some(&dir)).is_empty());
        write_run_description(&dir, &description).unwrap();
        assert_eq!(run_metadata(Some(&dir)), map);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
