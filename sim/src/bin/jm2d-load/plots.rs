//! The load test's PNG plots: latency over time per controller, and the percentile distribution.

use std::path::Path;

use hdrhistogram::Histogram;
use plotters::prelude::*;

use crate::controller::{Line, Outcome};

fn draw_err(path: &Path, e: &dyn std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing {}: {e}", path.display())
}

const COLOURS: [RGBColor; 8] = [
    RGBColor(30, 90, 200),
    RGBColor(210, 40, 40),
    RGBColor(30, 150, 60),
    RGBColor(200, 140, 20),
    RGBColor(130, 60, 180),
    RGBColor(20, 160, 170),
    RGBColor(120, 120, 120),
    RGBColor(200, 80, 150),
];

/// Latency of every answered request against its scheduled send time, one colour per controller.
pub fn latency_over_time(path: &Path, lines: &[Vec<Line>]) -> anyhow::Result<()> {
    let pts: Vec<Vec<(f64, f64)>> = lines
        .iter()
        .map(|ls| {
            ls.iter()
                .filter(|l| l.outcome == Outcome::Plan)
                .map(|l| (l.sched_ms / 1e3, l.latency_us as f64 / 1e3))
                .collect()
        })
        .collect();
    let t_max = pts.iter().flatten().map(|p| p.0).fold(1.0f64, f64::max);
    let y_max = pts.iter().flatten().map(|p| p.1).fold(1.0f64, f64::max) * 1.05;
    let root = BitMapBackend::new(path, (1000, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(path, &e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "plan latency from the scheduled send, per controller",
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..t_max * 1.01, 0.0..y_max)
        .map_err(|e| draw_err(path, &e))?;
    chart
        .configure_mesh()
        .x_desc("scheduled send time (s)")
        .y_desc("latency (ms)")
        .draw()
        .map_err(|e| draw_err(path, &e))?;
    for (c, p) in pts.iter().enumerate() {
        let colour = COLOURS[c % COLOURS.len()];
        chart
            .draw_series(p.iter().map(|&xy| Circle::new(xy, 2, colour.filled())))
            .map_err(|e| draw_err(path, &e))?
            .label(format!("controller {c}"))
            .legend(move |(x, y)| Circle::new((x, y), 4, colour.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| draw_err(path, &e))?;
    root.present().map_err(|e| draw_err(path, &e))?;
    Ok(())
}

/// The latency distribution by percentile, on the usual 1 / (1 − q) axis
/// (0 = p0, 1 = p90, 2 = p99, 3 = p99.9, 4 = p99.99).
pub fn percentiles(path: &Path, h: &Histogram<u64>) -> anyhow::Result<()> {
    let mut pts = Vec::new();
    if !h.is_empty() {
        let steps = 400;
        for i in 0..=steps {
            let x = 4.0 * i as f64 / steps as f64;
            let q = 1.0 - 10f64.powf(-x);
            pts.push((x, h.value_at_quantile(q) as f64 / 1e3));
        }
    }
    let y_max = pts.iter().map(|p| p.1).fold(1.0f64, f64::max) * 1.05;
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(path, &e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "latency by percentile (coordinated omission corrected)",
            ("sans-serif", 20),
        )
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..4.0, 0.0..y_max)
        .map_err(|e| draw_err(path, &e))?;
    chart
        .configure_mesh()
        .x_desc("percentile")
        .y_desc("latency (ms)")
        .x_labels(5)
        .x_label_formatter(&|x: &f64| match x.round() as i64 {
            0 => "p0".into(),
            1 => "p90".into(),
            2 => "p99".into(),
            3 => "p99.9".into(),
            4 => "p99.99".into(),
            _ => String::new(),
        })
        .draw()
        .map_err(|e| draw_err(path, &e))?;
    chart
        .draw_series(LineSeries::new(pts, COLOURS[0].stroke_width(2)))
        .map_err(|e| draw_err(path, &e))?;
    root.present().map_err(|e| draw_err(path, &e))?;
    Ok(())
}
