//! The frontier's JSON and text (`anpid budget --frontier [--json]`).

use std::collections::BTreeMap;
use std::fmt::{self, Write as _};

use serde::Serialize;

use crate::analysis::budget::ControllerBudget;
use crate::analysis::budget_report::{AxisJson, contender_label};
use crate::analysis::frontier::{FrontierReport, FrontierRequest};
use crate::config::TABLE1_SCENARIOS;

/// `--json`: everything keyed by name, keys sorted.
#[derive(Debug, Serialize)]
pub struct FrontierJson {
    pub controllers: BTreeMap<String, FrontierControllerJson>,
    pub late: String,
    pub resolution_us: f64,
    pub scenarios: Vec<&'static str>,
    pub sweep_us: Vec<f64>,
    pub tolerance: f64,
}

#[derive(Debug, Serialize)]
pub struct FrontierControllerJson {
    /// Of `cells`: strictly below the paper's anPID.
    pub cells_below_paper: usize,
    pub cells: usize,
    pub label: String,
    pub scenarios: BTreeMap<String, FrontierScenarioJson>,
    /// The largest ours / paper's anPID over the cells.
    pub worst_ratio_to_paper: f64,
}

#[derive(Debug, Serialize)]
pub struct FrontierScenarioJson {
    /// Within tolerance up to this delay (µs); null when not even at zero latency.
    pub budget_us: Option<f64>,
    /// No point of the sweep left the tolerance: the budget is at least the sweep's end.
    pub budget_open: bool,
    /// The first delay that diverged (µs); null when none did within the sweep.
    pub cliff_us: Option<f64>,
    /// Table 1's cell at zero latency.
    pub x: AxisJson,
    pub y: AxisJson,
}

impl FrontierJson {
    pub fn new(report: &FrontierReport, request: &FrontierRequest) -> Self {
        let controllers = report
            .rows
            .iter()
            .map(|row| {
                let scenarios = row
                    .cells
                    .iter()
                    .filter_map(|(scenario, cell)| {
                        let budget = row.budgets.get(scenario)?;
                        Some((
                            scenario.clone(),
                            FrontierScenarioJson {
                                budget_us: budget.budget,
                                budget_open: budget.budget_open,
                                cliff_us: budget.cliff,
                                x: AxisJson::from(cell.x),
                                y: AxisJson::from(cell.y),
                            },
                        ))
                    })
                    .collect();
                let json = FrontierControllerJson {
                    cells_below_paper: row.against_paper.cells_below,
                    cells: row.against_paper.cells,
                    label: contender_label(&row.contender),
                    scenarios,
                    worst_ratio_to_paper: row.against_paper.worst_ratio,
                };
                (row.contender.name().to_owned(), json)
            })
            .collect();
        let late = report
            .budgets
            .first()
            .map_or("apply", |(_, budget)| budget.late.name());
        Self {
            controllers,
            late: late.to_owned(),
            resolution_us: request.resolution_us,
            scenarios: TABLE1_SCENARIOS.to_vec(),
            sweep_us: request.sweep_us.clone(),
            tolerance: request.tolerance,
        }
    }
}

/// "9.0 / 13.9": the budget and the cliff in ms; `≥32` when the sweep never left the tolerance,
/// `—` for no cliff, `none` for no budget (out of tolerance even at zero latency).
fn budget_cell(budget: &ControllerBudget) -> String {
    let ms = |us: f64| {
        let text = format!("{:.2}", us / 1e3);
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    };
    let within = match budget.budget {
        None => "none".to_owned(),
        Some(b) if budget.budget_open => format!("≥{}", ms(b)),
        Some(b) => ms(b),
    };
    let cliff = budget.cliff.map_or("—".to_owned(), ms);
    format!("{within} / {cliff}")
}

/// The frontier as one table: a row per controller.
pub fn text(report: &FrontierReport) -> String {
    let mut out = String::new();
    // Writing into a String cannot fail.
    let _ = write_text(&mut out, report);
    out
}

fn write_text(f: &mut String, report: &FrontierReport) -> fmt::Result {
    let (late, tolerance) = report
        .budgets
        .first()
        .map_or(("apply", 0.1), |(_, b)| (b.late.name(), b.tolerance));
    writeln!(
        f,
        "The accuracy–latency frontier. Table 1 at zero latency: the cells below the paper's \
         anPID, and the worst ratio ours / paper (below 1: below the paper in every cell). \
         Per scenario: the transport delay within {} % of its own zero-delay tracking / the \
         delay it diverges at, ms (late = {late}).",
        tolerance * 100.0
    )?;
    write!(
        f,
        "{:<12} {:>11} {:>11}",
        "controller", "below paper", "worst ratio"
    )?;
    for scenario in TABLE1_SCENARIOS {
        write!(f, " {scenario:>15}")?;
    }
    writeln!(f)?;
    for row in &report.rows {
        let against = row.against_paper;
        write!(
            f,
            "{:<12} {:>11} {:>11.3}",
            contender_label(&row.contender),
            format!("{}/{}", against.cells_below, against.cells),
            against.worst_ratio
        )?;
        for scenario in TABLE1_SCENARIOS {
            let cell = row
                .budgets
                .get(scenario)
                .map_or("—".to_owned(), budget_cell);
            write!(f, " {cell:>15}")?;
        }
        writeln!(f)?;
    }
    Ok(())
}
