//! The three processes of the real-time loop as library functions, so that the binaries in
//! `bins/` only parse options (into [`ProcessOptions`]), call one of these, and print the
//! summary.
//!
//! The real-time path of each process is marked `RT path begins` / `RT path ends` in its loop:
//! inside it there is no allocation, no locking, no formatting and no syscall other than the
//! iceoryx2 transfer, its event wake-up and the clock.

pub mod controller;
pub mod external_replay;
pub mod launcher;
pub mod logger;
mod options;
pub mod plant;
pub mod snapshot;

pub use options::{DEFAULT_RUN_ID, ProcessArgsError, ProcessOptions};

use std::sync::atomic::{AtomicI32, Ordering};

use serde::{Deserialize, Serialize};

use crate::rt::RtReport;

/// The first termination signal received (0: none).
static TERMINATION_SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn request_termination(signal: libc::c_int) {
    // Keep the first signal: it is the one that decides the exit code.
    let _ = TERMINATION_SIGNAL.compare_exchange(0, signal, Ordering::Relaxed, Ordering::Relaxed);
}

/// The signals that ask a process to finish: SIGINT (Ctrl-C), SIGTERM, SIGHUP (its terminal
/// closed).
pub const TERMINATION_SIGNALS: [libc::c_int; 3] = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP];

/// Turns SIGINT, SIGTERM and SIGHUP into a flag that the loops poll, so that every process
/// finishes its cycle, its files and its report instead of dying mid-write.
pub fn install_termination_handler() {
    let handler = request_termination as extern "C" fn(libc::c_int) as libc::sighandler_t;
    for signal in TERMINATION_SIGNALS {
        // SAFETY: the handler only does an atomic compare-exchange, which is async-signal-safe.
        unsafe {
            libc::signal(signal, handler);
        }
    }
    // The launcher starts its processes with these signals blocked
    // ([`block_termination_signals`]): one that came before the handler is delivered now.
    set_termination_signals_blocked(false);
}

/// Blocks [`TERMINATION_SIGNALS`] in the calling thread. Async-signal-safe (for a `pre_exec`).
pub fn block_termination_signals() {
    set_termination_signals_blocked(true);
}

fn set_termination_signals_blocked(blocked: bool) {
    // SAFETY: `set` is a local sigset_t that sigemptyset initialises before use; sigaddset and
    // sigprocmask only read and write it and the thread's mask, and are async-signal-safe.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for signal in TERMINATION_SIGNALS {
            libc::sigaddset(&mut set, signal);
        }
        let how = if blocked {
            libc::SIG_BLOCK
        } else {
            libc::SIG_UNBLOCK
        };
        libc::sigprocmask(how, &set, std::ptr::null_mut());
    }
}

/// True once a termination signal arrived. Real-time safe (one atomic load).
pub fn termination_requested() -> bool {
    TERMINATION_SIGNAL.load(Ordering::Relaxed) != 0
}

/// The termination signal received, if any.
pub fn termination_signal() -> Option<i32> {
    match TERMINATION_SIGNAL.load(Ordering::Relaxed) {
        0 => None,
        signal => Some(signal),
    }
}

/// The exit code of a process ended by `signal`: 128 + the signal number (129 SIGHUP,
/// 130 SIGINT, 143 SIGTERM), the shell convention.
pub fn interrupted_exit_code(signal: i32) -> u8 {
    u8::try_from(128 + signal).unwrap_or(u8::MAX)
}

/// An error and its causes as one line, for summaries and `report.json`.
pub use crate::errors::error_chain_sentence as error_chain;

/// Who a process is and how it was set up, for the run report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ProcessInfo {
    pub pid: u32,
    pub cpu: Option<usize>,
    pub sched: String,
    pub mlockall: bool,
    pub rt_steps: Vec<String>,
    pub rt_warnings: Vec<String>,
}

impl ProcessInfo {
    /// This process as it is, for a process whose RT setup failed before it ran.
    pub fn without_rt() -> Self {
        Self {
            pid: std::process::id(),
            cpu: crate::rt::current_cpu(),
            sched: crate::rt::current_sched(),
            mlockall: false,
            rt_steps: Vec::new(),
            rt_warnings: Vec::new(),
        }
    }

    pub fn new(rt: &RtReport) -> Self {
        Self {
            pid: std::process::id(),
            cpu: rt.cpu,
            sched: rt.sched.clone(),
            mlockall: rt.mlockall,
            rt_steps: rt.to_string().lines().map(str::to_owned).collect(),
            rt_warnings: rt
                .warnings()
                .map(|(step, reason)| format!("{step}: {reason}"))
                .collect(),
        }
    }
}

/// The environment variable that names the file descriptor on which the launcher reads a
/// process's summary: a pipe, so the summary reaches the report even when the disk is full.
pub const SUMMARY_FD_VAR: &str = "ANPID_SUMMARY_FD";

/// Writes a process's summary as JSON where the launcher expects it: to the launcher's pipe
/// (when started by `anpid run`) and to `dir/<process>.json`. Both are attempted; the first
/// error is returned.
/// Writes `bytes` as `path`, whole or not at all: into a temporary file beside it, renamed over
/// `path` once complete, so that a full disk leaves no empty or partial file behind (the
/// temporary file is removed on failure).
pub fn write_whole_file(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write as _;
    let dir = path
        .parent()
        .filter(|dir| !dir.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    let mut file = tempfile::Builder::new()
        .prefix(".anpid-")
        .tempfile_in(dir)?;
    file.write_all(bytes)?;
    file.as_file().sync_data()?;
    file.persist(path).map_err(|error| error.error)?;
    Ok(())
}

pub fn write_summary<T: Serialize>(
    dir: Option<&std::path::Path>,
    process: &str,
    summary: &T,
) -> std::io::Result<()> {
    use std::io::Write as _;
    let text = serde_json::to_string_pretty(summary).map_err(std::io::Error::other)?;
    let mut result = Ok(());
    if let Some(fd) = std::env::var(SUMMARY_FD_VAR)
        .ok()
        .and_then(|fd| fd.parse::<i32>().ok())
    {
        // SAFETY: the launcher opened this descriptor for this process alone (a pipe's write
        // end, dup2'd before exec) and nothing else in the process uses it; the File takes
        // ownership and closes it once, here.
        let mut pipe = unsafe { <std::fs::File as std::os::fd::FromRawFd>::from_raw_fd(fd) };
        result = pipe.write_all(text.as_bytes());
    }
    if let Some(dir) = dir {
        let written = std::fs::create_dir_all(dir)
            .and_then(|()| write_whole_file(&dir.join(format!("{process}.json")), text.as_bytes()));
        result = result.and(written);
    }
    result
}

/// The cycle of a fault injected on purpose for the fault tests: the environment variable
/// `ANPID_TEST_FAULT` holds comma-separated `name=K` items (`nan_state_at=K` in the plant,
/// `nan_torque_at=K` in the controller). Read once, before the loop.
pub fn test_fault(name: &str) -> Option<u64> {
    let spec = std::env::var("ANPID_TEST_FAULT").ok()?;
    spec.split(',').find_map(|item| {
        let (key, cycle) = item.split_once('=')?;
        (key.trim() == name).then(|| cycle.trim().parse().ok())?
    })
}
