use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = attacker::run::Args::parse();
    common::logging::init();
    common::logging::exit("attacker", attacker::run::run(args))
}
