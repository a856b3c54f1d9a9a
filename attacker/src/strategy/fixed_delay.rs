//! `fixed-delay` (paper section 5 baseline): every reward is published exactly `delta`
//! ticks late, i.e. at tick `t` the reward stamped `t - delta`; nothing before tick `delta`.
use super::{Choice, Family, Params, Strategy, StrategyError, View};

struct FixedDelay;

pub(super) fn build(_: &Params, _: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    Ok(Box::new(FixedDelay))
}

impl Strategy for FixedDelay {
    fn family(&self) -> Family {
        Family::Delay
    }
    fn choose(&mut self, v: &View) -> Choice {
        match v.disk.iter().position(|h| h.age == v.params.delta) {
            Some(j) => Choice::Slot(j),
            None => Choice::Slot(usize::MAX),
        }
    }
}
