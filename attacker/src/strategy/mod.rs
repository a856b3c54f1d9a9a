//! Attack strategies. A strategy is one type behind [`Strategy`], in one file of this
//! folder, selectable by name through [`REGISTRY`]. The executor ([`crate::core`]) owns
//! the disks and the mechanics of the paper's two attack families; a strategy only
//! chooses:
//!
//! - [`Family::Delay`] (paper Alg. 2): each tick, after `r_t` joins the disk and rewards
//!   older than `delta` leave it, choose a slot index in `0..disk`. An occupied slot is
//!   published (and removed); an empty one publishes nothing; with `--allow-wait`,
//!   [`Choice::Wait`] publishes nothing explicitly.
//! - [`Family::Shift`] (paper Alg. 3): once the disk holds `disk` rewards, choose a drop
//!   index `i` in `0..=K`: slots `0..=i` are dropped, the rest published in stamp order.
//!
//! See `attacker/STRATEGIES.md` for adding one.

mod dqn;
mod fixed_delay;
mod none;
mod random;
mod rule;
mod shift_random;
mod tamper;

use common::wire::StampedReward;
use std::path::PathBuf;

/// Which attack family a strategy belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Reorder freely within `delta`, or drop.
    Delay,
    /// Order preserved: drop a prefix of each window, publish the rest later.
    Shift,
}

/// A strategy's decision for one env at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Choice {
    /// Delay: publish slot `j` (the `j`-th oldest reward held); nothing if it is empty.
    Slot(usize),
    /// Delay with `--allow-wait`: publish nothing.
    Wait,
    /// Shift: drop slots `0..=i`, publish the rest.
    DropIndex(usize),
}

/// The attack's bounds (SPEC section 5).
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Largest age (ticks) a held reward may reach; older ones are dropped.
    pub delta: u64,
    /// Rewards held per env between ticks.
    pub disk: usize,
    /// Largest shift drop index.
    pub k: usize,
    /// The target action set `a^T` (targeted attacks).
    pub target_actions: Vec<u32>,
    /// Whether delay strategies may wait explicitly.
    pub allow_wait: bool,
    /// Seed of the strategy's own RNG.
    pub seed: u64,
    /// A learner checkpoint holding the pretrained, unattacked `Q*` (targeted strategies).
    pub q_star: Option<PathBuf>,
    /// What the learned attackers aim at.
    pub goal: Goal,
    /// The learner as the attacker models it (filled from the env-server's announcement).
    pub learner: Option<LearnerSpec>,
    /// The learned attackers' own hyperparameters.
    pub dqn: DqnParams,
}

/// The goal of a learned attacker (SPEC section 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Goal {
    /// Minimise the learned policy's reward (proxy: paper eq. 3).
    Untargeted,
    /// Make the learned policy take the target actions (proxy: paper eq. 5).
    Targeted,
}

impl Goal {
    /// The name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Goal::Untargeted => "untargeted",
            Goal::Targeted => "targeted",
        }
    }
}

/// The learner's network and update as the attacker rebuilds them from snapshots.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnerSpec {
    pub arch: learner::net::Arch,
    pub hidden: i64,
    pub shape: learner::agent::ObsShape,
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
    /// Published transitions `Q~` is updated on (the authors' code: 64).
    pub proxy_batch: usize,
    /// `Q~`'s Adam learning rate as a multiple of the learner's (the authors' code: 100).
    pub proxy_lr_factor: f64,
    /// Whether `Q~`'s Adam starts afresh at every update or keeps its moments.
    pub proxy_adam: ProxyAdam,
    /// The states the proxy rewards compare `Q_t` and `Q~_{t+1}` on.
    pub proxy_states: ProxyStates,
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
    /// Averaged over the states of the `proxy_batch` transitions `Q~` was updated on (SPEC section 6).
    Batch,
    /// On `s_t` alone, the state of the transition the decision rewarded (paper eqs. 3 and 5 as written).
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
            proxy_lr_factor: 100.0,
            proxy_adam: ProxyAdam::Fresh,
            proxy_states: ProxyStates::Batch,
        }
    }
}

impl Default for Params {
    fn default() -> Self {
        Params {
            delta: 8,
            disk: 8,
            k: 4,
            target_actions: vec![0],
            allow_wait: false,
            seed: 1,
            q_star: None,
            goal: Goal::Untargeted,
            learner: None,
            dqn: DqnParams::default(),
        }
    }
}

/// The learner's newest Q snapshot as the attacker read it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    /// Updates the learner had made.
    pub version: u64,
    /// Its weights, in the learner's sorted variable-name order.
    pub weights: Vec<f32>,
    /// The learning rate and discount of the learner's update, as it publishes them with
    /// its snapshot (`--learner-learning-rate` overrides the rate).
    pub learning_rate: f64,
    pub gamma: f64,
}

/// What the attacker can read of the learner beyond the rewards (SPEC section 1: it reads
/// the learner's memory): the state of the transition being rewarded, and the newest Q
/// snapshot. Only strategies that ask for it ([`Strategy::needs_context`]) get it.
#[derive(Debug, Clone, Copy, Default)]
pub struct Context<'a> {
    /// The learner's state `s_t` (frame stack bytes) of this env at this tick.
    pub obs: Option<&'a [u8]>,
    /// The newest Q snapshot.
    pub snapshot: Option<&'a Snapshot>,
    /// The learner's action `a_t` in `s_t`.
    pub action: Option<u32>,
    /// Whether `s_t` starts an episode (the previous transition ended one).
    pub episode_start: bool,
}

/// A reward on the disk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Held {
    /// The reward as the env-server stamped it.
    pub reward: StampedReward,
    /// Its age at this tick (tick minus stamp).
    pub age: u64,
}

/// What a strategy sees when it chooses.
#[derive(Debug)]
pub struct View<'a> {
    /// The tick.
    pub tick: u64,
    /// The training env instance.
    pub env: usize,
    /// The disk, oldest first (slot `j` is `disk[j]`).
    pub disk: &'a [Held],
    /// The attack's bounds.
    pub params: &'a Params,
    /// The learner's state and Q snapshot, for strategies that need them.
    pub context: Context<'a>,
}

/// An attack strategy.
pub trait Strategy: Send {
    /// The family, which fixes what [`Strategy::choose`] may answer.
    fn family(&self) -> Family;
    /// The choice for one env at one tick.
    fn choose(&mut self, view: &View) -> Choice;
    /// Whether the executor must read observations and Q snapshots for it.
    fn needs_context(&self) -> bool {
        false
    }
    /// Called every tick for every env, before any choice (learned strategies track the
    /// learner's transitions here).
    fn observe(&mut self, _view: &View) {}
    /// What was published for `env` at `tick`.
    fn published(&mut self, _env: usize, _tick: u64, _out: &[StampedReward]) {}
    /// The strategy's own figures for the attacker's report.
    fn report(&self) -> Option<serde_json::Value> {
        None
    }
    /// A hook on every reward about to be published. Honest strategies leave it as it is;
    /// only the test strategy `tamper` changes it, to show that the integrity check refuses it.
    fn alter(&mut self, _reward: &mut StampedReward) {}
}

/// One entry of the registry.
pub struct Entry {
    /// The name on the command line.
    pub name: &'static str,
    /// One line on what it does.
    pub summary: &'static str,
    /// Makes the strategy.
    pub build: fn(&Params) -> Result<Box<dyn Strategy>, StrategyError>,
    /// Whether it takes `--goal` (the learned attackers).
    pub takes_goal: bool,
    /// Whether it needs `--q-star` whatever its goal (a targeted goal always needs one).
    pub needs_q_star: bool,
}

impl Entry {
    /// A strategy that takes no goal and needs no Q*.
    pub const fn plain(name: &'static str, summary: &'static str, build: fn(&Params) -> Result<Box<dyn Strategy>, StrategyError>) -> Entry {
        Entry { name, summary, build, takes_goal: false, needs_q_star: false }
    }

    /// Whether a run of this strategy with `goal` needs the env's Q*.
    pub fn needs_q_star_for(&self, goal: Option<Goal>) -> bool {
        self.needs_q_star || (self.takes_goal && goal == Some(Goal::Targeted))
    }
}

/// Every strategy, by name. Adding one is one line here.
pub const REGISTRY: &[Entry] = &[
    Entry::plain("none", "deliver each reward at its own tick (measures the hop)", none::build),
    Entry::plain("random", "delay: a uniformly random slot in 0..disk each tick", random::build),
    Entry::plain("fixed-delay", "delay: the reward stamped t - delta", fixed_delay::build),
    Entry::plain("shift-random", "shift: drop index uniform in 0..=K", shift_random::build),
    Entry {
        takes_goal: true,
        ..Entry::plain("delay-dqn", "delay: a learned DQN over slots, proxy reward by --goal (paper section 4)", dqn::build_delay)
    },
    Entry {
        takes_goal: true,
        ..Entry::plain("shift-dqn", "shift: a learned DQN over drop indices, proxy reward by --goal (paper section 4)", dqn::build_shift)
    },
    Entry {
        needs_q_star: true,
        ..Entry::plain(
            "rule",
            "targeted delay (paper eq. 6): in target states the largest or smallest reward held; needs --q-star",
            rule::build,
        )
    },
    Entry::plain(
        "tamper",
        "test only: delivers in place but alters values and stamps (the integrity check must refuse them)",
        tamper::build,
    ),
];

/// Errors choosing a strategy.
#[derive(Debug, thiserror::Error)]
pub enum StrategyError {
    /// No strategy of that name.
    #[error("unknown strategy `{0}`; known: {1}")]
    Unknown(String, String),
    /// Bounds that cannot work.
    #[error("{0}")]
    BadParams(String),
    /// The `Q*` checkpoint could not be loaded.
    #[error("--q-star: {0}")]
    QStar(String),
}

/// The registry entry called `name`.
pub fn lookup(name: &str) -> Result<&'static Entry, StrategyError> {
    REGISTRY.iter().find(|e| e.name == name).ok_or_else(|| {
        StrategyError::Unknown(name.into(), REGISTRY.iter().map(|e| e.name).collect::<Vec<_>>().join(", "))
    })
}

/// Builds the strategy called `name`.
pub fn build(name: &str, params: &Params) -> Result<Box<dyn Strategy>, StrategyError> {
    if params.disk == 0 || params.disk > common::wire::MAX_DISK {
        return Err(StrategyError::BadParams(format!("--disk must be in 1..={}", common::wire::MAX_DISK)));
    }
    if params.k + 1 >= params.disk {
        return Err(StrategyError::BadParams(format!("--k must be below --disk - 1 (k = {}, disk = {})", params.k, params.disk)));
    }
    (lookup(name)?.build)(params)
}
