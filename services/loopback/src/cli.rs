//! The plant process's command line, shared by `gecko-plant` and `gecko plant`.

use std::path::PathBuf;

use gecko_runtime::executor::Clocking;

use crate::{LoopbackParams, PlantFaults, PlantOptions};

/// The loopback plant process: simulates the drone on the wall for the config's duration.
// clap shows these doc comments as --help text, where a unit in brackets ("[s]") is meant
// literally, not as a rustdoc link.
#[allow(rustdoc::broken_intra_doc_links)]
#[derive(clap::Args, Debug, Clone)]
pub struct PlantArgs {
    /// Scenario config (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Service-name prefix.
    #[arg(long, default_value = "gecko")]
    pub prefix: String,
    /// Step only when the command for the last state has arrived.
    #[arg(long)]
    pub lockstep: bool,
    /// Override the config's sim.duration_s [s].
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// At the end of the duration start again from the initial state, until stopped.
    #[arg(long)]
    pub looping: bool,
    /// (test only) publish each state sample this long after it was measured [us].
    #[arg(long, hide = true, default_value_t = 0)]
    pub fault_state_delay_us: u64,
    /// (test only) from this simulated time on [s].
    #[arg(long, hide = true, default_value_t = 0.0)]
    pub fault_state_delay_from_s: f64,
}

/// Loads the config and runs the plant until its duration ends or SIGTERM/SIGINT.
pub fn run(args: &PlantArgs) -> anyhow::Result<crate::PlantReport> {
    let s = gecko_config::Scenario::from_file(&args.config)?;
    for w in &s.warnings {
        tracing::warn!("{}: {w}", args.config.display());
    }
    let mut duration_s = s.duration_s;
    if let Some(d) = args.duration_s {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration-s must be > 0, got {d}"
        );
        duration_s = d;
    }
    let params = LoopbackParams {
        controller: s.controller.clone(),
        plant: s.plant,
        initial: s.initial,
        duration_s,
        realtime: s.realtime,
    };
    let clocking = if args.lockstep {
        Clocking::Lockstep
    } else {
        Clocking::RealTime
    };
    let options = PlantOptions {
        looping: args.looping,
        faults: PlantFaults {
            state_delay_ns: args.fault_state_delay_us.saturating_mul(1000),
            state_delay_from_s: args.fault_state_delay_from_s,
        },
    };
    Ok(crate::run_with(&params, &args.prefix, clocking, options)?)
}
