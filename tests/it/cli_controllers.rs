//! The controllers beyond the paper through the real `anpid` binary: `table1 --controllers`
//! and `--set`, `--controller` on sim, and the rejections (exit 2, one clear sentence).

use std::process::{Command, Output};

fn anpid(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(args)
        .output()
        .expect("the anpid binary starts")
}

fn json_of(output: &Output) -> serde_json::Value {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "stderr: {stderr}");
    serde_json::from_slice(&output.stdout).unwrap()
}

fn assert_rejected(output: &Output, expected: &[&str]) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
    for needle in expected {
        assert!(stderr.contains(needle), "`{needle}` missing from: {stderr}");
    }
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(output.stdout.is_empty(), "nothing may run");
}

const ALL: [&str; 6] = ["cpid", "apid", "anpid", "ct", "anpid_ff", "anpid_plus"];
const CASES: [&str; 4] = [
    "case1_multistep",
    "case2_circle",
    "case3_line",
    "case3_obstacle",
];

#[test]
fn table1_runs_the_listed_controllers_and_applies_set_to_every_scenario() {
    let default = json_of(&anpid(&["table1", "--json"]));
    let all = json_of(&anpid(&[
        "table1",
        "--json",
        "--controllers",
        &ALL.join(","),
    ]));
    let payload = json_of(&anpid(&[
        "table1",
        "--json",
        "--controllers",
        &ALL.join(","),
        "--set",
        "arm.m2=5.25",
    ]));
    for case in CASES {
        assert_eq!(default["cases"][case].as_object().unwrap().len(), 3);
        assert_eq!(all["cases"][case].as_object().unwrap().len(), 6);
        for controller in ["cpid", "apid", "anpid"] {
            // Extra controllers change nothing for the paper's three.
            assert_eq!(
                all["cases"][case][controller],
                default["cases"][case][controller]
            );
        }
        for controller in ALL {
            let before = &all["cases"][case][controller];
            let after = &payload["cases"][case][controller];
            assert!(after["x"]["rms"].is_f64(), "{case}/{controller}");
            assert_ne!(before, after, "{case}/{controller}: --set applies");
        }
        // ct does not know the payload: its error grows; anpid_plus adapts.
        let rms = |table: &serde_json::Value, c: &str| {
            table["cases"][case][c]["y"]["rms"].as_f64().unwrap()
        };
        assert!(rms(&payload, "ct") > 2.0 * rms(&all, "ct"), "{case}");
        assert!(
            rms(&payload, "anpid_plus") < 1.5 * rms(&all, "anpid_plus"),
            "{case}"
        );
    }
    for table in [&default, &all, &payload] {
        assert_eq!(table["ranking"]["checked"], true);
        assert_eq!(table["ranking"]["comparisons"], 48);
    }
    assert_eq!(payload["overrides"][0], "arm.m2=5.25");
}

#[test]
fn table1_text_lists_extra_rows_without_a_paper_value() {
    let output = anpid(&[
        "table1",
        "--controllers",
        "anpid,anpid_plus",
        "--threads",
        "2",
    ]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}");
    assert_eq!(
        stdout
            .lines()
            .filter(|l| l.contains(" anpid_plus "))
            .count(),
        4
    );
    assert!(stdout.contains("not checked"), "{stdout}");
    assert!(stdout.contains("8 simulations"), "{stdout}");
}

#[test]
fn an_unknown_or_repeated_controller_is_rejected() {
    let output = anpid(&["table1", "--controllers", "cpid,pid2"]);
    assert_rejected(
        &output,
        &[
            "unknown controller `pid2`",
            "cpid, apid, anpid, ct, anpid_ff, anpid_plus",
        ],
    );
    let output = anpid(&["table1", "--controllers", "cpid,cpid"]);
    assert_rejected(&output, &["--controllers", "`cpid` is listed twice"]);
    let output = anpid(&["sim", "--controller", "lqr"]);
    assert_rejected(&output, &["unknown controller `lqr`"]);
    let output = anpid(&["sim", "--set", "run.controller=lqr"]);
    assert_rejected(&output, &["--set run.controller=lqr", "lqr"]);
    let output = anpid(&["table1", "--threads", "0"]);
    assert_rejected(&output, &["--threads"]);
}

/// Bad `[model]`, `[ct]` and `[anpid_plus]` values: exit 2, naming the key and its range.
#[test]
fn new_keys_are_validated() {
    for (assignment, key, word) in [
        (
            "model.mass_scale=0",
            "model.mass_scale",
            "must be in (0, 100]",
        ),
        ("model.l2=-0.3", "model.l2", "must be in [0.001, 10] m"),
        ("model.m2=1e5", "model.m2", "must be in [0.001, 10000] kg"),
        ("model.g=nan", "model.g", "finite"),
        ("ct.kp=-1", "ct.kp", "must be in [0, 1e8]"),
        ("ct.kd=inf", "ct.kd", "finite"),
        ("anpid_plus.beta0=-40", "anpid_plus.beta0", "must be in"),
        (
            "anpid_plus.mbar=0",
            "anpid_plus.mbar",
            "must be in (0, 10000] kg",
        ),
        (
            "anpid_plus.rbf.widths=[1.0, 0.0, 6.0, 6.0]",
            "anpid_plus.rbf.widths[1]",
            "must be in",
        ),
    ] {
        let output = anpid(&["sim", "--set", assignment]);
        assert_rejected(&output, &["--set", key, word]);
        let output = anpid(&["table1", "--set", assignment]);
        assert_rejected(&output, &[key, word]);
    }
    let output = anpid(&[
        "sim",
        "--set",
        "model.m1=500",
        "--set",
        "model.mass_scale=50",
    ]);
    assert_rejected(&output, &["model.m1", "times model.mass_scale"]);
    let output = anpid(&["sim", "--set", "anpid_plus.feedforward=maybe"]);
    assert_rejected(&output, &["feedforward"]);
    let output = anpid(&["sim", "--set", "ct.ki=1"]);
    assert_rejected(&output, &["ki"]);
    let output = anpid(&["sim", "--set", "model.payload=1"]);
    assert_rejected(&output, &["payload"]);
}

#[test]
fn sim_runs_every_builtin_controller() {
    for controller in ALL {
        let json = json_of(&anpid(&[
            "sim",
            "--json",
            "--controller",
            controller,
            "--set",
            "run.duration_s=1",
            "--set",
            "metrics.window_start_s=0.5",
            "--set",
            "metrics.window_end_s=1",
        ]));
        assert_eq!(json["controller"], controller);
        for axis in ["x", "y"] {
            let rms = json[axis]["rms"].as_f64().unwrap();
            assert!(rms > 0.0 && rms < 0.05, "{controller}: {json}");
        }
    }
}
