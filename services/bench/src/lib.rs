//! gecko's benchmarks, behind `gecko bench <what>`.
//!
//! Every figure is a latency distribution over N samples, reported as p50, p90, p99, p99.9 and
//! max (hdrhistogram), printed as a table with the machine (CPU model, cores, kernel) in its
//! header, written to `DIR/<what>.json`, and plotted to `DIR/<what>.png` (percentile plot,
//! log scale). Benchmarks measure; the tests only run them with a tiny N so they cannot rot.

pub mod e2e;
pub mod ipc;
pub mod plan;
pub mod rtloop;
pub mod tick;

mod plot;

use std::fmt::Write as _;
use std::path::Path;

use hdrhistogram::Histogram;
use serde::Serialize;

/// Why a benchmark failed.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The IPC benchmark failed.
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
    /// Writing the results failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// Anything else, with its context.
    #[error("{0}")]
    Other(String),
}

/// The machine a report was measured on.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    /// CPU model from /proc/cpuinfo.
    pub cpu: String,
    /// Online CPUs.
    pub cores: usize,
    /// The kernel release (/proc/sys/kernel/osrelease).
    pub kernel: String,
}

impl Machine {
    /// Reads the machine's description.
    pub fn detect() -> Machine {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|t| {
                t.lines()
                    .find(|l| l.starts_with("model name"))
                    .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
            .map(|r| format!("Linux {}", r.trim()))
            .unwrap_or_else(|_| "unknown".into());
        Machine { cpu, cores, kernel }
    }
}

/// One row of a report: a distribution in microseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// What was measured.
    pub name: String,
    /// Samples.
    pub n: u64,
    /// Percentiles \[us\].
    pub p50_us: f64,
    /// See `p50_us`.
    pub p90_us: f64,
    /// See `p50_us`.
    pub p99_us: f64,
    /// See `p50_us`.
    pub p999_us: f64,
    /// See `p50_us`.
    pub max_us: f64,
    /// p50 as a ratio to the report's reference row, when it has one.
    pub ratio_p50: Option<f64>,
    /// Extra figures of this row (counts, payload size), by name.
    pub extra: Vec<(String, f64)>,
    /// The full distribution for the plot: (percentile, us).
    #[serde(skip)]
    pub curve: Vec<(f64, f64)>,
}

/// A histogram of nanosecond values (1 ns .. 100 s, 3 significant digits).
#[allow(clippy::expect_used)]
pub fn histogram() -> Histogram<u64> {
    // Constant bounds that hdrhistogram accepts: this cannot fail.
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds")
}

/// A row from nanosecond samples.
pub fn row(name: impl Into<String>, samples_ns: impl IntoIterator<Item = u64>) -> Row {
    let mut h = histogram();
    for v in samples_ns {
        h.saturating_record(v.max(1));
    }
    row_of(name, &h)
}

/// A row from a histogram of nanoseconds.
pub fn row_of(name: impl Into<String>, h: &Histogram<u64>) -> Row {
    let us = |q: f64| {
        if h.is_empty() {
            f64::NAN
        } else {
            h.value_at_quantile(q) as f64 / 1e3
        }
    };
    let curve = [
        0.0, 0.5, 0.75, 0.9, 0.95, 0.99, 0.995, 0.999, 0.9995, 0.9999, 1.0,
    ]
    .iter()
    .map(|&q| (q * 100.0, us(q)))
    .collect();
    Row {
        name: name.into(),
        n: h.len(),
        p50_us: us(0.5),
        p90_us: us(0.9),
        p99_us: us(0.99),
        p999_us: us(0.999),
        max_us: if h.is_empty() {
            f64::NAN
        } else {
            h.max() as f64 / 1e3
        },
        ratio_p50: None,
        extra: Vec::new(),
        curve,
    }
}

/// What is appended to the name of a row measured while something disturbed it.
pub const DISTURBED_SUFFIX: &str = " (disturbed)";

/// The 1-minute load average of the machine (/proc/loadavg).
pub fn load_average() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/loadavg").ok()?;
    text.split_whitespace().next()?.parse().ok()
}

/// The CPU time the hypervisor gave to other guests while this machine's CPUs had work (the
/// `steal` column of /proc/stat, all CPUs together) \[s\]; 0 on bare metal.
pub fn steal_seconds() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/stat").ok()?;
    steal_seconds_of(&text, clock_ticks_per_second())
}

/// The steal column of the aggregate `cpu` line of a /proc/stat text \[s\].
fn steal_seconds_of(stat: &str, ticks_per_s: f64) -> Option<f64> {
    let line = stat.lines().find(|l| l.starts_with("cpu "))?;
    // cpu user nice system idle iowait irq softirq steal ...
    let steal: f64 = line.split_whitespace().nth(8)?.parse().ok()?;
    Some(steal / ticks_per_s)
}

/// The kernel's clock ticks per second (USER_HZ), in which /proc reports CPU times.
#[allow(unsafe_code)]
pub fn clock_ticks_per_second() -> f64 {
    // SAFETY: sysconf only reads a system constant.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// Whether the machine was busy with other work while a benchmark ran: its load average
/// when the report was begun and when it was closed, against its cores.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LoadCheck {
    /// The 1-minute load average when the benchmark began.
    pub before: Option<f64>,
    /// The same when it ended.
    pub after: Option<f64>,
    /// Either was above the number of cores: more runnable work than the machine runs at
    /// once, so the figures include waiting for a CPU.
    pub disturbed: bool,
}

impl LoadCheck {
    /// Disturbed when either load average is above `cores`.
    pub fn judge(before: Option<f64>, after: Option<f64>, cores: usize) -> LoadCheck {
        let above = |l: Option<f64>| l.is_some_and(|l| l > cores as f64);
        LoadCheck {
            before,
            after,
            disturbed: above(before) || above(after),
        }
    }
}

/// A benchmark's results.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// `ipc`, `tick`, `loop`, `e2e`, `plan`.
    pub what: String,
    /// Where it ran.
    pub machine: Machine,
    /// How it ran (N, pinning, duration...).
    pub settings: Vec<(String, String)>,
    /// The rows.
    pub rows: Vec<Row>,
    /// Notes worth printing under the table.
    pub notes: Vec<String>,
    /// The machine's load around the run ([`Report::close`]).
    pub load: LoadCheck,
}

impl Report {
    /// A new empty report for `what`.
    pub fn new(what: &str) -> Report {
        Report {
            what: what.into(),
            machine: Machine::detect(),
            settings: Vec::new(),
            rows: Vec::new(),
            notes: Vec::new(),
            load: LoadCheck {
                before: load_average(),
                ..LoadCheck::default()
            },
        }
    }

    /// Ends the run: takes the load average again and, if the machine was loaded, marks
    /// every row `(disturbed)` and says so in a note. The figures are kept: a loaded run
    /// still reports what it measured.
    pub fn close(&mut self) {
        self.load = LoadCheck::judge(self.load.before, load_average(), self.machine.cores);
        if !self.load.disturbed {
            return;
        }
        let shown = |l: Option<f64>| l.map_or("unknown".into(), |l| format!("{l:.2}"));
        self.notes.push(format!(
            "warning: the machine was loaded while this ran (load average {} before, {} after, \
             on {} cores): every row is marked disturbed; rerun on an idle machine for figures \
             to compare",
            shown(self.load.before),
            shown(self.load.after),
            self.machine.cores
        ));
        for r in &mut self.rows {
            if !r.name.ends_with(DISTURBED_SUFFIX) {
                r.name.push_str(DISTURBED_SUFFIX);
            }
        }
    }

    /// Sets every row's ratio to the p50 of the row named `reference`.
    pub fn ratios_to(&mut self, reference: &str) {
        let Some(base) = self
            .rows
            .iter()
            .find(|r| r.name == reference)
            .map(|r| r.p50_us)
        else {
            return;
        };
        for r in &mut self.rows {
            r.ratio_p50 = Some(r.p50_us / base);
        }
    }

    /// The table as markdown, with the machine and settings above it.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "### gecko bench {}\n", self.what);
        let _ = writeln!(
            s,
            "Machine: {}, {} cores, {}",
            self.machine.cpu, self.machine.cores, self.machine.kernel
        );
        if !self.settings.is_empty() {
            let set: Vec<String> = self
                .settings
                .iter()
                .map(|(k, v)| format!("{k} = {v}"))
                .collect();
            let _ = writeln!(s, "Settings: {}", set.join(", "));
        }
        let _ = writeln!(s);
        let extra_names: Vec<String> = self
            .rows
            .first()
            .map(|r| r.extra.iter().map(|e| e.0.clone()).collect())
            .unwrap_or_default();
        let _ = write!(
            s,
            "| | n | p50 [us] | p90 [us] | p99 [us] | p99.9 [us] | max [us] |"
        );
        let ratios = self.rows.iter().any(|r| r.ratio_p50.is_some());
        if ratios {
            let _ = write!(s, " p50 ratio |");
        }
        for e in &extra_names {
            let _ = write!(s, " {e} |");
        }
        let _ = writeln!(s);
        let cols = 7 + usize::from(ratios) + extra_names.len();
        let _ = writeln!(s, "|{}", "---|".repeat(cols));
        for r in &self.rows {
            let _ = write!(
                s,
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                r.name, r.n, r.p50_us, r.p90_us, r.p99_us, r.p999_us, r.max_us
            );
            if ratios {
                let _ = write!(
                    s,
                    " {} |",
                    r.ratio_p50.map_or("".into(), |x| format!("{x:.2}"))
                );
            }
            for e in &r.extra {
                let _ = write!(s, " {} |", e.1);
            }
            let _ = writeln!(s);
        }
        for n in &self.notes {
            let _ = writeln!(s, "\n{n}");
        }
        s
    }

    /// Writes `DIR/<what>.json` and `DIR/<what>.png`.
    pub fn write(&self, dir: &Path) -> Result<(), BenchError> {
        std::fs::create_dir_all(dir).map_err(|e| BenchError::Write {
            path: dir.display().to_string(),
            source: e,
        })?;
        let json = dir.join(format!("{}.json", self.what));
        let text =
            serde_json::to_string_pretty(self).map_err(|e| BenchError::Other(e.to_string()))?;
        std::fs::write(&json, text + "\n").map_err(|e| BenchError::Write {
            path: json.display().to_string(),
            source: e,
        })?;
        plot::percentiles(&dir.join(format!("{}.png", self.what)), self)
            .map_err(BenchError::Other)?;
        Ok(())
    }
}

/// `gecko bench-peer <role>`: the second process of a benchmark, which the benchmark starts
/// itself (`gecko bench loop` for its load, `gecko bench ipc` for each sender).
#[derive(Debug, Clone, PartialEq, clap::Parser)]
pub struct PeerArgs {
    /// What this process does.
    #[command(subcommand)]
    pub role: PeerRole,
}

/// The roles of a benchmark's second process.
#[derive(Debug, Clone, PartialEq, clap::Subcommand)]
pub enum PeerRole {
    /// Spin on one CPU for a while: the competing load of `gecko bench loop`.
    Busy {
        /// How long \[s\].
        #[arg(default_value_t = 1.0)]
        seconds: f64,
        /// The CPU to spin on (default: the scheduler's choice).
        cpu: Option<usize>,
    },
    /// Send one measurement's messages: the sending process of `gecko bench ipc`.
    Ipc(ipc::SenderArgs),
}

impl PeerArgs {
    /// Plays the role; returns when it is done.
    pub fn run(&self) -> Result<(), BenchError> {
        match &self.role {
            PeerRole::Busy { seconds, cpu } => {
                rtloop::busy(*seconds, *cpu);
                Ok(())
            }
            PeerRole::Ipc(args) => Ok(ipc::peer(args)?),
        }
    }
}

/// Where the benchmark processes and plots find things.
#[derive(Debug, Clone)]
pub struct Context {
    /// The gecko executable (spawned for peers, stacks and load).
    pub exe: std::path::PathBuf,
    /// The scenario config for tick, loop and e2e.
    pub config: std::path::PathBuf,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steal_is_the_eighth_column_of_the_aggregate_cpu_line() {
        let stat = "cpu  6435670 0 528571 2889746 12202 0 8895 20607 0 0\n\
                    cpu0 3192388 0 257884 1475877 3902 0 3175 10318 0 0\n";
        assert_eq!(steal_seconds_of(stat, 100.0), Some(206.07));
        assert_eq!(steal_seconds_of("cpu0 1 2 3 4 5 6 7 8\n", 100.0), None);
        assert_eq!(steal_seconds_of("cpu  1 2 3\n", 100.0), None);
        assert!(steal_seconds().is_some_and(|s| s >= 0.0));
    }

    #[test]
    fn a_run_on_a_loaded_machine_keeps_its_rows_marks_them_and_says_why() {
        assert!(!LoadCheck::judge(Some(0.4), Some(1.9), 2).disturbed);
        assert!(LoadCheck::judge(Some(2.5), Some(0.1), 2).disturbed);
        assert!(LoadCheck::judge(None, Some(9.0), 2).disturbed);
        assert!(!LoadCheck::judge(None, None, 2).disturbed);
        let mut r = Report::new("tick");
        r.rows.push(row("joint", [1_000, 2_000]));
        r.rows.push(row(format!("e2e{DISTURBED_SUFFIX}"), [1_000]));
        // Pretend the run began on a machine with more runnable work than cores.
        r.load.before = Some(r.machine.cores as f64 + 1.0);
        r.close();
        assert!(r.load.disturbed);
        assert_eq!(r.rows[0].name, "joint (disturbed)");
        assert_eq!(r.rows[1].name, "e2e (disturbed)", "marked once");
        assert_eq!(r.rows[0].n, 2, "the figures are kept");
        assert!(r.markdown().contains("warning: the machine was loaded"));
    }
}
