//! Where a run's iceoryx2 objects live and who may touch them.
//!
//! # Design
//!
//! iceoryx2 0.10 keeps two kinds of objects: files under its *root path* (node monitors and
//! details, service descriptions, event sockets) and POSIX shared memory in the flat, listable,
//! world-writable `/dev/shm`, every name starting with the configured *prefix*. By itself it
//! shares one root (`/tmp/iceoryx2`, created by whoever came first) between all users, and its
//! node counter `<prefix>node.<version>.global_mgmt` is created with mode 0666. So:
//!
//! - **A private directory per user.** [`user_dir`]: `$ANPID_RUNTIME_DIR`, else
//!   `$XDG_RUNTIME_DIR/anpid` (when that is a 0700 directory of this user's, as the XDG spec
//!   requires), else `/dev/shm/anpid-<uid>` (tmpfs; see [`fallback_parent`] for why not `/tmp`),
//!   else `<temp dir>/anpid-<uid>` when there is no usable `/dev/shm`. It is created 0700 and refused,
//!   with a sentence saying why, when it is a symbolic link, belongs to another user or lets group
//!   or others in, or when its parent lets others replace it (writable by others without the
//!   sticky bit). It holds the iceoryx2 root (`iceoryx2/`, 0700) and one file per run
//!   (`runs/<run id>`, 0600). Nothing of a run is reachable by path for another user.
//! - **An unpredictable domain per run.** The run file holds 64 random bits from the OS RNG,
//!   drawn by the first process of the run; the domain prefix is `anpid_<those bits in hex>_`.
//!   The plant, controller and logger of one run id agree on it by reading the same run file, so
//!   hand-started processes need nothing but `--run-id`; a run id another user picks, or the same
//!   run id as another user, lands in a different domain. Nobody can create a run's shared-memory
//!   names before the run does (`manual` or `bench1` are no longer predictable names). The file is
//!   created by `link(2)` of a finished temporary file, so concurrent first processes agree.
//! - **The run file is the run's liveness lock.** Every process that joins a run keeps a shared
//!   `flock` on its run file until it exits (the kernel drops it on any death, SIGKILL included).
//!   Cleaning takes the exclusive lock without waiting: it gets it only when no process of the
//!   run is alive, and it removes the run file under that lock, so a process that joins at the
//!   same moment notices (the path no longer names the file it locked) and starts a new domain.
//! - **The node counter is private.** iceoryx2 would create the domain's
//!   `<prefix>node.<version>.global_mgmt` with mode 0666; anpid creates it first, with
//!   iceoryx2's own storage code and no global access (0200 while it is initialised, then
//!   0600), and iceoryx2 opens the existing file (measured: plant, controller, logger and
//!   launcher of the same user create their nodes; another user gets EACCES). After each node's
//!   creation the file is checked again to be this user's and 0600. A `global_mgmt` file of the
//!   run's domain owned by someone else makes node creation fail with a sentence naming the file
//!   and its owner.
//!
//! # What remains
//!
//! - **Same user:** any process of the same uid (and root) can open every service of every run of
//!   that user and publish or subscribe within the service limits. Isolation between one user's
//!   runs is by name only; iceoryx2 0.10 has no access control (upstream issue #862).
//! - **Watching `/dev/shm`:** it can be listed by everyone, so a live run's prefix is visible once
//!   its first file exists. Every file of the run is 0600 or stricter from its creation on
//!   (neither readable nor writable by others). Another user can create *new* names with the
//!   prefix; the run's own later names contain iceoryx2's time-based unique ids, which nobody
//!   creates in advance in practice (a collision would fail that creation: a denial of service,
//!   not a read or an injection).
//! - **The per-user directory's name is predictable** when it falls back to `/dev/shm` or the
//!   temp dir: another user can create `/dev/shm/anpid-<uid>` first. anpid then refuses to run with a sentence naming
//!   the owner (it never uses such a directory); the remedy is `XDG_RUNTIME_DIR` (systemd-logind
//!   makes one per user that nobody else can create) or `ANPID_RUNTIME_DIR`.
//! - **Processes of one run must see the same directory:** a different `ANPID_RUNTIME_DIR`,
//!   `XDG_RUNTIME_DIR` (or `TMPDIR` where there is no `/dev/shm`) between them is a different domain (they never meet; the
//!   open-timeout error names the directory searched).

use std::fs::File;
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, FileExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// `open`'s flag refusing a symbolic link as the last component, as `OpenOptions` takes it.
const O_NOFOLLOW: i32 = rustix::fs::OFlags::NOFOLLOW.bits() as i32;

/// Overrides the per-user directory (absolute path).
pub const RUNTIME_DIR_ENV: &str = "ANPID_RUNTIME_DIR";

/// Where POSIX shared memory appears (glibc `shm_open`).
pub(crate) const SHM_DIR: &str = "/dev/shm";

/// Random bytes of a domain salt: 64 bits, 16 hex digits (nobody creates 2^64 files to guess it).
const SALT_BYTES: usize = 8;

/// Longest Unix socket path (`sun_path` is 108 bytes with its terminating NUL).
const MAX_SOCKET_PATH: usize = 107;
/// What iceoryx2 appends to root + prefix for an event socket: a 30-39 digit id and `.event`.
const SOCKET_NAME_RESERVE: usize = 45;

/// Why the per-user directory or a run file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeDirError {
    #[error("{path} is not an absolute path (from {RUNTIME_DIR_ENV} or TMPDIR)")]
    NotAbsolute { path: PathBuf },
    #[error("cannot create the directory {path}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot inspect {path}")]
    Inspect {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path} is a symbolic link, not a directory of yours: remove it, or set {RUNTIME_DIR_ENV} to a directory of your own"
    )]
    Symlink { path: PathBuf },
    #[error("{path} is not a directory")]
    NotADirectory { path: PathBuf },
    #[error(
        "{path} belongs to uid {owner}, not to you (uid {you}): anpid does not use another user's directory; remove it, or set {RUNTIME_DIR_ENV} to a directory of your own"
    )]
    ForeignOwner { path: PathBuf, owner: u32, you: u32 },
    #[error(
        "{path} has mode {mode:04o}: group or others may use it; `chmod 700` it or set {RUNTIME_DIR_ENV} to a private directory"
    )]
    OpenToOthers { path: PathBuf, mode: u32 },
    #[error(
        "{path} (mode {mode:04o}, owner uid {owner}) lets others replace what anpid creates in it: it must be yours or root's, and writable by others only with the sticky bit"
    )]
    UnsafeParent {
        path: PathBuf,
        mode: u32,
        owner: u32,
    },
    #[error(
        "{path} is too long: with its iceoryx2 root ({len} characters, at most {max}) iceoryx2's socket names would exceed what a Unix socket path may hold; set {RUNTIME_DIR_ENV} to a shorter path"
    )]
    PathTooLong {
        path: PathBuf,
        len: usize,
        max: usize,
    },
    #[error("cannot use the run file {path}")]
    RunFile {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the run file {path} does not hold a domain salt (16 hex digits); remove it")]
    BadRunFile { path: PathBuf },
    #[error("the run file {path} kept being replaced while joining the run")]
    RunFileUnstable { path: PathBuf },
    #[error("the OS random number generator failed")]
    Random(#[source] getrandom::Error),
}

/// The effective user id of this process.
pub(crate) fn effective_uid() -> u32 {
    rustix::process::geteuid().as_raw()
}

/// The per-user directory, created and checked (see the module documentation).
pub fn user_dir() -> Result<PathBuf, RuntimeDirError> {
    let uid = effective_uid();
    let dir = match std::env::var_os(RUNTIME_DIR_ENV) {
        Some(explicit) if !explicit.is_empty() => PathBuf::from(explicit),
        _ => match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
            Some(xdg) if usable_xdg_runtime_dir(&xdg, uid) => xdg.join("anpid"),
            _ => fallback_parent().join(format!("anpid-{uid}")),
        },
    };
    if !dir.is_absolute() {
        return Err(RuntimeDirError::NotAbsolute { path: dir });
    }
    let root_len = iceoryx_root_of(&dir).as_os_str().len() + 1;
    let max = MAX_SOCKET_PATH - SOCKET_NAME_RESERVE - prefix_len();
    if root_len > max {
        return Err(RuntimeDirError::PathTooLong {
            path: dir,
            len: root_len,
            max,
        });
    }
    if let Some(parent) = dir.parent() {
        check_parent(parent)?;
    }
    private_dir(&dir)?;
    Ok(dir)
}

/// Where the per-user directory goes without `XDG_RUNTIME_DIR`: `/dev/shm`, where iceoryx2 keeps
/// the run's segments anyway, else the temp dir. Not `/tmp` first, because iceoryx2 fsyncs every
/// file it creates under its root (service descriptions, node details): on a disk with much dirty
/// data (a build beside the run, `--stress io`) one such fsync took 44 s here, and service
/// creation outlived the connect timeout. On tmpfs an fsync returns at once.
fn fallback_parent() -> PathBuf {
    let shm = Path::new("/dev/shm");
    if shm.is_dir() && check_parent(shm).is_ok() {
        shm.to_owned()
    } else {
        std::env::temp_dir()
    }
}

/// `XDG_RUNTIME_DIR` as the XDG Base Directory spec requires it: an absolute directory of this
/// user's that nobody else may enter. One inherited from another user (`sudo` keeping it) or
/// naming a directory that is gone is ignored, like an unset one.
fn usable_xdg_runtime_dir(dir: &Path, uid: u32) -> bool {
    dir.is_absolute()
        && std::fs::symlink_metadata(dir)
            .is_ok_and(|meta| meta.is_dir() && meta.uid() == uid && meta.mode() & 0o077 == 0)
}

fn iceoryx_root_of(user_dir: &Path) -> PathBuf {
    user_dir.join("iceoryx2")
}

fn runs_dir_of(user_dir: &Path) -> PathBuf {
    user_dir.join("runs")
}

/// Length of a domain prefix: `anpid_` + 16 hex digits + `_`.
const fn prefix_len() -> usize {
    "anpid_".len() + 2 * SALT_BYTES + 1
}

/// A parent may hold our directory only if nobody else can swap it: owned by us or root, and
/// writable by others only with the sticky bit (as /tmp).
fn check_parent(parent: &Path) -> Result<(), RuntimeDirError> {
    let meta = std::fs::metadata(parent).map_err(|source| RuntimeDirError::Inspect {
        path: parent.to_owned(),
        source,
    })?;
    let mode = meta.mode() & 0o7777;
    let owner_ok = meta.uid() == 0 || meta.uid() == effective_uid();
    let writable_by_others = mode & 0o022 != 0;
    let sticky = mode & 0o1000 != 0;
    if !owner_ok || (writable_by_others && !sticky) {
        return Err(RuntimeDirError::UnsafeParent {
            path: parent.to_owned(),
            mode,
            owner: meta.uid(),
        });
    }
    Ok(())
}

/// Creates `dir` with mode 0700 if missing, then checks that it is a real directory of ours
/// that nobody else may enter.
fn private_dir(dir: &Path) -> Result<(), RuntimeDirError> {
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(source) => {
            return Err(RuntimeDirError::Create {
                path: dir.to_owned(),
                source,
            });
        }
    }
    let meta = std::fs::symlink_metadata(dir).map_err(|source| RuntimeDirError::Inspect {
        path: dir.to_owned(),
        source,
    })?;
    if meta.file_type().is_symlink() {
        return Err(RuntimeDirError::Symlink {
            path: dir.to_owned(),
        });
    }
    if !meta.is_dir() {
        return Err(RuntimeDirError::NotADirectory {
            path: dir.to_owned(),
        });
    }
    let you = effective_uid();
    if meta.uid() != you {
        return Err(RuntimeDirError::ForeignOwner {
            path: dir.to_owned(),
            owner: meta.uid(),
            you,
        });
    }
    let mode = meta.mode() & 0o7777;
    if mode & 0o077 != 0 {
        return Err(RuntimeDirError::OpenToOthers {
            path: dir.to_owned(),
            mode,
        });
    }
    Ok(())
}

/// One run's place: its iceoryx2 prefix and root, and its run file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Domain {
    pub prefix: String,
    pub iceoryx_root: PathBuf,
    pub run_file: PathBuf,
}

/// The run files this process holds a shared lock on, by run id: one per run it joined. Closing
/// the file (or the process ending) releases the lock.
static JOINED_RUNS: Mutex<Vec<(String, File)>> = Mutex::new(Vec::new());

fn joined_runs() -> std::sync::MutexGuard<'static, Vec<(String, File)>> {
    // A panic while holding the guard leaves a valid Vec behind.
    JOINED_RUNS.lock().unwrap_or_else(|e| e.into_inner())
}

/// The domain of `run_id` in `user_dir`, created if the run has none yet; no lock is taken.
pub(crate) fn domain(run_id: &str) -> Result<Domain, RuntimeDirError> {
    let dir = user_dir()?;
    let (domain, _file) = open_or_create_run_file(&dir, run_id)?;
    Ok(domain)
}

/// The domain of `run_id` if the run has a run file, without creating one.
pub(crate) fn existing_domain(
    user_dir: &Path,
    run_id: &str,
) -> Result<Option<(Domain, File)>, RuntimeDirError> {
    let path = runs_dir_of(user_dir).join(run_id);
    match open_run_file(&path) {
        Ok(file) => {
            let (prefix, file) = read_salt(&path, file)?;
            Ok(Some((domain_at(user_dir, &path, prefix), file)))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(RuntimeDirError::RunFile { path, source }),
    }
}

/// Joins `run_id`: its domain, with a shared lock on its run file held until this process
/// exits (or [`leave`] is called), which marks the run live for [`crate::ipc::remove_dead_runs`].
pub(crate) fn join(run_id: &str) -> Result<Domain, RuntimeDirError> {
    let dir = user_dir()?;
    let mut joined = joined_runs();
    if let Some((_, file)) = joined.iter().find(|(id, _)| id == run_id) {
        let path = runs_dir_of(&dir).join(run_id);
        if same_file(file, &path) {
            let clone = file
                .try_clone()
                .map_err(|source| RuntimeDirError::RunFile {
                    path: path.clone(),
                    source,
                })?;
            let (prefix, _) = read_salt(&path, clone)?;
            return Ok(domain_at(&dir, &path, prefix));
        }
    }
    joined.retain(|(id, _)| id != run_id);
    // A cleaner removes a run file only under its exclusive lock: if the path names another
    // file once ours is locked, the run was cleaned meanwhile, and we start over.
    for _ in 0..16 {
        let (domain, file) = open_or_create_run_file(&dir, run_id)?;
        file.lock_shared()
            .map_err(|source| RuntimeDirError::RunFile {
                path: domain.run_file.clone(),
                source,
            })?;
        if same_file(&file, &domain.run_file) {
            joined.push((run_id.to_owned(), file));
            return Ok(domain);
        }
    }
    Err(RuntimeDirError::RunFileUnstable {
        path: runs_dir_of(&dir).join(run_id),
    })
}

/// Releases this process's lock on `run_id` (before cleaning up after the run itself).
pub(crate) fn leave(run_id: &str) {
    joined_runs().retain(|(id, _)| id != run_id);
}

/// True when this process holds the run's lock itself.
pub(crate) fn joined(run_id: &str) -> bool {
    joined_runs().iter().any(|(id, _)| id == run_id)
}

fn same_file(file: &File, path: &Path) -> bool {
    match (file.metadata(), std::fs::symlink_metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

fn domain_at(user_dir: &Path, run_file: &Path, prefix: String) -> Domain {
    Domain {
        prefix,
        iceoryx_root: iceoryx_root_of(user_dir),
        run_file: run_file.to_owned(),
    }
}

fn open_run_file(path: &Path) -> std::io::Result<File> {
    std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(O_NOFOLLOW)
        .open(path)
}

fn open_or_create_run_file(
    user_dir: &Path,
    run_id: &str,
) -> Result<(Domain, File), RuntimeDirError> {
    let runs = runs_dir_of(user_dir);
    private_dir(&runs)?;
    private_dir(&iceoryx_root_of(user_dir))?;
    let path = runs.join(run_id);
    let run_file_error = |source| RuntimeDirError::RunFile {
        path: path.clone(),
        source,
    };
    loop {
        match open_run_file(&path) {
            Ok(file) => {
                let (prefix, file) = read_salt(&path, file)?;
                return Ok((domain_at(user_dir, &path, prefix), file));
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(run_file_error(e)),
        }
        // Written completely under a private name, then linked: a reader never sees half a salt,
        // and of two first processes exactly one link wins.
        let mut salt = [0u8; SALT_BYTES];
        getrandom::fill(&mut salt).map_err(RuntimeDirError::Random)?;
        let hex: String = salt.iter().map(|b| format!("{b:02x}")).collect();
        let temporary = runs.join(format!(".{run_id}.{}.{hex}", std::process::id()));
        let written = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(O_NOFOLLOW)
            .open(&temporary)
            .and_then(|mut file| file.write_all(format!("{hex}\n").as_bytes()));
        if let Err(e) = written {
            let _ = std::fs::remove_file(&temporary);
            return Err(run_file_error(e));
        }
        let linked = std::fs::hard_link(&temporary, &path);
        let _ = std::fs::remove_file(&temporary);
        match linked {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(run_file_error(e)),
        }
    }
}

fn read_salt(path: &Path, file: File) -> Result<(String, File), RuntimeDirError> {
    let run_file_error = |source| RuntimeDirError::RunFile {
        path: path.to_owned(),
        source,
    };
    let meta = file.metadata().map_err(run_file_error)?;
    let you = effective_uid();
    if meta.uid() != you {
        return Err(RuntimeDirError::ForeignOwner {
            path: path.to_owned(),
            owner: meta.uid(),
            you,
        });
    }
    if !meta.is_file() || meta.len() > 64 {
        return Err(RuntimeDirError::BadRunFile {
            path: path.to_owned(),
        });
    }
    // From offset 0 whatever the file position (the descriptor may be shared with a clone).
    let mut bytes = [0u8; 64];
    let len = file.read_at(&mut bytes, 0).map_err(run_file_error)?;
    let text = std::str::from_utf8(&bytes[..len]).unwrap_or("");
    let salt = text.trim_end_matches('\n');
    let valid = salt.len() == 2 * SALT_BYTES
        && salt
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
    if !valid {
        return Err(RuntimeDirError::BadRunFile {
            path: path.to_owned(),
        });
    }
    Ok((format!("anpid_{salt}_"), file))
}

/// The run ids that have a run file in `user_dir`, sorted.
pub(crate) fn run_ids(user_dir: &Path) -> Result<Vec<String>, RuntimeDirError> {
    let runs = runs_dir_of(user_dir);
    let entries = match std::fs::read_dir(&runs) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => return Err(RuntimeDirError::Inspect { path: runs, source }),
    };
    let mut ids: Vec<String> = entries
        .flatten()
        .filter_map(|entry| entry.file_name().into_string().ok())
        .filter(|name| super::RunNames::new(name).is_ok())
        .collect();
    ids.sort();
    Ok(ids)
}

/// The run's node counter files in /dev/shm (`<prefix>node.<version>.global_mgmt`).
pub(crate) fn node_counter_files(prefix: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter(|entry| {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            name.starts_with(prefix) && name.ends_with(".global_mgmt")
        })
        .map(|entry| entry.path())
        .collect()
}

/// Why the run's node counter is not safe to use.
#[derive(Debug, thiserror::Error)]
pub enum NodeCounterError {
    #[error(
        "the run's node counter {path} belongs to uid {owner}, not to you (uid {you}): another user created it"
    )]
    Foreign { path: PathBuf, owner: u32, you: u32 },
    #[error("cannot name the run's node counter")]
    Name {
        #[source]
        source: iceoryx2::prelude::SemanticStringError,
    },
    #[error("cannot create the run's node counter")]
    Create {
        #[source]
        source: iceoryx2_cal::dynamic_storage::DynamicStorageCreateError,
    },
    #[error("cannot restrict the run's node counter {path} to its owner")]
    Restrict {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// How long a node counter that another process of the run is still initialising (mode 0200,
/// see `create_private_node_counter`) is waited for.
const NODE_COUNTER_INIT_WAIT: std::time::Duration = std::time::Duration::from_secs(5);

/// Opens a node counter for inspection. While a peer of the same run initialises it, it is
/// 0200 and cannot be opened for reading by anyone but root: wait for it to become 0600 (a few
/// ms; measured failing a second user's run when not waited for), up to
/// [`NODE_COUNTER_INIT_WAIT`].
fn open_node_counter(path: &Path, you: u32) -> std::io::Result<File> {
    let started = std::time::Instant::now();
    loop {
        match open_run_file(path) {
            Err(error) if error.kind() == std::io::ErrorKind::PermissionDenied => {
                let initialising = std::fs::symlink_metadata(path)
                    .is_ok_and(|meta| meta.uid() == you && meta.mode() & 0o777 == 0o200);
                if !initialising
                    || started.elapsed() >= NODE_COUNTER_INIT_WAIT
                    || crate::platform::signals::termination_requested()
                {
                    return Err(error);
                }
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            other => return other,
        }
    }
}

/// Checks that every node counter file of the domain is this user's and, when `restrict`, sets
/// it to 0600 (iceoryx2 creates it 0666; its owner still opens it read-write).
pub(crate) fn secure_node_counter(prefix: &str, restrict: bool) -> Result<(), NodeCounterError> {
    let you = effective_uid();
    for path in node_counter_files(prefix) {
        let file = match open_node_counter(&path, you) {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(source) => return Err(NodeCounterError::Restrict { path, source }),
        };
        let meta = file
            .metadata()
            .map_err(|source| NodeCounterError::Restrict {
                path: path.clone(),
                source,
            })?;
        if meta.uid() != you {
            return Err(NodeCounterError::Foreign {
                path,
                owner: meta.uid(),
                you,
            });
        }
        if restrict && meta.mode() & 0o077 != 0 {
            file.set_permissions(std::fs::Permissions::from_mode(0o600))
                .map_err(|source| NodeCounterError::Restrict { path, source })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn private_tempdir() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
        dir
    }

    #[test]
    fn first_processes_racing_for_a_run_agree_on_one_salt() {
        let dir = private_tempdir();
        let path = dir.path().to_owned();
        let racers: Vec<_> = (0..8)
            .map(|_| {
                let path = path.clone();
                std::thread::spawn(move || open_or_create_run_file(&path, "race").unwrap().0)
            })
            .collect();
        let domains: Vec<Domain> = racers.into_iter().map(|r| r.join().unwrap()).collect();
        assert!(domains.iter().all(|d| *d == domains[0]), "{domains:?}");
        let prefix = &domains[0].prefix;
        assert_eq!(prefix.len(), prefix_len());
        assert!(prefix.starts_with("anpid_") && prefix.ends_with('_'));
        // No temporary file is left beside the run file.
        let names: Vec<_> = std::fs::read_dir(path.join("runs"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["race"]);
        let mode = std::fs::metadata(path.join("runs/race")).unwrap().mode() & 0o777;
        assert_eq!(mode, 0o600);
    }

    #[test]
    fn two_runs_get_different_domains_and_a_run_keeps_its_own() {
        let dir = private_tempdir();
        let a = open_or_create_run_file(dir.path(), "a").unwrap().0;
        let b = open_or_create_run_file(dir.path(), "b").unwrap().0;
        assert_ne!(a.prefix, b.prefix);
        let again = open_or_create_run_file(dir.path(), "a").unwrap().0;
        assert_eq!(a, again);
        let (found, _) = existing_domain(dir.path(), "a").unwrap().unwrap();
        assert_eq!(found, a);
        assert!(existing_domain(dir.path(), "c").unwrap().is_none());
        assert_eq!(run_ids(dir.path()).unwrap(), ["a", "b"]);
    }

    #[test]
    fn a_run_file_that_is_not_a_salt_is_refused() {
        let dir = private_tempdir();
        private_dir(&dir.path().join("runs")).unwrap();
        for content in ["", "xyz\n", "0123456789abcdeg\n", "0123456789ABCDEF\n"] {
            std::fs::write(dir.path().join("runs/bad"), content).unwrap();
            let error = open_or_create_run_file(dir.path(), "bad").unwrap_err();
            assert!(
                matches!(error, RuntimeDirError::BadRunFile { .. }),
                "{content:?}: {error:?}"
            );
        }
    }

    #[test]
    fn the_default_directories_leave_room_for_iceoryx2_socket_names() {
        let max = MAX_SOCKET_PATH - SOCKET_NAME_RESERVE - prefix_len();
        for dir in [
            "/tmp/anpid-4294967295",
            "/dev/shm/anpid-4294967295",
            "/run/user/4294967295/anpid",
        ] {
            let root = iceoryx_root_of(Path::new(dir)).as_os_str().len() + 1;
            assert!(root <= max, "{dir}: {root} > {max}");
        }
    }
}
