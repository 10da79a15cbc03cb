//! `gecko`: the command line of the wall-drone stack.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};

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
