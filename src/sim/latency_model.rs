//! Latency models of simulated time (`anpid sim --latency MODEL`, `anpid budget`): per cycle,
//! when torque k reaches the plant after its tick, and whether it does at all.
//!
//! | model | offset of torque k after its tick |
//! |---|---|
//! | `fixed:US` | US µs |
//! | `normal:MEAN_US,SD_US` | MEAN + SD·z_k µs, clamped at 0 |
//! | `lognormal:MEDIAN_US,SIGMA` | MEDIAN·exp(SIGMA·z_k) µs |
//! | `trace:LOG[,scale=S]` | S × (torque_received − scheduled) of cycle k of a recorded run |
//!
//! Any model takes `,drop=P`: torque k never arrives when u_k < P. `z_k` (standard normal, by
//! Box–Muller) and `u_k` (uniform in [0, 1)) are pure functions of `(latency seed, k)` drawn from
//! two SplitMix64 streams of their own, so the latency is not correlated with the torque noise
//! (which draws from `noise.seed`) and a model can be asked for any cycle in any order. The
//! default latency seed is derived from `noise.seed` ([`default_seed`]).
//!
//! At scale 1 a trace also replays the plant's wake lateness (wake − scheduled): the deadline
//! counts from the wake-up, so a recorded run's verdicts are reproduced only with it. Scaled
//! traces do not (a scaled wake-up would skip ticks and lose the delay in simulated time). A torque
//! that never arrived in the log never arrives; beyond the trace's last cycle the trace wraps
//! around.

use std::path::{Path, PathBuf};

use crate::log::{LogContents, LogReadError};
use crate::model::noise::{SplitMix64, box_muller};
use crate::sim::LatencyModel;

/// Offsets above this are refused as absurd (1000 s).
pub const MAX_OFFSET_US: f64 = 1e9;
/// Trace scales above this are refused as absurd.
pub const MAX_SCALE: f64 = 1e6;

const DELAY_STREAM: u64 = 0x6c61_7465_6e63_7931; // "latency1"
const DROP_STREAM: u64 = 0x6c61_7465_6e63_7932; // "latency2"

/// The latency seed used when none is given: a function of `noise.seed` that starts a stream of
/// its own.
pub fn default_seed(noise_seed: u64) -> u64 {
    SplitMix64::draw_at(noise_seed ^ DELAY_STREAM, 0)
}

/// The delay law of a model, before `drop`.
#[derive(Debug, Clone, PartialEq)]
pub enum DelayLaw {
    Fixed { us: f64 },
    Normal { mean_us: f64, sd_us: f64 },
    LogNormal { median_us: f64, sigma: f64 },
    Trace { path: PathBuf, scale: f64 },
}

/// A parsed `--latency` value.
#[derive(Debug, Clone, PartialEq)]
pub struct LatencySpec {
    pub law: DelayLaw,
    /// Fraction of torques that never arrive.
    pub drop: f64,
}

/// Why a `--latency` value was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LatencyParseError {
    #[error(
        "latency model `{0}` is not one of fixed:US, normal:MEAN_US,SD_US, \
         lognormal:MEDIAN_US,SIGMA, trace:LOG[,scale=S] (each optionally with ,drop=P)"
    )]
    UnknownModel(String),
    #[error("latency model `{model}`: {reason}")]
    Arguments { model: String, reason: String },
    #[error("latency model `{model}`: {name} = `{value}` is not a number")]
    NotANumber {
        model: String,
        name: &'static str,
        value: String,
    },
    #[error("latency model `{model}`: {name} = {} {reason}", crate::config::ranges::number(*.value))]
    OutOfRange {
        model: String,
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
}

fn number(model: &str, name: &'static str, text: &str) -> Result<f64, LatencyParseError> {
    let value: f64 = text
        .trim()
        .parse()
        .map_err(|_| LatencyParseError::NotANumber {
            model: model.to_owned(),
            name,
            value: text.to_owned(),
        })?;
    if !value.is_finite() {
        return Err(LatencyParseError::OutOfRange {
            model: model.to_owned(),
            name,
            value,
            reason: "is not finite",
        });
    }
    Ok(value)
}

fn in_range(
    model: &str,
    name: &'static str,
    value: f64,
    low: f64,
    high: f64,
    reason: &'static str,
) -> Result<f64, LatencyParseError> {
    if value < low || value > high {
        return Err(LatencyParseError::OutOfRange {
            model: model.to_owned(),
            name,
            value,
            reason,
        });
    }
    Ok(value)
}

fn offset_us(model: &str, name: &'static str, text: &str) -> Result<f64, LatencyParseError> {
    let value = number(model, name, text)?;
    in_range(
        model,
        name,
        value,
        0.0,
        MAX_OFFSET_US,
        "µs is outside [0, 1e9] µs",
    )
}

impl LatencySpec {
    /// No latency at all (every torque at its tick).
    pub fn fixed(us: f64) -> Self {
        Self {
            law: DelayLaw::Fixed { us },
            drop: 0.0,
        }
    }

    /// Parses `fixed:US`, `normal:MEAN,SD`, `lognormal:MEDIAN,SIGMA`, `trace:LOG[,scale=S]`, each
    /// with an optional `,drop=P`. A trace's file is not opened here.
    pub fn parse(text: &str) -> Result<Self, LatencyParseError> {
        let unknown = || LatencyParseError::UnknownModel(text.to_owned());
        let (kind, rest) = text.split_once(':').ok_or_else(unknown)?;
        let mut drop = None;
        let mut scale = None;
        // Options come last; a trace's path may itself contain commas.
        let mut parts: Vec<&str> = rest.split(',').collect();
        while parts.len() > 1 {
            let Some(&last) = parts.last() else { break };
            match last.split_once('=') {
                Some(("drop", value)) if drop.is_none() => drop = Some(value),
                Some(("scale", value)) if scale.is_none() && kind == "trace" => scale = Some(value),
                Some((key, _)) => {
                    return Err(LatencyParseError::Arguments {
                        model: text.to_owned(),
                        reason: format!("unknown or repeated option `{key}`"),
                    });
                }
                None => break,
            }
            parts.pop();
        }
        let joined;
        let positional: Vec<&str> = if kind == "trace" {
            joined = parts.join(",");
            vec![joined.as_str()]
        } else {
            parts
        };
        let arguments = |count: usize, usage: &str| {
            if positional.len() == count && positional.iter().all(|p| !p.trim().is_empty()) {
                Ok(())
            } else {
                Err(LatencyParseError::Arguments {
                    model: text.to_owned(),
                    reason: format!("expected {usage}"),
                })
            }
        };
        let law = match kind {
            "fixed" => {
                arguments(1, "fixed:US")?;
                DelayLaw::Fixed {
                    us: offset_us(text, "US", positional[0])?,
                }
            }
            "normal" => {
                arguments(2, "normal:MEAN_US,SD_US")?;
                DelayLaw::Normal {
                    mean_us: offset_us(text, "MEAN_US", positional[0])?,
                    sd_us: offset_us(text, "SD_US", positional[1])?,
                }
            }
            "lognormal" => {
                arguments(2, "lognormal:MEDIAN_US,SIGMA")?;
                let sigma = number(text, "SIGMA", positional[1])?;
                DelayLaw::LogNormal {
                    median_us: offset_us(text, "MEDIAN_US", positional[0])?,
                    sigma: in_range(text, "SIGMA", sigma, 0.0, 20.0, "is outside [0, 20]")?,
                }
            }
            "trace" => {
                arguments(1, "trace:LOG[,scale=S]")?;
                let scale = match scale {
                    Some(value) => {
                        let s = number(text, "scale", value)?;
                        in_range(text, "scale", s, 0.0, MAX_SCALE, "is outside [0, 1e6]")?
                    }
                    None => 1.0,
                };
                DelayLaw::Trace {
                    path: PathBuf::from(positional[0]),
                    scale,
                }
            }
            _ => return Err(unknown()),
        };
        let drop = match drop {
            Some(value) => {
                let p = number(text, "drop", value)?;
                in_range(text, "drop", p, 0.0, 1.0, "is not a fraction in [0, 1]")?
            }
            None => 0.0,
        };
        Ok(Self { law, drop })
    }
}

/// Why a trace could not be taken from a log.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("cannot read the trace")]
    Read(#[from] LogReadError),
    #[error(
        "{path} holds no timing stamps: a trace needs a log with the stamps of every cycle \
         (an `anpid run`, or an `anpid sim --latency` log)"
    )]
    NoStamps { path: PathBuf },
    /// A trace with holes would replay each lost record as a torque that never arrived.
    #[error(
        "{path} lacks the timing records of {missing} cycles (the first: cycle {first}), so \
         their arrivals are unknown: a trace needs every cycle's record (`anpid report` lists \
         the gaps)"
    )]
    MissingCycles {
        path: PathBuf,
        missing: u64,
        first: u64,
    },
    #[error(
        "{path} lacks {missing} of its late-torque records, so the arrivals of those torques \
         are unknown: a trace needs every record (`anpid report` counts them)"
    )]
    MissingLateTorques { path: PathBuf, missing: u64 },
}

/// The per-cycle offsets of a recorded run, relative to each cycle's tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    pub path: PathBuf,
    /// The recorded run's sample period (s).
    pub recorded_ts_s: f64,
    /// Whether the recorded run was paced (a free-running one has no period of its own).
    pub recorded_paced: bool,
    /// wake − scheduled per cycle (ns, 0 if the plant woke early).
    pub wake_late_ns: Vec<u64>,
    /// torque_received − scheduled per cycle; None: torque k never arrived.
    pub arrival_ns: Vec<Option<u64>>,
}

/// How a run uses a trace recorded under other conditions than its own.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "note", rename_all = "snake_case")]
pub enum TraceNote {
    /// Recorded at another rate: the offsets keep their size in time.
    OtherRate { recorded_hz: f64, run_hz: f64 },
    /// Recorded free-running (`loop.paced = false`): its offsets are from ticks as fast as the
    /// loop went, not from a period.
    FreeRunning,
    /// The run has more cycles than the trace, which wraps around.
    Wraps { trace_cycles: u64, run_cycles: u64 },
}

impl std::fmt::Display for TraceNote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::OtherRate {
                recorded_hz,
                run_hz,
            } => write!(
                f,
                "the trace was recorded at {} Hz and this run is at {} Hz: its offsets keep \
                 their size in µs, not their fraction of a period",
                crate::config::ranges::number(*recorded_hz),
                crate::config::ranges::number(*run_hz)
            ),
            Self::FreeRunning => write!(
                f,
                "the trace's run was free-running (loop.paced = false): its offsets are from \
                 ticks as fast as the loop went, taken as they are"
            ),
            Self::Wraps {
                trace_cycles,
                run_cycles,
            } => write!(
                f,
                "the trace holds {trace_cycles} cycles and this run {run_cycles}: cycle k takes \
                 the trace's cycle k mod {trace_cycles}"
            ),
        }
    }
}

impl TraceNote {
    /// The note for `--json`: its fields, and the sentence as `text`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut value = serde_json::to_value(self).unwrap_or_default();
        if let Some(object) = value.as_object_mut() {
            object.insert("text".to_owned(), self.to_string().into());
        }
        value
    }
}

/// Percentiles of a trace's arrival offsets (µs), over the torques that arrived.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TracePercentiles {
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub cycles: u64,
    pub never_arrived: u64,
}

impl Trace {
    /// The trace of a log read into memory: per cycle, the torque's receive stamp from its own
    /// record, or from the late-torque record of that cycle.
    pub fn from_log(log: &LogContents) -> Result<Self, TraceError> {
        let no_stamps = || TraceError::NoStamps {
            path: log.path.clone(),
        };
        let cycles = log
            .timing
            .iter()
            .map(|t| t.cycle + 1)
            .max()
            .ok_or_else(no_stamps)? as usize;
        if log.timing.iter().all(|t| t.stamps.scheduled_ns == 0) {
            return Err(no_stamps());
        }
        let mut scheduled = vec![None; cycles];
        let mut wake_late_ns = vec![0; cycles];
        let mut arrival_ns = vec![None; cycles];
        for t in &log.timing {
            let k = t.cycle as usize;
            let s = t.stamps.scheduled_ns;
            scheduled[k] = Some(s);
            wake_late_ns[k] = t.stamps.wake_ns.saturating_sub(s);
            arrival_ns[k] = t.verdict.torque_received_ns.map(|r| r.saturating_sub(s));
        }
        if let Some(first) = scheduled.iter().position(Option::is_none) {
            return Err(TraceError::MissingCycles {
                path: log.path.clone(),
                missing: scheduled.iter().filter(|s| s.is_none()).count() as u64,
                first: first as u64,
            });
        }
        // The running index counts every late torque from 0: a hole is a lost record.
        let mut indexes: Vec<u64> = log.late_torques.iter().map(|(_, index)| *index).collect();
        indexes.sort_unstable();
        indexes.dedup();
        let expected = indexes.last().map_or(0, |last| last + 1);
        if expected > indexes.len() as u64 {
            return Err(TraceError::MissingLateTorques {
                path: log.path.clone(),
                missing: expected - indexes.len() as u64,
            });
        }
        for (late, _) in &log.late_torques {
            let k = late.cycle as usize;
            if let (Some(slot), Some(Some(s))) = (arrival_ns.get_mut(k), scheduled.get(k))
                && slot.is_none()
            {
                *slot = Some(late.received_ns.saturating_sub(*s));
            }
        }
        Ok(Self {
            path: log.path.clone(),
            recorded_ts_s: log.config.run.ts_s,
            recorded_paced: log.config.loop_.paced,
            wake_late_ns,
            arrival_ns,
        })
    }

    /// What a run of `cycles` samples of `ts_s` should say about how it uses this trace.
    pub fn notes(&self, ts_s: f64, cycles: u64) -> Vec<TraceNote> {
        let mut notes = Vec::new();
        // Compared as the plant's clock sees them: whole ns.
        let period_ns = |ts: f64| (ts * 1e9).round() as u64;
        if !self.recorded_paced {
            notes.push(TraceNote::FreeRunning);
        } else if period_ns(ts_s) != period_ns(self.recorded_ts_s) {
            notes.push(TraceNote::OtherRate {
                recorded_hz: 1.0 / self.recorded_ts_s,
                run_hz: 1.0 / ts_s,
            });
        }
        if cycles > self.len() as u64 {
            notes.push(TraceNote::Wraps {
                trace_cycles: self.len() as u64,
                run_cycles: cycles,
            });
        }
        notes
    }

    /// Reads the log at `path` and takes its trace.
    pub fn load(path: &Path) -> Result<Self, TraceError> {
        Self::from_log(&crate::log::read_log(path)?)
    }

    pub fn len(&self) -> usize {
        self.arrival_ns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.arrival_ns.is_empty()
    }

    /// p50, p99, p99.9 and the maximum of the arrival offsets (nearest rank).
    pub fn percentiles(&self) -> TracePercentiles {
        let mut offsets: Vec<u64> = self.arrival_ns.iter().flatten().copied().collect();
        offsets.sort_unstable();
        let rank = |q: f64| -> f64 {
            if offsets.is_empty() {
                return 0.0;
            }
            let index = ((q * offsets.len() as f64).ceil() as usize).clamp(1, offsets.len()) - 1;
            offsets[index] as f64 / 1e3
        };
        TracePercentiles {
            p50_us: rank(0.5),
            p99_us: rank(0.99),
            p999_us: rank(0.999),
            max_us: offsets.last().map_or(0.0, |&v| v as f64 / 1e3),
            cycles: self.len() as u64,
            never_arrived: self.arrival_ns.iter().filter(|a| a.is_none()).count() as u64,
        }
    }
}

/// A delay law ready to draw from (a trace loaded).
#[derive(Debug, Clone)]
pub enum Delay {
    Fixed {
        ns: u64,
    },
    Normal {
        mean_us: f64,
        sd_us: f64,
    },
    LogNormal {
        median_us: f64,
        sigma: f64,
    },
    Trace {
        trace: std::sync::Arc<Trace>,
        scale: f64,
    },
}

/// A latency model for [`crate::sim::SimulatedTimeline`]: a delay law, drops, a seed.
#[derive(Debug, Clone)]
pub struct Latency {
    pub delay: Delay,
    pub drop: f64,
    pub seed: u64,
}

fn us_to_ns(us: f64) -> u64 {
    // Clamped at 0; the cast saturates beyond u64.
    (us.max(0.0) * 1e3).round() as u64
}

fn scaled(ns: u64, scale: f64) -> u64 {
    if scale == 1.0 {
        ns
    } else {
        (ns as f64 * scale).round() as u64
    }
}

impl Latency {
    /// [`Trace::notes`] of a trace model; nothing for the others.
    pub fn trace_notes(&self, ts_s: f64, cycles: u64) -> Vec<TraceNote> {
        match &self.delay {
            Delay::Trace { trace, .. } => trace.notes(ts_s, cycles),
            _ => Vec::new(),
        }
    }

    /// The model of a parsed spec; a trace is loaded from its file.
    pub fn from_spec(spec: &LatencySpec, seed: u64) -> Result<Self, TraceError> {
        let delay = match &spec.law {
            DelayLaw::Fixed { us } => Delay::Fixed { ns: us_to_ns(*us) },
            DelayLaw::Normal { mean_us, sd_us } => Delay::Normal {
                mean_us: *mean_us,
                sd_us: *sd_us,
            },
            DelayLaw::LogNormal { median_us, sigma } => Delay::LogNormal {
                median_us: *median_us,
                sigma: *sigma,
            },
            DelayLaw::Trace { path, scale } => Delay::Trace {
                trace: std::sync::Arc::new(Trace::load(path)?),
                scale: *scale,
            },
        };
        Ok(Self {
            delay,
            drop: spec.drop,
            seed,
        })
    }

    /// Every torque `us` µs after its tick.
    pub fn fixed_us(us: f64) -> Self {
        Self {
            delay: Delay::Fixed { ns: us_to_ns(us) },
            drop: 0.0,
            seed: 0,
        }
    }

    /// A trace scaled by `scale`.
    pub fn trace(trace: std::sync::Arc<Trace>, scale: f64) -> Self {
        Self {
            delay: Delay::Trace { trace, scale },
            drop: 0.0,
            seed: 0,
        }
    }

    fn normal(&self, cycle: u64) -> f64 {
        let seed = self.seed ^ DELAY_STREAM;
        box_muller(
            SplitMix64::draw_at(seed, 2 * cycle),
            SplitMix64::draw_at(seed, 2 * cycle + 1),
        )[0]
    }

    fn dropped(&self, cycle: u64) -> bool {
        if self.drop <= 0.0 {
            return false;
        }
        let u = (SplitMix64::draw_at(self.seed ^ DROP_STREAM, cycle) >> 11) as f64 * 2f64.powi(-53);
        u < self.drop
    }
}

impl LatencyModel for Latency {
    fn wake_late_ns(&mut self, cycle: u64) -> u64 {
        match &self.delay {
            // Only the recorded run itself (scale 1) replays the wake lateness: a scaled one
            // would skip ticks, and simulated time would lose the delay it is meant to add.
            Delay::Trace { trace, scale } if !trace.is_empty() && *scale == 1.0 => {
                trace.wake_late_ns[cycle as usize % trace.len()]
            }
            _ => 0,
        }
    }

    fn arrival_offset_ns(&mut self, cycle: u64) -> Option<u64> {
        if self.dropped(cycle) {
            return None;
        }
        match &self.delay {
            Delay::Fixed { ns } => Some(*ns),
            Delay::Normal { mean_us, sd_us } => {
                Some(us_to_ns(mean_us + sd_us * self.normal(cycle)))
            }
            Delay::LogNormal { median_us, sigma } => {
                Some(us_to_ns(median_us * (sigma * self.normal(cycle)).exp()))
            }
            Delay::Trace { trace, scale } => {
                if trace.is_empty() {
                    return None;
                }
                trace.arrival_ns[cycle as usize % trace.len()].map(|ns| scaled(ns, *scale))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace_of(ts_s: f64, paced: bool, cycles: usize) -> Trace {
        Trace {
            path: PathBuf::from("t.mcap"),
            recorded_ts_s: ts_s,
            recorded_paced: paced,
            wake_late_ns: vec![0; cycles],
            arrival_ns: vec![Some(1000); cycles],
        }
    }

    #[test]
    fn a_trace_notes_another_rate_a_free_run_and_a_wrap_and_nothing_else() {
        let third = 1.0 / 3000.0;
        assert_eq!(trace_of(third, true, 3001).notes(third, 3001), vec![]);
        // The same period in whole ns is the same rate.
        assert_eq!(
            trace_of(third, true, 3001).notes(0.000333333333, 3001),
            vec![]
        );
        assert_eq!(
            trace_of(third, true, 3001).notes(1e-3, 1001),
            vec![TraceNote::OtherRate {
                recorded_hz: 1.0 / third,
                run_hz: 1000.0
            }]
        );
        assert_eq!(
            trace_of(1e-3, false, 500).notes(1e-3, 1001),
            vec![
                TraceNote::FreeRunning,
                TraceNote::Wraps {
                    trace_cycles: 500,
                    run_cycles: 1001
                }
            ]
        );
        let json = TraceNote::Wraps {
            trace_cycles: 500,
            run_cycles: 1001,
        }
        .to_json();
        assert_eq!(json["note"], "wraps");
        assert_eq!(json["trace_cycles"], 500);
        assert!(json["text"].as_str().unwrap().contains("k mod 500"));
        assert!(
            TraceNote::OtherRate {
                recorded_hz: 1.0 / third,
                run_hz: 1000.0
            }
            .to_string()
            .contains("recorded at 3000 Hz")
        );
    }

    #[test]
    fn parses_every_model() {
        assert_eq!(
            LatencySpec::parse("fixed:250").unwrap(),
            LatencySpec::fixed(250.0)
        );
        let normal = LatencySpec::parse("normal:100,20,drop=0.1").unwrap();
        assert_eq!(
            normal.law,
            DelayLaw::Normal {
                mean_us: 100.0,
                sd_us: 20.0
            }
        );
        assert_eq!(normal.drop, 0.1);
        assert!(matches!(
            LatencySpec::parse("lognormal:50,0.5").unwrap().law,
            DelayLaw::LogNormal { .. }
        ));
        let trace = LatencySpec::parse("trace:runs/a,b/run.mcap,scale=2.5,drop=0.01").unwrap();
        assert_eq!(
            trace.law,
            DelayLaw::Trace {
                path: "runs/a,b/run.mcap".into(),
                scale: 2.5
            }
        );
        assert_eq!(trace.drop, 0.01);
    }

    #[test]
    fn refuses_absurd_values() {
        for bad in [
            "fixed:-1",
            "fixed:NaN",
            "fixed:inf",
            "fixed:abc",
            "fixed:",
            "fixed:1,2",
            "normal:100",
            "normal:100,-5",
            "lognormal:10,-1",
            "fixed:10,drop=1.5",
            "fixed:10,drop=-0.1",
            "fixed:10,scale=2",
            "trace:x.mcap,scale=-1",
            "trace:",
            "uniform:3",
            "10",
        ] {
            assert!(LatencySpec::parse(bad).is_err(), "{bad} was accepted");
        }
    }

    #[test]
    fn draws_are_pure_functions_of_seed_and_cycle_and_clamped() {
        let spec = LatencySpec::parse("normal:10,100,drop=0.3").unwrap();
        let mut a = Latency::from_spec(&spec, 7).unwrap();
        let mut b = Latency::from_spec(&spec, 7).unwrap();
        let forward: Vec<_> = (0..1000).map(|k| a.arrival_offset_ns(k)).collect();
        let backward: Vec<_> = (0..1000).rev().map(|k| b.arrival_offset_ns(k)).collect();
        assert!(forward.iter().eq(backward.iter().rev()));
        let dropped = forward.iter().filter(|o| o.is_none()).count();
        assert!((200..400).contains(&dropped), "{dropped} of 1000 dropped");
        assert!(forward.contains(&Some(0)), "negative draws clamp at 0");
        let mut other = Latency::from_spec(&spec, 8).unwrap();
        assert_ne!(
            forward,
            (0..1000)
                .map(|k| other.arrival_offset_ns(k))
                .collect::<Vec<_>>()
        );
    }
}
