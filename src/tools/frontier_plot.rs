//! `anpid budget --frontier --plot DIR`: `frontier.png`, accuracy against latency margin on log
//! axes, one point per controller and scenario. Across: the scenario's latency budget (ms, the
//! transport delay within tolerance of the controller's own zero-delay tracking). Up: the worst
//! ratio of the controller's Table 1 cells on that scenario to the paper's anPID (below 1: more
//! accurate than the paper in all four). The best controllers sit bottom right. A budget that
//! never left the tolerance is drawn light at the sweep's end (it is at least that); a
//! controller out of tolerance even at zero delay has no point.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::analysis::frontier::{AgainstPaper, FrontierReport};
use crate::config::TABLE1_SCENARIOS;
use crate::tools::budget_plot::{Style, style, trim};
use crate::tools::plot::{FONT_FAMILY, PlotError, figure, register_font};

/// One point: budget (ms), worst ratio, hollow (an open budget), scenario index.
type FrontierPoint = (f64, f64, bool, usize);

/// Writes `dir/frontier.png` (the directory is created if needed).
pub fn write(report: &FrontierReport, dir: &Path) -> Result<PathBuf, PlotError> {
    register_font();
    std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDir {
        path: dir.to_owned(),
        source,
    })?;
    let path = dir.join("frontier.png");
    let mut custom = 0;
    let series: Vec<(Style, Vec<FrontierPoint>)> = report
        .rows
        .iter()
        .map(|row| {
            let points = TABLE1_SCENARIOS
                .iter()
                .enumerate()
                .filter_map(|(index, scenario)| {
                    let cell = row.cells.get(*scenario)?;
                    let budget = row.budgets.get(*scenario)?;
                    let ratio = AgainstPaper::of([(*scenario, cell)]).worst_ratio;
                    let budget_ms = budget.budget? / 1e3;
                    (budget_ms > 0.0 && ratio > 0.0 && ratio.is_finite()).then_some((
                        budget_ms,
                        ratio,
                        budget.budget_open,
                        index,
                    ))
                })
                .collect();
            (style(&row.contender, &mut custom), points)
        })
        .collect();
    let all = || series.iter().flat_map(|(_, points)| points.iter());
    let bounds = |pick: fn(&FrontierPoint) -> f64, floor: (f64, f64)| {
        let (low, high) = all()
            .map(pick)
            .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
        if low.is_finite() {
            (low / 1.6, high * 1.6)
        } else {
            floor
        }
    };
    let (x_low, x_high) = bounds(|p| p.0, (0.1, 100.0));
    let (y_low, y_high) = bounds(|p| p.1, (0.1, 100.0));
    let (y_low, y_high) = (y_low.min(0.5), y_high.max(2.0));
    let title = "accuracy against latency margin: one point per controller and scenario";
    figure(&path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT_FAMILY, 24))
            .margin(15)
            .x_label_area_size(50)
            .y_label_area_size(90)
            .build_cartesian_2d((x_low..x_high).log_scale(), (y_low..y_high).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("latency budget: transport delay within tolerance (ms)")
            .y_desc("worst ratio to the paper's anPID on the scenario")
            .label_style((FONT_FAMILY, 15))
            .x_label_formatter(&|v| trim(*v))
            .y_label_formatter(&|v| trim(*v))
            .draw()?;
        // The paper's anPID: ratio 1.
        chart.draw_series(DashedLineSeries::new(
            [(x_low, 1.0), (x_high, 1.0)],
            8,
            6,
            RGBColor(120, 120, 120).stroke_width(1),
        ))?;
        for ((name, color), points) in &series {
            let color = *color;
            let marker = move |(x, y, hollow, scenario): FrontierPoint| {
                // Light: the budget is at least the sweep's end.
                let fill = if hollow {
                    color.mix(0.35).filled()
                } else {
                    color.filled()
                };
                EmptyElement::at((x, y)) + Polygon::new(marker_corners(scenario), fill)
            };
            chart
                .draw_series(points.iter().copied().map(marker))?
                .label(name.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), 5, color.filled()));
        }
        // The scenarios' shapes, as a second legend under the controllers' (about 20 px a row
        // on the 690 px of the log axis).
        let row = (y_high / y_low).powf(1.0 / 34.0);
        let x = x_low * (x_high / x_low).powf(0.03);
        for (index, scenario) in TABLE1_SCENARIOS.iter().enumerate() {
            let y = y_high / row.powi((series.len() + 3 + index) as i32);
            chart.draw_series([EmptyElement::at((x, y))
                + Polygon::new(marker_corners(index), RGBColor(60, 60, 60).filled())])?;
            chart.draw_series([Text::new(
                (*scenario).to_owned(),
                (x * (x_high / x_low).powf(0.015), y),
                (FONT_FAMILY, 15)
                    .into_font()
                    .color(&RGBColor(60, 60, 60))
                    .pos(plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Left,
                        plotters::style::text_anchor::VPos::Center,
                    )),
            )])?;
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

/// Scenario `index`'s marker, in pixels around its point: octagon, triangle, square, diamond
/// (one element type for every shape, `EmptyElement + Polygon`, so that a series may mix them).
fn marker_corners(index: usize) -> Vec<(i32, i32)> {
    match index % 4 {
        0 => (0..8)
            .map(|k| {
                let angle = std::f64::consts::PI * (f64::from(k) + 0.5) / 4.0;
                (
                    (6.5 * angle.cos()).round() as i32,
                    (6.5 * angle.sin()).round() as i32,
                )
            })
            .collect(),
        1 => vec![(0, -7), (7, 5), (-7, 5)],
        2 => vec![(-5, -5), (5, -5), (5, 5), (-5, 5)],
        _ => vec![(0, -7), (7, 0), (0, 7), (-7, 0)],
    }
}
