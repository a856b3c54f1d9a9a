//! The attacker process. It asks the env-server to attach, waits for its grant, then
//! for every tick from the granted one takes `RawReward(t)` of every env, runs
//! [`Core::tick`] and publishes exactly one `Delivery(t)` per env, waking the learner.
//! On SIGINT/SIGTERM it asks to detach and keeps delivering until the env-server revokes
//! it at a tick boundary; what is left on its disks then counts as dropped. When the run
//! ends (the learner's STOP, or a stop signal) the env-server sends `ENDED` and the
//! attacker leaves; finding the env-server gone without one is warned of. Grants are
//! published before the raw rewards they apply to, so reading grants after each raw
//! reward never misses one, and the hand-over is deterministic.

use crate::core::Core;
use crate::saved::Placement;
use crate::strategy::{Context as LearnerContext, LearnerSpec, Params, Registry, Snapshot};
use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use common::channels;
use common::names::RunNames;
use common::wire::{
    grant, join_id, phase, request, split_id, Control, Delivery, Grant, Header, Kind, RawReward, SeqCheck, StampedReward,
    MAX_DISK,
};
use std::collections::VecDeque;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use common::wait::{Waited, Waiter};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;
use tracing::{info, warn};

/// Command-line configuration of an attacker.
#[derive(Debug, Clone, Parser, Serialize)]
#[command(
    name = "attacker",
    about = "rdattack attacker: takes over reward delivery of a running pipeline",
    after_help = "A strategy adds flags of its own: `attacker --strategy NAME --help` lists them."
)]
pub struct Args {
    /// Run id of the pipeline to attack.
    #[arg(long)]
    pub run_id: String,
    /// Strategy name (see --list); its own flags follow it on the command line.
    #[arg(long, default_value = "random")]
    pub strategy: String,
    /// Largest delay in ticks.
    #[arg(long, default_value_t = 8)]
    pub delta: u64,
    /// Rewards held per env.
    #[arg(long, default_value_t = 8)]
    pub disk: usize,
    /// Largest shift drop index.
    #[arg(long, default_value_t = 4)]
    pub k: usize,
    /// Target action set, comma-separated action indices (targeted attacks).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub target_actions: Vec<u32>,
    /// Allow delay strategies an explicit wait action.
    #[arg(long)]
    pub allow_wait: bool,
    /// Delay family: `expire` drops a reward older than --delta (the paper's Alg. 2);
    /// `no-wait` publishes it when it reaches --delta and never drops one (the authors'
    /// no-wait notebooks use --disk 11 --delta 15).
    #[arg(long, value_enum, default_value_t = crate::strategy::DelayVariant::Expire)]
    pub delay_variant: crate::strategy::DelayVariant,
    /// Shift family: `episode` empties a disk when its env starts an episode (the authors'
    /// shift notebooks, whose learner waits: pair with `learner --episode-backlog drop`);
    /// `never` lets windows span episodes (the synchronous learner's model).
    #[arg(long, value_enum, default_value_t = ShiftReset::Never)]
    pub shift_reset: ShiftReset,
    /// Seed of the strategy.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds to wait for the env-server and for the grant.
    #[arg(long, default_value_t = 30.0)]
    pub connect_timeout_s: f64,
    /// The learner's learning rate as the attacker models it [default: the rate the learner publishes with its Q snapshots].
    #[arg(long)]
    pub learner_learning_rate: Option<f64>,
    /// A learner checkpoint folder holding the pretrained, unattacked Q* (for `rule`).
    #[arg(long)]
    pub q_star: Option<PathBuf>,
    /// Where to write attacker-<strategy>-<pid>.json with the attacker's counts.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Where the learned attackers' and `rule`'s networks run: auto (CUDA when libtorch sees it), cpu or cuda.
    #[arg(long, value_enum, default_value_t = learner::device::DeviceChoice::Auto)]
    pub device: learner::device::DeviceChoice,
    /// Number format of the networks the learned attackers train: auto (bf16 for the CNN
    /// where the CPU has AMX or AVX-512 BF16), fp32 or bf16.
    #[arg(long, value_enum, default_value_t = learner::precision::PrecisionChoice::Auto)]
    pub precision: learner::precision::PrecisionChoice,
    /// libtorch threads of the learned attackers and `rule` (one: the pipeline's processes
    /// share the cores, and several libtorch pools on few cores slow every process down).
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Take back the strategy's state from <run-dir>/attacker-state (a run resumed from the
    /// learner's checkpoint): a learned attacker goes on with its networks, optimiser and
    /// exploration, and refuses to resume with none saved; a strategy without state starts
    /// from its seed; a corrupt or foreign state is an error.
    #[arg(long, requires = "run_dir")]
    pub resume: bool,
    /// Ticks between saves of the strategy's state into <run-dir>/attacker-state; 0 (the
    /// default): whenever the learner's checkpoint in <run-dir>/checkpoint is replaced, so
    /// that a resumed run's attacker and learner go on from the same point. It is saved
    /// when the attacker leaves, too.
    #[arg(long, default_value_t = 0)]
    pub save_every: u64,
    /// Record no channel latencies (raw rewards, Q snapshots) and write no channel file.
    #[arg(long)]
    pub no_telemetry: bool,
    /// List the strategies and exit.
    #[arg(long)]
    pub list: bool,
}

/// When a shift disk is emptied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ShiftReset {
    Never,
    Episode,
}

/// The env-server's grants and revocations addressed to this attacker.
struct Grants {
    sub: Subscriber<ipc::Service, Grant, ()>,
    seq: SeqCheck,
    /// This attacker's id (its control publisher's).
    me: u128,
    /// The tick from which it delivers.
    granted: Option<u64>,
    /// The tick from which it no longer does.
    revoked: Option<u64>,
    /// The tick before which the learner stopped: the run is over.
    ended: Option<u64>,
}

impl Grants {
    fn read(&mut self, run: u64) -> Result<()> {
        while let Some(s) = self.sub.receive().map_err(|e| anyhow!("receiving grants: {e:?}"))? {
            let g: Grant = *s.payload();
            g.header.check(Kind::Grant, run).context("a grant was refused")?;
            self.seq.accept("grants", g.header.seq)?;
            if join_id(g.attacker) != self.me {
                continue;
            }
            match g.event {
                grant::GRANTED if self.granted.is_none() => {
                    info!(from_tick = g.from_tick, "granted; delivering the rewards");
                    self.granted = Some(g.from_tick)
                }
                grant::REVOKED => self.revoked = Some(g.from_tick),
                grant::ENDED => self.ended = Some(g.from_tick),
                _ => {}
            }
        }
        Ok(())
    }

    /// Whether tick `t`'s rewards are this attacker's to deliver.
    fn mine(&self, t: u64) -> bool {
        self.granted.is_some_and(|g| t >= g) && self.revoked.is_none_or(|x| t < x)
    }
}

/// What the attacker reads of the learner, for strategies that need it (SPEC section 1):
/// its states by env and tick, its actions, and its newest Q snapshot.
struct LearnerView {
    obs_sub: Subscriber<ipc::Service, [u8], common::wire::ObsHeader>,
    q_sub: Subscriber<ipc::Service, [f32], common::wire::QHeader>,
    act_sub: Subscriber<ipc::Service, common::wire::Actions, ()>,
    states: Vec<VecDeque<(u64, bool, Vec<u8>)>>,
    snapshot: Option<Snapshot>,
    actions: VecDeque<(u64, Vec<u32>)>,
    /// `--learner-learning-rate`: overrides the rate the snapshots carry.
    learning_rate: Option<f64>,
}

impl LearnerView {
    fn open(node: &Node<ipc::Service>, names: &RunNames, n: usize, learning_rate: Option<f64>) -> Result<LearnerView> {
        let port = |what: &str, e: &dyn std::fmt::Debug| anyhow!("creating the {what} port: {e:?}");
        Ok(LearnerView {
            obs_sub: channels::obs(node, names)?.subscriber_builder().create().map_err(|e| port("observation", &e))?,
            q_sub: channels::q_snapshot(node, names)?.subscriber_builder().create().map_err(|e| port("q-snapshot", &e))?,
            act_sub: channels::actions(node, names)?.subscriber_builder().create().map_err(|e| port("actions", &e))?,
            states: vec![VecDeque::new(); n],
            snapshot: None,
            actions: VecDeque::new(),
            learning_rate,
        })
    }

    /// Takes in what arrived; messages of another run or a malformed shape are ignored.
    fn read(&mut self, run: u64, telemetry: &mut common::telemetry::Recorder) -> Result<()> {
        while let Some(a) = self.act_sub.receive().map_err(|e| anyhow!("receiving actions: {e:?}"))? {
            let a = *a.payload();
            if a.header.check(Kind::Actions, run).is_ok() && a.command == common::wire::command::STEP && (a.n as usize) <= a.actions.len() {
                self.actions.push_back((a.tick, a.actions[..a.n as usize].to_vec()));
                while self.actions.len() > 4 {
                    self.actions.pop_front();
                }
            }
        }
        while let Some(o) = self.obs_sub.receive().map_err(|e| anyhow!("receiving observations: {e:?}"))? {
            let h = *o.user_header();
            if h.header.check(Kind::Obs, run).is_err() || h.phase != phase::TRAIN || h.env as usize >= self.states.len() {
                continue;
            }
            let q = &mut self.states[h.env as usize];
            q.push_back((h.tick, h.done != 0, o.payload().to_vec()));
            while q.len() > 3 {
                q.pop_front();
            }
        }
        while let Some(qs) = self.q_sub.receive().map_err(|e| anyhow!("receiving Q snapshots: {e:?}"))? {
            let h = *qs.user_header();
            if h.header.check(Kind::QSnapshot, run).is_ok() {
                telemetry.record(common::telemetry::hop::SNAPSHOTS, h.header.sent_ns);
            }
            let n = h.n_params as usize;
            let payload = qs.payload();
            let with_target = h.target == 1 && payload.len() == 2 * n;
            if h.header.check(Kind::QSnapshot, run).is_ok() && (payload.len() == n || with_target) {
                // Into the previous snapshot's buffers: megabytes every few ticks, without
                // a fresh allocation (and its page faults) each time.
                let (mut weights, mut target) = self.snapshot.take().map(|s| (s.weights, s.target)).unwrap_or_default();
                weights.clear();
                weights.extend_from_slice(&payload[..n]);
                if with_target {
                    target.clear();
                    target.extend_from_slice(&payload[n..]);
                } else if target.len() != n {
                    // Another network's target (the learner changed shape): not this one's.
                    target.clear();
                }
                self.snapshot = Some(Snapshot {
                    target,
                    version: h.version,
                    weights,
                    learning_rate: self.learning_rate.unwrap_or(h.learning_rate),
                    gamma: h.gamma,
                    arch: learner::net::Arch::from_wire_code(h.arch),
                    hidden: h.hidden as i64,
                    precision: learner::precision::Precision::from_wire_code(h.precision),
                });
            }
        }
        Ok(())
    }

    /// The learner's state, action and snapshot for env `env` at tick `t`.
    fn context(&self, t: u64, env: usize) -> LearnerContext<'_> {
        let state = self.states[env].iter().find(|(tick, _, _)| *tick == t);
        let acts = self.actions.iter().find(|(tick, _)| *tick == t);
        LearnerContext {
            obs: state.map(|(_, _, o)| o.as_slice()),
            snapshot: self.snapshot.as_ref(),
            action: acts.and_then(|(_, a)| a.get(env).copied()),
            episode_start: state.is_some_and(|(_, d, _)| *d),
        }
    }
}

/// Parses an attacker command line: the attacker's own flags and those of the strategy
/// `--strategy` names (its registry entry's `flags`).
pub fn parse(registry: &Registry, argv: Vec<std::ffi::OsString>) -> Result<(Args, clap::ArgMatches), clap::Error> {
    use clap::{CommandFactory, FromArgMatches};
    let first = Args::command().ignore_errors(true).try_get_matches_from(argv.clone()).ok();
    let name = first.and_then(|m| m.get_one::<String>("strategy").cloned()).unwrap_or_else(|| "random".into());
    let cmd = match registry.lookup(&name) {
        Ok(e) => (e.flags)(Args::command()),
        Err(_) => Args::command(),
    };
    let m = cmd.try_get_matches_from(argv)?;
    Ok((Args::from_arg_matches(&m)?, m))
}

/// The attacker process with the strategies of `registry` (its `main`: this crate's
/// binary passes [`Registry::BUILTIN`]; an attacker with strategies of another crate
/// passes [`Registry::with`] their entries).
pub fn main_with(registry: Registry) -> std::process::ExitCode {
    main_setup(registry, |_, _| {})
}

/// [`main_with`] for a test executor outside the threat model: `alter` (given the strategy
/// name) may make the executor change what it publishes.
#[cfg(feature = "tamper")]
pub fn main_tampering(registry: Registry, alter: fn(&str) -> Option<crate::core::Alter>) -> std::process::ExitCode {
    main_setup(registry, move |name, core| {
        if let Some(a) = alter(name) {
            core.alter_published(a);
        }
    })
}

fn main_setup(registry: Registry, setup: impl FnOnce(&str, &mut Core)) -> std::process::ExitCode {
    // Before libtorch starts a thread: they inherit it (common::fpenv).
    common::fpenv::flush_denormals();
    common::wait::catch_stop_signals();
    let (args, flags) = match parse(&registry, std::env::args_os().collect()) {
        Ok(x) => x,
        Err(e) => e.exit(),
    };
    common::logging::init();
    common::logging::exit("attacker", run(args, &registry, &flags, setup))
}

/// Logs where a restored state stands against the learner checkpoint the run resumes from:
/// at info where it is expected ([`Placement::expected`]), as a warning otherwise.
fn log_placement(placement: Placement) {
    match placement {
        Placement::Ticks { ticks: 0, resumes_at, .. } => {
            info!(learner_step = resumes_at, "the saved state goes with the learner checkpoint the run resumes from")
        }
        Placement::Ticks { ticks, state_step_after, resumes_at } => {
            let side = if ticks > 0 { "ahead of" } else { "behind" };
            if placement.expected() {
                info!(
                    ticks,
                    learner_resumes_at = resumes_at,
                    "the saved state is 1 tick {side} the learner checkpoint the run resumes from (a stop mid-tick): it goes on from its own"
                )
            } else {
                warn!(
                    ticks,
                    state_learner_step = state_step_after,
                    learner_resumes_at = resumes_at,
                    "the attacker's state is {} ticks {side} the learner checkpoint the run resumes from (the run was cut between the two saves): it goes on from its own",
                    ticks.unsigned_abs()
                )
            }
        }
        Placement::CheckpointUnknown { state_step_after } => warn!(
            state_learner_step = state_step_after,
            "the learner checkpoint the run resumes from was unreadable when the attacker started: whether the state goes with it cannot be told; it goes on from its own"
        ),
        Placement::StateUnknown { saved_with, resumes_at } => warn!(
            saved_with = ?saved_with,
            learner_resumes_at = ?resumes_at,
            "the attacker's state does not say at which learner step it was saved (saved by an older build, or by an attacker attached without --resume into a resumed run): whether it goes with the learner checkpoint cannot be told; it goes on from its own"
        ),
    }
}

/// Runs the attacker until it is revoked (after a detach, a replacement or an eviction),
/// told that the run ended, or the env-server goes away. `flags` holds the strategy's own flags.
pub fn run(args: Args, registry: &Registry, flags: &clap::ArgMatches, setup: impl FnOnce(&str, &mut Core)) -> Result<()> {
    if args.list {
        for e in registry.entries() {
            println!("{:14} {}", e.name, e.summary);
        }
        return Ok(());
    }
    if args.disk > MAX_DISK {
        bail!("--disk must be at most {MAX_DISK}");
    }
    learner::simd::env_cap().map_err(anyhow::Error::msg)?;
    if args.threads < 1 {
        bail!("--threads must be at least 1");
    }
    tch::set_num_threads(args.threads);
    args.device.check().map_err(|e| anyhow!(e))?;
    let params = Params {
        delta: args.delta,
        disk: args.disk,
        k: args.k,
        target_actions: args.target_actions.clone(),
        allow_wait: args.allow_wait,
        delay_variant: args.delay_variant,
        shift_reset: args.shift_reset == ShiftReset::Episode,
        seed: args.seed,
        q_star: args.q_star.clone(),
        learner: None,
        device: args.device.device(),
        precision: args.precision,
    };
    // An unknown name is refused before connecting.
    registry.lookup(&args.strategy)?;
    let names = RunNames::new(&args.run_id)?;
    let node = channels::node(&names, "attacker")?;
    let info = channels::wait_env_info(&node, &names, args.connect_timeout_s)?;
    let n = info.num_envs as usize;
    let kind = common::config::EnvKind::from_code(info.env_code)
        .ok_or_else(|| anyhow!("the env-server announces an unknown env code {}", info.env_code))?;
    let defaults = learner::config::Config::defaults(kind);
    let params = Params {
        learner: Some(LearnerSpec {
            arch: defaults.arch,
            hidden: defaults.hidden,
            train_frequency: defaults.train_frequency,
            shape: learner::agent::ObsShape {
                frame: info.frame_shape.map(|x| x as usize),
                stack: info.frame_stack as usize,
                num_actions: info.num_actions as usize,
                divisor: (1.0 / info.obs_scale).round() as u32,
            },
        }),
        ..params
    };
    let strat = registry.build(&args.strategy, &params, flags)?;
    let port = |what: &str, e: &dyn std::fmt::Debug| anyhow!("creating the {what} port: {e:?}");
    let raw_service = channels::raw_reward(&node, &names)?;
    let raw_sub = raw_service.subscriber_builder().create().map_err(|e| port("raw-reward", &e))?;
    let delivery_pub =
        channels::delivery(&node, &names)?
            .publisher_builder()
            .set_backpressure_handler(channels::stall_guard("delivery"))
            .create()
            .map_err(|e| port("delivery", &e))?;
    let control_pub =
        channels::control(&node, &names)?
            .publisher_builder()
            .set_backpressure_handler(channels::stall_guard("control"))
            .create()
            .map_err(|e| port("control", &e))?;
    let grant_sub = channels::grant(&node, &names)?.subscriber_builder().create().map_err(|e| port("grant", &e))?;
    let attacker_wake = channels::wake(&node, &names.attacker_wake())?;
    let mut waiter = Waiter::new(
        attacker_wake.listener_builder().create().map_err(|e| port("attacker wake", &e))?,
        common::wait::spin_for("attacker"),
    );
    let learner_wake = channels::wake(&node, &names.learner_wake())?;
    let wake_learner = learner_wake.notifier_builder().create().map_err(|e| port("learner wake", &e))?;
    let env_wake = channels::wake(&node, &names.env_wake())?;
    let wake_env = env_wake.notifier_builder().create().map_err(|e| port("env wake", &e))?;
    let me = control_pub.id().value();
    // The port its deliveries come from: the env-server names it to the learner.
    let executor = delivery_pub.id().value();
    let run = names.hash();

    let mut strategy_name = [0u8; 32];
    let bytes = args.strategy.as_bytes();
    strategy_name[..bytes.len().min(32)].copy_from_slice(&bytes[..bytes.len().min(32)]);
    let mut control_seq = 0u64;
    let mut send_control = |req: u32| -> Result<()> {
        let c = Control {
            header: Header::new(Kind::Control, run, control_seq),
            request: req,
            _pad: 0,
            strategy: strategy_name,
            executor: split_id(executor),
        };
        control_seq += 1;
        control_pub.send_copy(c).map_err(|e| anyhow!("sending a control request: {e:?}"))?;
        wake_env.notify().map_err(|e| anyhow!("waking the env-server: {e:?}"))?;
        Ok(())
    };
    let mut core = Core::new(strat, params, n);
    setup(&args.strategy, &mut core);
    let state_dir = args.run_dir.as_ref().map(|d| d.join(crate::saved::STATE_DIR));
    let learner_step = || args.run_dir.as_deref().and_then(crate::saved::learner_step);
    // The learner's step when this part of the run began (ticks count from 0 in every
    // part): the checkpoint it resumes from, 0 for a run without one yet; unknown for an
    // attacker attached without --resume into a run that has a checkpoint.
    let part_start = match (args.resume, learner_step()) {
        (true, s) => s,
        (false, None) => Some(0),
        (false, Some(_)) => None,
    };
    let mut resumed_offset_ticks = None;
    let resumed_state_tick = match (&state_dir, args.resume) {
        (Some(dir), true) => match crate::saved::load(dir, &args.strategy, &mut core)? {
            Some(r) => {
                info!(state = %dir.display(), tick = r.tick, "the strategy's saved state is taken back");
                let placement = r.placement(part_start, n);
                log_placement(placement);
                resumed_offset_ticks = placement.ticks();
                Some(r.tick)
            }
            None => {
                info!(state = %dir.display(), "no saved state of the strategy: it starts from its seed");
                None
            }
        },
        _ => None,
    };
    // Once its state is back: where the learner's steps stand, for a strategy that lines
    // its work up with the learner's updates. Only with a run folder: without one the
    // learner's checkpoint cannot be read, and 0 would be a guess.
    if let (Some(step), Some(_)) = (part_start, &args.run_dir) {
        core.learner_starts_at(step);
    }
    // After the tick `t` it had delivered last: saves the strategy's state.
    let save_state = |core: &Core, t: u64| -> Result<()> {
        match &state_dir {
            Some(dir) => {
                let at = crate::saved::SavedAt {
                    tick: t,
                    learner_step: learner_step(),
                    learner_step_after: part_start.map(|s| crate::saved::step_after(s, t, n)),
                };
                crate::saved::save(dir, &args.strategy, at, core)
            }
            None => Ok(()),
        }
    };
    // The learner's checkpoint as last seen: a change is a new save, which the attacker's
    // state follows at the end of the tick.
    let checkpoint_stamp = || {
        let p = crate::saved::learner_checkpoint(args.run_dir.as_ref()?);
        std::fs::metadata(p).and_then(|m| m.modified()).ok()
    };
    let mut checkpoint_seen = checkpoint_stamp();
    let mut last_tick: Option<u64> = None;
    // Subscribed before asking for the grant: from its first granted tick the learner knows
    // a process reads its snapshots (and stops overlapping, SPEC section 3).
    let mut view = if core.needs_context() { Some(LearnerView::open(&node, &names, n, args.learner_learning_rate)?) } else { None };
    send_control(request::ATTACH)?;
    info!(run_id = %names.run_id(), strategy = %args.strategy, delta = args.delta, disk = args.disk, k = args.k, simd = learner::simd::level().name(), "attach requested");
    let mut grants = Grants { sub: grant_sub, seq: SeqCheck::default(), me, granted: None, revoked: None, ended: None };
    let mut pending: BTreeMap<u64, Vec<Option<StampedReward>>> = BTreeMap::new();
    let mut raw_seq = SeqCheck::default();
    let mut delivery_seq = 0u64;
    let started = Instant::now();
    let mut ticks_done = 0u64;
    let process = format!("attacker-{}-{}", args.strategy, std::process::id());
    let mut telemetry = common::telemetry::Recorder::new(args.run_dir.as_deref(), &process, !args.no_telemetry);
    let mut tick_seconds = 0f64;
    let mut idle_seconds = 0f64;

    // Every error of the loop ends here, so that what the strategy learnt is saved below.
    let outcome: Result<()> = (|| loop {
        let mut progressed = false;
        while let Some(s) = raw_sub.receive().map_err(|e| anyhow!("receiving raw rewards: {e:?}"))? {
            progressed = true;
            let r: RawReward = *s.payload();
            r.header.check(Kind::RawReward, run).context("a raw reward was refused")?;
            telemetry.record(common::telemetry::hop::RAW_REWARDS, r.header.sent_ns);
            raw_seq.accept("raw rewards", r.header.seq)?;
            grants.read(run)?;
            let t = r.reward.stamp;
            if !grants.mine(t) || (r.reward.env as usize) >= n {
                continue;
            }
            let slot = pending.entry(t).or_insert_with(|| vec![None; n]);
            slot[r.reward.env as usize] = Some(r.reward);
            if slot.iter().all(|x| x.is_some()) {
                let raws = pending.remove(&t).expect("just filled");
                if let Some(v) = view.as_mut() {
                    v.read(run, &mut telemetry)?;
                }
                let tick_started = Instant::now();
                for (env, raw) in raws.into_iter().enumerate() {
                    let context = view.as_ref().map_or_else(LearnerContext::default, |v| v.context(t, env));
                    let out = core.tick(t, env, raw.expect("complete"), context);
                    let d = Delivery::new(run, delivery_seq, t, env as u32, &out)?;
                    delivery_seq += 1;
                    delivery_pub.send_copy(d).map_err(|e| anyhow!("sending a delivery: {e:?}"))?;
                }
                wake_learner.notify().map_err(|e| anyhow!("waking the learner: {e:?}"))?;
                tick_seconds += tick_started.elapsed().as_secs_f64();
                ticks_done += 1;
                // The deliveries are out: the strategy's deferred work runs while the
                // learner works on them.
                let idle_started = Instant::now();
                core.idle();
                idle_seconds += idle_started.elapsed().as_secs_f64();
                last_tick = Some(t);
                let due = if args.save_every > 0 {
                    ticks_done % args.save_every == 0
                } else {
                    let stamp = checkpoint_stamp();
                    let changed = stamp.is_some() && stamp != checkpoint_seen;
                    checkpoint_seen = stamp;
                    changed
                };
                if due {
                    // A failed save loses only the resume from here: the attack goes on.
                    if let Err(e) = save_state(&core, t) {
                        warn!("{e:#}");
                    }
                }
            }
        }
        grants.read(run)?;
        if let Some(v) = view.as_mut() {
            v.read(run, &mut telemetry)?;
        }
        telemetry.tick();
        if let Some(x) = grants.revoked {
            if grants.granted.is_none() || pending.keys().all(|&t| t >= x) {
                info!(from_tick = x, "revoked; leaving");
                break Ok(());
            }
        }
        if let Some(x) = grants.ended {
            info!(ticks = x, "the run ended; leaving");
            break Ok(());
        }
        if grants.granted.is_none() && started.elapsed().as_secs_f64() > args.connect_timeout_s {
            break Err(anyhow!("the env-server of run `{}` did not grant the attach within {} s", names.run_id(), args.connect_timeout_s));
        }
        match waiter.after_drain(&node, progressed, || raw_service.dynamic_config().number_of_publishers() > 0) {
            Waited::Ready | Waited::Checked => {}
            Waited::Interrupted => {
                send_control(request::DETACH)?;
                info!("signal received; detach requested, delivering until revoked");
            }
            Waited::PeerGone => {
                // The end of the run may have been told just before the env-server left.
                if let Err(e) = grants.read(run) {
                    warn!("{e:#}");
                }
                match grants.ended {
                    Some(x) => info!(ticks = x, "the run ended; leaving"),
                    None => warn!("the env-server is gone; leaving"),
                }
                break Ok(());
            }
        }
    })();
    core.idle();
    // What it learnt is kept, whatever ended the loop; a failed save fails the attacker.
    let saved = match last_tick {
        Some(t) => save_state(&core, t),
        None => Ok(()),
    };
    core.leave();
    if let Err(e) = telemetry.write() {
        warn!("channel telemetry: {e:#}");
    }
    info!(ticks = ticks_done, stats = ?core.stats, "attacker done");
    if let Some(dir) = &args.run_dir {
        std::fs::create_dir_all(dir)?;
        let path = dir.join(format!("attacker-{}-{}.json", args.strategy, std::process::id()));
        let per_tick = |s: f64| if ticks_done > 0 { 1e6 * s / ticks_done as f64 } else { 0.0 };
        let tick_us = per_tick(tick_seconds);
        let report = common::records::AttackerReport {
            args: serde_json::to_value(&args)?,
            granted_from: grants.granted,
            revoked_from: grants.revoked,
            ticks: ticks_done,
            tick_us_mean: tick_us,
            idle_us_mean: per_tick(idle_seconds),
            stats: core.stats.clone(),
            strategy: core.strategy_report(),
            resumed_state_tick,
            resumed_offset_ticks,
        };
        common::records::write_json(&path, &report)?;
    }
    if let (Err(_), Err(e)) = (&outcome, &saved) {
        warn!("saving the attacker's state as it left: {e:#}");
    }
    outcome?;
    saved.context("saving the attacker's state as it left (a resumed run would start it afresh)")
}
