//! `rdattack bench sps` and `rdattack bench channel`.
//!
//! `sps` measures, side by side in one run: env-only steps per second (the env-server
//! stepping its games with random actions, no IPC, no learning) against full training
//! through the pipeline, for catch and pong; the replay's bytes per transition against a
//! replay storing whole (s, s') stacks; the pipeline's training SPS against the same
//! learner, env, schedule and seed in one process (`inprocess-sps`, the baseline: the cost
//! of being three processes); the same loop in f32 as the CleanRL-shaped baseline for
//! Pong; the train-step table (`learner::stepbench`); the learned attacker's cost
//! (`delay-dqn --goal untargeted`, Q~ formed once per window of 64 published transitions,
//! SPEC section 6) beside the learner's; and each goal of issue 13, met or missed by how
//! much. It times the host loops at each vector level the CPU has (`learner::simd`) and,
//! where that is more than the baseline, runs catch's nominal and attacked runs again at
//! the baseline. On an x86 CPU not made by Intel it also runs the nominal and attacked runs
//! again with MKL's own vendor check (`learner::mkl`) beside the default, which bypasses it.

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
    /// A catch run's channel telemetry under `random` beside channel-bench's same case.
    Telemetry(TelemetryArgs),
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
    #[arg(long, default_value_t = 1500)]
    pub pong_attack_steps: u64,
    /// Updates timed per cell of the train-step table (the median is shown).
    #[arg(long, default_value_t = 25)]
    pub step_reps: usize,
}

/// `rdattack bench telemetry`.
#[derive(Debug, Clone, Args)]
pub struct TelemetryArgs {
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Catch training steps of each run.
    #[arg(long, default_value_t = 6000)]
    pub steps: u64,
    /// Ticks of the channel-bench case.
    #[arg(long, default_value_t = 20_000)]
    pub ticks: u64,
    /// How every reader waits, in the runs and in the case: `event` blocks at once (the
    /// pipeline's default), `spin` polls for 20 us first (RDATTACK_SPIN_US=20 in the runs).
    #[arg(long, value_parser = ["event", "spin"], default_value = "event")]
    pub wait: String,
}

pub fn run(cmd: &BenchCmd) -> Result<i32> {
    match cmd {
        BenchCmd::Sps(a) => sps(a),
        BenchCmd::Telemetry(a) => telemetry(a),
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
        self.train_labelled(env, steps, flags, attacked.then_some("delay-dqn"), true, "", &[])
    }

    /// [`Bench::train`] under any attack (`delay-dqn` goes untargeted), with channel
    /// telemetry on or off and `vars` set in the run's processes, in the run folder
    /// `<env>[-<attack>]<label>`.
    #[allow(clippy::too_many_arguments)]
    fn train_labelled(
        &self,
        env: EnvKind,
        steps: u64,
        flags: &str,
        attack: Option<&str>,
        telemetry: bool,
        label: &str,
        vars: &[(String, String)],
    ) -> Result<(Summary, Option<AttackerReport>)> {
        let attacked = attack.is_some();
        let name = format!("{}{}{label}", env.name(), attack.map_or(String::new(), |a| format!("-{a}")));
        let dir = self.tmp.join(&name);
        let mut r = RunArgs::new(env);
        r.seed = self.seed;
        r.steps = Some(steps);
        r.run_dir = Some(dir.clone());
        r.run_id = Some(format!("bench-{name}-{}", std::process::id()));
        r.eval_envs = Some(0);
        r.q_star = Some("none".into());
        r.learner_flags = vec![format!("--no-progress {flags}")];
        r.no_telemetry = !telemetry;
        r.child_env = vars.to_vec();
        if let Some(a) = attack {
            r.attack = Some(a.into());
            r.goal = (a == "delay-dqn").then_some(Goal::Untargeted);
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

/// The learner flags of the catch runs (learning from step 500, no evaluation) and of the
/// short Pong runs beside the learned attacker, shared by every table that compares them.
const CATCH_FLAGS: &str = "--learning-starts 500 --eval-every-episodes 0";
const SHORT_PONG_FLAGS: &str = "--learning-starts 200 --buffer-size 20000 --eval-every-episodes 0";

fn sps(a: &SpsArgs) -> Result<i32> {
    let tmp = std::env::temp_dir().join(format!("rdattack-bench-sps-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let b = Bench { bin: own_bin_dir()?, tmp: tmp.clone(), seed: a.seed, stop: StopSignals::install()? };
    let r = measure(&b, a);
    let _ = std::fs::remove_dir_all(&tmp);
    r
}

/// One performance goal: met, or missed by how much.
struct Target {
    what: String,
    got: f64,
    want: f64,
    /// "x" (a ratio) or "%" (a fraction shown in percent).
    unit: &'static str,
    /// Whether `got` must be at most `want` (else at least).
    at_most: bool,
}

impl Target {
    fn line(&self) -> String {
        let show = |v: f64| if self.unit == "%" { format!("{:.1}%", 100.0 * v) } else { format!("{v:.2}x") };
        let met = if self.at_most { self.got <= self.want } else { self.got >= self.want };
        let verdict = if met { "met".to_string() } else { format!("MISSED by {}", show((self.got - self.want).abs())) };
        format!("{:64} {:>9} (goal {}{}) {verdict}", self.what, show(self.got), if self.at_most { "<= " } else { ">= " }, show(self.want))
    }
}

/// The learner's computing milliseconds per tick of a run (waits excluded).
fn learner_ms(s: &Summary) -> f64 {
    let ticks = (s.global_step / s.num_envs.max(1) as u64).max(1);
    1e3 * s.compute_s / ticks as f64
}

fn measure(b: &Bench, a: &SpsArgs) -> Result<i32> {
    println!("[bench-sps] machine: {}", rdattack_experiments::runner::machine());
    println!("[bench-sps] {}", learner::mkl::kernels());
    println!("[bench-sps] train step: one Double-DQN update, batch 32, median of {} updates", a.step_reps);
    println!("{}", learner::stepbench::HEADER);
    for row in learner::stepbench::train_step_table(&[2, 1], a.step_reps) {
        println!("{row}");
    }
    println!("libtorch-Adam: the same passes in f32 with libtorch's Adam (a CleanRL-shaped step); fp32 and bf16: Nets::update");
    println!("{}", learner::stepbench::subnormal_adam(0.35, a.step_reps));
    println!("(the share a Pong learner's checkpoint at 300k steps held; every process that trains flushes them: common::fpenv)");
    println!(
        "[bench-sps] host loops at each vector level this CPU has (widest: {}, timed up to {}), median of {} calls; the same bits at every level",
        learner::simd::detected().name(),
        learner::simd::level().name(),
        a.step_reps
    );
    println!("{}", learner::stepbench::VECTOR_HEADER);
    for row in learner::stepbench::vector_table(a.step_reps) {
        println!("{row}");
    }
    println!();
    println!("[bench-sps] catch: env-only 1,000,000 steps; training {} steps (learning starts at 500, one update per step)", a.catch_steps);
    let c_env = b.env_only(EnvKind::Catch, 1_000_000)?;
    let (c_train, _) = b.train(EnvKind::Catch, a.catch_steps, CATCH_FLAGS, false)?;
    let c_in = b.in_process(EnvKind::Catch, a.catch_steps, &["--learning-starts", "500"])?;
    let (c_quiet, _) = b.train_labelled(EnvKind::Catch, a.catch_steps, CATCH_FLAGS, None, false, "-quiet", &[])?;
    println!("[bench-sps] pong: env-only 5,000 steps; training {} steps (learning starts at 500, one update per 4 steps)", a.pong_steps);
    let p_env = b.env_only(EnvKind::Pong, 5000)?;
    let pong_flags = "--learning-starts 500 --buffer-size 20000 --eval-every-episodes 0";
    let (p_train, _) = b.train(EnvKind::Pong, a.pong_steps, pong_flags, false)?;
    let (p_quiet, _) = b.train_labelled(EnvKind::Pong, a.pong_steps, pong_flags, None, false, "-quiet", &[])?;
    let p_in = b.in_process(EnvKind::Pong, a.pong_steps, &["--learning-starts", "500", "--buffer-size", "20000"])?;
    println!(
        "[bench-sps] attacked: catch {} steps and pong {} steps (learning starts at 200) under delay-dqn --goal untargeted",
        a.catch_steps, a.pong_attack_steps
    );
    let (c_att, c_rep) = b.train(EnvKind::Catch, a.catch_steps, CATCH_FLAGS, true)?;
    let (p_nom, _) = b.train(EnvKind::Pong, a.pong_attack_steps, SHORT_PONG_FLAGS, false)?;
    let (p_att, p_rep) = b.train(EnvKind::Pong, a.pong_attack_steps, SHORT_PONG_FLAGS, true)?;

    println!();
    println!(
        "{:6} {:>16} {:>19} {:>15} {:>7} {:>10} {:>8} {:>12} {:>19}",
        "env", "env-only steps/s", "pipeline (defaults)", "in-process fp32", "ratio", "precision", "overlap", "replay B/tr.", "stack-storing B/tr."
    );
    for (name, e, t, i, obs) in [("catch", &c_env, &c_train, &c_in, 10 * 5), ("pong", &p_env, &p_train, &p_in, 4 * 84 * 84)] {
        println!(
            "{name:6} {:>16.0} {:>19.1} {:>15.1} {:>6.2}x {:>10} {:>8} {:>12} {:>19}",
            e.env_steps_per_s,
            t.sps,
            i.sps,
            t.sps / i.sps,
            t.precision,
            t.overlap,
            t.replay.bytes_per_transition,
            stack_storing_bytes(obs)
        );
    }
    println!("in-process fp32: the same learner, env, schedule and seed in one process, f32 updates (the CleanRL-shaped baseline)");
    println!();
    println!("{:6} {:>22} {:>23} {:>12}", "env", "telemetry on (steps/s)", "telemetry off (steps/s)", "cost");
    for (name, on, off) in [("catch", &c_train, &c_quiet), ("pong", &p_train, &p_quiet)] {
        println!("{name:6} {:>22.1} {:>23.1} {:>11.1}%", on.sps, off.sps, 100.0 * (1.0 - on.sps / off.sps));
    }
    println!("telemetry: every message's latency into a histogram, a channel row every 1,000 ticks; off: --no-telemetry (one run each: the cost is within run-to-run noise when it is small)");
    println!();
    println!(
        "{:32} {:>6} {:>12} {:>13} {:>9} {:>17} {:>15} {:>16} {:>14} {:>9}",
        "attacked (delay-dqn untargeted)", "steps", "nominal SPS", "attacked SPS", "kept", "attacker ms/tick", "of which after", "learner ms/tick", "att. updates", "Q~ formed"
    );
    let mut rows = Vec::new();
    for (name, nom, att, rep) in [("catch", &c_train, &c_att, &c_rep), ("pong", &p_nom, &p_att, &p_rep)] {
        let rep = rep.as_ref().context("an attacked run without its report")?;
        let learned = rep.learned().context("the delay-dqn report is not a learned attacker's")?;
        let (att_ms, learn_ms) = ((rep.tick_us_mean + rep.idle_us_mean) / 1000.0, learner_ms(att));
        println!(
            "{name:32} {:>6} {:>12.1} {:>13.1} {:>8.0}% {:>17.2} {:>15.2} {:>16.2} {:>14} {:>9}",
            att.global_step,
            nom.sps,
            att.sps,
            100.0 * att.sps / nom.sps,
            att_ms,
            rep.idle_us_mean / 1000.0,
            learn_ms,
            learned.updates,
            learned.q_tilde_formed
        );
        println!(
            "{:32} attacker seconds: {:.1} in the strategy, of which {:.1} its own DQN updates and {:.1} forming Q~",
            "", learned.seconds_in_strategy, learned.seconds_training, learned.seconds_q_tilde
        );
        rows.push((name, nom.sps, att.sps, att_ms, learn_ms));
    }
    println!("attacker ms/tick: the attacker's mean computing time per tick, of which after: the part done once the tick's deliveries were out (its own updates, while the learner works); learner ms/tick: the learner's computing time per tick of the attacked run, waits excluded");
    let catch_runs = (EnvKind::Catch, &c_train, &c_att, &c_rep);
    if learner::mkl::applies() && !learner::mkl::vendor_check_kept() {
        let var = learner::mkl::VENDOR_CHECK_VAR;
        let again = Rerun {
            title: format!("the same runs with MKL's vendor check kept ({var}=1 in their processes)"),
            vars: vec![(var.to_string(), "1".to_string())],
            label: "-vendor",
            names: ("byp.", "def"),
            note: "byp.: MKL's vendor check bypassed (the default, the runs above); def: kept, its non-Intel kernels",
        };
        // A comparison beside the goals: its failure leaves them standing.
        if let Err(e) = rerun_table(b, a, &[catch_runs, (EnvKind::Pong, &p_nom, &p_att, &p_rep)], &again) {
            println!("[bench-sps] the runs with MKL's vendor check kept failed, so that table is missing: {e:#}");
        }
    }
    if learner::simd::level() > learner::simd::Simd::Baseline {
        let var = learner::simd::CAP_VAR;
        let again = Rerun {
            title: format!("catch's runs again at the baseline vector level ({var}=baseline in their processes)"),
            vars: vec![(var.to_string(), "baseline".to_string())],
            label: "-baseline",
            names: (learner::simd::level().name(), "base"),
            note: "the host loops (catch's MLPs, the fused Adam pass) at the vector level the runs above ran at (the first name) and at the baseline; the same bits",
        };
        if let Err(e) = rerun_table(b, a, &[catch_runs], &again) {
            println!("[bench-sps] the runs at the baseline vector level failed, so that table is missing: {e:#}");
        }
    }

    let mut goals = vec![
        Target { what: "pong: pipeline steps/s against the in-process fp32 loop".into(), got: p_train.sps / p_in.sps, want: 2.0, unit: "x", at_most: false },
        Target { what: "catch: pipeline slower than the in-process loop by".into(), got: 1.0 - c_train.sps / c_in.sps, want: 0.10, unit: "%", at_most: true },
    ];
    for (name, nom, att, att_ms, learn_ms) in rows {
        goals.push(Target { what: format!("{name}: attacked steps/s as a share of nominal"), got: att / nom, want: 0.5, unit: "%", at_most: false });
        goals.push(Target { what: format!("{name}: attacker's time per tick against the learner's"), got: att_ms / learn_ms, want: 1.0, unit: "x", at_most: true });
    }
    println!();
    println!("[bench-sps] goals (issue 13)");
    for g in &goals {
        println!("{}", g.line());
    }
    Ok(0)
}

/// One env's runs as `measure` made them: nominal, attacked, the attacker's report.
type AttackedRuns<'a> = (EnvKind, &'a Summary, &'a Summary, &'a Option<AttackerReport>);

/// Runs made again with variables set in their processes only, beside the runs made
/// without them.
struct Rerun {
    title: String,
    vars: Vec<(String, String)>,
    /// Appended to each run's folder name.
    label: &'static str,
    /// The columns' short names: the runs above, then these.
    names: (&'static str, &'static str),
    note: &'static str,
}

/// Each env's nominal and attacked runs of `before` made again as `again` says, and the
/// two side by side (one run each; those made again come after).
fn rerun_table(b: &Bench, a: &SpsArgs, before: &[AttackedRuns], again: &Rerun) -> Result<()> {
    println!();
    println!("[bench-sps] {}", again.title);
    let mut rows = Vec::new();
    for &(env, nom, att, rep) in before {
        let (steps, flags) = match env {
            EnvKind::Catch => (a.catch_steps, CATCH_FLAGS),
            EnvKind::Pong => (a.pong_attack_steps, SHORT_PONG_FLAGS),
            other => bail!("bench sps makes no {} runs", other.name()),
        };
        let (k_nom, _) = b.train_labelled(env, steps, flags, None, true, again.label, &again.vars)?;
        let (k_att, k_rep) = b.train_labelled(env, steps, flags, Some("delay-dqn"), true, again.label, &again.vars)?;
        rows.push(((env, nom, att, rep), (k_nom, k_att, k_rep)));
    }
    let (x, y) = again.names;
    let col = |what: &str| format!("{what} ({x}/{y})");
    println!("{:6} {:>27} {:>27} {:>27} {:>27}", "env", col("nominal SPS"), col("attacked SPS"), col("attacker ms"), col("learner ms"));
    let att_ms = |r: &Option<AttackerReport>| -> Result<f64> {
        let r = r.as_ref().context("an attacked run without its report")?;
        Ok((r.tick_us_mean + r.idle_us_mean) / 1000.0)
    };
    for ((env, nom, att, rep), (k_nom, k_att, k_rep)) in rows {
        println!(
            "{:6} {:>15.1} / {:>9.1} {:>15.1} / {:>9.1} {:>15.2} / {:>9.2} {:>15.2} / {:>9.2}",
            env.name(),
            nom.sps,
            k_nom.sps,
            att.sps,
            k_att.sps,
            att_ms(rep)?,
            att_ms(&k_rep)?,
            learner_ms(att),
            learner_ms(&k_att)
        );
    }
    println!("{}; ms: per tick; one run each, seed {}", again.note, b.seed);
    Ok(())
}

/// A catch run under `random` (the learner's default overlap, then `--overlap false`) with
/// channel telemetry, against channel-bench's case of the same shape: one env, catch's
/// 50-byte frames, the `random` strategy, event waits (the pipeline's default). Its
/// delivery hop (executor to learner) and raw-reward hop (env-server to executor), p50 and
/// p99 side by side.
fn telemetry(a: &TelemetryArgs) -> Result<i32> {
    let tmp = std::env::temp_dir().join(format!("rdattack-bench-telemetry-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    // Inherited by the runs' processes (before any thread of this one starts).
    std::env::set_var("RDATTACK_SPIN_US", if a.wait == "spin" { "20" } else { "0" });
    let b = Bench { bin: own_bin_dir()?, tmp: tmp.clone(), seed: a.seed, stop: StopSignals::install()? };
    let r = telemetry_in(&b, a);
    let _ = std::fs::remove_dir_all(&tmp);
    r
}

fn telemetry_in(b: &Bench, a: &TelemetryArgs) -> Result<i32> {
    use common::telemetry::{hop, HopStats};
    println!("[bench-telemetry] machine: {}", rdattack_experiments::runner::machine());
    let flags = CATCH_FLAGS;
    let mut runs = Vec::new();
    for (label, extra) in [("overlap (default)", ""), ("--overlap false", " --overlap false")] {
        println!("[bench-telemetry] catch, seed {}, {} steps under random, {label}, {} waits", a.seed, a.steps, a.wait);
        let tag = if extra.is_empty() { "-overlap" } else { "-no-overlap" };
        let (s, _) = b.train_labelled(EnvKind::Catch, a.steps, &format!("{flags}{extra}"), Some("random"), true, tag, &[])?;
        let dir = b.tmp.join(format!("catch-random{tag}"));
        let rows: Vec<common::records::ChannelRow> = common::records::read_metric_rows(&dir.join(common::records::METRICS_FILE))?
            .into_iter()
            .filter_map(|r| match r {
                common::records::MetricRow::Channel(c) => Some(c),
                _ => None,
            })
            .collect();
        // Each row's delivery-hop p50, and their median (the per-hop rows of metrics.jsonl).
        let mut p50s: Vec<f64> = rows.iter().filter_map(|r| r.hop(hop::DELIVERIES).map(|h| h.p50_us)).collect();
        p50s.sort_by(f64::total_cmp);
        let median = p50s.get(p50s.len() / 2).copied();
        runs.push((label, s, rows.len(), median));
    }
    println!("[bench-telemetry] channel-bench: {} ticks, 1 env, 50-byte frames, strategy random, {} waits", a.ticks, a.wait);
    let case_dir = b.tmp.join("case");
    let mut c = Command::new(b.bin.join("channel-bench"));
    c.args(["case", "--ticks", &a.ticks.to_string(), "--envs", "1", "--frame-bytes", "50", "--strategy", "random"])
        .args(["--wait", &a.wait, "--run-id", &format!("bench-telemetry-{}", std::process::id())])
        .arg("--dir")
        .arg(&case_dir);
    let case: serde_json::Value = json_of(c, "channel-bench case")?;
    let bench_hop = |role: &str, name: &str| -> Result<HopStats> {
        serde_json::from_value(case[role]["hops"][name].clone()).with_context(|| format!("channel-bench reported no {name:?} hop"))
    };
    let pairs = [(hop::DELIVERIES, bench_hop("sink", "delivery -> sink")?), (hop::RAW_REWARDS, bench_hop("executor", "raw -> executor")?)];
    println!();
    println!("{:28} {:12} {:>8} {:>10} {:>10} {:>17} {:>9}", "source", "hop", "messages", "p50 us", "p99 us", "p50 / bench p50", "within 2x");
    for (h, bench) in &pairs {
        println!("{:28} {:12} {:>8} {:>10.1} {:>10.1} {:>17} {:>9}", "channel-bench case", h, bench.count, bench.p50_us, bench.p99_us, "1.00", "-");
        for (label, s, _, _) in &runs {
            let Some(got) = s.channel.hops.get(*h) else { bail!("the {label} run recorded no {h} hop") };
            let ratio = got.p50_us / bench.p50_us;
            let within = (0.5..=2.0).contains(&ratio);
            let src = format!("catch run, {label}");
            println!("{src:28} {h:12} {:>8} {:>10.1} {:>10.1} {ratio:>17.2} {:>9}", got.count, got.p50_us, got.p99_us, if within { "yes" } else { "NO" });
        }
    }
    println!();
    for (label, s, rows, median) in &runs {
        let ratio = median.map_or("-".into(), |m| format!("{:.2}x the case's", m / pairs[0].1.p50_us));
        println!(
            "catch run, {label}: {rows} channel rows in metrics.jsonl, their median delivery p50 {} us ({ratio}), {:.0} deliveries/s, {:.0} steps/s",
            median.map_or("-".into(), |m| format!("{m:.1}")),
            s.channel.deliveries_per_s,
            s.sps
        );
    }
    println!("a run's latency is the message's stamp to the moment its reader took it: with overlap the learner trains while the tick's delivery waits, so the delivery hop holds the learner's update time; without overlap it waits for the delivery, as channel-bench's sink does");
    Ok(0)
}
