//! The experiment grid: runs (one learner configuration each, repeated over seeds) and the
//! experiments that draw them, read from a TOML file (`experiments/grid.toml`) and checked
//! before anything starts.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use anyhow::{bail, Context, Result};
use attacker::strategy;
use serde::{Deserialize, Serialize};

/// Steps per run and default seed count for one env (or `smoke`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    pub steps: u64,
    pub seeds: u64,
    /// Steps of the nominal run that `make pretrain` keeps as the env's Q*.
    pub pretrain_steps: u64,
    /// Learner flags every run of this budget gets first (a run's own come after them).
    #[serde(default)]
    pub learner_flags: Vec<String>,
    /// The first of the budget's seeds (`first_seed .. first_seed + seeds`): 11 for the
    /// reporting seeds no tuning has seen (SPEC section 7; tuning uses 1-3).
    #[serde(default = "one")]
    pub first_seed: u64,
    /// A difference in evaluation return within this is negligible (success rates: 0.05).
    #[serde(default)]
    pub negligible_return: f64,
    /// Paired seeds a verdict needs (SPEC section 7: at least 10 on the small games).
    #[serde(default = "ten")]
    pub verdict_seeds: usize,
    /// What one run of this budget asks of a Slurm cluster (`experiments run --on slurm`).
    #[serde(default)]
    pub slurm: Slurm,
}

/// The resources of one Slurm array task (one seeded run): `[budget.<name>.slurm]`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Slurm {
    /// `--partition` (empty: the cluster's default partition).
    pub partition: String,
    /// `--cpus-per-task`: the pipeline's three processes share them.
    pub cpus: u32,
    /// `--mem`, e.g. `8G`.
    pub memory: String,
    /// `--time`, Slurm's format (`MM`, `HH:MM:SS`, `D-HH:MM:SS`). A run stopped at its
    /// time limit resumes from its checkpoint when resubmitted.
    pub time: String,
    /// GPUs per task (`--gres=gpu:N`; 0: none).
    pub gpus: u32,
    /// More sbatch options, passed as they are (`--account=x`, `--qos=y`).
    pub extra: Vec<String>,
    /// How often a task that failed or was cancelled is submitted again (one that reached
    /// its time limit after progress is always submitted again: it resumes from there).
    pub retries: u32,
}

impl Default for Slurm {
    fn default() -> Slurm {
        Slurm {
            partition: String::new(),
            cpus: 2,
            memory: "4G".into(),
            time: "02:00:00".into(),
            gpus: 0,
            extra: Vec::new(),
            retries: 2,
        }
    }
}

fn one() -> u64 {
    1
}

fn ten() -> usize {
    10
}

/// A difference in success rate within this is negligible (5 percentage points).
pub const NEGLIGIBLE_SUCCESS: f64 = 0.05;

/// One learner configuration, run once per seed.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub name: String,
    pub label: String,
    #[serde(default)]
    pub attack: Option<String>,
    #[serde(default)]
    pub goal: Option<String>,
    #[serde(default)]
    pub attack_flags: Vec<String>,
    #[serde(default = "default_mitigation")]
    pub mitigation: String,
    #[serde(default)]
    pub learner_flags: Vec<String>,
    /// More env-server flags (`--tick-rate`, say). Left out of the run's marker when empty,
    /// so the markers of runs from before the field still match.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub env_flags: Vec<String>,
    #[serde(default)]
    pub pretrained: bool,
}

fn default_mitigation() -> String {
    "none".into()
}

impl RunSpec {
    /// Whether the run needs the env's Q* (pretrained start, target states of `rule` and
    /// of the targeted attackers).
    pub fn needs_q_star(&self) -> bool {
        let goal = match self.goal.as_deref() {
            Some("targeted") => Some(strategy::Goal::Targeted),
            Some(_) => Some(strategy::Goal::Untargeted),
            None => None,
        };
        self.pretrained
            || self.attack.as_deref().and_then(|a| strategy::lookup(a).ok()).is_some_and(|e| e.needs_q_star_for(goal))
    }

    /// Delay bound as the attacker will use it (its default is 8).
    pub fn delta(&self) -> u64 {
        flag_value(&self.attack_flags, "--delta").and_then(|v| v.parse().ok()).unwrap_or(8)
    }
}

fn flag_value<'a>(flags: &'a [String], name: &str) -> Option<&'a str> {
    flags.iter().position(|f| f == name).and_then(|i| flags.get(i + 1)).map(String::as_str)
}

/// What a panel plots.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Mean evaluation return (honest rewards).
    Return,
    /// Targeted success rate (paper eq. 7).
    Success,
}

impl Metric {
    pub fn name(self) -> &'static str {
        match self {
            Metric::Return => "return",
            Metric::Success => "success",
        }
    }

    pub fn axis(self) -> &'static str {
        match self {
            Metric::Return => "evaluation return",
            Metric::Success => "success rate",
        }
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Panel {
    pub title: String,
    pub metric: Metric,
    pub runs: Vec<String>,
}

/// One paired comparison that settles (part of) a finding of the paper: the final metric
/// of `attack` minus that of `baseline`, seed by seed.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Compare {
    /// The finding in a few words (a row of the results index).
    pub claim: String,
    pub attack: String,
    pub baseline: String,
    pub metric: Metric,
    /// The direction the paper reports.
    pub direction: crate::stats::Direction,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub id: u32,
    pub title: String,
    pub finding: String,
    #[serde(rename = "panel")]
    pub panels: Vec<Panel>,
    #[serde(rename = "compare", default)]
    pub compares: Vec<Compare>,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    pub budget: BTreeMap<String, Budget>,
    #[serde(rename = "run")]
    pub runs: Vec<RunSpec>,
    #[serde(rename = "experiment")]
    pub experiments: Vec<Experiment>,
}

/// The envs rdattack runs (the env-server's `--env`).
pub fn envs() -> Vec<&'static str> {
    use clap::ValueEnum;
    common::config::EnvKind::value_variants().iter().map(|e| e.name()).collect()
}
const MITIGATIONS: [&str; 3] = ["none", "order", "align"];

impl Grid {
    pub fn load(path: &Path) -> Result<Grid> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the grid {}", path.display()))?;
        Grid::parse(&text).with_context(|| format!("in the grid {}", path.display()))
    }

    pub fn parse(text: &str) -> Result<Grid> {
        let g: Grid = toml::from_str(text).context("the grid is not valid TOML of the expected shape")?;
        g.check()?;
        Ok(g)
    }

    fn check(&self) -> Result<()> {
        let mut names = BTreeSet::new();
        for r in &self.runs {
            if r.name.is_empty() || !r.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
                bail!("run name {:?}: use letters, digits, '-' and '_' only (it names a folder)", r.name);
            }
            if !names.insert(r.name.as_str()) {
                bail!("run {:?} is defined twice", r.name);
            }
            let entry = match &r.attack {
                Some(a) => Some(strategy::lookup(a).map_err(|e| anyhow::anyhow!("run {:?}: {e}", r.name))?),
                None => None,
            };
            if let Some(g) = r.goal.as_deref() {
                let takes = entry.is_some_and(|e| e.takes_goal);
                if !takes || !matches!(g, "untargeted" | "targeted") {
                    let learned: Vec<&str> = strategy::REGISTRY.iter().filter(|e| e.takes_goal).map(|e| e.name).collect();
                    bail!("run {:?}: goal {:?} needs attack {} and is untargeted or targeted", r.name, g, learned.join(" or "));
                }
            }
            if !MITIGATIONS.contains(&r.mitigation.as_str()) {
                bail!("run {:?}: unknown mitigation {:?} (one of none, order, align)", r.name, r.mitigation);
            }
            // Each list item reaches the process as one word of its command line.
            for f in r.attack_flags.iter().chain(&r.learner_flags).chain(&r.env_flags) {
                if f.chars().any(char::is_whitespace) || f.is_empty() {
                    bail!("run {:?}: flag {:?} is empty or holds whitespace; give each word as its own list item", r.name, f);
                }
            }
            if !r.attack_flags.is_empty() && r.attack.is_none() {
                bail!("run {:?} has attack_flags but no attack", r.name);
            }
        }
        let mut ids = BTreeSet::new();
        for e in &self.experiments {
            if !ids.insert(e.id) {
                bail!("experiment {} is defined twice", e.id);
            }
            if e.panels.is_empty() {
                bail!("experiment {} has no panel", e.id);
            }
            for c in &e.compares {
                for r in [&c.attack, &c.baseline] {
                    if !names.contains(r.as_str()) {
                        bail!("experiment {}, comparison {:?}: run {:?} is not defined", e.id, c.claim, r);
                    }
                }
            }
            for p in &e.panels {
                if p.runs.is_empty() {
                    bail!("experiment {}, panel {:?}: no runs", e.id, p.title);
                }
                for r in &p.runs {
                    if !names.contains(r.as_str()) {
                        bail!("experiment {}, panel {:?}: run {:?} is not defined", e.id, p.title, r);
                    }
                }
            }
        }
        for (k, b) in &self.budget {
            if k != "smoke" && !envs().contains(&k.as_str()) {
                bail!("budget for unknown env {:?}", k);
            }
            if b.steps == 0 || b.seeds == 0 {
                bail!("budget {:?}: steps and seeds must be positive", k);
            }
        }
        Ok(())
    }

    #[cfg(test)]
    pub fn run(&self, name: &str) -> &RunSpec {
        self.runs.iter().find(|r| r.name == name).expect("checked when the grid was loaded")
    }

    /// The chosen experiments (all when `only` is empty).
    pub fn select(&self, only: &[u32]) -> Result<Vec<&Experiment>> {
        for id in only {
            if !self.experiments.iter().any(|e| e.id == *id) {
                let known: Vec<String> = self.experiments.iter().map(|e| e.id.to_string()).collect();
                bail!("no experiment {id} in the grid (it has {})", known.join(", "));
            }
        }
        Ok(self.experiments.iter().filter(|e| only.is_empty() || only.contains(&e.id)).collect())
    }

    /// Every run the experiments need, each once, in the grid's order.
    pub fn runs_of(&self, exps: &[&Experiment]) -> Vec<&RunSpec> {
        let wanted: BTreeSet<&str> = exps
            .iter()
            .flat_map(|e| {
                e.panels
                    .iter()
                    .flat_map(|p| p.runs.iter().map(String::as_str))
                    .chain(e.compares.iter().flat_map(|c| [c.attack.as_str(), c.baseline.as_str()]))
            })
            .collect();
        self.runs.iter().filter(|r| wanted.contains(r.name.as_str())).collect()
    }

    pub fn budget(&self, key: &str) -> Result<&Budget> {
        self.budget.get(key).with_context(|| {
            format!(
                "the grid has no budget for {key:?} (it has {}); add a [budget.{key}] table",
                self.budget.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo_grid() -> Grid {
        Grid::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("grid.toml")).expect("the repo's grid loads")
    }

    #[test]
    fn the_repo_grid_holds_the_six_experiments_of_the_spec() {
        let g = repo_grid();
        let ids: Vec<u32> = g.experiments.iter().map(|e| e.id).collect();
        assert_eq!(ids, vec![1, 2, 3, 4, 5, 6]);
        let all = g.select(&[]).unwrap();
        let runs = g.runs_of(&all);
        assert_eq!(runs.len(), g.runs.len(), "every run of the grid is drawn by some experiment");
        // Experiment 2 compares delta 8 and 16.
        assert_eq!(g.run("random-d16").delta(), 16);
        assert_eq!(g.run("random").delta(), 8);
        // Experiment 6 runs every mitigation.
        let mits: BTreeSet<&str> = g.runs.iter().map(|r| r.mitigation.as_str()).collect();
        assert_eq!(mits, BTreeSet::from(["none", "order", "align"]));
        for env in envs() {
            assert!(g.budget(env).is_ok(), "{env} has a budget");
        }
    }

    #[test]
    fn selecting_experiment_one_needs_its_runs_only() {
        let g = repo_grid();
        let e = g.select(&[1]).unwrap();
        let names: Vec<&str> = g.runs_of(&e).iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, vec!["nominal", "random", "fixed-delay", "delay-dqn", "random-nowait", "fixed-delay-nowait", "delay-dqn-nowait"]);
        // Each experiment of the repo's grid compares runs it defines, against its baseline.
        assert!(g.experiments.iter().all(|e| !e.compares.is_empty()));
        let catch = g.budget("catch").unwrap();
        assert_eq!((catch.first_seed, catch.seeds), (11, 10), "catch reports on seeds 11-20");
        assert!(g.select(&[9]).unwrap_err().to_string().contains("no experiment 9"));
    }

    #[test]
    fn a_comparison_of_an_undefined_run_is_refused() {
        let text = format!(
            "{}[[experiment.compare]]\nclaim = \"c\"\nattack = \"a\"\nbaseline = \"ghost\"\nmetric = \"return\"\ndirection = \"lower\"\n",
            with_run("[[run]]\nname = \"a\"\nlabel = \"a\"")
        );
        let e = Grid::parse(&text).unwrap_err();
        assert!(format!("{e:#}").contains("\"ghost\" is not defined"), "{e:#}");
        let bad = text.replace("direction = \"lower\"", "direction = \"down\"");
        assert!(Grid::parse(&bad).is_err());
    }

    fn with_run(extra: &str) -> String {
        format!(
            "[budget.catch]\nsteps = 10\nseeds = 1\npretrain_steps = 10\n{extra}\n\
             [[experiment]]\nid = 1\ntitle = \"t\"\nfinding = \"f\"\n[[experiment.panel]]\ntitle = \"p\"\nmetric = \"return\"\nruns = [\"a\"]\n"
        )
    }

    #[test]
    fn malformed_grids_are_refused_with_the_reason() {
        let ok = with_run("[[run]]\nname = \"a\"\nlabel = \"a\"\nattack = \"random\"");
        assert!(Grid::parse(&ok).is_ok());
        let cases = [
            ("[[run]]\nname = \"a\"\nlabel = \"a\"\nattack = \"randm\"", "unknown strategy"),
            ("[[run]]\nname = \"a\"\nlabel = \"a\"\ngoal = \"targeted\"", "goal"),
            ("[[run]]\nname = \"a\"\nlabel = \"a\"\nmitigation = \"hope\"", "unknown mitigation"),
            ("[[run]]\nname = \"a/b\"\nlabel = \"a\"", "letters"),
            ("[[run]]\nname = \"a\"\nlabel = \"a\"\n[[run]]\nname = \"a\"\nlabel = \"b\"", "twice"),
            ("[[run]]\nname = \"b\"\nlabel = \"b\"", "not defined"),
            ("[[run]]\nname = \"a\"\nlabel = \"a\"\nattack = \"random\"\nattack_flags = [\"--delta 16\"]", "whitespace"),
            ("[[run]]\nname = \"a\"\nlabel = \"a\"\ncolour = \"red\"", "expected shape"),
        ];
        for (run, why) in cases {
            let err = Grid::parse(&with_run(run)).unwrap_err();
            assert!(format!("{err:#}").contains(why), "{run:?}: {err:#} should say {why:?}");
        }
        assert!(Grid::parse("not toml [").is_err());
    }
}
