//! One way for every binary to start its log and end its process.

use std::io::IsTerminal;
use std::process::ExitCode;

/// Logs to stderr at `RUST_LOG` (default `info`), in colour only on a terminal, so logs
/// kept in files and read by tests hold plain text.
pub fn init() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

/// The exit of a binary named `who`: 0, or 1 with its error chain on stderr.
pub fn exit(who: &str, r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{who}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
