//! `anpid sim --latency trace:LOG` and `anpid budget --trace LOG` on the log of an external
//! controller (`anpid run --controller-cmd`): refused with one sentence and exit 2, as `replay`
//! refuses it, unless a built-in controller is named explicitly (issue 9 §2, issue 11 §2).
//!
//! The external controller is the Rust example (`examples/custom_controller`, which `cargo
//! test` builds), served through the library. Its own run id keeps the run apart.

use crate::common;

use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

fn anpid(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(args)
        .output()
        .expect("anpid starts")
}

/// A short lockstep run with the example as its controller process: its log.
fn external_log(example: &std::path::Path) -> (PathBuf, PathBuf) {
    let dir = common::out_dir("trace-source");
    let command = format!("{} serve", example.display());
    let output = anpid(&[
        "run",
        "--json",
        "--out",
        dir.to_str().unwrap(),
        "--mode",
        "lockstep",
        "--rate",
        "1000",
        "--duration",
        "1",
        "--controller-cmd",
        &command,
    ]);
    let report: Value = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "the report is JSON ({e}):\n{}",
            common::output_text(&output)
        )
    });
    assert_eq!(report["succeeded"], true, "{report:#}");
    assert_eq!(report["cycles_completed"], 1001, "{report:#}");
    let log = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|entry| entry.path().join("run.mcap"))
        .find(|path| path.exists())
        .expect("the run wrote a log");
    (dir, log)
}

/// Keeps the simulated runs short, with a metric window inside them.
const SHORT: [&str; 6] = [
    "--set",
    "run.duration_s=1",
    "--set",
    "metrics.window_start_s=0.5",
    "--set",
    "metrics.window_end_s=1",
];

#[test]
fn the_trace_tools_refuse_an_external_controllers_log_unless_a_builtin_is_named() {
    let Some(example) = common::example_binary() else {
        return;
    };
    let (dir, log) = external_log(&example);
    let log = log.to_str().unwrap();
    // The example publishes its snapshots too, under its own name.
    let contents = anpid::log::read_log(std::path::Path::new(log)).unwrap();
    assert!(!contents.snapshots.is_empty());
    assert!(contents.snapshots.iter().all(|s| s.controller == "jt_pid"));
    assert!(contents.snapshots.iter().all(|s| s.state.len() == 2));

    let latency = format!("trace:{log}");
    let refusals: [(Vec<&str>, &str); 2] = [
        (
            [&["sim", "--latency", &latency][..], &SHORT[..]].concat(),
            "`sim --latency trace:`",
        ),
        (
            [
                &["budget", "--trace", log, "--scale", "0,1"][..],
                &SHORT[..],
            ]
            .concat(),
            "`budget --trace`",
        ),
    ];
    for (args, tool) in &refusals {
        let out = anpid(args);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{args:?}: {}",
            common::output_text(&out)
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains("external controller")
                && stderr.contains("custom_controller serve")
                && stderr.contains(tool)
                && stderr.contains("--controller"),
            "{stderr}"
        );
        assert_eq!(stderr.trim().lines().count(), 1, "one sentence: {stderr}");
    }

    // A built-in controller named explicitly runs on that run's timing.
    let sim = anpid(
        &[
            &[
                "sim",
                "--latency",
                &latency,
                "--controller",
                "anpid",
                "--json",
            ][..],
            &SHORT[..],
        ]
        .concat(),
    );
    assert!(sim.status.success(), "{}", common::output_text(&sim));
    let result: Value = serde_json::from_slice(&sim.stdout).unwrap();
    assert_eq!(result["samples"], 1001, "{result:#}");
    let budget = anpid(
        &[
            &[
                "budget",
                "--trace",
                log,
                "--scale",
                "0,1",
                "--controller",
                "anpid",
                "--json",
            ][..],
            &SHORT[..],
        ]
        .concat(),
    );
    assert!(budget.status.success(), "{}", common::output_text(&budget));
    let result: Value = serde_json::from_slice(&budget.stdout).unwrap();
    assert!(
        result["controllers"]["anpid"]["points"].is_array(),
        "{result:#}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
