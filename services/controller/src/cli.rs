//! The controller process's command line, shared by `gecko-controller` and `gecko controller`.

use std::path::PathBuf;

use gecko_control::FilterMode;
use gecko_runtime::executor::Clocking;

/// A safety filter, as chosen on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Filter {
    /// The nominal controller alone.
    None,
    /// The paper's cascade of one-variable ECBF-QPs (closed form).
    Paper,
    /// gecko's joint ECBF-QP over both torques and the thrust (Clarabel).
    Joint,
}

impl Filter {
    /// The filter's name, as in the config.
    pub fn name(self) -> &'static str {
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

/// What a real-time controller ticks on, as chosen on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Trigger {
    /// Each new state, as soon as it arrives (a period without one: the watchdog update).
    State,
    /// Its own clock, one tick per period with the newest state.
    Clock,
}

impl Trigger {
    /// "state" or "clock", as in the config.
    pub fn name(self) -> &'static str {
        match self {
            Trigger::State => "state",
            Trigger::Clock => "clock",
        }
    }
}

/// On or off, as chosen on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OnOff {
    /// Enabled.
    On,
    /// Disabled.
    Off,
}

impl OnOff {
    /// "on" or "off".
    pub fn name(self) -> &'static str {
        match self {
            OnOff::On => "on",
            OnOff::Off => "off",
        }
    }
}

/// The 1 kHz controller process (what `gecko run` and the systemd unit start).
#[derive(clap::Args, Debug, Clone)]
pub struct ControllerArgs {
    /// Scenario or deployment config (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Service-name prefix.
    #[arg(long, default_value = "gecko")]
    pub prefix: String,
    /// Answer each state as it arrives instead of ticking on the clock.
    #[arg(long)]
    pub lockstep: bool,
    /// Real time: override the config's `[realtime] trigger` (tick on each new state, or on
    /// the clock).
    #[arg(long, value_enum)]
    pub trigger: Option<Trigger>,
    /// Override the config's safety filter.
    #[arg(long, value_enum)]
    pub filter: Option<Filter>,
    /// Override the config's `[planner] enabled`.
    #[arg(long, value_enum)]
    pub planner: Option<OnOff>,
    /// (test only) hang the loop after this many ticks.
    #[arg(long, hide = true)]
    pub fault_hang_after_ticks: Option<u64>,
}

/// Loads the config, applies the overrides and runs the controller until SIGTERM/SIGINT.
pub fn run(args: &ControllerArgs) -> anyhow::Result<crate::Counters> {
    let mut s = gecko_config::Scenario::from_file(&args.config)?;
    for w in &s.warnings {
        tracing::warn!("{}: {w}", args.config.display());
    }
    if let Some(f) = args.filter {
        s.controller.filter.mode = f.into();
    }
    if let Some(p) = args.planner {
        s.controller.planner.enabled = p == OnOff::On;
    }
    if let Some(t) = args.trigger {
        s.realtime.state_triggered = t == Trigger::State;
    }
    let clocking = if args.lockstep {
        Clocking::Lockstep
    } else {
        crate::real_time_clocking(&s)
    };
    let faults = crate::Faults {
        hang_after_ticks: args.fault_hang_after_ticks,
    };
    Ok(crate::run_with_faults(&s, &args.prefix, clocking, faults)?)
}
