//! `gecko-bridge`: the MAVLink bridge process (see the gecko_bridge library).

// clap shows these doc comments as --help text, where a unit in brackets ("[s]") is meant
// literally, not as a rustdoc link.
#![allow(rustdoc::broken_intra_doc_links)]

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "gecko-bridge",
    version,
    about = "MAVLink bridge: gecko's commands to the autopilot as SET_ACTUATOR_CONTROL_TARGET, \
             the autopilot's attitude and position back as gecko's state",
    after_help = "The link, rates, watchdogs and signing key come from the config's [mavlink] \
                  table (see configs/hil-udp.toml). Exit codes: 0 stopped by SIGTERM/SIGINT; \
                  2 bad config, bad key file, a link that cannot carry the rate, or an error.\n\
                  Logs go to stderr through tracing (RUST_LOG=debug for more)."
)]
struct Cli {
    /// Config (TOML) with a [mavlink] table.
    #[arg(long)]
    config: PathBuf,
    /// Service-name prefix of the stack.
    #[arg(long, default_value = "gecko")]
    prefix: String,
}

fn main() -> std::process::ExitCode {
    gecko_runtime::main_loop::main(|| {
        run(Cli::parse())?;
        Ok(std::process::ExitCode::SUCCESS)
    })
}

fn run(cli: Cli) -> Result<()> {
    let scenario = gecko_config::Scenario::from_file(&cli.config)?;
    for w in &scenario.warnings {
        tracing::warn!("{}: {w}", cli.config.display());
    }
    gecko_bridge::run(&scenario, &cli.prefix)?;
    Ok(())
}
