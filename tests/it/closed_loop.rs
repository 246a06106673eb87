//! Closed-loop behaviour of the core: Table 1's ranking, disturbance rejection, determinism.

use anpid::analysis::table1::Table1;
use anpid::config::Config;
use anpid::model::control::ControllerKind;
use anpid::model::metrics::TrackingWindow;
use anpid::sim;
use anpid::timing::cycle::{ControllerSide, PlantSide};

#[test]
fn the_table1_ranking_holds_on_all_48_comparisons() {
    let table = Table1::compute(2).expect("table1 runs");
    assert_eq!(table.comparisons(), 48);
    let violations = table.ranking_violations();
    assert!(violations.is_empty(), "{violations:#?}");
    for (scenario, row) in &table.cases {
        assert_eq!(row.len(), 3, "{scenario}");
        for (controller, cell) in row {
            for value in cell.values() {
                assert!(
                    value.is_finite() && value > 0.0 && value < 0.1,
                    "{scenario}/{controller}: {value} is out of the paper's range"
                );
            }
        }
    }
}

/// Table 1 as `anpid table1 --json` printed it under physics version 2 (`sin_cos` at every RK4
/// stage), before the integrator rotated its sines: the faster arithmetic may move the last
/// bits, not the results.
#[test]
fn table1_stays_within_1e_9_of_the_physics_2_values() {
    let recorded: serde_json::Value =
        serde_json::from_str(include_str!("../data/table1_physics2.json")).expect("fixture parses");
    let table = Table1::compute(2).expect("table1 runs");
    let mut compared = 0;
    for (scenario, row) in &table.cases {
        for (controller, cell) in row {
            let old = &recorded[scenario][controller];
            let old = [
                &old["x"]["ma"],
                &old["x"]["rms"],
                &old["y"]["ma"],
                &old["y"]["rms"],
            ]
            .map(|v| v.as_f64().expect("a number in the fixture"));
            for (new, old) in cell.values().into_iter().zip(old) {
                let relative = ((new - old) / old).abs();
                assert!(
                    relative <= 1e-9,
                    "{scenario}/{controller}: {new} against {old} ({relative:e} relative)"
                );
                compared += 1;
            }
        }
    }
    assert_eq!(compared, 48);
}

#[test]
fn the_same_configuration_gives_the_same_numbers() {
    let config = Config::builtin("case1_multistep").unwrap();
    let first = sim::run(&config).unwrap();
    let second = sim::run(&config).unwrap();
    assert_eq!(first, second);
    assert_eq!(first.cycles, 25001);
    assert_eq!(first.tracking.unwrap().samples, 5001);
}

/// Holds a fixed point with a constant torque disturbance on both joints and returns the RMS
/// task-space error over the last second.
fn rms_error_under_constant_disturbance(kind: ControllerKind) -> f64 {
    let mut config = Config::builtin("case3_line").unwrap();
    config.run.controller = kind;
    config.noise.sigma = 0.0;
    let disturbance = [1.5, -1.0];
    let mut plant = PlantSide::new(&config).unwrap();
    let mut controller = ControllerSide::new(&config);
    let mut window = TrackingWindow::new(4000, 5000);
    for _ in 0..=5000 {
        let sample = plant.sample();
        let output = controller.step(&sample);
        window.record(sample.cycle, output.e.into());
        let disturbed = [output.tau.x + disturbance[0], output.tau.y + disturbance[1]];
        plant.actuate_whole(disturbed).unwrap();
    }
    let metrics = window.result().unwrap();
    (metrics.x.rms * metrics.x.rms + metrics.y.rms * metrics.y.rms).sqrt()
}

#[test]
fn anpid_rejects_a_constant_disturbance_better_than_cpid() {
    let cpid = rms_error_under_constant_disturbance(ControllerKind::Cpid);
    let anpid = rms_error_under_constant_disturbance(ControllerKind::Anpid);
    assert!(
        anpid < 0.5 * cpid,
        "anPID error {anpid:e} should be well below cPID error {cpid:e}"
    );
}

#[test]
fn a_run_shorter_than_the_window_has_no_metrics() {
    let config = Config::from_text("test", "", &["run.duration_s=1.0".into()]).unwrap();
    let outcome = sim::run(&config).unwrap();
    assert_eq!(outcome.cycles, 1001);
    assert!(outcome.tracking.is_none());
}
