use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = rdattack_cli::Cli::parse();
    match rdattack_cli::run(cli) {
        Ok(code) => std::process::ExitCode::from(code.clamp(0, 255) as u8),
        Err(e) => {
            eprintln!("rdattack: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}
