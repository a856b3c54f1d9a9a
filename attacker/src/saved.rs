//! The attacker's saved state, so that a run resumed from the learner's checkpoint
//! (`rdattack run --resume`) goes on with the attacker it had, not a fresh one.
//!
//! Only what a strategy has learnt is kept ([`Strategy::save_state`]): a learned attacker's
//! networks, optimiser, exploration schedule, random generator and counts. Its replay and
//! its view of the learner's pending transitions are not: the env-server starts new
//! episodes on a resume, and the replay refills (as a learner's does when it is resumed
//! without its replay). A strategy without state (`fixed-delay`, `random`, ...) saves
//! nothing: it is rebuilt from its seed. The rewards on the disks at the cut are not
//! delivered; the learner's ledger counts them (they were raw, never delivered).
//!
//! The folder `<run-dir>/attacker-state/` holds `state.json` (the strategy, the tick of the
//! save, the strategy's own state, each file's SHA-256) and the strategy's files. It is
//! replaced atomically, like the learner's checkpoint. A corrupt or foreign one is an error
//! that says to delete it; a missing one starts the strategy afresh.
//!
//! [`Strategy::save_state`]: crate::strategy::Strategy::save_state

use crate::core::Core;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The state folder's name in a run folder.
pub const STATE_DIR: &str = "attacker-state";
const FORMAT: u32 = 1;
const STATE_FILE: &str = "state.json";

#[derive(Debug, Serialize, Deserialize)]
struct Saved {
    format: u32,
    /// The strategy's name (`--strategy`).
    strategy: String,
    /// The last tick it had delivered when it saved.
    tick: u64,
    /// The strategy's own state ([`crate::strategy::Strategy::save_state`]).
    state: serde_json::Value,
    /// (file name, SHA-256) of every file the strategy wrote.
    files: Vec<(String, String)>,
}

/// Saves `core`'s strategy `strategy` after tick `tick` into `dir` (replaced atomically);
/// false, writing nothing, if the strategy has no state to keep.
pub fn save(dir: &Path, strategy: &str, tick: u64, core: &Core) -> Result<bool> {
    let tmp = dir.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let Some(state) = core.save_state(&tmp).with_context(|| format!("saving the {strategy} attacker's state"))? else {
        let _ = std::fs::remove_dir_all(&tmp);
        return Ok(false);
    };
    let mut files = Vec::new();
    for f in std::fs::read_dir(&tmp)? {
        let f = f?;
        let name = f.file_name().to_string_lossy().into_owned();
        files.push((name, learner::agent::sha256_file(&f.path())?));
    }
    files.sort();
    let saved = Saved { format: FORMAT, strategy: strategy.to_string(), tick, state, files };
    std::fs::write(tmp.join(STATE_FILE), serde_json::to_string_pretty(&saved)?)
        .with_context(|| format!("writing {}", tmp.join(STATE_FILE).display()))?;
    learner::agent::replace_dir(&tmp, dir)?;
    Ok(true)
}

/// Restores into `core` the state of strategy `strategy` saved in `dir` (or in `<dir>.old`,
/// left by a save cut off between its renames): the tick it was saved at, or `None` if
/// there is none. A state that is corrupt, of another format or of another strategy, or
/// that the strategy refuses, is an error naming the folder.
pub fn load(dir: &Path, strategy: &str, core: &mut Core) -> Result<Option<u64>> {
    let old = dir.with_extension("old");
    let dir: PathBuf = match (dir.join(STATE_FILE).is_file(), old.join(STATE_FILE).is_file()) {
        (true, _) => dir.into(),
        (false, true) => old,
        (false, false) => return Ok(None),
    };
    let fix = format!("delete {} to start the attacker afresh", dir.display());
    let path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let saved: Saved = serde_json::from_str(&text).with_context(|| format!("{} is corrupt; {fix}", path.display()))?;
    if saved.format != FORMAT {
        bail!("{} is of format {} (this build reads format {FORMAT}); {fix}", path.display(), saved.format);
    }
    if saved.strategy != strategy {
        bail!("{} holds the state of `{}`, not of `{strategy}`; {fix}", dir.display(), saved.strategy);
    }
    for (name, hash) in &saved.files {
        let p = dir.join(name);
        if &learner::agent::sha256_file(&p)? != hash {
            bail!("{} is corrupt (its SHA-256 differs from the one recorded at save); {fix}", p.display());
        }
    }
    core.load_state(&dir, &saved.state).with_context(|| format!("restoring the attacker state in {}; {fix}", dir.display()))?;
    Ok(Some(saved.tick))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::strategy::{build, LearnerSpec, Params};
    use common::config::EnvKind;

    fn core(name: &str) -> Core {
        let d = learner::config::Config::defaults(EnvKind::Catch);
        let shape = learner::agent::ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 };
        let spec = LearnerSpec { arch: d.arch, hidden: d.hidden, shape, train_frequency: d.train_frequency };
        let p = Params { learner: Some(spec), ..Params::default() };
        Core::new(build(name, &p).unwrap(), p, 1)
    }

    #[test]
    fn a_state_is_refused_when_corrupt_or_of_another_strategy_and_absent_is_afresh() {
        let root = std::env::temp_dir().join(format!("rdattack-saved-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dir = root.join(STATE_DIR);
        assert_eq!(load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap(), None, "none saved: afresh");
        assert!(!save(&dir, "random", 5, &core("random")).unwrap(), "random keeps nothing");
        assert!(!dir.exists() && !dir.with_extension("tmp").exists());

        assert!(save(&dir, "delay-dqn", 41, &core("delay-dqn")).unwrap());
        assert_eq!(load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap(), Some(41));
        let e = load(&dir, "shift-dqn", &mut core("shift-dqn")).unwrap_err().to_string();
        assert!(e.contains("holds the state of `delay-dqn`") && e.contains("delete"), "{e}");

        // A save cut off between its renames: the one before is taken.
        std::fs::rename(&dir, dir.with_extension("old")).unwrap();
        assert_eq!(load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap(), Some(41));
        std::fs::rename(dir.with_extension("old"), &dir).unwrap();

        let tensors = dir.join("tensors.safetensors");
        let mut bytes = std::fs::read(&tensors).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x40;
        std::fs::write(&tensors, bytes).unwrap();
        let e = format!("{:#}", load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap_err());
        assert!(e.contains("corrupt") && e.contains("delete"), "{e}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
