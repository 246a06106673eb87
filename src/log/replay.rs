//! Offline checks of a log against the code: re-running the controller on the logged states
//! ([`replay_commands`]), re-running the closed loop on the logged timeline through the timing
//! machine ([`resimulate`]), and the same loop with a changed configuration ([`what_if`]).
//!
//! Both checks compare `f64::to_bits`: the core is deterministic, so any difference means the
//! code, the configuration or the log changed.

use serde::Serialize;

use super::verify::LoggedTimeline;
use super::{LogContents, LoggedCommandOutput};
use crate::config::{Config, ConfigError};
use crate::control::signals::SIGNALS;
use crate::cycle::ControllerSide;
use crate::metrics::TrackingMetrics;
use crate::sim::{self, CycleRecord, ObserverError, SimEnd, SimError};

/// A compared value's name: `t`, or `tau[1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    Named(&'static str),
    /// A 2-vector's element.
    Signal(&'static str, usize),
}

impl std::fmt::Display for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Named(name) => f.write_str(name),
            Self::Signal(name, axis) => write!(f, "{name}[{axis}]"),
        }
    }
}

impl Serialize for Field {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

/// The first value that differs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mismatch {
    pub cycle: u64,
    /// e.g. `tau[1]`.
    pub field: Field,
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
    /// The comparison could not go past this cycle (a lost state or timing record).
    pub stopped_at: Option<u64>,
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
    pairs: impl IntoIterator<Item = (Field, f64, f64)> + 'a,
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

/// Rebuilds the controller from the logged configuration and feeds it every logged plant state
/// in cycle order, as the controller process saw them: every state, late or not, so a lost
/// *command* record does not break the comparison after it. Each recomputed command, as the
/// controller would have published it (a non-finite τ becomes a flagged zero), is compared
/// with the logged one bit for bit, signal by signal (τ first), flags included. A lost *state*
/// record ends the comparison there: the controller's state beyond it is unknown.
pub fn replay_commands(log: &LogContents) -> ComparisonReport {
    let mut controller = ControllerSide::new(&log.config);
    let mut report = ComparisonReport::new();
    let mut commands = log.commands.iter().peekable();
    for (expected, state) in (0u64..).zip(&log.states) {
        let k = state.sample.cycle;
        if k != expected {
            report.stopped_at = Some(expected);
            break;
        }
        let published = LoggedCommandOutput::published(&controller.step(&state.sample));
        while commands.next_if(|c| c.cycle < k).is_some() {}
        let Some(logged) = commands.next_if(|c| c.cycle == k) else {
            continue;
        };
        report.compare_command(k, &logged_output(logged), &published);
    }
    report
}

/// A logged command as the controller published it.
pub fn logged_output(logged: &super::LoggedCommand) -> LoggedCommandOutput {
    LoggedCommandOutput {
        output: logged.output,
        flags: logged.flags,
    }
}

impl ComparisonReport {
    /// An empty comparison.
    pub fn new() -> Self {
        Self {
            compared: 0,
            mismatched_cycles: 0,
            first_mismatch: None,
            stopped_at: None,
        }
    }

    /// Compares cycle `k`'s logged command with the recomputed one bit for bit: every signal
    /// (τ first), t, and the flags.
    pub fn compare_command(
        &mut self,
        k: u64,
        logged: &LoggedCommandOutput,
        recomputed: &LoggedCommandOutput,
    ) {
        let flags = [(
            Field::Named("flags"),
            f64::from(logged.flags),
            f64::from(recomputed.flags),
        )];
        let signals = logged
            .output
            .signals()
            .into_iter()
            .zip(recomputed.output.signals())
            .zip(SIGNALS)
            .flat_map(|((a, b), name)| {
                [
                    (Field::Signal(name, 0), a[0], b[0]),
                    (Field::Signal(name, 1), a[1], b[1]),
                ]
            });
        let time = [(Field::Named("t"), logged.output.t, recomputed.output.t)];
        self.record(k, &mut differing(k, signals.chain(time).chain(flags)));
    }
}

impl Default for ComparisonReport {
    fn default() -> Self {
        Self::new()
    }
}

/// A log whose torques came from a foreign controller, given to a tool that would recompute
/// them with a built-in one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{path}: its torques came from the external controller `{command}` (run.controller_cmd), not from the built-in `{controller}`, so {tool} with the built-in controller would check nothing of that run; {remedy}"
)]
pub struct ExternalControllerLog {
    pub path: String,
    pub command: String,
    pub controller: String,
    pub tool: &'static str,
    pub remedy: &'static str,
}

/// How an offline tool was told to produce the torques of a log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControllerChoice {
    /// Nothing said: the log's own controller.
    Logged,
    /// A built-in controller named explicitly (`--controller KIND`).
    Builtin,
    /// A foreign controller (`--controller-cmd CMD`).
    External,
}

/// The check every offline tool that recomputes torques (`replay`, `replay --resim`, `sim
/// --latency trace:`, `budget`) makes first: a log of a foreign controller
/// (`run.controller_cmd` set) is refused unless the user named the controller to use —
/// `--controller-cmd` or a built-in one explicitly. `remedy` is the tool's sentence on what to
/// give instead.
pub fn check_controller_source(
    log: &LogContents,
    tool: &'static str,
    choice: ControllerChoice,
    remedy: &'static str,
) -> Result<(), ExternalControllerLog> {
    match (&log.config.run.controller_cmd, choice) {
        (Some(command), ControllerChoice::Logged) => Err(ExternalControllerLog {
            path: log.path.display().to_string(),
            command: command.clone(),
            controller: log.config.run.controller.to_string(),
            tool,
            remedy,
        }),
        _ => Ok(()),
    }
}

/// Why a re-simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum ResimError {
    #[error("the configuration with the what-if changes is not valid")]
    Config(#[from] ConfigError),
    #[error("the re-simulation failed")]
    Sim(#[from] SimError),
    #[error(
        "the log was written by physics version {logged} and this build is version {current}: \
         a re-simulation cannot be bit-exact (command replay, `anpid replay LOG`, still is)"
    )]
    PhysicsVersion { logged: u32, current: u32 },
}

/// The physics version recorded in the log's `build` metadata (1 for logs from before it was
/// recorded).
pub fn logged_physics_version(log: &LogContents) -> u32 {
    log.metadata
        .get(super::metadata::BUILD)
        .and_then(|build| build.get("physics_version"))
        .and_then(|version| version.parse().ok())
        .unwrap_or(1)
}

/// Re-runs the closed loop in-process with the logged configuration on the logged timeline:
/// every tick, wake-up, receive stamp and end of wait as the plant recorded them, through the
/// timing machine, which re-derives every verdict and fallback. Compares the logged plant
/// trajectory (q, dq at every tick, and the torque in force at the end of every sample) bit
/// for bit. It stops where the logged timeline does (the end of the log or a gap).
pub fn resimulate(log: &LogContents) -> Result<ComparisonReport, ResimError> {
    let logged = logged_physics_version(log);
    if logged != crate::arm::PHYSICS_VERSION {
        return Err(ResimError::PhysicsVersion {
            logged,
            current: crate::arm::PHYSICS_VERSION,
        });
    }
    let states = &log.states;
    let mut report = ComparisonReport {
        compared: 0,
        mismatched_cycles: 0,
        first_mismatch: None,
        stopped_at: None,
    };
    let mut next_logged = 0usize;
    let mut observer = |record: &CycleRecord<'_>| -> Result<(), ObserverError> {
        let k = record.sample.cycle;
        while next_logged < states.len() && states[next_logged].sample.cycle < k {
            next_logged += 1;
        }
        if let Some(logged) = states.get(next_logged).filter(|s| s.sample.cycle == k) {
            let (ls, rs) = (&logged.sample, record.sample);
            let (la, ra) = (logged.actuation.applied(), record.actuation.applied());
            let pairs = [
                (Field::Signal("q", 0), ls.q[0], rs.q[0]),
                (Field::Signal("q", 1), ls.q[1], rs.q[1]),
                (Field::Signal("dq", 0), ls.dq[0], rs.dq[0]),
                (Field::Signal("dq", 1), ls.dq[1], rs.dq[1]),
                (Field::Named("t"), ls.t, rs.t),
                (Field::Signal("applied_torque", 0), la[0], ra[0]),
                (Field::Signal("applied_torque", 1), la[1], ra[1]),
            ];
            report.record(k, &mut differing(k, pairs));
        }
        Ok(())
    };
    let outcome = sim::run_on(&log.config, &mut LoggedTimeline::new(log), &mut observer)?;
    if let SimEnd::TimelineEnded { cycle } = outcome.end
        && cycle < log.config.cycles()
    {
        report.stopped_at = Some(cycle);
    }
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
