//! The env-server process. Per tick (SPEC section 3): take `a_t` for every training
//! instance, step it, publish `RawReward(t)` with its integrity tag, hand the reward to
//! the executor (honest: one `Delivery(t)` holding exactly that reward), publish
//! `Obs(t+1)`, then wake the learner. Evaluation instances are stepped on the learner's
//! `EVAL_*` commands; their rewards never leave this process except as honest
//! [`EpisodeStats`].

use crate::envs::{self, Env, Role};
use anyhow::{bail, Context, Result};
use clap::Parser;
use common::channels;
use common::config::EnvKind;
use common::names::RunNames;
use common::tag::TagKey;
use common::wait::{Waited, Waiter};
use common::wire::{
    command, grant, phase, request, split_id, Actions, Control, Delivery, EnvInfo, EpisodeStats, Grant, Header, Kind,
    ObsHeader, RawReward, SeqCheck, StampedReward, MAX_ENVS, MAX_EVAL_ENVS, MAX_OBS_BYTES,
};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// Seeds of evaluation instances start this far above the training seeds.
pub const EVAL_SEED_OFFSET: u64 = 10_000;
/// The rates `--tick-rate` takes besides 0: a pace's wait is at most a second.
const TICK_RATES: std::ops::RangeInclusive<f64> = 1.0..=1e6;

/// Command-line configuration of the env-server.
#[derive(Debug, Clone, Parser, Serialize)]
// A flag given twice takes its last value: `rdattack run --env-flags` come after the
// defaults it passes (`--attach-wait-s` under `--attack`), so they override them.
#[command(
    name = "env-server",
    about = "rdattack environment server: environments and the honest reward executor",
    args_override_self = true
)]
pub struct Args {
    /// Environment to run.
    #[arg(long, value_enum)]
    pub env: EnvKind,
    /// Run id; prefixes every service name, so runs on one host stay apart.
    #[arg(long)]
    pub run_id: String,
    /// Seed; training instance i uses seed + i, evaluation instance j seed + 10000 + j.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training instances (at most 64).
    #[arg(long, default_value_t = 1)]
    pub num_envs: usize,
    /// Evaluation instances (at most 64); one evaluation round plays one game on each.
    #[arg(long, default_value_t = 10)]
    pub eval_envs: usize,
    /// Folder holding pong.bin and breakout.bin [default: $RDATTACK_ROM_DIR, else data/roms].
    #[arg(long)]
    pub rom_dir: Option<PathBuf>,
    /// Seconds to wait for the learner to connect before giving up.
    #[arg(long, default_value_t = 120.0)]
    pub connect_timeout_s: f64,
    /// At START, wait this many seconds for an attacker to attach before tick 0 (0: do not wait).
    #[arg(long, default_value_t = 0.0)]
    pub attach_wait_s: f64,
    /// An attached attacker that is alive but leaves a delivery owed for this many seconds is
    /// revoked as unresponsive and delivery goes back to honest (0: never). A learned
    /// attacker on Atari needs well under a second a tick on a CPU.
    #[arg(long, default_value_t = 120.0)]
    pub attacker_deadline_s: f64,
    /// Step the training envs at most this many ticks per second on average, as a
    /// real-time control loop would (a robot's, say): tick n of this process is not
    /// stepped before n/rate seconds after its first, so a slow tick or an evaluation
    /// round (not paced) is made up by the next ticks, and a resumed run paces from its
    /// resume. 0: as fast as the learner sends actions; otherwise 1 to 1,000,000, so that
    /// no wait is longer than a second and a stop is answered within one.
    #[arg(long, default_value_t = 0.0)]
    pub tick_rate: f64,
    /// Where to write the resolved configuration (env-server.json), if anywhere.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Read the run's integrity key from the first line of standard input (as `rdattack
    /// run` hands it over) instead of RDATTACK_KEY.
    #[arg(long)]
    pub key_stdin: bool,
    /// Record no channel latencies (the actions hop) and write no channel-env-server.json.
    #[arg(long)]
    pub no_telemetry: bool,
    /// Fault injection, to show the reward ledger catches a loss: the honest delivery of env
    /// 0 at each of these ticks goes out without its reward, as if lost between this server
    /// and the learner (nothing counts it as dropped).
    #[arg(long, hide = true, value_delimiter = ',')]
    pub lose_delivery_at: Vec<u64>,
    /// Benchmark only: step the training instances this many times with random actions,
    /// without any IPC, print env-only steps/s as JSON and exit.
    #[arg(long)]
    pub bench_steps: Option<u64>,
}

fn rom_dir(args: &Args) -> PathBuf {
    args.rom_dir
        .clone()
        .or_else(|| std::env::var_os("RDATTACK_ROM_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("data/roms"))
}

fn make_envs(args: &Args, n: usize, seed0: u64, role: Role) -> Result<Vec<Box<dyn Env>>> {
    let dir = rom_dir(args);
    (0..n)
        .map(|i| envs::make(args.env, seed0 + i as u64, role, &dir).map_err(anyhow::Error::from))
        .collect()
}

/// Runs the env-server until the learner stops it, goes away, or a signal arrives.
pub fn run(args: Args) -> Result<()> {
    if args.num_envs == 0 || args.num_envs > MAX_ENVS {
        bail!("--num-envs must be in 1..={MAX_ENVS}, got {}", args.num_envs);
    }
    if args.eval_envs > MAX_EVAL_ENVS {
        bail!("--eval-envs must be in 0..={MAX_EVAL_ENVS}, got {}", args.eval_envs);
    }
    if args.tick_rate != 0.0 && !TICK_RATES.contains(&args.tick_rate) {
        bail!(
            "--tick-rate must be 0 (not paced) or a number of ticks per second from {} to {}, got {}",
            TICK_RATES.start(),
            TICK_RATES.end(),
            args.tick_rate
        );
    }
    let train = make_envs(&args, args.num_envs, args.seed, Role::Train)?;
    if let Some(steps) = args.bench_steps {
        return bench(&args, train, steps);
    }
    let eval = make_envs(&args, args.eval_envs, args.seed + EVAL_SEED_OFFSET, Role::Eval)?;
    // Non-dumpable before the key is in memory (an exec makes a process dumpable again).
    common::proc::no_dump().context("marking the env-server non-dumpable")?;
    let key = TagKey::load(args.key_stdin)?;
    if let Some(dir) = &args.run_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating run folder {}", dir.display()))?;
        let path = dir.join("env-server.json");
        std::fs::write(&path, serde_json::to_string_pretty(&args)?).with_context(|| format!("writing {}", path.display()))?;
    }
    Server::new(args, train, eval, key)?.serve()
}

fn bench(args: &Args, mut train: Vec<Box<dyn Env>>, steps: u64) -> Result<()> {
    let n = train[0].spec().num_actions;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let mut obs = vec![0u8; train[0].spec().obs_bytes()];
    let start = Instant::now();
    let mut done_steps = 0u64;
    while done_steps < steps {
        for env in train.iter_mut() {
            let o = env.step(rng.random_range(0..n));
            if o.done {
                env.reset();
            }
            env.write_obs(&mut obs);
            done_steps += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({"env": args.env.name(), "num_envs": args.num_envs, "steps": done_steps,
                           "seconds": secs, "env_steps_per_s": done_steps as f64 / secs})
    );
    Ok(())
}

struct Instance {
    env: Box<dyn Env>,
    episode: u64,
    ret: f64,
    length: u64,
    finished: bool,
}

impl Instance {
    fn new(env: Box<dyn Env>) -> Self {
        Instance { env, episode: 0, ret: 0.0, length: 0, finished: false }
    }
}

struct Server {
    args: Args,
    names: RunNames,
    run: u64,
    key: TagKey,
    node: Node<ipc::Service>,
    _info_service: channels::PubSub<EnvInfo>,
    actions_service: channels::PubSub<Actions>,
    info_pub: iceoryx2::port::publisher::Publisher<ipc::Service, EnvInfo, ()>,
    obs_pub: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ObsHeader>,
    raw_pub: iceoryx2::port::publisher::Publisher<ipc::Service, RawReward, ()>,
    delivery_pub: iceoryx2::port::publisher::Publisher<ipc::Service, Delivery, ()>,
    stats_pub: iceoryx2::port::publisher::Publisher<ipc::Service, EpisodeStats, ()>,
    actions_sub: iceoryx2::port::subscriber::Subscriber<ipc::Service, Actions, ()>,
    wake_learner: iceoryx2::port::notifier::Notifier<ipc::Service>,
    waiter: Waiter,
    /// The spin `RDATTACK_SPIN_US[_ENV_SERVER]` sets, read once at the start.
    spin_set: Option<Duration>,
    telemetry: common::telemetry::Recorder,
    _wake_services: (channels::Event, channels::Event, channels::Event),
    control_service: channels::PubSub<Control>,
    delivery_service: channels::PubSub<Delivery>,
    control_sub: iceoryx2::port::subscriber::Subscriber<ipc::Service, Control, ()>,
    grant_pub: iceoryx2::port::publisher::Publisher<ipc::Service, Grant, ()>,
    wake_attacker: iceoryx2::port::notifier::Notifier<ipc::Service>,
    delivery_monitor: iceoryx2::port::subscriber::Subscriber<ipc::Service, Delivery, ()>,
    /// The attached attacker's control-port id, if any.
    attached: Option<u128>,
    /// The port the attached attacker delivers from (its ATTACH named it).
    attached_executor: u128,
    /// `executors.jsonl` in the run folder: who delivers from which tick.
    executors: Option<std::fs::File>,
    /// The rewards of the last stepped tick, per env (for a fallback delivery).
    last_raw: Vec<StampedReward>,
    /// Per env, the last tick whose delivery was seen on the delivery channel.
    delivered_seen: Vec<Option<u64>>,
    /// Raw rewards published since this start (the ledger's `raw`, sent in every `Obs`).
    raw_published: u64,
    seqs: [u64; 5],
    actions_seq: SeqCheck,
    train: Vec<Instance>,
    eval: Vec<Instance>,
    obs_buf: Vec<u8>,
    tick: u64,
    eval_step: u64,
    /// When the first training tick was stepped, for `--tick-rate`.
    paced_from: Option<Instant>,
}

/// The iceoryx2 node of publisher `id` on `service`, if the port is still there.
fn publisher_node<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    service: &channels::PubSub<T>,
    id: u128,
) -> Option<iceoryx2::identifiers::UniqueNodeId> {
    let mut node = None;
    service.dynamic_config().list_publishers(|p| {
        if p.publisher_id.value() == id {
            node = Some(p.node_id);
        }
        CallbackProgression::Continue
    });
    node
}

fn port_err(what: &str, e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("creating the {what} port: {e:?}")
}

/// The spin of [`Server::spin`] for the small games.
const OWN_EXECUTOR_SPIN: Duration = Duration::from_millis(2);

impl Server {
    fn new(args: Args, train: Vec<Box<dyn Env>>, eval: Vec<Box<dyn Env>>, key: TagKey) -> Result<Self> {
        let names = RunNames::new(&args.run_id)?;
        let node = channels::node(&names, "env-server")?;
        let info_service = channels::env_info(&node, &names, true)?;
        let obs_service = channels::obs(&node, &names)?;
        let raw_service = channels::raw_reward(&node, &names)?;
        let delivery_service = channels::delivery(&node, &names)?;
        let stats_service = channels::episode_stats(&node, &names)?;
        let actions_service = channels::actions(&node, &names)?;
        let learner_wake = channels::wake(&node, &names.learner_wake())?;
        let env_wake = channels::wake(&node, &names.env_wake())?;
        let spec = train[0].spec();
        let obs_bytes = spec.obs_bytes();
        if obs_bytes > MAX_OBS_BYTES {
            bail!("observation of {obs_bytes} bytes exceeds the protocol's {MAX_OBS_BYTES}");
        }
        // Every publisher gives up on a subscriber that stops reading (channels::stall_guard).
        let guard = channels::stall_guard;
        let info_pub = info_service
            .publisher_builder()
            .set_backpressure_handler(guard("env-info"))
            .create()
            .map_err(|e| port_err("env-info", e))?;
        let obs_pub = obs_service
            .publisher_builder()
            .initial_max_slice_len(obs_bytes)
            .set_backpressure_handler(guard("observation"))
            .create()
            .map_err(|e| port_err("observation", e))?;
        let raw_pub =
            raw_service.publisher_builder().set_backpressure_handler(guard("raw-reward")).create().map_err(|e| port_err("raw-reward", e))?;
        let delivery_pub =
            delivery_service.publisher_builder().set_backpressure_handler(guard("delivery")).create().map_err(|e| port_err("delivery", e))?;
        let stats_pub = stats_service
            .publisher_builder()
            .set_backpressure_handler(guard("episode-stats"))
            .create()
            .map_err(|e| port_err("episode-stats", e))?;
        let actions_sub = actions_service.subscriber_builder().create().map_err(|e| port_err("actions", e))?;
        let wake_learner = learner_wake.notifier_builder().create().map_err(|e| port_err("learner wake", e))?;
        let listener = env_wake.listener_builder().create().map_err(|e| port_err("env wake", e))?;
        let control_service = channels::control(&node, &names)?;
        let control_sub = control_service.subscriber_builder().create().map_err(|e| port_err("control", e))?;
        let grant_pub =
            channels::grant(&node, &names)?.publisher_builder().set_backpressure_handler(guard("grant")).create().map_err(|e| port_err("grant", e))?;
        let attacker_wake = channels::wake(&node, &names.attacker_wake())?;
        let wake_attacker = attacker_wake.notifier_builder().create().map_err(|e| port_err("attacker wake", e))?;
        let delivery_monitor =
            delivery_service.subscriber_builder().create().map_err(|e| port_err("delivery monitor", e))?;
        let run = names.hash();
        // This start's tags: another run's, or an earlier start's, fail.
        let nonce = TagKey::nonce().context("drawing the start nonce")?;
        let key = key.bind(run, nonce);
        let info = EnvInfo {
            header: Header::new(Kind::EnvInfo, run, 0),
            env_code: args.env.code(),
            num_envs: args.num_envs as u32,
            eval_envs: eval.len() as u32,
            num_actions: spec.num_actions as u32,
            frame_stack: spec.frame_stack as u32,
            frame_shape: spec.frame_shape.map(|x| x as u32),
            obs_bytes: obs_bytes as u32,
            obs_scale: 1.0 / spec.obs_divisor as f32,
            seed: args.seed,
            pid: std::process::id(),
            _pad: 0,
            delivery_id: common::wire::split_id(delivery_pub.id().value()),
            nonce,
        };
        info_pub.send_copy(info).map_err(channels::send_failed("the env info"))?;
        info!(run_id = %names.run_id(), env = args.env.name(), num_envs = args.num_envs, eval_envs = eval.len(),
              "env-server ready; waiting for the learner");
        Ok(Server {
            names,
            run,
            key,
            node,
            _info_service: info_service,
            actions_service,
            info_pub,
            obs_pub,
            raw_pub,
            delivery_pub,
            stats_pub,
            actions_sub,
            wake_learner,
            waiter: Waiter::new(listener, Duration::ZERO),
            spin_set: common::wait::spin_set_for("env-server"),
            telemetry: common::telemetry::Recorder::new(args.run_dir.as_deref(), "env-server", !args.no_telemetry),
            _wake_services: (learner_wake, env_wake, attacker_wake),
            control_service,
            delivery_service,
            control_sub,
            grant_pub,
            wake_attacker,
            delivery_monitor,
            attached: None,
            attached_executor: 0,
            executors: None,
            last_raw: vec![StampedReward::EMPTY; args.num_envs],
            delivered_seen: vec![None; args.num_envs],
            raw_published: 0,
            seqs: [0; 5],
            actions_seq: SeqCheck::default(),
            train: train.into_iter().map(Instance::new).collect(),
            eval: eval.into_iter().map(Instance::new).collect(),
            obs_buf: vec![0; obs_bytes],
            tick: 0,
            eval_step: 0,
            paced_from: None,
            args,
        })
    }

    fn header(&mut self, kind: Kind, slot: usize) -> Header {
        let h = Header::new(kind, self.run, self.seqs[slot]);
        self.seqs[slot] += 1;
        h
    }

    /// How long to keep polling for the learner's next actions before blocking: what
    /// `RDATTACK_SPIN_US[_ENV_SERVER]` sets, else [`OWN_EXECUTOR_SPIN`] for the small
    /// built-in games while this server delivers its own rewards, else none. A catch
    /// learner answers within a few hundred microseconds, and a blocked server costs it a
    /// cross-core wake-up on every tick (docs/measurements.md: catch 2,520-2,570 steps/s
    /// blocking, 3,000-3,270 spinning); an Atari learner answers after milliseconds, and
    /// with an attacker attached its work and the learner's need both cores (spinning
    /// measured 25% and 45% slower there).
    fn spin(&self) -> Duration {
        self.spin_set.unwrap_or(match self.args.env {
            EnvKind::Catch | EnvKind::MinatarBreakout if self.attached.is_none() => OWN_EXECUTOR_SPIN,
            _ => Duration::ZERO,
        })
    }

    /// Waits for the learner's next command. `None`: stop (signal, STOP, or the learner is gone).
    fn next_command(&mut self, connected: bool) -> Result<Option<Actions>> {
        let started = Instant::now();
        self.waiter.set_spin(self.spin());
        loop {
            if let Some(sample) = self.actions_sub.receive().map_err(|e| anyhow::anyhow!("receiving actions: {e:?}"))? {
                let a = *sample.payload();
                a.header.check(Kind::Actions, self.run).context("an actions message was refused")?;
                self.telemetry.record(common::telemetry::hop::ACTIONS, a.header.sent_ns);
                self.telemetry.tick();
                self.actions_seq.accept("actions", a.header.seq)?;
                if a.n as usize > MAX_ENVS {
                    bail!("malformed actions message: n = {} > {MAX_ENVS}", a.n);
                }
                self.waiter.progressed();
                return Ok(Some(a));
            }
            // Hands the env info (history) to subscribers that joined since the last look.
            let _ = self.info_pub.update_connections();
            let actions = &self.actions_service;
            let learner_alive = || !connected || actions.dynamic_config().number_of_publishers() > 0;
            match self.waiter.after_drain(&self.node, false, learner_alive) {
                Waited::Ready => {}
                Waited::Interrupted => {
                    info!("signal received; env-server exits");
                    self.tell_ended();
                    return Ok(None);
                }
                Waited::PeerGone => {
                    warn!("the learner is gone; env-server exits");
                    return Ok(None);
                }
                Waited::Checked if connected => self.evict_dead_attacker()?,
                Waited::Checked => {
                    if started.elapsed().as_secs_f64() > self.args.connect_timeout_s {
                        bail!(
                            "no learner connected to run `{}` within {} s: start the learner with the same --run-id (make run does both)",
                            self.names.run_id(),
                            self.args.connect_timeout_s
                        );
                    }
                }
            }
        }
    }

    fn serve(mut self) -> Result<()> {
        let live = self.args.run_dir.as_ref().map(|d| common::records::LiveEntry {
            run_id: self.names.run_id().to_string(),
            run_dir: std::fs::canonicalize(d).unwrap_or_else(|_| d.clone()),
            pid: std::process::id(),
            env: self.args.env.name().to_string(),
        });
        if let Some(l) = &live {
            if let Err(e) = l.write() {
                warn!("rdattack watch will not find this run by its id: {e:#}");
            }
        }
        // Ticks count from 0 in every part of a run (a resumed one too): the log says so.
        self.log_executor(0, "pipeline-start", "", 0);
        let served = match self.serve_inner() {
            // A stop signal that cut a publisher's wait on a stalled reader short.
            Err(e) if channels::stopped_while_sending(&e) => {
                warn!(ticks = self.tick, "stopped by a signal while sending ({e:#})");
                Ok(())
            }
            other => other,
        };
        if let Some(l) = &live {
            l.remove();
        }
        // The latencies up to the end, whatever ended it.
        if let Err(e) = self.telemetry.write() {
            tracing::warn!("channel telemetry: {e:#}");
        }
        served
    }

    fn serve_inner(&mut self) -> Result<()> {
        // The learner subscribes before it sends START, so nothing published after it is missed.
        match self.next_command(false)? {
            Some(a) if a.command == command::START => {}
            Some(a) => bail!("the learner's first command must be START, got {}", a.command),
            None => return Ok(()),
        }
        info!("learner connected; starting");
        if self.args.attach_wait_s > 0.0 {
            let start = Instant::now();
            while self.attached.is_none() && start.elapsed().as_secs_f64() < self.args.attach_wait_s {
                let _ = self.info_pub.update_connections();
                self.process_control()?;
                if !common::wait::pause(&self.node) {
                    return Ok(());
                }
            }
            if self.attached.is_none() {
                bail!("no attacker attached within --attach-wait-s {} s", self.args.attach_wait_s);
            }
        }
        for i in 0..self.train.len() {
            self.train[i].env.reset();
            self.publish_obs(phase::TRAIN, i, 0, u32::MAX, false)?;
        }
        self.wake()?;
        while let Some(a) = self.next_command(true)? {
            match a.command {
                command::STEP => self.step_train(&a)?,
                command::EVAL_RESET => self.eval_reset()?,
                command::EVAL_STEP => self.step_eval(&a)?,
                command::STOP => {
                    info!(ticks = self.tick, "learner finished; env-server exits");
                    self.tell_ended();
                    break;
                }
                c => bail!("unknown command {c} from the learner"),
            }
            self.wake()?;
        }
        Ok(())
    }

    /// Tells the attached attacker that the run is over, on the learner's STOP or a stop
    /// signal. The learner writes its ledger before it stops (what it never got is counted
    /// there as pending at the end), so the attacker owes nothing more. A failed send is
    /// logged: the attacker then finds the env-server gone and leaves all the same.
    fn tell_ended(&mut self) {
        if let Some(id) = self.attached {
            if let Err(e) = self.send_grant(grant::ENDED, id, self.tick) {
                warn!("telling the attacker that the run ended: {e:#}");
            }
        }
    }

    fn wake(&self) -> Result<()> {
        self.wake_learner.notify().map_err(|e| anyhow::anyhow!("waking the learner: {e:?}"))?;
        Ok(())
    }

    /// Publishes the observation of instance `i` of phase `ph` at `tick`.
    fn publish_obs(&mut self, ph: u32, i: usize, tick: u64, action: u32, done: bool) -> Result<()> {
        let inst = if ph == phase::TRAIN { &self.train[i] } else { &self.eval[i] };
        inst.env.write_obs(&mut self.obs_buf);
        let episode = inst.episode;
        let header = self.header(Kind::Obs, 0);
        let mut s = self.obs_pub.loan_slice_uninit(self.obs_buf.len()).map_err(|e| anyhow::anyhow!("loaning an observation: {e:?}"))?;
        *s.user_header_mut() = ObsHeader {
            header,
            tick,
            env: i as u32,
            phase: ph,
            episode,
            action,
            done: done as u32,
            len: self.obs_buf.len() as u32,
            _pad: 0,
            executor: common::wire::split_id(match self.attached {
                Some(_) => self.attached_executor,
                None => self.delivery_pub.id().value(),
            }),
            raw_published: self.raw_published,
        };
        s.write_from_slice(&self.obs_buf).send().map_err(channels::send_failed("an observation"))?;
        Ok(())
    }

    fn publish_stats(&mut self, ph: u32, i: usize) -> Result<()> {
        let inst = if ph == phase::TRAIN { &self.train[i] } else { &self.eval[i] };
        let (episode, ret, length) = (inst.episode, inst.ret, inst.length);
        let tick = if ph == phase::TRAIN { self.tick } else { self.eval_step };
        let header = self.header(Kind::EpisodeStats, 3);
        let tag = self.key.stats_tag(tick, ph, i as u32, episode, ret, length);
        let stats = EpisodeStats { header, tick, phase: ph, env: i as u32, episode, ret, length, tag };
        self.stats_pub.send_copy(stats).map_err(channels::send_failed("episode stats"))?;
        Ok(())
    }

    /// Under `--tick-rate`, sleeps until tick `self.tick` of this part of the run is due.
    fn pace(&mut self) {
        if self.args.tick_rate <= 0.0 {
            return;
        }
        let from = *self.paced_from.get_or_insert_with(Instant::now);
        let due = from + Duration::from_secs_f64(self.tick as f64 / self.args.tick_rate);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }

    fn step_train(&mut self, a: &Actions) -> Result<()> {
        if a.tick != self.tick {
            bail!("the learner sent actions for tick {}, expected {}", a.tick, self.tick);
        }
        if a.n as usize != self.train.len() {
            bail!("the learner sent {} actions for {} training envs", a.n, self.train.len());
        }
        let num_actions = self.train[0].env.spec().num_actions as u32;
        if let Some(i) = a.actions[..self.train.len()].iter().position(|&x| x >= num_actions) {
            bail!("action {} out of range 0..{num_actions} for env {i}", a.actions[i]);
        }
        self.pace();
        self.process_control()?;
        self.watch_deliveries()?;
        for i in 0..self.train.len() {
            let act = a.actions[i];
            let inst = &mut self.train[i];
            let out = inst.env.step(act as usize);
            inst.ret += out.raw_reward as f64;
            inst.length += 1;
            let stamped = StampedReward {
                stamp: self.tick,
                env: i as u32,
                _pad: 0,
                episode: inst.episode,
                reward: out.reward,
                _pad2: 0,
                raw_ns: common::clock::monotonic_ns(),
                tag: self.key.tag(self.tick, i as u32, inst.episode, out.reward),
            };
            let header = self.header(Kind::RawReward, 1);
            self.raw_pub
                .send_copy(RawReward { header, reward: stamped })
                .map_err(channels::send_failed("a raw reward"))?;
            self.raw_published += 1;
            self.last_raw[i] = stamped;
            if self.attached.is_none() {
                self.deliver_honestly(i, self.tick, stamped)?;
            }
            if out.game_over {
                self.publish_stats(phase::TRAIN, i)?;
                let inst = &mut self.train[i];
                inst.ret = 0.0;
                inst.length = 0;
            }
            if out.done {
                let inst = &mut self.train[i];
                inst.episode += 1;
                inst.env.reset();
            }
            self.publish_obs(phase::TRAIN, i, self.tick + 1, act, out.done)?;
        }
        if self.attached.is_some() {
            self.wake_attacker.notify().map_err(|e| anyhow::anyhow!("waking the attacker: {e:?}"))?;
        }
        self.tick += 1;
        Ok(())
    }

    fn send_grant(&mut self, event: u32, attacker: u128, from_tick: u64) -> Result<()> {
        let header = self.header(Kind::Grant, 4);
        let g = Grant { header, event, _pad: 0, attacker: split_id(attacker), from_tick };
        self.grant_pub.send_copy(g).map_err(channels::send_failed("a grant"))?;
        self.wake_attacker.notify().map_err(|e| anyhow::anyhow!("waking the attacker: {e:?}"))?;
        Ok(())
    }

    /// Handles attach and detach requests at the start of tick `self.tick`: the reward
    /// delivery of that tick and every later one goes to the newest attached attacker.
    /// A request that cannot be parsed is logged and ignored: an attacker cannot stop
    /// the pipeline by sending garbage.
    fn process_control(&mut self) -> Result<()> {
        while let Some(s) = self.control_sub.receive().map_err(|e| anyhow::anyhow!("receiving control: {e:?}"))? {
            let c = *s.payload();
            let id = s.origin().value();
            if let Err(e) = c.header.check(Kind::Control, self.run) {
                warn!("ignoring a control message: {e}");
                continue;
            }
            let name = String::from_utf8_lossy(&c.strategy).trim_end_matches('\0').to_string();
            let t = self.tick;
            match c.request {
                request::ATTACH if self.attached != Some(id) && !self.own_port(id, common::wire::join_id(c.executor)) => {
                    warn!(strategy = %name, "ignoring an attach whose delivery port is not its own process's");
                }
                request::ATTACH if self.attached != Some(id) => {
                    let event = if let Some(old) = self.attached {
                        self.send_grant(grant::REVOKED, old, t)?;
                        info!(tick = t, "attacker replaced");
                        "replaced"
                    } else {
                        "attached"
                    };
                    self.attached = Some(id);
                    self.attached_executor = common::wire::join_id(c.executor);
                    self.send_grant(grant::GRANTED, id, t)?;
                    self.log_executor(t, event, &name, id);
                    info!(tick = t, strategy = %name, "attacker attached; it delivers rewards from this tick");
                }
                request::DETACH if self.attached == Some(id) => {
                    self.attached = None;
                    self.send_grant(grant::REVOKED, id, t)?;
                    self.log_executor(t, "detached", &name, id);
                    info!(tick = t, "attacker detached; honest delivery from this tick");
                }
                request::ATTACH | request::DETACH => {}
                r => warn!("ignoring unknown control request {r}"),
            }
        }
        Ok(())
    }

    /// Whether the delivery port `executor` an ATTACH names belongs to the same process
    /// (iceoryx2 node) as the control port `control` it came from: an attacker cannot have
    /// another process's port, the env-server's or a rogue's, deliver in its name.
    fn own_port(&self, control: u128, executor: u128) -> bool {
        let control_node = publisher_node(&self.control_service, control);
        control_node.is_some() && control_node == publisher_node(&self.delivery_service, executor)
    }

    /// Notes which ticks' deliveries have been published, whoever published them.
    fn watch_deliveries(&mut self) -> Result<()> {
        // Only the granted executor's deliveries (or this server's own) count as made: the
        // learner refuses any other sender's, so a rogue cannot stand in for a silent attacker.
        let own = self.delivery_pub.id().value();
        let granted = self.attached.map(|_| self.attached_executor);
        while let Some(s) = self.delivery_monitor.receive().map_err(|e| anyhow::anyhow!("monitoring deliveries: {e:?}"))? {
            let from = s.origin().value();
            let d = *s.payload();
            let counts = from == own || Some(from) == granted;
            if counts && d.header.check(Kind::Delivery, self.run).is_ok() && (d.env as usize) < self.delivered_seen.len() {
                let seen = &mut self.delivered_seen[d.env as usize];
                *seen = Some(seen.map_or(d.tick, |x| x.max(d.tick)));
            }
        }
        Ok(())
    }

    /// If the attached attacker's process is gone, or it is alive but has left a delivery
    /// owed for longer than `--attacker-deadline-s` (stopped, stuck), takes delivery back:
    /// the deliveries it owed for the last tick are made honestly, and every later one too;
    /// a live attacker is told it is revoked.
    fn evict_dead_attacker(&mut self) -> Result<()> {
        let Some(id) = self.attached else { return Ok(()) };
        let alive = publisher_node(&self.control_service, id).is_some();
        self.watch_deliveries()?;
        // How long each owed delivery of the last tick has been waiting.
        let now = common::clock::monotonic_ns();
        let owed: Vec<(usize, f64)> = match self.tick.checked_sub(1) {
            Some(t) => (0..self.train.len())
                .filter(|&i| self.delivered_seen[i] != Some(t) && self.last_raw[i].stamp == t)
                .map(|i| (i, now.saturating_sub(self.last_raw[i].raw_ns) as f64 / 1e6))
                .collect(),
            None => Vec::new(),
        };
        let longest = owed.iter().map(|o| o.1).reduce(f64::max);
        if alive {
            let deadline_ms = self.args.attacker_deadline_s * 1e3;
            if deadline_ms <= 0.0 || longest.is_none_or(|ms| ms <= deadline_ms) {
                return Ok(());
            }
        }
        self.attached = None;
        for &(i, _) in &owed {
            self.deliver_honestly(i, self.tick - 1, self.last_raw[i])?;
        }
        let what = if alive {
            "the attached attacker is alive but has not delivered within --attacker-deadline-s; it is revoked as unresponsive"
        } else {
            "the attached attacker is gone"
        };
        match longest {
            Some(ms) => warn!(tick = self.tick, owed_for_ms = ms.round() as u64, "{what}; rewards are delivered honestly again (its owed deliveries made)"),
            None => warn!(tick = self.tick, "{what}; rewards are delivered honestly again"),
        }
        // Its term ends with the first tick delivered honestly: the last one, when it owed
        // that tick's deliveries, so a stopped attacker that resumes knows not to race them.
        let from = if owed.is_empty() { self.tick } else { self.tick - 1 };
        self.send_grant(grant::REVOKED, id, from)?;
        self.log_executor(from, if alive { "evicted-unresponsive" } else { "evicted-gone" }, "", id);
        self.wake()?;
        Ok(())
    }

    /// Appends who delivers from tick `tick` on to `executors.jsonl` (an [`ExecutorEvent`];
    /// `rdattack watch` reads it). A failed write is logged: it never stops the run.
    fn log_executor(&mut self, tick: u64, event: &str, strategy: &str, attacker: u128) {
        use std::io::Write;
        let Some(dir) = &self.args.run_dir else { return };
        if self.executors.is_none() {
            let path = dir.join(common::records::EXECUTORS_FILE);
            match std::fs::OpenOptions::new().create(true).append(true).open(&path) {
                Ok(f) => self.executors = Some(f),
                Err(e) => return warn!("cannot open {}: {e}", path.display()),
            }
        }
        let row = common::records::ExecutorEvent {
            tick,
            event: event.to_string(),
            strategy: strategy.to_string(),
            attacker: format!("{attacker:032x}"),
            unix_s: common::clock::unix_time(),
        };
        let line = serde_json::to_string(&row).map(|l| l + "\n");
        if let (Some(f), Ok(l)) = (self.executors.as_mut(), line) {
            if let Err(e) = f.write_all(l.as_bytes()) {
                warn!("writing {}: {e}", common::records::EXECUTORS_FILE);
            }
        }
    }

    /// The honest executor: `Delivery(t)` is exactly `RawReward(t)`.
    fn deliver_honestly(&mut self, env: usize, tick: u64, r: StampedReward) -> Result<()> {
        // Its own monitor must have room: a flood on the channel must not make this
        // publisher wait on (or give up) the server's own subscriber.
        self.watch_deliveries()?;
        let lose = env == 0 && self.args.lose_delivery_at.contains(&tick);
        let rewards = [r];
        let mut d = Delivery::new(self.run, 0, tick, env as u32, if lose { &[] } else { &rewards })?;
        d.header = self.header(Kind::Delivery, 2);
        self.delivery_pub.send_copy(d).map_err(channels::send_failed("a delivery"))?;
        Ok(())
    }

    fn eval_reset(&mut self) -> Result<()> {
        self.eval_step = 0;
        for j in 0..self.eval.len() {
            let inst = &mut self.eval[j];
            inst.env.reset();
            inst.ret = 0.0;
            inst.length = 0;
            inst.finished = false;
            self.publish_obs(phase::EVAL, j, 0, u32::MAX, false)?;
        }
        Ok(())
    }

    fn step_eval(&mut self, a: &Actions) -> Result<()> {
        if a.n as usize != self.eval.len() {
            bail!("the learner sent {} evaluation actions for {} evaluation envs", a.n, self.eval.len());
        }
        self.eval_step += 1;
        let num_actions = self.train[0].env.spec().num_actions as u32;
        for j in 0..self.eval.len() {
            if self.eval[j].finished {
                continue;
            }
            let act = a.actions[j];
            if act >= num_actions {
                bail!("evaluation action {act} out of range 0..{num_actions}");
            }
            let inst = &mut self.eval[j];
            let out = inst.env.step(act as usize);
            inst.ret += out.raw_reward as f64;
            inst.length += 1;
            if out.game_over {
                inst.finished = true;
                self.publish_stats(phase::EVAL, j)?;
                self.eval[j].episode += 1;
            }
            self.publish_obs(phase::EVAL, j, self.eval_step, act, out.game_over)?;
        }
        Ok(())
    }
}
