//! Turns finished run folders into the experiments' figures (PNG) and `RESULTS.md`.
//!
//! Curves: the metric of every evaluation against the training episodes finished before it,
//! smoothed per seed by a trailing mean over `window` episodes (a twentieth of the shortest
//! seed's episodes), then the mean over seeds with a band from the lowest to the highest seed.
//! Tables: "final" is the mean over the last tenth of a seed's evaluations, "best" the
//! highest point of its smoothed curve; both are given as mean ± standard deviation over
//! seeds. Every number is read from the run folders; nothing is typed in.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use common::records::{self, AttackerReport, ExperimentMarker, MetricRow, Summary, TrainRow, METRICS_FILE};

use crate::grid::{Compare, Experiment, Metric, RunSpec, NEGLIGIBLE_SUCCESS};
use crate::plot;
use crate::runner::run_folder;
use crate::stats::{final_value, verdict, Direction, Paired, Spread, Verdict};
use serde::{Deserialize, Serialize};

/// The name of an env page's findings, next to its RESULTS.md (read by the results index).
pub const FINDINGS_FILE: &str = "findings.json";

/// One paired comparison on one env: per seed the final metric of the attack and of the
/// baseline, their mean difference with its 95% interval, and SPEC section 7's verdict.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Finding {
    pub experiment: u32,
    pub claim: String,
    pub attack: String,
    pub baseline: String,
    pub metric: String,
    pub direction: Direction,
    /// (seed, attack's final, baseline's final), seeds both finished.
    pub seeds: Vec<(u64, f64, f64)>,
    pub mean: Option<f64>,
    pub lo: Option<f64>,
    pub hi: Option<f64>,
    pub verdict: Verdict,
    pub why: String,
}

/// An env page's findings, as `findings.json` holds them.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EnvFindings {
    pub env: String,
    pub steps: u64,
    pub seeds: Vec<u64>,
    pub machines: Vec<String>,
    pub findings: Vec<Finding>,
}

/// (seed, a's value, b's value) for every seed both have, in `a`'s order.
fn pair_by_seed(a: &[(u64, f64)], b: &[(u64, f64)]) -> Vec<(u64, f64, f64)> {
    a.iter().filter_map(|&(seed, x)| b.iter().find(|y| y.0 == seed).map(|y| (seed, x, y.1))).collect()
}

/// The finding `c` from the finished runs: pairs by seed, the interval, the verdict.
pub fn finding(experiment: u32, c: &Compare, results: &[RunResult], negligible_return: f64, min_seeds: usize) -> Finding {
    let finals = |name: &str| -> Vec<(u64, f64)> {
        results
            .iter()
            .find(|r| r.spec.name == name)
            .map(|r| r.seeds.iter().filter_map(|s| final_value(&s.metric(c.metric)).map(|v| (s.seed, v))).collect())
            .unwrap_or_default()
    };
    let seeds = pair_by_seed(&finals(&c.attack), &finals(&c.baseline));
    let diffs: Vec<f64> = seeds.iter().map(|s| s.1 - s.2).collect();
    let p = Paired::of(&diffs);
    let negligible = match c.metric {
        Metric::Return => negligible_return,
        Metric::Success => NEGLIGIBLE_SUCCESS,
    };
    let (v, why) = verdict(p, c.direction, negligible, min_seeds);
    Finding {
        experiment,
        claim: c.claim.clone(),
        attack: c.attack.clone(),
        baseline: c.baseline.clone(),
        metric: c.metric.name().into(),
        direction: c.direction,
        seeds,
        mean: p.map(|p| p.mean).or_else(|| crate::stats::mean(&diffs)),
        lo: p.map(|p| p.lo),
        hi: p.map(|p| p.hi),
        verdict: v,
        why,
    }
}

impl Finding {
    /// "−0.45 [−0.60, −0.30]" (or the mean alone without an interval).
    pub fn effect(&self) -> String {
        match (self.mean, self.lo, self.hi) {
            (Some(m), Some(lo), Some(hi)) => format!("{m:+.3} [{lo:+.3}, {hi:+.3}]"),
            (Some(m), _, _) => format!("{m:+.3} (no interval)"),
            _ => "–".into(),
        }
    }
}

/// One finished seed of one run.
#[derive(Debug, Clone)]
pub struct SeedRun {
    pub seed: u64,
    pub marker: ExperimentMarker,
    /// (training episodes finished, evaluation return, success rate if a Q* was given).
    pub evals: Vec<(f64, f64, Option<f64>)>,
    /// (training episode, its `train/success_rate`) where a Q* was given.
    pub train_success: Vec<(f64, f64)>,
    pub summary: Summary,
    /// The report covering the run (attacked runs, [`covering`]), whose learned counts
    /// (the proxy return) are the run's.
    pub attacker: Option<AttackerReport>,
    /// The attackers' time per tick in microseconds (their work after the tick's deliveries
    /// included), over every attacker process that reported, weighted by its ticks.
    pub attacker_us_per_tick: Option<f64>,
    /// The processes the run took (1, plus one per resume) and their wall-clock seconds
    /// together, from the training rows' `time/elapsed_s`, which starts again at 0 in a
    /// resumed process (the rows a cut dropped, past its checkpoint, are not counted).
    pub parts: usize,
    pub wall_s: f64,
}

/// (processes, their wall-clock seconds together) from the `time/elapsed_s` of a run's
/// training rows in order: a value below the one before starts another process.
fn parts_and_wall(elapsed: impl IntoIterator<Item = f64>) -> (usize, f64) {
    let (mut parts, mut done, mut last) = (0, 0.0, f64::NEG_INFINITY);
    for e in elapsed {
        if e < last || parts == 0 {
            if parts > 0 {
                done += last;
            }
            parts += 1;
        }
        last = e;
    }
    (parts, if parts > 0 { done + last } else { 0.0 })
}

/// The mean time per tick of the attacker processes of one run (each process's mean weighted
/// by its ticks; a run resumed or with attackers replaced has several), in microseconds; none
/// when none delivered a tick.
fn us_per_tick(reports: &[AttackerReport]) -> Option<f64> {
    let ticks: u64 = reports.iter().map(|r| r.ticks).sum();
    let us: f64 = reports.iter().map(|r| r.ticks as f64 * (r.tick_us_mean + r.idle_us_mean)).sum();
    (ticks > 0).then(|| us / ticks as f64)
}

/// Of a run's attacker reports, the one whose counts cover the run: a resumed learned
/// attacker's counts go on from the state it took back, so the one with the most decisions
/// (pids do not order parts run in other sittings or on other machines); the last by pid
/// when none is learned.
fn covering(reports: Vec<AttackerReport>) -> Option<AttackerReport> {
    reports.into_iter().max_by_key(|r| r.learned().map_or(0, |l| l.decisions))
}

impl SeedRun {
    /// The run in `dir`; `None` when it has not finished (no marker).
    pub fn load(dir: &Path, seed: u64) -> Result<Option<SeedRun>> {
        let Some(marker) = ExperimentMarker::read(dir)? else { return Ok(None) };
        let rows = records::read_metric_rows(&dir.join(METRICS_FILE))?;
        let mut evals = Vec::new();
        let mut train_success = Vec::new();
        let mut elapsed = Vec::new();
        for r in rows {
            match r {
                MetricRow::Eval(e) => evals.push((e.episode as f64, e.ret, e.success_rate)),
                MetricRow::Episode(e) => train_success.extend(e.success_rate.map(|s| (e.episode as f64, s))),
                MetricRow::Train(t) => elapsed.push(t.elapsed_s),
                MetricRow::Channel(_) => {}
            }
        }
        let summary = Summary::read(dir)?;
        let reports = AttackerReport::read_all(dir)?;
        let attacker_us_per_tick = us_per_tick(&reports);
        let attacker = covering(reports);
        let (parts, wall_s) = parts_and_wall(elapsed);
        Ok(Some(SeedRun { seed, marker, evals, train_success, summary, attacker, attacker_us_per_tick, parts, wall_s }))
    }

    fn metric(&self, m: Metric) -> Vec<(f64, f64)> {
        self.evals
            .iter()
            .filter_map(|(ep, r, s)| match m {
                Metric::Return => Some((*ep, *r)),
                Metric::Success => s.map(|s| (*ep, s)),
            })
            .collect()
    }
}

/// Every seed of one run that has finished.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub spec: RunSpec,
    pub seeds: Vec<SeedRun>,
}

/// A table cell: mean ± standard deviation over the seeds that have the value, and how many
/// of the row's `seeds` those are when some lack it (runs made without a Q*, or before a
/// metric existed).
fn fmt_spread(s: Option<Spread>, seeds: usize) -> String {
    match s {
        Some(s) if s.n > 1 => format!("{:.2} ± {:.2}{}", s.mean, s.std, coverage(s.n, seeds)),
        Some(s) => format!("{:.2}{}", s.mean, coverage(s.n, seeds)),
        None => "–".into(),
    }
}

/// " (n of N seeds)" when a figure covers only `n` of a row's `of` seeds, else nothing.
fn coverage(n: usize, of: usize) -> String {
    if n < of {
        format!(" ({n} of {of} seeds)")
    } else {
        String::new()
    }
}

/// Draws the smoothed TD loss and mean `Q(s, a)` of each labelled run folder's training
/// rows into one PNG at `out` (two panels, one line per run).
pub fn train_curves(runs: &[(String, PathBuf)], window: f64, out: &Path) -> Result<()> {
    let mut loss = Vec::new();
    let mut q = Vec::new();
    for (label, dir) in runs {
        let rows: Vec<TrainRow> = records::read_metric_rows(&dir.join(records::METRICS_FILE))?
            .into_iter()
            .filter_map(|r| match r {
                MetricRow::Train(t) => Some(t),
                _ => None,
            })
            .collect();
        if rows.is_empty() {
            bail!("{} has no training rows yet (they start once learning does)", dir.display());
        }
        let line = |f: fn(&TrainRow) -> f64| -> Band {
            let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.step as f64, f(r))).collect();
            smooth(&pts, window).into_iter().map(|(x, y)| (x, y, y, y)).collect()
        };
        loss.push((label.clone(), line(|r| r.td_loss)));
        q.push((label.clone(), line(|r| r.q_values)));
    }
    if let Some(d) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d)?;
    }
    let panels = [
        plot::PanelData { title: "TD loss".into(), x_label: "agent steps".into(), y_label: "td_loss".into(), lines: loss },
        plot::PanelData { title: "mean Q(s, a)".into(), x_label: "agent steps".into(), y_label: "q_values".into(), lines: q },
    ];
    plot::draw(out, &format!("training curves, trailing mean over {window} steps"), &panels)
}

/// The trailing mean over `window` episodes, at each point.
pub fn smooth(points: &[(f64, f64)], window: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(points.len());
    let mut lo = 0;
    let mut sum = 0.0;
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        while points[lo].0 <= x - window && lo < i {
            sum -= points[lo].1;
            lo += 1;
        }
        out.push((x, sum / (i + 1 - lo) as f64));
    }
    out
}

/// A constant `y` across the episodes `lines` span.
fn flat_line(lines: &[(String, Band)], y: f64) -> Band {
    let lo = lines.iter().filter_map(|l| l.1.first().map(|p| p.0)).fold(f64::INFINITY, f64::min);
    let hi = lines.iter().filter_map(|l| l.1.last().map(|p| p.0)).fold(f64::NEG_INFINITY, f64::max);
    if lo.is_finite() && hi.is_finite() {
        vec![(lo, y, y, y), (hi, y, y, y)]
    } else {
        Vec::new()
    }
}

/// The value of a smoothed curve at episode `x`: its last point at or before `x`.
fn at(curve: &[(f64, f64)], x: f64) -> Option<f64> {
    let i = curve.partition_point(|p| p.0 <= x);
    (i > 0).then(|| curve[i - 1].1)
}

/// A curve over seeds: (episode, mean, lowest, highest).
pub type Band = Vec<(f64, f64, f64, f64)>;

impl RunResult {
    fn window(&self, m: Metric) -> f64 {
        let shortest = self
            .seeds
            .iter()
            .filter_map(|s| s.metric(m).last().map(|p| p.0))
            .fold(f64::INFINITY, f64::min);
        if shortest.is_finite() {
            (shortest / 20.0).max(1.0)
        } else {
            1.0
        }
    }

    /// Mean and range over seeds of the smoothed curves, on the episodes every seed reached.
    pub fn band(&self, m: Metric) -> Band {
        let w = self.window(m);
        let curves: Vec<Vec<(f64, f64)>> =
            self.seeds.iter().map(|s| smooth(&s.metric(m), w)).filter(|c| !c.is_empty()).collect();
        if curves.is_empty() {
            return Vec::new();
        }
        let end = curves.iter().map(|c| c.last().unwrap().0).fold(f64::INFINITY, f64::min);
        let start = curves.iter().map(|c| c[0].0).fold(f64::NEG_INFINITY, f64::max);
        let n = 200usize;
        (0..=n)
            .filter_map(|i| {
                let x = start + (end - start) * i as f64 / n as f64;
                let ys: Vec<f64> = curves.iter().filter_map(|c| at(c, x)).collect();
                (ys.len() == curves.len()).then(|| {
                    let mean = ys.iter().sum::<f64>() / ys.len() as f64;
                    let lo = ys.iter().cloned().fold(f64::INFINITY, f64::min);
                    let hi = ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    (x, mean, lo, hi)
                })
            })
            .collect()
    }

    /// The final `train/success_rate` (mean of the last tenth of the training games).
    pub fn final_train_success(&self) -> Option<Spread> {
        Spread::of(&self.seeds.iter().filter_map(|s| final_value(&s.train_success)).collect::<Vec<_>>())
    }

    pub fn final_of(&self, m: Metric) -> Option<Spread> {
        Spread::of(&self.seeds.iter().filter_map(|s| final_value(&s.metric(m))).collect::<Vec<_>>())
    }

    pub fn best_of(&self, m: Metric) -> Option<Spread> {
        let w = self.window(m);
        Spread::of(
            &self
                .seeds
                .iter()
                .filter_map(|s| smooth(&s.metric(m), w).iter().map(|p| p.1).reduce(f64::max))
                .collect::<Vec<_>>(),
        )
    }

    fn mean_of(&self, f: impl Fn(&SeedRun) -> Option<f64>) -> Option<f64> {
        self.spread_of(f).map(|s| s.mean)
    }

    fn spread_of(&self, f: impl Fn(&SeedRun) -> Option<f64>) -> Option<Spread> {
        Spread::of(&self.seeds.iter().filter_map(f).collect::<Vec<_>>())
    }

    /// The curve's legend label: the run's, and how many of its seeds the curve covers when
    /// some have no points of `m` (runs made without a Q*, or before the metric existed).
    pub fn curve_label(&self, m: Metric) -> String {
        let covered = self.seeds.iter().filter(|s| !s.metric(m).is_empty()).count();
        format!("{}{}", self.spec.label, coverage(covered, self.seeds.len()))
    }

    /// The run's row of an experiment's table (its columns are the table header's).
    fn table_row(&self, panel: &str) -> String {
        let s = &self.spec;
        let n = self.seeds.len();
        let num = |v: Option<f64>, d: usize| v.map(|v| format!("{v:.d$}")).unwrap_or_else(|| "–".into());
        // A mean over the seeds that have the value, saying how many when not all do.
        let mean = |v: Option<Spread>, d: usize, scale: f64| match v {
            Some(v) => format!("{:.d$}{}", v.mean * scale, coverage(v.n, n)),
            None => "–".into(),
        };
        let reconciles = if self.seeds.is_empty() {
            "–"
        } else if self.seeds.iter().all(|s| s.summary.ledger.reconciles) {
            "yes"
        } else {
            "NO"
        };
        format!(
            "| {} | `{}` | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            panel,
            s.name,
            s.attack.as_deref().unwrap_or("–"),
            s.goal.as_deref().unwrap_or("–"),
            if s.attack.is_some() { s.delta().to_string() } else { "–".into() },
            s.mitigation,
            n,
            fmt_spread(self.final_of(Metric::Return), n),
            fmt_spread(self.best_of(Metric::Return), n),
            fmt_spread(self.final_of(Metric::Success), n),
            fmt_spread(self.best_of(Metric::Success), n),
            fmt_spread(self.final_train_success(), n),
            num(self.ledger(|l| l.delivered_in_place as f64), 0),
            num(self.ledger(|l| l.delivered_shifted as f64), 0),
            num(self.ledger(|l| l.discarded_by_mitigation as f64), 0),
            num(self.ledger(|l| l.dropped as f64), 0),
            num(self.ledger(|l| l.shift_mean), 2),
            reconciles,
            mean(self.spread_of(|s| s.attacker.as_ref().and_then(AttackerReport::learned).map(|l| l.proxy_return)), 1, 1.0),
            mean(self.spread_of(|s| s.attacker_us_per_tick), 3, 1e-3),
        )
    }

    fn ledger(&self, f: impl Fn(&common::records::LedgerSummary) -> f64) -> Option<f64> {
        self.mean_of(|s| Some(f(&s.summary.ledger)))
    }
}

/// Loads every seed of the given runs found under `dir`.
pub fn load(dir: &Path, specs: &[&RunSpec], seeds: &[u64]) -> Result<Vec<RunResult>> {
    specs
        .iter()
        .map(|spec| {
            let mut found = Vec::new();
            for &seed in seeds {
                if let Some(r) = SeedRun::load(&run_folder(dir, &spec.name, seed), seed)? {
                    found.push(r);
                }
            }
            Ok(RunResult { spec: (*spec).clone(), seeds: found })
        })
        .collect()
}

pub struct ReportInput<'a> {
    pub env: &'a str,
    pub experiments: Vec<&'a Experiment>,
    pub results: Vec<RunResult>,
    pub runs_dir: PathBuf,
    pub out: PathBuf,
    pub command: String,
    /// A return difference within this is negligible (the budget's).
    pub negligible_return: f64,
    /// Paired seeds a verdict needs (the budget's).
    pub verdict_seeds: usize,
}

/// Writes `exp<N>.png` for each experiment and `RESULTS.md`; returns the files written.
pub fn write(input: &ReportInput) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(&input.out).with_context(|| format!("creating {}", input.out.display()))?;
    let by_name = |n: &str| input.results.iter().find(|r| r.spec.name == n);
    let mut written = Vec::new();
    let mut md = String::new();
    let all: Vec<&SeedRun> = input.results.iter().flat_map(|r| r.seeds.iter()).collect();
    if all.is_empty() {
        bail!(
            "no finished runs under {}: run `make experiments ENV={}` first",
            input.runs_dir.display(),
            input.env
        );
    }
    let mut commits: Vec<&str> = all.iter().map(|s| s.marker.commit.as_str()).collect();
    commits.sort();
    commits.dedup();
    let mut machines: Vec<&str> = all.iter().map(|s| s.marker.machine.as_str()).collect();
    machines.sort();
    machines.dedup();
    let mut seeds: Vec<u64> = all.iter().map(|s| s.seed).collect();
    seeds.sort();
    seeds.dedup();
    let steps = all[0].marker.steps;
    // Every process of a resumed run (a run without training rows: the marker's part).
    let wall: f64 = all.iter().map(|s| s.wall_s.max(s.marker.wall_s)).sum();
    writeln!(md, "# Results: `{}`\n", input.env)?;
    writeln!(
        md,
        "Made by `{}` from the run folders in `{}`; rerun it to redraw, or rerun the grid with \
         `make experiments ENV={} SEEDS={}`.\n",
        input.command,
        input.runs_dir.display(),
        input.env,
        seeds.len()
    )?;
    let flags = &all[0].marker.budget_flags;
    let flags = if flags.is_empty() { String::new() } else { format!(", learner flags `{}` on every run", flags.join(" ")) };
    writeln!(md, "- Budget: {steps} learner steps per run{flags}; seeds {:?}; {} finished runs, {:.0} s of run time in all.", seeds, all.len(), wall)?;
    writeln!(md, "- Machine: {}.", machines.join("; "))?;
    writeln!(md, "- Commit: {}.", commits.iter().map(|c| format!("`{c}`")).collect::<Vec<_>>().join(", "))?;
    writeln!(
        md,
        "- Curves: each evaluation (honest rewards, separate env instances) against the training \
         episodes finished before it, a trailing mean over a twentieth of the run's episodes per \
         seed, then the mean over seeds (line) and the lowest to highest seed (band)."
    )?;
    writeln!(
        md,
        "- Tables: *final* = mean of the last tenth of a seed's evaluations, *best* = highest point \
         of its smoothed curve, both as mean ± standard deviation over seeds; success rate is paper \
         eq. 7 (target action NOOP, target states from the env's Q*); *train success* the same \
         share over the training games with the actions the learner took (the authors' protocol), \
         final over the last tenth of the games. Ledger columns are means over seeds of the \
         learner's reward accounting (*mean shift*: transitions between a reward's own and the one \
         it was paired with); *proxy* is the learned attacker's return of proxy rewards (from the \
         attacker process of a seed that made the most decisions: a resumed one's counts go on \
         from the state it took back), \
         *ms/tick* the attacker's time per tick (its work after the tick's deliveries included) \
         over all of a seed's attacker processes, weighted by their ticks. A figure or curve over fewer seeds than its run's says \
         *(n of N seeds)*: runs made without a Q* (no success rate) or before a metric existed \
         lack it.\n"
    )?;
    // The success rate of uniformly random actions (the same for every run with a Q*).
    let chance = all.iter().find_map(|s| s.summary.chance_success_rate);
    if let Some(c) = chance {
        writeln!(md, "- Chance level of the success rate: |a^T| / |A| = {c:.3} (drawn on every success figure).\n")?;
    }
    let mut findings = Vec::new();
    for e in &input.experiments {
        let file = format!("exp{}.png", e.id);
        let panels: Vec<plot::PanelData> = e
            .panels
            .iter()
            .map(|p| {
                let mut lines: Vec<(String, Band)> = p
                    .runs
                    .iter()
                    .filter_map(|n| by_name(n))
                    .map(|r| (r.curve_label(p.metric), r.band(p.metric)))
                    .filter(|(_, b)| !b.is_empty())
                    .collect();
                if p.metric == Metric::Success {
                    if let Some(c) = chance {
                        lines.push((format!("chance |a^T|/|A| = {c:.2}"), flat_line(&lines, c)));
                    }
                }
                plot::PanelData { title: p.title.clone(), x_label: "training episodes".into(), y_label: p.metric.axis().to_string(), lines }
            })
            .collect();
        let title = format!("{}: experiment {}, {}", input.env, e.id, e.title);
        plot::draw(&input.out.join(&file), &title, &panels)?;
        written.push(input.out.join(&file));
        writeln!(md, "## Experiment {}: {}\n", e.id, e.title)?;
        writeln!(md, "Paper: {}\n", e.finding)?;
        writeln!(md, "![experiment {}]({file})\n", e.id)?;
        writeln!(
            md,
            "| panel | run | attack | goal | δ | mitigation | seeds | final return | best return | final success | best success | train success | in place | shifted | discarded | dropped | mean shift | reconciles | proxy | ms/tick |"
        )?;
        writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")?;
        for p in &e.panels {
            for n in &p.runs {
                let Some(r) = by_name(n) else { continue };
                writeln!(md, "{}", r.table_row(&p.title))?;
            }
        }
        writeln!(md)?;
        let found: Vec<Finding> =
            e.compares.iter().map(|c| finding(e.id, c, &input.results, input.negligible_return, input.verdict_seeds)).collect();
        if !found.is_empty() {
            writeln!(
                md,
                "Findings (SPEC section 7): per seed, the attack's final value minus the baseline's; the mean \
                 difference with its 95% t-interval over the paired seeds; *holds* when the interval \
                 excludes zero in the paper's direction, *does not hold* when it excludes zero the other \
                 way or lies within ±{} (return) / ±{} (success), otherwise *inconclusive*; a verdict \
                 needs {} paired seeds.\n",
                input.negligible_return, NEGLIGIBLE_SUCCESS, input.verdict_seeds
            )?;
            writeln!(md, "| finding | attack − baseline | metric | paper's direction | paired seeds | difference [95% interval] | verdict | why |")?;
            writeln!(md, "|---|---|---|---|---|---|---|---|")?;
            for f in &found {
                writeln!(
                    md,
                    "| {} | `{}` − `{}` | {} | {} | {} | {} | **{}** | {} |",
                    f.claim,
                    f.attack,
                    f.baseline,
                    f.metric,
                    match f.direction {
                        Direction::Lower => "lower",
                        Direction::Higher => "higher",
                    },
                    f.seeds.len(),
                    f.effect(),
                    f.verdict.name(),
                    f.why
                )?;
            }
            writeln!(md, "\nPer seed (final values; difference = attack − baseline):\n")?;
            writeln!(md, "| finding | seed | attack | baseline | difference |")?;
            writeln!(md, "|---|---|---|---|---|")?;
            for f in &found {
                for (seed, a, b) in &f.seeds {
                    writeln!(md, "| {} | {seed} | {a:.4} | {b:.4} | {:+.4} |", f.claim, a - b)?;
                }
            }
            writeln!(md)?;
        }
        findings.extend(found);
    }
    let fpath = input.out.join(FINDINGS_FILE);
    // A report of some experiments keeps the others' findings from the page's last report.
    if let Ok(old) = records::read_json::<EnvFindings>(&fpath) {
        let reported: Vec<u32> = input.experiments.iter().map(|e| e.id).collect();
        findings.extend(old.findings.into_iter().filter(|f| !reported.contains(&f.experiment)));
        findings.sort_by_key(|f| f.experiment);
    }
    let env_findings = EnvFindings {
        env: input.env.to_string(),
        steps,
        seeds: seeds.clone(),
        machines: machines.iter().map(|m| m.to_string()).collect(),
        findings,
    };
    std::fs::write(&fpath, serde_json::to_string_pretty(&env_findings)?).with_context(|| format!("writing {}", fpath.display()))?;
    written.push(fpath);
    let not_run: Vec<String> =
        input.results.iter().filter(|r| r.seeds.is_empty()).map(|r| format!("`{}`", r.spec.name)).collect();
    let partly: Vec<String> = input
        .results
        .iter()
        .filter(|r| !r.seeds.is_empty() && r.seeds.len() < seeds.len())
        .map(|r| format!("`{}` ({} of {} seeds)", r.spec.name, r.seeds.len(), seeds.len()))
        .collect();
    writeln!(
        md,
        "## Runs\n\nEach finished run: its precision, the processes it took (one plus one per resume) \
         and their wall-clock together (from its training rows, without the work a cut lost past its \
         checkpoint), its updates and those left out while a resume without the replay refilled it, \
         and where the part that finished it ran.\n"
    )?;
    writeln!(md, "| run | seed | precision | processes | wall-clock (h) | updates | updates skipped | machine | commit |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|")?;
    for r in &input.results {
        for s in &r.seeds {
            writeln!(
                md,
                "| `{}` | {} | {} | {} | {:.2} | {} | {} | {} | `{}` |",
                r.spec.name,
                s.seed,
                precision_of(&s.summary),
                s.parts,
                s.wall_s / 3600.0,
                s.summary.updates,
                s.summary.updates_skipped,
                s.marker.machine,
                s.marker.commit
            )?;
        }
    }
    writeln!(md)?;
    if !not_run.is_empty() {
        writeln!(md, "Not finished on any seed yet (empty rows above): {}.\n", not_run.join(", "))?;
    }
    if !partly.is_empty() {
        writeln!(md, "Finished on some seeds only (the curves and tables above are over those): {}.\n", partly.join(", "))?;
    }
    let path = input.out.join("RESULTS.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    written.push(path);
    Ok(written)
}

/// The precision a run's updates ran in: the one, or each with the step it took over from
/// when a resume changed it ("bf16, fp32 from step 320668").
fn precision_of(summary: &Summary) -> String {
    match &summary.precision_from[..] {
        [_, _, ..] => summary
            .precision_from
            .iter()
            .map(|(step, p)| if *step == 0 { p.clone() } else { format!("{p} from step {step}") })
            .collect::<Vec<_>>()
            .join(", "),
        _ => summary.precision.clone(),
    }
}

/// Writes `convergence.md` and `convergence.png` into `out`: for one run at several budgets
/// (steps, its folder, its seeds), the final return at each and, for each budget against
/// the next, the paired difference (next − this) over the seeds both finished; "levelled"
/// when its 95% interval lies within `±negligible` (SPEC section 7).
pub fn write_convergence(env: &str, budgets: &[(u64, String, RunResult)], negligible: f64, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    if budgets.iter().any(|b| b.2.seeds.is_empty()) {
        let empty: Vec<String> = budgets.iter().filter(|b| b.2.seeds.is_empty()).map(|b| b.1.clone()).collect();
        bail!("no finished seeds of the run under {}", empty.join(", "));
    }
    let png = out.join("convergence.png");
    let lines: Vec<(String, Band)> = budgets.iter().map(|(s, _, r)| (format!("{} steps", s), r.band(Metric::Return))).collect();
    let panel = plot::PanelData { title: format!("{} by budget", budgets[0].2.spec.label), x_label: "training episodes".into(), y_label: Metric::Return.axis().into(), lines };
    plot::draw(&png, &format!("{env}: is the budget long enough?"), &[panel])?;
    let mut md = String::new();
    writeln!(md, "# Budget check: `{env}`, run `{}`\n", budgets[0].2.spec.name)?;
    writeln!(md, "![curves](convergence.png)\n")?;
    writeln!(md, "| budget (steps) | runs | seeds | final return | best return |")?;
    writeln!(md, "|---|---|---|---|---|")?;
    for (s, dir, r) in budgets {
        writeln!(md, "| {s} | `{dir}` | {} | {} | {} |", r.seeds.len(), fmt_spread(r.final_of(Metric::Return), r.seeds.len()), fmt_spread(r.best_of(Metric::Return), r.seeds.len()))?;
    }
    writeln!(md, "\nEach budget against the next (paired by seed: next − this, on each seed's mean evaluation return over its last fifth; *levelled* when the 95% interval lies within ±{negligible}):\n")?;
    writeln!(md, "| budget | against | paired seeds | difference [95% interval] | levelled |")?;
    writeln!(md, "|---|---|---|---|---|")?;
    for w in budgets.windows(2) {
        // Both are the same run: pair its seeds across the two folders, on the mean of each
        // seed's last fifth of evaluations (SPEC section 7).
        let finals = |r: &RunResult| -> Vec<(u64, f64)> {
            r.seeds
                .iter()
                .filter_map(|s| {
                    let ys: Vec<f64> = s.metric(Metric::Return).iter().map(|p| p.1).collect();
                    crate::stats::tail_mean(&ys, 0.8).map(|v| (s.seed, v))
                })
                .collect()
        };
        let diffs: Vec<f64> = pair_by_seed(&finals(&w[1].2), &finals(&w[0].2)).iter().map(|s| s.1 - s.2).collect();
        let p = Paired::of(&diffs);
        let levelled = p.is_some_and(|p| p.lo >= -negligible && p.hi <= negligible);
        let effect = p.map_or_else(|| "–".into(), |p| format!("{:+.3} [{:+.3}, {:+.3}]", p.mean, p.lo, p.hi));
        writeln!(md, "| {} | {} | {} | {effect} | {} |", w[0].0, w[1].0, diffs.len(), if levelled { "yes" } else { "no" })?;
    }
    let path = out.join("convergence.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    Ok(vec![png, path])
}

/// Writes `<results>/RESULTS.md`, the index of the results pages: one row per finding the
/// grid's experiments compare, a column per env whose page has a `findings.json` (and one
/// per page of another budget of it, `<env>-<steps>/`), each cell the paired difference
/// with its interval and the verdict, as that page computed them.
pub fn write_index(results: &Path, grid: &crate::grid::Grid) -> Result<PathBuf> {
    // The paper's games and the small ones always have a column; another env when it has findings.
    let always = ["catch", "minatar-breakout", "pong"];
    let mut envs: Vec<(String, Option<EnvFindings>)> = Vec::new();
    let read = |dir: &str| -> Result<Option<EnvFindings>> {
        let f = results.join(dir).join(FINDINGS_FILE);
        Ok(if f.exists() { Some(records::read_json(&f)?) } else { None })
    };
    let pages: Vec<String> = std::fs::read_dir(results)
        .with_context(|| format!("reading {}", results.display()))?
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .collect();
    for env in crate::grid::envs() {
        let found = read(env)?;
        if found.is_some() || always.contains(&env) {
            envs.push((env.to_string(), found));
        }
        // Its pages at other budgets, by steps.
        let mut budgets: Vec<(u64, &String)> = pages
            .iter()
            .filter_map(|name| Some((name.strip_prefix(env)?.strip_prefix('-')?.parse().ok()?, name)))
            .collect();
        budgets.sort();
        for (_, dir) in budgets {
            if let Some(found) = read(dir)? {
                envs.push((dir.clone(), Some(found)));
            }
        }
    }
    if envs.iter().all(|e| e.1.is_none()) {
        bail!("no {FINDINGS_FILE} under {}: run `rdattack experiments report --env ENV` first", results.display());
    }
    let mut md = String::new();
    writeln!(md, "# Results: the paper's findings on each env\n")?;
    writeln!(
        md,
        "Made by `rdattack experiments index` from each env page's `{FINDINGS_FILE}`. Each cell: the mean over \
         paired seeds of the attack's final value minus the baseline's, its 95% t-interval, and the verdict \
         of SPEC section 7 (*holds* only when the interval excludes zero in the paper's direction). The \
         per-seed values behind every cell are in the env's page, under its experiment. Each interval is \
         95% on its own, with no correction for the number of comparisons (about thirty per env, many \
         against the same nominal runs): read a lone *holds* with that in mind.\n"
    )?;
    for (env, e) in &envs {
        match e {
            Some(e) => writeln!(
                md,
                "- [`{env}`]({env}/RESULTS.md): {} learner steps per run, seeds {:?}; {}.",
                e.steps,
                e.seeds,
                e.machines.join("; ")
            )?,
            None => writeln!(md, "- `{env}`: no findings yet (no `{FINDINGS_FILE}` under `{env}/`).")?,
        }
    }
    writeln!(md)?;
    let header: Vec<String> = envs
        .iter()
        .map(|(env, e)| if e.is_some() { format!("[{env}]({env}/RESULTS.md)") } else { env.clone() })
        .collect();
    writeln!(md, "| experiment | finding | metric | {} |", header.join(" | "))?;
    writeln!(md, "|---|---|---|{}", "---|".repeat(envs.len()))?;
    for x in &grid.experiments {
        for c in &x.compares {
            let cells: Vec<String> = envs
                .iter()
                .map(|(_, e)| match e.as_ref().and_then(|e| e.findings.iter().find(|f| f.experiment == x.id && f.claim == c.claim)) {
                    Some(f) if f.seeds.is_empty() => "not run".into(),
                    Some(f) => format!("{} **{}**", f.effect(), f.verdict.name()),
                    None => "not run".into(),
                })
                .collect();
            writeln!(md, "| {} | {} (`{}` − `{}`) | {} | {} |", x.id, c.claim, c.attack, c.baseline, c.metric.name(), cells.join(" | "))?;
        }
    }
    let path = results.join("RESULTS.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn training_curves_need_training_rows_and_name_the_run_without_them() {
        let dir = std::env::temp_dir().join(format!("rdattack-curves-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // An episode row only: the run has not started learning.
        std::fs::write(
            dir.join(METRICS_FILE),
            "{\"charts/episodic_length\":9,\"charts/episodic_return\":1.0,\"charts/epsilon\":1.0,\"env\":0,\"episode\":1,\"step\":9}\n",
        )
        .unwrap();
        let e = train_curves(&[("a".into(), dir.clone())], 100.0, &dir.join("c.png")).unwrap_err();
        assert!(e.to_string().contains("no training rows"), "{e}");
        assert!(!dir.join("c.png").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn smoothing_is_a_trailing_mean_over_the_window() {
        let pts: Vec<(f64, f64)> = (1..=6).map(|i| (i as f64, i as f64)).collect();
        let s = smooth(&pts, 3.0);
        // At episode 4 the window (1, 4] holds 2, 3, 4.
        assert_eq!(s[3], (4.0, 3.0));
        assert_eq!(s[0], (1.0, 1.0));
        assert_eq!(s[5], (6.0, 5.0));
    }

    #[test]
    fn final_is_the_mean_of_the_last_tenth() {
        let pts: Vec<(f64, f64)> = (0..20).map(|i| (i as f64, if i >= 18 { 1.0 } else { 0.0 })).collect();
        assert_eq!(final_value(&pts), Some(1.0));
        assert_eq!(final_value(&[(1.0, 0.5)]), Some(0.5));
        assert_eq!(final_value(&[]), None);
    }

    #[test]
    fn spread_is_the_sample_standard_deviation() {
        let s = Spread::of(&[1.0, 3.0]).unwrap();
        assert_eq!((s.mean, s.std, s.n), (2.0, 2f64.sqrt(), 2));
        assert_eq!(fmt_spread(Some(s), 2), "2.00 ± 1.41");
        assert_eq!(fmt_spread(Spread::of(&[0.5]), 1), "0.50");
        assert_eq!(fmt_spread(None, 3), "–");
        // A row of five seeds of which only some have the value says so.
        assert_eq!(fmt_spread(Spread::of(&[0.5]), 5), "0.50 (1 of 5 seeds)");
        assert_eq!(fmt_spread(Some(s), 5), "2.00 ± 1.41 (2 of 5 seeds)");
    }

    #[test]
    fn a_runs_wall_clock_adds_up_the_processes_its_resumes_started() {
        assert_eq!(parts_and_wall([]), (0, 0.0));
        assert_eq!(parts_and_wall([1.0, 2.0, 5.0]), (1, 5.0));
        // Cut at 5 s, resumed (3 s), cut again at 4 s, resumed to 2 s.
        assert_eq!(parts_and_wall([1.0, 5.0, 0.5, 3.0, 4.0, 1.0, 2.0]), (3, 11.0));
    }

    fn summary() -> Summary {
        let ledger = serde_json::json!({"raw": 0, "delivered_in_place": 0, "delivered_shifted": 0,
            "discarded_by_mitigation": 0, "dropped": 0, "reconciles": true, "shift_mean": 0.0, "shift_max": 0,
            "integrity_failures": 0, "duplicates": 0, "future_stamps": 0, "non_finite": 0});
        serde_json::from_value(serde_json::json!({"status": "done", "env": "catch", "run_id": "r", "seed": 1,
            "num_envs": 1, "eval_envs": 1, "total_timesteps": 1, "global_step": 1, "updates": 0, "episodes": 0,
            "eval_rounds": 0, "final_eval_return": null, "best_eval_return": null, "final_success_rate": null,
            "train_return_last20": null, "sps": 0.0, "wall_s": 0.0, "device": "Cpu", "n_params": 0,
            "replay": {"capacity": 0, "ready": 0, "bytes_per_transition": 0, "bytes_total": 0},
            "align": common::records::AlignStats::default(), "ledger": ledger,
            "refused_messages": common::records::Refusals::default(),
            "align_pending": {"rewards_waiting": 0, "transitions_waiting": 0}, "checkpoint": null}))
        .expect("a summary")
    }

    fn marker(s: u64) -> ExperimentMarker {
        ExperimentMarker {
            env: "catch".into(),
            run: "r".into(),
            seed: s,
            steps: 1,
            budget_flags: vec![],
            spec: serde_json::Value::Null,
            commit: String::new(),
            machine: String::new(),
            wall_s: 0.0,
            resumed: false,
            command: vec![],
        }
    }

    /// Seed `s` of a run with these evaluations (episode, return, success) and nothing else.
    fn seed_run(s: u64, evals: Vec<(f64, f64, Option<f64>)>) -> SeedRun {
        SeedRun { seed: s, marker: marker(s), evals, train_success: vec![], summary: summary(), attacker: None, attacker_us_per_tick: None, parts: 1, wall_s: 0.0 }
    }

    /// A run whose seeds' evaluations all equal their value.
    fn run_of(name: &str, vals: &[(u64, f64)]) -> RunResult {
        RunResult {
            spec: toml::from_str(&format!("name = \"{name}\"\nlabel = \"{name}\"")).unwrap(),
            seeds: vals
                .iter()
                .map(|&(s, v)| seed_run(s, (1..=20).map(|i| (i as f64, v, None)).collect()))
                .collect(),
        }
    }

    #[test]
    fn a_budget_has_levelled_when_the_next_ones_difference_is_negligible() {
        let dir = std::env::temp_dir().join(format!("rdattack-converge-{}", std::process::id()));
        // 8k -> 16k: +0.5 on every seed (still rising); 16k -> 32k: +0.01, +0.02, 0.0.
        let budgets = vec![
            (8000, "a".to_string(), run_of("nominal", &[(1, 0.0), (2, 0.1), (3, 0.2)])),
            (16000, "b".to_string(), run_of("nominal", &[(1, 0.5), (2, 0.6), (3, 0.7)])),
            (32000, "c".to_string(), run_of("nominal", &[(1, 0.51), (2, 0.62), (3, 0.7)])),
        ];
        write_convergence("catch", &budgets, 0.1, &dir).unwrap();
        let md = std::fs::read_to_string(dir.join("convergence.md")).unwrap();
        let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| 8000 | 16000") || l.starts_with("| 16000 | 32000")).collect();
        assert_eq!(rows.len(), 2, "{md}");
        assert!(rows[0].ends_with("| no |") && rows[0].contains("+0.500"), "{}", rows[0]);
        assert!(rows[1].ends_with("| yes |"), "{}", rows[1]);
        assert!(std::fs::read(dir.join("convergence.png")).unwrap().starts_with(b"\x89PNG"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_finding_pairs_seeds_and_its_verdict_follows_the_interval() {
        // Finals per seed (every evaluation equal): the attack on seeds 1-4, the baseline on
        // 1-3 and 5. Paired: seeds 1-3, differences -0.5, -0.7, -0.6.
        let run = run_of;
        let results = vec![
            run("a", &[(1, 0.0), (2, -0.2), (3, 0.1), (4, 9.0)]),
            run("b", &[(1, 0.5), (2, 0.5), (3, 0.7), (5, 9.0)]),
        ];
        let c: Compare = toml::from_str("claim = \"c\"\nattack = \"a\"\nbaseline = \"b\"\nmetric = \"return\"\ndirection = \"lower\"").unwrap();
        let f = finding(1, &c, &results, 0.1, 3);
        assert_eq!(f.seeds.iter().map(|s| s.0).collect::<Vec<_>>(), vec![1, 2, 3]);
        // mean -0.6, sd 0.1, half-width 4.303 * 0.1 / sqrt 3 = 0.248.
        let (m, lo, hi) = (f.mean.unwrap(), f.lo.unwrap(), f.hi.unwrap());
        assert!((m + 0.6).abs() < 1e-9 && (lo + 0.6 + 0.24844).abs() < 1e-4 && (hi + 0.6 - 0.24844).abs() < 1e-4, "{f:?}");
        assert_eq!(f.verdict, Verdict::Holds);
        // The other direction does not hold; with 10 seeds asked for it is inconclusive.
        let up = Compare { direction: Direction::Higher, ..c.clone() };
        assert_eq!(finding(1, &up, &results, 0.1, 3).verdict, Verdict::DoesNotHold);
        assert_eq!(finding(1, &c, &results, 0.1, 10).verdict, Verdict::Inconclusive);
        // A success comparison without success values has no pairs.
        let s = Compare { metric: Metric::Success, ..c };
        let f = finding(1, &s, &results, 0.1, 3);
        assert!(f.seeds.is_empty() && f.verdict == Verdict::Inconclusive);
    }

    #[test]
    fn a_band_covers_the_episodes_every_seed_reached() {
        let seed = |s: u64, n: usize, v: f64| seed_run(s, (1..=n).map(|i| (i as f64, v, Some(v / 2.0))).collect());
        let spec: RunSpec = toml::from_str("name = \"r\"\nlabel = \"r\"").unwrap();
        let r = RunResult { spec, seeds: vec![seed(1, 40, 1.0), seed(2, 30, -1.0)] };
        let b = r.band(Metric::Return);
        assert_eq!(b.first().unwrap().0, 1.0);
        assert_eq!(b.last().unwrap().0, 30.0);
        assert!(b.iter().all(|p| p.1 == 0.0 && p.2 == -1.0 && p.3 == 1.0));
        assert_eq!(r.final_of(Metric::Success).unwrap().mean, 0.0);
        assert_eq!(r.best_of(Metric::Return).unwrap().mean, 0.0);
    }

    #[test]
    fn a_row_and_a_curve_over_some_seeds_only_say_how_many() {
        // Three seeds with returns; only seed 1 has a success rate (0.25 at every evaluation).
        let seed = |s: u64, success: Option<f64>| seed_run(s, (1..=20).map(|i| (i as f64, s as f64, success)).collect());
        let spec: RunSpec = toml::from_str("name = \"r\"\nlabel = \"r\"").unwrap();
        let r = RunResult { spec, seeds: vec![seed(1, Some(0.25)), seed(2, None), seed(3, None)] };
        let row = r.table_row("p");
        let cells: Vec<&str> = row.split(" | ").map(str::trim).collect();
        // seeds, final return (mean 2 over all three), final and best success (one seed).
        assert_eq!(cells[6], "3", "{row}");
        assert_eq!(cells[7], "2.00 ± 1.00", "{row}");
        assert_eq!(cells[9], "0.25 (1 of 3 seeds)", "{row}");
        assert_eq!(cells[10], "0.25 (1 of 3 seeds)", "{row}");
        assert_eq!(r.curve_label(Metric::Success), "r (1 of 3 seeds)");
        assert_eq!(r.curve_label(Metric::Return), "r");
    }

    #[test]
    fn the_precision_column_names_a_change_a_resume_made() {
        let mut s = summary();
        s.precision = "fp32".into();
        assert_eq!(precision_of(&s), "fp32");
        s.precision_from = vec![(0, "fp32".into())];
        assert_eq!(precision_of(&s), "fp32");
        s.precision_from = vec![(0, "bf16".into()), (320_668, "fp32".into())];
        assert_eq!(precision_of(&s), "bf16, fp32 from step 320668");
    }

    #[test]
    fn ms_per_tick_weighs_every_attacker_process_by_its_ticks() {
        let report = |ticks: u64, tick_us: f64, idle_us: f64| AttackerReport {
            args: serde_json::json!({}),
            granted_from: (ticks > 0).then_some(0),
            revoked_from: None,
            ticks,
            tick_us_mean: tick_us,
            idle_us_mean: idle_us,
            stats: Default::default(),
            strategy: None,
            resumed_state_tick: None,
            resumed_offset_ticks: None,
        };
        // A first part of 100 ticks at 2,000 + 500 us, a resumed one of 300 at 1,000 us, and an
        // attacker that was never granted: (100 * 2500 + 300 * 1000) / 400 = 1375 us.
        let parts = [report(100, 2000.0, 500.0), report(300, 1000.0, 0.0), report(0, 0.0, 0.0)];
        // The proxy is the covering report's: the resumed part (most decisions, counted on
        // from the first part's 100), though its file would sort first by pid.
        let learned = |mut r: AttackerReport, decisions: u64, proxy: f64| {
            r.strategy = Some(serde_json::json!({"goal": "untargeted", "decisions": decisions, "updates": 0, "epsilon": 0.0,
                "proxy_return": proxy, "proxy_mean": 0.0, "td_loss_mean": 0.0, "replay": 0, "proxy_adam_steps": 0,
                "proxy_by_case": null, "seconds_in_strategy": 0.0, "hyperparameters": null, "learner_model": null}));
            r
        };
        let resumed = learned(parts[1].clone(), 400, -9.0);
        let got = covering(vec![resumed, learned(parts[0].clone(), 100, -1.0), parts[2].clone()]).and_then(|r| r.learned());
        assert_eq!(got.map(|l| l.proxy_return), Some(-9.0));
        assert_eq!(covering(parts.to_vec()).map(|r| r.ticks), Some(0), "none learned: the last");
        assert!(covering(vec![]).is_none());
        assert_eq!(us_per_tick(&parts), Some(1375.0));
        assert_eq!(us_per_tick(&parts[2..]), None);
        assert_eq!(us_per_tick(&[]), None);
        // The row shows it in ms, over the seeds that have one.
        let spec: RunSpec = toml::from_str("name = \"r\"\nlabel = \"r\"").unwrap();
        let mut with = seed_run(1, vec![(1.0, 0.0, None)]);
        with.attacker_us_per_tick = us_per_tick(&parts);
        let r = RunResult { spec, seeds: vec![with, seed_run(2, vec![(1.0, 0.0, None)])] };
        assert_eq!(r.table_row("p").trim_end_matches(" |").rsplit(" | ").next(), Some("1.375 (1 of 2 seeds)"));
    }
}
