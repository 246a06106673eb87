//! PNG figures of a logged run (`anpid report --plot DIR`), drawn with pure-Rust `plotters`
//! into a memory buffer and encoded with `png`: no system font or image library. Text uses the
//! DejaVu Sans font shipped in `assets/fonts/` (Bitstream Vera licence, beside it).
//!
//! Figures (paper Fig. 2 style): `tracking.png` (reference vs output per axis), `errors.png`,
//! `torques.png`, `k0.png`, `u_nn.png`, and for runs with timing stamps
//! `latency_percentiles.png` and `wake_lateness.png`.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;

use super::LogContents;
use super::report::LogReport;
use crate::latency::Stage;

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
pub(crate) const FONT_FAMILY: &str = "sans-serif";
const WIDTH: u32 = 1200;
const HEIGHT: u32 = 800;
/// Points drawn per series at most: more is invisible at this width and slow to draw.
const MAX_POINTS: usize = 6000;
const WAKE_LATENESS_BINS: usize = 100;

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot create plot directory {path}: {source}")]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot draw {path}: {detail}")]
    Draw { path: PathBuf, detail: String },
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

/// A file name, a title and its panels (y label, series).
type Figure<'a> = (&'static str, String, Vec<(&'static str, Vec<Series<'a>>)>);

struct Series<'a> {
    label: &'a str,
    values: Vec<f64>,
    color: RGBColor,
}

/// Every `stride`-th point, so a series has at most [`MAX_POINTS`].
fn decimated(t: &[f64], values: &[f64]) -> Vec<(f64, f64)> {
    let stride = t.len().div_ceil(MAX_POINTS).max(1);
    t.iter()
        .zip(values)
        .step_by(stride)
        .map(|(&t, &v)| (t, v))
        .filter(|(_, v)| v.is_finite())
        .collect()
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

/// Draws into an RGB buffer with `draw`, then writes it as PNG.
pub(crate) fn figure(
    path: &Path,
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<(), String>,
) -> Result<(), PlotError> {
    let mut buffer = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (WIDTH, HEIGHT)).into_drawing_area();
        let drawn = root
            .fill(&WHITE)
            .map_err(|e| e.to_string())
            .and_then(|()| draw(&root))
            .and_then(|()| root.present().map_err(|e| e.to_string()));
        drawn.map_err(|detail| PlotError::Draw {
            path: path.to_owned(),
            detail,
        })?;
    }
    save_png(path, &buffer)
}

/// One panel per entry of `panels`, stacked, sharing the time axis.
fn time_series(
    path: &Path,
    title: &str,
    t: &[f64],
    panels: &[(&str, Vec<Series<'_>>)],
) -> Result<(), PlotError> {
    let t_range = (
        t.first().copied().unwrap_or(0.0),
        t.last().copied().unwrap_or(1.0).max(1e-9),
    );
    figure(path, |root| {
        let root = root
            .titled(title, (FONT_FAMILY, 26))
            .map_err(|e| e.to_string())?;
        for (area, (y_label, series)) in root.split_evenly((panels.len(), 1)).iter().zip(panels) {
            let y_range = finite_range(series.iter().flat_map(|s| s.values.iter().copied()));
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(80)
                .build_cartesian_2d(t_range.0..t_range.1, y_range.0..y_range.1)
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("t (s)")
                .y_desc(*y_label)
                .label_style((FONT_FAMILY, 14))
                .draw()
                .map_err(|e| e.to_string())?;
            for s in series {
                let color = s.color;
                chart
                    .draw_series(LineSeries::new(
                        decimated(t, &s.values),
                        color.stroke_width(2),
                    ))
                    .map_err(|e| e.to_string())?
                    .label(s.label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font((FONT_FAMILY, 14))
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    })
}

/// Writes every figure into `dir` (created if needed); returns the files written.
pub fn write_plots(
    log: &LogContents,
    report: &LogReport,
    dir: &Path,
) -> Result<Vec<PathBuf>, PlotError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDir {
        path: dir.to_owned(),
        source,
    })?;
    let mut written = Vec::new();
    let commands = &log.commands;
    let t: Vec<f64> = commands.iter().map(|c| c.output.t).collect();
    let column = |pick: fn(&super::LoggedCommand) -> f64| commands.iter().map(pick).collect();
    let name = format!("{} / {}", report.scenario, report.controller);

    let figures: [Figure<'_>; 5] = [
        (
            "tracking.png",
            format!("{name}: reference and output"),
            vec![
                (
                    "x (m)",
                    vec![
                        Series {
                            label: "x_d",
                            values: column(|c| c.output.x_d.x),
                            color: RED,
                        },
                        Series {
                            label: "x",
                            values: column(|c| c.output.x.x),
                            color: BLUE,
                        },
                    ],
                ),
                (
                    "y (m)",
                    vec![
                        Series {
                            label: "y_d",
                            values: column(|c| c.output.x_d.y),
                            color: RED,
                        },
                        Series {
                            label: "y",
                            values: column(|c| c.output.x.y),
                            color: BLUE,
                        },
                    ],
                ),
            ],
        ),
        (
            "errors.png",
            format!("{name}: tracking error e = x_d - x"),
            vec![
                (
                    "e_x (m)",
                    vec![Series {
                        label: "e_x",
                        values: column(|c| c.output.e.x),
                        color: BLUE,
                    }],
                ),
                (
                    "e_y (m)",
                    vec![Series {
                        label: "e_y",
                        values: column(|c| c.output.e.y),
                        color: BLUE,
                    }],
                ),
            ],
        ),
        (
            "torques.png",
            format!("{name}: commanded torque"),
            vec![
                (
                    "tau_1 (N m)",
                    vec![Series {
                        label: "tau_1",
                        values: column(|c| c.output.tau.x),
                        color: BLUE,
                    }],
                ),
                (
                    "tau_2 (N m)",
                    vec![Series {
                        label: "tau_2",
                        values: column(|c| c.output.tau.y),
                        color: BLUE,
                    }],
                ),
            ],
        ),
        (
            "k0.png",
            format!("{name}: adaptive gain k0"),
            vec![(
                "k0",
                vec![
                    Series {
                        label: "k0_x",
                        values: column(|c| c.output.k0.x),
                        color: BLUE,
                    },
                    Series {
                        label: "k0_y",
                        values: column(|c| c.output.k0.y),
                        color: RED,
                    },
                ],
            )],
        ),
        (
            "u_nn.png",
            format!("{name}: network output u_NN"),
            vec![(
                "u_NN",
                vec![
                    Series {
                        label: "u_NN x",
                        values: column(|c| c.output.u_nn.x),
                        color: BLUE,
                    },
                    Series {
                        label: "u_NN y",
                        values: column(|c| c.output.u_nn.y),
                        color: RED,
                    },
                ],
            )],
        ),
    ];
    for (file, title, panels) in &figures {
        let path = dir.join(file);
        time_series(&path, title, &t, panels)?;
        written.push(path);
    }

    let latency = &report.recomputed_latency;
    if Stage::ALL.iter().any(|&s| !latency.histogram(s).is_empty()) {
        let path = dir.join("latency_percentiles.png");
        latency_percentiles(&path, &name, report)?;
        written.push(path);
        let path = dir.join("wake_lateness.png");
        wake_lateness(&path, &name, log)?;
        written.push(path);
    }
    Ok(written)
}

const STAGE_COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Latency against percentile on the usual "nines" axis: x = log10(1 / (1 − q)), every stage
/// but the period.
fn latency_percentiles(path: &Path, name: &str, report: &LogReport) -> Result<(), PlotError> {
    let hists = &report.recomputed_latency;
    // The period (≈ Ts) is not a latency and would flatten every other curve.
    let curves: Vec<(&str, Vec<(f64, f64)>)> = Stage::ALL
        .iter()
        .filter(|&&stage| stage != Stage::Period && !hists.histogram(stage).is_empty())
        .map(|&stage| {
            let points = hists
                .histogram(stage)
                .iter_quantiles(5)
                .filter(|v| v.quantile_iterated_to() < 1.0)
                .map(|v| {
                    let nines = (1.0 / (1.0 - v.quantile_iterated_to())).log10();
                    (nines, v.value_iterated_to() as f64 / 1e3)
                })
                .collect();
            (stage.name(), points)
        })
        .collect();
    let x_max = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|&(x, _)| x))
        .fold(1.0f64, f64::max);
    let y_max = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|&(_, y)| y))
        .fold(1.0f64, f64::max);
    figure(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("{name}: latency by percentile"), (FONT_FAMILY, 26))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..x_max * 1.05, 0.0..y_max * 1.05)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("percentile (x = nines: 1 = 90 %, 2 = 99 %, 3 = 99.9 %, ...)")
            .y_desc("latency (µs)")
            .label_style((FONT_FAMILY, 14))
            .draw()
            .map_err(|e| e.to_string())?;
        for (index, (stage, points)) in curves.iter().enumerate() {
            let color = STAGE_COLORS[index % STAGE_COLORS.len()];
            chart
                .draw_series(LineSeries::new(
                    points.iter().copied(),
                    color.stroke_width(2),
                ))
                .map_err(|e| e.to_string())?
                .label(*stage)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT_FAMILY, 14))
            .draw()
            .map_err(|e| e.to_string())
    })
}

/// Histogram of the plant's wake lateness (wake − scheduled), in µs.
fn wake_lateness(path: &Path, name: &str, log: &LogContents) -> Result<(), PlotError> {
    let lateness_us: Vec<f64> = log
        .timing
        .iter()
        .filter(|t| t.stamps.scheduled_ns != 0 && t.stamps.wake_ns >= t.stamps.scheduled_ns)
        .map(|t| (t.stamps.wake_ns - t.stamps.scheduled_ns) as f64 / 1e3)
        .collect();
    let max = lateness_us.iter().copied().fold(1e-3f64, f64::max);
    let bin_width = max / WAKE_LATENESS_BINS as f64;
    let mut counts = vec![0u64; WAKE_LATENESS_BINS];
    for value in &lateness_us {
        let bin = ((value / bin_width) as usize).min(WAKE_LATENESS_BINS - 1);
        counts[bin] += 1;
    }
    let highest = counts.iter().copied().max().unwrap_or(1).max(1);
    figure(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{name}: wake lateness ({} cycles)", lateness_us.len()),
                (FONT_FAMILY, 26),
            )
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..max * 1.02, 0.0..(highest as f64 * 1.05))
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("wake - scheduled (µs)")
            .y_desc("cycles")
            .label_style((FONT_FAMILY, 14))
            .draw()
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(counts.iter().enumerate().map(|(bin, &count)| {
                let left = bin as f64 * bin_width;
                Rectangle::new(
                    [(left, 0.0), (left + bin_width, count as f64)],
                    BLUE.mix(0.7).filled(),
                )
            }))
            .map_err(|e| e.to_string())?;
        Ok(())
    })
}
