use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = env_server::server::Args::parse();
    common::logging::init();
    common::logging::exit("env-server", env_server::server::run(args))
}
