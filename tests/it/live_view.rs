//! The live view of a real `anpid run --live`, watched by a real WebSocket client speaking
//! Foxglove's protocol: `tests/python/live_client.py` (Python `websockets`, protobuf decoded with
//! the advertised schemas). The interpreter is `$ANPID_PYTHON` (`.ci/run` makes a venv from
//! `tests/python/requirements.txt`), else `python3`; without `websockets` the tests fail under CI
//! (`CI` set) and are skipped, loudly, elsewhere.
//!
//! Every run has its own run id and a free loopback port. The tests assert counts, equality and
//! thread placement, never speed.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common;

const CLIENT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/live_client.py");

fn out_dir(test: &str) -> PathBuf {
    common::scratch_dir(test)
}

fn start_run(dir: &Path, port: u16, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(["run", "--json", "--out", dir.to_str().unwrap()])
        .args(["--live", &format!("127.0.0.1:{port}")])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("anpid starts")
}

fn start_client(python: &str, port: u16, args: &[&str]) -> Child {
    Command::new(python)
        .arg(CLIENT)
        .args(["--port", &port.to_string()])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python starts")
}

fn client_summary(output: &Output) -> Value {
    assert!(
        output.status.success(),
        "live client failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).expect("the client prints JSON")
}

fn finished_report(run: Child) -> Value {
    let output = run.wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "anpid run failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).expect("the report is JSON")
}

fn run_directory(dir: &Path, report: &Value) -> PathBuf {
    let run_id = report["run_id"].as_str().unwrap();
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .find(|path| path.to_string_lossy().contains(run_id))
        .expect("the run directory")
}

/// Every cycle planned was completed and logged, nothing lost.
fn assert_every_cycle_logged(report: &Value, run_dir: &Path) -> anpid::log::LogContents {
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["lost_records"], 0, "{report:#}");
    assert_eq!(report["cycles_completed"], report["cycles_planned"]);
    let log = anpid::log::read_log(&run_dir.join("run.mcap")).expect("the log reads");
    assert_eq!(
        log.states.len() as u64,
        report["cycles_planned"].as_u64().unwrap()
    );
    log
}

/// The `anpid logger` child of the launcher `run`, once it exists. A launcher that ended first
/// (or no logger within `within`) fails the test with the launcher's own output, which says why.
fn logger_pid(run: &mut Child, within: Duration) -> u32 {
    let launcher = run.id();
    let started = Instant::now();
    while started.elapsed() < within {
        if let Some(status) = run.try_wait().unwrap() {
            let mut stdout = String::new();
            let mut stderr = String::new();
            use std::io::Read;
            let _ = run
                .stdout
                .take()
                .map(|mut out| out.read_to_string(&mut stdout));
            let _ = run
                .stderr
                .take()
                .map(|mut err| err.read_to_string(&mut stderr));
            panic!(
                "anpid run ended ({status}) before its logger was seen:\nstdout: {stdout}\nstderr: {stderr}"
            );
        }
        let entries = std::fs::read_dir("/proc").unwrap().filter_map(Result::ok);
        for entry in entries {
            let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
                continue;
            };
            // After the command name: state is field 3, ppid field 4. Only the launcher's
            // children have their command line read: reading another process's waits for its
            // memory map lock, which a busy process (a load generator, an mlockall) holds long.
            let parent = stat_fields(&entry.path().join("stat"))
                .and_then(|fields| fields.get(1).and_then(|ppid| ppid.parse::<u32>().ok()));
            if parent != Some(launcher) {
                continue;
            }
            let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
            if cmdline.split(|&byte| byte == 0).nth(1) == Some(b"logger") {
                return pid;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = run.kill();
    panic!("no logger child of anpid run (pid {launcher}) within {within:?}");
}

/// The fields of a `/proc/.../stat` after the parenthesised command name.
fn stat_fields(path: &Path) -> Option<Vec<String>> {
    let text = std::fs::read_to_string(path).ok()?;
    let (_, rest) = text.rsplit_once(')')?;
    Some(rest.split_whitespace().map(str::to_owned).collect())
}

#[derive(Debug)]
struct ThreadInfo {
    name: String,
    /// The scheduling policy number (0 = SCHED_OTHER, 1 = SCHED_FIFO).
    policy: u32,
    cpus: BTreeSet<usize>,
}

fn parse_cpu_list(list: &str) -> BTreeSet<usize> {
    let mut cpus = BTreeSet::new();
    for part in list.trim().split(',').filter(|part| !part.is_empty()) {
        match part.split_once('-') {
            Some((low, high)) => cpus.extend(low.parse::<usize>().unwrap()..=high.parse().unwrap()),
            None => {
                cpus.insert(part.parse().unwrap());
            }
        }
    }
    cpus
}

fn threads(pid: u32) -> Vec<ThreadInfo> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    tasks
        .filter_map(Result::ok)
        .filter_map(|task| {
            let name = std::fs::read_to_string(task.path().join("comm")).ok()?;
            // Field 41 of stat is the policy: index 38 after the command name.
            let policy = stat_fields(&task.path().join("stat"))?
                .get(38)?
                .parse()
                .ok()?;
            let status = std::fs::read_to_string(task.path().join("status")).ok()?;
            let cpus = status
                .lines()
                .find_map(|line| line.strip_prefix("Cpus_allowed_list:"))
                .map(parse_cpu_list)?;
            Some(ThreadInfo {
                name: name.trim().to_owned(),
                policy,
                cpus,
            })
        })
        .collect()
}

/// The logger's threads once the live view's publisher and runtime threads are up.
fn logger_threads_with_live_view(logger: u32, within: Duration) -> Vec<ThreadInfo> {
    let started = Instant::now();
    loop {
        let found = threads(logger);
        let has = |name: &str| found.iter().any(|thread| thread.name == name);
        if (has("anpid-live") && has("anpid-live-io")) || started.elapsed() >= within {
            return found;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn bits(value: &Value) -> u64 {
    value.as_u64().expect("f64 bits as an integer")
}

fn plant_cycles(summary: &Value) -> Vec<u64> {
    summary["plant_state"]
        .as_array()
        .unwrap()
        .iter()
        .map(|state| state["cycle"].as_u64().unwrap())
        .collect()
}

/// The interpreter for the WebSocket clients (both tests need the same modules).
fn client_python() -> Option<String> {
    common::python_with(
        "websockets, google.protobuf",
        "-r tests/python/requirements.txt",
    )
}

#[test]
fn the_live_view_serves_the_logged_run_over_the_foxglove_protocol() {
    let Some(python) = client_python() else {
        return;
    };
    let port = common::free_listen_port();
    let dir = out_dir("watch");
    // A FIFO, memory-locked logger: the live view's threads must not inherit either.
    let mut run = start_run(
        &dir,
        port,
        &[
            "--rate",
            "1000",
            "--duration",
            "3",
            "--set",
            "rt.logger.fifo_priority=10",
            "--set",
            "rt.logger.mlockall=true",
        ],
    );
    let client = start_client(&python, port, &["--mode", "watch", "--max-seconds", "60"]);
    let logger = logger_pid(&mut run, Duration::from_secs(60));
    let logger_threads = logger_threads_with_live_view(logger, Duration::from_secs(20));
    let summary = client_summary(&client.wait_with_output().unwrap());
    let report = finished_report(run);
    let run_dir = run_directory(&dir, &report);
    let log = assert_every_cycle_logged(&report, &run_dir);

    // The protocol: Foxglove's, under the SDK's subprotocol name; the old name alone is refused.
    assert_eq!(summary["subprotocol"], "foxglove.sdk.v1");
    assert_eq!(summary["legacy_subprotocol_status"], 400);
    assert_eq!(summary["server_name"], "anpid");
    assert_eq!(summary["bad_frames"], 0);
    assert_eq!(summary["closed_by_server"], true, "the run's end closes it");
    let advertised: BTreeSet<(String, String)> = summary["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|channel| {
            assert_eq!(channel["encoding"], "protobuf");
            assert_eq!(channel["schemaEncoding"], "protobuf");
            (
                channel["topic"].as_str().unwrap().to_owned(),
                channel["schemaName"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    let expected: BTreeSet<(String, String)> = [
        ("/plant/state", "anpid.PlantState"),
        ("/controller/command", "anpid.ControllerCommand"),
        ("/cycle/timing", "anpid.CycleTiming"),
        ("/arm/scene", "foxglove.SceneUpdate"),
        ("/latency/summary", "anpid.LatencySummary"),
    ]
    .into_iter()
    .map(|(topic, schema)| (topic.to_owned(), schema.to_owned()))
    .collect();
    assert_eq!(advertised, expected);

    // /plant/state: decimated to 50 Hz of a 1 kHz run, in order, stamped with t_k, and equal bit
    // for bit to what the log holds for the same cycle.
    let states = summary["plant_state"].as_array().unwrap();
    let cycles = plant_cycles(&summary);
    assert!(cycles.len() >= 20, "{} states received", cycles.len());
    assert!(
        cycles.windows(2).all(|pair| pair[0] < pair[1]),
        "{cycles:?}"
    );
    for (state, &cycle) in states.iter().zip(&cycles) {
        assert_eq!(cycle % 20, 0, "decimated to every 20th cycle");
        assert_eq!(state["timestamp"].as_u64().unwrap(), cycle * 1_000_000);
        let logged = &log.states[cycle as usize].sample;
        assert_eq!(logged.cycle, cycle);
        assert_eq!(bits(&state["t_bits"]), logged.t.to_bits());
        for joint in 0..2 {
            assert_eq!(bits(&state["q_bits"][joint]), logged.q[joint].to_bits());
            assert_eq!(bits(&state["dq_bits"][joint]), logged.dq[joint].to_bits());
        }
    }
    // A cycle's command goes out with its cycle; one the logger wrote without its command (it
    // came after the lag limit) is in neither the log nor the live view.
    let with_command = cycles
        .iter()
        .filter(|&&cycle| log.commands.iter().any(|c| c.cycle == cycle))
        .count();
    assert_eq!(summary["messages"]["/controller/command"], with_command);
    assert_eq!(summary["messages"]["/arm/scene"], cycles.len());
    assert_eq!(summary["scene_entity_ids"], serde_json::json!(["arm"]));
    let stages: Vec<&str> = anpid::platform::latency::Stage::ALL
        .iter()
        .map(|s| s.name())
        .collect();
    assert_eq!(summary["latency_stages"], serde_json::json!(stages));

    // The live view's threads: SCHED_OTHER, off the plant's and the controller's CPU.
    let config = &log.config;
    let loop_cpus: BTreeSet<usize> = [config.rt.plant.cpu, config.rt.controller.cpu]
        .into_iter()
        .flatten()
        .collect();
    let live: Vec<&ThreadInfo> = logger_threads
        .iter()
        .filter(|thread| thread.name.starts_with("anpid-live"))
        .collect();
    let names: BTreeSet<&str> = live.iter().map(|thread| thread.name.as_str()).collect();
    assert_eq!(
        names,
        BTreeSet::from(["anpid-live", "anpid-live-io"]),
        "{logger_threads:?}"
    );
    let every_cpu = (0..std::thread::available_parallelism().unwrap().get()).collect();
    let spare: BTreeSet<usize> = loop_cpus.iter().copied().collect();
    let spare: BTreeSet<usize> = BTreeSet::difference(&every_cpu, &spare).copied().collect();
    for thread in &live {
        assert_eq!(thread.policy, 0, "{thread:?} is not SCHED_OTHER");
        if !spare.is_empty() {
            assert!(thread.cpus.is_disjoint(&loop_cpus), "{thread:?}");
        }
    }
    let record = log.summary().expect("the summary record");
    assert_eq!(record["live_sched"], "SCHED_OTHER");
    assert_eq!(record["live_address"], format!("127.0.0.1:{port}"));
    assert!(record["live_max_clients"].parse::<u64>().unwrap() >= 1);
    let count = |key: &str| record[key].parse::<u64>().unwrap();
    assert_eq!(
        count("live_offered"),
        count("live_published") + count("live_dropped")
    );
}

#[test]
fn a_client_that_stops_reading_loses_live_samples_not_log_records() {
    let Some(python) = client_python() else {
        return;
    };
    let port = common::free_listen_port();
    let dir = out_dir("stall");
    // Every cycle goes live, so a stalled client falls far behind its socket buffers.
    let run = start_run(
        &dir,
        port,
        &[
            "--rate",
            "1000",
            "--duration",
            "7",
            "--set",
            "log.live_rate_hz=1000",
        ],
    );
    let mut never_reads = start_client(
        &python,
        port,
        &[
            "--mode",
            "never-read",
            "--receive-buffer",
            "4096",
            "--max-seconds",
            "120",
        ],
    );
    let stalls = start_client(
        &python,
        port,
        &[
            "--mode",
            "stall",
            "--stall-seconds",
            "4",
            "--receive-buffer",
            "4096",
            "--max-seconds",
            "120",
        ],
    );
    let report = finished_report(run);
    let summary = client_summary(&stalls.wait_with_output().unwrap());
    // The client that never read was still connected when the run ended: the logger finished
    // without waiting for it.
    let still_connected = never_reads.try_wait().unwrap().is_none();
    let _ = never_reads.kill();
    let _ = never_reads.wait();
    assert!(still_connected, "the never-reading client gave up first");

    let run_dir = run_directory(&dir, &report);
    let log = assert_every_cycle_logged(&report, &run_dir);
    let record = log.summary().expect("the summary record");
    assert!(record["live_max_clients"].parse::<u64>().unwrap() >= 2);

    // The stalled client: samples were dropped while it did not read (a gap in the cycles),
    // and it got fresh ones after it resumed.
    assert_eq!(summary["resumed"], true);
    let cycles = plant_cycles(&summary);
    assert!(cycles.windows(2).all(|pair| pair[0] < pair[1]), "in order");
    let gap = cycles
        .windows(2)
        .map(|pair| pair[1] - pair[0])
        .max()
        .unwrap_or(0);
    assert!(
        gap > 1,
        "no sample was dropped: the server buffered them all"
    );
    let gap_end = cycles
        .windows(2)
        .position(|pair| pair[1] - pair[0] == gap)
        .unwrap()
        + 1;
    assert!(
        cycles.len() >= gap_end + 10,
        "hardly anything received after the gap: {} states, gap ends at {gap_end}",
        cycles.len()
    );
}
