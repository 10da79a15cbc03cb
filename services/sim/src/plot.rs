//! PNG plots of a run, the counterparts of the paper's figures 5, 6, 7, 8, 10, 11 and 12.
//! Text is drawn with the font the repo carries (`assets/DejaVuSans.ttf`, via ab_glyph), so
//! no system font library is needed.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::trace::TraceRow;
use gecko_control::Obstacle;

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The font could not be registered.
    #[error("cannot load the plot font")]
    Font,
    /// plotters failed (I/O or drawing).
    #[error("cannot draw {file}: {message}")]
    Draw {
        /// The PNG.
        file: PathBuf,
        /// What plotters said.
        message: String,
    },
}

static FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

/// Registers the repo's font as plotters' \"sans-serif\" (once per process).
pub fn register_font() -> Result<(), PlotError> {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *ONCE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// The line colours of gecko's plots.
pub const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(23, 190, 207),
];

/// One line of a plot: its label, its (x, y) points and whether it is dashed.
struct Series {
    label: &'static str,
    points: Vec<(f64, f64)>,
    dashed: bool,
}

fn series(rows: &[TraceRow], label: &'static str, f: impl Fn(&TraceRow) -> f64) -> Series {
    let step = (rows.len() / 4000).max(1);
    let points = rows
        .iter()
        .step_by(step)
        .map(|r| (r.t, f(r)))
        .filter(|p| p.1.is_finite())
        .collect();
    Series {
        label,
        points,
        dashed: false,
    }
}

fn dashed(mut s: Series) -> Series {
    s.dashed = true;
    s
}

fn bounds(all: &[&Series]) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for s in all {
        for &(x, y) in &s.points {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !x0.is_finite() {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    ((x0, x1.max(x0 + 1e-6)), (y0 - pad, y1 + pad))
}

fn draw_err(file: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw {
        file: file.to_path_buf(),
        message: e.to_string(),
    }
}

/// What a plot shows besides its lines.
struct Frame<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    /// Draw y = 0.
    zero_line: bool,
    /// Same scale on both axes (the path on the wall).
    equal_aspect: bool,
}

fn line_plot(
    file: &Path,
    frame: &Frame<'_>,
    lines: &[Series],
    circles: &[Obstacle],
) -> Result<(), PlotError> {
    let refs: Vec<&Series> = lines.iter().collect();
    let ((mut x0, mut x1), (mut y0, mut y1)) = bounds(&refs);
    for o in circles {
        x0 = x0.min(o.centre[0] - o.radius_m);
        x1 = x1.max(o.centre[0] + o.radius_m);
        y0 = y0.min(o.centre[1] - o.radius_m);
        y1 = y1.max(o.centre[1] + o.radius_m);
    }
    let size = if frame.equal_aspect {
        // Same metres per pixel on both axes: widen the narrower range about its centre.
        let (w, h) = (640u32, 900u32);
        let (pw, ph) = (f64::from(w - 100), f64::from(h - 80));
        let (dx, dy) = (x1 - x0, y1 - y0);
        if dx / dy < pw / ph {
            let grow = (dy * pw / ph - dx) / 2.0;
            x0 -= grow;
            x1 += grow;
        } else {
            let grow = (dx * ph / pw - dy) / 2.0;
            y0 -= grow;
            y1 += grow;
        }
        (w, h)
    } else {
        (1000, 500)
    };
    let root = BitMapBackend::new(file, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(file, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(frame.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| draw_err(file, e))?;
    chart
        .configure_mesh()
        .x_desc(frame.x_label)
        .y_desc(frame.y_label)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| draw_err(file, e))?;
    if frame.zero_line {
        chart
            .draw_series(LineSeries::new([(x0, 0.0), (x1, 0.0)], BLACK.mix(0.5)))
            .map_err(|e| draw_err(file, e))?;
    }
    for o in circles {
        let n = 200;
        let pts: Vec<(f64, f64)> = (0..=n)
            .map(|i| {
                let a = f64::from(i) / f64::from(n) * std::f64::consts::TAU;
                (
                    o.centre[0] + o.radius_m * a.cos(),
                    o.centre[1] + o.radius_m * a.sin(),
                )
            })
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                pts,
                RGBColor(120, 120, 120).mix(0.3),
            )))
            .map_err(|e| draw_err(file, e))?;
    }
    for (i, s) in lines.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let style = ShapeStyle {
            color: color.to_rgba(),
            filled: false,
            stroke_width: 2,
        };
        let drawn = if s.dashed {
            chart.draw_series(DashedLineSeries::new(s.points.iter().copied(), 6, 4, style))
        } else {
            chart.draw_series(LineSeries::new(s.points.iter().copied(), style))
        };
        drawn
            .map_err(|e| draw_err(file, e))?
            .label(s.label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(|e| draw_err(file, e))?;
    root.present().map_err(|e| draw_err(file, e))?;
    Ok(())
}

/// Writes the run's plots into `dir` and returns their paths.
pub fn write_plots(
    dir: &Path,
    rows: &[TraceRow],
    obstacles: &[Obstacle],
) -> Result<Vec<PathBuf>, PlotError> {
    register_font()?;
    let mut files = Vec::new();
    let mut plot = |name: &str, title: &str, y: &str, lines: Vec<Series>, zero: bool| {
        let f = dir.join(name);
        let frame = Frame {
            title,
            x_label: "t [s]",
            y_label: y,
            zero_line: zero,
            equal_aspect: false,
        };
        line_plot(&f, &frame, &lines, &[])?;
        files.push(f);
        Ok::<(), PlotError>(())
    };
    plot(
        "position.png",
        "Position (paper Fig. 5)",
        "[m]",
        vec![
            series(rows, "y", |r| r.state.y),
            series(rows, "z", |r| r.state.z),
            dashed(series(rows, "y_d", |r| r.target[0])),
            dashed(series(rows, "z_d", |r| r.target[1])),
        ],
        false,
    )?;
    plot(
        "attitude.png",
        "Attitude (paper Fig. 6)",
        "[deg]",
        vec![
            series(rows, "beta (heading)", |r| r.state.beta.to_degrees()),
            series(rows, "gamma (pitch)", |r| r.state.gamma.to_degrees()),
        ],
        false,
    )?;
    plot(
        "thrust.png",
        "Thrust (paper Fig. 7)",
        "f [N]",
        vec![series(rows, "f", |r| r.cmd.thrust_n)],
        false,
    )?;
    plot(
        "torque.png",
        "Body torque (paper Fig. 8)",
        "tau^b [N m]",
        vec![
            series(rows, "tau_b1", |r| r.cmd.torque_nm[0]),
            series(rows, "tau_b2", |r| r.cmd.torque_nm[1]),
            series(rows, "tau_b3", |r| r.cmd.torque_nm[2]),
        ],
        true,
    )?;
    plot(
        "virtual_torque.png",
        "Virtual inputs: filtered and nominal",
        "tau~ [rad/s^2]",
        vec![
            series(rows, "tau_beta~", |r| r.cmd.tau_beta),
            series(rows, "tau_gamma~", |r| r.cmd.tau_gamma),
            dashed(series(rows, "tau_beta~ nominal", |r| r.cmd.nominal.0)),
            dashed(series(rows, "tau_gamma~ nominal", |r| r.cmd.nominal.1)),
        ],
        true,
    )?;
    plot(
        "h_obst.png",
        "Obstacle barrier, plant truth (paper Fig. 11)",
        "h_obst [m^2]",
        vec![series(rows, "h_obst (nearest)", |r| r.h_obst)],
        true,
    )?;
    plot(
        "h_slip.png",
        "Slip barrier, plant truth (paper Fig. 12)",
        "h_slip [N]",
        vec![series(rows, "mu lambda2 - |lambda1|", |r| r.truth.h_slip)],
        true,
    )?;
    let f = dir.join("path.png");
    let step = (rows.len() / 4000).max(1);
    let path = Series {
        label: "path",
        points: rows
            .iter()
            .step_by(step)
            .map(|r| (r.state.y, r.state.z))
            .collect(),
        dashed: false,
    };
    let target = Series {
        label: "target",
        points: rows
            .iter()
            .step_by(step)
            .map(|r| (r.target[0], r.target[1]))
            .collect(),
        dashed: true,
    };
    let planned = rows
        .iter()
        .any(|r| (r.cmd.reference[0] - r.target[0]).hypot(r.cmd.reference[1] - r.target[1]) > 1e-9);
    let reference = Series {
        label: "planner's reference",
        points: rows
            .iter()
            .step_by(step)
            .map(|r| (r.cmd.reference[0], r.cmd.reference[1]))
            .collect(),
        dashed: true,
    };
    let frame = Frame {
        title: "Path on the wall (paper Fig. 10)",
        x_label: "y [m]",
        y_label: "z [m]",
        zero_line: false,
        equal_aspect: true,
    };
    let lines = if planned {
        vec![path, target, reference]
    } else {
        vec![path, target]
    };
    line_plot(&f, &frame, &lines, obstacles)?;
    files.push(f);
    Ok(files)
}
