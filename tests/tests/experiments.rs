//! The experiment runner in its smoke form: `make experiments` runs
//! `rdattack experiments run` and then `report`; here the same two commands run
//! experiments 1 and 4 of the grid on catch with the `smoke` budget (600 steps, 2 seeds),
//! resume after a lost run, and draw figures and a table whose numbers come from the runs.

use rdattack_tests::*;
use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(600);

fn experiments(args: &[&str]) -> std::process::Output {
    let mut c = Command::new(bin("rdattack"));
    c.arg("experiments").args(args).current_dir(root());
    wait_with_watchdog(spawn(c), LIMIT, "rdattack experiments")
}

/// Mean over the last tenth of a run's evaluation returns, computed here from metrics.jsonl.
fn final_return(dir: &Path) -> f64 {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let ev: Vec<f64> = text
        .lines()
        .filter(|l| l.contains("\"eval/return\""))
        .map(|l| serde_json::from_str::<Value>(l).unwrap()["eval/return"].as_f64().unwrap())
        .collect();
    let k = (ev.len() / 10).max(1);
    ev[ev.len() - k..].iter().sum::<f64>() / k as f64
}

#[test]
fn the_grid_runs_resumes_and_draws_its_figures_from_the_runs() {
    let tmp = scratch("experiments");
    // A Q* for the targeted runs and `rule` (what `make pretrain` makes).
    let pre = tmp.join("pretrain");
    let out = run_pipeline(pipeline("catch", 1, 1_500, &pre, "exp-pretrain"), LIMIT, "pretrain");
    assert!(out.status.success(), "{}", stderr(&out));
    let q_star = pre.join("checkpoint");
    let runs = tmp.join("runs");
    let (runs_s, q_s) = (runs.display().to_string(), q_star.display().to_string());
    let run_args =
        ["run", "--env", "catch", "--budget", "smoke", "--seeds", "2", "--only", "1,4", "--runs", &runs_s, "--q-star", &q_s, "--no-progress"];
    let out = experiments(&run_args);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("26 runs (0 already finished, 26 to run)"), "{err}");

    // Finished runs are skipped; a run whose marker is gone runs again, alone.
    let out = experiments(&run_args);
    assert!(stderr(&out).contains("(26 already finished, 0 to run)"), "{}", stderr(&out));
    std::fs::remove_file(runs.join("rule__s2/experiment.json")).unwrap();
    let out = experiments(&run_args);
    assert!(out.status.success() && stderr(&out).contains("(25 already finished, 1 to run)"), "{}", stderr(&out));
    // A run left unfinished with a checkpoint goes on from it: a strategy without state is
    // rebuilt from its seed, a learned one takes back the state its attacker saved.
    let log = std::fs::read_to_string(runs.join("rule__s2.log")).unwrap();
    assert!(log.contains("resumed checkpoint=") && log.contains("the strategy's saved state is taken back"), "{log}");
    for name in ["nominal__s1", "delay-dqn__s1"] {
        std::fs::remove_file(runs.join(name).join("experiment.json")).unwrap();
    }
    let out = experiments(&run_args);
    assert!(out.status.success() && stderr(&out).contains("(24 already finished, 2 to run)"), "{}", stderr(&out));
    let log = std::fs::read_to_string(runs.join("nominal__s1.log")).unwrap();
    assert!(log.contains("resumed checkpoint="), "the nominal run went on from its checkpoint:\n{log}");
    let log = std::fs::read_to_string(runs.join("delay-dqn__s1.log")).unwrap();
    assert!(log.contains("the strategy's saved state is taken back"), "the learned attacker went on from its state:\n{log}");
    let reports = common::records::AttackerReport::read_all(&runs.join("delay-dqn__s1")).unwrap();
    let first = reports.iter().find(|r| r.resumed_state_tick.is_none()).expect("the first part's report");
    let resumed = reports.iter().find(|r| r.resumed_state_tick.is_some()).expect("the resumed part's report");
    let last = first.granted_from.unwrap() + first.ticks - 1;
    assert_eq!(resumed.resumed_state_tick, Some(last), "saved after the first part's last tick");
    // Saved as it left, after the learner's last checkpoint was tagged: the two still go
    // together, by the learner's step after that tick.
    assert_eq!(resumed.resumed_offset_ticks, Some(0), "the state goes with the checkpoint resumed from");
    assert!(log.contains("the saved state goes with the learner checkpoint the run resumes from"), "{log}");
    let decisions = |r: &common::records::AttackerReport| r.learned().unwrap().decisions;
    assert_eq!(decisions(resumed), decisions(first) + resumed.ticks, "its decisions go on from the saved count");
    let marker: Value = serde_json::from_str(&std::fs::read_to_string(runs.join("delay-dqn__s1/experiment.json")).unwrap()).unwrap();
    assert_eq!(marker["resumed"], true, "{marker}");

    // Figures and table.
    let figs = tmp.join("results").join("catch");
    let figs_s = figs.display().to_string();
    let out = experiments(&["report", "--env", "catch", "--budget", "smoke", "--seeds", "2", "--only", "1,4", "--runs", &runs_s, "--out", &figs_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    for f in ["exp1.png", "exp4.png"] {
        let bytes = std::fs::read(figs.join(f)).unwrap_or_else(|_| panic!("{f} was drawn"));
        assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000, "{f} is a PNG with content");
    }
    let md = std::fs::read_to_string(figs.join("RESULTS.md")).unwrap();
    // The nominal row's final return is the mean over seeds of each seed's last tenth.
    let seeds: Vec<f64> = (1..=2).map(|s| final_return(&runs.join(format!("nominal__s{s}")))).collect();
    let mean = seeds.iter().sum::<f64>() / 2.0;
    let sd = ((seeds[0] - mean).powi(2) + (seeds[1] - mean).powi(2)).sqrt();
    let row = md.lines().find(|l| l.contains("| `nominal` |")).expect("a nominal row");
    assert!(row.contains(&format!("| {mean:.2} ± {sd:.2} |")), "{row} holds {mean:.2} ± {sd:.2}");
    // Every run of both experiments is in the tables, with its ledger reconciled.
    for name in ["random", "fixed-delay", "delay-dqn", "delay-dqn-targeted", "rule"] {
        let row = md.lines().find(|l| l.contains(&format!("| `{name}` |"))).unwrap_or_else(|| panic!("a row for {name}"));
        assert!(row.contains("| yes |"), "{row}");
    }
    assert!(md.contains("![experiment 4](exp4.png)") && md.contains("Commit:"), "{md}");

    // A finding recomputed by hand from the runs' own metrics: the paired differences of the
    // final returns, their t-interval (2 seeds: t = 12.706) and SPEC section 7's verdict
    // (the smoke budget: negligible 0.1, 2 seeds suffice).
    let found: Value = serde_json::from_str(&std::fs::read_to_string(figs.join("findings.json")).unwrap()).unwrap();
    let f = found["findings"].as_array().unwrap().iter().find(|f| f["claim"] == "random delay lowers the return").expect("the finding");
    let d: Vec<f64> = (1..=2).map(|s| final_return(&runs.join(format!("random__s{s}"))) - final_return(&runs.join(format!("nominal__s{s}")))).collect();
    let mean = (d[0] + d[1]) / 2.0;
    let half = 12.706 * (d[0] - d[1]).abs() / 2f64.sqrt() / 2f64.sqrt();
    assert!((f["mean"].as_f64().unwrap() - mean).abs() < 1e-9, "{f} against {mean}");
    assert!((f["lo"].as_f64().unwrap() - (mean - half)).abs() < 1e-9, "{f}");
    let want = if mean - half >= -0.1 && mean + half <= 0.1 {
        "does-not-hold"
    } else if mean + half < 0.0 {
        "holds"
    } else if mean - half > 0.0 {
        "does-not-hold"
    } else {
        "inconclusive"
    };
    assert_eq!(f["verdict"], want, "{f}");
    assert!(md.contains("| random delay lowers the return | `random` − `nominal` |"), "{md}");
    // The index over env pages has the finding's row with the page's verdict.
    let out = experiments(&["index", "--results", &tmp.join("results").display().to_string()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let index = std::fs::read_to_string(tmp.join("results").join("RESULTS.md")).unwrap();
    let row = index.lines().find(|l| l.contains("random delay lowers the return")).expect("an index row");
    assert!(row.contains(&format!("**{}**", want.replace('-', " "))), "{row}");
    // A page of another budget (`<env>-<steps>`) is a column of its own, beside the env's.
    let other = tmp.join("results").join("catch-40");
    std::fs::create_dir_all(&other).unwrap();
    let mut found = found.clone();
    found["steps"] = 40.into();
    found["findings"].as_array_mut().unwrap().retain(|f| f["claim"] == "random delay lowers the return");
    found["findings"][0]["verdict"] = "does-not-hold".into();
    std::fs::write(other.join("findings.json"), found.to_string()).unwrap();
    let out = experiments(&["index", "--results", &tmp.join("results").display().to_string()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let index = std::fs::read_to_string(tmp.join("results").join("RESULTS.md")).unwrap();
    assert!(index.contains("| [catch](catch/RESULTS.md) | [catch-40](catch-40/RESULTS.md) |"), "{index}");
    assert!(index.contains("[`catch-40`](catch-40/RESULTS.md): 40 learner steps per run"), "{index}");
    let row = index.lines().find(|l| l.contains("random delay lowers the return")).expect("an index row");
    assert!(row.contains(&format!("**{}** | ", want.replace('-', " "))) && row.contains("**does not hold**"), "{row}");

    // A malformed grid is refused before anything runs.
    let bad = tmp.join("bad.toml");
    std::fs::write(&bad, "[[run]]\nname = \"x\"\nlabel = \"x\"\nattack = \"nope\"\n").unwrap();
    let out = experiments(&["run", "--env", "catch", "--grid", &bad.display().to_string()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("in the grid"), "{}", stderr(&out));
}

#[test]
fn plot_draws_the_committed_catch_runs_and_refuses_a_folder_that_is_no_run() {
    let out = scratch("plot");
    let runs = root().join("docs/results/catch/runs");
    let status = Command::new(bin("rdattack"))
        .arg("plot")
        .args(["nominal__s11", "fixed-delay__s11", "telemetry-random__s11"].map(|r| runs.join(r)))
        .arg("--out")
        .arg(&out)
        .output()
        .expect("rdattack plot");
    assert!(status.status.success(), "{}", stderr(&status));
    for f in ["returns.png", "channel.png"] {
        let bytes = std::fs::read(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{f} is a PNG");
        assert!(bytes.len() > 20_000, "{f} has lines drawn, not an empty frame: {} bytes", bytes.len());
    }
    let bad = Command::new(bin("rdattack")).args(["plot"]).arg(&out).output().expect("rdattack plot");
    assert_eq!(bad.status.code(), Some(2));
    assert!(stderr(&bad).contains("is it a run folder"), "{}", stderr(&bad));
}
