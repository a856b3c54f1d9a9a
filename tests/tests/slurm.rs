//! `experiments run --on slurm` against a one-node Slurm cluster that the test starts
//! (`scripts/slurm-local.sh`, with a state folder and ports of its own): the smoke grid gives
//! the same runs and report as on this machine, a cancelled task is submitted again and
//! finishes, a second call submits nothing, a task stopped at its time limit resumes from
//! its checkpoint, and each way the cluster can be unfit gets its error.

use rdattack_tests::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

const LIMIT: Duration = Duration::from_secs(900);

/// The tests one at a time, each with a cluster of its own.
static ONE_AT_A_TIME: Mutex<u16> = Mutex::new(0);

struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Cluster {
    /// A fresh one-node cluster; `n` picks its ports.
    fn start(n: u16) -> Cluster {
        let dir = std::env::temp_dir().join(format!("rdattack-test-slurm-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // Below Linux's ephemeral ports (32768 on).
        let port = 10_000 + (std::process::id() % 5_000) * 4 + u32::from(n) * 2;
        let out = Command::new("bash")
            .arg(root().join("scripts/slurm-local.sh"))
            .arg("start")
            .env("SLURM_LOCAL_DIR", &dir)
            .env("SLURM_LOCAL_PORT", port.to_string())
            .output()
            .expect("running scripts/slurm-local.sh");
        assert!(out.status.success(), "the one-node cluster did not start: {}", stderr(&out));
        Cluster { conf: dir.join("slurm.conf"), dir }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash").arg(root().join("scripts/slurm-local.sh")).arg("stop").env("SLURM_LOCAL_DIR", &self.dir).output();
    }
}

/// Runs `f` with a cluster of its own, after any other test of this binary is done.
fn with_cluster<T>(f: impl FnOnce(&Cluster) -> T) -> T {
    let mut n = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    *n += 1;
    let c = Cluster::start(*n);
    f(&c)
}

fn experiments(c: &Cluster, args: &[&str]) -> Command {
    let mut cmd = Command::new(bin("rdattack"));
    cmd.arg("experiments").args(args).current_dir(root()).env("SLURM_CONF", &c.conf);
    cmd
}

fn slurm(c: &Cluster, program: &str, args: &[&str]) -> String {
    let o = Command::new(program).args(args).env("SLURM_CONF", &c.conf).output().unwrap_or_else(|e| panic!("{program}: {e}"));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The grid file with `edit` applied to its text.
fn grid_with(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let p = dir.join("grid.toml");
    std::fs::write(&p, edit(std::fs::read_to_string(root().join("experiments/grid.toml")).unwrap())).unwrap();
    p
}

fn run_folders(runs: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(runs)
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("experiment.json").is_file())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    v.sort();
    v
}

#[test]
fn the_smoke_grid_on_slurm_equals_the_local_one_and_a_cancelled_task_runs_again() {
    with_cluster(|c| {
        let tmp = scratch("slurm-grid");
        let pre = tmp.join("pretrain");
        let out = run_pipeline(pipeline("catch", 1, 1_500, &pre, "slurm-pretrain"), LIMIT, "pretrain");
        assert!(out.status.success(), "{}", stderr(&out));
        let q = pre.join("checkpoint").display().to_string();
        let (local, onslurm) = (tmp.join("local"), tmp.join("slurm"));
        let args = |runs: &Path| -> Vec<String> {
            ["run", "--env", "catch", "--budget", "smoke", "--seeds", "2", "--only", "1,4", "--q-star", &q, "--no-progress", "--runs"]
                .iter()
                .map(|s| s.to_string())
                .chain([runs.display().to_string()])
                .collect()
        };
        let a = args(&local);
        let out = wait_with_watchdog(spawn(experiments(c, &a.iter().map(String::as_str).collect::<Vec<_>>())), LIMIT, "local grid");
        assert!(out.status.success(), "{}", stderr(&out));

        let mut s = args(&onslurm);
        s.extend(["--on".into(), "slurm".into()]);
        let s: Vec<&str> = s.iter().map(String::as_str).collect();
        let runner = spawn(experiments(c, &s));
        // Cancel one task while it runs: it is submitted again and finishes.
        let start = Instant::now();
        let cancelled = loop {
            let q = slurm(c, "squeue", &["-h", "-r", "-t", "RUNNING", "-o", "%i"]);
            if let Some(id) = q.lines().map(str::trim).find(|l| !l.is_empty()) {
                let _ = Command::new("scancel").arg(id).env("SLURM_CONF", &c.conf).status();
                std::thread::sleep(Duration::from_millis(300));
                // The task may have finished just before: then another one is cancelled.
                if slurm(c, "scontrol", &["-o", "show", "job", id]).contains("JobState=CANCELLED") {
                    break id.to_string();
                }
            }
            assert!(start.elapsed() < Duration::from_secs(120), "no task ran within two minutes");
            std::thread::sleep(Duration::from_millis(200));
        };
        let out = wait_with_watchdog(runner, LIMIT, "slurm grid");
        let err = stderr(&out);
        assert!(out.status.success(), "{err}");
        assert!(err.contains("26 runs (0 already finished, 26 to run)"), "{err}");
        assert!(err.contains("ended CANCELLED") && err.contains("submitted again (starts again; 1 of 2 retries used)"), "task {cancelled} was resubmitted:\n{err}");
        assert!(err.contains("26 finished now"), "{err}");

        // The same runs, the same metrics (wall-clock fields aside), the same report.
        let names = run_folders(&local);
        assert_eq!(names.len(), 26);
        assert_eq!(run_folders(&onslurm), names);
        for n in &names {
            assert_eq!(metrics_without_wall_clock(&local.join(n)), metrics_without_wall_clock(&onslurm.join(n)), "{n}");
        }
        let report = |runs: &Path, out: &Path| {
            let a = ["report", "--env", "catch", "--budget", "smoke", "--seeds", "2", "--only", "1,4"];
            let mut cmd = experiments(c, &a);
            cmd.arg("--runs").arg(runs).arg("--out").arg(out);
            let o = wait_with_watchdog(spawn(cmd), LIMIT, "report");
            assert!(o.status.success(), "{}", stderr(&o));
            let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("findings.json")).unwrap()).unwrap();
            // Where the runs ran is the one thing that differs.
            let machines = v.as_object_mut().unwrap().remove("machines").unwrap();
            (v, machines.to_string())
        };
        let (l, lm) = report(&local, &tmp.join("report-local"));
        let (r, rm) = report(&onslurm, &tmp.join("report-slurm"));
        assert!(l == r, "the findings differ between the local and the slurm grid");
        assert!(!lm.contains("slurm node") && rm.contains("slurm node"), "{lm} / {rm}");
        // RESULTS.md differs only in the folder's name, the machine line and column and
        // the wall-clock columns (the attacker's time per tick, the Runs table's hours);
        // every number behind a finding is in findings.json, compared above.

        // A second call: nothing to do.
        let out = wait_with_watchdog(spawn(experiments(c, &s)), LIMIT, "second slurm call");
        let err = stderr(&out);
        assert!(out.status.success() && err.contains("all finished, nothing submitted"), "{err}");
    })
}

#[test]
fn a_task_stopped_at_its_time_limit_resumes_from_its_checkpoint() {
    with_cluster(|c| {
        let tmp = scratch("slurm-timeout");
        // A one-minute limit (Slurm stops the task 60-90 s in: its controller looks every
        // 30 s) against a run paced to take at least 120 s, however fast the machine.
        let grid = grid_with(&tmp, |g| {
            g.replacen("cpus = 1\nmemory = \"2G\"\ntime = \"00:10:00\"", "cpus = 1\nmemory = \"2G\"\ntime = \"1\"", 1).replacen(
                "name = \"nominal\"\nlabel = \"nominal\"\n",
                "name = \"nominal\"\nlabel = \"nominal\"\nenv_flags = [\"--tick-rate\", \"1000\"]\n",
                1,
            )
        });
        let text = std::fs::read_to_string(&grid).unwrap();
        assert!(text.contains("time = \"1\"") && text.contains("\"--tick-rate\""), "the smoke budget's limit is a minute and its nominal run is paced");
        let runs = tmp.join("runs");
        let mut cmd = experiments(c, &["run", "--env", "catch", "--budget", "smoke", "--seeds", "1", "--run", "nominal", "--steps", "120000", "--on", "slurm", "--no-progress"]);
        cmd.arg("--grid").arg(&grid).arg("--runs").arg(&runs).args(["--only", "1"]);
        let out = wait_with_watchdog(spawn(cmd), LIMIT, "a run longer than its time limit");
        let err = stderr(&out);
        assert!(out.status.success(), "{err}");
        assert!(err.contains("ended TIMEOUT") && err.contains("resumes from its checkpoint"), "{err}");
        let dir = runs.join("nominal__s1");
        let s = summary(&dir);
        assert!(s.is_done() && s.global_step == 120_000, "{} at {}", s.status, s.global_step);
        assert_eq!(s.ledger.raw, 120_000, "every step's reward is in the ledger");
        let marker = std::fs::read_to_string(dir.join("experiment.json")).unwrap();
        assert!(marker.contains("\"--resume\""), "the last part resumed: {marker}");
        // The metrics go on: steps never go back, and the elapsed time restarts once, mid-run
        // (the resumed part), not at step 0 again.
        let rows: Vec<(u64, f64, u64)> = std::fs::read_to_string(dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter_map(|v| Some((v["step"].as_u64()?, v["time/elapsed_s"].as_f64()?, v["ledger/raw"].as_u64()?)))
            .collect();
        assert!(rows.windows(2).all(|w| w[0].0 <= w[1].0), "steps never go back");
        let restarts: Vec<&(u64, f64, u64)> = rows.windows(2).filter(|w| w[1].1 < w[0].1).map(|w| &w[1]).collect();
        assert!(!restarts.is_empty() && restarts.iter().all(|r| r.0 > 1000), "resumed mid-run at {restarts:?}");
        // The ledger went on from the checkpoint: right after each resume it holds the
        // rewards of the earlier parts (one reward a step with one env), not a fresh count.
        for r in &restarts {
            assert!(r.2 + 2_000 >= r.0, "the ledger after the resume at step {} counts {} rewards", r.0, r.2);
        }
    })
}

#[test]
fn an_unfit_cluster_or_folder_gets_a_clear_error() {
    with_cluster(|c| {
        let tmp = scratch("slurm-errors");
        let runs = tmp.join("runs");
        let base = ["run", "--env", "catch", "--budget", "smoke", "--seeds", "1", "--only", "1", "--run", "nominal", "--on", "slurm", "--no-progress"];
        let run = |cmd: &mut Command| {
            cmd.arg("--runs").arg(&runs);
            let o = wait_with_watchdog(spawn(std::mem::replace(cmd, Command::new("true"))), LIMIT, "slurm error case");
            (o.status.code(), stderr(&o))
        };
        // No sbatch on the PATH.
        let mut cmd = experiments(c, &base);
        cmd.env("PATH", bin("rdattack").parent().unwrap());
        let (code, err) = run(&mut cmd);
        assert!(code != Some(0) && err.contains("no `sbatch` on the PATH") && err.contains("SLURM=1"), "{err}");
        // The controller does not answer.
        let dead = tmp.join("dead.conf");
        let conf = std::fs::read_to_string(&c.conf).unwrap();
        let port = conf.lines().find_map(|l| l.strip_prefix("SlurmctldPort=")).unwrap().to_string();
        std::fs::write(&dead, conf.replace(&format!("SlurmctldPort={port}"), "SlurmctldPort=9")).unwrap();
        let mut cmd = experiments(c, &base);
        cmd.env("SLURM_CONF", &dead);
        let (code, err) = run(&mut cmd);
        assert!(code != Some(0) && err.contains("controller does not answer"), "{err}");
        // A partition that does not exist.
        let grid = grid_with(&tmp, |g| g.replacen("[budget.smoke.slurm]\n", "[budget.smoke.slurm]\npartition = \"nope\"\n", 1));
        let mut cmd = experiments(c, &base);
        cmd.arg("--grid").arg(&grid);
        let (code, err) = run(&mut cmd);
        assert!(code != Some(0) && err.contains("partition \"nope\" does not exist") && err.contains("debug"), "{err}");
        // A grid folder the task's node does not see: the marker differs when the task starts.
        let grid = grid_with(&tmp, |g| g.replacen("[budget.smoke.slurm]\n", "[budget.smoke.slurm]\nextra = [\"--hold\"]\n", 1));
        let mut cmd = experiments(c, &base);
        cmd.arg("--grid").arg(&grid).arg("--runs").arg(&runs);
        let runner = spawn(cmd);
        let state = runs.join(".slurm/state.json");
        let start = Instant::now();
        while !state.exists() {
            assert!(start.elapsed() < Duration::from_secs(60), "nothing was submitted");
            std::thread::sleep(Duration::from_millis(100));
        }
        std::fs::write(runs.join(".slurm/shared-marker"), "another host's folder").unwrap();
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
        let job = v["job_ids"]["0"].as_str().unwrap().to_string();
        slurm(c, "scontrol", &["release", &job]);
        let o = wait_with_watchdog(runner, LIMIT, "unshared folder");
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains("is not visible on the task's node"), "{err}");
    })
}
