//! Small plotting helpers shared by the experiments (PNG via plotters).

use plotters::prelude::*;

/// A colour of a plotted element.
pub type Rgb = (u8, u8, u8);

pub const GRAY: Rgb = (180, 180, 180);
pub const BLUE: Rgb = (30, 90, 200);
pub const RED: Rgb = (210, 40, 40);
pub const GREEN: Rgb = (30, 150, 60);

/// A point in data units.
pub type Xy = (f64, f64);

/// One panel of a planar figure.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    /// Points (x, y, colour, radius in px).
    pub points: Vec<(f64, f64, Rgb, u32)>,
    /// Polylines (points, colour).
    pub lines: Vec<(Vec<(f64, f64)>, Rgb)>,
    /// Filled discs in data units (centre, radius, colour), drawn translucent.
    pub discs: Vec<(Xy, f64, Rgb)>,
    /// Rectangle outlines (lo, hi, colour).
    pub rects: Vec<(Xy, Xy, Rgb)>,
}

/// Errors of writing a figure.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("could not draw figure {path}: {message}")]
    Draw { path: String, message: String },
}

/// Draws `panels` side by side into a PNG at `path`, each over the square [lo, hi]².
pub fn planar_panels(
    path: &std::path::Path,
    panels: &[Panel],
    lo: f64,
    hi: f64,
) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let width = 420 * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (area, panel) in areas.iter().zip(panels) {
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(24)
            .y_label_area_size(32)
            .build_cartesian_2d(lo..hi, lo..hi)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .draw()
            .map_err(|e| err(&e))?;
        for ((cx, cy), r, c) in &panel.discs {
            let n = 48;
            let poly: Vec<(f64, f64)> = (0..n)
                .map(|i| {
                    let t = 2.0 * std::f64::consts::PI * i as f64 / n as f64;
                    (cx + r * t.cos(), cy + r * t.sin())
                })
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(
                    poly,
                    RGBColor(c.0, c.1, c.2).mix(0.25).filled(),
                )))
                .map_err(|e| err(&e))?;
        }
        for ((x0, y0), (x1, y1), c) in &panel.rects {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(*x0, *y0), (*x1, *y1)],
                    RGBColor(c.0, c.1, c.2).stroke_width(2),
                )))
                .map_err(|e| err(&e))?;
        }
        for (pts, c) in &panel.lines {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    pts.clone(),
                    RGBColor(c.0, c.1, c.2).mix(0.7),
                )))
                .map_err(|e| err(&e))?;
        }
        chart
            .draw_series(
                panel.points.iter().map(|(x, y, c, r)| {
                    Circle::new((*x, *y), *r, RGBColor(c.0, c.1, c.2).filled())
                }),
            )
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
