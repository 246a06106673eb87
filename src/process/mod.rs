//! The three processes of the real-time loop as library functions, so that the binaries in
//! `bins/` only parse options, call one of these, and print the summary.
//!
//! The real-time path of each process is marked `RT path begins` / `RT path ends` in its loop:
//! inside it there is no allocation, no locking, no formatting and no syscall other than the
//! iceoryx2 transfer, its event wake-up and the clock.

pub mod controller;
pub mod entry;
pub mod logger;
pub mod plant;

use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use crate::rt::RtReport;

static TERMINATION_REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn request_termination(_signal: libc::c_int) {
    TERMINATION_REQUESTED.store(true, Ordering::Relaxed);
}

/// Turns SIGINT and SIGTERM into a flag that the loops poll, so that every process finishes
/// its cycle, its files and its report instead of dying mid-write.
pub fn install_termination_handler() {
    let handler = request_termination as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// True once SIGINT or SIGTERM arrived. Real-time safe (one atomic load).
pub fn termination_requested() -> bool {
    TERMINATION_REQUESTED.load(Ordering::Relaxed)
}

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

/// Writes a process's summary as JSON where the launcher expects it.
pub fn write_summary<T: Serialize>(
    dir: &std::path::Path,
    process: &str,
    summary: &T,
) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(summary).map_err(std::io::Error::other)?;
    std::fs::write(dir.join(format!("{process}.json")), text)
}
