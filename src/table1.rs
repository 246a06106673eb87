//! The paper's Table 1 (spec §8): 4 scenarios × 3 controllers, our metrics beside the paper's,
//! and the ranking anPID < aPID < cPID on every case, axis and metric.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::config::{Config, ConfigError, TABLE1_SCENARIOS};
use crate::control::ControllerKind;
use crate::metrics::{AxisMetrics, TrackingMetrics};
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

/// The whole table, keyed by scenario then controller name.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table1 {
    pub cases: BTreeMap<String, BTreeMap<String, Cell>>,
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
    #[error("{scenario}: {source}")]
    Config {
        scenario: String,
        source: ConfigError,
    },
    #[error("{scenario} with {controller}: {source}")]
    Sim {
        scenario: String,
        controller: ControllerKind,
        source: SimError,
    },
    #[error("{scenario} with {controller}: the run is shorter than the metric window")]
    EmptyWindow {
        scenario: String,
        controller: ControllerKind,
    },
}

pub const COLUMNS: [&str; 4] = ["x.ma", "x.rms", "y.ma", "y.rms"];

fn run_cell(scenario: &str, controller: ControllerKind) -> Result<Cell, Table1Error> {
    let mut config = Config::builtin(scenario).map_err(|source| Table1Error::Config {
        scenario: scenario.to_owned(),
        source,
    })?;
    config.run.controller = controller;
    let outcome = sim::run(&config).map_err(|source| Table1Error::Sim {
        scenario: scenario.to_owned(),
        controller,
        source,
    })?;
    outcome
        .tracking
        .map(Cell::from)
        .ok_or_else(|| Table1Error::EmptyWindow {
            scenario: scenario.to_owned(),
            controller,
        })
}

impl Table1 {
    /// Runs the 12 simulations, spread over `threads` worker threads.
    pub fn compute(threads: usize) -> Result<Self, Table1Error> {
        let jobs: Vec<(&str, ControllerKind)> = TABLE1_SCENARIOS
            .iter()
            .flat_map(|scenario| ControllerKind::ALL.map(|kind| (*scenario, kind)))
            .collect();
        let threads = threads.clamp(1, jobs.len());
        let results: Vec<Result<Cell, Table1Error>> = std::thread::scope(|scope| {
            let workers: Vec<_> = (0..threads)
                .map(|worker| {
                    let jobs = &jobs;
                    scope.spawn(move || {
                        jobs.iter()
                            .enumerate()
                            .filter(|(index, _)| index % threads == worker)
                            .map(|(index, (scenario, kind))| (index, run_cell(scenario, *kind)))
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
        for ((scenario, kind), result) in jobs.iter().zip(results) {
            cases
                .entry((*scenario).to_owned())
                .or_default()
                .insert(kind.name().to_owned(), result?);
        }
        Ok(Self { cases })
    }

    pub fn cell(&self, scenario: &str, controller: ControllerKind) -> Option<&Cell> {
        self.cases.get(scenario)?.get(controller.name())
    }

    /// Every failed comparison of anPID < aPID < cPID (48 comparisons in all).
    pub fn ranking_violations(&self) -> Vec<RankingViolation> {
        use ControllerKind::*;
        let mut violations = Vec::new();
        for scenario in TABLE1_SCENARIOS {
            for (better, worse) in [(Anpid, Apid), (Apid, Cpid), (Anpid, Cpid)] {
                let (Some(b), Some(w)) = (self.cell(scenario, better), self.cell(scenario, worse))
                else {
                    continue;
                };
                for (column, (bv, wv)) in COLUMNS.iter().zip(b.values().into_iter().zip(w.values()))
                {
                    if bv.partial_cmp(&wv) != Some(std::cmp::Ordering::Less) {
                        violations.push(RankingViolation {
                            scenario: scenario.to_owned(),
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

    /// Number of comparisons the ranking makes: 4 cases × 4 columns × 3 controller pairs.
    pub fn comparisons(&self) -> usize {
        TABLE1_SCENARIOS.len() * COLUMNS.len() * ControllerKind::ALL.len()
    }

    /// The table as text, ours beside the paper's in each cell.
    pub fn render(&self) -> String {
        let mut out = String::new();
        out.push_str(&format!(
            "{:<16} {:<6} {:>21} {:>21} {:>21} {:>21}\n",
            "case",
            "ctrl",
            "X MA  ours / paper",
            "X RMS  ours / paper",
            "Y MA  ours / paper",
            "Y RMS  ours / paper"
        ));
        for scenario in TABLE1_SCENARIOS {
            for kind in ControllerKind::ALL {
                let Some(cell) = self.cell(scenario, kind) else {
                    continue;
                };
                let paper = paper_value(scenario, kind).unwrap_or([f64::NAN; 4]);
                out.push_str(&format!("{scenario:<16} {:<6}", kind.name()));
                for (ours, theirs) in cell.values().iter().zip(paper) {
                    out.push_str(&format!(
                        " {:>10} / {:<8}",
                        format!("{ours:.3e}"),
                        format!("{theirs:.2e}")
                    ));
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
            for kind in ControllerKind::ALL {
                assert!(paper_value(scenario, kind).is_some());
            }
        }
        assert!(paper_value("case9", ControllerKind::Cpid).is_none());
    }
}
