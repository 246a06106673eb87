//! Verdicts you can trust, through real runs: every logged verdict agrees with the rule applied
//! to its own logged stamps (recomputed here independently of the timing machine), the run's
//! counters equal the recomputed ones, and a run that was interrupted or lost its logger never
//! says ok. Real processes and real shared memory; counts and equality only, never latency.

use crate::common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::{
    ANPID, anpid, child_pid, finish, kill, out_dir, output_text, run, run_dir, sibling,
    start_long_run, text,
};
use rustix::process::Signal;
use serde_json::Value;

/// Applies the rule of the timing issue to every logged cycle, from its logged stamps alone:
/// torque k is on time iff it was received during its own wait, no later than
/// `max(scheduled, wake) + deadline_fraction·Ts`, and valid. Returns (cycles, misses) and
/// asserts that every logged verdict says the same.
fn recheck_by_hand(log_path: &Path) -> (u64, u64) {
    let log = anpid::log::read_log(log_path).expect("the log reads");
    let deadline_ns = log.config.deadline_ns();
    let mut misses = 0;
    for record in &log.timing {
        let stamps = &record.stamps;
        let deadline = stamps.scheduled_ns.max(stamps.wake_ns) + deadline_ns;
        let on_time = stamps.torque_received_ns != 0
            && stamps.torque_received_ns <= deadline
            && record.verdict.torque_valid;
        assert_eq!(
            record.verdict.verdict.is_miss(),
            !on_time,
            "cycle {}: logged {:?}, but received {} vs deadline {deadline}",
            record.cycle,
            record.verdict.verdict,
            stamps.torque_received_ns
        );
        assert_eq!(
            record.verdict.deadline_ns,
            Some(deadline),
            "cycle {}",
            record.cycle
        );
        misses += u64::from(!on_time);
    }
    // Every late torque of an earlier cycle was received after that cycle's deadline.
    for (late, _) in &log.late_torques {
        let own = log
            .timing
            .iter()
            .find(|t| t.cycle == late.cycle)
            .expect("the late torque's own cycle is logged");
        let deadline = own.stamps.scheduled_ns.max(own.stamps.wake_ns) + deadline_ns;
        assert!(
            late.received_ns > deadline || !late.valid,
            "late torque of cycle {} received at {} before its deadline {deadline}",
            late.cycle,
            late.received_ns
        );
    }
    (log.timing.len() as u64, misses)
}

fn tight_deadline(test: &str, rate: &str, fraction: &str, duration: &str) {
    let (output, report, dir) = common::observed("every miss of a deadline run, logged", |_| {
        let (output, report, dir) = run(
            test,
            &[
                "--rate",
                rate,
                "--duration",
                duration,
                "--mode",
                "deadline",
                "--set",
                &format!("loop.deadline_fraction={fraction}"),
                "--set",
                "loop.max_consecutive_misses=0",
            ],
        );
        match report["lost_records"].as_u64() {
            Some(0) => Ok((output, report, dir)),
            lost => Err(format!("the run lost {lost:?} log records")),
        }
    });
    let (cycles, misses) = recheck_by_hand(&dir.join("run.mcap"));
    assert_eq!(cycles, report["cycles_completed"].as_u64().unwrap());
    assert_eq!(
        report["deadline_misses"].as_u64().unwrap(),
        misses,
        "{report:#}"
    );
    assert_eq!(report["verdicts_checked"], true, "{report:#}");
    // Under a loaded host nearly every cycle can miss, and an arm held on stale torques for
    // hundreds of cycles may diverge: a legitimate end (the run stops at that cycle), not a
    // wrong verdict.
    let expected_status = if report["status"] == "diverged" {
        "diverged"
    } else {
        "ok"
    };
    assert_eq!(report["status"], expected_status, "{report:#}");
    assert_eq!(output.status.code() == Some(0), expected_status == "ok");
    // `anpid report` recomputes every verdict through the timing machine and agrees too.
    let recheck = anpid(&["report", dir.join("run.mcap").to_str().unwrap(), "--json"]);
    let analysis: Value = serde_json::from_slice(&recheck.stdout).unwrap();
    assert_eq!(analysis["verdicts"]["disagreements"], 0, "{analysis:#}");
    assert_eq!(analysis["verdicts"]["checked"], cycles);
    assert_eq!(analysis["deadline_misses"], misses);
}

#[test]
fn a_tight_1_khz_deadline_run_reports_the_misses_its_stamps_show() {
    tight_deadline("1khz", "1000", "0.03", "2");
}

#[test]
fn a_tight_10_khz_deadline_run_reports_the_misses_its_stamps_show() {
    tight_deadline("10khz", "10000", "0.2", "1");
}

#[test]
fn sigterm_to_the_logger_ends_the_run_as_log_incomplete() {
    let (child, dir) = start_long_run("logger-term", &[]);
    kill(child_pid(&dir, "logger").unwrap(), Signal::TERM);
    let (output, report) = finish(child);
    assert_ne!(output.status.code(), Some(0));
    assert_eq!(report["status"], "log_incomplete", "{report:#}");
    assert_eq!(report["succeeded"], false);
    // The log the logger finished lacks the cycles after it stopped; report names them.
    let log = dir.join("run.mcap");
    let analysis = anpid(&["report", log.to_str().unwrap()]);
    let stdout = text(&analysis.stdout);
    assert_eq!(analysis.status.code(), Some(1), "{stdout}");
    assert!(
        stdout.contains("missing") && stdout.contains("gaps:"),
        "{stdout}"
    );
    assert!(stdout.contains("INCOMPLETE"), "{stdout}");
}

fn interrupted(test: &str, target: &str, signal: Signal, code: i32) {
    common::observed("an interrupted run's log replays bit for bit", |attempt| {
        let (child, dir) = start_long_run(&format!("{test}-{attempt}"), &[]);
        let pid = match target {
            "launcher" => child.id() as i32,
            name => child_pid(&dir, name).unwrap(),
        };
        kill(pid, signal);
        let (output, report) = finish(child);
        assert_eq!(output.status.code(), Some(code), "{report:#}");
        assert_eq!(report["status"], "interrupted", "{report:#}");
        assert_eq!(report["succeeded"], false);
        let completed = report["cycles_completed"].as_u64().unwrap();
        assert!(completed > 0 && completed < 30_001, "{report:#}");
        // The log is finished (it has its footer) and replays bit for bit.
        let log = dir.join("run.mcap");
        let replay = anpid(&["replay", log.to_str().unwrap(), "--json"]);
        let replayed: Value = serde_json::from_slice(&replay.stdout).unwrap_or_else(|_| {
            panic!(
                "replay printed no report: {}{}",
                text(&replay.stdout),
                text(&replay.stderr)
            )
        });
        // A torque that differs is a failure, whatever the host did.
        assert_eq!(
            replayed["exact"], true,
            "{replayed:#}\nrun report: {report:#}"
        );
        if replay.status.code() != Some(0) {
            // The comparison stopped short: it can only when the controller skipped states
            // (a host stall longer than its buffer) or records were lost, which the run report
            // shows; then this attempt could not observe a whole replay. Anything else fails.
            let misses = report["deadline_misses"].as_u64().unwrap_or(0);
            let lost = report["lost_records"].as_u64().unwrap_or(0);
            assert!(
                replayed["stopped_at"].is_u64() && (misses > 0 || lost > 0),
                "replay: {}{}\nrun report: {report:#}",
                text(&replay.stdout),
                text(&replay.stderr)
            );
            return Err(format!(
                "replay stopped at cycle {} after {misses} deadline misses and {lost} lost \
                 records (the host stalled the controller): {}",
                replayed["stopped_at"], replayed["stops"][0]
            ));
        }
        assert_eq!(replayed["compared"], completed, "{replayed:#}");
        let resim = anpid(&["replay", log.to_str().unwrap(), "--resim", "--json"]);
        assert_eq!(resim.status.code(), Some(0), "{}", text(&resim.stdout));
        Ok(())
    });
}

#[test]
fn sigint_to_the_launcher_is_interrupted_with_exit_130() {
    interrupted("launcher-int", "launcher", Signal::INT, 130);
}

#[test]
fn sigterm_to_the_launcher_is_interrupted_with_exit_143() {
    interrupted("launcher-term", "launcher", Signal::TERM, 143);
}

#[test]
fn sighup_to_the_launcher_is_interrupted_with_exit_129() {
    interrupted("launcher-hup", "launcher", Signal::HUP, 129);
}

#[test]
fn sigterm_to_the_plant_is_interrupted_with_exit_143() {
    interrupted("plant-term", "plant", Signal::TERM, 143);
}

#[test]
fn a_non_finite_state_reaches_the_report_as_the_real_error() {
    let out = out_dir("nan");
    let output = Command::new(ANPID)
        .args(["run", "--json", "--duration", "2", "--out"])
        .arg(&out)
        .env("ANPID_TEST_FAULT", "nan_state_at=500")
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let report: Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["status"], "diverged", "{report:#}");
    assert_eq!(report["cycles_completed"], 500, "{report:#}");
    let errors = report["errors"].to_string();
    assert!(
        errors.contains("cycle 500") && errors.contains("q[0] = NaN"),
        "{errors}"
    );
    // The non-finite final state is kept, not turned into null.
    assert_eq!(report["final"]["q"][0], "NaN", "{report:#}");
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir(&out).join("report.json")).unwrap())
            .unwrap();
    assert_eq!(written["status"], "diverged");
    // report on that log says the run did not complete and exits non-zero.
    let analysis = anpid(&["report", run_dir(&out).join("run.mcap").to_str().unwrap()]);
    let stdout = text(&analysis.stdout);
    assert_eq!(analysis.status.code(), Some(1), "{stdout}");
    assert!(stdout.contains("diverged"), "{stdout}");
}

/// The pids of the run's three processes.
fn process_pids(dir: &std::path::Path) -> Vec<i32> {
    ["plant", "controller", "logger"]
        .iter()
        .filter_map(|name| child_pid(dir, name))
        .collect()
}

/// The log's summary and its replay, once every process of the run has exited.
fn replay_after_exit(dir: &std::path::Path) -> (Value, std::process::Output) {
    assert!(
        common::eventually(Duration::from_secs(30), || process_pids(dir).is_empty()),
        "the run's processes outlived their launcher by 30 s"
    );
    let log = dir.join("run.mcap");
    let analysis = anpid(&["report", log.to_str().unwrap(), "--json"]);
    let report: Value = serde_json::from_slice(&analysis.stdout)
        .unwrap_or_else(|_| panic!("report: {}", text(&analysis.stderr)));
    let replay = anpid(&["replay", log.to_str().unwrap(), "--json"]);
    (report, replay)
}

#[test]
fn sigkill_to_the_launcher_leaves_a_finished_log_of_every_cycle_the_plant_ran() {
    // The children get SIGTERM at once (PR_SET_PDEATHSIG): the logger must still take the
    // plant's end marker. Three times: a race lost once in 9 runs before.
    for attempt in 0..3 {
        let (mut child, dir) = start_long_run(&format!("launcher-kill-{attempt}"), &[]);
        kill(child.id() as i32, Signal::KILL);
        let _ = child.wait();
        let (report, replay) = replay_after_exit(&dir);
        assert_eq!(
            report["expected_from"], "plant",
            "attempt {attempt}: {report:#}"
        );
        let completed = report["expected_cycles"].as_u64().unwrap();
        assert!(completed > 0, "{report:#}");
        assert_eq!(
            report["lost_records"], 0,
            "attempt {attempt}: the log lost records, so it cannot show that the logger took \
             everything the plant sent: {report:#}"
        );
        assert_eq!(
            replay.status.code(),
            Some(0),
            "attempt {attempt}: {}",
            text(&replay.stdout)
        );
        let replayed: Value = serde_json::from_slice(&replay.stdout).unwrap();
        assert_eq!(replayed["compared"], completed, "{replayed:#}");
    }
}

#[test]
fn sigkill_to_the_plant_ends_the_run_promptly_and_counts_no_unrun_cycle_as_lost() {
    let (child, dir) = start_long_run("plant-kill", &[]);
    kill(child_pid(&dir, "plant").unwrap(), Signal::KILL);
    let (output, report) = finish(child);
    assert_eq!(output.status.code(), Some(1), "{report:#}");
    assert_eq!(report["succeeded"], false);
    let errors = report["errors"].to_string();
    assert!(errors.contains("plant: killed by signal 9"), "{report:#}");
    // The others were told to stop at once, not left to find out by their own timeouts.
    assert!(!errors.contains("the plant is gone"), "{report:#}");
    for peer in ["controller", "logger"] {
        assert_eq!(
            report["exits"][peer]["stopped_by_launcher"], true,
            "{report:#}"
        );
    }
    // What the plant never ran was never produced: the log lost nothing it was sent.
    let (analysis, _) = replay_after_exit(&dir);
    assert_eq!(analysis["expected_from"], "last_record", "{analysis:#}");
    assert_eq!(analysis["lost_records"], 0, "{analysis:#}");
    assert_eq!(report["lost_records"], 0, "{report:#}");
}

#[test]
fn sigterm_while_waiting_to_connect_exits_143_without_an_error() {
    for process in ["plant", "controller", "logger"] {
        let out = out_dir(&format!("hand-{process}"));
        let run_id = format!("hand{}x{process}", std::process::id());
        let child = Command::new(sibling(&format!("anpid-{process}")))
            .args(["--run-id", &run_id, "--out"])
            .arg(&out)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(500));
        kill(child.id() as i32, Signal::TERM);
        let output = child.wait_with_output().unwrap();
        assert_eq!(
            output.status.code(),
            Some(143),
            "{process}: {}{}",
            text(&output.stdout),
            text(&output.stderr)
        );
        assert!(
            !text(&output.stderr).contains("error"),
            "{process}: {}",
            text(&output.stderr)
        );
        let summary: Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("{process}.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["interrupted"], true, "{summary:#}");
        assert_eq!(summary["error"], Value::Null, "{summary:#}");
    }
}

/// Waits (20 s at most) until `anpid run` has made its run directory in `out`: it installs its
/// signal handler before.
fn wait_for_a_run_directory(out: &Path) {
    let started = std::time::Instant::now();
    while !std::fs::read_dir(out).is_ok_and(|mut entries| entries.next().is_some()) {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "`anpid run` made no run directory in 20 s"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn a_signal_right_after_the_start_ends_the_run_at_once_with_no_false_error() {
    for (attempt, delay_ms) in [0u64, 20, 200].into_iter().enumerate() {
        let out = out_dir(&format!("early-term-{attempt}"));
        let child = Command::new(ANPID)
            .args(["run", "--json", "--duration", "3", "--out"])
            .arg(&out)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Timed from the run directory, which `anpid run` makes once its handler is in place
        // (a signal before its `main` kills it, as it kills any program). Then the signal
        // lands while the processes start.
        wait_for_a_run_directory(&out);
        std::thread::sleep(Duration::from_millis(delay_ms));
        kill(child.id() as i32, Signal::TERM);
        let (output, report) = finish(child);
        assert_eq!(output.status.code(), Some(143), "{report:#}");
        assert_eq!(report["status"], "interrupted", "{report:#}");
        let errors = report["errors"].to_string();
        assert!(
            !errors.contains("did not connect"),
            "a false connect error: {report:#}"
        );
        // Every process stopped because it was asked to, none by the 2 s escalation: their
        // summaries say interrupted, with no error of their own.
        for peer in ["plant", "controller", "logger"] {
            let exit = &report["exits"][peer];
            if exit.is_null() {
                continue; // not started yet
            }
            assert_eq!(exit["signal"], Value::Null, "{peer} was killed: {report:#}");
            let code = exit["code"].as_i64();
            assert!(code == Some(0) || code == Some(143), "{peer}: {report:#}");
        }
        let dir = run_dir(&out);
        if dir.join("run.mcap").exists() && report["cycles_completed"] == 0 {
            let log = dir.join("run.mcap");
            let replay = anpid(&["replay", log.to_str().unwrap()]);
            let stdout = text(&replay.stdout);
            assert!(
                !stdout.contains("3001 of the 3001"),
                "the log claims cycles the run never ran: {stdout}"
            );
            // The logger finished its log: what it holds is counted from the plant's end
            // marker, or without it up to its last record (the plant stopped before it had
            // services to send it on, or before the logger had subscribed); never from the
            // plan, since every process was stopped.
            let replay = anpid(&["replay", log.to_str().unwrap(), "--json"]);
            let checked: Value = serde_json::from_slice(&replay.stdout)
                .unwrap_or_else(|e| panic!("{e}: {}", output_text(&replay)));
            assert!(
                ["plant", "last_record"].contains(&checked["expected_from"].as_str().unwrap()),
                "{checked:#}"
            );
        }
    }
}

#[test]
fn a_logger_stopped_500_ms_leaves_a_gap_that_is_lost_records_and_nothing_else() {
    // With a 64-sample buffer the logger loses the cycles of most of its stop; across that gap
    // the verdicts and the latency summaries must still check, and the log must be called
    // incomplete (records lost), not cut short or inconsistent.
    let (child, dir) = start_long_run("logger-gap", &["--set", "loop.logger_buffer=64"]);
    let logger = child_pid(&dir, "logger").unwrap();
    kill(logger, Signal::STOP);
    std::thread::sleep(Duration::from_millis(500));
    kill(logger, Signal::CONT);
    std::thread::sleep(Duration::from_millis(500));
    kill(child_pid(&dir, "plant").unwrap(), Signal::TERM);
    let (_, report) = finish(child);
    assert!(
        report["lost_records"].as_u64().unwrap() > 0,
        "the logger's stop lost nothing, so the gap this test is for never happened: {report:#}"
    );
    // Stopped by the SIGTERM above: interrupted outranks the lost records in the status.
    assert_eq!(report["status"], "interrupted", "{report:#}");
    let errors = report["errors"].to_string();
    assert!(!errors.contains("disagree"), "{report:#}");
    let log = dir.join("run.mcap");
    let analysis = anpid(&["report", log.to_str().unwrap(), "--json"]);
    let checked: Value = serde_json::from_slice(&analysis.stdout).unwrap();
    assert_eq!(checked["verdicts"]["disagreements"], 0, "{checked:#}");
    assert_eq!(checked["latency_consistent"], true, "{checked:#}");
    assert_eq!(
        checked["stored_summaries_cover"],
        Value::Null,
        "{checked:#}"
    );
    assert_eq!(checked["expected_from"], "plant", "{checked:#}");
    let text_report = text(&anpid(&["report", log.to_str().unwrap()]).stdout);
    assert!(!text_report.contains("MISMATCH"), "{text_report}");
    assert!(!text_report.contains("cut short"), "{text_report}");
    assert!(text_report.contains("INCOMPLETE"), "{text_report}");
}

#[test]
fn a_ctrl_c_while_the_controller_host_is_asked_ends_at_once_with_nothing_run() {
    let out = out_dir("interrupted-connect");
    let secret = out.join("secret");
    common::write_secret(&secret, "a secret of this test, 32 bytes!\n");
    // Nothing listens there: without the signal the run would wait for its connect timeout.
    let runs = out.join("runs");
    let child = Command::new(ANPID)
        .args(["run", "--controller-at", "tcp/127.0.0.1:9", "--secret-file"])
        .arg(&secret)
        .args(["--set", "loop.connect_timeout_ms=60000", "--out"])
        .arg(&runs)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_a_run_directory(&runs);
    kill(child.id() as i32, Signal::INT);
    let signalled = std::time::Instant::now();
    let output = child.wait_with_output().unwrap();
    assert_eq!(output.status.code(), Some(130), "{}", output_text(&output));
    assert!(
        text(&output.stderr)
            .contains("anpid: interrupted while connecting to the controller host; nothing ran"),
        "{}",
        output_text(&output)
    );
    // Not the 60 s connect timeout (a query in flight takes up to 0.5 s to give up).
    assert!(signalled.elapsed() < Duration::from_secs(30));
    assert_eq!(
        std::fs::read_dir(&runs).unwrap().count(),
        0,
        "a run directory is left"
    );
}
