//! The three processes of the real-time loop as library functions, so that the binaries in
//! `bins/` only parse options (into [`ProcessOptions`]), call one of these, and print the
//! summary.
//!
//! May use: every layer below it (it is the top one).
//!
//! The real-time path of each process is marked `RT path begins` / `RT path ends` in its loop:
//! inside it there is no allocation, no locking, no formatting and no syscall other than the
//! iceoryx2 transfer, its event wake-up and the clock.

pub mod baseline;
pub mod controller;
pub mod external_replay;
pub mod launcher;
pub mod logger;
mod options;
pub mod plant;
pub mod remote;
pub mod snapshot;

pub use options::{DEFAULT_RUN_ID, ProcessArgsError, ProcessOptions};

use serde::Serialize;

/// An error and its causes as one line, for summaries and `report.json`.
pub use crate::model::errors::error_chain_sentence as error_chain;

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

/// A fault injected on purpose for the fault tests: the environment variable
/// `ANPID_TEST_FAULT` holds comma-separated `name=K` items (`nan_state_at=K` in the plant,
/// `nan_torque_at=K` and `delay_torque_us=US` in the controller). Read once, before the loop.
pub fn test_fault(name: &str) -> Option<u64> {
    let spec = std::env::var("ANPID_TEST_FAULT").ok()?;
    spec.split(',').find_map(|item| {
        let (key, cycle) = item.split_once('=')?;
        (key.trim() == name).then(|| cycle.trim().parse().ok())?
    })
}
