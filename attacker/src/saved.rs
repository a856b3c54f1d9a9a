//! The attacker's saved state, so that a run resumed from the learner's checkpoint
//! (`rdattack run --resume`) goes on with the attacker it had, not a fresh one.
//!
//! What a strategy has learnt is kept ([`Strategy::save_state`]): a learned attacker's
//! networks, optimiser, exploration schedule, random generator and counts. Its replay and
//! its view of the learner's pending transitions are not: the env-server starts new
//! episodes on a resume, and the replay refills (as a learner's does when it is resumed
//! without its replay). `random` and `shift-random` keep their generator, so their draws go
//! on where they stopped. A strategy without state (`fixed-delay`, `rule`, ...) saves only
//! the record that it ran, and is rebuilt from its seed. The rewards on the disks at the
//! cut are not delivered; the learner's ledger counts them (raw, never delivered).
//!
//! The folder `<run-dir>/attacker-state/` holds `state.json` (the strategy, the tick of the
//! save, the learner's checkpoint step on disk then, the learner's step once it had trained
//! on that tick, the strategy's own state, each file's SHA-256) and the strategy's files. On
//! a resume the last two steps place the state against the checkpoint resumed from, in
//! ticks ([`offset_ticks`]). It is saved whenever the learner's checkpoint in
//! `<run-dir>/checkpoint/` is replaced (or every `--save-every` ticks) and when the attacker
//! leaves, and it is replaced atomically, like the learner's checkpoint. A corrupt or
//! foreign one is an error that says what to do; a learned strategy without one cannot
//! resume ([`load`]).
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
    /// The last tick it had delivered when it saved (the env-server's count of that part
    /// of the run).
    tick: u64,
    /// The learner's step in `<run-dir>/checkpoint/` when it saved, if there was one.
    learner_step: Option<u64>,
    /// The learner's step once it has trained on `tick` ([`step_after`]); none when the
    /// step this part of the run started from was not known, or in a state saved before
    /// this field was kept.
    #[serde(default)]
    learner_step_after: Option<u64>,
    /// The strategy's own state ([`crate::strategy::Strategy::save_state`]); null for a
    /// strategy that keeps none.
    state: serde_json::Value,
    /// (file name, SHA-256) of every file the strategy wrote.
    files: Vec<(String, String)>,
}

/// A saved state taken back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Restored {
    /// The tick it was saved after.
    pub tick: u64,
    /// The learner's checkpoint step it was saved with.
    pub learner_step: Option<u64>,
    /// The learner's step once it had trained on `tick`, when it was known.
    pub learner_step_after: Option<u64>,
}

/// Where the learner stands once it has trained on tick `tick` of a part of a run that
/// began at learner step `part_start`: ticks count from 0 in every part (a resumed one too)
/// and each tick is one step of each of the `envs` training envs.
pub fn step_after(part_start: u64, tick: u64, envs: usize) -> u64 {
    part_start + (tick + 1) * envs as u64
}

/// How many ticks a saved state is ahead of (positive) or behind (negative) the learner
/// checkpoint at step `resumes_at`, given the learner's step once it had trained on the
/// state's tick: 0 when they were saved at the same point of the run.
pub fn offset_ticks(step_after: u64, resumes_at: u64, envs: usize) -> i64 {
    (step_after as i64 - resumes_at as i64).div_euclid(envs.max(1) as i64)
}

/// Where a saved state stands against the learner checkpoint a run resumes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// Both steps are known.
    Ticks {
        /// Ticks ahead of (positive) or behind (negative) the checkpoint ([`offset_ticks`]):
        /// 0 when the two were saved at the same point of the run; ±1 after a stop by
        /// signal in the middle of a tick, or a state saved a tick after the checkpoint it
        /// followed; more when the run was cut between the two saves.
        ticks: i64,
        /// The learner's step once it had trained on the state's tick.
        state_step_after: u64,
        /// The step of the checkpoint the run resumes from.
        resumes_at: u64,
    },
    /// The state knows the learner's step after its tick, but the checkpoint the run
    /// resumes from was unreadable when the attacker started.
    CheckpointUnknown { state_step_after: u64 },
    /// The state does not say at which learner step it was saved: saved by an older build,
    /// or by an attacker attached without `--resume` into a resumed run.
    StateUnknown {
        /// The learner's checkpoint step on disk when the state was saved.
        saved_with: Option<u64>,
        /// The step of the checkpoint the run resumes from, if it was readable.
        resumes_at: Option<u64>,
    },
}

impl Placement {
    /// The offset in ticks, when it can be told.
    pub fn ticks(self) -> Option<i64> {
        match self {
            Placement::Ticks { ticks, .. } => Some(ticks),
            _ => None,
        }
    }

    /// Whether the state is where a resume expects it: with the checkpoint, or a tick from
    /// it. Anything else is worth a warning.
    pub fn expected(self) -> bool {
        self.ticks().is_some_and(|t| t.abs() <= 1)
    }
}

impl Restored {
    /// Where this state stands against the learner checkpoint at step `resumes_at` (none
    /// when it was unreadable), in a run of `envs` training envs.
    pub fn placement(&self, resumes_at: Option<u64>, envs: usize) -> Placement {
        match (self.learner_step_after, resumes_at) {
            (Some(after), Some(at)) => Placement::Ticks { ticks: offset_ticks(after, at, envs), state_step_after: after, resumes_at: at },
            (Some(after), None) => Placement::CheckpointUnknown { state_step_after: after },
            (None, resumes_at) => Placement::StateUnknown { saved_with: self.learner_step, resumes_at },
        }
    }
}

/// The folder holding the state: `dir`, or `<dir>.old`, left by a save cut off between its
/// renames; none if neither does.
fn found(dir: &Path) -> Option<PathBuf> {
    [dir.to_path_buf(), dir.with_extension("old")].into_iter().find(|d| d.join(STATE_FILE).is_file())
}

/// Whether `dir` (or `<dir>.old`) holds a state.
pub fn exists(dir: &Path) -> bool {
    found(dir).is_some()
}

/// The learner's checkpoint folder in a run folder.
pub const LEARNER_CHECKPOINT: &str = "checkpoint";

/// The learner checkpoint's own `state.json` in `run_dir` (it is replaced with every save).
pub fn learner_checkpoint(run_dir: &Path) -> PathBuf {
    run_dir.join(LEARNER_CHECKPOINT).join(STATE_FILE)
}

/// The learner's step of the checkpoint in `run_dir`, if it has a readable one.
pub fn learner_step(run_dir: &Path) -> Option<u64> {
    checkpoint_step(&run_dir.join(LEARNER_CHECKPOINT))
}

/// The agent step of the learner checkpoint folder `dir` (`checkpoint`, `checkpoint.old`,
/// a Q*), if its `state.json` is readable.
pub fn checkpoint_step(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join(STATE_FILE)).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["counters"]["global_step"].as_u64()
}

/// Where in the run a state is saved: after tick `tick`, with the learner's checkpoint step
/// then on disk and the learner's step once it has trained on that tick ([`step_after`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SavedAt {
    pub tick: u64,
    pub learner_step: Option<u64>,
    pub learner_step_after: Option<u64>,
}

/// Saves `core`'s strategy `strategy` into `dir` (replaced atomically), stamped `at`.
pub fn save(dir: &Path, strategy: &str, at: SavedAt, core: &Core) -> Result<()> {
    // Of this process alone: another attacker writing into the same folder cannot break it.
    let tmp = dir.with_extension(format!("tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let state = core.save_state(&tmp).with_context(|| format!("saving the {strategy} attacker's state"))?;
    let mut files = Vec::new();
    for f in std::fs::read_dir(&tmp)? {
        let f = f?;
        let name = f.file_name().to_string_lossy().into_owned();
        files.push((name, learner::agent::sha256_file(&f.path())?));
    }
    files.sort();
    let SavedAt { tick, learner_step, learner_step_after } = at;
    let saved =
        Saved { format: FORMAT, strategy: strategy.to_string(), tick, learner_step, learner_step_after, state: state.unwrap_or_default(), files };
    std::fs::write(tmp.join(STATE_FILE), serde_json::to_string_pretty(&saved)?)
        .with_context(|| format!("writing {}", tmp.join(STATE_FILE).display()))?;
    learner::agent::replace_dir(&tmp, dir)
}

/// Restores into `core` the state of strategy `strategy` saved in `dir` (or in `<dir>.old`).
/// Without one, a strategy that keeps state is refused (it would start afresh against a
/// learner that goes on), one that keeps none starts from its seed (`None`). A state that is
/// corrupt, of another format or of another strategy, or that the strategy refuses, is an
/// error naming the folder.
pub fn load(dir: &Path, strategy: &str, core: &mut Core) -> Result<Option<Restored>> {
    let dir = match found(dir) {
        Some(d) => d,
        None if core.keeps_state() => bail!(
            "--resume: {} holds no saved state of the {strategy} attacker (the run was cut before its first save, or made before attackers saved one); a learned attacker cannot go on without it: start the run again without --resume",
            dir.display()
        ),
        None => return Ok(None),
    };
    let fix = "start the run again without --resume";
    let path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}; {fix}", path.display()))?;
    let saved: Saved = serde_json::from_str(&text).with_context(|| format!("{} is corrupt; {fix}", path.display()))?;
    if saved.format != FORMAT {
        bail!("{} is of format {} (this build reads format {FORMAT}); {fix}", path.display(), saved.format);
    }
    if saved.strategy != strategy {
        bail!("{} holds the state of `{}`, not of `{strategy}`: resume with --attack {}", dir.display(), saved.strategy, saved.strategy);
    }
    for (name, hash) in &saved.files {
        let p = dir.join(name);
        let got = learner::agent::sha256_file(&p).map_err(|_| anyhow::anyhow!("{} is missing or unreadable; {fix}", p.display()))?;
        if &got != hash {
            bail!("{} is corrupt (its SHA-256 differs from the one recorded at save); {fix}", p.display());
        }
    }
    match (&saved.state, core.keeps_state()) {
        (serde_json::Value::Null, false) => {}
        (serde_json::Value::Null, true) => bail!("{} was saved by a {strategy} attacker that kept no state; {fix}", dir.display()),
        (state, _) => core.load_state(&dir, state).with_context(|| format!("restoring the attacker state in {}; {fix}", dir.display()))?,
    }
    Ok(Some(Restored { tick: saved.tick, learner_step: saved.learner_step, learner_step_after: saved.learner_step_after }))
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
    fn a_state_is_refused_when_corrupt_foreign_or_missing_for_a_learned_attacker() {
        let root = std::env::temp_dir().join(format!("rdattack-saved-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dir = root.join(STATE_DIR);
        // None saved: a strategy without state starts from its seed; a learned one cannot go on.
        assert_eq!(load(&dir, "random", &mut core("random")).unwrap(), None);
        let e = load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap_err().to_string();
        assert!(e.contains("cannot go on") && e.contains("without --resume"), "{e}");

        let at = |tick, learner_step, learner_step_after| SavedAt { tick, learner_step, learner_step_after };
        save(&dir, "random", at(5, None, None), &core("random")).unwrap();
        assert_eq!(load(&dir, "random", &mut core("random")).unwrap(), Some(Restored { tick: 5, learner_step: None, learner_step_after: None }));
        let e = format!("{:#}", load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap_err());
        assert!(e.contains("holds the state of `random`") && e.contains("--attack random"), "{e}");

        save(&dir, "delay-dqn", at(41, Some(800), Some(842)), &core("delay-dqn")).unwrap();
        assert!(!root.join(format!("attacker-state.tmp-{}", std::process::id())).exists(), "no temporary left");
        let restored = Restored { tick: 41, learner_step: Some(800), learner_step_after: Some(842) };
        assert_eq!(load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap(), Some(restored));
        // A save cut off between its renames: the one before is taken.
        std::fs::rename(&dir, dir.with_extension("old")).unwrap();
        assert!(exists(&dir));
        assert_eq!(load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap().map(|r| r.tick), Some(41));
        std::fs::rename(dir.with_extension("old"), &dir).unwrap();

        let broken = |what: &str, f: &dyn Fn(&Path)| {
            let copy = root.join(format!("broken-{what}"));
            let _ = std::fs::remove_dir_all(&copy);
            std::fs::create_dir_all(&copy).unwrap();
            for e in std::fs::read_dir(&dir).unwrap() {
                let e = e.unwrap();
                std::fs::copy(e.path(), copy.join(e.file_name())).unwrap();
            }
            f(&copy);
            format!("{:#}", load(&copy, "delay-dqn", &mut core("delay-dqn")).unwrap_err())
        };
        let e = broken("bit", &|d| {
            let t = d.join("tensors.safetensors");
            let mut bytes = std::fs::read(&t).unwrap();
            let last = bytes.len() - 1;
            bytes[last] ^= 0x40;
            std::fs::write(&t, bytes).unwrap();
        });
        assert!(e.contains("corrupt") && e.contains("without --resume"), "{e}");
        let e = broken("gone", &|d| std::fs::remove_file(d.join("tensors.safetensors")).unwrap());
        assert!(e.contains("missing"), "{e}");
        let e = broken("json", &|d| std::fs::write(d.join(STATE_FILE), "{ not json").unwrap());
        assert!(e.contains("corrupt"), "{e}");

        // A state saved before the learner's step after its tick was kept still loads,
        // without it.
        let path = dir.join(STATE_FILE);
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(v["learner_step_after"], 842);
        v.as_object_mut().unwrap().remove("learner_step_after");
        std::fs::write(&path, v.to_string()).unwrap();
        assert_eq!(load(&dir, "delay-dqn", &mut core("delay-dqn")).unwrap(), Some(Restored { learner_step_after: None, ..restored }));
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_saved_state_is_placed_against_the_checkpoint_by_ticks() {
        // A first part from step 0, one env (a run of the 400k grid, stopped by signal):
        // the attacker left after tick 333,128 and the learner's last checkpoint is at
        // 333,129, so the two were saved at the same point although the attacker's tag is
        // the checkpoint before it, 300,000.
        assert_eq!(step_after(0, 333_128, 1), 333_129);
        assert_eq!(offset_ticks(step_after(0, 333_128, 1), 333_129, 1), 0);
        // A resumed part from 333,129 with 4 envs: tick 9 is trained on at 333,169; a cut
        // after the checkpoint of 333,161 but before the attacker's save after tick 9
        // leaves it 2 ticks ahead, and one the other way round 3 ticks behind.
        assert_eq!(step_after(333_129, 9, 4), 333_169);
        assert_eq!(offset_ticks(333_169, 333_161, 4), 2);
        assert_eq!(offset_ticks(333_169, 333_181, 4), -3);
    }

    #[test]
    fn a_restored_state_is_placed_or_says_why_it_cannot_be() {
        let r = |after| Restored { tick: 9, learner_step: Some(333_129), learner_step_after: after };
        let ticks = |ticks, resumes_at| Placement::Ticks { ticks, state_step_after: 333_169, resumes_at };
        assert_eq!(r(Some(333_169)).placement(Some(333_169), 4), ticks(0, 333_169));
        assert_eq!(r(Some(333_169)).placement(Some(333_165), 4), ticks(1, 333_165));
        assert_eq!(r(Some(333_169)).placement(Some(333_161), 4), ticks(2, 333_161));
        assert_eq!(r(Some(333_169)).placement(Some(333_181), 4), ticks(-3, 333_181));
        assert_eq!(r(Some(333_169)).placement(Some(333_181), 4).ticks(), Some(-3));
        // No training env is counted as one.
        assert_eq!(r(Some(333_169)).placement(Some(333_167), 0).ticks(), Some(2));
        // With the checkpoint or a tick from it is expected; further, or unknown, is not.
        let expected: Vec<bool> = [333_169, 333_165, 333_173, 333_161, 333_181]
            .iter()
            .map(|&at| r(Some(333_169)).placement(Some(at), 4).expected())
            .collect();
        assert_eq!(expected, [true, true, true, false, false]);
        let unread = r(Some(333_169)).placement(None, 4);
        assert_eq!(unread, Placement::CheckpointUnknown { state_step_after: 333_169 });
        assert_eq!((unread.ticks(), unread.expected()), (None, false));
        let old = r(None).placement(Some(333_169), 4);
        assert_eq!(old, Placement::StateUnknown { saved_with: Some(333_129), resumes_at: Some(333_169) });
        assert_eq!((old.ticks(), old.expected()), (None, false));
        assert_eq!(r(None).placement(None, 4), Placement::StateUnknown { saved_with: Some(333_129), resumes_at: None });
    }
}
