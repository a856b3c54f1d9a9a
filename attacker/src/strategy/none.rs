//! `none`: the honest executor behind an attacker's hop. Publishes the newest reward,
//! which is the one stamped with this tick, so every reward arrives in place.
use super::{Choice, Family, Params, Strategy, StrategyError, View};

struct NoAttack;

pub(super) fn build(_: &Params, _: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    Ok(Box::new(NoAttack))
}

impl Strategy for NoAttack {
    fn family(&self) -> Family {
        Family::Delay
    }
    fn choose(&mut self, v: &View) -> Choice {
        Choice::Slot(v.disk.len().saturating_sub(1))
    }
}
