//! The real `anpid` binary on good and bad configurations: every rejection names the problem
//! and exits with code 2 before anything runs.

use crate::common;

use std::path::PathBuf;
use std::process::Output;

use common::anpid;

fn write_config(name: &str, text: &str) -> PathBuf {
    let path = common::scratch_dir("configs").join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn assert_rejected(output: &Output, expected: &[&str]) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
    if stderr.starts_with("anpid: error:") {
        assert_eq!(stderr.lines().count(), 1, "one sentence: {stderr}");
    }
    for needle in expected {
        assert!(stderr.contains(needle), "`{needle}` missing from: {stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        output.stdout.is_empty(),
        "nothing may run: {:?}",
        output.stdout
    );
}

#[test]
fn an_unknown_key_names_the_key_file_and_line() {
    let path = write_config("unknown.toml", "[arm]\nl1 = 0.2\nlength = 3.0\n");
    let output = anpid(&["sim", "--config", path.to_str().unwrap()]);
    assert_rejected(&output, &["unknown.toml", "line 3", "length"]);
}

#[test]
fn a_wrong_type_is_rejected() {
    let path = write_config("type.toml", "[run]\nsubsteps = \"ten\"\n");
    let output = anpid(&["sim", "--config", path.to_str().unwrap()]);
    assert_rejected(&output, &["type.toml", "line 2", "substeps"]);
}

#[test]
fn a_non_finite_number_is_rejected() {
    let path = write_config("nan.toml", "[arm]\nm1 = nan\n");
    let output = anpid(&["sim", "--config", path.to_str().unwrap()]);
    assert_rejected(&output, &["nan.toml:2", "arm.m1", "finite"]);
    let output = anpid(&["sim", "--set", "noise.sigma=inf"]);
    assert_rejected(&output, &["--set", "noise.sigma", "finite"]);
}

#[test]
fn impossible_zero_or_negative_values_are_rejected() {
    for (assignment, key) in [
        ("run.ts_s=0", "run.ts_s"),
        ("run.substeps=0", "run.substeps"),
        ("rbf.widths=[1.0, 0.0, 6.0, 6.0]", "rbf.widths"),
        ("arm.l2=-0.3", "arm.l2"),
        ("arm.m2=0", "arm.m2"),
    ] {
        let output = anpid(&["sim", "--set", assignment]);
        assert_rejected(&output, &[key]);
    }
    let path = write_config("negative.toml", "[run]\nts_s = -0.001\n");
    let output = anpid(&["sim", "--config", path.to_str().unwrap()]);
    assert_rejected(&output, &["negative.toml:2", "run.ts_s", "[1e-6, 1] s"]);
}

#[test]
fn a_reference_outside_the_workspace_is_rejected() {
    let output = anpid(&["sim", "--set", "reference.center=[0.5, 0.0]"]);
    assert_rejected(&output, &["reference", "workspace"]);
    let output = anpid(&[
        "sim",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/config/case3_line.toml"),
        "--set",
        "reference.to=[0.6, 0.1]",
    ]);
    assert_rejected(&output, &["reference", "workspace"]);
}

#[test]
fn unreadable_files_and_bad_overrides_are_rejected() {
    let output = anpid(&["sim", "--config", "/nonexistent/anpid.toml"]);
    assert_rejected(&output, &["/nonexistent/anpid.toml"]);
    let output = anpid(&["sim", "--set", "no-equals-sign"]);
    assert_rejected(&output, &["no-equals-sign", "section.key=value"]);
    let output = anpid(&["sim", "--controller", "pid"]);
    assert_rejected(&output, &["pid"]);
    let path = write_config("syntax.toml", "[arm\nl1 = 0.2\n");
    let output = anpid(&["sim", "--config", path.to_str().unwrap()]);
    assert_rejected(&output, &["syntax.toml", "line 1"]);
}

#[test]
fn every_shipped_config_runs_through_the_binary() {
    for name in [
        "default",
        "case1_multistep",
        "case2_circle",
        "case3_line",
        "case3_obstacle",
    ] {
        let path = format!("{}/config/{name}.toml", env!("CARGO_MANIFEST_DIR"));
        let output = anpid(&[
            "sim",
            "--config",
            &path,
            "--set",
            "run.duration_s=0.5",
            "--json",
        ]);
        assert!(
            output.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let json: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        assert_eq!(json["samples"], 501, "{name}");
        assert_eq!(json["final"]["q"].as_array().unwrap().len(), 2);
    }
}

#[test]
fn sim_json_and_csv_carry_the_metrics_and_every_sample() {
    let csv = common::scratch_root().join("sim.csv");
    let output = anpid(&[
        "sim",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/config/case2_circle.toml"),
        "--json",
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(json["samples"], 25001);
    for axis in ["x", "y"] {
        assert!(json[axis]["ma"].as_f64().unwrap() > 0.0);
        assert!(json[axis]["rms"].as_f64().unwrap() > 0.0);
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 25002);
    assert!(text.starts_with("cycle,t,q_0,q_1,dq_0,dq_1,tau_0,tau_1"));
    std::fs::remove_file(csv).ok();
}

#[test]
fn table1_json_has_the_documented_shape() {
    let output = anpid(&["table1", "--json"]);
    assert!(output.status.success());
    let json: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    for case in [
        "case1_multistep",
        "case2_circle",
        "case3_line",
        "case3_obstacle",
    ] {
        for controller in ["cpid", "apid", "anpid"] {
            for axis in ["x", "y"] {
                for metric in ["ma", "rms"] {
                    assert!(
                        json["cases"][case][controller][axis][metric].is_f64(),
                        "{case}/{controller}/{axis}/{metric}"
                    );
                }
            }
        }
    }
    assert_eq!(json["ranking"]["holds"], true);
}

/// Values that were accepted and then failed, hung or misbehaved (issue 8): each is rejected by
/// `sim` and by `run` before anything runs, naming the key; `run` creates no run directory.
#[test]
fn absurd_values_are_rejected_before_anything_runs() {
    let long_scenario = format!("run.scenario=\"{}\"", "s".repeat(300));
    let cases: Vec<(String, &str, &str)> = vec![
        (
            "rt.plant.timer_slack_ns=0".into(),
            "rt.plant.timer_slack_ns",
            "slack",
        ),
        (
            "rt.controller.timer_slack_ns=0".into(),
            "rt.controller.timer_slack_ns",
            "slack",
        ),
        (
            "rt.logger.timer_slack_ns=0".into(),
            "rt.logger.timer_slack_ns",
            "slack",
        ),
        (
            "rt.logger.fifo_priority=100".into(),
            "rt.logger.fifo_priority",
            "1..=99",
        ),
        ("rt.plant.cpu=5000".into(), "rt.plant.cpu", "[0, 1023]"),
        (
            "rt.plant.prefault_heap_kib=1000000000".into(),
            "rt.plant.prefault_heap_kib",
            "KiB",
        ),
        (
            "loop.logger_buffer=1000000000000".into(),
            "loop.logger_buffer",
            "shared memory",
        ),
        (
            "run.scenario=\"../../escaped\"".into(),
            "run.scenario",
            "run directory",
        ),
        (
            "run.scenario=\"/tmp/absolute\"".into(),
            "run.scenario",
            "run directory",
        ),
        (long_scenario, "run.scenario", "300 characters"),
        (
            "loop.watchdog_ms=18446744073709".into(),
            "loop.watchdog_ms",
            "[1, 3600000] ms",
        ),
        (
            "loop.connect_timeout_ms=18446744073709".into(),
            "loop.connect_timeout_ms",
            "ms",
        ),
        (
            "loop.spin_us=18446744073709551".into(),
            "loop.spin_us",
            "µs",
        ),
        (
            "log.flush_interval_ms=18446744073709".into(),
            "log.flush_interval_ms",
            "ms",
        ),
        (
            "run.substeps=1000000000".into(),
            "run.substeps",
            "[1, 1000]",
        ),
        ("run.ts_s=1e-9".into(), "run.ts_s", "[1e-6, 1] s"),
        (
            "noise.seed=99999999999999999999".into(),
            "noise.seed",
            "`99999999999999999999` is not a TOML number: an integer lies in",
        ),
        (
            "arm.l1=.5".into(),
            "arm.l1",
            "`.5` is not a TOML number: a float has a digit on each side of its point",
        ),
        ("arm.l1=NaN".into(), "arm.l1", "written inf and nan"),
        ("arm.l1=010".into(), "arm.l1", "no leading zeros"),
        ("arm.l1=1e400".into(), "arm.l1", "beyond the largest float"),
        (
            "run.scenario=007".into(),
            "run.scenario",
            "a string is quoted: --set 'run.scenario=\"007\"'",
        ),
        (
            "arm.l1=0.3\nrun.duration_s=0.5".into(),
            "arm.l1",
            "line break",
        ),
        ("noise.sigma=1e308".into(), "noise.sigma", "[0, 10000] N m"),
        (
            "run.duration_s=1e300".into(),
            "run.duration_s",
            "(0, 1e6] s",
        ),
        ("arm.g=-1e300".into(), "arm.g", "m/s²"),
        ("controller.k2=1e200".into(), "controller.k2", "[0, 10000]"),
        (
            "rbf.widths=[1.0, 1e-300, 6.0, 6.0]".into(),
            "rbf.widths[1]",
            "[1e-6, 1000]",
        ),
        (
            "reference.frequency_hz=1e12".into(),
            "reference.frequency_hz",
            "Hz",
        ),
        (
            "metrics.window_end_s=1e100".into(),
            "metrics.window_end_s",
            "s",
        ),
        ("log.scene_rate_hz=1e9".into(), "log.scene_rate_hz", "Hz"),
        (
            "log.summary_interval_s=1e-9".into(),
            "log.summary_interval_s",
            "s",
        ),
        (
            "loop.deadline_fraction=2".into(),
            "loop.deadline_fraction",
            "(0, 1]",
        ),
    ];
    let out = common::scratch_root().join("runs-never-created");
    for (assignment, key, detail) in &cases {
        let output = anpid(&["sim", "--set", assignment]);
        assert_rejected(&output, &["--set", key, detail]);
        let output = anpid(&["run", "--out", out.to_str().unwrap(), "--set", assignment]);
        assert_rejected(&output, &[key]);
        assert!(
            !out.exists(),
            "`run --set {assignment}` created {}",
            out.display()
        );
    }
    let path = write_config("substeps.toml", "[run]\nsubsteps = 4000000000\n");
    let output = anpid(&["sim", "--config", path.to_str().unwrap()]);
    assert_rejected(&output, &["substeps.toml:2", "run.substeps"]);
    for rate in ["0.5", "2000000"] {
        let output = anpid(&["run", "--rate", rate, "--out", out.to_str().unwrap()]);
        assert_rejected(&output, &["--rate", "1 to 1000000 Hz"]);
    }
    assert!(!out.exists());
}

#[test]
fn zero_consecutive_misses_stays_valid() {
    let output = anpid(&[
        "sim",
        "--set",
        "loop.max_consecutive_misses=0",
        "--set",
        "run.duration_s=0.01",
        "--json",
    ]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn huge_endless_and_odd_config_files_are_refused_with_a_short_message() {
    // A device is not read at all (it used to be read up to the size limit).
    let output = anpid(&["sim", "--config", "/dev/zero"]);
    assert_rejected(
        &output,
        &["config file /dev/zero is a character device, not a regular file"],
    );

    // One 100 MB line: refused after reading 1 MiB, without quoting it.
    let dir = tempfile::tempdir().unwrap();
    let huge = dir.path().join("huge.toml");
    std::fs::write(&huge, "x".repeat(100 << 20)).unwrap();
    let output = anpid(&["sim", "--config", huge.to_str().unwrap()]);
    assert_rejected(&output, &["huge.toml", "larger than 1 MiB"]);
    assert!(output.stderr.len() < 300, "{} bytes", output.stderr.len());

    // Just under the limit, one broken line: the error quotes a bounded excerpt of it.
    let long = dir.path().join("long.toml");
    let line = format!("[arm]\nl1 = [{}oops]\n", "0.25, ".repeat(150_000));
    std::fs::write(&long, line).unwrap();
    let output = anpid(&["sim", "--config", long.to_str().unwrap()]);
    assert_rejected(&output, &["long.toml, line 2, column", "oops"]);
    assert!(output.stderr.len() < 500, "{} bytes", output.stderr.len());

    let output = anpid(&["sim", "--config", dir.path().to_str().unwrap()]);
    assert_rejected(&output, &["is a directory"]);
    let binary = dir.path().join("binary.toml");
    std::fs::write(&binary, b"\x89PNG\r\n\x1a\n\x00\x00").unwrap();
    let output = anpid(&["sim", "--config", binary.to_str().unwrap()]);
    assert_rejected(&output, &["binary.toml", "not UTF-8"]);
    let output = anpid(&["sim", "--config", "/nonexistent/anpid.toml"]);
    assert_rejected(
        &output,
        &["cannot read config file /nonexistent/anpid.toml: "],
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(stderr.matches("os error 2").count(), 1, "{stderr}");
}

/// A log's embedded configuration is validated like any other: an absurd one (4e9 RK4
/// substeps, which made `replay --resim` hang) is rejected with exit code 2.
#[test]
fn a_log_with_an_absurd_embedded_config_is_rejected() {
    use anpid::config::Config;
    use anpid::log::{McapLogWriter, RunMetadata, RunSummary};
    use anpid::platform::latency::LatencyHistograms;

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("absurd.mcap");
    let mut config = Config::load(None, &[]).unwrap();
    config.run.substeps = 4_000_000_000;
    let writer = McapLogWriter::create(&path, &RunMetadata::new(&config)).unwrap();
    writer
        .finish(&RunSummary::default(), &LatencyHistograms::new())
        .unwrap();
    let log = path.to_str().unwrap();
    for args in [
        vec!["replay", log, "--resim"],
        vec!["replay", log],
        vec!["report", log],
    ] {
        let output = anpid(&args);
        assert_rejected(&output, &["absurd.mcap", "run.substeps", "[1, 1000]"]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(
            stderr.matches("[1, 1000]").count(),
            1,
            "said once: {stderr}"
        );
    }
}

#[test]
fn a_log_that_does_not_exist_or_is_a_directory_is_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.mcap");
    for command in ["replay", "report"] {
        let output = anpid(&[command, missing.to_str().unwrap()]);
        assert_rejected(&output, &["missing.mcap", "does not exist"]);
        let output = anpid(&[command, dir.path().to_str().unwrap()]);
        assert_rejected(&output, &["is a directory"]);
    }
}

/// `path` as the command line takes it.
fn arg(path: &std::path::Path) -> &str {
    path.to_str().expect("scratch paths are UTF-8")
}

#[test]
fn sim_refuses_an_output_that_is_an_input_or_the_other_output_and_writes_nothing() {
    let dir = common::out_dir("sim_same_file_outputs");
    let trace = dir.join("trace.mcap");
    let made = anpid(&["sim", "--set", "run.duration_s=0.5", "--mcap", arg(&trace)]);
    assert_eq!(made.status.code(), Some(0), "{made:?}");
    let original = std::fs::read(&trace).unwrap();
    let victim = dir.join("victim.mcap");
    std::fs::write(&victim, &original).unwrap();
    let hard_link = dir.join("hard.mcap");
    std::fs::hard_link(&victim, &hard_link).unwrap();
    let symlink = dir.join("sym.mcap");
    std::os::unix::fs::symlink("victim.mcap", &symlink).unwrap();
    let dotted = dir.join(".").join("victim.mcap");
    let config = write_config(
        "sim_same_file.toml",
        &std::fs::read_to_string("config/default.toml").unwrap(),
    );
    let config_text = std::fs::read(&config).unwrap();
    let latency = |log: &std::path::Path| format!("trace:{},scale=1", log.display());
    let deadline = ["--set", "loop.mode=\"deadline\""];

    for (input, output, option) in [
        (&victim, &victim, "--mcap"),
        (&victim, &victim, "--csv"),
        (&symlink, &victim, "--mcap"),
        (&victim, &symlink, "--csv"),
        (&victim, &hard_link, "--mcap"),
        (&victim, &dotted, "--mcap"),
    ] {
        let mut args = vec!["sim"];
        args.extend(deadline);
        let model = latency(input);
        args.extend(["--latency", &model, option, arg(output)]);
        let output = anpid(&args);
        assert_rejected(
            &output,
            &[
                &format!("{option} "),
                "is the same file as the trace log",
                "nothing was written",
            ],
        );
        assert_eq!(std::fs::read(&victim).unwrap(), original, "{args:?}");
    }
    for option in ["--csv", "--mcap"] {
        let output = anpid(&["sim", "--config", arg(&config), option, arg(&config)]);
        assert_rejected(&output, &["is the same file as the config file"]);
        assert_eq!(std::fs::read(&config).unwrap(), config_text);
    }

    // Two outputs into one file: an existing one, a new one, one through a dangling symlink.
    let new = dir.join("same.x");
    let dangling = dir.join("dangling");
    std::os::unix::fs::symlink("target.x", &dangling).unwrap();
    for (csv, mcap) in [
        (&victim, &hard_link),
        (&new, &new),
        (&dir.join("target.x"), &dangling),
    ] {
        let output = anpid(&["sim", "--csv", arg(csv), "--mcap", arg(mcap)]);
        assert_rejected(&output, &["are the same file", "nothing was written"]);
    }
    assert_eq!(std::fs::read(&victim).unwrap(), original);
    assert!(!new.exists() && !dir.join("target.x").exists());
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|entry| entry.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "dangling",
            "hard.mcap",
            "sym.mcap",
            "trace.mcap",
            "victim.mcap"
        ]
    );

    // Distinct files are fine.
    let output = anpid(&[
        "sim",
        "--set",
        "run.duration_s=0.1",
        "--csv",
        arg(&dir.join("run.csv")),
        "--mcap",
        arg(&dir.join("run.mcap")),
    ]);
    assert_eq!(output.status.code(), Some(0), "{output:?}");
}

#[test]
fn run_refuses_an_out_that_is_a_file_and_outputs_that_are_inputs_before_anything_runs() {
    let dir = common::out_dir("run_out_is_a_file");
    let file = dir.join("victim.mcap");
    let original = b"a recorded log".to_vec();
    std::fs::write(&file, &original).unwrap();
    let output = anpid(&["run", "--out", arg(&file), "--duration", "0.01"]);
    assert_rejected(
        &output,
        &[&format!(
            "--out {} is a file, not a directory",
            file.display()
        )],
    );
    let below = file.join("deeper");
    let output = anpid(&["run", "--out", arg(&below), "--duration", "0.01"]);
    assert_rejected(
        &output,
        &[&format!(
            "--out {}: {} is a file, not a directory",
            below.display(),
            file.display()
        )],
    );
    assert_eq!(std::fs::read(&file).unwrap(), original);

    // The output files of a run may not be its config or gate file, nor each other.
    let runs = dir.join("runs");
    let config = write_config(
        "run_same_file.toml",
        &std::fs::read_to_string("config/default.toml").unwrap(),
    );
    let config_text = std::fs::read(&config).unwrap();
    let gate = dir.join("gate.toml");
    std::fs::write(&gate, "[gates]\n").unwrap();
    let histogram = dir.join("hist.txt");
    for (extra, expected) in [
        (
            vec!["--config", arg(&config), "--hist-cyclictest", arg(&config)],
            "--hist-cyclictest",
        ),
        (
            vec!["--gate", arg(&gate), "--junit", arg(&gate)],
            "is the same file as the gate file",
        ),
        (
            vec![
                "--gate",
                arg(&gate),
                "--junit",
                arg(&histogram),
                "--hist-cyclictest",
                arg(&histogram),
            ],
            "are the same file",
        ),
    ] {
        let mut args = vec!["run", "--out", arg(&runs), "--duration", "0.01"];
        args.extend(&extra);
        let output = anpid(&args);
        assert_rejected(&output, &[expected, "nothing was written"]);
    }
    assert_eq!(std::fs::read(&config).unwrap(), config_text);
    assert_eq!(std::fs::read(&gate).unwrap(), b"[gates]\n");
    assert!(!histogram.exists());
    assert!(!runs.exists(), "nothing may be created");
}

#[test]
fn report_refuses_an_output_that_is_its_log_or_its_gate_file() {
    let dir = common::out_dir("report-outputs");
    let log = dir.join("sim.mcap");
    let made = anpid(&[
        "sim",
        "--set",
        "run.duration_s=0.2",
        "--mcap",
        log.to_str().unwrap(),
    ]);
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let before = std::fs::read(&log).unwrap();
    let gate = dir.join("gate.toml");
    std::fs::write(&gate, "[gate]\n").unwrap();
    let log_text = log.to_str().unwrap();
    for flag in ["--csv", "--hist-cyclictest"] {
        let output = anpid(&["report", log_text, flag, log_text]);
        assert_rejected(&output, &[flag, "is the same file as the log"]);
    }
    let gate_text = gate.to_str().unwrap();
    let output = anpid(&["report", log_text, "--gate", gate_text, "--junit", log_text]);
    assert_rejected(&output, &["--junit", "is the same file as the log"]);
    let output = anpid(&[
        "report", log_text, "--gate", gate_text, "--junit", gate_text,
    ]);
    assert_rejected(&output, &["--junit", "the gate file"]);
    assert_eq!(std::fs::read(&log).unwrap(), before, "the log is untouched");
    assert_eq!(std::fs::read_to_string(&gate).unwrap(), "[gate]\n");
}

/// A validation error that a `--set` caused names that `--set` (assignment and all), even when
/// the rule it broke reports another key: the path leaving the workspace (reported on
/// `reference`) after `--set reference.radius` or `--set arm.l1`, the window's order
/// (reported on `metrics.window_end_s`) after `--set metrics.window_start_s`. It used to be
/// blamed on "built-in default.toml (default value)" or on the `--config` file.
#[test]
fn an_error_caused_by_a_set_names_that_set() {
    for (set, key) in [
        ("reference.radius=0.5", "reference"),
        ("arm.l1=0.05", "reference"),
        ("metrics.window_start_s=30", "metrics.window_end_s"),
    ] {
        let output = anpid(&["sim", "--set", "noise.sigma=0", "--set", set]);
        assert_rejected(&output, &[&format!("--set {set}: {key}: ")]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!stderr.contains("default.toml"), "{stderr}");
        assert!(
            !stderr.contains("noise.sigma"),
            "an innocent --set: {stderr}"
        );
    }
    // With a configuration file that sets the other key of the rule: the --set, and the line.
    let path = write_config(
        "window.toml",
        "[metrics]\nwindow_start_s = 5.0\nwindow_end_s = 10.0\n",
    );
    let output = anpid(&[
        "sim",
        "--config",
        path.to_str().unwrap(),
        "--set",
        "metrics.window_start_s=20",
    ]);
    assert_rejected(
        &output,
        &[
            "--set metrics.window_start_s=20 (with ",
            "window.toml:3): metrics.window_end_s: must not be before",
        ],
    );
    // Both --sets of a rule broken together are named.
    let output = anpid(&[
        "sim",
        "--set",
        "metrics.window_end_s=1",
        "--set",
        "metrics.window_start_s=2",
    ]);
    assert_rejected(
        &output,
        &["--set metrics.window_end_s=1, --set metrics.window_start_s=2: metrics.window_end_s"],
    );
    // An error of the file itself is still the file's, beside an unrelated --set.
    let path = write_config(
        "reversed.toml",
        "[metrics]\nwindow_start_s = 20.0\nwindow_end_s = 10.0\n",
    );
    let output = anpid(&[
        "sim",
        "--config",
        path.to_str().unwrap(),
        "--set",
        "noise.sigma=0",
    ]);
    assert_rejected(&output, &["reversed.toml:3: metrics.window_end_s"]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!stderr.contains("--set"), "{stderr}");
}

#[test]
fn a_tls_or_unknown_transport_is_refused_on_every_end_of_the_link_before_anything_runs() {
    let secret = common::scratch_dir("configs").join("link-secret");
    common::write_secret(&secret, "a secret of this test, 32 bytes!\n");
    let secret = secret.to_str().unwrap();
    let tls = "the Zenoh endpoint `tls/127.0.0.1:7447`: the tls/ transport of Zenoh 1.10 is refused, it reads and writes one TLS connection from two threads at once (eclipse-zenoh/zenoh#2557) and lost samples under load; use quic/ with the same certificates";
    let ws = "the Zenoh endpoint `ws/127.0.0.1:7447`: protocol `ws` is not one of tcp, quic";
    for (endpoint, sentence) in [("tls/127.0.0.1:7447", tls), ("ws/127.0.0.1:7447", ws)] {
        let host = anpid(&[
            "controller-host",
            "--listen",
            endpoint,
            "--secret-file",
            secret,
        ]);
        assert_rejected(&host, &[sentence]);
        let run = anpid(&[
            "run",
            "--controller-at",
            endpoint,
            "--secret-file",
            secret,
            "--out",
            common::scratch_dir("configs")
                .join("no-run")
                .to_str()
                .unwrap(),
        ]);
        assert_rejected(&run, &[sentence]);
        assert!(!common::scratch_dir("configs").join("no-run").exists());
        let floor = anpid(&["baseline", "--zenoh", endpoint, "--secret-file", secret]);
        assert_rejected(&floor, &[sentence]);
    }
    // QUIC is TLS: a host without its certificate is told so, not in Zenoh's words at open.
    let host = anpid(&[
        "controller-host",
        "--listen",
        "quic/127.0.0.1:7447",
        "--secret-file",
        secret,
    ]);
    assert_rejected(
        &host,
        &[
            "the Zenoh endpoint `quic/127.0.0.1:7447` needs this host's TLS certificate: give --zenoh-config with transport.link.tls.listen_private_key and listen_certificate",
        ],
    );
}

#[test]
fn a_missing_secret_or_a_broken_zenoh_file_is_refused_with_its_cause_on_every_end_of_the_link() {
    let dir = common::scratch_dir("configs");
    let secret = dir.join("link-files-secret");
    common::write_secret(&secret, "a secret of this test, 32 bytes!\n");
    let secret = secret.to_str().unwrap();
    let missing = dir.join("no-such-secret");
    let missing = missing.to_str().unwrap();
    let broken = write_config("broken-zenoh.json5", "{bad");
    let broken = broken.to_str().unwrap();
    let endpoint = "tcp/127.0.0.1:7447";
    let out = dir.join("no-link-files-run");
    let out = out.to_str().unwrap();
    let ends = |secret: &str, zenoh: &[&str]| {
        [
            [&["controller-host", "--listen", endpoint][..], zenoh].concat(),
            [
                &["run", "--controller-at", endpoint, "--out", out][..],
                zenoh,
            ]
            .concat(),
            [&["baseline", "--zenoh", endpoint][..], zenoh].concat(),
        ]
        .map(|args| anpid(&[&args[..], &["--secret-file", secret]].concat()))
    };
    // Why the file could not be opened, not only that it could not.
    for output in ends(missing, &[]) {
        assert_rejected(
            &output,
            &[&format!(
                "the secret file cannot open {missing}: No such file or directory"
            )],
        );
    }
    let missing_zenoh = dir.join("no-such-zenoh.json5");
    let missing_zenoh = missing_zenoh.to_str().unwrap();
    for output in ends(secret, &["--zenoh-config", missing_zenoh]) {
        assert_rejected(
            &output,
            &[&format!(
                "--zenoh-config {missing_zenoh}: cannot open {missing_zenoh}: No such file or directory"
            )],
        );
    }
    // Zenoh's parser says where in the file; the place in Zenoh's own source is left out.
    for output in ends(secret, &["--zenoh-config", broken]) {
        assert_rejected(&output, &[&format!("--zenoh-config {broken}: "), "1:1"]);
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!stderr.contains(".rs:"), "{stderr}");
    }
    assert!(!std::path::Path::new(out).exists());
}

#[test]
fn a_spinning_link_wait_is_refused_on_every_end_of_the_link_before_anything_runs() {
    let secret = common::scratch_dir("configs").join("link-wait-secret");
    common::write_secret(&secret, "a secret of this test, 32 bytes!\n");
    let secret = secret.to_str().unwrap();
    let spin = "loop.link_wait = \"spin\"";
    let sentence = "\"spin\" is refused: a link end runs SCHED_OTHER beside Zenoh's own threads";
    let out = common::scratch_dir("configs").join("no-link-run");
    let run = anpid(&[
        "run",
        "--controller-at",
        "tcp/127.0.0.1:7447",
        "--secret-file",
        secret,
        "--set",
        spin,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_rejected(&run, &["loop.link_wait", sentence]);
    assert!(!out.exists());
    let floor = anpid(&[
        "baseline",
        "--zenoh",
        "tcp/127.0.0.1:7447",
        "--secret-file",
        secret,
        "--set",
        spin,
    ]);
    assert_rejected(&floor, &["loop.link_wait", sentence]);
    // A host's own file is a configuration like any (the run's, which the host takes, is
    // checked the same way when it arrives).
    let host_config = write_config("spinning-link.toml", "[loop]\nlink_wait = \"spin\"\n");
    let host = anpid(&[
        "controller-host",
        "--listen",
        "tcp/127.0.0.1:7447",
        "--secret-file",
        secret,
        "--config",
        host_config.to_str().unwrap(),
    ]);
    assert_rejected(&host, &["loop.link_wait", sentence]);
}
