//! Fault injection through real runs (issue 8): each process killed for real, the launcher
//! killed, a controller stopped cleanly, non-finite values in the IPC loop, a full disk. Each
//! test asserts the defined outcome: exit code, status, log contents, what is left over.
//! Counts and states only, never latency (the time limits are generous bounds for "it ended").

use crate::common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::{
    ANPID, anpid, child_pid, eventually, finish, kill, out_dir, report_of, run_with_env,
    start_long_run, text,
};
use rustix::process::Signal;
use serde_json::Value;

/// The run id: the last two `-` separated parts of the run directory's name.
fn run_id(dir: &Path) -> String {
    let name = dir.file_name().unwrap().to_str().unwrap();
    let parts: Vec<&str> = name.rsplitn(3, '-').collect();
    format!("{}-{}", parts[1], parts[0])
}

fn alive(pid: i32) -> bool {
    // A zombie (reaped by nobody yet) is dead for this purpose.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|stat| !stat.split(") ").nth(1).is_some_and(|s| s.starts_with('Z')))
}

/// `anpid report LOG --json`: exit code and analysis.
fn analyse(log: &Path) -> (Option<i32>, Value) {
    let output = anpid(&["report", log.to_str().unwrap(), "--json"]);
    let analysis = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "report of {}: no JSON ({e}): {}{}",
            log.display(),
            text(&output.stdout),
            text(&output.stderr)
        )
    });
    (output.status.code(), analysis)
}

fn assert_failed(output: &std::process::Output, report: &Value, status: &str) {
    assert_eq!(report["status"], status, "{report:#}");
    assert_eq!(report["succeeded"], false, "{report:#}");
    assert_ne!(output.status.code(), Some(0), "{report:#}");
    assert_eq!(
        output.status.code(),
        report["exit_code"].as_i64().map(|c| c as i32)
    );
}

#[test]
fn kill_9_of_the_launcher_stops_the_children_and_the_logger_finishes_the_log() {
    let (mut launcher, dir) = start_long_run("launcher-kill9", &[]);
    let children: Vec<i32> = ["plant", "controller", "logger"]
        .iter()
        .map(|name| child_pid(&dir, name).unwrap())
        .collect();
    kill(launcher.id() as i32, Signal::KILL);
    let _ = launcher.wait();
    // PR_SET_PDEATHSIG: each child gets SIGTERM when the launcher dies and stops in order.
    assert!(
        eventually(Duration::from_secs(20), || children
            .iter()
            .all(|&pid| !alive(pid))),
        "children still alive after the launcher died: {children:?}"
    );
    // The logger finished the file: it reads, and it says the run did not complete its plan.
    let (code, analysis) = analyse(&dir.join("run.mcap"));
    assert_eq!(code, Some(1), "{analysis:#}");
    assert_eq!(analysis["run_completed"], false, "{analysis:#}");
    let logged = analysis["channels"][0]["present"].as_u64().unwrap();
    assert!(logged > 0 && logged < 30_001, "{analysis:#}");
    assert_eq!(analysis["verdicts"]["disagreements"], 0, "{analysis:#}");
    // Nobody wrote a report for the dead launcher; `anpid clean` removes what its run left.
    assert!(!dir.join("report.json").exists());
    let clean = anpid(&["clean"]);
    assert_eq!(clean.status.code(), Some(0), "{}", text(&clean.stderr));
}

#[test]
fn kill_9_of_the_plant_fails_the_run_and_the_log_keeps_what_was_done() {
    let (launcher, dir) = start_long_run("plant-kill9", &[]);
    kill(child_pid(&dir, "plant").unwrap(), Signal::KILL);
    let (output, report) = finish(launcher);
    assert_failed(&output, &report, "process_failed");
    assert_eq!(
        report["exits"]["plant"]["signal"],
        Signal::KILL.as_raw(),
        "{report:#}"
    );
    let (code, analysis) = analyse(&dir.join("run.mcap"));
    assert_eq!(code, Some(1), "{analysis:#}");
    assert_eq!(analysis["run_completed"], false, "{analysis:#}");
    assert_eq!(analysis["verdicts"]["disagreements"], 0, "{analysis:#}");
    // The dead plant left no summary: the report counts what its log shows, and says so.
    assert_eq!(report["counted_from"], "log", "{report:#}");
    let logged = analysis["channels"][2]["present"].as_u64().unwrap();
    assert!(logged > 0, "{analysis:#}");
    assert_eq!(report["cycles_completed"], logged, "{report:#}");
    let recomputed = &analysis["verdicts"]["recomputed"];
    for (counted, stamped) in [
        ("deadline_misses", "deadline_misses"),
        ("late_torques", "late_discarded"),
        ("skipped_ticks", "skipped_ticks"),
    ] {
        assert_eq!(
            report[counted], recomputed[stamped],
            "{counted}: {report:#}"
        );
    }
    let parsed =
        serde_json::from_value::<anpid::analysis::run_report::RunReport>(report.clone()).unwrap();
    // No plant, no measured rate: a gate on it has no value rather than a 0.
    let metrics = anpid::analysis::gate::run_metrics(&parsed);
    assert!(!metrics.values.contains_key("achieved_rate_hz"));
    assert!(metrics.absent.contains_key("achieved_rate_hz"));
    let rendered = parsed.render();
    assert!(
        rendered.contains(&format!("cycles {logged}/30001 "))
            && rendered.contains("achieved rate unknown")
            && rendered.contains("the plant left no summary"),
        "{rendered}"
    );
    // The launcher removed the run's shared memory after reaping every process.
    let clean = anpid(&["clean"]);
    assert!(
        !text(&clean.stdout).contains(&run_id(&dir)),
        "{}",
        text(&clean.stdout)
    );
}

#[test]
fn kill_9_of_the_logger_fails_the_run_and_recover_salvages_its_file() {
    let (launcher, dir) = start_long_run("logger-kill9", &[]);
    kill(child_pid(&dir, "logger").unwrap(), Signal::KILL);
    let (output, report) = finish(launcher);
    // What the dead logger lost is the run's defining failure.
    assert_failed(&output, &report, "log_incomplete");
    assert_eq!(
        report["exits"]["logger"]["signal"],
        Signal::KILL.as_raw(),
        "{report:#}"
    );
    // The plant was stopped in order: it completed fewer cycles than planned.
    let completed = report["cycles_completed"].as_u64().unwrap();
    assert!(completed < 30_001, "{report:#}");
    // The killed logger's file has no footer; recover rebuilds a readable log from it.
    let recovered = dir.join("recovered.mcap");
    let output = anpid(&[
        "recover",
        dir.join("run.mcap").to_str().unwrap(),
        recovered.to_str().unwrap(),
    ]);
    assert!(
        recovered.exists(),
        "{}{}",
        text(&output.stdout),
        text(&output.stderr)
    );
    let (_, analysis) = analyse(&recovered);
    assert!(
        analysis["channels"][0]["present"].as_u64().unwrap() > 0,
        "{analysis:#}"
    );
}

#[test]
fn kill_9_of_the_controller_in_deadline_mode_fails_the_run() {
    let (launcher, dir) = start_long_run(
        "controller-kill9",
        &["--set", "loop.max_consecutive_misses=50"],
    );
    kill(child_pid(&dir, "controller").unwrap(), Signal::KILL);
    let (output, report) = finish(launcher);
    assert_failed(&output, &report, "process_failed");
    assert_eq!(
        report["exits"]["controller"]["signal"],
        Signal::KILL.as_raw(),
        "{report:#}"
    );
    assert!(
        report["deadline_misses"].as_u64().unwrap() >= 1,
        "{report:#}"
    );
}

#[test]
fn sigterm_to_the_controller_ends_the_run_at_once_with_its_abort_marker() {
    let (launcher, dir) = start_long_run(
        "controller-term",
        // Without the abort marker the plant would only stop after a million misses.
        &["--set", "loop.max_consecutive_misses=1000000"],
    );
    kill(child_pid(&dir, "controller").unwrap(), Signal::TERM);
    let (output, report) = finish(launcher);
    assert_ne!(output.status.code(), Some(0), "{report:#}");
    assert_eq!(report["succeeded"], false);
    assert_ne!(report["status"], "ok");
    // The plant ended on the abort marker: the miss limit is a million and the
    // watchdog would say `controller_lost`. (How many misses came before the
    // signal depends on the host's steal, so their count is not asserted.)
    assert_eq!(report["status"], "controller_aborted", "{report:#}");
    let completed = report["cycles_completed"].as_u64().unwrap();
    assert!(completed < 30_001, "{report:#}");
    let errors = report["errors"].to_string();
    assert!(
        errors.contains("the controller aborted at cycle"),
        "{report:#}"
    );
}

/// The logged record of cycle `k`: (verdict, torque_valid, applied torque).
fn logged_cycle(log: &Path, k: u64) -> (String, bool, [f64; 2]) {
    let log = anpid::log::read_log(log).expect("the log reads");
    let timing = log.timing.iter().find(|t| t.cycle == k).unwrap();
    let state = log.states.iter().find(|s| s.sample.cycle == k).unwrap();
    (
        format!("{:?}", timing.verdict.verdict),
        timing.verdict.torque_valid,
        state.actuation.applied(),
    )
}

#[test]
fn a_non_finite_torque_in_deadline_mode_is_a_flagged_miss_and_never_applied() {
    // The NaN must reach the plant before cycle 300's deadline to be judged as a torque; when
    // the host stalls the controller past it, it is a plain miss and says nothing of the rule.
    let (output, report, dir, verdict, valid, applied) =
        common::observed("the NaN torque of cycle 300 on time", |attempt| {
            let (output, report, dir) = run_with_env(
                &format!("nan-torque-deadline-{attempt}"),
                &["--mode", "deadline", "--duration", "1"],
                &[("ANPID_TEST_FAULT", "nan_torque_at=300")],
            );
            assert_eq!(report["status"], "ok", "{report:#}");
            let (verdict, valid, applied) = logged_cycle(&dir.join("run.mcap"), 300);
            if verdict == "Missed" {
                return Err("cycle 300's torque arrived after its deadline".into());
            }
            Ok((output, report, dir, verdict, valid, applied))
        });
    assert_eq!(output.status.code(), Some(0));
    assert!(report["deadline_misses"].as_u64().unwrap() >= 1);
    let log = dir.join("run.mcap");
    assert_eq!(verdict, "MissedInvalid");
    assert!(!valid);
    assert!(applied.iter().all(|v| v.is_finite()), "{applied:?}");
    let read = anpid::log::read_log(&log).unwrap();
    assert!(
        read.states
            .iter()
            .all(|s| s.actuation.applied().iter().all(|v| v.is_finite()))
    );
    let controller: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("controller.json")).unwrap())
            .unwrap();
    assert_eq!(controller["non_finite_commands"], 1, "{controller:#}");
}

#[test]
fn a_non_finite_torque_in_lockstep_ends_the_run_as_diverged() {
    let (output, report, dir) = run_with_env(
        "nan-torque-lockstep",
        &["--mode", "lockstep", "--duration", "1"],
        &[("ANPID_TEST_FAULT", "nan_torque_at=300")],
    );
    assert_failed(&output, &report, "diverged");
    assert_eq!(report["cycles_completed"], 300, "{report:#}");
    let read = anpid::log::read_log(&dir.join("run.mcap")).unwrap();
    assert!(
        read.states
            .iter()
            .all(|s| s.actuation.applied().iter().all(|v| v.is_finite()))
    );
    let (code, _) = analyse(&dir.join("run.mcap"));
    assert_ne!(code, Some(0));
}

/// The arm's state becomes non-finite for real: gains far past what the arm tolerates
/// (`controller.k2 = 10000`, inside its range) make the lockstep loop blow up after three
/// samples, the same cycle `sim` reports. The run ends there as `diverged`, naming the cycle
/// and the quantity; the log holds every cycle before it, finite.
#[test]
fn a_configuration_that_blows_up_the_arm_ends_the_run_as_diverged_at_that_cycle() {
    let (output, report, dir) = common::run(
        "diverging-gains",
        &[
            "--mode",
            "lockstep",
            "--duration",
            "1",
            "--set",
            "controller.k2=10000",
        ],
    );
    assert_failed(&output, &report, "diverged");
    let sim = common::anpid(&[
        "sim",
        "--set",
        "controller.k2=10000",
        "--set",
        "run.duration_s=1",
        "--json",
    ]);
    let sim: Value = serde_json::from_slice(&sim.stdout).unwrap();
    let cycle = sim["diverged_at_cycle"].as_u64().expect("sim diverges too");
    assert_eq!(report["cycles_completed"], cycle, "{report:#}");
    let errors = report["errors"].to_string();
    assert!(
        errors.contains(&format!("cycle {cycle}: the arm diverged (q[0] = NaN")),
        "{errors}"
    );
    let read = anpid::log::read_log(&dir.join("run.mcap")).unwrap();
    assert_eq!(read.states.len() as u64, cycle);
    assert!(
        read.states
            .iter()
            .all(|s| s.sample.q.iter().chain(&s.sample.dq).all(|v| v.is_finite()))
    );
}

/// A 1 MiB tmpfs at `dir` (root may mount; then the test unmounts it even on failure).
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(dir: &Path) -> Option<Self> {
        let status = Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=1m", "tmpfs"])
            .arg(dir)
            .status()
            .ok()?;
        status.success().then(|| Self(dir.to_owned()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_reported_on_stdout_as_log_write_failed_at_a_cycle() {
    let out = out_dir("disk-full");
    let Some(_tmpfs) = Tmpfs::mount(&out) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: cannot mount a tmpfs for the disk-full test (needs root)"
        );
        eprintln!("skipped: cannot mount a tmpfs (needs root)");
        return;
    };
    let output = Command::new(ANPID)
        .args(["run", "--json", "--duration", "3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let report = report_of(&output);
    assert_failed(&output, &report, "log_write_failed");
    // The paced loop kept going: the plant completed its plan.
    assert_eq!(report["cycles_completed"], 3001, "{report:#}");
    let failed_at = report["log_write_failed_at"].as_u64();
    assert!(failed_at.is_some_and(|cycle| cycle < 3001), "{report:#}");
    assert!(
        text(&output.stderr).contains("report.json"),
        "{}",
        text(&output.stderr)
    );
    // What the logger received but could not write is counted: the state, timing and command
    // records of every cycle from the failure on (at least).
    let failed_at = failed_at.unwrap();
    let lost = report["lost_records"].as_u64().unwrap();
    assert!(
        lost >= 2 * (3001 - failed_at - 1),
        "{lost} lost records for a log that stops at cycle {failed_at}: {report:#}"
    );
    // No empty or partial file is left behind: each is whole or absent.
    for entry in std::fs::read_dir(common::run_dir(&out)).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name().to_string_lossy().into_owned();
        assert!(
            !name.starts_with(".anpid-"),
            "a temporary file was left: {name}"
        );
        assert!(entry.metadata().unwrap().len() > 0, "{name} was left empty");
    }
}
