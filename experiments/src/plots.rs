//! PNG plots of a run: accuracy per step with 95 % CI bands over seeds (vanilla vs enhanced), and
//! forecast trajectories on the canvas. Text uses the bundled DejaVu Sans (no system fonts).

use crate::arms::ArmResult;
use crate::stats::paired_t;
use plotters::prelude::*;
use std::path::Path;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

#[derive(Debug, thiserror::Error)]
#[error("{file}: plotting failed: {message}")]
pub struct PlotError {
    pub file: String,
    pub message: String,
}

fn err(file: &Path) -> impl Fn(String) -> PlotError + '_ {
    move |message| PlotError {
        file: file.display().to_string(),
        message,
    }
}

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Mean and 95 % t interval over seeds of top-5 action accuracy (percent) at every step.
fn bands(results: &[ArmResult]) -> Vec<(f64, f64, f64)> {
    let n = results.first().map_or(0, |r| r.metrics.step_labels.len());
    (0..n)
        .map(|s| {
            let v: Vec<f64> = results
                .iter()
                .map(|r| 100.0 * r.metrics.top5.action[s])
                .collect();
            let t = paired_t(&v);
            (t.mean, t.ci95.0, t.ci95.1)
        })
        .collect()
}

/// Top-5 action accuracy against the step labels (anticipation time, or observed fraction),
/// both arms with their 95 % CI bands. `reverse_x` draws anticipation time decreasing to the right.
pub fn accuracy_plot(
    file: &Path,
    title: &str,
    x_label: &str,
    vanilla: &[ArmResult],
    enhanced: &[ArmResult],
    reverse_x: bool,
) -> Result<(), PlotError> {
    register_font();
    let e = err(file);
    let labels: Vec<f64> = vanilla
        .first()
        .map(|r| r.metrics.step_labels.clone())
        .unwrap_or_default();
    if labels.is_empty() {
        return Err(e("no steps to plot".into()));
    }
    let (bv, be) = (bands(vanilla), bands(enhanced));
    let ys = bv
        .iter()
        .chain(&be)
        .flat_map(|b| [b.1, b.2])
        .filter(|v| v.is_finite());
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let pad = ((hi - lo) * 0.1).max(0.5);
    let (x0, x1) = (
        labels.iter().cloned().fold(f64::INFINITY, f64::min),
        labels.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    );
    let root = BitMapBackend::new(file, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let xr = if reverse_x {
        (x1 + 0.05)..(x0 - 0.05)
    } else {
        (x0 - 0.05)..(x1 + 0.05)
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d(xr, (lo - pad)..(hi + pad))
        .map_err(|x| e(x.to_string()))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("top-5 action accuracy (%)")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|x| e(x.to_string()))?;
    for (name, b, color) in [
        ("vanilla", &bv, BLUE),
        ("enhanced (+ HM latents)", &be, RED),
    ] {
        let band: Vec<(f64, f64)> = labels
            .iter()
            .zip(b.iter())
            .map(|(x, v)| (*x, v.2))
            .chain(labels.iter().zip(b.iter()).rev().map(|(x, v)| (*x, v.1)))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, color.mix(0.15))))
            .map_err(|x| e(x.to_string()))?;
        chart
            .draw_series(LineSeries::new(
                labels.iter().zip(b.iter()).map(|(x, v)| (*x, v.0)),
                color.stroke_width(2),
            ))
            .map_err(|x| e(x.to_string()))?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart
            .draw_series(
                labels
                    .iter()
                    .zip(b.iter())
                    .map(|(x, v)| Circle::new((*x, v.0), 3, color.filled())),
            )
            .map_err(|x| e(x.to_string()))?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))
}

/// One window's trajectories on the canvas: past, ground-truth future, and each method's forecast.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryPanel {
    pub title: String,
    pub past: Vec<(f64, f64)>,
    pub future: Vec<(f64, f64)>,
    pub forecasts: Vec<(String, Vec<(f64, f64)>)>,
}

/// A grid of trajectory panels (image coordinates: y grows downwards).
pub fn trajectory_plot(file: &Path, panels: &[TrajectoryPanel]) -> Result<(), PlotError> {
    register_font();
    let e = err(file);
    let cols = panels.len().clamp(1, 3);
    let rows = panels.len().div_ceil(cols).max(1);
    let root = BitMapBackend::new(file, (360 * cols as u32, 340 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let colors = [RED, GREEN, MAGENTA, CYAN];
    for (panel, area) in panels.iter().zip(root.split_evenly((rows, cols))) {
        let pts = panel
            .past
            .iter()
            .chain(&panel.future)
            .chain(panel.forecasts.iter().flat_map(|f| f.1.iter()));
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for &(x, y) in pts {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        let pad = ((x1 - x0).max(y1 - y0) * 0.15).max(0.02);
        let mut chart = ChartBuilder::on(&area)
            .caption(&panel.title, ("sans-serif", 14))
            .margin(8)
            .x_label_area_size(24)
            .y_label_area_size(36)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), (y1 + pad)..(y0 - pad))
            .map_err(|x| e(x.to_string()))?;
        chart
            .configure_mesh()
            .label_style(("sans-serif", 11))
            .draw()
            .map_err(|x| e(x.to_string()))?;
        let last = *panel.past.last().unwrap_or(&(0.0, 0.0));
        let series: Vec<(String, Vec<(f64, f64)>, RGBColor)> =
            std::iter::once(("past".to_string(), panel.past.clone(), BLACK))
                .chain(std::iter::once((
                    "ground truth".to_string(),
                    std::iter::once(last)
                        .chain(panel.future.iter().copied())
                        .collect(),
                    BLUE,
                )))
                .chain(panel.forecasts.iter().enumerate().map(|(k, (n, f))| {
                    (
                        n.clone(),
                        std::iter::once(last).chain(f.iter().copied()).collect(),
                        colors[k % colors.len()],
                    )
                }))
                .collect();
        for (name, pts, color) in series {
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|x| e(x.to_string()))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 2, color.filled())))
                .map_err(|x| e(x.to_string()))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 11))
            .draw()
            .map_err(|x| e(x.to_string()))?;
    }
    root.present().map_err(|x| e(x.to_string()))
}
