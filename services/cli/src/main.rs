//! `gecko`: the command line of the wall-drone stack.

// clap shows these doc comments as --help text, where a unit in brackets ("[s]") and a
// placeholder ("<pid>") are meant literally, not as rustdoc links or HTML.
#![allow(rustdoc::broken_intra_doc_links, rustdoc::invalid_html_tags)]

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};

mod hil;
mod record;
mod run;
mod soak;
mod status;
mod sweep;

use gecko_config::Scenario;

#[derive(Parser, Debug)]
#[command(
    name = "gecko",
    version,
    about = "Control, simulation and tooling for the gecko wall drone",
    after_help = "Exit codes: 0 done; 1 `sim` or `run` finished but a barrier broke in the plant's \
                  truth, the drone left the wall or the run diverged (the summary says which); \
                  `replay`: the commands differ from the recorded ones; `record`, `status`: \
                  nothing of that stack was received; 2 bad input, a bad config or an error.\n\
                  Logs go to stderr through tracing (RUST_LOG=debug for more)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a scenario in one process (controller and plant in lockstep, faster than real
    /// time, deterministic) and write trace.csv, run.mcap (state, command, truth; see
    /// docs/record.md), summary.json and PNG plots.
    Sim {
        /// Scenario config (TOML), e.g. configs/paper.toml.
        #[arg(long)]
        config: PathBuf,
        /// Output directory (created if missing).
        #[arg(long, default_value = "out/sim")]
        out: PathBuf,
        /// Override the config's safety filter.
        #[arg(long, value_enum)]
        filter: Option<Filter>,
        /// Override the config's `[planner] enabled`.
        #[arg(long, value_enum)]
        planner: Option<OnOff>,
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
    },
    /// Run the scenario through the real processes: the controller and the plant as child
    /// processes over iceoryx2 (real time, or --lockstep), recorded; writes what `sim` writes
    /// (run.mcap with health too) plus a `latency` object in summary.json.
    Run {
        /// Scenario config (TOML), e.g. configs/paper.toml.
        #[arg(long)]
        config: PathBuf,
        /// Output directory (created if missing).
        #[arg(long, default_value = "out/run")]
        out: PathBuf,
        /// Step the plant only when the command for its last state has arrived
        /// (deterministic, faster than real time).
        #[arg(long)]
        lockstep: bool,
        /// Service-name prefix (default: gecko-run-<pid>, so runs never meet).
        #[arg(long)]
        prefix: Option<String>,
        /// Override the config's safety filter.
        #[arg(long, value_enum)]
        filter: Option<Filter>,
        /// Override the config's `[planner] enabled`.
        #[arg(long, value_enum)]
        planner: Option<OnOff>,
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
    },
    /// Hardware-in-the-loop over MAVLink: gecko-sim-autopilot (the plant behind a MAVLink
    /// link), gecko-bridge and the controller as processes; writes what `run` writes (run.mcap
    /// with link, rig/state and rig/truth too) plus the MAVLink hop's latency and link
    /// counters in summary.json.
    Hil {
        /// Scenario config with a [mavlink] table, e.g. configs/hil-udp.toml.
        #[arg(long)]
        config: PathBuf,
        /// Output directory (created if missing).
        #[arg(long, default_value = "out/hil")]
        out: PathBuf,
        /// Service-name prefix (default: gecko-hil-<pid>, so runs never meet).
        #[arg(long)]
        prefix: Option<String>,
        /// Override the config's safety filter.
        #[arg(long, value_enum)]
        filter: Option<Filter>,
        /// Override the config's `[planner] enabled`.
        #[arg(long, value_enum)]
        planner: Option<OnOff>,
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
        /// (test only) SIGKILL the controller at this simulated time [s].
        #[arg(long, hide = true)]
        kill_controller_at_s: Option<f64>,
        /// (test only) SIGKILL the bridge at this simulated time [s].
        #[arg(long, hide = true)]
        kill_bridge_at_s: Option<f64>,
        /// (test only) SIGSTOP the controller for 1 s at this simulated time [s].
        #[arg(long, hide = true)]
        stop_controller_at_s: Option<f64>,
        /// (test only) SIGSTOP the bridge for 1 s at this simulated time [s].
        #[arg(long, hide = true)]
        stop_bridge_at_s: Option<f64>,
    },
    /// The 1 kHz controller process (what `run` starts; the same as `gecko-controller`).
    Controller(gecko_controller::cli::ControllerArgs),
    /// The loopback plant process: simulates the drone on the wall for the config's duration
    /// (the same as `gecko-plant`).
    Plant(gecko_loopback::cli::PlantArgs),
    /// The real-time stack for M minutes on a looping scenario: resident memory of each
    /// process, deadline misses, watchdog events; exit 1 if memory grows after the warm-up.
    Soak {
        /// How long [min].
        #[arg(long)]
        minutes: f64,
        /// Scenario config (TOML); one pass of the loop is its sim.duration_s.
        #[arg(long, default_value = "configs/paper.toml")]
        config: PathBuf,
        /// Memory is compared from this point on [s] (at most a third of the run).
        #[arg(long, default_value_t = 60.0)]
        warmup_s: f64,
        /// Memory growth allowed after the warm-up [KiB].
        #[arg(long, default_value_t = 1024)]
        max_growth_kib: u64,
        /// Where soak.json goes.
        #[arg(long, default_value = "out/soak")]
        out: PathBuf,
    },
    /// Record a running stack to an MCAP file (every topic under --prefix as a typed JSON
    /// channel: state, command, truth, health, link, rig/state, rig/truth; see
    /// docs/record.md) until SIGINT/SIGTERM or --duration-s; the file is closed cleanly either
    /// way. Exit 1 if nothing was received.
    Record {
        /// Service-name prefix of the stack.
        #[arg(long, default_value = "gecko")]
        prefix: String,
        /// The MCAP file to write (its directory is created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Stop after this long [s] (default: until SIGINT/SIGTERM).
        #[arg(long)]
        duration_s: Option<f64>,
    },
    /// Feed a recording's /state stream (run.mcap of sim, run or hil, or a `gecko record`
    /// file) through the controller built from --config, in lockstep, and compare its
    /// commands with the recorded /command ones; writes DIR/replay.json. A lockstep recording
    /// (sim, run --lockstep) replays identically with the same build and config. Exit 0
    /// identical, 1 the commands differ, 2 bad input.
    Replay {
        /// Scenario config (TOML) the controller is built from.
        #[arg(long)]
        config: PathBuf,
        /// Output directory for replay.json (created if missing).
        #[arg(long, default_value = "out/replay")]
        out: PathBuf,
        /// Override the config's safety filter.
        #[arg(long, value_enum)]
        filter: Option<Filter>,
        /// Override the config's `[planner] enabled`.
        #[arg(long, value_enum)]
        planner: Option<OnOff>,
        /// A command field differing by more than this counts as a difference [SI units].
        #[arg(long, default_value_t = 1e-9)]
        tolerance: f64,
        /// The MCAP recording.
        file: PathBuf,
    },
    /// Print the live health of a running stack.
    Status {
        /// Service-name prefix of the stack.
        #[arg(long, default_value = "gecko")]
        prefix: String,
        /// How long to listen [s].
        #[arg(long, default_value_t = 1.0)]
        wait_s: f64,
    },
    /// Latency benchmarks: percentiles (p50 .. max) over N samples, a table, DIR/<what>.json
    /// and DIR/<what>.png; `all` also writes DIR/report.md.
    Bench {
        /// What to measure.
        #[arg(value_enum)]
        what: BenchWhat,
        /// Samples per measurement (ipc: messages; tick: controller ticks, at most the scenario's).
        #[arg(long, default_value_t = 20_000)]
        n: usize,
        /// Output directory.
        #[arg(long, default_value = "out/bench")]
        out: PathBuf,
        /// ipc: payload sizes of the size sweep [bytes].
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "64,1024,16384,65536,262144,1048576"
        )]
        sizes: Vec<usize>,
        /// loop: seconds per variant (default 60); e2e: seconds of the stack's run per mode
        /// (default 20).
        #[arg(long)]
        seconds: Option<f64>,
        /// Scenario for tick and e2e.
        #[arg(long, default_value = "configs/paper.toml")]
        config: PathBuf,
        /// tick: the scenario whose obstacles beyond `--config`'s fill the rows of the joint
        /// filter against obstacle count (1, 10, 100, 1000 culled; 1000 full).
        #[arg(long, default_value = "configs/facade.toml")]
        facade: PathBuf,
        /// ipc: do not pin sender and receiver to CPUs 1 and 0.
        #[arg(long)]
        no_pin: bool,
    },
    /// (internal) the second process of a benchmark.
    #[command(hide = true)]
    BenchPeer(gecko_bench::PeerArgs),
    /// Randomised safety campaign: N scenarios drawn from ranges (obstacles, friction, pitch,
    /// target shape and speed, start), run in-process in parallel; writes sweep.json (counts,
    /// rates, worst case of each failure and the command that reruns it: `--only SEED`),
    /// scenarios.csv, failures.png and timing.json (threads, wall time). `--shard K/N` runs
    /// one shard of the campaign for another machine; `gecko sweep merge` combines the shards.
    /// Exit 1 if any scenario broke a barrier.
    Sweep(sweep::SweepArgs),
    /// Write a fresh random MAVLink 2 signing key (32 bytes from the kernel's random source,
    /// as 64 hex digits) to PATH, mode 0600; refuses to overwrite an existing file. Give the
    /// same key to the flight controller.
    Keygen {
        /// The key file to create, e.g. /etc/gecko/mavlink.key.
        path: PathBuf,
    },
    /// Validate a config without running anything; prints the error the services would give.
    CheckConfig {
        /// The config file.
        file: PathBuf,
        /// First print every key of every section (type, unit, default, range, meaning) with
        /// the value FILE gives it, after its `extends`.
        #[arg(long)]
        explain: bool,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum BenchWhat {
    /// One-way latency between two processes: iceoryx2 (polling, event) against UDP, Unix
    /// datagram, a crossbeam channel and the atomic floor; then a payload-size sweep.
    Ipc,
    /// One controller tick per filter mode, split into controller, safety filter, publish.
    Tick,
    /// A 1 kHz loop: lateness under default and real-time scheduling, with and without load.
    Loop,
    /// State-to-command latency through the running stack: clocked (pooled over up to 10
    /// starts), state-triggered, and state-triggered pinned as deployed (SCHED_FIFO)
    E2e,
    /// One plan (gecko-planner) over the paper's obstacle, 100 and 1000 (a facade); N plans
    /// per row, at most 200, a row stopping after `--seconds` (default 30).
    Plan,
    /// Everything, and a markdown report.
    All,
}

use gecko_controller::cli::{Filter, OnOff};

fn main() -> std::process::ExitCode {
    gecko_runtime::main_loop::main(|| run(Cli::parse()))
}

/// Prints a finished run's figures and where they went; exit 1 if a barrier broke in the
/// plant's truth, the drone left the wall or the run diverged.
fn report_run(summary: &gecko_sim::Summary, out: &std::path::Path) -> std::process::ExitCode {
    println!("{}", gecko_sim::describe(summary));
    println!("wrote {}", out.display());
    if gecko_sim::is_safe(summary) {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    }
}

fn load(path: &std::path::Path) -> Result<Scenario> {
    let s = Scenario::from_file(path)?;
    for w in &s.warnings {
        tracing::warn!("{}: {w}", path.display());
    }
    Ok(s)
}

/// Loads a config and applies the `--filter` and `--planner` overrides, if any.
fn load_with_filter(
    path: &std::path::Path,
    filter: Option<Filter>,
    planner: Option<OnOff>,
) -> Result<Scenario> {
    let mut s = load(path)?;
    if let Some(f) = filter {
        s = gecko_sim::with_filter(s, f.into());
    }
    if let Some(p) = planner {
        s = gecko_sim::with_planner(s, p == OnOff::On);
    }
    Ok(s)
}

fn run(cli: Cli) -> Result<std::process::ExitCode> {
    match cli.command {
        Command::Sim {
            config,
            out,
            filter,
            planner,
            no_plots,
        } => {
            let scenario = load_with_filter(&config, filter, planner)?;
            std::fs::create_dir_all(&out)
                .with_context(|| format!("cannot create {}", out.display()))?;
            let started = Instant::now();
            let run = gecko_sim::simulate(&scenario)?;
            let elapsed = started.elapsed();
            let csv = out.join("trace.csv");
            gecko_sim::trace::write_csv(&csv, &run.trace)
                .with_context(|| format!("cannot write {}", csv.display()))?;
            let mcap = out.join("run.mcap");
            gecko_record::sim::write_sim(
                &mcap,
                &run.trace,
                scenario.controller.dt_s,
                &scenario.name,
            )
            .with_context(|| format!("cannot write {}", mcap.display()))?;
            let json = out.join("summary.json");
            run.summary
                .write_json(&json)
                .with_context(|| format!("cannot write {}", json.display()))?;
            if !no_plots {
                gecko_sim::plot::write_plots(&out, &run.trace, &scenario.controller.obstacles)?;
            }
            println!(
                "{} ({}): simulated in {:.3} s",
                scenario.name,
                config.display(),
                elapsed.as_secs_f64()
            );
            Ok(report_run(&run.summary, &out))
        }
        Command::Run {
            config,
            out,
            lockstep,
            prefix,
            filter,
            planner,
            no_plots,
        } => {
            let scenario = load_with_filter(&config, filter, planner)?;
            gecko_runtime::preflight::check()?;
            let args = run::RunArgs {
                config: config.clone(),
                out: out.clone(),
                lockstep,
                prefix: prefix.unwrap_or_else(|| format!("gecko-run-{}", std::process::id())),
                filter: filter.map(Filter::name),
                planner: planner.map(OnOff::name),
                no_plots,
            };
            let started = Instant::now();
            let rec = run::record(&args, &scenario)?;
            let summary = run::write(&args, &scenario, &rec)?;
            println!(
                "{} ({}, {}): {:.3} s wall, {} states, {} commands",
                scenario.name,
                config.display(),
                if lockstep { "lockstep" } else { "real time" },
                started.elapsed().as_secs_f64(),
                rec.states.len(),
                rec.commands.len()
            );
            Ok(report_run(&summary, &out))
        }
        Command::Hil {
            config,
            out,
            prefix,
            filter,
            planner,
            no_plots,
            kill_controller_at_s,
            kill_bridge_at_s,
            stop_controller_at_s,
            stop_bridge_at_s,
        } => {
            let scenario = load_with_filter(&config, filter, planner)?;
            let args = hil::HilArgs {
                config: config.clone(),
                out: out.clone(),
                prefix: prefix.unwrap_or_else(|| format!("gecko-hil-{}", std::process::id())),
                filter: filter.map(Filter::name),
                planner: planner.map(OnOff::name),
                no_plots,
                kill_controller_at_s,
                kill_bridge_at_s,
                stop_controller_at_s,
                stop_bridge_at_s,
            };
            let started = Instant::now();
            let summary = hil::run(&args, &scenario)?;
            println!(
                "{} ({}, HIL over MAVLink): {:.3} s wall",
                scenario.name,
                config.display(),
                started.elapsed().as_secs_f64(),
            );
            Ok(report_run(&summary, &out))
        }
        Command::Controller(args) => {
            gecko_controller::cli::run(&args)?;
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::Plant(args) => {
            gecko_loopback::cli::run(&args)?;
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::Soak {
            minutes,
            config,
            warmup_s,
            max_growth_kib,
            out,
        } => {
            let scenario = load(&config)?;
            let args = soak::SoakArgs {
                config,
                minutes,
                warmup_s,
                max_growth_kib,
                out,
                prefix: format!("gecko-soak-{}", std::process::id()),
            };
            Ok(if soak::run(&args, &scenario)? {
                std::process::ExitCode::SUCCESS
            } else {
                std::process::ExitCode::from(1)
            })
        }
        Command::Status { prefix, wait_s } => status::print(&prefix, wait_s),
        Command::Record {
            prefix,
            out,
            duration_s,
        } => record::record(&prefix, &out, duration_s),
        Command::Replay {
            config,
            out,
            filter,
            planner,
            tolerance,
            file,
        } => {
            let scenario = load_with_filter(&config, filter, planner)?;
            record::replay(&scenario, &file, &out, tolerance)
        }
        Command::Bench {
            what,
            n,
            out,
            sizes,
            seconds,
            config,
            facade,
            no_pin,
        } => {
            let exe = std::env::current_exe().context("cannot find the gecko executable")?;
            let mut reports = Vec::new();
            let all = what == BenchWhat::All;
            if what == BenchWhat::Ipc || all {
                let opts = gecko_bench::ipc::IpcOptions {
                    n,
                    sizes: sizes.clone(),
                    pin: if no_pin { None } else { Some((1, 0)) },
                };
                let samples = gecko_bench::ipc::run(&opts, &exe)?;
                reports.push(gecko_bench::ipc::report(&opts, samples));
            }
            if what == BenchWhat::Tick || all {
                reports.push(gecko_bench::tick::run(
                    &load(&config)?,
                    Some(&load(&facade)?),
                    n,
                )?);
            }
            if what == BenchWhat::Loop || all {
                reports.push(gecko_bench::rtloop::run(&exe, seconds.unwrap_or(60.0))?);
            }
            if what == BenchWhat::E2e || all {
                load(&config)?;
                reports.push(gecko_bench::e2e::run(
                    &exe,
                    &config,
                    seconds.unwrap_or(20.0),
                )?);
            }
            if what == BenchWhat::Plan || all {
                reports.push(gecko_bench::plan::run(n, seconds.unwrap_or(30.0)));
            }
            let mut md = String::new();
            for r in &mut reports {
                r.close();
                r.write(&out)?;
                let text = r.markdown();
                println!("{text}");
                md.push_str(&text);
                md.push('\n');
            }
            if all {
                let path = out.join("report.md");
                std::fs::write(&path, md)
                    .with_context(|| format!("cannot write {}", path.display()))?;
                println!("wrote {}", path.display());
            }
            println!("wrote {}", out.display());
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::BenchPeer(peer) => {
            peer.run()?;
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::Sweep(args) => sweep::run(args),
        Command::Keygen { path } => {
            gecko_mavlink::keygen(&path)?;
            println!(
                "wrote a fresh signing key to {} (mode 0600)",
                path.display()
            );
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::CheckConfig { file, explain } => {
            if explain {
                print!("{}", gecko_config::explain(&file)?);
            }
            let s = load(&file)?;
            if let Some(m) = &s.mavlink {
                // What gecko-bridge checks before it opens its link: the key file, the baud budget.
                gecko_bridge::preflight(&s)?;
                println!(
                    "{}: [mavlink] ok (bridge link {}, {})",
                    file.display(),
                    m.bridge_link,
                    if m.signing_key_file.is_some() {
                        "signed"
                    } else {
                        "UNSIGNED (insecure_unsigned = true: anyone on the link can command the drone)"
                    }
                );
            }
            println!(
                "{}: ok (scenario {:?}, filter {}, {} obstacle(s), {} warning(s))",
                file.display(),
                s.name,
                s.controller.filter.mode.name(),
                s.controller.obstacles.len(),
                s.warnings.len()
            );
            Ok(std::process::ExitCode::SUCCESS)
        }
    }
}
