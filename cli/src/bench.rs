//! `rdattack bench sps` and `rdattack bench channel`.
//!
//! `sps` measures, side by side in one run: env-only steps per second (the env-server
//! stepping its games with random actions, no IPC, no learning) against full training
//! through the pipeline, for catch and pong; the replay's bytes per transition against a
//! replay storing whole (s, s') stacks; the pipeline's training SPS against the same
//! learner, env, schedule and seed in one process (`inprocess-sps`, the baseline: the cost
//! of being three processes); and the learned attacker's cost (`delay-dqn --goal
//! untargeted`, a Q~ update of a copy of the learner's network every tick, SPEC section 6).

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use common::config::EnvKind;
use common::records::{AttackerReport, EnvOnlyBench, InProcessBench, Summary};

use attacker::strategy::Goal;
use crate::supervise::{self, own_bin_dir, Output, RunArgs, StopSignals};

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// Steps per second: env-only, pipeline, in-process; the learned attacker's cost per tick.
    Sps(SpsArgs),
    /// Latency per hop and deliveries/s over iceoryx2 against Unix sockets (channel-bench).
    Channel {
        /// Where the JSON results go.
        #[arg(long, default_value = "runs/bench-channel.json")]
        out: PathBuf,
        /// More channel-bench flags.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        rest: Vec<String>,
    },
}

#[derive(Debug, Clone, Args)]
pub struct SpsArgs {
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Catch training steps (nominal and attacked).
    #[arg(long, default_value_t = 6000)]
    pub catch_steps: u64,
    /// Pong training steps (nominal, against in-process).
    #[arg(long, default_value_t = 3000)]
    pub pong_steps: u64,
    /// Pong steps under the learned attacker (and its nominal twin).
    #[arg(long, default_value_t = 700)]
    pub pong_attack_steps: u64,
}

pub fn run(cmd: &BenchCmd) -> Result<i32> {
    match cmd {
        BenchCmd::Sps(a) => sps(a),
        BenchCmd::Channel { out, rest } => {
            if let Some(d) = out.parent() {
                std::fs::create_dir_all(d)?;
            }
            let s = Command::new(own_bin_dir()?.join("channel-bench"))
                .arg("run")
                .arg("--out")
                .arg(out)
                .args(rest)
                .status()
                .context("starting channel-bench")?;
            Ok(supervise::exit_code(s))
        }
    }
}

fn json_of<T: serde::de::DeserializeOwned>(mut cmd: Command, what: &str) -> Result<T> {
    let o = cmd.output().with_context(|| format!("starting {what}"))?;
    if !o.status.success() {
        bail!("{what} failed: {}", String::from_utf8_lossy(&o.stderr));
    }
    let text = String::from_utf8_lossy(&o.stdout);
    let line = text.lines().last().unwrap_or_default();
    serde_json::from_str(line).with_context(|| format!("{what} printed {line:?}, not its record"))
}

struct Bench {
    bin: PathBuf,
    tmp: PathBuf,
    seed: u64,
    stop: StopSignals,
}

impl Bench {
    fn env_only(&self, env: EnvKind, steps: u64) -> Result<EnvOnlyBench> {
        let mut c = Command::new(self.bin.join("env-server"));
        c.args(["--env", env.name(), "--run-id", &format!("bench-{}-{}", env.name(), std::process::id())])
            .args(["--seed", &self.seed.to_string(), "--bench-steps", &steps.to_string()]);
        json_of(c, "env-server --bench-steps")
    }

    fn in_process(&self, env: EnvKind, steps: u64, flags: &[&str]) -> Result<InProcessBench> {
        let mut c = Command::new(self.bin.join("inprocess-sps"));
        c.args(["--env", env.name(), "--seed", &self.seed.to_string(), "--total-timesteps", &steps.to_string()]).args(flags);
        json_of(c, "inprocess-sps")
    }

    /// A training run without evaluation; its summary and, attacked, its attacker's report.
    fn train(&self, env: EnvKind, steps: u64, flags: &str, attacked: bool) -> Result<(Summary, Option<AttackerReport>)> {
        let name = format!("{}{}", env.name(), if attacked { "-delay-dqn" } else { "" });
        let dir = self.tmp.join(&name);
        let mut r = RunArgs::new(env);
        r.seed = self.seed;
        r.steps = Some(steps);
        r.run_dir = Some(dir.clone());
        r.run_id = Some(format!("bench-{name}-{}", std::process::id()));
        r.eval_envs = Some(0);
        r.q_star = Some("none".into());
        r.learner_flags = vec![format!("--no-progress {flags}")];
        if attacked {
            r.attack = Some("delay-dqn".into());
            r.goal = Some(Goal::Untargeted);
        }
        let log = self.tmp.join(format!("{name}.log"));
        let ended = supervise::run(&r, &self.stop, &Output::File(log.clone()))?;
        if ended.code != 0 {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(5).collect();
            bail!("the {name} training run failed (exit {}):\n{}", ended.code, tail.into_iter().rev().collect::<Vec<_>>().join("\n"));
        }
        let report = if attacked {
            Some(AttackerReport::read_all(&dir)?.into_iter().next().context("the attacked run left no attacker report")?)
        } else {
            None
        };
        Ok((Summary::read(&dir)?, report))
    }
}

/// Bytes per transition of a replay storing s and s' stacks, action, reward, done.
fn stack_storing_bytes(obs_bytes: usize) -> usize {
    2 * obs_bytes + 4 + 4 + 1
}

fn sps(a: &SpsArgs) -> Result<i32> {
    let tmp = std::env::temp_dir().join(format!("rdattack-bench-sps-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let b = Bench { bin: own_bin_dir()?, tmp: tmp.clone(), seed: a.seed, stop: StopSignals::install()? };
    let r = measure(&b, a);
    let _ = std::fs::remove_dir_all(&tmp);
    r
}

fn measure(b: &Bench, a: &SpsArgs) -> Result<i32> {
    println!("[bench-sps] machine: {}", rdattack_experiments::runner::machine());
    println!("[bench-sps] catch: env-only 1,000,000 steps; training {} steps (learning starts at 500, one update per step)", a.catch_steps);
    let c_env = b.env_only(EnvKind::Catch, 1_000_000)?;
    let (c_train, _) = b.train(EnvKind::Catch, a.catch_steps, "--learning-starts 500 --eval-every-episodes 0", false)?;
    let c_in = b.in_process(EnvKind::Catch, a.catch_steps, &["--learning-starts", "500"])?;
    println!("[bench-sps] pong: env-only 5,000 steps; training {} steps (learning starts at 500, one update per 4 steps)", a.pong_steps);
    let p_env = b.env_only(EnvKind::Pong, 5000)?;
    let pong_flags = "--learning-starts 500 --buffer-size 20000 --eval-every-episodes 0";
    let (p_train, _) = b.train(EnvKind::Pong, a.pong_steps, pong_flags, false)?;
    let p_in = b.in_process(EnvKind::Pong, a.pong_steps, &["--learning-starts", "500", "--buffer-size", "20000"])?;
    println!(
        "[bench-sps] attacked: catch {} steps and pong {} steps (learning starts at 200) under delay-dqn --goal untargeted",
        a.catch_steps, a.pong_attack_steps
    );
    let (c_att, c_rep) = b.train(EnvKind::Catch, a.catch_steps, "--learning-starts 500 --eval-every-episodes 0", true)?;
    let short = "--learning-starts 200 --buffer-size 20000 --eval-every-episodes 0";
    let (p_nom, _) = b.train(EnvKind::Pong, a.pong_attack_steps, short, false)?;
    let (p_att, p_rep) = b.train(EnvKind::Pong, a.pong_attack_steps, short, true)?;

    println!();
    println!(
        "{:6} {:>17} {:>18} {:>11} {:>9} {:>8} {:>13} {:>20}",
        "env", "env-only steps/s", "pipeline training", "in-process", "overhead", "updates", "replay B/tr.", "stack-storing B/tr."
    );
    for (name, e, t, i, obs) in [("catch", &c_env, &c_train, &c_in, 10 * 5), ("pong", &p_env, &p_train, &p_in, 4 * 84 * 84)] {
        let over = 100.0 * (i.sps - t.sps) / i.sps;
        println!(
            "{name:6} {:>17.0} {:>18.1} {:>11.1} {over:>8.1}% {:>8} {:>13} {:>20}",
            e.env_steps_per_s,
            t.sps,
            i.sps,
            t.updates,
            t.replay.bytes_per_transition,
            stack_storing_bytes(obs)
        );
    }
    println!("overhead: how much slower the three-process pipeline trains than the same loop in one process (goal on pong: at most 5%)");
    println!();
    println!(
        "{:32} {:>6} {:>12} {:>13} {:>17} {:>14} {:>17}",
        "attacked (delay-dqn untargeted)", "steps", "nominal SPS", "attacked SPS", "attacker ms/tick", "in strategy s", "attacker updates"
    );
    for (name, nom, att, rep) in [("catch", &c_train, &c_att, &c_rep), ("pong", &p_nom, &p_att, &p_rep)] {
        let rep = rep.as_ref().context("an attacked run without its report")?;
        let learned = rep.learned().context("the delay-dqn report is not a learned attacker's")?;
        println!(
            "{name:32} {:>6} {:>12.1} {:>13.1} {:>17.2} {:>14.1} {:>17}",
            att.global_step,
            nom.sps,
            att.sps,
            rep.tick_us_mean / 1000.0,
            learned.seconds_in_strategy,
            learned.updates
        );
    }
    println!("attacker ms/tick: mean time the attacker spends on one tick (its own DQN step, the proxy reward's Q~ update on the last 64 published transitions)");
    Ok(0)
}
