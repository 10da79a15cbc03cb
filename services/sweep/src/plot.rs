//! `failures.png`: every scenario as a point in three projections of scenario space, coloured
//! by its class (safe-and-reached points small and grey; failures, unreachable goals and
//! stalls, safe and reachable runs that did not reach the goal, large). Text uses the repo's font
//! through [`gecko_sim::plot::register_font`], as the sim's plots do.

use std::path::Path;

use plotters::prelude::*;

use crate::{Class, Record};
use gecko_sim::plot::{PlotError, COLORS};

fn draw_err(file: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw {
        file: file.to_path_buf(),
        message: e.to_string(),
    }
}

fn color(c: Class) -> RGBColor {
    match c {
        Class::Diverged => RGBColor(0, 0, 0),
        Class::Detached => COLORS[4],
        Class::ObstacleViolation => COLORS[1],
        Class::Slide => COLORS[3],
        Class::SlackUsed => COLORS[5],
        Class::Unreachable => COLORS[0],
        // Pink, apart from the safety failures' colours: where the drone stops short.
        Class::Stalled => RGBColor(227, 119, 194),
        Class::Safe => RGBColor(170, 170, 170),
    }
}

/// One projection: its axis names and how a record maps to (x, y).
struct Panel {
    title: &'static str,
    x: &'static str,
    y: &'static str,
    at: fn(&Record) -> (f64, f64),
}

const PANELS: [Panel; 3] = [
    Panel {
        title: "friction and desired pitch",
        x: "mu",
        y: "gamma_d [deg]",
        at: |r| (r.drawn.mu, r.drawn.gamma_d_deg),
    },
    Panel {
        title: "target path against the obstacles",
        x: "least clearance of the target path [m] (< 0: through an obstacle)",
        y: "target speed [m/s]",
        at: |r| (r.drawn.path_clearance_m.max(-1.0), r.drawn.speed_m_s),
    },
    Panel {
        title: "start",
        x: "initial heading [deg]",
        y: "initial pitch [deg]",
        at: |r| (r.drawn.heading_deg, r.drawn.pitch_deg),
    },
];

fn extent(records: &[Record], at: fn(&Record) -> (f64, f64)) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for r in records {
        let (x, y) = at(r);
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let px = ((x1 - x0) * 0.05).max(1e-3);
    let py = ((y1 - y0) * 0.05).max(1e-3);
    ((x0 - px, x1 + px), (y0 - py, y1 + py))
}

/// Writes the scatter plot of `records` to `file`; `title` heads it.
pub fn write_failures(file: &Path, title: &str, records: &[Record]) -> Result<(), PlotError> {
    gecko_sim::plot::register_font()?;
    let root = BitMapBackend::new(file, (1800, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(file, e))?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|e| draw_err(file, e))?;
    let areas = root.split_evenly((1, PANELS.len()));
    for (panel, area) in PANELS.iter().zip(areas.iter()) {
        let ((x0, x1), (y0, y1)) = extent(records, panel.at);
        let mut chart = ChartBuilder::on(area)
            .caption(panel.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| draw_err(file, e))?;
        chart
            .configure_mesh()
            .x_desc(panel.x)
            .y_desc(panel.y)
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| draw_err(file, e))?;
        // Safe first, then the rest from the mildest class to the worst, so failures are on top.
        for class in Class::ALL.iter().rev() {
            let pts: Vec<(f64, f64)> = records
                .iter()
                .filter(|r| r.outcome.class == *class)
                .map(|r| (panel.at)(r))
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            if pts.is_empty() {
                continue;
            }
            let c = color(*class);
            let size = if *class == Class::Safe { 2 } else { 5 };
            let n = pts.len();
            chart
                .draw_series(pts.into_iter().map(|p| Circle::new(p, size, c.filled())))
                .map_err(|e| draw_err(file, e))?
                .label(format!("{} ({n})", class.name()))
                .legend(move |(x, y)| Circle::new((x + 8, y), 5, c.filled()));
        }
        // Every stall (reachable, goal not reached), whatever its class: a ring on top.
        let stalls: Vec<(f64, f64)> = records
            .iter()
            .filter(|r| r.outcome.stalled)
            .map(|r| (panel.at)(r))
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .collect();
        if !stalls.is_empty() {
            let ring = RGBColor(200, 0, 120);
            let n = stalls.len();
            chart
                .draw_series(
                    stalls
                        .into_iter()
                        .map(|p| Circle::new(p, 8, ring.stroke_width(2))),
                )
                .map_err(|e| draw_err(file, e))?
                .label(format!("stalled, any class ({n})"))
                .legend(move |(x, y)| Circle::new((x + 8, y), 6, ring.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|e| draw_err(file, e))?;
    }
    root.present().map_err(|e| draw_err(file, e))?;
    Ok(())
}
