//! The measured results of `anpid_link` (issue 22), asserted where they stand: Table 1 against
//! the paper's anPID at noise seeds 1 to 5 and with the +50 % payload, the latency budget and
//! the cliff on the four scenarios, and the independence from `[model]`. The README's
//! "anpid_link" section quotes these numbers.

use crate::analysis::budget::{self, BudgetRequest, DEFAULT_SWEEP_US, Sweep};
use crate::analysis::table1::{COLUMNS, Comparison, Contender, Table1, paper_value};
use crate::config::{Config, LatePolicy, TABLE1_SCENARIOS};
use crate::model::control::ControllerKind;

const LINK: ControllerKind = ControllerKind::AnpidLink;

fn table(overrides: &[&str]) -> Table1 {
    let mut comparison = Comparison::of([Contender::Builtin(LINK)]);
    comparison.overrides = overrides.iter().map(|s| (*s).to_owned()).collect();
    comparison.run().unwrap()
}

/// The cells of the circle that the frontier point does not bring below the paper (X MA,
/// X RMS, Y RMS): at the gains that stay stable with 8 ms of loop delay the circle's error is
/// 1.0–1.6 × the paper's anPID. Every other cell is below it.
const CIRCLE_ABOVE: [&str; 3] = ["x.ma", "x.rms", "y.rms"];

#[test]
fn anpid_link_is_below_the_papers_anpid_on_13_of_16_cells_at_seeds_1_to_5_and_the_payload() {
    let runs = (1..=5)
        .map(|seed| format!("noise.seed={seed}"))
        .chain(["arm.m2=5.25".to_owned()]);
    for run in runs {
        let table = table(&[&run]);
        let mut below = 0;
        for name in TABLE1_SCENARIOS {
            let ours = table.cell(name, LINK).unwrap().values();
            let paper = paper_value(name, ControllerKind::Anpid).unwrap();
            for (column, (o, p)) in COLUMNS.iter().zip(ours.into_iter().zip(paper)) {
                if name == "case2_circle" && CIRCLE_ABOVE.contains(column) {
                    assert!(o < 1.6 * p, "{run}, {name}, {column}: {o:e} vs {p:e}");
                } else {
                    assert!(o < p, "{run}, {name}, {column}: {o:e} is not below {p:e}");
                    below += 1;
                }
            }
        }
        assert_eq!(below, 13, "{run}");
    }
}

/// Truly model-free: `[model]` does not change a bit of its Table 1.
#[test]
fn anpid_link_does_not_read_the_model() {
    let plain = table(&[]);
    let other_model = table(&["model.mass_scale=0.5", "model.m2=1"]);
    for name in TABLE1_SCENARIOS {
        let a = plain.cell(name, LINK).unwrap().values().map(f64::to_bits);
        let b = other_model
            .cell(name, LINK)
            .unwrap()
            .values()
            .map(f64::to_bits);
        assert_eq!(a, b, "{name}");
    }
}

/// Within 10 % of its own zero-delay tracking up to ≥ 8 ms of fixed transport delay
/// (late = apply), and no divergence up to 32 ms, on every scenario.
#[test]
fn anpid_link_keeps_8_ms_of_budget_and_survives_32_ms_on_every_scenario() {
    for name in TABLE1_SCENARIOS {
        let late = format!("loop.late={}", LatePolicy::Apply.name());
        let config = Config::builtin_with(name, &[late]).unwrap();
        let report = budget::run(&BudgetRequest {
            config,
            controllers: vec![Contender::Builtin(LINK)],
            sweep: Sweep::Fixed(DEFAULT_SWEEP_US.to_vec()),
            tolerance: 0.1,
            resolution_us: 100.0,
            threads: 2,
        })
        .unwrap();
        let link = &report.controllers[0];
        let within = link.budget.unwrap();
        assert!(
            within >= 8_000.0,
            "{name}: within 10 % only up to {within} µs"
        );
        assert_eq!(link.cliff, None, "{name}: diverges within 32 ms");
    }
}
