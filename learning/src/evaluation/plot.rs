//! PNG plots of mean curves with standard-error bands (plotters, bitmap backend, embedded
//! DejaVu font so no system fonts are needed).

use crate::{LearningError, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

/// One curve: a name, times, means and standard errors.
#[derive(Clone, Debug)]
pub struct Curve {
    /// Legend label.
    pub name: String,
    /// Times.
    pub t: Vec<f64>,
    /// Means.
    pub mean: Vec<f64>,
    /// Standard errors of the means.
    pub sem: Vec<f64>,
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_err()
        {
            tracing::warn!("embedded font rejected; plot text may be missing");
        }
    });
}

/// Draws `curves` (mean +- s.e. bands) into a PNG at `path`.
pub fn curves_png(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    curves: &[Curve],
) -> Result<()> {
    register_font();
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| LearningError::io(parent, e))?;
    }
    let err = |e: &dyn std::fmt::Display| LearningError::Plot {
        path: path.display().to_string(),
        reason: e.to_string(),
    };
    let (x0, x1) = curves
        .iter()
        .flat_map(|c| c.t.iter().copied())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    let (mut y0, mut y1) = curves
        .iter()
        .flat_map(|c| c.mean.iter().zip(&c.sem).flat_map(|(m, s)| [m - s, m + s]))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
    if !(x0.is_finite() && x1 > x0 && y0.is_finite() && y1.is_finite()) {
        return Err(err(&"nothing to plot"));
    }
    let pad = ((y1 - y0) * 0.05).max(1e-3);
    y0 -= pad;
    y1 += pad;
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, c) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let band: Vec<(f64, f64)> =
            c.t.iter()
                .zip(c.mean.iter().zip(&c.sem))
                .map(|(&t, (m, s))| (t, m + s))
                .chain(
                    c.t.iter()
                        .zip(c.mean.iter().zip(&c.sem))
                        .rev()
                        .map(|(&t, (m, s))| (t, m - s)),
                )
                .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2))))
            .map_err(|e| err(&e))?;
        chart
            .draw_series(LineSeries::new(
                c.t.iter().copied().zip(c.mean.iter().copied()),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&e))?
            .label(c.name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 16))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
