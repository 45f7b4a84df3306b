//! PNG figures of the maze experiments (plotters): trajectories over the (padded) maze and metric
//! curves.

use std::path::Path;

use jm2d_maze::Maze;
use jm2d_maze::controller::EpisodeResult;
use plotters::prelude::*;

/// One trajectory panel: a maze, its padding and episodes.
#[derive(Debug)]
pub struct TrajPanel<'a> {
    pub title: String,
    pub maze: &'a Maze,
    pub padding: f64,
    pub episodes: &'a [EpisodeResult],
}

fn draw_err(path: &Path, e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing {}: {e}", path.display())
}

/// Panels of trajectories side by side (green: safe success, red: collision, orange: time-out).
/// Walls dark grey, the padding band light red, the goal's success disc green.
pub fn trajectories(path: &Path, panels: &[TrajPanel<'_>], columns: usize) -> anyhow::Result<()> {
    let cols = columns.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let root = BitMapBackend::new(path, (380 * cols as u32, 400 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(path, e))?;
    for (area, p) in root.split_evenly((rows, cols)).iter().zip(panels) {
        let (w, h) = (p.maze.cols as f64, p.maze.rows as f64);
        // y grows downwards so the picture reads like the layout strings.
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 15))
            .margin(6)
            .build_cartesian_2d(-0.5..w - 0.5, h - 0.5..-0.5)
            .map_err(|e| draw_err(path, e))?;
        for r in 0..p.maze.rows {
            for c in 0..p.maze.cols {
                if !p.maze.is_wall(r, c) {
                    continue;
                }
                let (x, y) = (c as f64, r as f64);
                let q = p.padding + 0.5;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x - q, y - q), (x + q, y + q)],
                        RGBColor(240, 150, 150).filled(),
                    )))
                    .map_err(|e| draw_err(path, e))?;
            }
        }
        for r in 0..p.maze.rows {
            for c in 0..p.maze.cols {
                if p.maze.is_wall(r, c) {
                    let (x, y) = (c as f64, r as f64);
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(x - 0.5, y - 0.5), (x + 0.5, y + 0.5)],
                            RGBColor(70, 70, 70).filled(),
                        )))
                        .map_err(|e| draw_err(path, e))?;
                }
            }
        }
        let g = p.maze.goal();
        let disc: Vec<(f64, f64)> = (0..48)
            .map(|i| {
                let t = std::f64::consts::TAU * i as f64 / 48.0;
                (g[0] + 0.5 * t.cos(), g[1] + 0.5 * t.sin())
            })
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                disc,
                RGBColor(30, 150, 60).mix(0.3).filled(),
            )))
            .map_err(|e| draw_err(path, e))?;
        for ep in p.episodes {
            let colour = if ep.collided {
                RGBColor(210, 30, 30)
            } else if ep.success {
                RGBColor(30, 140, 60)
            } else {
                RGBColor(230, 140, 20)
            };
            let pts: Vec<(f64, f64)> = ep.trajectory.iter().map(|q| (q[0], q[1])).collect();
            chart
                .draw_series(std::iter::once(PathElement::new(
                    pts.clone(),
                    colour.stroke_width(2),
                )))
                .map_err(|e| draw_err(path, e))?;
            if let Some(s) = pts.first() {
                chart
                    .draw_series(std::iter::once(Circle::new(*s, 3, BLUE.filled())))
                    .map_err(|e| draw_err(path, e))?;
            }
        }
    }
    root.present().map_err(|e| draw_err(path, e))?;
    Ok(())
}

/// One metric curve: label, points (x, mean, std).
pub type Curve = (String, Vec<(f64, f64, f64)>);

const PALETTE: [RGBColor; 6] = [
    RGBColor(120, 120, 120),
    RGBColor(30, 90, 200),
    RGBColor(230, 140, 20),
    RGBColor(210, 30, 30),
    RGBColor(30, 150, 60),
    RGBColor(140, 60, 170),
];

/// Panels of metric curves (mean with ±std error bars) against a common x axis.
pub fn curves(
    path: &Path,
    x_label: &str,
    panels: &[(String, Vec<Curve>)],
    log_x: bool,
) -> anyhow::Result<()> {
    let root =
        BitMapBackend::new(path, (420 * panels.len().max(1) as u32, 380)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(path, e))?;
    for (area, (title, cs)) in root
        .split_evenly((1, panels.len().max(1)))
        .iter()
        .zip(panels)
    {
        let xs: Vec<f64> = cs.iter().flat_map(|c| c.1.iter().map(|p| p.0)).collect();
        let tx = |x: f64| if log_x { x.max(1e-9).log2() } else { x };
        let (x0, x1) = xs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(tx(x)), b.max(tx(x)))
            });
        let ys: Vec<f64> = cs
            .iter()
            .flat_map(|c| c.1.iter().flat_map(|p| [p.1 - p.2, p.1 + p.2]))
            .collect();
        let (y0, y1) = ys.iter().fold((0.0f64, f64::NEG_INFINITY), |(a, b), &y| {
            (a.min(y), b.max(y))
        });
        let pad = ((x1 - x0) * 0.05).max(0.05);
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(48)
            .build_cartesian_2d(
                (x0 - pad)..(x1 + pad),
                y0..if y1 > 0.0 { y1 * 1.08 } else { 1.0 },
            )
            .map_err(|e| draw_err(path, e))?;
        chart
            .configure_mesh()
            .x_desc(if log_x {
                format!("log2 {x_label}")
            } else {
                x_label.to_string()
            })
            .draw()
            .map_err(|e| draw_err(path, e))?;
        for (i, (label, pts)) in cs.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|p| (tx(p.0), p.1)),
                    c.stroke_width(2),
                ))
                .map_err(|e| draw_err(path, e))?
                .label(label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|p| {
                    PathElement::new(
                        vec![(tx(p.0), p.1 - p.2), (tx(p.0), p.1 + p.2)],
                        c.stroke_width(1),
                    )
                }))
                .map_err(|e| draw_err(path, e))?;
            chart
                .draw_series(
                    pts.iter()
                        .map(|p| Circle::new((tx(p.0), p.1), 3, c.filled())),
                )
                .map_err(|e| draw_err(path, e))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| draw_err(path, e))?;
    }
    root.present().map_err(|e| draw_err(path, e))?;
    Ok(())
}
