//! `experiments run --on slurm`: the grid's runs still to do, submitted to a Slurm cluster
//! as one job array (`sbatch --array`), one seeded run per task, with the resources of the
//! budget's `[budget.<name>.slurm]` table.
//!
//! - Before submitting: `sbatch` must be on the PATH, the controller must answer (`sinfo`)
//!   and the partition must exist. The binaries are snapshotted into the grid folder (as a
//!   local grid does), and a marker file with a fresh nonce is written there: a task that
//!   cannot read it runs on a node that does not see the grid folder, and fails with
//!   [`NOT_SHARED`] (the folder must be on a filesystem every node mounts).
//! - The plan (`<grid>/.slurm/<nonce>/plan.json`) lists every task's run; each task runs
//!   `rdattack experiments task --plan P --index $SLURM_ARRAY_TASK_ID`, which runs the run as
//!   the local runner does and leaves the same `experiment.json`.
//! - While it waits it shows the tasks' steps, read from their run folders, and their states
//!   (`squeue`). A task that leaves the queue without its marker is submitted again, up to
//!   the budget's `retries`, with its reason (`sacct`, or `scontrol` where the cluster keeps
//!   no accounting): stopped at its time limit, lost with its node or preempted, it resumes
//!   from its checkpoint; failed or cancelled, it starts again from nothing, as a local
//!   unfinished run does (so its results equal a local run's). Ctrl-C cancels the jobs
//!   (`scancel`) unless `--detach`, which returns once submitted; `experiments status`
//!   looks later, and the same `run` command submits what is still to do.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::grid::{RunSpec, Slurm};
use crate::runner::{self, Job, Outcome, Plan, Ran};

/// A task's exit code when the grid folder is not visible on its node.
pub const NOT_SHARED: i32 = 78;
/// A task's exit code when its run was stopped (a signal: Slurm's time limit, scancel).
pub const INTERRUPTED: i32 = 75;

/// The plan file: everything a task needs to run its job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskPlan {
    pub nonce: String,
    pub plan: Plan,
    /// The snapshotted binaries.
    pub bin: PathBuf,
    pub commit: String,
    pub jobs: Vec<Job>,
    /// Per job: continue from its checkpoint when it has one (set before a resubmission).
    pub resume: Vec<bool>,
}

/// `<grid>/.slurm/state.json`: the last submission, for `experiments status`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct State {
    pub plan_file: PathBuf,
    /// Per job index, the Slurm job id of its latest submission.
    pub job_ids: BTreeMap<usize, String>,
    /// Per job index, how often it was submitted.
    pub attempts: BTreeMap<usize, u32>,
    /// Per job index, how often it ended without progress or in a way that starts it again
    /// (a time limit reached after progress does not count: the run goes on from there).
    #[serde(default)]
    pub failures: BTreeMap<usize, u32>,
    /// Per job index, the run's step when it was last submitted.
    #[serde(default)]
    pub steps_at_submit: BTreeMap<usize, u64>,
}

fn slurm_dir(out: &Path) -> PathBuf {
    out.join(".slurm")
}

fn marker_path(out: &Path) -> PathBuf {
    slurm_dir(out).join("shared-marker")
}

/// Runs a Slurm client command; its stdout, or an error with its stderr.
fn client(program: &str, args: &[String]) -> Result<String> {
    use std::os::unix::process::CommandExt;
    // In a process group of its own: a Ctrl-C meant for the runner does not kill the
    // client call it is making (the runner then cancels the array itself).
    let o = Command::new(program).args(args).process_group(0).output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            anyhow::anyhow!(
                "no `{program}` on the PATH: install Slurm's client commands (`make setup SLURM=1` installs slurm-wlm) or run the grid with --on local"
            )
        } else {
            anyhow::anyhow!("running {program}: {e}")
        }
    })?;
    if !o.status.success() {
        bail!("{program} {} failed ({}): {}", args.join(" "), o.status, String::from_utf8_lossy(&o.stderr).trim());
    }
    Ok(String::from_utf8_lossy(&o.stdout).into_owned())
}

/// `sbatch` is there, the cluster answers and has the partition.
fn check_cluster(r: &Slurm) -> Result<()> {
    let on_path = std::env::var_os("PATH").is_some_and(|p| std::env::split_paths(&p).any(|d| d.join("sbatch").is_file()));
    if !on_path {
        bail!("no `sbatch` on the PATH: install Slurm's client commands (`make setup SLURM=1` installs slurm-wlm) or run the grid with --on local");
    }
    let parts = client("sinfo", &["-h".into(), "-o".into(), "%P".into()]).map_err(|e| {
        if e.to_string().starts_with("no `sinfo`") {
            e
        } else {
            anyhow::anyhow!(
                "the Slurm controller does not answer ({e:#}); is slurmctld running and SLURM_CONF right? \
                 (`scripts/slurm-local.sh start` starts a one-node cluster on this machine)"
            )
        }
    })?;
    let names: Vec<String> = parts.lines().map(|l| l.trim().trim_end_matches('*').to_string()).filter(|l| !l.is_empty()).collect();
    if !r.partition.is_empty() && !names.contains(&r.partition) {
        bail!("partition {:?} does not exist on this cluster (it has: {}); set [budget.<name>.slurm] partition in the grid file", r.partition, names.join(", "));
    }
    Ok(())
}

fn sbatch_args(r: &Slurm, env: &str, dir: &Path, indices: &[usize], script: &Path) -> Vec<String> {
    let list: Vec<String> = indices.iter().map(usize::to_string).collect();
    let mut a = vec![
        "--parsable".to_string(),
        format!("--array={}", list.join(",")),
        format!("--job-name=rdattack-{env}"),
        format!("--output={}", dir.join("%A_%a.out").display()),
        format!("--cpus-per-task={}", r.cpus),
        format!("--mem={}", r.memory),
        // At the time limit Slurm sends SIGTERM, then SIGKILL after the cluster's KillWait
        // (30 s by default): the learner saves its checkpoint on the SIGTERM.
        format!("--time={}", r.time),
        // Not requeued by Slurm itself: the runner submits a lost task again, with the
        // checkpoint it left (a requeue under the same id would start it from nothing).
        "--no-requeue".to_string(),
    ];
    if !r.partition.is_empty() {
        a.push(format!("--partition={}", r.partition));
    }
    if r.gpus > 0 {
        a.push(format!("--gres=gpu:{}", r.gpus));
    }
    a.extend(r.extra.iter().cloned());
    a.push(script.display().to_string());
    a
}

fn submit(r: &Slurm, plan: &Plan, dir: &Path, indices: &[usize], script: &Path) -> Result<String> {
    let out = client("sbatch", &sbatch_args(r, &plan.env, dir, indices, script))?;
    // --parsable: "jobid" or "jobid;cluster".
    let id = out.trim().split(';').next().unwrap_or_default().to_string();
    if id.is_empty() {
        bail!("sbatch printed no job id: {out:?}");
    }
    Ok(id)
}

/// Per (job id, array index) the state of every task still in the queue.
fn queued(job_ids: &BTreeSet<String>) -> Result<BTreeMap<(String, usize), String>> {
    if job_ids.is_empty() {
        return Ok(BTreeMap::new());
    }
    // This user's jobs, filtered here: `squeue -j` fails outright once one of the ids has
    // left the controller's memory.
    let text = client("squeue", &["-h".into(), "-r".into(), "--me".into(), "-o".into(), "%F|%K|%T".into()])?;
    let mut m = BTreeMap::new();
    for l in text.lines() {
        let f: Vec<&str> = l.trim().split('|').collect();
        if let [job, idx, state] = f[..] {
            if let (true, Ok(i)) = (job_ids.contains(job), idx.parse()) {
                m.insert((job.to_string(), i), state.to_string());
            }
        }
    }
    Ok(m)
}

/// How a task that left the queue ended: (state, exit code), from `scontrol`, or from
/// `sacct` once the controller has forgotten the job.
fn ended(job: &str, idx: usize) -> (String, i32) {
    let id = format!("{job}_{idx}");
    // The controller first (it knows at once; accounting may lag behind it), then sacct
    // (it remembers after the controller has forgotten).
    if let Ok(t) = client("scontrol", &["-o".into(), "show".into(), "job".into(), id.clone()]) {
        let field = |k: &str| t.split_whitespace().find_map(|w| w.strip_prefix(k)).map(String::from);
        if let Some(state) = field("JobState=") {
            return (state, field("ExitCode=").map_or(0, |c| exit_code(&c)));
        }
    }
    let args = ["-n", "-P", "-X", "-j", &id, "-o", "State,ExitCode"].map(String::from);
    if let Ok(t) = client("sacct", &args) {
        if let Some(l) = t.lines().find(|l| !l.trim().is_empty()) {
            let (state, code) = l.split_once('|').unwrap_or((l, "0:0"));
            return (state.split_whitespace().next().unwrap_or(state).to_string(), exit_code(code));
        }
    }
    ("UNKNOWN (left the queue without finishing)".into(), -1)
}

fn exit_code(s: &str) -> i32 {
    s.split(':').next().and_then(|c| c.parse().ok()).unwrap_or(-1)
}

/// Whether a task that ended in `state` with exit `code` continues from its checkpoint
/// when submitted again: stopped at its time limit, lost with its node, preempted, or
/// stopped by a signal that was no cancellation (its learner saved on the way out).
fn resumes_after(state: &str, code: i32) -> bool {
    ["TIMEOUT", "NODE_FAIL", "PREEMPTED", "BOOT_FAIL"].iter().any(|s| state.starts_with(s))
        || (code == INTERRUPTED && !state.starts_with("CANCELLED"))
}

fn done(job: &Job) -> bool {
    job.dir.join(common::records::MARKER_FILE).is_file()
}

/// Submits the grid's runs still to do and, unless `detach`, waits for them: how the grid
/// call ended, or `None` when it returned once submitted (`detach`).
pub fn run_grid(plan: &Plan, specs: &[&RunSpec], resources: &Slurm, detach: bool) -> Result<Option<Outcome>> {
    let (queue, skipped) = runner::pending(plan, specs)?;
    let total = queue.len() + skipped;
    eprintln!(
        "[experiments] {} on slurm: {total} runs ({skipped} already finished, {} to run), {} steps each, folder {}",
        plan.env,
        queue.len(),
        plan.steps,
        plan.out.display()
    );
    let mut outcome = Outcome { skipped, ..Outcome::default() };
    if queue.is_empty() {
        eprintln!("[experiments] all finished, nothing submitted");
        return Ok((!detach).then_some(outcome));
    }
    check_cluster(resources)?;
    // A submission into this folder that is still queued or running owns its runs.
    let previous: Option<State> = common::records::read_json(&slurm_dir(&plan.out).join("state.json")).ok();
    if let Some(prev) = &previous {
        let ids: BTreeSet<String> = prev.job_ids.values().cloned().collect();
        if let Some(((job, i), st)) = queued(&ids)?.into_iter().next() {
            bail!(
                "an earlier submission into {} is still {} (job {job}_{i}): wait for it (`rdattack experiments status`) or cancel it (`scancel {job}`) first",
                plan.out.display(),
                st.to_lowercase()
            );
        }
    }
    let commit = runner::commit(&plan.repo);
    let bin = runner::snapshot_binaries(&plan.bin, &plan.out, &commit)?;
    let nonce = format!("{:016x}", common::names::run_hash(&format!("{}-{}-{:?}", std::process::id(), plan.out.display(), Instant::now())));
    let dir = slurm_dir(&plan.out).join(&nonce);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let marker = marker_path(&plan.out);
    std::fs::write(marker.with_extension("tmp"), &nonce).context("writing the shared-folder marker")?;
    std::fs::rename(marker.with_extension("tmp"), &marker).context("writing the shared-folder marker")?;
    let jobs: Vec<Job> = queue.into_iter().collect();
    // A run an earlier submission left stopped at its time limit (or with its node) goes on
    // from its checkpoint; any other unfinished run starts again, as it would locally.
    let earlier = previous.as_ref().and_then(|p| Some((p, common::records::read_json::<TaskPlan>(&p.plan_file).ok()?)));
    let resume: Vec<bool> = jobs.iter().map(|j| earlier.as_ref().is_some_and(|(p, tp)| earlier_resumes(p, tp, j))).collect();
    let mut tp = TaskPlan { nonce: nonce.clone(), plan: plan.clone(), bin: bin.clone(), commit, resume, jobs };
    let plan_file = dir.join("plan.json");
    common::records::write_json(&plan_file, &tp)?;
    let script = dir.join("task.sh");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\n# One run of the grid: rdattack experiments task (experiments/src/slurm.rs).\ncd {repo} || exit {NOT_SHARED}\nexec {bin} experiments task --plan {plan} --nonce {nonce} --index \"$SLURM_ARRAY_TASK_ID\"\n",
            repo = shell(&plan.repo),
            bin = shell(&bin.join("rdattack")),
            plan = shell(&plan_file),
        ),
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    if !detach {
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing the signal handler")?;
        }
    }
    let all: Vec<usize> = (0..tp.jobs.len()).collect();
    let first = submit(resources, plan, &dir, &all, &script)?;
    let mut state = State {
        plan_file: plan_file.clone(),
        job_ids: all.iter().map(|&i| (i, first.clone())).collect(),
        attempts: all.iter().map(|&i| (i, 1)).collect(),
        failures: BTreeMap::new(),
        steps_at_submit: BTreeMap::new(),
    };
    common::records::write_json(&slurm_dir(&plan.out).join("state.json"), &state)?;
    eprintln!("[experiments] submitted job array {first} ({} tasks)", tp.jobs.len());
    if detach {
        eprintln!("[experiments] detached: `rdattack experiments status --env {} --runs {}` shows the tasks; the same run command submits what is still to do", plan.env, plan.out.display());
        return Ok(None);
    }

    let mut open: BTreeSet<usize> = all.iter().copied().collect();
    let waited = wait(plan, resources, &dir, &script, &plan_file, &mut tp, &mut state, &mut open, &mut outcome, &stop, total);
    if waited.is_err() || outcome.interrupted {
        // Whatever stopped the wait, nothing of this submission is left running.
        let ids: BTreeSet<String> = open.iter().map(|i| state.job_ids[i].clone()).collect();
        if !ids.is_empty() {
            let _ = client("scancel", &ids.into_iter().collect::<Vec<_>>());
            eprintln!("[experiments] the tasks still queued or running were cancelled (scancel); the same command submits what is still to do");
        }
    }
    waited.map(|_| Some(outcome))
}

/// Whether the job's run, left unfinished by the earlier submission `p` (of plan `tp`),
/// ended in a way that resumes.
fn earlier_resumes(p: &State, tp: &TaskPlan, job: &Job) -> bool {
    let Some(i) = tp.jobs.iter().position(|j| j.dir == job.dir) else { return false };
    let Some(id) = p.job_ids.get(&i) else { return false };
    let (st, code) = ended(id, i);
    resumes_after(&st, code)
}

/// Waits for the open tasks, submitting again those that ended without finishing.
#[allow(clippy::too_many_arguments)]
fn wait(
    plan: &Plan,
    resources: &Slurm,
    dir: &Path,
    script: &Path,
    plan_file: &Path,
    tp: &mut TaskPlan,
    state: &mut State,
    open: &mut BTreeSet<usize>,
    outcome: &mut Outcome,
    stop: &AtomicBool,
    total: usize,
) -> Result<()> {
    let skipped = outcome.skipped;
    let mut last_line = Instant::now() - Duration::from_secs(60);
    let started = Instant::now();
    let mut squeue_failures = 0u32;
    while !open.is_empty() {
        if stop.load(Ordering::SeqCst) {
            eprintln!("[experiments] interrupted");
            outcome.interrupted = true;
            return Ok(());
        }
        let ids: BTreeSet<String> = open.iter().map(|i| state.job_ids[i].clone()).collect();
        // A busy controller may not answer one poll: try again, for up to two minutes.
        let q = match queued(&ids) {
            Ok(q) => {
                squeue_failures = 0;
                q
            }
            Err(e) => {
                squeue_failures += 1;
                if squeue_failures > 120 {
                    return Err(e.context("squeue has not answered for two minutes"));
                }
                std::thread::sleep(Duration::from_secs(1));
                continue;
            }
        };
        let mut again = Vec::new();
        for &i in open.clone().iter() {
            let job = &tp.jobs[i];
            if done(job) {
                open.remove(&i);
                outcome.finished += 1;
                continue;
            }
            let id = &state.job_ids[&i];
            if q.contains_key(&(id.clone(), i)) {
                continue;
            }
            // Left the queue without its marker: it ended some other way.
            let (st, code) = ended(id, i);
            if done(job) {
                open.remove(&i);
                outcome.finished += 1;
                continue;
            }
            let log = dir.join(format!("{id}_{i}.out"));
            let why = if code == NOT_SHARED {
                format!("the grid folder {} is not visible on the task's node: put --runs on a filesystem every node mounts", plan.out.display())
            } else if !log.exists() {
                format!("{st}, exit code {code}, and its output {} is not here: is the grid folder shared with the nodes?", log.display())
            } else {
                format!("{st}, exit code {code}; its output is in {}", log.display())
            };
            let n = state.attempts[&i];
            let resume = resumes_after(&st, code);
            let step = runner::last_step(&job.dir.join(common::records::METRICS_FILE)).unwrap_or(0);
            let progressed = step > state.steps_at_submit.get(&i).copied().unwrap_or(0);
            let failures = state.failures.entry(i).or_default();
            if !(resume && progressed) {
                *failures += 1;
            }
            if code == NOT_SHARED || *failures > resources.retries {
                eprintln!("[experiments] {} failed after {n} submission(s): {why}", job.label());
                outcome.failed.push(format!("{}: {why}", job.label()));
                open.remove(&i);
                continue;
            }
            tp.resume[i] = resume;
            let how = if resume { format!("resumes from its checkpoint at step {step}") } else { "starts again".into() };
            eprintln!(
                "[experiments] {} ended {why}: submitted again ({how}; {} of {} retries used)",
                job.label(),
                failures,
                resources.retries
            );
            state.steps_at_submit.insert(i, step);
            again.push(i);
        }
        if !again.is_empty() {
            common::records::write_json(plan_file, &*tp)?;
            let id = submit(resources, plan, dir, &again, script)?;
            for i in again {
                state.job_ids.insert(i, id.clone());
                *state.attempts.entry(i).or_default() += 1;
            }
            common::records::write_json(&slurm_dir(&plan.out).join("state.json"), &*state)?;
        }
        if last_line.elapsed() >= Duration::from_secs(10) && !open.is_empty() {
            last_line = Instant::now();
            let running: Vec<String> = open
                .iter()
                .filter(|i| q.get(&(state.job_ids[i].clone(), **i)).is_some_and(|s| s == "RUNNING"))
                .map(|&i| {
                    let j = &tp.jobs[i];
                    let step = runner::last_step(&j.dir.join(common::records::METRICS_FILE)).unwrap_or(0);
                    format!("{} {step}/{}", j.label(), plan.steps)
                })
                .collect();
            eprintln!(
                "[experiments] [{:.0} s] {}/{total} finished, {} queued or running{}",
                started.elapsed().as_secs_f64(),
                skipped + outcome.finished,
                open.len(),
                if running.is_empty() { String::new() } else { format!(": {}", running.join(", ")) }
            );
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    Ok(())
}

fn shell(p: &Path) -> String {
    shlex::try_quote(&p.display().to_string()).map_or_else(|_| format!("'{}'", p.display()), |q| q.into_owned())
}

/// `experiments task`: one task of a submitted array. Its exit code: 0 when its run
/// finished, [`INTERRUPTED`] when a signal stopped it, [`NOT_SHARED`] when this node does
/// not see the grid folder, 1 on a failure.
pub fn task(plan_file: &Path, nonce: &str, index: usize) -> Result<i32> {
    if !plan_file.exists() {
        eprintln!("rdattack experiments task: {} does not exist on this node: the grid folder is not shared with it", plan_file.display());
        return Ok(NOT_SHARED);
    }
    let tp: TaskPlan = common::records::read_json(plan_file)?;
    let seen = std::fs::read_to_string(marker_path(&tp.plan.out)).unwrap_or_default();
    if seen.trim() != nonce {
        eprintln!(
            "rdattack experiments task: the marker in {} is not this submission's: the grid folder is not shared with this node",
            tp.plan.out.display()
        );
        return Ok(NOT_SHARED);
    }
    let Some(job) = tp.jobs.get(index) else { bail!("task index {index}: the plan has {} tasks", tp.jobs.len()) };
    if done(job) {
        eprintln!("{} already finished", job.label());
        return Ok(0);
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing the signal handler")?;
    }
    let bar = indicatif::ProgressBar::hidden();
    // Requeued by Slurm itself (a cluster that overrides --no-requeue): what it left goes on.
    let requeued = std::env::var("SLURM_RESTART_COUNT").ok().and_then(|c| c.parse::<u32>().ok()).is_some_and(|c| c > 0);
    let resume = tp.resume[index] || requeued;
    let machine = format!("{} (slurm node {})", runner::machine(), hostname());
    eprintln!("{}: {}", job.label(), if resume { "resuming from its checkpoint if it has one" } else { "starting" });
    match runner::run_one(&tp.plan, job, &tp.bin, &tp.commit, &machine, &stop, &bar, resume) {
        Ok(Ran::Finished) => Ok(0),
        Ok(Ran::Interrupted) => Ok(INTERRUPTED),
        Err(e) => {
            eprintln!("{} failed: {e:#}", job.label());
            Ok(1)
        }
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map_or_else(|_| "unknown".into(), |h| h.trim().to_string())
}

/// `experiments status`: the tasks of the last submission into `out`.
pub fn status(out: &Path) -> Result<i32> {
    let path = slurm_dir(out).join("state.json");
    let state: State = common::records::read_json(&path)
        .with_context(|| format!("no Slurm submission recorded in {} (run `experiments run --on slurm` first)", out.display()))?;
    let tp: TaskPlan = common::records::read_json(&state.plan_file)?;
    let ids: BTreeSet<String> = state.job_ids.values().cloned().collect();
    let q = queued(&ids)?;
    let (mut fin, mut queued_n, mut gone) = (0, 0, 0);
    for (i, job) in tp.jobs.iter().enumerate() {
        let id = &state.job_ids[&i];
        let what = if done(job) {
            fin += 1;
            "finished".to_string()
        } else if let Some(s) = q.get(&(id.clone(), i)) {
            queued_n += 1;
            let step = runner::last_step(&job.dir.join(common::records::METRICS_FILE)).unwrap_or(0);
            format!("{} ({step}/{} steps)", s.to_lowercase(), tp.plan.steps)
        } else {
            gone += 1;
            let (st, code) = ended(id, i);
            format!("ended without finishing: {st}, exit code {code} (the run command submits it again)")
        };
        println!("{:40} job {id}_{i}: {what}", job.label());
    }
    println!("{fin} finished, {queued_n} queued or running, {gone} ended without finishing, of {}", tp.jobs.len());
    Ok(if fin == tp.jobs.len() { 0 } else { 1 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_time_limit_or_a_lost_node_resumes_a_cancel_or_a_failure_starts_again() {
        for s in ["TIMEOUT", "NODE_FAIL", "PREEMPTED"] {
            assert!(resumes_after(s, 0), "{s}");
        }
        for s in ["CANCELLED", "CANCELLED by 0", "FAILED", "OUT_OF_MEMORY", "UNKNOWN"] {
            assert!(!resumes_after(s, 1), "{s}");
        }
        assert!(resumes_after("FAILED", INTERRUPTED), "a run a signal stopped saved its checkpoint");
        assert!(!resumes_after("CANCELLED", INTERRUPTED), "a cancelled run starts again");
        assert_eq!(exit_code("78:0"), 78);
        assert_eq!(exit_code("junk"), -1);
    }

    #[test]
    fn sbatch_gets_the_budgets_resources() {
        let r = Slurm { partition: "gpu".into(), gpus: 1, extra: vec!["--qos=long".into()], ..Slurm::default() };
        let a = sbatch_args(&r, "pong", Path::new("/g/.slurm/n"), &[0, 3], Path::new("/g/.slurm/n/task.sh"));
        for want in ["--array=0,3", "--cpus-per-task=2", "--mem=4G", "--time=02:00:00", "--partition=gpu", "--gres=gpu:1", "--qos=long"] {
            assert!(a.iter().any(|x| x == want), "{want} in {a:?}");
        }
        assert_eq!(a.last().unwrap(), "/g/.slurm/n/task.sh");
    }
}
