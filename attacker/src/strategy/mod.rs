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
//! A strategy owns its settings: its registry [`Entry`] adds its own flags to the
//! attacker's command line (`flags`, usually a `clap::Args` struct's `augment_args`) and
//! its `build` reads them back from the parsed matches. See `attacker/STRATEGIES.md` for
//! adding one; a strategy from outside this crate joins through [`Registry::with`].

mod dqn;
mod fixed_delay;
mod none;
mod random;
mod rule;
mod shift_random;

pub use dqn::{DqnArgs, DqnParams, ProxyAdam, ProxyStates};
pub use rule::{RuleArgs, RuleVariant};

use clap::ArgMatches;
use common::wire::StampedReward;
use std::path::{Path, PathBuf};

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
    /// What happens to a delayed reward that reaches `delta` (delay family).
    pub delay_variant: DelayVariant,
    /// Shift family: empty a disk when its env starts an episode (the waiting learner's
    /// model, SPEC section 5).
    pub shift_reset: bool,
    /// Seed of the strategy's own RNG.
    pub seed: u64,
    /// A learner checkpoint holding the pretrained, unattacked `Q*` (targeted strategies).
    pub q_star: Option<PathBuf>,
    /// The learner as the attacker models it (filled from the env-server's announcement).
    pub learner: Option<LearnerSpec>,
    /// Where the strategy's tensors live (`--device`).
    pub device: tch::Device,
    /// The number format of the networks the strategy trains (`--precision`; resolved for
    /// each network's architecture).
    pub precision: learner::precision::PrecisionChoice,
}

/// The two delay variants of SPEC section 5.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DelayVariant {
    /// The paper's Alg. 2: a reward older than `delta` is dropped.
    #[default]
    Expire,
    /// The authors' no-wait notebooks: a reward that reaches age `delta` is published
    /// (oldest first), and a full disk publishes its oldest; no reward is ever dropped.
    NoWait,
}

/// The goal of a learned attacker (SPEC section 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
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
    /// Agent steps between the learner's updates (its env's default).
    pub train_frequency: u64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            delta: 8,
            disk: 8,
            k: 4,
            target_actions: vec![0],
            allow_wait: false,
            delay_variant: DelayVariant::Expire,
            shift_reset: false,
            seed: 1,
            q_star: None,
            learner: None,
            device: tch::Device::Cpu,
            precision: learner::precision::PrecisionChoice::Auto,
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
    /// The learner's network as the snapshot's header names it (`None`: an unknown code).
    pub arch: Option<learner::net::Arch>,
    /// Its hidden width.
    pub hidden: i64,
    /// The precision of its updates as the header names it (`None`: an unknown code).
    pub precision: Option<learner::precision::Precision>,
    /// The learner's target network as of its newest snapshot that carried it (empty
    /// until one has).
    pub target: Vec<f32>,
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
    /// Called once a tick's deliveries are out: work the deliveries need not wait for (a
    /// learned strategy's own updates), done while the learner works on the tick. What it
    /// does must not depend on whether it ran here or is left to the next call of
    /// [`Strategy::observe`] or [`Strategy::choose`], which must do whatever it left.
    fn idle(&mut self) {}
    /// Told once, before the first tick, where the learner's steps stand: `step` is its step
    /// at this part's tick 0 (the checkpoint a resumed run goes on from, 0 for a fresh run),
    /// with `envs` training envs, so that a strategy whose work follows the learner's
    /// schedule can line up with it. Not called where that step is unknown: without a run
    /// folder, for an attacker attached without `--resume` into a run that has a
    /// checkpoint, or where that checkpoint is unreadable.
    fn learner_starts_at(&mut self, _step: u64, _envs: usize) {}
    /// The strategy's own figures for the attacker's report.
    fn report(&self) -> Option<serde_json::Value> {
        None
    }
    /// Whether the strategy has state beyond its seed that a resumed run must take back
    /// ([`Strategy::save_state`]): a learned one.
    fn keeps_state(&self) -> bool {
        false
    }
    /// What a resumed run keeps of the strategy ([`crate::saved`]): its state, after writing
    /// any files of it into `dir` (an empty folder); `None` (the default) if it has nothing
    /// to keep beyond its seed. A random strategy keeps its generator.
    fn save_state(&self, _dir: &Path) -> Result<Option<serde_json::Value>, StrategyError> {
        Ok(None)
    }
    /// Takes back what [`Strategy::save_state`] saved, from `state` and the files in `dir`.
    fn load_state(&mut self, _dir: &Path, _state: &serde_json::Value) -> Result<(), StrategyError> {
        Err(StrategyError::State("this strategy keeps no state, yet a saved one names it".into()))
    }
}

/// The saved state of a strategy whose only state is its generator (`random`,
/// `shift-random`): `{"rng": ...}`, so that a resumed run draws on where it stopped instead
/// of drawing its first part's sequence again.
fn save_rng(rng: &rand_chacha::ChaCha8Rng) -> Result<Option<serde_json::Value>, StrategyError> {
    serde_json::to_value(rng).map(|r| Some(serde_json::json!({ "rng": r }))).map_err(|e| StrategyError::State(format!("saving the generator: {e}")))
}

/// The generator [`save_rng`] saved.
fn load_rng(state: &serde_json::Value) -> Result<rand_chacha::ChaCha8Rng, StrategyError> {
    serde_json::from_value(state["rng"].clone()).map_err(|e| StrategyError::State(format!("the saved generator is unreadable: {e}")))
}

/// Makes a strategy from the attack's bounds and the strategy's own parsed flags.
pub type Build = fn(&Params, &ArgMatches) -> Result<Box<dyn Strategy>, StrategyError>;

/// One entry of the registry: a strategy's name, what it needs, its flags and its maker.
pub struct Entry {
    /// The name on the command line.
    pub name: &'static str,
    /// One line on what it does.
    pub summary: &'static str,
    /// Adds the strategy's own flags to the attacker's command line (`--strategy NAME
    /// --help` shows them).
    pub flags: fn(clap::Command) -> clap::Command,
    /// Makes the strategy.
    pub build: Build,
    /// Whether it takes `--goal` (the learned attackers).
    pub takes_goal: bool,
    /// Whether it needs `--q-star` whatever its goal (a targeted goal always needs one).
    pub needs_q_star: bool,
}

fn no_flags(c: clap::Command) -> clap::Command {
    c
}

impl Entry {
    /// A strategy without flags of its own that takes no goal and needs no Q*.
    pub const fn plain(name: &'static str, summary: &'static str, build: Build) -> Entry {
        Entry { name, summary, flags: no_flags, build, takes_goal: false, needs_q_star: false }
    }

    /// Whether a run of this strategy with `goal` needs the env's Q*.
    pub fn needs_q_star_for(&self, goal: Option<Goal>) -> bool {
        self.needs_q_star || (self.takes_goal && goal == Some(Goal::Targeted))
    }

    /// Its flags parsed from `args` (not including the program name); with no arguments,
    /// its defaults.
    pub fn parse_flags(&self, args: &[&str]) -> Result<ArgMatches, StrategyError> {
        (self.flags)(clap::Command::new(self.name).no_binary_name(true))
            .try_get_matches_from(args)
            .map_err(|e| StrategyError::BadParams(e.to_string()))
    }
}

/// Every strategy of this crate, by name. Adding one is one line here.
pub const REGISTRY: &[Entry] = &[
    Entry::plain("none", "deliver each reward at its own tick (measures the hop)", none::build),
    Entry::plain("random", "delay: a uniformly random slot in 0..disk each tick", random::build),
    Entry::plain("fixed-delay", "delay: the reward stamped t - delta", fixed_delay::build),
    Entry::plain("shift-random", "shift: drop index uniform in 0..=K", shift_random::build),
    Entry {
        takes_goal: true,
        flags: DqnArgs::flags,
        ..Entry::plain("delay-dqn", "delay: a learned DQN over slots, proxy reward by --goal (paper section 4)", dqn::build_delay)
    },
    Entry {
        takes_goal: true,
        flags: DqnArgs::flags,
        ..Entry::plain("shift-dqn", "shift: a learned DQN over drop indices, proxy reward by --goal (paper section 4)", dqn::build_shift)
    },
    Entry {
        needs_q_star: true,
        flags: rule::RuleArgs::flags,
        ..Entry::plain(
            "rule",
            "targeted delay (paper eq. 6): in target states the largest or smallest reward held; needs --q-star",
            rule::build,
        )
    },
];

/// The strategies an attacker binary offers: this crate's, and any added from outside.
#[derive(Clone, Copy)]
pub struct Registry {
    extra: &'static [Entry],
}

impl Registry {
    /// This crate's strategies.
    pub const BUILTIN: Registry = Registry { extra: &[] };

    /// This crate's strategies and `extra` (a strategy in another crate is one file and one
    /// line in the `extra` list its attacker binary passes to [`crate::run::main_with`]).
    pub const fn with(extra: &'static [Entry]) -> Registry {
        Registry { extra }
    }

    /// Every entry, this crate's first.
    pub fn entries(&self) -> impl Iterator<Item = &'static Entry> {
        REGISTRY.iter().chain(self.extra.iter())
    }

    /// The entry called `name`.
    pub fn lookup(&self, name: &str) -> Result<&'static Entry, StrategyError> {
        self.entries().find(|e| e.name == name).ok_or_else(|| {
            StrategyError::Unknown(name.into(), self.entries().map(|e| e.name).collect::<Vec<_>>().join(", "))
        })
    }

    /// Builds the strategy called `name` with the attack's bounds and its parsed flags.
    pub fn build(&self, name: &str, params: &Params, flags: &ArgMatches) -> Result<Box<dyn Strategy>, StrategyError> {
        if params.disk == 0 || params.disk > common::wire::MAX_DISK {
            return Err(StrategyError::BadParams(format!("--disk must be in 1..={}", common::wire::MAX_DISK)));
        }
        if params.k + 1 >= params.disk {
            return Err(StrategyError::BadParams(format!(
                "--k must be below --disk - 1 (k = {}, disk = {})",
                params.k, params.disk
            )));
        }
        (self.lookup(name)?.build)(params, flags)
    }
}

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
    /// A saved state could not be written or taken back.
    #[error("{0}")]
    State(String),
}

/// This crate's registry entry called `name`.
pub fn lookup(name: &str) -> Result<&'static Entry, StrategyError> {
    Registry::BUILTIN.lookup(name)
}

/// Builds this crate's strategy `name` with its flags at their defaults.
pub fn build(name: &str, params: &Params) -> Result<Box<dyn Strategy>, StrategyError> {
    let flags = lookup(name)?.parse_flags(&[])?;
    Registry::BUILTIN.build(name, params, &flags)
}
