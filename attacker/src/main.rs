fn main() -> std::process::ExitCode {
    attacker::run::main_with(attacker::strategy::Registry::BUILTIN)
}
