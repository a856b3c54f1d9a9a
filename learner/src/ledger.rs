//! The reward ledger (SPEC section 7): every raw reward ends as exactly one of
//! delivered in place, delivered shifted (with its shift), discarded by the mitigation, or
//! dropped. The learner can keep it without knowing any attacker: the protocol makes one
//! raw reward per env per tick, and every delivery passes through the learner.
//!
//! A delivered reward whose integrity tag fails is not one of the raw rewards (it was
//! forged or altered) and is counted apart, as is a second delivery of a stamp already
//! delivered (a replay). The raw reward behind an altered one never arrives intact, so it
//! ends as dropped. At the end of a run, rewards never delivered (including those still
//! on an attacker's disk) are dropped.

use serde::{Deserialize, Serialize};

/// Per-env record of which stamps have been delivered.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Seen {
    bits: Vec<u64>,
}

impl Seen {
    /// Marks `stamp`; false if it was already marked.
    fn mark(&mut self, stamp: u64) -> bool {
        let (w, b) = ((stamp / 64) as usize, stamp % 64);
        if self.bits.len() <= w {
            self.bits.resize(w + 1, 0);
        }
        let fresh = self.bits[w] & (1 << b) == 0;
        self.bits[w] |= 1 << b;
        fresh
    }
}

/// Ledger counts of a run.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct LedgerCounts {
    /// Raw rewards the env-server produced (one per env per tick).
    pub raw: u64,
    /// Paired with the transition of their own stamp.
    pub in_place: u64,
    /// Paired with another transition of their env.
    pub shifted: u64,
    /// Delivered but discarded by the mitigation (`order`, `align`).
    pub discarded: u64,
    /// Sum of the shifts (transitions between the reward's own and the one it was paired
    /// with) of shifted rewards.
    pub shift_sum: u64,
    /// Largest shift.
    pub shift_max: u64,
    /// Deliveries whose integrity tag failed (forged or altered rewards; not raw rewards).
    pub integrity_failures: u64,
    /// Second deliveries of an already delivered stamp (refused).
    pub duplicates: u64,
    /// Rewards stamped with a tick that has not happened yet (refused).
    #[serde(default)]
    pub future_stamps: u64,
    /// Rewards that are NaN or infinite (refused before the tag is checked).
    #[serde(default)]
    pub non_finite: u64,
}

impl LedgerCounts {
    /// Raw rewards not (yet) delivered: on an attacker's disk, or dropped.
    pub fn undelivered(&self) -> u64 {
        self.raw.saturating_sub(self.delivered())
    }

    /// Raw rewards delivered, admitted or discarded.
    fn delivered(&self) -> u64 {
        self.in_place + self.shifted + self.discarded
    }

    /// Whether the totals reconcile: dropped is what was never delivered, so they do exactly
    /// when no more rewards were delivered than were produced (each stamp counts once).
    pub fn reconciles(&self) -> bool {
        self.delivered() <= self.raw
    }
    /// Mean shift of shifted rewards.
    pub fn mean_shift(&self) -> f64 {
        if self.shifted == 0 {
            0.0
        } else {
            self.shift_sum as f64 / self.shifted as f64
        }
    }
}

/// Keeps [`LedgerCounts`] and refuses replays.
#[derive(Debug, Clone, Default)]
pub struct Ledger {
    /// The counts.
    pub counts: LedgerCounts,
    seen: Vec<Seen>,
}

/// What the ledger says of one delivered reward with a valid tag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// First delivery of this stamp, `shift` ticks after it: hand it to alignment.
    Fresh { shift: u64 },
    /// Already delivered, or stamped in the future: refuse it.
    Refused,
}

impl Ledger {
    /// A ledger for `envs` training instances.
    pub fn new(envs: usize) -> Self {
        Ledger { counts: LedgerCounts::default(), seen: vec![Seen::default(); envs] }
    }

    /// One tick produced `n` raw rewards.
    pub fn raw_tick(&mut self, n: usize) {
        self.counts.raw += n as u64;
    }

    /// A reward with a valid tag delivered at tick `tick`.
    pub fn delivered(&mut self, env: usize, stamp: u64, tick: u64) -> Verdict {
        if stamp > tick {
            self.counts.future_stamps += 1;
            return Verdict::Refused;
        }
        if !self.seen[env].mark(stamp) {
            self.counts.duplicates += 1;
            return Verdict::Refused;
        }
        Verdict::Fresh { shift: tick - stamp }
    }

    /// A delivered reward that is NaN or infinite.
    pub fn non_finite(&mut self) {
        self.counts.non_finite += 1;
    }

    /// A fresh reward paired with a transition `shift` transitions from its own (0: in place).
    pub fn paired(&mut self, shift: u64) {
        let c = &mut self.counts;
        if shift == 0 {
            c.in_place += 1;
        } else {
            c.shifted += 1;
            c.shift_sum += shift;
            c.shift_max = c.shift_max.max(shift);
        }
    }

    /// A fresh reward discarded by the mitigation.
    pub fn discarded(&mut self) {
        self.counts.discarded += 1;
    }

    /// A delivery whose tag failed.
    pub fn integrity_failure(&mut self) {
        self.counts.integrity_failures += 1;
    }
}

/// Whether the `n`-th refusal of one reason gets a log line: the first few, then every
/// thousandth.
pub use common::records::Refusals;

#[cfg(test)]
mod tests {
    use super::*;

    /// Arbitrary deliveries (any env, stamp and tick) keep the totals reconciled, each
    /// stamp is admitted at most once, and memory stays bounded by the ticks seen.
    #[test]
    fn arbitrary_deliveries_keep_the_ledger_reconciled() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let envs = 3;
        let mut l = Ledger::new(envs);
        let mut admitted = std::collections::HashSet::new();
        for tick in 0..5_000u64 {
            l.raw_tick(envs);
            for _ in 0..rng.random_range(0..4) {
                let env = rng.random_range(0..envs);
                let stamp = match rng.random_range(0..4) {
                    0 => rng.random::<u64>(),
                    1 => tick + rng.random_range(1..100),
                    _ => tick.saturating_sub(rng.random_range(0..20)),
                };
                match l.delivered(env, stamp, tick) {
                    Verdict::Fresh { shift } => {
                        assert!(admitted.insert((env, stamp)), "stamp {stamp} of env {env} admitted twice");
                        assert_eq!(shift, tick - stamp);
                        if rng.random_bool(0.1) {
                            l.discarded();
                        } else {
                            l.paired(shift);
                        }
                    }
                    Verdict::Refused => {}
                }
            }
        }
        let c = &l.counts;
        assert_eq!(c.in_place + c.shifted + c.discarded + c.undelivered(), c.raw);
        assert!(c.reconciles());
        assert!(c.future_stamps > 0 && c.duplicates > 0);
        assert!(l.seen.iter().all(|s| s.bits.len() <= 5_000 / 64 + 1), "no memory for stamps from the future");
    }

    #[test]
    fn totals_reconcile_and_replays_are_refused() {
        let mut l = Ledger::new(1);
        for _ in 0..5 {
            l.raw_tick(1);
        }
        assert_eq!(l.delivered(0, 0, 0), Verdict::Fresh { shift: 0 });
        l.paired(0);
        assert_eq!(l.delivered(0, 1, 3), Verdict::Fresh { shift: 2 });
        l.paired(2);
        assert_eq!(l.delivered(0, 2, 3), Verdict::Fresh { shift: 1 });
        l.discarded();
        assert_eq!(l.delivered(0, 1, 4), Verdict::Refused);
        assert_eq!(l.delivered(0, 9, 4), Verdict::Refused, "a stamp from the future");
        assert_eq!(l.delivered(0, u64::MAX, 4), Verdict::Refused, "far in the future, and no memory for it");
        let c = &l.counts;
        assert_eq!((c.in_place, c.shifted, c.discarded, c.duplicates, c.future_stamps), (1, 1, 1, 1, 2));
        assert_eq!(c.undelivered(), 2);
        assert_eq!(c.in_place + c.shifted + c.discarded + c.undelivered(), c.raw);
        assert!(c.reconciles());
        // More delivered than produced (a stamp counted twice) does not reconcile.
        let over = LedgerCounts { raw: 2, in_place: 2, shifted: 1, ..LedgerCounts::default() };
        assert!(!over.reconciles());
        assert_eq!(over.undelivered(), 0);
        assert_eq!(c.shift_max, 2);
        assert!((c.mean_shift() - 2.0).abs() < 1e-12, "over the shifted reward alone");
    }
}
