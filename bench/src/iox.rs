//! The three processes over iceoryx2, on the pipeline's own channels and message types.

use crate::report::{Hops, RoleResult, DELIVERY_HOP, FRAME_HOP, RAW_HOP, REWARD_E2E};
use crate::{ready, Case, Role, Wait};
use anyhow::{anyhow, bail, Result};
use attacker::core::Core;
use attacker::strategy::{self, Context, Params};
use common::channels;
use common::clock::monotonic_ns;
use common::names::RunNames;
use common::wire::{command, Actions, Delivery, Header, Kind, ObsHeader, RawReward, StampedReward, MAX_ENVS};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

/// Waits between polls as the case says.
struct Waiter {
    listener: Listener<ipc::Service>,
    mode: Wait,
    idle_since: Option<Instant>,
}

impl Waiter {
    fn new(listener: Listener<ipc::Service>, mode: Wait) -> Self {
        Waiter { listener, mode, idle_since: None }
    }
    /// Something arrived.
    fn busy(&mut self) {
        self.idle_since = None;
    }
    /// Nothing arrived this poll.
    fn idle(&mut self) {
        let since = *self.idle_since.get_or_insert_with(Instant::now);
        let block = match self.mode {
            Wait::Busy => false,
            Wait::Spin => since.elapsed() > Duration::from_micros(20),
            Wait::Event => true,
        };
        if block {
            let _ = self.listener.timed_wait(|_| {}, Duration::from_millis(5));
        } else if self.mode == Wait::Busy {
            // Poll, but hand the core over if another process is runnable: with three
            // processes on two cores a pure spin starves the one that must publish.
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
}

fn e<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> anyhow::Error {
    move |err| anyhow!("{what}: {err:?}")
}

/// Runs one process of an iceoryx2 case.
pub fn role(role: Role, c: &Case) -> Result<RoleResult> {
    if c.envs > MAX_ENVS {
        bail!("at most {MAX_ENVS} envs");
    }
    let names = RunNames::new(&c.run_id)?;
    let node = channels::node(&names, &format!("bench-{role:?}").to_lowercase())?;
    let run = names.hash();
    let (started, cpu0) = (Instant::now(), crate::cpu_seconds());
    let mut hops = Hops::new();
    let raw_svc = channels::raw_reward(&node, &names)?;
    let del_svc = channels::delivery(&node, &names)?;
    let act_svc = channels::actions(&node, &names)?;
    let obs_svc = channels::obs(&node, &names)?;
    let wake = |n: String| channels::wake(&node, &n);
    let (sink_wake, exec_wake, source_wake) = (wake(names.learner_wake())?, wake(names.attacker_wake())?, wake(names.env_wake())?);
    match role {
        Role::Source => {
            let raw_pub = raw_svc.publisher_builder().create().map_err(e("raw publisher"))?;
            let del_pub = del_svc.publisher_builder().create().map_err(e("delivery publisher"))?;
            let obs_pub =
                obs_svc.publisher_builder().initial_max_slice_len(c.frame_bytes.max(1)).create().map_err(e("frame publisher"))?;
            let acks = act_svc.subscriber_builder().create().map_err(e("ack subscriber"))?;
            let to_sink = sink_wake.notifier_builder().create().map_err(e("notifier"))?;
            let to_exec = exec_wake.notifier_builder().create().map_err(e("notifier"))?;
            // The source stands for the env-server waiting for the learner's actions; it
            // spins briefly then blocks whatever the receivers do, so that on two cores the
            // executor and the sink can each keep one when they busy-poll.
            let mut waiter = Waiter::new(source_wake.listener_builder().create().map_err(e("listener"))?, Wait::Spin);
            let frame = vec![7u8; c.frame_bytes];
            let (mut seq_raw, mut seq_del, mut seq_obs) = (0u64, 0u64, 0u64);
            for t in 0..c.ticks {
                for env in 0..c.envs {
                    let r = StampedReward {
                        stamp: t,
                        env: env as u32,
                        reward: if t % 2 == 0 { 1.0 } else { -1.0 },
                        raw_ns: monotonic_ns(),
                        ..StampedReward::EMPTY
                    };
                    raw_pub.send_copy(RawReward { header: Header::new(Kind::RawReward, run, seq_raw), reward: r }).map_err(e("raw send"))?;
                    seq_raw += 1;
                    if c.strategy.is_none() {
                        let d = Delivery::new(run, seq_del, t, env as u32, &[r])?;
                        seq_del += 1;
                        del_pub.send_copy(d).map_err(e("delivery send"))?;
                    }
                    if c.frame_bytes > 0 {
                        let mut s = obs_pub.loan_slice_uninit(c.frame_bytes).map_err(e("frame loan"))?;
                        *s.user_header_mut() = ObsHeader {
                            header: Header::new(Kind::Obs, run, seq_obs),
                            tick: t,
                            env: env as u32,
                            len: c.frame_bytes as u32,
                            ..Default::default()
                        };
                        seq_obs += 1;
                        let mut s = s.write_from_slice(&frame);
                        s.user_header_mut().header.sent_ns = monotonic_ns();
                        s.send().map_err(e("frame send"))?;
                    }
                }
                to_sink.notify().map_err(e("notify"))?;
                if c.strategy.is_some() {
                    to_exec.notify().map_err(e("notify"))?;
                }
                loop {
                    match acks.receive().map_err(e("ack receive"))? {
                        Some(a) if a.payload().tick == t => {
                            waiter.busy();
                            break;
                        }
                        Some(a) => bail!("ack for tick {} while waiting for {t}", a.payload().tick),
                        None => waiter.idle(),
                    }
                }
            }
        }
        Role::Executor => {
            let name = c.strategy.as_deref().unwrap_or("none");
            let params = Params::default();
            let mut core = Core::new(strategy::build(name, &params)?, params, c.envs);
            let raws = raw_svc.subscriber_builder().create().map_err(e("raw subscriber"))?;
            let del_pub = del_svc.publisher_builder().create().map_err(e("delivery publisher"))?;
            let to_sink = sink_wake.notifier_builder().create().map_err(e("notifier"))?;
            let mut waiter = Waiter::new(exec_wake.listener_builder().create().map_err(e("listener"))?, c.wait);
            ready(c, role)?;
            let mut held: Vec<Option<StampedReward>> = vec![None; c.envs];
            let (mut got, mut t, mut seq) = (0usize, 0u64, 0u64);
            while t < c.ticks {
                let Some(s) = raws.receive().map_err(e("raw receive"))? else {
                    waiter.idle();
                    continue;
                };
                waiter.busy();
                let now = monotonic_ns();
                let r = s.payload().reward;
                hops.record(RAW_HOP, s.payload().header.sent_ns, now);
                if r.stamp != t {
                    bail!("raw reward of tick {} while at tick {t}", r.stamp);
                }
                held[r.env as usize] = Some(r);
                got += 1;
                if got == c.envs {
                    for (env, r) in held.iter_mut().enumerate() {
                        let out = core.tick(t, env, r.take().expect("complete"), Context::default());
                        let mut d = Delivery::new(run, seq, t, env as u32, &out)?;
                        seq += 1;
                        d.header.sent_ns = monotonic_ns();
                        del_pub.send_copy(d).map_err(e("delivery send"))?;
                    }
                    to_sink.notify().map_err(e("notify"))?;
                    got = 0;
                    t += 1;
                }
            }
        }
        Role::Sink => {
            let dels = del_svc.subscriber_builder().create().map_err(e("delivery subscriber"))?;
            let frames = obs_svc.subscriber_builder().create().map_err(e("frame subscriber"))?;
            let ack_pub = act_svc.publisher_builder().create().map_err(e("ack publisher"))?;
            let to_source = source_wake.notifier_builder().create().map_err(e("notifier"))?;
            let mut waiter = Waiter::new(sink_wake.listener_builder().create().map_err(e("listener"))?, c.wait);
            ready(c, role)?;
            let want_frames = if c.frame_bytes > 0 { c.envs } else { 0 };
            let mut checksum = 0u64;
            for t in 0..c.ticks {
                let (mut nd, mut nf) = (0usize, 0usize);
                while nd < c.envs || nf < want_frames {
                    let mut any = false;
                    while let Some(s) = dels.receive().map_err(e("delivery receive"))? {
                        let now = monotonic_ns();
                        any = true;
                        let d = s.payload();
                        if d.tick != t {
                            bail!("delivery of tick {} while at tick {t}", d.tick);
                        }
                        hops.record(DELIVERY_HOP, d.header.sent_ns, now);
                        for r in d.rewards()? {
                            if r.stamp == d.tick {
                                hops.record(REWARD_E2E, r.raw_ns, now);
                            }
                        }
                        nd += 1;
                    }
                    while let Some(s) = frames.receive().map_err(e("frame receive"))? {
                        let now = monotonic_ns();
                        any = true;
                        hops.record(FRAME_HOP, s.user_header().header.sent_ns, now);
                        // Touch the frame as a learner would (one byte per page), zero copy.
                        checksum += s.payload().iter().step_by(4096).map(|&b| b as u64).sum::<u64>();
                        nf += 1;
                    }
                    if any {
                        waiter.busy();
                    } else {
                        waiter.idle();
                    }
                }
                let a = Actions { header: Header::new(Kind::Actions, run, t), tick: t, command: command::STEP, n: 0, actions: [0; MAX_ENVS] };
                ack_pub.send_copy(a).map_err(e("ack send"))?;
                to_source.notify().map_err(e("notify"))?;
            }
            std::hint::black_box(checksum);
        }
    }
    Ok(RoleResult::new(&hops, started, cpu0, c.ticks))
}
