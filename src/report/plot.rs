//! SVG plots of placement sweeps: per-state singular values and observation quality along
//! the link, the analogues of thesis Figures 23/25 and 27/37 (plotters, SVG backend).

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::config::placement::{PlacementOutput, SweepOutput};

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

const GREY: RGBColor = RGBColor(190, 190, 190);

type Area<'b> = DrawingArea<SVGBackend<'b>, plotters::coord::Shift>;
type LogChart<'a, 'b> =
    ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, LogCoord<f64>>>;

/// A log-y panel: (chart, lower bound used as the floor for zeros, upper bound).
fn log_panel<'a, 'b>(
    area: &'a Area<'b>,
    caption: String,
    y_desc: &str,
    series: &[&[f64]],
    x_max: f64,
) -> Result<(LogChart<'a, 'b>, f64, f64), PlotError> {
    // Zeros cannot sit on a log axis: the floor is 1e-14 of the largest value.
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
    let (lo, hi) = (min * 0.5, max * 2.0);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(0.0..x_max, (lo..hi).log_scale())
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("sensor location along the link (m)")
        .y_desc(y_desc)
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(draw_err)?;
    Ok((chart, lo, hi))
}

/// Draws y(x) with values below `floor` lifted onto it; optionally adds a legend entry.
fn line<'a, 'b>(
    chart: &mut LogChart<'a, 'b>,
    xs: &[f64],
    ys: &[f64],
    floor: f64,
    color: RGBColor,
    width: u32,
    label: Option<String>,
) -> Result<(), PlotError> {
    let style = color.stroke_width(width);
    let series = chart
        .draw_series(LineSeries::new(
            xs.iter().zip(ys).map(|(&x, &y)| (x, y.max(floor))),
            style,
        ))
        .map_err(draw_err)?;
    if let Some(label) = label {
        series
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
    }
    Ok(())
}

/// Vertical markers at the chosen positions, and the legend box.
fn finish<'a, 'b: 'a>(
    chart: &mut LogChart<'a, 'b>,
    at: &[f64],
    lo: f64,
    hi: f64,
    color: RGBColor,
    legend: SeriesLabelPosition,
) -> Result<(), PlotError> {
    for &x in at {
        chart
            .draw_series(LineSeries::new(
                vec![(x, lo), (x, hi)],
                color.stroke_width(1),
            ))
            .map_err(draw_err)?;
    }
    chart
        .configure_series_labels()
        .position(legend)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)
}

/// Three panels against sensor location, best placement marked: per-state singular values
/// by the physical rule (Figure 25's intent), by the thesis rule (Figure 23, with its jumps
/// where singular values cross), and Q with the fitness and any perturbed models
/// (Figures 27, 37).
pub fn placement_svg(
    report: &PlacementOutput,
    state_labels: &[String],
) -> Result<String, PlotError> {
    let sweep: &SweepOutput = report.sweep.as_ref().ok_or(PlotError::NoSweep)?;
    let xs = &sweep.positions_m;
    let x_max = xs.last().copied().unwrap_or(1.0);
    let best = &report.best_positions_m;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 1500)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let panels = root.split_evenly((3, 1));

        for (panel, values, rule) in [
            (
                &panels[0],
                &sweep.per_state_physical,
                "physical rule: σ_i = W_ii",
            ),
            (
                &panels[1],
                &sweep.per_state_thesis,
                "thesis rule: largest singular-vector component",
            ),
        ] {
            let states: Vec<&[f64]> = values.iter().map(|v| v.as_slice()).collect();
            let caption = format!(
                "{}: per-state singular values of the observability gramian ({})",
                report.robot, report.kind
            );
            let (mut chart, lo, hi) = log_panel(panel, caption, rule, &states, x_max)?;
            for (i, v) in values.iter().enumerate() {
                let label = state_labels
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| format!("z{}", i + 1));
                line(
                    &mut chart,
                    xs,
                    v,
                    lo,
                    COLORS[i % COLORS.len()],
                    2,
                    Some(label),
                )?;
            }
            finish(
                &mut chart,
                best,
                lo,
                hi,
                BLACK,
                SeriesLabelPosition::LowerRight,
            )?;
        }

        let mut qualities: Vec<&[f64]> = vec![sweep.quality.as_slice(), sweep.fitness.as_slice()];
        if let Some(p) = &sweep.perturbed_quality {
            qualities.extend(p.iter().map(|v| v.as_slice()));
        }
        let positions = best
            .iter()
            .map(|x| format!("{x:.4} m"))
            .collect::<Vec<_>>()
            .join(", ");
        let caption = format!(
            "observation quality Q = σmin/σmax; fitness {}; best at {positions}",
            report.fitness
        );
        let (mut chart, lo, hi) =
            log_panel(&panels[2], caption, "Q (dimensionless)", &qualities, x_max)?;
        for (k, v) in sweep.perturbed_quality.iter().flatten().enumerate() {
            let label = (k == 0).then(|| "Q of each perturbed payload".to_string());
            line(&mut chart, xs, v, lo, GREY, 1, label)?;
        }
        line(
            &mut chart,
            xs,
            &sweep.quality,
            lo,
            BLACK,
            2,
            Some("Q, nominal model".into()),
        )?;
        if !sweep.fitness.is_empty() && report.fitness != "quality" {
            line(
                &mut chart,
                xs,
                &sweep.fitness,
                lo,
                COLORS[3],
                2,
                Some(format!("fitness: {}", report.fitness)),
            )?;
        }
        finish(
            &mut chart,
            best,
            lo,
            hi,
            BLUE,
            SeriesLabelPosition::LowerLeft,
        )?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}
