//! Offline checks of a log against the code: re-running the controller on the logged states
//! ([`replay_commands`]), re-running the closed loop on the logged timeline through the timing
//! machine ([`resimulate`]), and the same loop with a changed configuration ([`what_if`]).
//!
//! Both checks compare `f64::to_bits`: the core is deterministic, so any difference means the
//! code, the configuration or the log changed.

use serde::Serialize;

use super::verify::LoggedTimeline;
use super::{CycleRange, LogReadError, LogStream, LoggedCommandOutput, LoggedSnapshot, topic};
use crate::config::{Config, ConfigError};
use crate::control::signals::SIGNALS;
use crate::cycle::ControllerSide;
use crate::metrics::TrackingMetrics;
use crate::sim::{self, CycleRecord, LoopController, ObserverError, ResumePoint, SimEnd, SimError};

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
    /// Where the re-run started: the controller snapshot at or before the slice's first cycle
    /// (0: from the start of the run).
    pub started_at: u64,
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

/// A `--from-cycle/--to-cycle` pair that does not name a slice of the log.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SliceError {
    #[error("--from-cycle {from} is after --to-cycle {to}: a slice runs from A to B with A <= B")]
    Reversed { from: u64, to: u64 },
    #[error("{which} {cycle} is beyond the log, whose last cycle is {last}")]
    BeyondLog {
        which: &'static str,
        cycle: u64,
        last: u64,
    },
    #[error("the log holds no cycle, so it has no slice")]
    Empty,
}

/// The slice `from..=to` of the log (either end open), checked against the cycles it holds.
pub fn slice(
    stream: &mut LogStream,
    from: Option<u64>,
    to: Option<u64>,
) -> Result<CycleRange, SliceErrorOrRead> {
    if from.is_none() && to.is_none() {
        return Ok(CycleRange::ALL);
    }
    if let (Some(from), Some(to)) = (from, to)
        && from > to
    {
        return Err(SliceError::Reversed { from, to }.into());
    }
    let last = stream.last_cycle()?.ok_or(SliceError::Empty)?;
    for (which, cycle) in [("--from-cycle", from), ("--to-cycle", to)] {
        if let Some(cycle) = cycle
            && cycle > last
        {
            return Err(SliceError::BeyondLog { which, cycle, last }.into());
        }
    }
    Ok(CycleRange {
        first: from.unwrap_or(0),
        last: to.unwrap_or(u64::MAX),
    })
}

/// Why a slice could not be taken: bad arguments, or the log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum SliceErrorOrRead {
    #[error(transparent)]
    Slice(#[from] SliceError),
    #[error(transparent)]
    Read(#[from] LogReadError),
}

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error(
        "the controller snapshot of cycle {cycle} was written by `{logged}`, the log's controller is `{current}`"
    )]
    SnapshotController {
        cycle: u64,
        logged: String,
        current: String,
    },
    #[error(
        "the log was written by controller version {logged}, and `{controller}` in this build \
         (controller version {current}) does not compute as that version does: its torques \
         cannot be reproduced bit for bit (re-run the scenario with this build to get a log it \
         replays)"
    )]
    ControllerVersion {
        controller: &'static str,
        logged: String,
        current: u32,
    },
    #[error(
        "the log was written by controller version {logged}, newer than this build's \
         {current}: its torques can be reproduced only by a build of that version or later"
    )]
    NewerControllerVersion { logged: u32, current: u32 },
    #[error("the controller snapshot of cycle {cycle} does not fit the controller")]
    SnapshotShape {
        cycle: u64,
        #[source]
        source: crate::control::SnapshotLengthError,
    },
}

/// How many snapshot intervals back a sliced replay looks for a snapshot before it starts
/// from cycle 0 instead.
const SNAPSHOT_SEARCH: u64 = 8;

/// The controller snapshot at or before `cycle`: the log's snapshots lie on multiples of
/// `log.snapshot_interval_s`. None: the log has none before it (start from cycle 0).
pub fn snapshot_at_or_before(
    stream: &mut LogStream,
    cycle: u64,
) -> Result<Option<LoggedSnapshot>, LogReadError> {
    if cycle == 0 || stream.channel_messages(topic::CONTROLLER_SNAPSHOT) == 0 {
        return Ok(None);
    }
    let every = stream.config.snapshot_every_cycles();
    let mut candidate = cycle / every * every;
    for _ in 0..SNAPSHOT_SEARCH {
        if candidate == 0 {
            return Ok(None);
        }
        for group in stream.records(CycleRange {
            first: candidate,
            last: candidate,
        }) {
            if let Some(snapshot) = group?.snapshot {
                return Ok(Some(snapshot));
            }
        }
        candidate -= every;
    }
    Ok(None)
}

/// A version recorded in the log's `build` metadata under `key` (1 for logs from before it was
/// recorded): its number, if it is one, and how to show it in a message (a value that is not a
/// number quoted, and cut short).
pub fn logged_build_version(stream: &LogStream, key: &str) -> (String, Option<u32>) {
    let Some(text) = stream
        .metadata
        .get(super::metadata::BUILD)
        .and_then(|build| build.get(key))
    else {
        return ("1".to_owned(), Some(1));
    };
    match text.parse() {
        Ok(number) => (text.clone(), Some(number)),
        Err(_) => (
            format!("{:?}", text.chars().take(40).collect::<String>()),
            None,
        ),
    }
}

/// A replay reproduces the log's built-in controller bit for bit only with the arithmetic that
/// wrote the log (see [`crate::control::CONTROLLER_VERSION`]).
pub fn check_controller_version(stream: &LogStream) -> Result<(), ReplayError> {
    let (logged, number) = logged_build_version(stream, "controller_version");
    let current = crate::control::CONTROLLER_VERSION;
    let kind = stream.config.run.controller;
    if let Some(logged) = number.filter(|&logged| logged > current) {
        return Err(ReplayError::NewerControllerVersion { logged, current });
    }
    if !number.is_some_and(|logged| (kind.arithmetic_changed_in()..=current).contains(&logged)) {
        return Err(ReplayError::ControllerVersion {
            controller: kind.name(),
            logged,
            current,
        });
    }
    Ok(())
}

/// The log's controller, restored from the snapshot at or before `range.first`; and the cycle
/// it starts at.
fn controller_for(
    stream: &mut LogStream,
    range: CycleRange,
) -> Result<(ControllerSide, u64), ReplayError> {
    check_controller_version(stream)?;
    let mut controller = ControllerSide::new(&stream.config);
    let Some(snapshot) = snapshot_at_or_before(stream, range.first)? else {
        return Ok((controller, 0));
    };
    let current = stream.config.run.controller.to_string();
    if snapshot.controller != current {
        return Err(ReplayError::SnapshotController {
            cycle: snapshot.cycle,
            logged: snapshot.controller,
            current,
        });
    }
    controller
        .restore(&snapshot.state)
        .map_err(|source| ReplayError::SnapshotShape {
            cycle: snapshot.cycle,
            source,
        })?;
    Ok((controller, snapshot.cycle))
}

/// Rebuilds the controller from the logged configuration and feeds it every logged plant state
/// in cycle order, as the controller process saw them: every state, late or not, so a lost
/// *command* record does not break the comparison after it. Each recomputed command, as the
/// controller would have published it (a non-finite τ becomes a flagged zero), is compared
/// with the logged one bit for bit, signal by signal (τ first), flags included. A lost *state*
/// record ends the comparison there: the controller's state beyond it is unknown.
///
/// A slice starts at the controller snapshot at or before its first cycle and compares the
/// cycles of the slice; the log is streamed, only the chunks from the snapshot on are read.
pub fn replay_commands(
    stream: &mut LogStream,
    range: CycleRange,
) -> Result<ComparisonReport, ReplayError> {
    let (mut controller, start) = controller_for(stream, range)?;
    let mut report = ComparisonReport {
        started_at: start,
        ..ComparisonReport::new()
    };
    let mut expected = start;
    for group in stream.records(CycleRange {
        first: start,
        last: range.last,
    }) {
        let group = group?;
        let Some(state) = group.state else {
            continue;
        };
        let k = state.sample.cycle;
        if k != expected {
            report.stopped_at = Some(expected);
            break;
        }
        expected += 1;
        let published = LoggedCommandOutput::published(&controller.step(&state.sample));
        let Some(logged) = group.command.filter(|c| c.cycle == k) else {
            continue;
        };
        if k < range.first {
            continue;
        }
        report.compare_command(k, &logged_output(&logged), &published);
    }
    Ok(report)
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
            started_at: 0,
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
    "{path}: its torques came from the external controller `{command}` (run.controller_cmd), not from the built-in `{controller}`, so {tool} with the built-in controller would not reproduce that run; {remedy}"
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
    path: &std::path::Path,
    config: &crate::config::Config,
    tool: &'static str,
    choice: ControllerChoice,
    remedy: &'static str,
) -> Result<(), ExternalControllerLog> {
    match (&config.run.controller_cmd, choice) {
        (Some(command), ControllerChoice::Logged) => Err(ExternalControllerLog {
            path: path.display().to_string(),
            command: command.clone(),
            controller: config.run.controller.to_string(),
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
    PhysicsVersion { logged: String, current: u32 },
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error(
        "a sliced re-simulation starts at the snapshot of cycle {cycle}, but the log lacks its {what}"
    )]
    SliceStart { cycle: u64, what: &'static str },
}

/// Commands before a sliced re-simulation's first cycle kept for torques that arrive late.
const RESUME_COMMANDS: u64 = 4096;

/// Where a sliced re-simulation takes up at cycle `start`: the logged plant state and tick of
/// `start`, the miss streak and the torque in force after `start - 1`, and the commands before
/// it.
fn resume_point(stream: &mut LogStream, start: u64) -> Result<ResumePoint, ResimError> {
    let missing = |what| ResimError::SliceStart { cycle: start, what };
    let mut commands = Vec::new();
    let mut before = None;
    let mut at = None;
    for group in stream.records(CycleRange {
        first: start.saturating_sub(RESUME_COMMANDS),
        last: start,
    }) {
        let group = group?;
        if group.cycle < start {
            if let Some(command) = group.command {
                let tau: [f64; 2] = command.output.tau.into();
                let valid = command.flags == 0 && tau.iter().all(|v| v.is_finite());
                commands.push((command.cycle, tau, valid));
            }
            if group.cycle + 1 == start {
                before = group.timing.map(|t| t.verdict);
            }
        } else {
            at = Some(group);
        }
    }
    let at = at.ok_or_else(|| missing("records"))?;
    let sample = at.state.ok_or_else(|| missing("plant state"))?.sample;
    let timing = at.timing.ok_or_else(|| missing("timing record"))?;
    let before = before.ok_or_else(|| missing("timing record of the cycle before"))?;
    Ok(ResumePoint {
        sample,
        scheduled_ns: timing.stamps.scheduled_ns,
        miss_streak: before.miss_streak,
        in_force: before.switches.last(),
        commands,
        commands_from: start.saturating_sub(RESUME_COMMANDS),
    })
}

/// Re-runs the closed loop in-process with the logged configuration on the logged timeline:
/// every tick, wake-up, receive stamp and end of wait as the plant recorded them, through the
/// timing machine, which re-derives every verdict and fallback. Compares the logged plant
/// trajectory (q, dq at every tick, and the torque in force at the end of every sample) bit
/// for bit. It stops where the logged timeline does (the end of the log or a gap).
///
/// A slice starts at the controller snapshot at or before its first cycle, with the plant's
/// logged state there and the logged timing history, and compares the cycles of the slice.
pub fn resimulate(
    stream: &mut LogStream,
    range: CycleRange,
) -> Result<ComparisonReport, ResimError> {
    check_physics_version(stream)?;
    let (controller, start) = controller_for(stream, range)?;
    let resume = if start > 0 {
        Some(resume_point(stream, start)?)
    } else {
        None
    };
    resimulate_from(stream, range, controller, resume.as_ref())
}

/// [`resimulate`] with `controller` in place of the log's own: from cycle 0 (a controller the
/// loop cannot restore from a snapshot), comparing the cycles of `range`. `anpid replay --resim
/// --controller-cmd` passes a foreign controller process here
/// ([`crate::process::external_replay::resimulate_through`]).
pub fn resimulate_with(
    stream: &mut LogStream,
    range: CycleRange,
    controller: impl LoopController,
) -> Result<ComparisonReport, ResimError> {
    check_physics_version(stream)?;
    resimulate_from(stream, range, controller, None)
}

/// A re-simulation is bit-exact only with the physics that wrote the log.
pub fn check_physics_version(stream: &LogStream) -> Result<(), ResimError> {
    let (logged, number) = logged_build_version(stream, "physics_version");
    if number != Some(crate::arm::PHYSICS_VERSION) {
        return Err(ResimError::PhysicsVersion {
            logged,
            current: crate::arm::PHYSICS_VERSION,
        });
    }
    Ok(())
}

fn resimulate_from(
    stream: &mut LogStream,
    range: CycleRange,
    controller: impl LoopController,
    resume: Option<&ResumePoint>,
) -> Result<ComparisonReport, ResimError> {
    let start = resume.map_or(0, |resume| resume.sample.cycle);
    let config = stream.config.clone();
    let mut report = ComparisonReport {
        started_at: start,
        ..ComparisonReport::new()
    };
    let mut timeline = LoggedTimeline::new(stream.records(CycleRange {
        first: start,
        last: range.last,
    }));
    let logged_state = timeline.logged_state();
    let first = range.first;
    let mut observer = |record: &CycleRecord<'_>| -> Result<(), ObserverError> {
        let k = record.sample.cycle;
        if k < first {
            return Ok(());
        }
        if let Some(logged) = logged_state.get().filter(|s| s.sample.cycle == k) {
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
    let outcome =
        sim::run_controller_from(&config, controller, resume, &mut timeline, &mut observer);
    if let Some(error) = timeline.take_error() {
        return Err(error.into());
    }
    let outcome = outcome?;
    if let SimEnd::TimelineEnded { cycle } = outcome.end
        && cycle < config.cycles()
        && cycle <= range.last
    {
        report.stopped_at = Some(cycle);
    }
    Ok(report)
}

/// The tracking metrics of the logged run, recomputed from the logged errors e over the
/// configured window (the whole log, streamed).
pub fn logged_tracking(stream: &mut LogStream) -> Result<Option<TrackingMetrics>, LogReadError> {
    let mut window = sim::tracking_window(&stream.config);
    for group in stream.records(CycleRange::ALL) {
        if let Some(command) = group?.command {
            window.record(command.cycle, command.output.e.into());
        }
    }
    Ok(window.result())
}

/// The logged configuration with `overrides` (`section.key=value`) applied.
pub fn changed_config(stream: &LogStream, overrides: &[String]) -> Result<Config, ConfigError> {
    let origin = format!("{} (config metadata)", stream.path().display());
    Config::from_text(&origin, &stream.config_toml, overrides)
}

/// The closed loop re-run in-process with `config` (every torque on time): its tracking.
pub fn what_if(config: &Config) -> Result<Option<TrackingMetrics>, ResimError> {
    Ok(sim::run(config)?.tracking)
}
