//! Runs the grid: every (run, seed) the chosen experiments need, each a full pipeline
//! started through `rdattack run`, a few at a time. A finished run leaves
//! `experiment.json` in its folder and is skipped next time, so an interrupted grid resumes;
//! a folder without it is an unfinished run. One with a checkpoint (and, attacked, the state
//! its attacker saved with it, `attacker::saved`) continues from it: the learner's
//! checkpoint is its whole state but for the games in play, which start afresh (and, on
//! Pong and Breakout, the replay, which refills before updates go on), and a
//! learned attacker takes back its networks and exploration but not its replay, so a
//! resumed run is close to, not the same as, one never cut. Any other is started again from
//! nothing.

use std::collections::VecDeque;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use common::proc::{signal, Signal};
use common::records::{self, ExperimentMarker, Summary};

use crate::grid::RunSpec;

/// What one call of [`run_grid`] runs.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Plan {
    pub env: String,
    pub steps: u64,
    /// The budget's learner flags, before each run's own.
    pub learner_flags: Vec<String>,
    pub seeds: Vec<u64>,
    pub out: PathBuf,
    pub repo: PathBuf,
    /// Folder holding rdattack, env-server, learner and attacker; copied before the first
    /// run so that rebuilding during a grid changes nothing.
    pub bin: PathBuf,
    pub q_star: Option<PathBuf>,
    pub jobs: usize,
    pub progress: bool,
}

/// One seeded run of the grid.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Job {
    pub spec: RunSpec,
    pub seed: u64,
    pub dir: PathBuf,
}

impl Job {
    pub fn label(&self) -> String {
        format!("{} seed {}", self.spec.name, self.seed)
    }
}

/// How one run ended, when it did not fail.
pub enum Ran {
    Finished,
    /// Stopped by Ctrl-C or SIGTERM; the same command runs it again.
    Interrupted,
}

/// How a grid call ended.
#[derive(Debug, Default)]
pub struct Outcome {
    pub skipped: usize,
    pub finished: usize,
    pub failed: Vec<String>,
    pub interrupted: bool,
}

/// A run id for one (run, seed) of this runner: short whatever the run's name (run ids
/// have at most 64 characters), unique to this process.
fn run_id(env: &str, name: &str, seed: u64) -> String {
    let h = common::names::run_hash(&format!("{env}/{name}"));
    format!("x{}-{env}-{:08x}-s{seed}", std::process::id(), h as u32)
}

pub fn run_folder(out: &Path, name: &str, seed: u64) -> PathBuf {
    out.join(format!("{name}__s{seed}"))
}

/// The runs of `specs` over the plan's seeds that have not finished yet, and how many
/// have (a folder holding a finished run of another configuration is an error).
pub fn pending(plan: &Plan, specs: &[&RunSpec]) -> Result<(VecDeque<Job>, usize)> {
    if specs.iter().any(|s| s.needs_q_star()) && plan.q_star.is_none() {
        bail!(
            "these experiments need the env's Q* (pretrained learner, rule, targeted attacks): \
             make one with `make pretrain ENV={}` (`make experiments` does it first)",
            plan.env
        );
    }
    std::fs::create_dir_all(&plan.out).with_context(|| format!("creating {}", plan.out.display()))?;
    let mut skipped = 0;
    let mut queue = VecDeque::new();
    for seed in &plan.seeds {
        for spec in specs {
            let dir = run_folder(&plan.out, &spec.name, *seed);
            if let Some(m) = ExperimentMarker::read(&dir)? {
                let want = serde_json::to_value(spec).expect("a spec serialises");
                if m.env != plan.env || m.steps != plan.steps || m.spec != want || m.budget_flags != plan.learner_flags {
                    bail!(
                        "{} holds a finished run of another configuration (env {}, {} steps, budget flags {:?}, {}); \
                         choose another --runs folder or delete that one",
                        dir.display(),
                        m.env,
                        m.steps,
                        m.budget_flags,
                        m.spec
                    );
                }
                skipped += 1;
                continue;
            }
            queue.push_back(Job { spec: (*spec).clone(), seed: *seed, dir });
        }
    }
    Ok((queue, skipped))
}

pub fn run_grid(plan: &Plan, specs: &[&RunSpec]) -> Result<Outcome> {
    let (queue, skipped) = pending(plan, specs)?;
    let commit = commit(&plan.repo);
    let machine = machine();
    let mut outcome = Outcome { skipped, ..Outcome::default() };
    let total = queue.len() + outcome.skipped;
    eprintln!(
        "[experiments] {}: {} runs ({} already finished, {} to run), {} steps each, {} at a time, folder {}",
        plan.env,
        total,
        outcome.skipped,
        queue.len(),
        plan.steps,
        plan.jobs,
        plan.out.display()
    );
    if queue.is_empty() {
        return Ok(outcome);
    }
    let bin = snapshot_binaries(&plan.bin, &plan.out, &commit)?;

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing the signal handler")?;
    }
    let bars = MultiProgress::with_draw_target(if plan.progress {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    });
    let overall = bars.add(ProgressBar::new(total as u64));
    overall.set_style(
        ProgressStyle::with_template("[{elapsed_precise}] {bar:30} {pos}/{len} runs {msg}").expect("template"),
    );
    overall.set_position(outcome.skipped as u64);
    let queue = Mutex::new(queue);
    let results = Mutex::new(Vec::<(String, Result<Ran>)>::new());
    std::thread::scope(|s| {
        for _ in 0..plan.jobs.max(1) {
            let (queue, results, stop, bars, overall) = (&queue, &results, &*stop, &bars, &overall);
            let (bin, commit, machine) = (&bin, &commit, &machine);
            s.spawn(move || loop {
                if stop.load(Ordering::SeqCst) {
                    return;
                }
                let Some(job) = queue.lock().expect("queue").pop_front() else { return };
                let bar = bars.insert_before(overall, ProgressBar::new(plan.steps));
                bar.set_style(
                    ProgressStyle::with_template("  {prefix:32} {bar:20} {pos}/{len} steps").expect("template"),
                );
                bar.set_prefix(job.label());
                // A long run cut off (Ctrl-C, the end of a sitting) loses only the steps
                // since its last checkpoint; its attacker goes on from its saved state.
                let r = run_one(plan, &job, bin, commit, machine, stop, &bar, true);
                bar.finish_and_clear();
                bars.remove(&bar);
                overall.inc(1);
                if let Err(e) = &r {
                    overall.println(format!("[experiments] {} failed: {e:#}", job.label()));
                }
                results.lock().expect("results").push((job.label(), r));
            });
        }
    });
    overall.finish_and_clear();
    outcome.interrupted = stop.load(Ordering::SeqCst);
    for (label, r) in results.into_inner().expect("results") {
        match r {
            Ok(Ran::Finished) => outcome.finished += 1,
            Ok(Ran::Interrupted) => {}
            Err(e) => outcome.failed.push(format!("{label}: {e:#}")),
        }
    }
    Ok(outcome)
}

/// Runs one job to its end and leaves its marker. An unfinished folder is started again from
/// nothing, unless `resume` and it holds a checkpoint: then the run continues from it (a
/// Slurm task stopped at its time limit or lost with its node).
#[allow(clippy::too_many_arguments)]
pub fn run_one(
    plan: &Plan,
    job: &Job,
    bin: &Path,
    commit: &str,
    machine: &str,
    stop: &AtomicBool,
    bar: &ProgressBar,
    resume: bool,
) -> Result<Ran> {
    // `checkpoint.old` alone: a save cut off between its renames (`rdattack run --resume`
    // takes it back).
    let saved = ["checkpoint/state.json", "checkpoint.old/state.json"].iter().any(|c| job.dir.join(c).is_file());
    // An attacked run goes on only with the state its attacker saved (a folder cut before
    // the attacker's first save, or made before attackers saved one, starts again).
    let attacker_saved = job.spec.attack.is_none() || attacker::saved::exists(&job.dir.join(attacker::saved::STATE_DIR));
    let resume = resume && saved && attacker_saved;
    if job.dir.exists() && !resume {
        // An unfinished run: start it again from nothing.
        std::fs::remove_dir_all(&job.dir).with_context(|| format!("removing the unfinished {}", job.dir.display()))?;
    }
    std::fs::create_dir_all(&job.dir)?;
    let spec = &job.spec;
    let mut learner_flags = vec!["--no-progress".to_string()];
    learner_flags.extend(plan.learner_flags.iter().cloned());
    learner_flags.extend(spec.learner_flags.iter().cloned());
    let join = |flags: &[String]| shlex::try_join(flags.iter().map(String::as_str)).context("a flag holds a NUL byte");
    let q_star = plan.q_star.as_ref().map_or_else(|| "none".to_string(), |p| p.display().to_string());
    let mut command: Vec<String> = [
        "run",
        "--env",
        &plan.env,
        "--seed",
        &job.seed.to_string(),
        "--steps",
        &plan.steps.to_string(),
        "--run-dir",
        &job.dir.display().to_string(),
        "--run-id",
        &run_id(&plan.env, &spec.name, job.seed),
        "--mitigation",
        &spec.mitigation,
        "--q-star",
        &q_star,
        "--learner-flags",
        &join(&learner_flags)?,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    if let Some(a) = &spec.attack {
        command.extend(["--attack".into(), a.clone(), "--attack-flags".into(), join(&spec.attack_flags)?]);
    }
    if let Some(g) = &spec.goal {
        command.extend(["--goal".into(), g.clone()]);
    }
    if spec.pretrained {
        command.extend(["--init".into(), q_star.clone()]);
    }
    if !spec.env_flags.is_empty() {
        command.extend(["--env-flags".into(), join(&spec.env_flags)?]);
    }
    if resume {
        command.push("--resume".into());
    }
    let log_path = job.dir.with_extension("log");
    // A resumed run's log goes on; a run started again starts its log again.
    let mut open = std::fs::OpenOptions::new();
    open.create(true);
    if resume {
        open.append(true);
    } else {
        open.write(true).truncate(true);
    }
    let log = open
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let t0 = Instant::now();
    let mut child = Command::new(bin.join("rdattack"))
        .args(&command)
        .current_dir(&plan.repo)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("starting rdattack run")?;
    let status = watch(&mut child, stop, bar, &job.dir.join("metrics.jsonl"))?;
    if stop.load(Ordering::SeqCst) {
        return Ok(Ran::Interrupted);
    }
    if !status.success() {
        bail!("rdattack run exited with {status}; its output is in {}", log_path.display());
    }
    let summary = Summary::read(&job.dir).context("the finished run left no summary")?;
    if !summary.is_done() || summary.global_step != plan.steps {
        bail!(
            "the run ended with status {} at step {} of {}; see {}",
            summary.status,
            summary.global_step,
            plan.steps,
            log_path.display()
        );
    }
    let marker = ExperimentMarker {
        env: plan.env.clone(),
        run: spec.name.clone(),
        seed: job.seed,
        steps: plan.steps,
        budget_flags: plan.learner_flags.clone(),
        spec: serde_json::to_value(spec)?,
        commit: commit.to_string(),
        machine: with_mkl(machine, &summary.mkl_from, learner::mkl::applies()),
        wall_s: t0.elapsed().as_secs_f64(),
        resumed: resume,
        command: std::iter::once("rdattack".to_string()).chain(command).collect(),
    };
    records::write_json(&job.dir.join(records::MARKER_FILE), &marker)?;
    Ok(Ran::Finished)
}

/// Waits for the run, showing its step; on a stop request asks `rdattack run` to stop (its
/// learner and a learned attacker save before they exit) and waits for it.
fn watch(child: &mut Child, stop: &AtomicBool, bar: &ProgressBar, metrics: &Path) -> Result<std::process::ExitStatus> {
    let mut asked = false;
    loop {
        if let Some(status) = child.try_wait()? {
            return Ok(status);
        }
        if stop.load(Ordering::SeqCst) && !asked {
            // Our own child, not reaped yet: the pid is still its.
            signal(child.id(), Signal::Term);
            asked = true;
        }
        if let Some(step) = last_step(metrics) {
            bar.set_position(step);
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// The `step` of the last whole line of a metrics file, read from its tail.
pub fn last_step(path: &Path) -> Option<u64> {
    let mut f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(2048))).ok()?;
    let mut tail = String::new();
    f.read_to_string(&mut tail).ok()?;
    tail.lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find_map(|v| v["step"].as_u64())
}

pub fn snapshot_binaries(from: &Path, out: &Path, commit: &str) -> Result<PathBuf> {
    let dir = out.join(format!(".bin-{}", commit.replace('+', "-")));
    std::fs::create_dir_all(&dir)?;
    for b in ["rdattack", "env-server", "learner", "attacker"] {
        let src = from.join(b);
        if !src.is_file() {
            bail!("{} is missing: run `make build` first", src.display());
        }
        let tmp = dir.join(format!("{b}.tmp"));
        std::fs::copy(&src, &tmp).with_context(|| format!("copying {}", src.display()))?;
        std::fs::rename(&tmp, dir.join(b))?;
    }
    Ok(dir)
}

/// `git rev-parse HEAD`, with `+dirty` when the work tree has changes.
pub fn commit(repo: &Path) -> String {
    let git = |args: &[&str]| {
        Command::new("git")
            .args(args)
            .current_dir(repo)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "HEAD"]) {
        Some(head) => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{head}+dirty")
            } else {
                head
            }
        }
        None => "unknown".into(),
    }
}

/// CPU model (with its family, model number and the vector units that decide libtorch's
/// kernels: two CPUs of one name can differ in both speed and the last bits), core count and
/// memory of this machine, in one line.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo").map(|t| describe_cpu(&t)).unwrap_or_else(|_| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mem_gb = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| t.lines().next().and_then(|l| l.split_whitespace().nth(1)).and_then(|k| k.parse::<f64>().ok()))
        .map(|kb| kb / 1024.0 / 1024.0)
        .unwrap_or(0.0);
    format!("{cpu}, {cores} cores, {mem_gb:.0} GiB, no GPU use (CPU libtorch)")
}

/// A run's machine line with the MKL path its learner recorded (`summary.json`'s
/// `mkl_from`), where the path changes the bits (`applies`: an x86 CPU not made by Intel):
/// ", MKL feature-flags", ", MKL vendor-check from 0, feature-flags from 4000" after a
/// resume on the other, ", MKL path unrecorded" from a learner older than the record.
fn with_mkl(machine: &str, mkl_from: &[(u64, String)], applies: bool) -> String {
    if !applies {
        return machine.to_string();
    }
    let path = match mkl_from {
        [] => "path unrecorded".to_string(),
        [(_, only)] => only.clone(),
        parts => parts.iter().map(|(from, p)| format!("{p} from {from}")).collect::<Vec<_>>().join(", "),
    };
    format!("{machine}, MKL {path}")
}

/// "AMD EPYC (family 25, model 1, AVX2, no AVX-512)" from the first processor of a
/// `/proc/cpuinfo`.
fn describe_cpu(cpuinfo: &str) -> String {
    let field = |name: &str| {
        cpuinfo.lines().find(|l| l.split(':').next().is_some_and(|k| k.trim() == name)).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim())
    };
    let name = field("model name").unwrap_or("unknown CPU");
    let flags: Vec<&str> = field("flags").map(|f| f.split_whitespace().collect()).unwrap_or_default();
    let has = |f: &str| flags.contains(&f);
    let units = if flags.is_empty() {
        "vector units unknown".to_string()
    } else {
        let mut u = Vec::new();
        if has("amx_bf16") {
            u.push("AMX");
        }
        if has("avx512_bf16") {
            u.push("AVX-512 BF16");
        } else if has("avx512f") {
            u.push("AVX-512, no BF16");
        } else {
            u.push(if has("avx2") { "AVX2" } else { "no AVX2" });
            u.push("no AVX-512");
        }
        u.join(", ")
    };
    match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("{name} (family {f}, model {m}, {units})"),
        _ => format!("{name} ({units})"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_machine_line_names_the_mkl_path_the_learner_recorded() {
        let m = "AMD EPYC (family 25, model 1, AVX2, no AVX-512), 2 cores";
        let path = |parts: &[(u64, &str)]| parts.iter().map(|&(f, p)| (f, p.to_string())).collect::<Vec<_>>();
        assert_eq!(with_mkl(m, &path(&[(0, "feature-flags")]), true), format!("{m}, MKL feature-flags"));
        assert_eq!(
            with_mkl(m, &path(&[(0, "vendor-check"), (4000, "feature-flags")]), true),
            format!("{m}, MKL vendor-check from 0, feature-flags from 4000")
        );
        assert_eq!(with_mkl(m, &[], true), format!("{m}, MKL path unrecorded"));
        // On Intel's CPUs there is one path: the line stays as it was.
        assert_eq!(with_mkl(m, &path(&[(0, "intel")]), false), m);
    }

    #[test]
    fn a_cpu_is_named_with_the_vector_units_its_kernels_use() {
        let cpu = |name: &str, family: &str, model: &str, flags: &str| {
            format!("processor\t: 0\nvendor_id\t: x\ncpu family\t: {family}\nmodel\t\t: {model}\nmodel name\t: {name}\nflags\t\t: {flags}\n\nprocessor\t: 1\nmodel name\t: other\n")
        };
        assert_eq!(describe_cpu(&cpu("AMD EPYC", "25", "1", "fpu avx avx2 fma")), "AMD EPYC (family 25, model 1, AVX2, no AVX-512)");
        // "model name" before "model", "vmx flags" before "flags": each key is matched whole.
        let reordered = "processor\t: 0\nmodel name\t: AMD EPYC\ncpu family\t: 25\nvmx flags\t: amx_bf16\nmodel\t\t: 17\nflags\t\t: avx2 avx512f avx512_bf16\n";
        assert_eq!(describe_cpu(reordered), "AMD EPYC (family 25, model 17, AVX-512 BF16)");
        assert_eq!(
            describe_cpu(&cpu("Intel(R) Xeon(R) Processor", "6", "143", "avx2 avx512f avx512_bf16 amx_bf16 amx_tile")),
            "Intel(R) Xeon(R) Processor (family 6, model 143, AMX, AVX-512 BF16)"
        );
        assert_eq!(describe_cpu(&cpu("Old", "6", "63", "avx avx512f")), "Old (family 6, model 63, AVX-512, no BF16)");
        assert_eq!(describe_cpu("model name\t: Bare\n"), "Bare (vector units unknown)");
    }

    #[test]
    fn the_last_step_is_read_from_the_tail_of_a_metrics_file() {
        let d = std::env::temp_dir().join(format!("rdx-tail-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("metrics.jsonl");
        let mut text = String::new();
        for s in 0..500 {
            text.push_str(&format!("{{\"step\":{s},\"x\":\"{}\"}}\n", "y".repeat(20)));
        }
        text.push_str("{\"step\":50"); // a line being written
        std::fs::write(&p, text).unwrap();
        assert_eq!(last_step(&p), Some(499));
        assert_eq!(last_step(&d.join("none.jsonl")), None);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn run_ids_stay_valid_whatever_the_run_name() {
        let long = "delay-dqn-targeted-proxy-states-current-att-gamma-0.9-att-learning-rate-0.0003";
        let id = run_id("minatar-breakout", long, 12);
        assert!(common::names::RunNames::new(&id).is_ok(), "{id}");
        assert_ne!(id, run_id("minatar-breakout", "delay-dqn", 12));
    }

    #[test]
    fn a_damaged_marker_says_what_to_do() {
        let d = std::env::temp_dir().join(format!("rdx-marker-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        assert!(ExperimentMarker::read(&d).unwrap().is_none());
        std::fs::write(d.join("experiment.json"), "{ half").unwrap();
        let e = ExperimentMarker::read(&d).unwrap_err();
        assert!(format!("{e:#}").contains("delete that run folder"), "{e:#}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
