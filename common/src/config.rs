//! Modes that more than one process must agree on.

use clap::ValueEnum;
use serde::{Deserialize, Serialize};

/// The environments the env-server can run (SPEC section 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnvKind {
    /// A ball falls down a 10x5 grid; the paddle at the bottom catches it (+1) or not (-1).
    Catch,
    /// Breakout on a 10x10 grid in the style of MinAtar (paddle, ball, trail, bricks).
    MinatarBreakout,
    /// Atari 2600 Pong through ALE with the DeepMind preprocessing.
    Pong,
    /// Atari 2600 Breakout through ALE with the DeepMind preprocessing.
    Breakout,
}

impl EnvKind {
    /// The wire code of this environment, carried in [`crate::wire::EnvInfo`].
    pub fn code(self) -> u32 {
        match self {
            EnvKind::Catch => 1,
            EnvKind::MinatarBreakout => 2,
            EnvKind::Pong => 3,
            EnvKind::Breakout => 4,
        }
    }

    /// The inverse of [`EnvKind::code`].
    pub fn from_code(code: u32) -> Option<Self> {
        Some(match code {
            1 => EnvKind::Catch,
            2 => EnvKind::MinatarBreakout,
            3 => EnvKind::Pong,
            4 => EnvKind::Breakout,
            _ => return None,
        })
    }

    /// Whether this is an Atari game (84x84 frames, the Nature CNN, Atari hyperparameters).
    pub fn is_atari(self) -> bool {
        matches!(self, EnvKind::Pong | EnvKind::Breakout)
    }

    /// Evaluation instances a run uses unless told otherwise: one whole Atari game is long,
    /// ten small games are cheap.
    pub fn default_eval_envs(self) -> usize {
        if self.is_atari() {
            1
        } else {
            10
        }
    }

    /// Where `make pretrain` keeps this env's Q* (relative to the repository).
    pub fn q_star_dir(self) -> std::path::PathBuf {
        std::path::PathBuf::from(format!("data/qstar/{}", self.name()))
    }

    /// [`EnvKind::q_star_dir`] when a checkpoint is there.
    pub fn existing_q_star(self) -> Option<std::path::PathBuf> {
        let d = self.q_star_dir();
        d.join("state.json").is_file().then_some(d)
    }

    /// The name used on the command line and in run folders.
    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Catch => "catch",
            EnvKind::MinatarBreakout => "minatar-breakout",
            EnvKind::Pong => "pong",
            EnvKind::Breakout => "breakout",
        }
    }
}

/// How the learner admits a delivered reward (SPEC section 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mitigation {
    /// Pair rewards with transitions by arrival order.
    None,
    /// The paper's mitigation: discard a reward whose stamp is not greater than the last
    /// admitted stamp of its env.
    Order,
    /// Pair each reward only with the waiting transition of the same stamp.
    Align,
}

impl Mitigation {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Mitigation::None => "none",
            Mitigation::Order => "order",
            Mitigation::Align => "align",
        }
    }
}

/// What the learner does, at an episode start, with the transitions of the episode before
/// that still wait for a reward (only a learner with `--reward-deadline` above 0 has any).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpisodeBacklog {
    /// They go on waiting until their deadline (the `align` mitigation needs this).
    #[default]
    Keep,
    /// They are dropped and never stored (the authors' shift notebooks, whose learner
    /// waits for its rewards: the lag stays within an episode).
    Drop,
}

/// What a transition whose reward never came (within the deadline) becomes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MissingReward {
    /// Train on it with reward 0 (the authors' code does this).
    Zero,
    /// Do not train on it.
    Drop,
}
