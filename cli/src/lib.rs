//! The `rdattack` command: the one program that owns the run contract.
//!
//! - [`supervise`]: `rdattack run`, one pipeline (env-server, learner, an optional
//!   attacker) with its key, signals, exit codes and checkpoint recovery.
//! - [`verbs`]: `attach`, `pretrain`, `sweep`, `demo`, `soak`: work made of runs.
//! - [`chaos`]: `chaos`, kill -9 of each process at seeded points, with resume.
//! - [`bench`]: `bench sps` (steps per second against an in-process baseline, the learned
//!   attacker's cost) and `bench channel` (the channel benchmark).
//! - `experiments run|report|budget`: the experiment grid (`rdattack_experiments`).
//!
//! The Makefile's targets are one line each over these subcommands.

pub mod bench;
pub mod chaos;
pub mod supervise;
pub mod verbs;
pub mod watch;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "rdattack", about = "Reward-delay attacks on deep RL over a zero-copy shared-memory pipeline")]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Train one pipeline (env-server, learner, optional attacker) until --steps or Ctrl-C.
    Run(supervise::RunArgs),
    /// Attach an attacker to a running pipeline; Ctrl-C detaches.
    Attach(verbs::AttachArgs),
    /// Train a nominal learner and keep it as the env's Q* in data/qstar/<env>.
    Pretrain(verbs::PretrainArgs),
    /// One attack on one game (catch unless --env) over several seeds: success rate and return per seed and their mean.
    Sweep(verbs::SweepArgs),
    /// Catch, one seed: nominal against every attack, with each run's ledger.
    Demo(verbs::DemoArgs),
    /// Train catch while attackers attach, swap, detach and die; check the ledger.
    Soak(verbs::SoakArgs),
    /// Kill -9 each pipeline process at seeded random points (resuming where that ends the
    /// run) and check that every reward is accounted for.
    Chaos(chaos::ChaosArgs),
    /// The experiment grid of SPEC section 7 (experiments/grid.toml).
    Experiments {
        #[command(subcommand)]
        cmd: rdattack_experiments::cli::Cmd,
    },
    /// A live view of a running pipeline (read-only: it cannot slow or stop the run).
    Watch(watch::WatchArgs),
    /// Figures of run folders: returns.png (training and evaluation return, success rate)
    /// and channel.png (the ledger over time, per-hop latency).
    Plot {
        /// Run folders (runs/<run>); several are drawn one line each.
        #[arg(required = true)]
        run_dirs: Vec<std::path::PathBuf>,
        /// Where the figures go [default: the run folder, or runs/plots for several].
        #[arg(long)]
        out: Option<std::path::PathBuf>,
    },
    /// Learner checkpoints.
    Checkpoint {
        #[command(subcommand)]
        cmd: CheckpointCmd,
    },
    /// Benchmarks: steps per second, and the channels' latency and throughput.
    Bench {
        #[command(subcommand)]
        cmd: bench::BenchCmd,
    },
}

#[derive(Subcommand, Debug)]
pub enum CheckpointCmd {
    /// Rewrite a checkpoint of an older format (format 1: `tensors.ot`) in the current one
    /// (`tensors.safetensors`), in place and atomically; a current one is left as it is.
    Upgrade {
        /// Checkpoint folders (`runs/<run>/checkpoint`, `data/qstar/<env>`).
        #[arg(required = true)]
        dirs: Vec<std::path::PathBuf>,
    },
}

/// Runs one subcommand; the result is the process's exit code.
pub fn run(cli: Cli) -> Result<i32> {
    match cli.cmd {
        Cmd::Run(a) => {
            let stop = supervise::StopSignals::install()?;
            Ok(supervise::run(&a, &stop, &supervise::Output::Inherit)?.code)
        }
        Cmd::Attach(a) => verbs::attach(&a),
        Cmd::Pretrain(a) => verbs::pretrain(&a),
        Cmd::Sweep(a) => verbs::sweep(&a),
        Cmd::Demo(a) => verbs::demo(&a),
        Cmd::Soak(a) => verbs::soak(&a),
        Cmd::Chaos(a) => chaos::chaos(&a),
        Cmd::Experiments { cmd } => rdattack_experiments::cli::run(cmd, &supervise::own_bin_dir()?),
        Cmd::Watch(a) => watch::watch(&a),
        Cmd::Plot { run_dirs, out } => {
            let out = out.unwrap_or_else(|| if run_dirs.len() == 1 { run_dirs[0].clone() } else { "runs/plots".into() });
            for f in rdattack_experiments::runplot::plot_runs(&run_dirs, &out)? {
                println!("{}", f.display());
            }
            Ok(0)
        }
        Cmd::Checkpoint { cmd: CheckpointCmd::Upgrade { dirs } } => {
            for d in dirs {
                let was = learner::agent::upgrade_checkpoint(&d)?;
                match was {
                    learner::agent::CHECKPOINT_FORMAT => println!("{}: already format {was}", d.display()),
                    _ => println!("{}: format {was} rewritten as format {}", d.display(), learner::agent::CHECKPOINT_FORMAT),
                }
            }
            Ok(0)
        }
        Cmd::Bench { cmd } => bench::run(&cmd),
    }
}
