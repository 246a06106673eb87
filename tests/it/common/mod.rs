//! Helpers shared by the tests that start real runs: each run gets its own output directory
//! (and, through `anpid run`, its own run id and iceoryx2 domain), so tests never collide.

pub mod net;
pub mod relay;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use rustix::process::{Pid, Signal};
use serde_json::Value;

pub const ANPID: &str = env!("CARGO_BIN_EXE_anpid");

/// This test process's scratch directory, `$TMPDIR/anpid-tests/<parent pid>-<pid>`. The first
/// call removes what ended test processes left there, except those of a `cargo test` still
/// running (a parent named `cargo`): the files of a failed test stay until the next run, and
/// runs never pile up in the temporary directory.
pub fn scratch_root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let alive = |pid: u32| Path::new(&format!("/proc/{pid}")).exists();
        let a_running_cargo = |pid: u32| {
            std::fs::read_to_string(format!("/proc/{pid}/comm"))
                .is_ok_and(|name| name.trim_end() == "cargo")
        };
        let all = std::env::temp_dir().join("anpid-tests");
        for entry in std::fs::read_dir(&all).into_iter().flatten().flatten() {
            let Some((parent, pid)) = entry.file_name().to_str().and_then(|name| {
                let (parent, pid) = name.split_once('-')?;
                Some((parent.parse::<u32>().ok()?, pid.parse::<u32>().ok()?))
            }) else {
                continue;
            };
            if !alive(pid) && !a_running_cargo(parent) {
                // Another test process may be removing it at the same time.
                let _ = std::fs::remove_dir_all(entry.path());
            }
        }
        let root = all.join(format!(
            "{}-{}",
            std::os::unix::process::parent_id(),
            std::process::id()
        ));
        std::fs::create_dir_all(&root).expect("the test scratch directory can be created");
        root
    })
}

/// `name` in this test process's [`scratch_root`], created if missing.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = scratch_root().join(name);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A fresh, empty directory for one test's runs, in [`scratch_root`].
pub fn out_dir(test: &str) -> PathBuf {
    let dir = scratch_root().join(test);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `anpid ARGS…`. With `ANPID_RECORD_OUTCOMES=FILE` each call's arguments, exit code
/// and stderr are appended to FILE as one JSON line, scratch paths written `$SCRATCH`:
/// `scripts/snapshot.sh` keeps the bad-input matrix of one build this way, to compare with
/// another's.
pub fn anpid(args: &[&str]) -> Output {
    let output = Command::new(ANPID).args(args).output().expect("anpid runs");
    if let Some(file) = std::env::var_os("ANPID_RECORD_OUTCOMES") {
        let scratch = scratch_root().to_string_lossy().into_owned();
        let unscratched = |text: &str| text.replace(&scratch, "$SCRATCH");
        let line = serde_json::json!({
            "args": args.iter().map(|arg| unscratched(arg)).collect::<Vec<_>>(),
            "code": output.status.code(),
            "stderr": unscratched(&text(&output.stderr)),
        });
        use std::io::Write;
        let mut record = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(file)
            .expect("the outcome record opens");
        writeln!(record, "{line}").expect("the outcome record is written");
    }
    output
}

pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The one run directory under `out`.
pub fn run_dir(out: &Path) -> PathBuf {
    std::fs::read_dir(out)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .find(|path| path.is_dir())
        .expect("a run directory")
}

/// The JSON report `anpid run --json` printed.
pub fn report_of(output: &Output) -> Value {
    serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "no JSON report ({e}):\nstdout: {}\nstderr: {}",
            text(&output.stdout),
            text(&output.stderr)
        )
    })
}

/// `anpid run --json --out <fresh dir> extra…`: its output, report and run directory.
pub fn run(test: &str, extra: &[&str]) -> (Output, Value, PathBuf) {
    run_with_env(test, extra, &[])
}

/// The controller-lost limit of the runs these helpers start, unless a test sets its own: two
/// tests' runs share CPU 0 under SCHED_FIFO, so a controller may wait for the other run's
/// plant for tens of ms, which the default (50 ms) would end as `controller_lost`. These runs
/// are not about that limit (`controller_stall.rs` is).
fn lenient_controller_lost(extra: &[&str]) -> Vec<String> {
    let sets_a_limit = extra.iter().any(|arg| {
        arg.contains("loop.max_consecutive_misses") || arg.contains("loop.controller_lost_after_ms")
    });
    if sets_a_limit {
        Vec::new()
    } else {
        vec!["--set".into(), "loop.controller_lost_after_ms=2000".into()]
    }
}

pub fn run_with_env(test: &str, extra: &[&str], env: &[(&str, &str)]) -> (Output, Value, PathBuf) {
    let out = out_dir(test);
    let mut command = Command::new(ANPID);
    command
        .args(["run", "--json", "--out"])
        .arg(&out)
        .args(extra)
        .args(lenient_controller_lost(extra));
    for (key, value) in env {
        command.env(key, value);
    }
    let output = command.output().expect("anpid runs");
    let report = report_of(&output);
    let dir = run_dir(&out);
    (output, report, dir)
}

/// The pid of the run's `name` process (a child of the launcher, found by its command line).
pub fn child_pid(dir: &Path, name: &str) -> Option<i32> {
    let needle = format!("{name}\0--config\0{}", dir.join("config.toml").display());
    std::fs::read_dir("/proc")
        .ok()?
        .filter_map(Result::ok)
        .filter_map(|entry| entry.file_name().to_str()?.parse::<i32>().ok())
        .find(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|cmdline| String::from_utf8_lossy(&cmdline).contains(&needle))
        })
}

/// Starts a 30 s run and waits until its three processes exist and have run for a while.
// The child goes back to the caller, which waits for it (`finish`).
#[allow(clippy::zombie_processes)]
pub fn start_long_run(test: &str, extra: &[&str]) -> (Child, PathBuf) {
    let out = out_dir(test);
    let child = Command::new(ANPID)
        .args(["run", "--json", "--duration", "30", "--out"])
        .arg(&out)
        .args(extra)
        .args(lenient_controller_lost(extra))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    loop {
        let dir = std::fs::read_dir(&out)
            .ok()
            .and_then(|mut entries| entries.next())
            .and_then(Result::ok)
            .map(|entry| entry.path());
        if let Some(dir) = dir
            && ["plant", "controller", "logger"]
                .iter()
                .all(|name| child_pid(&dir, name).is_some())
        {
            // Let the loop run for a while.
            std::thread::sleep(Duration::from_millis(1500));
            return (child, dir);
        }
        if started.elapsed() >= Duration::from_secs(30) {
            let mut child = child;
            let _ = child.kill();
            let _ = child.wait();
            panic!("the run did not start");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The binaries next to `anpid` (`anpid-plant` …).
pub fn sibling(name: &str) -> PathBuf {
    Path::new(ANPID).with_file_name(name)
}

/// `kill(pid, signal)`, its result ignored (the process may be gone already).
pub fn kill(pid: i32, signal: Signal) {
    let pid = Pid::from_raw(pid).expect("a process id, not 0");
    let _ = rustix::process::kill_process(pid, signal);
}

/// Waits for the launcher and returns its output and JSON report.
pub fn finish(child: Child) -> (Output, Value) {
    let output = child.wait_with_output().unwrap();
    let report = report_of(&output);
    (output, report)
}

/// Waits (generously: a loaded VM) until `done` holds; false if it never did.
pub fn eventually(limit: Duration, mut done: impl FnMut() -> bool) -> bool {
    let started = Instant::now();
    while started.elapsed() < limit {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    done()
}

/// `target/<profile>/examples/custom_controller`, which `cargo test` builds with the tests
/// (`cargo test --test X` alone does not: build it with `cargo build --example custom_controller`).
/// Missing: a failure under `CI`, else None with a note.
pub fn example_binary() -> Option<PathBuf> {
    let deps = std::env::current_exe().ok()?.parent()?.to_path_buf();
    let path = deps.parent()?.join("examples").join("custom_controller");
    if path.is_file() {
        return Some(path);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "the custom_controller example was not built"
    );
    eprintln!("SKIPPED: target/*/examples/custom_controller is missing (cargo test builds it)");
    None
}

/// A loopback port for a server under test, free when asked, and below the kernel's ephemeral
/// range. A port from `bind(…:0)` is in that range: once released, any client's `connect` (the
/// live-view clients of a parallel test, retrying every 50 ms) may take it as its source port,
/// and the server's own bind then fails with "address in use".
pub fn free_listen_port() -> u16 {
    let ephemeral_low = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|range| range.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    let low = 10_000u16.min(ephemeral_low / 2);
    let span = u32::from(ephemeral_low - low);
    // Parallel tests start from different places (pid, clock), then probe in order.
    let seed = std::process::id()
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |since| since.subsec_nanos());
    (0..span)
        .map(|step| low + ((seed.wrapping_add(step.wrapping_mul(7919))) % span) as u16)
        .find(|&port| std::net::TcpListener::bind(("127.0.0.1", port)).is_ok())
        .expect("a free loopback port below the ephemeral range")
}

/// The interpreter the Python tests use: `$ANPID_PYTHON` (`.ci/run` makes a venv), else
/// `python3`.
pub fn python() -> String {
    std::env::var("ANPID_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

/// [`python`] if it can `import MODULES` (comma-separated). Without them the test fails under
/// CI (`CI` set) and is skipped, loudly, elsewhere; `requirements` says what to install.
pub fn python_with(modules: &str, requirements: &str) -> Option<String> {
    let python = python();
    let ready = Command::new(&python)
        .args(["-c", &format!("import {modules}")])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|status| status.success());
    if ready {
        return Some(python);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "{python} lacks {modules}: pip install {requirements}"
    );
    eprintln!("SKIPPED: {python} lacks {modules} (pip install {requirements})");
    None
}

/// Both streams of a finished command, for an assertion's message.
pub fn output_text(output: &Output) -> String {
    format!(
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

/// The shell command that starts the example Python PD controller with `python`.
pub fn pd_command(python: &str) -> String {
    format!(
        "{python} {}/examples/python/pd_controller.py",
        env!("CARGO_MANIFEST_DIR")
    )
}

/// Runs `attempt` — a test's run and the check that it saw what the test is about — up to
/// twice. An attempt returns `Err(reason)` when the shared machine kept it from observing that
/// (records lost under load, the run broken for another reason); the second such attempt fails
/// the test with both reasons. A test never passes having checked less.
pub fn observed<T>(what: &str, mut attempt: impl FnMut(u32) -> Result<T, String>) -> T {
    let mut reasons = Vec::new();
    for number in 1..=2 {
        match attempt(number) {
            Ok(value) => return value,
            Err(reason) => {
                eprintln!("RETRY: {what}: attempt {number} could not observe it: {reason}");
                reasons.push(reason);
            }
        }
    }
    panic!(
        "{what}: not observed in two attempts: {}",
        reasons.join("; then ")
    )
}

/// Writes a link secret to `path`, owner-only as `--secret-file` requires.
pub fn write_secret(path: &Path, text: &str) {
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::write(path, text).unwrap();
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).unwrap();
}
