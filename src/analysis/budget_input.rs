//! The values of a budget question as the command line gives them, checked: the numbers and
//! lists, the controllers, the configuration's mode and metric window, and the trace. Each
//! refusal is a [`BudgetInputError`], input rejected before anything ran.
//!
//! The number lists (`--fixed`, `--scale`) are clap's: it splits them at commas and parses each
//! item with [`fixed_item_us`] or [`scale_item`], its typed value parsers. A refusal of theirs
//! still reaches the user as the command's one sentence, not in clap's frame ("invalid value
//! 'x' for '--fixed <..>'"): [`crate::cli::value_refused`] finds it in clap's error for the
//! binary to report as the command's other bad input.

use std::path::{Path, PathBuf};

use crate::analysis::table1::Contender;
use crate::config::{Config, LatePolicy};
use crate::model::control::{ControllerKind, UnknownControllerError};
use crate::sim::EmptyWindow;
use crate::sim::latency_model::{MAX_OFFSET_US, MAX_SCALE, Trace, TraceError};

use super::budget::{DEFAULT_SCALES, DEFAULT_SWEEP_US};

/// A budget argument rejected before anything ran.
#[derive(Debug, thiserror::Error)]
pub enum BudgetInputError {
    #[error("{flag}: `{text}` is not a number")]
    NotANumber { flag: &'static str, text: String },
    #[error("{flag}: {text} is outside [{low}, {high}]")]
    OutOfRange {
        flag: &'static str,
        text: String,
        low: f64,
        high: f64,
    },
    #[error("{flag}: no values")]
    NoValues { flag: &'static str },
    #[error("--controller {list}: `all` stands alone, not in a list")]
    AllInList { list: String },
    #[error("--controller: {0}")]
    UnknownController(#[source] UnknownControllerError),
    #[error(
        "--set {set}: budget takes the late-torque rule from --late (default apply), not from \
         loop.late"
    )]
    LateOverride { set: String },
    #[error("budget runs deadline mode: it needs loop.mode = \"deadline\" and loop.paced = true")]
    NotDeadlineMode,
    #[error(
        "{0}: budget compares tracking over that window, so set metrics.window_start_s within \
         run.duration_s"
    )]
    EmptyWindow(#[source] EmptyWindow),
    #[error("--trace")]
    Trace(#[source] TraceError),
    #[error(
        "--trace {}: every torque in it that arrived did so at its tick (the largest offset is \
         0 µs), so no scale of it is a latency: give a recorded `anpid run` or an `anpid sim \
         --latency` log",
        path.display()
    )]
    ZeroTrace { path: PathBuf },
    #[error("--threads: 0 threads cannot run anything")]
    NoThreads,
}

/// `text` as a finite number in `[low, high]`, for `flag`.
pub fn number(
    flag: &'static str,
    text: &str,
    low: f64,
    high: f64,
) -> Result<f64, BudgetInputError> {
    let value: f64 = text
        .trim()
        .parse()
        .map_err(|_| BudgetInputError::NotANumber {
            flag,
            text: text.to_owned(),
        })?;
    if !value.is_finite() || value < low || value > high {
        return Err(BudgetInputError::OutOfRange {
            flag,
            text: text.to_owned(),
            low,
            high,
        });
    }
    Ok(value)
}

/// `--tolerance`: the relative degradation allowed.
pub fn tolerance(text: &str) -> Result<f64, BudgetInputError> {
    number("--tolerance", text, 0.0, 1e6)
}

/// `--resolution`, µs: at least a nanosecond, at most the largest offset a latency model takes.
pub fn resolution_us(text: &str) -> Result<f64, BudgetInputError> {
    number("--resolution", text, 1e-3, MAX_OFFSET_US)
}

/// One latency of `--fixed`, µs, in `[0, MAX_OFFSET_US]`: the list's clap value parser.
pub fn fixed_item_us(text: &str) -> Result<f64, BudgetInputError> {
    number("--fixed", text, 0.0, MAX_OFFSET_US)
}

/// One scale of `--scale`, in `[0, MAX_SCALE]`: the list's clap value parser.
pub fn scale_item(text: &str) -> Result<f64, BudgetInputError> {
    number("--scale", text, 0.0, MAX_SCALE)
}

fn list(
    flag: &'static str,
    values: Option<&[f64]>,
    default: &[f64],
) -> Result<Vec<f64>, BudgetInputError> {
    match values {
        None => Ok(default.to_vec()),
        Some([]) => Err(BudgetInputError::NoValues { flag }),
        Some(values) => Ok(values.to_vec()),
    }
}

/// `--fixed`: the latencies to sweep, µs (each one checked by [`fixed_item_us`]), or the default
/// sweep.
pub fn fixed_us(values: Option<&[f64]>) -> Result<Vec<f64>, BudgetInputError> {
    list("--fixed", values, &DEFAULT_SWEEP_US)
}

/// `--scale`: the scales of a trace (each one checked by [`scale_item`]), or the default ones.
pub fn scales(values: Option<&[f64]>) -> Result<Vec<f64>, BudgetInputError> {
    list("--scale", values, &DEFAULT_SCALES)
}

/// `--controller K[,K...]|all`: built-in controllers, each once, in the order named.
pub fn controllers(text: &str) -> Result<Vec<Contender>, BudgetInputError> {
    if text.trim() == "all" {
        return Ok(ControllerKind::ALL.map(Contender::Builtin).to_vec());
    }
    let mut kinds = Vec::new();
    for name in text.split(',') {
        if name.trim() == "all" {
            return Err(BudgetInputError::AllInList {
                list: text.to_owned(),
            });
        }
        let kind: ControllerKind = name
            .trim()
            .parse()
            .map_err(BudgetInputError::UnknownController)?;
        if !kinds.contains(&kind) {
            kinds.push(kind);
        }
    }
    Ok(kinds.into_iter().map(Contender::Builtin).collect())
}

/// Refuses a `--set loop.late=…`: the rule is `--late`'s, so that the one flag says it.
pub fn check_overrides(overrides: &[String]) -> Result<(), BudgetInputError> {
    match overrides.iter().find(|set| {
        set.split('=')
            .next()
            .is_some_and(|key| key.trim() == "loop.late")
    }) {
        Some(set) => Err(BudgetInputError::LateOverride { set: set.clone() }),
        None => Ok(()),
    }
}

/// Checks the mode of the configuration as given, before `--late` is applied: `--late apply`
/// on a lockstep configuration would otherwise be reported as the conflict.
pub fn check_mode(given: &Config) -> Result<(), BudgetInputError> {
    if given.loop_.deadline_mode() {
        Ok(())
    } else {
        Err(BudgetInputError::NotDeadlineMode)
    }
}

/// The override that applies `--late`.
pub fn late_override(late: LatePolicy) -> String {
    format!("loop.late={}", late.name())
}

/// The budget compares tracking: the metric window must hold a sample of the run.
pub fn check_window(config: &Config) -> Result<(), BudgetInputError> {
    crate::sim::check_tracking_window(config).map_err(BudgetInputError::EmptyWindow)
}

/// The trace of the log at `path`, refused when no scale of it is a latency.
pub fn load_trace(path: &Path) -> Result<Trace, BudgetInputError> {
    let trace = Trace::load(path).map_err(BudgetInputError::Trace)?;
    if trace.percentiles().max_us == 0.0 {
        return Err(BudgetInputError::ZeroTrace {
            path: path.to_owned(),
        });
    }
    Ok(trace)
}

/// `--threads`, or the cores available.
pub fn threads(given: Option<usize>) -> Result<usize, BudgetInputError> {
    match given {
        Some(0) => Err(BudgetInputError::NoThreads),
        Some(n) => Ok(n),
        None => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn items(list: &[&str]) -> Vec<String> {
        list.iter().map(|&s| s.to_owned()).collect()
    }

    #[test]
    fn numbers_are_checked_with_the_flag_in_the_sentence() {
        assert_eq!(tolerance(" 0.5").unwrap(), 0.5);
        assert_eq!(
            tolerance("x").unwrap_err().to_string(),
            "--tolerance: `x` is not a number"
        );
        assert_eq!(
            resolution_us("0").unwrap_err().to_string(),
            "--resolution: 0 is outside [0.001, 1000000000]"
        );
        assert_eq!(
            fixed_item_us("nan").unwrap_err().to_string(),
            "--fixed: nan is outside [0, 1000000000]"
        );
        assert_eq!(
            scale_item(" 2x").unwrap_err().to_string(),
            "--scale: ` 2x` is not a number"
        );
        assert_eq!(scale_item(" 8").unwrap(), 8.0);
        assert_eq!(
            scales(Some(&[])).unwrap_err().to_string(),
            "--scale: no values"
        );
        assert_eq!(fixed_us(None).unwrap(), DEFAULT_SWEEP_US.to_vec());
        assert_eq!(fixed_us(Some(&[0.0, 5.0])).unwrap(), vec![0.0, 5.0]);
    }

    #[test]
    fn controllers_are_named_once_and_all_stands_alone() {
        assert_eq!(controllers("all").unwrap().len(), ControllerKind::ALL.len());
        let named = controllers("cpid, cpid,apid").unwrap();
        assert_eq!(
            named,
            vec![
                Contender::Builtin(ControllerKind::Cpid),
                Contender::Builtin(ControllerKind::Apid)
            ]
        );
        assert_eq!(
            controllers("all,cpid").unwrap_err().to_string(),
            "--controller all,cpid: `all` stands alone, not in a list"
        );
        assert!(
            controllers("bogus")
                .unwrap_err()
                .to_string()
                .starts_with("--controller: unknown controller `bogus`")
        );
    }

    #[test]
    fn the_late_rule_comes_from_late_only() {
        check_overrides(&items(&["run.duration_s=1"])).unwrap();
        assert!(matches!(
            check_overrides(&items(&[" loop.late =apply"])),
            Err(BudgetInputError::LateOverride { .. })
        ));
        assert_eq!(late_override(LatePolicy::Discard), "loop.late=discard");
        assert!(matches!(threads(Some(0)), Err(BudgetInputError::NoThreads)));
    }
}
