//! `rdattack watch`: driven under tmux against a running pipeline while an attacker is
//! attached, replaced and detached, the screen shows each executor in turn and, at the
//! end, the ledger of `summary.json`; a watcher killed with -9 changes nothing in the run.

use rdattack_tests::*;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// A tmux server of this test's own (its socket name), killed when dropped.
struct Tmux(String);

impl Tmux {
    fn start(name: &str, command: &str) -> Tmux {
        let t = Tmux(format!("rdattack-{name}-{}", std::process::id()));
        let ok = Command::new("tmux")
            .args(["-L", &t.0, "new-session", "-d", "-x", "220", "-y", "30", command])
            .status()
            .expect("running tmux (make setup installs it)");
        assert!(ok.success(), "tmux new-session failed");
        t
    }

    fn screen(&self) -> String {
        let o = Command::new("tmux").args(["-L", &self.0, "capture-pane", "-p"]).output().expect("tmux capture-pane");
        String::from_utf8_lossy(&o.stdout).to_string()
    }

    /// Waits until the screen has a line starting with `prefix` that contains `text`.
    fn wait_for(&self, prefix: &str, text: &str, limit: Duration) -> String {
        let start = Instant::now();
        loop {
            let s = self.screen();
            if s.lines().any(|l| l.starts_with(prefix) && l.contains(text)) {
                return s;
            }
            assert!(start.elapsed() < limit, "no `{prefix}` line with `{text}` within {limit:?}; the screen:\n{s}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux").args(["-L", &self.0, "kill-server"]).status();
    }
}

fn attacker(id: &str, strategy: &str, dir: &Path, live: &Path) -> std::process::Child {
    let mut c = Command::new(bin("attacker"));
    c.args(["--run-id", id, "--strategy", strategy]).arg("--run-dir").arg(dir).env("RDATTACK_LIVE_DIR", live);
    spawn(c)
}

#[test]
fn the_screen_follows_attach_replace_and_detach_and_ends_with_the_summarys_ledger() {
    let dir = scratch("watch");
    let live = scratch("watch-live");
    let id = run_id("watch");
    let mut run = pipeline("catch", 2, 200_000, &dir, "watch");
    run.env("RDATTACK_LIVE_DIR", &live);
    let run = spawn(run);
    let start = Instant::now();
    while !live.join(format!("{id}.json")).exists() {
        assert!(start.elapsed() < Duration::from_secs(30), "the env-server wrote no live entry");
        std::thread::sleep(Duration::from_millis(50));
    }
    let cmd = format!("env RDATTACK_LIVE_DIR={} {} watch {id}; sleep 600", live.display(), bin("rdattack").display());
    let tmux = Tmux::start("watch", &cmd);
    let limit = Duration::from_secs(30);
    tmux.wait_for("executor now", "honest (env-server) since the start", limit);
    let first = live_raw(&tmux.wait_for("ledger", "raw", limit));

    let mut a = attacker(&id, "random", &dir, &live);
    tmux.wait_for("executor now", "attacker `random` since tick", limit);
    let mut b = attacker(&id, "shift-random", &dir, &live);
    let s = tmux.wait_for("executor now", "attacker `shift-random` since tick", limit);
    assert!(s.contains("attached random") && s.contains("replaced shift-random"), "the history shows both:\n{s}");
    assert_eq!(exits_within(&mut a, limit).map(|s| s.success()), Some(true), "the replaced attacker leaves");
    signal_group(&b, Sig::Int);
    let later = live_raw(&tmux.wait_for("executor now", "honest (env-server) since tick", limit));
    assert_eq!(exits_within(&mut b, limit).map(|s| s.success()), Some(true), "the detached attacker leaves");
    assert!(later > first, "the live ledger moves with the run: raw {first}, then {later}");

    signal_group(&run, Sig::Int);
    let out = wait_with_watchdog(run, Duration::from_secs(60), "watched run");
    assert!(out.status.success(), "{}", stderr(&out));
    let end = tmux.wait_for("rdattack watch", "the run has ended (interrupted)", limit);
    let l = summary(&dir).ledger;
    let want = format!(
        "ledger (summary) raw {} · in place {} · shifted {} · discarded {} · undelivered {} · lost {} · reconciles {}",
        l.raw, l.delivered_in_place, l.delivered_shifted, l.discarded_by_mitigation, l.dropped, l.lost, l.reconciles
    );
    assert!(end.lines().any(|x| x.trim_end() == want), "the last screen shows the summary's ledger `{want}`:\n{end}");
    assert!(l.delivered_shifted > 0, "the attackers shifted rewards: {l:?}");
    assert!(l.raw >= later, "the live ledger never ran ahead of the final one: {later} > {}", l.raw);
}

/// The raw count of the live ledger line of a screen.
fn live_raw(screen: &str) -> u64 {
    let line = screen.lines().find(|l| l.starts_with("ledger ")).unwrap_or_else(|| panic!("no ledger line:\n{screen}"));
    let after = line.split("raw ").nth(1).unwrap_or_else(|| panic!("no raw count: {line}"));
    after.split_whitespace().next().and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("no raw count: {line}"))
}

#[test]
fn a_watcher_killed_with_sigkill_changes_nothing_in_the_run() {
    let live = scratch("watch-kill-live");
    let metrics = |name: &str, watched: bool| {
        let dir = scratch(name);
        let mut cmd = pipeline("catch", 5, 8_000, &dir, name);
        cmd.args(["--attack", "random"]).env("RDATTACK_LIVE_DIR", &live);
        let run = spawn(cmd);
        if watched {
            let entry = live.join(format!("{}.json", run_id(name)));
            let start = Instant::now();
            while !entry.exists() {
                assert!(start.elapsed() < Duration::from_secs(30), "the env-server wrote no live entry");
                std::thread::sleep(Duration::from_millis(20));
            }
            let seen = scratch(&format!("{name}-watcher")).join("stdout");
            let mut w = Command::new(bin("rdattack"));
            w.args(["watch", &run_id(name), "--lines", "--interval", "0.05"])
                .env("RDATTACK_LIVE_DIR", &live)
                .stdout(std::fs::File::create(&seen).unwrap());
            let mut w = w.spawn().expect("starting the watcher");
            let start = Instant::now();
            while !std::fs::read_to_string(&seen).unwrap_or_default().contains("[watch] running") {
                assert!(start.elapsed() < Duration::from_secs(30), "the watcher never showed the running pipeline");
                std::thread::sleep(Duration::from_millis(20));
            }
            assert!(w.try_wait().unwrap().is_none(), "the watcher is still watching");
            w.kill().unwrap();
            use std::os::unix::process::ExitStatusExt;
            assert_eq!(w.wait().unwrap().signal(), Some(9), "the watcher died by SIGKILL");
        }
        let out = wait_with_watchdog(run, Duration::from_secs(300), name);
        assert!(out.status.success(), "{}", stderr(&out));
        metrics_without_wall_clock(&dir)
    };
    let watched = metrics("watch-kill-1", true);
    let alone = metrics("watch-kill-2", false);
    assert!(watched.len() > 10);
    assert_eq!(watched, alone, "the same seed gives the same metrics, watched or not");
}
