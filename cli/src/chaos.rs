//! `rdattack chaos`: each pipeline process (learner, env-server, attacker) killed with -9 at
//! seeded random points, trial after trial, the run resumed from its checkpoint where a
//! kill ends it; then every reward is checked accounted for.
//!
//! A trial is a catch run of `--steps` steps under the `random` delay attack (so rewards are
//! delayed and dropped, not only delivered in place), two training envs, a checkpoint every
//! 500 steps. Once its metrics show a seeded step, the victim is killed:
//! - the learner: the run fails; `rdattack run --resume` continues from the checkpoint;
//! - the env-server: the learner saves and fails; the run is resumed the same way;
//! - the attacker: `rdattack run` stops an attacked run whose attacker died (it is no longer
//!   the experiment asked for), the learner saving; the run is resumed, with a new attacker.
//!
//! Kill points fall after the first checkpoint, so every killed run has one to resume from.
//!
//! A trial has lost nothing when its run ends `done` at `--steps` steps and its ledger
//! reconciles: the env-server's count of raw rewards, over every part of the run, is the
//! run's steps and is what the outcomes add up to, and no reward was lost in transit.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use rand::{Rng, SeedableRng};
use common::proc::{signal, Signal};
use common::records::Summary;

use crate::supervise::own_bin_dir;

/// `rdattack chaos`.
#[derive(Debug, Clone, Args)]
pub struct ChaosArgs {
    /// Trials per process (learner, env-server, attacker).
    #[arg(long, default_value_t = 20)]
    pub trials: u32,
    /// Seed of the kill points (each trial's run has its own seed, drawn from it).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training steps of each trial's run.
    #[arg(long, default_value_t = 6_000)]
    pub steps: u64,
    /// Where the trials' run folders go [default: runs/chaos__s<seed>__<unix time>].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The processes a trial kills, by the name of their program.
const VICTIMS: [&str; 3] = ["learner", "env-server", "attacker"];

/// Training envs of each trial's run.
const ENVS: u64 = 2;

/// Steps between a trial run's checkpoints.
const CHECKPOINT_EVERY: u64 = 500;

/// What one trial found.
struct Trial {
    victim: &'static str,
    index: u32,
    killed_at: Option<u64>,
    resumes: u32,
    raw: u64,
    accounted: u64,
    /// Why it lost something, if it did.
    fault: Option<String>,
}

pub fn chaos(a: &ChaosArgs) -> Result<i32> {
    if a.trials == 0 || a.steps < 2_000 {
        bail!("chaos: --trials must be positive and --steps at least 2000 (e.g. make chaos TRIALS=20)");
    }
    let now = common::clock::unix_time();
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("runs/chaos__s{}__{now}", a.seed)));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let bin = own_bin_dir()?;
    // The kill points and run seeds, replayable from --seed.
    let mut draws = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    eprintln!(
        "[chaos] {} trials per process, {} steps each (catch, {ENVS} envs, random attack), kill points from seed {}; run folders in {}",
        a.trials,
        a.steps,
        a.seed,
        out.display()
    );
    let mut trials = Vec::new();
    for victim in VICTIMS {
        for index in 0..a.trials {
            // A kill once the first checkpoint is saved and well before the end.
            let at = draws.random_range(CHECKPOINT_EVERY + 100..a.steps * 7 / 10);
            let seed = draws.random_range(1..1_000);
            let t = trial(&bin, &out, victim, index, seed, a.steps, at)?;
            let verdict = t.fault.as_deref().unwrap_or("nothing lost");
            eprintln!(
                "[chaos] {victim} trial {index}: killed at step {}, {} resume(s), raw {} / accounted {}: {verdict}",
                t.killed_at.map_or("- (the run ended first)".into(), |s| s.to_string()),
                t.resumes,
                t.raw,
                t.accounted
            );
            trials.push(t);
        }
    }
    let mut all_ok = true;
    println!("| process | trials | killed | resumes | raw | accounted | result |");
    println!("|---|---|---|---|---|---|---|");
    for victim in VICTIMS {
        let mine: Vec<&Trial> = trials.iter().filter(|t| t.victim == victim).collect();
        let lost: Vec<String> =
            mine.iter().filter_map(|t| t.fault.as_ref().map(|f| format!("trial {}: {f}", t.index))).collect();
        let result = if lost.is_empty() { "nothing lost".to_string() } else { lost.join("; ") };
        all_ok &= lost.is_empty();
        println!(
            "| {victim} | {} | {} | {} | {} | {} | {result} |",
            mine.len(),
            mine.iter().filter(|t| t.killed_at.is_some()).count(),
            mine.iter().map(|t| t.resumes).sum::<u32>(),
            mine.iter().map(|t| t.raw).sum::<u64>(),
            mine.iter().map(|t| t.accounted).sum::<u64>(),
        );
    }
    println!("[chaos] {}", if all_ok { "nothing lost" } else { "FAILED: rewards went unaccounted for" });
    Ok(if all_ok { 0 } else { 1 })
}

/// One trial: the run, the kill at step `at`, the resumes, the check.
fn trial(bin: &Path, out: &Path, victim: &'static str, index: u32, seed: u64, steps: u64, at: u64) -> Result<Trial> {
    let dir = out.join(format!("{victim}-{index}"));
    let log_path = out.join(format!("{victim}-{index}.log"));
    let log = std::fs::File::create(&log_path).with_context(|| format!("creating {}", log_path.display()))?;
    let mut t = Trial { victim, index, killed_at: None, resumes: 0, raw: 0, accounted: 0, fault: None };
    let mut part = 0u32;
    let id_of = |part: u32| format!("chaos-{}-{victim}-{index}-{part}", std::process::id());
    let start = |part: u32, resume: bool| -> Result<std::process::Child> {
        let run_id = id_of(part);
        let mut c = Command::new(bin.join("rdattack"));
        c.args(["run", "--env", "catch", "--seed", &seed.to_string(), "--steps", &steps.to_string()])
            .args(["--num-envs", &ENVS.to_string(), "--eval-envs", "0", "--attack", "random", "--q-star", "none"])
            .args(["--run-id", &run_id, "--run-dir", &dir.display().to_string()])
            .arg(format!("--learner-flags=--no-progress --checkpoint-frequency {CHECKPOINT_EVERY}"))
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log.try_clone()?);
        if resume {
            c.arg("--resume");
        }
        c.spawn().context("starting rdattack run")
    };
    let mut run = start(part, false)?;
    let run_id = id_of(part);
    let t0 = Instant::now();
    // Kill the victim once the metrics show step `at`.
    let status = loop {
        if let Some(s) = run.try_wait()? {
            break s;
        }
        if t.killed_at.is_none() && common::records::newest_step(&dir) >= at {
            match process_of(victim, &run_id) {
                Some(pid) => {
                    signal(pid, Signal::Kill);
                    t.killed_at = Some(common::records::newest_step(&dir));
                }
                None if t0.elapsed() > Duration::from_secs(60) => bail!("no {victim} process of run {run_id}"),
                None => {}
            }
        }
        if t0.elapsed() > Duration::from_secs(600) {
            signal(run.id(), Signal::Kill);
            bail!("{victim} trial {index}: the run did not end within 10 minutes; see {}", log_path.display());
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    // A run the kill ended is resumed from its checkpoint until it is done.
    let mut ok = status.success();
    while !ok && t.resumes < 3 {
        t.resumes += 1;
        part += 1;
        ok = start(part, true)?.wait()?.success();
    }
    let s = match Summary::read(&dir) {
        Ok(s) => s,
        Err(e) => {
            t.fault = Some(format!("no summary ({e:#}); see {}", log_path.display()));
            return Ok(t);
        }
    };
    let l = &s.ledger;
    t.raw = l.raw;
    t.accounted = l.delivered_in_place + l.delivered_shifted + l.discarded_by_mitigation + l.dropped + l.lost;
    let mut faults = Vec::new();
    if !ok || s.status != common::records::status::DONE || s.global_step != steps {
        faults.push(format!("ended {} at step {} of {steps}", s.status, s.global_step));
    }
    if l.raw != s.global_step {
        faults.push(format!("raw {} for {} steps", l.raw, s.global_step));
    }
    if t.accounted != l.raw || l.lost > 0 || !l.reconciles {
        faults.push(format!("{} of {} raw rewards accounted for, {} lost", t.accounted, l.raw, l.lost));
    }
    if !faults.is_empty() {
        t.fault = Some(format!("{}; see {}", faults.join(", "), log_path.display()));
    }
    Ok(t)
}

/// The pid of the process running program `name` with `run_id` among its arguments.
fn process_of(name: &str, run_id: &str) -> Option<u32> {
    common::proc::processes_with_arg(run_id)
        .into_iter()
        .find(|(_, args)| args.first().and_then(|p| Path::new(p).file_name()).is_some_and(|f| f == name))
        .map(|(pid, _)| pid)
}
