//! Foreign controllers (issue 11, docs/controller-contract.md): the Python binding against the
//! binary's contract, the Python PD controller as the controller process of real runs, its log
//! replayed through it bit for bit, and controllers of another contract refused at connect.
//!
//! The interpreter is `$ANPID_PYTHON` (`.ci/run` makes a venv with python/requirements.txt),
//! else `python3`. Without the `iceoryx2` package these tests fail under CI (`CI` set) and are
//! skipped, loudly, elsewhere. They assert counts, equality and messages, never latency.

use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

use crate::common;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn out_dir(test: &str) -> PathBuf {
    common::scratch_dir(test)
}

fn anpid(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(args)
        .current_dir(ROOT)
        .output()
        .expect("anpid starts")
}

/// `anpid run --json` with `extra`; the report and the run's log.
fn run(test: &str, extra: &[&str]) -> (Output, Value, Option<PathBuf>) {
    let dir = out_dir(test);
    let mut args = vec!["run", "--json", "--out", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let output = anpid(&args);
    let report: Value = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "the report is JSON ({e}):\n{}",
            common::output_text(&output)
        )
    });
    let log = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path().join("run.mcap"))
        .find(|path| path.exists());
    (output, report, log)
}

#[test]
fn the_ctypes_layouts_match_the_binarys_contract() {
    let python = common::python();
    let output = Command::new(&python)
        .arg(format!("{ROOT}/tests/python/test_contract_layout.py"))
        .env("ANPID_BIN", env!("CARGO_BIN_EXE_anpid"))
        .output();
    let Ok(output) = output else {
        assert!(std::env::var_os("CI").is_none(), "{python} does not start");
        eprintln!("SKIPPED: {python} does not start");
        return;
    };
    assert!(output.status.success(), "{}", common::output_text(&output));
}

#[test]
fn the_contract_json_lists_every_message_with_offsets() {
    let output = anpid(&["contract", "--json"]);
    assert!(output.status.success());
    let contract: Value = serde_json::from_slice(&output.stdout).unwrap();
    let names: Vec<&str> = contract["messages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["type_name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "anpid::StateMsg.v2",
            "anpid::CommandMsg.v2",
            "anpid::HelloMsg.v1",
            "anpid::CycleMsg.v4",
            "anpid::LateTorqueMsg.v2",
            "anpid::ProgressMsg.v1",
            "anpid::SnapshotMsg.v1"
        ]
    );
    let command = &contract["messages"][1];
    assert_eq!(command["size"], 272);
    assert_eq!(command["fields"][4]["name"], "signals");
    assert_eq!(command["fields"][4]["offset"], 24);
    assert_eq!(command["fields"][7]["name"], "published_ns");
    assert_eq!(command["fields"][7]["offset"], 264);
}

#[test]
fn the_python_pd_controller_completes_a_lockstep_run_that_replays_bit_for_bit() {
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let command = common::pd_command(&python);
    let (output, report, log) = run(
        "lockstep",
        &[
            "--mode",
            "lockstep",
            "--rate",
            "1000",
            "--duration",
            "1",
            "--controller-cmd",
            &command,
        ],
    );
    assert!(output.status.success(), "{report:#}");
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["cycles_completed"], 1001);
    assert_eq!(report["lost_records"], 0);
    assert_eq!(report["deadline_misses"], 0);
    assert_eq!(report["latency_us"]["round_trip"]["count"], 1001);
    assert_eq!(report["latency_us"]["compute"]["count"], 1001);
    assert_eq!(report["processes"]["controller"]["sched"], "external");
    assert!(
        report["controller"]
            .as_str()
            .unwrap()
            .contains("pd_controller.py"),
        "{report:#}"
    );
    let log = log.expect("the run wrote a log");
    let log = log.to_str().unwrap();

    // Through the same external controller: every torque bit for bit.
    let replayed = anpid(&["replay", log, "--json", "--controller-cmd", &command]);
    assert!(
        replayed.status.success(),
        "{}",
        common::output_text(&replayed)
    );
    let result: Value = serde_json::from_slice(&replayed.stdout).unwrap();
    assert_eq!(result["exact"], true);
    assert_eq!(result["compared"], 1001);

    // The built-in controller would check nothing of this run: refused unless asked for.
    for tool in [&["replay", log][..], &["replay", log, "--resim"][..]] {
        let refused = anpid(tool);
        assert_eq!(
            refused.status.code(),
            Some(2),
            "{}",
            common::output_text(&refused)
        );
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(
            stderr.contains("external controller") && stderr.contains("pd_controller.py"),
            "{stderr}"
        );
    }
    let builtin = anpid(&["replay", log, "--controller", "anpid"]);
    assert_eq!(
        builtin.status.code(),
        Some(1),
        "{}",
        common::output_text(&builtin)
    );
    assert!(String::from_utf8_lossy(&builtin.stdout).contains("mismatched"));

    // Another controller (other gains) is caught at its first torque.
    let other = format!("{command} --kp 3001");
    let replayed = anpid(&["replay", log, "--json", "--controller-cmd", &other]);
    assert_eq!(
        replayed.status.code(),
        Some(1),
        "{}",
        common::output_text(&replayed)
    );
    let result: Value = serde_json::from_slice(&replayed.stdout).unwrap();
    assert_eq!(result["exact"], false);
    assert_eq!(result["first_mismatch"]["field"], "tau[0]");
}

#[test]
fn a_deadline_run_with_the_python_controller_reports_compute_time_and_misses() {
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let command = common::pd_command(&python);
    let (_, report, _) = run(
        "deadline",
        &[
            "--mode",
            "deadline",
            "--rate",
            "1000",
            "--duration",
            "1",
            "--controller-cmd",
            &command,
            // An interpreter warming up (imports, its first allocations) can stall for more
            // than the default 50 ms, which would end the run as controller_lost: this test is
            // about the report's compute time and misses, not that limit.
            "--set",
            "loop.controller_lost_after_ms=2000",
        ],
    );
    assert_eq!(report["cycles_completed"], 1001, "{report:#}");
    // A SCHED_OTHER interpreter on a loaded 2-core machine can stall for longer than its state
    // buffer holds (64 ms here): then the run loses states and must say so, never `ok`.
    let lost = report["lost_records"].as_u64().unwrap();
    let expected_status = if lost == 0 { "ok" } else { "log_incomplete" };
    assert_eq!(report["status"], expected_status, "{report:#}");
    let misses = report["deadline_misses"].as_u64().unwrap();
    let round_trips = report["latency_us"]["round_trip"]["count"]
        .as_u64()
        .unwrap();
    // Every cycle had its torque on time (a round trip) or missed its deadline; a torque that
    // arrived after its deadline within its own cycle's wait has a round trip and a miss.
    assert!(round_trips <= 1001 && misses <= 1001, "{report:#}");
    assert!(round_trips + misses >= 1001, "{report:#}");
    // Every command that reached the logger carries the controller's own stamps.
    let computed = report["latency_us"]["compute"]["count"].as_u64().unwrap();
    assert!(computed >= round_trips && computed > 0, "{report:#}");
    assert!(report["latency_us"]["compute"]["p50"].as_f64().unwrap() > 0.0);
}

fn refused(test: &str, broken: &str, expected: &[&str]) {
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let command = format!("{python} {ROOT}/tests/python/bad_controller.py --break {broken}");
    let (output, report, _) = run(
        test,
        &[
            "--mode",
            "lockstep",
            "--duration",
            "1",
            "--set",
            "loop.connect_timeout_ms=5000",
            "--controller-cmd",
            &command,
        ],
    );
    assert_ne!(output.status.code(), Some(0), "{report:#}");
    assert_eq!(report["succeeded"], false);
    let errors = report["errors"].to_string();
    assert!(errors.contains("refused at connect"), "{errors}");
    for part in expected {
        assert!(errors.contains(part), "{part} not in {errors}");
    }
}

#[test]
fn a_controller_with_another_type_name_is_refused_at_connect() {
    refused(
        "type-name",
        "type-name",
        &["anpid::CommandMsg.v1", "anpid::CommandMsg.v2"],
    );
}

#[test]
fn a_controller_with_another_layout_is_refused_at_connect() {
    refused(
        "layout",
        "layout",
        &["another layout of `anpid::CommandMsg.v2`"],
    );
}
