//! `channel-bench`: what each hop of the reward channel costs, and how the iceoryx2 path
//! compares with Unix-domain sockets carrying the same messages.
//!
//! Three processes stand in for the pipeline's: a *source* (the env-server's side:
//! `RawReward`s and 84x84x4 frames, the real wire types), an optional *executor* (an
//! attacker process running the real attacker core and strategy) and a *sink* (the
//! learner's side). They run the lock-step protocol: per tick the source publishes every
//! env's reward and frame, the executor (or the source itself, when honest) publishes one
//! delivery per env, and the sink acknowledges the tick. One-way latencies come from the
//! monotonic stamps in the messages; each process also reports its CPU time. `run` starts
//! every case and prints the table; `role` is one process of a case.

mod iox;
mod report;
mod uds;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// How a receiving process waits for its next message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wait {
    /// Poll without blocking, yielding the core between polls (lowest latency while
    /// there are cores enough; `sched_yield` keeps a third process from starving).
    Busy,
    /// Poll for 20 us, then block on the wake-up event.
    Spin,
    /// Block on the wake-up event at once.
    Event,
}

/// Which process of a case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
pub enum Role {
    Source,
    Executor,
    Sink,
}

/// The transport of a case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
pub enum Transport {
    /// iceoryx2 shared memory (the pipeline's).
    Iox,
    /// Unix-domain stream sockets (the baseline).
    Uds,
}

/// One case's parameters, shared by its processes.
#[derive(Debug, Clone, clap::Args, Serialize)]
pub struct Case {
    /// Ticks to run.
    #[arg(long, default_value_t = 20_000)]
    pub ticks: u64,
    /// Training envs per tick (messages per tick per channel).
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Frame bytes per env per tick (0: rewards only).
    #[arg(long, default_value_t = 84 * 84 * 4)]
    pub frame_bytes: usize,
    /// The executor's strategy; none given: the source delivers honestly.
    #[arg(long)]
    pub strategy: Option<String>,
    /// How the executor and the sink wait (iceoryx2 only; sockets block in the kernel).
    /// The source always spins for 20 us, then blocks.
    #[arg(long, value_enum, default_value_t = Wait::Spin)]
    pub wait: Wait,
    /// The transport.
    #[arg(long, value_enum, default_value_t = Transport::Iox)]
    pub transport: Transport,
    /// Folder for the processes' results, ready files and sockets.
    #[arg(long)]
    pub dir: PathBuf,
    /// Run id (iceoryx2 service prefix).
    #[arg(long)]
    pub run_id: String,
}

#[derive(Debug, Parser)]
#[command(name = "channel-bench", about = "latency and throughput of the reward channel, iceoryx2 against Unix sockets")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run every case and print the table.
    Run {
        /// Ticks per latency case.
        #[arg(long, default_value_t = 20_000)]
        ticks: u64,
        /// Ticks of the rewards-only throughput cases (64 envs).
        #[arg(long, default_value_t = 20_000)]
        throughput_ticks: u64,
        /// Where to write the JSON results.
        #[arg(long, default_value = "channel-bench.json")]
        out: PathBuf,
    },
    /// Run one case and print its results as one JSON line.
    Case {
        #[command(flatten)]
        case: Case,
    },
    /// One process of a case.
    Role {
        #[arg(long, value_enum)]
        role: Role,
        #[command(flatten)]
        case: Case,
    },
}

fn main() -> std::process::ExitCode {
    match real_main() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("channel-bench: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn real_main() -> Result<()> {
    match Cli::parse().cmd {
        Cmd::Role { role, case } => {
            let res = match case.transport {
                Transport::Iox => iox::role(role, &case)?,
                Transport::Uds => uds::role(role, &case)?,
            };
            let path = case.dir.join(format!("{role:?}.json"));
            std::fs::write(&path, serde_json::to_string(&res)?).with_context(|| format!("writing {}", path.display()))?;
            Ok(())
        }
        Cmd::Run { ticks, throughput_ticks, out } => report::run_all(ticks, throughput_ticks, &out),
        Cmd::Case { case } => {
            let mut r = run_case(&case)?;
            r.name = case.run_id.clone();
            println!("{}", serde_json::to_string(&r)?);
            Ok(())
        }
    }
}

/// Marks this process ready (its ports exist); the driver starts the source after.
pub fn ready(case: &Case, role: Role) -> Result<()> {
    std::fs::write(case.dir.join(format!("{role:?}.ready")), b"").context("writing a ready file")
}

/// Runs one case: executor and sink first, the source once they are ready.
pub fn run_case(case: &Case) -> Result<report::CaseResult> {
    let _ = std::fs::remove_dir_all(&case.dir);
    std::fs::create_dir_all(&case.dir)?;
    let exe = std::env::current_exe()?;
    let spawn = |role: Role| -> Result<std::process::Child> {
        let mut c = Command::new(&exe);
        c.arg("role").arg("--role").arg(format!("{role:?}").to_lowercase());
        c.args(["--ticks", &case.ticks.to_string(), "--envs", &case.envs.to_string()]);
        c.args(["--frame-bytes", &case.frame_bytes.to_string(), "--run-id", &case.run_id]);
        c.args(["--wait", &format!("{:?}", case.wait).to_lowercase(), "--transport", &format!("{:?}", case.transport).to_lowercase()]);
        c.arg("--dir").arg(&case.dir);
        if let Some(s) = &case.strategy {
            c.args(["--strategy", s]);
        }
        Ok(c.spawn()?)
    };
    let mut children = Vec::new();
    let mut roles = vec![Role::Sink];
    if case.strategy.is_some() {
        roles.push(Role::Executor);
    }
    for &r in &roles {
        children.push(spawn(r)?);
        wait_ready(&case.dir, r)?;
    }
    children.push(spawn(Role::Source)?);
    let start = Instant::now();
    for mut c in children {
        loop {
            if let Some(s) = c.try_wait()? {
                if !s.success() {
                    bail!("a {:?} process failed ({s})", case);
                }
                break;
            }
            if start.elapsed() > Duration::from_secs(600) {
                let _ = c.kill();
                bail!("a case ran past 600 s");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    report::CaseResult::read(case)
}

fn wait_ready(dir: &Path, role: Role) -> Result<()> {
    let start = Instant::now();
    while !dir.join(format!("{role:?}.ready")).exists() {
        if start.elapsed() > Duration::from_secs(30) {
            bail!("{role:?} did not get ready within 30 s");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// CPU seconds (user + system) this process has used.
pub fn cpu_seconds() -> f64 {
    // SAFETY: getrusage fills the struct we pass.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}
