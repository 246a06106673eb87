//! `loop.late = "apply"` in real runs (issue 21, first part): a command that arrives after its
//! deadline acts from its arrival instant, the plant integrates sample k once every arrival in
//! it is stamped, and the controller is lost only when it falls silent. Real processes, real
//! shared memory: the controller process holds every torque 1.3 ms after its state came
//! (`ANPID_TEST_FAULT=delay_torque_us=1300`), past the 1 ms deadline of a 500 Hz run.
//! Counts and bit-exactness only: the log is the truth, and `sim --latency trace:`, `replay`
//! and `replay --resim` must reproduce it.

use crate::common;

use common::{anpid, report_of as json, run_with_env, text};
use serde_json::Value;

const SLOW_LINK: [(&str, &str); 1] = [("ANPID_TEST_FAULT", "delay_torque_us=1300")];

/// A 3 s run at 500 Hz behind the slow link, its tracking measured over its last 2 s.
fn slow_link_run(test: &str, extra: &[&str]) -> (std::process::Output, Value, std::path::PathBuf) {
    let mut args = vec![
        "--rate",
        "500",
        "--duration",
        "3",
        "--set",
        "metrics.window_start_s=1",
        "--set",
        "metrics.window_end_s=3",
    ];
    args.extend(extra);
    run_with_env(test, &args, &SLOW_LINK)
}

fn count(report: &Value, key: &str) -> u64 {
    report[key]
        .as_u64()
        .unwrap_or_else(|| panic!("no {key} in {report:#}"))
}

#[test]
fn late_torques_act_in_a_real_run_and_its_trace_replays_it_bit_for_bit() {
    let (report, dir) = common::observed("a late-apply run behind a slow link", |attempt| {
        let (output, report, dir) = slow_link_run(
            &format!("late-apply-{attempt}"),
            &["--set", "loop.late=apply"],
        );
        // The held torque of a host stall can throw the arm: physics, but then the run is
        // not the one this test is about.
        if report["status"] == "diverged" {
            return Err(format!("the arm diverged: {}", report["errors"]));
        }
        match report["lost_records"].as_u64() {
            Some(0) => {}
            lost => return Err(format!("the run lost {lost:?} log records")),
        }
        assert_eq!(report["status"], "ok", "{report:#}");
        assert_eq!(output.status.code(), Some(0), "{report:#}");
        Ok((report, dir))
    });
    // Every cycle missed its 1 ms deadline, and the run still completed: late is not lost.
    let cycles = count(&report, "cycles_completed");
    assert_eq!(cycles, 1501, "{report:#}");
    assert_eq!(count(&report, "deadline_misses"), cycles, "{report:#}");
    // Each late torque acted, unless a newer one had already (a host stall can bunch them).
    let applied = count(&report, "late_applied");
    let discarded = count(&report, "late_torques");
    assert!(applied > cycles / 2, "{applied} of {cycles}: {report:#}");
    // Every verdict and count re-checked from the logged stamps.
    let check = &report["log_check"];
    assert_eq!(check["verdict_disagreements"], 0, "{report:#}");
    assert_eq!(check["verdicts_checked"], cycles, "{report:#}");
    assert_eq!(check["recomputed"]["late_applied"], applied, "{report:#}");
    assert_eq!(
        check["recomputed"]["late_discarded"], discarded,
        "{report:#}"
    );
    assert_eq!(report["verdicts_checked"], true, "{report:#}");

    let log = dir.join("run.mcap");
    let log_arg = log.to_str().unwrap();
    // Replay and re-simulation: bit for bit.
    for extra in [&[][..], &["--resim"][..]] {
        let mut args = vec!["replay", log_arg];
        args.extend(extra);
        let replay = anpid(&args);
        assert_eq!(
            replay.status.code(),
            Some(0),
            "{}",
            common::output_text(&replay)
        );
        assert!(
            text(&replay.stdout).contains("bit-exact"),
            "{}",
            common::output_text(&replay)
        );
    }
    // `report` names them, recounted from the log.
    let shown = anpid(&["report", log_arg]);
    assert_eq!(
        shown.status.code(),
        Some(0),
        "{}",
        common::output_text(&shown)
    );
    assert!(
        text(&shown.stdout).contains(&format!("applied: {applied} (each from its arrival)")),
        "{}",
        common::output_text(&shown)
    );
    // Simulated time on the run's own trace: the same misses, the same late torques acting,
    // the same tracking and the same final state, bit for bit (JSON numbers print every bit).
    let latency = format!("trace:{log_arg}");
    let config = dir.join("config.toml");
    let sim = anpid(&[
        "sim",
        "--config",
        config.to_str().unwrap(),
        "--latency",
        &latency,
        "--json",
    ]);
    assert_eq!(sim.status.code(), Some(0), "{}", common::output_text(&sim));
    let sim = json(&sim);
    assert_eq!(sim["end"], "completed", "{sim:#}");
    assert_eq!(sim["deadline_misses"], cycles, "{sim:#}");
    assert_eq!(sim["late_applied"], applied, "{sim:#}");
    assert_eq!(sim["late_discarded"], discarded, "{sim:#}");
    assert_eq!(sim["final"], report["final"], "{sim:#}");
    let tracking = &report["tracking"];
    assert!(tracking.is_object(), "{report:#}");
    for key in ["x_ma", "x_rms", "y_ma", "y_rms"] {
        assert_eq!(
            sim["tracking"][key], tracking[key],
            "{key}: {sim:#} {tracking:#}"
        );
    }
    // And the latency budget on that trace runs.
    let budget = anpid(&[
        "budget",
        "--trace",
        log_arg,
        "--scale",
        "0,1,4",
        "--controller",
        "cpid",
        "--set",
        "run.duration_s=1",
        "--set",
        "metrics.window_start_s=0.5",
        "--set",
        "metrics.window_end_s=1",
        "--json",
    ]);
    assert_eq!(
        budget.status.code(),
        Some(0),
        "{}",
        common::output_text(&budget)
    );
    assert_eq!(json(&budget)["late"], "apply");
}

#[test]
fn discarding_the_same_late_torques_loses_the_controller_at_the_limit() {
    let (output, report, _) = slow_link_run(
        "late-discard",
        &["--set", "loop.controller_lost_after_ms=50"],
    );
    // 50 ms at 500 Hz: 25 misses in a row, the first 25 cycles.
    assert_eq!(report["status"], "controller_lost", "{report:#}");
    assert_eq!(output.status.code(), Some(1), "{report:#}");
    assert_eq!(count(&report, "cycles_completed"), 25, "{report:#}");
    let errors = report["errors"].to_string();
    assert!(
        errors.contains("controller lost: 25 consecutive deadline misses"),
        "{report:#}"
    );
}
