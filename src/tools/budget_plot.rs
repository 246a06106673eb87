//! `anpid budget --plot DIR`: `budget.png`, the tracking RMS against latency per controller on
//! log axes. The RMS is that of |e|, √(RMS_x² + RMS_y²); the zero-latency value of each
//! controller is a dashed line and its tolerance limit a dotted one; each cliff (the first
//! diverged latency) is a vertical line in the controller's colour. With a trace a point of
//! scale S is drawn at S × the recorded p99.9 offset, and the recorded p50/p99/p99.9 are grey
//! vertical lines.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::analysis::budget::BudgetReport;
use crate::analysis::budget_report::contender_label;
use crate::analysis::table1::Contender;
use crate::model::control::ControllerKind;
use crate::tools::plot::{FONT_FAMILY, PlotError, figure, register_font};

const COLORS: [RGBColor; 7] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(188, 189, 34),
];

fn color(kind: ControllerKind) -> RGBColor {
    match kind {
        ControllerKind::Cpid => COLORS[0],
        ControllerKind::Apid => COLORS[1],
        ControllerKind::Anpid => COLORS[2],
        ControllerKind::Ct => COLORS[3],
        ControllerKind::AnpidFf => COLORS[4],
        ControllerKind::AnpidPlus => COLORS[5],
        ControllerKind::AnpidLink => COLORS[6],
    }
}

/// The colour your own controllers get (the built-in ones have theirs).
const CUSTOM_COLORS: [RGBColor; 3] = [
    RGBColor(23, 190, 207),
    RGBColor(227, 119, 194),
    RGBColor(64, 64, 64),
];

/// A controller's label and colour in the plot.
pub(crate) type Style = (String, RGBColor);

/// [`Style`] of a controller; `custom` counts your controllers so far.
pub(crate) fn style(contender: &Contender, custom: &mut usize) -> Style {
    let color = match contender {
        Contender::Builtin(kind) => color(*kind),
        Contender::Custom { .. } => {
            *custom += 1;
            CUSTOM_COLORS[(*custom - 1) % CUSTOM_COLORS.len()]
        }
    };
    (contender_label(contender), color)
}

/// Writes `dir/budget.png` (the directory is created if needed).
pub fn write(report: &BudgetReport, dir: &Path) -> Result<PathBuf, PlotError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDir {
        path: dir.to_owned(),
        source,
    })?;
    let path = dir.join("budget.png");
    // x in ms: the latency, or the scale × the recorded p99.9.
    let x_of = |value: f64| match report.trace {
        Some(p) => value * p.p999_us / 1e3,
        None => value / 1e3,
    };
    let rms = |m: &crate::model::metrics::TrackingMetrics| m.x.rms.hypot(m.y.rms);
    let mut custom = 0;
    let styles: Vec<Style> = report
        .controllers
        .iter()
        .map(|c| style(&c.contender, &mut custom))
        .collect();
    let curves: Vec<(&Style, Vec<(f64, f64)>)> = report
        .controllers
        .iter()
        .zip(&styles)
        .map(|(c, style)| {
            let points = c
                .points
                .iter()
                .filter(|p| p.value > 0.0)
                .filter_map(|p| p.tracking.as_ref().map(|m| (x_of(p.value), rms(m))))
                .filter(|&(x, y)| x > 0.0 && y > 0.0 && y.is_finite())
                .collect();
            (style, points)
        })
        .collect();
    let references: Vec<(&Style, f64)> = report
        .controllers
        .iter()
        .zip(&styles)
        .filter_map(|(c, style)| c.reference.tracking.as_ref().map(|m| (style, rms(m))))
        .filter(|&(_, y)| y > 0.0 && y.is_finite())
        .collect();
    let cliffs: Vec<(&Style, f64)> = report
        .controllers
        .iter()
        .zip(&styles)
        .filter_map(|(c, style)| c.cliff.map(|v| (style, x_of(v))))
        .filter(|&(_, x)| x > 0.0)
        .collect();
    let percentiles: Vec<(&str, f64)> = report
        .trace
        .map(|p| {
            vec![
                ("p50", p.p50_us / 1e3),
                ("p99", p.p99_us / 1e3),
                ("p99.9", p.p999_us / 1e3),
            ]
        })
        .unwrap_or_default()
        .into_iter()
        .filter(|&(_, x)| x > 0.0)
        .collect();
    let xs = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|&(x, _)| x))
        .chain(cliffs.iter().map(|&(_, x)| x))
        .chain(percentiles.iter().map(|&(_, x)| x));
    let (x_low, x_high) = xs.fold((f64::INFINITY, 0.0f64), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    });
    let (x_low, x_high) = if x_low.is_finite() {
        (x_low / 1.5, x_high * 1.5)
    } else {
        (0.01, 100.0)
    };
    let ys = curves
        .iter()
        .flat_map(|(_, p)| p.iter().map(|&(_, y)| y))
        .chain(references.iter().map(|&(_, y)| y));
    let (y_low, y_high) = ys.fold((f64::INFINITY, 0.0f64), |(lo, hi), y| {
        (lo.min(y), hi.max(y))
    });
    let (y_low, y_high) = if y_low.is_finite() {
        (y_low / 1.5, (y_high * 1.5).max(y_low * 10.0))
    } else {
        (1e-4, 1.0)
    };
    let tolerance = report.tolerance;
    let title = match report.trace {
        Some(_) => format!(
            "tracking RMS against scaled recorded latency (late = {}, tolerance {} %)",
            report.late.name(),
            tolerance * 100.0
        ),
        None => format!(
            "tracking RMS against latency (late = {}, tolerance {} %)",
            report.late.name(),
            tolerance * 100.0
        ),
    };
    figure(&path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT_FAMILY, 24))
            .margin(15)
            .x_label_area_size(50)
            .y_label_area_size(90)
            .build_cartesian_2d((x_low..x_high).log_scale(), (y_low..y_high).log_scale())?;
        chart
            .configure_mesh()
            .x_desc(if report.trace.is_some() {
                "scale × recorded p99.9 offset (ms)"
            } else {
                "arrival latency after the tick (ms)"
            })
            .y_desc("RMS |e| over the metric window (m)")
            .label_style((FONT_FAMILY, 15))
            .x_label_formatter(&|v| trim(*v))
            .y_label_formatter(&|v| format!("{v:.1e}"))
            .draw()?;
        for &((_, c), y) in &references {
            let c = *c;
            chart.draw_series(DashedLineSeries::new(
                [(x_low, y), (x_high, y)],
                8,
                6,
                c.mix(0.6).stroke_width(1),
            ))?;
            chart.draw_series(DashedLineSeries::new(
                [
                    (x_low, y * (1.0 + tolerance)),
                    (x_high, y * (1.0 + tolerance)),
                ],
                2,
                4,
                c.mix(0.6).stroke_width(1),
            ))?;
        }
        // Labelled from the bottom up, one step apart: p50, p99 and p99.9 often lie within a
        // factor of two of each other, and the legend fills the top left.
        for (index, &(name, x)) in percentiles.iter().enumerate() {
            chart.draw_series(LineSeries::new(
                [(x, y_low), (x, y_high)],
                RGBColor(120, 120, 120).stroke_width(2),
            ))?;
            chart.draw_series([Text::new(
                format!("recorded {name}"),
                (x * 1.03, y_low * 1.12 * 1.35f64.powi(index as i32 + 1)),
                (FONT_FAMILY, 15).into_font().color(&RGBColor(90, 90, 90)),
            )])?;
        }
        for (index, &((name, c), x)) in cliffs.iter().enumerate() {
            let c = *c;
            chart.draw_series(DashedLineSeries::new(
                [(x, y_low), (x, y_high)],
                10,
                5,
                c.stroke_width(2),
            ))?;
            chart.draw_series([Text::new(
                format!("{name} cliff"),
                (x * 1.03, y_low * 1.4f64.powi(index as i32 + 1)),
                (FONT_FAMILY, 15).into_font().color(&c),
            )])?;
        }
        for ((name, c), points) in &curves {
            let c = *c;
            chart
                .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(3)))?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(3)));
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, c.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT_FAMILY, 16))
            .draw()
    })?;
    Ok(path)
}

pub(crate) fn trim(v: f64) -> String {
    let text = format!("{v:.3}");
    text.trim_end_matches('0').trim_end_matches('.').to_owned()
}
