//! The learner's configuration: command-line flags with CleanRL's names
//! (`cleanrl/dqn_atari.py`), each defaulting per environment, resolved into one
//! [`Config`] that is written to the run folder as `config.json`.
//!
//! Atari defaults are CleanRL's `dqn_atari.py` ones (10M steps, lr 1e-4, buffer 1M,
//! gamma 0.99, target every 1000 steps, batch 32, epsilon 1 -> 0.01 over 10% of the run,
//! learning starts at 80k, train every 4 steps). The built-in games have defaults chosen
//! to learn in minutes on two CPU cores.

use crate::net::Arch;
use clap::Parser;
use common::config::{EnvKind, EpisodeBacklog, Mitigation, MissingReward};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Command-line flags of the learner. Unset hyperparameters take the environment's default.
#[derive(Debug, Clone, Parser, Serialize)]
#[command(name = "learner", about = "rdattack learner: Double/Dueling DQN over the iceoryx2 pipeline")]
pub struct Args {
    /// Environment the env-server runs (checked against what it announces).
    #[arg(long, value_enum)]
    pub env: EnvKind,
    /// Run id shared with the env-server.
    #[arg(long)]
    pub run_id: String,
    /// Folder for config.json, metrics.jsonl, summary.json and the checkpoint.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Seed of the learner (network init, exploration, replay sampling).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Agent steps to train for, all envs together [default: per env].
    #[arg(long)]
    pub total_timesteps: Option<u64>,
    /// Adam learning rate.
    #[arg(long)]
    pub learning_rate: Option<f64>,
    /// Replay capacity in transitions.
    #[arg(long)]
    pub buffer_size: Option<usize>,
    /// Discount factor.
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Target-network update rate (1.0: hard copy).
    #[arg(long)]
    pub tau: Option<f64>,
    /// Agent steps between target-network updates.
    #[arg(long)]
    pub target_network_frequency: Option<u64>,
    /// Minibatch size.
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Starting exploration epsilon.
    #[arg(long)]
    pub start_e: Option<f64>,
    /// Final exploration epsilon.
    #[arg(long)]
    pub end_e: Option<f64>,
    /// Fraction of total_timesteps over which epsilon decays linearly.
    #[arg(long)]
    pub exploration_fraction: Option<f64>,
    /// Agent steps before training starts.
    #[arg(long)]
    pub learning_starts: Option<u64>,
    /// Agent steps between gradient updates.
    #[arg(long)]
    pub train_frequency: Option<u64>,
    /// Hidden units of the MLP trunk (built-in games).
    #[arg(long)]
    pub hidden: Option<i64>,
    /// Evaluate after every this many finished training games (0: never by games).
    #[arg(long)]
    pub eval_every_episodes: Option<u64>,
    /// Also evaluate every this many agent steps (0: never by steps).
    #[arg(long)]
    pub eval_every_steps: Option<u64>,
    /// Exploration epsilon during evaluation.
    #[arg(long)]
    pub eval_epsilon: Option<f64>,
    /// How delivered rewards are admitted (SPEC section 4).
    #[arg(long, value_enum, default_value_t = Mitigation::None)]
    pub mitigation: Mitigation,
    /// Ticks a transition waits for its reward before it is completed as missing.
    #[arg(long, default_value_t = 0)]
    pub reward_deadline: u64,
    /// What a transition without a reward becomes.
    #[arg(long, value_enum, default_value_t = MissingReward::Zero)]
    pub missing_reward: MissingReward,
    /// At an episode start, what becomes of the transitions still waiting for a reward:
    /// keep (they wait until --reward-deadline) or drop (never stored; the authors' shift
    /// notebooks, whose learner waits for its rewards).
    #[arg(long, value_enum, default_value_t = EpisodeBacklog::Keep)]
    pub episode_backlog: EpisodeBacklog,
    /// Where the networks run: auto (CUDA when libtorch sees it), cpu or cuda.
    #[arg(long, value_enum, default_value_t = crate::device::DeviceChoice::Auto)]
    pub device: crate::device::DeviceChoice,
    /// Number format of the training passes: auto (bf16 for the CNN where the CPU has AMX
    /// or AVX-512 BF16, else fp32), fp32, or bf16 (over f32 master weights). config.json
    /// records the one taken.
    #[arg(long, value_enum, default_value_t = crate::precision::PrecisionChoice::Auto)]
    pub precision: crate::precision::PrecisionChoice,
    /// Run each tick's due updates after sending the next actions, so the env-server and
    /// the attacker work while the learner trains; those actions then come from the
    /// network one update behind [default: per env, see the README].
    #[arg(long)]
    pub overlap: Option<bool>,
    /// Where a tick's updates run before its next actions (no overlap, or overlap held by a
    /// Q-snapshot reader): make them once the tick's observations are in, before its
    /// deliveries, on the replay as it stood before the tick's rewards, so the learner trains
    /// while an attacker decides [default: true].
    #[arg(long)]
    pub train_ahead: Option<bool>,
    /// libtorch CPU threads; fixed, because results differ bit-wise between thread counts.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Agent steps between checkpoints (0: only at the end and on Ctrl-C).
    #[arg(long)]
    pub checkpoint_frequency: Option<u64>,
    /// Whether checkpoints include the replay memory (needed for an exact continuation).
    #[arg(long)]
    pub save_replay: Option<bool>,
    /// Resume from this checkpoint folder.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Start from the network of this checkpoint (online and target), with fresh counters,
    /// optimiser and replay: a pretrained learner.
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// A checkpoint holding the pretrained, unattacked Q*: evaluation then also reports
    /// `eval/success_rate` (paper eq. 7) over the target states Q* defines (eq. 8).
    #[arg(long)]
    pub q_star: Option<PathBuf>,
    /// The target action set a^T, comma-separated action indices.
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub target_actions: Vec<u32>,
    /// Seconds to wait for the env-server.
    #[arg(long, default_value_t = 60.0)]
    pub connect_timeout_s: f64,
    /// Write losses to metrics every this many updates.
    #[arg(long, default_value_t = 100)]
    pub log_every_updates: u64,
    /// No progress bar (it is also hidden when stderr is not a terminal).
    #[arg(long)]
    pub no_progress: bool,
    /// Write a `channel/...` row (every hop's latency percentiles since the last row, and
    /// deliveries/s) to metrics.jsonl every this many ticks; 0: record no latencies at all.
    #[arg(long, default_value_t = 1000)]
    pub telemetry_every: u64,
    /// Read the run's integrity key from the first line of standard input (as `rdattack
    /// run` hands it over) instead of RDATTACK_KEY.
    #[arg(long)]
    pub key_stdin: bool,
}

/// The resolved configuration of a run, written to `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub env: EnvKind,
    pub run_id: String,
    pub seed: u64,
    pub total_timesteps: u64,
    pub learning_rate: f64,
    pub buffer_size: usize,
    pub gamma: f64,
    pub tau: f64,
    pub target_network_frequency: u64,
    pub batch_size: usize,
    pub start_e: f64,
    pub end_e: f64,
    pub exploration_fraction: f64,
    pub learning_starts: u64,
    pub train_frequency: u64,
    pub arch: Arch,
    pub hidden: i64,
    pub eval_every_episodes: u64,
    pub eval_every_steps: u64,
    pub eval_epsilon: f64,
    pub mitigation: Mitigation,
    pub reward_deadline: u64,
    pub missing_reward: MissingReward,
    #[serde(default)]
    pub episode_backlog: EpisodeBacklog,
    pub threads: usize,
    /// Where the networks run.
    #[serde(default)]
    pub device: crate::device::DeviceChoice,
    /// The precision the updates run in (resolved from `--precision`).
    #[serde(default)]
    pub precision: crate::precision::Precision,
    /// Whether a tick's updates run after the next actions are sent.
    #[serde(default)]
    pub overlap: bool,
    /// Whether a tick's updates that run before its next actions start before its
    /// deliveries are in (`--train-ahead`; false in checkpoints that predate it).
    #[serde(default)]
    pub train_ahead: bool,
    pub checkpoint_frequency: u64,
    pub save_replay: bool,
    pub log_every_updates: u64,
}

impl Config {
    /// Defaults for `env`.
    pub fn defaults(env: EnvKind) -> Config {
        let base = Config {
            env,
            run_id: String::new(),
            seed: 1,
            total_timesteps: 10_000_000,
            learning_rate: 1e-4,
            buffer_size: 1_000_000,
            gamma: 0.99,
            tau: 1.0,
            target_network_frequency: 1000,
            batch_size: 32,
            start_e: 1.0,
            end_e: 0.01,
            exploration_fraction: 0.10,
            learning_starts: 80_000,
            train_frequency: 4,
            arch: Arch::NatureCnn,
            hidden: 0,
            eval_every_episodes: 1,
            eval_every_steps: 0,
            eval_epsilon: 0.05,
            mitigation: Mitigation::None,
            reward_deadline: 0,
            missing_reward: MissingReward::Zero,
            episode_backlog: EpisodeBacklog::Keep,
            threads: 2,
            device: crate::device::DeviceChoice::Auto,
            precision: crate::precision::Precision::Fp32,
            overlap: false,
            train_ahead: true,
            checkpoint_frequency: 100_000,
            save_replay: false,
            log_every_updates: 100,
        };
        match env {
            EnvKind::Pong | EnvKind::Breakout => base,
            EnvKind::Catch => Config {
                total_timesteps: 12_000,
                learning_rate: 5e-4,
                buffer_size: 10_000,
                target_network_frequency: 250,
                end_e: 0.05,
                exploration_fraction: 0.3,
                learning_starts: 500,
                train_frequency: 1,
                arch: Arch::Mlp,
                hidden: 64,
                eval_epsilon: 0.0,
                threads: 1,
                overlap: true,
                checkpoint_frequency: 0,
                save_replay: true,
                ..base
            },
            EnvKind::MinatarBreakout => Config {
                total_timesteps: 500_000,
                learning_rate: 2.5e-4,
                buffer_size: 100_000,
                target_network_frequency: 1000,
                end_e: 0.05,
                exploration_fraction: 0.2,
                learning_starts: 5_000,
                train_frequency: 1,
                arch: Arch::Mlp,
                hidden: 256,
                eval_every_episodes: 10,
                eval_epsilon: 0.0,
                threads: 1,
                overlap: true,
                checkpoint_frequency: 100_000,
                save_replay: true,
                ..base
            },
        }
    }

    /// The defaults of `args.env` overridden by every flag that was given.
    pub fn resolve(a: &Args) -> Config {
        let d = Config::defaults(a.env);
        Config {
            env: a.env,
            run_id: a.run_id.clone(),
            seed: a.seed,
            total_timesteps: a.total_timesteps.unwrap_or(d.total_timesteps),
            learning_rate: a.learning_rate.unwrap_or(d.learning_rate),
            buffer_size: a.buffer_size.unwrap_or(d.buffer_size),
            gamma: a.gamma.unwrap_or(d.gamma),
            tau: a.tau.unwrap_or(d.tau),
            target_network_frequency: a.target_network_frequency.unwrap_or(d.target_network_frequency),
            batch_size: a.batch_size.unwrap_or(d.batch_size),
            start_e: a.start_e.unwrap_or(d.start_e),
            end_e: a.end_e.unwrap_or(d.end_e),
            exploration_fraction: a.exploration_fraction.unwrap_or(d.exploration_fraction),
            learning_starts: a.learning_starts.unwrap_or(d.learning_starts),
            train_frequency: a.train_frequency.unwrap_or(d.train_frequency),
            arch: d.arch,
            hidden: a.hidden.unwrap_or(d.hidden),
            eval_every_episodes: a.eval_every_episodes.unwrap_or(d.eval_every_episodes),
            eval_every_steps: a.eval_every_steps.unwrap_or(d.eval_every_steps),
            eval_epsilon: a.eval_epsilon.unwrap_or(d.eval_epsilon),
            mitigation: a.mitigation,
            reward_deadline: a.reward_deadline,
            missing_reward: a.missing_reward,
            episode_backlog: a.episode_backlog,
            threads: a.threads.unwrap_or(d.threads),
            device: a.device,
            precision: a.precision.resolve(d.arch, a.device.device()),
            overlap: a.overlap.unwrap_or(d.overlap),
            train_ahead: a.train_ahead.unwrap_or(d.train_ahead),
            checkpoint_frequency: a.checkpoint_frequency.unwrap_or(d.checkpoint_frequency),
            save_replay: a.save_replay.unwrap_or(d.save_replay),
            log_every_updates: a.log_every_updates,
        }
    }

    /// Refuses values that cannot work.
    pub fn validate(&self) -> Result<(), String> {
        self.device.check()?;
        let checks: [(bool, &str); 12] = [
            (self.log_every_updates > 0, "--log-every-updates must be positive"),
            (self.arch != Arch::Mlp || self.hidden > 0, "--hidden must be positive (the MLP's width)"),
            (self.total_timesteps > 0, "--total-timesteps must be positive"),
            (self.learning_rate > 0.0 && self.learning_rate.is_finite(), "--learning-rate must be positive and finite"),
            ((0.0..=1.0).contains(&self.exploration_fraction), "--exploration-fraction must be in [0, 1]"),
            (self.buffer_size >= self.batch_size, "--buffer-size must be at least --batch-size"),
            ((0.0..=1.0).contains(&self.gamma), "--gamma must be in [0, 1]"),
            (self.tau > 0.0 && self.tau <= 1.0, "--tau must be in (0, 1]"),
            (self.batch_size > 0, "--batch-size must be positive"),
            (self.train_frequency > 0 && self.target_network_frequency > 0, "--train-frequency and --target-network-frequency must be positive"),
            ((0.0..=1.0).contains(&self.start_e) && (0.0..=1.0).contains(&self.end_e) && (0.0..=1.0).contains(&self.eval_epsilon), "--start-e, --end-e and --eval-epsilon must be in [0, 1]"),
            (self.threads > 0, "--threads must be positive"),
        ];
        match checks.iter().find(|(ok, _)| !ok) {
            Some((_, msg)) => Err(msg.to_string()),
            None => Ok(()),
        }
    }

    /// Gradient updates owed after `step` agent steps: one every `train_frequency` steps
    /// past `learning_starts` (CleanRL's schedule, counted so that several envs per tick
    /// owe the same updates as one env).
    pub fn updates_due(&self, step: u64) -> u64 {
        step.saturating_sub(self.learning_starts) / self.train_frequency
    }

    /// Target-network syncs owed after `step` agent steps.
    pub fn target_syncs_due(&self, step: u64) -> u64 {
        step / self.target_network_frequency
    }

    /// Epsilon after `step` agent steps: linear from `start_e` to `end_e` over
    /// `exploration_fraction * total_timesteps` steps, then constant.
    pub fn epsilon(&self, step: u64) -> f64 {
        let duration = self.exploration_fraction * self.total_timesteps as f64;
        crate::dqn::linear_schedule(self.start_e, self.end_e, duration, step as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epsilon_decays_linearly_then_stays() {
        let c = Config { total_timesteps: 1000, exploration_fraction: 0.5, start_e: 1.0, end_e: 0.1, ..Config::defaults(EnvKind::Catch) };
        assert_eq!(c.epsilon(0), 1.0);
        assert!((c.epsilon(250) - 0.55).abs() < 1e-12);
        assert!((c.epsilon(500) - 0.1).abs() < 1e-12);
        assert_eq!(c.epsilon(900), 0.1);
    }

    /// Random command lines built from the real flags and hostile values never panic: each
    /// is either refused with a message or gives a config that passes or fails validation
    /// with one.
    #[test]
    fn random_command_lines_are_refused_or_validated_never_panic() {
        use clap::{CommandFactory, Parser};
        use rand::{Rng, SeedableRng};
        let flags: Vec<String> = Args::command()
            .get_arguments()
            .filter_map(|a| a.get_long().map(|l| format!("--{l}")))
            .collect();
        assert!(flags.len() > 20);
        let values = ["0", "-1", "1e309", "NaN", "inf", "2", "0.5", "catch", "pong", "tetris", "", "18446744073709551616", "abc", "--", "1", "none", "align"];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut refused, mut invalid, mut valid, mut trained) = (0, 0, 0, 0);
        for _ in 0..3000 {
            let mut argv = vec!["learner".to_string()];
            if rng.random_bool(0.9) {
                argv.extend(["--env".into(), "catch".into(), "--run-id".into(), "x".into(), "--run-dir".into(), "/tmp/x".into()]);
            }
            for _ in 0..rng.random_range(0..5) {
                argv.push(flags[rng.random_range(0..flags.len())].clone());
                if rng.random_bool(0.8) {
                    argv.push(values[rng.random_range(0..values.len())].to_string());
                }
            }
            match Args::try_parse_from(&argv) {
                Err(e) => {
                    assert!(!e.to_string().is_empty());
                    refused += 1;
                }
                Ok(a) => {
                    let cfg = Config::resolve(&a);
                    match cfg.validate() {
                        Err(m) => {
                            assert!(m.starts_with("--"), "the message names the flag: {m}");
                            invalid += 1;
                        }
                        // Every accepted catch configuration builds an agent that takes a
                        // finite training step (the other envs' replays are too large here).
                        Ok(()) if cfg.env == EnvKind::Catch => {
                            let shape = crate::agent::ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 };
                            let mut agent = crate::agent::Agent::new(cfg.clone(), shape, 1);
                            for step in 0..cfg.batch_size as u64 + 3 {
                                let frame: Vec<u8> = (0..50).map(|i| ((step as usize + i) % 5 == 0) as u8).collect();
                                let j = agent.replay.push_frame(0, &frame, false);
                                if j > 0 {
                                    agent.replay.set_action(0, j - 1, (step % 3) as u32, false);
                                    agent.replay.complete(0, j - 1, Some(1.0));
                                }
                            }
                            let (loss, q) = agent.train_step().unwrap_or_else(|| panic!("{argv:?}: no training step"));
                            assert!(loss.is_finite() && q.is_finite(), "{argv:?}: loss {loss}, q {q}");
                            valid += 1;
                            trained += 1;
                        }
                        Ok(()) => valid += 1,
                    }
                }
            }
        }
        assert!(refused > 0 && invalid > 0 && trained > 100, "every outcome is reached: {refused} {invalid} {valid} ({trained} trained)");
    }

    #[test]
    fn atari_defaults_follow_cleanrl() {
        let c = Config::defaults(EnvKind::Pong);
        assert_eq!((c.learning_rate, c.buffer_size, c.learning_starts, c.train_frequency), (1e-4, 1_000_000, 80_000, 4));
        assert_eq!((c.target_network_frequency, c.batch_size, c.end_e, c.exploration_fraction), (1000, 32, 0.01, 0.10));
        assert_eq!(c.arch, Arch::NatureCnn);
    }
}
