use clap::Parser;

fn main() -> std::process::ExitCode {
    // Before libtorch starts a thread: they inherit it (common::fpenv).
    common::fpenv::flush_denormals();
    common::wait::catch_stop_signals();
    let args = learner::config::Args::parse();
    common::logging::init();
    common::logging::exit("learner", learner::pipeline::run(args))
}
