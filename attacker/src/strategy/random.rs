//! `random` (paper section 5, "random delay" baseline): a slot index uniform in `0..disk`
//! every tick. An empty slot publishes nothing, as in the authors' code, which is what
//! lets the disk fill; otherwise a random choice would always be the current reward.
use super::{load_rng, save_rng, Choice, Family, Params, Strategy, StrategyError, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

struct RandomDelay {
    rng: ChaCha8Rng,
}

pub(super) fn build(p: &Params, _: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    Ok(Box::new(RandomDelay { rng: ChaCha8Rng::seed_from_u64(p.seed ^ 0x0A11_D1E5) }))
}

impl Strategy for RandomDelay {
    fn family(&self) -> Family {
        Family::Delay
    }
    fn choose(&mut self, v: &View) -> Choice {
        Choice::Slot(self.rng.random_range(0..v.params.disk))
    }
    fn save_state(&self, _dir: &std::path::Path) -> Result<Option<serde_json::Value>, StrategyError> {
        save_rng(&self.rng)
    }
    fn load_state(&mut self, _dir: &std::path::Path, state: &serde_json::Value) -> Result<(), StrategyError> {
        self.rng = load_rng(state)?;
        Ok(())
    }
}
