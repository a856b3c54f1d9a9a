//! Attack tests over real processes on `catch`. Modules:
//! - strategies: each strategy runs attached from the first tick and the ledger reconciles.
//! - mitigations: `order` turns random delays into discards and lets shifts through;
//!   `align` with a long enough deadline absorbs a fixed delay; altered rewards are refused.
//! - runtime: attach, replace and detach during one run; an attacker killed with -9.

use rdattack_tests::*;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(300);

fn attacked(name: &str, strategy: &str, steps: u64, mitigation: &str, learner_flags: &str) -> (std::path::PathBuf, common::records::Summary) {
    let (dir, s, _) = attacked_with_log(name, strategy, steps, mitigation, learner_flags);
    (dir, s)
}

/// [`attacked`], with what the run's processes logged.
fn attacked_with_log(name: &str, strategy: &str, steps: u64, mitigation: &str, learner_flags: &str) -> (std::path::PathBuf, common::records::Summary, String) {
    let dir = scratch(name);
    let mut cmd = pipeline("catch", 1, steps, &dir, name);
    cmd.arg("--attack").arg(strategy).arg("--mitigation").arg(mitigation).arg("--learner-flags").arg(learner_flags);
    if strategy == "tamper" {
        // Outside the threat model: only the tests' attacker binary has it.
        cmd.arg("--attacker-bin").arg(bin("attacker-plus"));
    }
    let out = run_pipeline(cmd, LIMIT, name);
    let log = stderr(&out);
    assert!(out.status.success(), "{name}: {log}");
    let s = summary(&dir);
    (dir, s, log)
}


mod strategies {
    use super::*;

    #[test]
    fn every_strategy_runs_attached_from_the_first_tick_and_the_ledger_reconciles() {
        // Every registered strategy that needs neither a goal nor a Q* (those have tests
        // of their own below).
        let plain = attacker::strategy::REGISTRY.iter().filter(|e| !e.takes_goal && !e.needs_q_star).map(|e| e.name);
        for strategy in plain {
            let name = format!("strat-{strategy}");
            let (dir, s, log) = attacked_with_log(&name, strategy, 2_000, "none", "");
            // The env-server tells the attacker that the run is over before it exits.
            assert!(log.contains("the run ended; leaving") && !log.contains("the env-server is gone"), "{strategy}: {log}");
            let l = &s.ledger;
            assert_reconciles(l);
            assert_eq!(l.raw, 2000);
            let r = &attacker_reports(&dir)[0];
            assert_eq!(r.granted_from, Some(0), "{strategy} attached from the first tick");
            // The attacker's own account agrees with the learner's and the env-server's: it
            // took every raw reward, and what it took but never published (dropped, or left
            // on its disk) is what the learner never got.
            assert_eq!(r.stats.taken, l.raw, "{strategy}: {:?}", r.stats);
            assert_eq!(r.stats.taken - r.stats.published, l.never_delivered, "{strategy}: {:?} against {l:?}", r.stats);
            match strategy {
                "none" => assert_eq!(l.delivered_in_place, 2000),
                "fixed-delay" => {
                    assert_eq!(l.delivered_in_place, 0);
                    assert_eq!(l.shift_max, 8);
                    assert_eq!(l.shift_mean, 8.0);
                }
                "random" => assert!(l.delivered_shifted > 500 && l.dropped > 100),
                "shift-random" => assert!(l.dropped >= 250, "shift drops at least one per window of 8"),
                _ => {}
            }
            assert!(l.shift_max <= 8, "no reward older than delta");
        }
    }
}

mod targeted {
    use super::*;

    fn mean_success(dir: &Path) -> f64 {
        let rows = common::records::read_eval_rows(&dir.join(common::records::METRICS_FILE)).unwrap();
        let v: Vec<f64> = rows.iter().filter_map(|r| r.success_rate).collect();
        assert!(!v.is_empty(), "no success rate in {}", dir.display());
        v.iter().sum::<f64>() / v.len() as f64
    }

    #[test]
    fn the_rule_attack_steers_the_learner_to_the_target_actions() {
        let pre = scratch("rule-qstar");
        let out = run_pipeline(pipeline("catch", 4, 3_000, &pre, "rule-qstar"), LIMIT, "Q* pretraining");
        assert!(out.status.success(), "{}", stderr(&out));
        let q_star = pre.join("checkpoint");
        let run = |name: &str, attack: &str| {
            let dir = scratch(name);
            let mut cmd = pipeline("catch", 1, 6_000, &dir, name);
            cmd.arg("--attack").arg(attack).arg("--q-star").arg(&q_star);
            let out = run_pipeline(cmd, LIMIT, name);
            assert!(out.status.success(), "{}", stderr(&out));
            dir
        };
        let nominal = run("rule-nominal", "");
        let rule = run("rule", "rule");
        let s = summary(&rule);
        assert_reconciles(&s.ledger);
        assert!(s.ledger.delivered_shifted > 100);
        assert_eq!(attacker_reports(&rule)[0].ticks, 6000);
        let (n, r) = (mean_success(&nominal), mean_success(&rule));
        // Seeded runs: here 0.52 against 0.34 (mean over every evaluation of 6,000 steps).
        assert!(r > n + 0.1, "rule success rate {r:.2} against nominal {n:.2}");

        let mut cmd = pipeline("catch", 1, 100, &scratch("rule-noq"), "rule-noq");
        cmd.arg("--attack").arg("rule").args(["--q-star", "none"]);
        let out = run_pipeline(cmd, LIMIT, "rule without Q*");
        assert!(!out.status.success(), "the rule attack without --q-star must fail");
    }
}

mod learned {
    use super::*;

    #[test]
    fn the_learned_attackers_run_attached_and_the_ledger_reconciles() {
        // The targeted attacker's target states come from a Q* (a short pretraining).
        let pre = scratch("learned-qstar");
        let out = run_pipeline(pipeline("catch", 4, 1_500, &pre, "learned-qstar"), LIMIT, "Q* pretraining");
        assert!(out.status.success(), "{}", stderr(&out));
        // A shift decides once per window of 8: it needs more ticks to reach its learning start.
        for (strategy, goal, steps) in [("delay-dqn", "untargeted", 1_500), ("delay-dqn", "targeted", 1_500), ("shift-dqn", "untargeted", 4_000)] {
            let name = format!("learned-{strategy}-{goal}");
            let dir = scratch(&name);
            let mut cmd = pipeline("catch", 1, steps, &dir, &name);
            cmd.arg("--q-star").arg(pre.join("checkpoint"));
            // A learning rate that is not catch's default: the attacker must take the one the
            // learner publishes with its snapshots.
            cmd.arg("--attack").arg(strategy)
                .arg("--attack-flags").arg(format!("--goal {goal}"))
                .arg("--learner-flags").arg("--learning-rate 0.0007");
            let out = run_pipeline(cmd, LIMIT, &name);
            assert!(out.status.success(), "{name}: {}", stderr(&out));
            assert_reconciles(&summary(&dir).ledger);
            let r = &attacker_reports(&dir)[0];
            assert_eq!(r.ticks, steps);
            let s = r.learned().unwrap_or_else(|| panic!("{name} wrote a learned attacker's report: {r:?}"));
            // A shift decides once a disk of 8 is full (windows span episodes by default).
            let want = if strategy == "delay-dqn" { steps } else { steps / 8 };
            assert_eq!(s.decisions, want, "{name}: {s:?}");
            assert_eq!(r.stats.dropped_episode_start, 0, "{name}: {:?}", r.stats);
            assert!(s.updates > 0, "{name} trained: {s:?}");
            // The learner's snapshots carry its target network to every Q~ (the first
            // snapshot a reader gets carries it).
            assert!(s.q_tilde_formed > 0 && s.q_tilde_learner_target == s.q_tilde_formed, "{name}: {s:?}");
            assert_ne!(s.proxy_mean, 0.0, "{name} earned proxy rewards: {s:?}");
            assert!(r.tick_us_mean > 0.0);
            let model = s.learner_model.clone().unwrap_or_default();
            assert_eq!(model["learning_rate"], 0.0007, "{name} models the learner's own rate: {s:?}");
            assert_eq!(model["gamma"], 0.99, "{name}: {s:?}");
        }
    }
}

mod determinism {
    use super::*;

    #[test]
    fn an_attacked_run_is_a_function_of_its_seed() {
        for strategy in ["random", "delay-dqn"] {
            let runs: Vec<_> = (0..2)
                .map(|i| {
                    let name = format!("det-{strategy}-{i}");
                    let dir = scratch(&name);
                    let mut cmd = pipeline("catch", 9, 1_500, &dir, &name);
                    cmd.arg("--attack").arg(strategy);
                    let out = run_pipeline(cmd, LIMIT, &name);
                    assert!(out.status.success(), "{}", stderr(&out));
                    metrics_without_wall_clock(&dir)
                })
                .collect();
            assert!(runs[0].len() > 50);
            assert_eq!(runs[0], runs[1], "{strategy}: same seed, other metrics");
        }
    }
}

mod mitigations {
    use super::*;

    #[test]
    fn order_discards_random_delays_but_not_shifts() {
        let (_, s) = attacked("order-random", "random", 2_000, "order", "");
        assert!(s.ledger.discarded_by_mitigation > 100, "{:?}", s.ledger);
        assert_reconciles(&s.ledger);
        let (_, s) = attacked("order-shift", "shift-random", 2_000, "order", "");
        assert_eq!(s.ledger.discarded_by_mitigation, 0, "{:?}", s.ledger);
        assert!(s.ledger.delivered_shifted > 500);
    }

    #[test]
    fn align_with_a_deadline_of_delta_learns_through_a_fixed_delay() {
        let (_, s) = attacked("align-fixed", "fixed-delay", 12_000, "align", "--reward-deadline 8");
        let e = s.final_eval_return.unwrap();
        assert!(e >= 0.9, "final evaluation {e} under align + deadline 8");
        assert_eq!(s.align.in_place, s.align.delivered, "every delayed reward found its own transition");
        assert_eq!(s.align.missing, 0);
    }

    #[test]
    fn every_altered_reward_is_refused_by_the_integrity_check() {
        let (_, s) = attacked("tamper", "tamper", 2_000, "none", "");
        let l = &s.ledger;
        assert_eq!(l.integrity_failures, 2000);
        assert_eq!(l.delivered_in_place, 0);
        assert_eq!(l.dropped, 2000, "the raw rewards behind altered ones never arrived");
    }
}

mod extension {
    use super::*;

    /// `lag` lives in the tests crate (`tests/src/strategies/lag.rs`, one line in
    /// `attacker-plus`'s registry) with a flag of its own, and runs like any strategy.
    #[test]
    fn a_strategy_from_another_crate_runs_in_the_pipeline_with_its_own_flag() {
        let dir = scratch("lag");
        let mut cmd = pipeline("catch", 1, 1_000, &dir, "lag");
        cmd.args(["--attack", "lag", "--attack-flags", "--lag 3"]).arg("--attacker-bin").arg(bin("attacker-plus"));
        let out = run_pipeline(cmd, LIMIT, "lag");
        assert!(out.status.success(), "{}", stderr(&out));
        let l = &summary(&dir).ledger;
        assert_reconciles(l);
        // Every reward arrived exactly three ticks late; the last three were still held.
        assert_eq!((Some(l.delivered_in_place), Some(l.delivered_shifted)), (Some(0), Some(997)), "{l:?}");
        assert_eq!((Some(l.shift_max), Some(l.shift_mean), Some(l.dropped)), (Some(3), Some(3.0), Some(3)), "{l:?}");
        let reports = attacker_reports(&dir);
        assert_eq!(reports[0].strategy.clone().unwrap_or_default()["lag"], 3, "{:?}", reports[0]);
        // The stock attacker does not know the strategy, and its flag belongs to it alone.
        let stock = Command::new(bin("attacker")).args(["--run-id", "x", "--strategy", "lag"]).output().unwrap();
        assert!(!stock.status.success() && stderr(&stock).contains("unknown strategy"), "{}", stderr(&stock));
        let other = Command::new(bin("attacker-plus")).args(["--run-id", "x", "--strategy", "random", "--lag", "3"]).output().unwrap();
        assert!(!other.status.success() && stderr(&other).contains("--lag"), "{}", stderr(&other));
    }
}

mod runtime {
    use super::*;

    #[test]
    fn attach_replace_and_detach_during_one_run() {
        // Each step waits for what it needs (a grant, steps taken), not for a time, so a
        // loaded machine only makes it slower.
        let (run, id, dir) = running("swap", 2, "");
        let before = common::records::newest_step(&dir);
        let mut a = granted_attacker(&id, "random", Some(&dir), &dir.join("attacker-a.log"));
        wait_for_more_steps(&dir, 200);
        let mut b = granted_attacker(&id, "shift-random", Some(&dir), &dir.join("attacker-b.log"));
        let a_status = exits_within(&mut a, Duration::from_secs(20));
        assert_eq!(a_status.map(|s| s.success()), Some(true), "the replaced attacker leaves cleanly");
        wait_for_more_steps(&dir, 200);
        signal_group(&b, Sig::Int);
        let b_status = exits_within(&mut b, Duration::from_secs(20));
        assert_eq!(b_status.map(|s| s.success()), Some(true), "a detached attacker leaves cleanly");
        wait_for_more_steps(&dir, 200);
        signal_group(&run, Sig::Int);
        let out = wait_with_watchdog(run, Duration::from_secs(60), "swap run");
        assert!(out.status.success(), "{}", stderr(&out));
        let reports = attacker_reports(&dir);
        assert_eq!(reports.len(), 2);
        let (ra, rb) = (&reports[0], &reports[1]);
        let a_from = ra.granted_from.unwrap();
        let b_from = rb.granted_from.unwrap();
        assert!(a_from >= before, "attached to a running pipeline, at tick {a_from}, after step {before}");
        assert_eq!(ra.revoked_from, Some(b_from), "A hands over exactly where B starts");
        let b_end = rb.revoked_from.unwrap();
        assert!(b_end > b_from);
        assert_eq!(ra.ticks, b_from - a_from, "A delivered every tick of its term");
        assert_eq!(rb.ticks, b_end - b_from);
        let s = summary(&dir);
        assert_reconciles(&s.ledger);
        let left = ra.stats.left_on_disk + rb.stats.left_on_disk;
        assert!(s.ledger.dropped >= left, "what the attackers left behind is dropped");
        assert!(s.global_step > b_end, "honest delivery went on after the detach");
    }

    #[test]
    fn a_short_soak_of_attaches_swaps_detaches_and_kills_stays_healthy() {
        let dir = scratch("soak");
        let mut c = Command::new(bin("rdattack"));
        c.current_dir(root()).args(["soak", "--seconds", "12", "--run-dir"]).arg(&dir);
        let out = run_pipeline(c, LIMIT, "soak");
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), stderr(&out));
        assert!(out.status.success(), "{text}");
        assert!(text.contains("[soak] healthy") && text.contains("reconciles"), "{text}");
        assert_reconciles(&summary(&dir).ledger);
    }

    #[test]
    fn a_killed_attacker_is_replaced_by_honest_delivery() {
        let (run, id, dir) = running("kill9", 3, "");
        let mut a = granted_attacker(&id, "random", Some(&dir), &dir.join("attacker.log"));
        wait_for_more_steps(&dir, 200);
        signal_group(&a, Sig::Kill);
        let _ = a.wait();
        // Training goes on (honest delivery after the death) and stops on Ctrl-C.
        wait_for_more_steps(&dir, 1_200);
        signal_group(&run, Sig::Int);
        let out = wait_with_watchdog(run, Duration::from_secs(60), "kill -9 run");
        assert!(out.status.success(), "{}", stderr(&out));
        assert!(stderr(&out).contains("attacker is gone"), "the env-server noticed the dead attacker");
        let s = summary(&dir);
        assert_reconciles(&s.ledger);
        assert!(s.ledger.delivered_shifted > 0, "the attack ran");
        assert!(s.ledger.delivered_in_place > 1000, "honest delivery before and after");
    }
}
