//! What runs leave behind and how waits end, with real processes and real shared memory: a run
//! killed with SIGKILL leaves its files, `anpid clean` (and `anpid run` at its start) removes them
//! without touching a live run; opening fails at once on a wrong message type; SIGTERM ends the
//! wait for a plant; an unusable runtime directory is refused with a sentence.
//!
//! Tests that count files use a private runtime directory (`ANPID_RUNTIME_DIR`), so that no
//! other test's `anpid run` cleans their dead runs first.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use rustix::process::{Pid, Signal, kill_process};
use serde_json::Value;

const ANPID: &str = env!("CARGO_BIN_EXE_anpid");

/// A runtime directory for one test: private, as anpid requires. On drop, `anpid clean` removes
/// what the test's finished runs kept in /dev/shm (their node counters), then the directory goes.
struct Runtime(tempfile::TempDir);

impl Runtime {
    fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for Runtime {
    fn drop(&mut self) {
        let _ = anpid_in(self.path(), &["clean"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

fn runtime_dir() -> Runtime {
    let dir = tempfile::tempdir().unwrap();
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
    Runtime(dir)
}

/// Children that are killed and reaped on drop, so that a failing test leaves no process behind.
struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn anpid_in(runtime: &Path, args: &[&str]) -> Command {
    let mut command = Command::new(ANPID);
    command.args(args).env("ANPID_RUNTIME_DIR", runtime);
    command
}

fn output_of(command: &mut Command) -> Output {
    command.stdin(Stdio::null()).output().expect("anpid starts")
}

/// The domain prefix of `run_id` in `runtime`, once its first process has drawn it.
fn prefix_of(runtime: &Path, run_id: &str) -> Option<String> {
    let salt = std::fs::read_to_string(runtime.join("runs").join(run_id)).ok()?;
    Some(format!("anpid_{}_", salt.trim()))
}

/// The files of a domain: in /dev/shm and under the runtime directory's iceoryx2 root.
fn domain_files(runtime: &Path, prefix: &str) -> (Vec<PathBuf>, Vec<PathBuf>) {
    let shm = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect();
    let mut root = Vec::new();
    let mut dirs = vec![runtime.join("iceoryx2")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            if entry.file_type().unwrap().is_dir() {
                dirs.push(entry.path());
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                root.push(entry.path());
            }
        }
    }
    (shm, root)
}

fn node_monitors(runtime: &Path, prefix: &str) -> usize {
    let (_, root) = domain_files(runtime, prefix);
    root.iter()
        .filter(|p| p.to_string_lossy().ends_with(".node_monitor"))
        .count()
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let started = Instant::now();
    while !done() {
        assert!(started.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Plant, controller and logger of `run_id`, started by hand, running for a minute.
fn start_by_hand(runtime: &Path, run_id: &str) -> Children {
    let children = ["plant", "controller", "logger"]
        .iter()
        .map(|process| {
            anpid_in(runtime, &[process, "--run-id", run_id])
                .args([
                    "--set",
                    "run.duration_s=60",
                    "--set",
                    "loop.mode=\"lockstep\"",
                ])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("a process starts")
        })
        .collect();
    Children(children)
}

/// A run whose three processes were killed with SIGKILL once connected: its prefix.
fn killed_run(runtime: &Path, run_id: &str) -> String {
    let mut processes = start_by_hand(runtime, run_id);
    let mut prefix = None;
    wait_for("three nodes", Duration::from_secs(60), || {
        prefix = prefix.take().or_else(|| prefix_of(runtime, run_id));
        prefix
            .as_deref()
            .is_some_and(|p| node_monitors(runtime, p) == 3)
    });
    let prefix = prefix.unwrap();
    // Connected: the logger has subscribed to every channel.
    wait_for("connections", Duration::from_secs(60), || {
        domain_files(runtime, &prefix)
            .0
            .iter()
            .filter(|p| p.to_string_lossy().ends_with(".connection"))
            .count()
            >= 5
    });
    // All three at once: killed one by one, a survivor may notice a dead peer and end cleanly
    // (its node then is not a dead one) before its own SIGKILL.
    for process in &mut processes.0 {
        process.kill().unwrap();
    }
    for process in &mut processes.0 {
        process.wait().unwrap();
    }
    prefix
}

#[test]
fn clean_removes_a_killed_run_and_leaves_a_live_run_alone() {
    let runtime = runtime_dir();
    let out = tempfile::tempdir().unwrap();
    let live = anpid_in(
        runtime.path(),
        &["run", "--json", "--mode", "lockstep", "--duration", "8"],
    )
    .arg("--out")
    .arg(out.path())
    .stdin(Stdio::null())
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let mut live = Children(vec![live]);
    let dead_id = format!("dead-{}", std::process::id());
    let runs = runtime.path().join("runs");
    wait_for("the live run", Duration::from_secs(60), || {
        std::fs::read_dir(&runs).is_ok_and(|entries| {
            entries
                .flatten()
                .any(|e| e.file_name().to_string_lossy() != dead_id.as_str())
        })
    });

    let prefix = killed_run(runtime.path(), &dead_id);
    let (shm, root) = domain_files(runtime.path(), &prefix);
    assert!(
        shm.len() >= 10,
        "shared memory left by the killed run: {shm:?}"
    );
    assert!(
        root.len() >= 10,
        "iceoryx2 files left by the killed run: {root:?}"
    );
    let shm_bytes: u64 = shm.iter().map(|p| p.metadata().unwrap().len()).sum();

    let cleaned = output_of(&mut anpid_in(runtime.path(), &["clean", "--json"]));
    assert!(
        cleaned.status.success(),
        "{}",
        String::from_utf8_lossy(&cleaned.stderr)
    );
    let report: Value = serde_json::from_slice(&cleaned.stdout).unwrap();
    let removed = report["removed"].as_array().unwrap();
    assert_eq!(removed.len(), 1, "{report:#}");
    assert_eq!(removed[0]["run_id"], dead_id.as_str());
    assert_eq!(removed[0]["domain"], prefix.as_str());
    // Every node of the killed run that was still registered is dead (one may have ended
    // cleanly on a loaded machine between the kills); its files are what counts.
    let dead_nodes = removed[0]["dead_nodes"].as_u64().unwrap();
    assert!((1..=3).contains(&dead_nodes), "{report:#}");
    assert_eq!(removed[0]["files"], (shm.len() + root.len()) as u64);
    assert!(removed[0]["bytes"].as_u64().unwrap() >= shm_bytes);
    assert_eq!(removed[0]["remaining"], serde_json::json!([]));
    let live_runs = report["live"].as_array().unwrap().clone();
    assert_eq!(live_runs.len(), 1, "{report:#}");
    assert_eq!(domain_files(runtime.path(), &prefix), (vec![], vec![]));
    assert!(!runs.join(&dead_id).exists());

    let output = live.0.pop().unwrap().wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let run: Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(run["succeeded"], true, "{run:#}");
    assert_eq!(run["cycles_completed"], 8001);
    assert_eq!(run["lost_records"], 0);
    assert_eq!(live_runs[0], run["run_id"]);
    // The finished run removed its own files; nothing of either run is left.
    let again = output_of(&mut anpid_in(runtime.path(), &["clean", "--json"]));
    let again: Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(again["removed"], serde_json::json!([]), "{again:#}");
    assert_eq!(again["live"], serde_json::json!([]), "{again:#}");
}

#[test]
fn anpid_run_removes_dead_runs_before_it_starts() {
    let runtime = runtime_dir();
    let out = tempfile::tempdir().unwrap();
    let dead_id = format!("crashed-{}", std::process::id());
    let prefix = killed_run(runtime.path(), &dead_id);
    assert!(!domain_files(runtime.path(), &prefix).0.is_empty());
    let output = output_of(
        anpid_in(
            runtime.path(),
            &["run", "--json", "--mode", "lockstep", "--duration", "0.2"],
        )
        .arg("--out")
        .arg(out.path()),
    );
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert_eq!(domain_files(runtime.path(), &prefix), (vec![], vec![]));
    let runs: Vec<_> = std::fs::read_dir(runtime.path().join("runs"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert!(runs.is_empty(), "{runs:?}");
}

#[test]
fn a_service_with_another_message_type_fails_at_once_with_the_cause() {
    use anpid::ipc::{self, IpcSetupError, RunNames, Services};
    let names = RunNames::new(&format!("impostor-{}", std::process::id())).unwrap();
    let impostor = ipc::create_node(&names, "impostor").unwrap();
    let _state = impostor
        .service_builder(&iceoryx2::prelude::ServiceName::new(&names.state()).unwrap())
        .publish_subscribe::<u64>()
        .create()
        .unwrap();
    let node = ipc::create_node(&names, "controller").unwrap();
    // A timeout far beyond the test: only an immediate failure passes.
    let error = match Services::open(&node, &names, Duration::from_secs(3600)) {
        Ok(_) => panic!("opened a service of another type"),
        Err(error) => error,
    };
    assert!(
        matches!(&error, IpcSetupError::IncompatibleTypes { service, expected, .. }
            if *service == names.state() && *expected == "anpid::StateMsg.v2"),
        "{error:?}"
    );
    let message = error.to_string();
    assert!(
        message.contains("exists with another message type"),
        "{message}"
    );
    assert_eq!(
        std::error::Error::source(&error).map(ToString::to_string),
        Some("PublishSubscribeOpenError::IncompatibleTypes".to_owned())
    );
    drop((node, _state, impostor));
    ipc::remove_run_leftovers(&names).unwrap();
}

#[test]
fn sigterm_ends_the_wait_for_a_plant_that_never_comes() {
    for process in ["controller", "logger"] {
        let runtime = runtime_dir();
        let run_id = format!("waiting-{process}");
        let child = anpid_in(runtime.path(), &[process, "--run-id", &run_id])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut child = Children(vec![child]);
        // The run file appears when the node is created, after the signal handler is in place.
        wait_for("the node", Duration::from_secs(60), || {
            prefix_of(runtime.path(), &run_id).is_some()
        });
        std::thread::sleep(Duration::from_millis(100));
        // The pid is our unreaped child.
        let _ = kill_process(Pid::from_child(&child.0[0]), Signal::TERM);
        let output = child.0.pop().unwrap().wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        // Asked to stop, it stopped: 128 + SIGTERM, as a process interrupted in its loop,
        // and no error of its own.
        assert_eq!(output.status.code(), Some(143), "{process}: {stderr}");
        assert!(!stderr.contains("error"), "{process}: {stderr}");
    }
}

#[test]
fn a_missing_plant_is_reported_with_where_it_was_looked_for() {
    let runtime = runtime_dir();
    let output = output_of(&mut anpid_in(
        runtime.path(),
        &[
            "controller",
            "--run-id",
            "nobody",
            "--set",
            "loop.connect_timeout_ms=200",
        ],
    ));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("service `anpid/nobody/state` did not appear within 200 ms"),
        "{stderr}"
    );
    let root = format!("{}/iceoryx2/", runtime.path().display());
    assert!(stderr.contains(&root), "{stderr}");
    assert!(
        stderr.contains("PublishSubscribeOpenError::DoesNotExist"),
        "{stderr}"
    );
}

#[test]
fn an_unsafe_runtime_directory_is_refused_with_a_sentence() {
    let base = tempfile::tempdir().unwrap();
    let open = base.path().join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o755)).unwrap();
    let link = base.path().join("link");
    std::os::unix::fs::symlink(&open, &link).unwrap();
    let long = base.path().join("x".repeat(60));
    let cases: [(&Path, &str); 4] = [
        (&open, "has mode 0755"),
        (&link, "is a symbolic link"),
        (Path::new("relative/dir"), "is not an absolute path"),
        (&long, "is too long"),
    ];
    for (dir, expected) in cases {
        for args in [&["controller"][..], &["clean"]] {
            let output = output_of(&mut anpid_in(dir, args));
            let stderr = String::from_utf8_lossy(&output.stderr);
            assert_eq!(output.status.code(), Some(1), "{args:?} {dir:?}: {stderr}");
            assert!(stderr.contains(expected), "{args:?} {dir:?}: {stderr}");
            assert!(!stderr.contains("panicked"), "{stderr}");
        }
    }
    // Nothing was created through the refused directories.
    assert_eq!(std::fs::read_dir(&open).unwrap().count(), 0);
}
