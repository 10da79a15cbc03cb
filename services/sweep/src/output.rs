//! The sweep's outputs: `scenarios.csv` (a row per scenario) and `sweep.json` (counts, rates
//! and the worst case of each failure, with the command that reruns it alone).

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::{Class, Record, SweepError};

/// The CSV header of [`csv_row`].
pub const CSV_HEADER: &str = "seed,filter,class,shape,target,speed_m_s,n_obstacles,obstacles,mu,\
mu_kinetic,gamma_d_deg,heading_deg,pitch_deg,path_clearance_m,goal_clearance_m,obstacle_violation,\
slide,detached,diverged,slack_used,unreachable,tracked,min_h_obst_m2,min_h_slip_n,slide_m,\
final_error_m,rms_error_m,slack_ticks,filter_active_ticks,duration_s,diverged_at_s";

/// One scenario's CSV row. Numbers are written in Rust's shortest exact form, so a rerun of
/// the same seed gives the same row to the character.
pub fn csv_row(r: &Record) -> String {
    let d = &r.drawn;
    let o = &r.outcome;
    let s = &o.summary;
    let b = |v: bool| u8::from(v);
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        d.seed,
        s.filter,
        o.class.name(),
        d.shape.name(),
        d.target,
        d.speed_m_s,
        d.obstacles.len(),
        d.obstacles_text(),
        d.mu,
        d.mu_kinetic,
        d.gamma_d_deg,
        d.heading_deg,
        d.pitch_deg,
        d.path_clearance_m,
        d.goal_clearance_m,
        b(o.obstacle_violation),
        b(o.slide),
        b(o.detached),
        b(o.diverged),
        b(o.slack_used),
        b(o.unreachable),
        b(o.tracked),
        s.min_h_obst,
        s.min_h_slip,
        s.slip_distance_m,
        s.final_tracking_error_m,
        s.rms_tracking_error_m,
        s.qp_slack_ticks,
        s.filter_active_ticks,
        s.duration_s,
        s.diverged_at_s.map(|t| t.to_string()).unwrap_or_default(),
    )
}

fn write_err(file: &Path) -> impl FnOnce(std::io::Error) -> SweepError + '_ {
    move |source| SweepError::Write {
        file: file.to_path_buf(),
        source,
    }
}

/// Writes `scenarios.csv`.
pub fn write_csv(path: &Path, records: &[Record]) -> Result<(), SweepError> {
    let go = || -> std::io::Result<()> {
        let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(w, "{CSV_HEADER}")?;
        for r in records {
            writeln!(w, "{}", csv_row(r))?;
        }
        w.flush()
    };
    go().map_err(write_err(path))
}

/// How to rerun one scenario: the sweep's own arguments with `--only SEED`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Invocation {
    /// The base config as given.
    pub config: PathBuf,
    /// The ranges file, or None for the built-in defaults.
    pub ranges: Option<PathBuf>,
    /// The filter's name.
    pub filter: String,
    /// The sweep's output directory.
    pub out: PathBuf,
}

impl Invocation {
    /// `gecko sweep ... --only SEED --out OUT/seed-SEED`.
    pub fn rerun(&self, seed: u64) -> String {
        let ranges = self
            .ranges
            .as_ref()
            .map(|r| format!(" --ranges {}", r.display()))
            .unwrap_or_default();
        format!(
            "gecko sweep --config {}{ranges} --filter {} --only {seed} --out {}",
            self.config.display(),
            self.filter,
            self.out.join(format!("seed-{seed}")).display()
        )
    }
}

/// The worst scenario of one kind of failure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Worst {
    /// Its seed.
    pub seed: u64,
    /// The figure it is worst in.
    pub figure: &'static str,
    /// Its value.
    pub value: f64,
    /// Its class.
    pub class: Class,
    /// The command that reruns it alone (and writes its trace and plots).
    pub rerun: String,
}

/// Number and fraction of scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Count {
    /// How many.
    pub count: usize,
    /// count / n.
    pub rate: f64,
}

/// `sweep.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The filter.
    pub filter: String,
    /// Scenarios run.
    pub n: usize,
    /// The sweep's seed (None for `--only`).
    pub seed: Option<u64>,
    /// The base config.
    pub config: PathBuf,
    /// The ranges (None: the built-in defaults, configs/sweep-ranges.toml).
    pub ranges: Option<PathBuf>,
    /// Worker threads.
    pub threads: usize,
    /// Wall time [s].
    pub elapsed_s: f64,
    /// Each flag on its own (a run can break several barriers): obstacle_violation, slide,
    /// detached, diverged, slack_used, unreachable, not_tracked (reachable, finished, final
    /// error above the tolerance), safety_failure (any of the first four).
    pub flags: std::collections::BTreeMap<&'static str, Count>,
    /// The primary class of each run (they add up to n).
    pub classes: std::collections::BTreeMap<&'static str, Count>,
    /// Unreachable scenarios that still broke no barrier: the filter must keep them safe.
    pub unreachable_kept_safe: usize,
    /// The worst case of each failure that occurred.
    pub worst: std::collections::BTreeMap<&'static str, Worst>,
    /// The range of min h_obst over all runs [m^2].
    pub min_h_obst_m2: f64,
    /// The largest slide [m].
    pub max_slide_m: f64,
    /// Every scenario with a safety failure: (seed, class), in sweep order.
    pub safety_failures: Vec<(u64, Class)>,
}

impl Report {
    /// Counts and worst cases of `records`.
    pub fn new(
        records: &[Record],
        how: &Invocation,
        seed: Option<u64>,
        threads: usize,
        elapsed_s: f64,
    ) -> Report {
        let n = records.len();
        let count = |f: &dyn Fn(&Record) -> bool| {
            let c = records.iter().filter(|r| f(r)).count();
            Count {
                count: c,
                rate: if n == 0 { 0.0 } else { c as f64 / n as f64 },
            }
        };
        let mut flags = std::collections::BTreeMap::new();
        flags.insert(
            "obstacle_violation",
            count(&|r| r.outcome.obstacle_violation),
        );
        flags.insert("slide", count(&|r| r.outcome.slide));
        flags.insert("detached", count(&|r| r.outcome.detached));
        flags.insert("diverged", count(&|r| r.outcome.diverged));
        flags.insert("slack_used", count(&|r| r.outcome.slack_used));
        flags.insert("unreachable", count(&|r| r.outcome.unreachable));
        flags.insert("not_tracked", count(&|r| not_tracked(r)));
        flags.insert(
            "safety_failure",
            count(&|r| r.outcome.class.is_safety_failure()),
        );
        let mut classes = std::collections::BTreeMap::new();
        for c in Class::ALL {
            classes.insert(c.name(), count(&|r| r.outcome.class == c));
        }
        let mut worst = std::collections::BTreeMap::new();
        let mut pick = |name: &'static str,
                        figure: &'static str,
                        hit: &dyn Fn(&Record) -> bool,
                        badness: &dyn Fn(&Record) -> f64,
                        value: &dyn Fn(&Record) -> f64| {
            let w = records
                .iter()
                .filter(|r| hit(r))
                .max_by(|a, b| badness(a).total_cmp(&badness(b)));
            if let Some(r) = w {
                worst.insert(
                    name,
                    Worst {
                        seed: r.drawn.seed,
                        figure,
                        value: value(r),
                        class: r.outcome.class,
                        rerun: how.rerun(r.drawn.seed),
                    },
                );
            }
        };
        let s = |r: &Record| r.outcome.summary.clone();
        pick(
            "obstacle_violation",
            "min_h_obst_m2",
            &|r| r.outcome.obstacle_violation,
            &|r| -s(r).min_h_obst,
            &|r| s(r).min_h_obst,
        );
        pick(
            "slide",
            "slide_m",
            &|r| r.outcome.slide,
            &|r| s(r).slip_distance_m,
            &|r| s(r).slip_distance_m,
        );
        pick(
            "detached",
            "detached_at_s",
            &|r| r.outcome.detached,
            &|r| -s(r).duration_s,
            &|r| s(r).duration_s,
        );
        pick(
            "diverged",
            "diverged_at_s",
            &|r| r.outcome.diverged,
            &|r| -s(r).diverged_at_s.unwrap_or(f64::INFINITY),
            &|r| s(r).diverged_at_s.unwrap_or(f64::NAN),
        );
        pick(
            "slack_used",
            "slack_ticks",
            &|r| r.outcome.slack_used,
            &|r| s(r).qp_slack_ticks as f64,
            &|r| s(r).qp_slack_ticks as f64,
        );
        pick(
            "not_tracked",
            "final_error_m",
            &|r| not_tracked(r),
            &|r| s(r).final_tracking_error_m,
            &|r| s(r).final_tracking_error_m,
        );
        pick(
            "unreachable",
            "min_h_obst_m2",
            &|r| r.outcome.unreachable,
            &|r| -s(r).min_h_obst,
            &|r| s(r).min_h_obst,
        );
        Report {
            filter: how.filter.clone(),
            n,
            seed,
            config: how.config.clone(),
            ranges: how.ranges.clone(),
            threads,
            elapsed_s,
            flags,
            classes,
            unreachable_kept_safe: records
                .iter()
                .filter(|r| r.outcome.unreachable && !r.outcome.class.is_safety_failure())
                .count(),
            worst,
            min_h_obst_m2: records
                .iter()
                .map(|r| r.outcome.summary.min_h_obst)
                .fold(f64::INFINITY, f64::min),
            max_slide_m: records
                .iter()
                .map(|r| r.outcome.summary.slip_distance_m)
                .fold(0.0, f64::max),
            safety_failures: records
                .iter()
                .filter(|r| r.outcome.class.is_safety_failure())
                .map(|r| (r.drawn.seed, r.outcome.class))
                .collect(),
        }
    }

    /// Writes `sweep.json`.
    pub fn write_json(&self, path: &Path) -> Result<(), SweepError> {
        let text = serde_json::to_string_pretty(self)
            .map_err(std::io::Error::other)
            .map_err(write_err(path))?;
        std::fs::write(path, text + "\n").map_err(write_err(path))
    }

    /// A short human summary: one line per flag, then the worst cases.
    pub fn describe(&self) -> String {
        let mut out = format!("{} scenarios, filter {}:", self.n, self.filter);
        for (name, c) in &self.flags {
            out.push_str(&format!(
                "\n  {name:<20} {:>5}  ({:.1} %)",
                c.count,
                100.0 * c.rate
            ));
        }
        out.push_str(&format!(
            "\n  min h_obst {:.4} m^2, max slide {:.3e} m; unreachable and kept safe: {}",
            self.min_h_obst_m2, self.max_slide_m, self.unreachable_kept_safe
        ));
        for (name, w) in &self.worst {
            out.push_str(&format!(
                "\n  worst {name}: seed {} ({} = {}): {}",
                w.seed, w.figure, w.value, w.rerun
            ));
        }
        out
    }
}

/// Finished, reachable, and the final error above the tolerance.
pub fn not_tracked(r: &Record) -> bool {
    let o = &r.outcome;
    !o.tracked && !o.unreachable && !o.detached && !o.diverged
}
