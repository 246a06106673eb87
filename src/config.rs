//! The configuration: one TOML schema for every process, `--set section.key=value` overrides,
//! and validation that names the offending key (with file and line where they are known).
//!
//! Every section's `Default` holds the values of `spec/controller.md`, so a file only needs the
//! keys it changes; the shipped files in `config/` nevertheless list every key, commented.

use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::arm::{ArmParams, Elbow};
use crate::control::ControllerKind;
use crate::control::ControllerParams;
use crate::control::rbf::RbfParams;
use crate::noise::NoiseParams;
use crate::reference::ReferenceSpec;
use crate::rt::RtSettings;

/// The scenario files shipped in `config/`, built into the binary so that `table1` and the
/// defaults work from any directory.
pub const BUILTIN_FILES: [(&str, &str); 5] = [
    ("default", include_str!("../config/default.toml")),
    (
        "case1_multistep",
        include_str!("../config/case1_multistep.toml"),
    ),
    ("case2_circle", include_str!("../config/case2_circle.toml")),
    ("case3_line", include_str!("../config/case3_line.toml")),
    (
        "case3_obstacle",
        include_str!("../config/case3_obstacle.toml"),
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
    /// Consecutive deadline misses after which the controller is declared lost.
    pub max_consecutive_misses: u32,
    /// Lockstep: how long the plant waits for a torque before ending the run with an error.
    pub watchdog_ms: u64,
    /// Sleep to tick − spin_us, then spin to the tick (0 = sleep only).
    pub spin_us: u64,
    /// After a wake-up more than a period late: skip the passed ticks or catch up.
    pub overrun: Overrun,
    pub plant_wait: WaitStrategy,
    pub controller_wait: WaitStrategy,
    /// How long the processes wait for each other to connect.
    pub connect_timeout_ms: u64,
    /// Depth of the logger's subscriber buffers, in samples.
    pub logger_buffer: usize,
}

impl Default for LoopSettings {
    fn default() -> Self {
        Self {
            paced: true,
            mode: LoopMode::Deadline,
            deadline_fraction: 0.5,
            fallback: Fallback::Hold,
            max_consecutive_misses: 50,
            watchdog_ms: 2000,
            spin_us: 0,
            overrun: Overrun::Skip,
            plant_wait: WaitStrategy::Event,
            controller_wait: WaitStrategy::Event,
            connect_timeout_ms: 10_000,
            logger_buffer: 16_384,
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
        }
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
            noise: NoiseParams::default(),
            reference: ReferenceSpec::case2_circle(),
            metrics: MetricsSettings::default(),
            loop_: LoopSettings::default(),
            rt: RtSection::default(),
            log: LogSettings::default(),
        }
    }
}

/// Why a configuration could not be loaded. Every variant names where the problem is.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {reason}")]
    Read {
        path: PathBuf,
        reason: std::io::Error,
    },
    #[error("{origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("--set {assignment}: {reason}")]
    Override { assignment: String, reason: String },
    #[error("{location}: {key}: {reason}")]
    Invalid {
        key: String,
        reason: String,
        location: String,
    },
    #[error("unknown built-in scenario `{0}` (expected one of {names})", names = builtin_names())]
    UnknownBuiltin(String),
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
    pub reason: String,
}

fn invalid(key: &str, reason: impl Into<String>) -> Invalid {
    Invalid {
        key: key.to_owned(),
        reason: reason.into(),
    }
}

/// Where a configuration came from, so that errors can point at it.
#[derive(Debug, Clone, Default)]
struct Source {
    origin: String,
    text: String,
    overridden: Vec<String>,
}

impl Source {
    /// `file:line` of a key, `--set` if an override set it, or `default`.
    fn locate(&self, key: &str) -> String {
        if self
            .overridden
            .iter()
            .any(|set| key == set || key.starts_with(&format!("{set}.")))
        {
            return "--set".into();
        }
        match line_of_key(&self.text, key) {
            Some(line) => format!("{}:{line}", self.origin),
            None => format!("{} (default value)", self.origin),
        }
    }
}

/// The 1-based line on which `section.key` is assigned, by a line scan of the TOML text.
fn line_of_key(text: &str, dotted: &str) -> Option<usize> {
    let (section, key) = dotted.rsplit_once('.').unwrap_or(("", dotted));
    let mut current = String::new();
    let mut section_line = None;
    for (index, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if let Some(header) = line.strip_prefix('[') {
            current = header
                .trim_end_matches(|c: char| c != ']')
                .trim_end_matches(']')
                .trim()
                .to_owned();
            if current == section {
                section_line = Some(index + 1);
            }
            continue;
        }
        if let Some((lhs, _)) = line.split_once('=')
            && current == section
            && lhs.trim() == key
        {
            return Some(index + 1);
        }
    }
    section_line.filter(|_| !key.is_empty())
}

/// Parses a `--set` right-hand side as a TOML value, or takes it as a bare string.
fn parse_override_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("value = {raw}"))
        .ok()
        .and_then(|mut table| table.remove("value"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()))
}

fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<String, ConfigError> {
    let fail = |reason: &str| ConfigError::Override {
        assignment: assignment.to_owned(),
        reason: reason.to_owned(),
    };
    let (path, raw) = assignment
        .split_once('=')
        .ok_or_else(|| fail("expected section.key=value"))?;
    let path = path.trim();
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|part| part.is_empty()) {
        return Err(fail("the key must be a dotted path such as arm.l1"));
    }
    let (leaf, sections) = parts.split_last().ok_or_else(|| fail("empty key"))?;
    let mut cursor = table;
    for section in sections {
        let entry = cursor
            .entry(section.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cursor = entry
            .as_table_mut()
            .ok_or_else(|| fail(&format!("`{section}` is a value, not a section")))?;
    }
    cursor.insert(leaf.to_string(), parse_override_value(raw.trim()));
    Ok(path.to_owned())
}

fn decode(origin: &str, text: &str) -> Result<Config, ConfigError> {
    toml::from_str::<Config>(text).map_err(|error| ConfigError::Parse {
        origin: origin.to_owned(),
        message: error.to_string().trim_end().to_owned(),
    })
}

impl Config {
    /// A configuration shipped in `config/`, by name (`default`, `case1_multistep`, …).
    pub fn builtin(name: &str) -> Result<Self, ConfigError> {
        let (_, text) = BUILTIN_FILES
            .iter()
            .find(|(builtin, _)| *builtin == name)
            .ok_or_else(|| ConfigError::UnknownBuiltin(name.to_owned()))?;
        Self::from_text(&format!("built-in {name}.toml"), text, &[])
    }

    /// Reads `path` (or the built-in default), applies the overrides in order, and validates.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self, ConfigError> {
        match path {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|reason| ConfigError::Read {
                    path: path.to_owned(),
                    reason,
                })?;
                Self::from_text(&path.display().to_string(), &text, overrides)
            }
            None => {
                let (_, text) = BUILTIN_FILES[0];
                Self::from_text("built-in default.toml", text, overrides)
            }
        }
    }

    /// Parses TOML text from `origin`, applies the overrides, and validates.
    pub fn from_text(origin: &str, text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let mut config = decode(origin, text)?;
        let mut source = Source {
            origin: origin.to_owned(),
            text: text.to_owned(),
            overridden: Vec::new(),
        };
        if !overrides.is_empty() {
            // Overrides apply to the resolved configuration, so that a key left at its default
            // in the file (or a whole missing section) can be set too.
            let mut table = toml::Table::try_from(&config).map_err(|error| ConfigError::Parse {
                origin: origin.to_owned(),
                message: error.to_string(),
            })?;
            for assignment in overrides {
                source
                    .overridden
                    .push(apply_override(&mut table, assignment)?);
                config =
                    Config::deserialize(table.clone()).map_err(|error| ConfigError::Override {
                        assignment: assignment.clone(),
                        reason: error.to_string().trim_end().to_owned(),
                    })?;
            }
        }
        config.validate().map_err(|Invalid { key, reason }| {
            let location = source.locate(&key);
            ConfigError::Invalid {
                key,
                reason,
                location,
            }
        })?;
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

    /// The torque deadline after each tick, in ns.
    pub fn deadline_ns(&self) -> u64 {
        (self.run.ts_s * self.loop_.deadline_fraction * 1e9).round() as u64
    }

    /// Checks every value that the schema cannot: finiteness, signs, ranges, reachability.
    pub fn validate(&self) -> Result<(), Invalid> {
        let run = &self.run;
        positive("run.duration_s", run.duration_s)?;
        positive("run.ts_s", run.ts_s)?;
        if run.substeps == 0 {
            return Err(invalid("run.substeps", "must be at least 1 (got 0)"));
        }
        if run.duration_s / run.ts_s > 1e10 {
            return Err(invalid(
                "run.duration_s",
                format!(
                    "{} s at Ts = {} s is more than 1e10 samples",
                    run.duration_s, run.ts_s
                ),
            ));
        }

        let arm = &self.arm;
        for (key, value) in [
            ("arm.l1", arm.l1),
            ("arm.l2", arm.l2),
            ("arm.m1", arm.m1),
            ("arm.m2", arm.m2),
        ] {
            positive(key, value)?;
        }
        non_negative("arm.a1", arm.a1)?;
        non_negative("arm.a2", arm.a2)?;
        finite("arm.g", arm.g)?;

        let c = &self.controller;
        for (key, value) in [
            ("controller.k1", c.k1),
            ("controller.k2", c.k2),
            ("controller.alpha0", c.alpha0),
            ("controller.beta0", c.beta0),
            ("controller.alpha_w", c.alpha_w),
            ("controller.beta_w", c.beta_w),
            ("controller.lambda", c.lambda),
        ] {
            non_negative(key, value)?;
        }
        positive("controller.mbar", c.mbar)?;

        for (input, row) in self.rbf.centers.iter().enumerate() {
            for value in row {
                finite(&format!("rbf.centers[{input}]"), *value)?;
            }
        }
        for value in self.rbf.widths {
            positive("rbf.widths", value)?;
        }

        non_negative("noise.sigma", self.noise.sigma)?;

        self.validate_reference()?;

        let m = &self.metrics;
        non_negative("metrics.window_start_s", m.window_start_s)?;
        non_negative("metrics.window_end_s", m.window_end_s)?;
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
        positive("loop.deadline_fraction", l.deadline_fraction)?;
        if l.deadline_fraction > 1.0 {
            return Err(invalid(
                "loop.deadline_fraction",
                format!(
                    "must be in (0, 1]: the torque is due within its period (got {})",
                    l.deadline_fraction
                ),
            ));
        }
        for (key, value) in [
            (
                "loop.max_consecutive_misses",
                u64::from(l.max_consecutive_misses),
            ),
            ("loop.watchdog_ms", l.watchdog_ms),
            ("loop.connect_timeout_ms", l.connect_timeout_ms),
            ("loop.logger_buffer", l.logger_buffer as u64),
        ] {
            if value == 0 {
                return Err(invalid(key, "must be at least 1 (got 0)"));
            }
        }
        if l.spin_us.saturating_mul(1000) >= self.period_ns() && l.paced {
            return Err(invalid(
                "loop.spin_us",
                format!(
                    "must be shorter than the period ({} µs ≥ {} µs)",
                    l.spin_us,
                    self.period_ns() / 1000
                ),
            ));
        }

        for (name, rt) in [
            ("plant", &self.rt.plant),
            ("controller", &self.rt.controller),
            ("logger", &self.rt.logger),
        ] {
            if let Some(priority) = rt.fifo_priority
                && !(1..=99).contains(&priority)
            {
                return Err(invalid(
                    &format!("rt.{name}.fifo_priority"),
                    format!("must be in 1..=99 (got {priority})"),
                ));
            }
        }

        let log = &self.log;
        positive("log.scene_rate_hz", log.scene_rate_hz)?;
        positive("log.summary_interval_s", log.summary_interval_s)?;
        positive("log.live_rate_hz", log.live_rate_hz)?;
        if log.flush_interval_ms == 0 {
            return Err(invalid(
                "log.flush_interval_ms",
                "must be at least 1 (got 0)",
            ));
        }
        if log.zstd_level > 19 {
            return Err(invalid(
                "log.zstd_level",
                format!("must be in 0..=19 (got {})", log.zstd_level),
            ));
        }
        Ok(())
    }

    fn validate_reference(&self) -> Result<(), Invalid> {
        match &self.reference {
            ReferenceSpec::Multistep {
                lead_in,
                cycle,
                hold_s,
                move_s,
            } => {
                if lead_in.is_empty() {
                    return Err(invalid("reference.lead_in", "needs at least one point"));
                }
                for p in lead_in.iter().chain(cycle) {
                    finite("reference.lead_in", p[0])?;
                    finite("reference.lead_in", p[1])?;
                }
                non_negative("reference.hold_s", *hold_s)?;
                positive("reference.move_s", *move_s)?;
            }
            ReferenceSpec::Circle {
                center,
                radius,
                frequency_hz,
            } => {
                finite("reference.center", center[0])?;
                finite("reference.center", center[1])?;
                positive("reference.radius", *radius)?;
                finite("reference.frequency_hz", *frequency_hz)?;
            }
            ReferenceSpec::Line {
                from,
                to,
                start_s,
                duration_s,
            } => {
                for p in [from, to] {
                    finite("reference.from", p[0])?;
                    finite("reference.to", p[1])?;
                }
                non_negative("reference.start_s", *start_s)?;
                positive("reference.duration_s", *duration_s)?;
            }
            ReferenceSpec::ViaPoint {
                from,
                via,
                to,
                start_s,
                duration_s,
            } => {
                for p in [from, via, to] {
                    finite("reference.via", p[0])?;
                    finite("reference.via", p[1])?;
                }
                non_negative("reference.start_s", *start_s)?;
                positive("reference.duration_s", *duration_s)?;
            }
        }
        let (inner, outer) = self.arm.workspace();
        let reachable = |x: &Vector2<f64>| {
            let r = x.norm();
            r >= inner - 1e-9 && r <= outer + 1e-9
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
        let samples = self.cycles();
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

fn finite(key: &str, value: f64) -> Result<(), Invalid> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be a finite number (got {value})"),
        ))
    }
}

fn positive(key: &str, value: f64) -> Result<(), Invalid> {
    finite(key, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be positive (got {value})")))
    }
}

fn non_negative(key: &str, value: f64) -> Result<(), Invalid> {
    finite(key, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must not be negative (got {value})")))
    }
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
}
