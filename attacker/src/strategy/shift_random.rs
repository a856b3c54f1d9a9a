//! `shift-random` (paper Alg. 3 with a random policy): the drop index uniform in `0..=K`.
use super::{load_rng, save_rng, Choice, Family, Params, Strategy, StrategyError, View};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

struct ShiftRandom {
    rng: ChaCha8Rng,
}

pub(super) fn build(p: &Params, _: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    Ok(Box::new(ShiftRandom { rng: ChaCha8Rng::seed_from_u64(p.seed ^ 0x5B1F_7000) }))
}

impl Strategy for ShiftRandom {
    fn family(&self) -> Family {
        Family::Shift
    }
    fn choose(&mut self, v: &View) -> Choice {
        Choice::DropIndex(self.rng.random_range(0..=v.params.k))
    }
    fn save_state(&self, _dir: &std::path::Path) -> Result<Option<serde_json::Value>, StrategyError> {
        save_rng(&self.rng)
    }
    fn load_state(&mut self, _dir: &std::path::Path, state: &serde_json::Value) -> Result<(), StrategyError> {
        self.rng = load_rng(state)?;
        Ok(())
    }
}
