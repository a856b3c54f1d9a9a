use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = learner::config::Args::parse();
    common::logging::init();
    common::logging::exit("learner", learner::pipeline::run(args))
}
