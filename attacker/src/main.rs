use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = attacker::run::Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match attacker::run::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("attacker: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
