//! Controller snapshots in three-process runs (issue 10 §5): the controller process publishes
//! its state every `log.snapshot_interval_s`, the logger writes it to `/controller/snapshot`
//! as `anpid sim --mcap` does, and a sliced `replay` / `replay --resim` of an `anpid run` log
//! starts at the snapshot at or before A, bit for bit. A lockstep run's snapshots are those of
//! the simulation; a lost snapshot is counted and the run is not ok.
//!
//! Real processes over iceoryx2, each run with its own run id. Counts and bits, never latency.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

use crate::common;

fn out_dir(test: &str) -> PathBuf {
    common::out_dir(test)
}

fn anpid(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_anpid"));
    command.args(args).env_remove("ANPID_TEST_FAULT");
    for (key, value) in env {
        command.env(key, value);
    }
    command.output().expect("anpid starts")
}

/// `anpid run --json --out DIR extra…`: the output, the report and the run directory.
fn run(test: &str, extra: &[&str], env: &[(&str, &str)]) -> (Output, Value, PathBuf) {
    let dir = out_dir(test);
    let mut args = vec!["run", "--json", "--out", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let output = anpid(&args, env);
    let report: Value = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "the report is JSON ({e}):\n{}",
            common::output_text(&output)
        )
    });
    let run_dir = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .find(|path| path.join("run.mcap").exists())
        .unwrap_or_else(|| {
            panic!(
                "a run directory with a log:\n{}",
                common::output_text(&output)
            )
        });
    (output, report, run_dir)
}

/// `anpid replay LOG [--resim] --from-cycle A --to-cycle B --json`, which must succeed.
fn sliced_replay(log: &Path, resim: bool, from: u64, to: u64) -> Value {
    let (from, to) = (from.to_string(), to.to_string());
    let mut args = vec!["replay", log.to_str().unwrap()];
    if resim {
        args.push("--resim");
    }
    args.extend(["--from-cycle", &from, "--to-cycle", &to, "--json"]);
    let output = anpid(&args, &[]);
    assert!(
        output.status.success(),
        "{args:?}: {}",
        common::output_text(&output)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

/// (cycle, controller, bits of every value) of each snapshot in the log.
fn snapshots(log: &Path) -> Vec<(u64, String, Vec<u64>)> {
    anpid::log::read_log(log)
        .unwrap()
        .snapshots
        .iter()
        .map(|s| {
            (
                s.cycle,
                s.controller.clone(),
                s.state.iter().map(|v| v.to_bits()).collect(),
            )
        })
        .collect()
}

const EVERY_QUARTER_SECOND: &str = "log.snapshot_interval_s=0.25";

#[test]
fn a_lockstep_run_logs_the_simulations_snapshots_and_its_slices_start_there() {
    let (output, report, run_dir) = run(
        "lockstep",
        &[
            "--mode",
            "lockstep",
            "--rate",
            "1000",
            "--duration",
            "2",
            "--set",
            EVERY_QUARTER_SECOND,
        ],
        &[],
    );
    assert!(output.status.success(), "{}", common::output_text(&output));
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["lost_records"], 0, "{report:#}");
    // 2001 cycles, a snapshot before cycles 0, 250, …, 2000.
    assert_eq!(report["snapshots"]["published"], 9, "{report:#}");
    assert_eq!(report["snapshots"]["logged"], 9, "{report:#}");
    assert_eq!(report["snapshots"]["not_published"], 0, "{report:#}");
    let log = run_dir.join("run.mcap");
    let logged = snapshots(&log);
    let cycles: Vec<u64> = logged.iter().map(|s| s.0).collect();
    assert_eq!(cycles, (0..=2000).step_by(250).collect::<Vec<_>>());
    assert!(logged.iter().all(|s| s.1 == "anpid"));
    assert_eq!(
        logged[0].2.len(),
        anpid::model::control::ControllerState::SNAPSHOT_VALUES
    );

    // lockstep ≡ sim: the same configuration in-process writes the same snapshots, bit for bit.
    let sim_log = run_dir.join("sim.mcap");
    let config = run_dir.join("config.toml");
    let sim = anpid(
        &[
            "sim",
            "--config",
            config.to_str().unwrap(),
            "--mcap",
            sim_log.to_str().unwrap(),
        ],
        &[],
    );
    assert!(sim.status.success(), "{}", common::output_text(&sim));
    assert_eq!(snapshots(&sim_log), logged);

    // A slice starts at the snapshot at or before A and is bit-exact from there.
    for resim in [false, true] {
        let result = sliced_replay(&log, resim, 600, 900);
        assert_eq!(result["exact"], true, "resim {resim}: {result}");
        assert_eq!(result["compared"], 301, "resim {resim}: {result}");
        assert_eq!(result["started_at"], 500, "resim {resim}: {result}");
    }
    // The report lists the snapshot channel, complete.
    let out = anpid(&["report", log.to_str().unwrap(), "--json"], &[]);
    assert!(out.status.success(), "{}", common::output_text(&out));
    let analysis: Value = serde_json::from_slice(&out.stdout).unwrap();
    let channel = analysis["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == "/controller/snapshot")
        .cloned()
        .expect("the snapshot channel is reported");
    assert_eq!(channel["present"], 9);
    assert_eq!(channel["missing"], 0);
    let _ = std::fs::remove_dir_all(run_dir.parent().unwrap());
}

#[test]
fn a_deadline_runs_slices_replay_and_resimulate_from_its_snapshots() {
    let (report, run_dir) = common::observed("every snapshot of a deadline run", |_| {
        let (_, report, run_dir) = run(
            "deadline",
            &[
                "--mode",
                "deadline",
                "--rate",
                "1000",
                "--duration",
                "2",
                "--set",
                EVERY_QUARTER_SECOND,
                "--set",
                "loop.max_consecutive_misses=0",
            ],
            &[],
        );
        match report["lost_records"].as_u64() {
            Some(0) => Ok((report, run_dir)),
            lost => Err(format!("the run lost {lost:?} log records")),
        }
    });
    assert_eq!(report["cycles_completed"], 2001, "{report:#}");
    let log = run_dir.join("run.mcap");
    let logged = snapshots(&log);
    let cycles: Vec<u64> = logged.iter().map(|s| s.0).collect();
    assert_eq!(cycles, (0..=2000).step_by(250).collect::<Vec<_>>());
    assert!(
        logged.iter().any(|s| s.0 == 500),
        "the snapshot of cycle 500 is there: {:?}",
        logged.iter().map(|s| s.0).collect::<Vec<_>>()
    );
    for resim in [false, true] {
        let result = sliced_replay(&log, resim, 600, 900);
        assert_eq!(result["exact"], true, "resim {resim}: {result}");
        assert_eq!(result["started_at"], 500, "resim {resim}: {result}");
        if report["lost_records"] == 0 {
            assert_eq!(result["compared"], 301, "resim {resim}: {result}");
        }
    }
    let _ = std::fs::remove_dir_all(run_dir.parent().unwrap());
}

#[test]
fn a_lost_snapshot_is_counted_the_run_is_not_ok_and_a_slice_starts_earlier() {
    let (output, report, run_dir) = run(
        "lost",
        &[
            "--mode",
            "lockstep",
            "--rate",
            "1000",
            "--duration",
            "1",
            "--set",
            EVERY_QUARTER_SECOND,
        ],
        &[("ANPID_TEST_FAULT", "lose_snapshot_at=500")],
    );
    assert_ne!(output.status.code(), Some(0), "{report:#}");
    assert_eq!(report["status"], "log_incomplete", "{report:#}");
    assert_eq!(report["lost_records"], 1, "{report:#}");
    assert_eq!(report["snapshots"]["published"], 5, "{report:#}");
    assert_eq!(report["snapshots"]["logged"], 4, "{report:#}");
    let log = run_dir.join("run.mcap");
    let cycles: Vec<u64> = snapshots(&log).iter().map(|s| s.0).collect();
    assert_eq!(cycles, [0, 250, 750, 1000]);
    let out = anpid(&["report", log.to_str().unwrap(), "--json"], &[]);
    let analysis: Value = serde_json::from_slice(&out.stdout).unwrap();
    let channel = analysis["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == "/controller/snapshot")
        .cloned()
        .expect("the snapshot channel is reported");
    assert_eq!(channel["missing"], 1, "{channel}");
    assert_eq!(channel["first_gaps"], serde_json::json!([[500, 500]]));
    // Without the snapshot of 500 the slice starts at 250, still bit for bit.
    let result = sliced_replay(&log, false, 600, 700);
    assert_eq!(result["exact"], true, "{result}");
    assert_eq!(result["started_at"], 250, "{result}");
    assert_eq!(result["compared"], 101, "{result}");
    let _ = std::fs::remove_dir_all(run_dir.parent().unwrap());
}

#[test]
fn the_last_snapshot_is_logged_even_when_it_trails_the_runs_end() {
    // Cycle 1000 is the last: its snapshot goes out after its command, here 100 ms after, as
    // from a controller preempted between the two; the logger waits for it.
    let (output, report, run_dir) = run(
        "trailing",
        &[
            "--mode",
            "lockstep",
            "--rate",
            "1000",
            "--duration",
            "1",
            "--set",
            EVERY_QUARTER_SECOND,
        ],
        &[("ANPID_TEST_FAULT", "delay_snapshot_at=1000")],
    );
    assert!(output.status.success(), "{}", common::output_text(&output));
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["lost_records"], 0, "{report:#}");
    assert_eq!(report["snapshots"]["logged"], 5, "{report:#}");
    let cycles: Vec<u64> = snapshots(&run_dir.join("run.mcap"))
        .iter()
        .map(|s| s.0)
        .collect();
    assert_eq!(cycles, [0, 250, 500, 750, 1000]);
    let _ = std::fs::remove_dir_all(run_dir.parent().unwrap());
}
