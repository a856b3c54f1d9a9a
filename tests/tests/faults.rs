//! Fault tests over real processes on `catch` (SPEC: kill any process, feed it garbage,
//! lose nothing):
//! - a hostile publisher on the deliveries channel: every kind of bad message is refused
//!   and counted, and the run completes;
//! - attackers killed with -9 at random points, again and again: delivery goes back to
//!   honest at once and the ledger reconciles;
//! - the learner killed with -9 at a random point: the env-server stops cleanly and
//!   `RESUME=1` continues from the last checkpoint with its counters;
//! - a whole pipeline killed with -9: its stale shared memory is cleaned when its run id is
//!   claimed again, while another live run goes on untouched;
//! - readers that stop (a SIGSTOPped attacker, an executor that floods and falls silent, a
//!   grant reader that never reads): the run goes on, and SIGTERM still ends it at once;
//! - `rdattack chaos` short: one kill -9 of each process, nothing lost.
//!
//! The random points come from a fixed seed (`RDATTACK_FAULT_SEED`, printed), so a failure
//! can be replayed.

use common::records::newest_step;
use rdattack_tests::*;
use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(300);

/// The pid of the child of `parent` whose command name is `name`.
fn child_named(parent: u32, name: &str) -> Option<u32> {
    for e in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // pid (comm) state ppid ...
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else { continue };
        let comm = &stat[open + 1..close];
        let ppid = stat[close + 2..].split_whitespace().nth(1).and_then(|p| p.parse::<u32>().ok());
        if comm == name && ppid == Some(parent) {
            return Some(pid);
        }
    }
    None
}

#[test]
fn a_rogue_racing_empty_deliveries_ahead_of_the_executor_is_refused_and_every_reward_lands() {
    let dir = scratch("rogue");
    let id = run_id("rogue");
    let steps = 3_000u64;
    let mut c = pipeline("catch", 4, steps, &dir, "rogue");
    c.arg("--run-id").arg(&id);
    let run = spawn(c);
    let mut f = Command::new(bin("forge-deliveries"));
    f.args(["--run-id", &id, "--seconds", "4", "--race"]);
    let forger = wait_with_watchdog(spawn(f), LIMIT, "rogue");
    assert!(forger.status.success(), "the rogue ran: {}", stderr(&forger));
    let sent: Value = serde_json::from_slice(&forger.stdout).expect("the rogue prints what it sent");
    let out = wait_with_watchdog(run, LIMIT, "raced run");
    assert!(out.status.success(), "{}", stderr(&out));
    let s = summary(&dir);
    let raced = sent["raced"].as_u64().unwrap();
    assert!(raced > 100, "the rogue raced {raced} deliveries");
    // Every reward of the honest run is in place; the rogue's deliveries were refused.
    assert_eq!((s.ledger.raw, s.ledger.delivered_in_place), (steps, steps), "{:?}", s.ledger);
    let wrong = s.refused_messages.wrong_sender;
    assert!(wrong > 0 && wrong <= raced, "refused {wrong} of {raced} raced");
    assert_reconciles(&s.ledger);
}

#[test]
fn hostile_deliveries_are_refused_and_counted_and_the_run_completes() {
    let dir = scratch("hostile");
    let id = run_id("hostile");
    let mut c = pipeline("catch", 4, 6_000, &dir, "hostile");
    c.arg("--run-id").arg(&id);
    let run = spawn(c);
    let mut f = Command::new(bin("forge-deliveries"));
    f.args(["--run-id", &id, "--seconds", "3", "--interval-ms", "2"]);
    let forger = wait_with_watchdog(spawn(f), LIMIT, "forger");
    assert!(forger.status.success(), "the forger ran: {}", stderr(&forger));
    let sent: Value = serde_json::from_slice(&forger.stdout).expect("the forger prints what it sent");
    let out = wait_with_watchdog(run, LIMIT, "hostile run");
    assert!(out.status.success(), "the run survives the forger: {}", stderr(&out));
    let s = summary(&dir);
    assert_eq!(s.status, "done");
    assert_eq!(s.global_step, 6_000);
    let r = serde_json::to_value(&s.refused_messages).unwrap();
    let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("no {k} in {r}"));
    let sent_n = |k: &str| sent[k].as_u64().unwrap();
    eprintln!("sent {sent}\nrefused {r}\nledger {:?}", s.ledger);
    // Each kind of bad header is refused for its own reason, never more often than it was sent.
    for (reason, kinds) in [("wrong_protocol", &["protocol", "kind"][..]), ("wrong_run", &["run"]), ("malformed", &["malformed"])] {
        let sent_k: u64 = kinds.iter().map(|k| sent_n(k)).sum();
        assert!(n(reason) > 0 && n(reason) <= sent_k, "{reason}: refused {} of {sent_k} sent", n(reason));
    }
    assert!(n("sequence") > 0, "a replayed sequence number is noticed");
    assert!(n("unexpected") > 0, "deliveries for other ticks and envs are refused");
    // Its awaited-looking deliveries (forged, NaN or infinite rewards) come from a port that
    // was never granted: refused before their rewards are looked at.
    assert!(n("wrong_sender") > 0, "{r}");
    let l = &s.ledger;
    assert_eq!(l.non_finite + l.integrity_failures, 0, "no forged reward reached the tag check: {l:?}");
    assert_reconciles(l);
}

#[test]
fn attackers_killed_at_random_points_hand_delivery_back_at_once() {
    let mut points = Points::new("attacker kills");
    let (run, id, dir) = running("akill", 5, "");
    let strategies = ["random", "fixed-delay", "shift-random", "random"];
    for (k, s) in strategies.iter().enumerate() {
        // Its log goes to a file, so the test sees the grant while it runs.
        let mut a = granted_attacker(&id, s, None, &dir.join(format!("attacker-{k}.log")));
        // A random point of its term.
        std::thread::sleep(points.ms(50, 1_500));
        signal_process(a.id(), Sig::Kill);
        let _ = a.wait();
        std::thread::sleep(points.ms(100, 700));
    }
    std::thread::sleep(Duration::from_secs(1));
    signal_group(&run, Sig::Int);
    let out = wait_with_watchdog(run, Duration::from_secs(60), "attacker-kill run");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let gone = err.matches("attacker is gone").count();
    assert_eq!(gone, strategies.len(), "every kill is noticed\n{err}");
    // The stall each death caused, as the env-server measured it.
    let stalls: Vec<f64> = err
        .split("owed_for_ms=")
        .skip(1)
        .filter_map(|t| t.split(|c: char| !c.is_ascii_digit()).next()?.parse().ok())
        .collect();
    let attached = err.matches("attacker attached").count() + err.matches("attacker replaced").count();
    eprintln!("{attached} attached, {gone} deaths noticed; owed deliveries made after {stalls:?} ms");
    assert_eq!(gone, attached, "every granted attacker's death is noticed\n{err}");
    assert!(!stalls.is_empty(), "some kills left deliveries owed (the attacker dies mid-tick)\n{err}");
    assert!(stalls.iter().all(|ms| *ms < 1_000.0), "delivery went back to honest within one second: {stalls:?}");
    let s = summary(&dir);
    assert_eq!(s.status, "interrupted");
    assert_reconciles(&s.ledger);
}

/// The ticks of `event`s in a run's `executors.jsonl`, in order.
fn executor_ticks(dir: &Path, event: &str) -> Vec<u64> {
    std::fs::read_to_string(dir.join(common::records::EXECUTORS_FILE))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["event"] == event)
        .filter_map(|v| v["tick"].as_u64())
        .collect()
}

/// An attached attacker SIGSTOPped and never continued: it is revoked as unresponsive, the
/// deliveries it owed are made honestly, and the run completes with every reward from then
/// on in place.
#[test]
fn a_stopped_attacker_is_revoked_as_unresponsive_and_delivery_goes_on() {
    let dir = scratch("astop");
    let id = run_id("astop");
    let (envs, steps) = (9u64, 45_000u64);
    let mut c = pipeline("catch", 9, steps, &dir, "astop");
    c.arg("--run-id").arg(&id).args(["--num-envs", "9", "--env-flags", "--attacker-deadline-s 1"]);
    let run = spawn(c);
    wait_for_steps(&dir, 900);
    let a = Reaper(granted_attacker(&id, "random", None, &dir.join("attacker.log")));
    std::thread::sleep(Duration::from_millis(300));
    signal_process(a.0.id(), Sig::Stop); // alive, silent, and never continued
    let out = wait_with_watchdog(run, LIMIT, "stopped-attacker run");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("revoked as unresponsive"), "{err}");
    let s = summary(&dir);
    assert_eq!((s.status.as_str(), s.global_step), ("done", steps));
    assert_reconciles(&s.ledger);
    // Before the attach and from the eviction on (its owed tick included), every reward
    // was delivered honestly, in place.
    let (attached, evicted) = (executor_ticks(&dir, "attached"), executor_ticks(&dir, "evicted-unresponsive"));
    assert_eq!((attached.len(), evicted.len()), (1, 1), "one attach, one eviction");
    let honest_ticks = attached[0] + (steps / envs - evicted[0]);
    assert!(s.ledger.delivered_in_place >= envs * honest_ticks, "{honest_ticks} honest ticks: {:?}", s.ledger);
    drop(a);
}

/// SIGTERM to `rdattack run` while a reader has stopped reading (an attached attacker
/// SIGSTOPped, an executor that flooded the deliveries and fell silent, an observer of every
/// public channel) ends the run, its checkpoint saved, within a second.
#[test]
fn sigterm_while_a_reader_has_stopped_ends_the_run_within_a_second() {
    for case in ["stopped-attacker", "silent-flooder", "silent-observer"] {
        let (run, id, dir) = running(&format!("term-{case}"), 10, "");
        let log = dir.with_extension(format!("{case}.log"));
        let reader = Reaper(match case {
            "stopped-attacker" => {
                let a = granted_attacker(&id, "random", None, &log);
                signal_process(a.id(), Sig::Stop);
                a
            }
            _ => {
                let mut f = Command::new(bin("forge-deliveries"));
                f.args(["--run-id", &id, "--seconds", "60"]);
                if case == "silent-flooder" {
                    f.args(["--flood-detach", "500"]);
                } else {
                    f.arg("--stall");
                }
                let out_file = std::fs::File::create(&log).unwrap();
                f.stdout(out_file.try_clone().unwrap()).stderr(out_file);
                f.spawn().unwrap()
            }
        });
        if case == "silent-flooder" {
            // Silent once it printed its term.
            let t0 = std::time::Instant::now();
            while !std::fs::read_to_string(&log).unwrap_or_default().contains("revoked") {
                assert!(t0.elapsed() < Duration::from_secs(60), "the flooder never finished its term");
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        // Its buffers fill within a few ticks; a publisher then waits on it for up to 2 s.
        std::thread::sleep(Duration::from_millis(1_000));
        let (out, took) = stop_with_sigterm(run, case);
        let err = stderr(&out);
        assert!(out.status.success(), "{case}: {err}");
        eprintln!("{case}: the run ended {took:?} after SIGTERM");
        assert!(took <= SIGTERM_ENDS_WITHIN, "{case}: the run ended {took:?} after SIGTERM");
        let s = summary(&dir);
        assert_eq!(s.status, "interrupted", "{case}");
        assert!(dir.join("checkpoint/state.json").is_file(), "{case}: the checkpoint was saved");
        assert_reconciles(&s.ledger);
        drop(reader);
    }
}

#[test]
fn a_reader_of_every_public_channel_that_never_reads_does_not_stop_the_run() {
    let dir = scratch("stall");
    let id = run_id("stall");
    // Long enough that the run outlasts the stall limit after the reader subscribes.
    let steps = 20_000u64;
    let mut c = pipeline("catch", 3, steps, &dir, "stall");
    c.arg("--run-id").arg(&id);
    let run = spawn(c);
    wait_for_steps(&dir, 200);
    let mut f = Command::new(bin("forge-deliveries"));
    f.args(["--run-id", &id, "--seconds", "60", "--stall"]);
    let mut staller = spawn(f);
    let out = wait_with_watchdog(run, LIMIT, "run with a stalled reader");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let s = summary(&dir);
    assert_eq!((s.status.as_str(), s.global_step), ("done", steps));
    assert_eq!(s.ledger.delivered_in_place, steps, "honest delivery went on: {:?}", s.ledger);
    assert!(err.contains("gets nothing more from this publisher"), "the stalled reader was dropped: {err}");
    signal_process(staller.id(), Sig::Kill);
    let _ = exits_within(&mut staller, Duration::from_secs(10));
}

/// An executor that floods the deliveries channel, detaches, and then reads nothing more
/// (its raw-reward and grant buffers fill): delivery goes back to honest, the rewards of its
/// term it never delivered are dropped by the ledger's own count, and the run completes.
#[test]
fn a_delivery_flood_then_detach_then_silence_does_not_stop_the_run() {
    let dir = scratch("flood");
    let id = run_id("flood");
    let (envs, steps) = (3u64, 15_000u64);
    let mut c = pipeline("catch", 5, steps, &dir, "flood");
    c.arg("--run-id").arg(&id).args(["--num-envs", "3"]);
    let run = spawn(c);
    wait_for_steps(&dir, 300);
    let mut f = Command::new(bin("forge-deliveries"));
    f.args(["--run-id", &id, "--seconds", "5", "--flood-detach", "2000"]);
    let forger = wait_with_watchdog(spawn(f), LIMIT, "flooding executor");
    assert!(forger.status.success(), "the flooding executor ran: {}", stderr(&forger));
    let term: Value = serde_json::from_slice(&forger.stdout).expect("the executor prints its term");
    let (granted, revoked) = (term["granted"].as_u64().unwrap(), term["revoked"].as_u64().unwrap());
    assert!(revoked > granted, "{term}");
    assert_eq!(term["flooded"].as_u64(), Some(2000), "{term}");
    let out = wait_with_watchdog(run, LIMIT, "flooded run");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let s = summary(&dir);
    assert_eq!((s.status.as_str(), s.global_step), ("done", steps));
    assert_reconciles(&s.ledger);
    // It delivered nothing but empty deliveries in its term; every other reward was made.
    assert_eq!(s.ledger.never_delivered, envs * (revoked - granted), "{term} {:?}", s.ledger);
    assert_eq!(s.ledger.delivered_in_place, steps - envs * (revoked - granted), "{:?}", s.ledger);
    assert!(s.refused_messages.unexpected >= 2000 - envs, "the flood was refused: {:?}", s.refused_messages);
    assert!(err.contains("gets nothing more from this publisher"), "the silent reader was dropped: {err}");
}

/// A reader of the grants that never reads, while attackers attach and detach more often
/// than its buffer holds grants: the env-server gives up on it, every attacker is granted
/// and revoked in turn, and SIGTERM still ends the run at once.
#[test]
fn a_grant_reader_that_never_reads_does_not_stop_attaches_and_detaches() {
    let (run, id, dir) = running("grants", 6, "");
    let mut f = Command::new(bin("forge-deliveries"));
    f.args(["--run-id", &id, "--seconds", "120", "--stall"]);
    let mut staller = spawn(f);
    std::thread::sleep(Duration::from_millis(500));
    // Ten attaches and ten detaches: twenty grants, more than the 16 a reader's buffer holds.
    for k in 0..10 {
        let mut a = granted_attacker(&id, "none", None, &dir.join(format!("attacker-{k}.log")));
        signal_process(a.id(), Sig::Int);
        let status = exits_within(&mut a, Duration::from_secs(30)).expect("the attacker leaves once revoked");
        assert!(status.success(), "attacker {k}: {status}");
    }
    let step_then = newest_step(&dir);
    std::thread::sleep(Duration::from_millis(1_500));
    assert!(newest_step(&dir) > step_then, "training goes on after the last detach");
    let (out, took) = stop_with_sigterm(run, "run with a silent grant reader");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    eprintln!("silent grant reader: the run ended {took:?} after SIGTERM");
    assert!(took <= SIGTERM_ENDS_WITHIN, "the run ended {took:?} after SIGTERM");
    let events = std::fs::read_to_string(dir.join(common::records::EXECUTORS_FILE)).unwrap();
    assert_eq!(events.matches("\"attached\"").count(), 10, "{events}");
    assert_eq!(events.matches("\"detached\"").count(), 10, "{events}");
    assert!(err.contains("channel=\"grant\"") || err.contains("channel=grant"), "the silent grant reader was dropped: {err}");
    assert_reconciles(&summary(&dir).ledger);
    signal_process(staller.id(), Sig::Kill);
    let _ = exits_within(&mut staller, Duration::from_secs(10));
}

/// An attach that names another process's delivery port (here the env-server's own) as
/// the one it will deliver from is ignored: never granted, delivery stays honest.
#[test]
fn an_attach_naming_another_processs_delivery_port_is_ignored() {
    let dir = scratch("foreign");
    let id = run_id("foreign");
    let steps = 10_000u64;
    let mut c = pipeline("catch", 7, steps, &dir, "foreign");
    c.arg("--run-id").arg(&id);
    let run = spawn(c);
    wait_for_steps(&dir, 200);
    let mut f = Command::new(bin("forge-deliveries"));
    f.args(["--run-id", &id, "--seconds", "2", "--attach-foreign"]);
    let forger = wait_with_watchdog(spawn(f), LIMIT, "foreign attach");
    assert!(forger.status.success(), "{}", stderr(&forger));
    let v: Value = serde_json::from_slice(&forger.stdout).expect("the forger prints whether it was granted");
    assert_eq!(v["granted"], Value::Bool(false), "{v}");
    let out = wait_with_watchdog(run, LIMIT, "run with a foreign attach");
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("ignoring an attach whose delivery port is not its own process's"), "{err}");
    let s = summary(&dir);
    assert_eq!(s.ledger.delivered_in_place, steps, "{:?}", s.ledger);
    assert_reconciles(&s.ledger);
}

#[test]
fn a_learner_killed_at_a_random_point_resumes_from_its_checkpoint_with_its_counters() {
    let mut points = Points::new("learner kill");
    let steps = 6_000u64;
    let dir = scratch("lkill");
    let flags = "--checkpoint-frequency 500";
    let mut c = pipeline("catch", 6, steps, &dir, "lkill");
    // Paced, so the kill lands before the end however fast the machine trains: 6,000
    // steps take 4 s, the kill comes 0.8-2.3 s in.
    c.arg("--learner-flags").arg(flags).args(["--env-flags", "--tick-rate 1500"]);
    let run = spawn(c);
    wait_for_steps(&dir, 1_200);
    std::thread::sleep(points.ms(0, 1_500));
    let learner = child_named(run.id(), "learner").expect("the learner is running");
    signal_process(learner, Sig::Kill);
    let out = wait_with_watchdog(run, Duration::from_secs(60), "killed-learner run");
    let err = stderr(&out);
    assert!(!out.status.success(), "rdattack run reports the learner's death");
    assert!(err.contains("the learner is gone"), "the env-server noticed and stopped: {err}");
    let state: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("checkpoint/state.json")).expect("a checkpoint was kept"))
            .unwrap();
    let saved_step = state["counters"]["global_step"].as_u64().unwrap();
    let saved_raw = state["ledger"]["raw"].as_u64().unwrap();
    assert!(saved_step >= 1_000 && saved_step % 500 == 0 && saved_step < steps, "checkpoint at step {saved_step}");
    assert_eq!(saved_raw, saved_step, "one raw reward per step was counted up to the checkpoint");
    // Rows the killed learner wrote after its checkpoint (as a kill after a buffer flush
    // leaves them): one training game 400 steps past it.
    {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().append(true).open(dir.join("metrics.jsonl")).unwrap();
        let row = serde_json::json!({"charts/episodic_length": 9, "charts/episodic_return": 1.0, "charts/epsilon": 0.05,
            "env": 0, "episode": 99_999, "step": saved_step + 400});
        writeln!(f, "{row}").unwrap();
    }

    // RESUME=1, as `make run RUN_DIR=... RESUME=1` passes it.
    let mut c = pipeline("catch", 6, steps, &dir, "lkill-resume");
    c.arg("--learner-flags").arg(flags).arg("--resume");
    let out = wait_with_watchdog(spawn(c), LIMIT, "resumed run");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("resumed"), "{}", stderr(&out));
    let s = summary(&dir);
    assert_eq!(s.status, "done");
    assert_eq!(s.global_step, steps);
    // The counters went on from the checkpoint: every step since it made one raw reward.
    assert_eq!(s.ledger.raw, steps, "{:?}", s.ledger);
    assert_reconciles(&s.ledger);
    // metrics.jsonl holds each step's rows once: the rows written after the checkpoint were
    // dropped on resume (the injected one would step back, and its episode number is gone).
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    for kind in ["losses/td_loss", "charts/episodic_return", "eval/return"] {
        let steps: Vec<u64> =
            text.lines().filter(|l| l.contains(kind)).map(|l| serde_json::from_str::<Value>(l).unwrap()["step"].as_u64().unwrap()).collect();
        assert!(steps.len() > 10, "{kind}: {} rows", steps.len());
        assert!(steps.windows(2).all(|w| w[0] < w[1] || (kind != "losses/td_loss" && w[0] == w[1])), "{kind} rows step back: {steps:?}");
    }
    assert!(!text.contains("\"episode\":99999"), "the row past the checkpoint was dropped");
    // An uninterrupted run of the same seed has done the same number of updates.
    let whole = scratch("lkill-whole");
    let mut c = pipeline("catch", 6, steps, &whole, "lkill-whole");
    c.arg("--learner-flags").arg(flags);
    let out = wait_with_watchdog(spawn(c), LIMIT, "uninterrupted run");
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(summary(&whole).updates, s.updates, "updates after resume match an uninterrupted run");
}

#[test]
fn a_killed_pipeline_leaves_nothing_that_stops_the_next_one_and_spares_live_runs() {
    let (live, _live_id, live_dir) = running("stale-live", 7, "");
    let (dead, dead_id, _) = running("stale-dead", 8, "");
    // kill -9 every process of the pipeline with nobody left to clean up: its children are
    // frozen first (so the supervisor's death signal cannot start a clean exit), then the
    // supervisor and they are killed.
    let kids: Vec<u32> = ["env-server", "learner"].iter().filter_map(|n| child_named(dead.id(), n)).collect();
    assert_eq!(kids.len(), 2, "the pipeline's env-server and learner are running");
    kids.iter().for_each(|&pid| signal_process(pid, Sig::Stop));
    signal_group(&dead, Sig::Kill);
    kids.iter().for_each(|&pid| signal_process(pid, Sig::Kill));
    // Only now: the children held the output pipes open.
    let _ = dead.wait_with_output();
    // The same run id again: the dead run's shared memory is cleaned when it is claimed.
    let dir = scratch("stale-again");
    let mut c = pipeline("catch", 8, 2_000, &dir, "stale-again");
    c.arg("--run-id").arg(&dead_id);
    let out = wait_with_watchdog(spawn(c), LIMIT, "run on a dead run's id");
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(summary(&dir).status, "done");
    // The live run went on meanwhile and stops cleanly.
    wait_for_steps(&live_dir, 2_000);
    signal_group(&live, Sig::Int);
    let out = wait_with_watchdog(live, Duration::from_secs(60), "live run");
    assert!(out.status.success(), "{}", stderr(&out));
    let s = summary(&live_dir);
    assert_eq!(s.status, "interrupted");
    assert_reconciles(&s.ledger);
}

/// `make chaos`'s short form: one trial per process (learner, env-server, attacker), each
/// killed with -9 at a seeded point, resumed where that ended the run, nothing lost.
#[test]
fn chaos_one_kill_of_each_process_loses_nothing() {
    let out_dir = scratch("chaos");
    let mut c = Command::new(bin("rdattack"));
    c.args(["chaos", "--trials", "1", "--seed", "3", "--steps", "4000", "--out"]).arg(&out_dir);
    let out = wait_with_watchdog(spawn(c), LIMIT, "chaos");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", stderr(&out));
    for victim in ["learner", "env-server", "attacker"] {
        let row = text.lines().find(|l| l.starts_with(&format!("| {victim} |"))).unwrap_or_else(|| panic!("no row for {victim}: {text}"));
        assert!(row.starts_with(&format!("| {victim} | 1 | 1 |")) && row.ends_with("| nothing lost |"), "{row}");
    }
    assert!(text.contains("[chaos] nothing lost"), "{text}");
}
