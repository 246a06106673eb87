//! Offline checks of a log against the code: re-running the controller on the logged states
//! ([`replay_commands`]), re-running the closed loop with the logged fallback decisions
//! ([`resimulate`]), and the same loop with a changed configuration ([`what_if`]).
//!
//! Both checks compare `f64::to_bits`: the core is deterministic, so any difference means the
//! code, the configuration or the log changed.

use serde::Serialize;

use super::LogContents;
use crate::config::{Config, ConfigError};
use crate::control::ControllerOutput;
use crate::cycle::{ControllerSide, TorqueSource};
use crate::metrics::TrackingMetrics;
use crate::sim::{self, SimError};

/// The first value that differs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mismatch {
    pub cycle: u64,
    /// e.g. `tau[1]`.
    pub field: &'static str,
    pub logged: f64,
    pub recomputed: f64,
}

/// The outcome of a bit-for-bit comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ComparisonReport {
    /// Cycles compared.
    pub compared: u64,
    /// Cycles with at least one differing value.
    pub mismatched_cycles: u64,
    pub first_mismatch: Option<Mismatch>,
}

impl ComparisonReport {
    pub fn is_exact(&self) -> bool {
        self.mismatched_cycles == 0
    }

    fn record(&mut self, cycle: u64, differences: &mut impl Iterator<Item = Mismatch>) {
        self.compared += 1;
        if let Some(first) = differences.next() {
            self.mismatched_cycles += 1;
            if self.first_mismatch.is_none() {
                self.first_mismatch = Some(Mismatch { cycle, ..first });
            }
        }
    }
}

fn differing<'a>(
    cycle: u64,
    pairs: impl IntoIterator<Item = (&'static str, f64, f64)> + 'a,
) -> impl Iterator<Item = Mismatch> + 'a {
    pairs
        .into_iter()
        .filter(|(_, logged, recomputed)| logged.to_bits() != recomputed.to_bits())
        .map(move |(field, logged, recomputed)| Mismatch {
            cycle,
            field,
            logged,
            recomputed,
        })
}

/// Every value of a controller output, named, τ first (it is what the plant consumed).
fn output_fields(o: &ControllerOutput) -> [(&'static str, f64); 30] {
    [
        ("tau[0]", o.tau.x),
        ("tau[1]", o.tau.y),
        ("t", o.t),
        ("x[0]", o.x.x),
        ("x[1]", o.x.y),
        ("dx[0]", o.dx.x),
        ("dx[1]", o.dx.y),
        ("x_d[0]", o.x_d.x),
        ("x_d[1]", o.x_d.y),
        ("dx_d[0]", o.dx_d.x),
        ("dx_d[1]", o.dx_d.y),
        ("e[0]", o.e.x),
        ("e[1]", o.e.y),
        ("de[0]", o.de.x),
        ("de[1]", o.de.y),
        ("ev[0]", o.ev.x),
        ("ev[1]", o.ev.y),
        ("k0[0]", o.k0.x),
        ("k0[1]", o.k0.y),
        ("kp[0]", o.gains[0].kp),
        ("kp[1]", o.gains[1].kp),
        ("kd[0]", o.gains[0].kd),
        ("kd[1]", o.gains[1].kd),
        ("ki[0]", o.gains[0].ki),
        ("ki[1]", o.gains[1].ki),
        ("u_pid[0]", o.u_pid.x),
        ("u_pid[1]", o.u_pid.y),
        ("u_nn[0]", o.u_nn.x),
        ("u_nn[1]", o.u_nn.y),
        // The last slot repeats τ so that the array length stays fixed and obvious.
        ("tau[0]", o.tau.x),
    ]
}

/// Rebuilds the controller from the logged configuration, feeds it every logged plant state
/// that has a logged command, in cycle order, and compares each recomputed output (τ first)
/// with the logged one bit for bit. The controller computes a command for every state it
/// receives, so deadline misses do not break the comparison.
pub fn replay_commands(log: &LogContents) -> ComparisonReport {
    let mut controller = ControllerSide::new(&log.config);
    let mut report = ComparisonReport {
        compared: 0,
        mismatched_cycles: 0,
        first_mismatch: None,
    };
    let mut commands = log.commands.iter().peekable();
    for state in &log.states {
        let k = state.sample.cycle;
        while commands.next_if(|c| c.cycle < k).is_some() {}
        let Some(logged) = commands.next_if(|c| c.cycle == k) else {
            continue;
        };
        let recomputed = controller.step(&state.sample);
        let logged_fields = output_fields(&logged.output);
        let recomputed_fields = output_fields(&recomputed);
        let pairs = logged_fields
            .iter()
            .zip(recomputed_fields.iter())
            .map(|(&(name, a), &(_, b))| (name, a, b));
        report.record(k, &mut differing(k, pairs));
    }
    report
}

/// Why a re-simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    #[error("the configuration with the what-if changes is not valid: {0}")]
    Config(#[from] ConfigError),
    #[error("the re-simulation failed: {0}")]
    Sim(#[from] SimError),
}

/// Re-runs the closed loop in-process with the logged configuration, applying the
/// controller's torque exactly where the logged plant did (fallbacks elsewhere), and compares
/// the logged plant trajectory (q, dq, applied torque per cycle) bit for bit.
pub fn resimulate(log: &LogContents) -> Result<ComparisonReport, ResimError> {
    let states = &log.states;
    // Cycles without a logged state apply the controller's torque: the decision is unknown
    // and the comparison skips them anyway.
    let decision = |k: u64| {
        states
            .binary_search_by_key(&k, |s| s.sample.cycle)
            .map_or(true, |i| {
                states[i].actuation.source == TorqueSource::Controller
            })
    };
    let mut report = ComparisonReport {
        compared: 0,
        mismatched_cycles: 0,
        first_mismatch: None,
    };
    let mut next_logged = 0usize;
    sim::run_with(&log.config, decision, |record| {
        let k = record.sample.cycle;
        while next_logged < states.len() && states[next_logged].sample.cycle < k {
            next_logged += 1;
        }
        if let Some(logged) = states.get(next_logged).filter(|s| s.sample.cycle == k) {
            let (ls, la) = (&logged.sample, &logged.actuation);
            let (rs, ra) = (record.sample, record.actuation);
            let pairs = [
                ("q[0]", ls.q[0], rs.q[0]),
                ("q[1]", ls.q[1], rs.q[1]),
                ("dq[0]", ls.dq[0], rs.dq[0]),
                ("dq[1]", ls.dq[1], rs.dq[1]),
                ("t", ls.t, rs.t),
                ("applied_torque[0]", la.applied[0], ra.applied[0]),
                ("applied_torque[1]", la.applied[1], ra.applied[1]),
            ];
            report.record(k, &mut differing(k, pairs));
        }
        Ok(())
    })?;
    Ok(report)
}

/// The tracking metrics of the logged run, recomputed from the logged errors e over the
/// configured window.
pub fn logged_tracking(log: &LogContents) -> Option<TrackingMetrics> {
    let mut window = sim::tracking_window(&log.config);
    for command in &log.commands {
        window.record(command.cycle, command.output.e.into());
    }
    window.result()
}

/// The logged configuration with `overrides` (`section.key=value`) applied.
pub fn changed_config(log: &LogContents, overrides: &[String]) -> Result<Config, ConfigError> {
    let origin = format!("{} (config metadata)", log.path.display());
    Config::from_text(&origin, &log.config_toml, overrides)
}

/// The closed loop re-run in-process with `config` (every torque on time): its tracking.
pub fn what_if(config: &Config) -> Result<Option<TrackingMetrics>, ResimError> {
    Ok(sim::run(config)?.tracking)
}
