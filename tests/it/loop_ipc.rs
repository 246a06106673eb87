//! The three-process loop with real processes and real iceoryx2 shared memory. Every run gets
//! its own run id (iceoryx2 domain and service names), so these tests run in parallel with each
//! other and with any other run on the machine. They assert counts and equality, never latency.

use crate::common;

use std::path::PathBuf;
use std::process::{Command, Output};

use rustix::process::Signal;
use serde_json::Value;

fn out_dir(test: &str) -> PathBuf {
    common::scratch_dir(test)
}

fn anpid(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(args)
        .output()
        .expect("anpid starts")
}

/// A run that must succeed; one the shared machine broke (a host stall long enough to lose
/// the controller, records lost) is run once more, and a second failure fails the test.
fn run_json(test: &str, extra: &[&str]) -> Value {
    crate::common::observed(&format!("a sound run ({test})"), |_| {
        let dir = out_dir(test);
        let mut args = vec!["run", "--json", "--out", dir.to_str().unwrap()];
        args.extend_from_slice(extra);
        let output = anpid(&args);
        if output.status.success() {
            return Ok(serde_json::from_slice(&output.stdout).expect("the report is JSON"));
        }
        Err(format!(
            "anpid {args:?} failed:\nstdout: {}\nstderr: {}",
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        ))
    })
}

fn sim_final(extra: &[&str]) -> Value {
    let mut args = vec!["sim", "--json"];
    args.extend_from_slice(extra);
    let output = anpid(&args);
    assert!(output.status.success());
    let json: Value = serde_json::from_slice(&output.stdout).unwrap();
    json["final"].clone()
}

#[test]
fn a_lockstep_run_is_bit_identical_to_the_in_process_simulation() {
    let report = run_json(
        "lockstep",
        &["--mode", "lockstep", "--rate", "1000", "--duration", "1"],
    );
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["cycles_planned"], 1001);
    assert_eq!(report["cycles_completed"], 1001);
    assert_eq!(report["lost_records"], 0);
    assert_eq!(report["deadline_misses"], 0);
    assert_eq!(report["latency_us"]["round_trip"]["count"], 1001);
    // serde_json round-trips f64 exactly: equal JSON numbers are equal bits.
    assert_eq!(report["final"], sim_final(&["--set", "run.duration_s=1"]));
    for process in ["plant", "controller", "logger"] {
        assert!(report["processes"][process]["pid"].as_u64().unwrap() > 0);
    }
}

#[test]
fn a_free_running_run_completes_and_matches_the_simulation() {
    let report = run_json(
        "free",
        &[
            "--rate",
            "0",
            "--duration",
            "2",
            "--set",
            "run.controller=apid",
        ],
    );
    assert_eq!(report["cycles_completed"], 2001);
    assert_eq!(report["lost_records"], 0);
    assert!(report["rate_hz"]["target"].is_null());
    assert!(report["rate_hz"]["achieved"].as_f64().unwrap() > 0.0);
    assert_eq!(
        report["final"],
        sim_final(&["--set", "run.duration_s=2", "--controller", "apid"])
    );
}

#[test]
fn a_deadline_mode_run_completes_and_accounts_for_every_cycle() {
    let report = run_json(
        "deadline",
        &["--mode", "deadline", "--rate", "1000", "--duration", "1"],
    );
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["cycles_completed"], 1001);
    assert_eq!(report["lost_records"], 0);
    let misses = report["deadline_misses"].as_u64().unwrap();
    let round_trips = report["latency_us"]["round_trip"]["count"]
        .as_u64()
        .unwrap();
    // Every cycle either had its torque on time (a round trip) or missed its deadline; a
    // torque taken after its deadline has a round trip and is a miss.
    assert!(round_trips + misses >= 1001, "{report:#}");
    assert!(round_trips <= 1001 && misses <= 1001, "{report:#}");
    // The default metric window (5-10 s) lies beyond this 1 s run.
    assert!(report["tracking"].is_null(), "{report:#}");
}

#[test]
fn two_runs_in_parallel_both_succeed() {
    let a =
        std::thread::spawn(|| run_json("parallel-a", &["--mode", "lockstep", "--duration", "1"]));
    let b = std::thread::spawn(|| {
        run_json(
            "parallel-b",
            &[
                "--mode",
                "lockstep",
                "--duration",
                "1",
                "--controller",
                "cpid",
            ],
        )
    });
    let (a, b) = (a.join().unwrap(), b.join().unwrap());
    assert_ne!(a["run_id"], b["run_id"]);
    for report in [&a, &b] {
        assert_eq!(report["cycles_completed"], 1001);
        assert_eq!(report["lost_records"], 0);
    }
    assert_eq!(a["final"], sim_final(&["--set", "run.duration_s=1"]));
    assert_eq!(
        b["final"],
        sim_final(&["--set", "run.duration_s=1", "--controller", "cpid"])
    );
}

#[test]
fn every_binary_answers_help() {
    for binary in [
        env!("CARGO_BIN_EXE_anpid"),
        env!("CARGO_BIN_EXE_anpid-plant"),
        env!("CARGO_BIN_EXE_anpid-controller"),
        env!("CARGO_BIN_EXE_anpid-logger"),
    ] {
        let output = Command::new(binary).arg("--help").output().unwrap();
        assert!(output.status.success(), "{binary}");
        let text = String::from_utf8_lossy(&output.stdout);
        assert!(
            text.contains("--config") || text.contains("Usage"),
            "{binary}: {text}"
        );
    }
    let output = anpid(&["run", "--help"]);
    let text = String::from_utf8_lossy(&output.stdout);
    for option in [
        "--rate",
        "--duration",
        "--mode",
        "--out",
        "--json",
        "--baseline",
    ] {
        assert!(text.contains(option), "run --help lacks {option}");
    }
}

#[test]
fn bad_loop_options_are_rejected_with_exit_code_2() {
    for args in [
        &["run", "--rate", "-5"][..],
        &["run", "--duration", "0"],
        &["run", "--rate", "nan"],
        &["run", "--set", "loop.deadline_fraction=1.5"],
        &["run", "--set", "rt.plant.fifo_priority=120"],
    ] {
        let output = anpid(args);
        assert_eq!(
            output.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
}

#[test]
fn a_plant_without_a_controller_gives_up_with_a_clear_error() {
    let run_id = format!("lonely-{}", std::process::id());
    let output = Command::new(env!("CARGO_BIN_EXE_anpid-plant"))
        .args(["--run-id", &run_id, "--set", "loop.connect_timeout_ms=300"])
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("did not connect"), "{stderr}");
    anpid::ipc::remove_run_leftovers(&anpid::ipc::RunNames::new(&run_id).unwrap()).unwrap();
}

#[test]
fn a_controller_that_dies_ends_a_lockstep_run_with_an_error() {
    let run_id = format!("orphan-{}", std::process::id());
    let dir = out_dir("orphan");
    let mut plant = Command::new(env!("CARGO_BIN_EXE_anpid-plant"))
        .args([
            "--run-id",
            &run_id,
            "--no-logger",
            "--set",
            "loop.mode=\"lockstep\"",
        ])
        .args([
            "--set",
            "loop.watchdog_ms=300",
            "--out",
            dir.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut controller = Command::new(env!("CARGO_BIN_EXE_anpid-controller"))
        .args(["--run-id", &run_id])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(700));
    controller.kill().unwrap();
    controller.wait().unwrap();
    let status = plant.wait().unwrap();
    assert_eq!(status.code(), Some(1));
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("plant.json")).unwrap()).unwrap();
    assert!(
        summary["error"].as_str().unwrap().contains("watchdog"),
        "{summary:#}"
    );
    assert!(summary["cycles_completed"].as_u64().unwrap() > 0);
    // Whatever the SIGKILLed controller left in shared memory can be removed.
    let names = anpid::ipc::RunNames::new(&run_id).unwrap();
    let prefix = names.prefix().unwrap();
    anpid::ipc::remove_run_leftovers(&names).unwrap();
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(Result::ok)
        .filter(|entry| entry.file_name().to_string_lossy().starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn the_logger_writes_every_cycle_and_replay_reproduces_it_bit_for_bit() {
    let report = run_json(
        "mcap",
        &[
            "--mode",
            "deadline",
            "--duration",
            "1",
            "--set",
            "loop.max_consecutive_misses=1000000",
        ],
    );
    assert_eq!(report["lost_records"], 0);
    let dir = out_dir("mcap");
    let run_dir = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .find(|path| {
            path.to_string_lossy()
                .contains(report["run_id"].as_str().unwrap())
        })
        .expect("the run directory");
    let log = run_dir.join("run.mcap");
    for extra in [&[][..], &["--resim"][..]] {
        let mut args = vec!["replay", log.to_str().unwrap(), "--json"];
        args.extend_from_slice(extra);
        let output = anpid(&args);
        assert!(
            output.status.success(),
            "replay {extra:?}: {}{}",
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        );
    }
    let output = anpid(&["report", log.to_str().unwrap(), "--json"]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn sigint_to_the_launcher_stops_the_run_and_finishes_the_log() {
    let dir = out_dir("sigint");
    let child = Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args([
            "run",
            "--json",
            "--duration",
            "30",
            "--out",
            dir.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    // The pid is our unreaped child.
    common::kill(child.id() as i32, Signal::INT);
    let output = child.wait_with_output().unwrap();
    let report: Value = serde_json::from_slice(&output.stdout).expect("a report despite SIGINT");
    let completed = report["cycles_completed"].as_u64().unwrap();
    assert!(completed > 0 && completed < 30_001, "{report:#}");
    assert_eq!(report["lost_records"], 0);
    let run_dir = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .find(|path| {
            path.to_string_lossy()
                .contains(report["run_id"].as_str().unwrap())
        })
        .expect("the run directory");
    // A finished file has its summary and footer: report reads it without recovery, and
    // replay finds every logged command bit-exact.
    let log = run_dir.join("run.mcap");
    let replay = anpid(&["replay", log.to_str().unwrap(), "--json"]);
    assert!(
        replay.status.success(),
        "{}",
        String::from_utf8_lossy(&replay.stderr)
    );
    let replayed: Value = serde_json::from_slice(&replay.stdout).unwrap();
    assert_eq!(replayed["compared"], completed, "{replayed:#}");
    // Stopped before its plan: the log says so, not "completed".
    let report_text = anpid(&["report", log.to_str().unwrap()]);
    let report_text = String::from_utf8_lossy(&report_text.stdout);
    assert!(
        report_text.contains("the run did NOT complete its plan: it ended with `stopped`"),
        "{report_text}"
    );
}
