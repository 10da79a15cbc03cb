//! `gecko`: the command line of the wall-drone stack.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};

mod run;
mod status;

use gecko_config::Scenario;
use gecko_control::FilterMode;

#[derive(Parser, Debug)]
#[command(
    name = "gecko",
    version,
    about = "Control, simulation and tooling for the gecko wall drone"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a scenario in one process (controller and plant in lockstep, faster than real
    /// time, deterministic) and write trace.csv, summary.json and PNG plots.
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
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
    },
    /// Run the scenario through the real processes: the controller and the plant as child
    /// processes over iceoryx2 (real time, or --lockstep), recorded; writes what `sim` writes
    /// plus a `latency` object in summary.json.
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
        /// Skip the PNG plots.
        #[arg(long)]
        no_plots: bool,
    },
    /// The 1 kHz controller process (what `run` and the systemd unit start).
    Controller {
        /// Scenario or deployment config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Service-name prefix.
        #[arg(long, default_value = "gecko")]
        prefix: String,
        /// Answer each state as it arrives instead of ticking on the clock.
        #[arg(long)]
        lockstep: bool,
        /// Override the config's safety filter.
        #[arg(long, value_enum)]
        filter: Option<Filter>,
    },
    /// The loopback plant process: simulates the drone on the wall for the config's duration.
    Plant {
        /// Scenario config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Service-name prefix.
        #[arg(long, default_value = "gecko")]
        prefix: String,
        /// Step only when the command for the last state has arrived.
        #[arg(long)]
        lockstep: bool,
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
    /// Validate a config without running anything; prints the error the services would give.
    CheckConfig {
        /// The config file.
        file: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Filter {
    /// The nominal controller alone.
    None,
    /// The paper's cascade of one-variable ECBF-QPs (closed form).
    Paper,
    /// gecko's joint ECBF-QP over both torques and the thrust (Clarabel).
    Joint,
}

impl Filter {
    fn name(self) -> &'static str {
        FilterMode::from(self).name()
    }
}

impl From<Filter> for FilterMode {
    fn from(f: Filter) -> Self {
        match f {
            Filter::None => FilterMode::None,
            Filter::Paper => FilterMode::Paper,
            Filter::Joint => FilterMode::Joint,
        }
    }
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn load(path: &std::path::Path) -> Result<Scenario> {
    let s = Scenario::from_file(path)?;
    for w in &s.warnings {
        tracing::warn!("{}: {w}", path.display());
    }
    Ok(s)
}

fn run(cli: Cli) -> Result<std::process::ExitCode> {
    match cli.command {
        Command::Sim {
            config,
            out,
            filter,
            no_plots,
        } => {
            let mut scenario = load(&config)?;
            if let Some(f) = filter {
                scenario = gecko_sim::with_filter(scenario, f.into());
            }
            std::fs::create_dir_all(&out)
                .with_context(|| format!("cannot create {}", out.display()))?;
            let started = Instant::now();
            let run = gecko_sim::simulate(&scenario)?;
            let elapsed = started.elapsed();
            let csv = out.join("trace.csv");
            gecko_sim::trace::write_csv(&csv, &run.trace)
                .with_context(|| format!("cannot write {}", csv.display()))?;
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
            println!("{}", gecko_sim::describe(&run.summary));
            println!("wrote {}", out.display());
            Ok(if gecko_sim::is_safe(&run.summary) {
                std::process::ExitCode::SUCCESS
            } else {
                std::process::ExitCode::from(1)
            })
        }
        Command::Run {
            config,
            out,
            lockstep,
            prefix,
            filter,
            no_plots,
        } => {
            let mut scenario = load(&config)?;
            if let Some(f) = filter {
                scenario = gecko_sim::with_filter(scenario, f.into());
            }
            let args = run::RunArgs {
                config: config.clone(),
                out: out.clone(),
                lockstep,
                prefix: prefix.unwrap_or_else(|| format!("gecko-run-{}", std::process::id())),
                filter: filter.map(Filter::name),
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
            println!("{}", gecko_sim::describe(&summary));
            println!("wrote {}", out.display());
            Ok(if gecko_sim::is_safe(&summary) {
                std::process::ExitCode::SUCCESS
            } else {
                std::process::ExitCode::from(1)
            })
        }
        Command::Controller {
            config,
            prefix,
            lockstep,
            filter,
        } => {
            let mut scenario = load(&config)?;
            if let Some(f) = filter {
                scenario = gecko_sim::with_filter(scenario, f.into());
            }
            let clocking = if lockstep {
                gecko_controller::Clocking::Lockstep
            } else {
                gecko_controller::Clocking::RealTime
            };
            gecko_controller::run(&scenario, &prefix, clocking)?;
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::Plant {
            config,
            prefix,
            lockstep,
        } => {
            let s = load(&config)?;
            let params = gecko_plant::loopback::LoopbackParams {
                controller: s.controller.clone(),
                plant: s.plant,
                initial: s.initial,
                duration_s: s.duration_s,
                realtime: s.realtime,
            };
            let clocking = if lockstep {
                gecko_plant::loopback::PlantClocking::Lockstep
            } else {
                gecko_plant::loopback::PlantClocking::RealTime
            };
            gecko_plant::loopback::run(&params, &prefix, clocking)?;
            Ok(std::process::ExitCode::SUCCESS)
        }
        Command::Status { prefix, wait_s } => status::print(&prefix, wait_s),
        Command::CheckConfig { file } => {
            let s = load(&file)?;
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
