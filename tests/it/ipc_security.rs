//! Another local user against a run, with a real second user (created with `useradd` when the
//! test runs as root, removed again even when the test fails): it runs its own `anpid run` at
//! the same time; it cannot read or write the run's shared memory, enter its runtime directory,
//! or reach its services through anpid; files it pre-creates under the names that used to be
//! predictable do not stop the run, which completes bit-identical to the in-process simulation.
//!
//! Not root: the test says so and passes, except under CI (`CI` set), where it fails.

use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use rustix::process::{Pid, Signal, kill_process};
use serde_json::Value;

const ANPID: &str = env!("CARGO_BIN_EXE_anpid");

/// A temporary user, deleted on drop with the files it left in /dev/shm and /tmp.
struct TempUser {
    name: String,
    uid: u32,
    gid: u32,
}

impl TempUser {
    fn create(tag: char) -> Self {
        let name = format!("anpid{tag}{}", std::process::id());
        let added = retry_while_passwd_is_locked(|| {
            Command::new("useradd")
                .args(["--no-create-home", "--user-group", "--shell", "/bin/sh"])
                .arg(&name)
                .status()
                .expect("useradd runs")
                .success()
        });
        assert!(added, "useradd {name} failed");
        let id = |flag: &str| -> u32 {
            let output = Command::new("id").args([flag, &name]).output().unwrap();
            String::from_utf8_lossy(&output.stdout)
                .trim()
                .parse()
                .unwrap()
        };
        let (uid, gid) = (id("-u"), id("-g"));
        Self { name, uid, gid }
    }

    /// `program` as this user, with a minimal environment of its own.
    fn command(&self, program: impl AsRef<std::ffi::OsStr>, home: &Path) -> Command {
        let mut command = Command::new(program);
        command
            .env_clear()
            .env("PATH", "/usr/sbin:/usr/bin:/sbin:/bin")
            .env("HOME", home)
            .current_dir(home)
            .uid(self.uid)
            .gid(self.gid)
            .stdin(Stdio::null());
        command
    }
}

/// The user database is locked while another useradd or userdel runs (the tests run in
/// parallel): try again a few times.
fn retry_while_passwd_is_locked(mut attempt: impl FnMut() -> bool) -> bool {
    for _ in 0..50 {
        if attempt() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

/// The processes running as `uid`: only this test's, since the user exists for it alone (the
/// other user's `anpid run` starts its own plant, controller and logger).
fn processes_of(uid: u32) -> Vec<i32> {
    use std::os::unix::fs::MetadataExt;
    std::fs::read_dir("/proc")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let pid: i32 = entry.file_name().to_str()?.parse().ok()?;
            (entry.metadata().ok()?.uid() == uid).then_some(pid)
        })
        .collect()
}

impl Drop for TempUser {
    fn drop(&mut self) {
        // A failed test may leave the other user's run going: end it, by pid, before userdel.
        for pid in processes_of(self.uid) {
            if let Some(pid) = Pid::from_raw(pid) {
                let _ = kill_process(pid, Signal::KILL);
            }
        }
        let started = Instant::now();
        while !processes_of(self.uid).is_empty() && started.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = std::fs::remove_dir_all(format!("/tmp/anpid-{}", self.uid));
        let _ = std::fs::remove_dir_all(format!("/dev/shm/anpid-{}", self.uid));
        for entry in std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
        {
            use std::os::unix::fs::MetadataExt;
            if entry.metadata().is_ok_and(|m| m.uid() == self.uid) {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        let removed = retry_while_passwd_is_locked(|| {
            Command::new("userdel")
                .arg(&self.name)
                .status()
                .is_ok_and(|status| status.success())
        });
        if !removed {
            eprintln!("warning: could not remove the test user {}", self.name);
        }
    }
}

/// Children that are killed and reaped on drop, so a failing test leaves no process behind.
struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for child in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn running_as_root() -> bool {
    rustix::process::geteuid().is_root()
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let started = Instant::now();
    while !done() {
        assert!(started.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn text(output: &Output) -> String {
    format!(
        "status {:?}\nstdout: {}\nstderr: {}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

/// A directory the other user owns (0700), for its HOME and run output.
fn owned_dir(user: &TempUser, path: PathBuf) -> PathBuf {
    std::fs::create_dir_all(&path).unwrap();
    std::os::unix::fs::chown(&path, Some(user.uid), Some(user.gid)).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o700)).unwrap();
    path
}

#[test]
fn another_user_can_neither_read_nor_inject_nor_block_and_runs_its_own() {
    if !running_as_root() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: this test needs root to create a second user"
        );
        eprintln!("note: skipped: creating a second user needs root");
        return;
    }
    let scratch = tempfile::tempdir().unwrap();
    // A world-executable copy of the binary, outside any private directory.
    let bin_dir = scratch.path().join("bin");
    std::fs::create_dir(&bin_dir).unwrap();
    std::fs::set_permissions(scratch.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&bin_dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let binary = bin_dir.join("anpid");
    std::fs::copy(ANPID, &binary).unwrap();
    std::fs::set_permissions(&binary, std::fs::Permissions::from_mode(0o755)).unwrap();

    let user = TempUser::create('s');
    let home = owned_dir(&user, scratch.path().join("home"));
    let run_id = format!("sec{}", std::process::id());

    // Before the run: the other user pre-creates the node counter under the name it had when
    // the run id was the whole prefix (what made `manual` and `bench1` blockable), world-writable.
    let predictable = format!("/dev/shm/anpid_{run_id}_node.0_10_0.global_mgmt");
    let planted = user
        .command("/bin/sh", &home)
        .args([
            "-c",
            "umask 0; printf garbage-garbage-garbage > \"$1\"",
            "sh",
        ])
        .arg(&predictable)
        .output()
        .unwrap();
    assert!(planted.status.success(), "{}", text(&planted));

    // Root's run, started by hand (a known run id), and the other user's own run, in parallel.
    let root_dir = PathBuf::from("/tmp/anpid-0");
    let out = scratch.path().join("root-run");
    std::fs::create_dir(&out).unwrap();
    let mut root_run = Children(
        ["plant", "controller", "logger"]
            .iter()
            .map(|process| {
                Command::new(ANPID)
                    .args([process, "--run-id", &run_id, "--out"])
                    .arg(&out)
                    .args([
                        "--set",
                        "run.duration_s=3",
                        "--set",
                        "loop.mode=\"lockstep\"",
                    ])
                    .env("ANPID_RUNTIME_DIR", &root_dir)
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect(),
    );
    let user_out = owned_dir(&user, scratch.path().join("home/runs"));
    let user_run = user
        .command(&binary, &home)
        .args([
            "run",
            "--json",
            "--mode",
            "lockstep",
            "--duration",
            "1",
            "--out",
        ])
        .arg(&user_out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let user_run = Children(vec![user_run]);

    let mut prefix = None;
    wait_for("root's run to connect", Duration::from_secs(60), || {
        prefix = std::fs::read_to_string(root_dir.join("runs").join(&run_id))
            .ok()
            .map(|salt| format!("anpid_{}_", salt.trim()));
        prefix.as_ref().is_some_and(|prefix| {
            std::fs::read_dir("/dev/shm")
                .unwrap()
                .flatten()
                .filter(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    name.starts_with(prefix.as_str()) && name.ends_with(".connection")
                })
                .count()
                >= 5
        })
    });
    let prefix = prefix.unwrap();
    let segments: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    assert!(segments.len() >= 10, "{segments:?}");
    // One node counter: the private one anpid created, which iceoryx2 then opened.
    let counters = segments
        .iter()
        .filter(|p| p.to_string_lossy().ends_with(".global_mgmt"))
        .count();
    assert_eq!(counters, 1, "{segments:?}");
    for segment in &segments {
        // 0600, or 0200 while iceoryx2 initialises a segment.
        let mode = segment.metadata().unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{} has mode {mode:o}", segment.display());
    }

    // The other user tries every segment of the live run, for reading and for writing, and
    // the runtime directory.
    let probe = user
        .command("/bin/sh", &home)
        .args([
            "-c",
            r#"for f in "$@"; do
                 if cat "$f" > /dev/null 2>&1; then echo "READ $f"; fi
                 if (printf x >> "$f") 2> /dev/null; then echo "WROTE $f"; fi
               done
               if ls /tmp/anpid-0 > /dev/null 2>&1; then echo "LISTED /tmp/anpid-0"; fi
               if cat /tmp/anpid-0/runs/* > /dev/null 2>&1; then echo "READ run file"; fi"#,
            "sh",
        ])
        .args(&segments)
        .output()
        .unwrap();
    assert!(probe.status.success(), "{}", text(&probe));
    assert_eq!(
        String::from_utf8_lossy(&probe.stdout),
        "",
        "{}",
        text(&probe)
    );

    // Through anpid: the same run id is another domain for the other user.
    let controller = user
        .command(&binary, &home)
        .args(["controller", "--run-id", &run_id])
        .args(["--set", "loop.connect_timeout_ms=500"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&controller.stderr);
    assert_eq!(controller.status.code(), Some(1), "{}", text(&controller));
    assert!(stderr.contains("did not appear within 500 ms"), "{stderr}");
    assert!(
        stderr.contains(&format!("/dev/shm/anpid-{}/iceoryx2/", user.uid)),
        "{stderr}"
    );
    // Pointed at root's directory, anpid refuses it.
    let intruder = user
        .command(&binary, &home)
        .args(["controller", "--run-id", &run_id])
        .env("ANPID_RUNTIME_DIR", &root_dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&intruder.stderr);
    assert_eq!(intruder.status.code(), Some(1), "{}", text(&intruder));
    assert!(stderr.contains("belongs to uid 0, not to you"), "{stderr}");

    // Both runs complete; root's is exactly the in-process simulation (nothing was injected).
    for (process, child) in ["plant", "controller", "logger"]
        .iter()
        .zip(root_run.0.iter_mut())
    {
        let status = child.wait().unwrap();
        assert!(status.success(), "root's {process}: {status}");
    }
    root_run.0.clear();
    let summary = |name: &str| -> Value {
        serde_json::from_str(&std::fs::read_to_string(out.join(format!("{name}.json"))).unwrap())
            .unwrap()
    };
    let (plant, controller, logger) = (summary("plant"), summary("controller"), summary("logger"));
    assert_eq!(plant["cycles_completed"], 3001, "{plant:#}");
    assert_eq!(controller["cycles_processed"], 3001, "{controller:#}");
    assert_eq!(controller["states_skipped"], 0);
    assert_eq!(logger["cycles_logged"], 3001, "{logger:#}");
    assert_eq!(logger["lost_records"]["total"], 0);
    let sim = Command::new(ANPID)
        .args(["sim", "--json", "--set", "run.duration_s=3"])
        .output()
        .unwrap();
    let sim: Value = serde_json::from_slice(&sim.stdout).unwrap();
    assert_eq!(plant["final_q"], sim["final"]["q"]);
    assert_eq!(plant["final_dq"], sim["final"]["dq"]);

    let mut user_run = user_run;
    let user_output = user_run.0.pop().unwrap().wait_with_output().unwrap();
    assert!(user_output.status.success(), "{}", text(&user_output));
    let report: Value = serde_json::from_slice(&user_output.stdout).unwrap();
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["cycles_completed"], 1001);
    assert_eq!(report["lost_records"], 0);
    // The other user's runtime directory is its own and private.
    {
        use std::os::unix::fs::MetadataExt;
        let meta = std::fs::metadata(format!("/dev/shm/anpid-{}", user.uid)).unwrap();
        assert_eq!((meta.uid(), meta.mode() & 0o777), (user.uid, 0o700));
    }
    // The planted file is still there, untouched and unused.
    assert_eq!(
        std::fs::read_to_string(&predictable).unwrap(),
        "garbage-garbage-garbage"
    );
    // What the finished run kept (its node counter) goes with `anpid clean`.
    let clean = Command::new(ANPID)
        .args(["clean", "--json"])
        .env("ANPID_RUNTIME_DIR", &root_dir)
        .output()
        .unwrap();
    assert!(clean.status.success(), "{}", text(&clean));
    assert!(
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .all(|e| !e.file_name().to_string_lossy().starts_with(&prefix))
    );
}

#[test]
fn root_refuses_a_runtime_directory_another_user_made() {
    if !running_as_root() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: this test needs root to create a second user"
        );
        eprintln!("note: skipped: creating a second user needs root");
        return;
    }
    let user = TempUser::create('f');
    // Under /tmp, not $TMPDIR: a long $TMPDIR makes the directory too long for iceoryx2's socket
    // names, and the refusal would be for that instead.
    let scratch = tempfile::tempdir_in("/tmp").unwrap();
    // What another user could do to /tmp/anpid-0 if root had none yet.
    let foreign = owned_dir(&user, scratch.path().join("anpid-0"));
    for args in [&["controller", "--run-id", "foreign"][..], &["clean"]] {
        let output = Command::new(ANPID)
            .args(args)
            .env("ANPID_RUNTIME_DIR", &foreign)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(1), "{}", text(&output));
        assert!(
            stderr.contains(&format!("belongs to uid {}, not to you (uid 0)", user.uid)),
            "{stderr}"
        );
    }
    assert_eq!(std::fs::read_dir(&foreign).unwrap().count(), 0);
}
