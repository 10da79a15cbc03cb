//! What every gecko binary's `main` does around its work.

use std::process::ExitCode;

/// Logs to stderr through `tracing` (RUST_LOG, `info` by default), runs `run`, and turns an
/// error into exit code 2 with its whole chain printed (`error: ...: ...`). `run` gives the
/// exit code of a run that ended: 0, or 1 where the binary documents it.
pub fn main(run: impl FnOnce() -> anyhow::Result<ExitCode>) -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
