//! The configuration: one TOML schema for every process, `--set section.key=value` overrides,
//! and validation that names the offending key (with file and line where they are known).
//!
//! Every section's `Default` holds the values of `spec/controller.md`, so a file only needs the
//! keys it changes; the shipped files in `config/` nevertheless list every key, commented.
//!
//! Every numeric key has a sane range ([`ranges`]); every configuration — a file, the built-in
//! default, `--set` overrides, a log's embedded copy — goes through [`Config::from_text`], so
//! each is bounded and validated the same way before anything runs.
//!
//! May use: [`crate::model`], [`crate::wire`] (the shared memory a logger buffer maps).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::model::arm::{ArmParams, Elbow};
use crate::model::control::ControllerKind;
use crate::model::control::rbf::RbfParams;
use crate::model::control::{
    AnpidLinkParams, AnpidPlusParams, ControllerParams, CtParams, ModelParams,
};
use crate::model::noise::NoiseParams;
use crate::model::reference::ReferenceSpec;
use rt_settings::{RtSettings, RtSettingsError};

pub mod builtin;
pub mod input_file;
pub mod layout;
pub mod ranges;
pub mod rt_settings;

/// The scenario files shipped in `config/`, built into the binary so that `table1` and the
/// defaults work from any directory.
pub const BUILTIN_FILES: [(&str, &str); 5] = [
    ("default", include_str!("../../config/default.toml")),
    (
        "case1_multistep",
        include_str!("../../config/case1_multistep.toml"),
    ),
    (
        "case2_circle",
        include_str!("../../config/case2_circle.toml"),
    ),
    ("case3_line", include_str!("../../config/case3_line.toml")),
    (
        "case3_obstacle",
        include_str!("../../config/case3_obstacle.toml"),
    ),
];

/// The four scenarios of the paper's Table 1, in its order.
pub const TABLE1_SCENARIOS: [&str; 4] = [
    "case1_multistep",
    "case2_circle",
    "case3_line",
    "case3_obstacle",
];

/// Sampling, duration and initial condition of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSettings {
    /// Name of the scenario, carried into reports and logs.
    pub scenario: String,
    pub controller: ControllerKind,
    /// Simulated duration (s); samples k = 0 ..= duration_s / ts_s.
    pub duration_s: f64,
    /// Controller sample period Ts (s). `anpid run --rate HZ` sets it to 1/HZ.
    pub ts_s: f64,
    /// RK4 substeps per sample.
    pub substeps: u32,
    /// Inverse-kinematics branch for the initial state q(0) = IK(x_d(0)).
    pub elbow: Elbow,
    /// A foreign controller: the shell command `anpid run --controller-cmd` started in place
    /// of the built-in controller (docs/controller-contract.md). Recorded so that a log says
    /// its torques did not come from `controller`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller_cmd: Option<String>,
    /// The controller ran on another host (`anpid run --controller-at`): where, what it was,
    /// and how its clock relates to the plant's. Written by `anpid run` after the handshake,
    /// so that the log says where the torques came from.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteController>,
}

/// Where a run's controller ran when it ran on another host (`[run.remote]`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteController {
    /// The controller host's Zenoh endpoint (`tcp/ADDR:PORT`).
    pub endpoint: String,
    /// The secret's file (its path only: the secret itself is never written anywhere).
    pub secret_file: PathBuf,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zenoh_config: Option<PathBuf>,
    /// What the host told in the handshake: its host name and its anpid version.
    pub host_name: String,
    pub host_version: String,
    /// The foreign controller the host served the run with (its `--controller-cmd`); None:
    /// the run's built-in `run.controller`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host_controller_cmd: Option<String>,
    /// The built-in controller the host imposed (its `--controller KIND`), which
    /// `run.controller` then names; None: the workstation's choice.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host_controller_kind: Option<ControllerKind>,
    /// The host's clock minus the plant's (NTP-style, minimum-round-trip filter, at connect),
    /// within ± `clock_offset_uncertainty_ns`. The controller's stamps in the log are on the
    /// plant's clock through this offset; verdicts never use them.
    pub clock_offset_ns: i64,
    pub clock_offset_uncertainty_ns: u64,
    /// The round trip of the exchange the offset comes from, and how many were consistent.
    pub clock_round_trip_ns: u64,
    pub clock_exchanges: u32,
    /// The handshake's two nonces (64 hex digits each), public: with the secret they give the
    /// run's key on the link (`link::auth::LinkKey`), which the workstation's end derives again.
    #[serde(default)]
    pub workstation_nonce: String,
    #[serde(default)]
    pub host_nonce: String,
}

impl RunSettings {
    /// The controller as reports and gate tables name it: the built-in kind (`anpid`), or
    /// ``external `CMD` `` for a foreign one.
    pub fn controller_label(&self) -> String {
        let local = match self.torque_source_command() {
            Some(command) => format!("external `{command}`"),
            None => self.controller.to_string(),
        };
        match &self.remote {
            Some(remote) => format!("{local} on {} ({})", remote.host_name, remote.endpoint),
            None => local,
        }
    }

    /// The foreign controller the torques came from, wherever it ran: `controller_cmd` here,
    /// or the controller host's `--controller-cmd`. None: the built-in `controller`.
    pub fn torque_source_command(&self) -> Option<&str> {
        match &self.remote {
            Some(remote) => remote.host_controller_cmd.as_deref(),
            None => self.controller_cmd.as_deref(),
        }
    }
}

impl Default for RunSettings {
    fn default() -> Self {
        Self {
            scenario: "case2_circle".into(),
            controller: ControllerKind::Anpid,
            duration_s: 25.0,
            ts_s: 1e-3,
            substeps: 10,
            elbow: Elbow::Positive,
            controller_cmd: None,
            remote: None,
        }
    }
}

/// The sample window of the tracking metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsSettings {
    pub window_start_s: f64,
    pub window_end_s: f64,
}

impl Default for MetricsSettings {
    fn default() -> Self {
        Self {
            window_start_s: 20.0,
            window_end_s: 25.0,
        }
    }
}

/// How the plant treats the controller's torque.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoopMode {
    /// Wait for torque_k (bounded by the watchdog): identical to the in-process simulation.
    Lockstep,
    /// torque_k must arrive by t_k + deadline, else the fallback torque is applied.
    Deadline,
}

/// The torque applied when the controller's torque misses its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// The last torque that was applied.
    Hold,
    /// Zero torque.
    Zero,
}

/// What the plant does after waking more than a period late (a host stall).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Overrun {
    /// Drop the ticks that passed and continue on the grid from now: one late cycle, then on
    /// time again. The simulated time still advances by Ts per cycle.
    Skip,
    /// Keep every tick of the original grid: run the missed cycles back to back until caught up.
    CatchUp,
}

/// When, within its sample, a command starts to act on the arm (see [`crate::timing::machine`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActuationMode {
    /// From its arrival (`received − scheduled` into the sample); the torque in force before.
    AtArrival,
    /// Over the whole sample, however late within the deadline it arrived (zero-order hold).
    WholeSample,
}

/// What happens to a torque that missed its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatePolicy {
    /// Counted and dropped.
    Discard,
    /// Transport delay: it still acts from its arrival unless a newer command already did.
    Apply,
}

impl LatePolicy {
    /// The configuration's spelling: `discard` or `apply`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Discard => "discard",
            Self::Apply => "apply",
        }
    }
}

/// How a process waits for the next sample of its peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WaitStrategy {
    /// Busy-poll: lowest latency, a whole core.
    Spin,
    /// Poll and `sched_yield`: low latency, shares the core.
    Yield,
    /// Block on an iceoryx2 event: cheapest, a few µs of wake-up.
    Event,
}

impl WaitStrategy {
    /// The configuration's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Spin => "spin",
            Self::Yield => "yield",
            Self::Event => "event",
        }
    }
}

/// The three-process loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopSettings {
    /// Pace the plant on the absolute grid t0 + k·Ts; false runs as fast as the loop allows.
    pub paced: bool,
    pub mode: LoopMode,
    /// Deadline of torque_k after tick k, as a fraction of Ts (deadline mode).
    pub deadline_fraction: f64,
    pub fallback: Fallback,
    /// Consecutive deadline misses after which the controller is declared lost. One limit
    /// with `controller_lost_after_ms`: at most one of the two is set, and
    /// [`Self::miss_limit`] resolves them (absent both: 50 ms at every rate).
    pub max_consecutive_misses: Option<u32>,
    /// The same limit as a time: the controller is lost after this many ms of misses in a row.
    pub controller_lost_after_ms: Option<f64>,
    /// Lockstep: how long the plant waits for a torque before ending the run with an error.
    pub watchdog_ms: u64,
    /// Sleep to tick − spin_us, then spin to the tick (0 = sleep only).
    pub spin_us: u64,
    /// After a wake-up more than a period late: skip the passed ticks or catch up.
    pub overrun: Overrun,
    pub plant_wait: WaitStrategy,
    pub controller_wait: WaitStrategy,
    /// How the two ends of the link to a controller host (`run.remote`) wait for a sample in
    /// shared memory: the workstation's end for the plant's state, the host's end for the
    /// controller's command (the host takes the run's value). `event` sleeps; `yield` polls
    /// and yields, keeping its CPU awake at the cost of that CPU's idle time (waking an idle
    /// vCPU costs tens of µs on a VM). `spin` is refused: a link end is `SCHED_OTHER`, and a
    /// spinning one takes its CPU from Zenoh's own threads.
    pub link_wait: WaitStrategy,
    /// How long the processes wait for each other to connect.
    pub connect_timeout_ms: u64,
    /// Depth of the logger's subscriber buffers, in samples.
    pub logger_buffer: usize,
    /// When a command starts to act within its sample; absent: `at_arrival` in deadline mode,
    /// `whole_sample` in lockstep (the resolved value is what a run records).
    pub actuation: Option<ActuationMode>,
    /// What happens to a late torque.
    pub late: LatePolicy,
}

impl LoopSettings {
    /// Deadline mode and paced: the only mode with deadlines.
    pub fn deadline_mode(&self) -> bool {
        self.mode == LoopMode::Deadline && self.paced
    }

    /// The controller-lost limit in cycles of `ts_s` seconds, and which key set it.
    pub fn miss_limit(&self, ts_s: f64) -> MissLimit {
        let (after_ms, source) = match (self.max_consecutive_misses, self.controller_lost_after_ms)
        {
            (Some(cycles), _) => {
                return MissLimit {
                    cycles: u64::from(cycles),
                    source: MissLimitSource::Cycles,
                };
            }
            (None, Some(ms)) => (ms, MissLimitSource::Time { ms }),
            (None, None) => (
                DEFAULT_CONTROLLER_LOST_AFTER_MS,
                MissLimitSource::DefaultTime {
                    ms: DEFAULT_CONTROLLER_LOST_AFTER_MS,
                },
            ),
        };
        MissLimit {
            cycles: cycles_in(after_ms, ts_s),
            source,
        }
    }

    /// `actuation`, or the mode's default when it is absent.
    pub fn resolved_actuation(&self) -> ActuationMode {
        self.actuation.unwrap_or(if self.deadline_mode() {
            ActuationMode::AtArrival
        } else {
            ActuationMode::WholeSample
        })
    }
}

/// The controller-lost limit when neither key is set: 50 cycles at 1 kHz, 500 at 10 kHz.
pub const DEFAULT_CONTROLLER_LOST_AFTER_MS: f64 = 50.0;

/// The controller-lost limit, resolved ([`LoopSettings::miss_limit`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissLimit {
    /// Misses in a row that end the run; 0 never ends it.
    pub cycles: u64,
    pub source: MissLimitSource,
}

/// Which key gave the controller-lost limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MissLimitSource {
    /// `loop.max_consecutive_misses`.
    Cycles,
    /// `loop.controller_lost_after_ms`.
    Time { ms: f64 },
    /// Neither key: the default time.
    DefaultTime { ms: f64 },
}

impl std::fmt::Display for MissLimit {
    /// E.g. `loop.max_consecutive_misses = 50` or
    /// `loop.controller_lost_after_ms = 50 ms (the default), 500 cycles`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.source {
            MissLimitSource::Cycles => write!(f, "loop.max_consecutive_misses = {}", self.cycles),
            MissLimitSource::Time { ms } => write!(
                f,
                "loop.controller_lost_after_ms = {} ms, {} cycles",
                ranges::number(ms),
                self.cycles
            ),
            MissLimitSource::DefaultTime { ms } => write!(
                f,
                "loop.controller_lost_after_ms = {} ms (the default), {} cycles",
                ranges::number(ms),
                self.cycles
            ),
        }
    }
}

/// The periods of `ts_s` seconds that make up `ms`, rounded up (0 → 0; never 0 for a positive
/// time): a time that is a whole number of periods, within rounding, is that number.
fn cycles_in(ms: f64, ts_s: f64) -> u64 {
    if ms <= 0.0 || ts_s <= 0.0 {
        return 0;
    }
    let periods = ms * 1e-3 / ts_s;
    let nearest = periods.round();
    let cycles = if (periods - nearest).abs() <= 1e-9 * nearest.max(1.0) {
        nearest
    } else {
        periods.ceil()
    };
    (cycles as u64).max(1)
}

impl Default for LoopSettings {
    fn default() -> Self {
        Self {
            paced: true,
            mode: LoopMode::Deadline,
            deadline_fraction: 0.5,
            fallback: Fallback::Hold,
            max_consecutive_misses: None,
            controller_lost_after_ms: None,
            watchdog_ms: 2000,
            spin_us: 0,
            overrun: Overrun::Skip,
            plant_wait: WaitStrategy::Event,
            controller_wait: WaitStrategy::Event,
            link_wait: WaitStrategy::Event,
            connect_timeout_ms: 10_000,
            logger_buffer: 16_384,
            actuation: None,
            late: LatePolicy::Discard,
        }
    }
}

/// Real-time setup of each process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RtSection {
    pub plant: RtSettings,
    pub controller: RtSettings,
    pub logger: RtSettings,
}

/// The MCAP log.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogSettings {
    /// Rate of the Foxglove arm drawing (Hz).
    pub scene_rate_hz: f64,
    /// Time-based chunk flush: a killed logger loses at most about this much.
    pub flush_interval_ms: u64,
    /// zstd level (1 is cheapest; 0 = library default).
    pub zstd_level: u32,
    /// Period of the latency-summary channel (s).
    pub summary_interval_s: f64,
    /// Also serve the run live over the Foxglove WebSocket protocol (`anpid run --live`).
    pub live: bool,
    /// Where the live view listens: loopback by default, so only this machine can connect.
    pub live_addr: std::net::SocketAddr,
    /// Rate of the live view's samples (Hz), decimated by cycle.
    pub live_rate_hz: f64,
    /// Period of the controller snapshots (`/controller/snapshot`, s): where a sliced replay
    /// can start.
    pub snapshot_interval_s: f64,
}

impl Default for LogSettings {
    fn default() -> Self {
        Self {
            scene_rate_hz: 50.0,
            flush_interval_ms: 200,
            zstd_level: 1,
            summary_interval_s: 1.0,
            live: false,
            live_addr: std::net::SocketAddr::from(([127, 0, 0, 1], 8765)),
            live_rate_hz: 50.0,
            snapshot_interval_s: 1.0,
        }
    }
}

/// When the controller's snapshots are due: its state before it steps cycle k, for every k
/// that is a multiple of `log.snapshot_interval_s` in periods (rounded, at least 1), from cycle
/// 0. The one rule of `sim --mcap`, the controller process, the log check and sliced replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnapshotSchedule {
    every: u64,
}

impl SnapshotSchedule {
    /// Cycles between two snapshots (at least 1).
    pub fn every(&self) -> u64 {
        self.every
    }

    pub fn due(&self, cycle: u64) -> bool {
        cycle.is_multiple_of(self.every)
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub run: RunSettings,
    pub arm: ArmParams,
    pub controller: ControllerParams,
    pub rbf: RbfParams,
    /// The dynamic model of `ct`, independent of `arm`.
    pub model: ModelParams,
    /// The gains of `ct`.
    pub ct: CtParams,
    /// The parameters of `anpid_plus`.
    pub anpid_plus: AnpidPlusParams,
    /// The parameters of `anpid_link`.
    pub anpid_link: AnpidLinkParams,
    pub noise: NoiseParams,
    pub reference: ReferenceSpec,
    pub metrics: MetricsSettings,
    #[serde(rename = "loop")]
    pub loop_: LoopSettings,
    pub rt: RtSection,
    pub log: LogSettings,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            run: RunSettings::default(),
            arm: ArmParams::default(),
            controller: ControllerParams::default(),
            rbf: RbfParams::default(),
            model: ModelParams::default(),
            ct: CtParams::default(),
            anpid_plus: AnpidPlusParams::default(),
            anpid_link: AnpidLinkParams::default(),
            noise: NoiseParams::default(),
            reference: ReferenceSpec::case2_circle(),
            metrics: MetricsSettings::default(),
            loop_: LoopSettings::default(),
            rt: RtSection::default(),
            log: LogSettings::default(),
        }
    }
}

/// Why a configuration could not be loaded. Every variant names where the problem is; none
/// repeats the text of its source (the CLI prints the whole chain).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("config file {path} is a directory, not a file")]
    IsDirectory { path: PathBuf },
    /// A FIFO, a device or a /proc file: only a regular file is read.
    #[error("config file {0}")]
    NotAFile(crate::config::input_file::InputFileError),
    #[error(
        "{origin} is larger than {limit} MiB: a configuration is a few KiB of TOML (is it the right file?)",
        limit = ranges::MAX_CONFIG_BYTES >> 20
    )]
    TooLarge { origin: String },
    #[error("{origin} is not UTF-8 text (invalid byte at offset {offset})")]
    NotUtf8 { origin: String, offset: usize },
    #[error("{origin}{}: {message}{}", at(.position), near(.excerpt.as_deref()))]
    Parse {
        origin: String,
        /// Where the problem is, when the parser knows it.
        position: Option<TextPosition>,
        message: String,
        /// The offending part of the line, at most [`ranges::MAX_EXCERPT_CHARS`] characters.
        excerpt: Option<String>,
    },
    /// The reason is part of the text (and not a source, so that a chain printer does not
    /// repeat it).
    #[error("--set {assignment}: {reason}")]
    Override {
        assignment: String,
        reason: OverrideError,
    },
    #[error("{location}: {key}: {reason}")]
    Invalid {
        key: String,
        reason: InvalidReason,
        location: String,
    },
    #[error("unknown built-in scenario `{0}` (expected one of {names})", names = builtin_names())]
    UnknownBuiltin(String),
    /// A layout of the processes that cannot make progress ([`crate::config::layout`]).
    #[error(transparent)]
    Layout(#[from] crate::config::layout::LayoutRefusal),
}

/// Why one `--set section.key=value` was refused.
#[derive(Debug, thiserror::Error)]
pub enum OverrideError {
    #[error("expected section.key=value")]
    NoEquals,
    #[error("the key must be a dotted path such as arm.l1")]
    NotDotted,
    #[error("empty key")]
    EmptyKey,
    /// `section` (already cut to an excerpt) holds a value, so it cannot hold `key`s.
    #[error("`{section}` is a value, not a section")]
    NotASection { section: String },
    /// `value = 1\nother = 2` would parse, and the second line would be dropped unseen.
    #[error("the value holds a line break: one --set sets one value")]
    LineBreak,
    /// Rust reads `raw` as an `f64` but TOML does not: taken as a string, it would be reported
    /// as a string.
    #[error(
        "`{}` is not a TOML number: {} (a string is quoted: --set '{}=\"{}\"')",
        excerpt(raw),
        why_not_a_toml_number(raw),
        excerpt(key),
        excerpt(raw)
    )]
    NotATomlNumber { key: String, raw: String },
    /// The configuration with the value does not deserialize (a wrong type, an unknown
    /// variant): toml's error, shown as one line of bounded length. Boxed: it is large, and
    /// every `Result<_, ConfigError>` would carry its size.
    #[error("{}", one_line(&.0.to_string()))]
    Rejected(#[source] Box<toml::de::Error>),
}

/// A 1-based line and column in a configuration text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TextPosition {
    pub line: u32,
    pub column: u32,
}

fn at(position: &Option<TextPosition>) -> String {
    position.map_or_else(String::new, |TextPosition { line, column }| {
        format!(", line {line}, column {column}")
    })
}

fn near(excerpt: Option<&str>) -> String {
    excerpt.map_or_else(String::new, |excerpt| format!(" (at `{excerpt}`)"))
}

fn builtin_names() -> String {
    BUILTIN_FILES
        .iter()
        .map(|(name, _)| *name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// A validation failure before its location is known.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    pub key: String,
    pub reason: InvalidReason,
}

/// Which rule a value breaks.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidReason {
    /// A rule of the configuration (a range, a relation between keys), in its own words.
    #[error("{0}")]
    Rule(String),
    /// A rule of [`RtSettings::validate`](rt_settings::RtSettings::validate).
    #[error(transparent)]
    RtSettings(#[from] RtSettingsError),
}

fn invalid(key: &str, reason: impl Into<String>) -> Invalid {
    Invalid {
        key: key.to_owned(),
        reason: InvalidReason::Rule(reason.into()),
    }
}

/// `text` cut to [`ranges::MAX_EXCERPT_CHARS`] characters, trimmed, control characters
/// escaped, `…` where it was cut.
pub fn excerpt(text: &str) -> String {
    excerpt_around(text, 0)
}

/// A window of [`ranges::MAX_EXCERPT_CHARS`] characters of `line` around the character
/// `column` (0-based), control characters escaped, `…` at each cut end.
fn excerpt_around(line: &str, column: usize) -> String {
    let limit = ranges::MAX_EXCERPT_CHARS;
    let length = line.chars().count();
    let start = if length <= limit {
        0
    } else {
        column.saturating_sub(limit / 2).min(length - limit)
    };
    let window: String = line.chars().skip(start).take(limit).collect();
    let mut out = String::new();
    if start > 0 {
        out.push('…');
    }
    for c in window.trim().chars() {
        if c.is_control() {
            out.extend(c.escape_debug());
        } else {
            out.push(c);
        }
    }
    if start + limit < length {
        out.push('…');
    }
    out
}

/// Error text (which may span lines and quote the input) as one line of bounded length.
fn one_line(text: &str) -> String {
    let joined = text
        .lines()
        .map(str::trim)
        .filter(|line| !line.is_empty())
        .collect::<Vec<_>>()
        .join(" ");
    // Messages of our own and of toml are short; only quoted input makes one long.
    let limit = 4 * ranges::MAX_EXCERPT_CHARS;
    if joined.chars().count() > limit {
        let mut cut: String = joined.chars().take(limit).collect();
        cut.push('…');
        cut
    } else {
        joined
    }
}

/// A TOML error with its position and a bounded excerpt of the offending line.
fn parse_error(origin: &str, text: &str, error: &toml::de::Error) -> ConfigError {
    let Some(span) = error.span() else {
        return ConfigError::Parse {
            origin: origin.to_owned(),
            position: None,
            message: one_line(&error.to_string()),
            excerpt: None,
        };
    };
    let mut offset = span.start.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line_start = before.rfind('\n').map_or(0, |newline| newline + 1);
    let line_end = text[offset..]
        .find('\n')
        .map_or(text.len(), |newline| offset + newline);
    let column = text[line_start..offset].chars().count();
    let line = text[line_start..line_end].trim_end_matches('\r');
    ConfigError::Parse {
        origin: origin.to_owned(),
        // A configuration is at most 1 MiB, so both fit in a u32.
        position: Some(TextPosition {
            line: u32::try_from(before.matches('\n').count() + 1).unwrap_or(u32::MAX),
            column: u32::try_from(column + 1).unwrap_or(u32::MAX),
        }),
        message: one_line(error.message()),
        excerpt: (!line.trim().is_empty()).then(|| excerpt_around(line, column)),
    }
}

/// How the origin of a built-in configuration starts (`built-in default.toml`).
const BUILTIN_ORIGIN: &str = "built-in ";

/// Where a configuration came from, so that errors can point at it.
#[derive(Debug, Clone, Default)]
struct Source {
    origin: String,
    text: String,
}

impl Source {
    /// `file:line` of a key, or `(default value)`.
    fn locate_in_text(&self, key: &str) -> Option<String> {
        // `rbf.widths[2]` and `reference.lead_in[0][1]` live on the line of their array.
        let key = key.split_once('[').map_or(key, |(base, _)| base);
        line_of_key(&self.text, key).map(|line| format!("{}:{line}", self.origin))
    }

    /// Where the validation failure (`key`, `reason`) of the configuration with `overrides`
    /// comes from: the `--set`s it depends on, found as the overrides without which the same
    /// failure does not occur (`validate_with` validates the text with a subset of them), so
    /// that a rule tying keys together (the path within the arm's workspace, the window's
    /// order) names the `--set` that broke it whichever key it reports; with the file line
    /// of `key` beside them when a file of the user's sets it. Else the file line of `key`,
    /// or the file with `(default value)`.
    fn locate(
        &self,
        key: &str,
        reason: &InvalidReason,
        overrides: &[String],
        validate_with: impl Fn(&[String]) -> Result<Result<(), Invalid>, ConfigError>,
    ) -> String {
        let same_failure = |subset: &[String]| {
            matches!(
                validate_with(subset),
                Ok(Err(Invalid { key: k, reason: r })) if k == key && r == *reason
            )
        };
        let mut culprits: Vec<&String> = (0..overrides.len())
            .filter(|&skipped| {
                let others: Vec<String> = overrides
                    .iter()
                    .enumerate()
                    .filter(|&(index, _)| index != skipped)
                    .map(|(_, assignment)| assignment.clone())
                    .collect();
                !same_failure(&others)
            })
            .map(|culprit| &overrides[culprit])
            .collect();
        // Several overrides that each suffice to break it (none alone is needed).
        if culprits.is_empty() && !overrides.is_empty() && !same_failure(&[]) {
            culprits = overrides.iter().collect();
        }
        let in_text = self.locate_in_text(key);
        if culprits.is_empty() {
            return in_text.unwrap_or_else(|| format!("{} (default value)", self.origin));
        }
        let sets = culprits
            .iter()
            .map(|assignment| format!("--set {}", excerpt(assignment)))
            .collect::<Vec<_>>()
            .join(", ");
        match in_text {
            Some(line) if !self.origin.starts_with(BUILTIN_ORIGIN) => {
                format!("{sets} (with {line})")
            }
            _ => sets,
        }
    }
}

/// The 1-based line on which `section.key` is assigned (toml's spans), else the line of its
/// section's table (`rbf.widths[1]`: the `[rbf]` header). A key that is itself a table has no
/// line of its own here: the value it names is not assigned anywhere.
fn line_of_key(text: &str, dotted: &str) -> Option<usize> {
    let lines = key_spans(text);
    let (section, key) = dotted.rsplit_once('.').unwrap_or(("", dotted));
    match lines.get(dotted) {
        Some(&(line, false)) => Some(line),
        _ => match lines.get(section) {
            Some(&(line, true)) if !key.is_empty() => Some(line),
            _ => None,
        },
    }
}

/// The 1-based line of every dotted key of a TOML document (none when it does not parse).
pub fn key_lines(text: &str) -> BTreeMap<String, usize> {
    key_spans(text)
        .into_iter()
        .map(|(key, (line, _))| (key, line))
        .collect()
}

/// Every dotted key's line, and whether it names a table.
fn key_spans(text: &str) -> BTreeMap<String, (usize, bool)> {
    fn walk(
        table: &toml::de::DeTable<'_>,
        prefix: &str,
        line_of: &dyn Fn(usize) -> usize,
        out: &mut BTreeMap<String, (usize, bool)>,
    ) {
        for (key, value) in table {
            let dotted = if prefix.is_empty() {
                key.get_ref().to_string()
            } else {
                format!("{prefix}.{}", key.get_ref())
            };
            let inner = match value.get_ref() {
                toml::de::DeValue::Table(inner) => Some(inner),
                _ => None,
            };
            out.insert(dotted.clone(), (line_of(key.span().start), inner.is_some()));
            if let Some(inner) = inner {
                walk(inner, &dotted, line_of, out);
            }
        }
    }
    let mut lines = BTreeMap::new();
    if let Ok(document) = toml::de::DeTable::parse(text) {
        let line_of = |offset: usize| text[..offset.min(text.len())].matches('\n').count() + 1;
        walk(document.get_ref(), "", &line_of, &mut lines);
    }
    lines
}

/// Parses a `--set` right-hand side as a TOML value, or takes it as a bare string. A number
/// TOML cannot hold is refused here: taken as a string it would be reported as a string.
fn parse_override_value(key: &str, raw: &str) -> Result<toml::Value, OverrideError> {
    if raw.contains(['\n', '\r']) {
        return Err(OverrideError::LineBreak);
    }
    if let Ok(mut table) = toml::from_str::<toml::Table>(&format!("value = {raw}"))
        && table.len() == 1
        && let Some(value) = table.remove("value")
    {
        return Ok(value);
    }
    if raw.parse::<f64>().is_ok() {
        return Err(OverrideError::NotATomlNumber {
            key: key.to_owned(),
            raw: raw.to_owned(),
        });
    }
    Ok(toml::Value::String(raw.to_owned()))
}

/// Why text that Rust reads as an `f64` is not a TOML number.
fn why_not_a_toml_number(raw: &str) -> String {
    let unsigned = raw.trim_start_matches(['+', '-']);
    let mantissa = unsigned.split(['e', 'E']).next().unwrap_or_default();
    if unsigned.eq_ignore_ascii_case("nan") || unsigned.to_ascii_lowercase().starts_with("inf") {
        "infinity and NaN are written inf and nan".to_owned()
    } else if mantissa.starts_with('.') || mantissa.ends_with('.') {
        "a float has a digit on each side of its point".to_owned()
    } else if mantissa.len() > 1
        && mantissa.starts_with('0')
        && mantissa.as_bytes()[1].is_ascii_digit()
    {
        "a TOML number has no leading zeros".to_owned()
    } else if unsigned.bytes().all(|b| b.is_ascii_digit()) {
        format!(
            "an integer lies in [{}, {}] (a float is written with a point or an exponent, \
             e.g. 1e20)",
            i64::MIN,
            i64::MAX
        )
    } else if raw.parse::<f64>().is_ok_and(f64::is_infinite) {
        format!("it is beyond the largest float, {:e}", f64::MAX)
    } else {
        "TOML cannot read it as a number".to_owned()
    }
}

/// The two keys of the one controller-lost limit.
const MISS_LIMIT_KEYS: [&str; 2] = ["max_consecutive_misses", "controller_lost_after_ms"];

/// An override of one form of the controller-lost limit replaces the limit a file (or a log's
/// stored configuration) gave in the other form: they are one limit. Both forms overridden
/// stay, for validation to refuse.
fn forget_the_other_miss_limit(table: &mut toml::Table, overrides: &[String]) {
    let overridden = |key: &str| {
        overrides.iter().any(|assignment| {
            assignment
                .split_once('=')
                .is_some_and(|(path, _)| path.trim() == format!("loop.{key}"))
        })
    };
    let [cycles, time] = MISS_LIMIT_KEYS.map(overridden);
    if cycles == time {
        return;
    }
    let other = MISS_LIMIT_KEYS[usize::from(cycles)];
    if let Some(toml::Value::Table(loop_table)) = table.get_mut("loop") {
        loop_table.remove(other);
    }
}

fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<String, ConfigError> {
    let fail = |reason| ConfigError::Override {
        assignment: excerpt(assignment),
        reason,
    };
    let (path, raw) = assignment
        .split_once('=')
        .ok_or_else(|| fail(OverrideError::NoEquals))?;
    let path = path.trim();
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|part| part.is_empty()) {
        return Err(fail(OverrideError::NotDotted));
    }
    let (leaf, sections) = parts
        .split_last()
        .ok_or_else(|| fail(OverrideError::EmptyKey))?;
    let mut cursor = table;
    for section in sections {
        let entry = cursor
            .entry(section.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cursor = entry.as_table_mut().ok_or_else(|| {
            fail(OverrideError::NotASection {
                section: excerpt(section),
            })
        })?;
    }
    let value = parse_override_value(path, raw.trim()).map_err(fail)?;
    cursor.insert(leaf.to_string(), value);
    Ok(path.to_owned())
}

fn decode(origin: &str, text: &str) -> Result<Config, ConfigError> {
    toml::from_str::<Config>(text).map_err(|error| parse_error(origin, text, &error))
}

/// Reads at most [`ranges::MAX_CONFIG_BYTES`] (+1, to tell a larger file) of a regular file
/// ([`crate::config::input_file::open`]) that must be UTF-8: a huge file is refused instead of filling
/// memory, a FIFO or a device such as /dev/zero before it is read.
fn read_config_file(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read as _;
    let read_error = |source| ConfigError::Read {
        path: path.to_owned(),
        source,
    };
    use crate::config::input_file::InputFileError;
    let file = crate::config::input_file::open(path).map_err(|error| match error {
        InputFileError::Open { path, source } => ConfigError::Read { path, source },
        InputFileError::Directory { path } => ConfigError::IsDirectory { path },
        other => ConfigError::NotAFile(other),
    })?;
    let mut bytes = Vec::new();
    file.take(ranges::MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(read_error)?;
    let origin = || path.display().to_string();
    if bytes.len() as u64 > ranges::MAX_CONFIG_BYTES {
        return Err(ConfigError::TooLarge { origin: origin() });
    }
    String::from_utf8(bytes).map_err(|error| ConfigError::NotUtf8 {
        origin: origin(),
        offset: error.utf8_error().valid_up_to(),
    })
}

/// `bytes` in binary units, e.g. `2.1 PiB`.
fn human_bytes(bytes: u64) -> String {
    const UNITS: [&str; 7] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} B")
    } else {
        format!("{value:.1} {}", UNITS[unit])
    }
}

/// A scenario names the run directory (`<out>/<scenario>-<controller>-<id>`): a plain word.
fn check_scenario(name: &str) -> Result<(), Invalid> {
    let length = name.chars().count();
    let plain = name
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if plain && (1..=ranges::MAX_SCENARIO_CHARS).contains(&length) {
        return Ok(());
    }
    let rule = format!(
        "must be 1–{} letters, digits, `_` or `-`, since it names the run directory",
        ranges::MAX_SCENARIO_CHARS
    );
    Err(invalid(
        "run.scenario",
        if length == 0 {
            format!("{rule} (got an empty name)")
        } else if plain {
            format!("{rule} (got {length} characters)")
        } else {
            format!("{rule} (got `{}`)", excerpt(name))
        },
    ))
}

impl Config {
    /// A configuration shipped in `config/`, by name (`default`, `case1_multistep`, …).
    pub fn builtin(name: &str) -> Result<Self, ConfigError> {
        Self::builtin_with(name, &[])
    }

    /// A built-in configuration with `--set` overrides applied in order, then validated.
    pub fn builtin_with(name: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let (_, text) = BUILTIN_FILES
            .iter()
            .find(|(builtin, _)| *builtin == name)
            .ok_or_else(|| ConfigError::UnknownBuiltin(excerpt(name)))?;
        Self::from_text(&format!("{BUILTIN_ORIGIN}{name}.toml"), text, overrides)
    }

    /// Reads `path` (or the built-in default), applies the overrides in order, and validates.
    /// A file larger than [`ranges::MAX_CONFIG_BYTES`], a directory or text that is not UTF-8
    /// is rejected without reading further.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self, ConfigError> {
        match path {
            Some(path) => {
                let text = read_config_file(path)?;
                Self::from_text(&path.display().to_string(), &text, overrides)
            }
            None => {
                let (_, text) = BUILTIN_FILES[0];
                Self::from_text(&format!("{BUILTIN_ORIGIN}default.toml"), text, overrides)
            }
        }
    }

    /// Parses TOML text from `origin`, applies the overrides, and validates. This is the one
    /// entry point of every configuration, a logged one included.
    pub fn from_text(origin: &str, text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        if text.len() as u64 > ranges::MAX_CONFIG_BYTES {
            return Err(ConfigError::TooLarge {
                origin: origin.to_owned(),
            });
        }
        let config = Self::resolve(origin, text, overrides)?;
        config.validate().map_err(|Invalid { key, reason }| {
            let location = Source {
                origin: origin.to_owned(),
                text: text.to_owned(),
            }
            .locate(&key, &reason, overrides, |subset| {
                Self::resolve(origin, text, subset).map(|config| config.validate())
            });
            ConfigError::Invalid {
                key,
                reason,
                location,
            }
        })?;
        Ok(config)
    }

    /// The text parsed and the overrides applied in order, not yet validated.
    fn resolve(origin: &str, text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let mut config = decode(origin, text)?;
        if !overrides.is_empty() {
            // Overrides apply to the resolved configuration, so that a key left at its default
            // in the file (or a whole missing section) can be set too.
            let mut table = toml::Table::try_from(&config).map_err(|error| ConfigError::Parse {
                origin: origin.to_owned(),
                position: None,
                message: one_line(&error.to_string()),
                excerpt: None,
            })?;
            forget_the_other_miss_limit(&mut table, overrides);
            for assignment in overrides {
                apply_override(&mut table, assignment)?;
                config =
                    Config::deserialize(table.clone()).map_err(|error| ConfigError::Override {
                        assignment: excerpt(assignment),
                        reason: OverrideError::Rejected(Box::new(error)),
                    })?;
            }
        }
        Ok(config)
    }

    /// The resolved configuration as TOML (for logs and reports).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|error| format!("# not serialisable: {error}"))
    }

    /// Number of controller samples of the run: k = 0 ..= duration / Ts.
    pub fn cycles(&self) -> u64 {
        (self.run.duration_s / self.run.ts_s).round() as u64 + 1
    }

    /// The controller sample period in ns, the plant's tick spacing.
    pub fn period_ns(&self) -> u64 {
        (self.run.ts_s * 1e9).round() as u64
    }

    /// When the controller's snapshots are due ([`SnapshotSchedule`]).
    pub fn snapshot_schedule(&self) -> SnapshotSchedule {
        SnapshotSchedule {
            every: ((self.log.snapshot_interval_s * 1e9 / self.period_ns().max(1) as f64).round()
                as u64)
                .max(1),
        }
    }

    /// Cycles between two controller snapshots.
    pub fn snapshot_every_cycles(&self) -> u64 {
        self.snapshot_schedule().every()
    }

    /// Whether the controller's state before it steps cycle k is due a snapshot
    /// ([`SnapshotSchedule::due`]).
    pub fn snapshot_due(&self, cycle: u64) -> bool {
        self.snapshot_schedule().due(cycle)
    }

    /// The torque deadline after each tick, in ns.
    pub fn deadline_ns(&self) -> u64 {
        (self.run.ts_s * self.loop_.deadline_fraction * 1e9).round() as u64
    }

    /// The real-time loop's own limits, beyond what [`Self::validate`] checks for every
    /// runner: a layout of the processes that cannot make progress
    /// ([`crate::config::layout::Layout::refusal`]) is refused before anything starts.
    pub fn check_real_time(&self) -> Result<(), ConfigError> {
        if let Some(refusal) = crate::config::layout::Layout::of(self).refusal() {
            return Err(refusal.into());
        }
        Ok(())
    }

    /// The configuration with every default that depends on another key made explicit (what
    /// a run records, so a re-simulation needs no rule to resolve it).
    pub fn resolved(mut self) -> Self {
        self.loop_.actuation = Some(self.loop_.resolved_actuation());
        self
    }

    /// Checks every value that the schema cannot: each numeric key against its row of
    /// [`ranges`], then the rules that tie keys together (sample count, windows, workspace…).
    pub fn validate(&self) -> Result<(), Invalid> {
        use ranges::*;
        let run = &self.run;
        check_scenario(&run.scenario)?;
        if let Some(command) = &run.controller_cmd
            && (command.trim().is_empty() || command.len() > 4096 || command.contains('\0'))
        {
            return Err(invalid(
                "run.controller_cmd",
                "must be a non-empty shell command of at most 4096 bytes without NUL",
            ));
        }
        if run.remote.is_some() && run.controller_cmd.is_some() {
            return Err(invalid(
                "run.remote",
                "a run's controller runs either on another host (run.remote) or as run.controller_cmd here, not both",
            ));
        }
        RUN_DURATION_S.check(run.duration_s)?;
        RUN_TS_S.check(run.ts_s)?;
        RUN_SUBSTEPS.check_integer(run.substeps.into())?;
        let samples = run.duration_s / run.ts_s;
        if samples > MAX_SAMPLES {
            return Err(invalid(
                "run.duration_s",
                format!(
                    "{} s at Ts = {} s is {} samples, more than the {} a run may have",
                    number(run.duration_s),
                    number(run.ts_s),
                    number(samples.round()),
                    number(MAX_SAMPLES)
                ),
            ));
        }
        let steps = (samples.round() + 1.0) * f64::from(run.substeps);
        if steps > MAX_RK4_STEPS {
            return Err(invalid(
                "run.substeps",
                format!(
                    "{} substeps × {} samples is {} RK4 steps, more than the {} a run may take",
                    run.substeps,
                    number(samples.round() + 1.0),
                    number(steps),
                    number(MAX_RK4_STEPS)
                ),
            ));
        }

        let arm = &self.arm;
        for (range, value) in [
            (ARM_L1, arm.l1),
            (ARM_L2, arm.l2),
            (ARM_M1, arm.m1),
            (ARM_M2, arm.m2),
            (ARM_A1, arm.a1),
            (ARM_A2, arm.a2),
            (ARM_G, arm.g),
        ] {
            range.check(value)?;
        }

        let c = &self.controller;
        for (range, value) in [
            (CONTROLLER_K1, c.k1),
            (CONTROLLER_K2, c.k2),
            (CONTROLLER_ALPHA0, c.alpha0),
            (CONTROLLER_BETA0, c.beta0),
            (CONTROLLER_ALPHA_W, c.alpha_w),
            (CONTROLLER_BETA_W, c.beta_w),
            (CONTROLLER_MBAR, c.mbar),
            (CONTROLLER_LAMBDA, c.lambda),
        ] {
            range.check(value)?;
        }

        for (input, row) in self.rbf.centers.iter().enumerate() {
            for (index, value) in row.iter().enumerate() {
                RBF_CENTERS.check_at(&format!("rbf.centers[{input}][{index}]"), *value)?;
            }
        }
        for (input, value) in self.rbf.widths.iter().enumerate() {
            RBF_WIDTHS.check_at(&format!("rbf.widths[{input}]"), *value)?;
        }

        self.validate_controllers_beyond_the_paper()?;

        NOISE_SIGMA.check(self.noise.sigma)?;
        NOISE_SEED.check_integer(self.noise.seed.into())?;

        self.validate_reference()?;

        let m = &self.metrics;
        METRICS_WINDOW_START_S.check(m.window_start_s)?;
        METRICS_WINDOW_END_S.check(m.window_end_s)?;
        if m.window_end_s < m.window_start_s {
            return Err(invalid(
                "metrics.window_end_s",
                format!(
                    "must not be before metrics.window_start_s ({} < {})",
                    m.window_end_s, m.window_start_s
                ),
            ));
        }

        let l = &self.loop_;
        LOOP_DEADLINE_FRACTION.check(l.deadline_fraction)?;
        if let Some(cycles) = l.max_consecutive_misses {
            LOOP_MAX_CONSECUTIVE_MISSES.check_integer(cycles.into())?;
        }
        if let Some(ms) = l.controller_lost_after_ms {
            LOOP_CONTROLLER_LOST_AFTER_MS.check(ms)?;
            if l.max_consecutive_misses.is_some() {
                return Err(invalid(
                    "loop.controller_lost_after_ms",
                    "is the same limit as loop.max_consecutive_misses (a time instead of a \
                     count of cycles): set one of them, not both",
                ));
            }
        }
        LOOP_WATCHDOG_MS.check_integer(l.watchdog_ms.into())?;
        LOOP_SPIN_US.check_integer(l.spin_us.into())?;
        LOOP_CONNECT_TIMEOUT_MS.check_integer(l.connect_timeout_ms.into())?;
        if l.link_wait == WaitStrategy::Spin {
            return Err(invalid(
                "loop.link_wait",
                "\"spin\" is refused: a link end runs SCHED_OTHER beside Zenoh's own threads, \
                 which a spinning one starves (a round trip's p99 of 2.8 ms at 200 Hz over a veth \
                 pair on 2 CPUs, against 0.5 ms yielding); use \"yield\" or \"event\"",
            ));
        }
        check_logger_buffer(l.logger_buffer)?;
        if l.actuation == Some(ActuationMode::AtArrival) && !l.deadline_mode() {
            return Err(invalid(
                "loop.actuation",
                "at_arrival needs deadline mode with pacing (lockstep applies every torque over \
                 its whole sample, which is what makes it equal to `anpid sim`)",
            ));
        }
        if l.late == LatePolicy::Apply && l.resolved_actuation() != ActuationMode::AtArrival {
            return Err(invalid(
                "loop.late",
                "apply needs loop.actuation = \"at_arrival\" in deadline mode (a late torque acts \
                 from its arrival instant)",
            ));
        }
        if l.paced && l.spin_us.saturating_mul(1000) >= self.period_ns() {
            return Err(invalid(
                "loop.spin_us",
                format!(
                    "must be shorter than the period ({} µs ≥ {} µs)",
                    l.spin_us,
                    self.period_ns() / 1000
                ),
            ));
        }

        if l.paced && l.watchdog_ms.saturating_mul(1_000_000) <= self.period_ns() {
            return Err(invalid(
                "loop.watchdog_ms",
                format!(
                    "must be longer than the period when paced ({} ms ≤ {} ms): the controller \
                     and the logger take a silence this long between two states for a dead plant",
                    l.watchdog_ms,
                    number(run.ts_s * 1e3)
                ),
            ));
        }

        for (name, rt) in [
            ("plant", &self.rt.plant),
            ("controller", &self.rt.controller),
            ("logger", &self.rt.logger),
        ] {
            rt.validate().map_err(|error| {
                let field = match error {
                    RtSettingsError::FifoPriorityOutOfRange(_) => "fifo_priority",
                    RtSettingsError::ZeroTimerSlack | RtSettingsError::TimerSlackTooLarge(_) => {
                        "timer_slack_ns"
                    }
                    RtSettingsError::NegativeCpuDmaLatency(_) => "cpu_dma_latency_us",
                };
                Invalid {
                    key: format!("rt.{name}.{field}"),
                    reason: error.into(),
                }
            })?;
            let key = |field: &str| format!("rt.{name}.{field}");
            if let Some(cpu) = rt.cpu {
                RT_CPU.check_integer_at(&key("cpu"), cpu as i128)?;
            }
            if let Some(priority) = rt.fifo_priority {
                RT_FIFO_PRIORITY.check_integer_at(&key("fifo_priority"), priority.into())?;
            }
            RT_PREFAULT_STACK_KIB
                .check_integer_at(&key("prefault_stack_kib"), rt.prefault_stack_kib as i128)?;
            RT_PREFAULT_HEAP_KIB
                .check_integer_at(&key("prefault_heap_kib"), rt.prefault_heap_kib as i128)?;
            if let Some(slack) = rt.timer_slack_ns {
                RT_TIMER_SLACK_NS.check_integer_at(&key("timer_slack_ns"), slack.into())?;
            }
            if rt.cpu_dma_latency_us != rt_settings::LEAVE_CPU_DMA_LATENCY {
                RT_CPU_DMA_LATENCY_US
                    .check_integer_at(&key("cpu_dma_latency_us"), rt.cpu_dma_latency_us.into())?;
            }
        }

        let log = &self.log;
        LOG_SCENE_RATE_HZ.check(log.scene_rate_hz)?;
        LOG_LIVE_RATE_HZ.check(log.live_rate_hz)?;
        LOG_FLUSH_INTERVAL_MS.check_integer(log.flush_interval_ms.into())?;
        LOG_ZSTD_LEVEL.check_integer(log.zstd_level.into())?;
        LOG_SUMMARY_INTERVAL_S.check(log.summary_interval_s)?;
        LOG_SNAPSHOT_INTERVAL_S.check(log.snapshot_interval_s)?;
        Ok(())
    }

    /// `[model]`, `[ct]`, `[anpid_plus]` and `[anpid_link]`.
    fn validate_controllers_beyond_the_paper(&self) -> Result<(), Invalid> {
        use ranges::*;
        let m = &self.model;
        let c = &self.ct;
        let p = &self.anpid_plus;
        let l = &self.anpid_link;
        for (range, value) in [
            (MODEL_L1, m.l1),
            (MODEL_L2, m.l2),
            (MODEL_M1, m.m1),
            (MODEL_M2, m.m2),
            (MODEL_A1, m.a1),
            (MODEL_A2, m.a2),
            (MODEL_G, m.g),
            (MODEL_MASS_SCALE, m.mass_scale),
            (CT_KP, c.kp),
            (CT_KD, c.kd),
            (ANPID_PLUS_K1, p.k1),
            (ANPID_PLUS_K2, p.k2),
            (ANPID_PLUS_ALPHA0, p.alpha0),
            (ANPID_PLUS_BETA0, p.beta0),
            (ANPID_PLUS_ALPHA_W, p.alpha_w),
            (ANPID_PLUS_BETA_W, p.beta_w),
            (ANPID_PLUS_MBAR, p.mbar),
            (ANPID_LINK_K1, l.k1),
            (ANPID_LINK_K2, l.k2),
            (ANPID_LINK_ALPHA0, l.alpha0),
            (ANPID_LINK_BETA0, l.beta0),
            (ANPID_LINK_K0_MAX, l.k0_max),
            (ANPID_LINK_ALPHA_W, l.alpha_w),
            (ANPID_LINK_BETA_W, l.beta_w),
            (ANPID_LINK_MBAR, l.mbar),
            (ANPID_LINK_AGE_WEIGHT, l.age_weight),
            (ANPID_LINK_DELAY_S, l.delay_s),
            (ANPID_LINK_HORIZON_MAX_S, l.horizon_max_s),
            (ANPID_LINK_ACCEL_REF, l.accel_ref),
            (ANPID_LINK_ACCEL_MEAS, l.accel_meas),
            (ANPID_LINK_BACKOFF_S, l.backoff_s),
            (ANPID_LINK_BACKOFF_POWER, l.backoff_power),
            (ANPID_LINK_EQUALIZE_S, l.equalize_s),
            (ANPID_LINK_NET_PREDICT, l.net_predict),
            (ANPID_LINK_BETA_FF, l.beta_ff),
        ] {
            range.check(value)?;
        }
        let scaled = [
            ("model.m1", m.m1 * m.mass_scale),
            ("model.m2", m.m2 * m.mass_scale),
        ];
        for (key, mass) in scaled {
            if !MODEL_M1.contains(mass) {
                return Err(invalid(
                    key,
                    format!(
                        "times model.mass_scale must be in {} (got {})",
                        MODEL_M1.describe(),
                        number(mass)
                    ),
                ));
            }
        }
        for (input, row) in p.rbf.centers.iter().enumerate() {
            for (index, value) in row.iter().enumerate() {
                RBF_CENTERS
                    .check_at(&format!("anpid_plus.rbf.centers[{input}][{index}]"), *value)?;
            }
        }
        for (input, value) in p.rbf.widths.iter().enumerate() {
            RBF_WIDTHS.check_at(&format!("anpid_plus.rbf.widths[{input}]"), *value)?;
        }
        for (input, row) in l.rbf.centers.iter().enumerate() {
            for (index, value) in row.iter().enumerate() {
                RBF_CENTERS
                    .check_at(&format!("anpid_link.rbf.centers[{input}][{index}]"), *value)?;
            }
        }
        for (input, value) in l.rbf.widths.iter().enumerate() {
            RBF_WIDTHS.check_at(&format!("anpid_link.rbf.widths[{input}]"), *value)?;
        }
        Ok(())
    }

    fn validate_reference(&self) -> Result<(), Invalid> {
        use ranges::*;
        let point = |name: &str, p: &[f64; 2]| -> Result<(), Invalid> {
            for (axis, value) in p.iter().enumerate() {
                REFERENCE_POINT.check_at(&format!("reference.{name}[{axis}]"), *value)?;
            }
            Ok(())
        };
        match &self.reference {
            ReferenceSpec::Multistep {
                lead_in,
                cycle,
                hold_s,
                move_s,
            } => {
                REFERENCE_LEAD_IN.check_integer(lead_in.len() as i128)?;
                REFERENCE_CYCLE.check_integer(cycle.len() as i128)?;
                for (index, p) in lead_in.iter().enumerate() {
                    point(&format!("lead_in[{index}]"), p)?;
                }
                for (index, p) in cycle.iter().enumerate() {
                    point(&format!("cycle[{index}]"), p)?;
                }
                REFERENCE_HOLD_S.check(*hold_s)?;
                REFERENCE_MOVE_S.check(*move_s)?;
            }
            ReferenceSpec::Circle {
                center,
                radius,
                frequency_hz,
            } => {
                point("center", center)?;
                REFERENCE_RADIUS.check(*radius)?;
                REFERENCE_FREQUENCY_HZ.check(*frequency_hz)?;
            }
            ReferenceSpec::Line {
                from,
                to,
                start_s,
                duration_s,
            } => {
                point("from", from)?;
                point("to", to)?;
                REFERENCE_START_S.check(*start_s)?;
                REFERENCE_DURATION_S.check(*duration_s)?;
            }
            ReferenceSpec::ViaPoint {
                from,
                via,
                to,
                start_s,
                duration_s,
            } => {
                point("from", from)?;
                point("via", via)?;
                point("to", to)?;
                REFERENCE_START_S.check(*start_s)?;
                REFERENCE_DURATION_S.check(*duration_s)?;
            }
        }
        const TOLERANCE_M: f64 = 1e-9;
        // Far above the rounding of a sampled point (≈ 1e-16 m), so that a path proven inside
        // by its bounds is never one a sample would put outside.
        const ROUNDING_MARGIN_M: f64 = 1e-12;
        let (inner, outer) = self.arm.workspace();
        let reachable = |x: &Vector2<f64>| {
            let r = x.norm();
            r >= inner - TOLERANCE_M && r <= outer + TOLERANCE_M
        };
        for p in self.reference.key_points() {
            let x = Vector2::new(p[0], p[1]);
            if !reachable(&x) {
                return Err(invalid(
                    "reference",
                    format!(
                        "point ({}, {}) is at r = {:.4} m, outside the workspace [{inner}, {outer}] m",
                        p[0],
                        p[1],
                        x.norm()
                    ),
                ));
            }
        }
        // A path inside by its shape needs no samples: for a 25 s circle they were a quarter of
        // `sim`'s start-up.
        let inside_by_shape = self.reference.distance_bounds().is_some_and(|(near, far)| {
            near >= inner - TOLERANCE_M + ROUNDING_MARGIN_M
                && far <= outer + TOLERANCE_M - ROUNDING_MARGIN_M
        });
        let samples = if inside_by_shape { 0 } else { self.cycles() };
        let stride = (samples / 20_000).max(1);
        for k in (0..samples).step_by(stride as usize) {
            let t = k as f64 * self.run.ts_s;
            let x = self.reference.sample(t).x;
            if !reachable(&x) {
                return Err(invalid(
                    "reference",
                    format!(
                        "the path leaves the workspace [{inner}, {outer}] m at t = {t} s: ({:.4}, {:.4}) is at r = {:.4} m",
                        x.x,
                        x.y,
                        x.norm()
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// The logger's buffer depth, bounded by the shared memory it makes the channels map.
fn check_logger_buffer(depth: usize) -> Result<(), Invalid> {
    use ranges::{LOGGER_SHM_LIMIT_BYTES, LOOP_LOGGER_BUFFER};
    if depth == 0 {
        return LOOP_LOGGER_BUFFER.check_integer(0);
    }
    let bytes = crate::wire::channels_shm_bytes(depth);
    if bytes <= LOGGER_SHM_LIMIT_BYTES {
        return Ok(());
    }
    Err(invalid(
        LOOP_LOGGER_BUFFER.key,
        format!(
            "must be in {}: {depth} samples would make the state, command and cycle channels map \
             about {} ({bytes} bytes) of shared memory, more than the {} ({LOGGER_SHM_LIMIT_BYTES} \
             bytes) allowed",
            LOOP_LOGGER_BUFFER.describe(),
            human_bytes(bytes),
            human_bytes(LOGGER_SHM_LIMIT_BYTES)
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_file_parses_and_validates() {
        for (name, _) in BUILTIN_FILES {
            let config = Config::builtin(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(
                config.run.scenario,
                if name == "default" {
                    "case2_circle"
                } else {
                    name
                }
            );
        }
    }

    #[test]
    fn shipped_scenarios_hold_the_spec_values() {
        let spec = Config::default();
        let case2 = Config::builtin("case2_circle").unwrap();
        assert_eq!(case2.arm, spec.arm);
        assert_eq!(case2.controller, spec.controller);
        assert_eq!(case2.rbf, spec.rbf);
        assert_eq!(case2.noise, spec.noise);
        assert_eq!(case2.reference, ReferenceSpec::case2_circle());
        assert_eq!(case2.run, spec.run);
        assert_eq!(case2.metrics, spec.metrics);
        assert_eq!(
            Config::builtin("case1_multistep").unwrap().reference,
            ReferenceSpec::case1_multistep()
        );
        assert_eq!(
            Config::builtin("case3_line").unwrap().reference,
            ReferenceSpec::case3_line()
        );
        assert_eq!(
            Config::builtin("case3_obstacle").unwrap().reference,
            ReferenceSpec::case3_obstacle()
        );
        assert_eq!(Config::builtin("case1_multistep").unwrap().cycles(), 25001);
    }

    #[test]
    fn the_controller_lost_limit_is_one_limit_given_as_a_count_or_a_time() {
        let limit = |sets: &[&str], rate_hz: f64| {
            let mut overrides: Vec<String> = sets.iter().map(|s| (*s).to_owned()).collect();
            overrides.push(format!("run.ts_s={}", 1.0 / rate_hz));
            let config = Config::from_text("test", "", &overrides).unwrap();
            config.loop_.miss_limit(config.run.ts_s)
        };
        // The default is 50 ms at every rate: the old 50 cycles at 1 kHz.
        assert_eq!(limit(&[], 1000.0).cycles, 50);
        assert_eq!(limit(&[], 10_000.0).cycles, 500);
        assert_eq!(limit(&[], 3000.0).cycles, 150);
        assert_eq!(limit(&[], 50_000.0).cycles, 2500);
        assert!(matches!(
            limit(&[], 1000.0).source,
            MissLimitSource::DefaultTime { ms } if ms == 50.0
        ));
        // A time that is not a whole number of periods is rounded up; a positive one is never 0.
        assert_eq!(
            limit(&["loop.controller_lost_after_ms=2.5"], 1000.0).cycles,
            3
        );
        assert_eq!(
            limit(&["loop.controller_lost_after_ms=1e-6"], 1000.0).cycles,
            1
        );
        // Either key replaces the default; 0 in either disables the stop.
        let count = limit(&["loop.max_consecutive_misses=7"], 10_000.0);
        assert_eq!((count.cycles, count.source), (7, MissLimitSource::Cycles));
        assert_eq!(limit(&["loop.max_consecutive_misses=0"], 1000.0).cycles, 0);
        assert_eq!(
            limit(&["loop.controller_lost_after_ms=0"], 1000.0).cycles,
            0
        );
        assert_eq!(
            limit(&["loop.max_consecutive_misses=7"], 1000.0).to_string(),
            "loop.max_consecutive_misses = 7"
        );
        assert_eq!(
            limit(&["loop.controller_lost_after_ms=20"], 1000.0).to_string(),
            "loop.controller_lost_after_ms = 20 ms, 20 cycles"
        );
        assert_eq!(
            limit(&[], 10_000.0).to_string(),
            "loop.controller_lost_after_ms = 50 ms (the default), 500 cycles"
        );
        // Both at once are refused, as is a negative time.
        for both in [
            &[
                "loop.max_consecutive_misses=5",
                "loop.controller_lost_after_ms=5",
            ][..],
            &[
                "loop.max_consecutive_misses=0",
                "loop.controller_lost_after_ms=0",
            ][..],
        ] {
            let overrides: Vec<String> = both.iter().map(|s| (*s).to_owned()).collect();
            let error = Config::from_text("test", "", &overrides)
                .unwrap_err()
                .to_string();
            assert!(error.contains("set one of them, not both"), "{error}");
        }
        // A file's limit in one form is replaced by a --set of the other (a log's stored
        // configuration under `replay --what-if --set`); both in the file are refused.
        let file = "[loop]\nmax_consecutive_misses = 50\n";
        let config =
            Config::from_text("f.toml", file, &["loop.controller_lost_after_ms=20".into()])
                .unwrap();
        assert_eq!(config.loop_.max_consecutive_misses, None);
        assert_eq!(config.loop_.miss_limit(config.run.ts_s).cycles, 20);
        let both = "[loop]\nmax_consecutive_misses = 50\ncontroller_lost_after_ms = 20\n";
        let error = Config::from_text("f.toml", both, &[])
            .unwrap_err()
            .to_string();
        assert!(error.contains("set one of them, not both"), "{error}");
        let error = Config::from_text("test", "", &["loop.controller_lost_after_ms=-1".into()])
            .unwrap_err()
            .to_string();
        assert!(error.contains("loop.controller_lost_after_ms"), "{error}");
    }

    #[test]
    fn overrides_set_any_key() {
        let config = Config::builtin("case2_circle").unwrap();
        let text = config.to_toml();
        let changed = Config::from_text(
            "x.toml",
            &text,
            &[
                "arm.l1=0.25".into(),
                "run.controller=cpid".into(),
                "reference.center=[0.25, 0.0]".into(),
            ],
        )
        .unwrap();
        assert_eq!(changed.arm.l1, 0.25);
        assert_eq!(changed.run.controller, ControllerKind::Cpid);
    }

    #[test]
    fn errors_name_the_key_and_line() {
        let text = "[run]\nts_s = 0.001\n\n[arm]\nl1 = -0.2\n";
        let error = Config::from_text("bad.toml", text, &[])
            .unwrap_err()
            .to_string();
        assert!(error.contains("bad.toml:5"), "{error}");
        assert!(error.contains("arm.l1"), "{error}");

        let error = Config::from_text("bad.toml", "[arm]\nlength = 1.0\n", &[])
            .unwrap_err()
            .to_string();
        assert!(error.contains("length"), "{error}");
        assert!(error.contains("line 2"), "{error}");

        let error = Config::from_text("ok.toml", "", &["arm.m1=nan".into()])
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("--set") && error.contains("arm.m1"),
            "{error}"
        );
    }

    #[test]
    fn a_reference_outside_the_workspace_is_rejected() {
        let error = Config::from_text("x.toml", "", &["reference.radius=0.3".into()])
            .unwrap_err()
            .to_string();
        assert!(error.contains("workspace"), "{error}");
    }

    #[test]
    fn a_circle_with_its_axis_points_inside_is_still_rejected_where_it_leaves() {
        // Its four axis points lie in the workspace [0.1, 0.5] m; the point nearest the origin,
        // at r = 0.083 m, does not.
        let error = Config::from_text(
            "x.toml",
            "",
            &[
                "reference.center=[0.2, 0.2]".into(),
                "reference.radius=0.2".into(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(error.contains("the path leaves the workspace"), "{error}");
    }

    fn rejection(text: &str, overrides: &[&str]) -> (String, String) {
        let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        match Config::from_text("t.toml", text, &overrides) {
            Err(ConfigError::Invalid { key, reason, .. }) => (key, reason.to_string()),
            other => panic!("{overrides:?} not rejected by validation: {other:?}"),
        }
    }

    #[test]
    fn a_scenario_is_a_plain_word() {
        for bad in [
            "\"../../escaped\"",
            "\"/tmp/abs\"",
            "\"\"",
            "\"a b\"",
            "\"x.y\"",
            "\"caf\u{e9}\"",
        ] {
            let (key, _) = rejection("", &[&format!("run.scenario={bad}")]);
            assert_eq!(key, "run.scenario", "{bad}");
        }
        let long = "a".repeat(300);
        let (_, reason) = rejection("", &[&format!("run.scenario=\"{long}\"")]);
        assert!(reason.contains("300 characters"), "{reason}");
        let hostile = format!("{}/..", "b".repeat(300));
        let (_, reason) = rejection("", &[&format!("run.scenario=\"{hostile}\"")]);
        assert!(reason.chars().count() < 250, "{reason}");
        for good in ["case2_circle", "A-1", &"z".repeat(64)] {
            Config::from_text("t.toml", "", &[format!("run.scenario=\"{good}\"")]).unwrap();
        }
    }

    #[test]
    fn the_sample_and_step_counts_are_bounded() {
        let (key, reason) = rejection("", &["run.duration_s=1e6", "run.ts_s=1e-6"]);
        assert_eq!(key, "run.duration_s");
        assert!(reason.contains("1e12 samples"), "{reason}");
        let (key, reason) = rejection("", &["run.duration_s=1e5", "run.substeps=1000"]);
        assert_eq!(key, "run.substeps");
        assert!(reason.contains("1e11 RK4 steps"), "{reason}");
        // The longest run at 1 kHz with the default substeps is allowed.
        let longest = Config::from_text("t.toml", "", &["run.duration_s=999999".into()]).unwrap();
        assert_eq!(longest.cycles(), 999_999_001);
    }

    #[test]
    fn paced_loops_keep_spin_and_watchdog_consistent_with_the_period() {
        let (key, _) = rejection("", &["run.ts_s=1e-4", "loop.spin_us=100"]);
        assert_eq!(key, "loop.spin_us");
        let (key, reason) = rejection("", &["run.ts_s=0.5", "loop.watchdog_ms=500"]);
        assert_eq!(key, "loop.watchdog_ms");
        assert!(reason.contains("500 ms ≤ 500 ms"), "{reason}");
        // Free-running, neither applies.
        Config::from_text(
            "t.toml",
            "",
            &[
                "loop.paced=false".into(),
                "run.ts_s=0.5".into(),
                "loop.watchdog_ms=500".into(),
            ],
        )
        .unwrap();
    }

    #[test]
    fn every_rt_table_goes_through_rt_settings_validate() {
        for process in ["plant", "controller", "logger"] {
            let (key, reason) = rejection("", &[&format!("rt.{process}.timer_slack_ns=0")]);
            assert_eq!(key, format!("rt.{process}.timer_slack_ns"));
            assert!(reason.contains("reset the slack"), "{reason}");
            let (key, _) = rejection("", &[&format!("rt.{process}.fifo_priority=100")]);
            assert_eq!(key, format!("rt.{process}.fifo_priority"));
        }
        let text = "[rt.controller]\ncpu = 0\ntimer_slack_ns = 0\n";
        let error = Config::from_text("rt.toml", text, &[])
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("rt.toml:3: rt.controller.timer_slack_ns:"),
            "{error}"
        );
    }

    #[test]
    fn the_logger_buffer_is_bounded_by_its_shared_memory() {
        let (key, reason) = rejection("", &["loop.logger_buffer=1000000000000"]);
        assert_eq!(key, "loop.logger_buffer");
        assert!(
            reason.contains("PiB") && reason.contains("1.0 GiB"),
            "{reason}"
        );
        let (_, reason) = rejection("", &["loop.logger_buffer=0"]);
        assert!(reason.contains("(got 0)"), "{reason}");
    }

    #[test]
    fn array_entries_point_at_the_line_of_their_array() {
        let text = "[rbf]\nwidths = [1.0, 0.0, 6.0, 6.0]\n";
        let error = Config::from_text("w.toml", text, &[])
            .unwrap_err()
            .to_string();
        assert!(error.starts_with("w.toml:2: rbf.widths[1]:"), "{error}");
        let error = Config::from_text("w.toml", "", &["rbf.widths=[1.0, 0.0, 6.0, 6.0]".into()])
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("--set rbf.widths=[1.0, 0.0, 6.0, 6.0]: rbf.widths[1]:"),
            "{error}"
        );
    }

    #[test]
    fn parse_errors_quote_a_bounded_excerpt_of_the_line() {
        let long_line = format!("[arm]\nl1 = [{}x]\n", "1.0, ".repeat(100_000));
        let error = Config::from_text("long.toml", &long_line, &[]).unwrap_err();
        let message = error.to_string();
        assert!(message.len() < 600, "{} bytes: {message}", message.len());
        assert!(message.contains("long.toml, line 2"), "{message}");
        let ConfigError::Parse { excerpt, .. } = &error else {
            panic!("{error:?}")
        };
        let excerpt = excerpt.as_deref().unwrap();
        assert!(excerpt.starts_with('…'), "{excerpt}");
        assert!(excerpt.chars().count() <= ranges::MAX_EXCERPT_CHARS + 2);

        let error = Config::from_text("s.toml", "[run]\nscenario = 5\n", &[])
            .unwrap_err()
            .to_string();
        assert_eq!(
            error,
            "s.toml, line 2, column 12: invalid type: integer `5`, expected a string (at `scenario = 5`)"
        );
        // A huge value quoted inside the message itself is cut too.
        let huge = format!("[run]\nsubsteps = \"{}\"\n", "t".repeat(100_000));
        let message = Config::from_text("h.toml", &huge, &[])
            .unwrap_err()
            .to_string();
        assert!(message.len() < 600, "{} bytes", message.len());
        let set = format!("run.substeps=\"{}\"", "u".repeat(100_000));
        let message = Config::from_text("h.toml", "", &[set])
            .unwrap_err()
            .to_string();
        assert!(message.len() < 600, "{} bytes", message.len());
    }

    #[test]
    fn oversized_unreadable_and_binary_inputs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.toml");
        std::fs::write(&big, vec![b'#'; ranges::MAX_CONFIG_BYTES as usize + 1]).unwrap();
        let error = Config::load(Some(&big), &[]).unwrap_err();
        assert!(matches!(error, ConfigError::TooLarge { .. }), "{error}");
        assert!(error.to_string().contains("larger than 1 MiB"), "{error}");
        let exactly = dir.path().join("exactly.toml");
        std::fs::write(&exactly, vec![b'#'; ranges::MAX_CONFIG_BYTES as usize]).unwrap();
        Config::load(Some(&exactly), &[]).unwrap();

        // A device that never ends is refused before it is read.
        let error = Config::load(Some(Path::new("/dev/zero")), &[]).unwrap_err();
        assert!(matches!(error, ConfigError::NotAFile(_)), "{error}");
        assert!(error.to_string().contains("character device"), "{error}");

        let error = Config::load(Some(dir.path()), &[]).unwrap_err();
        assert!(matches!(error, ConfigError::IsDirectory { .. }), "{error}");

        let binary = dir.path().join("binary.toml");
        std::fs::write(&binary, b"[run]\nscenario = \"\xff\"\n").unwrap();
        let error = Config::load(Some(&binary), &[]).unwrap_err();
        assert_eq!(
            error.to_string(),
            format!(
                "{} is not UTF-8 text (invalid byte at offset 18)",
                binary.display()
            )
        );

        let missing = Config::load(Some(Path::new("/nonexistent/x.toml")), &[]).unwrap_err();
        assert_eq!(
            missing.to_string(),
            "cannot read config file /nonexistent/x.toml"
        );
        assert!(std::error::Error::source(&missing).is_some());

        let error = Config::from_text("log metadata", &"#".repeat(2 << 20), &[]).unwrap_err();
        assert!(matches!(error, ConfigError::TooLarge { .. }), "{error}");
    }
}
