//! The learner's channel telemetry: the latency of the observations and deliveries it
//! receives, and, read from the run folder, the other processes' hops
//! ([`common::telemetry`]), written as a [`ChannelRow`] every `--telemetry-every` ticks and
//! as a [`ChannelSummary`] at the end.

use common::records::{ChannelRow, ChannelSummary};
use common::telemetry::{ChannelFile, Hops, Recorder};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

/// The learner's name among the processes' channel files.
const LEARNER: &str = "learner";

pub struct Channel {
    every: u64,
    run_dir: PathBuf,
    /// The learner's own hops: over the run (kept in its file when it stops), and since
    /// the last row.
    own: Recorder,
    window: Hops,
    /// The other processes' files as read at the last row.
    seen: BTreeMap<String, Hops>,
    deliveries: u64,
    deliveries_window: u64,
    started: Instant,
    window_started: Instant,
}

impl Channel {
    /// `every`: ticks between rows; 0 records nothing.
    pub fn new(run_dir: PathBuf, every: u64) -> Channel {
        let now = Instant::now();
        // A resumed run's folder holds the files of its earlier part; this part starts anew.
        if every > 0 {
            if let Err(e) = common::telemetry::clear(&run_dir) {
                tracing::warn!("channel telemetry: removing the earlier part's files: {e}");
            }
        }
        Channel {
            seen: BTreeMap::new(),
            every,
            own: Recorder::new(Some(&run_dir), LEARNER, every > 0),
            window: Hops::new(),
            run_dir,
            deliveries: 0,
            deliveries_window: 0,
            started: now,
            window_started: now,
        }
    }

    pub fn on(&self) -> bool {
        self.every > 0
    }

    /// The host clock for a receive time ([`Channel::record`]); 0, and no clock read, when
    /// telemetry is off.
    pub fn now(&self) -> u64 {
        if self.on() {
            common::clock::monotonic_ns()
        } else {
            0
        }
    }

    /// One message of `hop` stamped `sent_ns`, taken off its channel at `recv_ns`.
    pub fn record(&mut self, hop: &str, sent_ns: u64, recv_ns: u64) {
        if self.on() {
            self.own.record_at(hop, sent_ns, recv_ns);
            self.window.record(hop, sent_ns, recv_ns);
        }
    }

    /// A delivery taken as its tick's.
    pub fn delivery_taken(&mut self) {
        self.deliveries += 1;
        self.deliveries_window += 1;
    }

    /// Whether a row is due after tick `tick` (counted from 1).
    pub fn due(&self, tick: u64) -> bool {
        self.on() && tick > 0 && tick.is_multiple_of(self.every)
    }

    /// The row of the window that ends now; starts the next window.
    pub fn row(&mut self, step: u64, episode: u64) -> ChannelRow {
        let mut window = std::mem::take(&mut self.window);
        let files = ChannelFile::read_all(&self.run_dir);
        let own = Recorder::file_name(LEARNER);
        for (name, hops) in files.iter().filter(|(n, _)| **n != own) {
            window.add(&hops.since(self.seen.get(name)));
        }
        self.seen.extend(files);
        let secs = self.window_started.elapsed().as_secs_f64().max(1e-9);
        let mut fields = BTreeMap::new();
        for (hop, s) in window.stats() {
            let k = |f: &str| format!("channel/{hop}/{f}");
            fields.insert(k("count"), s.count as f64);
            fields.insert(k("p50_us"), s.p50_us);
            fields.insert(k("p99_us"), s.p99_us);
            fields.insert(k("p999_us"), s.p999_us);
            fields.insert(k("max_us"), s.max_us);
            fields.insert(k("mean_us"), s.mean_us);
        }
        let row = ChannelRow {
            step,
            episode,
            window_s: secs,
            deliveries_per_s: self.deliveries_window as f64 / secs,
            hops: fields,
        };
        window.reset();
        self.window = window;
        self.deliveries_window = 0;
        self.window_started = Instant::now();
        row
    }

    /// Writes the learner's own file and returns the run's figures so far: every file
    /// (the other processes' as they last wrote them; `rdattack run` sums them again once
    /// every process has stopped).
    pub fn summary(&mut self) -> ChannelSummary {
        if !self.on() {
            return ChannelSummary::default();
        }
        if let Err(e) = self.own.write() {
            tracing::warn!("channel telemetry: {e:#}");
        }
        ChannelSummary {
            deliveries_per_s: self.deliveries as f64 / self.started.elapsed().as_secs_f64().max(1e-9),
            hops: common::telemetry::totals(&self.run_dir),
        }
    }
}
