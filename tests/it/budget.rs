//! Timing in the simulation (`anpid sim --latency`) and the latency budget (`anpid budget`):
//! the four guarantees of the latency models, the JSON schema, exit codes for bad input, and
//! results that do not depend on the number of threads.

use std::process::Output;

use serde_json::Value;

use anpid::config::Config;
use anpid::sim::latency_model::{Latency, Trace};
use anpid::sim::{self, CycleRecord, ObserverError, SimEnd, SimulatedTimeline};
use anpid::timing::cycle::{ControllerSide, PlantSide};

use crate::common;

use common::{anpid, out_dir, text};

fn json(output: &Output) -> Value {
    serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "no JSON ({e}):\nstdout: {}\nstderr: {}",
            text(&output.stdout),
            text(&output.stderr)
        )
    })
}

/// `anpid ARGS` is refused as bad input: exit 2, one sentence on stderr naming `needle`,
/// nothing on stdout.
fn assert_bad_input(args: &[&str], needle: &str) {
    let output = anpid(args);
    let stderr = text(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{args:?}: {stderr}");
    assert!(stderr.contains(needle), "{args:?}: {stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{args:?}: {stderr}");
    assert!(
        output.stdout.is_empty(),
        "{args:?}: {}",
        text(&output.stdout)
    );
}

/// A short case: 2 s, metric window 1..2 s.
const SHORT: [&str; 4] = [
    "--set",
    "run.duration_s=2",
    "--set",
    "metrics.window_start_s=1",
];

fn short_config(extra: &[&str]) -> Config {
    let mut overrides: Vec<String> = vec![
        "run.duration_s=2".into(),
        "metrics.window_start_s=1".into(),
        "metrics.window_end_s=2".into(),
    ];
    overrides.extend(extra.iter().map(|s| s.to_string()));
    Config::load(None, &overrides).unwrap()
}

#[test]
fn fixed_zero_latency_is_plain_sim_bit_for_bit() {
    let dir = out_dir("fixed0");
    let plain = dir.join("plain.csv");
    let fixed = dir.join("fixed.csv");
    for (path, latency) in [(&plain, None), (&fixed, Some("fixed:0"))] {
        let mut args = vec!["sim", "--csv", path.to_str().unwrap()];
        args.extend(SHORT);
        if let Some(model) = latency {
            args.extend(["--latency", model]);
        }
        let output = anpid(&args);
        assert!(output.status.success(), "{}", text(&output.stderr));
    }
    let (a, b) = (
        std::fs::read(&plain).unwrap(),
        std::fs::read(&fixed).unwrap(),
    );
    assert!(a.len() > 1000);
    assert!(a == b, "the CSV of every cycle differs");
}

#[test]
fn apply_with_m_samples_of_delay_is_command_k_over_sample_k_plus_m() {
    let ts_us = 1000.0;
    for m in [1u64, 3] {
        let config = short_config(&["loop.late=apply", "loop.max_consecutive_misses=0"]);
        let mut timeline = SimulatedTimeline::new(Latency::fixed_us(m as f64 * ts_us));
        let outcome = sim::run_on(&config, &mut timeline, &mut sim::no_observer).unwrap();
        assert_eq!(outcome.end, SimEnd::Completed);
        assert_eq!(outcome.timing.deadline_misses, config.cycles());

        // The reference: the command of sample k acts over the whole of sample k + M (zero
        // before the first one arrives).
        let mut plant = PlantSide::new(&config).unwrap();
        let mut controller = ControllerSide::new(&config);
        let mut window = sim::tracking_window(&config);
        let mut queue = std::collections::VecDeque::new();
        for _ in 0..config.cycles() {
            let sample = plant.sample();
            let output = controller.step(&sample);
            window.record(sample.cycle, output.e.into());
            queue.push_back(<[f64; 2]>::from(output.tau));
            let tau = if queue.len() > m as usize {
                queue.pop_front().unwrap()
            } else {
                [0.0; 2]
            };
            plant.actuate_whole(tau).unwrap();
        }
        assert_eq!(outcome.final_state, *plant.state(), "M = {m}");
        assert_eq!(outcome.tracking, window.result(), "M = {m}");
    }
    // And through the command line: the same final state as printed by the library run.
    let output = anpid(&[
        "sim",
        "--set",
        "run.duration_s=2",
        "--set",
        "metrics.window_start_s=1",
        "--set",
        "loop.late=apply",
        "--set",
        "loop.max_consecutive_misses=0",
        "--latency",
        "fixed:2000",
        "--json",
    ]);
    assert!(output.status.success(), "{}", text(&output.stderr));
    let report = json(&output);
    assert_eq!(report["deadline_misses"], 2001);
    assert_eq!(report["late_applied"], 1999);
}

#[test]
fn a_fixed_latency_beyond_the_deadline_with_discard_misses_every_cycle_until_the_streak() {
    for (streak, expected) in [(None, 50u64), (Some("7"), 7)] {
        let mut args = vec!["sim", "--latency", "fixed:600", "--json"];
        let set;
        if let Some(n) = streak {
            set = format!("loop.max_consecutive_misses={n}");
            args.extend(["--set", set.as_str()]);
        }
        let output = anpid(&args);
        assert_eq!(output.status.code(), Some(1), "{}", text(&output.stderr));
        assert!(text(&output.stderr).contains("controller was lost"));
        let report = json(&output);
        assert_eq!(report["samples"], expected);
        assert_eq!(report["deadline_misses"], expected);
        assert_eq!(report["late_discarded"], expected);
        assert_eq!(report["end"], "controller_lost");
        assert_eq!(report["lost_at_cycle"], expected - 1);
    }
}

/// Every verdict and the final state of the sim driven by the trace of a real run.
fn sim_verdicts(
    config: &Config,
    trace: Trace,
) -> (
    Vec<(u64, &'static str)>,
    Result<sim::SimOutcome, sim::SimError>,
) {
    let mut verdicts = Vec::new();
    let mut observer = |record: &CycleRecord<'_>| -> Result<(), ObserverError> {
        verdicts.push((record.verdict.cycle, record.verdict.verdict.name()));
        Ok(())
    };
    let mut timeline = SimulatedTimeline::new(Latency::trace(std::sync::Arc::new(trace), 1.0));
    let outcome = sim::run_on(config, &mut timeline, &mut observer);
    (verdicts, outcome)
}

#[test]
fn the_trace_of_an_at_arrival_ipc_run_reproduces_its_verdicts_and_final_state() {
    let (report, dir) = common::observed("an IPC run's trace", |_| {
        let (_, report, dir) = common::run(
            "budget-trace",
            &[
                "--rate",
                "1000",
                "--duration",
                "1.5",
                "--set",
                "loop.deadline_fraction=0.03",
                "--set",
                "loop.max_consecutive_misses=0",
                "--set",
                "metrics.window_start_s=0.5",
                "--set",
                "metrics.window_end_s=1.5",
            ],
        );
        match report["lost_records"].as_u64() {
            Some(0) => Ok((report, dir)),
            lost => Err(format!(
                "the run lost {lost:?} log records: its trace is incomplete"
            )),
        }
    });
    let log_path = dir.join("run.mcap");
    let log = anpid::log::read_log(&log_path).unwrap();
    assert_eq!(
        log.config.loop_.actuation,
        Some(anpid::config::ActuationMode::AtArrival)
    );
    // Under a loaded host an arm held on stale torques for many cycles may diverge, a legitimate
    // end of the run. The sample that diverged (cycle N) left no record, so the trace has no
    // arrival for it: the re-run covers the N logged cycles, and ends in the state the plant
    // reported, the one before the diverging sample.
    let diverged = report["status"] == "diverged";
    let mut overrides = Vec::new();
    if diverged {
        let completed = report["cycles_completed"].as_u64().unwrap();
        assert_eq!(log.timing.len() as u64, completed, "{report:#}");
        let ts = log.config.run.ts_s;
        overrides.push(format!("run.duration_s={}", (completed - 1) as f64 * ts));
    }
    let config = Config::load(Some(&dir.join("config.toml")), &overrides).unwrap();
    let (verdicts, outcome) = sim_verdicts(&config, Trace::from_log(&log).unwrap());
    let logged: Vec<(u64, &'static str)> = log
        .timing
        .iter()
        .map(|t| (t.cycle, t.verdict.verdict.name()))
        .collect();
    assert_eq!(verdicts.len(), logged.len());
    // Every miss at the same cycle. Whether a torque after its deadline was taken in its own
    // wait (`missed_late`: the plant's wait overshot) or in a later one (`missed`) depends on
    // when the plant's wait ended, which a trace of arrival offsets does not carry; both are
    // the same miss, with the same fallback from the deadline on.
    for (sim, ipc) in verdicts.iter().zip(&logged) {
        assert_eq!(sim.0, ipc.0);
        assert_eq!(
            sim.1 == "on_time",
            ipc.1 == "on_time",
            "the verdict of cycle {}: sim {}, IPC {}",
            ipc.0,
            sim.1,
            ipc.1
        );
    }
    let outcome = outcome.expect("the re-run of the logged cycles");
    let misses = logged.iter().filter(|(_, v)| *v != "on_time").count() as u64;
    assert_eq!(outcome.timing.deadline_misses, misses);
    let final_state: anpid::analysis::run_report::FinalState =
        serde_json::from_value(report["final"].clone()).unwrap();
    assert_eq!(<[f64; 2]>::from(outcome.final_state.q), final_state.q);
    assert_eq!(<[f64; 2]>::from(outcome.final_state.dq), final_state.dq);

    // The same through `anpid sim --latency trace:` with the run's config.toml.
    let latency = format!("trace:{}", log_path.display());
    let run_config = dir.join("config.toml");
    let mut args = vec![
        "sim",
        "--config",
        run_config.to_str().unwrap(),
        "--latency",
        &latency,
        "--json",
    ];
    for set in &overrides {
        args.extend(["--set", set.as_str()]);
    }
    let cli = anpid(&args);
    assert!(cli.status.success(), "{}", text(&cli.stderr));
    assert_eq!(json(&cli)["deadline_misses"], misses);
    assert_eq!(json(&cli)["trace_notes"], serde_json::json!([]));

    // At another rate, and longer than the trace: both said.
    let other = anpid(&[
        "sim",
        "--config",
        run_config.to_str().unwrap(),
        "--latency",
        &latency,
        "--set",
        "run.ts_s=0.0005",
        "--set",
        "run.duration_s=1",
    ]);
    assert!(other.status.success(), "{}", text(&other.stderr));
    let other = text(&other.stdout);
    assert!(
        other.contains(
            "note: the trace was recorded at 1000 Hz and this run is at 2000 Hz: its offsets \
             keep their size in µs"
        ),
        "{other}"
    );
    let trace_cycles = log.timing.len();
    assert!(
        other.contains(&format!(
            "note: the trace holds {trace_cycles} cycles and this run 2001: cycle k takes the \
             trace's cycle k mod {trace_cycles}"
        )),
        "{other}"
    );

    // And the budget on that trace.
    let budget = anpid(&[
        "budget",
        "--trace",
        log_path.to_str().unwrap(),
        "--scale",
        "0,1,8",
        "--controller",
        "apid",
        "--set",
        "run.duration_s=1",
        "--set",
        "metrics.window_start_s=0.5",
        "--set",
        "metrics.window_end_s=1",
        "--json",
    ]);
    assert!(budget.status.success(), "{}", text(&budget.stderr));
    let answer = json(&budget);
    assert!(answer["trace"]["p999_us"].as_f64().unwrap() > 0.0);
    // The budget runs 1001 cycles: a diverged run's shorter trace wraps, and says so.
    let expected_notes = if trace_cycles >= 1001 {
        serde_json::json!([])
    } else {
        serde_json::json!([{
            "note": "wraps",
            "trace_cycles": trace_cycles,
            "run_cycles": 1001,
            "text": format!(
                "the trace holds {trace_cycles} cycles and this run 1001: cycle k takes the \
                 trace's cycle k mod {trace_cycles}"
            ),
        }])
    };
    assert_eq!(answer["trace_notes"], expected_notes);
    let apid = &answer["controllers"]["apid"];
    assert!(apid["budget_scale"].is_f64(), "{apid:#}");
    assert!(apid["budget_us"].is_null());
    assert!(apid["points"][0]["latency_us"].is_null());
    assert_eq!(apid["points"][0]["scale"], 0.0);
}

const BUDGET_SHORT: [&str; 8] = [
    "--set",
    "run.duration_s=2",
    "--set",
    "metrics.window_start_s=1",
    "--set",
    "metrics.window_end_s=2",
    "--fixed",
    "0,4000,16000,32000",
];

#[test]
fn budget_json_has_the_schema_of_the_issue() {
    let mut args = vec!["budget", "--json", "--controller", "apid,anpid"];
    args.extend(BUDGET_SHORT);
    let output = anpid(&args);
    assert!(output.status.success(), "{}", text(&output.stderr));
    let answer = json(&output);
    assert_eq!(answer["late"], "apply");
    assert_eq!(answer["tolerance"], 0.1);
    let controllers = answer["controllers"].as_object().unwrap();
    assert_eq!(controllers.len(), 2);
    for (name, c) in controllers {
        let points = c["points"].as_array().unwrap();
        assert!(points.len() >= 4, "{name}");
        for p in points {
            assert!(p["latency_us"].is_f64());
            assert!(p["scale"].is_null());
            assert!(p["misses"].is_u64());
            let diverged = p["diverged"].as_bool().unwrap();
            for axis in ["x", "y"] {
                if diverged {
                    assert!(p[axis].is_null());
                } else {
                    assert!(p[axis]["ma"].is_f64() && p[axis]["rms"].is_f64(), "{p}");
                }
            }
        }
        assert!(c["budget_us"].is_f64() || c["budget_us"].is_null());
        assert!(c["cliff_us"].is_f64() || c["cliff_us"].is_null());
        assert!(c["budget_scale"].is_null());
        // Zero latency is within any tolerance of itself.
        assert!(c["budget_us"].as_f64().unwrap() >= 0.0);
    }
    // The text output announces the late policy.
    let mut args = vec!["budget", "--controller", "cpid"];
    args.extend(BUDGET_SHORT);
    let output = anpid(&args);
    assert!(output.status.success());
    let shown = text(&output.stdout);
    assert!(
        shown.contains("late torques: apply (transport delay"),
        "{shown}"
    );
    assert!(shown.contains("cPID: within 10 %"), "{shown}");
}

#[test]
fn budget_results_do_not_depend_on_the_thread_count() {
    let run = |threads: &str| {
        let mut args = vec!["budget", "--json", "--threads", threads];
        args.extend(BUDGET_SHORT);
        let output = anpid(&args);
        assert!(output.status.success(), "{}", text(&output.stderr));
        json(&output)
    };
    let one = run("1");
    assert_eq!(one, run("2"));
    assert_eq!(one, run("5"));
}

#[test]
fn bad_latency_and_budget_input_exits_2_with_one_sentence() {
    let dir = out_dir("bad");
    let not_a_log = dir.join("notes.txt");
    std::fs::write(&not_a_log, "hello").unwrap();
    let missing = dir.join("missing.mcap");
    let not_a_log_model = format!("trace:{}", not_a_log.display());
    let missing_model = format!("trace:{}", missing.display());
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["sim", "--latency", "fixed:-5"], "fixed:-5"),
        (vec!["sim", "--latency", "fixed:NaN"], "not finite"),
        (
            vec!["sim", "--latency", "normal:100"],
            "normal:MEAN_US,SD_US",
        ),
        (vec!["sim", "--latency", "fixed:10,drop=1.5"], "drop"),
        (vec!["sim", "--latency", "uniform:3"], "not one of"),
        (vec!["sim", "--latency", &missing_model], "does not exist"),
        (vec!["sim", "--latency", &not_a_log_model], "not an MCAP"),
        (vec!["budget", "--fixed", "0,-1"], "--fixed"),
        (vec!["budget", "--fixed", "0,abc"], "not a number"),
        (vec!["budget", "--tolerance", "nan"], "--tolerance"),
        (vec!["budget", "--resolution", "0"], "--resolution"),
        (vec!["budget", "--controller", "pid"], "unknown controller"),
        (
            vec!["budget", "--controller", "all,cpid"],
            "`all` stands alone",
        ),
        (
            vec!["budget", "--trace", missing.to_str().unwrap()],
            "does not exist",
        ),
        (
            vec!["budget", "--trace", not_a_log.to_str().unwrap()],
            "not an MCAP",
        ),
        (
            vec!["budget", "--trace", "Cargo.toml", "--scale", "2"],
            "not an MCAP",
        ),
        // A list item is refused as clap parses it, before any file is read.
        (
            vec!["budget", "--trace", "Cargo.toml", "--scale", "-2"],
            "--scale: -2 is outside [0, 1000000]",
        ),
        (
            vec!["budget", "--scale", "abc"],
            "--scale: `abc` is not a number",
        ),
        (
            vec!["budget", "--fixed", "-1,abc"],
            "--fixed: -1 is outside",
        ),
        (vec!["budget", "--threads", "0"], "--threads"),
    ];
    for (args, needle) in cases {
        assert_bad_input(&args, needle);
    }
}

#[test]
fn setups_budget_cannot_answer_exit_2_before_running() {
    let dir = out_dir("budget-setups");
    let a_file = dir.join("a-file");
    std::fs::write(&a_file, "not a directory").unwrap();
    // A plain sim log: its torques all arrive at their ticks.
    let plain = dir.join("plain.mcap");
    let output = anpid(&[
        "sim",
        "--set",
        "run.duration_s=0.2",
        "--mcap",
        plain.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", text(&output.stderr));
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["budget", "--set", "run.duration_s=1"],
            "holds no sample of the 1 s run",
        ),
        (
            vec!["budget", "--plot", a_file.to_str().unwrap()],
            "not a directory",
        ),
        (
            vec!["budget", "--set", "loop.late=discard"],
            "takes the late-torque rule from --late",
        ),
        (
            vec!["budget", "--set", "loop.mode=lockstep"],
            "budget runs deadline mode",
        ),
        (
            vec!["budget", "--trace", plain.to_str().unwrap()],
            "did so at its tick",
        ),
    ];
    for (args, needle) in cases {
        assert_bad_input(&args, needle);
    }
    assert_eq!(std::fs::read_to_string(&a_file).unwrap(), "not a directory");
}

#[test]
fn minus_zero_is_the_zero_point_and_a_diverged_point_counts_the_cycles_it_ran() {
    let run = |fixed: &str| {
        let mut args = vec!["budget", "--json", "--controller", "anpid"];
        args.extend(&BUDGET_SHORT[..6]);
        args.extend(["--fixed", fixed]);
        let output = anpid(&args);
        assert!(output.status.success(), "{fixed}: {}", text(&output.stderr));
        json(&output)
    };
    let answer = run("-0,32000");
    assert_eq!(answer, run("0,32000"));
    // At 32 ms every torque is late: a point that diverged missed every cycle it ran.
    let points = answer["controllers"]["anpid"]["points"].as_array().unwrap();
    let diverged: Vec<&Value> = points.iter().filter(|p| p["diverged"] == true).collect();
    assert!(!diverged.is_empty(), "{answer:#}");
    for point in diverged {
        if point["latency_us"].as_f64().unwrap() >= 1000.0 {
            assert_eq!(point["cycles"], point["misses"], "{point}");
        }
    }
}

/// A 50 ms transport delay, applied, with no stop: the arm diverges within the first second.
const DIVERGING: [&str; 6] = [
    "--latency",
    "fixed:50000",
    "--set",
    "loop.late=apply",
    "--set",
    "loop.max_consecutive_misses=0",
];

#[test]
fn a_diverged_sim_prints_its_json_exits_1_and_finishes_its_log() {
    let dir = out_dir("sim-diverged");
    let log_path = dir.join("diverged.mcap");
    let mut args = vec![
        "sim",
        "--json",
        "--mcap",
        log_path.to_str().unwrap(),
        "--set",
        "run.duration_s=1",
    ];
    args.extend(DIVERGING);
    let output = anpid(&args);
    assert_eq!(output.status.code(), Some(1), "{}", text(&output.stderr));
    let report = json(&output);
    assert_eq!(report["end"], "diverged", "{report:#}");
    let cycle = report["diverged_at_cycle"].as_u64().unwrap();
    assert!(cycle > 0 && cycle < 1000, "{report:#}");
    assert!(
        text(&output.stderr).contains(&format!("cycle {cycle}")),
        "{}",
        text(&output.stderr)
    );
    // The log holds every cycle before the diverging one and says how the run ended.
    let report = anpid(&["report", log_path.to_str().unwrap(), "--json"]);
    assert_eq!(report.status.code(), Some(1), "{}", text(&report.stderr));
    let analysis = json(&report);
    assert_eq!(analysis["plant_end"], "diverged", "{analysis:#}");
    assert_eq!(analysis["lost_records"], 0, "{analysis:#}");
    assert_eq!(analysis["channels"][2]["present"], cycle, "{analysis:#}");
    assert_eq!(analysis["counters"]["agree"], true, "{analysis:#}");
    let resim = anpid(&["replay", log_path.to_str().unwrap(), "--resim"]);
    assert!(resim.status.success(), "{}", text(&resim.stdout));
    // Its final state is the one before the diverging sample: that of the same run cut to the
    // cycles it completed.
    let summary = &anpid::log::read_log(&log_path).unwrap().metadata["summary"];
    let duration = format!("run.duration_s={}", (cycle - 1) as f64 * 0.001);
    let mut args = vec!["sim", "--json", "--set", &duration];
    args.extend(DIVERGING);
    let cut = json(&anpid(&args));
    assert_eq!(cut["samples"], cycle);
    let shown = |values: &Value| {
        let values: Vec<f64> = serde_json::from_value(values.clone()).unwrap();
        format!("{values:?}")
    };
    assert_eq!(summary["final_q"], shown(&cut["final"]["q"]));
    assert_eq!(summary["final_dq"], shown(&cut["final"]["dq"]));
}

#[test]
fn sim_outputs_that_cannot_be_created_exit_2() {
    let dir = out_dir("sim-outputs");
    let a_file = dir.join("a-file");
    std::fs::write(&a_file, "").unwrap();
    for (flag, path) in [
        ("--csv", dir.join("missing-dir").join("x.csv")),
        ("--mcap", a_file.join("x.mcap")),
    ] {
        assert_bad_input(
            &[
                "sim",
                "--set",
                "run.duration_s=0.1",
                flag,
                path.to_str().unwrap(),
            ],
            flag,
        );
    }
    // Every output is checked before any is created: a bad --mcap leaves an existing CSV whole.
    let kept = dir.join("kept.csv");
    std::fs::write(&kept, "earlier results\n").unwrap();
    let bad_log = a_file.join("x.mcap");
    assert_bad_input(
        &[
            "sim",
            "--set",
            "run.duration_s=0.1",
            "--csv",
            kept.to_str().unwrap(),
            "--mcap",
            bad_log.to_str().unwrap(),
        ],
        "is not a directory",
    );
    assert_eq!(std::fs::read_to_string(&kept).unwrap(), "earlier results\n");
}

#[test]
fn a_trace_with_lost_records_is_refused_rather_than_replayed_as_torques_that_never_came() {
    let dir = out_dir("trace-gaps");
    let log_path = dir.join("late.mcap");
    let output = anpid(&[
        "sim",
        "--controller",
        "cpid",
        "--set",
        "run.duration_s=0.2",
        "--set",
        "loop.late=apply",
        "--set",
        "loop.max_consecutive_misses=0",
        "--latency",
        "fixed:1500",
        "--mcap",
        log_path.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "{}", text(&output.stderr));
    let log = anpid::log::read_log(&log_path).unwrap();
    assert!(log.late_torques.len() > 10, "{}", log.late_torques.len());
    // Complete, it is a trace: the last torque, due after the run's end, never arrived.
    let whole = Trace::from_log(&log).unwrap();
    assert_eq!(whole.len(), 201);
    assert_eq!(whole.percentiles().never_arrived, 1);

    let mut gap = log.clone();
    gap.timing.retain(|t| !(50..60).contains(&t.cycle));
    let error = Trace::from_log(&gap).unwrap_err().to_string();
    assert!(
        error.contains("lacks the timing records of 10 cycles (the first: cycle 50)"),
        "{error}"
    );

    let mut lost_late = log.clone();
    lost_late.late_torques.remove(5);
    let error = Trace::from_log(&lost_late).unwrap_err().to_string();
    assert!(
        error.contains("lacks 1 of its late-torque records"),
        "{error}"
    );
}

#[test]
fn a_first_swept_point_that_already_fails_is_bracketed_from_the_reference() {
    // cPID diverges at 50 ms: the budget and the cliff lie between 0 and it, not "within up to
    // 50 ms, does not diverge".
    let args = [
        "budget",
        "--controller",
        "cpid",
        "--fixed",
        "50000",
        "--set",
        "run.duration_s=2",
        "--set",
        "metrics.window_start_s=1",
        "--set",
        "metrics.window_end_s=2",
    ];
    let output = anpid(&[&args[..], &["--json"]].concat());
    assert!(output.status.success(), "{}", text(&output.stderr));
    let cpid = &json(&output)["controllers"]["cpid"];
    let points = cpid["points"].as_array().unwrap();
    let last = points.last().unwrap();
    assert_eq!(last["latency_us"], 50000.0);
    assert_eq!(last["diverged"], true, "{cpid:#}");
    let budget = cpid["budget_us"].as_f64().unwrap();
    let cliff = cpid["cliff_us"].as_f64().expect("a cliff below 50 ms");
    assert!(
        0.0 < budget && budget < cliff && cliff < 50000.0,
        "{cpid:#}"
    );
    // Bisected to the default 100 µs.
    let diverged_at = |value: f64| {
        points
            .iter()
            .find(|p| p["latency_us"] == value)
            .map(|p| p["diverged"] == true)
    };
    assert_eq!(diverged_at(cliff), Some(true));
    assert!(
        points
            .iter()
            .any(|p| p["diverged"] == false && p["latency_us"].as_f64().unwrap() >= cliff - 100.0),
        "{cpid:#}"
    );
    let text_output = anpid(&args);
    let printed = text(&text_output.stdout);
    assert!(printed.contains("(reference)"), "{printed}");
    assert!(!printed.contains("does not diverge"), "{printed}");
}

/// `budget --frontier` reads its numbers off `table1` and `budget`: each equals what those
/// commands print on their own, bit for bit, and its counts against the paper are recounted
/// here from Table 1's cells.
#[test]
fn the_frontier_equals_table1_and_budget_run_separately_bit_for_bit() {
    const CONTROLLERS: &str = "cpid,anpid,anpid_plus";
    let run = |args: &[&str]| {
        let output = anpid(args);
        assert!(
            output.status.success(),
            "{args:?}: {}",
            text(&output.stderr)
        );
        json(&output)
    };
    let window = &BUDGET_SHORT[..6];
    let plot_dir = out_dir("frontier-plot");
    let plot_arg = plot_dir.to_str().unwrap();
    let mut args = vec![
        "budget",
        "--frontier",
        "--json",
        "--controller",
        CONTROLLERS,
    ];
    args.extend(BUDGET_SHORT);
    args.extend(["--plot", plot_arg]);
    let frontier = run(&args);
    let png = std::fs::read(plot_dir.join("frontier.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"), "frontier.png is no PNG");
    let mut args = vec!["table1", "--json", "--controllers", CONTROLLERS];
    args.extend(window);
    let table1 = run(&args);
    let scenarios = anpid::config::TABLE1_SCENARIOS;
    assert_eq!(frontier["scenarios"], serde_json::json!(scenarios));
    assert_eq!(frontier["late"], "apply");
    for scenario in scenarios {
        let file = format!("{}/config/{scenario}.toml", env!("CARGO_MANIFEST_DIR"));
        let mut args = vec![
            "budget",
            "--json",
            "--config",
            &file,
            "--controller",
            CONTROLLERS,
        ];
        args.extend(BUDGET_SHORT);
        let budget = run(&args);
        for name in CONTROLLERS.split(',') {
            let on_frontier = &frontier["controllers"][name]["scenarios"][scenario];
            for key in ["budget_us", "cliff_us", "budget_open"] {
                assert_eq!(
                    on_frontier[key], budget["controllers"][name][key],
                    "{name} on {scenario}: {key}"
                );
            }
            for axis in ["x", "y"] {
                assert_eq!(
                    on_frontier[axis], table1["cases"][scenario][name][axis],
                    "{name} on {scenario}: {axis}"
                );
            }
        }
    }
    for name in CONTROLLERS.split(',') {
        let (mut below, mut worst) = (0, 0.0f64);
        for scenario in scenarios {
            let paper = anpid::analysis::table1::paper_value(
                scenario,
                anpid::model::control::ControllerKind::Anpid,
            )
            .unwrap();
            let cell = &table1["cases"][scenario][name];
            let ours = [("x", "ma"), ("x", "rms"), ("y", "ma"), ("y", "rms")]
                .map(|(axis, metric)| cell[axis][metric].as_f64().unwrap());
            for (ours, paper) in ours.into_iter().zip(paper) {
                below += usize::from(ours < paper);
                worst = worst.max(ours / paper);
            }
        }
        let row = &frontier["controllers"][name];
        assert_eq!(row["cells"], 16, "{name}");
        assert_eq!(row["cells_below_paper"], below, "{name}");
        assert_eq!(row["worst_ratio_to_paper"].as_f64(), Some(worst), "{name}");
    }
    // The text is one table: a header and a row per controller.
    let mut args = vec!["budget", "--frontier", "--controller", CONTROLLERS];
    args.extend(BUDGET_SHORT);
    let output = anpid(&args);
    assert!(output.status.success(), "{}", text(&output.stderr));
    let shown = text(&output.stdout);
    assert_eq!(shown.lines().count(), 2 + 3, "{shown}");
    assert!(
        shown.lines().nth(2).unwrap().starts_with("cPID "),
        "{shown}"
    );
}

#[test]
fn a_frontier_with_a_scenario_file_or_a_bad_plot_directory_is_refused() {
    let file = format!("{}/config/case1_multistep.toml", env!("CARGO_MANIFEST_DIR"));
    let output = anpid(&["budget", "--frontier", "--config", &file]);
    assert_eq!(output.status.code(), Some(2), "{}", text(&output.stderr));
    let dir = out_dir("frontier-plot-file");
    std::fs::create_dir_all(&dir).unwrap();
    let not_a_dir = dir.join("file");
    std::fs::write(&not_a_dir, "x").unwrap();
    let mut args = vec![
        "budget",
        "--frontier",
        "--plot",
        not_a_dir.to_str().unwrap(),
    ];
    args.extend(BUDGET_SHORT);
    assert_bad_input(&args, "not a directory");
    let mut args = vec!["budget", "--frontier", "--set", "loop.late=discard"];
    args.extend(BUDGET_SHORT);
    assert_bad_input(&args, "--late");
    let mut args = vec!["budget", "--frontier", "--set", "arm.m2=-1"];
    args.extend(BUDGET_SHORT);
    assert_bad_input(&args, "arm.m2");
}
