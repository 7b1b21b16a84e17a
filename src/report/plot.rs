//! SVG plots of placement sweeps: per-state singular values and observation quality along
//! the link, the analogues of thesis Figures 23/25 and 27/37 (plotters, SVG backend).

use plotters::prelude::*;

use crate::api::placement::{PlacementOutput, SweepOutput};

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The report has no sweep to plot.
    #[error("the report has no sweep; ask for one with --sweep-points")]
    NoSweep,
    /// The drawing backend failed.
    #[error("drawing failed: {0}")]
    Draw(String),
}

fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Positive floor for log axes: zeros become `max·1e-14`.
fn log_range(series: &[&[f64]]) -> (f64, f64) {
    let max = series
        .iter()
        .flat_map(|s| s.iter())
        .copied()
        .filter(|x| x.is_finite())
        .fold(0.0, f64::max);
    let max = if max > 0.0 { max } else { 1.0 };
    let min = series
        .iter()
        .flat_map(|s| s.iter())
        .copied()
        .filter(|x| x.is_finite() && *x > 0.0)
        .fold(max, f64::min)
        .max(max * 1e-14);
    (min * 0.5, max * 2.0)
}

/// Two panels: per-state singular values (physical rule) and Q (with the fitness and any
/// perturbed models) against sensor location, with the best placement marked.
pub fn placement_svg(
    report: &PlacementOutput,
    state_labels: &[String],
) -> Result<String, PlotError> {
    let sweep: &SweepOutput = report.sweep.as_ref().ok_or(PlotError::NoSweep)?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 1000)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let (top, bottom) = root.split_vertically(500);
        let x_max = sweep.positions_m.last().copied().unwrap_or(1.0);
        let best = report.best_positions_m.clone();

        // Panel 1: per-state singular values.
        let series: Vec<&[f64]> = sweep
            .per_state_physical
            .iter()
            .map(|v| v.as_slice())
            .collect();
        let (lo, hi) = log_range(&series);
        let floor = lo;
        let mut chart = ChartBuilder::on(&top)
            .caption(
                format!(
                    "{}: per-state singular values of the observability gramian ({})",
                    report.robot, report.kind
                ),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..x_max, (lo..hi).log_scale())
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("sensor location along the link (m)")
            .y_desc("σ_i = W_ii (physical rule)")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(draw_err)?;
        for (i, v) in sweep.per_state_physical.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let label = state_labels
                .get(i)
                .cloned()
                .unwrap_or_else(|| format!("z{}", i + 1));
            chart
                .draw_series(LineSeries::new(
                    sweep
                        .positions_m
                        .iter()
                        .zip(v)
                        .map(|(&x, &y)| (x, y.max(floor))),
                    color.stroke_width(2),
                ))
                .map_err(draw_err)?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        for &b in &best {
            chart
                .draw_series(LineSeries::new(
                    vec![(b, lo), (b, hi)],
                    BLACK.stroke_width(1),
                ))
                .map_err(draw_err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;

        // Panel 2: quality and fitness.
        let mut q_series: Vec<&[f64]> = vec![sweep.quality.as_slice()];
        if !sweep.fitness.is_empty() {
            q_series.push(sweep.fitness.as_slice());
        }
        if let Some(p) = &sweep.perturbed_quality {
            q_series.extend(p.iter().map(|v| v.as_slice()));
        }
        let (lo, hi) = log_range(&q_series);
        let floor = lo;
        let mut chart = ChartBuilder::on(&bottom)
            .caption(
                format!(
                    "observation quality Q = σmin/σmax; fitness {}; best at {}",
                    report.fitness,
                    fmt_positions(&best)
                ),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..x_max, (lo..hi).log_scale())
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("sensor location along the link (m)")
            .y_desc("Q (dimensionless)")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(draw_err)?;
        if let Some(p) = &sweep.perturbed_quality {
            let grey = RGBColor(190, 190, 190);
            for (k, v) in p.iter().enumerate() {
                let s = chart
                    .draw_series(LineSeries::new(
                        sweep
                            .positions_m
                            .iter()
                            .zip(v)
                            .map(|(&x, &y)| (x, y.max(floor))),
                        grey.stroke_width(1),
                    ))
                    .map_err(draw_err)?;
                if k == 0 {
                    s.label("Q of each perturbed payload")
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], grey.stroke_width(1))
                        });
                }
            }
        }
        chart
            .draw_series(LineSeries::new(
                sweep
                    .positions_m
                    .iter()
                    .zip(&sweep.quality)
                    .map(|(&x, &y)| (x, y.max(floor))),
                BLACK.stroke_width(2),
            ))
            .map_err(draw_err)?
            .label("Q, nominal model")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2)));
        if !sweep.fitness.is_empty() && report.fitness != "quality" {
            let red = COLORS[3];
            chart
                .draw_series(LineSeries::new(
                    sweep
                        .positions_m
                        .iter()
                        .zip(&sweep.fitness)
                        .map(|(&x, &y)| (x, y.max(floor))),
                    red.stroke_width(2),
                ))
                .map_err(draw_err)?
                .label(format!("fitness: {}", report.fitness))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], red.stroke_width(2))
                });
        }
        for &b in &best {
            chart
                .draw_series(LineSeries::new(
                    vec![(b, lo), (b, hi)],
                    BLUE.stroke_width(1),
                ))
                .map_err(draw_err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

fn fmt_positions(p: &[f64]) -> String {
    p.iter()
        .map(|x| format!("{x:.4} m"))
        .collect::<Vec<_>>()
        .join(", ")
}
