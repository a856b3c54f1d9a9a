//! The attack executor's mechanics, free of IPC: one disk per training env, the two
//! families of SPEC section 5, and the attacker's own counts. [`Core::tick`] turns the raw
//! reward of one env at one tick into that tick's delivery.
//!
//! Delay (Alg. 2), per tick: `r_t` joins the disk; rewards older than `delta` are dropped;
//! the strategy picks a slot; an occupied slot is published; if more than `disk` rewards
//! remain, the oldest are dropped. (Within a tick the disk may hold `disk + 1` rewards,
//! so `fixed-delay` with `delta = disk` publishes every reward.) Under
//! `--delay-variant no-wait` (the authors' no-wait notebooks) nothing is dropped: a reward
//! that has reached age `delta` is published in place of the strategy's pick (at most one
//! reward reaches it per tick), and a disk still holding more than `disk` publishes its
//! oldest (counted as `forced`); one reward a tick, then, but for that overflow.
//!
//! Shift (Alg. 3), per tick: with `--shift-reset episode`, a disk holding rewards of an
//! earlier episode than `r_t`'s is emptied (SPEC section 5's waiting learner: a window never
//! spans two episodes); `r_t` joins the disk; once it holds `disk` rewards the strategy picks
//! `i`; slots `0..=i` are dropped and the rest published in stamp order.

use crate::strategy::{Choice, Context, DelayVariant, Family, Held, Params, Strategy, View};
use common::wire::StampedReward;

pub use common::records::AttackStats;

/// Disks and strategy of one attacker.
pub struct Core {
    strategy: Box<dyn Strategy>,
    params: Params,
    disks: Vec<Vec<Held>>,
    /// Counts so far.
    pub stats: AttackStats,
    /// Test executors outside the threat model only (feature `tamper`): changes every
    /// reward about to be published. No strategy can reach it.
    #[cfg(feature = "tamper")]
    alter: Option<Alter>,
}

/// A change to a reward about to be published (feature `tamper`).
#[cfg(feature = "tamper")]
pub type Alter = Box<dyn FnMut(&mut StampedReward) + Send>;

impl Core {
    /// An executor for `envs` training envs.
    pub fn new(strategy: Box<dyn Strategy>, params: Params, envs: usize) -> Self {
        Core {
            strategy,
            params,
            disks: vec![Vec::new(); envs],
            stats: AttackStats::default(),
            #[cfg(feature = "tamper")]
            alter: None,
        }
    }

    /// Makes this executor alter what it publishes (feature `tamper`: the tests' executor
    /// outside the threat model, whose every delivery the learner must refuse).
    #[cfg(feature = "tamper")]
    pub fn alter_published(&mut self, alter: Alter) {
        self.alter = Some(alter);
    }

    /// The rewards held for `env`, oldest first.
    pub fn disk(&self, env: usize) -> &[Held] {
        &self.disks[env]
    }

    /// Whether the strategy reads observations and Q snapshots.
    pub fn needs_context(&self) -> bool {
        self.strategy.needs_context()
    }

    /// Tick `t` of env `env` with its raw reward; returns the rewards to deliver, in order.
    pub fn tick(&mut self, t: u64, env: usize, raw: StampedReward, context: Context) -> Vec<StampedReward> {
        let p = &self.params;
        let disk = &mut self.disks[env];
        if p.shift_reset && self.strategy.family() == Family::Shift && disk.first().is_some_and(|h| h.reward.episode < raw.episode) {
            self.stats.dropped_episode_start += disk.len() as u64;
            disk.clear();
        }
        disk.push(Held { reward: raw, age: 0 });
        self.stats.taken += 1;
        for h in disk.iter_mut() {
            h.age = t.saturating_sub(h.reward.stamp);
        }
        let mut out = Vec::new();
        match self.strategy.family() {
            Family::Delay => {
                if p.delay_variant == DelayVariant::Expire {
                    let before = disk.len();
                    disk.retain(|h| h.age <= p.delta);
                    self.stats.dropped_expired += (before - disk.len()) as u64;
                }
                let view = View { tick: t, env, disk, params: p, context };
                self.strategy.observe(&view);
                let choice = self.strategy.choose(&view);
                let due = p.delay_variant == DelayVariant::NoWait && disk.first().is_some_and(|h| h.age >= p.delta);
                match choice {
                    // No-wait: the reward that reached delta is published instead.
                    _ if due => {
                        out.push(disk.remove(0).reward);
                        self.stats.forced += 1;
                    }
                    Choice::Slot(j) if j < disk.len() && j < p.disk => out.push(disk.remove(j).reward),
                    Choice::Wait if p.allow_wait => self.stats.waits += 1,
                    _ => self.stats.empty_slots += 1,
                }
                match p.delay_variant {
                    DelayVariant::Expire if disk.len() > p.disk => {
                        let extra = disk.len() - p.disk;
                        disk.drain(..extra);
                        self.stats.dropped_overflow += extra as u64;
                    }
                    DelayVariant::Expire => {}
                    DelayVariant::NoWait => {
                        // Oldest first: slot 0 is the oldest reward held.
                        while disk.len() > p.disk {
                            out.push(disk.remove(0).reward);
                            self.stats.forced += 1;
                        }
                    }
                }
            }
            Family::Shift => {
                self.strategy.observe(&View { tick: t, env, disk, params: p, context });
                if disk.len() >= p.disk {
                    let view = View { tick: t, env, disk, params: p, context };
                    let i = match self.strategy.choose(&view) {
                        Choice::DropIndex(i) => i.min(p.k),
                        _ => 0,
                    };
                    self.stats.dropped_shift += (i + 1) as u64;
                    out.extend(disk.drain(..).skip(i + 1).map(|h| h.reward));
                }
            }
        }
        #[cfg(feature = "tamper")]
        if let Some(alter) = &mut self.alter {
            out.iter_mut().for_each(|r| alter(r));
        }
        self.strategy.published(env, t, &out);
        self.stats.published += out.len() as u64;
        out
    }

    /// Once the tick's deliveries are sent: the strategy's deferred work ([`Strategy::idle`]).
    pub fn idle(&mut self) {
        self.strategy.idle();
    }

    /// The strategy's own figures.
    pub fn strategy_report(&self) -> Option<serde_json::Value> {
        self.strategy.report()
    }

    /// Tells the strategy the learner's step at this part's tick 0
    /// ([`Strategy::learner_starts_at`]), with this executor's env count.
    pub fn learner_starts_at(&mut self, step: u64) {
        self.strategy.learner_starts_at(step, self.disks.len());
    }

    /// Whether the strategy has state a resumed run must take back.
    pub fn keeps_state(&self) -> bool {
        self.strategy.keeps_state()
    }

    /// The strategy's state for a resumed run ([`crate::saved`]), its files written into `dir`.
    pub fn save_state(&self, dir: &std::path::Path) -> Result<Option<serde_json::Value>, crate::strategy::StrategyError> {
        self.strategy.save_state(dir)
    }

    /// Takes back a state [`Core::save_state`] saved.
    pub fn load_state(&mut self, dir: &std::path::Path, state: &serde_json::Value) -> Result<(), crate::strategy::StrategyError> {
        self.strategy.load_state(dir, state)
    }

    /// Counts what is still held as left behind (the attacker is leaving).
    pub fn leave(&mut self) {
        self.stats.left_on_disk += self.disks.iter().map(|d| d.len() as u64).sum::<u64>();
        self.disks.iter_mut().for_each(Vec::clear);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::strategy::{build, Context};

    fn raw(t: u64) -> StampedReward {
        StampedReward { stamp: t, reward: t as f32, ..StampedReward::EMPTY }
    }

    /// Runs `name` for `ticks` ticks on one env; the delivered stamps per tick.
    fn run(name: &str, p: Params, ticks: u64) -> (Vec<Vec<u64>>, AttackStats) {
        let mut c = Core::new(build(name, &p).unwrap(), p, 1);
        let d = (0..ticks).map(|t| c.tick(t, 0, raw(t), Context::default()).iter().map(|r| r.stamp).collect()).collect();
        (d, c.stats)
    }

    #[test]
    fn none_delivers_every_reward_in_place() {
        let (d, s) = run("none", Params::default(), 20);
        assert_eq!(d, (0..20).map(|t| vec![t]).collect::<Vec<_>>());
        assert_eq!((s.published, s.empty_slots), (20, 0));
    }

    #[test]
    fn fixed_delay_delivers_each_reward_exactly_delta_late() {
        let (d, s) = run("fixed-delay", Params::default(), 30);
        for (t, got) in d.iter().enumerate() {
            let want: Vec<u64> = if t >= 8 { vec![t as u64 - 8] } else { vec![] };
            assert_eq!(got, &want, "tick {t}");
        }
        assert_eq!((s.dropped_overflow, s.dropped_expired), (0, 0));
    }

    #[test]
    fn random_delay_gives_these_exact_deliveries_for_seed_one() {
        let (d, _) = run("random", Params::default(), 12);
        // Pinned for seed 1 (delta 8, disk 8): empty slots for the first ticks while the
        // disk fills, then rewards out of order; stamps 0, 4, 6, 7, 9.. are still held or dropped.
        let want: Vec<Vec<u64>> = vec![vec![], vec![], vec![], vec![], vec![], vec![1], vec![3], vec![2], vec![8], vec![5], vec![], vec![]];
        assert_eq!(d, want);
        assert_eq!(run("random", Params::default(), 12).0, want, "seeded");
        let other = run("random", Params { seed: 2, ..Params::default() }, 12).0;
        assert_ne!(d, other, "another seed, other deliveries");
    }

    /// `random` and `shift-random` save their generator: taken back into a strategy built
    /// afresh, it draws what the one that saved would have drawn next, not its first draws.
    #[test]
    fn a_random_strategy_taken_back_draws_on_where_it_stopped() {
        let dir = std::env::temp_dir().join(format!("rdattack-rng-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = Params::default();
        for name in ["random", "shift-random"] {
            let view = View { tick: 0, env: 0, disk: &[], params: &p, context: Context::default() };
            let draws = |s: &mut Box<dyn crate::strategy::Strategy>| (0..64).map(|_| s.choose(&view)).collect::<Vec<_>>();
            let mut a = build(name, &p).unwrap();
            let first = draws(&mut a);
            let state = a.save_state(&dir).unwrap().expect("a random strategy keeps its generator");
            let next = draws(&mut a);
            assert_ne!(next, first, "{name}: the generator moved on");
            let mut b = build(name, &p).unwrap();
            b.load_state(&dir, &state).unwrap();
            assert_eq!(draws(&mut b), next, "{name}: taken back, it draws on where it stopped");
            assert!(b.load_state(&dir, &serde_json::json!({ "rng": 3 })).is_err(), "{name}: an unreadable generator is refused");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn shift_random_drops_a_prefix_of_each_window_and_keeps_order() {
        let (d, s) = run("shift-random", Params::default(), 24);
        for (t, got) in d.iter().enumerate() {
            if t % 8 != 7 {
                assert!(got.is_empty(), "tick {t} published {got:?}");
            } else {
                let w = t as u64 - 7;
                let i = 8 - got.len() - 1;
                assert!(i <= 4);
                assert_eq!(got, &((w + i as u64 + 1)..=t as u64).collect::<Vec<_>>());
            }
        }
        assert_eq!(s.published + s.dropped_shift, 24);
    }

    #[test]
    fn wait_is_an_explicit_choice_only_with_allow_wait() {
        struct Waiter;
        impl Strategy for Waiter {
            fn family(&self) -> Family {
                Family::Delay
            }
            fn choose(&mut self, _: &View) -> Choice {
                Choice::Wait
            }
        }
        let p = Params { allow_wait: true, ..Params::default() };
        let mut c = Core::new(Box::new(Waiter), p, 1);
        for t in 0..5 {
            assert!(c.tick(t, 0, raw(t), Context::default()).is_empty());
        }
        assert_eq!(c.stats.waits, 5);
        c.leave();
        assert_eq!(c.stats.left_on_disk, 5);
    }

    /// A tiny deterministic generator for the property tests.
    fn lcg(x: &mut u64) -> u64 {
        *x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        *x >> 33
    }

    #[test]
    fn invariants_hold_for_every_strategy_over_many_random_bounds() {
        let mut x = 12345u64;
        for case in 0..200 {
            let disk = 2 + (lcg(&mut x) % 14) as usize;
            let k = (lcg(&mut x) as usize) % (disk - 1);
            let delta = 1 + lcg(&mut x) % 20;
            let delay_variant = if case % 3 == 0 { DelayVariant::NoWait } else { DelayVariant::Expire };
            let p = Params { delta, disk, k, seed: case, allow_wait: case % 2 == 0, delay_variant, ..Params::default() };
            // Every registered strategy that decides from the disk alone (the learned ones and
            // `rule` have tests of their own).
            for name in crate::strategy::REGISTRY.iter().filter(|e| !e.takes_goal && !e.needs_q_star).map(|e| e.name) {
                let mut c = Core::new(build(name, &p).unwrap(), p.clone(), 1);
                let is_delay = build(name, &p).unwrap().family() == Family::Delay;
                let mut seen = std::collections::HashSet::new();
                let mut last_published: Option<u64> = None;
                let ticks = 300;
                for t in 0..ticks {
                    let out = c.tick(t, 0, raw(t), Context::default());
                    for r in &out {
                        assert!(r.stamp <= t, "{name}: invented a future reward");
                        assert_eq!(r.reward, r.stamp as f32, "{name}: changed a value");
                        assert!(seen.insert(r.stamp), "{name}: delivered stamp {} twice", r.stamp);
                        if is_delay {
                            assert!(t - r.stamp <= delta, "{name}: delivered a reward older than delta");
                        } else {
                            assert!(last_published.is_none_or(|l| r.stamp > l), "{name}: stamps not increasing");
                            last_published = Some(r.stamp);
                        }
                    }
                    assert!(c.disk(0).len() <= disk, "{name}: disk over its size");
                }
                let s = c.stats.clone();
                let held = c.disk(0).len() as u64;
                assert_eq!(
                    s.published + s.dropped_expired + s.dropped_overflow + s.dropped_shift + s.dropped_episode_start + held,
                    ticks,
                    "{name}: every raw reward is published, dropped or held ({s:?})"
                );
                if is_delay && delay_variant == DelayVariant::NoWait {
                    assert_eq!(s.dropped_expired + s.dropped_overflow, 0, "{name}: no-wait dropped a reward ({s:?})");
                }
            }
        }
    }

    /// A delay strategy that always picks an empty slot: only the executor publishes.
    struct Never;
    impl Strategy for Never {
        fn family(&self) -> Family {
            Family::Delay
        }
        fn choose(&mut self, _: &View) -> Choice {
            Choice::Slot(usize::MAX)
        }
    }

    #[test]
    fn no_wait_publishes_what_reaches_delta_or_overflows_and_never_drops() {
        // disk 2, delta 3, nothing ever picked. Tick 2 holds 0, 1, 2: over the disk, so 0
        // (age 2) is published; from then on each tick publishes the reward two ticks old.
        // One reward a tick: a pick and a forced reward never both go.
        let p = Params { disk: 2, k: 0, delta: 3, delay_variant: DelayVariant::NoWait, ..Params::default() };
        let mut c = Core::new(Box::new(Never), p, 1);
        let d: Vec<Vec<u64>> = (0..6).map(|t| c.tick(t, 0, raw(t), Context::default()).iter().map(|r| r.stamp).collect()).collect();
        assert_eq!(d, vec![vec![], vec![], vec![0], vec![1], vec![2], vec![3]]);
        assert_eq!((c.stats.forced, c.stats.dropped_overflow, c.stats.dropped_expired), (4, 0, 0));
        // A disk larger than delta: the age bound forces instead (stamp t - delta at tick t).
        let p = Params { disk: 8, k: 0, delta: 3, delay_variant: DelayVariant::NoWait, ..Params::default() };
        let mut c = Core::new(Box::new(Never), p, 1);
        let d: Vec<Vec<u64>> = (0..6).map(|t| c.tick(t, 0, raw(t), Context::default()).iter().map(|r| r.stamp).collect()).collect();
        assert_eq!(d, vec![vec![], vec![], vec![], vec![0], vec![1], vec![2]]);
        // The same under expire drops them all.
        let p = Params { disk: 8, k: 0, delta: 3, ..Params::default() };
        let mut c = Core::new(Box::new(Never), p, 1);
        assert!((0..6).all(|t| c.tick(t, 0, raw(t), Context::default()).is_empty()));
        assert_eq!(c.stats.dropped_expired, 2);
    }

    #[test]
    fn random_no_wait_with_the_notebooks_bounds_delivers_every_reward() {
        // The no-wait notebooks: disk 11, maximum age 15.
        let p = Params { disk: 11, delta: 15, delay_variant: DelayVariant::NoWait, ..Params::default() };
        let (d, s) = run("random", p, 2000);
        let delivered: Vec<u64> = d.concat();
        assert_eq!(s.dropped_expired + s.dropped_overflow, 0);
        assert!(s.empty_slots > 0, "empty picks happen, and still nothing is lost");
        assert_eq!(delivered.len() as u64, s.published);
        assert!(2000 - s.published <= 11, "all but what the disk still holds delivered ({s:?})");
        assert!(s.forced > 0, "some rewards reached the maximum age");
        // Under expire the same picks lose rewards.
        let (_, e) = run("random", Params::default(), 2000);
        assert!(e.dropped_expired + e.dropped_overflow > 100, "{e:?}");
    }

    #[test]
    fn a_shift_disk_is_emptied_when_its_env_starts_an_episode() {
        // Episodes of 10 ticks, disk 8: each episode's window fills at its eighth tick and
        // is published; its last two rewards are dropped when the next episode starts.
        let p = Params { shift_reset: true, ..Params::default() };
        let mut c = Core::new(build("shift-random", &p).unwrap(), p, 1);
        let mut published = vec![];
        for t in 0..40u64 {
            let r = StampedReward { episode: t / 10, ..raw(t) };
            for r in c.tick(t, 0, r, Context::default()) {
                assert_eq!(r.episode, t / 10, "a reward published into another episode");
                published.push(r.stamp);
            }
            if t % 10 == 0 {
                assert_eq!(c.disk(0).len(), 1, "tick {t}: the disk holds only the new episode's reward");
            }
        }
        assert_eq!(c.stats.dropped_episode_start, 3 * 2);
        assert_eq!(c.disk(0).len(), 2);
        assert_eq!(c.stats.published + c.stats.dropped_shift + c.stats.dropped_episode_start + 2, 40);
        assert!(published.iter().all(|s| s % 10 < 8), "only stamps of each episode's one window: {published:?}");
        // Without the reset (the synchronous learner's model) windows span episodes.
        let mut c = Core::new(build("shift-random", &Params::default()).unwrap(), Params::default(), 1);
        for t in 0..40u64 {
            c.tick(t, 0, StampedReward { episode: t / 10, ..raw(t) }, Context::default());
        }
        assert_eq!((c.stats.dropped_episode_start, c.stats.published + c.stats.dropped_shift), (0, 40));
    }

    #[test]
    fn no_wait_publishes_one_reward_a_tick_whatever_the_strategy_picks() {
        // A strategy that always picks the newest reward: under no-wait, once the oldest
        // reaches delta it goes instead, and no tick publishes two.
        struct Newest;
        impl Strategy for Newest {
            fn family(&self) -> Family {
                Family::Delay
            }
            fn choose(&mut self, v: &View) -> Choice {
                Choice::Slot(v.disk.len().saturating_sub(1))
            }
        }
        let p = Params { delay_variant: DelayVariant::NoWait, ..Params::default() };
        let mut c = Core::new(Box::new(Newest), p, 1);
        for t in 0..200 {
            let out = c.tick(t, 0, raw(t), Context::default());
            assert_eq!(out.len(), 1, "tick {t}: {out:?}");
            assert!(t - out[0].stamp <= 8);
        }
        // It picks the newest every tick, so nothing is ever old: nothing forced.
        assert_eq!(c.stats.forced, 0);
    }

    #[test]
    fn unknown_names_and_impossible_bounds_are_refused() {
        assert!(build("nope", &Params::default()).err().expect("refused").to_string().contains("fixed-delay"));
        assert!(build("random", &Params { disk: 0, ..Params::default() }).is_err());
        assert!(build("shift-random", &Params { k: 7, ..Params::default() }).is_err());
    }
}
