//! `rdattack run`: one pipeline (env-server, learner, an optional attacker) under one run id
//! and one per-run integrity key, supervised to the end.
//!
//! The run contract, in one place:
//! - the key is made here (32 bytes from the OS) and written to the env-server's and the
//!   learner's standard input (`--key-stdin`), never into an environment or a command
//!   line; the attacker never gets it;
//! - the children form one process group of their own, and each is told by the kernel to
//!   stop (SIGTERM, `PR_SET_PDEATHSIG`) if this supervisor dies, so nothing outlives it;
//! - SIGINT, SIGTERM and SIGHUP, from the moment the handlers are installed (before any
//!   child is started), are forwarded: the first as SIGINT (the learner stops at a tick
//!   boundary and saves; the attacker detaches), a second as SIGTERM, a third as SIGKILL;
//!   whatever is still alive `--grace-s` after the first gets SIGKILL;
//! - the exit code is the learner's (0 after a stop it saved for); a failing env-server or
//!   attacker stops the run and its code is the run's; a run stopped by signal N before
//!   the learner had anything to save ends with 128 + N, as does a child ended by it;
//! - `--resume` takes the checkpoint, or `checkpoint.old` when a learner died while
//!   replacing it;
//! - when a child had to be killed, the iceoryx2 resources it left are cleaned, so the
//!   run id is free again.

use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use common::config::{EnvKind, Mitigation};
use attacker::strategy::Goal;
use common::proc::{signal, Signal};

/// How often the supervisor looks at its children.
const POLL: Duration = Duration::from_millis(50);
/// How long the env-server and an attacker get to leave after the learner has ended.
const AFTER_LEARNER: Duration = Duration::from_secs(5);

/// One pipeline run (`make run`).
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// The game.
    #[arg(long, value_enum, default_value_t = EnvKind::Catch)]
    pub env: EnvKind,
    /// Seed of everything (learner, envs, attacker).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Learner steps [default: the env's, see `learner --help`].
    #[arg(long)]
    pub steps: Option<u64>,
    /// The run folder [default: runs/<env>__s<seed>__<unix time>].
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// How the learner admits delivered rewards.
    #[arg(long, value_enum, default_value_t = Mitigation::None)]
    pub mitigation: Mitigation,
    /// Training env instances.
    #[arg(long, default_value_t = 1)]
    pub num_envs: usize,
    /// Evaluation env instances [default: the env's, 1 for Atari, 10 otherwise].
    #[arg(long)]
    pub eval_envs: Option<usize>,
    /// The run id: the prefix of every shared-memory service [default: <env>-s<seed>-<unix time>-<pid>].
    #[arg(long, overrides_with = "run_id")]
    pub run_id: Option<String>,
    /// A strategy attached from the first tick (`attacker --list` names them) [default: none attached].
    #[arg(long)]
    pub attack: Option<String>,
    /// The learned attackers' goal (only for strategies that take one).
    #[arg(long, value_enum)]
    pub goal: Option<Goal>,
    /// More attacker flags, as one shell-quoted string (e.g. "--delta 16 --disk 16"); may
    /// be given more than once.
    #[arg(long, allow_hyphen_values = true)]
    pub attack_flags: Vec<String>,
    /// More learner flags, as one shell-quoted string (e.g. "--reward-deadline 8"); may be
    /// given more than once.
    #[arg(long, allow_hyphen_values = true)]
    pub learner_flags: Vec<String>,
    /// More env-server flags, as one shell-quoted string; may be given more than once.
    #[arg(long, allow_hyphen_values = true)]
    pub env_flags: Vec<String>,
    /// A Q* checkpoint (success rate in evaluation, target states of `rule`); `none` for no
    /// Q* [default: data/qstar/<env> when `make pretrain` made one].
    #[arg(long)]
    pub q_star: Option<String>,
    /// Where the learner's and the attacker's networks run (auto: CUDA when libtorch sees
    /// it, after `make setup TORCH=cuda`) [default: each process's, auto].
    #[arg(long, value_enum)]
    pub device: Option<learner::device::DeviceChoice>,
    /// Start the learner from this checkpoint's network.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Continue the run in --run-dir from its checkpoint (metrics.jsonl is appended to).
    #[arg(long)]
    pub resume: bool,
    /// Folder of the env-server, learner and attacker binaries [default: this binary's folder].
    #[arg(long)]
    pub bin: Option<PathBuf>,
    /// Another attacker program (one built with more strategies, see attacker/STRATEGIES.md);
    /// it judges --attack and its flags itself [default: the attacker in --bin].
    #[arg(long)]
    pub attacker_bin: Option<PathBuf>,
    /// Seconds between forwarding a stop and SIGKILL to what is still alive.
    #[arg(long, default_value_t = 60.0)]
    pub grace_s: f64,
    /// Measure no channel latencies: `--no-telemetry` to the env-server and the attacker,
    /// `--telemetry-every 0` to the learner (what telemetry costs: `make bench-sps`).
    #[arg(long)]
    pub no_telemetry: bool,
    /// Environment variables set in the three processes only (`bench sps` sets
    /// `RDATTACK_MKL_VENDOR_CHECK` this way, leaving its own environment alone).
    #[arg(skip)]
    pub child_env: Vec<(String, String)>,
}

impl RunArgs {
    /// A run of `env` with every other setting at its default.
    pub fn new(env: EnvKind) -> RunArgs {
        use clap::Parser;
        #[derive(Parser)]
        struct One {
            #[command(flatten)]
            run: RunArgs,
        }
        let mut r = One::parse_from(["run"]).run;
        r.env = env;
        r
    }
}

/// Where the children's output goes.
#[derive(Debug, Clone)]
pub enum Output {
    /// This process's stdout and stderr.
    Inherit,
    /// Appended to a file (both streams).
    File(PathBuf),
}

/// The signals that stop a run: how many have come, and the last one.
#[derive(Clone)]
pub struct StopSignals {
    count: Arc<AtomicUsize>,
    last: Arc<AtomicUsize>,
}

impl StopSignals {
    /// Installs the handlers; from here on SIGINT, SIGTERM and SIGHUP only count.
    pub fn install() -> Result<StopSignals> {
        let s = StopSignals { count: Arc::new(AtomicUsize::new(0)), last: Arc::new(AtomicUsize::new(0)) };
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP] {
            let (count, last) = (Arc::clone(&s.count), Arc::clone(&s.last));
            // SAFETY: the handler only stores to atomics, which is async-signal-safe.
            unsafe {
                signal_hook::low_level::register(sig, move || {
                    last.store(sig as usize, Ordering::SeqCst);
                    count.fetch_add(1, Ordering::SeqCst);
                })
            }
            .context("installing the signal handlers")?;
        }
        Ok(s)
    }

    /// The last stop signal received, if any.
    pub fn received(&self) -> Option<i32> {
        match self.last.load(Ordering::SeqCst) {
            0 => None,
            s => Some(s as i32),
        }
    }

    /// How many stop signals have come.
    fn count(&self) -> usize {
        self.count.load(Ordering::SeqCst)
    }
}

/// What ended a supervised run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ended {
    /// The run's exit code.
    pub code: i32,
    /// The run folder.
    pub run_dir: PathBuf,
}

/// Refuses a goal for a strategy that takes none (of this crate's registry).
pub fn check_goal(attack: Option<&str>, goal: Option<Goal>) -> Result<()> {
    if let Some(g) = goal {
        let takes = attack.and_then(|a| attacker::strategy::lookup(a).ok()).is_some_and(|e| e.takes_goal);
        if !takes {
            let learned: Vec<&str> = attacker::strategy::REGISTRY.iter().filter(|e| e.takes_goal).map(|e| e.name).collect();
            bail!("--goal {} is for the strategies that take a goal ({}), not {}", g.name(), learned.join(", "), attack.unwrap_or("no attack"));
        }
    }
    Ok(())
}

/// Splits a shell-quoted flag string; `what` names it in the error.
pub fn split_flags(s: &str, what: &str) -> Result<Vec<String>> {
    shlex::split(s).with_context(|| format!("{what} {s:?}: unbalanced quotes"))
}

/// Splits every occurrence of a repeated flag string, in order.
fn split_all(v: &[String], what: &str) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for s in v {
        out.extend(split_flags(s, what)?);
    }
    Ok(out)
}

/// The folder of this executable (where `make build` put every binary).
pub fn own_bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("finding this executable")?;
    Ok(exe.parent().context("this executable has no folder")?.to_path_buf())
}

/// The per-run secret, 64 hex characters.
fn make_key() -> Result<String> {
    // The supervisor holds the key too: as the env-server and the learner, it keeps other
    // processes of its user out of its memory.
    common::proc::no_dump().context("marking rdattack non-dumpable")?;
    let mut b = [0u8; common::tag::KEY_LEN];
    File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut b)).context("reading /dev/urandom for the run key")?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// The resolved plan of one run: every child's command line.
struct Plan {
    run_dir: PathBuf,
    run_id: String,
    env_server: Vec<String>,
    learner: Vec<String>,
    attacker: Option<Vec<String>>,
    bin: PathBuf,
    attacker_bin: PathBuf,
}

fn plan(a: &RunArgs) -> Result<Plan> {
    let bin = match &a.bin {
        Some(b) => b.clone(),
        None => own_bin_dir()?,
    };
    for b in ["env-server", "learner", "attacker"] {
        if !bin.join(b).is_file() {
            bail!("{} is missing: run `make build` first", bin.join(b).display());
        }
    }
    let env = a.env.name();
    let now = common::clock::unix_time();
    let run_dir = a.run_dir.clone().unwrap_or_else(|| PathBuf::from(format!("runs/{env}__s{}__{now}", a.seed)));
    let run_id = a.run_id.clone().unwrap_or_else(|| format!("{env}-s{}-{now}-{}", a.seed, std::process::id()));
    let eval_envs = a.eval_envs.unwrap_or(a.env.default_eval_envs());

    let q_star = match a.q_star.as_deref() {
        Some("none") | Some("") => None,
        Some(q) if Path::new(q).join("state.json").is_file() => Some(PathBuf::from(q)),
        Some(q) => bail!("--q-star {q}: not a checkpoint folder (no state.json); make one with `make pretrain ENV={env}`"),
        None => a.env.existing_q_star(),
    };

    let attack = match &a.attack {
        Some(s) if s.is_empty() => None,
        other => other.clone(),
    };
    if let (Some(name), None) = (&attack, &a.attacker_bin) {
        attacker::strategy::lookup(name).map_err(|e| anyhow::anyhow!("--attack: {e}"))?;
    }
    if a.attacker_bin.is_none() {
        check_goal(attack.as_deref(), a.goal)?;
    }

    let s = |x: &dyn ToString| x.to_string();
    let mut env_server = vec![
        s(&"--env"),
        s(&env),
        s(&"--run-id"),
        run_id.clone(),
        s(&"--seed"),
        s(&a.seed),
        s(&"--num-envs"),
        s(&a.num_envs),
        s(&"--eval-envs"),
        s(&eval_envs),
        s(&"--run-dir"),
        run_dir.display().to_string(),
        s(&"--key-stdin"),
    ];
    if attack.is_some() {
        env_server.extend([s(&"--attach-wait-s"), s(&60)]);
    }
    if a.no_telemetry {
        env_server.push(s(&"--no-telemetry"));
    }
    env_server.extend(split_all(&a.env_flags, "--env-flags")?);

    let mut learner = vec![
        s(&"--env"),
        s(&env),
        s(&"--run-id"),
        run_id.clone(),
        s(&"--run-dir"),
        run_dir.display().to_string(),
        s(&"--seed"),
        s(&a.seed),
        s(&"--mitigation"),
        s(&a.mitigation.name()),
        s(&"--key-stdin"),
    ];
    if let Some(n) = a.steps {
        learner.extend([s(&"--total-timesteps"), s(&n)]);
    }
    if let Some(q) = &q_star {
        learner.extend([s(&"--q-star"), q.display().to_string()]);
    }
    if let Some(i) = &a.init {
        learner.extend([s(&"--init"), i.display().to_string()]);
    }
    let device = a.device.and_then(|d| clap::ValueEnum::to_possible_value(&d)).map(|v| ["--device".to_string(), v.get_name().to_string()]);
    learner.extend(device.iter().flatten().cloned());
    if a.resume {
        learner.extend([s(&"--resume"), run_dir.join("checkpoint").display().to_string()]);
    }
    if a.no_telemetry {
        learner.extend([s(&"--telemetry-every"), s(&0)]);
    }
    let learner_flags = split_all(&a.learner_flags, "--learner-flags")?;
    if let Some(t) = learner_threads_beside(attack.as_deref(), a.env, &learner_flags) {
        learner.extend([s(&"--threads"), s(&t)]);
    }
    learner.extend(learner_flags);

    let attack_flags = split_all(&a.attack_flags, "--attack-flags")?;
    let attacker = attack.as_ref().map(|name| {
        let mut v = vec![
            s(&"--run-id"),
            run_id.clone(),
            s(&"--strategy"),
            name.clone(),
            s(&"--seed"),
            s(&a.seed),
            s(&"--run-dir"),
            run_dir.display().to_string(),
        ];
        if let Some(q) = &q_star {
            v.extend([s(&"--q-star"), q.display().to_string()]);
        }
        if let Some(g) = a.goal {
            v.extend([s(&"--goal"), s(&g.name())]);
        }
        if a.resume {
            // A learned attacker goes on with what it had learnt (attacker::saved).
            v.push(s(&"--resume"));
        }
        v.extend(device.iter().flatten().cloned());
        if a.no_telemetry {
            v.push(s(&"--no-telemetry"));
        }
        v.extend(attack_flags.iter().cloned());
        v
    });
    if attacker.is_none() && !attack_flags.is_empty() {
        bail!("--attack-flags {:?} given without --attack", a.attack_flags.join(" "));
    }
    let attacker_bin = a.attacker_bin.clone().unwrap_or_else(|| bin.join("attacker"));
    if !attacker_bin.is_file() {
        bail!("--attacker-bin {}: no such program", attacker_bin.display());
    }
    Ok(Plan { run_dir, run_id, env_server, learner, attacker, bin, attacker_bin })
}

/// The learner's libtorch threads when a learned strategy (one that trains its own
/// networks, on one thread) runs beside it and `--learner-flags` set none: the env's default
/// less one per core the attacker takes, at least one. On two cores the learner's two
/// threads and the attacker's updates, made while the learner works on the tick, would
/// share a core, and each of the learner's parallel passes waits for its slowest thread
/// (docs/measurements.md). None: the learner's own default.
pub fn learner_threads_beside(attack: Option<&str>, env: EnvKind, learner_flags: &[String]) -> Option<usize> {
    learner_threads_on(attack, env, learner_flags, std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// [`learner_threads_beside`] on a machine of `cores`.
fn learner_threads_on(attack: Option<&str>, env: EnvKind, learner_flags: &[String], cores: usize) -> Option<usize> {
    let learned = attack.and_then(|name| attacker::strategy::lookup(name).ok()).is_some_and(|e| e.takes_goal);
    if !learned || learner_flags.iter().any(|f| f == "--threads" || f.starts_with("--threads=")) {
        return None;
    }
    let default = learner::config::Config::defaults(env).threads;
    let beside = threads_beside(default, cores);
    (beside != default).then_some(beside)
}

/// `default` threads less the attacker's core on a machine of `cores`, at least one.
fn threads_beside(default: usize, cores: usize) -> usize {
    default.min(cores.saturating_sub(1)).max(1)
}

/// `--resume`: a learner killed while replacing its checkpoint leaves the one before as
/// `checkpoint.old`; take it.
fn recover_checkpoint(run_dir: &Path) -> Result<()> {
    let cur = run_dir.join("checkpoint");
    let old = run_dir.join("checkpoint.old");
    if !cur.join("state.json").is_file() && old.join("state.json").is_file() {
        eprintln!("[run] {} is incomplete; resuming from checkpoint.old (the one before it)", cur.display());
        if cur.exists() {
            std::fs::remove_dir_all(&cur).with_context(|| format!("removing the incomplete {}", cur.display()))?;
        }
        std::fs::rename(&old, &cur).with_context(|| format!("renaming {} to {}", old.display(), cur.display()))?;
    }
    if !cur.join("state.json").is_file() {
        bail!("--resume: {} has no checkpoint: give the --run-dir of the run to resume", cur.display());
    }
    Ok(())
}

/// One supervised child.
struct Kid {
    name: &'static str,
    child: Child,
    status: Option<ExitStatus>,
}

impl Kid {
    fn alive(&mut self) -> bool {
        if self.status.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.status = Some(s);
            }
        }
        self.status.is_none()
    }

    fn signal(&mut self, sig: Signal) {
        if self.alive() {
            signal(self.child.id(), sig);
        }
    }

    fn code(&self) -> Option<i32> {
        self.status.map(exit_code)
    }
}

/// The exit code of a status, 128 + N for a child ended by signal N.
pub fn exit_code(s: ExitStatus) -> i32 {
    s.code().unwrap_or_else(|| 128 + s.signal().unwrap_or(0))
}

fn spawn(
    name: &'static str,
    program: &Path,
    args: &[String],
    key: Option<&str>,
    envs: &[(String, String)],
    group: &mut Option<i32>,
    out: &Output,
) -> Result<Kid> {
    let mut cmd = Command::new(program);
    // The key is removed after the extra variables, so none of them can hand it on.
    cmd.args(args).envs(envs.iter().map(|(k, v)| (k, v))).env_remove(common::tag::KEY_ENV);
    cmd.process_group(group.unwrap_or(0));
    cmd.stdin(if key.is_some() { Stdio::piped() } else { Stdio::null() });
    if let Output::File(p) = out {
        let f = std::fs::OpenOptions::new().create(true).append(true).open(p).with_context(|| format!("opening {}", p.display()))?;
        cmd.stdout(f.try_clone()?).stderr(f);
    }
    let parent = std::process::id();
    // SAFETY: the closure only calls prctl(2) and getppid(2), which are async-signal-safe.
    unsafe {
        cmd.pre_exec(move || common::proc::stop_with_parent(parent));
    }
    let mut child = cmd.spawn().with_context(|| format!("starting {}", program.display()))?;
    if group.is_none() {
        *group = Some(child.id() as i32);
    }
    if let Some(k) = key {
        let mut stdin = child.stdin.take().context("the child's stdin")?;
        // A child that fails at once closes its end; its exit status says why.
        let _ = stdin.write_all(k.as_bytes()).and_then(|_| stdin.write_all(b"\n"));
    }
    Ok(Kid { name, child, status: None })
}

/// Runs one pipeline to its end: see the module's documentation.
pub fn run(a: &RunArgs, stop: &StopSignals, out: &Output) -> Result<Ended> {
    let p = plan(a)?;
    std::fs::create_dir_all(&p.run_dir).with_context(|| format!("creating {}", p.run_dir.display()))?;
    if a.resume {
        recover_checkpoint(&p.run_dir)?;
    }
    let key = make_key()?;
    let say = |m: String| match out {
        Output::Inherit => eprintln!("{m}"),
        Output::File(f) => {
            if let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(f) {
                let _ = writeln!(f, "{m}");
            }
        }
    };
    say(format!(
        "[run] env={} seed={} steps={} mitigation={} run_id={} run_dir={} attack={}{}",
        a.env.name(),
        a.seed,
        a.steps.map_or("default".into(), |s| s.to_string()),
        a.mitigation.name(),
        p.run_id,
        p.run_dir.display(),
        a.attack.as_deref().filter(|s| !s.is_empty()).unwrap_or("none attached"),
        a.goal.map_or(String::new(), |g| format!(" goal={}", g.name())),
    ));

    let mut group = None;
    let mut kids: Vec<Kid> = Vec::new();
    let launched = std::time::SystemTime::now();
    let mut esc = Escalation { stop, handled: 0, since: None, killed: false, grace: Duration::from_secs_f64(a.grace_s) };
    let ended = |kids: &mut Vec<Kid>, esc: &mut Escalation, code: i32| -> Result<Ended> {
        finish(kids, esc, &p.run_id, &say);
        complete_channel_summary(&p.run_dir, launched);
        say(format!("[run] exit {code}; run folder {}", p.run_dir.display()));
        Ok(Ended { code, run_dir: p.run_dir.clone() })
    };
    // A stop before or between the spawns: nothing more is started.
    let steps: [(&'static str, Option<&Vec<String>>, bool); 3] =
        [("env-server", Some(&p.env_server), true), ("learner", Some(&p.learner), true), ("attacker", p.attacker.as_ref(), false)];
    for (name, args, keyed) in steps {
        let Some(args) = args else { continue };
        if let Some(sig) = stop.received() {
            say(format!("[run] signal {sig} before the pipeline was up; stopping what started"));
            esc.poll(&mut kids, &say);
            return ended(&mut kids, &mut esc, 128 + sig);
        }
        let program = if name == "attacker" { p.attacker_bin.clone() } else { p.bin.join(name) };
        match spawn(name, &program, args, keyed.then_some(key.as_str()), &a.child_env, &mut group, out) {
            Ok(k) => kids.push(k),
            Err(e) => {
                for k in kids.iter_mut() {
                    k.signal(Signal::Int);
                }
                ended(&mut kids, &mut esc, 1)?;
                return Err(e);
            }
        }
    }
    drop(key);

    loop {
        // kids: 0 env-server, 1 learner, 2 attacker.
        esc.poll(&mut kids, &say);
        if !kids[1].alive() {
            let mut code = kids[1].code().unwrap_or(1);
            // A learner stopped before it had anything to save (still connecting) fails
            // without a summary; the run was interrupted: 128 + the signal, as for a stop
            // before it started. One that wrote its summary keeps its own exit code.
            if let (Some(sig), true) = (esc.stopped_by(), code != 0) {
                if !summary_since(&p.run_dir, launched) {
                    code = 128 + sig;
                }
            }
            // The learner told the env-server to stop; the env-server tells the attacker so.
            let t = Instant::now();
            while kids.iter_mut().any(Kid::alive) && t.elapsed() < AFTER_LEARNER {
                esc.poll(&mut kids, &say);
                std::thread::sleep(POLL);
            }
            return ended(&mut kids, &mut esc, code);
        }
        if !kids[0].alive() {
            let code = kids[0].code().unwrap_or(1);
            if code != 0 {
                say(format!("[run] env-server failed (exit {code}); stopping the learner"));
                kids[1].signal(Signal::Term);
                return ended(&mut kids, &mut esc, code);
            }
        }
        if kids.len() > 2 && !kids[2].alive() && esc.handled == 0 {
            let code = kids[2].code().unwrap_or(1);
            if code != 0 {
                // An attacked run whose attacker failed is not the experiment that was asked for.
                say(format!("[run] attacker failed (exit {code}); stopping the run"));
                kids[1].signal(Signal::Int);
                return ended(&mut kids, &mut esc, code);
            }
        }
        std::thread::sleep(POLL);
    }
}

/// Once every process has stopped and written its channel file for the last time, the
/// summary's channel totals take them all (the learner wrote it before the others stopped).
fn complete_channel_summary(run_dir: &Path, launched: std::time::SystemTime) {
    if !summary_since(run_dir, launched) {
        return;
    }
    let Ok(mut s) = common::records::Summary::read(run_dir) else { return };
    if s.channel.hops.is_empty() {
        return;
    }
    s.channel.hops = common::telemetry::totals(run_dir);
    let _ = common::records::write_json(&run_dir.join(common::records::SUMMARY_FILE), &s);
}

/// Whether the run folder holds a summary written since `t`.
fn summary_since(run_dir: &Path, t: std::time::SystemTime) -> bool {
    std::fs::metadata(run_dir.join(common::records::SUMMARY_FILE)).and_then(|m| m.modified()).is_ok_and(|m| m >= t)
}

/// How the stop signals reach the children: the first as SIGINT (the learner stops at a
/// tick boundary and saves, the attacker detaches), the second as SIGTERM, a third as
/// SIGKILL; and SIGKILL to whatever is alive `grace` after the first.
struct Escalation<'a> {
    stop: &'a StopSignals,
    /// Stop signals forwarded so far.
    handled: usize,
    /// When the first was.
    since: Option<Instant>,
    /// Whether the grace ran out (SIGKILL sent).
    killed: bool,
    grace: Duration,
}

impl Escalation<'_> {
    /// The signal that stopped the run, once one was forwarded.
    fn stopped_by(&self) -> Option<i32> {
        (self.handled > 0).then(|| self.stop.received()).flatten()
    }

    fn poll(&mut self, kids: &mut [Kid], say: &dyn Fn(String)) {
        let n = self.stop.count();
        if n > self.handled {
            if self.handled == 0 {
                say(format!("[run] signal {}: stopping the run (the learner and a learned attacker save before they exit)", self.stop.received().unwrap_or(0)));
                self.since = Some(Instant::now());
            }
            let sig = match n {
                1 => Signal::Int,
                2 => Signal::Term,
                _ => Signal::Kill,
            };
            kids.iter_mut().for_each(|k| k.signal(sig));
            self.handled = n;
        }
        if !self.killed && self.since.is_some_and(|t| t.elapsed() > self.grace) {
            say(format!("[run] still running {:?} after the stop: SIGKILL", self.grace));
            kids.iter_mut().for_each(|k| k.signal(Signal::Kill));
            self.killed = true;
        }
    }
}

/// Waits for every child (the env-server and an attacker get SIGTERM after a moment, a
/// stop signal escalates as ever, SIGKILL past the grace); then frees what a killed child
/// left in shared memory.
fn finish(kids: &mut [Kid], esc: &mut Escalation, run_id: &str, say: &dyn Fn(String)) {
    let t = Instant::now();
    let mut asked = false;
    while kids.iter_mut().any(Kid::alive) {
        esc.poll(kids, say);
        if !asked && t.elapsed() > AFTER_LEARNER.min(esc.grace) {
            for k in kids.iter_mut().filter(|k| k.name != "learner") {
                k.signal(Signal::Term);
            }
            asked = true;
        }
        if t.elapsed() > esc.grace {
            kids.iter_mut().for_each(|k| k.signal(Signal::Kill));
        }
        std::thread::sleep(POLL);
    }
    if kids.iter().any(|k| k.status.is_some_and(|s| s.signal().is_some())) {
        match common::channels::cleanup_stale(run_id) {
            Ok(0) => {}
            Ok(n) => say(format!("[run] removed {n} service(s) a killed process left half made")),
            Err(e) => say(format!("[run] cleaning what the killed processes left: {e:#}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_learned_attacker_takes_one_of_the_learners_threads_where_cores_are_few() {
        assert_eq!(threads_beside(2, 2), 1, "two cores: one for the attacker");
        assert_eq!(threads_beside(2, 3), 2);
        assert_eq!(threads_beside(2, 16), 2);
        assert_eq!(threads_beside(1, 2), 1);
        assert_eq!(threads_beside(2, 1), 1, "never below one");
        let flags = |f: &[&str]| f.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        // Only for the strategies that train networks, and never over the user's own flag.
        for attack in [None, Some("random"), Some("rule"), Some("fixed-delay")] {
            assert_eq!(learner_threads_beside(attack, EnvKind::Pong, &[]), None, "{attack:?}");
        }
        for given in [flags(&["--threads", "2"]), flags(&["--no-progress", "--threads=2"])] {
            assert_eq!(learner_threads_beside(Some("delay-dqn"), EnvKind::Pong, &given), None, "{given:?}");
        }
        // Catch's learner has one thread already.
        assert_eq!(learner_threads_beside(Some("delay-dqn"), EnvKind::Catch, &[]), None);
        // Pong's two threads: one on two cores beside any learned strategy, both on more.
        for attack in ["delay-dqn", "shift-dqn"] {
            assert_eq!(learner_threads_on(Some(attack), EnvKind::Pong, &[], 2), Some(1), "{attack}");
            assert_eq!(learner_threads_on(Some(attack), EnvKind::Pong, &[], 16), None, "{attack}");
        }
    }
}
