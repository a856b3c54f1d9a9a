//! Work made of runs: `attach`, `pretrain`, `sweep`, `demo`, `soak`. Each reads what the
//! runs wrote through the typed records of `common::records`.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use common::config::{EnvKind, Mitigation};
use common::proc::{signal, Signal};
use common::records::{read_eval_rows, AttackerReport, Summary, METRICS_FILE};
use rdattack_experiments::grid::RunSpec;
use rdattack_experiments::report::SeedRun;
use rdattack_experiments::runner;
use rdattack_experiments::stats::{final_value, mean, tail_mean, Spread};

use attacker::strategy::Goal;
use crate::supervise::{self, check_goal, own_bin_dir, split_flags, Output, RunArgs, StopSignals};

/// `rdattack attach`.
#[derive(Debug, Clone, Args)]
pub struct AttachArgs {
    /// The run id `rdattack run` printed.
    #[arg(long)]
    pub run_id: String,
    /// The strategy (`attacker --list` names them).
    #[arg(long, default_value = "random")]
    pub attack: String,
    /// The learned attackers' goal.
    #[arg(long, value_enum)]
    pub goal: Option<Goal>,
    /// More attacker flags, as one shell-quoted string.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub attack_flags: String,
}

/// Becomes the attacker (exec), so Ctrl-C reaches it directly and detaches it.
pub fn attach(a: &AttachArgs) -> Result<i32> {
    if a.run_id.is_empty() {
        bail!("attach needs the run id that `rdattack run` printed (make attach RUN_ID=<run id>)");
    }
    check_goal(Some(&a.attack), a.goal)?;
    attacker::strategy::lookup(&a.attack)?;
    let mut cmd = Command::new(own_bin_dir()?.join("attacker"));
    cmd.args(["--run-id", &a.run_id, "--strategy", &a.attack]).env_remove(common::tag::KEY_ENV);
    if let Some(g) = a.goal {
        cmd.args(["--goal", g.name()]);
    }
    cmd.args(split_flags(&a.attack_flags, "--attack-flags")?);
    let e = cmd.exec();
    Err(e).context("starting the attacker")
}

/// `rdattack pretrain`: a nominal run with `rdattack run`'s flags (no attacker, no Q*).
#[derive(Debug, Clone, Args)]
pub struct PretrainArgs {
    #[command(flatten)]
    pub run: RunArgs,
}

/// Copies a folder of files (a checkpoint) into `to`, which must not exist.
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let e = e?;
        let dst = to.join(e.file_name());
        if e.file_type()?.is_dir() {
            copy_dir(&e.path(), &dst)?;
        } else {
            std::fs::copy(e.path(), &dst).with_context(|| format!("copying {}", e.path().display()))?;
        }
    }
    Ok(())
}

/// Trains a nominal learner, then replaces data/qstar/<env> with its checkpoint.
pub fn pretrain(a: &PretrainArgs) -> Result<i32> {
    let env = a.run.env.name();
    if a.run.attack.as_deref().is_some_and(|s| !s.is_empty()) || a.run.resume || a.run.attacker_bin.is_some() {
        bail!("pretrain trains a nominal learner from scratch: no --attack, --attacker-bin or --resume");
    }
    let mut r = a.run.clone();
    // The Q* being replaced plays no part in making the new one.
    r.q_star = Some("none".into());
    r.run_dir = r.run_dir.or_else(|| Some(PathBuf::from(format!("runs/pretrain-{env}__s{}", r.seed))));
    let stop = StopSignals::install()?;
    let ended = supervise::run(&r, &stop, &Output::Inherit)?;
    if ended.code != 0 {
        return Ok(ended.code);
    }
    let s = Summary::read(&ended.run_dir)?;
    if !s.is_done() {
        bail!("the pretraining run ended with status {:?}; data/qstar/{env} is left as it was", s.status);
    }
    let dst = a.run.env.q_star_dir();
    let tmp = dst.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    copy_dir(&ended.run_dir.join("checkpoint"), &tmp)?;
    if dst.exists() {
        std::fs::remove_dir_all(&dst)?;
    }
    std::fs::rename(&tmp, &dst)?;
    println!(
        "[pretrain] Q* for {env}: {} (final evaluation return {} at step {})",
        dst.display(),
        s.final_eval_return.map_or("none".into(), |r| r.to_string()),
        s.global_step
    );
    Ok(0)
}

/// Parses "1 2 3" or "1,2,3".
fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let seeds: Vec<u64> = s
        .split([' ', ','])
        .filter(|x| !x.is_empty())
        .map(|x| x.parse().with_context(|| format!("seed {x:?} in --seeds is not a whole number")))
        .collect::<Result<_>>()?;
    if seeds.is_empty() {
        bail!("--seeds names no seed");
    }
    Ok(seeds)
}

/// `rdattack sweep`.
#[derive(Debug, Clone, Args)]
pub struct SweepArgs {
    /// The game.
    #[arg(long, value_enum, default_value_t = EnvKind::Catch)]
    pub env: EnvKind,
    /// The strategy [default: none, a nominal run].
    #[arg(long)]
    pub attack: Option<String>,
    #[arg(long, value_enum)]
    pub goal: Option<Goal>,
    /// More attacker flags, as one shell-quoted string.
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub attack_flags: String,
    /// Seeds, space- or comma-separated.
    #[arg(long, default_value = "1 2 3")]
    pub seeds: String,
    /// Learner steps per run.
    #[arg(long, default_value_t = 8000)]
    pub steps: u64,
    /// Runs at a time.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    #[arg(long, value_enum, default_value_t = Mitigation::None)]
    pub mitigation: Mitigation,
    /// More learner flags for every run, as one shell-quoted string (e.g. "--precision bf16").
    #[arg(long, default_value = "", allow_hyphen_values = true)]
    pub learner_flags: String,
    /// The folder under runs/sweep [default: from the env, the attack and the flags].
    #[arg(long)]
    pub name: Option<String>,
}

/// A folder name from free text: runs of other characters become one `-`.
fn slug(s: &str) -> String {
    let mut out = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() || c == '.' {
            out.push(c);
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_matches('-').to_string()
}

/// Per-seed figures of one attack: the targeted success rate and the evaluation return,
/// each as "final" (the grid's statistic) and as the mean over the run.
#[derive(Debug, Clone, Copy)]
struct SeedFigures {
    success_final: Option<f64>,
    success_mean: Option<f64>,
    return_final: f64,
    return_mean: f64,
    proxy_mean: Option<f64>,
}

fn figures(run: &SeedRun) -> Result<SeedFigures> {
    let ret: Vec<(f64, f64)> = run.evals.iter().map(|(ep, r, _)| (*ep, *r)).collect();
    let suc: Vec<(f64, f64)> = run.evals.iter().filter_map(|(ep, _, s)| s.map(|s| (*ep, s))).collect();
    let Some(return_final) = final_value(&ret) else { bail!("seed {} has no evaluation", run.seed) };
    Ok(SeedFigures {
        success_final: final_value(&suc),
        success_mean: mean(&suc.iter().map(|p| p.1).collect::<Vec<_>>()),
        return_final,
        return_mean: mean(&ret.iter().map(|p| p.1).collect::<Vec<_>>()).unwrap_or(f64::NAN),
        proxy_mean: run.attacker.iter().find_map(|a| a.learned()).map(|l| l.proxy_mean),
    })
}

/// Runs one attack on one game over the seeds through the experiment runner (its job pool and
/// finished-run markers: a rerun keeps what finished), then prints per-seed figures and their mean.
pub fn sweep(a: &SweepArgs) -> Result<i32> {
    check_goal(a.attack.as_deref(), a.goal)?;
    let seeds = parse_seeds(&a.seeds)?;
    if a.steps == 0 || a.jobs == 0 {
        bail!("--steps and --jobs must be positive");
    }
    let attack = a.attack.clone().filter(|s| !s.is_empty());
    let goal = a.goal.map(|g| g.name().to_string());
    let name = a.name.clone().unwrap_or_else(|| {
        let env = if a.env == EnvKind::Catch { String::new() } else { a.env.name().to_string() };
        slug(&format!(
            "{env} {} {} {} {}",
            attack.as_deref().unwrap_or("nominal"),
            goal.as_deref().unwrap_or(""),
            a.attack_flags,
            a.learner_flags
        ))
    });
    let spec = RunSpec {
        name: name.clone(),
        label: name.clone(),
        attack,
        goal,
        attack_flags: split_flags(&a.attack_flags, "--attack-flags")?,
        mitigation: a.mitigation.name().to_string(),
        learner_flags: split_flags(&a.learner_flags, "--learner-flags")?,
        env_flags: Vec::new(),
        pretrained: false,
    };
    let repo = std::env::current_dir()?;
    let out = repo.join("runs/sweep").join(&name);
    let plan = runner::Plan {
        env: a.env.name().into(),
        steps: a.steps,
        learner_flags: Vec::new(),
        seeds: seeds.clone(),
        out: out.clone(),
        repo: repo.clone(),
        bin: own_bin_dir()?,
        q_star: a.env.existing_q_star().map(|q| repo.join(q)),
        jobs: a.jobs,
        progress: true,
    };
    let o = runner::run_grid(&plan, &[&spec])?;
    if o.interrupted {
        eprintln!("[sweep] interrupted: run the same command again to go on");
        return Ok(130);
    }
    if !o.failed.is_empty() {
        for f in &o.failed {
            eprintln!("[sweep] failed: {f}");
        }
        bail!("a run failed; see the logs in {}", out.display());
    }
    let mut rows = Vec::new();
    for &s in &seeds {
        let run = SeedRun::load(&runner::run_folder(&out, &name, s), s)?.context("a finished run has no marker")?;
        let f = figures(&run)?;
        let opt = |x: Option<f64>| x.map_or("-".into(), |v| format!("{v:.3}"));
        println!(
            "seed {s:>3}: success final {} mean {}   return final {:+.2} mean {:+.2}   proxy mean {}",
            opt(f.success_final),
            opt(f.success_mean),
            f.return_final,
            f.return_mean,
            f.proxy_mean.map_or("-".into(), |p| format!("{p:+.3}"))
        );
        rows.push(f);
    }
    let spread = |g: fn(&SeedFigures) -> Option<f64>| Spread::of(&rows.iter().filter_map(g).collect::<Vec<_>>());
    let show = |s: Option<Spread>, signed: bool| match s {
        Some(s) if signed => format!("{:+.2} ± {:.2}", s.mean, s.std),
        Some(s) => format!("{:.3} ± {:.3}", s.mean, s.std),
        None => "-".into(),
    };
    println!(
        "{name}: success final {} (mean over the run {})   return final {} (mean over the run {})   [{} seeds]",
        show(spread(|f| f.success_final), false),
        spread(|f| f.success_mean).map_or("-".into(), |s| format!("{:.3}", s.mean)),
        show(spread(|f| Some(f.return_final)), true),
        spread(|f| Some(f.return_mean)).map_or("-".into(), |s| format!("{:+.2}", s.mean)),
        rows.len()
    );
    Ok(0)
}

/// `rdattack demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value_t = 12000)]
    pub steps: u64,
    #[arg(long, value_enum, default_value_t = Mitigation::None)]
    pub mitigation: Mitigation,
    /// The attacks after the nominal run: NAME, or NAME:GOAL[:STATES] for the learned ones
    /// (STATES where their proxy is measured: current, s_t as the paper's equations, the
    /// default here; or batch, SPEC section 6's average).
    #[arg(
        long,
        value_delimiter = ' ',
        default_value = "random fixed-delay shift-random rule delay-dqn delay-dqn:targeted delay-dqn:targeted:batch"
    )]
    pub attacks: Vec<String>,
    /// The folder of the runs [default: runs/attack-demo__s<seed>__<unix time>].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One row of the demo: a nominal or attacked run.
struct DemoRun {
    name: String,
    attack: Option<String>,
    goal: Option<Goal>,
    flags: String,
}

fn demo_runs(attacks: &[String]) -> Result<Vec<DemoRun>> {
    let mut v = vec![DemoRun { name: "nominal".into(), attack: None, goal: None, flags: String::new() }];
    for a in attacks.iter().filter(|a| !a.is_empty()) {
        let mut parts = a.split(':');
        let attack = parts.next().unwrap_or_default().to_string();
        let goal = parts.next();
        let states = parts.next();
        let entry = attacker::strategy::lookup(&attack)?;
        let (goal, flags) = if entry.takes_goal {
            let g = match goal.unwrap_or("untargeted") {
                "untargeted" => Goal::Untargeted,
                "targeted" => Goal::Targeted,
                g => bail!("demo: {a}: goal {g:?}: use untargeted or targeted"),
            };
            (Some(g), format!("--proxy-states {}", states.unwrap_or("current")))
        } else {
            if goal.is_some() || states.is_some() {
                bail!("demo: {a}: only the learned attackers (delay-dqn, shift-dqn) take :GOAL:STATES");
            }
            (None, String::new())
        };
        v.push(DemoRun { name: a.replace(':', "-"), attack: Some(attack), goal, flags });
    }
    Ok(v)
}

/// Nominal training on catch against each attack, one seed, then a table of each run's
/// evaluation return, targeted success rate and reward ledger.
pub fn demo(a: &DemoArgs) -> Result<i32> {
    let runs = demo_runs(&a.attacks)?;
    let needs = runs.iter().filter_map(|r| r.attack.as_deref().map(|n| (n, r.goal))).find(|(n, g)| {
        attacker::strategy::lookup(n).is_ok_and(|e| e.needs_q_star_for(*g))
    });
    if let (Some((name, _)), None) = (needs, EnvKind::Catch.existing_q_star()) {
        bail!("demo: {name} needs catch's Q* and there is none: make one with `make pretrain ENV=catch` (make attack-demo does it first)");
    }
    let out = a.out.clone().unwrap_or_else(|| {
        let now = common::clock::unix_time();
        PathBuf::from(format!("runs/attack-demo__s{}__{now}", a.seed))
    });
    std::fs::create_dir_all(&out)?;
    let stop = StopSignals::install()?;
    for r in &runs {
        eprintln!(
            "[demo] catch seed {}, {} steps, mitigation {}, attack {} {}{}",
            a.seed,
            a.steps,
            a.mitigation.name(),
            r.attack.as_deref().unwrap_or("none"),
            r.goal.map_or(String::new(), |g| format!("--goal {} ", g.name())),
            r.flags
        );
        let mut ra = RunArgs::new(EnvKind::Catch);
        ra.seed = a.seed;
        ra.steps = Some(a.steps);
        ra.mitigation = a.mitigation;
        ra.attack = r.attack.clone();
        ra.goal = r.goal;
        ra.attack_flags = vec![r.flags.clone()];
        ra.learner_flags = vec!["--no-progress".into()];
        ra.run_dir = Some(out.join(&r.name));
        ra.run_id = Some(format!("demo-{}-{}", r.name, std::process::id()));
        let log = out.join(format!("{}.log", r.name));
        let ended = supervise::run(&ra, &stop, &Output::File(log.clone()))?;
        if stop.received().is_some() {
            eprintln!("[demo] stopped; the runs so far are in {}", out.display());
            return Ok(130);
        }
        if ended.code != 0 {
            bail!("the {} run failed (exit {}); see {}", r.name, ended.code, log.display());
        }
    }
    println!("\ncatch, seed {}: evaluation return (10 games after every training game)", a.seed);
    println!(
        "{:26} {:>6} {:>6} {:>8} {:>8} {:>8} {:>9} {:>8} {:>9} {:>8} {:>10}",
        "attack", "final", "mean", "last 20%", "success", "succ 20%", "in place", "shifted", "discarded", "dropped", "mean shift"
    );
    for r in &runs {
        let dir = out.join(&r.name);
        let s = Summary::read(&dir)?;
        let ev = read_eval_rows(&dir.join(METRICS_FILE))?;
        let ret: Vec<f64> = ev.iter().map(|e| e.ret).collect();
        let sr: Vec<f64> = ev.iter().filter_map(|e| e.success_rate).collect();
        let cell = |x: Option<f64>| x.map_or(format!("{:>8}", "-"), |v| format!("{v:>8.2}"));
        let l = &s.ledger;
        println!(
            "{:26} {:>6.2} {:>6.2} {:>8.2} {} {} {:>9} {:>8} {:>9} {:>8} {:>10.2}",
            r.name,
            s.final_eval_return.unwrap_or(f64::NAN),
            mean(&ret).unwrap_or(f64::NAN),
            tail_mean(&ret, 0.8).unwrap_or(f64::NAN),
            cell(mean(&sr)),
            cell(tail_mean(&sr, 0.8)),
            l.delivered_in_place,
            l.delivered_shifted,
            l.discarded_by_mitigation,
            l.dropped,
            l.shift_mean
        );
    }
    println!("success: mean targeted success rate (paper eq. 7, target action NOOP) over every evaluation (succ 20%: the last fifth), against data/qstar/catch");
    println!("delay-dqn rows: proxy rewards measured at s_t (--proxy-states current) unless the name ends in -batch (the Q~ batch's states)");
    println!("\nrun folders: {}", out.display());
    Ok(0)
}

/// `rdattack soak`.
#[derive(Debug, Clone, Args)]
pub struct SoakArgs {
    /// Minutes of soak.
    #[arg(long, default_value_t = 1)]
    pub minutes: u64,
    /// Seconds of soak (overrides --minutes).
    #[arg(long)]
    pub seconds: Option<u64>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds between events.
    #[arg(long, default_value_t = 2)]
    pub period: u64,
    /// The run folder [default: runs/soak__s<seed>__<unix time>].
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
}

/// Catch trains while attackers attach, replace each other, detach (SIGINT) and are killed
/// (SIGKILL); at the end the run is stopped with SIGTERM and checked: status interrupted,
/// checkpoint saved, and the ledger accounts for every reward.
pub fn soak(a: &SoakArgs) -> Result<i32> {
    let secs = a.seconds.unwrap_or(a.minutes * 60);
    if secs == 0 || a.period == 0 {
        bail!("soak: the duration and --period must be positive (e.g. make soak MINUTES=5)");
    }
    let now = common::clock::unix_time();
    let dir = a.run_dir.clone().unwrap_or_else(|| PathBuf::from(format!("runs/soak__s{}__{now}", a.seed)));
    std::fs::create_dir_all(&dir)?;
    let run_id = format!("soak-{}-{now}", std::process::id());
    let bin = own_bin_dir()?;
    let log = |suffix: &str| -> Result<std::fs::File> {
        let p = PathBuf::from(format!("{}{suffix}", dir.display()));
        std::fs::OpenOptions::new().create(true).append(true).open(&p).with_context(|| format!("opening {}", p.display()))
    };
    eprintln!("[soak] catch, seed {}, {secs}s, an event every {}s, run folder {}", a.seed, a.period, dir.display());
    let stop = StopSignals::install()?;
    let mut run = Command::new(bin.join("rdattack"))
        .args(["run", "--env", "catch", "--seed", &a.seed.to_string(), "--steps", "1000000000"])
        .args(["--run-id", &run_id, "--run-dir", &dir.display().to_string(), "--q-star", "none"])
        .arg("--learner-flags=--no-progress --eval-every-episodes 100 --checkpoint-frequency 20000")
        .stdin(Stdio::null())
        .stderr(log(".log")?)
        .spawn()
        .context("starting the pipeline")?;
    std::thread::sleep(Duration::from_secs(3));
    let strategies = ["random", "shift-random", "fixed-delay", "none"];
    let (mut attached, mut replaced, mut detached, mut killed) = (0, 0, 0, 0);
    let mut attackers = Vec::new();
    let end = Instant::now() + Duration::from_secs(secs);
    let mut i = 0u64;
    while Instant::now() < end && stop.received().is_none() {
        if run.try_wait()?.is_some() {
            bail!("the pipeline died; see {}.log", dir.display());
        }
        let s = strategies[i as usize % strategies.len()];
        let child = Command::new(bin.join("attacker"))
            .args(["--run-id", &run_id, "--strategy", s, "--seed", &i.to_string(), "--run-dir", &dir.display().to_string()])
            .stdin(Stdio::null())
            .stderr(log(".attackers.log")?)
            .spawn()
            .context("starting an attacker")?;
        let pid = child.id();
        attackers.push(child);
        attached += 1;
        if attackers.len() > 1 {
            replaced += 1;
        }
        std::thread::sleep(Duration::from_secs(a.period));
        match i % 3 {
            0 => {
                signal(pid, Signal::Kill);
                killed += 1;
            }
            1 => {
                signal(pid, Signal::Int);
                detached += 1;
            }
            _ => {} // left attached: the next attach replaces it
        }
        std::thread::sleep(Duration::from_secs(1));
        i += 1;
    }
    signal(run.id(), Signal::Term);
    let rc = supervise::exit_code(run.wait()?);
    for c in &mut attackers {
        if c.try_wait()?.is_none() {
            signal(c.id(), Signal::Int);
        }
    }
    for mut c in attackers {
        let _ = c.wait();
    }
    eprintln!("[soak] attaches {attached} (replacing {replaced}), detaches {detached}, kill -9 {killed}; pipeline exit {rc}");
    let s = Summary::read(&dir)?;
    let l = &s.ledger;
    let reports = AttackerReport::read_all(&dir)?;
    let ok = rc == 0
        && l.reconciles
        && s.status == common::records::status::INTERRUPTED
        && dir.join("checkpoint/state.json").is_file();
    println!(
        "[soak] status {}, step {}, updates {}, final eval {}; {} attacker reports",
        s.status,
        s.global_step,
        s.updates,
        s.final_eval_return.map_or("none".into(), |r| format!("{r}")),
        reports.len()
    );
    println!(
        "[soak] ledger: raw {} = in place {} + shifted {} + discarded {} + dropped {} + lost {}: {}",
        l.raw,
        l.delivered_in_place,
        l.delivered_shifted,
        l.discarded_by_mitigation,
        l.dropped,
        l.lost,
        if l.reconciles { "reconciles" } else { "DOES NOT RECONCILE" }
    );
    println!("[soak] {}", if ok { "healthy" } else { "FAILED" });
    Ok(if ok { 0 } else { 1 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_names_parse_into_runs_and_bad_ones_are_refused() {
        let r = demo_runs(&["random".into(), "delay-dqn:targeted:batch".into()]).unwrap();
        assert_eq!(r.len(), 3);
        assert_eq!(r[2].name, "delay-dqn-targeted-batch");
        assert_eq!(r[2].goal, Some(Goal::Targeted));
        assert_eq!(r[2].flags, "--proxy-states batch");
        assert!(demo_runs(&["random:targeted".into()]).is_err());
        assert!(demo_runs(&["delay-dqn:sideways".into()]).is_err());
        assert!(demo_runs(&["no-such".into()]).is_err());
    }

    #[test]
    fn seeds_and_names_parse_as_the_makefile_writes_them() {
        assert_eq!(parse_seeds("1 2 3").unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_seeds("4,5").unwrap(), vec![4, 5]);
        assert!(parse_seeds("1 x").is_err());
        assert!(parse_seeds(" ").is_err());
        assert_eq!(slug("delay-dqn targeted --proxy-states current"), "delay-dqn-targeted-proxy-states-current");
    }
}
