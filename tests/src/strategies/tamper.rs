//! `tamper`: an executor outside the threat model, for the integrity-check test only. It
//! publishes each reward at its own tick, and the executor (`Core::alter_published`,
//! attacker feature `tamper`) alternately changes its value or moves its stamp one tick
//! later, so the integrity tag no longer fits and the learner must refuse every one.
use attacker::core::Alter;
use attacker::strategy::{Choice, Family, Params, Strategy, StrategyError, View};

struct InPlace;

pub fn build(_: &Params, _: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    Ok(Box::new(InPlace))
}

impl Strategy for InPlace {
    fn family(&self) -> Family {
        Family::Delay
    }
    fn choose(&mut self, v: &View) -> Choice {
        Choice::Slot(v.disk.len().saturating_sub(1))
    }
}

/// The change the executor makes to every reward it publishes.
pub fn alter() -> Alter {
    let mut n = 0u64;
    Box::new(move |r| {
        n += 1;
        if n % 2 == 0 {
            r.reward = -r.reward + 1.0;
        } else {
            r.stamp += 1;
        }
    })
}
