//! Carrying a grid's runs to another machine, so that runs longer than one machine's stay
//! (Pong's, several hours each) go on where they stopped.
//!
//! `experiments carry --to DIR` copies the run folders of the chosen runs and seeds, as the
//! grid folder holds them, into DIR: every record at a folder's top level (config, metrics,
//! summary, marker, ...), its log, its learner checkpoint and its attacker's saved state, and
//! `carried.json`, which lists each file with its size and SHA-256. It leaves out
//! `checkpoint.old` (the checkpoint before the last, kept only while a save is replaced),
//! unless the folder has nothing newer, and anything else below the folder. DIR is written
//! aside and renamed into place, so a carry cut short leaves the previous one whole.
//!
//! `experiments carry --from DIR` checks every file against `carried.json` first, then copies
//! each run folder into the grid folder, where `experiments run` goes on from its checkpoint
//! as on the machine that made it. A run folder already there is kept, with a message.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The manifest of a carried folder.
pub const MANIFEST: &str = "carried.json";
const FORMAT: u32 = 1;
/// The folders below a run folder that are carried, newest first: `checkpoint.old` only
/// when there is no `checkpoint`.
const CHECKPOINTS: [&str; 2] = ["checkpoint", "checkpoint.old"];
const ATTACKER_STATE: &str = attacker::saved::STATE_DIR;

#[derive(Debug, Serialize, Deserialize)]
struct Manifest {
    format: u32,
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
}

fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

/// The agent step of the learner checkpoint in `dir`, from its `state.json`.
fn checkpoint_step(dir: &Path) -> Option<u64> {
    let state: serde_json::Value = common::records::read_json(&dir.join("state.json")).ok()?;
    state["counters"]["global_step"].as_u64()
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

/// The files of run folder `run` (in `runs`) that are carried, relative to `runs`.
fn carried_files(runs: &Path, folder: &str) -> Result<(Vec<String>, Option<u64>)> {
    let run = runs.join(folder);
    let rel = |p: &Path| p.strip_prefix(runs).expect("below the grid folder").to_string_lossy().into_owned();
    let mut files: Vec<String> = files_in(&run)?
        .iter()
        // A record being replaced (`write_json`'s `.json.tmp`) is not a record yet.
        .filter(|p| !p.to_string_lossy().ends_with(".tmp"))
        .map(|p| rel(p))
        .collect();
    let log = runs.join(format!("{folder}.log"));
    if log.is_file() {
        files.push(rel(&log));
    }
    let mut step = None;
    if let Some(ck) = CHECKPOINTS.iter().map(|c| run.join(c)).find(|c| c.join("state.json").is_file()) {
        step = checkpoint_step(&ck);
        files.extend(files_in(&ck)?.iter().map(|p| rel(p)));
    }
    let att = run.join(ATTACKER_STATE);
    if att.is_dir() {
        files.extend(files_in(&att)?.iter().map(|p| rel(p)));
    }
    Ok((files, step))
}

/// Copies run folders `folders` of grid folder `runs` (those that exist) into `to`,
/// replacing what `to` held; `commit` and `machine` are recorded.
pub fn carry_out(runs: &Path, folders: &[String], to: &Path, commit: &str, machine: &str) -> Result<Carried> {
    let present: Vec<&String> = folders.iter().filter(|f| runs.join(f).is_dir()).collect();
    if present.is_empty() {
        bail!("{} holds none of the chosen run folders: nothing to carry (check --env, --run, --seeds and --runs)", runs.display());
    }
    let tmp = to.with_extension("carrying");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing the unfinished {}", tmp.display()))?;
    }
    let mut manifest = Manifest { format: FORMAT, commit: commit.into(), machine: machine.into(), runs: Vec::new() };
    let mut out = Carried::default();
    for folder in present {
        let (files, checkpoint_step) = carried_files(runs, folder)?;
        let mut carried = Vec::new();
        for f in &files {
            let (src, dst) = (runs.join(f), tmp.join(f));
            std::fs::create_dir_all(dst.parent().expect("a file has a folder"))?;
            let bytes = std::fs::copy(&src, &dst).with_context(|| format!("copying {} to {}", src.display(), dst.display()))?;
            // Hashed as copied: a file the run was still writing is recorded as it was taken.
            carried.push(CarriedFile { path: f.clone(), bytes, sha256: sha256_file(&dst)? });
        }
        let finished = runs.join(folder).join(common::records::MARKER_FILE).is_file();
        out.lines.push(format!(
            "{folder}: {} files, {:.1} MB, {}",
            carried.len(),
            carried.iter().map(|f| f.bytes).sum::<u64>() as f64 / 1e6,
            match (finished, checkpoint_step) {
                (true, _) => "finished".to_string(),
                (false, Some(s)) => format!("checkpoint at step {s}"),
                (false, None) => "no checkpoint yet (starts again from nothing)".to_string(),
            }
        ));
        manifest.runs.push(CarriedRun { folder: folder.clone(), checkpoint_step, finished, files: carried });
    }
    common::records::write_json(&tmp.join(MANIFEST), &manifest)?;
    if to.exists() {
        std::fs::remove_dir_all(to).with_context(|| format!("removing the previous carry in {}", to.display()))?;
    }
    if let Some(p) = to.parent() {
        std::fs::create_dir_all(p)?;
    }
    std::fs::rename(&tmp, to).with_context(|| format!("renaming {} to {}", tmp.display(), to.display()))?;
    Ok(out)
}

/// Checks the carried folder `from` against its manifest, then copies each run folder it
/// holds into grid folder `runs`, keeping any already there.
pub fn carry_in(from: &Path, runs: &Path) -> Result<Carried> {
    let manifest: Manifest = common::records::read_json(&from.join(MANIFEST))
        .with_context(|| format!("{} is not a carried grid folder (`experiments carry --to` writes one)", from.display()))?;
    if manifest.format != FORMAT {
        bail!("{}: carry format {} (this build reads {FORMAT})", from.join(MANIFEST).display(), manifest.format);
    }
    for run in &manifest.runs {
        for f in &run.files {
            let p = from.join(&f.path);
            let sha = sha256_file(&p).with_context(|| format!("{} lists {}, which is missing", MANIFEST, f.path))?;
            if sha != f.sha256 {
                bail!("{} is damaged (its SHA-256 differs from {}'s): carry it again; nothing was copied", p.display(), MANIFEST);
            }
        }
    }
    let mut out = Carried::default();
    for run in &manifest.runs {
        let dst = runs.join(&run.folder);
        if dst.exists() {
            let here = CHECKPOINTS.iter().find_map(|c| checkpoint_step(&dst.join(c)));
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
            std::fs::remove_dir_all(&tmp)?;
        }
        let mut log = None;
        for f in &run.files {
            let src = from.join(&f.path);
            let dst = match f.path.strip_prefix(&format!("{}/", run.folder)) {
                Some(inner) => tmp.join(inner),
                None => {
                    log = Some(src);
                    continue;
                }
            };
            std::fs::create_dir_all(dst.parent().expect("a file has a folder"))?;
            std::fs::copy(&src, &dst).with_context(|| format!("copying {} to {}", src.display(), dst.display()))?;
        }
        std::fs::rename(&tmp, &dst).with_context(|| format!("renaming {} to {}", tmp.display(), dst.display()))?;
        if let Some(src) = log {
            std::fs::copy(&src, runs.join(format!("{}.log", run.folder)))?;
        }
        out.lines.push(format!(
            "{}: {}",
            run.folder,
            match (run.finished, run.checkpoint_step) {
                (true, _) => "finished".to_string(),
                (false, Some(s)) => format!("goes on from its checkpoint at step {s}"),
                (false, None) => "no checkpoint (starts again from nothing)".to_string(),
            }
        ));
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

    /// A grid folder: `a__s1` with both checkpoints, an attacker state and a log;
    /// `b__s1` cut between a save's renames (only `checkpoint.old`); `c__s1` finished.
    fn grid(root: &Path) -> PathBuf {
        let runs = root.join("runs");
        write(&runs.join("a__s1/metrics.jsonl"), b"{\"step\":5}\n");
        write(&runs.join("a__s1/config.json"), b"{}");
        write(&runs.join("a__s1/summary.json.tmp"), b"half");
        write(&runs.join("a__s1/checkpoint/state.json"), br#"{"counters":{"global_step":200}}"#);
        write(&runs.join("a__s1/checkpoint/tensors.safetensors"), &[1, 2, 3]);
        write(&runs.join("a__s1/checkpoint.old/state.json"), br#"{"counters":{"global_step":100}}"#);
        write(&runs.join("a__s1/attacker-state/state.json"), b"{}");
        write(&runs.join("a__s1/elsewhere/big.bin"), &[0; 16]);
        write(&runs.join("a__s1.log"), b"log");
        write(&runs.join("b__s1/checkpoint.old/state.json"), br#"{"counters":{"global_step":300}}"#);
        write(&runs.join("c__s1/experiment.json"), b"{}");
        runs
    }

    #[test]
    fn a_carried_grid_comes_back_file_for_file_with_its_newest_checkpoints_only() {
        let root = std::env::temp_dir().join(format!("rdx-carry-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let runs = grid(&root);
        let folders: Vec<String> = ["a__s1", "b__s1", "c__s1", "d__s1"].iter().map(|s| s.to_string()).collect();
        let to = root.join("carried");
        let out = carry_out(&runs, &folders, &to, "abc", "here").unwrap();
        assert_eq!(out.lines.len(), 3, "{:?}", out.lines);
        assert!(out.lines[0].contains("checkpoint at step 200"), "{}", out.lines[0]);
        assert!(out.lines[1].contains("checkpoint at step 300"), "{}", out.lines[1]);
        assert!(out.lines[2].ends_with("finished"), "{}", out.lines[2]);
        // What is left out: the older checkpoint, a record half-written, other folders.
        for absent in ["a__s1/checkpoint.old", "a__s1/summary.json.tmp", "a__s1/elsewhere", "d__s1"] {
            assert!(!to.join(absent).exists(), "{absent} was carried");
        }
        assert!(to.join("b__s1/checkpoint.old/state.json").is_file());

        let fresh = root.join("fresh");
        std::fs::create_dir_all(&fresh).unwrap();
        let back = carry_in(&to, &fresh).unwrap();
        assert!(back.lines[0].contains("goes on from its checkpoint at step 200"), "{}", back.lines[0]);
        for f in [
            "a__s1/metrics.jsonl",
            "a__s1/config.json",
            "a__s1/checkpoint/state.json",
            "a__s1/checkpoint/tensors.safetensors",
            "a__s1/attacker-state/state.json",
            "a__s1.log",
            "b__s1/checkpoint.old/state.json",
            "c__s1/experiment.json",
        ] {
            assert_eq!(std::fs::read(fresh.join(f)).unwrap(), std::fs::read(runs.join(f)).unwrap(), "{f}");
        }
        // A folder already there is kept; a second carry replaces the first.
        write(&fresh.join("a__s1/metrics.jsonl"), b"mine");
        std::fs::remove_dir_all(fresh.join("b__s1")).unwrap();
        let again = carry_in(&to, &fresh).unwrap();
        assert!(again.lines[0].contains("kept the folder already"), "{}", again.lines[0]);
        assert_eq!(std::fs::read(fresh.join("a__s1/metrics.jsonl")).unwrap(), b"mine");
        assert!(fresh.join("b__s1/checkpoint.old/state.json").is_file());
        carry_out(&runs, &folders[..1], &to, "def", "here").unwrap();
        assert!(!to.join("c__s1").exists(), "the previous carry was replaced");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_damaged_carry_is_refused_before_anything_is_copied() {
        let root = std::env::temp_dir().join(format!("rdx-carry-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let runs = grid(&root);
        let to = root.join("carried");
        carry_out(&runs, &["a__s1".to_string(), "c__s1".to_string()], &to, "abc", "here").unwrap();
        write(&to.join("c__s1/experiment.json"), b"{\"changed\":1}");
        let fresh = root.join("fresh");
        std::fs::create_dir_all(&fresh).unwrap();
        let e = format!("{:#}", carry_in(&to, &fresh).unwrap_err());
        assert!(e.contains("c__s1/experiment.json is damaged"), "{e}");
        assert!(!fresh.join("a__s1").exists(), "a run was copied from a damaged carry");
        std::fs::remove_file(to.join(MANIFEST)).unwrap();
        let e = format!("{:#}", carry_in(&to, &fresh).unwrap_err());
        assert!(e.contains("not a carried grid folder"), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
