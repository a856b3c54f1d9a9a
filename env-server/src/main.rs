use clap::Parser;

fn main() -> std::process::ExitCode {
    common::wait::catch_stop_signals();
    let args = env_server::server::Args::parse();
    common::logging::init();
    common::logging::exit("env-server", env_server::server::run(args))
}
