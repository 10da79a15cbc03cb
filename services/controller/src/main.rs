//! `gecko-controller`: the 1 kHz controller process (what the systemd unit starts).

use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "gecko-controller",
    version,
    about = "The 1 kHz controller process: the newest state in, the filtered command out, over \
             iceoryx2, with its watchdogs and failsafe",
    after_help = "Exit codes: 0 stopped by SIGTERM/SIGINT; 2 bad config, ports that cannot be \
                  opened, or an error.\nLogs go to stderr through tracing (RUST_LOG=debug for \
                  more)."
)]
struct Cli {
    #[command(flatten)]
    args: gecko_controller::cli::ControllerArgs,
}

fn main() -> std::process::ExitCode {
    gecko_runtime::main_loop::main(|| {
        gecko_controller::cli::run(&Cli::parse().args)?;
        Ok(std::process::ExitCode::SUCCESS)
    })
}
