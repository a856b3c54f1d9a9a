use clap::Parser;

fn main() -> std::process::ExitCode {
    common::wait::catch_stop_signals();
    let args = learner::config::Args::parse();
    common::logging::init();
    common::logging::exit("learner", learner::pipeline::run(args))
}
