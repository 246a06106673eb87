//! The example's controller (`examples/custom_controller/`) as the controller process of a real
//! three-process loop over iceoryx2: its own binary, `serve`, beside `anpid plant` in lockstep.
//! The run completes every cycle and ends on the very state of the in-process simulation with
//! the same controller. Its own run id keeps it apart from every other run.

use crate::common;

use std::process::{Command, Stdio};

use crate::jacobian_transpose_pid;

#[test]
fn the_example_serves_as_the_controller_process_and_matches_the_simulation() {
    let Some(example) = common::example_binary() else {
        return;
    };
    let dir = common::scratch_dir("custom-process");
    let run_id = format!("custom{}", std::process::id());
    let settings = [
        "--set",
        "run.duration_s=1",
        "--set",
        "loop.mode=\"lockstep\"",
        "--set",
        "metrics.window_start_s=0.5",
        "--set",
        "metrics.window_end_s=1",
    ];
    let common = ["--run-id", &run_id, "--out", dir.to_str().unwrap()];
    let plant = Command::new(env!("CARGO_BIN_EXE_anpid"))
        .arg("plant")
        .arg("--no-logger")
        .args(common)
        .args(settings)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("anpid plant starts");
    let controller = Command::new(&example)
        .arg("serve")
        .args(common)
        .args(settings)
        .output()
        .expect("the example starts");
    let plant = plant.wait_with_output().unwrap();
    let text = |bytes: &[u8]| String::from_utf8_lossy(bytes).into_owned();
    assert!(
        controller.status.success() && plant.status.success(),
        "controller: {} {}\nplant: {} {}",
        text(&controller.stdout),
        text(&controller.stderr),
        text(&plant.stdout),
        text(&plant.stderr)
    );
    assert!(
        text(&controller.stdout).contains("jt_pid processed 1001 states, 0 skipped"),
        "{}",
        text(&controller.stdout)
    );
    let summary = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap())
            .unwrap()
    };
    let plant_summary = summary("plant");
    assert_eq!(plant_summary["cycles_completed"], 1001);
    assert_eq!(summary("controller")["cycles_processed"], 1001);

    let overrides: Vec<String> = settings
        .iter()
        .skip(1)
        .step_by(2)
        .map(|s| s.to_string())
        .collect();
    let config = anpid::config::Config::load(None, &overrides).unwrap();
    let controller = jacobian_transpose_pid::JacobianTransposePid::new(&config);
    let outcome = anpid::sim::run_custom(&config, Box::new(controller)).unwrap();
    let final_q: [f64; 2] = outcome.final_state.q.into();
    // serde_json round-trips f64 exactly.
    assert_eq!(plant_summary["final_q"], serde_json::json!(final_q));
    let _ = std::fs::remove_dir_all(&dir);
}
