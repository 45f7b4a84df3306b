//! PNGs of the executed trajectories, one panel per cell.

use std::path::Path;

use jm2d_avoiding::env::{self, OBSTACLES};
use jm2d_avoiding::geometry::Constraint;
use jm2d_avoiding::scenario::Scenario;
use plotters::prelude::*;

use super::grid::Cell;

/// One panel: a scenario's constraints and the executed paths (flag: safe success).
pub(super) struct PanelData {
    pub(super) title: String,
    pub(super) scenario: Scenario,
    pub(super) paths: Vec<(Vec<[f64; 2]>, bool)>,
}

pub(super) fn plot_cells(
    path: &Path,
    cells: &[Cell],
    scenarios: &[Scenario],
    n_variants: usize,
) -> anyhow::Result<()> {
    // Cells are variant-major; lay them out as rows = scenarios, columns = variants.
    let mut panels = Vec::new();
    for (s, sc) in scenarios.iter().enumerate() {
        for v in 0..n_variants {
            let c = &cells[v * scenarios.len() + s];
            panels.push(PanelData {
                title: format!(
                    "{} / {}: {:.2}",
                    c.variant, c.scenario, c.summary.safe_success
                ),
                scenario: sc.clone(),
                paths: c
                    .episodes
                    .iter()
                    .flatten()
                    .map(|e| (e.path.clone(), e.safe_success))
                    .collect(),
            });
        }
    }
    draw_panels(path, &panels, n_variants)
}

/// Draws panels in a grid of `cols` columns over the workspace x ∈ [0.2, 0.8], y ∈ [−0.32, 0.42]:
/// training obstacles red (with the rod radius), constraints blue, the goal line green, paths
/// green (safe success) or grey (failure).
pub(super) fn draw_panels(path: &Path, panels: &[PanelData], cols: usize) -> anyhow::Result<()> {
    let cols = cols.max(1);
    let rows = panels.len().div_ceil(cols).max(1);
    let (w, h) = (300u32, 370u32);
    let root = BitMapBackend::new(path, (w * cols as u32, h * rows as u32)).into_drawing_area();
    let e = |err: &dyn std::fmt::Display| anyhow::anyhow!("drawing {}: {err}", path.display());
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let areas = root.split_evenly((rows, cols));
    let (x0, x1, y0, y1) = (0.2, 0.8, -0.32, 0.42);
    for (area, p) in areas.iter().zip(panels) {
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 14))
            .margin(6)
            .x_label_area_size(18)
            .y_label_area_size(28)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(4)
            .y_labels(5)
            .draw()
            .map_err(|x| e(&x))?;
        let disc = |cx: f64, cy: f64, r: f64| -> Vec<(f64, f64)> {
            (0..40)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / 40.0;
                    (cx + r * t.cos(), cy + r * t.sin())
                })
                .collect()
        };
        for c in &p.scenario.constraints {
            match c {
                Constraint::Circle(c) => {
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            disc(c.x, c.y, c.r),
                            BLUE.mix(0.3).filled(),
                        )))
                        .map_err(|x| e(&x))?;
                }
                Constraint::HalfPlane(hp) => {
                    // Shade the violated side on a grid of small squares.
                    let mut cells = Vec::new();
                    let n = 60;
                    for i in 0..n {
                        for j in 0..n {
                            let px = x0 + (x1 - x0) * (i as f64 + 0.5) / n as f64;
                            let py = y0 + (y1 - y0) * (j as f64 + 0.5) / n as f64;
                            if hp.violated([px, py]) {
                                let (dx, dy) = ((x1 - x0) / n as f64, (y1 - y0) / n as f64);
                                cells.push(Rectangle::new(
                                    [
                                        (px - dx / 2.0, py - dy / 2.0),
                                        (px + dx / 2.0, py + dy / 2.0),
                                    ],
                                    BLUE.mix(0.15).filled(),
                                ));
                            }
                        }
                    }
                    chart.draw_series(cells).map_err(|x| e(&x))?;
                }
            }
        }
        for o in OBSTACLES {
            chart
                .draw_series(std::iter::once(Polygon::new(
                    disc(o.x, o.y, o.r),
                    RED.mix(0.6).filled(),
                )))
                .map_err(|x| e(&x))?;
        }
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x0, env::GOAL_Y), (x1, env::GOAL_Y)],
                GREEN.stroke_width(2),
            )))
            .map_err(|x| e(&x))?;
        for (pts, ok) in &p.paths {
            let colour = if *ok {
                RGBColor(30, 150, 60).mix(0.6)
            } else {
                RGBColor(90, 90, 90).mix(0.5)
            };
            chart
                .draw_series(std::iter::once(PathElement::new(
                    pts.iter().map(|q| (q[0], q[1])).collect::<Vec<_>>(),
                    colour,
                )))
                .map_err(|x| e(&x))?;
        }
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}
