//! `gecko-sim-autopilot`: the simulated flight controller of a HIL run (see the library).

// clap shows these doc comments as --help text, where a unit in brackets ("[s]") is meant
// literally, not as a rustdoc link.
#![allow(rustdoc::broken_intra_doc_links)]

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "gecko-sim-autopilot",
    version,
    about = "Simulated autopilot for HIL: the plant physics behind a MAVLink link, applying \
             SET_ACTUATOR_CONTROL_TARGET (or following SET_ATTITUDE_TARGET body rates with its \
             rate loop) and streaming attitude and position",
    after_help = "The link, rates, offboard-loss timeout and signing key come from the config's \
                  [mavlink] table (see configs/hil-udp.toml); it runs the scenario for its \
                  sim.duration_s. Exit codes: 0 done; 1 the drone left the wall; 2 bad \
                  config or an error.\nLogs go to stderr through tracing (RUST_LOG=debug for more)."
)]
struct Cli {
    /// Scenario config (TOML) with a [mavlink] table.
    #[arg(long)]
    config: PathBuf,
    /// Service-name prefix of the stack (the rig's topics are under <prefix>/rig).
    #[arg(long, default_value = "gecko")]
    prefix: String,
    /// Write the run's counters and latency percentiles here (JSON).
    #[arg(long)]
    report: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    gecko_runtime::main_loop::main(|| {
        Ok(if run(Cli::parse())? {
            std::process::ExitCode::SUCCESS
        } else {
            std::process::ExitCode::from(1)
        })
    })
}

fn run(cli: Cli) -> Result<bool> {
    let scenario = gecko_config::Scenario::from_file(&cli.config)?;
    for w in &scenario.warnings {
        tracing::warn!("{}: {w}", cli.config.display());
    }
    let report = gecko_sim_autopilot::run(&scenario, &cli.prefix)?;
    if let Some(path) = &cli.report {
        report.write(path)?;
    }
    Ok(!report.detached)
}
