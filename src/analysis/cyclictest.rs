//! cyclictest (rt-tests) side by side with anpid: running the real tool with the loop's rate,
//! priority, CPU and length, and its `-h` histogram format, which anpid both reads (the tool's
//! output) and writes (each latency stage of a run, so cyclictest plotting scripts work on it).
//!
//! The format, as cyclictest 2.x writes it: a `# Histogram` line; one line per 1 µs bucket,
//! `%06d` bucket then one `%06lu` count per column (the first after a space, the others after
//! a tab); then `# Total:` (samples inside the buckets, `%09llu` per column), `# Min Latencies:`,
//! `# Avg Latencies:`, `# Max Latencies:` and `# Histogram Overflows:` (`%05lu` per column, over
//! every sample, overflows included), `# Histogram Overflow at cycle number:` and one
//! `# Thread N: ` line per column listing the first [`OVERFLOW_CYCLES_LISTED`] overflowing
//! cycles and `# M others`. Values are whole µs, truncated. Other `#` lines are comments.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

use crate::platform::latency::{
    PercentileSummary, Stage, StageSample, late_arrival_samples, stage_sample,
};
use crate::timing::machine::LateTorque;
use crate::wire::CycleStamps;

/// The executable, looked up on `PATH`.
pub const CYCLICTEST: &str = "cyclictest";
/// Overflowing cycles cyclictest lists per column before it says `# N others`.
pub const OVERFLOW_CYCLES_LISTED: usize = 30;

/// One column (a cyclictest thread, or an anpid stage) of a histogram.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct HistogramColumn {
    /// Samples of `i` µs at index `i`.
    pub buckets: Vec<u64>,
    /// Samples at or beyond `buckets.len()` µs.
    pub overflows: u64,
    pub min_us: u64,
    /// Mean over every sample, truncated to whole µs, as cyclictest prints it.
    pub avg_us: u64,
    pub max_us: u64,
    /// The first overflowing cycles.
    pub overflow_cycles: Vec<u64>,
    /// Overflowing cycles beyond those listed.
    pub overflow_cycles_unlisted: u64,
}

impl HistogramColumn {
    /// A column of `bucket_count` 1-µs buckets from `(cycle, value in µs)` samples.
    pub fn from_samples(
        bucket_count: usize,
        samples: impl IntoIterator<Item = (u64, u64)>,
    ) -> Self {
        let mut column = Self {
            buckets: vec![0; bucket_count],
            overflows: 0,
            min_us: 0,
            avg_us: 0,
            max_us: 0,
            overflow_cycles: Vec::new(),
            overflow_cycles_unlisted: 0,
        };
        let (mut count, mut sum, mut min) = (0u64, 0u128, u64::MAX);
        for (cycle, value_us) in samples {
            count += 1;
            sum += u128::from(value_us);
            min = min.min(value_us);
            column.max_us = column.max_us.max(value_us);
            match usize::try_from(value_us)
                .ok()
                .and_then(|index| column.buckets.get_mut(index))
            {
                Some(bucket) => *bucket += 1,
                None => {
                    column.overflows += 1;
                    if column.overflow_cycles.len() < OVERFLOW_CYCLES_LISTED {
                        column.overflow_cycles.push(cycle);
                    } else {
                        column.overflow_cycles_unlisted += 1;
                    }
                }
            }
        }
        if count > 0 {
            column.min_us = min;
            column.avg_us = u64::try_from(sum / u128::from(count)).unwrap_or(u64::MAX);
        }
        column
    }

    /// Samples inside the buckets (cyclictest's `# Total:`).
    pub fn in_range(&self) -> u64 {
        self.buckets.iter().sum()
    }

    /// Every sample, overflows included.
    pub fn samples(&self) -> u64 {
        self.in_range() + self.overflows
    }

    /// The smallest bucket at or below which a fraction `q` of the samples lie; `None` when
    /// that falls among the overflows (beyond the histogram) or there are no samples.
    pub fn quantile_us(&self, q: f64) -> Option<u64> {
        let samples = self.samples();
        if samples == 0 {
            return None;
        }
        let rank = ((q * samples as f64).ceil() as u64).clamp(1, samples);
        let mut cumulative = 0;
        for (bucket, count) in self.buckets.iter().enumerate() {
            cumulative += count;
            if cumulative >= rank {
                return Some(bucket as u64);
            }
        }
        None
    }

    /// Percentiles in µs; NaN (JSON `null`) for one beyond the histogram. The max is the
    /// footer's, which counts the overflows too.
    pub fn summary(&self) -> PercentileSummary {
        let at = |q: f64| self.quantile_us(q).map_or(f64::NAN, |us| us as f64);
        PercentileSummary {
            p50: at(0.5),
            p90: at(0.9),
            p99: at(0.99),
            p999: at(0.999),
            p9999: at(0.9999),
            max: self.max_us as f64,
            count: self.samples(),
        }
    }
}

/// A histogram in cyclictest's `-h` format.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CyclictestHistogram {
    pub columns: Vec<HistogramColumn>,
}

/// Why a text is not a cyclictest histogram.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HistogramParseError {
    #[error("line {line}: {reason}")]
    Line { line: usize, reason: String },
    #[error("no `# {0}` footer line: the histogram is incomplete")]
    MissingFooter(&'static str),
    #[error("no bucket lines")]
    NoBuckets,
    #[error("column {column}: `# Total:` says {total} but the buckets hold {buckets}")]
    TotalMismatch {
        column: usize,
        total: u64,
        buckets: u64,
    },
}

fn numbers(text: &str, line: usize) -> Result<Vec<u64>, HistogramParseError> {
    text.split_whitespace()
        .map(|field| {
            field.parse().map_err(|_| HistogramParseError::Line {
                line,
                reason: format!("`{field}` is not a count"),
            })
        })
        .collect()
}

const FOOTERS: [&str; 5] = [
    "Total:",
    "Min Latencies:",
    "Avg Latencies:",
    "Max Latencies:",
    "Histogram Overflows:",
];

impl CyclictestHistogram {
    /// Parses cyclictest's `-h`/`--histfile` output (other lines of its stdout, such as the
    /// `# /dev/cpu_dma_latency set to 0us` note, are comments and ignored).
    pub fn parse(text: &str) -> Result<Self, HistogramParseError> {
        let mut rows: Vec<Vec<u64>> = Vec::new();
        let mut footers: [Option<Vec<u64>>; 5] = Default::default();
        let mut overflow_lists: Vec<(Vec<u64>, u64)> = Vec::new();
        for (index, raw) in text.lines().enumerate() {
            let line = index + 1;
            let trimmed = raw.trim();
            if trimmed.is_empty() {
                continue;
            }
            if let Some(comment) = trimmed.strip_prefix('#') {
                let comment = comment.trim_start();
                if let Some((slot, footer)) = FOOTERS
                    .iter()
                    .enumerate()
                    .find_map(|(slot, name)| comment.strip_prefix(name).map(|rest| (slot, rest)))
                {
                    footers[slot] = Some(numbers(footer, line)?);
                } else if let Some(rest) = comment.strip_prefix("Thread") {
                    let listed = rest.split_once(':').map_or("", |(_, list)| list);
                    let (cycles, others) = match listed.split_once('#') {
                        Some((cycles, others)) => {
                            let others = others.trim().trim_end_matches("others");
                            (cycles, numbers(others, line)?.first().copied().unwrap_or(0))
                        }
                        None => (listed, 0),
                    };
                    overflow_lists.push((numbers(cycles, line)?, others));
                }
                continue;
            }
            let fields = numbers(trimmed, line)?;
            let Some((&bucket, counts)) = fields.split_first() else {
                continue;
            };
            if bucket != rows.len() as u64 {
                return Err(HistogramParseError::Line {
                    line,
                    reason: format!("bucket {bucket} where {} was expected", rows.len()),
                });
            }
            if let Some(first) = rows.first()
                && first.len() != counts.len()
            {
                return Err(HistogramParseError::Line {
                    line,
                    reason: format!(
                        "{} columns, the first bucket has {}",
                        counts.len(),
                        first.len()
                    ),
                });
            }
            if counts.is_empty() {
                return Err(HistogramParseError::Line {
                    line,
                    reason: "a bucket without counts".into(),
                });
            }
            rows.push(counts.to_vec());
        }
        let width = rows.first().ok_or(HistogramParseError::NoBuckets)?.len();
        let mut footer = |slot: usize| -> Result<Vec<u64>, HistogramParseError> {
            let values = footers[slot]
                .take()
                .ok_or(HistogramParseError::MissingFooter(FOOTERS[slot]))?;
            if values.len() < width {
                return Err(HistogramParseError::Line {
                    line: 0,
                    reason: format!(
                        "`# {}` has {} columns, the buckets {width}",
                        FOOTERS[slot],
                        values.len()
                    ),
                });
            }
            Ok(values)
        };
        let totals = footer(0)?;
        let (mins, avgs, maxes, overflows) = (footer(1)?, footer(2)?, footer(3)?, footer(4)?);
        let mut columns = Vec::with_capacity(width);
        for column in 0..width {
            let buckets: Vec<u64> = rows.iter().map(|row| row[column]).collect();
            let (overflow_cycles, overflow_cycles_unlisted) =
                overflow_lists.get(column).cloned().unwrap_or_default();
            let parsed = HistogramColumn {
                buckets,
                overflows: overflows[column],
                min_us: mins[column],
                avg_us: avgs[column],
                max_us: maxes[column],
                overflow_cycles,
                overflow_cycles_unlisted,
            };
            if parsed.in_range() != totals[column] {
                return Err(HistogramParseError::TotalMismatch {
                    column,
                    total: totals[column],
                    buckets: parsed.in_range(),
                });
            }
            columns.push(parsed);
        }
        Ok(Self { columns })
    }

    /// The histogram in cyclictest's format, after `comments` (each written as a `# ` line).
    pub fn render(&self, comments: &[String]) -> String {
        let mut out = String::new();
        for comment in comments {
            let _ = writeln!(out, "# {comment}");
        }
        out.push_str("# Histogram\n");
        let buckets = self
            .columns
            .iter()
            .map(|c| c.buckets.len())
            .max()
            .unwrap_or(0);
        for bucket in 0..buckets {
            let _ = write!(out, "{bucket:06} ");
            for (index, column) in self.columns.iter().enumerate() {
                if index > 0 {
                    out.push('\t');
                }
                let _ = write!(
                    out,
                    "{:06}",
                    column.buckets.get(bucket).copied().unwrap_or(0)
                );
            }
            out.push('\n');
        }
        let mut footer = |name: &str, value: fn(&HistogramColumn) -> u64, digits: usize| {
            out.push_str("# ");
            out.push_str(name);
            for column in &self.columns {
                let _ = write!(out, " {:0digits$}", value(column));
            }
            out.push('\n');
        };
        footer("Total:", HistogramColumn::in_range, 9);
        footer("Min Latencies:", |c| c.min_us, 5);
        footer("Avg Latencies:", |c| c.avg_us, 5);
        footer("Max Latencies:", |c| c.max_us, 5);
        footer("Histogram Overflows:", |c| c.overflows, 5);
        out.push_str("# Histogram Overflow at cycle number:\n");
        for (index, column) in self.columns.iter().enumerate() {
            let _ = write!(out, "# Thread {index}: ");
            for cycle in &column.overflow_cycles {
                let _ = write!(out, "{cycle:05} ");
            }
            if column.overflow_cycles_unlisted > 0 {
                let _ = write!(out, "# {:05} others", column.overflow_cycles_unlisted);
            }
            out.push('\n');
        }
        out.push('\n');
        out
    }
}

/// Each latency stage of a run as one column, from the per-cycle stamps `(cycle, stamps)` in
/// cycle order and the run's late torques: the same stage formulas as every other anpid figure
/// (a late torque's record gives its cycle's round trip and torque transfer when it is that
/// torque's first arrival, [`late_arrival_samples`]), in whole µs (truncated, as cyclictest
/// does). Cycles whose stamps do not give a stage are left out of that column.
pub fn stage_histogram<'a>(
    cycles: impl IntoIterator<Item = (u64, &'a CycleStamps)>,
    lates: impl IntoIterator<Item = &'a LateTorque>,
    bucket_count: usize,
) -> CyclictestHistogram {
    let mut samples: Vec<Vec<(u64, u64)>> = vec![Vec::new(); Stage::ALL.len()];
    let mut previous_wake_ns = None;
    for (cycle, stamps) in cycles {
        for (index, stage) in Stage::ALL.into_iter().enumerate() {
            if let Some(StageSample::Value(ns)) = stage_sample(stage, previous_wake_ns, stamps) {
                samples[index].push((cycle, ns / 1000));
            }
        }
        previous_wake_ns = Some(stamps.wake_ns);
    }
    for late in lates {
        for (stage, sample) in late_arrival_samples(late).into_iter().flatten() {
            if let StageSample::Value(ns) = sample {
                samples[stage.index()].push((late.cycle, ns / 1000));
            }
        }
    }
    CyclictestHistogram {
        columns: samples
            .into_iter()
            .map(|column| HistogramColumn::from_samples(bucket_count, column))
            .collect(),
    }
}

/// The comment lines naming the stage columns of [`stage_histogram`].
pub fn stage_comments(source: &str) -> Vec<String> {
    let mut comments = vec![format!(
        "anpid {} latency stages of {source}, in whole us",
        env!("CARGO_PKG_VERSION")
    )];
    for (index, stage) in Stage::ALL.iter().enumerate() {
        comments.push(format!("Thread {index} = {}", stage.name()));
    }
    comments
}

/// Buckets for a run at `period_ns`: 1 ms, or two periods when that is longer (so that the
/// period stage itself fits).
pub fn stage_bucket_count(period_ns: u64) -> usize {
    let two_periods_us = usize::try_from(period_ns.saturating_mul(2) / 1000).unwrap_or(usize::MAX);
    two_periods_us.clamp(1000, 10_000_000)
}

/// What a cyclictest run is asked to do: the loop's own settings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CyclictestOptions {
    pub interval_us: u64,
    pub loops: u64,
    /// `-p`; `None` stays at SCHED_OTHER.
    pub priority: Option<i32>,
    /// `-a`.
    pub cpu: Option<usize>,
    /// `-m`.
    pub mlockall: bool,
    /// `--latency=N` (the PM QoS request cyclictest holds); `None` runs with `--laptop`, which
    /// holds none.
    pub cpu_dma_latency_us: Option<i32>,
    /// `-h`.
    pub buckets: usize,
}

impl CyclictestOptions {
    /// The arguments, writing the histogram to `histfile`.
    pub fn args(&self, histfile: &Path) -> Vec<String> {
        let mut args = vec!["-q".to_owned()];
        if self.mlockall {
            args.push("-m".into());
        }
        if let Some(priority) = self.priority {
            args.extend(["-p".into(), priority.to_string()]);
        }
        if let Some(cpu) = self.cpu {
            args.extend(["-a".into(), cpu.to_string()]);
        }
        args.extend([
            "-i".into(),
            self.interval_us.to_string(),
            "-l".into(),
            self.loops.to_string(),
            "-h".into(),
            self.buckets.to_string(),
            format!("--histfile={}", histfile.display()),
        ]);
        match self.cpu_dma_latency_us {
            Some(latency) => args.push(format!("--latency={latency}")),
            None => args.push("--laptop".into()),
        }
        args
    }
}

/// One finished cyclictest run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CyclictestRun {
    pub version: String,
    pub command_line: String,
    /// Wake-up latency percentiles from the histogram, µs.
    pub latency_us: PercentileSummary,
    pub histogram: HistogramColumn,
}

/// Why cyclictest could not be run or read.
#[derive(Debug, thiserror::Error)]
pub enum CyclictestError {
    #[error(
        "{CYCLICTEST} is not installed (no `{CYCLICTEST}` on PATH); it is in rt-tests, e.g. \
         `apt-get install rt-tests`"
    )]
    NotInstalled(#[source] std::io::Error),
    #[error("cannot run `{command}`")]
    Run {
        command: String,
        #[source]
        source: std::io::Error,
    },
    #[error("`{command}` failed ({status}): {message}")]
    Failed {
        command: String,
        status: String,
        message: String,
    },
    #[error("cannot read cyclictest's histogram {path}")]
    ReadHistogram {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cyclictest's histogram {path} is unusable")]
    Histogram {
        path: PathBuf,
        #[source]
        source: HistogramParseError,
    },
}

fn spawn_error(command: String, source: std::io::Error) -> CyclictestError {
    if source.kind() == std::io::ErrorKind::NotFound {
        CyclictestError::NotInstalled(source)
    } else {
        CyclictestError::Run { command, source }
    }
}

/// cyclictest's version (`cyclictest V 2.40` at the top of its help).
pub fn version() -> Result<String, CyclictestError> {
    let output = Command::new(CYCLICTEST)
        .arg("--help")
        .stdin(Stdio::null())
        .output()
        .map_err(|source| spawn_error(format!("{CYCLICTEST} --help"), source))?;
    let text = String::from_utf8_lossy(&output.stdout).into_owned()
        + &String::from_utf8_lossy(&output.stderr);
    Ok(text
        .lines()
        .find_map(|line| line.trim().strip_prefix("cyclictest V"))
        .map_or_else(|| "unknown".to_owned(), |version| version.trim().to_owned()))
}

/// Runs cyclictest with `options`, its histogram going to `histfile`, and reads it back.
pub fn run(options: &CyclictestOptions, histfile: &Path) -> Result<CyclictestRun, CyclictestError> {
    let version = version()?;
    let args = options.args(histfile);
    let command_line = crate::platform::load::command_line(CYCLICTEST, &args);
    let output = Command::new(CYCLICTEST)
        .args(&args)
        .stdin(Stdio::null())
        .output()
        .map_err(|source| spawn_error(command_line.clone(), source))?;
    if !output.status.success() {
        return Err(CyclictestError::Failed {
            command: command_line,
            status: output.status.to_string(),
            message: String::from_utf8_lossy(&output.stderr).trim().to_owned(),
        });
    }
    let text =
        std::fs::read_to_string(histfile).map_err(|source| CyclictestError::ReadHistogram {
            path: histfile.to_owned(),
            source,
        })?;
    let histogram =
        CyclictestHistogram::parse(&text).map_err(|source| CyclictestError::Histogram {
            path: histfile.to_owned(),
            source,
        })?;
    let column = histogram
        .columns
        .into_iter()
        .next()
        .ok_or(CyclictestError::Histogram {
            path: histfile.to_owned(),
            source: HistogramParseError::NoBuckets,
        })?;
    Ok(CyclictestRun {
        version,
        command_line,
        latency_us: column.summary(),
        histogram: column,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two threads as cyclictest 2.4 printed them on the project VM (`-h 4 -t 2`), trimmed.
    const CYCLICTEST_OUTPUT: &str = "\
# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000\t000000
000001 000003\t000001
000002 000005\t000000
000003 000001\t000002
# Total: 000000009 000000003
# Min Latencies: 00001 00001
# Avg Latencies: 00002 00009
# Max Latencies: 00003 00040
# Histogram Overflows: 00000 00002
# Histogram Overflow at cycle number:
# Thread 0: 
# Thread 1: 00003 00004 
";

    #[test]
    fn cyclictest_output_parses() {
        let histogram = CyclictestHistogram::parse(CYCLICTEST_OUTPUT).expect("parses");
        assert_eq!(histogram.columns.len(), 2);
        let second = &histogram.columns[1];
        assert_eq!(second.buckets, vec![0, 1, 0, 2]);
        assert_eq!(second.overflows, 2);
        assert_eq!(second.overflow_cycles, vec![3, 4]);
        assert_eq!(second.max_us, 40);
        assert_eq!(second.samples(), 5);
        assert_eq!(histogram.columns[0].quantile_us(0.5), Some(2));
        // 3 of 5 samples lie in the buckets: p50 is bucket 3, p90 is beyond the histogram.
        assert_eq!(second.quantile_us(0.5), Some(3));
        assert_eq!(second.quantile_us(0.9), None);
        assert!(second.summary().p90.is_nan());
    }

    #[test]
    fn render_then_parse_is_the_identity() {
        let samples = (0..100u64).map(|cycle| (cycle, (cycle * 7) % 13));
        let column = HistogramColumn::from_samples(10, samples);
        assert_eq!(column.samples(), 100);
        assert_eq!(column.max_us, 12);
        assert_eq!(column.min_us, 0);
        let many = HistogramColumn::from_samples(1, (0..40u64).map(|cycle| (cycle, 5)));
        assert_eq!(many.overflow_cycles.len(), OVERFLOW_CYCLES_LISTED);
        assert_eq!(many.overflow_cycles_unlisted, 10);
        let histogram = CyclictestHistogram {
            columns: vec![column, many],
        };
        let text = histogram.render(&["a comment".to_owned()]);
        assert!(
            text.starts_with("# a comment\n# Histogram\n000000 "),
            "{text}"
        );
        assert!(text.contains("# Thread 1: 00000 00001 "), "{text}");
        assert!(text.contains(" # 00010 others\n"), "{text}");
        let mut expected = histogram.clone();
        // Rendering pads every column to the longest.
        expected.columns[1].buckets.resize(10, 0);
        assert_eq!(CyclictestHistogram::parse(&text), Ok(expected));
    }

    #[test]
    fn broken_histograms_name_the_problem() {
        let truncated = CYCLICTEST_OUTPUT
            .lines()
            .take(5)
            .collect::<Vec<_>>()
            .join("\n");
        assert_eq!(
            CyclictestHistogram::parse(&truncated),
            Err(HistogramParseError::MissingFooter("Total:"))
        );
        let skipped = CYCLICTEST_OUTPUT.replace("000002 000005", "000009 000005");
        assert!(matches!(
            CyclictestHistogram::parse(&skipped),
            Err(HistogramParseError::Line { line: 5, .. })
        ));
        let wrong_total = CYCLICTEST_OUTPUT.replace("000000009", "000000010");
        assert!(matches!(
            CyclictestHistogram::parse(&wrong_total),
            Err(HistogramParseError::TotalMismatch { column: 0, .. })
        ));
        assert_eq!(
            CyclictestHistogram::parse(""),
            Err(HistogramParseError::NoBuckets)
        );
        assert!(CyclictestHistogram::parse("000000 x\n").is_err());
    }

    #[test]
    fn stages_use_the_stamps_in_whole_microseconds() {
        let stamps = |k: u64| CycleStamps {
            scheduled_ns: 1_000_000 * k + 1_000_000,
            wake_ns: 1_000_000 * k + 1_000_000 + 2_999,
            state_published_ns: 1_000_000 * k + 1_003_500,
            state_received_ns: 1_000_000 * k + 1_010_000,
            torque_published_ns: 1_000_000 * k + 1_011_000,
            torque_received_ns: 1_000_000 * k + 1_020_000,
        };
        let all: Vec<CycleStamps> = (0..3).map(stamps).collect();
        let mut missing = stamps(3);
        missing.torque_received_ns = 0;
        let cycles: Vec<(u64, &CycleStamps)> = all
            .iter()
            .enumerate()
            .map(|(k, s)| (k as u64, s))
            .chain(std::iter::once((3, &missing)))
            .collect();
        let histogram = stage_histogram(cycles, [], stage_bucket_count(1_000_000));
        assert_eq!(histogram.columns.len(), 6);
        let wake = &histogram.columns[0];
        assert_eq!(wake.buckets[2], 4, "2.999 µs truncates to 2");
        let period = &histogram.columns[1];
        assert_eq!(period.samples(), 3, "the first cycle has no period");
        assert_eq!(period.buckets[1000], 3);
        let round_trip = &histogram.columns[5];
        assert_eq!(
            round_trip.samples(),
            3,
            "a missing stamp leaves the cycle out"
        );
        assert_eq!(round_trip.min_us, 16);
    }

    #[test]
    fn options_become_cyclictest_arguments() {
        let options = CyclictestOptions {
            interval_us: 100,
            loops: 50_000,
            priority: Some(80),
            cpu: Some(0),
            mlockall: true,
            cpu_dma_latency_us: Some(0),
            buckets: 20_000,
        };
        assert_eq!(
            options.args(Path::new("/tmp/h")).join(" "),
            "-q -m -p 80 -a 0 -i 100 -l 50000 -h 20000 --histfile=/tmp/h --latency=0"
        );
        let laptop = CyclictestOptions {
            cpu_dma_latency_us: None,
            priority: None,
            cpu: None,
            mlockall: false,
            ..options
        };
        assert_eq!(
            laptop.args(Path::new("h")).join(" "),
            "-q -i 100 -l 50000 -h 20000 --histfile=h --laptop"
        );
    }
}
