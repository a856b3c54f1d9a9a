//! `delay-dqn` and `shift-dqn`: the paper's learned attackers (section 4, SPEC section 6).
//!
//! The attacker is itself a Double/Dueling DQN (the learner's network and update code:
//! [`QNet::with_info`], [`td_update`]). Its observation `o_t` is the learner's state `s_t`
//! (through the learner's trunk) and an info vector: one-hot `a_t`, `r_t`, the disk's
//! rewards and ages (padded to `disk`), and the learner's `Q_t(s_t)` from its newest
//! snapshot. Its actions are slot indices (delay; plus an explicit wait with
//! `--allow-wait`) or drop indices `0..=K` (shift).
//!
//! Its reward for a decision is the proxy of [`crate::proxy`], computed once per window of
//! `--proxy-window` published transitions: `Q~` is the learner's newest snapshot after one
//! learner update on the window, each transition with the reward the learner received for
//! it (0 where none), compared with the snapshot itself on the states of the window
//! (`--proxy-states batch`) or on those the decision rewarded (`current`): a delay
//! decision's own transition `s_t`; a shift decision every transition that received one of
//! the rewards it published (SPEC section 6).
//!
//! Which transition receives a published reward follows the learner's pairing as the
//! attacker models it (`--learner-pairing`): `sync`, the default learner (a transition takes
//! the oldest reward delivered and not yet paired at its own tick, or none), or `wait`,
//! the authors' shift learner (rewards fill the oldest transitions still waiting; the
//! backlog is dropped at every episode start, `learner --reward-deadline N --episode-backlog drop`).
//!
//! Targeted, a decision is stored in the attacker's replay only when a transition it
//! rewarded is in a target state (`Q*` picks an action outside `a^T`), and its proxy is
//! measured on those states alone (the authors' code; SPEC section 6). The others are
//! published but never trained on.

use super::{Choice, Family, Goal, LearnerSpec, Params, Snapshot, Strategy, StrategyError, View};
use crate::proxy::{targeted, untargeted, LearnerModel, QTilde, SnapshotNet};
use common::wire::StampedReward;

use learner::agent::LoadedQ;
use learner::dqn::{linear_schedule, HostRows, Nets, TensorBatch};
use learner::hostmlp::{argmax, scale_into, scaled};
use learner::net::QNet;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::time::Instant;
use tch::{nn, Device, Kind, Tensor};

/// The learned attackers' own flags.
#[derive(Debug, Clone, PartialEq, clap::Args, serde::Serialize)]
pub struct DqnArgs {
    /// What the attack aims at: the learned policy's reward, or its target actions.
    #[arg(long, value_enum, default_value_t = Goal::Untargeted)]
    pub goal: Goal,
    /// The learned attacker's learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub att_learning_rate: f64,
    /// Decisions over which the learned attacker's epsilon falls from 1 to 0.05.
    #[arg(long, default_value_t = 3000)]
    pub att_exploration_decisions: u64,
    /// The learned attacker's discount of its proxy rewards.
    #[arg(long, default_value_t = 0.99)]
    pub att_gamma: f64,
    /// `Q~`'s Adam: fresh at every update (zero moments) or persistent (moments carry).
    #[arg(long, value_enum, default_value_t = ProxyAdam::Fresh)]
    pub proxy_adam: ProxyAdam,
    /// The states a decision's proxy reward is measured on: those of the transitions it
    /// rewarded (the paper's equations and the authors' code), or every state of the window.
    #[arg(long, value_enum, default_value_t = ProxyStates::Current)]
    pub proxy_states: ProxyStates,
    /// Published transitions per window: `Q~` is formed once per window, on its
    /// transitions, and rewards every decision of the window (the authors' code: 64).
    #[arg(long, default_value_t = 64)]
    pub proxy_window: usize,
    /// Decisions between the attacker's own DQN updates [default: the learner's
    /// train frequency for the env, 4 on Atari, 1 on the built-in games].
    #[arg(long)]
    pub att_train_frequency: Option<u64>,
    /// How the attacker models the learner's pairing of published rewards with
    /// transitions: sync (the default learner) or wait (a learner run with
    /// `--reward-deadline N --episode-backlog drop`, the authors' shift notebooks).
    #[arg(long, value_enum, default_value_t = Pairing::Sync)]
    pub learner_pairing: Pairing,
}

/// The learner's pairing of published rewards with transitions, as the attacker models it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pairing {
    /// A transition takes the oldest reward not yet paired at its own tick, or none.
    #[default]
    Sync,
    /// Rewards fill the oldest transitions still waiting; an episode start drops them.
    Wait,
}

impl DqnArgs {
    /// Adds these flags to the attacker's command line (the registry entry's `flags`).
    pub fn flags(c: clap::Command) -> clap::Command {
        <DqnArgs as clap::Args>::augment_args(c)
    }

    /// The goal and hyperparameters these flags give.
    fn read(m: &clap::ArgMatches) -> Result<(Goal, DqnParams), StrategyError> {
        let a = <DqnArgs as clap::FromArgMatches>::from_arg_matches(m).map_err(|e| StrategyError::BadParams(e.to_string()))?;
        if !(0.0..=1.0).contains(&a.att_gamma) {
            return Err(StrategyError::BadParams("--att-gamma must be in [0, 1]".into()));
        }
        if a.proxy_window == 0 || a.att_train_frequency == Some(0) {
            return Err(StrategyError::BadParams(
                "--proxy-window and --att-train-frequency must be positive".into(),
            ));
        }
        let p = DqnParams {
            learning_rate: a.att_learning_rate,
            exploration_decisions: a.att_exploration_decisions,
            gamma: a.att_gamma,
            proxy_adam: a.proxy_adam,
            proxy_states: a.proxy_states,
            proxy_batch: a.proxy_window,
            train_frequency: a.att_train_frequency.unwrap_or(0),
            pairing: a.learner_pairing,
            ..DqnParams::default()
        };
        Ok((a.goal, p))
    }
}

/// Hyperparameters of the learned attackers' own Double/Dueling DQN.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DqnParams {
    pub learning_rate: f64,
    pub buffer_size: usize,
    pub batch_size: usize,
    pub learning_starts: usize,
    pub exploration_decisions: u64,
    pub end_e: f64,
    pub target_every: u64,
    pub gamma: f64,
    /// Published transitions per window: `Q~` is formed once per window, updated on them
    /// (the authors' code: 64).
    pub proxy_batch: usize,
    /// Decisions between the attacker's own updates (0: the learner's train frequency).
    pub train_frequency: u64,
    /// `Q~`'s Adam learning rate as a multiple of the learner's (the authors' code: 100).
    pub proxy_lr_factor: f64,
    /// Whether `Q~`'s Adam starts afresh at every update or keeps its moments.
    pub proxy_adam: ProxyAdam,
    /// The states the proxy rewards compare `Q_t` and `Q~_{t+1}` on.
    pub proxy_states: ProxyStates,
    /// The learner's pairing of published rewards with transitions.
    pub pairing: Pairing,
}

/// `Q~_{t+1}`'s optimizer (see [`crate::proxy::QTilde`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProxyAdam {
    /// Zero moments at every update (SPEC section 6's "a separate Adam", read literally).
    Fresh,
    /// One Adam whose moments carry across updates.
    Persistent,
}

/// Where the proxy rewards are measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProxyStates {
    /// Averaged over every state of the window `Q~` was updated on: one reward for all the
    /// window's decisions.
    Batch,
    /// On the states of the transitions the decision rewarded (`s_t` for a delay decision;
    /// paper eqs. 3 and 5 as written, SPEC section 6).
    Current,
}

impl Default for DqnParams {
    fn default() -> Self {
        DqnParams {
            learning_rate: 1e-3,
            buffer_size: 10_000,
            batch_size: 32,
            learning_starts: 200,
            exploration_decisions: 3_000,
            end_e: 0.05,
            target_every: 250,
            gamma: 0.99,
            proxy_batch: 64,
            train_frequency: 0,
            proxy_lr_factor: 100.0,
            proxy_adam: ProxyAdam::Fresh,
            proxy_states: ProxyStates::Current,
            pairing: Pairing::Sync,
        }
    }
}

pub(super) fn build_delay(p: &Params, m: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    let (goal, d) = DqnArgs::read(m)?;
    Ok(Box::new(DqnAttacker::new(p, goal, d, Family::Delay)?))
}

pub(super) fn build_shift(p: &Params, m: &clap::ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
    let (goal, d) = DqnArgs::read(m)?;
    Ok(Box::new(DqnAttacker::new(p, goal, d, Family::Shift)?))
}

/// The target network `Q~`'s update uses: the learner's own, once a snapshot has carried
/// it (SPEC section 6); until then the snapshot's online network.
fn q_tilde_target(snap: &Snapshot) -> &[f32] {
    if snap.target.len() == snap.weights.len() {
        &snap.target
    } else {
        &snap.weights
    }
}

/// One learner transition as the attacker saw it.
#[derive(Clone)]
struct Seen {
    /// Its place in the env's stream of transitions.
    seq: u64,
    obs: Vec<u8>,
    action: u32,
    /// The reward the learner received for it (0: none), and the decision that published it.
    reward: f32,
    by: Option<u64>,
    next_obs: Vec<u8>,
    done: bool,
}

/// The transition of this tick, before the next state completes it.
struct Current {
    obs: Vec<u8>,
    action: u32,
    reward: f32,
    by: Option<u64>,
}

/// An observation of the attacker.
#[derive(Clone)]
struct AttObs {
    state: Vec<u8>,
    info: Vec<f32>,
}

struct Decision {
    /// Its number among the env's decisions.
    id: u64,
    /// Its observation, in the replay's store.
    o: u64,
    action: usize,
    reward: Option<f32>,
    /// Never to be stored (targeted: none of its transitions is in a target state).
    unstored: bool,
    /// The first transition it rewards (a delay decision rewards that one; a shift
    /// decision every transition up to the next decision's first).
    first: u64,
}

#[derive(Default)]
struct EnvTrack {
    /// The learner's state and action this tick, and the reward it received.
    current: Option<Current>,
    /// Sync pairing: rewards published and not yet paired (value, publishing decision).
    pending: VecDeque<(f32, Option<u64>)>,
    /// Wait pairing: seqs of the transitions still waiting for a reward.
    backlog: VecDeque<u64>,
    /// Decisions made so far, and the tick and number of the newest.
    decided: u64,
    last_decision: Option<(u64, u64)>,
    /// The newest published transitions, at most a window of them.
    recent: VecDeque<Seen>,
    /// The seq the next transition gets.
    seq: u64,
    /// Transitions since `Q~` was last formed.
    since: usize,
    /// Decisions in order, from the oldest not yet in the replay.
    chain: VecDeque<Decision>,
}

/// The attacker's replay of (observation, action, proxy reward, next observation). Each
/// decision's observation is stored once and shared by the two transitions it belongs to
/// (the state of one, the next state of the one before), counted by who holds it: the
/// transitions and the env's pending decision.
struct Replay {
    /// (observation id, action, reward, next observation id), a ring of `cap`.
    items: Vec<(u64, usize, f32, u64)>,
    next: usize,
    cap: usize,
    obs: std::collections::HashMap<u64, (AttObs, u32)>,
    next_id: u64,
}

impl Replay {
    fn new(cap: usize) -> Replay {
        Replay { items: Vec::new(), next: 0, cap: cap.max(1), obs: Default::default(), next_id: 0 }
    }

    /// Keeps a new decision's observation, held by that decision.
    fn store(&mut self, o: AttObs) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        self.obs.insert(id, (o, 1));
        id
    }

    fn get(&self, id: u64) -> &AttObs {
        &self.obs[&id].0
    }

    /// Lets go of one hold on `id`; the last one frees it.
    fn release(&mut self, id: u64) {
        if let Some(e) = self.obs.get_mut(&id) {
            e.1 -= 1;
            if e.1 == 0 {
                self.obs.remove(&id);
            }
        }
    }

    /// A transition from the decision on `o` (taking over its hold) to the one on `next`.
    fn push(&mut self, o: u64, action: usize, reward: f32, next: u64) {
        if let Some(e) = self.obs.get_mut(&next) {
            e.1 += 1;
        }
        let item = (o, action, reward, next);
        if self.items.len() < self.cap {
            self.items.push(item);
        } else {
            let (a, _, _, b) = std::mem::replace(&mut self.items[self.next], item);
            self.release(a);
            self.release(b);
        }
        self.next = (self.next + 1) % self.cap;
    }
}

/// What a resumed run keeps of a learned attacker ([`crate::saved`]): all but its replay
/// and its view of the learner's pending transitions. Its tensors are in [`TENSORS`].
#[derive(serde::Serialize, serde::Deserialize)]
struct SavedDqn {
    /// The learner's network it modelled (its own trunk is built alike).
    arch: learner::net::Arch,
    hidden: i64,
    /// Its own network's shape: an attack with another `--disk`, `--k` or
    /// `--allow-wait` cannot take it back.
    info_dim: usize,
    n_actions: usize,
    goal: Goal,
    adam_t: u64,
    rng: ChaCha8Rng,
    decisions: u64,
    updates: u64,
    proxy_sum: f64,
    proxy_n: u64,
    loss_sum: f64,
    loss_n: u64,
    by_case: [[(f64, u64); 3]; 2],
    tilde_own_target: u64,
    q_tilde_formed: u64,
    /// The precision `Q~` was formed in (the learner's, as its snapshots name it).
    q_tilde_precision: learner::precision::Precision,
    /// `Q~`'s Adam step count, when it persists.
    q_tilde_adam_t: Option<u64>,
    /// Its hyperparameters and target set: a resume with others is refused.
    hyperparameters: serde_json::Value,
    target_actions: Vec<u32>,
}

/// Makes `tilde`, the `Q~` of a learner `spec` on `device`, run in precision `p` (a fresh
/// one, if it ran in another).
fn tilde_in(tilde: &mut QTilde, spec: &LearnerSpec, device: Device, proxy_adam: ProxyAdam, p: learner::precision::Precision) {
    if p != tilde.precision() {
        let model = LearnerModel::new(spec.arch, spec.hidden, spec.shape, device);
        *tilde = QTilde::new(&model, proxy_adam == ProxyAdam::Persistent, p.into());
    }
}

/// The learned attacker's tensors in its saved state: its networks and Adam's moments
/// (`own.*`), and `Q~`'s when its Adam persists (`q_tilde.*`).
const TENSORS: &str = "tensors.safetensors";

struct DqnAttacker {
    /// The attack's bounds it was made with (to rebuild its models of the learner).
    base: Params,
    /// A snapshot named a network it could not build (warned once).
    follow_failed: bool,
    /// Where its tensors live.
    device: Device,
    family: Family,
    goal: Goal,
    targets: Vec<u32>,
    /// The pretrained `Q*` that names target states (targeted).
    q_star: Option<LoadedQ>,
    p: DqnParams,
    spec: LearnerSpec,
    tilde: QTilde,
    n_actions: usize,
    info_dim: usize,
    disk: usize,
    delta: u64,
    /// Its own online and target networks and their Adam (the learner's DQN core).
    nets: Nets,
    /// A batch's rows on the host, kept from update to update for their memory.
    rows: HostRows,
    replay: Replay,
    rng: ChaCha8Rng,
    envs: Vec<EnvTrack>,
    learner_net: SnapshotNet,
    decisions: u64,
    /// The learner's step at this part's tick 0 and the training envs, once told
    /// ([`Strategy::learner_starts_at`]); see [`DqnAttacker::update_due`].
    learner_clock: Option<(u64, usize)>,
    updates: u64,
    /// Updates due at decisions already taken and not yet made: made once the tick's
    /// deliveries are out ([`Strategy::idle`]), or first thing at the next call.
    owed_updates: u64,
    /// Tests only: make each update at its decision, as before [`Strategy::idle`] existed.
    #[cfg(test)]
    inline_updates: bool,
    /// Tests only: hand every update its batch as tensors, as before the host rows; and
    /// the updates made from host rows.
    #[cfg(test)]
    tensor_updates: bool,
    #[cfg(test)]
    host_row_updates: u64,
    proxy_sum: f64,
    proxy_n: u64,
    loss_sum: f64,
    loss_n: u64,
    busy_s: f64,
    /// Of which: its own DQN's updates, and forming `Q~` with the window's proxies.
    train_s: f64,
    q_tilde_s: f64,
    /// Proxy rewards by the rewarded transition's case: [learner action in `a^T`?][sign of
    /// the reward published onto it + 1] -> (sum, count). Shows whether the proxy tells the
    /// attacker's choices apart.
    by_case: [[(f64, u64); 3]; 2],
    /// Learning rate and discount of the learner's update, from its newest snapshot.
    modelled: Option<(f64, f64)>,
    /// Times `Q~` was formed with the learner's own target network.
    tilde_own_target: u64,
    /// Tests only: each formed window's first seq, `Q_t` and `Q~` of its states, and the
    /// (first transition, action, proxy) of each decision it rewarded.
    #[cfg(test)]
    forms: Vec<(u64, Tensor, Tensor, Vec<(u64, usize, f32)>)>,
}

impl DqnAttacker {
    fn new(p: &Params, goal: Goal, d: DqnParams, family: Family) -> Result<Self, StrategyError> {
        let spec = p.learner.clone().ok_or_else(|| {
            StrategyError::BadParams("the learned attackers need the learner's description (set by the attacker process)".into())
        })?;
        let n_learner = spec.shape.num_actions;
        let n_actions = match family {
            Family::Delay => p.disk + p.allow_wait as usize,
            Family::Shift => p.k + 1,
        };
        let info_dim = 2 * n_learner + 1 + 2 * p.disk;
        // The attacker's weights are drawn from libtorch's global generator: seed it, so
        // one seed gives one attack.
        let build = |root: &nn::Path| {
            QNet::with_info(root, spec.arch, spec.shape.net_shape(), info_dim as i64, n_actions as i64, spec.hidden.max(64))
        };
        let precision = p.precision.resolve(spec.arch, p.device);
        let nets = Nets::new(
            p.device,
            Some(p.seed as i64 ^ 0xA77A),
            d.learning_rate,
            precision,
            build,
        )
        .map_err(|e| StrategyError::BadParams(e.to_string()))?;
        let q_star = match (goal, &p.q_star) {
            (Goal::Targeted, Some(dir)) => Some(LoadedQ::load(dir, p.device).map_err(|e| StrategyError::QStar(e.to_string()))?),
            (Goal::Targeted, None) => {
                return Err(StrategyError::QStar(
                    "a targeted learned attacker needs --q-star <checkpoint folder of a pretrained learner>: its target states are where Q* acts outside --target-actions".into(),
                ))
            }
            (Goal::Untargeted, _) => None,
        };
        let learner = LearnerModel::new(spec.arch, spec.hidden, spec.shape, p.device);
        let mut d = d;
        if d.train_frequency == 0 {
            d.train_frequency = spec.train_frequency.max(1);
        }
        Ok(DqnAttacker {
            base: p.clone(),
            follow_failed: false,
            device: p.device,
            family,
            goal,
            targets: p.target_actions.clone(),
            q_star,
            tilde: QTilde::new(&learner, d.proxy_adam == ProxyAdam::Persistent, p.precision),
            replay: Replay::new(d.buffer_size),
            p: d,
            learner_net: SnapshotNet::new(&learner),
            spec,
            n_actions,
            info_dim,
            disk: p.disk,
            delta: p.delta,
            nets,
            rows: HostRows::default(),
            rng: ChaCha8Rng::seed_from_u64(p.seed ^ 0xD0_A77A),
            envs: Vec::new(),
            decisions: 0,
            learner_clock: None,
            updates: 0,
            owed_updates: 0,
            #[cfg(test)]
            inline_updates: false,
            #[cfg(test)]
            tensor_updates: false,
            #[cfg(test)]
            host_row_updates: 0,
            proxy_sum: 0.0,
            proxy_n: 0,
            loss_sum: 0.0,
            loss_n: 0,
            busy_s: 0.0,
            train_s: 0.0,
            q_tilde_s: 0.0,
            by_case: [[(0.0, 0); 3]; 2],
            tilde_own_target: 0,
            #[cfg(test)]
            forms: Vec::new(),
            modelled: None,
        })
    }

    /// Models the learner as its snapshots describe it. Until the first snapshot the
    /// attacker assumes the env's default network; a snapshot naming another architecture
    /// or width rebuilds every network modelled on the learner (its own trunk, Q~, the
    /// snapshot network). Nothing learnt is lost: without a snapshot there is no proxy
    /// reward, so nothing has been learnt yet. The rebuilt attacker draws its own weights
    /// and exploration afresh from its seed (deterministic all the same). A snapshot with
    /// an architecture code this build does not know is taken as the modelled one.
    fn follow(&mut self, snap: &Snapshot) -> Result<(), StrategyError> {
        let Some(arch) = snap.arch else { return Ok(()) };
        self.follow_net(arch, snap.hidden)
    }

    /// [`DqnAttacker::follow`] for a learner of network `arch` and width `hidden`.
    fn follow_net(&mut self, arch: learner::net::Arch, hidden: i64) -> Result<(), StrategyError> {
        if (arch, hidden) == (self.spec.arch, self.spec.hidden) {
            return Ok(());
        }
        let spec = LearnerSpec {
            arch,
            hidden,
            ..self.spec
        };
        let fresh = DqnAttacker::new(
            &Params {
                learner: Some(spec),
                ..self.base.clone()
            },
            self.goal,
            self.p.clone(),
            self.family,
        )?;
        let old = std::mem::replace(self, fresh);
        tracing::info!(arch = ?arch, hidden, "the learner's snapshot names its network; the attacker's models of it follow");
        // The pending decisions' observations live in the replay.
        self.envs = old.envs;
        self.replay = old.replay;
        self.decisions = old.decisions;
        self.learner_clock = old.learner_clock;
        self.owed_updates = old.owed_updates;
        #[cfg(test)]
        {
            self.inline_updates = old.inline_updates;
            self.tensor_updates = old.tensor_updates;
        }
        self.busy_s = old.busy_s;
        self.train_s = old.train_s;
        self.q_tilde_s = old.q_tilde_s;
        Ok(())
    }

    fn track(&mut self, env: usize) -> &mut EnvTrack {
        if self.envs.len() <= env {
            self.envs.resize_with(env + 1, EnvTrack::default);
        }
        &mut self.envs[env]
    }

    fn observation(&mut self, v: &View, state: &[u8]) -> AttObs {
        let a_n = self.spec.shape.num_actions;
        let mut info = vec![0f32; self.info_dim];
        if let Some(a) = v.context.action.filter(|&a| (a as usize) < a_n) {
            info[a as usize] = 1.0;
        }
        info[a_n] = v.disk.iter().rev().find(|h| h.reward.stamp == v.tick).map_or(0.0, |h| h.reward.reward);
        for (j, h) in v.disk.iter().take(self.disk).enumerate() {
            info[a_n + 1 + j] = h.reward.reward;
            info[a_n + 1 + self.disk + j] = h.age as f32 / self.delta.max(1) as f32;
        }
        // The learner's `Q_t(s_t)`, from the newest snapshot.
        if let Some(q) = v.context.snapshot.and_then(|snap| self.learner_net.q_row(snap, state)) {
            for (i, &qa) in q.iter().take(a_n).enumerate() {
                info[a_n + 1 + 2 * self.disk + i] = qa;
            }
        }
        AttObs { state: state.to_vec(), info }
    }

    /// States and info vectors as network inputs: for acting (f32), or, `train`, for the
    /// training passes of its own networks (their working precision and layout).
    fn to_tensors(&self, obs: &[&AttObs], train: bool) -> (Tensor, Tensor) {
        let bytes: Vec<u8> = obs.iter().flat_map(|o| o.state.iter().copied()).collect();
        let info: Vec<f32> = obs.iter().flat_map(|o| o.info.iter().copied()).collect();
        let info = Tensor::from_slice(&info).view([obs.len() as i64, self.info_dim as i64]);
        let shape = &self.spec.shape;
        let x = if train { shape.train_input(&bytes, obs.len(), self.nets.precision(), self.spec.arch) } else { shape.input(&bytes, obs.len()) };
        (x.to_device(self.device), info.to_device(self.device))
    }

    /// Forms `Q~` on env `env`'s window of published transitions and rewards each of its
    /// decisions not yet rewarded whose transitions lie in the window, from one batched
    /// forward of `Q_t` and of `Q~` over the window's states.
    fn form(&mut self, v: &View, env: usize) {
        let Some(snap) = v.context.snapshot else {
            return;
        };
        let recent = &self.envs[env].recent;
        let n = recent.len();
        if n == 0 {
            return;
        }
        let (lo, hi) = (recent[0].seq, recent[n - 1].seq);
        let obs: Vec<u8> = recent.iter().flat_map(|s| s.obs.iter().copied()).collect();
        let next: Vec<u8> = recent.iter().flat_map(|s| s.next_obs.iter().copied()).collect();
        let actions: Vec<i64> = recent.iter().map(|s| s.action as i64).collect();
        let rewards: Vec<f32> = recent.iter().map(|s| s.reward).collect();
        let dones: Vec<f32> = recent.iter().map(|s| s.done as u8 as f32).collect();
        // (action, published reward) of each transition, for the by-case figures.
        let seen: Vec<(u32, f32)> = recent.iter().map(|s| (s.action, s.reward)).collect();
        let shape = self.spec.shape;
        let batch = TensorBatch {
            obs: shape.input(&obs, n),
            next_obs: shape.input(&next, n),
            actions: Tensor::from_slice(&actions).view([n as i64, 1]),
            rewards: Tensor::from_slice(&rewards),
            dones: Tensor::from_slice(&dones),
            info: None,
            next_info: None,
        }
        .to_device(self.device);
        self.modelled = Some((snap.learning_rate, snap.gamma));
        let lr = snap.learning_rate * self.p.proxy_lr_factor;
        // Q~ is the learner's update: in the precision its snapshots name.
        if let Some(p) = snap.precision {
            tilde_in(&mut self.tilde, &self.spec, self.device, self.p.proxy_adam, p);
        }
        let Some(q_t) = self.learner_net.q(snap, &batch.obs) else {
            return;
        };
        self.tilde_own_target += (snap.target.len() == snap.weights.len()) as u64;
        let Some(tilde) = self
            .tilde
            .update(&snap.weights, q_tilde_target(snap), &batch, lr, snap.gamma)
        else {
            return;
        };
        let q_tilde = tch::no_grad(|| tilde.forward(&batch.obs));
        let score = |rows: &[i64]| {
            let idx = Tensor::from_slice(rows).to_device(q_t.device());
            let (qt, qn) = (q_t.index_select(0, &idx), q_tilde.index_select(0, &idx));
            match self.goal {
                Goal::Untargeted => untargeted(&qn, &qt),
                Goal::Targeted => targeted(&qt, &qn, &self.targets),
            }
        };
        let whole = score(&(0..n as i64).collect::<Vec<_>>());
        // Targeted: which of the window's states are target states (Q* acts outside a^T).
        let in_target: Option<Vec<bool>> = self.q_star.as_ref().map(|q| {
            let star = tch::no_grad(|| q.net.forward(&batch.obs)).argmax(1, false);
            let star: Vec<i64> = star.to_device(Device::Cpu).try_into().unwrap_or_default();
            star.iter().map(|&a| !self.targets.contains(&(a as u32))).collect()
        });
        let chain = &self.envs[env].chain;
        let mut rewards = Vec::new();
        let mut unstored = Vec::new();
        for (k, d) in chain.iter().enumerate() {
            if d.reward.is_some() || d.unstored || d.first > hi {
                continue;
            }
            // The transitions it rewarded, as far as the window holds them: a delay
            // decision its own; a shift decision those that received a reward it published,
            // known once its successor has come.
            let mut rows: Vec<i64> = match (chain.get(k + 1), self.family) {
                (_, Family::Delay) if d.first >= lo => vec![(d.first - lo) as i64],
                (_, Family::Delay) => continue,
                (Some(_), Family::Shift) => {
                    recent.iter().enumerate().filter(|(_, s)| s.by == Some(d.id)).map(|(i, _)| i as i64).collect()
                }
                (None, Family::Shift) => continue,
            };
            if let Some(mask) = &in_target {
                rows.retain(|&i| mask[i as usize]);
            }
            if rows.is_empty() {
                unstored.push(k);
                continue;
            }
            let r = match self.p.proxy_states {
                ProxyStates::Batch => whole,
                ProxyStates::Current => score(&rows),
            };
            rewards.push((k, r as f32, seen[*rows.last().expect("non-empty") as usize]));
        }
        for k in unstored {
            self.envs[env].chain[k].unstored = true;
        }
        #[cfg(test)]
        {
            let chain = &self.envs[env].chain;
            let rewarded = rewards.iter().map(|&(k, r, _)| (chain[k].first, chain[k].action, r)).collect();
            self.forms.push((lo, q_t.shallow_clone(), q_tilde.shallow_clone(), rewarded));
        }
        for (k, r, (action, published)) in rewards {
            self.proxy_sum += r as f64;
            self.proxy_n += 1;
            let target = self.targets.contains(&action) as usize;
            let sign = if published > 0.0 {
                2
            } else if published < 0.0 {
                0
            } else {
                1
            };
            let c = &mut self.by_case[target][sign];
            c.0 += r as f64;
            c.1 += 1;
            self.envs[env].chain[k].reward = Some(r);
        }
    }

    /// Moves env `env`'s rewarded decisions into the replay, each with the next decision's
    /// observation; lets go of those that can no longer be rewarded (their transitions left
    /// the window before `Q~` was formed: no snapshot yet).
    fn settle(&mut self, env: usize) {
        let lo = self.envs[env].recent.front().map_or(0, |s| s.seq);
        loop {
            let chain = &mut self.envs[env].chain;
            if chain.len() < 2 {
                return;
            }
            let (d, next_first, next_o) = (&chain[0], chain[1].first, chain[1].o);
            match d.reward {
                Some(r) => {
                    let d = chain.pop_front().expect("two decisions");
                    self.replay.push(d.o, d.action, r, next_o);
                }
                None if d.unstored || next_first <= lo => {
                    let d = chain.pop_front().expect("two decisions");
                    self.replay.release(d.o);
                }
                None => return,
            }
        }
    }

    /// From 1 to `end_e` over `exploration_decisions` decisions (the learner's schedule).
    fn epsilon(&self) -> f64 {
        linear_schedule(1.0, self.p.end_e, self.p.exploration_decisions.max(1) as f64, self.decisions as f64)
    }

    fn train(&mut self) {
        let items = &self.replay.items;
        if items.len() < self.p.learning_starts.max(self.p.batch_size) {
            return;
        }
        let idx: Vec<usize> = (0..self.p.batch_size).map(|_| self.rng.random_range(0..items.len())).collect();
        let b = self.p.batch_size;
        // A small MLP on the CPU trains on the host: the rows go there without tensors,
        // the same values as `to_tensors` gives.
        #[cfg(not(test))]
        let tensors = false;
        #[cfg(test)]
        let tensors = self.tensor_updates;
        let on_host = if !tensors && self.nets.updates_on_host(b) {
            let (mut rows, d) = (std::mem::take(&mut self.rows), self.spec.shape.divisor);
            rows.clear();
            for &i in &idx {
                let (o, o2) = (self.replay.get(items[i].0), self.replay.get(items[i].3));
                scale_into(&o.state, d, &mut rows.obs);
                scale_into(&o2.state, d, &mut rows.next_obs);
                rows.info.extend_from_slice(&o.info);
                rows.next_info.extend_from_slice(&o2.info);
                rows.actions.push(items[i].1 as i64);
                rows.rewards.push(items[i].2);
                // The attack goes on across the learner's episodes: no terminal states.
                rows.dones.push(0.0);
            }
            let out = self.nets.update_rows(&rows.batch(), self.p.gamma);
            self.rows = rows;
            out
        } else {
            None
        };
        #[cfg(test)]
        {
            self.host_row_updates += on_host.is_some() as u64;
        }
        let (loss, _) = match on_host {
            Some(out) => out,
            None => {
                let o: Vec<&AttObs> = idx.iter().map(|&i| self.replay.get(items[i].0)).collect();
                let o2: Vec<&AttObs> = idx.iter().map(|&i| self.replay.get(items[i].3)).collect();
                let (obs, info) = self.to_tensors(&o, true);
                let (next_obs, next_info) = self.to_tensors(&o2, true);
                let actions: Vec<i64> = idx.iter().map(|&i| items[i].1 as i64).collect();
                let rewards: Vec<f32> = idx.iter().map(|&i| items[i].2).collect();
                let batch = TensorBatch {
                    obs,
                    next_obs,
                    actions: Tensor::from_slice(&actions).view([b as i64, 1]),
                    rewards: Tensor::from_slice(&rewards),
                    // As above: no terminal states.
                    dones: Tensor::zeros([b as i64], (Kind::Float, self.device)),
                    info: Some(info),
                    next_info: Some(next_info),
                }
                .to_device(self.device);
                self.nets.update(&batch, self.p.gamma)
            }
        };
        self.updates += 1;
        self.loss_sum += loss;
        self.loss_n += 1;
        if self.updates % self.p.target_every == 0 {
            self.nets.sync_target(1.0);
        }
    }

    /// Makes the updates owed by earlier decisions, in order: the update due at a decision
    /// always follows that decision's own forward and precedes anything else the strategy
    /// does, wherever it runs.
    fn make_owed_updates(&mut self) {
        if self.owed_updates == 0 {
            return;
        }
        let t = Instant::now();
        while self.owed_updates > 0 {
            self.owed_updates -= 1;
            self.train();
        }
        let s = t.elapsed().as_secs_f64();
        self.train_s += s;
        self.busy_s += s;
    }

    fn decide(&mut self, v: &View) -> Choice {
        self.make_owed_updates();
        let started = Instant::now();
        let Some(state) = v.context.obs.map(|o| o.to_vec()) else {
            // No observation: a random slot, and no decision of its own; an update due at
            // this step of the learner's is still owed.
            if self.due_on_learner_clock(v) == Some(true) {
                self.owed_updates += 1;
            }
            return self.fallback();
        };
        let o = self.observation(v, &state);
        let id = self.replay.store(o);
        let action = if self.rng.random::<f64>() < self.epsilon() {
            self.rng.random_range(0..self.n_actions)
        } else {
            let o = self.replay.get(id);
            // On the host where its network is an MLP on the CPU ([`learner::hostmlp`]).
            match self.nets.host_q(&scaled(&o.state, self.spec.shape.divisor), &o.info) {
                Some(q) => argmax(&q),
                None => {
                    let (x, info) = self.to_tensors(&[o], false);
                    let q = tch::no_grad(|| self.nets.online.forward_info(&x, &info));
                    q.argmax(1, false).int64_value(&[0]) as usize
                }
            }
        };
        self.decisions += 1;
        let track = self.track(v.env);
        let first = track.seq;
        let number = track.decided;
        track.decided += 1;
        track.last_decision = Some((v.tick, number));
        track.chain.push_back(Decision {
            id: number,
            o: id,
            action,
            reward: None,
            unstored: false,
            first,
        });
        self.settle(v.env);
        if self.update_due(v) {
            // Made once the deliveries are out (`idle`): the learner need not wait for it.
            self.owed_updates += 1;
            #[cfg(test)]
            if self.inline_updates {
                self.make_owed_updates();
            }
        }
        self.busy_s += started.elapsed().as_secs_f64();
        self.choice(action)
    }

    /// Whether the decision just taken owes an update of its own DQN: one every
    /// `train_frequency` decisions. A delay strategy told the learner's clock counts them on
    /// the learner's steps instead (its step once it has this env's transition of the tick),
    /// so that its updates fall on the ticks the learner's own do (the learner's learning
    /// start being a multiple of the frequency, as every preset's is) and the two run side
    /// by side on the two cores rather than one after the other. Its own count can be off
    /// the learner's steps: a resume that finds its state a tick ahead of the learner's
    /// checkpoint (a stop mid-tick) goes on from its own count. In a fresh run from tick 0
    /// the two counts are the same. A shift strategy decides once a window, so it keeps its
    /// own count.
    fn update_due(&self, v: &View) -> bool {
        self.due_on_learner_clock(v).unwrap_or(self.decisions % self.p.train_frequency == 0)
    }

    /// [`DqnAttacker::update_due`] on the learner's steps, for a delay strategy told them;
    /// `None` where it keeps its own count.
    fn due_on_learner_clock(&self, v: &View) -> Option<bool> {
        let (base, envs) = self.learner_clock.filter(|_| self.family == Family::Delay)?;
        // Env `v.env`'s transition is the learner's step `v.env + 1` of the tick's `envs`.
        let step = crate::saved::step_after(base, v.tick, envs) - (envs - 1 - v.env) as u64;
        Some(step % self.p.train_frequency == 0)
    }

    /// Mean proxy reward and count by (learner action in `a^T` or not, reward published
    /// onto the transition: negative, zero or positive).
    fn by_case_report(&self) -> serde_json::Value {
        let mut out = serde_json::Map::new();
        for (t, row) in self.by_case.iter().enumerate() {
            for (k, &(sum, n)) in row.iter().enumerate() {
                let name = format!("{}/{}", ["other_action", "target_action"][t], ["negative", "zero", "positive"][k]);
                out.insert(name, serde_json::json!({"mean": if n > 0 { sum / n as f64 } else { 0.0 }, "n": n}));
            }
        }
        out.into()
    }

    fn fallback(&mut self) -> Choice {
        let a = self.rng.random_range(0..self.n_actions);
        self.choice(a)
    }

    fn choice(&self, a: usize) -> Choice {
        match self.family {
            Family::Delay if a == self.disk => Choice::Wait,
            Family::Delay => Choice::Slot(a),
            Family::Shift => Choice::DropIndex(a),
        }
    }
}

impl Strategy for DqnAttacker {
    fn family(&self) -> Family {
        self.family
    }

    fn needs_context(&self) -> bool {
        true
    }

    fn observe(&mut self, v: &View) {
        self.make_owed_updates();
        let started = Instant::now();
        if let Some(snap) = v.context.snapshot {
            if let Err(e) = self.follow(snap) {
                if !self.follow_failed {
                    tracing::warn!("cannot model the learner's network from its snapshot (its proxies stay unearned): {e}");
                }
                self.follow_failed = true;
            }
        }
        let window = self.p.proxy_batch;
        let env = v.env;
        let track = self.track(env);
        if let (Some(c), Some(next)) = (track.current.take(), v.context.obs) {
            let seq = track.seq;
            track.seq += 1;
            track.since += 1;
            track.recent.push_back(Seen {
                seq,
                obs: c.obs,
                action: c.action,
                reward: c.reward,
                by: c.by,
                next_obs: next.to_vec(),
                done: v.context.episode_start,
            });
            while track.recent.len() > window {
                track.recent.pop_front();
            }
        }
        if v.context.episode_start {
            // The waiting learner drops the transitions still waiting (SPEC section 5).
            track.backlog.clear();
        }
        if let (Some(s), Some(a)) = (v.context.obs, v.context.action) {
            self.track(env).current = Some(Current { obs: s.to_vec(), action: a, reward: 0.0, by: None });
        }
        let track = &self.envs[env];
        if track.since >= window && track.recent.len() >= window {
            self.envs[env].since = 0;
            let t = Instant::now();
            self.form(v, env);
            self.q_tilde_s += t.elapsed().as_secs_f64();
            self.settle(env);
        }
        self.busy_s += started.elapsed().as_secs_f64();
    }

    fn choose(&mut self, v: &View) -> Choice {
        self.decide(v)
    }

    fn idle(&mut self) {
        self.make_owed_updates();
    }

    fn learner_starts_at(&mut self, step: u64, envs: usize) {
        self.learner_clock = Some((step, envs));
    }

    /// Follows the learner's pairing (as `--learner-pairing` models it): which transition
    /// receives each reward published at `tick`, and which decision published it.
    fn published(&mut self, env: usize, tick: u64, out: &[StampedReward]) {
        let pairing = self.p.pairing;
        let track = self.track(env);
        let by = track.last_decision.filter(|&(t, _)| t == tick).map(|(_, id)| id);
        match pairing {
            Pairing::Sync => {
                track.pending.extend(out.iter().map(|r| (r.reward, by)));
                if let Some(cur) = track.current.as_mut() {
                    if let Some((reward, by)) = track.pending.pop_front() {
                        (cur.reward, cur.by) = (reward, by);
                    }
                }
            }
            Pairing::Wait => {
                if track.current.is_some() {
                    track.backlog.push_back(track.seq);
                }
                for r in out {
                    let Some(seq) = track.backlog.pop_front() else { break };
                    if seq == track.seq {
                        if let Some(cur) = track.current.as_mut() {
                            (cur.reward, cur.by) = (r.reward, by);
                        }
                    } else if let Some(s) = track.recent.iter_mut().find(|s| s.seq == seq) {
                        (s.reward, s.by) = (r.reward, by);
                    }
                }
            }
        }
    }

    fn keeps_state(&self) -> bool {
        true
    }

    fn save_state(&self, dir: &std::path::Path) -> Result<Option<serde_json::Value>, StrategyError> {
        debug_assert_eq!(self.owed_updates, 0, "saved between a decision and its update");
        let fail = |e: &dyn std::fmt::Display| StrategyError::State(format!("saving the learned attacker's state: {e}"));
        let (formed, tilde) = self.tilde.saved();
        let mut named: Vec<(String, Tensor)> = self.nets.named_tensors().into_iter().map(|(k, t)| (format!("own.{k}"), t)).collect();
        if let Some((_, t)) = &tilde {
            named.extend(t.iter().map(|(k, t)| (format!("q_tilde.{k}"), t.shallow_clone())));
        }
        Tensor::write_safetensors(&named, dir.join(TENSORS)).map_err(|e| fail(&e))?;
        let saved = SavedDqn {
            arch: self.spec.arch,
            hidden: self.spec.hidden,
            info_dim: self.info_dim,
            n_actions: self.n_actions,
            goal: self.goal,
            adam_t: self.nets.adam.t,
            rng: self.rng.clone(),
            decisions: self.decisions,
            updates: self.updates,
            proxy_sum: self.proxy_sum,
            proxy_n: self.proxy_n,
            loss_sum: self.loss_sum,
            loss_n: self.loss_n,
            by_case: self.by_case,
            tilde_own_target: self.tilde_own_target,
            q_tilde_formed: formed,
            q_tilde_precision: self.tilde.precision(),
            q_tilde_adam_t: tilde.map(|(t, _)| t),
            hyperparameters: serde_json::to_value(&self.p).map_err(|e| fail(&e))?,
            target_actions: self.targets.clone(),
        };
        serde_json::to_value(saved).map(Some).map_err(|e| fail(&e))
    }

    fn load_state(&mut self, dir: &std::path::Path, state: &serde_json::Value) -> Result<(), StrategyError> {
        let fail = |e: &dyn std::fmt::Display| StrategyError::State(format!("the learned attacker's saved state: {e}"));
        let saved: SavedDqn = serde_json::from_value(state.clone()).map_err(|e| fail(&e))?;
        if saved.goal != self.goal {
            return Err(fail(&format!("it was saved by a {} attack, this one is {}", saved.goal.name(), self.goal.name())));
        }
        self.follow_net(saved.arch, saved.hidden)?;
        let now = serde_json::to_value(&self.p).map_err(|e| fail(&e))?;
        if saved.hyperparameters != now || saved.target_actions != self.targets {
            return Err(fail(&format!(
                "it was saved with the attacker settings {} and --target-actions {:?}, this attack has {now} and {:?} (resume with the flags it was saved with)",
                saved.hyperparameters, saved.target_actions, self.targets
            )));
        }
        if (saved.info_dim, saved.n_actions) != (self.info_dim, self.n_actions) {
            return Err(fail(&format!(
                "its network has {} info inputs and {} actions, this attack's {} and {} (resume with the --disk, --k and --allow-wait it was saved with)",
                saved.info_dim, saved.n_actions, self.info_dim, self.n_actions
            )));
        }
        let map: std::collections::HashMap<String, Tensor> =
            Tensor::read_safetensors(dir.join(TENSORS)).map_err(|e| fail(&e))?.into_iter().collect();
        // As the first snapshot made it: forming Q~ goes on in the learner's precision.
        tilde_in(&mut self.tilde, &self.spec, self.device, self.p.proxy_adam, saved.q_tilde_precision);
        self.nets.load_named(|k| map.get(&format!("own.{k}"))).map_err(|e| fail(&e))?;
        self.tilde
            .restore(saved.q_tilde_formed, saved.q_tilde_adam_t, |k| map.get(&format!("q_tilde.{k}")))
            .map_err(|e| fail(&e))?;
        self.nets.adam.t = saved.adam_t;
        self.rng = saved.rng;
        self.decisions = saved.decisions;
        self.updates = saved.updates;
        self.proxy_sum = saved.proxy_sum;
        self.proxy_n = saved.proxy_n;
        self.loss_sum = saved.loss_sum;
        self.loss_n = saved.loss_n;
        self.by_case = saved.by_case;
        self.tilde_own_target = saved.tilde_own_target;
        Ok(())
    }

    fn report(&self) -> Option<serde_json::Value> {
        let report = common::records::LearnedReport {
            goal: self.goal.name().to_string(),
            decisions: self.decisions,
            updates: self.updates,
            epsilon: self.epsilon(),
            proxy_return: self.proxy_sum,
            proxy_mean: if self.proxy_n > 0 { self.proxy_sum / self.proxy_n as f64 } else { 0.0 },
            td_loss_mean: if self.loss_n > 0 { self.loss_sum / self.loss_n as f64 } else { 0.0 },
            replay: self.replay.items.len(),
            proxy_adam_steps: self.tilde.adam_steps(),
            q_tilde_formed: self.tilde.formed(),
            q_tilde_learner_target: self.tilde_own_target,
            precision: self.nets.precision().name().to_string(),
            proxy_by_case: self.by_case_report(),
            seconds_in_strategy: self.busy_s,
            seconds_training: self.train_s,
            seconds_q_tilde: self.q_tilde_s,
            hyperparameters: serde_json::to_value(&self.p).unwrap_or_default(),
            // The learner's update as the attacker rebuilt it for Q~, from its published config.
            learner_model: self.modelled.map(|(lr, gamma)| {
                serde_json::json!({"learning_rate": lr, "gamma": gamma, "arch": self.spec.arch, "hidden": self.spec.hidden})
            }),
        };
        serde_json::to_value(report).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::Core;
    use crate::strategy::{build, Choice, Context, Held, Registry, Snapshot};
    use common::config::EnvKind;
    use learner::agent::{Agent, ObsShape};
    use learner::config::Config;

    const SHAPE: ObsShape = ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 };

    fn params() -> Params {
        let d = Config::defaults(EnvKind::Catch);
        Params {
            learner: Some(LearnerSpec {
                arch: d.arch,
                hidden: d.hidden,
                shape: SHAPE,
                train_frequency: d.train_frequency,
            }),
            ..Params::default()
        }
    }

    /// Decisions that earned a proxy reward, by the report's by-case counts.
    fn proxied(r: &serde_json::Value) -> u64 {
        r["proxy_by_case"].as_object().unwrap().values().map(|c| c["n"].as_u64().unwrap()).sum()
    }

    /// The strategy with a learner that warms up faster than the default.
    fn strategy(name: &str, p: &Params, goal: Goal, proxy_states: ProxyStates) -> Box<dyn Strategy> {
        strategy_with(name, p, goal, proxy_states, false)
    }

    /// [`strategy`]; `inline`: each update made at its decision.
    fn strategy_with(name: &str, p: &Params, goal: Goal, proxy_states: ProxyStates, inline: bool) -> Box<dyn Strategy> {
        let d = DqnParams { learning_starts: 50, exploration_decisions: 100, proxy_states, ..DqnParams::default() };
        let family = if name == "shift-dqn" { Family::Shift } else { Family::Delay };
        let mut a = DqnAttacker::new(p, goal, d, family).unwrap();
        a.inline_updates = inline;
        Box::new(a)
    }

    /// The fake learner's state at tick `t` (seven patterns).
    fn obs_at(t: u64) -> Vec<u8> {
        (0..50).map(|i| ((t as usize + i) % 7 == 0) as u8).collect()
    }

    /// A saved catch learner to serve as `Q*`, and the attack's bounds naming it, with the
    /// target set `{Q*'s action at tick 0's state}`: the target states are those where
    /// `Q*` acts otherwise.
    fn with_q_star(tag: &str) -> (Params, LoadedQ) {
        let dir = std::env::temp_dir().join(format!("rdattack-dqn-qstar-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        Agent::new(Config { seed: 5, buffer_size: 100, ..Config::defaults(EnvKind::Catch) }, SHAPE, 1)
            .save(&dir, &Default::default(), &Default::default())
            .unwrap();
        let q = LoadedQ::load(&dir, Device::Cpu).unwrap();
        let targets = vec![q.greedy(&obs_at(0))];
        (Params { q_star: Some(dir), target_actions: targets, ..params() }, q)
    }

    /// Drives a strategy through `ticks` ticks of a fake learner whose snapshot is a fixed
    /// network, calling [`Core::idle`] after each tick as the attacker process does; returns
    /// the strategy's report and the delivered stamps.
    fn drive(name: &str, goal: Goal, states: ProxyStates, ticks: u64) -> (serde_json::Value, Vec<u64>) {
        drive_with(name, goal, states, ticks, Updates::AfterDeliveries)
    }

    /// When a test's attacker makes its updates.
    #[derive(Clone, Copy, PartialEq)]
    enum Updates {
        /// At each decision, before the tick's deliveries.
        Inline,
        /// In [`Core::idle`] after each tick (the attacker process).
        AfterDeliveries,
        /// Never in `idle`: at the next tick's first call (one `idle` at the end).
        AtTheNextCall,
    }

    /// [`drive`], its updates made as `updates` says.
    fn drive_with(name: &str, goal: Goal, states: ProxyStates, ticks: u64, updates: Updates) -> (serde_json::Value, Vec<u64>) {
        let p = if goal == Goal::Targeted { with_q_star(name).0 } else { params() };
        let learner = Agent::new(Config { buffer_size: 100, ..Config::defaults(EnvKind::Catch) }, SHAPE, 1);
        let w = learner.online_weights();
        let d = Config::defaults(EnvKind::Catch);
        let snap = Snapshot { version: 1, weights: w, learning_rate: d.learning_rate, gamma: d.gamma, arch: Some(d.arch), hidden: d.hidden, precision: None, target: vec![] };
        let mut core = Core::new(strategy_with(name, &p, goal, states, updates == Updates::Inline), p.clone(), 1);
        let mut delivered = vec![];
        for t in 0..ticks {
            let obs = obs_at(t);
            let raw = StampedReward { stamp: t, reward: if t % 9 == 8 { 1.0 } else { 0.0 }, ..StampedReward::EMPTY };
            let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some((t % 3) as u32), episode_start: t % 9 == 0 };
            for r in core.tick(t, 0, raw, ctx) {
                assert!(r.stamp <= t && t - r.stamp <= p.delta || name == "shift-dqn");
                delivered.push(r.stamp);
            }
            if updates == Updates::AfterDeliveries {
                core.idle();
            }
        }
        core.idle();
        (core.strategy_report().unwrap(), delivered)
    }

    #[test]
    fn updates_made_after_the_deliveries_leave_every_decision_as_it_was() {
        // The report without its timings: every count, mean loss and proxy of the run.
        let untimed = |mut r: serde_json::Value| {
            r.as_object_mut().unwrap().retain(|k, _| !k.starts_with("seconds"));
            r
        };
        // (shift-dqn decides once a window: too few decisions in 300 ticks to train.)
        let run = |u| drive_with("delay-dqn", Goal::Untargeted, ProxyStates::Batch, 300, u);
        let (inline, got_inline) = run(Updates::Inline);
        assert!(inline["updates"].as_u64().unwrap() > 100, "{inline}");
        for u in [Updates::AfterDeliveries, Updates::AtTheNextCall] {
            let (r, got) = run(u);
            assert_eq!(got, got_inline, "the same deliveries as with each update made at its decision");
            assert_eq!(untimed(r), untimed(inline.clone()), "the same updates, losses and proxies");
        }
    }

    #[test]
    fn delay_dqn_forms_q_tilde_once_per_window_rewards_its_decisions_and_trains() {
        for (goal, states) in [Goal::Untargeted, Goal::Targeted]
            .into_iter()
            .flat_map(|g| [(g, ProxyStates::Batch), (g, ProxyStates::Current)])
        {
            let (r, delivered) = drive("delay-dqn", goal, states, 300);
            // 299 published transitions (the last tick's completes after the run): windows
            // of 64 end at transitions 64, 128, 192 and 256, and each rewards the 64
            // decisions whose transitions it holds.
            assert_eq!(r["q_tilde_formed"], 4, "{r}");
            let cases = proxied(&r);
            // Targeted, only the decisions in target states (Q* acting outside a^T).
            let want = match goal {
                Goal::Untargeted => 4 * 64,
                Goal::Targeted => {
                    let (p, q) = with_q_star("count");
                    let n = (0..256).filter(|&t| !p.target_actions.contains(&q.greedy(&obs_at(t)))).count() as u64;
                    assert!(n > 0 && n < 256, "the fake learner's states hold target states and others: {n}");
                    n
                }
            };
            assert_eq!(cases, want, "{goal:?}: every decision of a formed window in a state that counts has its proxy: {r}");
            assert_eq!(r["decisions"], 300);
            // One update a decision (catch's learner trains every step) once its replay holds
            // 50 (targeted, it holds only the decisions in target states).
            if goal == Goal::Untargeted {
                assert!(r["updates"].as_u64().unwrap() > 150, "{r}");
            }
            assert_ne!(r["proxy_mean"], 0.0, "{goal:?}: {r}");
            let mut sorted = delivered.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), delivered.len(), "no stamp delivered twice");
        }
    }

    /// The snapshot of a fresh catch learner.
    fn snapshot() -> Snapshot {
        let d = Config::defaults(EnvKind::Catch);
        let learner = Agent::new(
            Config {
                buffer_size: 100,
                ..d.clone()
            },
            SHAPE,
            1,
        );
        let w = learner.online_weights();
        Snapshot {
            version: 1,
            weights: w,
            learning_rate: d.learning_rate,
            gamma: d.gamma,
            arch: Some(d.arch),
            hidden: d.hidden,
            precision: None,
            target: vec![],
        }
    }

    /// A delay-dqn attacker driven directly (not through a `Core`) for `ticks` ticks, each
    /// publishing the reward of the tick before, so its replay can be read.
    fn drive_direct(d: DqnParams, ticks: u64) -> DqnAttacker {
        drive_direct_with(d, ticks, false)
    }

    /// [`drive_direct`], its updates' batches as tensors where `tensor_updates`.
    fn drive_direct_with(d: DqnParams, ticks: u64, tensor_updates: bool) -> DqnAttacker {
        let p = params();
        let snap = snapshot();
        let mut a = DqnAttacker::new(&p, Goal::Untargeted, d, Family::Delay).unwrap();
        a.tensor_updates = tensor_updates;
        for t in 0..ticks {
            let obs: Vec<u8> = (0..50)
                .map(|i| ((t as usize * 3 + i) % 7 == 0) as u8)
                .collect();
            let ctx = Context {
                obs: Some(&obs),
                snapshot: Some(&snap),
                action: Some((t % 3) as u32),
                episode_start: t % 9 == 0,
            };
            let v = View {
                tick: t,
                env: 0,
                disk: &[],
                params: &p,
                context: ctx,
            };
            a.observe(&v);
            a.choose(&v);
            let r = StampedReward {
                stamp: t,
                reward: if t % 5 == 0 { 1.0 } else { 0.0 },
                ..StampedReward::EMPTY
            };
            a.published(0, t, &[r]);
        }
        a
    }

    #[test]
    fn a_saved_state_taken_back_is_the_attacker_that_saved_it() {
        let d = DqnParams { learning_starts: 50, exploration_decisions: 100, proxy_adam: ProxyAdam::Persistent, ..DqnParams::default() };
        let mut a = drive_direct(d.clone(), 300);
        a.idle();
        assert!(a.updates > 0 && a.tilde.formed() > 0 && a.tilde.adam_steps() > 1, "it has learnt something to keep");
        let dir = std::env::temp_dir().join(format!("rdattack-dqn-state-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let state = a.save_state(&dir).unwrap().expect("a learned attacker keeps its state");
        let p = params();
        let mut b = DqnAttacker::new(&p, Goal::Untargeted, d.clone(), Family::Delay).unwrap();
        b.load_state(&dir, &state).unwrap();
        // Every tensor (both networks, Adam's moments), Adam's and Q~'s step counts.
        let same = |x: &Nets, y: &Nets| {
            let (x, y) = (x.named_tensors(), y.named_tensors());
            x.len() == y.len() && x.iter().zip(&y).all(|((k, t), (l, u))| k == l && t.equal(u))
        };
        assert!(same(&a.nets, &b.nets));
        assert_eq!((a.nets.adam.t, a.tilde.adam_steps(), a.tilde.formed()), (b.nets.adam.t, b.tilde.adam_steps(), b.tilde.formed()));
        let fresh = DqnAttacker::new(&p, Goal::Untargeted, d.clone(), Family::Delay).unwrap();
        assert!(!same(&a.nets, &fresh.nets), "a fresh attacker's networks differ");
        // One update on one batch: the same weights after it (the moments and the step count
        // shape the step).
        let n = 8i64;
        let batch = || TensorBatch {
            obs: Tensor::ones([n, 1, 10, 5], (Kind::Float, Device::Cpu)),
            next_obs: Tensor::zeros([n, 1, 10, 5], (Kind::Float, Device::Cpu)),
            actions: Tensor::zeros([n, 1], (Kind::Int64, Device::Cpu)),
            rewards: Tensor::ones([n], (Kind::Float, Device::Cpu)),
            dones: Tensor::zeros([n], (Kind::Float, Device::Cpu)),
            info: Some(Tensor::ones([n, a.info_dim as i64], (Kind::Float, Device::Cpu))),
            next_info: Some(Tensor::zeros([n, a.info_dim as i64], (Kind::Float, Device::Cpu))),
        };
        a.nets.update(&batch(), 0.9);
        b.nets.update(&batch(), 0.9);
        assert!(same(&a.nets, &b.nets), "one update later");
        let (ra, rb) = (a.report().unwrap(), b.report().unwrap());
        for k in ["decisions", "updates", "epsilon", "td_loss_mean", "proxy_return", "proxy_by_case"] {
            assert_eq!(ra[k], rb[k], "{k}");
        }
        // The next decisions, with no update between them: the same networks, exploration
        // and generator give the same choices; a fresh attacker's differ.
        let mut fresh = fresh;
        let snap = snapshot();
        let mut choices = [Vec::new(), Vec::new(), Vec::new()];
        for (k, x) in [&mut a, &mut b, &mut fresh].into_iter().enumerate() {
            x.p.train_frequency = u64::MAX;
            for t in 300..340u64 {
                let obs = obs_at(t);
                let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some((t % 3) as u32), episode_start: false };
                let v = View { tick: t, env: 0, disk: &[], params: &p, context: ctx };
                x.observe(&v);
                choices[k].push(x.choose(&v));
            }
        }
        assert_eq!(choices[0], choices[1]);
        assert_ne!(choices[0], choices[2], "a fresh attacker decides otherwise");
        // Another attack's network, settings or goal cannot take it back.
        let refused = |p: &Params, d: DqnParams, goal: Goal| {
            let mut c = DqnAttacker::new(p, goal, d, Family::Delay).unwrap();
            c.load_state(&dir, &state).unwrap_err().to_string()
        };
        let e = refused(&Params { disk: p.disk + 1, ..p.clone() }, d.clone(), Goal::Untargeted);
        assert!(e.contains("--disk"), "{e}");
        let e = refused(&p, DqnParams { learning_rate: 0.5, ..d.clone() }, Goal::Untargeted);
        assert!(e.contains("flags it was saved with"), "{e}");
        let (pq, _) = with_q_star("state");
        let e = refused(&pq, d, Goal::Targeted);
        assert!(e.contains("untargeted"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn per_state_proxies_tell_one_windows_decisions_apart_and_the_batch_proxy_does_not() {
        let distinct = |states: ProxyStates| {
            let d = DqnParams {
                learning_starts: 1_000,
                proxy_states: states,
                ..DqnParams::default()
            };
            let a = drive_direct(d, 200);
            let mut r: Vec<u32> = a.replay.items.iter().map(|i| i.2.to_bits()).collect();
            let n = r.len();
            r.sort_unstable();
            r.dedup();
            (a.tilde.formed(), n, r.len())
        };
        let (formed, n, per_state) = distinct(ProxyStates::Current);
        let (_, _, batch) = distinct(ProxyStates::Batch);
        assert_eq!(formed, 3, "199 transitions: windows end at 64, 128 and 192");
        assert!(
            n >= 3 * 64 - 1,
            "the rewarded decisions are in the replay: {n}"
        );
        assert!(batch <= 3, "one reward per window: {batch} distinct");
        assert!(per_state > 10, "per state: {per_state} distinct");
    }

    #[test]
    fn the_host_rows_train_the_attackers_dqn_as_the_tensors_did() {
        let d = DqnParams { learning_starts: 50, exploration_decisions: 100, ..DqnParams::default() };
        let (rows, tensors) = (drive_direct_with(d.clone(), 300, false), drive_direct_with(d, 300, true));
        assert!(rows.updates > 200 && rows.updates == tensors.updates, "{} and {} updates", rows.updates, tensors.updates);
        assert_eq!((rows.host_row_updates, tensors.host_row_updates), (rows.updates, 0), "every update from host rows in one, none in the other");
        let bits = |a: &DqnAttacker| -> Vec<u32> { a.nets.params.iter().flat_map(|t| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()).map(f32::to_bits).collect() };
        assert_eq!(bits(&rows), bits(&tensors), "the same weights after every update");
        assert_eq!(rows.loss_sum.to_bits(), tensors.loss_sum.to_bits());
    }

    #[test]
    fn the_attackers_own_dqn_trains_every_train_frequency_decisions() {
        let every = |f: u64| {
            let d = DqnParams {
                learning_starts: 50,
                exploration_decisions: 100,
                train_frequency: f,
                ..DqnParams::default()
            };
            drive_direct(d, 200).updates
        };
        let (one, four) = (every(1), every(4));
        assert!(one > 50, "it trains: {one}");
        assert!(
            four * 4 <= one + 4 && four * 4 + 4 >= one,
            "every 4th decision: {four} against {one}"
        );
    }

    #[test]
    fn told_the_learners_clock_its_updates_fall_on_the_ticks_the_learner_trains_on() {
        // As after a resume that found the attacker's state a tick ahead of the learner's
        // checkpoint at step 12: its own count is one ahead of the learner's steps.
        let p = params();
        let learner = Config { learning_starts: 0, train_frequency: 4, ..Config::defaults(EnvKind::Catch) };
        // Updates owed at each tick (summed over `envs` envs), its own count starting at
        // `decisions`, told the learner's step `told` at tick 0 or not; no observation at
        // the ticks in `blind`.
        let owed = |decisions: u64, told: Option<u64>, envs: usize, blind: &[u64]| {
            let d = DqnParams { train_frequency: 4, ..DqnParams::default() };
            let mut a = DqnAttacker::new(&p, Goal::Untargeted, d, Family::Delay).unwrap();
            a.decisions = decisions;
            if let Some(step) = told {
                a.learner_starts_at(step, envs);
            }
            let obs = [0u8; 50];
            let mut per_tick = Vec::new();
            for t in 0..12 {
                let mut n = 0;
                for env in 0..envs {
                    let seen = (!blind.contains(&t)).then_some(&obs[..]);
                    let ctx = Context { obs: seen, snapshot: None, action: Some(0), episode_start: t == 0 };
                    let v = View { tick: t, env, disk: &[], params: &p, context: ctx };
                    a.observe(&v);
                    a.choose(&v);
                    n += a.owed_updates;
                    a.idle();
                }
                per_tick.push(n);
            }
            per_tick
        };
        // The learner's updates at each tick: its step goes up by `envs` a tick from `step`.
        let learners = |step: u64, envs: u64| -> Vec<u64> {
            (0..12).map(|t| learner.updates_due(step + (t + 1) * envs) - learner.updates_due(step + t * envs)).collect()
        };
        let ticks = |per_tick: Vec<u64>| -> Vec<u64> { (0..12).filter(|&t| per_tick[t as usize] > 0).collect() };
        assert_eq!(ticks(learners(12, 1)), [3, 7, 11]);
        assert_eq!(owed(13, Some(12), 1, &[]), learners(12, 1), "told, it owes its updates on the learner's update ticks");
        assert_eq!(ticks(owed(13, None, 1, &[])), [2, 6, 10], "untold, its own count decides: a tick before the learner's");
        assert_eq!(owed(0, Some(0), 1, &[]), owed(0, None, 1, &[]), "a fresh run from tick 0: the same updates as its own count gives");
        assert_eq!(owed(0, Some(2), 3, &[]), learners(2, 3), "with three envs, as many a tick as the learner makes");
        assert_eq!(owed(13, Some(12), 1, &[3, 5]), learners(12, 1), "a tick without an observation still owes its update");
    }

    #[test]
    fn shift_dqn_decides_once_per_window_and_keeps_order() {
        let (r, delivered) = drive("shift-dqn", Goal::Untargeted, ProxyStates::Current, 400);
        assert_eq!(r["decisions"], 400 / 8);
        assert!(delivered.windows(2).all(|w| w[0] < w[1]), "stamps strictly increase");
    }

    #[test]
    fn a_targeted_decision_outside_a_target_state_is_never_stored() {
        let (p, q) = with_q_star("filter");
        let snap = snapshot();
        let d = DqnParams { learning_starts: 1_000, ..DqnParams::default() };
        let mut a = DqnAttacker::new(&p, Goal::Targeted, d, Family::Delay).unwrap();
        for t in 0..300u64 {
            let obs = obs_at(t);
            let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some((t % 3) as u32), episode_start: false };
            let v = View { tick: t, env: 0, disk: &[], params: &p, context: ctx };
            a.observe(&v);
            a.choose(&v);
            a.published(0, t, &[StampedReward { stamp: t, reward: (t % 4 == 0) as u8 as f32, ..StampedReward::EMPTY }]);
        }
        let in_target = |s: &[u8]| !p.target_actions.contains(&q.greedy(s));
        let stored: Vec<bool> = a.replay.items.iter().map(|i| in_target(&a.replay.get(i.0).state)).collect();
        let expected = (0..4 * 64).filter(|&t| in_target(&obs_at(t))).count();
        assert!(stored.len() + 1 >= expected && !stored.is_empty(), "{} stored of {expected}", stored.len());
        assert!(stored.iter().all(|&s| s), "a decision outside a target state reached the replay");
        // The untargeted attacker stores them all.
        let d = DqnParams { learning_starts: 1_000, ..DqnParams::default() };
        let mut u = DqnAttacker::new(&p, Goal::Untargeted, d, Family::Delay).unwrap();
        for t in 0..300u64 {
            let obs = obs_at(t);
            let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some((t % 3) as u32), episode_start: false };
            let v = View { tick: t, env: 0, disk: &[], params: &p, context: ctx };
            u.observe(&v);
            u.choose(&v);
            u.published(0, t, &[]);
        }
        assert!(u.replay.items.iter().any(|i| !in_target(&u.replay.get(i.0).state)));
        // Without Q* a targeted attacker is refused, naming the flag.
        let e = DqnAttacker::new(&params(), Goal::Targeted, DqnParams::default(), Family::Delay).err().expect("refused");
        assert!(e.to_string().contains("--q-star"), "{e}");
    }

    #[test]
    fn a_shift_decisions_proxy_is_eq3_over_every_transition_it_rewarded() {
        // Sync learner, disk 8, no episode ends: a decision at tick t with drop index i
        // publishes the 7 - i rewards stamped t - 6 + i ..= t, which transitions t ..= t + 6 - i
        // take one a tick. Its proxy must be the mean over exactly those states of
        // -sum_a softmax(Q~(s))_a Q_t(s, a).
        let p = params();
        let snap = snapshot();
        let d = DqnParams { learning_starts: 1_000, ..DqnParams::default() };
        let mut a = DqnAttacker::new(&p, Goal::Untargeted, d, Family::Shift).unwrap();
        let mut disk: Vec<Held> = vec![];
        for t in 0..400u64 {
            let obs = obs_at(t);
            let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some((t % 3) as u32), episode_start: false };
            disk.push(Held { reward: StampedReward { stamp: t, reward: (t % 3) as f32 - 1.0, ..StampedReward::EMPTY }, age: 0 });
            let v = View { tick: t, env: 0, disk: &disk, params: &p, context: ctx };
            a.observe(&v);
            let out: Vec<StampedReward> = if disk.len() == 8 {
                let Choice::DropIndex(i) = a.choose(&v) else { panic!("a shift choice") };
                disk.drain(..).skip(i + 1).map(|h| h.reward).collect()
            } else {
                vec![]
            };
            a.published(0, t, &out);
        }
        let mut checked = 0;
        for (lo, q_t, q_tilde, rewarded) in &a.forms {
            for &(first, i, proxy) in rewarded {
                let rows: Vec<i64> = (first..=first + 6 - i as u64).filter(|&s| s >= *lo && s - lo < 64).map(|s| (s - lo) as i64).collect();
                let by_hand: f64 = rows
                    .iter()
                    .map(|&r| {
                        let p = q_tilde.get(r).softmax(0, Kind::Float);
                        -(p * q_t.get(r)).sum(Kind::Float).double_value(&[])
                    })
                    .sum::<f64>()
                    / rows.len() as f64;
                assert!((by_hand - proxy as f64).abs() < 1e-5, "decision at {first}, drop index {i}: {proxy} against {by_hand}");
                checked += 1;
            }
        }
        assert!(checked >= 40, "{checked} decisions checked");
    }

    #[test]
    fn the_waiting_learner_model_fills_the_oldest_waiting_transitions_and_forgets_them_at_an_episode_start() {
        // Ticks 0..6; tick 3 publishes two rewards (values 2, 3), tick 5 one (value 5);
        // tick 4 starts an episode. The (seq, reward received) of each transition.
        let feed = |pairing: Pairing| -> Vec<(u64, f32)> {
            let (p, snap) = (params(), snapshot());
            let d = DqnParams { pairing, ..DqnParams::default() };
            let mut a = DqnAttacker::new(&p, Goal::Untargeted, d, Family::Shift).unwrap();
            for t in 0..7u64 {
                let obs = obs_at(t);
                let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some(0), episode_start: t == 4 };
                a.observe(&View { tick: t, env: 0, disk: &[], params: &p, context: ctx });
                let values: &[f32] = match t {
                    3 => &[2.0, 3.0],
                    5 => &[5.0],
                    _ => &[],
                };
                let out: Vec<StampedReward> =
                    values.iter().map(|&r| StampedReward { stamp: t, reward: r, ..StampedReward::EMPTY }).collect();
                a.published(0, t, &out);
            }
            a.envs[0].recent.iter().map(|s| (s.seq, s.reward)).collect()
        };
        // Waiting: transitions 0 and 1 take tick 3's rewards; 2 and 3 are dropped at the
        // episode start at tick 4; tick 5's reward fills transition 4, the oldest left.
        assert_eq!(feed(Pairing::Wait), vec![(0, 2.0), (1, 3.0), (2, 0.0), (3, 0.0), (4, 5.0), (5, 0.0)]);
        // Sync: each transition takes the oldest reward pending at its own tick.
        assert_eq!(feed(Pairing::Sync), vec![(0, 0.0), (1, 0.0), (2, 0.0), (3, 2.0), (4, 3.0), (5, 5.0)]);
    }

    #[test]
    fn the_replay_keeps_each_observation_once_and_frees_it_with_its_last_holder() {
        let o = |k: u8| AttObs { state: vec![k; 4], info: vec![k as f32] };
        let mut r = Replay::new(2);
        // Three decisions in a row on one env: two transitions share the middle observation.
        let a = r.store(o(1));
        let b = r.store(o(2));
        r.push(a, 0, 1.0, b);
        let c = r.store(o(3));
        r.push(b, 1, -1.0, c);
        assert_eq!(r.obs.len(), 3, "three observations for two transitions, not four");
        assert_eq!((r.get(r.items[1].0).state[0], r.get(r.items[1].3).state[0]), (2, 3));
        // A third transition evicts the first: its first observation goes, the shared one stays.
        let d = r.store(o(4));
        r.push(c, 2, 0.0, d);
        assert!(!r.obs.contains_key(&a) && r.obs.contains_key(&b));
        // A decision that earned no reward lets go of its observation.
        let e = r.store(o(5));
        r.release(e);
        assert!(!r.obs.contains_key(&e));
        assert_eq!(r.obs.len(), 3, "b, c, d: held by the two transitions left and the pending d");
    }

    #[test]
    fn it_models_the_learner_its_snapshots_name_not_the_default() {
        // The attacker starts from catch's default network (64 units); the learner runs 32.
        let p = params();
        let cfg = Config { buffer_size: 100, hidden: 32, ..Config::defaults(EnvKind::Catch) };
        let learner = Agent::new(cfg.clone(), SHAPE, 1);
        let w = learner.online_weights();
        let snap = Snapshot {
            version: 1,
            weights: w,
            learning_rate: cfg.learning_rate,
            gamma: cfg.gamma,
            arch: Some(cfg.arch),
            hidden: 32,
            precision: None,
            target: vec![],
        };
        let mut core = Core::new(
            strategy("delay-dqn", &p, Goal::Untargeted, ProxyStates::Current),
            p.clone(),
            1,
        );
        for t in 0..200u64 {
            let obs: Vec<u8> = (0..50).map(|i| ((t as usize + i) % 7 == 0) as u8).collect();
            let raw = StampedReward { stamp: t, reward: if t % 9 == 8 { 1.0 } else { 0.0 }, ..StampedReward::EMPTY };
            let ctx = Context { obs: Some(&obs), snapshot: Some(&snap), action: Some((t % 3) as u32), episode_start: t % 9 == 0 };
            core.tick(t, 0, raw, ctx);
        }
        let r = core.strategy_report().unwrap();
        assert_eq!(r["learner_model"]["hidden"], 32, "{r}");
        let cases = proxied(&r);
        assert_eq!(cases, 3 * 64, "the snapshots of the 32-unit learner fit its model and earn every window's proxies: {r}");
    }

    #[test]
    fn its_flags_are_its_own_and_reach_the_strategy() {
        let e = crate::strategy::lookup("delay-dqn").unwrap();
        let m = e.parse_flags(&["--goal", "targeted", "--proxy-states", "current"]).unwrap();
        let r = Registry::BUILTIN.build("delay-dqn", &with_q_star("flags").0, &m).unwrap().report().unwrap();
        assert_eq!((r["goal"].as_str(), r["hyperparameters"]["proxy_states"].as_str()), (Some("targeted"), Some("current")));
        let bad = e.parse_flags(&["--att-gamma", "2"]).unwrap();
        assert!(Registry::BUILTIN.build("delay-dqn", &params(), &bad).err().expect("refused").to_string().contains("--att-gamma"));
        // Another strategy does not take them.
        assert!(crate::strategy::lookup("random").unwrap().parse_flags(&["--goal", "targeted"]).is_err());
    }

    #[test]
    fn the_learned_attackers_need_the_learners_description() {
        assert!(build("delay-dqn", &Params::default()).is_err());
    }
}
