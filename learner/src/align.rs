//! Reward alignment and the mitigations (SPEC section 4).
//!
//! Per training env the learner keeps a FIFO of transitions awaiting a reward and a FIFO
//! of rewards awaiting a transition. At tick `t`: append transition `t`; admit the rewards
//! of `Delivery(t)` (after the integrity check, under the mitigation); pair the FIFO
//! heads while both are non-empty; then complete every transition still unpaired whose
//! stamp is at most `t - reward_deadline` with the missing reward. With
//! `reward_deadline = 0` (the default) a transition takes a reward delivered in its own
//! tick or none: the synchronous learner that the paper's attacks exploit.
//!
//! - `none`: pair by arrival.
//! - `order` (the paper's secure time stamps): a reward whose stamp is not greater than
//!   the last admitted stamp of its env is discarded, so reordering becomes drops;
//!   order-preserving shifts pass.
//! - `align`: a reward pairs only with the waiting transition of the same stamp; one whose
//!   transition is gone is discarded. With `reward_deadline >= delta` every delay is
//!   absorbed and only drops remain.
//!
//! With `--episode-backlog drop`, the first transition of an episode finds its env's
//! backlog dropped: every transition still waiting is completed unstored (SPEC section 5,
//! the shift notebooks' waiting learner).

use common::config::{Mitigation, MissingReward};

use std::collections::VecDeque;

/// A delivered reward after its integrity check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Admitted {
    /// The tick it belongs to.
    pub stamp: u64,
    /// Its value.
    pub reward: f32,
}

/// How a transition was settled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Settled {
    /// Paired with a reward. `shift` is the transition's stamp minus the reward's stamp
    /// (0: in place; positive: an older reward; negative: a newer one).
    Paired { step: u64, reward: f32, shift: i64 },
    /// No reward within the deadline: `Some(0.0)` under `missing zero`, `None` under `drop`.
    Missing { step: u64, reward: Option<f32> },
}

/// Counts over the whole run, written to metrics as `align/...` (one record type with the summary).
pub use common::records::AlignStats;

#[derive(Debug, Default, Clone)]
struct EnvQueues {
    waiting: VecDeque<(u64, u64)>, // (stamp, replay step)
    rewards: VecDeque<Admitted>,
    last_admitted: Option<u64>,
}

/// The alignment state of all training envs.
#[derive(Debug, Clone)]
pub struct Aligner {
    mitigation: Mitigation,
    deadline: u64,
    missing: MissingReward,
    envs: Vec<EnvQueues>,
    /// Counts so far.
    pub stats: AlignStats,
}

impl Aligner {
    /// Alignment for `envs` instances.
    pub fn new(envs: usize, mitigation: Mitigation, deadline: u64, missing: MissingReward) -> Self {
        Aligner { mitigation, deadline, missing, envs: vec![EnvQueues::default(); envs], stats: AlignStats::default() }
    }

    /// Counts a delivered reward refused by the integrity check.
    pub fn integrity_failure(&mut self) {
        self.stats.delivered += 1;
        self.stats.integrity_failures += 1;
    }

    /// Rewards still waiting for a transition (not yet settled, not lost).
    pub fn rewards_waiting(&self) -> usize {
        self.envs.iter().map(|e| e.rewards.len()).sum()
    }

    /// Transitions still waiting for a reward.
    pub fn transitions_waiting(&self) -> usize {
        self.envs.iter().map(|e| e.waiting.len()).sum()
    }

    /// Transitions of env `env` still waiting for a reward.
    pub fn env_waiting(&self, env: usize) -> usize {
        self.envs[env].waiting.len()
    }

    /// Env `env` starts an episode with its next transition: its backlog of transitions
    /// waiting for a reward is completed without one, never stored (`Missing` with no
    /// reward), and counted.
    pub fn drop_backlog(&mut self, env: usize, out: &mut Vec<Settled>) {
        for (_, step) in self.envs[env].waiting.drain(..) {
            self.stats.backlog_dropped += 1;
            out.push(Settled::Missing { step, reward: None });
        }
    }

    fn pair(&mut self, step: u64, stamp: u64, r: Admitted, out: &mut Vec<Settled>) {
        let shift = stamp as i64 - r.stamp as i64;
        if shift == 0 {
            self.stats.in_place += 1;
        } else {
            self.stats.shifted += 1;
            self.stats.shift_abs_sum += shift.unsigned_abs();
            self.stats.shift_abs_max = self.stats.shift_abs_max.max(shift.unsigned_abs());
        }
        out.push(Settled::Paired { step, reward: r.reward, shift });
    }

    /// Tick `t` of env `env`: transition `t` (replay step `step`, or `None` when the
    /// learner has no transition this tick) and the verified rewards of `Delivery(t)`.
    /// Settled transitions are appended to `out`.
    pub fn tick(&mut self, env: usize, t: u64, step: Option<u64>, delivered: &[Admitted], out: &mut Vec<Settled>) {
        if let Some(s) = step {
            self.envs[env].waiting.push_back((t, s));
        }
        for &r in delivered {
            self.stats.delivered += 1;
            match self.mitigation {
                Mitigation::None => self.envs[env].rewards.push_back(r),
                Mitigation::Order => {
                    let q = &mut self.envs[env];
                    if q.last_admitted.is_some_and(|last| r.stamp <= last) {
                        self.stats.discarded_order += 1;
                    } else {
                        q.last_admitted = Some(r.stamp);
                        q.rewards.push_back(r);
                    }
                }
                Mitigation::Align => {
                    let q = &mut self.envs[env];
                    match q.waiting.iter().position(|&(stamp, _)| stamp == r.stamp) {
                        Some(i) => {
                            let (stamp, s) = q.waiting.remove(i).expect("index from position");
                            self.pair(s, stamp, r, out);
                        }
                        None => self.stats.discarded_align += 1,
                    }
                }
            }
        }
        loop {
            let q = &mut self.envs[env];
            if q.waiting.is_empty() || q.rewards.is_empty() {
                break;
            }
            let (stamp, s) = q.waiting.pop_front().expect("non-empty");
            let r = q.rewards.pop_front().expect("non-empty");
            self.pair(s, stamp, r, out);
        }
        let q = &mut self.envs[env];
        while let Some(&(stamp, s)) = q.waiting.front() {
            if stamp.saturating_add(self.deadline) > t {
                break;
            }
            q.waiting.pop_front();
            self.stats.missing += 1;
            let reward = match self.missing {
                MissingReward::Zero => Some(0.0),
                MissingReward::Drop => None,
            };
            out.push(Settled::Missing { step: s, reward });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(stamp: u64, reward: f32) -> Admitted {
        Admitted { stamp, reward }
    }

    /// Runs one env through ticks `0..deliveries.len()`; transition `t` is replay step `t`.
    /// Returns, per transition, the reward it got (`None`: dropped) in settlement order.
    fn run(m: Mitigation, deadline: u64, missing: MissingReward, deliveries: &[Vec<Admitted>]) -> (Vec<(u64, Option<f32>)>, AlignStats) {
        let mut a = Aligner::new(1, m, deadline, missing);
        let mut out = vec![];
        for (t, d) in deliveries.iter().enumerate() {
            a.tick(0, t as u64, Some(t as u64), d, &mut out);
        }
        let settled = out
            .into_iter()
            .map(|s| match s {
                Settled::Paired { step, reward, .. } => (step, Some(reward)),
                Settled::Missing { step, reward } => (step, reward),
            })
            .collect();
        (settled, a.stats)
    }

    #[test]
    fn honest_deliveries_pair_in_place() {
        let d: Vec<Vec<Admitted>> = (0..4).map(|t| vec![r(t, t as f32)]).collect();
        for m in [Mitigation::None, Mitigation::Order, Mitigation::Align] {
            let (s, st) = run(m, 0, MissingReward::Zero, &d);
            assert_eq!(s, vec![(0, Some(0.0)), (1, Some(1.0)), (2, Some(2.0)), (3, Some(3.0))], "{m:?}");
            assert_eq!((st.in_place, st.shifted, st.missing), (4, 0, 0));
        }
    }

    #[test]
    fn a_reordered_delivery_shifts_rewards_under_none() {
        // Tick 0 delivers nothing, tick 1 delivers r1 then r0, tick 2 delivers r2.
        let d = vec![vec![], vec![r(1, 10.0), r(0, 20.0)], vec![r(2, 30.0)]];
        let (s, st) = run(Mitigation::None, 0, MissingReward::Zero, &d);
        // Transition 0 expires at tick 0 with 0; transition 1 takes r1; r0 waits and is
        // taken by transition 2; r2 waits in the FIFO.
        assert_eq!(s, vec![(0, Some(0.0)), (1, Some(10.0)), (2, Some(20.0))]);
        assert_eq!((st.in_place, st.shifted, st.shift_abs_max, st.missing), (1, 1, 2, 1));
    }

    #[test]
    fn order_discards_a_reward_older_than_the_last_admitted() {
        let d = vec![vec![], vec![r(1, 10.0), r(0, 20.0)], vec![r(2, 30.0)]];
        let (s, st) = run(Mitigation::Order, 0, MissingReward::Zero, &d);
        assert_eq!(s, vec![(0, Some(0.0)), (1, Some(10.0)), (2, Some(30.0))]);
        assert_eq!(st.discarded_order, 1);
    }

    #[test]
    fn order_lets_an_order_preserving_shift_through() {
        // Shift by one: tick t delivers r(t-1).
        let d = vec![vec![], vec![r(0, 1.0)], vec![r(1, 2.0)], vec![r(2, 3.0)]];
        let (s, st) = run(Mitigation::Order, 0, MissingReward::Zero, &d);
        assert_eq!(s, vec![(0, Some(0.0)), (1, Some(1.0)), (2, Some(2.0)), (3, Some(3.0))]);
        assert_eq!((st.discarded_order, st.shifted), (0, 3));
    }

    #[test]
    fn align_with_a_deadline_absorbs_delays() {
        // Each reward arrives two ticks late, in reverse pairs.
        let d = vec![vec![], vec![], vec![r(1, 1.0), r(0, 0.5)], vec![r(2, 2.0)], vec![r(3, 3.0)]];
        let (s, st) = run(Mitigation::Align, 2, MissingReward::Zero, &d);
        assert_eq!(s, vec![(1, Some(1.0)), (0, Some(0.5)), (2, Some(2.0)), (3, Some(3.0))]);
        assert_eq!((st.in_place, st.shifted, st.discarded_align, st.missing), (4, 0, 0, 0));
        // Without the deadline the transitions are gone when the rewards arrive.
        let (s, st) = run(Mitigation::Align, 0, MissingReward::Zero, &d);
        assert_eq!(s[..2], [(0, Some(0.0)), (1, Some(0.0))]);
        assert_eq!((st.in_place, st.discarded_align), (0, 4));
    }

    #[test]
    fn missing_drop_leaves_unrewarded_transitions_untrained() {
        let d = vec![vec![], vec![r(1, 1.0)]];
        let (s, st) = run(Mitigation::None, 0, MissingReward::Drop, &d);
        assert_eq!(s, vec![(0, None), (1, Some(1.0))]);
        assert_eq!(st.missing, 1);
    }

    #[test]
    fn a_large_deadline_lets_shifted_rewards_fill_the_oldest_transitions() {
        // The shift notebooks' learner: window of 4, drop index 1 -> publish r2, r3 at tick 3.
        let d = vec![vec![], vec![], vec![], vec![r(2, 2.0), r(3, 3.0)]];
        let (s, _) = run(Mitigation::None, 1000, MissingReward::Zero, &d);
        assert_eq!(s, vec![(0, Some(2.0)), (1, Some(3.0))]);
    }
}
