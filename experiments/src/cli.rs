//! `rdattack experiments run|report|budget`: the grid's subcommands.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Args, Subcommand};

use crate::grid::{self, Grid};
use crate::{report, runner};

#[derive(Args, Debug, Clone)]
pub struct Common {
    /// catch | minatar-breakout | pong | breakout
    #[arg(long)]
    env: String,
    /// Seeds: N (the budget's first seed and the N after it) or A-B [default: the budget's,
    /// e.g. 11-20 for catch; tune on 1-3].
    #[arg(long)]
    seeds: Option<String>,
    /// Which budget of the grid: steps per run and default seeds [default: the env's].
    #[arg(long)]
    budget: Option<String>,
    /// Learner steps per run [default: the budget's].
    #[arg(long)]
    steps: Option<u64>,
    /// Only these experiments (comma-separated ids) [default: all].
    #[arg(long, value_delimiter = ',')]
    only: Vec<u32>,
    /// Only these runs of the chosen experiments (comma-separated names), e.g. `nominal`.
    #[arg(long = "run", value_delimiter = ',')]
    run_names: Vec<String>,
    /// The grid file.
    #[arg(long, default_value = "experiments/grid.toml")]
    grid: PathBuf,
    /// Folder of the run folders [default: runs/experiments/<env> (<env>-<budget> for another budget)].
    #[arg(long)]
    runs: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Run every run the chosen experiments need that has not finished yet.
    Run {
        #[command(flatten)]
        common: Common,
        /// Runs at a time [default: the number of cores].
        #[arg(long)]
        jobs: Option<usize>,
        /// Folder holding the built rdattack, env-server, learner and attacker [default: rdattack's].
        #[arg(long)]
        bin: Option<PathBuf>,
        /// The env's Q* checkpoint [default: data/qstar/<env> when it exists].
        #[arg(long)]
        q_star: Option<PathBuf>,
        /// No progress view.
        #[arg(long)]
        no_progress: bool,
        /// Where the runs run: this machine (`--jobs` at a time), or a Slurm cluster (one job
        /// array; resources from the budget's `[budget.<name>.slurm]` table).
        #[arg(long, value_enum, default_value_t = On::Local)]
        on: On,
        /// With `--on slurm`: return once submitted (`experiments status` looks later).
        #[arg(long)]
        detach: bool,
    },
    /// The tasks of the last Slurm submission into the grid folder.
    Status {
        #[command(flatten)]
        common: Common,
    },
    /// One task of a Slurm job array (what `run --on slurm` submits).
    #[command(hide = true)]
    Task {
        #[arg(long)]
        plan: PathBuf,
        #[arg(long)]
        nonce: String,
        #[arg(long)]
        index: usize,
    },
    /// Draw the figures and write RESULTS.md from the finished runs.
    Report {
        #[command(flatten)]
        common: Common,
        /// Where the figures and RESULTS.md go [default: docs/results/<env>].
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Draw the TD-loss and Q-value curves of run folders side by side (one PNG), e.g.
    /// the same seed in fp32 and in bf16.
    Curves {
        /// LABEL=RUN_DIR, once per run.
        #[arg(long = "run", required = true)]
        runs: Vec<String>,
        /// The figure.
        #[arg(long)]
        out: PathBuf,
        /// Trailing mean over this many agent steps.
        #[arg(long, default_value_t = 10_000.0)]
        smooth_steps: f64,
    },
    /// Whether a run's learning has levelled off by its budget (SPEC section 7): the same run
    /// at budgets T and 2T (folders made by `run --run nominal --steps ... --runs DIR`), the
    /// final return at each, the paired difference of each budget against the next, and the
    /// curves; writes convergence.md and convergence.png into --out.
    Converge {
        #[arg(long)]
        env: String,
        /// STEPS=RUNS_DIR, once per budget, shortest first.
        #[arg(long = "at", required = true)]
        at: Vec<String>,
        /// The run compared at each budget.
        #[arg(long, default_value = "nominal")]
        run: String,
        /// Seeds (N or A-B) [default: the env budget's].
        #[arg(long)]
        seeds: Option<String>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "experiments/grid.toml")]
        grid: PathBuf,
    },
    /// Carry the chosen run folders to another machine (`--to DIR`: their records, logs and,
    /// for unfinished runs, newest checkpoints and attackers' saved states, with a manifest
    /// of SHA-256s), or take
    /// a carried folder back into the grid folder (`--from DIR`), where `run` goes on from
    /// the checkpoints.
    Carry {
        #[command(flatten)]
        common: Common,
        /// Write the carried folder here (it replaces what was there).
        #[arg(long, conflicts_with = "from", required_unless_present = "from")]
        to: Option<PathBuf>,
        /// Take the runs of this carried folder back; a run folder already here is kept.
        #[arg(long)]
        from: Option<PathBuf>,
    },
    /// Write docs/results/RESULTS.md: the findings table over every env's results page.
    Index {
        /// The folder of the env pages.
        #[arg(long, default_value = "docs/results")]
        results: PathBuf,
        #[arg(long, default_value = "experiments/grid.toml")]
        grid: PathBuf,
    },
    /// Print one figure of a budget (for the Makefile): steps, seeds or pretrain_steps.
    Budget {
        #[arg(long)]
        env: String,
        #[arg(long)]
        budget: Option<String>,
        #[arg(long, default_value = "experiments/grid.toml")]
        grid: PathBuf,
        field: String,
    },
}

/// Where `experiments run` runs the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum On {
    Local,
    Slurm,
}

struct Resolved {
    grid: Grid,
    budget_key: String,
    budget_flags: Vec<String>,
    steps: u64,
    seeds: Vec<u64>,
    runs: PathBuf,
    budget: grid::Budget,
}

fn check_env(env: &str) -> Result<()> {
    if !grid::envs().contains(&env) {
        bail!("unknown env {env:?}: one of {}", grid::envs().join(", "));
    }
    Ok(())
}

fn resolve(c: &Common) -> Result<Resolved> {
    check_env(&c.env)?;
    let grid = Grid::load(&c.grid)?;
    let budget_key = c.budget.clone().unwrap_or_else(|| c.env.clone());
    let b = grid.budget(&budget_key)?.clone();
    let steps = c.steps.unwrap_or(b.steps);
    let seeds = match &c.seeds {
        Some(s) => parse_seeds(s, b.first_seed)?,
        None => (b.first_seed..b.first_seed + b.seeds).collect(),
    };
    if steps == 0 {
        bail!("--steps must be positive");
    }
    let runs = c.runs.clone().unwrap_or_else(|| {
        if budget_key == c.env {
            PathBuf::from(format!("runs/experiments/{}", c.env))
        } else {
            PathBuf::from(format!("runs/experiments/{}-{}", c.env, budget_key))
        }
    });
    Ok(Resolved { grid, budget_key, budget_flags: b.learner_flags.clone(), steps, seeds, runs, budget: b })
}

/// The runs called `names` among `specs` (all of them when `names` is empty).
fn named<'a>(specs: Vec<&'a grid::RunSpec>, names: &[String]) -> Result<Vec<&'a grid::RunSpec>> {
    if let Some(n) = names.iter().find(|n| !specs.iter().any(|s| &s.name == *n)) {
        bail!("--run {n:?}: not a run of the chosen experiments");
    }
    Ok(specs.into_iter().filter(|s| names.is_empty() || names.contains(&s.name)).collect())
}

/// `--seeds`: `N` (N seeds from `first`) or `A-B` (A to B).
pub fn parse_seeds(s: &str, first: u64) -> Result<Vec<u64>> {
    let bad = || anyhow::anyhow!("--seeds {s:?}: give a count (10) or a range (11-20)");
    let seeds: Vec<u64> = match s.split_once('-') {
        Some((a, b)) => {
            let (a, b): (u64, u64) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
            (a..=b).collect()
        }
        None => {
            let n: u64 = s.trim().parse().map_err(|_| bad())?;
            (first..first + n).collect()
        }
    };
    if seeds.is_empty() {
        return Err(bad());
    }
    Ok(seeds)
}

/// Prints how a grid call ended (`label`: the env, and where it ran); its exit code: 0 when
/// every run asked for finished.
fn ended(label: &str, o: &runner::Outcome) -> i32 {
    eprintln!(
        "[experiments] {label}: {} finished now, {} finished before, {} failed{}",
        o.finished,
        o.skipped,
        o.failed.len(),
        if o.interrupted { "; interrupted: run the same command again to go on" } else { "" }
    );
    for f in &o.failed {
        eprintln!("[experiments] failed: {f}");
    }
    if o.failed.is_empty() && !o.interrupted {
        0
    } else {
        1
    }
}

/// Runs one subcommand; `own_bin` is the folder of the `rdattack` binary running it. The
/// result is the exit code: 0 when everything asked for finished.
pub fn run(cmd: Cmd, own_bin: &Path) -> Result<i32> {
    let repo = std::env::current_dir()?;
    match cmd {
        Cmd::Budget { env, budget, grid, field } => {
            check_env(&env)?;
            let g = Grid::load(&grid)?;
            let b = g.budget(budget.as_deref().unwrap_or(&env))?;
            let v = match field.as_str() {
                "steps" => b.steps,
                "seeds" => b.seeds,
                "pretrain_steps" => b.pretrain_steps,
                f => bail!("unknown budget field {f:?}: steps, seeds or pretrain_steps"),
            };
            println!("{v}");
            Ok(0)
        }
        Cmd::Task { plan, nonce, index } => crate::slurm::task(&plan, &nonce, index),
        Cmd::Status { common } => {
            let r = resolve(&common)?;
            crate::slurm::status(&repo.join(&r.runs))
        }
        Cmd::Run { common, jobs, bin, q_star, no_progress, on, detach } => {
            if detach && on == On::Local {
                bail!("--detach is for --on slurm: a local grid runs while this command runs");
            }
            let r = resolve(&common)?;
            let exps = r.grid.select(&common.only)?;
            let specs = named(r.grid.runs_of(&exps), &common.run_names)?;
            let q_star = match q_star {
                Some(q) if q.join("state.json").is_file() => Some(q),
                Some(q) => bail!("--q-star {}: not a checkpoint folder (no state.json)", q.display()),
                None => {
                    let env: common::config::EnvKind =
                        clap::ValueEnum::from_str(&common.env, false).map_err(|e| anyhow::anyhow!("--env: {e}"))?;
                    env.existing_q_star().map(|d| repo.join(d))
                }
            };
            let plan = runner::Plan {
                env: common.env.clone(),
                steps: r.steps,
                learner_flags: r.budget_flags.clone(),
                seeds: r.seeds.clone(),
                out: repo.join(&r.runs),
                repo: repo.clone(),
                bin: bin.map_or_else(|| own_bin.to_path_buf(), |b| repo.join(b)),
                q_star,
                jobs: jobs.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
                progress: !no_progress,
            };
            match on {
                On::Slurm => match crate::slurm::run_grid(&plan, &specs, &r.budget.slurm, detach)? {
                    Some(o) => Ok(ended(&format!("{} on slurm", common.env), &o)),
                    None => Ok(0),
                },
                On::Local => Ok(ended(&common.env, &runner::run_grid(&plan, &specs)?)),
            }
        }
        Cmd::Converge { env, at, run, seeds, out, grid } => {
            check_env(&env)?;
            let g = Grid::load(&grid)?;
            let b = g.budget(&env)?;
            let seeds = match &seeds {
                Some(s) => parse_seeds(s, b.first_seed)?,
                None => (b.first_seed..b.first_seed + b.seeds).collect(),
            };
            let spec = g.runs.iter().find(|r| r.name == run).ok_or_else(|| anyhow::anyhow!("--run {run:?}: not a run of the grid"))?;
            let mut budgets = Vec::new();
            for a in &at {
                let Some((steps, dir)) = a.split_once('=') else { bail!("--at {a:?}: give STEPS=RUNS_DIR") };
                let steps: u64 = steps.parse().map_err(|_| anyhow::anyhow!("--at {a:?}: STEPS is a number"))?;
                let r = report::load(Path::new(dir), &[spec], &seeds)?.remove(0);
                budgets.push((steps, dir.to_string(), r));
            }
            for f in report::write_convergence(&env, &budgets, b.negligible_return, &out)? {
                println!("{}", f.display());
            }
            Ok(0)
        }
        Cmd::Carry { common, to, from } => {
            let r = resolve(&common)?;
            let runs = repo.join(&r.runs);
            let origin = crate::carry::Origin { env: common.env.clone(), budget: r.budget_key.clone(), steps: r.steps };
            let carried = match (to, from) {
                (Some(to), _) => {
                    let exps = r.grid.select(&common.only)?;
                    let specs = named(r.grid.runs_of(&exps), &common.run_names)?;
                    let folders: Vec<String> = specs
                        .iter()
                        .flat_map(|s| r.seeds.iter().map(move |&seed| runner::run_folder(Path::new(""), &s.name, seed).display().to_string()))
                        .collect();
                    crate::carry::carry_out(&runs, &folders, &repo.join(to), &origin, &runner::commit(&repo), &runner::machine())?
                }
                (None, Some(from)) => {
                    std::fs::create_dir_all(&runs)?;
                    crate::carry::carry_in(&repo.join(from), &runs, &origin)?
                }
                (None, None) => unreachable!("clap requires --to or --from"),
            };
            for l in carried.lines {
                println!("{l}");
            }
            if !carried.kept_behind.is_empty() {
                eprintln!(
                    "error: {} kept folder(s) are behind their carried runs; nothing in them was changed. To take the carried runs, move these folders and their .log files out of {} and carry again: {}",
                    carried.kept_behind.len(),
                    runs.display(),
                    carried.kept_behind.join(" ")
                );
                return Ok(1);
            }
            Ok(0)
        }
        Cmd::Index { results, grid } => {
            let path = report::write_index(&results, &Grid::load(&grid)?)?;
            println!("{}", path.display());
            Ok(0)
        }
        Cmd::Curves { runs, out, smooth_steps } => {
            let mut labelled = Vec::new();
            for r in &runs {
                let Some((label, dir)) = r.split_once('=') else { bail!("--run {r:?}: give LABEL=RUN_DIR") };
                labelled.push((label.to_string(), PathBuf::from(dir)));
            }
            report::train_curves(&labelled, smooth_steps, &out)?;
            println!("{}", out.display());
            Ok(0)
        }
        Cmd::Report { common, out } => {
            let r = resolve(&common)?;
            let exps = r.grid.select(&common.only)?;
            let specs = named(r.grid.runs_of(&exps), &common.run_names)?;
            let results = report::load(&r.runs, &specs, &r.seeds)?;
            let out = out.unwrap_or_else(|| PathBuf::from(format!("docs/results/{}", common.env)));
            let mut command = format!("rdattack experiments report --env {}", common.env);
            if r.budget_key != common.env {
                command.push_str(&format!(" --budget {}", r.budget_key));
            }
            command.push_str(&format!(" --seeds {}-{}", r.seeds[0], r.seeds[r.seeds.len() - 1]));
            if !common.only.is_empty() {
                let ids: Vec<String> = common.only.iter().map(u32::to_string).collect();
                command.push_str(&format!(" --only {}", ids.join(",")));
            }
            let input = report::ReportInput {
                env: &common.env,
                experiments: exps,
                results,
                runs_dir: r.runs.clone(),
                out,
                command,
                negligible_return: r.budget.negligible_return,
                verdict_seeds: r.budget.verdict_seeds,
            };
            for f in report::write(&input)? {
                println!("{}", f.display());
            }
            Ok(0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::parse_seeds;

    #[test]
    fn seeds_are_a_count_from_the_budgets_first_or_a_range() {
        assert_eq!(parse_seeds("10", 11).unwrap(), (11..=20).collect::<Vec<_>>());
        assert_eq!(parse_seeds("1-3", 11).unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_seeds("2", 1).unwrap(), vec![1, 2]);
        for bad in ["x", "3-1", "0", "1-", "-2"] {
            assert!(parse_seeds(bad, 1).unwrap_err().to_string().contains("11-20"), "{bad}");
        }
    }
}
