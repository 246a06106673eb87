//! External controllers (`anpid run --controller-cmd`) with everything else a run offers:
//! `--gate`/`--junit`, `--baseline` and the live view (watched by the real WebSocket client of
//! tests/live_view.rs), in lockstep and deadline mode; the Rust example
//! (`examples/custom_controller`) as the command itself; and `replay --resim --controller-cmd`,
//! the closed loop re-simulated with the external process in it, bit for bit. (The load,
//! `--stress`, is in tests/stress.rs with the other loaded tests.)
//!
//! Real processes throughout. The interpreter is `$ANPID_PYTHON` (`.ci/run` makes a venv with
//! python/requirements.txt and tests/python/requirements.txt), else `python3`; without its
//! packages, or without the built example, the tests fail under CI (`CI` set) and are skipped,
//! loudly, elsewhere. They assert counts, exit codes and equality, never latency.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

use serde_json::Value;

use crate::jacobian_transpose_pid;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The tests with `--baseline` run alone: the floor measurement runs at the plant's FIFO
/// priority on its CPU and could starve another test's SCHED_OTHER controller past its
/// watchdog. The others share the machine.
static FLOOR: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn alone() -> std::sync::RwLockWriteGuard<'static, ()> {
    FLOOR
        .write()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn shared() -> std::sync::RwLockReadGuard<'static, ()> {
    FLOOR
        .read()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}
const ANPID: &str = env!("CARGO_BIN_EXE_anpid");
const LIVE_CLIENT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/live_client.py");

fn out_dir(test: &str) -> PathBuf {
    common::out_dir(test)
}

fn anpid(args: &[&str]) -> Output {
    Command::new(ANPID)
        .args(args)
        .current_dir(ROOT)
        .stdin(Stdio::null())
        .output()
        .expect("anpid starts")
}

fn json(output: &Output) -> Value {
    serde_json::from_slice(&output.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}):\n{}", common::output_text(output)))
}

fn spawn_run(out: &Path, extra: &[&str]) -> Child {
    Command::new(ANPID)
        .args(["run", "--json", "--out", out.to_str().unwrap()])
        .args(extra)
        .current_dir(ROOT)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("anpid starts")
}

/// The one run directory under `out`.
fn run_dir(out: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path())
        .filter(|path| path.is_dir())
        .collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    dirs[0].clone()
}

fn start_live_client(python: &str, port: u16) -> Child {
    Command::new(python)
        .arg(LIVE_CLIENT)
        .args(["--port", &port.to_string(), "--mode", "watch"])
        .args(["--max-seconds", "90", "--connect-seconds", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python starts")
}

/// What the live client received: at least a few states, in order, each equal bit for bit to
/// the logged state of its cycle.
fn assert_live_matches_log(client: Child, log: &anpid::log::LogContents) {
    let output = client.wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "live client: {}",
        common::output_text(&output)
    );
    let summary = json(&output);
    assert_eq!(summary["server_name"], "anpid");
    assert_eq!(summary["bad_frames"], 0);
    assert_eq!(summary["closed_by_server"], true, "the run's end closes it");
    let states = summary["plant_state"].as_array().unwrap();
    assert!(states.len() >= 5, "{} live states", states.len());
    let cycles: Vec<u64> = states
        .iter()
        .map(|s| s["cycle"].as_u64().unwrap())
        .collect();
    assert!(cycles.windows(2).all(|w| w[0] < w[1]), "{cycles:?}");
    for (state, &cycle) in states.iter().zip(&cycles) {
        let logged = &log.states[cycle as usize].sample;
        assert_eq!(logged.cycle, cycle);
        assert_eq!(state["t_bits"].as_u64().unwrap(), logged.t.to_bits());
        for joint in 0..2 {
            assert_eq!(
                state["q_bits"][joint].as_u64().unwrap(),
                logged.q[joint].to_bits()
            );
            assert_eq!(
                state["dq_bits"][joint].as_u64().unwrap(),
                logged.dq[joint].to_bits()
            );
        }
    }
    // Every live command is of a cycle the controller answered.
    assert_eq!(
        summary["messages"]["/controller/command"],
        summary["messages"]["/plant/state"]
    );
}

/// The `<property name=... value=...>` pairs and the failed testcases of a JUnit file.
fn junit(path: &Path) -> (Vec<(String, String)>, Vec<String>) {
    use quick_xml::events::Event;
    let xml = std::fs::read_to_string(path).expect("the JUnit file exists");
    let mut reader = quick_xml::Reader::from_str(&xml);
    let attribute = |element: &quick_xml::events::BytesStart, name: &str| {
        element
            .try_get_attribute(name)
            .expect("attributes parse")
            .map(|a| {
                a.normalized_value(quick_xml::XmlVersion::Implicit1_0)
                    .expect("attribute text")
                    .into_owned()
            })
    };
    let (mut properties, mut failed, mut case) = (Vec::new(), Vec::new(), None);
    loop {
        match reader.read_event().expect("well-formed XML") {
            Event::Start(element) | Event::Empty(element) => match element.name().as_ref() {
                "property" => properties.push((
                    attribute(&element, "name").unwrap(),
                    attribute(&element, "value").unwrap(),
                )),
                "testcase" => case = attribute(&element, "name"),
                "failure" => failed.push(case.clone().unwrap()),
                _ => {}
            },
            Event::Eof => break,
            _ => {}
        }
    }
    (properties, failed)
}

fn subject_of(properties: &[(String, String)]) -> &str {
    properties
        .iter()
        .find(|(name, _)| name == "subject")
        .map(|(_, value)| value.as_str())
        .expect("a subject property")
}

const FAILING_GATES: &str =
    "status = \"ok\"\nlost_records_max = 0\ncycles_completed_min = 1000000000\n";

/// Lockstep, 1 kHz: the Python controller with a failing gate, the floor and the live view in
/// one run. Exit 3 (the run is sound, a gate failed); the gate table and the JUnit file name
/// the run and its external controller; the live client saw the logged states bit for bit.
#[test]
fn lockstep_external_run_with_gate_baseline_and_live_view() {
    let _machine = alone();
    let Some(python) = common::python_with(
        "iceoryx2, websockets, google.protobuf",
        "-r python/requirements.txt -r tests/python/requirements.txt",
    ) else {
        return;
    };
    let command = common::pd_command(&python);
    let out = out_dir("lockstep-combo");
    let gates = out.join("gates.toml");
    std::fs::write(&gates, FAILING_GATES).unwrap();
    let junit_path = out.join("junit.xml");
    let port = common::free_listen_port();
    let run = spawn_run(
        &out.join("runs"),
        &[
            "--mode",
            "lockstep",
            "--rate",
            "1000",
            "--duration",
            "1",
            "--controller-cmd",
            &command,
            "--baseline",
            "--live",
            &format!("127.0.0.1:{port}"),
            "--gate",
            gates.to_str().unwrap(),
            "--junit",
            junit_path.to_str().unwrap(),
        ],
    );
    let client = start_live_client(&python, port);
    let output = run.wait_with_output().unwrap();
    let report = json(&output);
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(
        output.status.code(),
        Some(3),
        "{}",
        common::output_text(&output)
    );
    assert_eq!(report["exit_code"], 3);
    assert_eq!(report["cycles_completed"], 1001);
    assert_eq!(report["lost_records"], 0);
    assert_eq!(report["latency_us"]["round_trip"]["count"], 1001);
    assert_eq!(report["processes"]["controller"]["sched"], "external");
    assert!(
        report["baseline"]["timer_wake_late_us"]["count"]
            .as_u64()
            .unwrap()
            > 0
    );
    let run_id = report["run_id"].as_str().unwrap();
    let controller = format!("external `{command}`");
    assert_eq!(report["controller"], controller.as_str());
    let dir = run_dir(&out.join("runs"));
    assert!(
        dir.file_name()
            .unwrap()
            .to_string_lossy()
            .ends_with(&format!("-external-{run_id}")),
        "{}",
        dir.display()
    );

    // The gates: status and lost records pass, the cycle count fails.
    let verdicts: Vec<(&str, bool)> = report["gates"]["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["key"].as_str().unwrap(), r["passed"].as_bool().unwrap()))
        .collect();
    assert_eq!(
        verdicts,
        [
            ("status", true),
            ("lost_records_max", true),
            ("cycles_completed_min", false)
        ]
    );
    let subject = format!("run {run_id}: case2_circle with {controller}, lockstep");
    assert_eq!(report["gates"]["subject"], subject.as_str());
    // --json: the table is on stderr, naming what it gated.
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains(&format!("on {subject}: 2 of 3 passed")),
        "{stderr}"
    );
    let (properties, failed) = junit(&junit_path);
    assert_eq!(subject_of(&properties), subject);
    assert_eq!(failed, ["cycles_completed_min"]);

    let log = anpid::log::read_log(&dir.join("run.mcap")).expect("the log reads");
    assert_eq!(log.states.len(), 1001);
    assert_eq!(
        log.config.run.controller_cmd.as_deref(),
        Some(command.as_str())
    );
    assert_live_matches_log(client, &log);
}

/// Deadline, 100 Hz: the floor, a gate on the floor ratio that passes (exit 0) and the live
/// view; then the log gated by `anpid report` with the failing file (exit 3, naming the
/// external controller).
#[test]
fn deadline_external_run_with_passing_floor_gate_and_live_view() {
    let _machine = alone();
    let Some(python) = common::python_with(
        "iceoryx2, websockets, google.protobuf",
        "-r python/requirements.txt -r tests/python/requirements.txt",
    ) else {
        return;
    };
    let command = common::pd_command(&python);
    let out = out_dir("deadline-combo");
    let gates = out.join("gates.toml");
    std::fs::write(
        &gates,
        "status = \"ok\"\ncycles_completed_min = 101\nlost_records_max = 0\n\
         round_trip_vs_floor.p50_max = 1e12\n",
    )
    .unwrap();
    let port = common::free_listen_port();
    let run = spawn_run(
        &out.join("runs"),
        &[
            "--mode",
            "deadline",
            "--rate",
            "100",
            "--duration",
            "1",
            "--controller-cmd",
            &command,
            "--baseline",
            "--live",
            &format!("127.0.0.1:{port}"),
            "--gate",
            gates.to_str().unwrap(),
        ],
    );
    let client = start_live_client(&python, port);
    let output = run.wait_with_output().unwrap();
    let report = json(&output);
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(
        output.status.code(),
        Some(0),
        "{}",
        common::output_text(&output)
    );
    assert_eq!(report["cycles_completed"], 101);
    assert_eq!(report["mode"], "deadline");
    let results = report["gates"]["results"].as_array().unwrap();
    assert_eq!(results.len(), 4);
    assert!(results.iter().all(|r| r["passed"] == true), "{results:?}");
    // The floor ratio was computed: the floor and the run are both in the report.
    assert!(
        results[3]["value"].as_f64().unwrap() > 0.0,
        "{}",
        results[3]
    );
    assert!(
        report["baseline"]["pingpong_round_trip_us"]["count"]
            .as_u64()
            .unwrap()
            > 0
    );
    let subject = format!(
        "run {}: case2_circle with external `{command}`, deadline",
        report["run_id"].as_str().unwrap()
    );
    assert_eq!(report["gates"]["subject"], subject.as_str());

    let dir = run_dir(&out.join("runs"));
    let log_path = dir.join("run.mcap");
    let log = anpid::log::read_log(&log_path).expect("the log reads");
    assert_eq!(log.states.len(), 101);
    assert_live_matches_log(client, &log);

    // The log of that run, gated: the failing file exits 3 and names the external controller.
    let failing = out.join("failing.toml");
    std::fs::write(&failing, FAILING_GATES).unwrap();
    let junit_path = out.join("log.xml");
    let checked = anpid(&[
        "report",
        log_path.to_str().unwrap(),
        "--gate",
        failing.to_str().unwrap(),
        "--junit",
        junit_path.to_str().unwrap(),
    ]);
    assert_eq!(
        checked.status.code(),
        Some(3),
        "{}",
        common::output_text(&checked)
    );
    let subject = format!("logged run: case2_circle with external `{command}`");
    let stdout = String::from_utf8_lossy(&checked.stdout);
    assert!(
        stdout.contains(&format!("on {subject}: 2 of 3 passed")),
        "{stdout}"
    );
    let (properties, failed) = junit(&junit_path);
    assert_eq!(subject_of(&properties), subject);
    assert_eq!(failed, ["cycles_completed_min"]);
}

/// `anpid replay [--resim] LOG --controller-cmd CMD --json`: the comparison.
fn replay(log: &Path, command: &str, extra: &[&str]) -> (Output, Value) {
    let mut args = vec![
        "replay",
        log.to_str().unwrap(),
        "--json",
        "--controller-cmd",
        command,
    ];
    args.extend_from_slice(extra);
    let output = anpid(&args);
    let result = json(&output);
    (output, result)
}

fn assert_exact(output: &Output, result: &Value, compared: u64) {
    assert_eq!(
        output.status.code(),
        Some(0),
        "{}",
        common::output_text(output)
    );
    assert_eq!(result["exact"], true, "{result:#}");
    assert_eq!(result["compared"], compared, "{result:#}");
    assert_eq!(result["stopped_at"], Value::Null, "{result:#}");
}

/// The Rust example as the command of `anpid run --controller-cmd` itself (lockstep): status
/// ok; its log replays and re-simulates through it bit for bit; and the run ends on the very
/// state of the in-process simulation of the same controller through the library.
#[test]
fn the_rust_example_runs_replays_and_resimulates_through_controller_cmd() {
    let _machine = shared();
    let Some(example) = common::example_binary() else {
        return;
    };
    let command = format!("{} serve", example.display());
    let out = out_dir("rust-example");
    let output = anpid(&[
        "run",
        "--json",
        "--out",
        out.to_str().unwrap(),
        "--mode",
        "lockstep",
        "--rate",
        "1000",
        "--duration",
        "1",
        "--controller-cmd",
        &command,
    ]);
    let report = json(&output);
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(
        output.status.code(),
        Some(0),
        "{}",
        common::output_text(&output)
    );
    assert_eq!(report["cycles_completed"], 1001);
    assert_eq!(report["lost_records"], 0);
    assert_eq!(report["controller"], format!("external `{command}`"));
    // The library served it: its own summary reached the launcher (every state processed).
    let controller_log = std::fs::read_to_string(run_dir(&out).join("controller.log")).unwrap();
    assert!(
        controller_log.contains("jt_pid processed 1001 states, 0 skipped"),
        "{controller_log}"
    );
    let log_path = run_dir(&out).join("run.mcap");

    let (replayed, result) = replay(&log_path, &command, &[]);
    assert_exact(&replayed, &result, 1001);
    let (resimulated, result) = replay(&log_path, &command, &["--resim"]);
    assert_exact(&resimulated, &result, 1001);

    // The same controller in-process, through the library: the same final state, bit for bit.
    let log = anpid::log::read_log(&log_path).unwrap();
    let config = log.config.clone();
    let controller = jacobian_transpose_pid::JacobianTransposePid::new(&config);
    let outcome = anpid::sim::run_custom(&config, Box::new(controller)).unwrap();
    assert_eq!(outcome.cycles, 1001);
    let final_q: [f64; 2] = outcome.final_state.q.into();
    let final_dq: [f64; 2] = outcome.final_state.dq.into();
    // serde_json round-trips f64 exactly.
    assert_eq!(report["final"]["q"], serde_json::json!(final_q));
    assert_eq!(report["final"]["dq"], serde_json::json!(final_dq));
    // And every logged torque is the simulation's.
    let mut side = anpid::timing::cycle::ControllerSide::with_controller(
        Box::new(jacobian_transpose_pid::JacobianTransposePid::new(&config)),
        config.reference.clone(),
    );
    for (state, command) in log.states.iter().zip(&log.commands) {
        assert_eq!(state.sample.cycle, command.cycle);
        let tau: [f64; 2] = side.step(&state.sample).tau.into();
        let logged: [f64; 2] = command.output.tau.into();
        assert_eq!(
            tau.map(f64::to_bits),
            logged.map(f64::to_bits),
            "cycle {}",
            command.cycle
        );
    }
}

/// `replay --resim --controller-cmd` with the Python controller: a lockstep and a deadline run
/// re-simulated bit for bit (the deadline one through the logged stamps and fallbacks), a slice,
/// another controller caught at its first torque, and the plain refusal without the command.
#[test]
fn the_python_controller_resimulates_lockstep_and_deadline_runs_bit_for_bit() {
    let _machine = shared();
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let command = common::pd_command(&python);
    // The deadline runs at 100 Hz: a SCHED_OTHER interpreter on a loaded machine may stall for
    // tens of ms, and 64 states behind (the controller's buffer) it would lose states. The third
    // run misses every deadline (10 µs after the wake-up: no round trip is that fast), never
    // stopping for it: the re-simulation re-derives every fallback and every late torque from
    // the logged stamps.
    let every_miss = [
        "--set",
        "loop.deadline_fraction=0.001",
        "--set",
        "loop.max_consecutive_misses=0",
    ];
    for (name, mode, rate, cycles, extra) in [
        ("lockstep", "lockstep", "1000", 1001, &[][..]),
        ("deadline", "deadline", "100", 101, &[][..]),
        ("every-miss", "deadline", "100", 101, &every_miss[..]),
    ] {
        let out = out_dir(&format!("resim-{name}"));
        let mut args = vec![
            "run",
            "--json",
            "--out",
            out.to_str().unwrap(),
            "--mode",
            mode,
            "--rate",
            rate,
            "--duration",
            "1",
            "--controller-cmd",
            &command,
        ];
        args.extend_from_slice(extra);
        let output = anpid(&args);
        let report = json(&output);
        assert_eq!(report["succeeded"], true, "{report:#}");
        assert_eq!(report["cycles_completed"], cycles, "{report:#}");
        assert_eq!(report["lost_records"], 0, "{report:#}");
        let log_path = run_dir(&out).join("run.mcap");
        let (resimulated, result) = replay(&log_path, &command, &["--resim"]);
        assert_exact(&resimulated, &result, cycles);
        if name == "every-miss" {
            assert_eq!(report["deadline_misses"], cycles, "{report:#}");
            assert!(report["late_torques"].as_u64().unwrap() > 0, "{report:#}");
        }
        if mode == "deadline" {
            eprintln!(
                "{name} run: {} misses, {} late torques re-derived",
                report["deadline_misses"], report["late_torques"]
            );
            continue;
        }
        // A slice: from cycle 0 (no snapshot of a foreign controller), its cycles compared.
        let (sliced, result) = replay(
            &log_path,
            &command,
            &["--resim", "--from-cycle", "500", "--to-cycle", "600"],
        );
        assert_exact(&sliced, &result, 101);
        assert_eq!(result["started_at"], 0);
        let (sliced, result) = replay(&log_path, &command, &["--from-cycle", "990"]);
        assert_exact(&sliced, &result, 11);
        // Another controller (other gains): caught at its first differing torque, before the
        // arm's state differs.
        let (other, result) = replay(&log_path, &format!("{command} --kp 3001"), &["--resim"]);
        assert_eq!(
            other.status.code(),
            Some(1),
            "{}",
            common::output_text(&other)
        );
        assert!(
            String::from_utf8_lossy(&other.stderr)
                .contains(&format!("the log's torques came from `{command}`")),
            "{}",
            common::output_text(&other)
        );
        assert_eq!(result["exact"], false);
        assert_eq!(result["first_mismatch"]["field"], "applied_torque[0]");
        // Without the command: refused, naming what to give.
        let refused = anpid(&["replay", log_path.to_str().unwrap(), "--resim"]);
        assert_eq!(
            refused.status.code(),
            Some(2),
            "{}",
            common::output_text(&refused)
        );
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(
            stderr.contains("pd_controller.py") && stderr.contains("--controller-cmd"),
            "{stderr}"
        );
    }
}

/// The measured loop delay reaches a user's controller through the contract: a deadline run
/// of the Python controller with `--predict`, which reads each state's `command_age_ns` and
/// predicts the arm forward by it. Every state after a sample that took a command carries a
/// positive age (a torque acts only after its state went out), the log check recomputes each
/// age, the log replays and re-simulates through the controller bit for bit, and the plain PD
/// on the same states gives other torques: the age is what its torques were made of.
#[test]
fn the_python_controller_reads_the_command_age_and_its_log_replays_bit_for_bit() {
    let _machine = shared();
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let plain = common::pd_command(&python);
    let command = format!("{plain} --predict");
    let out = out_dir("predict");
    let output = anpid(&[
        "run",
        "--json",
        "--out",
        out.to_str().unwrap(),
        "--mode",
        "deadline",
        "--rate",
        "100",
        "--duration",
        "1",
        "--set",
        "loop.late=apply",
        "--controller-cmd",
        &command,
    ]);
    let report = json(&output);
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["cycles_completed"], 101, "{report:#}");
    assert_eq!(report["lost_records"], 0, "{report:#}");
    assert_eq!(
        report["log_check"]["verdict_disagreements"], 0,
        "{report:#}"
    );
    let log_path = run_dir(&out).join("run.mcap");
    let log = anpid::log::read_log(&log_path).unwrap();
    assert_eq!((log.states.len(), log.timing.len()), (101, 101));
    let mut after_a_command = 0;
    for (before, state) in log.timing.iter().zip(&log.states[1..]) {
        let took = before
            .verdict
            .switches
            .as_slice()
            .iter()
            .any(|switch| switch.command_cycle.is_some());
        if took {
            after_a_command += 1;
            assert!(
                state.sample.command_age_ns > 0,
                "cycle {}: a command acted in the sample before, age 0",
                state.sample.cycle
            );
        }
    }
    assert!(
        after_a_command >= 90,
        "only {after_a_command} of 100 samples took a command: the run could not show the age"
    );
    let (replayed, result) = replay(&log_path, &command, &[]);
    assert_exact(&replayed, &result, 101);
    let (resimulated, result) = replay(&log_path, &command, &["--resim"]);
    assert_exact(&resimulated, &result, 101);
    let (other, result) = replay(&log_path, &plain, &[]);
    assert_eq!(
        other.status.code(),
        Some(1),
        "{}",
        common::output_text(&other)
    );
    assert_eq!(result["exact"], false, "{result:#}");
}

/// A command that is not a controller: the re-simulation says why, exit 1, nothing hangs.
#[test]
fn a_resim_through_a_command_that_exits_says_so() {
    let _machine = shared();
    let Some(python) = common::python_with("iceoryx2", "-r python/requirements.txt") else {
        return;
    };
    let out = out_dir("resim-exit");
    let output = anpid(&[
        "run",
        "--json",
        "--out",
        out.to_str().unwrap(),
        "--mode",
        "lockstep",
        "--duration",
        "0.2",
        "--controller-cmd",
        &common::pd_command(&python),
    ]);
    assert_eq!(
        json(&output)["succeeded"],
        true,
        "{}",
        common::output_text(&output)
    );
    let log_path = run_dir(&out).join("run.mcap");
    let failed = anpid(&[
        "replay",
        log_path.to_str().unwrap(),
        "--resim",
        "--controller-cmd",
        "echo not a controller; exit 7",
    ]);
    assert_eq!(
        failed.status.code(),
        Some(1),
        "{}",
        common::output_text(&failed)
    );
    let stderr = String::from_utf8_lossy(&failed.stderr);
    assert!(
        stderr.contains("exited") && stderr.contains("not a controller"),
        "{stderr}"
    );
}
