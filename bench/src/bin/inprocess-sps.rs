//! `inprocess-sps`: the learner's training loop with the environment in the same process
//! and no IPC: the same `Agent`, env, schedule and seeds as a pipeline run with honest
//! rewards. `make bench-sps` sets it beside the pipeline's SPS to show the cost of being
//! three processes. Prints one JSON line.

use anyhow::Result;
use clap::Parser;
use common::config::EnvKind;
use env_server::envs::{self, Role};
use learner::agent::{Agent, ObsShape};
use learner::config::Config;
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
}

fn main() -> Result<()> {
    let a = Args::parse();
    let d = Config::defaults(a.env);
    let cfg = Config {
        seed: a.seed,
        total_timesteps: a.total_timesteps,
        learning_starts: a.learning_starts.unwrap_or(d.learning_starts),
        buffer_size: a.buffer_size.unwrap_or(d.buffer_size),
        ..d
    };
    let rom_dir = a.rom_dir.or_else(|| std::env::var_os("RDATTACK_ROM_DIR").map(PathBuf::from)).unwrap_or("data/roms".into());
    let mut env = envs::make(a.env, a.seed, Role::Train, &rom_dir)?;
    let spec = env.spec();
    let shape = ObsShape { frame: spec.frame_shape, stack: spec.frame_stack, num_actions: spec.num_actions, divisor: spec.obs_divisor };
    let mut agent = Agent::new(cfg.clone(), shape, 1);
    let fb = shape.frame_bytes();
    let mut obs = vec![0u8; shape.obs_bytes()];
    env.reset();
    env.write_obs(&mut obs);
    let mut cur = agent.replay.push_frame(0, &obs[obs.len() - fb..], true);
    let start = Instant::now();
    while agent.counters.global_step < cfg.total_timesteps {
        let act = agent.act(&obs, 1, cfg.epsilon(agent.counters.global_step))[0];
        let out = env.step(act as usize);
        if out.done {
            env.reset();
        }
        env.write_obs(&mut obs);
        agent.replay.set_action(0, cur, act, out.done);
        let next = agent.replay.push_frame(0, &obs[obs.len() - fb..], out.done);
        agent.replay.complete(0, cur, Some(out.reward));
        cur = next;
        agent.counters.global_step += 1;
        while agent.counters.updates < cfg.updates_due(agent.counters.global_step) {
            if agent.train_step().is_none() {
                break;
            }
        }
        while agent.counters.target_syncs < cfg.target_syncs_due(agent.counters.global_step) {
            agent.sync_target();
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({"env": a.env.name(), "steps": agent.counters.global_step, "updates": agent.counters.updates,
                           "seconds": secs, "sps": agent.counters.global_step as f64 / secs})
    );
    Ok(())
}
