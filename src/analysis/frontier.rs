//! The accuracy–latency frontier (`anpid budget --frontier`): for each controller, how well it
//! tracks with no latency at all (Table 1: its cells below the paper's anPID, and its worst
//! ratio to it) beside how much transport delay it takes (its latency budget and its cliff on
//! each of Table 1's scenarios). The two answers come from the same code as `table1` and
//! `budget` ([`Comparison::run`], [`budget::run`]), so every number equals theirs, bit for bit.

use std::collections::BTreeMap;

use crate::analysis::budget::{self, BudgetError, BudgetReport, BudgetRequest, ControllerBudget};
use crate::analysis::table1::{Cell, Comparison, Contender, Table1, Table1Error, paper_value};
use crate::config::{Config, ConfigError, TABLE1_SCENARIOS};
use crate::model::control::ControllerKind;

/// One frontier question.
#[derive(Debug, Clone)]
pub struct FrontierRequest {
    pub controllers: Vec<Contender>,
    /// `section.key=value` applied to every scenario (Table 1's and the budget's), the
    /// budget's late-torque rule already among them.
    pub overrides: Vec<String>,
    /// Everything of the budget question but the scenario, which is each of Table 1's.
    pub sweep_us: Vec<f64>,
    pub tolerance: f64,
    pub resolution_us: f64,
    pub threads: usize,
}

/// How a controller's Table 1 compares with the paper's anPID.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgainstPaper {
    /// Cells (scenario × X MA, X RMS, Y MA, Y RMS) strictly below the paper's anPID.
    pub cells_below: usize,
    /// Cells compared (16 for Table 1's four scenarios).
    pub cells: usize,
    /// The largest ours / paper over the cells: below 1 means below the paper everywhere.
    pub worst_ratio: f64,
}

impl AgainstPaper {
    /// Compares `cells` (scenario, our cell) with the paper's anPID row of each scenario;
    /// scenarios the paper has no row for are left out. The one definition of "below the
    /// paper" that the frontier and the tests use.
    pub fn of<'a>(cells: impl IntoIterator<Item = (&'a str, &'a Cell)>) -> Self {
        let mut against = Self {
            cells_below: 0,
            cells: 0,
            worst_ratio: 0.0,
        };
        for (scenario, cell) in cells {
            let Some(paper) = paper_value(scenario, ControllerKind::Anpid) else {
                continue;
            };
            for (ours, paper) in cell.values().into_iter().zip(paper) {
                against.cells += 1;
                against.cells_below += usize::from(ours < paper);
                // NaN (a diverged cell has none: the table refuses it) would not compare.
                against.worst_ratio = against.worst_ratio.max(ours / paper);
            }
        }
        against
    }
}

/// One controller on the frontier.
#[derive(Debug, Clone, PartialEq)]
pub struct FrontierRow {
    pub contender: Contender,
    /// Its Table 1 cells, by scenario.
    pub cells: BTreeMap<String, Cell>,
    pub against_paper: AgainstPaper,
    /// Its budget on each scenario, by scenario.
    pub budgets: BTreeMap<String, ControllerBudget>,
}

/// The whole frontier: one row per controller, and the reports it was read from.
#[derive(Debug, Clone, PartialEq)]
pub struct FrontierReport {
    pub rows: Vec<FrontierRow>,
    pub table1: Table1,
    /// The budget report of each scenario, in Table 1's order.
    pub budgets: Vec<(String, BudgetReport)>,
}

/// Why the frontier could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum FrontierError {
    #[error("Table 1")]
    Table1(#[source] Box<Table1Error>),
    #[error("{scenario}: its configuration")]
    Config {
        scenario: String,
        #[source]
        source: Box<ConfigError>,
    },
    #[error("the latency budget on {scenario}")]
    Budget {
        scenario: String,
        #[source]
        source: Box<BudgetError>,
    },
}

/// The configuration of `scenario` as `budget --config config/<scenario>.toml --set …` loads
/// it (the built-in files are those files).
pub fn scenario_config(scenario: &str, overrides: &[String]) -> Result<Config, FrontierError> {
    Config::builtin_with(scenario, overrides).map_err(|source| FrontierError::Config {
        scenario: scenario.to_owned(),
        source: Box::new(source),
    })
}

/// Runs Table 1 and the four budgets, and reads the frontier off them.
pub fn run(request: &FrontierRequest) -> Result<FrontierReport, FrontierError> {
    // Every configuration first: a bad override fails before anything runs.
    let configs = TABLE1_SCENARIOS
        .iter()
        .map(|scenario| Ok((*scenario, scenario_config(scenario, &request.overrides)?)))
        .collect::<Result<Vec<_>, FrontierError>>()?;
    // Table 1 and the four budgets side by side: each is a few rounds of a few simulations,
    // too few to keep every core busy alone. Their answers do not depend on the threads.
    let jobs = 1 + configs.len();
    let threads = (request.threads / jobs).max(1);
    let comparison = Comparison {
        controllers: request.controllers.clone(),
        scenarios: TABLE1_SCENARIOS.map(str::to_owned).to_vec(),
        overrides: request.overrides.clone(),
        threads,
    };
    let (table1, budgets) = std::thread::scope(|scope| {
        let table1 = scope.spawn(|| comparison.run());
        let budgets: Vec<_> = configs
            .into_iter()
            .map(|(scenario, config)| {
                let request = BudgetRequest {
                    config,
                    controllers: request.controllers.clone(),
                    sweep: budget::Sweep::Fixed(request.sweep_us.clone()),
                    tolerance: request.tolerance,
                    resolution_us: request.resolution_us,
                    threads,
                };
                (scenario, scope.spawn(move || budget::run(&request)))
            })
            .collect();
        let budgets: Vec<_> = budgets
            .into_iter()
            .map(|(scenario, job)| (scenario, job.join().expect("a budget thread panicked")))
            .collect();
        (table1.join().expect("the Table 1 thread panicked"), budgets)
    });
    let table1 = table1.map_err(|error| FrontierError::Table1(Box::new(error)))?;
    let budgets = budgets
        .into_iter()
        .map(|(scenario, report)| {
            report
                .map(|report| (scenario.to_owned(), report))
                .map_err(|source| FrontierError::Budget {
                    scenario: scenario.to_owned(),
                    source: Box::new(source),
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let rows = request
        .controllers
        .iter()
        .enumerate()
        .map(|(index, contender)| {
            let name = contender.name();
            let cells: BTreeMap<String, Cell> = TABLE1_SCENARIOS
                .iter()
                .filter_map(|scenario| {
                    let cell = table1.cell_named(scenario, name)?;
                    Some(((*scenario).to_owned(), *cell))
                })
                .collect();
            let against_paper = AgainstPaper::of(
                cells
                    .iter()
                    .map(|(scenario, cell)| (scenario.as_str(), cell)),
            );
            let budgets = budgets
                .iter()
                .map(|(scenario, report)| (scenario.clone(), report.controllers[index].clone()))
                .collect();
            FrontierRow {
                contender: contender.clone(),
                cells,
                against_paper,
                budgets,
            }
        })
        .collect();
    Ok(FrontierReport {
        rows,
        table1,
        budgets,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::metrics::AxisMetrics;

    #[test]
    fn a_cell_is_below_the_paper_only_strictly_and_the_worst_ratio_is_the_largest() {
        let paper = paper_value("case1_multistep", ControllerKind::Anpid).unwrap();
        let cell = Cell {
            x: AxisMetrics {
                ma: paper[0] * 0.5,
                rms: paper[1],
            },
            y: AxisMetrics {
                ma: paper[2] * 2.0,
                rms: paper[3] * 0.25,
            },
        };
        let against = AgainstPaper::of([("case1_multistep", &cell), ("not_in_the_paper", &cell)]);
        assert_eq!((against.cells_below, against.cells), (2, 4));
        assert_eq!(against.worst_ratio, 2.0);
    }
}
