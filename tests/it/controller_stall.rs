//! The plant keeps time when the controller does not (issue 19 §1): the real controller process
//! is stopped with SIGSTOP for 300 ms and resumed with SIGCONT in a real 1 kHz run. The plant's
//! torque wait must end at each deadline, so the stall shows as one missed cycle per period
//! (and ends the run at exactly the controller-lost limit), not as skipped ticks charged to the
//! plant's clock, and the controller answers again as soon as it runs. Counts only: the bounds
//! compare the streak's misses with the stop as the test measured it, in periods, and the
//! plant's late waits with its own stalls in the same run, never a latency with a fixed limit.

use crate::common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{ANPID, child_pid, finish, kill, out_dir};
use rustix::process::Signal;
use serde_json::Value;

const STOP: Duration = Duration::from_millis(300);

/// How long the controller was stopped, as the test saw it: the real stop lies between
/// `inner` (from the return of the SIGSTOP to the SIGCONT) and `outer` (from before the SIGSTOP
/// to the return of the SIGCONT). The two differ by what the loaded VM took from the test
/// process around its two `kill`s; the test's own sleep may overrun besides, which both include.
#[derive(Debug, Clone, Copy)]
struct StopWindow {
    inner: Duration,
    outer: Duration,
}

/// A 4 s run at 1 kHz whose controller is stopped for [`STOP`] after 1.5 s: the report and how
/// long the controller really was stopped.
fn run_with_stalled_controller(
    test: &str,
    extra: &[&str],
) -> (std::process::Output, Value, StopWindow, std::path::PathBuf) {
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
    // The loop starts after the handshake; 1.5 s leaves it well inside the 4 s run. Nothing
    // but the two `kill`s and the sleep runs inside the window (no process is started there:
    // a shell script that ran `sleep $(python3 -c ...)` between its SIGSTOP and SIGCONT stopped
    // the controller 0.4-0.6 s longer than it meant to on this VM).
    std::thread::sleep(Duration::from_millis(1500));
    let before_stop = Instant::now();
    kill(controller, Signal::STOP);
    let after_stop = Instant::now();
    std::thread::sleep(STOP);
    let before_cont = Instant::now();
    kill(controller, Signal::CONT);
    let stop = StopWindow {
        inner: before_cont - after_stop,
        outer: before_stop.elapsed(),
    };
    let (output, report) = finish(child);
    (output, report, stop, out)
}

/// The longest streak of missed cycles in the run's log, from `anpid report --csv`: how many
/// cycles it holds and how many grid ticks the plant skipped inside it (a cycle whose wake-up
/// is late by whole periods makes the plant skip them, `loop.overrun = "skip"`), split by
/// where the plant lost the time. A wait rounded to the scheduler tick makes every missed wait
/// end late, several ticks each; what the host takes from the plant comes in a few holes.
struct Streak {
    first: u64,
    misses: u64,
    /// Ticks skipped after a wait that ended past the next tick by more than the plant's own
    /// longest stall of the run ([`Streak::own_stall_ns`]): charged to the wait.
    skipped_after_wait: u64,
    /// Ticks skipped after a wait that ended past the next tick by no more than the plant's own
    /// longest stall: the host stretched that wait as it stretched the plant's sleep elsewhere.
    skipped_after_stretched_wait: u64,
    /// How many waits of the streak those were.
    stretched_waits: u64,
    /// Ticks the plant slept through although its cycle before had ended before the tick: its
    /// own stall (host steal, a CPU it could not get), not the wait's.
    skipped_own: u64,
    /// The plant's longest own stall in the whole run: how late it woke from a sleep that
    /// followed a cycle which had ended in time (no wait involved).
    own_stall_ns: u64,
    /// Ticks the plant skipped outside the streak, where the controller answered in time: what
    /// the host took from the plant whatever the controller did.
    skipped_outside: u64,
}

impl Streak {
    fn skipped_ticks(&self) -> u64 {
        self.skipped_after_wait + self.skipped_after_stretched_wait + self.skipped_own
    }
}

/// One cycle of `anpid report --csv`, the columns the streak needs.
struct CycleRow {
    cycle: u64,
    missed: bool,
    scheduled_ns: u64,
    wake_ns: u64,
    deadline_ns: u64,
    wait_end_ns: u64,
}

fn cycle_rows(out: &std::path::Path) -> Vec<CycleRow> {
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
    let columns = [
        "cycle",
        "verdict",
        "scheduled_ns",
        "wake_ns",
        "deadline_ns",
        "wait_end_ns",
    ]
    .map(column);
    reader
        .records()
        .map(|record| {
            let record = record.unwrap();
            let number = |i: usize| record[columns[i]].parse::<u64>().unwrap();
            CycleRow {
                cycle: number(0),
                missed: record[columns[1]].starts_with("missed"),
                scheduled_ns: number(2),
                wake_ns: number(3),
                deadline_ns: number(4),
                wait_end_ns: number(5),
            }
        })
        .collect()
}

const PERIOD_NS: u64 = 1_000_000;

/// More ticks than this skipped outside the stall (in the ~3.7 s of the run where the
/// controller answers in time; a quiet host skips none to a few) show a host that took the
/// plant's CPU for whole periods at a time during this run: a check of the plant's clock that
/// fails then cannot tell the host's theft from the wait's, and the attempt is run again once.
const HOST_TOOK_THE_PLANT: u64 = 10;

/// A check of the plant's clock through the stall. When it fails in a run whose host visibly
/// took the plant's CPU outside the stall as well, the attempt could not observe the stall on
/// its own: `Err`, and [`common::observed`] runs it once more. Otherwise the failure is the
/// test's.
fn clock_check(
    holds: bool,
    streak: &Streak,
    failure: impl FnOnce() -> String,
) -> Result<(), String> {
    if holds {
        return Ok(());
    }
    let failure = failure();
    if streak.skipped_outside > HOST_TOOK_THE_PLANT {
        Err(format!(
            "{failure}; the host also took the plant's CPU outside the stall ({} ticks skipped \
             there, more than {HOST_TOOK_THE_PLANT})",
            streak.skipped_outside
        ))
    } else {
        panic!(
            "{failure} ({} ticks skipped outside the stall: a quiet host)",
            streak.skipped_outside
        )
    }
}

fn longest_miss_streak(out: &std::path::Path) -> Streak {
    let rows = cycle_rows(out);
    let period_ns = PERIOD_NS;
    // Whether the cycle before row `i` ran past row i's tick (its wait did not end in time).
    let previous_overran = |i: usize| {
        i.checked_sub(1)
            .is_some_and(|p| rows[p].wait_end_ns > rows[i].scheduled_ns)
    };
    let own_stall_ns = (0..rows.len())
        .filter(|&i| !previous_overran(i))
        .map(|i| rows[i].wake_ns.saturating_sub(rows[i].scheduled_ns))
        .max()
        .unwrap_or(0);
    let empty = |first| Streak {
        first,
        misses: 0,
        skipped_after_wait: 0,
        skipped_after_stretched_wait: 0,
        stretched_waits: 0,
        skipped_own: 0,
        own_stall_ns,
        skipped_outside: 0,
    };
    let mut best = empty(0);
    let mut current = empty(0);
    for (i, row) in rows.iter().enumerate() {
        if !row.missed {
            current = empty(0);
            continue;
        }
        if current.misses == 0 {
            current = empty(row.cycle);
        }
        current.misses += 1;
        // The grid ticks this cycle's late wake-up slept through: late because the cycle
        // before ran past this tick, or because the plant itself did not run at the tick.
        let skipped = row.wake_ns.saturating_sub(row.scheduled_ns) / period_ns;
        if skipped > 0 && previous_overran(i) {
            let previous = &rows[i - 1];
            if previous.wait_end_ns.saturating_sub(previous.deadline_ns) <= own_stall_ns {
                current.skipped_after_stretched_wait += skipped;
                current.stretched_waits += 1;
            } else {
                current.skipped_after_wait += skipped;
            }
        } else {
            current.skipped_own += skipped;
        }
        if current.misses > best.misses {
            best = Streak { ..current };
        }
    }
    let streak_cycles = best.first..best.first + best.misses;
    best.skipped_outside = rows
        .iter()
        .filter(|row| !streak_cycles.contains(&row.cycle))
        .map(|row| row.wake_ns.saturating_sub(row.scheduled_ns) / period_ns)
        .sum();
    best
}

fn count(report: &Value, key: &str) -> u64 {
    report[key]
        .as_u64()
        .unwrap_or_else(|| panic!("report has no {key}: {report:#}"))
}

/// The report's figures a failure message names (the whole report goes to stderr first: a
/// CI log keeps a failure's last lines).
fn run_figures(report: &Value) -> String {
    format!(
        "status {}, {} cycles, {} skipped ticks in {} stalls, {} lost records",
        report["status"],
        report["cycles_completed"],
        report["skipped_ticks"],
        report["stalls"],
        report["lost_records"]
    )
}

#[test]
fn a_300_ms_controller_stop_at_1_khz_ends_the_run_at_exactly_the_default_limit() {
    common::observed("a 300 ms stall ending at the default limit", |attempt| {
        let (output, report, _, out) =
            run_with_stalled_controller(&format!("stall-default-limit-{attempt}"), &[]);
        eprintln!("{report:#}");
        let figures = run_figures(&report);
        assert_eq!(report["status"], "controller_lost", "{figures}");
        assert_eq!(output.status.code(), Some(1), "{figures}");
        assert_eq!(report["exit_code"], 1, "{figures}");
        // Exactly the streak of the default, 50 ms = 50 cycles at 1 kHz, named as the default.
        let errors = report["errors"].to_string();
        assert!(
            errors.contains("controller lost: 50 consecutive deadline misses")
                && errors
                    .contains("loop.controller_lost_after_ms = 50 ms (the default), 50 cycles"),
            "{figures}: {errors}"
        );
        // The 50 commands the stopped controller never sent are not records the log lost.
        assert_eq!(report["lost_records"], 0, "{figures}");
        let streak = longest_miss_streak(&out);
        assert_eq!(streak.misses, 50, "{figures}");
        // The plant's clock went on: the 50 misses took 50 periods, not 50 tick-rounded waits of
        // several ticks each (what the host steals from the plant skips a few ticks at most).
        clock_check(streak.skipped_ticks() * 2 < streak.misses, &streak, || {
            format!(
                "{figures}: the stall was charged to the plant's clock: {} skipped ticks inside \
                 the {} misses from cycle {}",
                streak.skipped_ticks(),
                streak.misses,
                streak.first
            )
        })
    });
}

#[test]
fn a_300_ms_controller_stop_with_the_limit_off_is_one_miss_per_period() {
    common::observed("a 300 ms stall with the limit off", |attempt| {
        let (output, report, stop, out) = run_with_stalled_controller(
            &format!("stall-no-limit-{attempt}"),
            &["--set", "loop.max_consecutive_misses=0"],
        );
        eprintln!("{report:#}");
        let run = run_figures(&report);
        // The torque held through the whole stop can throw the arm until it diverges after it:
        // physics, not the clock. Anything else ended the run for another reason.
        let status = report["status"].as_str().unwrap_or_default();
        assert!(status == "ok" || status == "diverged", "{run}");
        assert_eq!(
            output.status.code(),
            Some(if status == "ok" { 0 } else { 1 }),
            "{run}"
        );
        let completed = count(&report, "cycles_completed");
        // The stop in periods of 1 ms: at least `inner`, at most `outer` (see [`StopWindow`]).
        let (inner, outer) = (
            stop.inner.as_nanos() as u64 / 1_000_000,
            stop.outer.as_nanos().div_ceil(1_000_000) as u64,
        );
        let streak = longest_miss_streak(&out);
        let figures = format!(
            "{run}; a stop of {inner}-{outer} ms: a streak of {} misses from cycle {} ({} ticks skipped outside it); ticks \
             skipped in it: {} after late waits, {} after {} waits stretched no more than the \
             plant's own longest stall ({} us), {} after the plant's own late wake-ups",
            streak.misses,
            streak.first,
            streak.skipped_outside,
            streak.skipped_after_wait,
            streak.skipped_after_stretched_wait,
            streak.stretched_waits,
            streak.own_stall_ns / 1000,
            streak.skipped_own,
        );
        eprintln!("{figures}");
        // Every period of the stop is a missed cycle of its own, or a tick the plant skipped: the
        // streak covers the stop, less a few periods (a SIGSTOP takes effect when the controller
        // next runs, and its first missed deadline is half a period after the state it missed).
        // Before the plant's deadline wait was fixed: 39 misses and 261 skipped ticks in 300 ms.
        assert!(
            streak.misses + streak.skipped_ticks() + 5 >= inner,
            "{figures}: the streak does not cover the stop"
        );
        // The controller answers again as soon as it runs: the streak ends within 10 periods of
        // the SIGCONT (it first works through the stale states its subscriber buffered during
        // the stop, ~10 us each, oldest first, and the plant discards their torques as late).
        // Not a host-steal bound: time stolen from CPU 0 after the SIGCONT stalls the plant too,
        // whose late wake-ups then skip ticks instead of missing more cycles.
        assert!(
            streak.misses <= outer + 10,
            "{figures}: the controller stayed silent after its SIGCONT"
        );
        // The streak ended before the run did: it is the whole stop, not one cut short.
        assert!(
            streak.first + streak.misses < completed,
            "{figures}: the run ended inside the streak (cycle {completed})"
        );
        if status == "ok" {
            assert_eq!(completed, 4001, "{figures}");
        }
        // The plant's clock went on through the stop: its torque wait ends at each deadline. At
        // most 2 ticks are skipped after waits that ended late, except where the host stretched
        // a wait no more than it stretched the plant's own sleeps in the same run (under load
        // this VM leaves the plant unscheduled for 3-10 ms at times, with or without a
        // controller to wait for). Those must stay a few: a wait rounded to the scheduler tick
        // ends late on every miss, which no stall of the plant's own can excuse.
        clock_check(streak.skipped_after_wait <= 2, &streak, || {
            format!("{figures}: the stall was charged to the plant's clock")
        })?;
        clock_check(
            streak.stretched_waits * 10 <= streak.misses,
            &streak,
            || format!("{figures}: too many waits of the streak ended late"),
        )
    });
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

#[test]
fn with_late_apply_a_stopped_controller_is_lost_once_silent_for_the_limit() {
    let (output, report, _, out) =
        run_with_stalled_controller("stall-late-apply", &["--set", "loop.late=apply"]);
    eprintln!("{report:#}");
    let figures = run_figures(&report);
    assert_eq!(report["status"], "controller_lost", "{figures}");
    assert_eq!(output.status.code(), Some(1), "{figures}");
    // Late commands count as arrived: what ends the run is 50 cycles in which none came.
    let errors = report["errors"].to_string();
    assert!(
        errors.contains("controller lost: no command arrived in 50 consecutive cycles")
            && errors.contains("loop.controller_lost_after_ms = 50 ms (the default), 50 cycles"),
        "{figures}: {errors}"
    );
    assert_eq!(report["lost_records"], 0, "{figures}");
    assert_eq!(report["log_check"]["verdict_disagreements"], 0, "{figures}");
    // The run ends in the stop's streak: the last 50 cycles took nothing.
    let streak = longest_miss_streak(&out);
    assert!(streak.misses >= 50, "{figures}");
    assert_eq!(
        streak.first + streak.misses,
        count(&report, "cycles_completed"),
        "{figures}"
    );
}
