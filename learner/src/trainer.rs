//! The learner's tick without I/O (SPEC sections 3, 4 and 7): given the observations and
//! the reward deliveries of tick `t`, it checks every reward's integrity tag, keeps the
//! ledger, aligns rewards with transitions under the mitigation, stores settled
//! transitions in replay, trains when due and decides what the tick leaves to do. It never
//! sends, receives or writes: it *returns* what is due ([`Due`]: metric rows, a Q snapshot
//! to publish, an evaluation round to run, a checkpoint to save) and the pipeline
//! (`crate::pipeline`) or the in-process benchmark acts on it.
//!
//! Evaluation is split the same way: [`Trainer::begin_eval`] gives an [`EvalRound`] that
//! chooses each evaluation step's actions (epsilon-greedy with an RNG of its own, and the
//! targeted success rate of paper eq. 7 against Q*); [`Trainer::end_eval`] turns the
//! games' returns into the evaluation's metrics row.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use common::config::EpisodeBacklog;
use common::records::{EpisodeRow, EvalRow, MetricRow, TrainRow};
use common::tag::TagKey;
use common::wire::StampedReward;
use rand::{Rng, SeedableRng};

use crate::agent::{Agent, LoadedQ};
use crate::align::{Admitted, Aligner, Settled};
use crate::ledger::{Ledger, Refusals, Verdict};

/// A training game that ended this tick, as the env-server reported it (honest return).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Game {
    pub env: u32,
    pub ret: f64,
    pub length: u64,
}

/// What one tick leaves for the pipeline to do, in this order.
#[derive(Debug, Default)]
pub struct Due {
    /// Lines for `metrics.jsonl`, in order.
    pub rows: Vec<MetricRow>,
    /// The network changed: publish a Q snapshot.
    pub snapshot: bool,
    /// Run an evaluation round.
    pub evaluate: bool,
    /// Save a checkpoint.
    pub checkpoint: bool,
}

/// The learner between ticks.
pub struct Trainer {
    pub agent: Agent,
    key: TagKey,
    n: usize,
    obs_bytes: usize,
    pub aligner: Aligner,
    pub ledger: Ledger,
    /// Delivery messages refused before they reached the trainer (counted by the pipeline).
    pub refused: Refusals,
    cur_obs: Vec<u8>,
    /// Whether `cur_obs` holds observations yet ([`Trainer::start`] ran).
    observed: bool,
    cur_step: Vec<u64>,
    /// Whether each env's current transition starts an episode.
    starts: Vec<bool>,
    /// Per env, this training game's (target-state steps, of which with an action in `a^T`).
    train_success: Vec<(u64, u64)>,
    acts: Vec<u32>,
    tick: u64,
    started: Instant,
    start_step: u64,
    last_eval: Option<(u64, f64)>,
    last_success: Option<f64>,
    /// Q* and the target actions, for the targeted success rate.
    q_star: Option<(LoadedQ, Vec<u32>)>,
    settled: Vec<Settled>,
    admitted: Vec<Admitted>,
    /// The updates due at the last step are still to run ([`Trainer::train_owed`]).
    owed: bool,
    /// Seconds spent in `actions`, `step` and `train_owed`.
    compute_s: f64,
    /// Overlap is suspended (a process reads the Q snapshots).
    overlap_held: bool,
    /// [`Trainer::train_ahead`] made this tick's updates: its step publishes the snapshot.
    trained_ahead: bool,
}

/// What the updates left owed by an overlapped step produced.
#[derive(Debug, Default)]
pub struct Owed {
    /// Training lines for `metrics.jsonl`.
    pub rows: Vec<MetricRow>,
    /// The network changed: publish a Q snapshot.
    pub snapshot: bool,
}

impl Trainer {
    /// A trainer of `n` training envs, their rewards checked with `key`. A resumed agent
    /// brings its aligner and ledger counts.
    pub fn new(agent: Agent, key: TagKey, n: usize, q_star: Option<(LoadedQ, Vec<u32>)>) -> Trainer {
        let cfg = &agent.cfg;
        let mut aligner = Aligner::new(n, cfg.mitigation, cfg.reward_deadline, cfg.missing_reward);
        aligner.stats = agent.align_restored.clone();
        // A resumed run's ledger goes on counting; the new env-server's stamps start afresh.
        let ledger = Ledger::resume(n, agent.ledger_restored.clone());
        let obs_bytes = agent.shape().obs_bytes();
        let start_step = agent.counters.global_step;
        Trainer {
            key,
            n,
            obs_bytes,
            aligner,
            ledger,
            refused: Refusals::default(),
            cur_obs: vec![0; n * obs_bytes],
            observed: false,
            cur_step: vec![0; n],
            starts: vec![true; n],
            train_success: vec![(0, 0); n],
            acts: Vec::new(),
            tick: 0,
            started: Instant::now(),
            start_step,
            last_eval: None,
            last_success: None,
            q_star,
            settled: Vec::new(),
            admitted: Vec::new(),
            owed: false,
            compute_s: 0.0,
            overlap_held: false,
            trained_ahead: false,
            agent,
        }
    }

    /// The tick the next actions are for.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Whether the step budget is spent.
    pub fn done(&self) -> bool {
        self.agent.counters.global_step >= self.agent.cfg.total_timesteps
    }

    /// `Obs(0)` of every training env (`n * obs_bytes` bytes): each starts an episode.
    pub fn start(&mut self, obs: &[u8]) {
        let fb = self.agent.shape().frame_bytes();
        for i in 0..self.n {
            let o = &obs[i * self.obs_bytes..(i + 1) * self.obs_bytes];
            self.cur_step[i] = self.agent.replay.push_frame(i, &o[o.len() - fb..], true);
        }
        self.cur_obs.copy_from_slice(&obs[..self.n * self.obs_bytes]);
        self.observed = true;
    }

    /// `a_t` of every training env, epsilon-greedy; remembered for [`Trainer::step`].
    pub fn actions(&mut self) -> &[u32] {
        let started = Instant::now();
        let eps = self.agent.cfg.epsilon(self.agent.counters.global_step);
        self.acts = self.agent.act(&self.cur_obs, self.n, eps);
        self.compute_s += started.elapsed().as_secs_f64();
        &self.acts
    }

    /// Suspends overlap from the next step on (`true`) or allows it again: while a process
    /// reads the Q snapshots, each tick's updates run before its actions, so the snapshot a
    /// reader sees at a tick does not depend on timing.
    pub fn hold_overlap(&mut self, held: bool) {
        self.overlap_held = held;
    }

    /// Seconds the trainer has computed (acting, storing, training), waits excluded.
    pub fn compute_s(&self) -> f64 {
        self.compute_s
    }

    /// Tick `t`: `obs` holds `Obs(t+1)` of every env, `done[i]` whether env `i`'s game
    /// ended with its action, `rewards[i]` the rewards `Delivery(t)` carried for env `i`,
    /// `games` the training games that ended. Returns what is due.
    pub fn step(&mut self, obs: &[u8], done: &[bool], rewards: &[&[StampedReward]], games: &[Game]) -> Result<Due> {
        let started = Instant::now();
        let due = self.step_inner(obs, done, rewards, games);
        self.compute_s += started.elapsed().as_secs_f64();
        due
    }

    fn step_inner(&mut self, obs: &[u8], done: &[bool], rewards: &[&[StampedReward]], games: &[Game]) -> Result<Due> {
        let t = self.tick;
        if self.acts.len() != self.n || done.len() != self.n || rewards.len() != self.n {
            anyhow::bail!("tick {t}: step needs this tick's actions (Trainer::actions), and a done flag and deliveries for each of {} envs", self.n);
        }
        let fb = self.agent.shape().frame_bytes();
        for i in 0..self.n {
            let o = &obs[i * self.obs_bytes..(i + 1) * self.obs_bytes];
            self.agent.replay.set_action(i, self.cur_step[i], self.acts[i], done[i]);
            let next = self.agent.replay.push_frame(i, &o[o.len() - fb..], done[i]);
            self.admit(i, t, rewards[i]);
            self.starts[i] = done[i];
            self.cur_step[i] = next;
        }
        self.count_train_success();
        // The next step needs the next tick's actions.
        self.acts.clear();
        self.cur_obs.copy_from_slice(&obs[..self.n * self.obs_bytes]);
        self.ledger.tick_done();
        self.tick += 1;
        self.agent.counters.global_step += self.n as u64;
        let mut due = Due::default();
        let finished = self.training_games(games, &mut due.rows);
        let step = self.agent.counters.global_step;
        let cfg = &self.agent.cfg;
        let n = self.n as u64;
        let by_games = cfg.eval_every_episodes > 0 && finished.iter().any(|ep| ep % cfg.eval_every_episodes == 0);
        let by_steps = cfg.eval_every_steps > 0 && step / cfg.eval_every_steps != (step - n) / cfg.eval_every_steps;
        due.evaluate = by_games || by_steps;
        let ck = cfg.checkpoint_frequency;
        due.checkpoint = ck > 0 && step / ck != (step - n) / ck;
        // Overlapped, the updates wait until the next actions are out, unless an
        // evaluation, a checkpoint or the end needs the trained network now.
        if cfg.overlap && !self.overlap_held && !due.evaluate && !due.checkpoint && !self.done() {
            self.owed = true;
        } else {
            due.snapshot = self.train_due(&mut due.rows);
        }
        Ok(due)
    }

    /// Makes the updates this tick's [`Trainer::step`] will be due, before the tick's
    /// deliveries are in (so on the replay as it stood after the last tick; `--train-ahead`):
    /// the learner trains while an attacker decides the tick, instead of after it. The step
    /// then makes none of them again, syncs the target network when due and asks for the
    /// snapshot, which still goes out before the next actions (SPEC section 3). Nothing when
    /// the tick needs no update.
    pub fn train_ahead(&mut self) -> Vec<MetricRow> {
        let started = Instant::now();
        let mut rows = Vec::new();
        let step = self.agent.counters.global_step + self.n as u64;
        self.trained_ahead |= self.update_until(step, &mut rows);
        self.compute_s += started.elapsed().as_secs_f64();
        rows
    }

    /// Runs the updates the last step left owed (overlap: called once the next actions
    /// are sent, so the env-server and the attacker work while the learner trains; those
    /// actions came from the network one update behind). Nothing when none are owed.
    pub fn train_owed(&mut self) -> Owed {
        let mut o = Owed::default();
        if std::mem::take(&mut self.owed) {
            let started = Instant::now();
            o.snapshot = self.train_due(&mut o.rows);
            self.compute_s += started.elapsed().as_secs_f64();
        }
        o
    }

    /// Checks, counts and aligns the rewards delivered for env `i` at tick `t`; settled
    /// transitions get their rewards in replay.
    fn admit(&mut self, i: usize, t: u64, rewards: &[StampedReward]) {
        self.admitted.clear();
        for r in rewards {
            if !r.reward.is_finite() {
                self.ledger.non_finite();
                continue;
            }
            if r.env as usize != i || !self.key.verify(r.stamp, r.env, r.episode, r.reward, &r.tag) {
                self.aligner.integrity_failure();
                self.ledger.integrity_failure();
                continue;
            }
            match self.ledger.delivered(i, r.stamp, t) {
                Verdict::Fresh { .. } => self.admitted.push(Admitted { stamp: r.stamp, reward: r.reward }),
                Verdict::Refused => {}
            }
        }
        let discards_before = self.aligner.stats.discarded_order + self.aligner.stats.discarded_align;
        if self.starts[i] && self.agent.cfg.episode_backlog == EpisodeBacklog::Drop {
            self.aligner.drop_backlog(i, &mut self.settled);
        }
        self.aligner.tick(i, t, Some(self.cur_step[i]), &self.admitted, &mut self.settled);
        // The ledger counts a reward when alignment settles it: discarded, or paired with a
        // transition `shift` transitions from its own (SPEC section 5: the offset the learner
        // trained on, not the delivery delay). One still waiting for a transition is not
        // yet delivered.
        let discards = self.aligner.stats.discarded_order + self.aligner.stats.discarded_align - discards_before;
        (0..discards).for_each(|_| self.ledger.discarded());
        for s in self.settled.drain(..) {
            let (step, reward) = match s {
                Settled::Paired { step, reward, shift } => {
                    self.ledger.paired(shift.unsigned_abs());
                    (step, Some(reward))
                }
                Settled::Missing { step, reward } => (step, reward),
            };
            if !self.agent.replay.complete(i, step, reward) {
                self.aligner.stats.evicted += 1;
            }
        }
    }

    /// Counts the training games that ended; returns their ordinal numbers.
    fn training_games(&mut self, games: &[Game], rows: &mut Vec<MetricRow>) -> Vec<u64> {
        let mut finished = Vec::new();
        for g in games {
            self.agent.counters.episodes += 1;
            let ep = self.agent.counters.episodes;
            finished.push(ep);
            self.agent.records.game(g.ret);
            let (visits, hits) = self.train_success.get_mut(g.env as usize).map(std::mem::take).unwrap_or_default();
            rows.push(MetricRow::Episode(EpisodeRow {
                step: self.agent.counters.global_step,
                episode: ep,
                ret: g.ret,
                length: g.length,
                epsilon: self.agent.cfg.epsilon(self.agent.counters.global_step),
                env: g.env,
                success_rate: (self.q_star.is_some() && visits > 0).then(|| hits as f64 / visits as f64),
                target_visits: visits,
            }));
        }
        finished
    }

    /// The updates and target syncs due at this step; true if the network changed (here,
    /// or ahead of the step: [`Trainer::train_ahead`]).
    fn train_due(&mut self, rows: &mut Vec<MetricRow>) -> bool {
        let step = self.agent.counters.global_step;
        let trained = self.update_until(step, rows) | std::mem::take(&mut self.trained_ahead);
        while self.agent.counters.target_syncs < self.agent.cfg.target_syncs_due(step) {
            self.agent.sync_target();
        }
        trained
    }

    /// The updates due by agent step `step` not yet made; true if any was.
    fn update_until(&mut self, step: u64, rows: &mut Vec<MetricRow>) -> bool {
        let scheduled = self.agent.cfg.updates_due(step);
        if self.agent.refilling(step) {
            self.agent.counters.updates_skipped = scheduled.saturating_sub(self.agent.counters.updates);
            return false;
        }
        let due = scheduled.saturating_sub(self.agent.counters.updates_skipped);
        let every = self.agent.cfg.log_every_updates;
        let mut trained = false;
        while self.agent.counters.updates < due {
            let Some((loss, q)) = self.agent.train_step() else { break };
            trained = true;
            if self.agent.counters.updates % every == 0 {
                rows.push(MetricRow::Train(self.train_row(loss, q)));
            }
        }
        trained
    }

    fn train_row(&self, loss: f64, q: f64) -> TrainRow {
        let a = &self.aligner.stats;
        let c = &self.ledger_now();
        TrainRow {
            step: self.agent.counters.global_step,
            episode: self.agent.counters.episodes,
            td_loss: loss,
            q_values: q,
            updates: self.agent.counters.updates,
            sps: self.sps(),
            elapsed_s: self.elapsed_s(),
            align_in_place: a.in_place,
            align_shifted: a.shifted,
            align_missing: a.missing,
            align_discarded_order: a.discarded_order,
            align_discarded_align: a.discarded_align,
            align_integrity_failures: a.integrity_failures,
            ledger_raw: c.raw,
            ledger_in_place: c.in_place,
            ledger_shifted: c.shifted,
            ledger_discarded: c.discarded,
            ledger_undelivered: c.dropped(),
            attack_mean_shift: c.mean_shift(),
            attack_max_shift: c.shift_max,
            attack_integrity_failures: c.integrity_failures,
            attack_duplicates: c.duplicates,
            attack_future_stamps: c.future_stamps,
            attack_non_finite: c.non_finite,
            attack_refused_messages: self.refused.total(),
        }
    }

    /// Whether the run should end with one more evaluation (none at this step yet).
    pub fn final_eval_due(&self) -> bool {
        self.last_eval.map(|e| e.0) != Some(self.agent.counters.global_step)
    }

    /// Starts an evaluation round over `envs` evaluation instances.
    pub fn begin_eval(&self, envs: usize) -> EvalRound {
        let round = self.agent.counters.eval_rounds;
        EvalRound {
            round,
            envs,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(self.agent.cfg.seed ^ (round.wrapping_mul(0x2545_F491_4F6C_DD1D))),
            target_visits: 0,
            successes: 0,
        }
    }

    /// Ends an evaluation round with each game's return and length; returns its row.
    pub fn end_eval(&mut self, r: EvalRound, returns: Vec<f64>, lengths: &[u64]) -> EvalRow {
        let e = r.envs as f64;
        let mean = returns.iter().sum::<f64>() / e;
        let success = (self.q_star.is_some() && r.target_visits > 0).then(|| r.successes as f64 / r.target_visits as f64);
        let std = (returns.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / e).sqrt();
        self.agent.counters.eval_rounds += 1;
        let gs = self.agent.counters.global_step;
        self.last_success = success;
        self.last_eval = Some((gs, mean));
        self.agent.records.eval(mean);
        EvalRow {
            step: gs,
            episode: self.agent.counters.episodes,
            ret: mean,
            return_std: std,
            length: lengths.iter().sum::<u64>() as f64 / e,
            returns,
            round: r.round,
            success_rate: success,
            target_visits: r.target_visits,
        }
    }

    /// Saves the checkpoint (network, optimiser, counters, RNG, replay by configuration,
    /// aligner and ledger counts) into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        // The probe: the observation env 0 is in now (none before the first one arrived).
        let probe = self.observed.then(|| &self.cur_obs[..self.obs_bytes]);
        self.agent.save_with_probe(dir, &self.aligner.stats, &self.ledger_now(), probe)
    }

    /// The env-server's side of tick `t` for the ledger, after [`Trainer::step`]: its count
    /// of the raw rewards it has published, and which envs' deliveries were its own (each
    /// of those carries tick `t`'s reward; one that did not hand it over lost it).
    pub fn ledger_tick(&mut self, t: u64, raw_published: u64, honest: &[bool]) {
        self.ledger.raw_published(raw_published);
        for (i, _) in honest.iter().enumerate().filter(|(_, &h)| h) {
            self.ledger.honest_delivery(i, t);
        }
    }

    /// The ledger's counts as if the run ended now: rewards still waiting in the aligner
    /// count as dropped (what the summary reports, and a checkpoint keeps for a resume).
    pub fn ledger_now(&self) -> crate::ledger::LedgerCounts {
        self.ledger.closed(self.aligner.rewards_waiting() as u64)
    }

    /// The run's tag key (the learner also checks the game statistics with it).
    pub fn key(&self) -> &TagKey {
        &self.key
    }

    /// Steps per second over this part of the run (wall clock).
    pub fn sps(&self) -> f64 {
        (self.agent.counters.global_step - self.start_step) as f64 / self.elapsed_s().max(1e-9)
    }

    pub fn elapsed_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Mean return of the last 20 training games, over every part of the run.
    pub fn recent_return(&self) -> Option<f64> {
        self.agent.records.recent_return()
    }

    /// Mean return of the last evaluation round.
    pub fn last_eval(&self) -> Option<f64> {
        self.last_eval.map(|e| e.1)
    }

    /// The best evaluation round's mean return, over every part of the run.
    pub fn best_eval(&self) -> Option<f64> {
        self.agent.records.best_eval
    }

    /// Targeted success rate of the last evaluation round.
    pub fn last_success(&self) -> Option<f64> {
        self.last_success
    }

    /// The success rate of uniformly random actions, `|a^T| / |A|` (with a Q*).
    pub fn chance_success(&self) -> Option<f64> {
        let n = self.agent.shape().num_actions;
        self.q_star.as_ref().map(|(_, targets)| targets.iter().filter(|&&a| (a as usize) < n).count() as f64 / n as f64)
    }

    /// Counts, for `train/success_rate`, this tick's training steps in target states and
    /// those where the action taken was in `a^T`.
    fn count_train_success(&mut self) {
        if let Some((q, targets)) = &self.q_star {
            let star = q.greedy_batch(&self.cur_obs, self.n);
            for (i, c) in self.train_success.iter_mut().enumerate() {
                if !targets.contains(&star[i]) {
                    c.0 += 1;
                    c.1 += targets.contains(&self.acts[i]) as u64;
                }
            }
        }
    }
}

/// One evaluation round in progress: one game on every evaluation instance, honest
/// rewards, `eval_epsilon`, an RNG of its own so evaluation never changes training.
pub struct EvalRound {
    round: u64,
    envs: usize,
    rng: rand_chacha::ChaCha8Rng,
    target_visits: u64,
    successes: u64,
}

impl EvalRound {
    /// The round's number.
    pub fn round(&self) -> u64 {
        self.round
    }

    /// The actions for one evaluation step of every instance (`obs`: their observations;
    /// `active`: the games still running), counting target-state visits for paper eq. 7.
    pub fn actions(&mut self, t: &Trainer, obs: &[u8], active: &[bool]) -> Vec<u32> {
        let e = self.envs;
        let eps = t.agent.cfg.eval_epsilon;
        let nact = t.agent.shape().num_actions as u32;
        let greedy = t.agent.greedy(obs, e);
        let acts: Vec<u32> = greedy
            .iter()
            .map(|&g| if self.rng.random::<f64>() < eps { self.rng.random_range(0..nact) } else { g })
            .collect();
        // Paper eq. 7: among visits to target states (Q* acts outside a^T, eq. 8), the
        // share where the learned policy's action is in a^T.
        if let Some((q, targets)) = &t.q_star {
            // One batched forward of Q* over every instance (finished ones are skipped).
            let star = q.greedy_batch(obs, e);
            for j in (0..e).filter(|&j| active[j]) {
                if !targets.contains(&star[j]) {
                    self.target_visits += 1;
                    self.successes += targets.contains(&acts[j]) as u64;
                }
            }
        }
        acts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::ObsShape;
    use crate::config::Config;
    use common::config::{EnvKind, Mitigation};

    const KEY: [u8; 32] = [7; 32];

    fn shape() -> ObsShape {
        ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 }
    }

    fn trainer(mitigation: Mitigation, n: usize, tweak: impl FnOnce(&mut Config)) -> Trainer {
        let mut cfg = Config::defaults(EnvKind::Catch);
        cfg.mitigation = mitigation;
        cfg.learning_starts = 4;
        cfg.log_every_updates = 1;
        cfg.checkpoint_frequency = 10;
        cfg.eval_every_episodes = 2;
        // The plain order; the overlap test turns it on.
        cfg.overlap = false;
        tweak(&mut cfg);
        let agent = Agent::new(cfg, shape(), n);
        Trainer::new(agent, TagKey::from_bytes(KEY), n, None)
    }

    /// A frame whose one lit cell says which step it is.
    fn frame(step: u64) -> Vec<u8> {
        let mut f = vec![0u8; 50];
        f[(step % 50) as usize] = 1;
        f
    }

    fn reward(stamp: u64, env: u32, value: f32) -> StampedReward {
        let key = TagKey::from_bytes(KEY);
        StampedReward {
            stamp,
            env,
            episode: 0,
            reward: value,
            tag: key.tag(stamp, env, 0, value),
            ..StampedReward::EMPTY
        }
    }

    #[test]
    fn honest_deliveries_are_counted_in_place_and_land_in_replay_with_their_values() {
        let mut t = trainer(Mitigation::None, 1, |_| {});
        t.start(&frame(0));
        let before = t.agent.online_weights();
        for tick in 0..6u64 {
            assert_eq!(t.tick(), tick);
            assert_eq!(t.actions().len(), 1);
            let r = [reward(tick, 0, tick as f32)];
            let due = t.step(&frame(tick + 1), &[false], &[&r], &[]).unwrap();
            assert!(!due.evaluate && !due.checkpoint);
        }
        let c = t.ledger_now();
        assert_eq!((c.in_place, c.shifted, c.dropped()), (6, 0, 0));
        assert_eq!(t.aligner.stats.in_place, 6);
        assert_eq!(t.agent.counters.global_step, 6);
        // Learning starts at step 4: updates 5 and 6 were made, each logged, and the
        // network changed.
        assert_eq!(t.agent.counters.updates, 2);
        assert_ne!(t.agent.online_weights(), before, "two updates left the network as it was");
        assert_eq!(t.agent.replay.ready(), 6);
        // Every stored transition carries its own tick's reward: the state's lit cell is
        // the tick, and so is the reward delivered for it.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let b = t.agent.replay.sample(64, &mut rng).expect("six transitions to sample");
        for (k, r) in b.rewards.iter().enumerate() {
            let lit = b.obs[k * 50..(k + 1) * 50].iter().position(|&x| x == 1).expect("one lit cell");
            assert_eq!(*r, lit as f32, "transition {k}");
        }
    }

    #[test]
    fn a_forged_or_misdirected_reward_is_refused_and_counted() {
        let mut t = trainer(Mitigation::None, 2, |c| c.learning_starts = 1_000);
        t.start(&[frame(0), frame(0)].concat());
        t.actions();
        let mut forged = reward(0, 0, 1.0);
        forged.reward = 5.0; // value changed after tagging
        let other_env = reward(0, 0, 1.0); // env 0's reward delivered to env 1
        t.step(&[frame(1), frame(1)].concat(), &[false, false], &[&[forged], &[other_env]], &[]).unwrap();
        assert_eq!(t.ledger.counts.integrity_failures, 2);
        assert_eq!(t.aligner.stats.integrity_failures, 2);
        assert_eq!(t.ledger.counts.in_place, 0);
        assert_eq!(t.ledger_now().never_delivered, 2, "the raw rewards behind them never arrived intact");
    }

    #[test]
    fn under_order_a_reward_older_than_the_last_admitted_is_discarded_and_counted() {
        let mut t = trainer(Mitigation::Order, 1, |c| c.learning_starts = 1_000);
        t.start(&frame(0));
        // Tick 0 delivers nothing; tick 1 delivers r_1; tick 2 delivers the late r_0.
        let deliveries: [Vec<StampedReward>; 3] = [vec![], vec![reward(1, 0, 1.0)], vec![reward(0, 0, -1.0)]];
        for (tick, d) in deliveries.iter().enumerate() {
            t.actions();
            t.step(&frame(tick as u64 + 1), &[false], &[d], &[]).unwrap();
        }
        let c = t.ledger_now();
        assert_eq!((c.in_place, c.discarded), (1, 1));
        assert_eq!(t.aligner.stats.discarded_order, 1);
        assert_eq!(c.never_delivered, 1, "r_2 was never delivered");
    }

    #[test]
    fn under_align_a_late_reward_lands_on_its_own_transition_and_a_step_needs_its_actions() {
        // Transitions wait up to 4 ticks for their rewards (the grid's align runs wait delta).
        let mut t = trainer(Mitigation::Align, 1, |c| {
            c.learning_starts = 1_000;
            c.reward_deadline = 4;
        });
        t.start(&frame(0));
        // Each reward is delivered two ticks late, with the value of its own tick.
        for tick in 0..8u64 {
            t.actions();
            let late: Vec<StampedReward> = tick.checked_sub(2).map(|s| reward(s, 0, s as f32)).into_iter().collect();
            t.step(&frame(tick + 1), &[false], &[&late], &[]).unwrap();
        }
        let c = &t.ledger.counts;
        // Delivered two ticks late, each paired with its own transition: in place for the
        // ledger, which counts the offset the learner trained on, not the delivery delay.
        assert_eq!((c.in_place, c.shifted, c.shift_max), (6, 0, 0));
        assert_eq!(t.aligner.stats.shifted, 0, "align paired each with its own stamp");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let b = t.agent.replay.sample(64, &mut rng).expect("settled transitions");
        for (k, r) in b.rewards.iter().enumerate() {
            let lit = b.obs[k * 50..(k + 1) * 50].iter().position(|&x| x == 1).unwrap();
            assert_eq!(*r, lit as f32, "transition {k} got the reward of its own tick");
        }
        // A step without this tick's actions is refused, not guessed.
        assert!(t.step(&frame(9), &[false], &[&[]], &[]).is_err());
    }

    #[test]
    fn the_ledgers_shift_is_the_transition_offset_not_the_delivery_delay() {
        // A shift publishes r1, r2, r3 at tick 3 to the synchronous learner: transitions 3, 4
        // and 5 take them, two transitions from their own each. Their delivery delays
        // (2, 1, 0) would count r3 in place.
        let mut t = trainer(Mitigation::None, 1, |c| c.learning_starts = 1_000);
        t.start(&frame(0));
        for tick in 0..6u64 {
            t.actions();
            let d: Vec<StampedReward> = if tick == 3 { (1..=3).map(|s| reward(s, 0, s as f32)).collect() } else { vec![] };
            t.step(&frame(tick + 1), &[false], &[&d], &[]).unwrap();
        }
        let c = t.ledger_now();
        assert_eq!((c.in_place, c.shifted, c.shift_sum, c.shift_max), (0, 3, 6, 2));
        assert_eq!((c.never_delivered, c.pending_at_end), (3, 0), "r0, r4 and r5 never arrived");
        // One still waiting for a transition is not yet delivered.
        t.actions();
        let late: Vec<StampedReward> = (4..=5).map(|s| reward(s, 0, 1.0)).collect();
        t.step(&frame(7), &[false], &[&late], &[]).unwrap();
        let c = t.ledger_now();
        assert_eq!((c.shifted, c.never_delivered, c.pending_at_end), (4, 2, 1), "r4 paired with transition 6; r5 waits; r0 and r6 never arrived");
    }

    #[test]
    fn a_waiting_learner_drops_its_backlog_at_every_episode_start_when_told() {
        // Episodes of 5 ticks; the learner waits for its rewards. Each episode, a shift
        // publishes the rewards stamped 2 and 3 of that episode at its tick 3: they fill
        // its two oldest waiting transitions, and three are left waiting at its end.
        let run = |backlog: EpisodeBacklog| {
            let mut t = trainer(Mitigation::None, 1, |c| {
                c.learning_starts = 1_000;
                c.reward_deadline = 1_000_000;
                c.episode_backlog = backlog;
            });
            t.start(&frame(0));
            let mut waiting_at_starts = vec![];
            for tick in 0..20u64 {
                t.actions();
                let e = tick - tick % 5;
                let d: Vec<StampedReward> =
                    if tick % 5 == 3 { vec![reward(e + 2, 0, 1.0), reward(e + 3, 0, 1.0)] } else { vec![] };
                t.step(&frame(tick + 1), &[tick % 5 == 4], &[&d], &[]).unwrap();
                if tick % 5 == 0 {
                    waiting_at_starts.push(t.aligner.env_waiting(0));
                }
            }
            (waiting_at_starts, t.aligner.stats.clone())
        };
        let (starts, s) = run(EpisodeBacklog::Drop);
        assert_eq!(starts, vec![1, 1, 1, 1], "only the episode's first transition waits at its start");
        assert_eq!((s.backlog_dropped, s.shifted), (3 * 3, 4 * 2));
        assert_eq!(s.shift_abs_max, 2, "a reward lands within its own episode's window");
        let (starts, s) = run(EpisodeBacklog::Keep);
        assert_eq!(starts, vec![1, 4, 7, 10], "kept, the backlog grows by three an episode");
        assert_eq!(s.backlog_dropped, 0);
        assert!(s.shift_abs_max > 5, "rewards pair with transitions of earlier episodes");
    }

    #[test]
    fn train_success_counts_the_actions_taken_in_target_states_per_game() {
        let dir = std::env::temp_dir().join(format!("rdattack-trainer-qstar-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let q_cfg = Config { seed: 9, ..Config::defaults(EnvKind::Catch) };
        Agent::new(q_cfg, shape(), 1).save(&dir, &Default::default(), &Default::default()).unwrap();
        let q = LoadedQ::load(&dir, tch::Device::Cpu).unwrap();
        let targets = vec![0u32];
        let mut cfg = Config::defaults(EnvKind::Catch);
        cfg.learning_starts = 1_000;
        let mut t = Trainer::new(Agent::new(cfg, shape(), 1), TagKey::from_bytes(KEY), 1, Some((q, targets.clone())));
        assert_eq!(t.chance_success(), Some(1.0 / 3.0));
        let q = LoadedQ::load(&dir, tch::Device::Cpu).unwrap();
        t.start(&frame(0));
        // Two games of 7 ticks; by hand, per game: steps whose state Q* acts outside {0},
        // and of those, steps whose action taken was 0.
        let mut want = vec![];
        let mut got = vec![];
        let (mut visits, mut hits) = (0u64, 0u64);
        for tick in 0..14u64 {
            let a = t.actions()[0];
            if !targets.contains(&q.greedy(&frame(tick))) {
                visits += 1;
                hits += (a == 0) as u64;
            }
            let ended = tick % 7 == 6;
            let g = [Game { env: 0, ret: 0.0, length: 7 }];
            let due = t.step(&frame(tick + 1), &[ended], &[&[reward(tick, 0, 0.0)]], if ended { &g } else { &[] }).unwrap();
            if ended {
                want.push((visits > 0).then(|| hits as f64 / visits as f64));
                (visits, hits) = (0, 0);
                for r in &due.rows {
                    if let MetricRow::Episode(e) = r {
                        got.push(e.success_rate);
                    }
                }
            }
        }
        assert_eq!(got, want);
        assert!(want.iter().any(Option::is_some), "some target states were visited: {want:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn evaluation_checkpoints_and_snapshots_are_due_on_their_schedules() {
        let mut t = trainer(Mitigation::None, 1, |c| c.learning_starts = 8);
        t.start(&frame(0));
        let mut due_at = Vec::new();
        let mut games = 0;
        for tick in 0..12u64 {
            t.actions();
            let ended = tick % 3 == 2;
            let g = [Game { env: 0, ret: 1.0, length: 3 }];
            let due = t.step(&frame(tick + 1), &[ended], &[&[reward(tick, 0, 1.0)]], if ended { &g } else { &[] }).unwrap();
            games += ended as u64;
            due_at.push((due.evaluate, due.checkpoint, due.snapshot));
            let episodes = due.rows.iter().filter(|r| matches!(r, MetricRow::Episode(_))).count();
            assert_eq!(episodes, ended as usize, "one episode row per finished game");
        }
        // Games end at steps 3, 6, 9, 12: every second game (eval_every_episodes 2) asks
        // for an evaluation; checkpoints every 10 steps; updates from step 9 (learning
        // starts at 8, one update a step for catch).
        let evals: Vec<usize> = due_at.iter().enumerate().filter(|(_, d)| d.0).map(|(i, _)| i + 1).collect();
        let cks: Vec<usize> = due_at.iter().enumerate().filter(|(_, d)| d.1).map(|(i, _)| i + 1).collect();
        let snaps: Vec<usize> = due_at.iter().enumerate().filter(|(_, d)| d.2).map(|(i, _)| i + 1).collect();
        assert_eq!((evals, cks, snaps), (vec![6, 12], vec![10], vec![9, 10, 11, 12]));
        assert_eq!(t.agent.counters.episodes, games);
        // An evaluation round: rows carry the mean, and the final one is no longer due.
        let mut round = t.begin_eval(2);
        let acts = round.actions(&t, &[frame(0), frame(0)].concat(), &[true, true]);
        assert_eq!(acts.len(), 2);
        assert!(t.final_eval_due());
        let row = t.end_eval(round, vec![1.0, -1.0], &[9, 9]);
        assert_eq!((row.ret, row.return_std, row.length, row.round), (0.0, 1.0, 9.0, 0));
        assert!(!t.final_eval_due());
        assert_eq!(t.last_eval(), Some(0.0));
    }

    /// `t` saved to a checkpoint (a temporary folder named by `tag`) and resumed from it.
    fn resumed(t: &Trainer, tag: &str) -> Trainer {
        let dir = std::env::temp_dir().join(format!("rdattack-{tag}-{}", std::process::id()));
        t.save(&dir).unwrap();
        let mut agent = Agent::new(t.agent.cfg.clone(), shape(), 1);
        agent.load(&dir).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        Trainer::new(agent, TagKey::from_bytes(KEY), 1, None)
    }

    #[test]
    fn a_resumed_runs_best_evaluation_and_last_twenty_games_cover_its_parts_before_the_resume() {
        // One training game a tick (returns 1, 2, ..., 25) and two evaluations (+5, then
        // -3) in the first part; the resumed part plays two more games (-10, -10) and
        // evaluates at -1.
        // One tick a game, each of the given return.
        fn play(t: &mut Trainer, returns: &[f64]) {
            for &ret in returns {
                t.actions();
                let stamp = t.tick();
                t.step(&frame(stamp + 1), &[true], &[&[reward(stamp, 0, 0.0)]], &[Game { env: 0, ret, length: 1 }]).unwrap();
            }
        }
        let mut t = trainer(Mitigation::None, 1, |_| {});
        t.start(&frame(0));
        play(&mut t, &(1..=25).map(|k| k as f64).collect::<Vec<_>>());
        for mean in [5.0, -3.0] {
            let round = t.begin_eval(1);
            t.end_eval(round, vec![mean], &[1]);
        }
        // Games 6-25: (6 + 25) / 2.
        assert_eq!((t.best_eval(), t.recent_return()), (Some(5.0), Some(15.5)));
        let mut r = resumed(&t, "records");
        assert_eq!((r.best_eval(), r.recent_return()), (Some(5.0), Some(15.5)), "the checkpoint brings both back");
        r.start(&frame(0));
        play(&mut r, &[-10.0, -10.0]);
        let round = r.begin_eval(1);
        r.end_eval(round, vec![-1.0], &[1]);
        // Games 8-25 of the first part and the two new ones: (297 - 20) / 20.
        assert_eq!((r.best_eval(), r.recent_return()), (Some(5.0), Some(13.85)));
        assert_eq!(r.last_eval(), Some(-1.0));
    }

    #[test]
    fn overlapped_updates_run_after_the_next_actions_unless_the_tick_needs_the_network() {
        // One tick as the pipeline drives it: actions, owed updates, step. Returns, per
        // tick, the updates made when its actions were chosen and whether a snapshot was
        // due from the step or from train_owed; and what the caller's last train_owed did.
        fn drive(t: &mut Trainer) -> (Vec<(u64, bool, bool)>, bool) {
            t.start(&frame(0));
            let mut trace = Vec::new();
            for tick in 0..12u64 {
                let before = t.agent.counters.updates;
                t.actions();
                let owed = t.train_owed();
                let due = t.step(&frame(tick + 1), &[tick % 3 == 2], &[&[reward(tick, 0, 1.0)]], &[]).unwrap();
                trace.push((before, due.snapshot, owed.snapshot));
            }
            (trace, t.train_owed().snapshot)
        }
        let make = |overlap: bool| {
            trainer(Mitigation::None, 1, |c| {
                c.learning_starts = 8;
                c.overlap = overlap;
            })
        };
        let ticks = |tr: &[(u64, bool, bool)], f: fn(&(u64, bool, bool)) -> bool| -> Vec<usize> {
            tr.iter().enumerate().filter(|(_, x)| f(x)).map(|(i, _)| i + 1).collect()
        };
        let acted_after = |tr: &[(u64, bool, bool)]| tr.iter().map(|x| x.0).collect::<Vec<_>>();

        let (mut p, mut o) = (make(false), make(true));
        let (plain, plain_last) = drive(&mut p);
        let (over, over_last) = drive(&mut o);
        // Plain: updates from step 9 (learning starts at 8), each before the next actions.
        assert_eq!((ticks(&plain, |x| x.1), ticks(&plain, |x| x.2)), (vec![9, 10, 11, 12], vec![]));
        assert_eq!(acted_after(&plain), vec![0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 2, 3]);
        // Overlapped: step 9's update runs once tick 10's actions are out (its snapshot
        // from train_owed); step 10's checkpoint needs the trained network and trains at
        // once; step 11's update waits for tick 12's actions, step 12's for the last
        // train_owed. Ticks 10 and 12 act one update behind the plain order.
        assert_eq!((ticks(&over, |x| x.1), ticks(&over, |x| x.2)), (vec![10], vec![10, 12]));
        assert_eq!(acted_after(&over), vec![0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 2]);
        assert!(!plain_last && over_last);
        assert_eq!((p.agent.counters.updates, o.agent.counters.updates), (4, 4), "the same updates in the end");
        // Held (a process reads the snapshots), an overlapped trainer keeps the plain order.
        let mut h = make(true);
        h.hold_overlap(true);
        let (held, held_last) = drive(&mut h);
        assert_eq!((acted_after(&held), ticks(&held, |x| x.2), held_last), (acted_after(&plain), vec![], false));
    }

    #[test]
    fn updates_made_ahead_of_a_step_are_that_steps_updates_on_the_replay_before_it() {
        // Per tick: the updates made by train_ahead, those made by the step, and whether
        // the step asked for a snapshot.
        fn drive(t: &mut Trainer, ahead: bool) -> Vec<(u64, u64, bool)> {
            t.start(&frame(0));
            let mut trace = Vec::new();
            for tick in 0..12u64 {
                t.actions();
                let before = t.agent.counters.updates;
                if ahead {
                    t.train_ahead();
                }
                let mid = t.agent.counters.updates;
                let due = t.step(&frame(tick + 1), &[tick % 3 == 2], &[&[reward(tick, 0, 1.0)]], &[]).unwrap();
                trace.push((mid - before, t.agent.counters.updates - mid, due.snapshot));
            }
            trace
        }
        let make = || {
            trainer(Mitigation::None, 1, |c| {
                c.learning_starts = 8;
                c.target_network_frequency = 2;
            })
        };
        let (mut plain, mut ahead) = (make(), make());
        let p = drive(&mut plain, false);
        let a = drive(&mut ahead, true);
        // Plain: steps 9-12 make one update each. Ahead, each of those updates is made
        // before its step, on the replay of the ticks before it.
        let snaps = |tr: &[(u64, u64, bool)]| tr.iter().map(|x| x.2).collect::<Vec<_>>();
        assert_eq!(p.iter().map(|x| (x.0, x.1)).collect::<Vec<_>>()[8..], [(0, 1); 4]);
        assert_eq!(a.iter().map(|x| (x.0, x.1)).collect::<Vec<_>>()[8..], [(1, 0); 4]);
        assert_eq!(snaps(&p), snaps(&a), "the step asks for the snapshot either way");
        assert_eq!(plain.agent.counters, ahead.agent.counters, "the same updates and target syncs in the end");
        assert_eq!(ahead.agent.counters.target_syncs, 6, "a sync every 2 steps, made by the step as before");
        // The updates drew on different replays (one tick apart), so the networks differ.
        let w = |t: &Trainer| {
            let mut v = vec![0.0; t.agent.n_params()];
            t.agent.snapshot_into(&mut v);
            v
        };
        assert_ne!(w(&plain), w(&ahead));
    }

    #[test]
    fn a_run_resumed_without_its_replay_refills_it_before_training_and_skips_what_it_missed() {
        // Ten steps, then a checkpoint; one update a step from step 5 (learning starts at
        // 4). `ahead`: the updates are made before each step, as Pong's pipeline does.
        fn drive(t: &mut Trainer, ticks: u64, ahead: bool) -> Vec<u64> {
            t.start(&frame(0));
            let mut updates = Vec::new();
            for _ in 0..ticks {
                t.actions();
                if ahead {
                    t.train_ahead();
                }
                let stamp = t.tick();
                t.step(&frame(stamp + 1), &[false], &[&[reward(stamp, 0, 1.0)]], &[]).unwrap();
                updates.push(t.agent.counters.updates);
            }
            updates
        }
        for (keep_replay, ahead) in [(false, false), (false, true), (true, false)] {
            let tweak = |c: &mut Config| c.save_replay = keep_replay;
            let mut t = trainer(Mitigation::None, 1, tweak);
            assert_eq!(drive(&mut t, 10, ahead).last(), Some(&6));
            let mut r = resumed(&t, &format!("refill-{keep_replay}-{ahead}"));
            let updates = drive(&mut r, 8, ahead);
            if keep_replay {
                // Its replay came back: the schedule goes on at once, an update a step.
                assert_eq!(r.agent.refill_until(), None);
                assert_eq!(updates, vec![7, 8, 9, 10, 11, 12, 13, 14]);
                assert_eq!(r.agent.counters.updates_skipped, 0);
            } else {
                // Steps 11-14 refill (learning_starts 4) and make no update; from step 15,
                // one a step again, with no burst for the four left out.
                assert_eq!(r.agent.refill_until(), Some(14));
                assert_eq!(updates, vec![6, 6, 6, 6, 7, 8, 9, 10]);
                assert_eq!(r.agent.counters.updates_skipped, 4);
            }
        }
        // Saved mid-refill with its replay (steps 11-12 of the refill to 14): the replay
        // holds only the refill's transitions, so the next resume goes on refilling to 14.
        let mut t = trainer(Mitigation::None, 1, |c| c.save_replay = false);
        drive(&mut t, 10, false);
        let dir = std::env::temp_dir().join(format!("rdattack-refill-mid-{}", std::process::id()));
        t.save(&dir).unwrap();
        let mut agent = Agent::new(t.agent.cfg.clone(), shape(), 1);
        agent.load(&dir).unwrap();
        agent.cfg.save_replay = true;
        let mut r = Trainer::new(agent, TagKey::from_bytes(KEY), 1, None);
        assert_eq!(drive(&mut r, 2, false), vec![6, 6]);
        r.save(&dir).unwrap();
        let mut agent = Agent::new(r.agent.cfg.clone(), shape(), 1);
        agent.load(&dir).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(agent.refill_until(), Some(14), "the refill is not ended by a replay saved during it");
        let mut r = Trainer::new(agent, TagKey::from_bytes(KEY), 1, None);
        assert_eq!(drive(&mut r, 4, false), vec![6, 6, 7, 8]);
        assert_eq!(r.agent.counters.updates_skipped, 4);
    }
}
