//! The plant keeps time when the controller does not (issue 19 §1): the real controller process
//! is stopped with SIGSTOP for 300 ms and resumed with SIGCONT in a real 1 kHz run. The plant's
//! torque wait must end at each deadline, so the stall shows as one missed cycle per period
//! (and ends the run at exactly the controller-lost limit), not as skipped ticks charged to the
//! plant's clock. Counts only: the bounds compare misses with skipped ticks of the same run,
//! never a latency.

use crate::common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{ANPID, child_pid, finish, kill, out_dir};
use serde_json::Value;

const STOP: Duration = Duration::from_millis(300);

/// A 4 s run at 1 kHz whose controller is stopped for [`STOP`] after 1.5 s: the report and how
/// long the controller really was stopped (the test's own sleep may overrun on a loaded VM).
fn run_with_stalled_controller(
    test: &str,
    extra: &[&str],
) -> (std::process::Output, Value, Duration, std::path::PathBuf) {
    let out = out_dir(test);
    let child = Command::new(ANPID)
        .args(["run", "--json", "--duration", "4", "--out"])
        .arg(&out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let controller = loop {
        let dir = std::fs::read_dir(&out)
            .ok()
            .and_then(|mut entries| entries.next())
            .and_then(Result::ok)
            .map(|entry| entry.path());
        if let Some(pid) = dir.as_deref().and_then(|dir| child_pid(dir, "controller")) {
            break pid;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the run's controller never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    // The loop starts after the handshake; 1.5 s leaves it well inside the 4 s run.
    std::thread::sleep(Duration::from_millis(1500));
    let stopped = Instant::now();
    kill(controller, libc::SIGSTOP);
    std::thread::sleep(STOP);
    kill(controller, libc::SIGCONT);
    let stop = stopped.elapsed();
    let (output, report) = finish(child);
    (output, report, stop, out)
}

/// The longest streak of missed cycles in the run's log, from `anpid report --csv`: how many
/// cycles it holds and how many grid ticks the plant skipped inside it (from the scheduled
/// stamps: a tick-rounded wait per cycle skips several ticks per miss).
struct Streak {
    first: u64,
    misses: u64,
    skipped_ticks: u64,
}

fn longest_miss_streak(out: &std::path::Path) -> Streak {
    let dir = common::run_dir(out);
    let csv_path = dir.join("cycles.csv");
    let report = common::anpid(&[
        "report",
        dir.join("run.mcap").to_str().unwrap(),
        "--csv",
        csv_path.to_str().unwrap(),
    ]);
    assert!(
        csv_path.exists(),
        "report --csv: {}",
        common::text(&report.stderr)
    );
    let mut reader = csv::Reader::from_path(&csv_path).unwrap();
    let headers = reader.headers().unwrap().clone();
    let column = |name: &str| headers.iter().position(|h| h == name).unwrap();
    let (cycle, verdict, scheduled) = (column("cycle"), column("verdict"), column("scheduled_ns"));
    let period_ns = 1_000_000u64;
    let mut best = Streak {
        first: 0,
        misses: 0,
        skipped_ticks: 0,
    };
    let mut current = Streak {
        first: 0,
        misses: 0,
        skipped_ticks: 0,
    };
    let mut previous_scheduled: Option<u64> = None;
    for record in reader.records() {
        let record = record.unwrap();
        let scheduled_ns: u64 = record[scheduled].parse().unwrap();
        let skipped = previous_scheduled.map_or(0, |previous| {
            (scheduled_ns - previous).saturating_sub(period_ns) / period_ns
        });
        previous_scheduled = Some(scheduled_ns);
        if record[verdict].starts_with("missed") {
            if current.misses == 0 {
                current.first = record[cycle].parse().unwrap();
            }
            current.misses += 1;
            current.skipped_ticks += skipped;
            if current.misses > best.misses {
                best = Streak { ..current };
            }
        } else {
            current.misses = 0;
            current.skipped_ticks = 0;
        }
    }
    best
}

fn count(report: &Value, key: &str) -> u64 {
    report[key]
        .as_u64()
        .unwrap_or_else(|| panic!("report has no {key}: {report:#}"))
}

#[test]
fn a_300_ms_controller_stop_at_1_khz_ends_the_run_at_exactly_the_default_limit() {
    let (output, report, _, out) = run_with_stalled_controller("stall-default-limit", &[]);
    assert_eq!(report["status"], "controller_lost", "{report:#}");
    assert_eq!(output.status.code(), Some(1), "{report:#}");
    assert_eq!(report["exit_code"], 1, "{report:#}");
    // Exactly the streak of the default, 50 ms = 50 cycles at 1 kHz, named as the default.
    let errors = report["errors"].to_string();
    assert!(
        errors.contains("controller lost: 50 consecutive deadline misses")
            && errors.contains("loop.controller_lost_after_ms = 50 ms (the default), 50 cycles"),
        "{report:#}"
    );
    // The 50 commands the stopped controller never sent are not records the log lost.
    assert_eq!(report["lost_records"], 0, "{report:#}");
    // The plant's clock went on: the 50 misses took 50 periods, not 50 tick-rounded waits of
    // several ticks each (what the host steals from the plant skips a few ticks at most).
    let streak = longest_miss_streak(&out);
    assert_eq!(streak.misses, 50, "{report:#}");
    assert!(
        streak.skipped_ticks * 2 < streak.misses,
        "the stall was charged to the plant's clock: {} skipped ticks inside the {} misses \
         from cycle {}: {report:#}",
        streak.skipped_ticks,
        streak.misses,
        streak.first
    );
}

#[test]
fn a_300_ms_controller_stop_with_the_limit_off_is_one_miss_per_period() {
    let (output, report, stop, out) = run_with_stalled_controller(
        "stall-no-limit",
        &["--set", "loop.max_consecutive_misses=0"],
    );
    // The torque held through the whole stop can throw the arm until it diverges after it:
    // physics, not the clock. Anything else ended the run for another reason.
    let status = report["status"].as_str().unwrap_or_default();
    assert!(status == "ok" || status == "diverged", "{report:#}");
    assert_eq!(
        output.status.code(),
        Some(if status == "ok" { 0 } else { 1 }),
        "{report:#}"
    );
    let completed = count(&report, "cycles_completed");
    let stop_ms = stop.as_millis() as u64;
    // Every period of the stop is a missed cycle of its own: the streak spans the stop (and
    // any time the controller takes to catch up after it), with few skipped ticks inside it.
    // Before the fix: 39 misses and 261 skipped ticks in a 300 ms stop.
    let streak = longest_miss_streak(&out);
    assert!(
        streak.misses + streak.skipped_ticks >= stop_ms * 9 / 10,
        "a {stop_ms} ms stop made a streak of only {} misses and {} skipped ticks: {report:#}",
        streak.misses,
        streak.skipped_ticks
    );
    assert!(
        streak.skipped_ticks * 2 < streak.misses,
        "the stall was charged to the plant's clock: {} skipped ticks inside the {} misses \
         from cycle {} in a {stop_ms} ms stop: {report:#}",
        streak.skipped_ticks,
        streak.misses,
        streak.first
    );
    // The streak ended before the run did: it is the whole stop, not one cut short.
    assert!(
        streak.first + streak.misses < completed,
        "the run ended inside the streak (cycle {completed}): {report:#}"
    );
    if status == "ok" {
        assert_eq!(completed, 4001, "{report:#}");
    }
}

#[test]
fn the_limit_given_as_a_time_counts_periods_and_names_its_key() {
    let (output, report, _, _) = run_with_stalled_controller(
        "stall-time-limit",
        &["--set", "loop.controller_lost_after_ms=20"],
    );
    assert_eq!(report["status"], "controller_lost", "{report:#}");
    assert_eq!(output.status.code(), Some(1), "{report:#}");
    let errors = report["errors"].to_string();
    assert!(
        errors.contains("controller lost: 20 consecutive deadline misses")
            && errors.contains("loop.controller_lost_after_ms = 20 ms, 20 cycles"),
        "{report:#}"
    );
}

#[test]
fn both_forms_of_the_controller_lost_limit_at_once_are_refused() {
    let output = common::anpid(&[
        "run",
        "--out",
        out_dir("stall-both-limits").to_str().unwrap(),
        "--set",
        "loop.max_consecutive_misses=10",
        "--set",
        "loop.controller_lost_after_ms=10",
    ]);
    assert_eq!(output.status.code(), Some(2));
    let stderr = common::text(&output.stderr);
    assert!(
        stderr.contains("loop.controller_lost_after_ms")
            && stderr.contains("loop.max_consecutive_misses")
            && stderr.contains("set one of them, not both"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
}
