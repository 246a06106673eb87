//! The real `anpid` binary on good and bad configurations: every rejection names the problem
//! and exits with code 2 before anything runs.

use std::path::PathBuf;
use std::process::{Command, Output};

fn anpid(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_anpid"))
        .args(args)
        .output()
        .expect("the anpid binary starts")
}

fn write_config(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("anpid-cli-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn assert_rejected(output: &Output, expected: &[&str]) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "stderr: {stderr}");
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
    assert_rejected(&output, &["negative.toml:2", "run.ts_s", "positive"]);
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
    let csv = std::env::temp_dir().join(format!("anpid-sim-{}.csv", std::process::id()));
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
    assert!(text.starts_with("cycle,t,q1,q2"));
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
