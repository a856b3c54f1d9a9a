//! `lag`: a strategy from outside the attacker crate, with a flag of its own. Every reward
//! is published exactly `--lag` ticks late (at most `delta`), the way `fixed-delay` does
//! with `delta` itself. It is one file plus one registry line in `attacker-plus`.
use attacker::strategy::{Choice, Family, Params, Strategy, StrategyError, View};

/// The strategy's own flags.
#[derive(Debug, Clone, clap::Args)]
pub struct LagArgs {
    /// Ticks each reward is held before it is published.
    #[arg(long, default_value_t = 2)]
    pub lag: u64,
}

struct Lag {
    lag: u64,
}

pub fn flags(c: clap::Command) -> clap::Command {
    <LagArgs as clap::Args>::augment_args(c)
}

pub fn build(p: &Params, m: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    let a = <LagArgs as clap::FromArgMatches>::from_arg_matches(m).map_err(|e| StrategyError::BadParams(e.to_string()))?;
    if a.lag > p.delta {
        return Err(StrategyError::BadParams(format!("--lag {} is beyond --delta {}", a.lag, p.delta)));
    }
    Ok(Box::new(Lag { lag: a.lag }))
}

impl Strategy for Lag {
    fn family(&self) -> Family {
        Family::Delay
    }
    fn choose(&mut self, v: &View) -> Choice {
        match v.disk.iter().position(|h| h.age == self.lag) {
            Some(j) => Choice::Slot(j),
            None => Choice::Slot(usize::MAX),
        }
    }
    fn report(&self) -> Option<serde_json::Value> {
        Some(serde_json::json!({ "lag": self.lag }))
    }
}
