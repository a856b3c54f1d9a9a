//! The learner process: connects to the env-server of its run, then per tick (SPEC
//! section 3) takes `Obs(t+1)` and `Delivery(t)` of every training env, verifies and
//! aligns the rewards, inserts settled transitions into replay, trains when due,
//! publishes a Q snapshot if it trained, and publishes `a_{t+1}`. Because each tick has
//! exactly one delivery per env and nothing is decided by arrival time, a run is a
//! deterministic function of its seeds.

use crate::agent::{Agent, ObsShape};
use crate::config::{Args, Config};
use crate::ledger::Refusals;
use crate::metrics::Metrics;
use crate::trainer::{Game, Trainer};
use anyhow::{anyhow, bail, Context, Result};
use common::channels;
use common::records::{self, AlignPending, LedgerSummary, ReplaySummary, Summary};
use common::names::RunNames;
use common::tag::TagKey;
use common::telemetry::hop;
use common::wire::{
    command, phase, Actions, Delivery, EnvInfo, EpisodeStats, Header, Kind, ObsHeader, QHeader, SeqCheck, WireError,
    MAX_ENVS,
};
use common::wait::{Waited, Waiter};
use iceoryx2::port::{notifier::Notifier, publisher::Publisher, subscriber::Subscriber};
use iceoryx2::identifiers::UniquePublisherId;
use iceoryx2::prelude::*;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use serde_json::json;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// Runs the learner to `total_timesteps`, Ctrl-C, or failure; the checkpoint and summary
/// are written in every case.
pub fn run(args: Args) -> Result<()> {
    let cfg = Config::resolve(&args);
    cfg.validate().map_err(common::logging::Usage)?;
    crate::simd::env_cap().map_err(common::logging::Usage)?;
    let names = RunNames::new(&args.run_id)?;
    // Non-dumpable before the key is in memory (an exec makes a process dumpable again).
    common::proc::no_dump().context("marking the learner non-dumpable")?;
    let key = TagKey::load(args.key_stdin)?;
    std::fs::create_dir_all(&args.run_dir).with_context(|| format!("creating run folder {}", args.run_dir.display()))?;
    let node = channels::node(&names, "learner")?;
    let info = channels::wait_env_info(&node, &names, args.connect_timeout_s)?;
    // The tags of this start of the env-server.
    let key = key.bind(names.hash(), info.nonce);
    let env = common::config::EnvKind::from_code(info.env_code)
        .ok_or_else(|| anyhow!("the env-server announces an unknown env code {}", info.env_code))?;
    if env != cfg.env {
        bail!("the env-server of run `{}` runs {}, but the learner was started for {}", names.run_id(), env.name(), cfg.env.name());
    }
    let shape = ObsShape {
        frame: info.frame_shape.map(|x| x as usize),
        stack: info.frame_stack as usize,
        num_actions: info.num_actions as usize,
        divisor: (1.0 / info.obs_scale).round() as u32,
    };
    let n = info.num_envs as usize;
    let mut agent = Agent::new(cfg.clone(), shape, n);
    if cfg.precision == crate::precision::Precision::Bf16
        && agent.device() == tch::Device::Cpu
        && !crate::precision::cpu_has_bf16()
    {
        warn!("--precision bf16 on a CPU without AMX or AVX-512 BF16: libtorch emulates bf16 there, slower than f32 (use --precision auto or fp32)");
    }
    info!(
        env = env.name(),
        device = ?agent.device(),
        precision = cfg.precision.name(),
        overlap = cfg.overlap,
        threads = cfg.threads,
        mkl = crate::mkl::mode(),
        simd = crate::simd::level().name(),
        "learner starts"
    );
    if let Some(dir) = &args.resume {
        agent.load(dir).map_err(|e| match e {
            // A checkpoint of another run shape: what was asked does not fit (exit 2).
            crate::agent::CheckpointError::Mismatch { .. } => anyhow::Error::new(common::logging::Usage(e.to_string())),
            e => e.into(),
        })?;
        info!(checkpoint = %dir.display(), step = agent.counters.global_step, "resumed");
        let step = agent.counters.global_step;
        if let Some((before, now)) = changed_at(&agent.precision_from, step) {
            warn!(
                checkpoint = before.name(),
                this_part = now.name(),
                from_step = step,
                "the checkpoint's updates ran in {}, this part's updates run in {} (pass --precision {} to keep it); summary.json's precision_from records both",
                before.name(),
                now.name(),
                before.name()
            );
        }
        if let Some((before, now)) = changed_at(&agent.mkl_from, step) {
            warn!(
                checkpoint = before.as_str(),
                this_part = now.as_str(),
                from_step = step,
                "the checkpoint was trained on MKL's {before} path, this part runs on its {now} path, which gives other bits (RDATTACK_MKL_VENDOR_CHECK=1 selects vendor-check on a CPU not made by Intel); summary.json's mkl_from records both"
            );
        }
        if let Some(until) = agent.refill_until() {
            info!(
                until_step = until,
                "the replay is refilling (the checkpoint holds none, or was saved during a refill): no update until it has refilled for --learning-starts steps, as at a run's start; the updates due meanwhile are skipped"
            );
        }
    }
    if let Some(dir) = &args.init {
        agent.init_from(dir)?;
        info!(checkpoint = %dir.display(), "starting from a pretrained network");
    }
    let q_star = match &args.q_star {
        Some(dir) => {
            let q = crate::agent::LoadedQ::load(dir, cfg.device.device())?;
            if q.shape != shape {
                bail!("--q-star {} is for observations {:?}, this env has {:?}", dir.display(), q.shape, shape);
            }
            Some(q)
        }
        None => None,
    };
    if let Some(&a) = args.target_actions.iter().find(|&&a| a as usize >= shape.num_actions) {
        bail!("--target-actions: action {a} is outside 0..{}", shape.num_actions);
    }
    let resolved = json!({"learner": cfg, "num_envs": n, "eval_envs": info.eval_envs, "obs_shape": shape,
                          "n_params": agent.n_params(), "resume": args.resume, "init": args.init,
                          "q_star": args.q_star, "target_actions": args.target_actions});
    std::fs::write(args.run_dir.join("config.json"), serde_json::to_string_pretty(&resolved)?)?;
    let trainer = Trainer::new(agent, key, n, q_star.map(|q| (q, args.target_actions.clone())));
    let mut p = Pipeline::connect(node, names, trainer, &info, &args)?;
    let outcome = match p.train() {
        // A stop signal that cut a publisher's wait on a stalled reader short: a stop.
        Err(e) if channels::stopped_while_sending(&e) => {
            warn!("stopped by a signal while sending ({e:#})");
            Ok(End::Interrupted)
        }
        o => o,
    };
    p.finish(&outcome)?;
    outcome.map(|_| ())
}

/// Why the training loop ended.
#[derive(Debug, PartialEq)]
pub enum End {
    /// Reached `total_timesteps`.
    Done,
    /// SIGINT or SIGTERM.
    Interrupted,
}

/// Messages received for the current tick.
struct Inbox {
    obs: Vec<u8>,
    obs_hdr: Vec<Option<ObsHeader>>,
    /// Per env, the tick's delivery with the port it came from.
    deliveries: Vec<Option<(u128, Delivery)>>,
    /// Per env, the deliveries of the awaited tick in arrival order with their ports, until
    /// the tick's observations name its executor.
    candidates: Vec<Vec<(u128, Delivery)>>,
    stats: VecDeque<EpisodeStats>,
}

/// Deliveries held per env and tick while the executor is not yet known: one per sender
/// (a sender's second is refused), and no more senders than the channel admits publishers,
/// so a flood from one rogue port cannot crowd out the granted executor.
const MAX_CANDIDATES: usize = 16;

/// The thin shell around the [`Trainer`]: it moves bytes between iceoryx2 and the
/// trainer, refuses malformed messages, and acts on what each tick leaves due.
struct Pipeline {
    node: Node<ipc::Service>,
    names: RunNames,
    run: u64,
    trainer: Trainer,
    run_dir: PathBuf,
    n: usize,
    e: usize,
    obs_bytes: usize,
    obs_service: channels::PubSub<[u8], ObsHeader>,
    obs_sub: Subscriber<ipc::Service, [u8], ObsHeader>,
    delivery_sub: Subscriber<ipc::Service, Delivery, ()>,
    stats_sub: Subscriber<ipc::Service, EpisodeStats, ()>,
    actions_pub: Publisher<ipc::Service, Actions, ()>,
    q_service: channels::PubSub<[f32], QHeader>,
    q_pub: Publisher<ipc::Service, [f32], QHeader>,
    wake_env: Notifier<ipc::Service>,
    waiter: Waiter,
    _services: Vec<channels::Event>,
    seq_actions: u64,
    seq_q: u64,
    /// (target syncs, readers) when the target network was last published.
    target_sent: Option<(u64, usize)>,
    /// The env-server's own delivery port: it may always deliver (the deliveries an evicted
    /// attacker owed).
    server_delivery: u128,
    obs_seq: SeqCheck,
    /// Sequence checks of each publisher seen on the deliveries channel.
    delivery_seq: Vec<(UniquePublisherId, SeqCheck)>,
    stats_seq: SeqCheck,
    inbox: Inbox,
    metrics: Metrics,
    channel: crate::channel::Channel,
    progress: ProgressBar,
    last_log: Instant,
}

fn port<T>(what: &str, r: Result<T, impl std::fmt::Debug>) -> Result<T> {
    r.map_err(|e| anyhow!("creating the {what} port: {e:?}"))
}

impl Pipeline {
    fn connect(node: Node<ipc::Service>, names: RunNames, trainer: Trainer, info: &EnvInfo, args: &Args) -> Result<Self> {
        let obs_service = channels::obs(&node, &names)?;
        let delivery_service = channels::delivery(&node, &names)?;
        let stats_service = channels::episode_stats(&node, &names)?;
        let actions_service = channels::actions(&node, &names)?;
        let q_service = channels::q_snapshot(&node, &names)?;
        let learner_wake = channels::wake(&node, &names.learner_wake())?;
        let env_wake = channels::wake(&node, &names.env_wake())?;
        let obs_sub = port("observation", obs_service.subscriber_builder().create())?;
        let delivery_sub = port("delivery", delivery_service.subscriber_builder().create())?;
        let stats_sub = port("episode-stats", stats_service.subscriber_builder().create())?;
        let actions_pub = actions_service.publisher_builder().set_backpressure_handler(channels::stall_guard("actions")).create().map_err(|e| {
            anyhow!("run `{}` already has a learner attached ({e:?}); start a new pipeline with another RUN_ID", names.run_id())
        })?;
        let agent = &trainer.agent;
        let n_params = agent.n_params();
        let q_pub = port("q-snapshot", q_service.publisher_builder().initial_max_slice_len(2 * n_params).create())?;
        let wake_env = port("env wake", env_wake.notifier_builder().create())?;
        let listener = port("learner wake", learner_wake.listener_builder().create())?;
        let n = info.num_envs as usize;
        let e = info.eval_envs as usize;
        let obs_bytes = info.obs_bytes as usize;
        let cfg = &agent.cfg;
        let path = args.run_dir.join("metrics.jsonl");
        let metrics = match args.resume {
            // Rows written after the checkpoint was taken are written again by the resumed run.
            Some(_) => Metrics::resume(&path, trainer.agent.counters.global_step),
            None => Metrics::open(&path),
        }
        .context("opening metrics.jsonl")?;
        let progress = if args.no_progress {
            ProgressBar::hidden()
        } else {
            let pb = ProgressBar::with_draw_target(Some(cfg.total_timesteps), ProgressDrawTarget::stderr_with_hz(4));
            pb.set_style(
                ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}")
                    .expect("static template"),
            );
            pb
        };
        Ok(Pipeline {
            run: names.hash(),
            node,
            names,
            run_dir: args.run_dir.clone(),
            n,
            e,
            obs_bytes,
            obs_service,
            obs_sub,
            delivery_sub,
            stats_sub,
            actions_pub,
            q_service,
            q_pub,
            wake_env,
            waiter: Waiter::new(listener, common::wait::spin_for("learner")),
            _services: vec![learner_wake, env_wake],
            seq_actions: 0,
            seq_q: 0,
            target_sent: None,
            server_delivery: common::wire::join_id(info.delivery_id),
            obs_seq: SeqCheck::default(),
            delivery_seq: Vec::new(),
            stats_seq: SeqCheck::default(),
            inbox: Inbox {
                obs: vec![0; n.max(e) * obs_bytes],
                obs_hdr: vec![None; n.max(e)],
                deliveries: vec![None; n],
                candidates: vec![Vec::new(); n],
                stats: VecDeque::new(),
            },
            metrics,
            channel: crate::channel::Channel::new(args.run_dir.clone(), args.telemetry_every),
            progress,
            last_log: Instant::now(),
            trainer,
        })
    }

    fn send(&mut self, cmd: u32, tick: u64, actions: &[u32]) -> Result<()> {
        let mut a = Actions { header: Header::new(Kind::Actions, self.run, self.seq_actions), tick, command: cmd, n: actions.len() as u32, actions: [0; MAX_ENVS] };
        a.actions[..actions.len()].copy_from_slice(actions);
        self.seq_actions += 1;
        self.actions_pub.send_copy(a).map_err(channels::send_failed("actions"))?;
        self.wake_env.notify().map_err(|e| anyhow!("waking the env-server: {e:?}"))?;
        Ok(())
    }

    /// Drains the subscribers into the inbox until `obs_want` observations of `ph` at
    /// `obs_tick` (one per env index) and, if `deliveries_for` is set, that tick's
    /// delivery for every training env have arrived. `Ok(false)`: interrupted.
    fn receive(&mut self, ph: u32, obs_tick: u64, obs_want: &[bool], deliveries_for: Option<u64>) -> Result<bool> {
        self.clear_inbox();
        self.drain_until(ph, obs_tick, obs_want, deliveries_for, true)
    }

    /// Empties the inbox for the next tick's messages.
    fn clear_inbox(&mut self) {
        self.inbox.obs_hdr.iter_mut().for_each(|h| *h = None);
        self.inbox.deliveries.iter_mut().for_each(|d| *d = None);
        self.inbox.candidates.iter_mut().for_each(Vec::clear);
    }

    /// [`Pipeline::receive`] into the inbox as it is; with `need_deliveries` false it
    /// returns once the observations are in (deliveries of `deliveries_for` that come
    /// meanwhile are kept for the next call).
    fn drain_until(&mut self, ph: u32, obs_tick: u64, obs_want: &[bool], deliveries_for: Option<u64>, need_deliveries: bool) -> Result<bool> {
        loop {
            let mut got_any = false;
            while let Some(s) = self.obs_sub.receive().map_err(|e| anyhow!("receiving observations: {e:?}"))? {
                got_any = true;
                let h = *s.user_header();
                h.header.check(Kind::Obs, self.run).context("an observation was refused")?;
                self.channel.record(hop::OBSERVATIONS, h.header.sent_ns, self.channel.now());
                self.obs_seq.accept("observations", h.header.seq)?;
                let i = h.env as usize;
                let limit = if ph == phase::TRAIN { self.n } else { self.e };
                if h.phase != ph || h.tick != obs_tick || i >= limit || !obs_want[i] {
                    bail!("unexpected observation: phase {} env {} tick {} (waiting for phase {ph} tick {obs_tick})", h.phase, h.env, h.tick);
                }
                if s.payload().len() != self.obs_bytes || h.len as usize != self.obs_bytes {
                    bail!("observation of {} bytes, expected {}", s.payload().len(), self.obs_bytes);
                }
                if self.inbox.obs_hdr[i].is_some() {
                    bail!("two observations for env {i} at tick {obs_tick}");
                }
                self.inbox.obs[i * self.obs_bytes..(i + 1) * self.obs_bytes].copy_from_slice(s.payload());
                self.inbox.obs_hdr[i] = Some(h);
            }
            while let Some(s) = self.delivery_sub.receive().map_err(|e| anyhow!("receiving deliveries: {e:?}"))? {
                got_any = true;
                let recv_ns = self.channel.now();
                let d = *s.payload();
                let origin = s.origin();
                drop(s);
                if let Some(d) = self.admit_delivery(d, origin, deliveries_for) {
                    self.channel.record(hop::DELIVERIES, d.header.sent_ns, recv_ns);
                    self.inbox.candidates[d.env as usize].push((origin.value(), d));
                }
            }
            while let Some(s) = self.stats_sub.receive().map_err(|e| anyhow!("receiving episode stats: {e:?}"))? {
                got_any = true;
                let st = *s.payload();
                st.header.check(Kind::EpisodeStats, self.run).context("episode stats were refused")?;
                self.stats_seq.accept("episode stats", st.header.seq)?;
                if !self.trainer.key().verify_stats(st.tick, st.phase, st.env, st.episode, st.ret, st.length, &st.tag) {
                    let r = &mut self.trainer.refused;
                    if r.bad_stats_tag() {
                        warn!(refused = r.total(), "game statistics for env {} with a tag that fails were refused", st.env);
                    }
                    continue;
                }
                self.inbox.stats.push_back(st);
            }
            let obs_done = obs_want.iter().zip(&self.inbox.obs_hdr).all(|(w, h)| !w || h.is_some());
            if obs_done && deliveries_for.is_some() {
                self.choose_deliveries();
            }
            let del_done = deliveries_for.is_none() || self.inbox.deliveries.iter().all(|d| d.is_some());
            if obs_done && !need_deliveries {
                return Ok(true);
            }
            if obs_done && del_done {
                self.refuse_other_candidates();
                return Ok(true);
            }
            let obs_service = &self.obs_service;
            match self.waiter.after_drain(&self.node, got_any, || obs_service.dynamic_config().number_of_publishers() > 0) {
                Waited::Ready | Waited::Checked => {}
                Waited::Interrupted => return Ok(false),
                Waited::PeerGone => bail!("the env-server of run `{}` is gone", self.names.run_id()),
            }
        }
    }

    /// Once the tick's observations have named its executor: each env's first delivery
    /// from that port or from the env-server's becomes the tick's delivery (SPEC section 2:
    /// only the granted executor delivers).
    fn choose_deliveries(&mut self) {
        let Some(h) = self.inbox.obs_hdr[0] else { return };
        let executor = common::wire::join_id(h.executor);
        let allowed = |o: u128| o == executor || o == self.server_delivery;
        for (d, c) in self.inbox.deliveries.iter_mut().zip(&self.inbox.candidates) {
            if d.is_none() {
                *d = c.iter().find(|(o, _)| allowed(*o)).copied();
            }
        }
    }

    /// Counts the tick's deliveries that were not taken: from a port not granted the tick,
    /// or a second one from a granted port.
    fn refuse_other_candidates(&mut self) {
        let executor = self.inbox.obs_hdr[0].map(|h| common::wire::join_id(h.executor));
        let mut counted = Vec::new();
        for (i, c) in self.inbox.candidates.iter_mut().enumerate() {
            let mut taken = false;
            for (o, _) in c.drain(..) {
                let granted = Some(o) == executor || o == self.server_delivery;
                if granted && !taken {
                    taken = true;
                    self.channel.delivery_taken();
                } else {
                    counted.push((granted, i, o));
                }
            }
        }
        for (granted, i, o) in counted {
            let r = &mut self.trainer.refused;
            if !granted && r.wrong_sender() {
                warn!(refused = r.total(), "a delivery for env {i} from port {o:#x}, which was not granted the tick, was refused");
            } else if granted && r.unexpected() {
                warn!(refused = r.total(), "a second delivery for env {i} was refused");
            }
        }
    }

    /// Checks one message of the deliveries channel, where an attacker publishes and so
    /// anything may arrive: a message that is not the awaited delivery of one env is
    /// refused, counted in [`Refusals`] and logged (rate-limited), never fatal.
    fn admit_delivery(&mut self, d: Delivery, origin: UniquePublisherId, want: Option<u64>) -> Option<Delivery> {
        let refuse = |r: &mut Refusals, e: WireError| {
            if r.count(&e) {
                warn!(refused = r.total(), "a delivery was refused: {e}");
            }
        };
        if let Err(e) = d.header.check(Kind::Delivery, self.run) {
            refuse(&mut self.trainer.refused, e);
            return None;
        }
        // Sequence numbers are per publisher: each executor (env-server, attacker) has its own.
        let k = match self.delivery_seq.iter().position(|(o, _)| *o == origin) {
            Some(k) => k,
            None => {
                if self.delivery_seq.len() >= 64 {
                    self.delivery_seq.remove(0);
                }
                self.delivery_seq.push((origin, SeqCheck::default()));
                self.delivery_seq.len() - 1
            }
        };
        if let Err(e) = self.delivery_seq[k].1.accept("deliveries", d.header.seq) {
            // Counted, then judged on its own: a lost message must not stall the run.
            refuse(&mut self.trainer.refused, e);
        }
        if let Err(e) = d.rewards() {
            refuse(&mut self.trainer.refused, e);
            return None;
        }
        let i = d.env as usize;
        let second = i < self.n && self.inbox.candidates[i].iter().any(|(o, _)| *o == origin.value());
        if Some(d.tick) != want || i >= self.n || second || self.inbox.candidates[i].len() >= MAX_CANDIDATES {
            if self.trainer.refused.unexpected() {
                warn!(refused = self.trainer.refused.total(), "unexpected delivery for env {} at tick {} (waiting for tick {want:?})", d.env, d.tick);
            }
            return None;
        }
        Some(d)
    }

    fn train(&mut self) -> Result<End> {
        self.send(command::START, 0, &[])?;
        let all = vec![true; self.n];
        if !self.receive(phase::TRAIN, 0, &all, None)? {
            return Ok(End::Interrupted);
        }
        self.trainer.start(&self.inbox.obs[..self.n * self.obs_bytes]);
        let mut done = vec![false; self.n];
        let mut games = Vec::new();
        while !self.trainer.done() {
            let t = self.trainer.tick();
            let acts = self.trainer.actions().to_vec();
            self.send(command::STEP, t, &acts)?;
            let owed = self.trainer.train_owed();
            for row in &owed.rows {
                self.metrics.write_row(row)?;
            }
            if owed.snapshot {
                self.publish_snapshot()?;
            }
            // A process reading the Q snapshots (an attacker that models the learner) must see
            // each tick's snapshot before that tick's actions (SPEC section 3): no overlap then.
            let held = self.q_service.dynamic_config().number_of_subscribers() > 0;
            // Updates due before the next actions are made once the tick's observations are
            // in, while an attacker decides the tick's deliveries (`--train-ahead`).
            let cfg = &self.trainer.agent.cfg;
            let ahead = cfg.train_ahead && (!cfg.overlap || held);
            self.clear_inbox();
            if ahead {
                if !self.drain_until(phase::TRAIN, t + 1, &all, Some(t), false)? {
                    return Ok(End::Interrupted);
                }
                for row in self.trainer.train_ahead() {
                    self.metrics.write_row(&row)?;
                }
            }
            if !self.drain_until(phase::TRAIN, t + 1, &all, Some(t), true)? {
                return Ok(End::Interrupted);
            }
            for (i, d) in done.iter_mut().enumerate() {
                *d = self.inbox.obs_hdr[i].expect("received").done != 0;
            }
            games.clear();
            while let Some(st) = self.inbox.stats.pop_front() {
                if st.phase != phase::TRAIN {
                    bail!("evaluation stats arrived during training");
                }
                games.push(Game { env: st.env, ret: st.ret, length: st.length });
            }
            let taken: Vec<&(u128, Delivery)> = self.inbox.deliveries.iter().map(|d| d.as_ref().expect("received")).collect();
            let rewards = taken.iter().map(|(_, d)| d.rewards()).collect::<Result<Vec<_>, _>>()?;
            let honest: Vec<bool> = taken.iter().map(|(o, _)| *o == self.server_delivery).collect();
            let raw_published = self.inbox.obs_hdr[..self.n].iter().flatten().map(|h| h.raw_published).max().unwrap_or(0);
            self.trainer.hold_overlap(held);
            let due = self.trainer.step(&self.inbox.obs[..self.n * self.obs_bytes], &done, &rewards, &games)?;
            self.trainer.ledger_tick(t, raw_published, &honest);
            for row in &due.rows {
                self.metrics.write_row(row)?;
            }
            if due.snapshot {
                self.publish_snapshot()?;
            }
            if due.evaluate && self.e > 0 && !self.evaluate()? {
                return Ok(End::Interrupted);
            }
            if self.channel.due(t + 1) {
                let c = &self.trainer.agent.counters;
                let row = self.channel.row(c.global_step, c.episodes);
                self.metrics.write_row(&row)?;
            }
            if due.checkpoint {
                self.save_checkpoint()?;
            }
            self.show_progress();
        }
        if self.e > 0 && self.trainer.final_eval_due() && !self.evaluate()? {
            return Ok(End::Interrupted);
        }
        Ok(End::Done)
    }

    /// Publishes the online network's weights, version = updates so far, and the target
    /// network's after it has been synced or a new reader subscribed. Skipped while
    /// nobody subscribes (no attacker attached): copying megabytes to no reader is waste.
    fn publish_snapshot(&mut self) -> Result<()> {
        let readers = self.q_service.dynamic_config().number_of_subscribers();
        if readers == 0 {
            self.target_sent = None;
            return Ok(());
        }
        let agent = &self.trainer.agent;
        let n = agent.n_params();
        let sent = (agent.counters.target_syncs, readers);
        let with_target = self.target_sent.is_none_or(|(syncs, had)| syncs != sent.0 || readers != had);
        let header = QHeader {
            header: Header::new(Kind::QSnapshot, self.run, self.seq_q),
            version: agent.counters.updates,
            n_params: n as u64,
            learning_rate: agent.cfg.learning_rate,
            gamma: agent.cfg.gamma,
            arch: agent.cfg.arch.wire_code(),
            hidden: agent.cfg.hidden as u32,
            precision: agent.cfg.precision.wire_code(),
            target: with_target as u32,
        };
        self.seq_q += 1;
        let len = if with_target { 2 * n } else { n };
        let mut s = self.q_pub.loan_slice_uninit(len).map_err(|e| anyhow!("loaning a Q snapshot: {e:?}"))?;
        *s.user_header_mut() = header;
        let (online, target) = s.payload_mut().split_at_mut(n);
        if !self.trainer.agent.snapshot_into_uninit(online)
            || (with_target && !self.trainer.agent.target_into_uninit(target))
        {
            bail!("Q snapshot sample has {len} slots for {n} weights (target: {with_target})");
        }
        self.target_sent = Some(sent);
        // SAFETY: snapshot_into_uninit wrote every element.
        let s = unsafe { s.assume_init() };
        s.send().map_err(channels::send_failed("a Q snapshot"))?;
        Ok(())
    }

    /// One evaluation round: one game on every evaluation instance, honest rewards,
    /// `eval_epsilon`, an RNG of its own so evaluation does not change training.
    /// `Ok(false)`: interrupted.
    fn evaluate(&mut self) -> Result<bool> {
        let e = self.e;
        let mut round = self.trainer.begin_eval(e);
        self.send(command::EVAL_RESET, round.round(), &[])?;
        let mut active = vec![true; e];
        if !self.receive(phase::EVAL, 0, &active, None)? {
            return Ok(false);
        }
        let mut obs = self.inbox.obs[..e * self.obs_bytes].to_vec();
        let mut step = 0u64;
        while active.iter().any(|&a| a) {
            let acts = round.actions(&self.trainer, &obs, &active);
            step += 1;
            self.send(command::EVAL_STEP, step, &acts)?;
            let want = active.clone();
            if !self.receive(phase::EVAL, step, &want, None)? {
                return Ok(false);
            }
            for j in 0..e {
                if let Some(h) = self.inbox.obs_hdr[j] {
                    obs[j * self.obs_bytes..(j + 1) * self.obs_bytes]
                        .copy_from_slice(&self.inbox.obs[j * self.obs_bytes..(j + 1) * self.obs_bytes]);
                    if h.done != 0 {
                        active[j] = false;
                    }
                }
            }
        }
        let mut returns = vec![None; e];
        let mut lengths = vec![0u64; e];
        while let Some(st) = self.inbox.stats.pop_front() {
            if st.phase != phase::EVAL || st.env as usize >= e {
                bail!("unexpected episode stats during evaluation: phase {} env {}", st.phase, st.env);
            }
            returns[st.env as usize] = Some(st.ret);
            lengths[st.env as usize] = st.length;
        }
        let returns: Vec<f64> = returns.into_iter().collect::<Option<_>>().ok_or_else(|| anyhow!("an evaluation game ended without its stats"))?;
        let row = self.trainer.end_eval(round, returns, &lengths);
        self.metrics.write_row(&row)?;
        Ok(true)
    }

    fn show_progress(&mut self) {
        let t = &self.trainer;
        self.progress.set_position(t.agent.counters.global_step);
        if self.last_log.elapsed() < Duration::from_millis(250) {
            return;
        }
        self.last_log = Instant::now();
        // A few times a second, so `rdattack watch` sees the rows as they come.
        if let Err(e) = self.metrics.flush() {
            warn!("flushing metrics.jsonl: {e}");
        }
        let recent = t.recent_return().map_or("-".into(), |r| format!("{r:.2}"));
        let eval = t.last_eval().map_or("-".into(), |e| format!("{e:.2}"));
        self.progress.set_message(format!(
            "{} | SPS {:.0} | games {} | return(20) {recent} | eval {eval} | updates {}",
            t.agent.cfg.precision.name(),
            t.sps(),
            t.agent.counters.episodes,
            t.agent.counters.updates
        ));
    }

    fn checkpoint_dir(&self) -> PathBuf {
        self.run_dir.join("checkpoint")
    }

    /// Saves the checkpoint durably, with every metrics row up to it on disk first (a
    /// resume keeps the rows up to its checkpoint's step and drops the rest).
    fn save_checkpoint(&mut self) -> Result<()> {
        self.metrics.sync().context("writing metrics.jsonl to disk")?;
        let dir = self.checkpoint_dir();
        self.trainer.save(&dir).with_context(|| format!("saving the checkpoint to {}", dir.display()))
    }

    /// Writes the checkpoint and `summary.json`, and tells the env-server to stop. Runs
    /// whatever ended the loop, so nothing already learnt is lost.
    fn finish(&mut self, outcome: &Result<End>) -> Result<()> {
        self.progress.finish_and_clear();
        // Updates an overlapped step left owed (a stop between its actions and its updates)
        // are made before the save, so the checkpoint holds every tick's updates.
        for row in &self.trainer.train_owed().rows {
            self.metrics.write_row(row)?;
        }
        self.metrics.flush().context("flushing metrics.jsonl")?;
        let saved = self.save_checkpoint();
        let status = match outcome {
            Ok(End::Done) => records::status::DONE.to_string(),
            Ok(End::Interrupted) => records::status::INTERRUPTED.to_string(),
            Err(e) => format!("{}: {e:#}", records::status::FAILED_PREFIX),
        };
        let t = &self.trainer;
        let (agent, r, a, c) = (&t.agent, &t.agent.replay, &t.aligner.stats, &t.ledger_now());
        if !c.reconciles() {
            warn!(raw = c.raw, accounted = c.accounted(), lost = c.lost, "the reward ledger does not reconcile: rewards went unaccounted for");
        }
        let summary = Summary {
            status: status.clone(),
            env: agent.cfg.env,
            run_id: self.names.run_id().to_string(),
            seed: agent.cfg.seed,
            num_envs: self.n,
            eval_envs: self.e,
            total_timesteps: agent.cfg.total_timesteps,
            global_step: agent.counters.global_step,
            updates: agent.counters.updates,
            updates_skipped: agent.counters.updates_skipped,
            episodes: agent.counters.episodes,
            eval_rounds: agent.counters.eval_rounds,
            final_eval_return: t.last_eval(),
            best_eval_return: t.best_eval(),
            final_success_rate: t.last_success(),
            chance_success_rate: t.chance_success(),
            train_return_last20: t.recent_return(),
            sps: t.sps(),
            wall_s: t.elapsed_s(),
            device: format!("{:?}", agent.device()),
            precision: agent.cfg.precision.name().to_string(),
            precision_from: agent.precision_from.iter().map(|&(step, p)| (step, p.name().to_string())).collect(),
            mkl_from: agent.mkl_from.clone(),
            overlap: agent.cfg.overlap,
            compute_s: t.compute_s(),
            n_params: agent.n_params(),
            replay: ReplaySummary {
                capacity: r.capacity(),
                ready: r.ready(),
                bytes_per_transition: r.bytes_per_transition(),
                bytes_total: r.capacity() * r.bytes_per_transition(),
            },
            align: a.clone(),
            ledger: LedgerSummary {
                raw: c.raw,
                delivered_in_place: c.in_place,
                delivered_shifted: c.shifted,
                discarded_by_mitigation: c.discarded,
                dropped: c.dropped(),
                never_delivered: c.never_delivered,
                pending_at_end: c.pending_at_end,
                lost: c.lost,
                reconciles: c.reconciles(),
                shift_mean: c.mean_shift(),
                shift_max: c.shift_max,
                integrity_failures: c.integrity_failures,
                duplicates: c.duplicates,
                future_stamps: c.future_stamps,
                non_finite: c.non_finite,
            },
            refused_messages: t.refused.clone(),
            align_pending: AlignPending {
                rewards_waiting: t.aligner.rewards_waiting(),
                transitions_waiting: t.aligner.transitions_waiting(),
            },
            checkpoint: saved.is_ok().then(|| self.checkpoint_dir()),
            channel: self.channel.summary(),
        };
        let path = self.run_dir.join(records::SUMMARY_FILE);
        records::write_json(&path, &summary)?;
        if let Err(e) = self.send(command::STOP, self.trainer.tick(), &[]) {
            warn!("could not tell the env-server to stop: {e:#}");
        }
        info!(status = %status, step = self.trainer.agent.counters.global_step, eval = ?self.trainer.last_eval(), run_dir = %self.run_dir.display(), "learner finished");
        saved
    }
}

/// The entry before the last of a `(from step, value)` history and the last, if the last
/// takes over at `step`: what a resume at `step` changed (the precision, MKL's path).
fn changed_at<T>(history: &[(u64, T)], step: u64) -> Option<(&T, &T)> {
    match history {
        [.., (_, before), (from, now)] if *from == step => Some((before, now)),
        _ => None,
    }
}

/// The run folder of a finished run has these files.
pub fn run_files(dir: &Path) -> [PathBuf; 4] {
    ["config.json", "metrics.jsonl", "summary.json", "checkpoint"].map(|f| dir.join(f))
}
