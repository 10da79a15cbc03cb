//! Percentile plots: latency (log scale) against percentile, one line per row.

use std::path::Path;

use plotters::prelude::*;

use crate::Report;

use gecko_sim::plot::{register_font, COLORS};

/// x position of percentile p (0..100): -log10(1 - p/100), so 90, 99, 99.9 are equally spaced.
fn x_of(p: f64) -> f64 {
    -(1.0 - (p / 100.0).min(0.99999)).log10()
}

/// Draws the report's rows into `file`.
pub fn percentiles(file: &Path, report: &Report) -> Result<(), String> {
    register_font().map_err(|e| e.to_string())?;
    let err = |e: &dyn std::fmt::Display| format!("cannot draw {}: {e}", file.display());
    let values: Vec<f64> = report
        .rows
        .iter()
        .flat_map(|r| r.curve.iter().map(|c| c.1))
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    let lo = values
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
        .max(1e-3);
    let hi = values.iter().copied().fold(0.0, f64::max).max(lo * 10.0);
    let root = BitMapBackend::new(file, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = format!(
        "gecko bench {}: latency by percentile ({})",
        report.what, report.machine.cpu
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_of(99.999), (lo / 1.5..hi * 1.5).log_scale())
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("percentile")
        .y_desc("latency [us]")
        .x_label_formatter(&|x| format!("{:.3}", 100.0 * (1.0 - 10f64.powf(-x))))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| err(&e))?;
    for (i, r) in report.rows.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let pts: Vec<(f64, f64)> = r
            .curve
            .iter()
            .filter(|c| c.1.is_finite() && c.1 > 0.0 && c.0 < 100.0)
            .map(|c| (x_of(c.0), c.1))
            .collect();
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(r.name.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
