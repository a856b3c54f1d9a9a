//! `rdattack watch RUN_ID`: a live view of a running pipeline, made only from the files
//! its processes write into the run folder (`metrics.jsonl`, `executors.jsonl`,
//! `summary.json`) and the env-server's live entry ([`LiveEntry`]). It opens no channel
//! and signals no process, so a watcher that hangs, is stopped or is killed changes
//! nothing in the run. On a terminal it redraws the screen a few times a second; without
//! one it prints a status line per interval.

use std::collections::VecDeque;
use std::io::{IsTerminal, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use clap::Args;
use common::records::{self, ChannelRow, ExecutorEvent, LiveEntry, MetricRow, Summary, TrainRow};
use common::telemetry::hop;

#[derive(Debug, Clone, Args)]
pub struct WatchArgs {
    /// The run id of a running pipeline (`rdattack run` prints it), or a run folder.
    pub run: String,
    /// Seconds between refreshes [default: 0.25 on a terminal, 2 otherwise].
    #[arg(long)]
    pub interval: Option<f64>,
    /// Status lines instead of the full-screen view, even on a terminal.
    #[arg(long)]
    pub lines: bool,
}

/// What the watcher has read so far.
struct View {
    dir: PathBuf,
    run_id: String,
    offset: u64,
    partial: String,
    returns: VecDeque<f64>,
    train_success: VecDeque<f64>,
    evals: VecDeque<f64>,
    eval_success: VecDeque<f64>,
    step: u64,
    episode: u64,
    train: Option<TrainRow>,
    channel: Option<ChannelRow>,
    executors: Vec<ExecutorEvent>,
}

fn push(q: &mut VecDeque<f64>, v: f64, cap: usize) {
    q.push_back(v);
    while q.len() > cap {
        q.pop_front();
    }
}

impl View {
    fn new(dir: PathBuf, run_id: String) -> View {
        View {
            dir,
            run_id,
            offset: 0,
            partial: String::new(),
            returns: VecDeque::new(),
            train_success: VecDeque::new(),
            evals: VecDeque::new(),
            eval_success: VecDeque::new(),
            step: 0,
            episode: 0,
            train: None,
            channel: None,
            executors: Vec::new(),
        }
    }

    /// Reads what was appended since the last look (from the start again if the file
    /// shrank: a resumed run rewrites it).
    fn refresh(&mut self) {
        let path = self.dir.join(records::METRICS_FILE);
        if let Ok(mut f) = std::fs::File::open(&path) {
            let len = f.metadata().map_or(0, |m| m.len());
            if len < self.offset {
                let (dir, id) = (self.dir.clone(), self.run_id.clone());
                *self = View::new(dir, id);
            }
            let mut text = String::new();
            if f.seek(SeekFrom::Start(self.offset)).is_ok() && f.read_to_string(&mut text).is_ok() {
                self.offset += text.len() as u64;
                let all = std::mem::take(&mut self.partial) + &text;
                let (done, rest) = match all.rfind('\n') {
                    Some(i) => (&all[..=i], &all[i + 1..]),
                    None => ("", all.as_str()),
                };
                self.partial = rest.to_string();
                for l in done.lines() {
                    if let Ok(row) = serde_json::from_str::<MetricRow>(l) {
                        self.take(row);
                    }
                }
            }
        }
        // This part of the run's events: those after its env-server started.
        let mut events = records::read_executor_events(&self.dir);
        if let Some(i) = events.iter().rposition(|e| e.event == "pipeline-start") {
            events.drain(..=i);
        }
        self.executors = events;
    }

    fn take(&mut self, row: MetricRow) {
        match row {
            MetricRow::Episode(e) => {
                (self.step, self.episode) = (e.step, e.episode);
                push(&mut self.returns, e.ret, 60);
                if let Some(s) = e.success_rate {
                    push(&mut self.train_success, s, 60);
                }
            }
            MetricRow::Eval(e) => {
                self.step = self.step.max(e.step);
                push(&mut self.evals, e.ret, 40);
                if let Some(s) = e.success_rate {
                    push(&mut self.eval_success, s, 40);
                }
            }
            MetricRow::Train(t) => {
                (self.step, self.episode) = (t.step, t.episode);
                self.train = Some(t);
            }
            MetricRow::Channel(c) => {
                self.step = self.step.max(c.step);
                self.channel = Some(c);
            }
        }
    }

    /// Who delivers now, and since which tick.
    fn executor_now(&self) -> String {
        match self.executors.last() {
            Some(e) if e.event == "attached" || e.event == "replaced" => format!("attacker `{}` since tick {}", e.strategy, e.tick),
            Some(e) => format!("honest (env-server) since tick {} ({})", e.tick, e.event),
            None => "honest (env-server) since the start".into(),
        }
    }

    /// Step, steps/s, games and updates.
    fn progress(&self, summary: Option<&Summary>) -> String {
        let t = self.train.as_ref();
        let total = summary.map(|s| format!(" / {}", s.total_timesteps)).unwrap_or_default();
        format!(
            "step {}{total} · {} steps/s · games {} · updates {}",
            summary.map_or(self.step, |s| s.global_step),
            t.map_or("-".into(), |t| format!("{:.0}", t.sps)),
            self.episode,
            t.map_or(0, |t| t.updates)
        )
    }

    /// The summary's ledger once the run has ended, else the last training row's.
    fn ledger(&self, summary: Option<&Summary>) -> String {
        match (summary, &self.train) {
            (Some(s), _) => {
                let l = &s.ledger;
                format!(
                    "raw {} · in place {} · shifted {} · discarded {} · undelivered {} · lost {} · reconciles {}",
                    l.raw, l.delivered_in_place, l.delivered_shifted, l.discarded_by_mitigation, l.dropped, l.lost, l.reconciles
                )
            }
            (None, Some(t)) => format!(
                "raw {} · in place {} · shifted {} · discarded {} · undelivered {}",
                t.ledger_raw, t.ledger_in_place, t.ledger_shifted, t.ledger_discarded, t.ledger_undelivered
            ),
            (None, None) => "- (no training row yet)".into(),
        }
    }

    /// Each hop's p50/p99 in the last channel row, and deliveries/s.
    fn latency(&self) -> String {
        self.channel.as_ref().map_or("- (no channel row yet)".into(), |c| {
            let hops: Vec<String> = hop::ALL
                .iter()
                .filter_map(|h| c.hop(h).map(|s| format!("{h} {:.0}/{:.0}", s.p50_us, s.p99_us)))
                .collect();
            format!("{} · deliveries/s {:.0}", hops.join(" · "), c.deliveries_per_s)
        })
    }

    fn screen(&self, state: &str, summary: Option<&Summary>) -> Vec<String> {
        let mut out = vec![format!("rdattack watch · run {} · {} · {state}", self.run_id, self.dir.display())];
        let t = self.train.as_ref();
        out.push(self.progress(summary));
        let mean = |q: &VecDeque<f64>, n: usize| {
            let k = q.len().min(n);
            (k > 0).then(|| q.iter().rev().take(k).sum::<f64>() / k as f64)
        };
        let show = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
        out.push(format!("training return  {:60}  last 20: {}", sparkline(&self.returns), show(mean(&self.returns, 20))));
        out.push(format!("eval return      {:60}  last: {}", sparkline(&self.evals), show(self.evals.back().copied())));
        if !self.eval_success.is_empty() || !self.train_success.is_empty() {
            out.push(format!(
                "success rate     eval {} (last {}) · train {} (last 20 games)",
                sparkline(&self.eval_success),
                show(self.eval_success.back().copied()),
                show(mean(&self.train_success, 20))
            ));
        }
        out.push(format!("executor now     {}", self.executor_now()));
        let hist: Vec<String> = self
            .executors
            .iter()
            .rev()
            .take(6)
            .rev()
            .map(|e| if e.strategy.is_empty() { format!("tick {} {}", e.tick, e.event) } else { format!("tick {} {} {}", e.tick, e.event, e.strategy) })
            .collect();
        out.push(format!("executor history {}", if hist.is_empty() { "none attached yet".into() } else { hist.join(" · ") }));
        let which = if summary.is_some() { "ledger (summary)" } else { "ledger          " };
        out.push(format!("{which} {}", self.ledger(summary)));
        out.push(format!("latency p50/p99 us {}", self.latency()));
        let refused = summary.map(|s| s.refused_messages.total()).or(t.map(|t| t.attack_refused_messages));
        out.push(format!("refused messages {}", refused.map_or("-".into(), |r| r.to_string())));
        out
    }

    fn line(&self, state: &str, summary: Option<&Summary>) -> String {
        format!(
            "[watch] {state} · {} · executor {} · ledger {} · latency {}",
            self.progress(summary),
            self.executor_now().replace("attacker `", "`"),
            self.ledger(summary),
            self.latency()
        )
    }
}

/// Up to 60 values as block characters, from the lowest to the highest of them.
fn sparkline(q: &VecDeque<f64>) -> String {
    const BARS: [char; 8] = ['▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'];
    let lo = q.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    q.iter()
        .map(|&v| if hi > lo { BARS[(((v - lo) / (hi - lo)) * 7.0).round() as usize] } else { BARS[3] })
        .collect()
}

/// Where the run is: the live entry of a run id, or a run folder.
fn locate(run: &str) -> Result<(PathBuf, String, Option<LiveEntry>)> {
    if let Some(e) = LiveEntry::read(run) {
        return Ok((e.run_dir.clone(), e.run_id.clone(), Some(e)));
    }
    let dir = Path::new(run);
    if dir.join(records::METRICS_FILE).is_file() || dir.join("env-server.json").is_file() {
        let id = std::fs::read_to_string(dir.join("env-server.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["run_id"].as_str().map(String::from))
            .unwrap_or_else(|| run.to_string());
        let entry = LiveEntry::read(&id).filter(|e| e.run_dir == std::fs::canonicalize(dir).unwrap_or_default());
        return Ok((dir.to_path_buf(), id, entry));
    }
    bail!(
        "no running pipeline has run id `{run}` (looked for {}) and it is not a run folder; \
         `rdattack run` prints the run id and the run folder when it starts",
        LiveEntry::path(run).display()
    )
}

pub fn watch(a: &WatchArgs) -> Result<i32> {
    let (dir, run_id, entry) = locate(&a.run)?;
    let tty = std::io::stdout().is_terminal() && !a.lines;
    let every = Duration::from_secs_f64(a.interval.unwrap_or(if tty { 0.25 } else { 2.0 }).max(0.02));
    let since = entry.as_ref().and_then(|e| std::fs::metadata(LiveEntry::path(&e.run_id)).and_then(|m| m.modified()).ok());
    let mut view = View::new(dir.clone(), run_id.clone());
    let mut out = std::io::stdout();
    let mut gone_since: Option<Instant> = None;
    loop {
        let started = Instant::now();
        view.refresh();
        let live = entry.as_ref().is_some_and(|e| LiveEntry::read(&e.run_id).is_some_and(|now| now.pid == e.pid) && common::proc::alive(e.pid));
        // A summary written by this part of the run (a resumed folder holds an older one).
        let summary = Summary::read(&dir).ok().filter(|_| {
            let written = std::fs::metadata(dir.join(records::SUMMARY_FILE)).and_then(|m| m.modified()).ok();
            since.is_none() || written >= since
        });
        if live {
            gone_since = None;
        } else if entry.is_some() {
            gone_since.get_or_insert_with(Instant::now);
        }
        let (state, done) = run_state(live, summary.as_ref().map(|s| s.status.as_str()), entry.is_some(), gone_since.map(|t| t.elapsed()));
        let shown = if live { None } else { summary.as_ref() };
        if tty {
            let mut screen = String::from("\x1b[H\x1b[2J");
            for l in view.screen(&state, shown) {
                screen.push_str(&l);
                screen.push_str("\r\n");
            }
            let _ = out.write_all(screen.as_bytes());
        } else {
            let _ = writeln!(out, "{}", view.line(&state, shown));
        }
        let _ = out.flush();
        if done {
            return Ok(if summary.is_some() { 0 } else { 1 });
        }
        std::thread::sleep(every.saturating_sub(started.elapsed()));
    }
}

/// How long a watcher waits for the summary once the env-server of the run it watches has
/// gone: on SIGINT or SIGTERM every process of the run gets the signal, and the
/// env-server can be gone while the learner is still saving its checkpoint and summary.
pub const SUMMARY_GRACE: Duration = Duration::from_secs(15);

/// What the watcher says of the run, and whether it is done watching: `live` whether its
/// env-server is running, `summary` the status of the summary this part of the run wrote, `has_entry`
/// whether it was found through a live entry (else it is a run folder), `gone_for` how long
/// ago that env-server was first seen gone.
fn run_state(live: bool, summary: Option<&str>, has_entry: bool, gone_for: Option<Duration>) -> (String, bool) {
    match (live, summary) {
        (true, _) => ("running".to_string(), false),
        (false, Some(status)) => (format!("the run has ended ({status})"), true),
        (false, None) if has_entry && gone_for.is_some_and(|g| g < SUMMARY_GRACE) => {
            ("its env-server has stopped; waiting for the learner's summary".to_string(), false)
        }
        (false, None) if has_entry => ("the run is gone: its env-server stopped without a summary".to_string(), true),
        (false, None) => ("not running".to_string(), true),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sparkline_spans_the_lowest_to_the_highest_value() {
        let q: VecDeque<f64> = [0.0, 0.5, 1.0].into_iter().collect();
        assert_eq!(sparkline(&q), "▁▅█");
        assert_eq!(sparkline(&[2.0, 2.0].into_iter().collect()), "▄▄");
    }

    #[test]
    fn a_watcher_waits_for_the_summary_a_while_after_the_env_server_has_gone() {
        let ended = "interrupted";
        let just_gone = Some(Duration::from_secs(1));
        let long_gone = Some(SUMMARY_GRACE + Duration::from_secs(1));
        assert_eq!(run_state(true, None, true, None), ("running".to_string(), false));
        let (waiting, done) = run_state(false, None, true, just_gone);
        assert!(waiting.contains("waiting for the learner's summary") && !done, "{waiting}");
        assert_eq!(run_state(false, Some(ended), true, just_gone), ("the run has ended (interrupted)".to_string(), true));
        let (gone, done) = run_state(false, None, true, long_gone);
        assert!(gone.contains("without a summary") && done, "{gone}");
        assert_eq!(run_state(false, None, false, None), ("not running".to_string(), true), "a run folder is read once");
    }

    #[test]
    fn the_executor_now_is_the_last_event() {
        let mut v = View::new(PathBuf::from("x"), "r".into());
        assert!(v.executor_now().starts_with("honest"));
        let ev = |tick, event: &str, strategy: &str| ExecutorEvent { tick, event: event.into(), strategy: strategy.into(), attacker: String::new(), unix_s: 0 };
        v.executors = vec![ev(10, "attached", "random"), ev(20, "replaced", "shift-random")];
        assert_eq!(v.executor_now(), "attacker `shift-random` since tick 20");
        v.executors.push(ev(30, "detached", "shift-random"));
        assert_eq!(v.executor_now(), "honest (env-server) since tick 30 (detached)");
    }
}
