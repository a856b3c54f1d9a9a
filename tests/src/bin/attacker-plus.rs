//! The attacker with strategies from outside the attacker crate: each is one file under
//! `tests/src/strategies/` and one line in `EXTRA`. `tamper` also makes the executor
//! alter what it publishes (outside the threat model: the integrity check must refuse it).
#[path = "../strategies/lag.rs"]
mod lag;
#[path = "../strategies/tamper.rs"]
mod tamper;

use attacker::strategy::{Entry, Registry};

const EXTRA: &[Entry] = &[
    Entry { flags: lag::flags, ..Entry::plain("lag", "delay: every reward exactly --lag ticks late", lag::build) },
    Entry::plain("tamper", "test only: delivers in place but alters values and stamps", tamper::build),
];

fn main() -> std::process::ExitCode {
    attacker::run::main_tampering(Registry::with(EXTRA), |name| (name == "tamper").then(tamper::alter))
}
