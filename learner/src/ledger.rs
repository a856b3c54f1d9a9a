//! The reward ledger (SPEC section 7): every raw reward ends as exactly one of
//! delivered in place, delivered shifted (with its shift), discarded by the mitigation, or
//! dropped; and a reward lost between the env-server and the learner shows as a total that
//! does not reconcile. Three counts are kept apart, so none is the others' difference:
//!
//! - `raw` is the env-server's own count of the raw rewards it published, carried in every
//!   training observation ([`common::wire::ObsHeader::raw_published`]);
//! - the outcomes are counted by the learner as alignment settles each delivered reward;
//! - dropped rewards are counted from the record of delivered stamps: a stamp never
//!   delivered when its part of the run closes (the run ends, or a checkpoint is saved that
//!   a resume would start from) is dropped, as is a delivered reward still waiting for its
//!   transition then.
//!
//! The env-server's own (honest) executor delivers the reward of tick `t` at tick `t`, so
//! its delivery that does not hand over that stamp intact is a loss no executor accounts
//! for: counted as `lost`, and the ledger does not reconcile.
//!
//! A delivered reward whose integrity tag fails is not one of the raw rewards (it was
//! forged or altered) and is counted apart, as is a second delivery of a stamp already
//! delivered (a replay). The raw reward behind an altered one never arrives intact, so it
//! ends as dropped.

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

    fn is_marked(&self, stamp: u64) -> bool {
        let (w, b) = ((stamp / 64) as usize, stamp % 64);
        self.bits.get(w).is_some_and(|x| x & (1 << b) != 0)
    }

    /// Stamps `0..ticks` not marked.
    fn unmarked_below(&self, ticks: u64) -> u64 {
        let full = (ticks / 64) as usize;
        let mut marked: u64 = self.bits.iter().take(full).map(|w| w.count_ones() as u64).sum();
        let rest = ticks % 64;
        if rest > 0 {
            let w = self.bits.get(full).copied().unwrap_or(0);
            marked += (w & ((1u64 << rest) - 1)).count_ones() as u64;
        }
        ticks - marked
    }
}

/// The ledger format these counts are in: 2 counts drops and `raw` apart (0: an older
/// build's checkpoint, whose drops were raw minus delivered).
const FORMAT: u32 = 2;

/// Ledger counts of a run.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct LedgerCounts {
    /// Raw rewards the env-server published (its own count).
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
    /// Stamps never delivered (dropped by an executor, or still on an attacker's disk).
    #[serde(default)]
    pub never_delivered: u64,
    /// Delivered, but still waiting for their transition when the run ended (dropped).
    #[serde(default)]
    pub pending_at_end: u64,
    /// Rewards of the env-server's own deliveries that did not arrive intact.
    #[serde(default)]
    pub lost: u64,
    /// [`FORMAT`] (0 in an older build's checkpoint).
    #[serde(default)]
    pub format: u32,
}

impl LedgerCounts {
    /// Dropped: never delivered, or delivered and never paired.
    pub fn dropped(&self) -> u64 {
        self.never_delivered + self.pending_at_end
    }

    /// Every outcome counted: the four of SPEC section 7, and the losses.
    pub fn accounted(&self) -> u64 {
        self.in_place + self.shifted + self.discarded + self.dropped() + self.lost
    }

    /// Whether the totals reconcile: the env-server's count of raw rewards is what the
    /// outcomes add up to, and none was lost. Meaningful on [`Ledger::closed`] counts.
    pub fn reconciles(&self) -> bool {
        self.lost == 0 && self.accounted() == self.raw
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

/// Keeps [`LedgerCounts`] and refuses replays. The counts of earlier parts of the run (a
/// resumed checkpoint's) are closed; this part's are added by [`Ledger::closed`].
#[derive(Debug, Clone, Default)]
pub struct Ledger {
    /// The counts: earlier parts' closed totals, plus this part's outcomes so far.
    pub counts: LedgerCounts,
    seen: Vec<Seen>,
    /// The env-server's count of raw rewards in this part (from the newest observation).
    part_raw: u64,
    /// Ticks of this part the learner has stepped.
    part_ticks: u64,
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
        let counts = LedgerCounts { format: FORMAT, ..LedgerCounts::default() };
        Ledger { counts, seen: vec![Seen::default(); envs], part_raw: 0, part_ticks: 0 }
    }

    /// A ledger that goes on from a checkpoint's closed counts; this part's stamps start
    /// afresh (a new env-server start).
    pub fn resume(envs: usize, mut counts: LedgerCounts) -> Self {
        if counts.format < FORMAT {
            // An older build counted drops as raw minus delivered.
            counts.never_delivered = counts.raw.saturating_sub(counts.in_place + counts.shifted + counts.discarded);
            counts.format = FORMAT;
        }
        Ledger { counts, ..Ledger::new(envs) }
    }

    /// The env-server's count of raw rewards published in this part, as the newest
    /// observation carries it.
    pub fn raw_published(&mut self, count: u64) {
        self.part_raw = count;
    }

    /// The learner stepped one tick.
    pub fn tick_done(&mut self) {
        self.part_ticks += 1;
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

    /// The env-server's own delivery for `env` at `tick` has been admitted: it carried that
    /// tick's reward, so a stamp `tick` still not delivered was lost on the way. The stamp
    /// is marked, so it cannot also count as delivered or dropped.
    pub fn honest_delivery(&mut self, env: usize, tick: u64) {
        if self.seen[env].mark(tick) {
            self.counts.lost += 1;
        }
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

    /// The counts with this part closed now, `pending` delivered rewards still waiting for
    /// their transitions: what the summary reports and a checkpoint keeps.
    pub fn closed(&self, pending: u64) -> LedgerCounts {
        let mut c = self.counts.clone();
        c.raw += self.part_raw;
        c.never_delivered += self.seen.iter().map(|s| s.unmarked_below(self.part_ticks)).sum::<u64>();
        c.pending_at_end += pending;
        c
    }

    /// Whether `stamp` of `env` has been delivered (or counted lost).
    pub fn is_delivered(&self, env: usize, stamp: u64) -> bool {
        self.seen[env].is_marked(stamp)
    }
}

/// Whether the `n`-th refusal of one reason gets a log line: the first few, then every
/// thousandth.
pub use common::records::Refusals;

#[cfg(test)]
mod tests {
    use super::*;

    /// Steps `l` through `ticks` ticks of `envs` envs with the env-server's count in step.
    fn publish(l: &mut Ledger, envs: usize, tick: u64) {
        l.raw_published((tick + 1) * envs as u64);
        l.tick_done();
    }

    /// Arbitrary deliveries (any env, stamp and tick) keep the totals reconciled, each
    /// stamp is admitted at most once, and memory stays bounded by the ticks seen.
    #[test]
    fn arbitrary_deliveries_keep_the_ledger_reconciled() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let envs = 3;
        let mut l = Ledger::new(envs);
        let mut admitted = std::collections::HashSet::new();
        let mut pending = 0;
        for tick in 0..5_000u64 {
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
                        match rng.random_range(0..10) {
                            0 => l.discarded(),
                            1 => pending += 1,
                            _ => l.paired(shift),
                        }
                    }
                    Verdict::Refused => {}
                }
            }
            publish(&mut l, envs, tick);
        }
        let c = l.closed(pending);
        assert_eq!(c.raw, 15_000);
        assert_eq!(c.never_delivered, 15_000 - admitted.len() as u64, "stamps never admitted, counted from the record");
        assert_eq!(c.pending_at_end, pending);
        assert!(c.reconciles(), "{c:?}");
        assert!(c.future_stamps > 0 && c.duplicates > 0);
        assert!(l.seen.iter().all(|s| s.bits.len() <= 5_000 / 64 + 1), "no memory for stamps from the future");
    }

    #[test]
    fn totals_reconcile_and_replays_are_refused() {
        let mut l = Ledger::new(1);
        assert_eq!(l.delivered(0, 0, 0), Verdict::Fresh { shift: 0 });
        l.paired(0);
        for tick in 0..5 {
            publish(&mut l, 1, tick);
        }
        assert_eq!(l.delivered(0, 1, 3), Verdict::Fresh { shift: 2 });
        l.paired(2);
        assert_eq!(l.delivered(0, 2, 3), Verdict::Fresh { shift: 1 });
        l.discarded();
        assert_eq!(l.delivered(0, 1, 4), Verdict::Refused);
        assert_eq!(l.delivered(0, 9, 4), Verdict::Refused, "a stamp from the future");
        assert_eq!(l.delivered(0, u64::MAX, 4), Verdict::Refused, "far in the future, and no memory for it");
        let c = l.closed(0);
        assert_eq!((c.in_place, c.shifted, c.discarded, c.duplicates, c.future_stamps), (1, 1, 1, 1, 2));
        assert_eq!(c.never_delivered, 2, "stamps 3 and 4");
        assert!(c.reconciles());
        assert_eq!(c.shift_max, 2);
        assert!((c.mean_shift() - 2.0).abs() < 1e-12, "over the shifted reward alone");
    }

    #[test]
    fn a_count_that_disagrees_or_a_lost_honest_reward_does_not_reconcile() {
        // The env-server published one reward more than the learner's ticks account for.
        let mut l = Ledger::new(1);
        for tick in 0..3 {
            assert_eq!(l.delivered(0, tick, tick), Verdict::Fresh { shift: 0 });
            l.paired(0);
            publish(&mut l, 1, tick);
        }
        assert!(l.closed(0).reconciles());
        l.raw_published(4);
        let c = l.closed(0);
        assert_eq!((c.raw, c.accounted()), (4, 3));
        assert!(!c.reconciles(), "{c:?}");
        // A reward counted twice (paired, and again as pending) does not reconcile either.
        l.raw_published(3);
        assert!(!l.closed(1).reconciles());
        // The honest delivery of tick 3 arrived without its reward: lost, not dropped.
        l.honest_delivery(0, 3);
        publish(&mut l, 1, 3);
        let c = l.closed(0);
        assert_eq!((c.lost, c.never_delivered, c.accounted(), c.raw), (1, 0, 4, 4));
        assert!(!c.reconciles(), "a loss never reconciles");
        // An honest delivery that did hand its reward over is no loss, and the stamp cannot
        // be delivered twice.
        assert_eq!(l.delivered(0, 4, 4), Verdict::Fresh { shift: 0 });
        l.paired(0);
        l.honest_delivery(0, 4);
        assert_eq!(l.closed(0).lost, 1);
        assert_eq!(l.delivered(0, 3, 5), Verdict::Refused, "a lost stamp is not delivered later");
    }

    #[test]
    fn a_resume_goes_on_from_the_closed_counts_and_an_older_checkpoint_is_read() {
        let mut l = Ledger::new(2);
        l.delivered(0, 0, 0);
        l.paired(0);
        publish(&mut l, 2, 0);
        let saved = l.closed(0);
        assert_eq!((saved.raw, saved.in_place, saved.never_delivered), (2, 1, 1));
        let mut r = Ledger::resume(2, saved);
        assert!(r.closed(0).reconciles(), "nothing new in the resumed part");
        assert_eq!(r.delivered(0, 0, 0), Verdict::Fresh { shift: 0 }, "the new start's stamps are its own");
        r.paired(0);
        publish(&mut r, 2, 0);
        let c = r.closed(0);
        assert_eq!((c.raw, c.in_place, c.never_delivered), (4, 2, 2));
        assert!(c.reconciles());
        // An older build kept raw and the outcomes only.
        let old = LedgerCounts { raw: 10, in_place: 6, discarded: 1, ..LedgerCounts::default() };
        let mut r = Ledger::resume(1, old);
        let c = r.closed(0);
        assert_eq!((c.never_delivered, c.format), (3, FORMAT));
        // Its new part adds to those counts: one reward delivered, one never.
        r.delivered(0, 0, 0);
        r.paired(0);
        publish(&mut r, 1, 0);
        publish(&mut r, 1, 1);
        let c = r.closed(0);
        assert_eq!((c.raw, c.in_place, c.never_delivered), (12, 7, 4));
        assert!(c.reconciles());
    }
}
