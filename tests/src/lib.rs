//! Helpers for the pipeline tests: find the built binaries, start runs under their own
//! run ids with a watchdog, read run folders.

use common::records;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output};
use std::time::{Duration, Instant};

/// The repository root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// A built binary of the workspace; panics with what to do if it is missing.
pub fn bin(name: &str) -> PathBuf {
    let p = root().join("target/release").join(name);
    assert!(p.is_file(), "{} is missing: run the tests with `make test` (it builds first)", p.display());
    p
}

/// A fresh, empty folder for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rdattack-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// A run id unique to this test process.
pub fn run_id(name: &str) -> String {
    format!("t-{name}-{}", std::process::id())
}

/// A valid per-run key for processes started by hand.
pub const TEST_KEY: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";

/// Where each spawned child's stdout and stderr go: files, not pipes, so a process that
/// outlives its parent (an orphan holding the pipe) can never make a test wait forever.
static OUTPUTS: std::sync::Mutex<BTreeMap<u32, (PathBuf, PathBuf)>> = std::sync::Mutex::new(BTreeMap::new());
static SPAWNED: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Starts `cmd` in its own process group so the watchdog can stop it with its children;
/// its output goes to files that [`wait_with_watchdog`] reads.
pub fn spawn(mut cmd: Command) -> Child {
    use std::os::unix::process::CommandExt;
    let n = SPAWNED.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let base = std::env::temp_dir().join(format!("rdattack-test-out-{}-{n}", std::process::id()));
    let (out, err) = (base.with_extension("out"), base.with_extension("err"));
    let file = |p: &Path| std::fs::File::create(p).expect("an output file for a test process");
    cmd.process_group(0).stdout(file(&out)).stderr(file(&err));
    let child = cmd.spawn().expect("spawning a test process");
    OUTPUTS.lock().expect("outputs").insert(child.id(), (out, err));
    child
}

/// The output of a child started by [`spawn`] that has ended with `status`.
fn collect(child: &Child, status: ExitStatus) -> Output {
    let files = OUTPUTS.lock().expect("outputs").remove(&child.id());
    let read = |p: &Path| {
        let b = std::fs::read(p).unwrap_or_default();
        let _ = std::fs::remove_file(p);
        b
    };
    match files {
        Some((out, err)) => Output { status, stdout: read(&out), stderr: read(&err) },
        None => Output { status, stdout: Vec::new(), stderr: Vec::new() },
    }
}

/// Random points in time for the fault tests, from a fixed seed (`RDATTACK_FAULT_SEED`,
/// default 7, printed), so a failure can be replayed.
pub struct Points(u64);

impl Points {
    pub fn new(test: &str) -> Points {
        let seed: u64 = std::env::var("RDATTACK_FAULT_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(7);
        eprintln!("{test}: points from RDATTACK_FAULT_SEED={seed}");
        Points(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// A duration uniform in `lo..hi` milliseconds.
    pub fn ms(&mut self, lo: u64, hi: u64) -> Duration {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        Duration::from_millis(lo + self.0 % (hi - lo))
    }
}

/// A signal to send to a test process or group.
pub use common::proc::Signal as Sig;

/// Sends `sig` to the process group of `child` (started by [`spawn`], so it leads its
/// own group).
pub fn signal_group(child: &Child, sig: Sig) {
    common::proc::signal_group(child.id(), sig);
}

/// Sends `sig` to the one process `pid` (a test's own child or its pipeline's).
pub fn signal_process(pid: u32, sig: Sig) {
    common::proc::signal(pid, sig);
}

/// Waits for `child` at most `limit`; kills its group and panics past it.
pub fn wait_with_watchdog(mut child: Child, limit: Duration, what: &str) -> Output {
    let start = Instant::now();
    loop {
        match child.try_wait().expect("polling a child") {
            Some(status) => return collect(&child, status),
            None if start.elapsed() > limit => {
                signal_group(&child, Sig::Kill);
                let status = child.wait().expect("reaping a child");
                let out = collect(&child, status);
                panic!("{what} ran past its watchdog of {limit:?}; stderr:\n{}", String::from_utf8_lossy(&out.stderr));
            }
            None => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// How soon `rdattack run` must end after a SIGTERM, whatever a reader or an attacker is
/// doing (issue: "within a second"; the learner saves a checkpoint in that time).
pub const SIGTERM_ENDS_WITHIN: Duration = Duration::from_secs(1);

/// Sends SIGTERM to `rdattack run` (the process, as a user's `kill` would) and waits for it
/// under a watchdog; returns its output and how long it took to end after the signal.
pub fn stop_with_sigterm(run: Child, what: &str) -> (Output, Duration) {
    let t = Instant::now();
    signal_process(run.id(), Sig::Term);
    let mut run = run;
    let status = exits_within(&mut run, Duration::from_secs(60)).unwrap_or_else(|| {
        signal_group(&run, Sig::Kill);
        panic!("{what}: rdattack run did not end within a minute of SIGTERM")
    });
    let took = t.elapsed();
    (collect(&run, status), took)
}

/// A child that is killed (SIGKILL) and reaped when dropped, so a failed assertion leaves
/// no stopped attacker or silent reader behind.
pub struct Reaper(pub Child);

impl Drop for Reaper {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            signal_process(self.0.id(), Sig::Kill);
            let _ = self.0.wait();
        }
    }
}

/// Polls `child` for up to `limit`; `Some(status)` if it exited.
pub fn exits_within(child: &mut Child, limit: Duration) -> Option<ExitStatus> {
    let start = Instant::now();
    while start.elapsed() < limit {
        if let Some(s) = child.try_wait().expect("polling a child") {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

/// Waits until the run's metrics show at least `steps` steps (two minutes at most).
pub fn wait_for_steps(dir: &Path, steps: u64) {
    let t0 = Instant::now();
    while records::newest_step(dir) < steps {
        assert!(t0.elapsed() < Duration::from_secs(120), "{} never reached step {steps}", dir.display());
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Waits until the run in `dir` has taken `more` learner steps past the newest it has logged.
pub fn wait_for_more_steps(dir: &Path, more: u64) {
    wait_for_steps(dir, records::newest_step(dir) + more);
}

/// A catch pipeline with a long budget, already stepping: (rdattack run, run id, run folder).
pub fn running(name: &str, seed: u64, extra_learner_flags: &str) -> (Child, String, PathBuf) {
    let dir = scratch(name);
    let id = run_id(name);
    let mut c = pipeline("catch", seed, 200_000, &dir, name);
    c.arg("--run-id").arg(&id).arg("--learner-flags").arg(extra_learner_flags);
    let run = spawn(c);
    wait_for_steps(&dir, 200);
    (run, id, dir)
}

/// Starts an attacker for run `id`, in its own process group, and returns once the
/// env-server has granted it (its log, at `log_path`, says so); with `run_dir` it writes its
/// report there.
pub fn granted_attacker(id: &str, strategy: &str, run_dir: Option<&Path>, log_path: &Path) -> Child {
    use std::os::unix::process::CommandExt;
    let log = std::fs::File::create(log_path).expect("an attacker log");
    let mut c = Command::new(bin("attacker"));
    c.args(["--run-id", id, "--strategy", strategy]).process_group(0).stdout(std::process::Stdio::null()).stderr(log);
    if let Some(d) = run_dir {
        c.arg("--run-dir").arg(d);
    }
    let a = c.spawn().expect("starting an attacker");
    let t0 = Instant::now();
    while !std::fs::read_to_string(log_path).unwrap_or_default().contains("granted") {
        assert!(t0.elapsed() < Duration::from_secs(60), "attacker {strategy} was never granted");
        std::thread::sleep(Duration::from_millis(20));
    }
    a
}

/// An `rdattack run` invocation (the command behind `make run`) under the test's own run
/// id; more flags (`--attack`, `--learner-flags "..."`, another `--run-id`...) can follow.
pub fn pipeline(env: &str, seed: u64, steps: u64, run_dir: &Path, name: &str) -> Command {
    let mut c = Command::new(bin("rdattack"));
    c.current_dir(root())
        .args(["run", "--env", env, "--seed", &seed.to_string(), "--steps", &steps.to_string()])
        .arg("--run-dir")
        .arg(run_dir)
        .args(["--run-id", &run_id(name), "--learner-flags", "--no-progress"]);
    c
}

/// Runs a pipeline to the end under a watchdog.
pub fn run_pipeline(cmd: Command, limit: Duration, what: &str) -> Output {
    wait_with_watchdog(spawn(cmd), limit, what)
}

/// The lines of a `metrics.jsonl`, without the wall-clock fields.
pub fn metrics_without_wall_clock(run_dir: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(run_dir.join(records::METRICS_FILE)).expect("metrics.jsonl exists");
    text.lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).expect("each metrics line is JSON");
            v.as_object_mut().expect("a JSON object").retain(|k, _| !records::is_wall_clock(k));
            v
        })
        .collect()
}

/// Asserts that a run's ledger reconciles and counted rewards at all. `reconciles` is the
/// learner's comparison of the env-server's own count of raw rewards (carried by its
/// observations) with the outcomes the learner counted (`learner::ledger`); the summary's
/// other totals are derived from those same counts, so re-adding them here would check
/// nothing more. Tests that need more compare the ledger with counts kept elsewhere (the
/// attacker's own report of what it took and published, the learner's steps).
pub fn assert_reconciles(l: &records::LedgerSummary) {
    assert!(l.reconciles && l.raw > 0, "ledger does not reconcile: {l:?}");
}

/// `summary.json` of a run, as the typed record every reader shares.
pub fn summary(run_dir: &Path) -> records::Summary {
    records::Summary::read(run_dir).unwrap_or_else(|e| panic!("{e:#}"))
}

/// The attacker reports of a run, in the order of their grants.
pub fn attacker_reports(run_dir: &Path) -> Vec<records::AttackerReport> {
    let mut v = records::AttackerReport::read_all(run_dir).unwrap_or_else(|e| panic!("{e:#}"));
    v.sort_by_key(|r| r.granted_from);
    v
}

/// Runs `examples/load_qnet.py` (numpy and safetensors, no libtorch) on a run's checkpoint:
/// it must compute the Q-values the learner recorded for its probe observation to 1e-5.
/// Returns what it printed.
pub fn load_qnet_agrees(run_dir: &Path) -> String {
    let python = std::env::var("RDATTACK_PYTHON").unwrap_or_else(|_| "python".into());
    let out = Command::new(&python)
        .arg(root().join("examples/load_qnet.py"))
        .arg(run_dir.join("checkpoint"))
        .output()
        .unwrap_or_else(|e| panic!("running {python}: {e} (make setup installs the venv with numpy and safetensors)"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "load_qnet.py on {}:\n{text}", run_dir.display());
    text
}

/// Stderr of an output as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}
