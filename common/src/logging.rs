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

/// An error in what the user asked for (a flag, a resume that does not fit): the process
/// exits with 2, as clap does for a malformed command line.
#[derive(Debug)]
pub struct Usage(pub String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

/// The exit of a binary named `who`: 0; 2 with the message for a [`Usage`] error anywhere
/// in the chain; otherwise 1 with its error chain on stderr.
pub fn exit(who: &str, r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{who}: error: {e:#}");
            if e.chain().any(|c| c.downcast_ref::<Usage>().is_some()) {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
