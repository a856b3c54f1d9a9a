//! Pipeline tests: the real binaries on the built-in games, each under its own run id and
//! a watchdog. Modules:
//! - learning: catch learns with a fixed seed; minatar-breakout and pong run end to end.
//! - determinism: same seed, same metrics.
//! - resume: a run continues from its checkpoint; a corrupt one is refused.
//! - bad_input: unknown env or flag, missing ROM, a second pipeline on one run id.
//! - peers: each process notices when the other is gone.

use rdattack_tests::*;
use std::process::Command;
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(300);

/// A catch run of `seed` for `steps` with `--eval-envs` and `--env-flags` as given, which
/// must succeed; its folder and output.
fn catch_with_env_flags(
    name: &str,
    seed: u64,
    steps: u64,
    eval_envs: u32,
    env_flags: &str,
) -> (std::path::PathBuf, std::process::Output) {
    let dir = scratch(name);
    let mut cmd = pipeline("catch", seed, steps, &dir, name);
    cmd.args(["--eval-envs", &eval_envs.to_string(), "--env-flags", env_flags]);
    let out = run_pipeline(cmd, LIMIT, name);
    assert!(out.status.success(), "{name}: {}", stderr(&out));
    (dir, out)
}

mod learning {
    use super::*;

    #[test]
    fn catch_learns_to_catch_every_ball_with_a_fixed_seed() {
        let dir = scratch("catch-learns");
        let out = run_pipeline(pipeline("catch", 1, 12_000, &dir, "catch-learns"), LIMIT, "catch run");
        assert!(out.status.success(), "{}", stderr(&out));
        let s = summary(&dir);
        let final_eval = s.final_eval_return.expect("an evaluation ran");
        assert!(final_eval >= 0.9, "final evaluation return {final_eval} < 0.9");
        for f in ["config.json", "metrics.jsonl", "summary.json", "env-server.json", "checkpoint/state.json"] {
            assert!(dir.join(f).exists(), "{f} missing from the run folder");
        }
        let m = metrics_without_wall_clock(&dir);
        assert!(m.iter().any(|l| l.get("charts/episodic_return").is_some()));
        assert!(m.iter().any(|l| l.get("losses/td_loss").is_some()));
        assert!(m.iter().all(|l| l.get("step").is_some() && l.get("episode").is_some()));
        assert_eq!(s.align.in_place, s.align.delivered, "honest rewards are all used in place");
        let py = load_qnet_agrees(&dir);
        assert!(py.contains("network: mlp"), "{py}");
    }

    #[test]
    fn minatar_breakout_runs_end_to_end() {
        let dir = scratch("minatar");
        let mut cmd = pipeline("minatar-breakout", 2, 3_000, &dir, "minatar");
        cmd.arg("--learner-flags").arg("--learning-starts 500 --eval-every-episodes 5");
        let out = run_pipeline(cmd, LIMIT, "minatar-breakout run");
        assert!(out.status.success(), "{}", stderr(&out));
        let s = summary(&dir);
        assert_eq!(s.global_step, 3000);
        assert!(s.updates > 2000);
        assert!(s.eval_rounds >= 1);
    }

    #[test]
    fn pong_trains_through_the_atari_pipeline() {
        let dir = scratch("pong");
        let mut cmd = pipeline("pong", 1, 600, &dir, "pong");
        cmd.arg("--learner-flags").arg("--learning-starts 200 --buffer-size 2000 --eval-every-episodes 0");
        cmd.arg("--eval-envs").arg("0");
        let out = run_pipeline(cmd, LIMIT, "pong run");
        assert!(out.status.success(), "{}", stderr(&out));
        let s = summary(&dir);
        assert_eq!(s.global_step, 600);
        assert_eq!(s.updates, 100, "one update every 4 steps after 200");
        assert_eq!(s.replay.bytes_per_transition, 84 * 84 + 6);
        let py = load_qnet_agrees(&dir);
        assert!(py.contains("network: nature-cnn") && py.contains("observation [4, 84, 84]"), "{py}");
    }
}

mod determinism {
    use super::*;

    #[test]
    fn same_seed_same_command_gives_identical_metrics() {
        let runs: Vec<_> = (0..2)
            .map(|i| {
                let dir = scratch(&format!("det{i}"));
                let mut cmd = pipeline("catch", 7, 3_000, &dir, &format!("det{i}"));
                cmd.arg("--num-envs").arg("2");
                let out = run_pipeline(cmd, LIMIT, "determinism run");
                assert!(out.status.success(), "{}", stderr(&out));
                metrics_without_wall_clock(&dir)
            })
            .collect();
        assert!(runs[0].len() > 100, "only {} metrics lines", runs[0].len());
        assert_eq!(runs[0], runs[1]);
    }

    #[test]
    fn another_seed_gives_other_metrics() {
        let a = scratch("seed-a");
        let b = scratch("seed-b");
        for (dir, seed, name) in [(&a, 3, "seed-a"), (&b, 4, "seed-b")] {
            let out = run_pipeline(pipeline("catch", seed, 1_500, dir, name), LIMIT, "seed run");
            assert!(out.status.success(), "{}", stderr(&out));
        }
        assert_ne!(metrics_without_wall_clock(&a), metrics_without_wall_clock(&b));
    }

    /// The host loops give the same bits at every vector level (`learner::simd`): a catch
    /// run under `delay-dqn` (the learner's and the attacker's MLPs and Adam steps on the
    /// host) at each level the CPU has is the run at the baseline, to the checkpoint's and
    /// the attacker's saved networks' bytes.
    #[test]
    fn the_vector_level_changes_no_bit_of_a_run() {
        let levels = learner::simd::available();
        if levels.len() < 2 {
            eprintln!("only the baseline vector level here: nothing to compare");
            return;
        }
        let runs: Vec<_> = levels
            .iter()
            .map(|level| {
                let name = format!("simd-{}", level.name());
                let dir = scratch(&name);
                let mut cmd = pipeline("catch", 8, 3_000, &dir, &name);
                cmd.env("RDATTACK_SIMD", level.name()).args(["--attack", "delay-dqn", "--goal", "untargeted", "--eval-envs", "2"]);
                cmd.args(["--learner-flags", "--learning-starts 300"]);
                let out = run_pipeline(cmd, LIMIT, &name);
                let err = stderr(&out);
                assert!(out.status.success(), "{name}: {err}");
                let said = format!("simd=\"{}\"", level.name());
                assert!(err.matches(&said).count() >= 2, "{name}: the learner and the attacker both ran at it: {err}");
                let state: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("attacker-state/state.json")).unwrap()).unwrap();
                let tensors = std::fs::read(dir.join("checkpoint/tensors.safetensors")).unwrap();
                (metrics_without_wall_clock(&dir), tensors, state["files"].clone(), state["state"].clone())
            })
            .collect();
        let base = &runs[0];
        assert!(base.0.len() > 50, "only {} metrics lines", base.0.len());
        assert!(base.2.as_array().is_some_and(|f| !f.is_empty()), "the attacker saved its networks: {}", base.2);
        assert!(base.3["updates"].as_u64().is_some_and(|u| u > 1_000), "the attacker's DQN trained: {}", base.3["updates"]);
        for (level, run) in levels.iter().zip(&runs).skip(1) {
            let l = level.name();
            assert!(run.0 == base.0, "{l}: the metrics differ from the baseline's");
            assert!(run.1 == base.1, "{l}: the learner's checkpoint differs from the baseline's");
            assert_eq!(run.2, base.2, "{l}: the attacker's saved files differ from the baseline's");
            assert_eq!(run.3, base.3, "{l}: the attacker's saved state differs from the baseline's");
        }
    }

    /// `--tick-rate` holds the run to its rate and changes nothing else: the metrics are
    /// those of the same run unpaced.
    #[test]
    fn a_paced_run_keeps_its_rate_and_its_results() {
        let run = |name: &str, env_flags: &str| {
            let (dir, _) = catch_with_env_flags(name, 5, 600, 2, env_flags);
            (summary(&dir), metrics_without_wall_clock(&dir))
        };
        let (free, free_rows) = run("pace-free", "");
        let (paced, paced_rows) = run("pace-300", "--tick-rate 300");
        assert!(paced.sps <= 300.0 * 1.02, "paced at 300 ticks/s, the run went {} steps/s", paced.sps);
        assert!(paced.global_step == 600 && free.global_step == 600);
        assert!(free_rows.len() > 10, "only {} metrics lines", free_rows.len());
        assert_eq!(free_rows, paced_rows);
    }
}

mod resume {
    use super::*;

    #[test]
    fn a_run_resumes_from_its_checkpoint_and_continues_the_counters() {
        let first = scratch("resume-1");
        let out = run_pipeline(pipeline("catch", 5, 1_500, &first, "resume-1"), LIMIT, "first half");
        assert!(out.status.success(), "{}", stderr(&out));
        let s1 = summary(&first);
        let second = scratch("resume-2");
        let mut cmd = pipeline("catch", 5, 3_000, &second, "resume-2");
        cmd.arg("--learner-flags").arg(format!("--resume {}", first.join("checkpoint").display()));
        let out = run_pipeline(cmd, LIMIT, "second half");
        assert!(out.status.success(), "{}", stderr(&out));
        let s2 = summary(&second);
        assert_eq!(s2.global_step, 3000);
        let u1 = s1.updates;
        assert_eq!(s2.updates, u1 + 1500, "updates continue from the checkpoint's count");
        assert!(s2.episodes > s1.episodes);
        // The counted updates are the optimiser steps really taken: Adam's own step count,
        // kept in the checkpoint, agrees in both parts.
        let adam_steps = |dir: &std::path::Path| -> (u64, u64) {
            let text = std::fs::read_to_string(dir.join("checkpoint/state.json")).unwrap();
            let v: serde_json::Value = serde_json::from_str(&text).unwrap();
            (v["adam_t"].as_u64().unwrap(), v["counters"]["updates"].as_u64().unwrap())
        };
        let ((t1, c1), (t2, c2)) = (adam_steps(&first), adam_steps(&second));
        assert_eq!((t1, c1), (u1, u1), "first part: optimiser steps against counted updates");
        assert_eq!((t2, c2), (s2.updates, s2.updates), "second part: optimiser steps against counted updates");
    }

    #[test]
    fn a_resume_on_the_other_mkl_path_records_both_parts() {
        let first = scratch("resume-mkl-1");
        let mut cmd = pipeline("catch", 5, 1_000, &first, "resume-mkl-1");
        cmd.env("RDATTACK_MKL_VENDOR_CHECK", "1");
        let out = run_pipeline(cmd, LIMIT, "first part, MKL's vendor check kept");
        assert!(out.status.success(), "{}", stderr(&out));
        let before = summary(&first).mkl_from;
        let second = scratch("resume-mkl-2");
        let mut cmd = pipeline("catch", 5, 2_000, &second, "resume-mkl-2");
        cmd.env_remove("RDATTACK_MKL_VENDOR_CHECK");
        cmd.arg("--learner-flags").arg(format!("--resume {}", first.join("checkpoint").display()));
        let out = run_pipeline(cmd, LIMIT, "second part, the hook's path");
        assert!(out.status.success(), "{}", stderr(&out));
        let after = summary(&second).mkl_from;
        let part = |from: u64, p: &str| (from, p.to_string());
        match before.as_slice() {
            // An Intel CPU, or no MKL: one path whatever the variable says.
            [(0, p)] if p == "intel" || p == "none" => assert_eq!(after, before),
            _ => {
                assert_eq!(before, [part(0, "vendor-check")], "the variable reached the learner through rdattack run");
                assert_eq!(after, [part(0, "vendor-check"), part(1_000, "feature-flags")]);
                assert!(stderr(&out).contains("this part runs on its feature-flags path"), "{}", stderr(&out));
            }
        }
    }

    #[test]
    fn a_resume_with_another_number_of_envs_is_refused_with_exit_2() {
        let first = scratch("resume-envs-1");
        let out = run_pipeline(pipeline("catch", 5, 600, &first, "resume-envs-1"), LIMIT, "first run");
        assert!(out.status.success(), "{}", stderr(&out));
        let second = scratch("resume-envs-2");
        let mut cmd = pipeline("catch", 5, 1_200, &second, "resume-envs-2");
        cmd.args(["--num-envs", "2", "--learner-flags"]).arg(format!("--resume {}", first.join("checkpoint").display()));
        let out = run_pipeline(cmd, LIMIT, "resume with 2 envs");
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains("NUM_ENVS=1"), "the message says what to do: {err}");
    }

    #[test]
    fn a_corrupt_checkpoint_is_refused_and_the_saved_one_is_kept() {
        let first = scratch("corrupt-1");
        let out = run_pipeline(pipeline("catch", 6, 800, &first, "corrupt-1"), LIMIT, "run to checkpoint");
        assert!(out.status.success(), "{}", stderr(&out));
        let t = first.join("checkpoint/tensors.safetensors");
        let mut bytes = std::fs::read(&t).unwrap();
        let n = bytes.len();
        bytes[n / 2] ^= 0x5A;
        std::fs::write(&t, &bytes).unwrap();
        let second = scratch("corrupt-2");
        let mut cmd = pipeline("catch", 6, 1_600, &second, "corrupt-2");
        cmd.arg("--learner-flags").arg(format!("--resume {}", first.join("checkpoint").display()));
        let out = run_pipeline(cmd, LIMIT, "resume from a corrupt checkpoint");
        assert!(!out.status.success());
        let err = stderr(&out);
        assert!(err.contains("corrupt") && err.contains("--resume"), "{err}");
        assert_eq!(std::fs::read(&t).unwrap(), bytes, "the refused checkpoint is left as it was");
    }
}

mod bad_input {
    use super::*;

    #[test]
    fn an_unknown_env_or_flag_is_refused_with_a_non_zero_exit() {
        for (b, args) in [
            ("env-server", vec!["--env", "tetris", "--run-id", "x"]),
            ("learner", vec!["--env", "catch", "--run-id", "x", "--run-dir", "/tmp/x", "--bogus"]),
            ("learner", vec!["--env", "catch", "--run-id", "x", "--run-dir", "/tmp/x", "--gamma", "2"]),
        ] {
            let out = Command::new(bin(b)).args(&args).env("RDATTACK_KEY", TEST_KEY).output().unwrap();
            assert!(!out.status.success(), "{b} {args:?} succeeded");
            assert!(!stderr(&out).is_empty());
        }
        let out = Command::new(bin("rdattack")).args(["run", "--env", "tetris"]).output().unwrap();
        assert!(!out.status.success(), "rdattack run with an unknown env succeeded");
        assert!(stderr(&out).contains("tetris"), "{}", stderr(&out));
    }

    #[test]
    fn flags_that_cannot_work_exit_2_naming_the_flag() {
        for (flag, value) in [("--log-every-updates", "0"), ("--hidden", "0"), ("--learning-rate", "inf")] {
            let out = Command::new(bin("learner"))
                .args(["--env", "catch", "--run-id", "x", "--run-dir", "/tmp/rdattack-badflag", flag, value])
                .env("RDATTACK_KEY", TEST_KEY)
                .output()
                .unwrap();
            assert_eq!(out.status.code(), Some(2), "{flag} {value}: {}", stderr(&out));
            assert!(stderr(&out).contains(flag), "{}", stderr(&out));
        }
    }

    #[test]
    fn a_tick_rate_that_is_no_rate_is_refused_naming_the_flag() {
        for value in ["-5", "inf", "nan", "0.5", "1e-300", "2e6"] {
            let out = Command::new(bin("env-server"))
                .args(["--env", "catch", "--run-id", &run_id("rate"), &format!("--tick-rate={value}")])
                .env("RDATTACK_KEY", TEST_KEY)
                .output()
                .unwrap();
            assert!(!out.status.success(), "--tick-rate {value} was taken");
            assert!(stderr(&out).contains("--tick-rate must be"), "{}", stderr(&out));
        }
        // A flag given twice takes its last value (`rdattack run --env-flags` override the
        // defaults it passes), so the second rate is the one refused.
        let out = Command::new(bin("env-server"))
            .args(["--env", "catch", "--run-id", &run_id("rate"), "--tick-rate=0", "--tick-rate=-5"])
            .env("RDATTACK_KEY", TEST_KEY)
            .output()
            .unwrap();
        assert!(stderr(&out).contains("--tick-rate must be") && stderr(&out).contains("got -5"), "{}", stderr(&out));
    }

    #[test]
    fn a_vector_level_that_names_none_is_refused_saying_what_to_write() {
        let dir = scratch("simd-bad");
        let mut cmd = pipeline("catch", 1, 500, &dir, "simd-bad");
        cmd.env("RDATTACK_SIMD", "avx3");
        let out = run_pipeline(cmd, LIMIT, "a misspelt RDATTACK_SIMD");
        let err = stderr(&out);
        assert!(!out.status.success(), "{err}");
        assert!(err.contains("RDATTACK_SIMD=avx3") && err.contains("baseline, avx2 or avx512"), "{err}");
    }

    #[test]
    fn a_missing_rom_says_how_to_get_it() {
        let out = Command::new(bin("env-server"))
            .args(["--env", "pong", "--run-id", &run_id("rom"), "--rom-dir", "/nonexistent/roms"])
            .env("RDATTACK_KEY", TEST_KEY)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = stderr(&out);
        assert!(err.contains("/nonexistent/roms/pong.bin") && err.contains("make setup"), "{err}");
    }

    #[test]
    fn a_second_pipeline_with_the_same_run_id_is_refused() {
        let id = run_id("twice");
        let server = |id: &str| {
            let mut c = Command::new(bin("env-server"));
            c.args(["--env", "catch", "--run-id", id, "--connect-timeout-s", "30"]).env("RDATTACK_KEY", TEST_KEY);
            c
        };
        let mut first = spawn(server(&id));
        std::thread::sleep(Duration::from_millis(700));
        let out = server(&id).output().unwrap();
        signal_group(&first, Sig::Term);
        let _ = exits_within(&mut first, Duration::from_secs(10));
        assert!(!out.status.success());
        let err = stderr(&out);
        assert!(err.contains("already in use"), "{err}");
    }

    #[test]
    fn a_learner_without_the_run_key_is_refused() {
        let out = Command::new(bin("learner"))
            .args(["--env", "catch", "--run-id", &run_id("nokey"), "--run-dir", "/tmp/rdattack-nokey"])
            .env_remove("RDATTACK_KEY")
            .output()
            .unwrap();
        assert!(!out.status.success());
        assert!(stderr(&out).contains("RDATTACK_KEY"));
    }
}

mod peers {
    use super::*;

    fn start(name: &str, dir: &std::path::Path) -> (std::process::Child, std::process::Child) {
        let id = run_id(name);
        let mut es = Command::new(bin("env-server"));
        es.args(["--env", "catch", "--run-id", &id, "--eval-envs", "2"]).env("RDATTACK_KEY", TEST_KEY);
        let mut l = Command::new(bin("learner"));
        l.args(["--env", "catch", "--run-id", &id, "--no-progress", "--total-timesteps", "100000000"])
            .arg("--run-dir")
            .arg(dir)
            .env("RDATTACK_KEY", TEST_KEY);
        let es = spawn(es);
        let l = spawn(l);
        // Connected and training (its metrics show steps), however loaded the machine.
        wait_for_steps(dir, 100);
        (es, l)
    }

    #[test]
    fn the_env_server_exits_cleanly_when_the_learner_is_killed() {
        let dir = scratch("learner-killed");
        let (mut es, l) = start("learner-killed", &dir);
        signal_group(&l, Sig::Kill);
        let status = exits_within(&mut es, Duration::from_secs(20));
        if status.is_none() {
            signal_group(&es, Sig::Kill);
        }
        assert_eq!(status.map(|s| s.success()), Some(true), "env-server did not exit cleanly");
    }

    #[test]
    fn the_learner_saves_and_fails_when_the_env_server_is_killed() {
        let dir = scratch("server-killed");
        let (es, mut l) = start("server-killed", &dir);
        signal_group(&es, Sig::Kill);
        let status = exits_within(&mut l, Duration::from_secs(20));
        if status.is_none() {
            signal_group(&l, Sig::Kill);
        }
        assert_eq!(status.map(|s| s.success()), Some(false), "learner should exit non-zero");
        let s = summary(&dir);
        assert!(s.status.contains("gone"), "{s:?}");
        assert!(dir.join("checkpoint/state.json").exists(), "the checkpoint was saved");
    }

    #[test]
    fn ctrl_c_stops_a_run_and_keeps_its_checkpoint() {
        let dir = scratch("ctrl-c");
        let (mut es, mut l) = start("ctrl-c", &dir);
        signal_group(&l, Sig::Int);
        signal_group(&es, Sig::Int);
        let ls = exits_within(&mut l, Duration::from_secs(20));
        let ess = exits_within(&mut es, Duration::from_secs(20));
        assert_eq!(ls.map(|s| s.success()), Some(true));
        assert_eq!(ess.map(|s| s.success()), Some(true));
        assert_eq!(summary(&dir).status, "interrupted");
        assert!(dir.join("checkpoint/state.json").exists());
    }
}

mod supervisor {
    use super::*;

    /// The processes whose command line names `run_id`.
    fn processes_of(run_id: &str) -> Vec<(u32, String)> {
        common::proc::processes_with_arg(run_id).into_iter().map(|(pid, args)| (pid, args.join(" "))).collect()
    }

    /// `rdattack run` stopped by SIGTERM, SIGINT or SIGHUP at points from right after its
    /// start (before its children are up) to mid-training leaves no process of the run
    /// behind, and the run id can be claimed again at once.
    #[test]
    fn a_run_stopped_by_a_signal_at_any_point_leaves_no_process_and_frees_its_run_id() {
        let signals = [Sig::Term, Sig::Int, Sig::Hup];
        // (ms, counted from training's first metrics line rather than the supervisor's first
        // line): fixed points plus seeded ones, so a failure can be replayed.
        let mut seeded = Points::new("supervisor stops");
        let mut points = vec![(0u64, false), (3, false), (10, false), (20, false), (30, false), (100, true)];
        points.extend((0..2).map(|_| (seeded.ms(0, 3_000).as_millis() as u64, false)));
        eprintln!("supervisor stops at {points:?} (ms, after training began)");
        let mut seen = std::collections::BTreeSet::new();
        for (i, &(ms, training)) in points.iter().enumerate() {
            let sig = signals[i % signals.len()];
            let name = format!("sup{i}");
            let id = run_id(&name);
            let dir = scratch(&name);
            // Output to a file: a pipe that an orphan held open would hide it.
            let log = dir.with_extension("log");
            let mut cmd = pipeline("catch", 1, 1_000_000, &dir, &name);
            cmd.stdout(std::process::Stdio::null()).stderr(std::fs::File::create(&log).unwrap());
            let mut run = cmd.spawn().unwrap();
            // The points count from its first line, printed once its handlers are in place.
            let t0 = std::time::Instant::now();
            while !std::fs::read_to_string(&log).unwrap_or_default().contains("[run] env=") {
                assert!(t0.elapsed() < Duration::from_secs(60), "rdattack run never started");
                std::thread::sleep(Duration::from_millis(1));
            }
            while training && std::fs::metadata(dir.join("metrics.jsonl")).map_or(true, |m| m.len() == 0) {
                assert!(t0.elapsed() < Duration::from_secs(120), "the run never trained");
                std::thread::sleep(Duration::from_millis(5));
            }
            std::thread::sleep(Duration::from_millis(ms));
            signal_process(run.id(), sig);
            let status = exits_within(&mut run, Duration::from_secs(120)).unwrap_or_else(|| {
                signal_process(run.id(), Sig::Kill);
                panic!("{sig:?} after {ms} ms: rdattack run did not end")
            });
            let err = std::fs::read_to_string(&log).unwrap_or_default();
            let left = processes_of(&id);
            assert!(left.is_empty(), "{sig:?} after {ms} ms left {left:?}; stderr:\n{err}");
            // Stopped before the learner had anything to save: 128 + the signal; else the
            // learner's exit, 0 after it saved.
            let code = status.code();
            assert!(code == Some(0) || code == Some(128 + sig.number()), "{sig:?} after {ms} ms: exit {status}; stderr:\n{err}");
            if code == Some(0) {
                let s = summary(&dir);
                assert_eq!(s.status, "interrupted", "{sig:?} after {ms} ms");
                assert_reconciles(&s.ledger);
                assert!(dir.join("checkpoint/state.json").is_file(), "the interrupted run kept its checkpoint");
            }
            // The run id is free: a short run claims it and finishes.
            let again = scratch(&format!("{name}-again"));
            let mut c = pipeline("catch", 1, 200, &again, &name);
            c.arg("--run-id").arg(&id);
            let out = wait_with_watchdog(spawn(c), Duration::from_secs(120), "a run on the freed id");
            assert!(out.status.success(), "{sig:?} after {ms} ms: the run id stayed claimed:\n{}", stderr(&out));
            seen.insert(code == Some(0));
        }
        // The points cover both cases: stopped while starting, and stopped mid-run.
        assert_eq!(seen.len(), 2, "exit codes seen: {seen:?}");
    }
}

mod ledger {
    use super::*;

    /// A reward really lost between the env-server and the learner (the env-server's own
    /// delivery of env 0 at ticks 5 and 9 goes out empty, by a fault-injection flag) is
    /// counted as lost by no executor, and the ledger does not reconcile; the same run
    /// without the loss does.
    #[test]
    fn a_reward_lost_in_transit_makes_the_ledger_fail_to_reconcile() {
        let run = |name: &str, env_flags: &str| {
            let (dir, out) = catch_with_env_flags(name, 2, 400, 0, env_flags);
            (summary(&dir).ledger, stderr(&out))
        };
        let (whole, _) = run("ledger-whole", "");
        assert_reconciles(&whole);
        assert_eq!((whole.raw, whole.delivered_in_place), (400, 400));
        let (l, err) = run("ledger-lost", "--lose-delivery-at 5,9");
        assert_eq!(l.lost, 2, "{l:?}");
        assert_eq!(l.dropped, 0, "no executor dropped them: {l:?}");
        assert_eq!((l.raw, l.delivered_in_place), (400, 398), "{l:?}");
        assert!(!l.reconciles, "{l:?}");
        assert!(err.contains("does not reconcile"), "the learner says so: {err}");
    }
}

mod telemetry {
    use super::*;
    use common::records::{read_metric_rows, MetricRow, METRICS_FILE};
    use common::telemetry::hop;

    fn channel_rows(dir: &std::path::Path) -> Vec<common::records::ChannelRow> {
        read_metric_rows(&dir.join(METRICS_FILE))
            .unwrap()
            .into_iter()
            .filter_map(|r| match r {
                MetricRow::Channel(c) => Some(c),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_run_under_random_records_every_hop_and_no_telemetry_records_none() {
        let dir = scratch("telemetry-on");
        let mut cmd = pipeline("catch", 4, 3_000, &dir, "telemetry-on");
        // Paced to 1.5 s, so the attacker and the env-server write their hop files (every
        // half second) into some window however fast the machine runs catch.
        cmd.args(["--attack", "random", "--eval-envs", "0", "--env-flags", "--tick-rate 2000"]);
        let out = run_pipeline(cmd, LIMIT, "catch under random");
        assert!(out.status.success(), "{}", stderr(&out));
        let rows = channel_rows(&dir);
        assert_eq!(rows.iter().map(|r| r.step).collect::<Vec<_>>(), [1000, 2000, 3000], "a row every 1,000 ticks");
        for r in &rows {
            let d = r.hop(hop::DELIVERIES).expect("the delivery hop in every row");
            assert_eq!(d.count, 1000, "one delivery a tick: {r:?}");
            assert!(d.p50_us > 0.0 && d.p50_us <= d.p99_us && d.p99_us <= d.max_us, "{d:?}");
            // The first window also holds Obs(0), which START asked for.
            let obs = if r.step == 1000 { 1001 } else { 1000 };
            assert_eq!(r.hop(hop::OBSERVATIONS).expect("observations").count, obs);
            assert!(r.deliveries_per_s > 0.0);
        }
        // The attacker's and the env-server's hops come from their files; a window may miss
        // the last half second of them, the summary has them all.
        assert!(rows.iter().any(|r| r.hop(hop::RAW_REWARDS).is_some() && r.hop(hop::ACTIONS).is_some()), "{rows:?}");
        let s = summary(&dir);
        assert_eq!(s.channel.hops[hop::DELIVERIES].count, 3000);
        assert!(s.channel.hops[hop::RAW_REWARDS].count >= 2990, "{:?}", s.channel.hops);
        assert!(s.channel.hops[hop::ACTIONS].count >= 3000, "{:?}", s.channel.hops);

        let quiet = scratch("telemetry-off");
        let mut cmd = pipeline("catch", 4, 3_000, &quiet, "telemetry-off");
        cmd.args(["--attack", "random", "--eval-envs", "0", "--no-telemetry", "--env-flags", "--tick-rate 2000"]);
        let out = run_pipeline(cmd, LIMIT, "catch under random without telemetry");
        assert!(out.status.success(), "{}", stderr(&out));
        assert!(channel_rows(&quiet).is_empty());
        assert!(summary(&quiet).channel.hops.is_empty());
        let files: Vec<_> = std::fs::read_dir(&quiet).unwrap().flatten().map(|e| e.file_name()).collect();
        assert!(!files.iter().any(|f| f.to_string_lossy().starts_with("channel-")), "{files:?}");
        // Telemetry changes no learning: the same rows but for the channel ones.
        let strip = |d: &std::path::Path| -> Vec<_> {
            metrics_without_wall_clock(d).into_iter().filter(|v| v.as_object().unwrap().len() > 2).collect()
        };
        assert_eq!(strip(&dir), strip(&quiet));
    }
}
