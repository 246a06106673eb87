//! The controller trait and the controllers beyond the paper: the paper's three unchanged by the
//! new wiring (every Table 1 value exactly as before), computed torque as the model-based sanity
//! check, anpid_ff, the model-free anpid_plus against the paper's figures on noise seeds 1 to 5,
//! and a controller of your own in `sim` and in a comparison.

use nalgebra::Vector2;

use anpid::analysis::table1::{COLUMNS, Cell, Comparison, Contender, Table1, paper_value};
use anpid::config::{Config, TABLE1_SCENARIOS};
use anpid::model::control::{Controller, ControllerKind, ControllerOutput, SensorSample};
use anpid::model::reference::ReferenceSample;

fn scenario(name: &str, overrides: &[&str]) -> Config {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Config::builtin_with(name, &overrides).unwrap()
}

fn table(kinds: &[ControllerKind], overrides: &[&str]) -> Table1 {
    let mut comparison = Comparison::of(kinds.iter().copied().map(Contender::from));
    comparison.overrides = overrides.iter().map(|s| s.to_string()).collect();
    comparison.threads = 2;
    comparison.run().unwrap()
}

/// `anpid table1 --json` saved in `tests/data/table1_before_controllers.json`: the paper's three
/// must keep every bit. Captured on main before the new controllers (646ce57, physics version 2)
/// and re-captured at physics versions 3 and 4, whose integrators (issue 9) move these values by
/// at most 1e-13 relative, and at controller version 2 (the network's own `exp`, 5e-14 for
/// anPID); `tests/it/closed_loop.rs` checks them against the physics-2 values.
#[test]
fn the_paper_controllers_keep_every_table1_value_exactly() {
    let saved: serde_json::Value =
        serde_json::from_str(include_str!("../data/table1_before_controllers.json")).unwrap();
    let now = Table1::compute(2).unwrap();
    let mut compared = 0;
    for name in TABLE1_SCENARIOS {
        for kind in ControllerKind::PAPER {
            let cell = now.cell(name, kind).unwrap();
            let before = &saved["cases"][name][kind.name()];
            for (column, value) in COLUMNS.iter().zip(cell.values()) {
                let (axis, metric) = column.split_once('.').unwrap();
                let expected = before[axis][metric].as_f64().unwrap();
                assert_eq!(
                    value.to_bits(),
                    expected.to_bits(),
                    "{name}/{kind} {column}: {value:e} now, {expected:e} before"
                );
                compared += 1;
            }
        }
    }
    assert_eq!(compared, 48);
    assert!(now.ranking_violations().is_empty());
    // Listed among the others, and with an empty override list, they are the same again.
    let wider = table(&ControllerKind::ALL, &[]);
    for name in TABLE1_SCENARIOS {
        for kind in ControllerKind::PAPER {
            assert_eq!(
                wider.cell(name, kind),
                now.cell(name, kind),
                "{name}/{kind}"
            );
        }
    }
}

/// Computed torque on the exact model beats the paper's anPID on every cell by a wide margin
/// (at least 3× on every case, axis and metric).
#[test]
fn computed_torque_with_the_exact_model_beats_anpid_everywhere() {
    use ControllerKind::*;
    let table = table(&[Anpid, Ct], &[]);
    for name in TABLE1_SCENARIOS {
        let (ct, anpid) = (
            table.cell(name, Ct).unwrap(),
            table.cell(name, Anpid).unwrap(),
        );
        for (ours, theirs) in ct.values().into_iter().zip(anpid.values()) {
            assert!(
                ours < theirs / 3.0,
                "{name}: ct {ours:e} vs anpid {theirs:e}"
            );
        }
    }
}

/// The model is `[model]`, not `[arm]`: a payload on the arm alone degrades ct, the same
/// payload in the model too restores it, and a mass mismatch degrades it.
#[test]
fn computed_torque_knows_only_its_model() {
    let metrics = |overrides: &[&str]| {
        let mut all = vec!["run.controller=ct"];
        all.extend_from_slice(overrides);
        let outcome = anpid::sim::run(&scenario("case3_line", &all)).unwrap();
        Cell::from(outcome.tracking.unwrap()).values()[3]
    };
    let exact = metrics(&[]);
    let unknown_payload = metrics(&["arm.m2=5.25"]);
    let known_payload = metrics(&["arm.m2=5.25", "model.m2=5.25"]);
    let light_model = metrics(&["model.mass_scale=0.8"]);
    assert!(
        unknown_payload > 3.0 * exact,
        "{unknown_payload:e} vs {exact:e}"
    );
    assert!(
        known_payload < 1.5 * exact,
        "{known_payload:e} vs {exact:e}"
    );
    assert!(light_model > 2.0 * exact, "{light_model:e} vs {exact:e}");
}

/// anpid_ff is anPID plus the feedforward: the same where ẍ_d = 0 and q̇ = 0 would make it
/// vanish, different on the moving references.
#[test]
fn the_feedforward_changes_anpid_on_moving_references() {
    use ControllerKind::*;
    let table = table(&[Anpid, AnpidFf], &[]);
    for name in ["case1_multistep", "case2_circle"] {
        let (ff, plain) = (
            table.cell(name, AnpidFf).unwrap(),
            table.cell(name, Anpid).unwrap(),
        );
        for (a, b) in ff.values().into_iter().zip(plain.values()) {
            assert_ne!(a, b, "{name}");
        }
    }
}

/// The model-free goal: anpid_plus is below the paper's anPID figures on every case, axis and
/// metric, for noise seeds 1 to 5.
#[test]
fn anpid_plus_beats_the_papers_anpid_on_every_cell_for_seeds_1_to_5() {
    for seed in 1..=5 {
        let seed_override = format!("noise.seed={seed}");
        let table = table(&[ControllerKind::AnpidPlus], &[&seed_override]);
        for name in TABLE1_SCENARIOS {
            let ours = table
                .cell(name, ControllerKind::AnpidPlus)
                .unwrap()
                .values();
            let paper = paper_value(name, ControllerKind::Anpid).unwrap();
            for (column, (o, p)) in COLUMNS.iter().zip(ours.into_iter().zip(paper)) {
                assert!(
                    o < p,
                    "seed {seed}, {name}, {column}: {o:e} is not below the paper's {p:e}"
                );
            }
        }
    }
}

/// Zero torque and e = 0: the arm falls under gravity, far from any reference.
#[derive(Clone)]
struct Limp;

impl Controller for Limp {
    fn name(&self) -> &str {
        "limp"
    }

    fn step(&mut self, _: &SensorSample, t: f64, _: &ReferenceSample) -> ControllerOutput {
        ControllerOutput {
            t,
            ..Default::default()
        }
    }
}

/// Your own controller runs in `sim` and in a comparison with no more wiring than a factory;
/// the metrics come from the plant and the reference, not from the controller's `e`.
#[test]
fn a_custom_controller_runs_in_sim_and_in_a_comparison() {
    let config = scenario(
        "case3_line",
        &[
            "run.duration_s=2",
            "metrics.window_start_s=1",
            "metrics.window_end_s=2",
        ],
    );
    let outcome = anpid::sim::run_custom(&config, Box::new(Limp)).unwrap();
    assert_eq!(outcome.cycles, 2001);
    let tracking = outcome.tracking.unwrap();
    assert!(tracking.x.ma > 0.01 && tracking.y.ma > 0.01, "{tracking:?}");
    assert_ne!(outcome.final_state.dq, Vector2::zeros());

    let mut comparison = Comparison::paper().with(Contender::custom("limp", |_: &Config| Limp));
    comparison.overrides = vec!["run.duration_s=21".into(), "metrics.window_end_s=21".into()];
    comparison.threads = 2;
    let table = comparison.run().unwrap();
    assert_eq!(table.controllers, ["cpid", "apid", "anpid", "limp"]);
    assert_eq!(table.simulations(), 16);
    for name in TABLE1_SCENARIOS {
        let limp = table.cell_named(name, "limp").unwrap().values();
        let cpid = table.cell(name, ControllerKind::Cpid).unwrap().values();
        assert!(
            limp[0] > 10.0 * cpid[0],
            "{name}: a limp arm does not track: {limp:?}"
        );
    }
    assert!(table.render().contains("limp "));
}

/// The example's controller (`examples/custom_controller/`), compiled here as it is there:
/// it runs in `sim` and beside the built-ins in a comparison.
use crate::jacobian_transpose_pid;

#[test]
fn the_example_controller_runs_in_sim_and_in_a_table() {
    use jacobian_transpose_pid::JacobianTransposePid;
    let config = scenario("case3_line", &[]);
    let outcome =
        anpid::sim::run_custom(&config, Box::new(JacobianTransposePid::new(&config))).unwrap();
    assert_eq!(outcome.cycles, config.cycles());
    let cell = Cell::from(outcome.tracking.unwrap());
    let cpid = table(&[ControllerKind::Cpid], &[]);
    // A stiff Jacobian-transpose PID tracks the line better than the paper's cPID.
    for (ours, theirs) in cell.values().into_iter().zip(
        cpid.cell("case3_line", ControllerKind::Cpid)
            .unwrap()
            .values(),
    ) {
        assert!(ours < theirs, "{ours:e} vs cPID {theirs:e}");
    }
    let mut comparison = Comparison::of([Contender::from(ControllerKind::Anpid)])
        .with(Contender::custom("jt_pid", JacobianTransposePid::new));
    comparison.scenarios = vec!["case3_line".into()];
    comparison.threads = 2;
    let both = comparison.run().unwrap();
    assert_eq!(both.cell_named("case3_line", "jt_pid"), Some(&cell));
}

/// The example's controller in the latency budget: the library's sweep takes it beside a
/// built-in one, and a built-in's answer is the same as when it is swept alone.
#[test]
fn the_example_controller_has_a_latency_budget() {
    use anpid::analysis::budget::{self, BudgetRequest, Sweep};
    use jacobian_transpose_pid::JacobianTransposePid;
    let config = scenario("case2_circle", &["loop.late=apply"]);
    let request = |controllers: Vec<Contender>| BudgetRequest {
        config: config.clone(),
        controllers,
        sweep: Sweep::Fixed(vec![0.0, 2000.0, 8000.0, 32000.0]),
        tolerance: 0.1,
        resolution_us: 500.0,
        threads: 2,
    };
    let both = budget::run(&request(vec![
        Contender::from(ControllerKind::Anpid),
        Contender::custom("jt_pid", JacobianTransposePid::new),
    ]))
    .unwrap();
    let alone = budget::run(&request(vec![Contender::from(ControllerKind::Anpid)])).unwrap();
    assert_eq!(both.controllers[0], alone.controllers[0]);
    let ours = &both.controllers[1];
    assert_eq!(ours.contender.name(), "jt_pid");
    // Its zero-latency point is the plain simulation of the same controller.
    let mut deadline = config.clone();
    deadline.loop_.max_consecutive_misses = Some(0);
    let plain =
        anpid::sim::run_custom(&deadline, Box::new(JacobianTransposePid::new(&deadline))).unwrap();
    assert_eq!(ours.reference.tracking, plain.tracking);
    let budget = ours.budget.expect("within the tolerance at zero latency");
    assert!(budget > 0.0 && budget < 32000.0, "{budget}");
    assert!(ours.cliff.is_some_and(|cliff| cliff > budget), "{ours:?}");
}
