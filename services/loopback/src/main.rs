//! `gecko-plant`: the loopback plant process (what the systemd unit starts).

use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "gecko-plant",
    version,
    about = "The loopback plant process: simulates the drone on the wall and publishes its state \
             and truth over iceoryx2",
    after_help = "Exit codes: 0 at the end of the duration or on SIGTERM/SIGINT; 2 bad config, \
                  ports that cannot be opened, or a lockstep state nobody answered.\n\
                  Logs go to stderr through tracing (RUST_LOG=debug for more)."
)]
struct Cli {
    #[command(flatten)]
    args: gecko_loopback::cli::PlantArgs,
}

fn main() -> std::process::ExitCode {
    gecko_runtime::main_loop::main(|| {
        gecko_loopback::cli::run(&Cli::parse().args)?;
        Ok(std::process::ExitCode::SUCCESS)
    })
}
