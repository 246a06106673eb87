//! Layouts that cannot work are refused before anything starts (`anpid run`, the hand-started
//! processes, `anpid baseline`); layouts that hurt are warned about in the report, beside the
//! kernel's RT throttle settings; and `anpid tune` ranks real runs and writes a configuration
//! that `anpid run --config` accepts.

use crate::common;

use std::process::Command;

use common::{anpid, out_dir, sibling, text};

/// A spinning plant on CPU 0 beside the logger, the controller on CPU 1: a layout that works
/// but starves the logger.
const STARVED_LOGGER: &[&str] = &[
    "--set",
    "loop.plant_wait=\"spin\"",
    "--set",
    "rt.controller.cpu=1",
    "--set",
    "rt.logger.cpu=0",
];

fn assert_refused(output: &std::process::Output, wait: &str) {
    let stderr = text(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "one sentence: {stderr}"
    );
    for key in [
        "loop.plant_wait",
        "rt.plant.cpu",
        "rt.controller.cpu",
        "rt.controller.fifo_priority",
    ] {
        assert!(stderr.contains(key), "{key} not named: {stderr}");
    }
    assert!(
        stderr.contains(&format!("loop.plant_wait = \"{wait}\" cannot work")),
        "{stderr}"
    );
}

#[test]
fn run_refuses_a_busy_wait_that_starves_its_peer_before_anything_starts() {
    for wait in ["spin", "yield"] {
        let out = out_dir(&format!("refused-{wait}"));
        let plant = format!("loop.plant_wait=\"{wait}\"");
        let controller = format!("loop.controller_wait=\"{wait}\"");
        let output = anpid(&[
            "run",
            "--rate",
            "10000",
            "--duration",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--set",
            &plant,
            "--set",
            &controller,
        ]);
        assert_refused(&output, wait);
        assert_eq!(
            std::fs::read_dir(&out).unwrap().count(),
            0,
            "no run directory was created"
        );
    }
}

#[test]
fn the_hand_started_processes_and_baseline_refuse_it_too() {
    let spin = [
        "--set",
        "loop.plant_wait=\"spin\"",
        "--set",
        "loop.controller_wait=\"spin\"",
    ];
    for name in ["anpid-plant", "anpid-controller", "anpid-logger"] {
        let output = Command::new(sibling(name))
            .args(["--run-id", "refused-layout"])
            .args(spin)
            .output()
            .unwrap_or_else(|e| panic!("{name} runs: {e}"));
        assert_refused(&output, "spin");
    }
    let mut args = vec!["baseline", "--duration", "0.1"];
    args.extend(spin);
    let output = anpid(&args);
    assert_refused(&output, "spin");
}

#[test]
fn a_starved_logger_is_warned_about_and_the_rt_throttle_is_in_the_report() {
    let (output, report, dir) = common::run(
        "warned-layout",
        &[&["--rate", "1000", "--duration", "0.5"][..], STARVED_LOGGER].concat(),
    );
    let warnings = report["warnings"].as_array().expect("warnings");
    assert_eq!(warnings.len(), 1, "{warnings:?}: {}", text(&output.stderr));
    let warning = warnings[0].as_str().unwrap();
    assert!(
        warning.starts_with("the logger shares CPU 0 with the plant"),
        "{warning}"
    );
    // What the kernel said, recorded as read.
    let read =
        |path: &str| -> Option<i64> { std::fs::read_to_string(path).ok()?.trim().parse().ok() };
    let rt = &report["rt"];
    match (
        read("/proc/sys/kernel/sched_rt_runtime_us"),
        read("/proc/sys/kernel/sched_rt_period_us"),
    ) {
        (Some(runtime), Some(period)) => {
            assert_eq!(rt["throttle"]["runtime_us"], runtime, "{rt}");
            assert_eq!(rt["throttle"]["period_us"], period, "{rt}");
        }
        _ => assert!(rt["throttle"].is_null(), "{rt}"),
    }
    assert_eq!(rt["layout"]["plant"]["wait"], "spin");
    assert_eq!(rt["layout"]["logger"]["cpu"], 0);
    // The stalls counted are those of the log's stamps.
    assert!(rt["stalls"].as_u64().is_some(), "{rt}");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(saved["warnings"], report["warnings"]);
    // The printed report shows them.
    let out = out_dir("warned-layout-text");
    let output = anpid(
        &[
            &[
                "run",
                "--rate",
                "1000",
                "--duration",
                "0.2",
                "--out",
                out.to_str().unwrap(),
            ][..],
            STARVED_LOGGER,
        ]
        .concat(),
    );
    let stdout = text(&output.stdout);
    assert!(
        stdout.contains("warning: the logger shares CPU 0 with the plant"),
        "{stdout}"
    );
    assert!(stdout.contains("RT throttle: "), "{stdout}");
}

#[test]
fn tune_ranks_real_runs_and_writes_a_config_run_accepts() {
    let out = out_dir("tune");
    let written = out.join("best.toml");
    let output = anpid(&[
        "tune",
        "--rate",
        "1000",
        "--duration",
        "0.3",
        "--floor-duration",
        "0.2",
        "--keep",
        "1",
        "--out",
        out.join("runs").to_str().unwrap(),
        "--write",
        written.to_str().unwrap(),
    ]);
    let stdout = text(&output.stdout);
    assert_eq!(
        output.status.code(),
        Some(0),
        "stdout: {stdout}\nstderr: {}",
        text(&output.stderr)
    );
    assert!(stdout.contains("rt p99"), "the table: {stdout}");
    assert!(stdout.contains("floor (ping-pong"), "the floor: {stdout}");
    // Spin or yield of the FIFO-80 plant over the FIFO-79 controller on one CPU: refused.
    let refused = stdout
        .lines()
        .filter(|l| l.starts_with("refused: "))
        .count();
    let cpus = core_count();
    assert_eq!(refused, 6 * cpus, "{stdout}");
    let winner_rows: Vec<&str> = stdout.lines().filter(|l| l.starts_with('*')).collect();
    assert_eq!(winner_rows.len(), 1, "{stdout}");
    assert!(winner_rows[0].contains(" ok "), "{}", winner_rows[0]);
    assert!(
        stdout.contains("the default layout wins") || stdout.contains("winner: "),
        "{stdout}"
    );
    assert!(stdout.contains("written: "), "{stdout}");
    // The written file is a configuration `anpid run` accepts.
    let (output, report, _) = common::run(
        "tune-rerun",
        &["--config", written.to_str().unwrap(), "--duration", "0.3"],
    );
    assert_ne!(output.status.code(), Some(2), "{}", text(&output.stderr));
    assert_eq!(report["cycles_planned"], 301, "the tuned rate: {report}");
    let row: Vec<&str> = winner_rows[0].split_whitespace().collect();
    // `* plant-cpu plant-wait controller-cpu controller-wait logger-cpu spin …`
    let layout = &report["rt"]["layout"];
    assert_eq!(layout["plant"]["cpu"].to_string(), row[1]);
    assert_eq!(layout["plant"]["wait"], row[2]);
    assert_eq!(layout["controller"]["cpu"].to_string(), row[3]);
    assert_eq!(layout["controller"]["wait"], row[4]);
    assert_eq!(layout["logger"]["cpu"].to_string(), row[5]);
}

fn core_count() -> usize {
    // The CPUs this process may use, as tune reads them.
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let list = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_owned();
    list.split(',')
        .map(|part| match part.split_once('-') {
            Some((a, b)) => b.parse::<usize>().unwrap() - a.parse::<usize>().unwrap() + 1,
            None => 1,
        })
        .sum()
}

#[test]
fn tune_refuses_bad_input() {
    let out = out_dir("tune-bad");
    let dir = out.to_str().unwrap();
    for args in [
        vec!["tune", "--rate", "0", "--out", dir],
        vec!["tune", "--rate", "-5", "--out", dir],
        vec!["tune", "--rate", "2000000", "--out", dir],
        vec!["tune", "--rate", "1000", "--duration", "0", "--out", dir],
        vec!["tune", "--rate", "1000", "--keep", "0", "--out", dir],
        vec!["tune", "--rate", "1000", "--write", dir, "--out", dir],
        vec!["tune", "--out", dir],
        vec![
            "tune",
            "--rate",
            "1000",
            "--set",
            "loop.plant_wait=\"spin\"",
            "--set",
            "loop.controller_wait=\"spin\"",
            "--out",
            dir,
        ],
    ] {
        let output = anpid(&args);
        let stderr = text(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(!stderr.trim().is_empty(), "{args:?}");
    }
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "nothing ran");
}
