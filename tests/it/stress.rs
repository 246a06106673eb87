//! Runs under a real stress-ng load. Every test that loads the machine is in this one binary
//! (cargo runs test binaries one after another, so none of them runs beside the other
//! real-process tests) and takes [`MACHINE`] first, so they also run one at a time here.
//!
//! Needs `stress-ng` (`.ci/run` installs it). Without it the tests fail under CI (`CI` set) and
//! are skipped, loudly, elsewhere.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anpid::platform::load::{CorePlacement, LoadGuard, LoadOptions, LoadSpec, group_exists};
use rustix::process::Signal;

use crate::common;

const ANPID: &str = env!("CARGO_BIN_EXE_anpid");

/// One loaded test at a time.
static MACHINE: Mutex<()> = Mutex::new(());

fn machine() -> std::sync::MutexGuard<'static, ()> {
    MACHINE
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn stress_ng_present() -> bool {
    let present = Command::new("stress-ng")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|status| status.success());
    if !present {
        assert!(
            std::env::var_os("CI").is_none(),
            "stress-ng is missing under CI: `.ci/run` must install it (apt-get install stress-ng)"
        );
        eprintln!("SKIPPED: stress-ng is not installed (apt-get install stress-ng)");
    }
    present
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn anpid(args: &[&str]) -> Output {
    Command::new(ANPID)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("the anpid binary runs")
}

/// Processes whose command line mentions `needle` (a run's unique scratch path).
fn processes_mentioning(needle: &str) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .filter_map(Result::ok)
        .filter_map(|entry| {
            let pid: u32 = entry.file_name().to_str()?.parse().ok()?;
            let cmdline = std::fs::read(entry.path().join("cmdline")).ok()?;
            String::from_utf8_lossy(&cmdline)
                .replace('\0', " ")
                .contains(needle)
                .then_some(pid)
        })
        .collect()
}

fn only_run_dir(out: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .expect("out dir")
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .filter(|path| path.is_dir())
        .collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    dirs[0].clone()
}

#[test]
fn a_run_under_load_records_the_load_in_the_report_and_the_log() {
    let _machine = machine();
    if !stress_ng_present() {
        return;
    }
    let (_out, run, dir, report) = crate::common::observed("a sound run under load", |_| {
        let out = tempfile::tempdir().unwrap();
        let run = anpid(&[
            "run",
            "--duration",
            "1",
            "--stress",
            "cpu",
            "--baseline",
            "--json",
            "--out",
            out.path().to_str().unwrap(),
        ]);
        let dir = only_run_dir(out.path());
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap())
                .unwrap_or_else(|e| panic!("report.json: {e}\n{}", text(&run.stderr)));
        if report["succeeded"] == true {
            Ok((out, run, dir, report))
        } else {
            assert_eq!(run.status.code(), Some(1), "{report}");
            Err(format!("the run failed: {}", report["errors"]))
        }
    });
    let load = &report["load"];
    assert_eq!(load["spec"], "cpu", "{load}");
    assert_eq!(load["generator"], "stress-ng");
    assert!(
        load["version"].as_str().unwrap().starts_with("0."),
        "{load}"
    );
    let instances = load["instances"].as_array().unwrap();
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    // The default config pins the plant to CPU 0 and the logger to CPU 1: one cpu worker each.
    assert_eq!(instances.len(), 2, "{load}");
    for (instance, (role, cpu)) in instances
        .iter()
        .zip([("rt", 0), ("non_rt", 1.min(cpus - 1))])
    {
        assert_eq!(instance["role"], role);
        assert_eq!(instance["cpu"], cpu);
        let line = instance["command_line"].as_str().unwrap();
        assert!(line.starts_with("stress-ng --timeout "), "{line}");
        assert!(line.contains(&format!("--taskset {cpu} --cpu 1")), "{line}");
    }
    // The floor was measured in the same command, under the same load.
    assert!(
        report["baseline"]["timer_wake_late_us"]["count"]
            .as_u64()
            .unwrap()
            > 0
    );
    assert_eq!(load["lasted"], true, "{load}");
    assert!(run.status.success(), "{}", text(&run.stderr));
    // The logger recorded the same load in the MCAP metadata.
    let log = anpid::log::read_log(&dir.join("run.mcap")).expect("the run's log reads");
    let record = &log.metadata[anpid::log::metadata::LOAD];
    assert_eq!(record["spec"], "cpu");
    assert_eq!(record["version"], load["version"].as_str().unwrap());
    assert_eq!(record["instances"], "2");
    for (index, instance) in instances.iter().enumerate() {
        assert_eq!(
            record[&format!("instance.{index}.command_line")],
            instance["command_line"].as_str().unwrap()
        );
    }
    let printed = anpid(&["report", dir.join("run.mcap").to_str().unwrap()]);
    assert!(
        text(&printed.stdout).contains("under load: cpu (stress-ng "),
        "{}",
        text(&printed.stdout)
    );
    // Stopped and reaped, and its scratch directory removed.
    let scratch = dir.join("stress-ng-tmp");
    assert!(processes_mentioning(scratch.to_str().unwrap()).is_empty());
    assert!(!scratch.exists());
}

#[test]
fn sigint_mid_run_stops_the_load_and_reaps_it() {
    let _machine = machine();
    if !stress_ng_present() {
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let mut launcher = Command::new(ANPID)
        .args(["run", "--duration", "60", "--stress", "cpu", "--out"])
        .arg(out.path())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the launcher starts");
    let started = Instant::now();
    let (scratch, stress_pids) = loop {
        let dirs: Vec<PathBuf> = std::fs::read_dir(out.path())
            .map(|entries| entries.filter_map(Result::ok).map(|e| e.path()).collect())
            .unwrap_or_default();
        if let Some(dir) = dirs.first() {
            let scratch = dir.join("stress-ng-tmp");
            let pids = processes_mentioning(scratch.to_str().unwrap());
            // Both instances and a worker each are up once the plant log exists.
            if pids.len() >= 2 && dir.join("plant.log").exists() {
                break (scratch, pids);
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the load never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(500));
    // The pid is our own child.
    common::kill(launcher.id() as i32, Signal::INT);
    let waited = Instant::now();
    let status = loop {
        if let Some(status) = launcher.try_wait().unwrap() {
            break status;
        }
        assert!(
            waited.elapsed() < Duration::from_secs(60),
            "the launcher did not stop after SIGINT"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let output = launcher.wait_with_output().unwrap();
    assert!(
        !status.success(),
        "an interrupted run never exits 0: {}",
        text(&output.stdout)
    );
    let left = processes_mentioning(scratch.to_str().unwrap());
    assert!(
        left.is_empty(),
        "stress-ng left behind: {left:?} (started as {stress_pids:?})"
    );
    for pid in stress_pids {
        assert!(
            !Path::new(&format!("/proc/{pid}")).exists(),
            "stress-ng pid {pid} is still there"
        );
    }
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(only_run_dir(out.path()).join("report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["succeeded"], false);
    assert_eq!(report["status"], "interrupted");
    assert_eq!(status.code(), Some(130), "{}", text(&output.stderr));
    assert_eq!(report["load"]["spec"], "cpu");
    assert_eq!(report["load"]["lasted"], true, "{}", report["load"]);
}

#[test]
fn a_dropped_guard_stops_and_reaps_its_whole_process_group() {
    let _machine = machine();
    if !stress_ng_present() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let spec: LoadSpec = "stress-ng:--cpu 1 --cpu-load 20 --switch 1"
        .parse()
        .unwrap();
    let guard = LoadGuard::start(
        &spec,
        &CorePlacement::for_this_machine(Some(0), Some(1)),
        &LoadOptions {
            dir: dir.path().to_owned(),
            safety_timeout: Duration::from_secs(120),
        },
    )
    .expect("the load starts");
    let group = guard.process_group();
    let members: Vec<u32> = anpid::platform::load::processes()
        .into_iter()
        .filter(|&(_, _, pgid, _)| pgid == group)
        .map(|(pid, ..)| pid)
        .collect();
    // The parent, a cpu worker, and a switch worker pair at least.
    assert!(members.len() >= 3, "{members:?}");
    assert_eq!(
        guard.description().instances[0].command_line,
        format!(
            "stress-ng --timeout 120s --temp-path {} --cpu 1 --cpu-load 20 --switch 1",
            dir.path().join("stress-ng-tmp").display()
        )
    );
    drop(guard);
    assert!(!group_exists(group), "members left: {members:?}");
    assert!(dir.path().join("stress-ng.log").exists());
    assert!(!dir.path().join("stress-ng-tmp").exists());
}

#[test]
fn a_load_that_ends_early_fails_the_measurement() {
    let _machine = machine();
    if !stress_ng_present() {
        return;
    }
    let out = anpid(&[
        "baseline",
        "--duration",
        "3",
        "--stress",
        "stress-ng:--cpu 1 --timeout 1s",
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(result["load"]["lasted"], false, "{result}");
    assert!(text(&out.stderr).contains("ended during the measurement"));

    // A run: status load_failed, exit 1, the reason among the errors.
    let runs = tempfile::tempdir().unwrap();
    let run = anpid(&[
        "run",
        "--duration",
        "3",
        "--stress",
        "stress-ng:--cpu 1 --timeout 1s",
        "--json",
        "--out",
        runs.path().to_str().unwrap(),
    ]);
    assert_eq!(run.status.code(), Some(1), "{}", text(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["status"], "load_failed", "{}", report["errors"]);
    assert_eq!(report["exit_code"], 1);
    assert_eq!(report["load"]["lasted"], false);
    assert!(
        report["errors"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e.as_str().unwrap().contains("not all measured under load")),
        "{}",
        report["errors"]
    );
}

#[test]
fn bad_specs_and_a_missing_stress_ng_are_bad_input() {
    let _machine = machine();
    if !stress_ng_present() {
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let out_dir = out.path().to_str().unwrap();
    let typo = anpid(&["run", "--stress", "cpus", "--out", out_dir]);
    assert_eq!(typo.status.code(), Some(2));
    assert!(text(&typo.stderr).contains("`cpus` is not a load preset"));
    let rejected = anpid(&[
        "run",
        "--stress",
        "stress-ng:--no-such-option 1",
        "--out",
        out_dir,
    ]);
    assert_eq!(
        rejected.status.code(),
        Some(2),
        "{}",
        text(&rejected.stderr)
    );
    assert!(
        text(&rejected.stderr).contains("stress-ng rejected `stress-ng --no-such-option 1`"),
        "{}",
        text(&rejected.stderr)
    );
    let missing = Command::new(ANPID)
        .args(["baseline", "--stress", "cpu"])
        .env("PATH", out.path())
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(2));
    assert!(
        text(&missing.stderr).contains("stress-ng is not installed"),
        "{}",
        text(&missing.stderr)
    );
    let missing_run = Command::new(ANPID)
        .args(["run", "--stress", "cpu", "--out", out_dir])
        .env("PATH", out.path())
        .output()
        .unwrap();
    assert_eq!(missing_run.status.code(), Some(2));
    let sentence = text(&missing_run.stderr);
    assert!(
        sentence.contains("stress-ng is not installed") && sentence.lines().count() == 1,
        "{sentence}"
    );
    // Nothing ran: no run directory was made.
    assert_eq!(std::fs::read_dir(out.path()).unwrap().count(), 0);
}

/// `--controller-cmd` with `--stress`: the Python controller under the cpu preset, in lockstep
/// and in deadline mode. The report and the log record the load and the external controller,
/// the load is stopped and reaped, and a sound run's log replays through the controller bit
/// for bit.
#[test]
fn an_external_controller_runs_under_load_in_both_modes() {
    let _machine = machine();
    if !stress_ng_present() {
        return;
    }
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let command = format!(
        "{python} {}/examples/python/pd_controller.py",
        env!("CARGO_MANIFEST_DIR")
    );
    for (mode, rate, cycles) in [("lockstep", "1000", 1001), ("deadline", "100", 101)] {
        crate::common::observed(&format!("a sound {mode} run under load"), |_| {
            let out = tempfile::tempdir().unwrap();
            let run = anpid(&[
                "run",
                "--json",
                "--mode",
                mode,
                "--rate",
                rate,
                "--duration",
                "1",
                "--stress",
                "cpu",
                "--controller-cmd",
                &command,
                "--out",
                out.path().to_str().unwrap(),
            ]);
            let report: serde_json::Value = serde_json::from_slice(&run.stdout)
                .unwrap_or_else(|e| panic!("{mode}: no JSON report ({e}): {}", text(&run.stderr)));
            assert_eq!(report["load"]["spec"], "cpu", "{mode}: {report:#}");
            assert_eq!(report["controller"], format!("external `{command}`"));
            assert_eq!(report["processes"]["controller"]["sched"], "external");
            let dir = only_run_dir(out.path());
            let log_path = dir.join("run.mcap");
            let log = anpid::log::read_log(&log_path).expect("the run's log reads");
            assert_eq!(
                log.config.run.controller_cmd.as_deref(),
                Some(command.as_str())
            );
            assert_eq!(log.metadata[anpid::log::metadata::LOAD]["spec"], "cpu");
            let scratch = dir.join("stress-ng-tmp");
            assert!(processes_mentioning(scratch.to_str().unwrap()).is_empty());
            if report["succeeded"] != true {
                // A run the shared machine broke says so; the rest needs a sound one.
                assert_eq!(run.status.code(), Some(1), "{mode}: {report:#}");
                return Err(format!("the run failed: {}", report["errors"]));
            }
            assert_eq!(run.status.code(), Some(0), "{mode}: {}", text(&run.stderr));
            assert_eq!(report["load"]["lasted"], true);
            assert_eq!(report["cycles_completed"], cycles, "{mode}");
            assert_eq!(report["lost_records"], 0, "{mode}");
            let replayed = anpid(&[
                "replay",
                log_path.to_str().unwrap(),
                "--json",
                "--controller-cmd",
                &command,
            ]);
            assert!(
                replayed.status.success(),
                "{mode}: {}",
                text(&replayed.stderr)
            );
            let result: serde_json::Value = serde_json::from_slice(&replayed.stdout).unwrap();
            assert_eq!(result["exact"], true);
            assert_eq!(result["compared"], cycles);
            Ok(())
        });
    }
}
