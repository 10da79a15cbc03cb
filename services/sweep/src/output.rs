//! The sweep's outputs: `scenarios.csv` (a row per scenario) and `sweep.json` (counts, rates
//! and the worst case of each failure, with the command that reruns it alone).

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::{Class, Record, SweepError};

/// The CSV header of [`csv_row`]. Per scenario: what was drawn, the class, every flag
/// (`obstacle_violation` to `slack_used` from the plant's truth; `reachable`/`unreachable` and
/// `unreachable_reason` from the planner; `reached`: at the goal at the end with no safety
/// failure; `stalled`: reachable and not reached), the barrier and tracking figures, the goal
/// figures (`final_goal_distance_m`, `time_to_goal_s`, empty when not reached,
/// `longest_stall_s`, `replans`), where the planner took the drone instead of a goal it
/// cannot reach (`nearest_safe_distance_m` from the goal, `final_safe_point_distance_m` of the
/// drone from that point at the end; empty when the goal itself is reachable) and whether the
/// planner made the reference (`planner`).
pub const CSV_HEADER: &str = "seed,filter,class,shape,target,speed_m_s,n_obstacles,obstacles,mu,\
mu_kinetic,gamma_d_deg,heading_deg,pitch_deg,path_clearance_m,goal_clearance_m,obstacle_violation,\
slide,detached,diverged,slack_used,unreachable,reachable,reached,stalled,unreachable_reason,\
min_h_obst_m2,min_h_slip_n,slide_m,final_error_m,rms_error_m,final_goal_distance_m,time_to_goal_s,\
longest_stall_s,replans,nearest_safe_distance_m,final_safe_point_distance_m,planner,slack_ticks,\
filter_active_ticks,duration_s,diverged_at_s";

/// A free text as one CSV field: commas become semicolons, quotes and line breaks spaces.
pub fn csv_text(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            ',' => ';',
            '"' | '\n' | '\r' => ' ',
            c => c,
        })
        .collect()
}

/// One scenario's CSV row. Numbers are written in Rust's shortest exact form, so a rerun of
/// the same seed gives the same row to the character.
pub fn csv_row(r: &Record) -> String {
    let d = &r.drawn;
    let o = &r.outcome;
    let s = &o.summary;
    let b = |v: bool| u8::from(v);
    let fields: [String; 41] = [
        d.seed.to_string(),
        s.filter.clone(),
        o.class.name().to_string(),
        d.shape.name().to_string(),
        d.target.clone(),
        d.speed_m_s.to_string(),
        d.obstacles.len().to_string(),
        d.obstacles_text(),
        d.mu.to_string(),
        d.mu_kinetic.to_string(),
        d.gamma_d_deg.to_string(),
        d.heading_deg.to_string(),
        d.pitch_deg.to_string(),
        d.path_clearance_m.to_string(),
        d.goal_clearance_m.to_string(),
        b(o.obstacle_violation).to_string(),
        b(o.slide).to_string(),
        b(o.detached).to_string(),
        b(o.diverged).to_string(),
        b(o.slack_used).to_string(),
        b(o.unreachable).to_string(),
        b(s.reachable).to_string(),
        b(o.reached).to_string(),
        b(o.stalled).to_string(),
        o.unreachable_reason
            .as_deref()
            .map(csv_text)
            .unwrap_or_default(),
        s.min_h_obst.to_string(),
        s.min_h_slip.to_string(),
        s.slip_distance_m.to_string(),
        s.final_tracking_error_m.to_string(),
        s.rms_tracking_error_m.to_string(),
        s.final_goal_distance_m.to_string(),
        s.time_to_goal_s.map(|t| t.to_string()).unwrap_or_default(),
        s.longest_stall_s.to_string(),
        s.replans.to_string(),
        s.nearest_safe_distance_m
            .map(|d| d.to_string())
            .unwrap_or_default(),
        s.final_safe_point_distance_m
            .map(|d| d.to_string())
            .unwrap_or_default(),
        b(s.planner).to_string(),
        s.qp_slack_ticks.to_string(),
        s.filter_active_ticks.to_string(),
        s.duration_s.to_string(),
        s.diverged_at_s.map(|t| t.to_string()).unwrap_or_default(),
    ];
    fields.join(",")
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
    /// `--planner on|off`, if given (None: the base config's `[planner] enabled`).
    pub planner: Option<String>,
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
        let planner = self
            .planner
            .as_ref()
            .map(|p| format!(" --planner {p}"))
            .unwrap_or_default();
        format!(
            "gecko sweep --config {}{ranges} --filter {}{planner} --only {seed} --out {}",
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

/// Of the reachable scenarios, how many reached the goal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReachedOfReachable {
    /// Reached the goal (safely).
    pub reached: usize,
    /// The planner found a path to the goal.
    pub reachable: usize,
    /// reached / reachable (1 when nothing is reachable).
    pub rate: f64,
}

impl ReachedOfReachable {
    fn new(reached: usize, reachable: usize) -> Self {
        ReachedOfReachable {
            reached,
            reachable,
            rate: if reachable == 0 {
                1.0
            } else {
                reached as f64 / reachable as f64
            },
        }
    }
}

/// `timing.json`: how long each run behind a `sweep.json` took (one run, or one per shard of
/// a merge, in shard order).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Timing {
    /// The runs.
    pub runs: Vec<crate::shard::RunTiming>,
}

impl Timing {
    /// Writes `timing.json`.
    pub fn write_json(&self, path: &Path) -> Result<(), SweepError> {
        let text = serde_json::to_string_pretty(self)
            .map_err(std::io::Error::other)
            .map_err(write_err(path))?;
        std::fs::write(path, text + "\n").map_err(write_err(path))
    }
}

/// `sweep.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The filter.
    pub filter: String,
    /// The planner made the reference (in any scenario).
    pub planner: bool,
    /// Scenarios run.
    pub n: usize,
    /// The sweep's seed (None for `--only`).
    pub seed: Option<u64>,
    /// The base config.
    pub config: PathBuf,
    /// The ranges (None: the built-in defaults, configs/sweep-ranges.toml).
    pub ranges: Option<PathBuf>,
    /// For a shard's own `sweep.json`, which shard of the campaign it covers (absent for an
    /// unsharded run and a merge). Wall time and threads are in `timing.json`, so that
    /// `sweep.json` depends on the campaign alone.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shard: Option<crate::shard::Shard>,
    /// The sweep's goal figure: reached / reachable.
    pub reached_of_reachable: ReachedOfReachable,
    /// The same over the reachable goals whose first plan arrives within the run's time
    /// (`sim.goal_time_factor` x the duration): the others are reachable, but not in time.
    pub reached_of_reachable_in_time: ReachedOfReachable,
    /// Each flag on its own (a run can break several barriers): obstacle_violation, slide,
    /// detached, diverged, slack_used, unreachable (the planner found no path to the goal),
    /// reached (at the goal at the end, no safety failure), stalled (reachable, not reached:
    /// reached + stalled = reachable), safety_failure (any of the first four).
    pub flags: std::collections::BTreeMap<&'static str, Count>,
    /// The primary class of each run (they add up to n).
    pub classes: std::collections::BTreeMap<&'static str, Count>,
    /// Unreachable scenarios that still broke no barrier: the filter must keep them safe.
    pub unreachable_kept_safe: usize,
    /// Unreachable scenarios that ended as near the goal as the nearest safe point the planner
    /// took them to, within `sim.goal_tolerance_m` (`summary.at_nearest_safe_point`).
    pub unreachable_at_safe_point: usize,
    /// The planner's reasons for the unreachable scenarios, with their counts.
    pub unreachable_reasons: std::collections::BTreeMap<String, usize>,
    /// The longest stall of any run (at rest away from the goal and the reference) \[s\].
    pub max_stall_s: f64,
    /// The worst case of each failure that occurred.
    pub worst: std::collections::BTreeMap<&'static str, Worst>,
    /// The range of min h_obst over all runs [m^2].
    pub min_h_obst_m2: f64,
    /// The largest slide \[m\].
    pub max_slide_m: f64,
    /// Every scenario with a safety failure: (seed, class), in sweep order.
    pub safety_failures: Vec<(u64, Class)>,
}

impl Report {
    /// Counts and worst cases of `records`.
    pub fn new(records: &[Record], how: &Invocation, seed: Option<u64>) -> Report {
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
        flags.insert("reached", count(&|r| r.outcome.reached));
        flags.insert("stalled", count(&|r| r.outcome.stalled));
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
            "stalled",
            "final_goal_distance_m",
            &|r| r.outcome.stalled && !r.outcome.class.is_safety_failure(),
            &|r| s(r).final_goal_distance_m,
            &|r| s(r).final_goal_distance_m,
        );
        pick(
            "unreachable",
            "min_h_obst_m2",
            &|r| r.outcome.unreachable,
            &|r| -s(r).min_h_obst,
            &|r| s(r).min_h_obst,
        );
        let reachable = records.iter().filter(|r| !r.outcome.unreachable).count();
        let reached = records.iter().filter(|r| r.outcome.reached).count();
        let mut unreachable_reasons = std::collections::BTreeMap::new();
        for r in records.iter().filter(|r| r.outcome.unreachable) {
            let why = r
                .outcome
                .unreachable_reason
                .clone()
                .unwrap_or_else(|| "(no reason given)".to_string());
            *unreachable_reasons.entry(why).or_insert(0) += 1;
        }
        Report {
            filter: how.filter.clone(),
            planner: records.iter().any(|r| r.outcome.summary.planner),
            n,
            seed,
            config: how.config.clone(),
            ranges: how.ranges.clone(),
            shard: None,
            reached_of_reachable: ReachedOfReachable::new(reached, reachable),
            reached_of_reachable_in_time: {
                let in_time = records
                    .iter()
                    .filter(|r| r.outcome.summary.reachable_in_time);
                let reached = in_time.clone().filter(|r| r.outcome.reached).count();
                ReachedOfReachable::new(reached, in_time.count())
            },
            flags,
            classes,
            unreachable_kept_safe: records
                .iter()
                .filter(|r| r.outcome.unreachable && !r.outcome.class.is_safety_failure())
                .count(),
            unreachable_at_safe_point: records
                .iter()
                .filter(|r| r.outcome.unreachable && r.outcome.summary.at_nearest_safe_point)
                .count(),
            unreachable_reasons,
            max_stall_s: records
                .iter()
                .map(|r| r.outcome.summary.longest_stall_s)
                .fold(0.0, f64::max),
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

    /// A short human summary: reached / reachable, one line per flag, then the worst cases.
    pub fn describe(&self) -> String {
        let g = &self.reached_of_reachable;
        let t = &self.reached_of_reachable_in_time;
        let mut out = format!(
            "{} scenarios, filter {}, planner {}: reached {} / {} reachable ({:.1} %); {} / {} \
             reachable in the run's time ({:.1} %)",
            self.n,
            self.filter,
            if self.planner { "on" } else { "off" },
            g.reached,
            g.reachable,
            100.0 * g.rate,
            t.reached,
            t.reachable,
            100.0 * t.rate
        );
        for (name, c) in &self.flags {
            out.push_str(&format!(
                "\n  {name:<20} {:>5}  ({:.1} %)",
                c.count,
                100.0 * c.rate
            ));
        }
        out.push_str(&format!(
            "\n  min h_obst {:.4} m^2, max slide {:.3e} m, longest stall {:.1} s; unreachable and \
             kept safe: {}, at their nearest safe point: {}",
            self.min_h_obst_m2,
            self.max_slide_m,
            self.max_stall_s,
            self.unreachable_kept_safe,
            self.unreachable_at_safe_point
        ));
        for (why, n) in &self.unreachable_reasons {
            out.push_str(&format!("\n  unreachable: {why}: {n}"));
        }
        for (name, w) in &self.worst {
            out.push_str(&format!(
                "\n  worst {name}: seed {} ({} = {}): {}",
                w.seed, w.figure, w.value, w.rerun
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{classify, test_summary, Ranges};

    fn records() -> Vec<Record> {
        let base = gecko_config::Scenario::from_toml(
            include_str!("../../../configs/paper.toml"),
            Path::new("configs/paper.toml"),
        )
        .unwrap();
        let ranges = Ranges::defaults().unwrap();
        let mut summaries = Vec::new();
        // Two reached, one stalled, one unreachable (with a comma in its reason), one stalled
        // that slid.
        summaries.push(test_summary());
        summaries.push(test_summary());
        let mut s = test_summary();
        s.goal_reached = false;
        s.time_to_goal_s = None;
        s.final_goal_distance_m = 1.5;
        s.longest_stall_s = 9.0;
        summaries.push(s);
        let mut s = test_summary();
        s.reachable = false;
        s.goal_reached = false;
        s.unreachable_reason = Some("no path, at \"this\" mu".to_string());
        summaries.push(s);
        let mut s = test_summary();
        s.slip_distance_m = 0.01;
        s.goal_reached = false;
        s.final_goal_distance_m = 2.5;
        summaries.push(s);
        summaries
            .iter()
            .enumerate()
            .map(|(i, s)| Record {
                drawn: crate::generate(&base, &ranges, i as u64).1,
                outcome: classify(s),
            })
            .collect()
    }

    fn how(planner: Option<&str>) -> Invocation {
        Invocation {
            config: PathBuf::from("configs/paper.toml"),
            ranges: None,
            filter: "joint".to_string(),
            planner: planner.map(str::to_string),
            out: PathBuf::from("out/sweep"),
        }
    }

    #[test]
    fn rows_match_the_header_and_free_text_is_csv_safe() {
        let columns: Vec<&str> = CSV_HEADER.split(',').collect();
        for name in [
            "reached",
            "stalled",
            "reachable",
            "unreachable_reason",
            "time_to_goal_s",
            "longest_stall_s",
            "final_goal_distance_m",
            "planner",
        ] {
            assert!(columns.contains(&name), "{name} missing from the header");
        }
        let at = |name: &str| columns.iter().position(|c| *c == name).unwrap();
        let rows: Vec<Vec<String>> = records()
            .iter()
            .map(|r| csv_row(r).split(',').map(str::to_string).collect())
            .collect();
        for row in &rows {
            assert_eq!(row.len(), columns.len(), "{row:?}");
        }
        assert_eq!(rows[0][at("class")], "safe");
        assert_eq!(rows[0][at("reached")], "1");
        assert_eq!(rows[0][at("time_to_goal_s")], "15");
        assert_eq!(rows[2][at("class")], "stalled");
        assert_eq!(rows[2][at("stalled")], "1");
        assert_eq!(rows[2][at("time_to_goal_s")], "");
        assert_eq!(rows[2][at("longest_stall_s")], "9");
        assert_eq!(rows[3][at("reachable")], "0");
        assert_eq!(rows[3][at("unreachable")], "1");
        assert_eq!(rows[3][at("unreachable_reason")], "no path; at  this  mu");
        assert_eq!(rows[3][at("planner")], "1");
    }

    #[test]
    fn the_report_counts_reached_of_reachable_and_lists_the_worst_stall() {
        let r = Report::new(&records(), &how(Some("on")), Some(1));
        let g = r.reached_of_reachable;
        assert_eq!((g.reached, g.reachable), (2, 4));
        assert!((g.rate - 0.5).abs() < 1e-12);
        assert_eq!(r.flags["reached"].count, 2);
        assert_eq!(r.flags["stalled"].count, 2, "the stall and the slide");
        assert_eq!(r.flags["unreachable"].count, 1);
        assert_eq!(r.flags["safety_failure"].count, 1);
        assert!(!r.flags.contains_key("not_tracked"));
        assert_eq!(r.classes["stalled"].count, 1);
        assert_eq!(r.classes["safe"].count, 2);
        let total: usize = r.classes.values().map(|c| c.count).sum();
        assert_eq!(total, 5);
        assert_eq!(r.unreachable_reasons["no path, at \"this\" mu"], 1);
        assert_eq!(r.max_stall_s, 9.0);
        // The worst safe stall, not the slide, with the command that reruns it.
        let w = &r.worst["stalled"];
        assert_eq!(w.class, Class::Stalled);
        assert_eq!(w.value, 1.5);
        assert!(
            w.rerun.contains("--planner on") && w.rerun.contains(&format!("--only {}", w.seed)),
            "{}",
            w.rerun
        );
        let text = r.describe();
        assert!(text.contains("reached 2 / 4 reachable (50.0 %)"), "{text}");
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["reached_of_reachable"]["reachable"], 4);
        assert_eq!(json["flags"]["stalled"]["count"], 2);
    }

    #[test]
    fn reruns_name_the_planner_only_when_it_was_given() {
        assert!(!how(None).rerun(7).contains("--planner"));
        assert!(how(Some("off")).rerun(7).contains("--planner off --only 7"));
    }
}
