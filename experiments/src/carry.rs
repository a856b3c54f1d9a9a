//! Carrying a grid's runs to another machine, so that runs longer than one machine's stay
//! (Pong's, several hours each) go on where they stopped.
//!
//! `experiments carry --to DIR` copies the run folders of the chosen runs and seeds, as the
//! grid folder holds them, into DIR: every record at a folder's top level (config, metrics,
//! summary, marker, ...), its log and, unless it has finished, its newest learner
//! checkpoint and attacker state (`checkpoint`, or `checkpoint.old` when a save was cut
//! between its renames; likewise `attacker-state`), and `carried.json`, which names the env, budget and steps and lists
//! each file with its size and SHA-256. Each copied checkpoint is checked against the hashes
//! in its own `state.json`, so a checkpoint replaced while it was being copied is refused.
//! DIR is written aside and swapped in with renames, so a carry cut short leaves the previous
//! one (or, between the two renames, `DIR.replaced`, which the next carry puts back).
//!
//! `experiments carry --from DIR` checks every file against `carried.json` first, then copies
//! each run folder into the grid folder, where `experiments run` goes on from its checkpoint
//! as on the machine that made it. A run folder already there is kept, with a message; the
//! command fails (exit 1, after copying the rest) if a kept folder is behind its carried
//! run (unfinished while the carried one finished, or with an older or no checkpoint), so
//! the stale one is not resumed unnoticed.

use std::path::{Component, Path, PathBuf};

use anyhow::{bail, Context, Result};
use attacker::saved::checkpoint_step;
use serde::{Deserialize, Serialize};

/// The manifest of a carried folder.
pub const MANIFEST: &str = "carried.json";
const FORMAT: u32 = 1;
/// The folders below a run folder that are carried: of each pair, the first that holds a
/// `state.json` (the second is left by a save cut between its renames).
const SAVED: [[&str; 2]; 2] = [[attacker::saved::LEARNER_CHECKPOINT, "checkpoint.old"], [attacker::saved::STATE_DIR, "attacker-state.old"]];
const STATE_FILE: &str = "state.json";

/// Which grid a carry belongs to: `carry --from` takes it only into the same one.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Origin {
    pub env: String,
    /// The budget's name in grid.toml.
    pub budget: String,
    /// Learner steps per run.
    pub steps: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct Manifest {
    format: u32,
    origin: Origin,
    /// The commit and machine the runs were carried from.
    commit: String,
    machine: String,
    runs: Vec<CarriedRun>,
}

#[derive(Debug, Serialize, Deserialize)]
struct CarriedRun {
    /// The run folder's name (`<run>__s<seed>`).
    folder: String,
    /// The agent step of its learner checkpoint (none: the run had not saved one).
    checkpoint_step: Option<u64>,
    /// Whether the run had finished (its marker is there).
    finished: bool,
    files: Vec<CarriedFile>,
}

#[derive(Debug, Serialize, Deserialize)]
struct CarriedFile {
    /// Relative to the carried folder: `<folder>/...`, or `<folder>.log`.
    path: String,
    bytes: u64,
    sha256: String,
}

/// What one carry did, a line per run folder.
#[derive(Debug, Default)]
pub struct Carried {
    pub lines: Vec<String>,
    /// Folders kept (`--from`) that are behind their carried runs ([`carry_in`]).
    pub kept_behind: Vec<String>,
}

/// The SHA-256 a checkpoint records of a file (the learner's, so the two always agree).
fn sha256_file(path: &Path) -> Result<String> {
    Ok(learner::agent::sha256_file(path)?)
}

/// The plain files directly in `dir`, sorted by name.
fn files_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let e = e?;
        if e.file_type()?.is_file() {
            out.push(e.path());
        }
    }
    out.sort();
    Ok(out)
}

/// Whether the saved folder `dir` (a learner checkpoint or an attacker state, copied) holds
/// every file its `state.json` lists, with the SHA-256 recorded there.
fn consistent(dir: &Path) -> Result<bool> {
    let state: serde_json::Value = common::records::read_json(&dir.join(STATE_FILE))?;
    let Some(files) = state["files"].as_array() else { return Ok(false) };
    for f in files {
        let (Some(name), Some(sha)) = (f[0].as_str(), f[1].as_str()) else { return Ok(false) };
        match sha256_file(&dir.join(name)) {
            Ok(got) if got == sha => {}
            _ => return Ok(false),
        }
    }
    Ok(true)
}

/// `p` as an absolute path without `.` or `..` (the parts that exist resolved).
fn absolute(p: &Path) -> Result<PathBuf> {
    let abs = std::path::absolute(p).with_context(|| format!("resolving {}", p.display()))?;
    let mut out = PathBuf::new();
    for c in abs.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    Ok(out)
}

/// Copies `src` to `dst`, making `dst`'s folder; the bytes copied.
fn copy(src: &Path, dst: &Path) -> Result<u64> {
    let parent = dst.parent().expect("a file has a folder");
    std::fs::create_dir_all(parent).with_context(|| format!("making {}", parent.display()))?;
    std::fs::copy(src, dst).with_context(|| format!("copying {} to {}", src.display(), dst.display()))
}

/// Copies run folder `folder` of grid folder `runs` into `tmp/folder` (and its log into
/// `tmp`); its entry in the manifest.
fn carry_run(runs: &Path, folder: &str, tmp: &Path) -> Result<CarriedRun> {
    let run = runs.join(folder);
    let mut files: Vec<PathBuf> = files_in(&run)?
        .into_iter()
        // A record being replaced (`write_json`'s `.json.tmp`) is not a record yet.
        .filter(|p| !p.to_string_lossy().ends_with(".tmp"))
        .collect();
    let log = runs.join(format!("{folder}.log"));
    if log.is_file() {
        files.push(log);
    }
    // Of each pair the first with a state (the learner's checkpoint first); none for a
    // finished run, whose report needs only its records.
    let finished = run.join(common::records::MARKER_FILE).is_file();
    let saved: Vec<Option<PathBuf>> = SAVED
        .iter()
        .map(|pair| pair.iter().map(|d| run.join(d)).find(|d| !finished && d.join(STATE_FILE).is_file()))
        .collect();
    for dir in saved.iter().flatten() {
        files.extend(files_in(dir)?);
    }
    std::fs::create_dir_all(tmp.join(folder)).with_context(|| format!("making {}", tmp.join(folder).display()))?;
    let mut carried = Vec::new();
    for src in &files {
        let rel = src.strip_prefix(runs).expect("below the grid folder").to_string_lossy().into_owned();
        let dst = tmp.join(&rel);
        let bytes = copy(src, &dst)?;
        // Hashed as copied: what `--from` checks is what was taken.
        carried.push(CarriedFile { path: rel, bytes, sha256: sha256_file(&dst)? });
    }
    for dir in saved.iter().flatten() {
        let copied = tmp.join(dir.strip_prefix(runs).expect("below the grid folder"));
        if !consistent(&copied)? {
            bail!(
                "{} changed while it was copied (a run is still saving it): stop `experiments run` (Ctrl-C saves a checkpoint) and carry again",
                dir.display()
            );
        }
    }
    let checkpoint_step = saved[0].as_deref().and_then(checkpoint_step);
    Ok(CarriedRun { folder: folder.to_string(), checkpoint_step, finished, files: carried })
}

fn describe(finished: bool, checkpoint_step: Option<u64>, with: &str) -> String {
    match (finished, checkpoint_step) {
        (true, _) => "finished".to_string(),
        (false, Some(s)) => format!("{with} at step {s}"),
        (false, None) => "no checkpoint yet (starts again from nothing)".to_string(),
    }
}

/// Copies run folders `folders` of grid folder `runs` (those that exist) into `to`,
/// replacing the carry `to` held; refuses a `to` that holds anything else, or that is, holds
/// or lies inside `runs`.
pub fn carry_out(runs: &Path, folders: &[String], to: &Path, origin: &Origin, commit: &str, machine: &str) -> Result<Carried> {
    let (abs_to, abs_runs) = (absolute(to)?, absolute(runs)?);
    if abs_to.file_name().is_none() || abs_to.starts_with(&abs_runs) || abs_runs.starts_with(&abs_to) {
        bail!("--to {}: give a folder of its own, outside the grid folder {} and not holding it", to.display(), runs.display());
    }
    let with_suffix = |s: &str| {
        let mut name = abs_to.file_name().expect("checked above").to_os_string();
        name.push(s);
        abs_to.with_file_name(name)
    };
    let (tmp, aside) = (with_suffix(".carrying"), with_suffix(".replaced"));
    // A carry cut between its two renames left the previous one aside: put it back.
    if !abs_to.exists() && aside.join(MANIFEST).is_file() {
        std::fs::rename(&aside, &abs_to).with_context(|| format!("putting back {}", aside.display()))?;
    }
    if abs_to.exists() && !abs_to.join(MANIFEST).is_file() {
        bail!("--to {}: it exists and is not a carry (no {MANIFEST}); choose another folder or remove it", to.display());
    }
    let present: Vec<&String> = folders.iter().filter(|f| runs.join(f).is_dir()).collect();
    if present.is_empty() {
        bail!("{} holds none of the chosen run folders: nothing to carry (check --env, --run, --seeds and --runs)", runs.display());
    }
    for stale in [&tmp, &aside] {
        if stale.exists() {
            std::fs::remove_dir_all(stale).with_context(|| format!("removing the unfinished {}", stale.display()))?;
        }
    }
    let mut manifest =
        Manifest { format: FORMAT, origin: origin.clone(), commit: commit.into(), machine: machine.into(), runs: Vec::new() };
    let mut out = Carried::default();
    for folder in present {
        let run = match carry_run(runs, folder, &tmp) {
            Ok(run) => run,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(e);
            }
        };
        out.lines.push(format!(
            "{folder}: {} files, {:.1} MB, {}",
            run.files.len(),
            run.files.iter().map(|f| f.bytes).sum::<u64>() as f64 / 1e6,
            describe(run.finished, run.checkpoint_step, "checkpoint")
        ));
        manifest.runs.push(run);
    }
    common::records::write_json(&tmp.join(MANIFEST), &manifest)?;
    if abs_to.exists() {
        std::fs::rename(&abs_to, &aside).with_context(|| format!("moving the previous carry aside to {}", aside.display()))?;
    }
    std::fs::rename(&tmp, &abs_to).with_context(|| format!("renaming {} to {}", tmp.display(), abs_to.display()))?;
    if aside.exists() {
        std::fs::remove_dir_all(&aside).with_context(|| format!("removing the previous carry {}", aside.display()))?;
    }
    Ok(out)
}

/// Checks the carried folder `from` against its manifest and `origin`, then copies each run
/// folder it holds into grid folder `runs`, keeping any already there.
pub fn carry_in(from: &Path, runs: &Path, origin: &Origin) -> Result<Carried> {
    let path = from.join(MANIFEST);
    if !path.is_file() {
        bail!("{} is not a carried grid folder (no {MANIFEST}; `experiments carry --to` writes one)", from.display());
    }
    let manifest: Manifest = common::records::read_json(&path)?;
    if manifest.format != FORMAT {
        bail!("{}: carry format {} (this build reads {FORMAT}); carry it with commit {}", path.display(), manifest.format, manifest.commit);
    }
    if manifest.origin != *origin {
        let o = &manifest.origin;
        bail!(
            "{} was carried from the {} grid, budget {}, {} steps a run; take it back with --env {} --budget {} --steps {}",
            from.display(),
            o.env,
            o.budget,
            o.steps,
            o.env,
            o.budget,
            o.steps
        );
    }
    for run in &manifest.runs {
        for f in &run.files {
            let p = from.join(&f.path);
            if !p.is_file() {
                bail!("{} lists {}, which is missing; nothing was copied", path.display(), p.display());
            }
            if sha256_file(&p)? != f.sha256 {
                bail!(
                    "{} is damaged (its SHA-256 differs from the one in {MANIFEST}); nothing was copied: restore it (`git checkout -- {}`) or carry it again",
                    p.display(),
                    from.display()
                );
            }
        }
    }
    let mut out = Carried::default();
    for run in &manifest.runs {
        let dst = runs.join(&run.folder);
        if dst.exists() {
            let here = SAVED[0].iter().find_map(|c| checkpoint_step(&dst.join(c)));
            // Behind: unfinished here while the carried run finished, with an older (or no)
            // checkpoint than the carried one, or without the attacker state it carries (a
            // learned attacker's run without it starts again from nothing). A finished
            // folder here is never behind.
            let done_here = dst.join(common::records::MARKER_FILE).is_file();
            let att_prefix = format!("{}/{}", run.folder, SAVED[1][0]);
            let carried_att = run.files.iter().any(|f| f.path.starts_with(&att_prefix));
            let att_here = SAVED[1].iter().any(|d| dst.join(d).is_dir());
            if !done_here && (run.finished || here < run.checkpoint_step || (carried_att && !att_here)) {
                out.kept_behind.push(dst.display().to_string());
            }
            out.lines.push(format!(
                "{}: kept the folder already in {} (checkpoint {}); remove it to take the carried one (checkpoint {})",
                run.folder,
                runs.display(),
                here.map_or("none".into(), |s| format!("at step {s}")),
                run.checkpoint_step.map_or("none".into(), |s| format!("at step {s}")),
            ));
            continue;
        }
        // Copied aside and renamed, so a copy cut short is not taken for a run folder.
        let tmp = runs.join(format!("{}.carrying", run.folder));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).with_context(|| format!("removing the unfinished {}", tmp.display()))?;
        }
        std::fs::create_dir_all(&tmp).with_context(|| format!("making {}", tmp.display()))?;
        let mut log = None;
        for f in &run.files {
            let src = from.join(&f.path);
            match f.path.strip_prefix(&format!("{}/", run.folder)) {
                Some(inner) => {
                    copy(&src, &tmp.join(inner))?;
                }
                None => log = Some(src),
            }
        }
        std::fs::rename(&tmp, &dst).with_context(|| format!("renaming {} to {}", tmp.display(), dst.display()))?;
        if let Some(src) = log {
            copy(&src, &runs.join(format!("{}.log", run.folder)))?;
        }
        out.lines.push(format!("{}: {}", run.folder, describe(run.finished, run.checkpoint_step, "goes on from its checkpoint")));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(p: &Path, bytes: &[u8]) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    }

    fn copy_dir(from: &Path, to: &Path) {
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            write(&to.join(e.file_name()), &std::fs::read(e.path()).unwrap());
        }
    }

    /// A saved folder as the learner or the attacker writes it: `state.json` listing one
    /// file and its SHA-256.
    fn saved(dir: &Path, step: u64, bytes: &[u8]) {
        write(&dir.join("tensors.safetensors"), bytes);
        let sha = sha256_file(&dir.join("tensors.safetensors")).unwrap();
        let state = serde_json::json!({"counters": {"global_step": step}, "files": [["tensors.safetensors", sha]]});
        write(&dir.join(STATE_FILE), state.to_string().as_bytes());
    }

    fn origin() -> Origin {
        Origin { env: "pong".into(), budget: "pong".into(), steps: 2_000_000 }
    }

    /// A grid folder: `a__s1` with both checkpoints, an attacker state and a log; `b__s1`
    /// cut between the renames of both saves (only `.old` folders); `c__s1` finished.
    fn grid(root: &Path) -> PathBuf {
        let runs = root.join("runs");
        write(&runs.join("a__s1/metrics.jsonl"), b"{\"step\":5}\n");
        write(&runs.join("a__s1/config.json"), b"{}");
        write(&runs.join("a__s1/summary.json.tmp"), b"half");
        saved(&runs.join("a__s1/checkpoint"), 200, &[1, 2, 3]);
        saved(&runs.join("a__s1/checkpoint.old"), 100, &[1, 2]);
        saved(&runs.join("a__s1/attacker-state"), 0, &[4]);
        write(&runs.join("a__s1/elsewhere/big.bin"), &[0; 16]);
        write(&runs.join("a__s1.log"), b"log");
        saved(&runs.join("b__s1/checkpoint.old"), 300, &[5]);
        saved(&runs.join("b__s1/attacker-state.old"), 0, &[6]);
        write(&runs.join("c__s1/experiment.json"), b"{}");
        saved(&runs.join("c__s1/checkpoint"), 400, &[7]);
        runs
    }

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn a_carried_grid_comes_back_file_for_file_with_its_newest_saves_only() {
        let root = std::env::temp_dir().join(format!("rdx-carry-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let runs = grid(&root);
        let folders = names(&["a__s1", "b__s1", "c__s1", "d__s1"]);
        let to = root.join("carried");
        let out = carry_out(&runs, &folders, &to, &origin(), "abc", "here").unwrap();
        assert_eq!(out.lines.len(), 3, "{:?}", out.lines);
        assert!(out.lines[0].contains("checkpoint at step 200"), "{}", out.lines[0]);
        assert!(out.lines[1].contains("checkpoint at step 300"), "{}", out.lines[1]);
        assert!(out.lines[2].ends_with("finished"), "{}", out.lines[2]);
        // What is left out: the older checkpoint, a record half-written, other folders, a
        // finished run's checkpoint.
        for absent in ["a__s1/checkpoint.old", "a__s1/summary.json.tmp", "a__s1/elsewhere", "d__s1", "c__s1/checkpoint"] {
            assert!(!to.join(absent).exists(), "{absent} was carried");
        }

        let fresh = root.join("fresh");
        std::fs::create_dir_all(&fresh).unwrap();
        let back = carry_in(&to, &fresh, &origin()).unwrap();
        assert!(back.lines[0].contains("goes on from its checkpoint at step 200"), "{}", back.lines[0]);
        for f in [
            "a__s1/metrics.jsonl",
            "a__s1/config.json",
            "a__s1/checkpoint/state.json",
            "a__s1/checkpoint/tensors.safetensors",
            "a__s1/attacker-state/tensors.safetensors",
            "a__s1.log",
            "b__s1/checkpoint.old/state.json",
            "b__s1/attacker-state.old/tensors.safetensors",
            "c__s1/experiment.json",
        ] {
            assert_eq!(std::fs::read(fresh.join(f)).unwrap(), std::fs::read(runs.join(f)).unwrap(), "{f}");
        }
        // A folder already there is kept; a second carry replaces the first.
        write(&fresh.join("a__s1/metrics.jsonl"), b"mine");
        std::fs::remove_dir_all(fresh.join("b__s1")).unwrap();
        let again = carry_in(&to, &fresh, &origin()).unwrap();
        assert!(again.lines[0].contains("kept the folder already"), "{}", again.lines[0]);
        assert!(again.kept_behind.is_empty(), "the kept folder's checkpoint is the carried one's: {:?}", again.kept_behind);
        assert_eq!(std::fs::read(fresh.join("a__s1/metrics.jsonl")).unwrap(), b"mine");
        // A kept folder without the carried attacker state, or without the carried
        // checkpoint, is named, for the command to fail on.
        std::fs::remove_dir_all(fresh.join("a__s1/attacker-state")).unwrap();
        let behind = carry_in(&to, &fresh, &origin()).unwrap();
        assert_eq!(behind.kept_behind, [fresh.join("a__s1").display().to_string()]);
        copy_dir(&to.join("a__s1/attacker-state"), &fresh.join("a__s1/attacker-state"));
        assert!(carry_in(&to, &fresh, &origin()).unwrap().kept_behind.is_empty());
        std::fs::remove_dir_all(fresh.join("a__s1/checkpoint")).unwrap();
        let behind = carry_in(&to, &fresh, &origin()).unwrap();
        assert_eq!(behind.kept_behind, [fresh.join("a__s1").display().to_string()]);
        // A finished run kept unfinished is behind; kept finished, it never is.
        std::fs::remove_file(fresh.join("c__s1/experiment.json")).unwrap();
        let behind = carry_in(&to, &fresh, &origin()).unwrap();
        assert_eq!(behind.kept_behind.len(), 2, "{:?}", behind.kept_behind);
        assert!(behind.kept_behind[1].ends_with("c__s1"), "{:?}", behind.kept_behind);
        write(&fresh.join("a__s1/experiment.json"), b"{}");
        write(&fresh.join("c__s1/experiment.json"), b"{}");
        assert!(carry_in(&to, &fresh, &origin()).unwrap().kept_behind.is_empty());
        assert!(fresh.join("b__s1/checkpoint.old/state.json").is_file());
        carry_out(&runs, &folders[..1], &to, &origin(), "def", "here").unwrap();
        assert!(!to.join("c__s1").exists(), "the previous carry was replaced");
        assert!(!root.join("carried.replaced").exists() && !root.join("carried.carrying").exists());
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_carry_refuses_a_folder_it_would_destroy_a_checkpoint_being_replaced_and_another_grid() {
        let root = std::env::temp_dir().join(format!("rdx-carry-refuse-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let runs = grid(&root);
        let a = names(&["a__s1"]);
        // Not a carry, the grid folder itself, a folder inside it, one holding it, `.`.
        write(&root.join("notes/keep.md"), b"mine");
        for to in [root.join("notes"), runs.clone(), runs.join("x"), root.clone(), root.join("carried/..")] {
            let e = format!("{:#}", carry_out(&runs, &a, &to, &origin(), "abc", "here").unwrap_err());
            assert!(e.contains("--to"), "{}: {e}", to.display());
        }
        assert_eq!(std::fs::read(root.join("notes/keep.md")).unwrap(), b"mine");
        assert!(runs.join("a__s1/checkpoint.old/state.json").is_file());
        // A checkpoint whose files no longer match its state.json (a save replaced it while
        // it was copied) is refused, and the carry there before is left whole.
        let to = root.join("carried");
        carry_out(&runs, &a, &to, &origin(), "abc", "here").unwrap();
        write(&runs.join("a__s1/checkpoint/tensors.safetensors"), &[9, 9]);
        let e = format!("{:#}", carry_out(&runs, &a, &to, &origin(), "abc", "here").unwrap_err());
        assert!(e.contains("changed while it was copied"), "{e}");
        assert_eq!(std::fs::read(to.join("a__s1/checkpoint/tensors.safetensors")).unwrap(), [1, 2, 3]);
        assert!(!root.join("carried.carrying").exists(), "the refused copy was left behind");
        // Another grid's carry is not taken.
        let other = Origin { steps: 400_000, ..origin() };
        let e = format!("{:#}", carry_in(&to, &root.join("fresh"), &other).unwrap_err());
        assert!(e.contains("--steps 2000000"), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_damaged_carry_is_refused_before_anything_is_copied() {
        let root = std::env::temp_dir().join(format!("rdx-carry-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let runs = grid(&root);
        let to = root.join("carried");
        carry_out(&runs, &names(&["a__s1", "c__s1"]), &to, &origin(), "abc", "here").unwrap();
        write(&to.join("c__s1/experiment.json"), b"{\"changed\":1}");
        let fresh = root.join("fresh");
        std::fs::create_dir_all(&fresh).unwrap();
        let e = format!("{:#}", carry_in(&to, &fresh, &origin()).unwrap_err());
        assert!(e.contains("c__s1/experiment.json is damaged"), "{e}");
        assert!(!fresh.join("a__s1").exists(), "a run was copied from a damaged carry");
        std::fs::remove_file(to.join("c__s1/experiment.json")).unwrap();
        let e = format!("{:#}", carry_in(&to, &fresh, &origin()).unwrap_err());
        assert!(e.contains("which is missing"), "{e}");
        std::fs::remove_file(to.join(MANIFEST)).unwrap();
        let e = format!("{:#}", carry_in(&to, &fresh, &origin()).unwrap_err());
        assert!(e.contains("not a carried grid folder"), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
