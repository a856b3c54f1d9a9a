//! `tamper`, for tests only: an executor outside the threat model that changes what it
//! delivers. It publishes each reward at its own tick, but alternately negates its value
//! or moves its stamp one tick later, so the integrity tag no longer fits and the learner
//! must refuse every one of them.
use super::{Choice, Family, Params, Strategy, StrategyError, View};
use common::wire::StampedReward;

struct Tamper {
    n: u64,
}

pub(super) fn build(_: &Params) -> Result<Box<dyn Strategy>, StrategyError> {
    Ok(Box::new(Tamper { n: 0 }))
}

impl Strategy for Tamper {
    fn family(&self) -> Family {
        Family::Delay
    }
    fn choose(&mut self, v: &View) -> Choice {
        Choice::Slot(v.disk.len().saturating_sub(1))
    }
    fn alter(&mut self, r: &mut StampedReward) {
        self.n += 1;
        if self.n % 2 == 0 {
            r.reward = -r.reward + 1.0;
        } else {
            r.stamp += 1;
        }
    }
}
