//! Channel telemetry: the one-way latency of every message a process receives, from the
//! monotonic stamp in its header to the moment it was taken off the channel (same host:
//! [`crate::clock`]), per hop, into HDR histograms (1 ns to 60 s, 3 significant digits).
//!
//! The hops of a pipeline ([`hop`]): the env-server measures the learner's actions, an
//! attacker the raw rewards and the Q snapshots it reads, the learner the observations and
//! the deliveries. The env-server and each attacker keep their cumulative histograms in a
//! [`ChannelFile`] in the run folder (`channel-<process>.json`, rewritten about twice a
//! second and when it stops); the learner reads them when it writes a metrics row and
//! takes the difference since its last row, so `metrics.jsonl` has every hop's window. The
//! learner writes its own file when it stops; `rdattack run` sums every file into
//! `summary.json` once every process has stopped ([`totals`]).
//! A latency includes the time a message waited because its reader was busy: it is what
//! the pipeline saw, not the transport alone.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// The hops' names, as they appear in `channel/<hop>/...` metrics.
pub mod hop {
    /// Learner to env-server: the actions of a tick (measured by the env-server).
    pub const ACTIONS: &str = "actions";
    /// Env-server to executor: raw rewards (measured by an attacker).
    pub const RAW_REWARDS: &str = "raw_rewards";
    /// Executor to learner: deliveries (measured by the learner).
    pub const DELIVERIES: &str = "deliveries";
    /// Env-server to learner: observations (measured by the learner).
    pub const OBSERVATIONS: &str = "observations";
    /// Learner to attacker: Q snapshots (measured by an attacker; the stamp is taken before
    /// the weights are copied into the sample, so it includes that copy).
    pub const SNAPSHOTS: &str = "snapshots";
    /// Every hop, in pipeline order.
    pub const ALL: [&str; 5] = [ACTIONS, RAW_REWARDS, DELIVERIES, OBSERVATIONS, SNAPSHOTS];
}

/// The name prefix of the processes' files in a run folder.
pub const FILE_PREFIX: &str = "channel-";

/// Latency percentiles of one hop, in microseconds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct HopStats {
    pub count: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
}

impl HopStats {
    /// The figures of a histogram of nanoseconds.
    pub fn of(h: &Histogram<u64>) -> HopStats {
        let us = |v: u64| v as f64 / 1000.0;
        HopStats {
            count: h.len(),
            p50_us: us(h.value_at_quantile(0.5)),
            p99_us: us(h.value_at_quantile(0.99)),
            p999_us: us(h.value_at_quantile(0.999)),
            max_us: us(h.max()),
            mean_us: h.mean() / 1000.0,
        }
    }
}

fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("static bounds")
}

/// Histograms of latencies in ns, one per hop name.
#[derive(Debug, Clone, Default)]
pub struct Hops(BTreeMap<String, Histogram<u64>>);

impl Hops {
    pub fn new() -> Self {
        Hops(BTreeMap::new())
    }

    /// Records one latency (a clock step backwards is recorded as 1 ns; one past 60 s as 60 s).
    pub fn record(&mut self, hop: &str, sent_ns: u64, recv_ns: u64) {
        if !self.0.contains_key(hop) {
            self.0.insert(hop.to_string(), histogram());
        }
        let h = self.0.get_mut(hop).expect("inserted");
        h.saturating_record(recv_ns.saturating_sub(sent_ns).max(1));
    }

    /// Every hop's figures.
    pub fn stats(&self) -> BTreeMap<String, HopStats> {
        self.0.iter().filter(|(_, h)| !h.is_empty()).map(|(k, h)| (k.clone(), HopStats::of(h))).collect()
    }

    /// One hop's histogram.
    pub fn get(&self, hop: &str) -> Option<&Histogram<u64>> {
        self.0.get(hop)
    }

    /// Adds every hop of `other` into this one.
    pub fn add(&mut self, other: &Hops) {
        for (k, h) in &other.0 {
            let mine = self.0.entry(k.clone()).or_insert_with(histogram);
            // Same bounds on both sides: adding cannot fail.
            let _ = mine.add(h);
        }
    }

    /// Empties every histogram.
    pub fn reset(&mut self) {
        self.0.values_mut().for_each(Histogram::reset);
    }

    /// What was recorded in `self` since it held `earlier` (a process's cumulative
    /// histograms read twice); a hop that shrank (another process took the file's name)
    /// counts whole.
    pub fn since(&self, earlier: Option<&Hops>) -> Hops {
        let mut out = self.clone();
        if let Some(e) = earlier {
            for (k, h) in out.0.iter_mut() {
                if let Some(prev) = e.0.get(k) {
                    if prev.len() <= h.len() && h.subtract(prev).is_err() {
                        h.reset();
                    }
                }
            }
        }
        out
    }

    /// Per hop, the V2 serialisation of its histogram, in hex (a [`ChannelFile`]'s `hops`).
    fn encode(&self) -> BTreeMap<String, String> {
        let mut ser = V2Serializer::new();
        self.0
            .iter()
            .map(|(k, h)| {
                let mut buf = Vec::new();
                ser.serialize(h, &mut buf).expect("a histogram serialises into memory");
                (k.clone(), hex::encode(buf))
            })
            .collect()
    }

    fn decode(m: &BTreeMap<String, String>) -> Result<Hops> {
        let mut de = Deserializer::new();
        let mut out = BTreeMap::new();
        for (k, v) in m {
            let bytes = hex::decode(v).with_context(|| format!("hop {k}: not hex"))?;
            let h: Histogram<u64> = de.deserialize(&mut bytes.as_slice()).map_err(|e| anyhow::anyhow!("hop {k}: {e:?}"))?;
            out.insert(k.clone(), h);
        }
        Ok(Hops(out))
    }
}

/// `channel-<process>.json`: a process's cumulative histograms.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChannelFile {
    /// `env-server`, `attacker-<strategy>-<pid>`.
    pub process: String,
    /// Per hop, the V2 serialisation of its histogram of nanoseconds, in hex.
    pub hops: BTreeMap<String, String>,
}

impl ChannelFile {
    /// The histograms it holds.
    pub fn hops(&self) -> Result<Hops> {
        Hops::decode(&self.hops).with_context(|| format!("the channel file of {}", self.process))
    }

    /// Every process's file in `run_dir` (an unreadable or half-written one is left out:
    /// it is read again at the next row), by file name.
    pub fn read_all(run_dir: &Path) -> BTreeMap<String, Hops> {
        let Ok(entries) = std::fs::read_dir(run_dir) else { return BTreeMap::new() };
        let mut out = BTreeMap::new();
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if !(name.starts_with(FILE_PREFIX) && name.ends_with(".json")) {
                continue;
            }
            let parsed = std::fs::read_to_string(e.path())
                .ok()
                .and_then(|t| serde_json::from_str::<ChannelFile>(&t).ok())
                .and_then(|f| f.hops().ok());
            if let Some(h) = parsed {
                out.insert(name, h);
            }
        }
        out
    }
}

/// Every hop's figures over what the files in `run_dir` hold (each process's whole part).
pub fn totals(run_dir: &Path) -> BTreeMap<String, HopStats> {
    let mut all = Hops::new();
    for hops in ChannelFile::read_all(run_dir).values() {
        all.add(hops);
    }
    all.stats()
}

/// Removes the files of an earlier part of a run (a resumed run's folder), so the files
/// hold only the part that is starting.
pub fn clear(run_dir: &Path) -> std::io::Result<()> {
    let Ok(entries) = std::fs::read_dir(run_dir) else { return Ok(()) };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with(FILE_PREFIX) && name.ends_with(".json") {
            std::fs::remove_file(e.path())?;
        }
    }
    Ok(())
}

/// A receiving process's telemetry: records each message's latency and keeps its
/// [`ChannelFile`] up to date. Off (`--no-telemetry`), it records and writes nothing.
pub struct Recorder {
    hops: Hops,
    file: Option<(PathBuf, String)>,
    every: Duration,
    last: Instant,
    on: bool,
}

impl Recorder {
    /// `run_dir`: where the file goes (none: only in memory); `process`: its name.
    pub fn new(run_dir: Option<&Path>, process: &str, on: bool) -> Recorder {
        let file = run_dir.map(|d| (d.join(Self::file_name(process)), process.to_string()));
        Recorder { hops: Hops::new(), file, every: Duration::from_millis(500), last: Instant::now(), on }
    }

    /// Records one message of `hop` stamped `sent_ns`, received now.
    pub fn record(&mut self, hop: &str, sent_ns: u64) {
        if self.on {
            self.hops.record(hop, sent_ns, crate::clock::monotonic_ns());
        }
    }

    /// Records one message of `hop` stamped `sent_ns`, received at `recv_ns`.
    pub fn record_at(&mut self, hop: &str, sent_ns: u64, recv_ns: u64) {
        if self.on {
            self.hops.record(hop, sent_ns, recv_ns);
        }
    }

    /// The file's name in the run folder.
    pub fn file_name(process: &str) -> String {
        format!("{FILE_PREFIX}{process}.json")
    }

    /// Rewrites the file when half a second has passed since the last write.
    pub fn tick(&mut self) {
        if self.on && self.last.elapsed() >= self.every {
            self.last = Instant::now();
            if let Err(e) = self.write() {
                tracing::warn!("channel telemetry: {e:#}");
            }
        }
    }

    /// Writes the file now (through a rename: a reader never sees half of it).
    pub fn write(&self) -> Result<()> {
        match &self.file {
            Some((path, process)) if self.on => {
                crate::records::write_json(path, &ChannelFile { process: process.clone(), hops: self.hops.encode() })
            }
            _ => Ok(()),
        }
    }

    /// What it has recorded.
    pub fn hops(&self) -> &Hops {
        &self.hops
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_come_from_the_stamps_and_a_window_is_the_difference_of_two_reads() {
        let mut h = Hops::new();
        for us in 1..=100u64 {
            h.record(hop::DELIVERIES, 1_000_000, 1_000_000 + us * 1000);
        }
        let s = &h.stats()[hop::DELIVERIES];
        assert_eq!(s.count, 100);
        assert!((s.p50_us - 50.0).abs() < 0.1 && (s.max_us - 100.0).abs() < 0.1, "{s:?}");
        let earlier = Hops::decode(&h.encode()).unwrap();
        assert_eq!(earlier.stats(), h.stats(), "a histogram survives its file");
        for _ in 0..10 {
            h.record(hop::DELIVERIES, 0, 7_000_000);
        }
        let w = h.since(Some(&earlier)).stats();
        assert_eq!(w[hop::DELIVERIES].count, 10);
        assert!((w[hop::DELIVERIES].p50_us - 7000.0).abs() < 10.0, "{w:?}");
        // A clock that went back counts as 1 ns, not as a wrapped 584 years.
        let mut back = Hops::new();
        back.record(hop::ACTIONS, 10, 5);
        assert_eq!(back.stats()[hop::ACTIONS].max_us, 0.001);
    }

    #[test]
    fn a_recorder_writes_a_file_that_read_all_finds_and_off_records_nothing() {
        let dir = std::env::temp_dir().join(format!("rdattack-telemetry-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut r = Recorder::new(Some(&dir), "env-server", true);
        r.record(hop::ACTIONS, crate::clock::monotonic_ns());
        r.write().unwrap();
        std::fs::write(dir.join("channel-broken.json"), "{ half").unwrap();
        let all = ChannelFile::read_all(&dir);
        assert_eq!(all.keys().collect::<Vec<_>>(), ["channel-env-server.json"]);
        assert_eq!(all["channel-env-server.json"].stats()[hop::ACTIONS].count, 1);
        let mut off = Recorder::new(Some(&dir), "attacker-x", false);
        off.record(hop::RAW_REWARDS, 0);
        off.write().unwrap();
        assert!(off.hops().stats().is_empty() && !dir.join("channel-attacker-x.json").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
