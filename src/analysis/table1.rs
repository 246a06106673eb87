//! The paper's Table 1 (spec §8): 4 scenarios × 3 controllers, our metrics beside the paper's,
//! and the ranking anPID < aPID < cPID on every case, axis and metric.
//!
//! The same machinery compares any controllers — the other built-ins, or yours through
//! [`Contender::custom`] — as extra rows on the same scenarios ([`Comparison`]). The ranking
//! check stays about the paper's three.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::Serialize;

use crate::config::{Config, ConfigError, TABLE1_SCENARIOS};
use crate::model::control::{Controller, ControllerKind};
use crate::model::metrics::{AxisMetrics, TrackingMetrics};
use crate::sim::{self, SimError};

/// The paper's values: (X MA, X RMS, Y MA, Y RMS) in metres, over 20–25 s.
pub fn paper_value(scenario: &str, controller: ControllerKind) -> Option<[f64; 4]> {
    use ControllerKind::*;
    let row = match (scenario, controller) {
        ("case1_multistep", Cpid) => [0.0045, 0.0023, 0.0036, 0.0021],
        ("case1_multistep", Apid) => [0.0019, 9.36e-4, 0.0016, 7.66e-4],
        ("case1_multistep", Anpid) => [7.28e-4, 2.45e-4, 7.16e-4, 2.27e-4],
        ("case2_circle", Cpid) => [0.0423, 0.0189, 0.059, 0.0362],
        ("case2_circle", Apid) => [0.0089, 0.0046, 0.0088, 0.0059],
        ("case2_circle", Anpid) => [7.33e-4, 3.14e-4, 0.0016, 4.91e-4],
        ("case3_line", Cpid) => [0.0055, 0.0044, 0.0089, 0.0077],
        ("case3_line", Apid) => [0.0029, 0.0021, 0.0033, 0.0027],
        ("case3_line", Anpid) => [0.0013, 5.24e-4, 0.0012, 5e-4],
        ("case3_obstacle", Cpid) => [0.0048, 0.0037, 0.0072, 0.0057],
        ("case3_obstacle", Apid) => [0.0026, 0.0018, 0.0029, 0.0022],
        ("case3_obstacle", Anpid) => [8.37e-4, 3.14e-4, 0.0016, 6.9e-4],
        _ => return None,
    };
    Some(row)
}

/// One cell of the table: our metrics for one scenario and controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Cell {
    pub x: AxisMetrics,
    pub y: AxisMetrics,
}

impl Cell {
    /// (X MA, X RMS, Y MA, Y RMS), the order of the paper's columns.
    pub fn values(&self) -> [f64; 4] {
        [self.x.ma, self.x.rms, self.y.ma, self.y.rms]
    }
}

impl From<TrackingMetrics> for Cell {
    fn from(metrics: TrackingMetrics) -> Self {
        Self {
            x: metrics.x,
            y: metrics.y,
        }
    }
}

/// Builds your controller for one scenario's configuration.
pub type ControllerFactory = dyn Fn(&Config) -> Box<dyn Controller> + Send + Sync;

/// One row name of a comparison: a built-in controller, or yours.
#[derive(Clone)]
pub enum Contender {
    Builtin(ControllerKind),
    Custom {
        name: String,
        build: Arc<ControllerFactory>,
    },
}

impl Contender {
    /// Your controller under `name`, built by `build` (e.g. `MyController::new`) from each
    /// scenario's configuration.
    pub fn custom<C: Controller + 'static>(
        name: impl Into<String>,
        build: impl Fn(&Config) -> C + Send + Sync + 'static,
    ) -> Self {
        Self::Custom {
            name: name.into(),
            build: Arc::new(move |config: &Config| -> Box<dyn Controller> {
                Box::new(build(config))
            }),
        }
    }

    pub fn name(&self) -> &str {
        match self {
            Self::Builtin(kind) => kind.name(),
            Self::Custom { name, .. } => name,
        }
    }

    fn kind(&self) -> Option<ControllerKind> {
        match self {
            Self::Builtin(kind) => Some(*kind),
            Self::Custom { .. } => None,
        }
    }

    fn build(&self, config: &Config) -> Box<dyn Controller> {
        match self {
            Self::Builtin(kind) => crate::config::builtin::kind_from_config(*kind, config),
            Self::Custom { build, .. } => build(config),
        }
    }
}

/// Two contenders are the same controller when they have the same name (a comparison keys
/// its rows by name).
impl PartialEq for Contender {
    fn eq(&self, other: &Self) -> bool {
        self.kind() == other.kind() && self.name() == other.name()
    }
}

impl std::fmt::Debug for Contender {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Contender({})", self.name())
    }
}

impl From<ControllerKind> for Contender {
    fn from(kind: ControllerKind) -> Self {
        Self::Builtin(kind)
    }
}

/// The whole table, keyed by scenario then controller name.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table1 {
    pub cases: BTreeMap<String, BTreeMap<String, Cell>>,
    /// Scenarios in the order they were run (the rows' order when rendered).
    #[serde(skip)]
    pub scenarios: Vec<String>,
    /// Controller names in the order they were asked for.
    #[serde(skip)]
    pub controllers: Vec<String>,
}

/// A ranking comparison that failed: `better` was not strictly below `worse`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RankingViolation {
    pub scenario: String,
    pub column: &'static str,
    pub better: ControllerKind,
    pub worse: ControllerKind,
    pub better_value: f64,
    pub worse_value: f64,
}

/// Why the table could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum Table1Error {
    #[error("scenario {scenario}")]
    Config {
        scenario: String,
        source: ConfigError,
    },
    #[error("{scenario} with {controller}")]
    Sim {
        scenario: String,
        controller: String,
        source: SimError,
    },
    #[error("{scenario} with {controller}: the run is shorter than the metric window")]
    EmptyWindow {
        scenario: String,
        controller: String,
    },
    #[error("controller `{0}` is listed twice")]
    DuplicateController(String),
    #[error("no controller to compare")]
    NoController,
}

pub const COLUMNS: [&str; 4] = ["x.ma", "x.rms", "y.ma", "y.rms"];

/// The ranking pairs (better, worse) of the paper's three.
const RANKING_PAIRS: [(ControllerKind, ControllerKind); 3] = [
    (ControllerKind::Anpid, ControllerKind::Apid),
    (ControllerKind::Apid, ControllerKind::Cpid),
    (ControllerKind::Anpid, ControllerKind::Cpid),
];

/// A table-style comparison: controllers × scenarios, each cell a whole in-process run of the
/// scenario's built-in configuration with the overrides applied in order.
///
/// ```no_run
/// use anpid::analysis::table1::{Comparison, Contender};
/// # fn build(config: &anpid::config::Config) -> anpid::model::control::ComputedTorque { unimplemented!() }
/// let table = Comparison::paper()
///     .with(Contender::custom("mine", build))
///     .run()?;
/// print!("{}", table.render());
/// # Ok::<(), anpid::analysis::table1::Table1Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Comparison {
    pub controllers: Vec<Contender>,
    pub scenarios: Vec<String>,
    /// `section.key=value` applied to every scenario's configuration (`--set`).
    pub overrides: Vec<String>,
    pub threads: usize,
}

impl Comparison {
    /// The paper's three on the four scenarios, on every CPU.
    pub fn paper() -> Self {
        Self::of(ControllerKind::PAPER.map(Contender::from))
    }

    /// These controllers on the four scenarios, on every CPU.
    pub fn of(controllers: impl IntoIterator<Item = Contender>) -> Self {
        Self {
            controllers: controllers.into_iter().collect(),
            scenarios: TABLE1_SCENARIOS.map(str::to_owned).to_vec(),
            overrides: Vec::new(),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }

    /// One more controller.
    pub fn with(mut self, contender: impl Into<Contender>) -> Self {
        self.controllers.push(contender.into());
        self
    }

    /// Resolves every configuration first (a bad override fails before anything runs), then
    /// runs the cells spread over `threads` worker threads.
    pub fn run(&self) -> Result<Table1, Table1Error> {
        if self.controllers.is_empty() {
            return Err(Table1Error::NoController);
        }
        for (index, contender) in self.controllers.iter().enumerate() {
            if self.controllers[..index]
                .iter()
                .any(|earlier| earlier.name() == contender.name())
            {
                return Err(Table1Error::DuplicateController(
                    contender.name().to_owned(),
                ));
            }
        }
        let configs = self
            .scenarios
            .iter()
            .map(|scenario| self.config(scenario))
            .collect::<Result<Vec<_>, _>>()?;
        let jobs: Vec<(usize, &Contender)> = (0..configs.len())
            .flat_map(|scenario| self.controllers.iter().map(move |c| (scenario, c)))
            .collect();
        let threads = self.threads.clamp(1, jobs.len());
        let results: Vec<Result<Cell, Table1Error>> = std::thread::scope(|scope| {
            let workers: Vec<_> = (0..threads)
                .map(|worker| {
                    let (jobs, configs) = (&jobs, &configs);
                    scope.spawn(move || {
                        jobs.iter()
                            .enumerate()
                            .filter(|(index, _)| index % threads == worker)
                            .map(|(index, (scenario, contender))| {
                                (index, run_cell(&configs[*scenario], contender))
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            let mut ordered: Vec<(usize, Result<Cell, Table1Error>)> = workers
                .into_iter()
                .flat_map(|worker| worker.join().expect("table1 worker panicked"))
                .collect();
            ordered.sort_by_key(|(index, _)| *index);
            ordered.into_iter().map(|(_, result)| result).collect()
        });
        let mut cases: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
        for ((scenario, contender), result) in jobs.iter().zip(results) {
            cases
                .entry(self.scenarios[*scenario].clone())
                .or_default()
                .insert(contender.name().to_owned(), result?);
        }
        Ok(Table1 {
            cases,
            scenarios: self.scenarios.clone(),
            controllers: self
                .controllers
                .iter()
                .map(|c| c.name().to_owned())
                .collect(),
        })
    }

    fn config(&self, scenario: &str) -> Result<Config, Table1Error> {
        Config::builtin_with(scenario, &self.overrides).map_err(|source| Table1Error::Config {
            scenario: scenario.to_owned(),
            source,
        })
    }
}

fn run_cell(config: &Config, contender: &Contender) -> Result<Cell, Table1Error> {
    let mut config = config.clone();
    if let Some(kind) = contender.kind() {
        config.run.controller = kind;
    }
    let scenario = || config.run.scenario.clone();
    let controller = contender.build(&config);
    let outcome = sim::run_custom(&config, controller).map_err(|source| Table1Error::Sim {
        scenario: scenario(),
        controller: contender.name().to_owned(),
        source,
    })?;
    outcome
        .tracking
        .map(Cell::from)
        .ok_or_else(|| Table1Error::EmptyWindow {
            scenario: scenario(),
            controller: contender.name().to_owned(),
        })
}

impl Table1 {
    /// The paper's 12 simulations, spread over `threads` worker threads.
    pub fn compute(threads: usize) -> Result<Self, Table1Error> {
        Comparison {
            threads,
            ..Comparison::paper()
        }
        .run()
    }

    pub fn cell(&self, scenario: &str, controller: ControllerKind) -> Option<&Cell> {
        self.cell_named(scenario, controller.name())
    }

    pub fn cell_named(&self, scenario: &str, controller: &str) -> Option<&Cell> {
        self.cases.get(scenario)?.get(controller)
    }

    /// Whether the table holds the paper's three on every one of its scenarios, so that the
    /// ranking can be checked in full.
    pub fn has_paper_rows(&self) -> bool {
        self.scenarios.iter().all(|scenario| {
            ControllerKind::PAPER
                .iter()
                .all(|kind| self.cell(scenario, *kind).is_some())
        })
    }

    /// Every failed comparison of anPID < aPID < cPID among the cells present (48 in all when
    /// the paper's three ran on the four scenarios).
    pub fn ranking_violations(&self) -> Vec<RankingViolation> {
        let mut violations = Vec::new();
        for scenario in &self.scenarios {
            for (better, worse) in RANKING_PAIRS {
                let (Some(b), Some(w)) = (self.cell(scenario, better), self.cell(scenario, worse))
                else {
                    continue;
                };
                for (column, (bv, wv)) in COLUMNS.iter().zip(b.values().into_iter().zip(w.values()))
                {
                    if bv.partial_cmp(&wv) != Some(std::cmp::Ordering::Less) {
                        violations.push(RankingViolation {
                            scenario: scenario.clone(),
                            column,
                            better,
                            worse,
                            better_value: bv,
                            worse_value: wv,
                        });
                    }
                }
            }
        }
        violations
    }

    /// Number of comparisons the ranking made: per scenario, 4 columns for each pair of the
    /// paper's three that is present (48 for the paper's table).
    pub fn comparisons(&self) -> usize {
        self.scenarios
            .iter()
            .map(|scenario| {
                RANKING_PAIRS
                    .iter()
                    .filter(|(b, w)| {
                        self.cell(scenario, *b).is_some() && self.cell(scenario, *w).is_some()
                    })
                    .count()
                    * COLUMNS.len()
            })
            .sum()
    }

    /// Number of simulations behind the table.
    pub fn simulations(&self) -> usize {
        self.cases.values().map(BTreeMap::len).sum()
    }

    /// The table as text, ours beside the paper's in each cell ("—" where the paper has none).
    pub fn render(&self) -> String {
        let width = self
            .controllers
            .iter()
            .map(String::len)
            .max()
            .unwrap_or(0)
            .max(6);
        let mut out = String::new();
        out.push_str(&format!(
            "{:<16} {:<width$} {:>21} {:>21} {:>21} {:>21}\n",
            "case",
            "ctrl",
            "X MA  ours / paper",
            "X RMS  ours / paper",
            "Y MA  ours / paper",
            "Y RMS  ours / paper"
        ));
        for scenario in &self.scenarios {
            for name in &self.controllers {
                let Some(cell) = self.cell_named(scenario, name) else {
                    continue;
                };
                let paper = name
                    .parse::<ControllerKind>()
                    .ok()
                    .and_then(|kind| paper_value(scenario, kind));
                out.push_str(&format!("{scenario:<16} {name:<width$}"));
                for (column, ours) in cell.values().iter().enumerate() {
                    let theirs =
                        paper.map_or("—".to_owned(), |row| format!("{:.2e}", row[column]));
                    out.push_str(&format!(" {:>10} / {:<8}", format!("{ours:.3e}"), theirs));
                }
                out.push('\n');
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_and_controller_has_a_paper_value() {
        for scenario in TABLE1_SCENARIOS {
            for kind in ControllerKind::PAPER {
                assert!(paper_value(scenario, kind).is_some());
            }
            assert!(paper_value(scenario, ControllerKind::AnpidPlus).is_none());
        }
        assert!(paper_value("case9", ControllerKind::Cpid).is_none());
    }

    #[test]
    fn a_bad_override_or_list_fails_before_anything_runs() {
        let mut comparison = Comparison::paper();
        comparison.overrides = vec!["arm.m2=-1".into()];
        let error = comparison.run().unwrap_err();
        assert!(matches!(error, Table1Error::Config { .. }), "{error}");
        let twice = Comparison::paper()
            .with(ControllerKind::Cpid)
            .run()
            .unwrap_err();
        assert!(matches!(twice, Table1Error::DuplicateController(ref n) if n == "cpid"));
        assert!(matches!(
            Comparison::of([]).run().unwrap_err(),
            Table1Error::NoController
        ));
    }
}
