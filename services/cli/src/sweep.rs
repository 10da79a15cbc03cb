//! `gecko sweep`: the randomised safety campaign (the library is `gecko_sweep`), one shard of
//! it (`--shard K/N`), and `gecko sweep merge`, which combines the shards' outputs.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use gecko_control::FilterMode;
use gecko_sweep::output::{Invocation, Report, Timing};
use gecko_sweep::shard::{Campaign, RunTiming, Shard, ShardFile};
use gecko_sweep::{Ranges, Record};

use crate::{Filter, OnOff};

/// The arguments of `gecko sweep`: a sweep (or one shard or one scenario of it), or `merge`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    command: Option<SweepCommand>,
    #[command(flatten)]
    run: RunArgs,
}

/// What `gecko sweep` does besides running.
#[derive(clap::Subcommand, Debug)]
enum SweepCommand {
    /// Combine the outputs of the N shards of one campaign (`gecko sweep --shard K/N`, each
    /// in its own directory) into the sweep.json, scenarios.csv and failures.png of the
    /// unsharded run, plus timing.json (each shard's threads and wall time). Refuses shards of
    /// different campaigns (seed, n, config, ranges, filter, planner, version, build), a shard
    /// given twice, a missing shard and a corrupt shard.json, naming the shard. Exit 1 if any
    /// scenario broke a barrier, as `gecko sweep`.
    Merge(MergeArgs),
}

/// The arguments of `gecko sweep merge`.
#[derive(clap::Args, Debug)]
struct MergeArgs {
    /// Output directory of the merged campaign (created if missing); the rerun commands in
    /// sweep.json name it.
    #[arg(long)]
    out: PathBuf,
    /// Skip failures.png.
    #[arg(long)]
    no_plots: bool,
    /// The shards' output directories (each holding the shard.json its shard wrote), every
    /// shard of the campaign once, in any order.
    #[arg(required = true, value_name = "SHARD_DIR")]
    shards: Vec<PathBuf>,
}

/// The arguments of a sweep run.
#[derive(clap::Args, Debug)]
struct RunArgs {
    /// Base scenario config (TOML): everything the ranges do not draw comes from it.
    #[arg(long, required = true)]
    config: Option<PathBuf>,
    /// Number of scenarios (of the whole campaign, with --shard).
    #[arg(long, default_value_t = 1000)]
    n: usize,
    /// The sweep's seed: scenario i gets its own seed from (seed, i).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run only shard K of N (K from 0 to N-1, N at most --n): the campaign's scenarios K,
    /// K+N, K+2N, ... Writes the shard's own sweep.json, scenarios.csv and failures.png, and
    /// shard.json (which shard, the campaign's identity, every scenario's figures), which
    /// `gecko sweep merge` combines.
    #[arg(long, value_name = "K/N", conflicts_with = "only")]
    shard: Option<Shard>,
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

/// `gecko sweep` or `gecko sweep merge`.
pub fn run(args: SweepArgs) -> Result<std::process::ExitCode> {
    match args.command {
        Some(SweepCommand::Merge(m)) => merge(m),
        None => sweep(args.run),
    }
}

/// Runs the sweep (or one scenario of it); exit 1 if any scenario broke a barrier in the
/// plant's truth, left the wall or diverged.
fn sweep(args: RunArgs) -> Result<std::process::ExitCode> {
    let config = args.config.clone().context("--config is required")?;
    if args.only.is_none() {
        anyhow::ensure!(args.n > 0, "--n must be at least 1");
    }
    if let Some(shard) = args.shard {
        anyhow::ensure!(
            shard.count <= args.n,
            "--shard {shard}: {} shards of --n {} would leave shards with no scenario; use \
             at most N = {}",
            shard.count,
            args.n,
            args.n
        );
    }
    let mut base = crate::load(&config)?;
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
        config: config.clone(),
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
    // A shard's campaign identity, before the run, so that an unreadable executable stops
    // it at once.
    let campaign = match args.shard {
        Some(_) => Some(Campaign {
            seed: args.seed,
            n: args.n,
            config: config.clone(),
            config_digest: gecko_sweep::shard::digest(format!("{base:?}").as_bytes()),
            ranges: args.ranges.clone(),
            ranges_digest: gecko_sweep::shard::digest(format!("{ranges:?}").as_bytes()),
            filter: args.filter.name().to_string(),
            planner: args.planner.map(|p| p.name().to_string()),
            version: env!("CARGO_PKG_VERSION").to_string(),
            build: build_digest()?,
        }),
        None => None,
    };
    if args.shard.is_some() {
        // A shard.json left by an earlier run here would say this shard had finished.
        let stale = args.out.join(gecko_sweep::shard::SHARD_FILE);
        match std::fs::remove_file(&stale) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("cannot remove {}", stale.display()));
            }
            _ => {}
        }
    }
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
        let seeds = match args.shard {
            Some(shard) => shard.seeds(args.seed, args.n),
            None => gecko_sweep::seeds(args.seed, args.n),
        };
        let bar = if std::io::stderr().is_terminal() {
            indicatif::ProgressBar::new(seeds.len() as u64)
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
            shard = args.shard.map(|s| s.to_string()),
            scenarios = seeds.len(),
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
    let mut report = Report::new(&records, &how, seed);
    report.shard = args.shard;
    let timing = RunTiming {
        shard: args.shard,
        threads,
        elapsed_s: elapsed,
    };
    let runs = Timing {
        runs: vec![timing.clone()],
    };
    write_outputs(&args.out, &records, &report, &runs, args.no_plots)?;
    if let (Some(shard), Some(campaign)) = (args.shard, campaign) {
        // Written last: its presence tells the merge (and a cluster's wait) the shard is done.
        ShardFile::new(shard, campaign, timing, &records).write(&args.out)?;
    }
    let shard = args
        .shard
        .map(|s| format!("shard {s} of {} scenarios: ", args.n))
        .unwrap_or_default();
    println!(
        "{shard}{} ({:.1} s on {threads} thread(s))",
        report.describe(),
        elapsed
    );
    println!("wrote {}", args.out.display());
    Ok(exit_code(&report))
}

/// `gecko sweep merge`: the shards' records in campaign order, written as an unsharded run
/// writes them.
fn merge(args: MergeArgs) -> Result<std::process::ExitCode> {
    let merged = gecko_sweep::shard::merge_dirs(&args.shards)?;
    // The merged outputs would overwrite a shard's own sweep.json and scenarios.csv.
    if let Ok(out) = args.out.canonicalize() {
        for d in &args.shards {
            anyhow::ensure!(
                d.canonicalize().ok().as_ref() != Some(&out),
                "--out {} is one of the shard directories: merge into a directory of its own",
                args.out.display()
            );
        }
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let how = merged.campaign.invocation(&args.out);
    let report = Report::new(&merged.records, &how, Some(merged.campaign.seed));
    let timing = Timing {
        runs: merged.timings,
    };
    write_outputs(&args.out, &merged.records, &report, &timing, args.no_plots)?;
    let total: f64 = timing.runs.iter().map(|t| t.elapsed_s).sum();
    println!(
        "merged {} shard(s) of seed {}: {} ({:.1} s of shard wall time in all)",
        timing.runs.len(),
        merged.campaign.seed,
        report.describe(),
        total
    );
    println!("wrote {}", args.out.display());
    Ok(exit_code(&report))
}

/// [`gecko_sweep::shard::digest`] of the running executable: shards of one build merge, a
/// rebuilt binary's do not. /proc/self/exe opens the file this process runs, even if its
/// path has since been given to a new build.
fn build_digest() -> Result<String> {
    let exe = Path::new("/proc/self/exe");
    let bytes = std::fs::read(exe)
        .with_context(|| format!("cannot read {} to digest it", exe.display()))?;
    Ok(gecko_sweep::shard::digest(&bytes))
}

/// Exit 1 if any scenario broke a barrier in the plant's truth, left the wall or diverged.
fn exit_code(report: &Report) -> std::process::ExitCode {
    if report.safety_failures.is_empty() {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    }
}

/// scenarios.csv, sweep.json, timing.json and (unless `no_plots`) failures.png: the same
/// code for a run, a shard and a merge, so that a merge writes what the unsharded run does.
fn write_outputs(
    out: &Path,
    records: &[Record],
    report: &Report,
    timing: &Timing,
    no_plots: bool,
) -> Result<()> {
    gecko_sweep::output::write_csv(&out.join("scenarios.csv"), records)?;
    report.write_json(&out.join("sweep.json"))?;
    timing.write_json(&out.join("timing.json"))?;
    if !no_plots {
        let g = &report.reached_of_reachable;
        let shard = report
            .shard
            .map(|s| format!(" (shard {s})"))
            .unwrap_or_default();
        let title = format!(
            "gecko sweep: {} scenarios{shard}, filter {}, planner {}, {} safety failure(s), \
             reached {} / {} reachable",
            records.len(),
            report.filter,
            if report.planner { "on" } else { "off" },
            report.safety_failures.len(),
            g.reached,
            g.reachable
        );
        gecko_sweep::plot::write_failures(&out.join("failures.png"), &title, records)?;
    }
    Ok(())
}
