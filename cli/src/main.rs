use clap::Parser;

fn main() -> std::process::ExitCode {
    // The bench's train-step table trains in this process (common::fpenv).
    common::fpenv::flush_denormals();
    let cli = rdattack_cli::Cli::parse();
    match rdattack_cli::run(cli) {
        Ok(code) => std::process::ExitCode::from(code.clamp(0, 255) as u8),
        Err(e) => {
            eprintln!("rdattack: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
