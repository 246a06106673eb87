//! CI gates: thresholds from a TOML file, checked against a flat set of named metrics built
//! from a run report ([`run_metrics`]) or a log report ([`log_metrics`]).
//!
//! A gate file holds `<metric>_max = N` and `<metric>_min = N` thresholds and `status = "ok"`;
//! TOML tables and dotted keys are the same thing, so `round_trip_us.p999_max = 500` and
//! `[round_trip_us]` / `p999_max = 500` name the same threshold. Metrics:
//!
//! | metric | meaning |
//! |---|---|
//! | `status` | a run's status (`ok`, `interrupted`, `log_incomplete`… — [`crate::analysis::run_report::RunStatus`]); for a log, `"ok"` when [`LogReport::ok`], else `"failed"` |
//! | `cycles_completed`, `deadline_misses`, `late_torques`, `skipped_ticks`, `lost_records` | counts |
//! | `miss_ratio` | deadline misses / cycles completed |
//! | `achieved_rate_hz` | the plant's achieved rate (run reports only) |
//! | `<stage>_us.<q>` | a latency percentile of a stage (`wake_late`, `period`, `state_transfer`, `compute`, `torque_transfer`, `round_trip`) in µs; `q` is `p50`, `p90`, `p99`, `p999`, `p9999` or `max` |
//! | `wake_late_vs_floor.<q>`, `round_trip_vs_floor.<q>` | the stage's percentile divided by the floor's (`anpid run --baseline` only) |
//! | `tracking.x.ma`, `tracking.x.rms`, `tracking.y.ma`, `tracking.y.rms` | tracking error over the metric window, m |
//!
//! A percentile gate needs enough samples to mean anything: `n·(1 − p) ≥ 10`
//! ([`MIN_TAIL_SAMPLES`]), so p99 needs 1 000 samples and p99.99 100 000; below that the gate
//! fails with that reason instead of passing on a figure the sample cannot resolve.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::analysis::floor::FLOOR_PAIRS;
use crate::analysis::log_report::LogReport;
use crate::analysis::run_report::RunReport;
use crate::platform::latency::{PercentileSummary, Stage};

/// Samples a percentile gate needs beyond its percentile: `n·(1 − p)` must reach this.
pub const MIN_TAIL_SAMPLES: u64 = 10;

/// A percentile of a [`PercentileSummary`], by its metric-name suffix.
#[derive(Debug, Clone, Copy)]
pub struct Quantile {
    pub name: &'static str,
    /// `1 / (1 − p)`: one sample in this many is beyond the percentile; `None` for the max.
    pub one_in: Option<u64>,
    pub pick: fn(&PercentileSummary) -> f64,
}

pub const QUANTILES: [Quantile; 6] = [
    Quantile {
        name: "p50",
        one_in: Some(2),
        pick: |s| s.p50,
    },
    Quantile {
        name: "p90",
        one_in: Some(10),
        pick: |s| s.p90,
    },
    Quantile {
        name: "p99",
        one_in: Some(100),
        pick: |s| s.p99,
    },
    Quantile {
        name: "p999",
        one_in: Some(1000),
        pick: |s| s.p999,
    },
    Quantile {
        name: "p9999",
        one_in: Some(10_000),
        pick: |s| s.p9999,
    },
    Quantile {
        name: "max",
        one_in: None,
        pick: |s| s.max,
    },
];

const COUNT_METRICS: [&str; 7] = [
    "cycles_completed",
    "deadline_misses",
    "late_torques",
    "skipped_ticks",
    "lost_records",
    "miss_ratio",
    "achieved_rate_hz",
];
const STATUS: &str = "status";
const TRACKING_METRICS: [&str; 4] = [
    "tracking.x.ma",
    "tracking.x.rms",
    "tracking.y.ma",
    "tracking.y.rms",
];

fn stage_metric(stage: &str, quantile: &Quantile) -> String {
    format!("{stage}_us.{}", quantile.name)
}

fn floor_metric(stage: &str, quantile: &Quantile) -> String {
    format!("{stage}_vs_floor.{}", quantile.name)
}

/// Every metric name a gate may name, whether or not a given report has it.
pub fn known_metrics() -> Vec<String> {
    let mut names = vec![STATUS.to_owned()];
    names.extend(COUNT_METRICS.iter().map(|name| (*name).to_owned()));
    for stage in Stage::ALL {
        names.extend(QUANTILES.iter().map(|q| stage_metric(stage.name(), q)));
    }
    for pair in &FLOOR_PAIRS {
        names.extend(QUANTILES.iter().map(|q| floor_metric(pair.stage, q)));
    }
    names.extend(TRACKING_METRICS.iter().map(|name| (*name).to_owned()));
    names
}

/// True for the metrics only a run measured with `--baseline` has.
pub fn needs_floor(metric: &str) -> bool {
    FLOOR_PAIRS
        .iter()
        .any(|pair| metric.starts_with(&format!("{}_vs_floor.", pair.stage)))
}

/// A metric's value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum MetricValue {
    Number(f64),
    Text(String),
}

impl std::fmt::Display for MetricValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MetricValue::Number(value) => write!(f, "{}", format_number(*value)),
            MetricValue::Text(text) => write!(f, "\"{text}\""),
        }
    }
}

fn format_number(value: f64) -> String {
    if value.is_finite() && value == value.trunc() && value.abs() < 1e15 {
        format!("{value:.0}")
    } else if value.is_finite() && value.abs() >= 1e-3 {
        format!("{value:.4}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_owned()
    } else {
        format!("{value:e}")
    }
}

/// One named metric.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metric {
    pub value: MetricValue,
    /// For a percentile: `1 / (1 − p)` and the samples behind it.
    pub one_in: Option<u64>,
    pub samples: Option<u64>,
}

/// The flat set of metrics a gate file is checked against.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Metrics {
    /// What was measured, for the gate table and the JUnit file: e.g. ``run 1a2b: case2_circle
    /// with external `python3 pd.py`, lockstep``.
    pub subject: Option<String>,
    pub values: BTreeMap<String, Metric>,
    /// Why a known metric is absent, where the builder knows.
    pub absent: BTreeMap<String, String>,
}

impl Metrics {
    fn number(&mut self, name: &str, value: f64) {
        self.values.insert(
            name.to_owned(),
            Metric {
                value: MetricValue::Number(value),
                one_in: None,
                samples: None,
            },
        );
    }

    fn percentiles(&mut self, name: impl Fn(&Quantile) -> String, summary: &PercentileSummary) {
        for quantile in &QUANTILES {
            self.values.insert(
                name(quantile),
                Metric {
                    value: MetricValue::Number((quantile.pick)(summary)),
                    one_in: quantile.one_in,
                    samples: Some(summary.count),
                },
            );
        }
    }

    fn ratios(&mut self, stage: &str, run: &PercentileSummary, floor: &PercentileSummary) {
        for quantile in &QUANTILES {
            self.values.insert(
                floor_metric(stage, quantile),
                Metric {
                    value: MetricValue::Number((quantile.pick)(run) / (quantile.pick)(floor)),
                    one_in: quantile.one_in,
                    samples: Some(run.count.min(floor.count)),
                },
            );
        }
    }

    fn absent_family(&mut self, names: impl IntoIterator<Item = String>, why: &str) {
        for name in names {
            if !self.values.contains_key(&name) {
                self.absent.insert(name, why.to_owned());
            }
        }
    }

    fn tracking(&mut self, x: (f64, f64), y: (f64, f64)) {
        self.number("tracking.x.ma", x.0);
        self.number("tracking.x.rms", x.1);
        self.number("tracking.y.ma", y.0);
        self.number("tracking.y.rms", y.1);
    }
}

/// The metrics of a run report, including the floor ratios when it carries a floor.
pub fn run_metrics(report: &RunReport) -> Metrics {
    let mut metrics = Metrics {
        subject: Some(format!(
            "run {}: {} with {}, {}",
            report.run_id, report.scenario, report.controller, report.mode
        )),
        ..Metrics::default()
    };
    metrics.values.insert(
        STATUS.to_owned(),
        Metric {
            value: MetricValue::Text(report.status.name().to_owned()),
            one_in: None,
            samples: None,
        },
    );
    metrics.number("cycles_completed", report.cycles_completed as f64);
    metrics.number("deadline_misses", report.deadline_misses as f64);
    metrics.number("late_torques", report.late_torques as f64);
    metrics.number("skipped_ticks", report.skipped_ticks as f64);
    metrics.number("lost_records", report.lost_records as f64);
    metrics.number(
        "miss_ratio",
        report.deadline_misses as f64 / report.cycles_completed.max(1) as f64,
    );
    // Only the plant measures its rate: without its summary there is no rate to gate on.
    if report.counted_from == crate::analysis::run_report::CountedFrom::PlantSummary {
        metrics.number("achieved_rate_hz", report.rate_hz.achieved);
    } else {
        metrics.absent.insert(
            "achieved_rate_hz".to_owned(),
            "the plant left no summary".to_owned(),
        );
    }
    for (stage, summary) in &report.latency_us {
        metrics.percentiles(|q| stage_metric(stage, q), summary);
    }
    if let Some(floor) = &report.baseline {
        for comparison in crate::analysis::floor::compare(floor, &report.latency_us) {
            metrics.ratios(comparison.pair.stage, &comparison.run, &comparison.floor);
        }
    }
    if let Some(tracking) = &report.tracking {
        metrics.tracking(
            (tracking.x.ma, tracking.x.rms),
            (tracking.y.ma, tracking.y.rms),
        );
    }
    let why_no_floor = if report.baseline.is_some() {
        "the floor has no such stage"
    } else {
        "needs a floor: `anpid run --baseline`"
    };
    metrics.absent_family(
        known_metrics().into_iter().filter(|name| needs_floor(name)),
        why_no_floor,
    );
    metrics.absent_family(
        TRACKING_METRICS.iter().map(|name| (*name).to_owned()),
        "no logged command inside the metric window",
    );
    metrics.absent_family(
        known_metrics()
            .into_iter()
            .filter(|name| name.contains("_us.")),
        "no latency recorded (the logger wrote no summary)",
    );
    metrics
}

/// The metrics of a log report. `status` is `"ok"` only when [`LogReport::ok`]: the run carried
/// out its plan, no record is missing, and every stored histogram, verdict and counter agrees
/// with the stamps; else `"failed"`.
pub fn log_metrics(report: &LogReport) -> Metrics {
    let mut metrics = Metrics {
        subject: Some(format!(
            "logged run: {} with {}",
            report.scenario, report.controller
        )),
        ..Metrics::default()
    };
    let ok = report.ok();
    metrics.values.insert(
        STATUS.to_owned(),
        Metric {
            value: MetricValue::Text(if ok { "ok" } else { "failed" }.to_owned()),
            one_in: None,
            samples: None,
        },
    );
    metrics.number("cycles_completed", report.expected_cycles as f64);
    metrics.number("deadline_misses", report.deadline_misses as f64);
    metrics.number("late_torques", report.late_discarded as f64);
    metrics.number("skipped_ticks", report.skipped_ticks as f64);
    metrics.number("lost_records", report.lost_records as f64);
    metrics.number(
        "miss_ratio",
        report.deadline_misses as f64 / report.expected_cycles.max(1) as f64,
    );
    for check in &report.latency {
        metrics.percentiles(|q| stage_metric(check.stage, q), &check.recomputed);
    }
    if let Some(tracking) = &report.tracking {
        metrics.tracking(
            (tracking.x.ma, tracking.x.rms),
            (tracking.y.ma, tracking.y.rms),
        );
    }
    metrics.absent.insert(
        "achieved_rate_hz".to_owned(),
        "a log does not record the achieved rate".to_owned(),
    );
    metrics.absent_family(
        known_metrics().into_iter().filter(|name| needs_floor(name)),
        "a log has no floor: gate `anpid run --baseline` instead",
    );
    metrics.absent_family(
        TRACKING_METRICS.iter().map(|name| (*name).to_owned()),
        "no logged command inside the metric window",
    );
    metrics
}

/// What a threshold requires.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Limit {
    Max(f64),
    Min(f64),
    Equals(String),
}

impl std::fmt::Display for Limit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Limit::Max(limit) => write!(f, "<= {}", format_number(*limit)),
            Limit::Min(limit) => write!(f, ">= {}", format_number(*limit)),
            Limit::Equals(text) => write!(f, "== \"{text}\""),
        }
    }
}

/// One threshold of a gate file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Threshold {
    /// The key as written (dotted), e.g. `round_trip_us.p999_max`.
    pub key: String,
    pub metric: String,
    pub limit: Limit,
    /// `file:line` of the key.
    pub location: String,
}

/// A parsed gate file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GateFile {
    pub origin: String,
    pub thresholds: Vec<Threshold>,
}

/// The largest gate file read: a gate file is a few lines.
pub const MAX_GATE_FILE_BYTES: u64 = 1 << 20;

/// Why a gate file is unusable (bad input: exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum GateFileError {
    #[error("cannot read the gate file {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A FIFO, a device, a directory or a /proc file: only a regular file is read.
    #[error("the gate file {0}")]
    NotAFile(crate::config::input_file::InputFileError),
    #[error(
        "the gate file {path} is larger than {limit} MiB: a gate file is a few lines of TOML \
         (is it the right file?)",
        limit = MAX_GATE_FILE_BYTES >> 20
    )]
    TooLarge { path: PathBuf },
    #[error("{origin} is not valid TOML: {}", source.to_string().trim_end())]
    Parse {
        origin: String,
        #[source]
        source: toml::de::Error,
    },
    #[error(
        "{location}: unknown gate threshold `{key}`; a threshold is `<metric>_max`, \
         `<metric>_min` or `status = \"ok\"`, for a metric such as deadline_misses, \
         miss_ratio, lost_records, round_trip_us.p999, wake_late_us.p99, \
         round_trip_vs_floor.p99 or tracking.x.rms"
    )]
    UnknownKey { key: String, location: String },
    #[error("{location}: `{key}` must be {expected}")]
    WrongType {
        key: String,
        location: String,
        expected: &'static str,
    },
    #[error("{origin} sets no threshold: a gate that checks nothing always passes")]
    Empty { origin: String },
}

fn flatten(table: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
    for (key, value) in table {
        let dotted = if prefix.is_empty() {
            key.clone()
        } else {
            format!("{prefix}.{key}")
        };
        match value {
            toml::Value::Table(inner) => flatten(inner, &dotted, out),
            other => out.push((dotted, other.clone())),
        }
    }
}

impl GateFile {
    /// Reads and parses a gate file.
    pub fn load(path: &Path) -> Result<Self, GateFileError> {
        use std::io::Read as _;
        let read_error = |source| GateFileError::Read {
            path: path.to_owned(),
            source,
        };
        let file = crate::config::input_file::open(path).map_err(|error| match error {
            crate::config::input_file::InputFileError::Open { path, source } => {
                GateFileError::Read { path, source }
            }
            other => GateFileError::NotAFile(other),
        })?;
        let mut text = String::new();
        file.take(MAX_GATE_FILE_BYTES + 1)
            .read_to_string(&mut text)
            .map_err(read_error)?;
        if text.len() as u64 > MAX_GATE_FILE_BYTES {
            return Err(GateFileError::TooLarge {
                path: path.to_owned(),
            });
        }
        Self::parse(&path.display().to_string(), &text)
    }

    /// Parses gate TOML from `origin` (a path, for messages).
    pub fn parse(origin: &str, text: &str) -> Result<Self, GateFileError> {
        let table: toml::Table = toml::from_str(text).map_err(|source| GateFileError::Parse {
            origin: origin.to_owned(),
            source,
        })?;
        let lines = crate::config::key_lines(text);
        let locate = |key: &str| match lines.get(key) {
            Some(line) => format!("{origin}:{line}"),
            None => origin.to_owned(),
        };
        let mut leaves = Vec::new();
        flatten(&table, "", &mut leaves);
        leaves.sort_by_key(|(key, _)| lines.get(key).copied().unwrap_or(usize::MAX));
        let known = known_metrics();
        let mut thresholds = Vec::new();
        for (key, value) in leaves {
            let location = locate(&key);
            let wrong = |expected| GateFileError::WrongType {
                key: key.clone(),
                location: location.clone(),
                expected,
            };
            if key == STATUS {
                let toml::Value::String(text) = value else {
                    return Err(wrong("a string, e.g. status = \"ok\""));
                };
                thresholds.push(Threshold {
                    metric: key.clone(),
                    key,
                    limit: Limit::Equals(text),
                    location,
                });
                continue;
            }
            let (metric, is_max) = if let Some(metric) = key.strip_suffix("_max") {
                (metric, true)
            } else if let Some(metric) = key.strip_suffix("_min") {
                (metric, false)
            } else {
                return Err(GateFileError::UnknownKey { key, location });
            };
            if metric == STATUS {
                return Err(wrong("written as status = \"ok\" (status is a word)"));
            }
            if !known.iter().any(|name| name == metric) {
                return Err(GateFileError::UnknownKey { key, location });
            }
            let limit = match value {
                toml::Value::Integer(number) => number as f64,
                toml::Value::Float(number) if number.is_finite() => number,
                _ => return Err(wrong("a finite number")),
            };
            thresholds.push(Threshold {
                metric: metric.to_owned(),
                limit: if is_max {
                    Limit::Max(limit)
                } else {
                    Limit::Min(limit)
                },
                key,
                location,
            });
        }
        if thresholds.is_empty() {
            return Err(GateFileError::Empty {
                origin: origin.to_owned(),
            });
        }
        Ok(Self {
            origin: origin.to_owned(),
            thresholds,
        })
    }

    /// The thresholds that need a floor (`--baseline`).
    pub fn floor_thresholds(&self) -> impl Iterator<Item = &Threshold> {
        self.thresholds
            .iter()
            .filter(|threshold| needs_floor(&threshold.metric))
    }

    /// Checks every threshold against `metrics`.
    pub fn evaluate(&self, metrics: &Metrics) -> GateReport {
        GateReport {
            origin: self.origin.clone(),
            subject: metrics.subject.clone(),
            results: self
                .thresholds
                .iter()
                .map(|threshold| evaluate_one(threshold, metrics))
                .collect(),
        }
    }
}

fn evaluate_one(threshold: &Threshold, metrics: &Metrics) -> GateResult {
    let result = |value: Option<&Metric>, passed: bool, reason: Option<String>| GateResult {
        key: threshold.key.clone(),
        metric: threshold.metric.clone(),
        limit: threshold.limit.to_string(),
        value: value.map(|metric| metric.value.clone()),
        samples: value.and_then(|metric| metric.samples),
        passed,
        reason,
    };
    let Some(metric) = metrics.values.get(&threshold.metric) else {
        let why = metrics
            .absent
            .get(&threshold.metric)
            .map_or("not measured", String::as_str);
        return result(None, false, Some(format!("no value: {why}")));
    };
    if let (Some(one_in), Some(samples)) = (metric.one_in, metric.samples) {
        let needed = MIN_TAIL_SAMPLES * one_in;
        if samples < needed {
            return result(
                Some(metric),
                false,
                Some(format!(
                    "unresolved: this percentile needs >= {needed} samples (n·(1−p) >= \
                     {MIN_TAIL_SAMPLES}), there are {samples}"
                )),
            );
        }
    }
    match (&threshold.limit, &metric.value) {
        (Limit::Equals(expected), MetricValue::Text(actual)) => {
            let passed = expected == actual;
            result(
                Some(metric),
                passed,
                (!passed).then(|| format!("is \"{actual}\"")),
            )
        }
        (Limit::Max(limit) | Limit::Min(limit), MetricValue::Number(value)) => {
            if !value.is_finite() {
                return result(
                    Some(metric),
                    false,
                    Some("the value is not a number".into()),
                );
            }
            let passed = match threshold.limit {
                Limit::Max(_) => value <= limit,
                _ => value >= limit,
            };
            result(
                Some(metric),
                passed,
                (!passed).then(|| {
                    format!(
                        "{} {} {}",
                        format_number(*value),
                        match threshold.limit {
                            Limit::Max(_) => ">",
                            _ => "<",
                        },
                        format_number(*limit)
                    )
                }),
            )
        }
        _ => result(
            Some(metric),
            false,
            Some("the value has the wrong type".into()),
        ),
    }
}

/// One threshold's verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateResult {
    pub key: String,
    pub metric: String,
    pub limit: String,
    pub value: Option<MetricValue>,
    pub samples: Option<u64>,
    pub passed: bool,
    /// Why it failed.
    pub reason: Option<String>,
}

/// Every threshold's verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GateReport {
    /// The gate file.
    pub origin: String,
    /// What was gated ([`Metrics::subject`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subject: Option<String>,
    pub results: Vec<GateResult>,
}

impl GateReport {
    pub fn passed(&self) -> bool {
        self.results.iter().all(|result| result.passed)
    }

    pub fn failures(&self) -> usize {
        self.results.iter().filter(|result| !result.passed).count()
    }

    /// The table of every gate: value, limit, pass/fail and why.
    pub fn render(&self) -> String {
        let rows: Vec<[String; 4]> = self
            .results
            .iter()
            .map(|result| {
                let value = match (&result.value, result.samples) {
                    (Some(value), Some(samples)) => format!("{value} (n={samples})"),
                    (Some(value), None) => value.to_string(),
                    (None, _) => "-".to_owned(),
                };
                let verdict = match (&result.reason, result.passed) {
                    (_, true) => "pass".to_owned(),
                    (Some(reason), false) => format!("FAIL: {reason}"),
                    (None, false) => "FAIL".to_owned(),
                };
                [result.key.clone(), value, result.limit.clone(), verdict]
            })
            .collect();
        let header = [
            "gate".to_owned(),
            "value".into(),
            "limit".into(),
            "result".into(),
        ];
        let width = |column: usize| {
            rows.iter()
                .chain(std::iter::once(&header))
                .map(|row| row[column].chars().count())
                .max()
                .unwrap_or(0)
        };
        let widths = [width(0), width(1), width(2)];
        let mut out = String::new();
        let _ = writeln!(
            out,
            "gates from {}{}: {} of {} passed",
            self.origin,
            self.subject
                .as_ref()
                .map_or_else(String::new, |subject| format!(" on {subject}")),
            self.results.len() - self.failures(),
            self.results.len()
        );
        for row in std::iter::once(&header).chain(&rows) {
            let _ = writeln!(
                out,
                "  {:<w0$}  {:<w1$}  {:<w2$}  {}",
                row[0],
                row[1],
                row[2],
                row[3],
                w0 = widths[0],
                w1 = widths[1],
                w2 = widths[2]
            );
        }
        out
    }

    /// The same as JUnit XML: one `<testsuite>` named `suite`, one `<testcase>` per gate, a
    /// `<failure>` in each failed one.
    pub fn to_junit(&self, suite: &str) -> String {
        use quick_xml::events::{BytesDecl, BytesEnd, BytesStart, BytesText, Event};
        let mut writer = quick_xml::Writer::new_with_indent(Vec::new(), b' ', 2);
        let tests = self.results.len().to_string();
        let failures = self.failures().to_string();
        // Writing into a Vec cannot fail: the io::Results carry no information.
        let _ = writer.write_event(Event::Decl(BytesDecl::new("1.0", Some("UTF-8"), None)));
        let counts = [
            ("tests", tests.as_str()),
            ("failures", failures.as_str()),
            ("errors", "0"),
            ("skipped", "0"),
            ("time", "0"),
        ];
        let mut suites = BytesStart::new("testsuites");
        suites.push_attribute(("name", suite));
        suites.extend_attributes(counts);
        let _ = writer.write_event(Event::Start(suites));
        let mut suite_start = BytesStart::new("testsuite");
        suite_start.push_attribute(("name", suite));
        suite_start.extend_attributes(counts);
        let _ = writer.write_event(Event::Start(suite_start));
        let _ = writer.write_event(Event::Start(BytesStart::new("properties")));
        let mut property = BytesStart::new("property");
        property.push_attribute(("name", "gate_file"));
        property.push_attribute(("value", self.origin.as_str()));
        let _ = writer.write_event(Event::Empty(property));
        if let Some(subject) = &self.subject {
            let mut property = BytesStart::new("property");
            property.push_attribute(("name", "subject"));
            property.push_attribute(("value", subject.as_str()));
            let _ = writer.write_event(Event::Empty(property));
        }
        let _ = writer.write_event(Event::End(BytesEnd::new("properties")));
        for result in &self.results {
            let value = result
                .value
                .as_ref()
                .map_or_else(|| "-".to_owned(), ToString::to_string);
            let summary = match result.samples {
                Some(samples) => format!(
                    "{} = {value} (n={samples}), limit {}",
                    result.metric, result.limit
                ),
                None => format!("{} = {value}, limit {}", result.metric, result.limit),
            };
            let mut case = BytesStart::new("testcase");
            case.push_attribute(("name", result.key.as_str()));
            case.push_attribute(("classname", suite));
            case.push_attribute(("time", "0"));
            let _ = writer.write_event(Event::Start(case));
            if !result.passed {
                let reason = result.reason.as_deref().unwrap_or("failed");
                let mut failure = BytesStart::new("failure");
                failure.push_attribute(("message", reason));
                failure.push_attribute(("type", "gate"));
                let _ = writer.write_event(Event::Start(failure));
                let _ = writer.write_event(Event::Text(BytesText::new(&summary)));
                let _ = writer.write_event(Event::End(BytesEnd::new("failure")));
            }
            let _ = writer.write_event(Event::Start(BytesStart::new("system-out")));
            let _ = writer.write_event(Event::Text(BytesText::new(&summary)));
            let _ = writer.write_event(Event::End(BytesEnd::new("system-out")));
            let _ = writer.write_event(Event::End(BytesEnd::new("testcase")));
        }
        let _ = writer.write_event(Event::End(BytesEnd::new("testsuite")));
        let _ = writer.write_event(Event::End(BytesEnd::new("testsuites")));
        let mut xml = String::from_utf8_lossy(&writer.into_inner()).into_owned();
        xml.push('\n');
        xml
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(p99: f64, count: u64) -> PercentileSummary {
        PercentileSummary {
            p50: p99 / 4.0,
            p90: p99 / 2.0,
            p99,
            p999: p99 * 2.0,
            p9999: p99 * 4.0,
            max: p99 * 8.0,
            count,
        }
    }

    fn metrics(count: u64) -> Metrics {
        let mut metrics = Metrics::default();
        metrics.values.insert(
            STATUS.into(),
            Metric {
                value: MetricValue::Text("ok".into()),
                one_in: None,
                samples: None,
            },
        );
        metrics.number("deadline_misses", 3.0);
        metrics.percentiles(|q| stage_metric("round_trip", q), &summary(20.0, count));
        metrics
    }

    #[test]
    fn tables_and_dotted_keys_are_the_same_threshold() {
        let dotted = GateFile::parse("g.toml", "round_trip_us.p99_max = 30\n").unwrap();
        let table = GateFile::parse("g.toml", "\n[round_trip_us]\np99_max = 30.0\n").unwrap();
        assert_eq!(dotted.thresholds[0].metric, "round_trip_us.p99");
        assert_eq!(dotted.thresholds[0].limit, table.thresholds[0].limit);
        assert_eq!(dotted.thresholds[0].location, "g.toml:1");
        assert_eq!(table.thresholds[0].location, "g.toml:3");
    }

    #[test]
    fn unknown_and_mistyped_keys_name_the_key_and_line() {
        let error = GateFile::parse("g.toml", "status = \"ok\"\n\nround_trip_us.p98_max = 3\n")
            .unwrap_err();
        let text = error.to_string();
        assert!(
            text.starts_with("g.toml:3: unknown gate threshold `round_trip_us.p98_max`"),
            "{text}"
        );
        let error = GateFile::parse("g.toml", "[tracking.x]\nrms_maximum = 1\n").unwrap_err();
        assert!(error.to_string().contains("g.toml:2"), "{error}");
        assert!(
            error.to_string().contains("tracking.x.rms_maximum"),
            "{error}"
        );
        let error = GateFile::parse("g.toml", "deadline_misses_max = \"0\"\n").unwrap_err();
        assert!(
            error.to_string().contains("must be a finite number"),
            "{error}"
        );
        let error = GateFile::parse("g.toml", "status = 1\n").unwrap_err();
        assert!(error.to_string().contains("g.toml:1"), "{error}");
        assert!(matches!(
            GateFile::parse("g.toml", "# nothing\n"),
            Err(GateFileError::Empty { .. })
        ));
        assert!(matches!(
            GateFile::parse("g.toml", "= broken"),
            Err(GateFileError::Parse { .. })
        ));
    }

    #[test]
    fn every_known_metric_takes_max_and_min() {
        for metric in known_metrics().into_iter().filter(|m| m != STATUS) {
            for suffix in ["_max", "_min"] {
                let text = format!("{metric}{suffix} = 1\n");
                let file = GateFile::parse("g.toml", &text).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(file.thresholds[0].metric, metric);
            }
        }
    }

    #[test]
    fn gates_pass_fail_and_explain() {
        let gates = GateFile::parse(
            "g.toml",
            "status = \"ok\"\ndeadline_misses_max = 2\nround_trip_us.p99_max = 25\n\
             round_trip_us.p50_min = 6\nlost_records_max = 0\n",
        )
        .unwrap();
        let report = gates.evaluate(&metrics(1000));
        let verdicts: Vec<(bool, Option<&str>)> = report
            .results
            .iter()
            .map(|r| (r.passed, r.reason.as_deref()))
            .collect();
        assert_eq!(
            verdicts,
            vec![
                (true, None),
                (false, Some("3 > 2")),
                (true, None),
                (false, Some("5 < 6")),
                (false, Some("no value: not measured")),
            ]
        );
        assert!(!report.passed());
        assert_eq!(report.failures(), 3);
        let table = report.render();
        assert!(table.contains("2 of 5 passed"), "{table}");
        assert!(table.contains("20 (n=1000)"), "{table}");
    }

    #[test]
    fn a_percentile_the_samples_cannot_resolve_fails() {
        let gates = GateFile::parse(
            "g.toml",
            "round_trip_us.p99_max = 1000\nround_trip_us.p9999_max = 1000\n\
             round_trip_us.max_max = 1000\n",
        )
        .unwrap();
        // p99 needs 1 000 samples, p99.99 needs 100 000; the max needs none.
        let report = gates.evaluate(&metrics(99_999));
        assert!(report.results[0].passed);
        assert!(!report.results[1].passed);
        assert!(
            report.results[1]
                .reason
                .as_deref()
                .unwrap()
                .contains(">= 100000 samples"),
            "{:?}",
            report.results[1]
        );
        assert!(report.results[2].passed);
        assert!(gates.evaluate(&metrics(100_000)).passed());
        assert!(!gates.evaluate(&metrics(999)).results[0].passed);
    }

    #[test]
    fn not_a_number_never_passes() {
        let gates = GateFile::parse("g.toml", "tracking.x.rms_max = 1\n").unwrap();
        let mut values = Metrics::default();
        values.number("tracking.x.rms", f64::NAN);
        assert!(!gates.evaluate(&values).passed());
    }

    #[test]
    fn junit_escapes_and_counts() {
        let gates =
            GateFile::parse("a<b>&.toml", "deadline_misses_max = 2\nstatus = \"ok\"\n").unwrap();
        let xml = gates.evaluate(&metrics(10)).to_junit("anpid <gates>");
        assert!(xml.contains("tests=\"2\" failures=\"1\""), "{xml}");
        assert!(xml.contains("a&lt;b&gt;&amp;.toml"), "{xml}");
        assert!(
            xml.contains("<failure message=\"3 &gt; 2\" type=\"gate\">"),
            "{xml}"
        );
    }
}
