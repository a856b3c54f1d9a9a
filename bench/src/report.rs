//! Histograms, per-process results, the cases and the table.

use crate::{run_case, Case, Transport, Wait};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

pub use common::telemetry::{HopStats, Hops};

/// What one process reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RoleResult {
    pub hops: BTreeMap<String, HopStats>,
    pub cpu_s: f64,
    pub wall_s: f64,
    pub ticks: u64,
}

impl RoleResult {
    pub fn new(hops: &Hops, started: std::time::Instant, cpu0: f64, ticks: u64) -> Self {
        RoleResult { hops: hops.stats(), cpu_s: crate::cpu_seconds() - cpu0, wall_s: started.elapsed().as_secs_f64(), ticks }
    }
}

/// One case's results.
#[derive(Debug, Clone, Serialize)]
pub struct CaseResult {
    pub name: String,
    pub case: Case,
    pub source: RoleResult,
    pub executor: Option<RoleResult>,
    pub sink: RoleResult,
    /// Rewards delivered per second (envs x ticks / the source's wall time).
    pub deliveries_per_s: f64,
    /// Frames per second.
    pub frames_per_s: f64,
}

impl CaseResult {
    pub fn read(case: &Case) -> Result<Self> {
        let load = |r: &str| -> Result<RoleResult> {
            let p = case.dir.join(format!("{r}.json"));
            Ok(serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?)?)
        };
        let source = load("Source")?;
        let sink = load("Sink")?;
        let executor = if case.strategy.is_some() { Some(load("Executor")?) } else { None };
        let per_s = (case.ticks * case.envs as u64) as f64 / source.wall_s;
        let frames_per_s = if case.frame_bytes > 0 { per_s } else { 0.0 };
        Ok(CaseResult { name: String::new(), case: case.clone(), source, executor, sink, deliveries_per_s: per_s, frames_per_s })
    }

    fn hop(&self, name: &str) -> Option<&HopStats> {
        self.sink.hops.get(name).or_else(|| self.executor.as_ref().and_then(|e| e.hops.get(name)))
    }

    fn cpu(&self) -> String {
        let pct = |r: &RoleResult| 100.0 * r.cpu_s / r.wall_s.max(1e-9);
        match &self.executor {
            Some(e) => format!("{:.0}/{:.0}/{:.0}", pct(&self.source), pct(e), pct(&self.sink)),
            None => format!("{:.0}/-/{:.0}", pct(&self.source), pct(&self.sink)),
        }
    }
}

/// The hop names.
pub const REWARD_E2E: &str = "reward: raw -> sink (in place)";
pub const RAW_HOP: &str = "raw -> executor";
pub const DELIVERY_HOP: &str = "delivery -> sink";
pub const FRAME_HOP: &str = "frame -> sink";

fn case(name: &str, ticks: u64, envs: usize, frame_bytes: usize, strategy: Option<&str>, wait: Wait, transport: Transport) -> (String, Case) {
    let run_id = format!("bench-{}-{}", std::process::id(), name.replace([' ', '/', ','], "_"));
    let dir = std::env::temp_dir().join(&run_id);
    (name.to_string(), Case { ticks, envs, frame_bytes, strategy: strategy.map(String::from), wait, transport, dir, run_id })
}

/// Runs every case, prints the table and the goals, writes `out`.
pub fn run_all(ticks: u64, throughput_ticks: u64, out: &Path) -> Result<()> {
    const F: usize = 84 * 84 * 4;
    use Transport::*;
    use Wait::*;
    let cases = vec![
        case("iox honest, spin", ticks, 1, F, None, Spin, Iox),
        case("iox none, spin", ticks, 1, F, Some("none"), Spin, Iox),
        case("iox random, spin", ticks, 1, F, Some("random"), Spin, Iox),
        case("iox shift-random, spin", ticks, 1, F, Some("shift-random"), Spin, Iox),
        case("iox honest, busy", ticks, 1, F, None, Busy, Iox),
        case("iox none, busy", ticks, 1, F, Some("none"), Busy, Iox),
        case("iox honest, event", ticks, 1, F, None, Event, Iox),
        case("iox none, event", ticks, 1, F, Some("none"), Event, Iox),
        case("uds honest", ticks, 1, F, None, Event, Uds),
        case("uds none", ticks, 1, F, Some("none"), Event, Uds),
        case("iox none, 64 envs, rewards only, spin", throughput_ticks, 64, 0, Some("none"), Spin, Iox),
        case("iox none, 64 envs, rewards only, busy", throughput_ticks, 64, 0, Some("none"), Busy, Iox),
        case("uds none, 64 envs, rewards only", throughput_ticks, 64, 0, Some("none"), Event, Uds),
    ];
    let mut results = Vec::new();
    for (name, c) in cases {
        eprintln!("[bench-channel] {name}: {} ticks x {} envs, {} frame bytes", c.ticks, c.envs, c.frame_bytes);
        let mut r = run_case(&c).with_context(|| format!("case `{name}`"))?;
        let _ = std::fs::remove_dir_all(&c.dir);
        r.name = name;
        results.push(r);
    }
    let fmt = |h: Option<&HopStats>| match h {
        Some(h) => format!("{:>7.1} {:>7.1} {:>8.1} {:>8.1}", h.p50_us, h.p99_us, h.p999_us, h.max_us),
        None => format!("{:>7} {:>7} {:>8} {:>8}", "-", "-", "-", "-"),
    };
    println!();
    println!("one-way latency in us: p50 p99 p99.9 max; CPU % of source/executor/sink");
    println!("{:40} | {:^33} | {:^33} | {:^33} | {:>11} | {:>11}", "case", REWARD_E2E, FRAME_HOP, RAW_HOP, "deliveries/s", "CPU %");
    for r in &results {
        println!(
            "{:40} | {} | {} | {} | {:>12.0} | {:>11}",
            r.name,
            fmt(r.hop(REWARD_E2E)),
            fmt(r.hop(FRAME_HOP)),
            fmt(r.hop(RAW_HOP)),
            r.deliveries_per_s,
            r.cpu()
        );
    }
    let get = |n: &str| results.iter().find(|r| r.name == n);
    let p50 = |n: &str, hop: &str| get(n).and_then(|r| r.hop(hop)).map(|h| h.p50_us);
    println!("\ngoals (2-core machine):");
    let mut goals = serde_json::Map::new();
    let mut goal = |name: &str, value: Option<f64>, target: f64, lower_is_better: bool, unit: &str| {
        let Some(v) = value else {
            println!("- {name}: not measured");
            return;
        };
        let met = if lower_is_better { v <= target } else { v >= target };
        let verdict = if met {
            "met".to_string()
        } else if lower_is_better {
            format!("MISSED by {:.2} {unit}", v - target)
        } else {
            format!("MISSED by {:.2} {unit}", target - v)
        };
        println!("- {name}: {v:.2} {unit} (goal {}{target} {unit}): {verdict}", if lower_is_better { "<= " } else { ">= " });
        goals.insert(name.into(), serde_json::json!({"value": v, "target": target, "met": met}));
    };
    let added = match (p50("iox none, busy", REWARD_E2E), p50("iox honest, busy", REWARD_E2E)) {
        (Some(a), Some(h)) => Some(a - h),
        _ => None,
    };
    goal("attacker hop added to the reward path, p50, busy-poll", added, 2.0, true, "us");
    let ratio = match (p50("uds honest", FRAME_HOP), p50("iox honest, spin", FRAME_HOP)) {
        (Some(u), Some(i)) => Some(u / i),
        _ => None,
    };
    goal("socket / iceoryx2 p50 for 28 KB frames (spin)", ratio, 10.0, false, "x");
    let best = ["iox none, 64 envs, rewards only, spin", "iox none, 64 envs, rewards only, busy"]
        .iter()
        .filter_map(|n| get(n).map(|r| r.deliveries_per_s))
        .fold(None, |a: Option<f64>, b| Some(a.map_or(b, |a| a.max(b))));
    goal("reward deliveries/s through the none attacker", best, 1_000_000.0, false, "/s");
    println!("- pipeline overhead over an in-process loop on pong: not measured by this benchmark (bench-sps)");
    let json = serde_json::json!({"cases": results, "goals": goals, "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0)});
    std::fs::write(out, serde_json::to_string_pretty(&json)?).with_context(|| format!("writing {}", out.display()))?;
    println!("\nresults: {}", out.display());
    Ok(())
}
