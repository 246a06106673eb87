//! PNG figures of a logged run (`anpid report --plot DIR`), drawn with pure-Rust `plotters`
//! into a memory buffer and encoded with `png`: no system font or image library. Text uses the
//! DejaVu Sans font shipped in `assets/fonts/` (Bitstream Vera licence, beside it).
//!
//! Figures (paper Fig. 2 style): `tracking.png` (reference vs output per axis), `errors.png`
//! (the tracking error against the metric window), `torques.png`, `k0.png`, `u_nn.png`,
//! `timing.png` (deadline misses and skipped ticks over time), and for runs with timing stamps
//! `latency_histogram.png` (cyclictest / OSADL style: µs buckets, log count axis, the maximum
//! marked) and `latency_percentiles.png` (the HdrHistogram axis: x = 1/(1 − p) on a log
//! scale, labelled 90 % … 99.999 %, log latency axis; the floor beside the loop when a
//! baseline was measured).
//!
//! The figures are fed one cycle at a time ([`PlotCollector::feed`]) and keep a min/max
//! envelope per pixel column, so memory stays flat however long the log.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

use crate::analysis::log_report::LogReport;
use crate::config::Config;
use crate::log::CycleRecords;
use crate::platform::latency::{PercentileSummary, Stage};

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
pub(crate) const FONT_FAMILY: &str = "sans-serif";
const WIDTH: u32 = 1200;
const HEIGHT: u32 = 800;
/// Columns of a time-series envelope: one per pixel of the plot area, about.
const COLUMNS: usize = 1100;
/// Buckets of the latency histogram at most (1 µs each when the maximum allows).
const HISTOGRAM_BUCKETS: u64 = 2000;

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot create plot directory {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot draw {path}: {source}")]
    Draw {
        path: PathBuf,
        #[source]
        source: DrawError,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot encode {path} as PNG: {source}")]
    Encode {
        path: PathBuf,
        source: png::EncodingError,
    },
}

pub(crate) fn register_font() {
    static REGISTER: Once = Once::new();
    REGISTER.call_once(|| {
        // The font is compiled in and known to parse; a failure would only lose the text.
        for style in [FontStyle::Normal, FontStyle::Bold] {
            let _ = plotters::style::register_font(FONT_FAMILY, style, FONT);
        }
    });
}

fn finite_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (low, high) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !low.is_finite() {
        return (-1.0, 1.0);
    }
    let margin = ((high - low) * 0.05).max(1e-12);
    (low - margin, high + margin)
}

fn save_png(path: &Path, buffer: &[u8]) -> Result<(), PlotError> {
    let file = File::create(path).map_err(|source| PlotError::Write {
        path: path.to_owned(),
        source,
    })?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), WIDTH, HEIGHT);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let encode_error = |source| PlotError::Encode {
        path: path.to_owned(),
        source,
    };
    let mut writer = encoder.write_header().map_err(encode_error)?;
    writer.write_image_data(buffer).map_err(encode_error)?;
    writer.finish().map_err(encode_error)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// What plotters reports when drawing into the bitmap fails.
pub type DrawError =
    DrawingAreaErrorKind<<BitMapBackend<'static> as plotters::backend::DrawingBackend>::ErrorType>;

/// Draws into an RGB buffer with `draw`, then writes it as PNG.
pub(crate) fn figure(
    path: &Path,
    draw: impl FnOnce(&Area<'_>) -> Result<(), DrawError>,
) -> Result<(), PlotError> {
    let mut buffer = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (WIDTH, HEIGHT)).into_drawing_area();
        let drawn = root
            .fill(&WHITE)
            .and_then(|()| draw(&root))
            .and_then(|()| root.present());
        drawn.map_err(|source| PlotError::Draw {
            path: path.to_owned(),
            source,
        })?;
    }
    save_png(path, &buffer)
}

/// A series decimated to a min/max envelope per column of a fixed time axis.
#[derive(Debug, Clone)]
struct Envelope {
    min: Vec<f64>,
    max: Vec<f64>,
}

impl Envelope {
    fn new() -> Self {
        Self {
            min: vec![f64::INFINITY; COLUMNS],
            max: vec![f64::NEG_INFINITY; COLUMNS],
        }
    }

    fn add(&mut self, column: usize, value: f64) {
        if value.is_finite() {
            self.min[column] = self.min[column].min(value);
            self.max[column] = self.max[column].max(value);
        }
    }

    fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.min
            .iter()
            .chain(&self.max)
            .copied()
            .filter(|v| v.is_finite())
    }

    /// The envelope as one polyline: per column its minimum then its maximum, so a column
    /// that spans a range draws as a vertical stroke and a quiet one as a line.
    fn points<'a>(&'a self, axis: &'a TimeAxis) -> impl Iterator<Item = (f64, f64)> + 'a {
        (0..COLUMNS)
            .filter(|&c| self.min[c].is_finite())
            .flat_map(move |c| {
                let t = axis.column_time(c);
                [(t, self.min[c]), (t, self.max[c])]
            })
    }
}

/// The time axis of the envelopes: the cycles of the log (or slice) spread over the columns.
#[derive(Debug, Clone, Copy)]
struct TimeAxis {
    first_cycle: u64,
    cycles: u64,
    ts: f64,
}

impl TimeAxis {
    fn column(&self, cycle: u64) -> Option<usize> {
        let offset = cycle.checked_sub(self.first_cycle)?;
        (offset < self.cycles)
            .then(|| ((offset as u128 * COLUMNS as u128) / self.cycles as u128) as usize)
    }

    fn column_time(&self, column: usize) -> f64 {
        let offset = (column as f64 + 0.5) * self.cycles as f64 / COLUMNS as f64;
        (self.first_cycle as f64 + offset) * self.ts
    }

    fn range(&self) -> (f64, f64) {
        let t0 = self.first_cycle as f64 * self.ts;
        (t0, t0 + (self.cycles.max(1) as f64) * self.ts)
    }

    /// The time one column spans (s).
    fn column_span_s(&self) -> f64 {
        self.cycles as f64 * self.ts / COLUMNS as f64
    }
}

/// The controller signals drawn over time, in figure order.
#[derive(Clone, Copy)]
enum Signal {
    X,
    Xd,
    Y,
    Yd,
    Ex,
    Ey,
    Tau1,
    Tau2,
    K0x,
    K0y,
    UnnX,
    UnnY,
}

const SIGNAL_COUNT: usize = 12;

impl Signal {
    fn of(self, output: &crate::model::control::ControllerOutput) -> f64 {
        match self {
            Self::X => output.x.x,
            Self::Xd => output.x_d.x,
            Self::Y => output.x.y,
            Self::Yd => output.x_d.y,
            Self::Ex => output.e.x,
            Self::Ey => output.e.y,
            Self::Tau1 => output.tau.x,
            Self::Tau2 => output.tau.y,
            Self::K0x => output.k0.x,
            Self::K0y => output.k0.y,
            Self::UnnX => output.u_nn.x,
            Self::UnnY => output.u_nn.y,
        }
    }

    const ALL: [Signal; SIGNAL_COUNT] = [
        Self::X,
        Self::Xd,
        Self::Y,
        Self::Yd,
        Self::Ex,
        Self::Ey,
        Self::Tau1,
        Self::Tau2,
        Self::K0x,
        Self::K0y,
        Self::UnnX,
        Self::UnnY,
    ];
}

/// A floor curve measured by `anpid run --baseline`, drawn beside a loop stage.
#[derive(Debug, Clone)]
pub struct FloorCurve {
    /// The loop stage it is the floor of.
    pub stage: Stage,
    /// e.g. "timer floor (wake_late)".
    pub label: String,
    pub summary: PercentileSummary,
}

/// A panel of a time-series figure: its title and its (label, signal, colour) series.
type Panel<'a> = (&'a str, Vec<(&'a str, Signal, RGBColor)>);

/// Everything the figures need, gathered one cycle at a time in constant memory.
pub struct PlotCollector {
    axis: TimeAxis,
    signals: Vec<Envelope>,
    misses: Vec<u64>,
    skipped: Vec<u64>,
    window_s: (f64, f64),
}

impl PlotCollector {
    /// For the cycles `first..=last` of a log of `config` (`last` past the plan is cut to it).
    pub fn new(config: &Config, first: u64, last: u64) -> Self {
        let end = config.cycles().min(last.saturating_add(1)).max(first + 1);
        Self {
            axis: TimeAxis {
                first_cycle: first,
                cycles: end - first,
                ts: config.run.ts_s,
            },
            signals: vec![Envelope::new(); SIGNAL_COUNT],
            misses: vec![0; COLUMNS],
            skipped: vec![0; COLUMNS],
            window_s: (config.metrics.window_start_s, config.metrics.window_end_s),
        }
    }

    pub fn feed(&mut self, group: &CycleRecords) {
        if let Some(command) = &group.command
            && let Some(column) = self.axis.column(command.cycle)
        {
            for (envelope, signal) in self.signals.iter_mut().zip(Signal::ALL) {
                envelope.add(column, signal.of(&command.output));
            }
        }
        if let Some(timing) = &group.timing
            && let Some(column) = self.axis.column(timing.cycle)
        {
            self.misses[column] += u64::from(timing.verdict.verdict.is_miss());
            self.skipped[column] += timing.verdict.skipped_ticks;
        }
    }

    fn envelope(&self, signal: Signal) -> &Envelope {
        &self.signals[signal as usize]
    }

    /// Writes every figure into `dir` (created if needed); returns the files written. `floor`:
    /// the baseline's curves, when one was measured.
    pub fn write(
        &self,
        report: &LogReport,
        floor: &[FloorCurve],
        dir: &Path,
    ) -> Result<Vec<PathBuf>, PlotError> {
        register_font();
        std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDir {
            path: dir.to_owned(),
            source,
        })?;
        let mut written = Vec::new();
        let name = format!("{} / {}", report.scenario, report.controller);
        let decimation = format!(
            "min/max per {:.3} s column",
            self.axis.column_span_s().max(self.axis.ts)
        );
        type Panel = (&'static str, Vec<(&'static str, Signal, RGBColor)>);
        let figures: [(&str, String, Vec<Panel>, bool); 5] = [
            (
                "tracking.png",
                format!("{name}: reference and output"),
                vec![
                    (
                        "x (m)",
                        vec![("x_d", Signal::Xd, RED), ("x", Signal::X, BLUE)],
                    ),
                    (
                        "y (m)",
                        vec![("y_d", Signal::Yd, RED), ("y", Signal::Y, BLUE)],
                    ),
                ],
                false,
            ),
            (
                "errors.png",
                format!("{name}: tracking error e = x_d - x"),
                vec![
                    ("e_x (m)", vec![("e_x", Signal::Ex, BLUE)]),
                    ("e_y (m)", vec![("e_y", Signal::Ey, BLUE)]),
                ],
                true,
            ),
            (
                "torques.png",
                format!("{name}: commanded torque"),
                vec![
                    ("tau_1 (N m)", vec![("tau_1", Signal::Tau1, BLUE)]),
                    ("tau_2 (N m)", vec![("tau_2", Signal::Tau2, BLUE)]),
                ],
                false,
            ),
            (
                "k0.png",
                format!("{name}: adaptive gain k0"),
                vec![(
                    "k0",
                    vec![("k0_x", Signal::K0x, BLUE), ("k0_y", Signal::K0y, RED)],
                )],
                false,
            ),
            (
                "u_nn.png",
                format!("{name}: network output u_NN"),
                vec![(
                    "u_NN",
                    vec![
                        ("u_NN x", Signal::UnnX, BLUE),
                        ("u_NN y", Signal::UnnY, RED),
                    ],
                )],
                false,
            ),
        ];
        for (file, title, panels, window) in &figures {
            let path = dir.join(file);
            let title = if *window {
                let metrics = report.tracking.as_ref().map_or(String::new(), |m| {
                    format!(", RMS in window {:.2e} / {:.2e} m", m.x.rms, m.y.rms)
                });
                format!("{title}{metrics}")
            } else {
                title.clone()
            };
            self.time_series(&path, &title, panels, *window, &decimation)?;
            written.push(path);
        }
        let path = dir.join("timing.png");
        self.timing_figure(&path, &name, report)?;
        written.push(path);

        let latency = &report.recomputed_latency;
        if Stage::ALL
            .iter()
            .any(|&s| s != Stage::Period && !latency.histogram(s).is_empty())
        {
            let path = dir.join("latency_histogram.png");
            latency_histogram(&path, &name, report)?;
            written.push(path);
            let path = dir.join("latency_percentiles.png");
            latency_percentiles(&path, &name, report, floor)?;
            written.push(path);
        }
        Ok(written)
    }

    /// One panel per entry of `panels`, stacked, sharing the time axis; `window` shades the
    /// metric window.
    fn time_series(
        &self,
        path: &Path,
        title: &str,
        panels: &[Panel<'_>],
        window: bool,
        decimation: &str,
    ) -> Result<(), PlotError> {
        let t_range = self.axis.range();
        let (w0, w1) = self.window_s;
        figure(path, |root| {
            let root = root.titled(title, (FONT_FAMILY, 24))?;
            for (area, (y_label, series)) in root.split_evenly((panels.len(), 1)).iter().zip(panels)
            {
                let y_range = finite_range(
                    series
                        .iter()
                        .flat_map(|(_, signal, _)| self.envelope(*signal).values()),
                );
                let mut chart = ChartBuilder::on(area)
                    .margin(10)
                    .x_label_area_size(35)
                    .y_label_area_size(90)
                    .build_cartesian_2d(t_range.0..t_range.1, y_range.0..y_range.1)?;
                chart
                    .configure_mesh()
                    .x_desc(format!("t (s)   [{decimation}]"))
                    .y_desc(*y_label)
                    .label_style((FONT_FAMILY, 14))
                    .draw()?;
                if window {
                    let (a, b) = (w0.max(t_range.0), w1.min(t_range.1));
                    if a < b {
                        let shade = RGBColor(255, 200, 60).mix(0.25);
                        chart
                            .draw_series([Rectangle::new(
                                [(a, y_range.0), (b, y_range.1)],
                                shade.filled(),
                            )])?
                            .label(format!("metric window [{w0}, {w1}] s"))
                            .legend(move |(x, y)| {
                                Rectangle::new([(x, y - 5), (x + 20, y + 5)], shade.filled())
                            });
                    }
                }
                for (label, signal, color) in series {
                    let color = *color;
                    chart
                        .draw_series(LineSeries::new(
                            self.envelope(*signal).points(&self.axis),
                            color.stroke_width(2),
                        ))?
                        .label(*label)
                        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
                }
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.8))
                    .border_style(BLACK)
                    .label_font((FONT_FAMILY, 14))
                    .draw()?;
            }
            Ok(())
        })
    }

    /// Deadline misses, fallbacks and skipped ticks per column over time.
    fn timing_figure(&self, path: &Path, name: &str, report: &LogReport) -> Result<(), PlotError> {
        let t_range = self.axis.range();
        let span_ms = self.axis.column_span_s().max(self.axis.ts) * 1e3;
        let panels: [(String, &[u64], RGBColor); 2] = [
            (
                format!(
                    "deadline misses: {} (fallback hold {}, zero {})",
                    report.deadline_misses, report.fallback_hold, report.fallback_zero
                ),
                &self.misses,
                RGBColor(214, 39, 40),
            ),
            (
                format!("skipped ticks: {}", report.skipped_ticks),
                &self.skipped,
                RGBColor(148, 103, 189),
            ),
        ];
        figure(path, |root| {
            let root = root.titled(
                &format!("{name}: misses and skipped ticks over time"),
                (FONT_FAMILY, 24),
            )?;
            for (area, (label, counts, color)) in root.split_evenly((2, 1)).iter().zip(&panels) {
                let highest = counts.iter().copied().max().unwrap_or(0).max(1);
                let mut chart = ChartBuilder::on(area)
                    .caption(label, (FONT_FAMILY, 18))
                    .margin(10)
                    .x_label_area_size(35)
                    .y_label_area_size(90)
                    .build_cartesian_2d(t_range.0..t_range.1, 0.0..highest as f64 * 1.1)?;
                chart
                    .configure_mesh()
                    .x_desc("t (s)")
                    .y_desc(format!("per {span_ms:.3} ms"))
                    .label_style((FONT_FAMILY, 14))
                    .draw()?;
                let color = *color;
                let width = self.axis.column_span_s().max(self.axis.ts);
                chart.draw_series(counts.iter().enumerate().filter(|(_, c)| **c > 0).map(
                    |(column, &count)| {
                        let t = self.axis.column_time(column) - width / 2.0;
                        Rectangle::new([(t, 0.0), (t + width, count as f64)], color.filled())
                    },
                ))?;
                if counts.iter().all(|&c| c == 0) {
                    chart.draw_series([Text::new(
                        "none",
                        ((t_range.0 + t_range.1) / 2.0, highest as f64 * 0.5),
                        (FONT_FAMILY, 20),
                    )])?;
                }
            }
            Ok(())
        })
    }
}

const STAGE_COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn stage_color(stage: Stage) -> RGBColor {
    let index = Stage::ALL.iter().position(|&s| s == stage).unwrap_or(0);
    STAGE_COLORS[index % STAGE_COLORS.len()]
}

/// The latency stages drawn (the period is not a latency and would flatten the rest).
fn drawn_stages(report: &LogReport) -> Vec<Stage> {
    Stage::ALL
        .iter()
        .copied()
        .filter(|&s| s != Stage::Period && !report.recomputed_latency.histogram(s).is_empty())
        .collect()
}

/// cyclictest / OSADL latency plot: samples per µs bucket on a log axis, one line per stage,
/// each stage's maximum marked.
fn latency_histogram(path: &Path, name: &str, report: &LogReport) -> Result<(), PlotError> {
    let hists = &report.recomputed_latency;
    let stages = drawn_stages(report);
    let max_ns = stages
        .iter()
        .map(|&s| hists.histogram(s).max())
        .max()
        .unwrap_or(1)
        .max(1);
    let max_us = max_ns.div_ceil(1000).max(1);
    let bucket_us = max_us.div_ceil(HISTOGRAM_BUCKETS).max(1);
    let buckets = max_us.div_ceil(bucket_us) + 1;
    let curves: Vec<(Stage, Vec<u64>)> = stages
        .iter()
        .map(|&stage| {
            let mut counts = vec![0u64; buckets as usize];
            for value in hists.histogram(stage).iter_recorded() {
                let bucket = (value.value_iterated_to() / 1000 / bucket_us).min(buckets - 1);
                counts[bucket as usize] += value.count_at_value();
            }
            (stage, counts)
        })
        .collect();
    let highest = curves
        .iter()
        .flat_map(|(_, c)| c.iter().copied())
        .max()
        .unwrap_or(1)
        .max(1);
    let cycles = stages.first().map_or(0, |&s| hists.histogram(s).len());
    figure(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{name}: latency histogram ({cycles} cycles, {bucket_us} µs buckets)"),
                (FONT_FAMILY, 24),
            )
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(90)
            .build_cartesian_2d(
                0.0..(buckets * bucket_us) as f64 * 1.02,
                (0.8..highest as f64 * 3.0).log_scale(),
            )?;
        chart
            .configure_mesh()
            .x_desc("latency (µs)")
            .y_desc("number of samples (log)")
            .label_style((FONT_FAMILY, 14))
            .draw()?;
        let x_end = (buckets * bucket_us) as f64 * 1.02;
        for (index, (stage, counts)) in curves.iter().enumerate() {
            let color = stage_color(*stage);
            // A step line: each bucket a flat top; empty buckets drop to the axis floor.
            let points: Vec<(f64, f64)> = counts
                .iter()
                .enumerate()
                .flat_map(|(bucket, &count)| {
                    let left = (bucket as u64 * bucket_us) as f64;
                    let y = if count == 0 { 0.8 } else { count as f64 };
                    [(left, y), (left + bucket_us as f64, y)]
                })
                .collect();
            let max = hists.histogram(*stage).max() as f64 / 1e3;
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))?
                .label(format!("{} (max {max:.1} µs)", stage.name()))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
            chart.draw_series(DashedLineSeries::new(
                [(max, 0.8), (max, highest as f64 * 3.0)],
                6,
                4,
                color.stroke_width(1),
            ))?;
            // Labels staggered down the log axis, and kept inside the plot at its right edge.
            let label_y = highest as f64 * 1.5 / 2f64.powi(index as i32);
            let label_x = if max > 0.85 * x_end {
                max - 0.1 * x_end
            } else {
                max
            };
            chart.draw_series([Text::new(
                format!(" max {max:.0} µs"),
                (label_x, label_y),
                (FONT_FAMILY, 13).into_font().color(&color),
            )])?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT_FAMILY, 14))
            .draw()
    })
}

/// The percentile of an HdrHistogram axis value x = 1/(1 − p), as the axis labels it.
fn percentile_label(x: f64) -> String {
    let nines = x.log10();
    if (nines - nines.round()).abs() > 1e-6 || nines.round() < 1.0 {
        return if nines.abs() < 1e-6 {
            "0 %".to_owned()
        } else {
            String::new()
        };
    }
    let decimals = (nines.round() as usize).saturating_sub(2);
    format!("{:.*} %", decimals, 100.0 * (1.0 - 1.0 / x))
}

/// Latency against percentile on the HdrHistogram axis: x = 1/(1 − p), log, labelled
/// 90 %, 99 %, 99.9 %…; log latency. The floor's percentiles (a baseline) beside the loop's.
fn latency_percentiles(
    path: &Path,
    name: &str,
    report: &LogReport,
    floor: &[FloorCurve],
) -> Result<(), PlotError> {
    let hists = &report.recomputed_latency;
    let curves: Vec<(Stage, Vec<(f64, f64)>)> = drawn_stages(report)
        .into_iter()
        .map(|stage| {
            let histogram = hists.histogram(stage);
            let mut points: Vec<(f64, f64)> = histogram
                .iter_quantiles(5)
                .filter(|v| v.quantile_iterated_to() < 1.0)
                .map(|v| {
                    (
                        1.0 / (1.0 - v.quantile_iterated_to()),
                        (v.value_iterated_to() as f64 / 1e3).max(1e-3),
                    )
                })
                .collect();
            // The maximum, at the resolution the sample count allows: x = n.
            points.push((
                (histogram.len() as f64).max(1.0),
                (histogram.max() as f64 / 1e3).max(1e-3),
            ));
            (stage, points)
        })
        .collect();
    let floor_points: Vec<(&FloorCurve, Vec<(f64, f64)>)> = floor
        .iter()
        .map(|curve| {
            let s = &curve.summary;
            let points = [
                (2.0, s.p50),
                (10.0, s.p90),
                (100.0, s.p99),
                (1e3, s.p999),
                (1e4, s.p9999),
                ((s.count as f64).max(1e4), s.max),
            ]
            .into_iter()
            .filter(|&(x, y)| x <= (s.count as f64).max(2.0) && y > 0.0)
            .collect();
            (curve, points)
        })
        .collect();
    let all = || {
        curves
            .iter()
            .flat_map(|(_, p)| p.iter().copied())
            .chain(floor_points.iter().flat_map(|(_, p)| p.iter().copied()))
    };
    let x_max = all().map(|(x, _)| x).fold(100.0f64, f64::max);
    let x_max = 10f64.powf(x_max.log10().ceil());
    let y_max = all().map(|(_, y)| y).fold(1.0f64, f64::max) * 2.0;
    let y_min = all()
        .map(|(_, y)| y)
        .fold(f64::INFINITY, f64::min)
        .clamp(1e-3, 1.0)
        / 2.0;
    figure(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("{name}: latency by percentile"), (FONT_FAMILY, 24))
            .margin(15)
            .x_label_area_size(50)
            .y_label_area_size(90)
            .build_cartesian_2d((1.0..x_max).log_scale(), (y_min..y_max).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("percentile (x = 1/(1 - p), log)")
            .y_desc("latency (µs, log)")
            .x_label_formatter(&|x| percentile_label(*x))
            .label_style((FONT_FAMILY, 14))
            .draw()?;
        for (stage, points) in &curves {
            let color = stage_color(*stage);
            chart
                .draw_series(LineSeries::new(
                    points.iter().copied(),
                    color.stroke_width(2),
                ))?
                .label(format!("{} (loop)", stage.name()))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
        }
        for (curve, points) in &floor_points {
            let color = stage_color(curve.stage);
            chart
                .draw_series(DashedLineSeries::new(
                    points.iter().copied(),
                    8,
                    5,
                    color.stroke_width(2),
                ))?
                .label(curve.label.clone())
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 8, y)], color.stroke_width(2))
                });
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT_FAMILY, 14))
            .draw()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_percentile_axis_is_labelled_in_nines() {
        assert_eq!(percentile_label(10.0), "90 %");
        assert_eq!(percentile_label(100.0), "99 %");
        assert_eq!(percentile_label(1000.0), "99.9 %");
        assert_eq!(percentile_label(10000.0), "99.99 %");
        assert_eq!(percentile_label(30.0), "");
    }

    #[test]
    fn every_cycle_lands_in_a_column() {
        let axis = TimeAxis {
            first_cycle: 100,
            cycles: 3_600_000,
            ts: 1e-3,
        };
        assert_eq!(axis.column(99), None);
        assert_eq!(axis.column(100), Some(0));
        assert_eq!(axis.column(100 + 3_599_999), Some(COLUMNS - 1));
        assert_eq!(axis.column(100 + 3_600_000), None);
    }
}
