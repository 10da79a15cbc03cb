//! `gecko sweep`: the randomised safety campaign (the library is `gecko_sweep`).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use gecko_control::FilterMode;
use gecko_sweep::output::{Invocation, Report};
use gecko_sweep::{Ranges, Record};

use crate::{Filter, OnOff};

/// The arguments of `gecko sweep`.
#[derive(clap::Args, Debug)]
pub struct SweepArgs {
    /// Base scenario config (TOML): everything the ranges do not draw comes from it.
    #[arg(long)]
    config: PathBuf,
    /// Number of scenarios.
    #[arg(long, default_value_t = 1000)]
    n: usize,
    /// The sweep's seed: scenario i gets its own seed from (seed, i).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Ranges to draw from (TOML); default: the built-in configs/sweep-ranges.toml.
    #[arg(long)]
    ranges: Option<PathBuf>,
    /// Safety filter for every scenario.
    #[arg(long, value_enum, default_value = "joint")]
    filter: Filter,
    /// Override the base config's `[planner] enabled` for every scenario.
    #[arg(long, value_enum)]
    planner: Option<OnOff>,
    /// Output directory (created if missing).
    #[arg(long, default_value = "out/sweep")]
    out: PathBuf,
    /// Rerun the one scenario with this seed (a scenario seed from scenarios.csv or
    /// sweep.json, not the sweep's --seed); also writes its trace.csv, summary.json and plots.
    #[arg(long)]
    only: Option<u64>,
    /// Worker threads (default: std::thread::available_parallelism).
    #[arg(long)]
    threads: Option<usize>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
}

/// Runs the sweep (or one scenario of it); exit 1 if any scenario broke a barrier in the
/// plant's truth, left the wall or diverged.
pub fn run(args: SweepArgs) -> Result<std::process::ExitCode> {
    let mut base = crate::load(&args.config)?;
    if let Some(p) = args.planner {
        base = gecko_sim::with_planner(base, p == OnOff::On);
    }
    let ranges = match &args.ranges {
        Some(p) => Ranges::from_file(p)?,
        None => Ranges::defaults()?,
    };
    let mode = FilterMode::from(args.filter);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    // A rerun's own command names the sweep's directory (the parent of seed-N).
    let how = Invocation {
        config: args.config.clone(),
        ranges: args.ranges.clone(),
        filter: args.filter.name().to_string(),
        planner: args.planner.map(|p| p.name().to_string()),
        out: match args.only {
            Some(seed) if args.out.ends_with(format!("seed-{seed}")) => args
                .out
                .parent()
                .map(PathBuf::from)
                .unwrap_or_else(|| args.out.clone()),
            _ => args.out.clone(),
        },
    };
    let threads = args
        .threads
        .unwrap_or_else(gecko_sweep::default_threads)
        .max(1);
    let started = Instant::now();
    let records: Vec<Record> = if let Some(seed) = args.only {
        let (rec, scenario, sim) = gecko_sweep::run_traced(&base, &ranges, seed, mode)?;
        let csv = args.out.join("trace.csv");
        gecko_sim::trace::write_csv(&csv, &sim.trace)
            .with_context(|| format!("cannot write {}", csv.display()))?;
        let json = args.out.join("summary.json");
        sim.summary
            .write_json(&json)
            .with_context(|| format!("cannot write {}", json.display()))?;
        if !args.no_plots {
            gecko_sim::plot::write_plots(&args.out, &sim.trace, &scenario.controller.obstacles)?;
        }
        println!("{}", gecko_sim::describe(&sim.summary));
        println!("{}", gecko_sweep::output::CSV_HEADER);
        println!("{}", gecko_sweep::output::csv_row(&rec));
        vec![rec]
    } else {
        anyhow::ensure!(args.n > 0, "--n must be at least 1");
        let seeds = gecko_sweep::seeds(args.seed, args.n);
        let bar = if std::io::stderr().is_terminal() {
            indicatif::ProgressBar::new(args.n as u64)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} scenarios, {elapsed} elapsed, ~{eta} left, {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let (mut failures, mut reached, mut reachable) = (0usize, 0usize, 0usize);
        tracing::info!(
            n = args.n,
            seed = args.seed,
            threads,
            filter = args.filter.name(),
            planner = base.controller.planner.enabled,
            "sweep started"
        );
        let records = gecko_sweep::run_all(&base, &ranges, &seeds, mode, threads, &mut |r| {
            failures += usize::from(r.outcome.class.is_safety_failure());
            reached += usize::from(r.outcome.reached);
            reachable += usize::from(!r.outcome.unreachable);
            bar.set_message(format!(
                "{failures} safety failure(s), reached {reached} / {reachable} reachable"
            ));
            bar.inc(1);
        })?;
        bar.finish_and_clear();
        records
    };
    let elapsed = started.elapsed().as_secs_f64();
    let seed = if args.only.is_some() {
        None
    } else {
        Some(args.seed)
    };
    let report = Report::new(&records, &how, seed, threads, elapsed);
    gecko_sweep::output::write_csv(&args.out.join("scenarios.csv"), &records)?;
    report.write_json(&args.out.join("sweep.json"))?;
    if !args.no_plots {
        let g = &report.reached_of_reachable;
        let title = format!(
            "gecko sweep: {} scenarios, filter {}, planner {}, {} safety failure(s), \
             reached {} / {} reachable",
            records.len(),
            args.filter.name(),
            if report.planner { "on" } else { "off" },
            report.safety_failures.len(),
            g.reached,
            g.reachable
        );
        gecko_sweep::plot::write_failures(&args.out.join("failures.png"), &title, &records)?;
    }
    println!(
        "{} ({:.1} s on {threads} thread(s))",
        report.describe(),
        elapsed
    );
    println!("wrote {}", args.out.display());
    Ok(if report.safety_failures.is_empty() {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    })
}
