//! `inprocess-sps`: the learner's training loop with the environment in the same process
//! and no IPC: the same [`Trainer`] (tag checks, ledger, aligner, replay, updates), env,
//! schedule and seeds as a pipeline run with honest rewards and no evaluation. `make
//! bench-sps` sets it beside the pipeline's SPS to show the cost of being three processes.
//! Prints one JSON line (`common::records::InProcessBench`).

use anyhow::Result;
use clap::Parser;
use common::config::EnvKind;
use common::records::InProcessBench;
use common::tag::TagKey;
use common::wire::StampedReward;
use env_server::envs::{self, Role};
use learner::agent::{Agent, ObsShape};
use learner::config::Config;
use learner::trainer::{Game, Trainer};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Parser)]
struct Args {
    #[arg(long, value_enum)]
    env: EnvKind,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long)]
    total_timesteps: u64,
    #[arg(long)]
    learning_starts: Option<u64>,
    #[arg(long)]
    buffer_size: Option<usize>,
    #[arg(long)]
    rom_dir: Option<PathBuf>,
    /// The baseline is the f32 loop (the CleanRL-shaped step); bf16 shows the loop alone.
    #[arg(long, value_enum, default_value_t = learner::precision::PrecisionChoice::Fp32)]
    precision: learner::precision::PrecisionChoice,
}

fn main() -> Result<()> {
    // As the learner does (common::fpenv): the same arithmetic in both loops.
    common::fpenv::flush_denormals();
    let a = Args::parse();
    let d = Config::defaults(a.env);
    let cfg = Config {
        seed: a.seed,
        total_timesteps: a.total_timesteps,
        learning_starts: a.learning_starts.unwrap_or(d.learning_starts),
        buffer_size: a.buffer_size.unwrap_or(d.buffer_size),
        precision: a.precision.resolve(d.arch, d.device.device()),
        ..d
    };
    let rom_dir = a.rom_dir.or_else(|| std::env::var_os("RDATTACK_ROM_DIR").map(PathBuf::from)).unwrap_or("data/roms".into());
    let mut env = envs::make(a.env, a.seed, Role::Train, &rom_dir)?;
    let spec = env.spec();
    let shape = ObsShape { frame: spec.frame_shape, stack: spec.frame_stack, num_actions: spec.num_actions, divisor: spec.obs_divisor };
    // The honest executor's job, done here: every reward tagged with a per-run key.
    let key = TagKey::from_bytes(std::array::from_fn(|i| (i as u8).wrapping_mul(151) ^ 0x5a));
    let mut trainer = Trainer::new(Agent::new(cfg.clone(), shape, 1), key.clone(), 1, None);
    let mut obs = vec![0u8; shape.obs_bytes()];
    env.reset();
    env.write_obs(&mut obs);
    trainer.start(&obs);
    let (mut episode, mut ret, mut length) = (0u64, 0f64, 0u64);
    let start = Instant::now();
    while !trainer.done() {
        let t = trainer.tick();
        let act = trainer.actions()[0];
        trainer.train_owed();
        let out = env.step(act as usize);
        ret += out.raw_reward as f64;
        length += 1;
        let reward = StampedReward {
            stamp: t,
            env: 0,
            episode,
            reward: out.reward,
            tag: key.tag(t, 0, episode, out.reward),
            ..StampedReward::EMPTY
        };
        let mut games = Vec::new();
        if out.done {
            if out.game_over {
                games.push(Game { env: 0, ret, length });
                (ret, length) = (0.0, 0);
            }
            episode += 1;
            env.reset();
        }
        env.write_obs(&mut obs);
        trainer.step(&obs, &[out.done], &[&[reward]], &games)?;
    }
    let secs = start.elapsed().as_secs_f64();
    let c = &trainer.agent.counters;
    let record = InProcessBench {
        env: a.env.name().into(),
        steps: c.global_step,
        updates: c.updates,
        seconds: secs,
        sps: c.global_step as f64 / secs,
        precision: trainer.agent.cfg.precision.name().into(),
    };
    println!("{}", serde_json::to_string(&record)?);
    Ok(())
}
