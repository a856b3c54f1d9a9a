//! The learner's training state: online and target Q-networks, Adam, the replay memory,
//! the RNG and the counters, with checkpoints that restore all of it exactly.
//!
//! A checkpoint is a folder: `tensors.safetensors` (online and target weights, Adam
//! moments, as `online.<name>`, `target.<name>`, `adam_m.<name>`, `adam_v.<name>` in f32),
//! `probe.safetensors` (one observation the learner saw, `obs`, with the online network's
//! Q-values for it, `q`, and the input divisor, so another framework can check that it
//! computes the same network), `replay.bin` (when `save_replay`), and `state.json`
//! (config, counters, RNG state and the SHA-256 of each file, so a damaged checkpoint is
//! refused rather than half-loaded). Checkpoints of format 1 (`tensors.ot`, libtorch's
//! archive) are still read.
//! It is written to a temporary folder and renamed into place, so a crash while saving
//! leaves the previous checkpoint intact.

use crate::align::AlignStats;
use crate::ledger::LedgerCounts;
use crate::config::Config;
use crate::device::host_f32;
use crate::dqn::{HostRows, Nets, TensorBatch};
use crate::hostmlp::{argmax, scale_into, scaled};
use crate::net::{Arch, QNet};
use crate::precision::Precision;
use crate::replay::{Batch, Replay};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use tch::{nn, Device, Kind, Tensor};

/// Checkpoint format version: 2 keeps its tensors in safetensors, 1 in libtorch's `.ot`.
pub const CHECKPOINT_FORMAT: u32 = 2;
/// The oldest checkpoint format this build still reads.
const OLDEST_FORMAT: u32 = 1;
/// The tensors file of a checkpoint of the current format.
pub const TENSORS_FILE: &str = "tensors.safetensors";
/// The probe observation and its Q-values.
pub const PROBE_FILE: &str = "probe.safetensors";

/// What the networks see of the environment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObsShape {
    /// One frame: channels, height, width.
    pub frame: [usize; 3],
    /// Frames per observation.
    pub stack: usize,
    /// Size of the action set.
    pub num_actions: usize,
    /// Observation bytes are divided by this.
    pub divisor: u32,
}

impl ObsShape {
    /// Bytes of one frame.
    pub fn frame_bytes(&self) -> usize {
        self.frame.iter().product()
    }
    /// Bytes of one observation.
    pub fn obs_bytes(&self) -> usize {
        self.frame_bytes() * self.stack
    }

    /// Float network input `[B, C*stack, H, W]` from `b` observations of bytes.
    pub fn input(&self, bytes: &[u8], b: usize) -> Tensor {
        let [c, h, w] = self.frame;
        Tensor::from_slice(bytes)
            .view([b as i64, (c * self.stack) as i64, h as i64, w as i64])
            .to_kind(Kind::Float)
            / self.divisor as f64
    }

    /// A sampled minibatch as tensors.
    pub fn tensor_batch(&self, b: &Batch) -> TensorBatch {
        self.tensor_batch_for(b, Precision::Fp32, Arch::Mlp)
    }

    /// The network input of `b` observations for the training passes of a network of
    /// `arch` in `precision`: bf16 in channels-last order for the CNN in bf16 (made in
    /// one pass, [`crate::precision::bf16_channels_last`]), else [`ObsShape::input`]'s f32.
    pub fn train_input(&self, bytes: &[u8], b: usize, precision: Precision, arch: Arch) -> Tensor {
        if precision == Precision::Bf16 && arch == Arch::NatureCnn {
            let [c, h, w] = self.frame;
            crate::precision::bf16_channels_last(bytes, [b, c * self.stack, h, w], self.divisor)
        } else {
            self.input(bytes, b)
        }
    }

    /// [`ObsShape::tensor_batch`], its inputs for a network of `arch` in `precision`
    /// ([`ObsShape::train_input`]).
    pub fn tensor_batch_for(&self, b: &Batch, precision: Precision, arch: Arch) -> TensorBatch {
        let n = b.actions.len();
        TensorBatch {
            obs: self.train_input(&b.obs, n, precision, arch),
            next_obs: self.train_input(&b.next_obs, n, precision, arch),
            actions: Tensor::from_slice(&b.actions).view([n as i64, 1]),
            rewards: Tensor::from_slice(&b.rewards),
            dones: Tensor::from_slice(&b.dones),
            info: None,
            next_info: None,
        }
    }

    /// [`ObsShape::tensor_batch`]'s values on the host, for an update there
    /// ([`Nets::update_rows`]).
    pub fn host_rows(&self, b: &Batch) -> HostRows {
        let mut rows = HostRows { actions: b.actions.clone(), rewards: b.rewards.clone(), dones: b.dones.clone(), ..HostRows::default() };
        scale_into(&b.obs, self.divisor, &mut rows.obs);
        scale_into(&b.next_obs, self.divisor, &mut rows.next_obs);
        rows
    }

    /// The network input shape `[C*stack, H, W]`.
    pub fn net_shape(&self) -> [i64; 3] {
        [(self.frame[0] * self.stack) as i64, self.frame[1] as i64, self.frame[2] as i64]
    }
}

/// Progress counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Agent steps taken (all envs together).
    pub global_step: u64,
    /// Gradient updates made.
    pub updates: u64,
    /// Training games finished.
    pub episodes: u64,
    /// Evaluation rounds run.
    pub eval_rounds: u64,
    /// Target-network syncs.
    pub target_syncs: u64,
    /// Updates left out, all resumes together, while a run resumed without its replay
    /// refilled it ([`Agent::refilling`]): the schedule owes `updates_due - updates_skipped`.
    #[serde(default)]
    pub updates_skipped: u64,
}

/// What a run's summary reports over all its parts, kept in its checkpoints so that a
/// resumed run's summary still covers the parts before the resume.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Records {
    /// The best evaluation round's mean return.
    pub best_eval: Option<f64>,
    /// The newest training games' returns, oldest first, at most [`Records::RECENT`].
    pub recent_returns: std::collections::VecDeque<f64>,
}

impl Records {
    /// Training games in [`Records::recent_returns`].
    pub const RECENT: usize = 20;

    /// Takes in an evaluation round's mean return.
    pub fn eval(&mut self, mean: f64) {
        self.best_eval = Some(self.best_eval.map_or(mean, |b| b.max(mean)));
    }

    /// Takes in a finished training game's return.
    pub fn game(&mut self, ret: f64) {
        self.recent_returns.push_back(ret);
        while self.recent_returns.len() > Self::RECENT {
            self.recent_returns.pop_front();
        }
    }

    /// Mean return of the newest training games.
    pub fn recent_return(&self) -> Option<f64> {
        (!self.recent_returns.is_empty()).then(|| self.recent_returns.iter().sum::<f64>() / self.recent_returns.len() as f64)
    }
}

/// Errors loading a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file is missing or unreadable.
    #[error("checkpoint {path}: {cause}; delete the folder or start without --resume")]
    Io { path: PathBuf, cause: String },
    /// A file does not match the hash recorded when it was saved, or does not parse.
    #[error("checkpoint {path} is corrupt ({cause}); delete it or start without --resume")]
    Corrupt { path: PathBuf, cause: String },
    /// The checkpoint is of another environment or network.
    #[error("checkpoint {path} does not fit this run: {cause}")]
    Mismatch { path: PathBuf, cause: String },
}

#[derive(Debug, Serialize, Deserialize)]
struct State {
    format: u32,
    config: Config,
    shape: ObsShape,
    num_envs: usize,
    counters: Counters,
    align: AlignStats,
    /// The reward ledger's counts (absent in checkpoints of older builds).
    #[serde(default)]
    ledger: LedgerCounts,
    adam_t: u64,
    rng: ChaCha8Rng,
    files: Vec<(String, String)>,
    /// The last step of a refill still under way when this was saved (absent in older
    /// builds' checkpoints): a checkpoint that keeps its replay mid-refill holds only the
    /// refill's transitions, so the refill goes on after it.
    #[serde(default)]
    refill_until: Option<u64>,
    /// The precision of the updates from each step on, oldest first (absent in older builds'
    /// checkpoints: `config`'s precision from step 0).
    #[serde(default)]
    precision_from: Vec<(u64, Precision)>,
    /// MKL's path (`crate::mkl::mode`) from each step on, oldest first (absent in older
    /// builds' checkpoints: see [`legacy_mkl`]).
    #[serde(default)]
    mkl_from: Vec<(u64, String)>,
    /// The best evaluation and the newest training returns (absent in older builds'
    /// checkpoints: a resume of one reports them from the resume on).
    #[serde(default)]
    records: Records,
}

/// The history of a setting (the precision, MKL's path) of a run resumed at `step` with
/// `now`, from the checkpoint's `saved`: a part that took no step leaves no entry, and a
/// change adds one from `step`.
fn history<T: PartialEq>(mut saved: Vec<(u64, T)>, step: u64, now: T) -> Vec<(u64, T)> {
    saved.retain(|(from, _)| *from < step);
    if saved.last().map(|(_, p)| p) != Some(&now) {
        saved.push((step, now));
    }
    saved
}

/// MKL's path of a checkpoint saved before the path was recorded: the one builds before
/// `mkl.rs` took on this CPU (`vendor-check` on an x86 CPU not made by Intel).
fn legacy_mkl() -> &'static str {
    if crate::mkl::applies() {
        "vendor-check"
    } else {
        crate::mkl::mode()
    }
}

/// Reads and checks `state.json` and the hashes of the files it lists.
fn read_state(dir: &Path) -> Result<State, CheckpointError> {
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path)
        .map_err(|e| CheckpointError::Io { path: state_path.clone(), cause: e.to_string() })?;
    let state: State =
        serde_json::from_str(&text).map_err(|e| CheckpointError::Corrupt { path: state_path.clone(), cause: e.to_string() })?;
    if !(OLDEST_FORMAT..=CHECKPOINT_FORMAT).contains(&state.format) {
        return Err(CheckpointError::Mismatch {
            path: dir.into(),
            cause: format!(
                "format {} (this build reads formats {OLDEST_FORMAT} to {CHECKPOINT_FORMAT}; a newer rdattack wrote it)",
                state.format
            ),
        });
    }
    for (name, hash) in &state.files {
        let p = dir.join(name);
        if &sha256_file(&p)? != hash {
            return Err(CheckpointError::Corrupt { path: p, cause: "SHA-256 differs from the one recorded at save".into() });
        }
    }
    Ok(state)
}

type Named = std::collections::HashMap<String, Tensor>;

/// Loads the tensors of a checked checkpoint (their hashes checked by [`read_state`]):
/// `tensors.safetensors`, or `tensors.ot` in a checkpoint of format 1 (opened onto the CPU whatever device saved it: `copy_` moves
/// each tensor to where it goes).
fn read_tensors(dir: &Path, format: u32) -> Result<(PathBuf, Named), CheckpointError> {
    let safe = dir.join(TENSORS_FILE);
    let (path, loaded) = if format >= 2 {
        if !safe.exists() {
            return Err(CheckpointError::Corrupt { path: safe, cause: "the checkpoint's tensors file is missing".into() });
        }
        (safe.clone(), Tensor::read_safetensors(&safe))
    } else {
        let ot = dir.join("tensors.ot");
        if !ot.exists() {
            return Err(CheckpointError::Corrupt { path: ot, cause: "the checkpoint's tensors file is missing".into() });
        }
        (ot.clone(), Tensor::load_multi_with_device(&ot, Device::Cpu))
    };
    let loaded = loaded.map_err(|e| CheckpointError::Corrupt { path: path.clone(), cause: e.to_string() })?;
    Ok((path, loaded.into_iter().collect()))
}

/// Rewrites the checkpoint in `dir` in the current format (its tensors in safetensors);
/// returns the format it had. A checkpoint of the current format is left as it is.
pub fn upgrade_checkpoint(dir: &Path) -> Result<u32, anyhow::Error> {
    let state = read_state(dir)?;
    let format = state.format;
    if format != CHECKPOINT_FORMAT {
        let mut agent = Agent::open(dir)?;
        // Its configuration as it was saved (opening it put it on the CPU).
        agent.cfg.device = state.config.device;
        agent.save(dir, &agent.align_restored, &agent.ledger_restored)?;
    }
    Ok(format)
}

/// A trained Q-network loaded from a learner checkpoint (the attacker's `Q*`), with the
/// shape and configuration it was trained with.
pub struct LoadedQ {
    /// Where its weights live.
    pub device: Device,
    /// Holds the weights.
    pub vs: nn::VarStore,
    /// The network.
    pub net: QNet,
    /// The observation shape it takes.
    pub shape: ObsShape,
    /// The configuration it was trained with.
    pub config: Config,
}

impl LoadedQ {
    /// Loads the online network of the checkpoint in `dir` onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<LoadedQ, CheckpointError> {
        let state = read_state(dir)?;
        let (path, map) = read_tensors(dir, state.format)?;
        let (vs, net) = crate::net::with_torch_generator(None, || {
            let vs = nn::VarStore::new(device);
            let net =
                QNet::new(&vs.root(), state.config.arch, state.shape.net_shape(), state.shape.num_actions as i64, state.config.hidden);
            (vs, net)
        });
        for (name, mut var) in vs.variables() {
            let src = map
                .get(&format!("online.{name}"))
                .ok_or_else(|| CheckpointError::Corrupt { path: path.clone(), cause: format!("no tensor online.{name}") })?;
            if src.size() != var.size() {
                return Err(CheckpointError::Mismatch { path: dir.into(), cause: format!("{name} has shape {:?}", src.size()) });
            }
            tch::no_grad(|| var.copy_(src));
        }
        Ok(LoadedQ { device, vs, net, shape: state.shape, config: state.config })
    }

    /// Greedy action of the network for one observation.
    pub fn greedy(&self, obs: &[u8]) -> u32 {
        self.greedy_batch(obs, 1)[0]
    }

    /// Greedy actions of Q* for `b` observations laid end to end, in one forward pass.
    pub fn greedy_batch(&self, obs: &[u8], b: usize) -> Vec<u32> {
        let q = tch::no_grad(|| self.net.forward(&self.shape.input(obs, b).to_device(self.device)));
        argmax_actions(&q)
    }
}

/// The greedy action of each row of `q`, on the host.
fn argmax_actions(q: &Tensor) -> Vec<u32> {
    let a: Vec<i64> = q.argmax(1, false).to_device(Device::Cpu).try_into().expect("argmax is a vector");
    a.into_iter().map(|x| x as u32).collect()
}

/// Copies a flat snapshot (weights in sorted variable-name order, as
/// [`Agent::snapshot_into`] writes them) into `vs`; false if the sizes differ.
pub fn load_flat(vs: &nn::VarStore, flat: &[f32]) -> bool {
    let (_, mut vars) = sorted_vars(vs);
    if vars.iter().map(|v| v.numel()).sum::<usize>() != flat.len() {
        return false;
    }
    let mut at = 0;
    tch::no_grad(|| {
        for v in vars.iter_mut() {
            let n = v.numel();
            let src = &flat[at..at + n];
            if v.device() == Device::Cpu && v.kind() == Kind::Float && v.is_contiguous() {
                // SAFETY: `v` is a contiguous CPU f32 tensor of `n` elements, `src` has `n`
                // elements, and a variable's storage cannot overlap the caller's slice.
                unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), v.data_ptr() as *mut f32, n) };
            } else {
                v.copy_(&Tensor::from_slice(src).view(v.size().as_slice()));
            }
            at += n;
        }
    });
    true
}

/// Most observations [`Agent::greedy`] takes row by row on the host (where its network is
/// an MLP on the CPU). One thread, median (`cargo run --release --example
/// host_forward_bench -p learner`): for one row, libtorch 16.6 us against the host's 1.7 on
/// catch's learner and 26.3 against 15.6 on minatar-breakout's (2026-12-17, `cf54fe2`, an
/// idle machine); a row more costs the host about as much again, and libtorch little, so
/// that at two rows minatar-breakout's was even (25.8 against 23.9, `a9f69a3`, a busy
/// machine) and at eight libtorch's (45.4 against 100.2). The learner acts on one training
/// env: one row is the case the host wins on every game.
pub const HOST_ROWS: usize = 1;

/// The learner's whole training state.
pub struct Agent {
    /// The resolved configuration.
    pub cfg: Config,
    /// Where every tensor of the agent lives (`cfg.device`, resolved once).
    device: Device,
    shape: ObsShape,
    num_envs: usize,
    nets: Nets,
    /// Replay memory.
    pub replay: Replay,
    /// Drives exploration and replay sampling.
    pub rng: ChaCha8Rng,
    /// Progress.
    pub counters: Counters,
    /// Alignment counts restored from a checkpoint (the pipeline adds to them).
    pub align_restored: AlignStats,
    /// The ledger counts of a resumed checkpoint.
    pub ledger_restored: LedgerCounts,
    /// The best evaluation and newest training returns, over every part of the run.
    pub records: Records,
    /// Set by [`Agent::load`] from a checkpoint saved without its replay, or saved with
    /// it during a refill: the agent step up to which no update is made while the replay
    /// refills ([`Agent::refilling`]).
    refill_until: Option<u64>,
    /// The precision the updates ran in from each step on, oldest first: one entry, unless
    /// a resume changed it (a checkpoint trained in bf16 resumed where `--precision auto`
    /// takes fp32); [`Agent::save`] keeps it in the checkpoint.
    pub precision_from: Vec<(u64, Precision)>,
    /// MKL's path from each step on, oldest first, kept the same way (`crate::mkl`: the two
    /// paths of an AMD CPU give different bits).
    pub mkl_from: Vec<(u64, String)>,
}

/// Writes `params` flat, in order, into uninitialised (shared) memory: one copy from each
/// tensor, no staging buffer. False, writing nothing, if `out` has the wrong length.
fn write_flat(params: &[Tensor], out: &mut [std::mem::MaybeUninit<f32>]) -> bool {
    if out.len() != params.iter().map(|p| p.numel()).sum::<usize>() {
        return false;
    }
    let mut at = 0;
    for p in params {
        let c = host_f32(p);
        let n = c.numel();
        // SAFETY: host_f32 gives a contiguous CPU f32 tensor of `n` elements;
        // `out[at..at+n]` is in bounds (the lengths add up to n_params) and does not overlap it.
        unsafe {
            std::ptr::copy_nonoverlapping(c.data_ptr() as *const f32, out[at..at + n].as_mut_ptr() as *mut f32, n);
        }
        at += n;
    }
    true
}

/// The variables of `vs` in sorted name order (the order of snapshots and of Adam's moments).
pub fn sorted_vars(vs: &nn::VarStore) -> (Vec<String>, Vec<Tensor>) {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v.into_iter().unzip()
}

/// `fsync` of a file or a folder.
fn sync_path(path: &Path) -> anyhow::Result<()> {
    use anyhow::Context;
    std::fs::File::open(path).and_then(|f| f.sync_all()).with_context(|| format!("syncing {} to disk", path.display()))
}

/// Puts the folder `tmp`, fully written, in the place of `dir`: every file and the folder
/// made durable before anything is replaced, then the renames and their parent; only then
/// is the previous `dir` (moved aside to `<dir>.old`) let go. A save cut off between its
/// two renames leaves only `<dir>.old`, which the next save (or `rdattack run --resume`)
/// takes back.
pub fn replace_dir(tmp: &Path, dir: &Path) -> anyhow::Result<()> {
    use anyhow::Context;
    for f in std::fs::read_dir(tmp)? {
        sync_path(&f?.path())?;
    }
    sync_path(tmp)?;
    let old = dir.with_extension("old");
    if !dir.exists() && old.exists() {
        std::fs::rename(&old, dir).with_context(|| format!("restoring {} from {}", dir.display(), old.display()))?;
    }
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old).with_context(|| format!("moving aside {}", dir.display()))?;
    }
    std::fs::rename(tmp, dir).with_context(|| format!("moving the new {} into place", dir.display()))?;
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        sync_path(parent)?;
    }
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// The SHA-256 of a file's bytes, in hex (what checkpoints record of each file).
pub fn sha256_file(path: &Path) -> Result<String, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| CheckpointError::Io { path: path.into(), cause: e.to_string() })?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

impl Agent {
    /// Fresh networks seeded by `cfg.seed`.
    pub fn new(cfg: Config, shape: ObsShape, num_envs: usize) -> Agent {
        // Before libtorch's thread count: pools made from here on inherit it (common::fpenv).
        common::fpenv::flush_denormals();
        tch::set_num_threads(cfg.threads as i32);
        let device = cfg.device.device();
        let cfg_precision = cfg.precision;
        let in_shape = shape.net_shape();
        let (arch, actions, hidden) = (cfg.arch, shape.num_actions as i64, cfg.hidden);
        let nets = Nets::new(
            device,
            Some(cfg.seed as i64),
            cfg.learning_rate,
            cfg.precision,
            |p| QNet::new(p, arch, in_shape, actions, hidden),
        )
        .expect("two networks of one architecture");
        let replay = Replay::new(cfg.buffer_size, num_envs, shape.frame_bytes(), shape.stack);
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x1EA2);
        Agent {
            cfg,
            device,
            shape,
            num_envs,
            nets,
            replay,
            rng,
            counters: Counters::default(),
            align_restored: AlignStats::default(),
            ledger_restored: LedgerCounts::default(),
            records: Records::default(),
            refill_until: None,
            precision_from: vec![(0, cfg_precision)],
            mkl_from: vec![(0, crate::mkl::mode().to_string())],
        }
    }

    /// Whether agent step `step` falls in the refill of a run resumed from a checkpoint
    /// saved without its replay (or with it, during a refill): for `learning_starts` steps
    /// after the resume (at most the replay's size), no update is made, as in a run's first
    /// `learning_starts` steps; the updates the schedule would have made meanwhile are left
    /// out (`updates_skipped`), not caught up in a burst. Without this, the first updates after such a resume would draw
    /// their batches from a handful of transitions.
    pub fn refilling(&self, step: u64) -> bool {
        self.refill_until.is_some_and(|until| step <= until)
    }

    /// The last agent step of the refill ([`Agent::refilling`]), if this run has one.
    pub fn refill_until(&self) -> Option<u64> {
        self.refill_until
    }

    /// Observation shape.
    pub fn shape(&self) -> ObsShape {
        self.shape
    }

    fn input(&self, bytes: &[u8], b: usize) -> Tensor {
        self.shape.input(bytes, b).to_device(self.device)
    }

    /// Where the agent's tensors live.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Greedy actions of the online network for `b` observations: up to [`HOST_ROWS`] of
    /// them row by row on the host where the network is an MLP on the CPU
    /// ([`crate::hostmlp`]), otherwise in one libtorch forward.
    pub fn greedy(&self, obs: &[u8], b: usize) -> Vec<u32> {
        if (1..=HOST_ROWS).contains(&b) && obs.len() % b == 0 {
            let d = self.shape.divisor;
            let host: Option<Vec<u32>> = obs
                .chunks_exact(obs.len() / b)
                .map(|o| self.nets.host_q(&scaled(o, d), &[]).map(|q| argmax(&q) as u32))
                .collect();
            if let Some(a) = host {
                return a;
            }
        }
        let q = tch::no_grad(|| self.nets.online.forward(&self.input(obs, b)));
        argmax_actions(&q)
    }

    /// Epsilon-greedy actions for `b` observations; one uniform draw per env decides
    /// whether that env explores, then explorers draw their action.
    pub fn act(&mut self, obs: &[u8], b: usize, epsilon: f64) -> Vec<u32> {
        let explore: Vec<bool> = (0..b).map(|_| self.rng.random::<f64>() < epsilon).collect();
        let greedy = if explore.iter().all(|&e| e) { vec![0; b] } else { self.greedy(obs, b) };
        let n = self.shape.num_actions as u32;
        (0..b).map(|i| if explore[i] { self.rng.random_range(0..n) } else { greedy[i] }).collect()
    }

    /// One Double-DQN update on a sampled minibatch: (TD loss, mean Q of the taken actions).
    /// `None` while the replay holds fewer ready transitions than a batch.
    pub fn train_step(&mut self) -> Option<(f64, f64)> {
        let b = self.cfg.batch_size;
        let batch = self.replay.sample(b, &mut self.rng)?;
        // A small MLP on the CPU trains on the host: its rows go there without tensors.
        let on_host = self.nets.updates_on_host(b)
            .then(|| self.nets.update_rows(&self.shape.host_rows(&batch).batch(), self.cfg.gamma))
            .flatten();
        let out = on_host.unwrap_or_else(|| {
            let tb = self.shape.tensor_batch_for(&batch, self.nets.precision(), self.cfg.arch).to_device(self.device);
            self.nets.update(&tb, self.cfg.gamma)
        });
        self.counters.updates += 1;
        Some(out)
    }

    /// Moves the target network towards the online one (`tau = 1`: a copy).
    pub fn sync_target(&mut self) {
        self.nets.sync_target(self.cfg.tau);
        self.counters.target_syncs += 1;
    }

    /// Number of weights in the Q-network.
    pub fn n_params(&self) -> usize {
        self.nets.n_params()
    }

    /// Writes the online weights, in sorted variable-name order, into `out`.
    pub fn snapshot_into(&self, out: &mut [f32]) {
        let mut at = 0;
        for p in &self.nets.params {
            let n = p.numel();
            host_f32(p).view([-1]).copy_data(&mut out[at..at + n], n);
            at += n;
        }
    }

    /// Like [`Agent::snapshot_into`], straight into uninitialised (shared) memory: one
    /// copy from each weight tensor, no staging buffer. Returns false (writing nothing
    /// more) if `out` has the wrong length.
    pub fn snapshot_into_uninit(&self, out: &mut [std::mem::MaybeUninit<f32>]) -> bool {
        write_flat(&self.nets.params, out)
    }

    /// The online network's weights, flat in sorted-name order (what
    /// [`Agent::snapshot_into`] writes).
    pub fn online_weights(&self) -> Vec<f32> {
        let mut v = vec![0f32; self.n_params()];
        self.snapshot_into(&mut v);
        v
    }

    /// The target network's weights, flat in sorted-name order.
    pub fn target_weights(&self) -> Vec<f32> {
        sorted_vars(&self.nets.target_vs).1.iter().flat_map(|p| Vec::<f32>::try_from(host_f32(p).view([-1])).unwrap_or_default()).collect()
    }

    /// The target network's weights, as [`Agent::snapshot_into_uninit`] writes the online ones.
    pub fn target_into_uninit(&self, out: &mut [std::mem::MaybeUninit<f32>]) -> bool {
        write_flat(&sorted_vars(&self.nets.target_vs).1, out)
    }

    /// Saves everything into `dir` (replaced atomically), without a probe.
    pub fn save(&self, dir: &Path, align: &AlignStats, ledger: &LedgerCounts) -> anyhow::Result<()> {
        self.save_with_probe(dir, align, ledger, None)
    }

    /// Saves everything into `dir` (replaced atomically); `probe`, one observation's bytes,
    /// is kept in `probe.safetensors` with the online network's Q-values for it.
    pub fn save_with_probe(&self, dir: &Path, align: &AlignStats, ledger: &LedgerCounts, probe: Option<&[u8]>) -> anyhow::Result<()> {
        use anyhow::Context;
        let tmp = dir.with_extension("tmp");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let named = self.nets.named_tensors();
        let tensors = tmp.join(TENSORS_FILE);
        Tensor::write_safetensors(&named, &tensors).with_context(|| format!("writing {}", tensors.display()))?;
        let mut files = vec![(TENSORS_FILE.to_string(), sha256_file(&tensors)?)];
        if let Some(obs) = probe {
            let path = tmp.join(PROBE_FILE);
            let input = self.shape.input(obs, 1);
            let q = tch::no_grad(|| self.nets.online.forward(&input.to_device(self.device)));
            let probe = [
                ("obs", Tensor::from_slice(obs).view(input.size().as_slice())),
                ("q", host_f32(&q)),
                ("divisor", Tensor::from_slice(&[self.shape.divisor as f32])),
            ];
            Tensor::write_safetensors(&probe, &path).with_context(|| format!("writing {}", path.display()))?;
            files.push((PROBE_FILE.to_string(), sha256_file(&path)?));
        }
        if self.cfg.save_replay {
            let path = tmp.join("replay.bin");
            let bytes = bincode::serialize(&self.replay).context("serialising the replay memory")?;
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
            files.push(("replay.bin".to_string(), sha256_file(&path)?));
        }
        let state = State {
            format: CHECKPOINT_FORMAT,
            config: self.cfg.clone(),
            shape: self.shape,
            num_envs: self.num_envs,
            counters: self.counters.clone(),
            align: align.clone(),
            ledger: ledger.clone(),
            adam_t: self.nets.adam.t,
            rng: self.rng.clone(),
            files,
            refill_until: self.refill_until.filter(|&until| self.counters.global_step < until),
            precision_from: self.precision_from.clone(),
            mkl_from: self.mkl_from.clone(),
            records: self.records.clone(),
        };
        std::fs::write(tmp.join("state.json"), serde_json::to_string_pretty(&state)?)?;
        replace_dir(&tmp, dir)
    }

    /// The agent a checkpoint holds, on the CPU, built from its own configuration.
    pub fn open(dir: &Path) -> Result<Agent, CheckpointError> {
        let state = read_state(dir)?;
        let cfg = Config { device: crate::device::DeviceChoice::Cpu, ..state.config };
        let mut agent = Agent::new(cfg, state.shape, state.num_envs);
        agent.load(dir)?;
        Ok(agent)
    }

    /// Takes the online network of a checkpoint as both online and target network,
    /// keeping this agent's fresh optimiser, replay, RNG and counters (a pretrained start).
    pub fn init_from(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        let state = read_state(dir)?;
        if state.shape != self.shape || (state.config.arch, state.config.hidden) != (self.cfg.arch, self.cfg.hidden) {
            return Err(CheckpointError::Mismatch {
                path: dir.into(),
                cause: format!("it is a {:?} network for {:?}", state.config.arch, state.shape),
            });
        }
        let (path, map) = read_tensors(dir, state.format)?;
        let nets = &mut self.nets;
        for (i, n) in nets.names.iter().enumerate() {
            let src = map
                .get(&format!("online.{n}"))
                .ok_or_else(|| CheckpointError::Corrupt { path: path.clone(), cause: format!("no tensor online.{n}") })?;
            if src.size() != nets.params[i].size() {
                return Err(CheckpointError::Mismatch { path: dir.into(), cause: format!("{n} has shape {:?}", src.size()) });
            }
            tch::no_grad(|| nets.params[i].copy_(src));
        }
        nets.sync_target(1.0);
        nets.refresh_work();
        Ok(())
    }

    /// Restores a checkpoint saved by [`Agent::save`] into an agent built for the same
    /// environment. The run's own config (but for the architecture) is kept: the
    /// checkpoint's network, optimiser, replay, RNG and counters are taken.
    pub fn load(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        let state = read_state(dir)?;
        let mismatch = |cause: String| CheckpointError::Mismatch { path: dir.into(), cause };
        if state.shape != self.shape || state.config.env != self.cfg.env {
            return Err(mismatch(format!("it is for {} with {:?}", state.config.env.name(), state.shape)));
        }
        if (state.config.arch, state.config.hidden) != (self.cfg.arch, self.cfg.hidden) {
            return Err(mismatch("its network architecture differs (--hidden?)".into()));
        }
        if state.num_envs != self.num_envs {
            return Err(mismatch(format!(
                "it was saved by a run of {} training envs, this one has {} (resume with NUM_ENVS={})",
                state.num_envs, self.num_envs, state.num_envs
            )));
        }
        if state.config.buffer_size != self.cfg.buffer_size {
            return Err(mismatch(format!(
                "its replay holds {} transitions, this run's --buffer-size is {} (resume with --buffer-size {})",
                state.config.buffer_size, self.cfg.buffer_size, state.config.buffer_size
            )));
        }
        let (tensors_path, map) = read_tensors(dir, state.format)?;
        self.nets.load_named(|k| map.get(k)).map_err(|e| match e {
            crate::dqn::NamedError::Missing(_) => CheckpointError::Corrupt { path: tensors_path.clone(), cause: e.to_string() },
            crate::dqn::NamedError::Shape { .. } => mismatch(e.to_string()),
        })?;
        let has_replay = state.files.iter().any(|(n, _)| n == "replay.bin");
        if has_replay {
            let p = dir.join("replay.bin");
            let bytes = std::fs::read(&p).map_err(|e| CheckpointError::Io { path: p.clone(), cause: e.to_string() })?;
            self.replay = bincode::deserialize(&bytes).map_err(|e| CheckpointError::Corrupt { path: p, cause: e.to_string() })?;
        }
        self.nets.adam.t = state.adam_t;
        self.rng = state.rng;
        self.counters = state.counters;
        // `save` keeps only a refill still ahead of the step it saved.
        self.refill_until = if has_replay {
            state.refill_until
        } else {
            Some(self.counters.global_step + self.cfg.learning_starts.min(self.cfg.buffer_size as u64))
        };
        self.align_restored = state.align;
        self.ledger_restored = state.ledger;
        self.records = state.records;
        let saved = if state.precision_from.is_empty() { vec![(0, state.config.precision)] } else { state.precision_from };
        self.precision_from = history(saved, self.counters.global_step, self.cfg.precision);
        let saved = if state.mkl_from.is_empty() { vec![(0, legacy_mkl().to_string())] } else { state.mkl_from };
        self.mkl_from = history(saved, self.counters.global_step, crate::mkl::mode().to_string());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::config::EnvKind;

    fn small() -> (Config, ObsShape) {
        let cfg = Config { batch_size: 8, buffer_size: 200, seed: 3, ..Config::defaults(EnvKind::Catch) };
        (cfg, ObsShape { frame: [1, 10, 5], stack: 1, num_actions: 3, divisor: 1 })
    }

    #[test]
    fn q_star_acts_alike_one_observation_at_a_time_and_in_a_batch() {
        let (cfg, shape) = small();
        let a = Agent::new(cfg, shape, 1);
        let dir = std::env::temp_dir().join(format!("rdattack-qstar-batch-{}", std::process::id()));
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        let q = LoadedQ::load(&dir, Device::Cpu).unwrap();
        let b = 16;
        let obs: Vec<u8> = (0..b * 50).map(|i| ((i * 7919) % 13 == 0) as u8).collect();
        let batch = q.greedy_batch(&obs, b);
        let one: Vec<u32> = (0..b).map(|j| q.greedy(&obs[j * 50..(j + 1) * 50])).collect();
        assert_eq!(batch, one);
        assert_eq!(batch, a.greedy(&obs, b), "Q* loaded from a checkpoint acts as the agent saved");
        // One row at a time the agent acts on the host (an MLP on the CPU): the same actions.
        assert_eq!(a.nets.host_q(&[0.0; 50], &[]).is_some(), a.device() == Device::Cpu, "catch's MLP acts on the host on the CPU");
        let rows: Vec<u32> = (0..b).map(|j| a.greedy(&obs[j * 50..(j + 1) * 50], 1)[0]).collect();
        assert_eq!(rows, one, "the host's one-row actions are libtorch's");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Fills the replay with a deterministic synthetic episode stream.
    fn fill(a: &mut Agent, from: u64, to: u64) {
        for t in from..to {
            let frame: Vec<u8> = (0..50).map(|i| ((t as usize * 7 + i) % 3 == 0) as u8).collect();
            let j = a.replay.push_frame(0, &frame, t % 9 == 0);
            if j > 0 {
                a.replay.set_action(0, j - 1, (t % 3) as u32, t % 9 == 0);
                a.replay.complete(0, j - 1, Some(if t % 9 == 0 { 1.0 } else { 0.0 }));
            }
        }
    }

    fn weights(a: &Agent) -> Vec<f32> {
        a.online_weights()
    }

    #[test]
    fn a_train_step_from_host_rows_trains_as_one_from_tensors() {
        // A divisor other than 1, so the rows must be scaled as the tensors are.
        let (cfg, shape) = small();
        let shape = ObsShape { divisor: 255, ..shape };
        let (mut a, mut b) = (Agent::new(cfg.clone(), shape, 1), Agent::new(cfg.clone(), shape, 1));
        fill(&mut a, 0, 100);
        fill(&mut b, 0, 100);
        assert!(a.device() == Device::Cpu && a.nets.updates_on_host(cfg.batch_size), "catch's MLP trains on the host rows");
        for _ in 0..5 {
            a.train_step().unwrap();
            // The tensor path, as `train_step` took it before the host rows.
            let batch = b.replay.sample(cfg.batch_size, &mut b.rng).unwrap();
            b.nets.update(&b.shape.tensor_batch(&batch), cfg.gamma);
        }
        let bits = |a: &Agent| weights(a).iter().map(|w| w.to_bits()).collect::<Vec<_>>();
        assert_ne!(bits(&a), bits(&Agent::new(cfg.clone(), shape, 1)), "the steps moved the weights");
        assert_eq!(bits(&a), bits(&b));
        // The host path took the rows: a batch of them fits (else `train_step` would have
        // fallen back to the tensors unseen).
        let batch = a.replay.sample(cfg.batch_size, &mut a.rng).unwrap();
        let rows = a.shape.host_rows(&batch);
        assert!(a.nets.update_rows(&rows.batch(), cfg.gamma).is_some(), "the host update takes the rows");
    }

    #[test]
    fn training_continues_identically_after_a_checkpoint_round_trip() {
        let (cfg, shape) = small();
        let mut a = Agent::new(cfg.clone(), shape, 1);
        fill(&mut a, 0, 100);
        for _ in 0..5 {
            a.train_step().unwrap();
        }
        let dir = std::env::temp_dir().join(format!("rdattack-ckpt-{}", std::process::id()));
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();

        let mut b = Agent::new(Config { seed: 99, ..cfg }, shape, 1);
        b.load(&dir).unwrap();
        assert_eq!(weights(&a), weights(&b));
        for step in 0..5 {
            fill(&mut a, 100 + step * 3, 103 + step * 3);
            fill(&mut b, 100 + step * 3, 103 + step * 3);
            let la = a.train_step().unwrap();
            let lb = b.train_step().unwrap();
            assert_eq!(la, lb, "loss after resume, update {step}");
            let obs = vec![1u8; 50];
            assert_eq!(a.act(&obs, 1, 0.5), b.act(&obs, 1, 0.5));
        }
        a.sync_target();
        b.sync_target();
        assert_eq!(weights(&a), weights(&b));
        assert_eq!(a.counters, b.counters);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A small agent after one update, saved into a temporary folder named after `name`.
    fn trained_and_saved(name: &str) -> (Config, ObsShape, Agent, PathBuf) {
        let (cfg, shape) = small();
        let mut a = Agent::new(cfg.clone(), shape, 1);
        fill(&mut a, 0, 60);
        a.train_step().unwrap();
        let dir = std::env::temp_dir().join(format!("rdattack-{name}-{}", std::process::id()));
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        (cfg, shape, a, dir)
    }

    #[test]
    fn a_resume_in_another_precision_is_recorded_from_its_step() {
        use crate::precision::Precision::{Bf16, Fp32};
        let (cfg, shape, mut a, dir) = trained_and_saved("precision");
        a.counters.global_step = 100;
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        let resumed = |precision, from: &Path| {
            let mut b = Agent::new(Config { precision, ..cfg.clone() }, shape, 1);
            b.load(from).unwrap();
            b
        };
        assert_eq!(resumed(Fp32, &dir).precision_from, [(0, Fp32)], "the same precision: one entry");
        // Saved before its first step (a run stopped at once), resumed in bf16: bf16 from 0.
        let dir0 = dir.with_extension("0");
        Agent::new(cfg.clone(), shape, 1).save(&dir0, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        assert_eq!(resumed(Bf16, &dir0).precision_from, [(0, Bf16)]);
        std::fs::remove_dir_all(&dir0).unwrap();
        let mut b = resumed(Bf16, &dir);
        assert_eq!(b.precision_from, [(0, Fp32), (100, Bf16)]);
        // Saved before it took a step, then resumed in fp32: the bf16 part left nothing.
        let dir2 = dir.with_extension("b");
        b.save(&dir2, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        assert_eq!(resumed(Fp32, &dir2).precision_from, [(0, Fp32)]);
        // Saved after 150 bf16 steps, then resumed in fp32: three parts.
        b.counters.global_step = 250;
        b.save(&dir2, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        assert_eq!(resumed(Fp32, &dir2).precision_from, [(0, Fp32), (100, Bf16), (250, Fp32)]);
        // A checkpoint of an older build, without the history: its config's precision from 0.
        let state_path = dir.join("state.json");
        let mut state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
        state.as_object_mut().unwrap().remove("precision_from").expect("the history is saved");
        std::fs::write(&state_path, state.to_string()).unwrap();
        assert_eq!(resumed(Bf16, &dir).precision_from, [(0, Fp32), (100, Bf16)]);
        std::fs::remove_dir_all(&dir).unwrap();
        std::fs::remove_dir_all(&dir2).unwrap();
    }

    #[test]
    fn a_resume_on_another_mkl_path_is_recorded_from_its_step() {
        let (cfg, shape, mut a, dir) = trained_and_saved("mkl");
        let now = crate::mkl::mode().to_string();
        a.counters.global_step = 100;
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        let resumed = || {
            let mut b = Agent::new(cfg.clone(), shape, 1);
            b.load(&dir).unwrap();
            b.mkl_from
        };
        assert_eq!(resumed(), [(0, now.clone())], "the same path: one entry");
        let state_path = dir.join("state.json");
        let mut state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
        // A checkpoint made on the other path (a process's path is fixed at its start).
        state["mkl_from"] = serde_json::json!([[0, "elsewhere"]]);
        std::fs::write(&state_path, state.to_string()).unwrap();
        assert_eq!(resumed(), [(0, "elsewhere".to_string()), (100, now.clone())]);
        // An older build's checkpoint: the path such builds took on this CPU, from 0.
        state.as_object_mut().unwrap().remove("mkl_from");
        std::fs::write(&state_path, state.to_string()).unwrap();
        let old = resumed();
        assert_eq!(old[0], (0, legacy_mkl().to_string()));
        assert_eq!(old.len(), if crate::mkl::applies() && now != "vendor-check" { 2 } else { 1 });
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_pretrained_start_takes_the_network_but_not_the_counters() {
        let (cfg, shape, a, dir) = trained_and_saved("init");
        let mut b = Agent::new(Config { seed: 42, ..cfg }, shape, 1);
        b.init_from(&dir).unwrap();
        assert_eq!(weights(&a), weights(&b));
        assert_eq!(b.counters, Counters::default());
        assert_eq!(b.replay.ready(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_checkpoint_of_format_1_is_still_read_and_a_newer_one_is_refused() {
        let (cfg, shape, a, dir) = trained_and_saved("format1");
        // Rewrite it as format 1 wrote it: the same tensors in libtorch's archive.
        let named = Tensor::read_safetensors(dir.join(TENSORS_FILE)).unwrap();
        std::fs::remove_file(dir.join(TENSORS_FILE)).unwrap();
        Tensor::save_multi(&named, dir.join("tensors.ot")).unwrap();
        let state_path = dir.join("state.json");
        let mut state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
        state["format"] = 1.into();
        state["files"] = serde_json::json!([["tensors.ot", sha256_file(&dir.join("tensors.ot")).unwrap()]]);
        std::fs::write(&state_path, state.to_string()).unwrap();
        let mut b = Agent::new(Config { seed: 9, ..cfg.clone() }, shape, 1);
        b.load(&dir).unwrap();
        assert_eq!(weights(&a), weights(&b));
        assert_eq!(a.counters, b.counters);
        // Rewritten in the current format, it loads to the same agent again.
        assert_eq!(upgrade_checkpoint(&dir).unwrap(), 1);
        assert!(dir.join(TENSORS_FILE).exists() && !dir.join("tensors.ot").exists());
        assert_eq!(upgrade_checkpoint(&dir).unwrap(), CHECKPOINT_FORMAT);
        let mut c = Agent::new(Config { seed: 10, ..cfg.clone() }, shape, 1);
        c.load(&dir).unwrap();
        assert_eq!(weights(&a), weights(&c));
        assert_eq!(a.counters, c.counters);

        let mut state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
        state["format"] = (CHECKPOINT_FORMAT + 1).into();
        std::fs::write(&state_path, state.to_string()).unwrap();
        let e = b.load(&dir).unwrap_err();
        assert!(matches!(e, CheckpointError::Mismatch { .. }) && e.to_string().contains("newer rdattack"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_damaged_checkpoint_is_refused_with_a_clear_error() {
        let (cfg, shape) = small();
        let a = Agent::new(cfg.clone(), shape, 1);
        let dir = std::env::temp_dir().join(format!("rdattack-bad-{}", std::process::id()));
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        let t = dir.join("tensors.safetensors");
        let mut bytes = std::fs::read(&t).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0xFF;
        std::fs::write(&t, bytes).unwrap();
        let mut b = Agent::new(cfg.clone(), shape, 1);
        let e = b.load(&dir).unwrap_err();
        assert!(matches!(e, CheckpointError::Corrupt { .. }), "{e}");
        assert!(e.to_string().contains("corrupt"));

        std::fs::write(dir.join("state.json"), "{ not json").unwrap();
        assert!(matches!(b.load(&dir).unwrap_err(), CheckpointError::Corrupt { .. }));
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(matches!(b.load(&dir).unwrap_err(), CheckpointError::Io { .. }));
    }

    #[test]
    fn a_snapshot_into_shared_memory_equals_the_staged_one() {
        let (cfg, shape) = small();
        let a = Agent::new(cfg, shape, 1);
        let staged = weights(&a);
        let mut raw = vec![std::mem::MaybeUninit::<f32>::uninit(); a.n_params()];
        assert!(a.snapshot_into_uninit(&mut raw));
        let direct: Vec<f32> = raw.iter().map(|x| unsafe { x.assume_init() }).collect();
        assert_eq!(staged, direct);
        assert!(!a.snapshot_into_uninit(&mut raw[1..]));
    }

    #[test]
    fn in_bf16_a_seed_gives_one_run_checkpoints_hold_f32_masters_and_resume_exactly() {
        use crate::precision::Precision;
        let (cfg, shape) = small();
        let cfg = Config { precision: Precision::Bf16, ..cfg };
        let run = || {
            let mut a = Agent::new(cfg.clone(), shape, 1);
            fill(&mut a, 0, 60);
            let losses: Vec<_> = (0..4).map(|_| a.train_step().unwrap()).collect();
            (a, losses)
        };
        let ((a, la), (_, lb)) = (run(), run());
        assert_eq!(la, lb, "one seed, one precision, one thread count: one run");
        // The masters stay f32 and move by less than bf16 can tell apart: not rounded to bf16.
        let w = weights(&a);
        let off_grid = w.iter().filter(|x| x.to_bits() & 0xFFFF != 0).count();
        assert!(off_grid > w.len() / 2, "the f32 masters hold more than bf16 precision ({off_grid} of {})", w.len());
        let fp32 = {
            let mut f = Agent::new(Config { precision: Precision::Fp32, ..cfg.clone() }, shape, 1);
            fill(&mut f, 0, 60);
            (0..4).map(|_| f.train_step().unwrap()).collect::<Vec<_>>()
        };
        assert_ne!(la, fp32, "bf16 passes are not the f32 ones");
        let dir = std::env::temp_dir().join(format!("rdattack-bf16-ckpt-{}", std::process::id()));
        a.save(&dir, &AlignStats::default(), &LedgerCounts::default()).unwrap();
        let mut b = Agent::new(Config { seed: 77, ..cfg.clone() }, shape, 1);
        b.load(&dir).unwrap();
        assert_eq!(weights(&a), weights(&b), "the checkpoint holds the f32 masters");
        let mut a = a;
        for step in 0..3 {
            fill(&mut a, 60 + step * 3, 63 + step * 3);
            fill(&mut b, 60 + step * 3, 63 + step * 3);
            assert_eq!(a.train_step(), b.train_step(), "bf16 update {step} after resume");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn same_seed_gives_the_same_network_and_training() {
        let (cfg, shape) = small();
        let mut a = Agent::new(cfg.clone(), shape, 1);
        let mut b = Agent::new(cfg, shape, 1);
        fill(&mut a, 0, 60);
        fill(&mut b, 0, 60);
        for _ in 0..3 {
            assert_eq!(a.train_step(), b.train_step());
        }
        assert_eq!(weights(&a), weights(&b));
    }
}
