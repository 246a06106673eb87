//! Removing what dead runs left behind: iceoryx2's own dead-node cleanup first, then whatever
//! of the run's domain is still there. Only runs whose processes are all dead are touched: the
//! run file's lock is free (no process of the run is alive, see [`super::domain`]) and iceoryx2
//! lists no node of the domain as alive.

use std::fs::{File, TryLockError};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use iceoryx2::node::{DeadNodeView, Node, NodeState};
use iceoryx2::prelude::CallbackProgression;
use serde::{Deserialize, Serialize};

use super::domain::{self, Domain, RuntimeDirError};
use super::{Ipc, IpcSetupError, RunNames};

/// What was removed of one dead run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RemovedRun {
    pub run_id: String,
    /// The run's iceoryx2 prefix: every name of the run starts with it.
    pub domain: String,
    /// Dead nodes whose stale resources iceoryx2 removed.
    pub dead_nodes: usize,
    /// Files removed, in /dev/shm and under the iceoryx2 root, with their sizes.
    pub files: usize,
    pub bytes: u64,
    /// Of those, the files iceoryx2's cleanup had left (the node counter at least).
    pub swept: usize,
    /// Files of the run that could not be removed.
    pub remaining: Vec<PathBuf>,
}

/// What [`remove_dead_runs`] did.
#[derive(Debug, Default, Serialize)]
pub struct CleanReport {
    /// The per-user directory that was searched.
    pub runtime_dir: PathBuf,
    pub removed: Vec<RemovedRun>,
    /// Runs left alone because a process of theirs is alive.
    pub live: Vec<String>,
    /// Runs that could not be examined or cleaned; the others were still cleaned.
    #[serde(skip)]
    pub failed: Vec<RunCleanupFailure>,
}

/// A run that [`remove_dead_runs`] could not clean.
#[derive(Debug)]
pub struct RunCleanupFailure {
    pub run_id: String,
    pub error: IpcSetupError,
}

enum Outcome {
    Live,
    /// Nothing of the run was there (or another cleaner was faster).
    Gone,
    Removed(RemovedRun),
}

/// Removes the resources of every run of this user whose processes are all dead, and lists
/// them. Runs with a live process are listed as live and left untouched. Fails only when the
/// runtime directory itself is unusable; a run that cannot be cleaned is listed in `failed`.
pub fn remove_dead_runs() -> Result<CleanReport, IpcSetupError> {
    let user_dir = domain::user_dir()?;
    let mut report = CleanReport {
        runtime_dir: user_dir.clone(),
        ..CleanReport::default()
    };
    for run_id in domain::run_ids(&user_dir)? {
        match clean_run(&user_dir, &run_id) {
            Ok(Outcome::Live) => report.live.push(run_id),
            Ok(Outcome::Gone) => {}
            Ok(Outcome::Removed(removed)) => report.removed.push(removed),
            Err(error) => report.failed.push(RunCleanupFailure { run_id, error }),
        }
    }
    Ok(report)
}

/// Removes what a finished run left in shared memory and in its runtime directory: the
/// resources of its dead nodes (SIGKILL leaves them), the node counter and the run file. Call
/// it once every process of the run has been reaped; this process's own hold on the run is
/// released first. A run with a process still alive is left alone ([`IpcSetupError::RunLive`]).
/// Returns the number of dead nodes cleaned up.
pub fn remove_run_leftovers(names: &RunNames) -> Result<usize, IpcSetupError> {
    domain::leave(&names.run_id);
    let user_dir = domain::user_dir()?;
    match clean_run(&user_dir, &names.run_id)? {
        Outcome::Live => Err(IpcSetupError::RunLive {
            run_id: names.run_id.clone(),
        }),
        Outcome::Gone => Ok(0),
        Outcome::Removed(removed) => {
            if removed.remaining.is_empty() {
                Ok(removed.dead_nodes)
            } else {
                Err(IpcSetupError::Remaining {
                    run_id: names.run_id.clone(),
                    count: removed.remaining.len(),
                    first: removed.remaining[0].clone(),
                })
            }
        }
    }
}

fn clean_run(user_dir: &Path, run_id: &str) -> Result<Outcome, IpcSetupError> {
    if domain::joined(run_id) {
        return Ok(Outcome::Live);
    }
    let Some((domain, run_file)) = domain::existing_domain(user_dir, run_id)? else {
        return Ok(Outcome::Gone);
    };
    match run_file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => return Ok(Outcome::Live),
        Err(TryLockError::Error(source)) => {
            return Err(RuntimeDirError::RunFile {
                path: domain.run_file.clone(),
                source,
            }
            .into());
        }
    }
    if !same_file(&run_file, &domain.run_file) {
        return Ok(Outcome::Gone);
    }
    let config = super::config_for(&domain, run_id)?;
    let mut dead: Vec<DeadNodeView<Ipc>> = Vec::new();
    let mut alive = false;
    if domain.iceoryx_root.join("nodes").is_dir() {
        Node::<Ipc>::list(&config, |state| {
            match state {
                NodeState::Alive(_) => alive = true,
                NodeState::Dead(view) => dead.push(view),
                NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|source| IpcSetupError::ListNodes {
            run_id: run_id.to_owned(),
            source,
        })?;
    }
    if alive {
        // A process outside the run file's lock (e.g. an older build) still uses the domain.
        return Ok(Outcome::Live);
    }
    let before = resources(&domain);
    let mut dead_nodes = 0;
    for view in dead {
        if view.try_remove_stale_resources().is_ok() {
            dead_nodes += 1;
        }
    }
    // The domain is the run's alone and nothing of it is alive: what iceoryx2 left (the node
    // counter, parts of a half-cleaned node) can go too, so no half-deleted state remains.
    let mut emptied_dirs = Vec::new();
    let left_by_iceoryx2 = resources(&domain);
    for (path, _) in &left_by_iceoryx2 {
        let _ = std::fs::remove_file(path);
        if let Some(parent) = path.parent() {
            emptied_dirs.push(parent.to_owned());
        }
    }
    let node_dir = domain.iceoryx_root.join("nodes");
    for dir in emptied_dirs {
        if dir.starts_with(&node_dir) && dir != node_dir {
            let _ = std::fs::remove_dir(&dir);
        }
    }
    let after = resources(&domain);
    let removed: Vec<&(PathBuf, u64)> = before
        .iter()
        .filter(|(path, _)| !after.iter().any(|(left, _)| left == path))
        .collect();
    // Under the exclusive lock: a process joining now notices and starts a new domain.
    let _ = std::fs::remove_file(&domain.run_file);
    drop(run_file);
    Ok(Outcome::Removed(RemovedRun {
        run_id: run_id.to_owned(),
        domain: domain.prefix.clone(),
        dead_nodes,
        files: removed.len(),
        bytes: removed.iter().map(|(_, size)| size).sum(),
        swept: left_by_iceoryx2
            .iter()
            .filter(|(path, _)| !after.iter().any(|(left, _)| left == path))
            .count(),
        remaining: after.into_iter().map(|(path, _)| path).collect(),
    }))
}

fn same_file(file: &File, path: &Path) -> bool {
    match (file.metadata(), std::fs::symlink_metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

/// Every file of the domain, with its size: this user's names with the run's prefix in
/// /dev/shm, and under the iceoryx2 root (which is private to the user).
pub(crate) fn resources(domain: &Domain) -> Vec<(PathBuf, u64)> {
    let you = domain::effective_uid();
    let mut found = Vec::new();
    if let Ok(entries) = std::fs::read_dir(domain::SHM_DIR) {
        for entry in entries.flatten() {
            if !entry
                .file_name()
                .to_string_lossy()
                .starts_with(&domain.prefix)
            {
                continue;
            }
            // Another user's file with this name cannot be removed from the sticky /dev/shm and
            // is no part of the run.
            if let Ok(meta) = entry.path().symlink_metadata()
                && meta.uid() == you
            {
                found.push((entry.path(), meta.len()));
            }
        }
    }
    walk(&domain.iceoryx_root, &domain.prefix, 3, &mut found);
    found.sort();
    found
}

fn walk(dir: &Path, prefix: &str, depth: u32, found: &mut Vec<(PathBuf, u64)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let Ok(meta) = entry.path().symlink_metadata() else {
            continue;
        };
        if meta.is_dir() {
            if depth > 1 {
                walk(&entry.path(), prefix, depth - 1, found);
            }
        } else if entry.file_name().to_string_lossy().starts_with(prefix) {
            found.push((entry.path(), meta.len()));
        }
    }
}
