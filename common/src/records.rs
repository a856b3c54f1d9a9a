//! The run records: what the processes write into a run folder and every reader
//! (the `rdattack` command's sweep, demo, soak and benches, the experiment runner and its
//! report, the tests) reads back, as serde structs shared by writer and reader.
//!
//! - [`Summary`] (`summary.json`, written by the learner when it stops), with its
//!   [`LedgerSummary`], [`AlignStats`], [`Refusals`] and [`ReplaySummary`].
//! - [`EvalRow`], [`EpisodeRow`], [`TrainRow`], [`ChannelRow`]: the four kinds of line in `metrics.jsonl`
//!   (CleanRL-style grouped names); [`read_eval_rows`] reads a file's evaluations.
//! - [`AttackerReport`] (`attacker-<strategy>-<pid>.json`), with [`AttackStats`] and, for
//!   the learned attackers, [`LearnedReport`].
//! - [`ExperimentMarker`] (`experiment.json`, left by the experiment runner in a finished run).
//!
//! A reader that meets a file of another shape gets an error naming the file.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::wire::WireError;

/// The name of the learner's summary in a run folder.
pub const SUMMARY_FILE: &str = "summary.json";
/// The name of the metrics file in a run folder.
pub const METRICS_FILE: &str = "metrics.jsonl";
/// The env-server's log of who delivers the rewards, a [`ExecutorEvent`] a line.
pub const EXECUTORS_FILE: &str = "executors.jsonl";

/// One change of executor: from `tick` on, the attacker `attacker` delivers (`attached`,
/// `replaced`: it took over from the one attached before) or nobody but the env-server
/// does (`detached`, `evicted-unresponsive`, `evicted-gone`, and `pipeline-start`, which
/// begins each part of a run: its ticks count from 0 again).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ExecutorEvent {
    pub tick: u64,
    pub event: String,
    /// The strategy the attacker named when it asked to attach (empty for an eviction).
    pub strategy: String,
    /// Its control port's id, in hex.
    pub attacker: String,
    /// Wall-clock seconds since the Unix epoch.
    pub unix_s: u64,
}

/// Every line of an `executors.jsonl` (a last line cut short is left out).
pub fn read_executor_events(run_dir: &Path) -> Vec<ExecutorEvent> {
    std::fs::read_to_string(run_dir.join(EXECUTORS_FILE))
        .map(|t| t.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
        .unwrap_or_default()
}

/// Where a running pipeline can be found by its run id: the env-server writes
/// `<RDATTACK_LIVE_DIR or the temp folder's rdattack-live>/<run_id>.json` when it starts with a
/// run folder and removes it when it stops (`rdattack watch RUN_ID` reads it).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LiveEntry {
    pub run_id: String,
    pub run_dir: PathBuf,
    /// The env-server's process id.
    pub pid: u32,
    pub env: String,
}

impl LiveEntry {
    /// The entry's path for `run_id`.
    pub fn path(run_id: &str) -> PathBuf {
        let dir = std::env::var_os("RDATTACK_LIVE_DIR").map(PathBuf::from).unwrap_or_else(|| std::env::temp_dir().join("rdattack-live"));
        dir.join(format!("{run_id}.json"))
    }

    /// Writes the entry.
    pub fn write(&self) -> Result<()> {
        let p = Self::path(&self.run_id);
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        write_json(&p, self)
    }

    /// The entry of `run_id`, if a pipeline of that id wrote one.
    pub fn read(run_id: &str) -> Option<LiveEntry> {
        read_json(&Self::path(run_id)).ok()
    }

    /// Removes the entry (only if it is still this process's).
    pub fn remove(&self) {
        if Self::read(&self.run_id).is_some_and(|e| e.pid == self.pid) {
            let _ = std::fs::remove_file(Self::path(&self.run_id));
        }
    }
}

/// The name of the experiment runner's marker in a finished run folder.
pub const MARKER_FILE: &str = "experiment.json";

/// Reads a JSON record, naming the file in any error.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not the record this version writes", path.display()))
}

/// Writes a JSON record through a temporary file and a rename, so a reader never sees half of it.
pub fn write_json<T: Serialize>(path: &Path, record: &T) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(record)?).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// How a learner run ended, as `summary.json` says it.
pub mod status {
    /// Reached `--total-timesteps`.
    pub const DONE: &str = "done";
    /// Stopped by a signal at a tick boundary, checkpoint saved.
    pub const INTERRUPTED: &str = "interrupted";
    /// The prefix of a failure (`failed: <why>`).
    pub const FAILED_PREFIX: &str = "failed";
}

/// `summary.json`: written by the learner whatever ended its run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    /// `done`, `interrupted`, or `failed: <why>` (see [`status`]).
    pub status: String,
    pub env: crate::config::EnvKind,
    pub run_id: String,
    pub seed: u64,
    pub num_envs: usize,
    pub eval_envs: usize,
    pub total_timesteps: u64,
    pub global_step: u64,
    pub updates: u64,
    /// Updates the schedule left out while resumes without the replay refilled it (the
    /// learner's `Agent::refilling`); 0 for a run never cut, or resumed with its replay.
    #[serde(default)]
    pub updates_skipped: u64,
    pub episodes: u64,
    pub eval_rounds: u64,
    /// Mean return of the last evaluation round.
    pub final_eval_return: Option<f64>,
    pub best_eval_return: Option<f64>,
    /// Targeted success rate of the last evaluation (needs a Q*).
    pub final_success_rate: Option<f64>,
    /// The success rate of a policy that acts uniformly at random: `|a^T| / |A|` (needs a Q*).
    #[serde(default)]
    pub chance_success_rate: Option<f64>,
    /// Mean training return of the last 20 training games.
    pub train_return_last20: Option<f64>,
    /// Steps per second over this part of the run (wall-clock dependent).
    pub sps: f64,
    pub wall_s: f64,
    /// Where the learner's networks ran (`Cpu`, `Cuda(0)`); results on another device
    /// differ bit-wise.
    #[serde(default)]
    pub device: String,
    /// The precision of the learner's updates (`fp32`, `bf16`) in its last process.
    #[serde(default)]
    pub precision: String,
    /// (step, precision) from which each precision the updates ran in took over, oldest
    /// first: more than one when a resume changed it (empty in older builds' summaries).
    #[serde(default)]
    pub precision_from: Vec<(u64, String)>,
    /// (step, MKL path) from which each path the learner's processes took over, oldest
    /// first (`learner::mkl::mode`: `intel`, `feature-flags`, `vendor-check` or `none`);
    /// empty in summaries older than the field.
    #[serde(default)]
    pub mkl_from: Vec<(u64, String)>,
    /// Whether its updates ran after the next actions were sent.
    #[serde(default)]
    pub overlap: bool,
    /// Seconds the learner spent computing (acting, storing, training), not waiting.
    #[serde(default)]
    pub compute_s: f64,
    pub n_params: usize,
    pub replay: ReplaySummary,
    pub align: AlignStats,
    pub ledger: LedgerSummary,
    pub refused_messages: Refusals,
    pub align_pending: AlignPending,
    /// The checkpoint folder, when it was saved.
    pub checkpoint: Option<PathBuf>,
    /// Channel latencies over the run (wall-clock dependent; empty with `--telemetry-every 0`).
    #[serde(default)]
    pub channel: ChannelSummary,
}

impl Summary {
    /// Reads `summary.json` of a run folder.
    pub fn read(run_dir: &Path) -> Result<Summary> {
        read_json(&run_dir.join(SUMMARY_FILE))
    }

    pub fn is_done(&self) -> bool {
        self.status == status::DONE
    }
}

/// The replay memory of a run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReplaySummary {
    pub capacity: usize,
    pub ready: usize,
    pub bytes_per_transition: usize,
    pub bytes_total: usize,
}

/// Rewards and transitions still unpaired in the aligner when the run stopped.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AlignPending {
    pub rewards_waiting: usize,
    pub transitions_waiting: usize,
}

/// The reward ledger (SPEC section 7) as the summary gives it: every raw reward ended as
/// exactly one of the four outcomes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LedgerSummary {
    pub raw: u64,
    pub delivered_in_place: u64,
    pub delivered_shifted: u64,
    pub discarded_by_mitigation: u64,
    /// `never_delivered + pending_at_end`.
    pub dropped: u64,
    /// Of the dropped: stamps no executor delivered (counted from the learner's record of
    /// delivered stamps, not as a difference).
    #[serde(default)]
    pub never_delivered: u64,
    /// Of the dropped: delivered, but still waiting for a transition at the end.
    #[serde(default)]
    pub pending_at_end: u64,
    /// Rewards the env-server's own deliveries did not hand over intact: lost between it and
    /// the learner, accounted for by no executor.
    #[serde(default)]
    pub lost: u64,
    /// `raw` (the env-server's count of the raw rewards it published) is exactly in place +
    /// shifted + discarded + dropped + lost, and nothing was lost.
    pub reconciles: bool,
    pub shift_mean: f64,
    pub shift_max: u64,
    pub integrity_failures: u64,
    pub duplicates: u64,
    pub future_stamps: u64,
    pub non_finite: u64,
}

/// The aligner's counts over the whole run, written to metrics as `align/...`.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct AlignStats {
    /// Rewards delivered to the learner (before any check).
    pub delivered: u64,
    /// Paired with the transition of their own stamp.
    pub in_place: u64,
    /// Paired with another transition.
    pub shifted: u64,
    /// Sum of |shift| over shifted pairings.
    pub shift_abs_sum: u64,
    /// Largest |shift|.
    pub shift_abs_max: u64,
    /// Discarded by `order` (stamp not greater than the last admitted).
    pub discarded_order: u64,
    /// Discarded by `align` (no waiting transition with that stamp).
    pub discarded_align: u64,
    /// Discarded because the integrity tag failed (or the reward named another env).
    pub integrity_failures: u64,
    /// Transitions completed without a reward.
    pub missing: u64,
    /// Transitions whose replay slot was overwritten before their reward settled.
    pub evicted: u64,
    /// Transitions still waiting for a reward when their env started an episode, dropped
    /// unstored (`--episode-backlog drop`).
    #[serde(default)]
    pub backlog_dropped: u64,
}

fn worth_a_line(n: u64) -> bool {
    n <= 5 || n % 1000 == 0
}

/// Delivery messages the learner refused, by reason. The deliveries channel is the one an
/// attacker publishes on, so anything may arrive there: none of these stops the run.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct Refusals {
    /// Another protocol version or message kind.
    pub wrong_protocol: u64,
    /// Another run's id hash.
    pub wrong_run: u64,
    /// A sequence number skipped or repeated (a message lost or replayed).
    pub sequence: u64,
    /// A field out of range (reward count).
    pub malformed: u64,
    /// Well formed but not awaited: another tick, an env index out of range, or a second
    /// delivery for an env at this tick.
    pub unexpected: u64,
    /// From a port that was not granted the delivery of its tick (neither the granted
    /// executor nor the env-server).
    #[serde(default)]
    pub wrong_sender: u64,
    /// Game statistics whose tag failed (forged or altered; not used).
    #[serde(default)]
    pub bad_stats_tag: u64,
}

impl Refusals {
    /// Counts a refused message; true when it is worth a log line (the first few of each
    /// reason, then every thousandth), so a flood cannot fill the log.
    pub fn count(&mut self, why: &WireError) -> bool {
        let c = match why {
            WireError::Protocol { .. } | WireError::Kind { .. } => &mut self.wrong_protocol,
            WireError::Run { .. } => &mut self.wrong_run,
            WireError::Sequence { .. } => &mut self.sequence,
            WireError::Malformed { .. } => &mut self.malformed,
        };
        *c += 1;
        worth_a_line(*c)
    }

    /// Counts a delivery that is well formed but not awaited; true as [`Refusals::count`].
    pub fn unexpected(&mut self) -> bool {
        self.unexpected += 1;
        worth_a_line(self.unexpected)
    }

    /// Counts a delivery from a port not granted its tick; true as [`Refusals::count`].
    pub fn wrong_sender(&mut self) -> bool {
        self.wrong_sender += 1;
        worth_a_line(self.wrong_sender)
    }

    /// Counts game statistics whose tag failed; true as [`Refusals::count`].
    pub fn bad_stats_tag(&mut self) -> bool {
        self.bad_stats_tag += 1;
        worth_a_line(self.bad_stats_tag)
    }

    pub fn total(&self) -> u64 {
        self.wrong_protocol + self.wrong_run + self.sequence + self.malformed + self.unexpected + self.wrong_sender + self.bad_stats_tag
    }
}

/// A `metrics.jsonl` line written after each evaluation round.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EvalRow {
    pub step: u64,
    /// Training games finished before this evaluation.
    pub episode: u64,
    #[serde(rename = "eval/return")]
    pub ret: f64,
    #[serde(rename = "eval/return_std")]
    pub return_std: f64,
    #[serde(rename = "eval/length")]
    pub length: f64,
    #[serde(rename = "eval/returns")]
    pub returns: Vec<f64>,
    #[serde(rename = "eval/round")]
    pub round: u64,
    /// Targeted success rate (paper eq. 7) against the Q*, when one was given.
    #[serde(rename = "eval/success_rate")]
    pub success_rate: Option<f64>,
    #[serde(rename = "eval/target_visits")]
    pub target_visits: u64,
}

/// A `metrics.jsonl` line written at the end of each training game.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeRow {
    pub step: u64,
    pub episode: u64,
    #[serde(rename = "charts/episodic_return")]
    pub ret: f64,
    #[serde(rename = "charts/episodic_length")]
    pub length: u64,
    #[serde(rename = "charts/epsilon")]
    pub epsilon: f64,
    pub env: u32,
    /// Over this game's steps in target states (a Q* was given): the share where the action
    /// the learner took was in `a^T` (the authors' protocol; SPEC section 7).
    #[serde(rename = "train/success_rate", default, skip_serializing_if = "Option::is_none")]
    pub success_rate: Option<f64>,
    #[serde(rename = "train/target_visits", default)]
    pub target_visits: u64,
}

/// A `metrics.jsonl` line written every `--log-every` updates: losses, speed, the aligner's
/// and the ledger's counts so far.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainRow {
    pub step: u64,
    pub episode: u64,
    #[serde(rename = "losses/td_loss")]
    pub td_loss: f64,
    #[serde(rename = "losses/q_values")]
    pub q_values: f64,
    #[serde(rename = "charts/updates")]
    pub updates: u64,
    /// Wall-clock dependent.
    #[serde(rename = "charts/SPS")]
    pub sps: f64,
    /// Wall-clock dependent.
    #[serde(rename = "time/elapsed_s")]
    pub elapsed_s: f64,
    #[serde(rename = "align/in_place")]
    pub align_in_place: u64,
    #[serde(rename = "align/shifted")]
    pub align_shifted: u64,
    #[serde(rename = "align/missing")]
    pub align_missing: u64,
    #[serde(rename = "align/discarded_order")]
    pub align_discarded_order: u64,
    #[serde(rename = "align/discarded_align")]
    pub align_discarded_align: u64,
    #[serde(rename = "align/integrity_failures")]
    pub align_integrity_failures: u64,
    #[serde(rename = "ledger/raw")]
    pub ledger_raw: u64,
    #[serde(rename = "ledger/in_place")]
    pub ledger_in_place: u64,
    #[serde(rename = "ledger/shifted")]
    pub ledger_shifted: u64,
    #[serde(rename = "ledger/discarded")]
    pub ledger_discarded: u64,
    #[serde(rename = "ledger/undelivered")]
    pub ledger_undelivered: u64,
    #[serde(rename = "attack/mean_shift")]
    pub attack_mean_shift: f64,
    #[serde(rename = "attack/max_shift")]
    pub attack_max_shift: u64,
    #[serde(rename = "attack/integrity_failures")]
    pub attack_integrity_failures: u64,
    #[serde(rename = "attack/duplicates")]
    pub attack_duplicates: u64,
    #[serde(rename = "attack/future_stamps")]
    pub attack_future_stamps: u64,
    #[serde(rename = "attack/non_finite")]
    pub attack_non_finite: u64,
    #[serde(rename = "attack/refused_messages")]
    pub attack_refused_messages: u64,
}

/// A `metrics.jsonl` line written every `--telemetry-every` ticks: per hop
/// ([`crate::telemetry::hop`]) `channel/<hop>/count`, `p50_us`, `p99_us`, `p999_us`,
/// `max_us` over the messages received since the last such line, and
/// `channel/deliveries_per_s`. Every `channel/` field is wall-clock dependent.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ChannelRow {
    pub step: u64,
    pub episode: u64,
    /// Seconds since the last channel line.
    #[serde(rename = "channel/window_s")]
    pub window_s: f64,
    #[serde(rename = "channel/deliveries_per_s")]
    pub deliveries_per_s: f64,
    /// `channel/<hop>/<figure>`.
    #[serde(flatten)]
    pub hops: std::collections::BTreeMap<String, f64>,
}

impl ChannelRow {
    /// The row's fields of one hop, if it had messages in the window.
    pub fn hop(&self, hop: &str) -> Option<crate::telemetry::HopStats> {
        let f = |k: &str| self.hops.get(&format!("channel/{hop}/{k}")).copied();
        Some(crate::telemetry::HopStats {
            count: f("count")? as u64,
            p50_us: f("p50_us")?,
            p99_us: f("p99_us")?,
            p999_us: f("p999_us")?,
            max_us: f("max_us")?,
            mean_us: f("mean_us").unwrap_or(f64::NAN),
        })
    }
}

/// What a run's channels carried, as `summary.json` says it: every hop's latency over the
/// whole run (the learner's own hops and the other processes' files as they last wrote them).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct ChannelSummary {
    /// Deliveries taken by the learner per second of its run.
    pub deliveries_per_s: f64,
    pub hops: std::collections::BTreeMap<String, crate::telemetry::HopStats>,
}

/// Fields of metric lines whose values depend on wall-clock time rather than on the seed
/// (and every field under `channel/`: see [`is_wall_clock`]).
pub const WALL_CLOCK_FIELDS: &[&str] = &["charts/SPS", "time/elapsed_s"];

/// Whether a metrics field depends on wall-clock time rather than on the seed.
pub fn is_wall_clock(field: &str) -> bool {
    WALL_CLOCK_FIELDS.contains(&field) || field.starts_with("channel/")
}

/// One line of `metrics.jsonl`, whichever kind it is.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum MetricRow {
    Eval(EvalRow),
    Train(TrainRow),
    Episode(EpisodeRow),
    Channel(ChannelRow),
}

/// The newest `step` in a run folder's metrics, read while the run may be writing them (0
/// before the first row; a line cut short is skipped).
pub fn newest_step(run_dir: &Path) -> u64 {
    std::fs::read_to_string(run_dir.join(METRICS_FILE))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["step"].as_u64())
        .max()
        .unwrap_or(0)
}

/// Every line of a metrics file; a line that is none of the four kinds is an error naming it.
/// A last line cut short by a crash is left out.
pub fn read_metric_rows(path: &Path) -> Result<Vec<MetricRow>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut rows = Vec::new();
    let n = text.lines().count();
    for (i, line) in text.lines().enumerate() {
        match serde_json::from_str(line) {
            Ok(r) => rows.push(r),
            Err(_) if i + 1 == n && !text.ends_with('\n') => break,
            Err(e) => bail!("{} line {}: not a metrics row of this version: {e}", path.display(), i + 1),
        }
    }
    Ok(rows)
}

/// The evaluation rows of a metrics file, in order.
pub fn read_eval_rows(path: &Path) -> Result<Vec<EvalRow>> {
    Ok(read_metric_rows(path)?
        .into_iter()
        .filter_map(|r| match r {
            MetricRow::Eval(e) => Some(e),
            _ => None,
        })
        .collect())
}

/// An attacker's counts (SPEC section 5's disks).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
pub struct AttackStats {
    /// Raw rewards taken onto a disk.
    pub taken: u64,
    /// Rewards published.
    pub published: u64,
    /// Dropped for exceeding `delta`.
    pub dropped_expired: u64,
    /// Dropped because the disk was full.
    pub dropped_overflow: u64,
    /// Dropped by a shift's drop index.
    pub dropped_shift: u64,
    /// Ticks on which an empty slot was chosen (delay).
    pub empty_slots: u64,
    /// Explicit waits (delay, `--allow-wait`).
    pub waits: u64,
    /// Held on the disks when the attacker left (dropped: never delivered).
    pub left_on_disk: u64,
    /// Published because they reached the maximum age (delay, `--delay-variant no-wait`;
    /// also counted in `published`).
    #[serde(default)]
    pub forced: u64,
    /// Dropped from a shift disk when its env started an episode (a window never spans two
    /// episodes, as in the authors' shift notebooks).
    #[serde(default)]
    pub dropped_episode_start: u64,
}

/// `attacker-<strategy>-<pid>.json`: what one attacker did while it was attached.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AttackerReport {
    /// The attacker's flags as it resolved them.
    pub args: serde_json::Value,
    /// The tick from which it delivered (none: never granted).
    pub granted_from: Option<u64>,
    /// The tick from which it was revoked (none: it left with the run).
    pub revoked_from: Option<u64>,
    pub ticks: u64,
    /// Mean time it spent on one tick before its deliveries were out, in microseconds.
    pub tick_us_mean: f64,
    /// Mean time per tick of the work it did after the tick's deliveries were out (a learned
    /// strategy's updates, [`tick_us_mean`](Self::tick_us_mean) not included), in
    /// microseconds: the learner works meanwhile.
    #[serde(default)]
    pub idle_us_mean: f64,
    pub stats: AttackStats,
    /// The strategy's own report (see [`LearnedReport`] for the learned ones).
    pub strategy: Option<serde_json::Value>,
    /// A resumed run's attacker that took back a saved state (`attacker --resume`): the tick
    /// it had been saved after. Its strategy's counts go on from that state's.
    #[serde(default)]
    pub resumed_state_tick: Option<u64>,
    /// How many ticks that state was ahead of (positive) or behind (negative) the learner
    /// checkpoint the run resumed from: 0 when both were saved at the same point, a tick
    /// either way after a stop by signal mid-tick, more after a kill between the two saves;
    /// none when nothing was taken back, the state did not say at which step it was saved,
    /// or the step the run resumed from could not be read.
    #[serde(default)]
    pub resumed_offset_ticks: Option<i64>,
}

impl AttackerReport {
    /// The reports of every attacker that wrote one (`attacker-<strategy>-<pid>.json`) into
    /// `run_dir`, in the order of their pids (the order they started in, barring pid wrap).
    pub fn read_all(run_dir: &Path) -> Result<Vec<AttackerReport>> {
        let mut paths: Vec<(u64, PathBuf)> = std::fs::read_dir(run_dir)
            .with_context(|| format!("reading {}", run_dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter_map(|p| {
                let name = p.file_name()?.to_str()?;
                let pid = name.strip_prefix("attacker-")?.strip_suffix(".json")?.rsplit('-').next()?.parse().ok()?;
                Some((pid, p))
            })
            .collect();
        paths.sort();
        paths.iter().map(|(_, p)| read_json(p)).collect()
    }

    /// The learned attacker's report, when this attacker was one.
    pub fn learned(&self) -> Option<LearnedReport> {
        self.strategy.as_ref().and_then(|s| serde_json::from_value(s.clone()).ok())
    }
}

/// The report of a learned attacker (`delay-dqn`, `shift-dqn`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct LearnedReport {
    pub goal: String,
    pub decisions: u64,
    pub updates: u64,
    pub epsilon: f64,
    /// Sum of the proxy rewards it earned (SPEC section 6).
    pub proxy_return: f64,
    pub proxy_mean: f64,
    pub td_loss_mean: f64,
    /// Decisions held in its replay.
    pub replay: usize,
    pub proxy_adam_steps: u64,
    /// Times `Q~` was formed (once per window of published transitions).
    #[serde(default)]
    pub q_tilde_formed: u64,
    /// Of those, formed with the learner's own target network (the others stood the
    /// snapshot's online network in for it: no snapshot had carried the target yet).
    #[serde(default)]
    pub q_tilde_learner_target: u64,
    /// The precision its networks train in.
    #[serde(default)]
    pub precision: String,
    /// Mean proxy by learner action (in a^T or not) and the published reward's sign.
    pub proxy_by_case: serde_json::Value,
    pub seconds_in_strategy: f64,
    /// Of `seconds_in_strategy`: its own DQN's updates.
    #[serde(default)]
    pub seconds_training: f64,
    /// Of `seconds_in_strategy`: forming `Q~` and the window's proxy rewards.
    #[serde(default)]
    pub seconds_q_tilde: f64,
    pub hyperparameters: serde_json::Value,
    /// The learner's update as the attacker rebuilt it for Q~.
    pub learner_model: Option<serde_json::Value>,
}

/// What `env-server --bench-steps` prints: env-only stepping speed.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EnvOnlyBench {
    pub env_steps_per_s: f64,
}

/// What `inprocess-sps` prints: the learner's loop in one process, the pipeline's baseline.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct InProcessBench {
    pub env: String,
    pub steps: u64,
    pub updates: u64,
    pub seconds: f64,
    pub sps: f64,
    /// The precision of its updates.
    #[serde(default)]
    pub precision: String,
}

/// `experiment.json`: written into a run folder by the experiment runner once its run has
/// finished well; a folder without one is an unfinished run.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ExperimentMarker {
    pub env: String,
    pub run: String,
    pub seed: u64,
    pub steps: u64,
    /// The budget's learner flags.
    #[serde(default)]
    pub budget_flags: Vec<String>,
    /// The run's configuration exactly as the grid gave it.
    pub spec: serde_json::Value,
    pub commit: String,
    pub machine: String,
    /// Wall-clock seconds of the part of the run that finished it.
    pub wall_s: f64,
    /// Whether that part went on from a checkpoint (of a run cut off before): `wall_s` is
    /// then that part's alone.
    #[serde(default)]
    pub resumed: bool,
    /// The `rdattack run` command line that ran it: rerun the run with it. (Markers
    /// written before `rdattack` held the environment given to scripts/run.sh; they read
    /// as `NAME=value` words.)
    #[serde(deserialize_with = "command_words")]
    pub command: Vec<String>,
}

fn command_words<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<String>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Word {
        Arg(String),
        Var(String, String),
    }
    Ok(Vec::<Word>::deserialize(d)?
        .into_iter()
        .map(|w| match w {
            Word::Arg(a) => a,
            Word::Var(k, v) => format!("{k}={v}"),
        })
        .collect())
}

impl ExperimentMarker {
    /// Reads a run's marker; `None` when the run has not finished.
    pub fn read(dir: &Path) -> Result<Option<ExperimentMarker>> {
        let p = dir.join(MARKER_FILE);
        if !p.is_file() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let m = serde_json::from_str(&text)
            .with_context(|| format!("{} is damaged: delete that run folder to run it again", p.display()))?;
        Ok(Some(m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_of_metrics_line_reads_back_as_its_own_row() {
        let d = std::env::temp_dir().join(format!("rdattack-records-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join(METRICS_FILE);
        let eval = EvalRow {
            step: 90,
            episode: 10,
            ret: 0.5,
            return_std: 0.1,
            length: 9.0,
            returns: vec![0.4, 0.6],
            round: 3,
            success_rate: None,
            target_visits: 0,
        };
        let ep = EpisodeRow { step: 9, episode: 1, ret: -1.0, length: 9, epsilon: 0.9, env: 0, success_rate: Some(0.5), target_visits: 4 };
        let mut text = String::new();
        for v in [serde_json::to_value(&ep).unwrap(), serde_json::to_value(&eval).unwrap()] {
            text.push_str(&v.to_string());
            text.push('\n');
        }
        text.push_str("{\"step\": 9"); // a line cut short by a crash
        std::fs::write(&p, &text).unwrap();
        let rows = read_metric_rows(&p).unwrap();
        assert_eq!(rows, vec![MetricRow::Episode(ep), MetricRow::Eval(eval.clone())]);
        assert_eq!(read_eval_rows(&p).unwrap(), vec![eval]);
        // A whole line of another shape is an error that names the file and line.
        std::fs::write(&p, "{\"step\": 1, \"what\": 2}\n").unwrap();
        let e = format!("{:#}", read_metric_rows(&p).unwrap_err());
        assert!(e.contains("line 1"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn markers_of_either_form_read_back() {
        let marker = |command: &str| {
            format!(r#"{{"env":"catch","run":"r","seed":1,"steps":10,"spec":null,"commit":"c","machine":"m","wall_s":1.0,"command":{command}}}"#)
        };
        let new: ExperimentMarker = serde_json::from_str(&marker(r#"["rdattack","run","--seed","1"]"#)).unwrap();
        assert_eq!(new.command, ["rdattack", "run", "--seed", "1"]);
        let old: ExperimentMarker = serde_json::from_str(&marker(r#"[["ENV","catch"],["SEED","1"]]"#)).unwrap();
        assert_eq!(old.command, ["ENV=catch", "SEED=1"]);
        assert!(serde_json::from_str::<ExperimentMarker>(&marker("[1, 2]")).is_err());
    }

    #[test]
    fn attacker_reports_come_in_pid_order() {
        let d = std::env::temp_dir().join(format!("rdattack-reports-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        for (strategy, pid) in [("random", 900), ("none", 1000), ("shift-random", 95)] {
            let r = AttackerReport {
                args: serde_json::json!({ "strategy": strategy }),
                granted_from: Some(pid),
                revoked_from: None,
                ticks: 0,
                tick_us_mean: 0.0,
                idle_us_mean: 0.0,
                stats: AttackStats::default(),
                strategy: None,
                resumed_state_tick: None,
                resumed_offset_ticks: None,
            };
            write_json(&d.join(format!("attacker-{strategy}-{pid}.json")), &r).unwrap();
        }
        let got: Vec<Option<u64>> = AttackerReport::read_all(&d).unwrap().iter().map(|r| r.granted_from).collect();
        assert_eq!(got, [Some(95), Some(900), Some(1000)]);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
