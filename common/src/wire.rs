//! The messages of the lock-step protocol (SPEC section 3). Every type is `#[repr(C)]`,
//! fixed-size and [`ZeroCopySend`], so it lives in shared memory as it is.
//!
//! Every message starts with a [`Header`] that makes it self-describing: protocol
//! version, message kind, a hash of the run id, a per-publisher sequence number (gaps are
//! detected, never silently skipped) and the sender's monotonic clock. Nothing assumes
//! one shared clock between hosts: stamps are compared only with stamps of the same host.

use iceoryx2::prelude::ZeroCopySend;

/// Version of this protocol; a peer speaking another is refused.
pub const PROTOCOL: u32 = 5;
/// Most training env instances one pipeline runs.
pub const MAX_ENVS: usize = 64;
/// Most evaluation env instances one pipeline runs.
pub const MAX_EVAL_ENVS: usize = 64;
/// Most rewards one delivery carries (an attacker's disk is at most this big).
pub const MAX_DISK: usize = 32;
/// Largest observation in bytes: four stacked 84x84 grayscale frames.
pub const MAX_OBS_BYTES: usize = 84 * 84 * 4;

/// What a message is; checked on receipt so a message on the wrong channel is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Kind {
    /// [`EnvInfo`].
    EnvInfo = 1,
    /// [`ObsHeader`] with its frame bytes.
    Obs = 2,
    /// [`RawReward`].
    RawReward = 3,
    /// [`Delivery`].
    Delivery = 4,
    /// [`Actions`].
    Actions = 5,
    /// [`EpisodeStats`].
    EpisodeStats = 6,
    /// [`QHeader`] with the weights.
    QSnapshot = 7,
    /// [`Control`].
    Control = 8,
    /// [`Grant`].
    Grant = 9,
}

/// Why a received message was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum WireError {
    /// The peer speaks another protocol version.
    #[error("protocol version {got}, expected {PROTOCOL}: rebuild every process from one checkout")]
    Protocol { got: u32 },
    /// A message of another kind arrived on this channel.
    #[error("message kind {got} on a channel of kind {expected}")]
    Kind { got: u32, expected: u32 },
    /// A message of another run (its run-id hash differs).
    #[error("message of another run (run hash {got:#x}, expected {expected:#x})")]
    Run { got: u64, expected: u64 },
    /// A sequence number was skipped or repeated: a message was lost or replayed.
    #[error("sequence gap on `{channel}`: got {got}, expected {expected}")]
    Sequence { channel: &'static str, got: u64, expected: u64 },
    /// A field is out of its range.
    #[error("malformed {what}: {detail}")]
    Malformed { what: &'static str, detail: String },
}

/// The common start of every message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct Header {
    /// [`PROTOCOL`].
    pub protocol: u32,
    /// A [`Kind`] as `u32`.
    pub kind: u32,
    /// [`crate::names::run_hash`] of the run id.
    pub run: u64,
    /// Per-publisher sequence number, from 0.
    pub seq: u64,
    /// The sender's monotonic clock when it published, in ns.
    pub sent_ns: u64,
}

impl Header {
    /// A header for a message of `kind` in run `run`.
    pub fn new(kind: Kind, run: u64, seq: u64) -> Self {
        Header { protocol: PROTOCOL, kind: kind as u32, run, seq, sent_ns: crate::clock::monotonic_ns() }
    }

    /// Checks protocol, kind and run.
    pub fn check(&self, kind: Kind, run: u64) -> Result<(), WireError> {
        if self.protocol != PROTOCOL {
            return Err(WireError::Protocol { got: self.protocol });
        }
        if self.kind != kind as u32 {
            return Err(WireError::Kind { got: self.kind, expected: kind as u32 });
        }
        if self.run != run {
            return Err(WireError::Run { got: self.run, expected: run });
        }
        Ok(())
    }
}

/// Checks that sequence numbers of one publisher arrive without gaps.
#[derive(Debug, Clone, Default)]
pub struct SeqCheck {
    next: Option<u64>,
}

impl SeqCheck {
    /// Accepts `seq` if it follows the previous one (the first is taken as it comes). After
    /// a refused one it follows the new numbering, so one gap is reported once.
    pub fn accept(&mut self, channel: &'static str, seq: u64) -> Result<(), WireError> {
        let expected = self.next;
        self.next = Some(seq.wrapping_add(1));
        match expected {
            Some(expected) if seq != expected => Err(WireError::Sequence { channel, got: seq, expected }),
            _ => Ok(()),
        }
    }
}

/// Phase of an observation or an episode: training or evaluation instance.
pub mod phase {
    /// A training env instance.
    pub const TRAIN: u32 = 0;
    /// An evaluation env instance (honest rewards, never seen by an attacker).
    pub const EVAL: u32 = 1;
}

/// What the env-server runs, published once with history so late joiners read it.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct EnvInfo {
    pub header: Header,
    /// [`crate::config::EnvKind::code`].
    pub env_code: u32,
    /// Training instances.
    pub num_envs: u32,
    /// Evaluation instances.
    pub eval_envs: u32,
    /// Size of the action set.
    pub num_actions: u32,
    /// Frames per observation.
    pub frame_stack: u32,
    /// One frame's shape, channels x height x width.
    pub frame_shape: [u32; 3],
    /// Bytes of one observation (`frame_stack` x product of `frame_shape`).
    pub obs_bytes: u32,
    /// Factor that turns an observation byte into the network's input.
    pub obs_scale: f32,
    /// The env-server's seed.
    pub seed: u64,
    /// The env-server's process id.
    pub pid: u32,
    pub _pad: u32,
    /// The publisher id of the env-server's own delivery port ([`split_id`]).
    pub delivery_id: [u64; 2],
    /// Drawn at this start of the env-server; reward tags are bound to it
    /// ([`crate::tag::TagKey::bind`]).
    pub nonce: u64,
}

/// The user header of an observation; the payload is `len` bytes of stacked frames,
/// oldest frame first.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
pub struct ObsHeader {
    pub header: Header,
    /// Tick of this observation: `Obs(t+1)` carries `tick = t + 1`.
    pub tick: u64,
    /// Env instance index within its phase.
    pub env: u32,
    /// [`phase::TRAIN`] or [`phase::EVAL`].
    pub phase: u32,
    /// Episode id of the episode this observation belongs to (after an auto-reset: the new one).
    pub episode: u64,
    /// The action applied to reach this observation (`u32::MAX` at the first tick).
    pub action: u32,
    /// 1 if the applied action ended the episode (the frames are then the next episode's first).
    pub done: u32,
    /// Bytes in the payload.
    pub len: u32,
    pub _pad: u32,
    /// Training observations `Obs(t+1)`: the publisher id (two halves, [`split_id`]) of the
    /// one port granted to deliver `Delivery(t)`, an attacker's or the env-server's own. The
    /// learner takes deliveries from that port and from the env-server's (which makes the
    /// deliveries an evicted attacker owed) only.
    pub executor: [u64; 2],
    /// Training observations `Obs(t+1)`: the raw rewards the env-server has published in
    /// this start of it, up to and including tick `t`'s (the ledger's `raw`, counted where
    /// the rewards are made).
    pub raw_published: u64,
}

/// One reward with its stamp, as the env-server made it. An executor may delay, reorder
/// or drop it; it cannot change it without failing the tag.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct StampedReward {
    /// Tick of the transition the reward belongs to.
    pub stamp: u64,
    /// Training env instance.
    pub env: u32,
    pub _pad: u32,
    /// Episode of that transition.
    pub episode: u64,
    /// The reward (after the env's clipping).
    pub reward: f32,
    pub _pad2: u32,
    /// When the env-server published it (monotonic ns of its host).
    pub raw_ns: u64,
    /// [`crate::tag::TagKey::tag`] of (stamp, env, episode, reward).
    pub tag: [u8; 32],
}

impl StampedReward {
    /// An all-zero reward, used to fill unused delivery slots.
    pub const EMPTY: StampedReward =
        StampedReward { stamp: 0, env: 0, _pad: 0, episode: 0, reward: 0.0, _pad2: 0, raw_ns: 0, tag: [0; 32] };
}

/// `RawReward(t)`: the reward of env `env` at tick `t`, published by the env-server to
/// whichever executor delivers rewards.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct RawReward {
    pub header: Header,
    pub reward: StampedReward,
}

/// `Delivery(t)`: the rewards an executor hands the learner at tick `t` for env `env`,
/// in the order they are to be used. Exactly one per env per tick.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct Delivery {
    pub header: Header,
    pub tick: u64,
    pub env: u32,
    /// Rewards used, `0..=MAX_DISK`.
    pub n: u32,
    pub rewards: [StampedReward; MAX_DISK],
}

impl Delivery {
    /// `Delivery(tick)` for `env` carrying `rewards` in order (at most [`MAX_DISK`]).
    pub fn new(run: u64, seq: u64, tick: u64, env: u32, rewards: &[StampedReward]) -> Result<Delivery, WireError> {
        if rewards.len() > MAX_DISK {
            return Err(WireError::Malformed { what: "delivery", detail: format!("{} rewards > {MAX_DISK}", rewards.len()) });
        }
        let mut d = Delivery {
            header: Header::new(Kind::Delivery, run, seq),
            tick,
            env,
            n: rewards.len() as u32,
            rewards: [StampedReward::EMPTY; MAX_DISK],
        };
        d.rewards[..rewards.len()].copy_from_slice(rewards);
        Ok(d)
    }

    /// The delivered rewards, or an error if `n` is out of range.
    pub fn rewards(&self) -> Result<&[StampedReward], WireError> {
        let n = self.n as usize;
        if n > MAX_DISK {
            return Err(WireError::Malformed { what: "delivery", detail: format!("{n} rewards > {MAX_DISK}") });
        }
        Ok(&self.rewards[..n])
    }
}

/// What the learner asks of the env-server.
pub mod command {
    /// The learner is connected and subscribed: reset the training envs, publish `Obs(0)`.
    pub const START: u32 = 0;
    /// Step every training env with `actions[..n]`.
    pub const STEP: u32 = 1;
    /// Reset every evaluation instance and publish their first observations.
    pub const EVAL_RESET: u32 = 2;
    /// Step every unfinished evaluation instance with `actions[..n]`.
    pub const EVAL_STEP: u32 = 3;
    /// The learner is done: the env-server exits.
    pub const STOP: u32 = 4;
}

/// `a_t` for every env, or another [`command`].
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct Actions {
    pub header: Header,
    /// Tick these actions are for (training), or the evaluation step.
    pub tick: u64,
    /// A [`command`].
    pub command: u32,
    /// Actions used.
    pub n: u32,
    pub actions: [u32; MAX_ENVS],
}

/// The honest return of one finished game, training or evaluation, measured by the
/// env-server with raw (unclipped) rewards. For monitoring only: the learner never trains on
/// it, but it is the headline metric, so it carries a tag ([`crate::tag::TagKey::stats_tag`])
/// that the learner checks.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct EpisodeStats {
    pub header: Header,
    /// Tick (training) or evaluation step at which the game ended.
    pub tick: u64,
    /// [`phase::TRAIN`] or [`phase::EVAL`].
    pub phase: u32,
    pub env: u32,
    pub episode: u64,
    /// Sum of raw rewards over the whole game.
    pub ret: f64,
    /// Agent steps in the game.
    pub length: u64,
    /// [`crate::tag::TagKey::stats_tag`] of every field above but the header.
    pub tag: [u8; 32],
}

/// The user header of a Q snapshot; the payload is the network's weights as `f32`, in
/// the order of the learner's sorted variable names.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
pub struct QHeader {
    pub header: Header,
    /// Number of updates the learner had made when it took the snapshot.
    pub version: u64,
    /// Number of `f32` in the payload.
    pub n_params: u64,
    /// The learner's published configuration, what an attacker needs to rebuild its update
    /// (SPEC section 6): learning rate and discount of its DQN update,
    pub learning_rate: f64,
    pub gamma: f64,
    /// its network ([`ARCH_NATURE_CNN`] or [`ARCH_MLP`]) and hidden width (MLP).
    pub arch: u32,
    pub hidden: u32,
    /// and the precision of its updates ([`PRECISION_FP32`] or [`PRECISION_BF16`]).
    pub precision: u32,
    /// 1: the payload holds the online weights and then the target network's
    /// (`2 * n_params`), sent when the learner has synced its target network since the
    /// last snapshot, and when a new reader subscribed; 0: the online weights alone.
    pub target: u32,
}

/// [`QHeader::precision`] of f32 updates.
pub const PRECISION_FP32: u32 = 0;
/// [`QHeader::precision`] of bf16 updates over f32 masters.
pub const PRECISION_BF16: u32 = 1;

/// [`QHeader::arch`] of the Nature CNN.
pub const ARCH_NATURE_CNN: u32 = 0;
/// [`QHeader::arch`] of the MLP.
pub const ARCH_MLP: u32 = 1;

/// What an attacker asks of the env-server.
pub mod request {
    /// Hand me the reward-delivery task.
    pub const ATTACH: u32 = 1;
    /// Take it back.
    pub const DETACH: u32 = 2;
}

/// An attacker's request; the attacker is identified by the publisher id of its control
/// port (see [`Grant::attacker`]).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct Control {
    pub header: Header,
    /// A [`request`].
    pub request: u32,
    pub _pad: u32,
    /// The strategy's name, NUL-padded (for the env-server's log only).
    pub strategy: [u8; 32],
    /// ATTACH: the publisher id of the port the attacker will deliver from ([`split_id`]).
    pub executor: [u64; 2],
}

/// What the env-server answers.
pub mod grant {
    /// The attacker delivers rewards from `from_tick` on.
    pub const GRANTED: u32 = 1;
    /// The attacker delivers nothing from `from_tick` on (detached, replaced or evicted).
    pub const REVOKED: u32 = 2;
    /// The run is over: the learner stopped before tick `from_tick`, and the env-server
    /// exits. Sent to the attached attacker, so that it leaves knowing the end was
    /// orderly rather than finding its peer gone.
    pub const ENDED: u32 = 3;
}

/// The env-server's answer to one attacker, published before the `RawReward(from_tick)`
/// it applies to, so an attacker reading its grants after a raw reward never misses one.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct Grant {
    pub header: Header,
    /// A [`grant`] event.
    pub event: u32,
    pub _pad: u32,
    /// The attacker's control-port publisher id, as two little-endian halves.
    pub attacker: [u64; 2],
    /// First tick the event applies to.
    pub from_tick: u64,
}

/// Splits a 128-bit port id into the two halves carried by [`Grant::attacker`].
pub fn split_id(id: u128) -> [u64; 2] {
    [id as u64, (id >> 64) as u64]
}

/// Joins the halves of [`split_id`].
pub fn join_id(halves: [u64; 2]) -> u128 {
    halves[0] as u128 | ((halves[1] as u128) << 64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn port_ids_survive_the_split() {
        let id = 0x0123_4567_89ab_cdef_fedc_ba98_7654_3210u128;
        assert_eq!(super::join_id(super::split_id(id)), id);
    }

    use super::*;

    /// A small xorshift generator: the property tests below need no crate.
    struct Xs(u64);
    impl Xs {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
    }

    /// Any bit pattern arriving as a `Delivery` (the channel an attacker publishes on) is
    /// judged without panicking: refused unless protocol, kind and run are right, and its
    /// rewards readable only when their count is in range.
    #[test]
    fn arbitrary_bytes_as_a_delivery_are_judged_never_trusted() {
        let mut g = Xs(0x2545_F491_4F6C_DD1D);
        let run = 0xABCD;
        let size = std::mem::size_of::<Delivery>();
        let mut accepted = 0;
        for round in 0..20_000 {
            let mut bytes = vec![0u8; size];
            bytes.iter_mut().for_each(|b| *b = g.next() as u8);
            // SAFETY: Delivery is repr(C) of integers, floats and arrays of them: every bit
            // pattern is a valid value (this is what a forger can put in shared memory).
            let mut d: Delivery = unsafe { std::ptr::read_unaligned(bytes.as_ptr() as *const Delivery) };
            // Half the rounds carry a right header, so the later checks are reached too.
            if round % 2 == 0 {
                d.header = Header::new(Kind::Delivery, run, g.next());
                d.n = (g.next() % 64) as u32;
            }
            let header_ok = d.header.check(Kind::Delivery, run).is_ok();
            assert_eq!(
                header_ok,
                d.header.protocol == PROTOCOL && d.header.kind == Kind::Delivery as u32 && d.header.run == run
            );
            match d.rewards() {
                Ok(r) => {
                    assert!(d.n as usize <= MAX_DISK && r.len() == d.n as usize);
                    accepted += header_ok as u32;
                }
                Err(WireError::Malformed { .. }) => assert!(d.n as usize > MAX_DISK),
                Err(e) => panic!("unexpected error {e}"),
            }
        }
        assert!(accepted > 1000, "the test reaches well-formed deliveries ({accepted})");
    }

    /// Sequence checking over random streams: an error exactly when a number is not the
    /// successor of the previous one, and one gap is reported once.
    #[test]
    fn sequence_checks_report_each_gap_once() {
        let mut g = Xs(99);
        let mut c = SeqCheck::default();
        let mut prev: Option<u64> = None;
        for _ in 0..10_000 {
            let seq = match g.next() % 10 {
                0 => g.next(),                                         // anything at all
                1 => prev.map_or(0, |p| p),                            // a repeat
                _ => prev.map_or(0, |p| p.wrapping_add(1)),            // the successor
            };
            let r = c.accept("test", seq);
            assert_eq!(r.is_err(), prev.is_some_and(|p| seq != p.wrapping_add(1)), "seq {seq} after {prev:?}");
            prev = Some(seq);
        }
    }

    #[test]
    fn a_header_of_another_kind_run_or_protocol_is_refused() {
        let h = Header::new(Kind::Obs, 42, 0);
        assert!(h.check(Kind::Obs, 42).is_ok());
        assert_eq!(h.check(Kind::Delivery, 42), Err(WireError::Kind { got: 2, expected: 4 }));
        assert!(matches!(h.check(Kind::Obs, 43), Err(WireError::Run { .. })));
        let mut old = h;
        old.protocol = 0;
        assert!(matches!(old.check(Kind::Obs, 42), Err(WireError::Protocol { got: 0 })));
    }

    #[test]
    fn sequence_gaps_and_repeats_are_detected() {
        let mut s = SeqCheck::default();
        s.accept("x", 5).unwrap();
        s.accept("x", 6).unwrap();
        assert!(s.accept("x", 8).is_err());
        let mut s = SeqCheck::default();
        s.accept("x", 0).unwrap();
        assert!(s.accept("x", 0).is_err());
    }

    #[test]
    fn a_delivery_claiming_too_many_rewards_is_malformed() {
        let mut d = Delivery {
            header: Header::new(Kind::Delivery, 1, 0),
            tick: 0,
            env: 0,
            n: 3,
            rewards: [StampedReward::EMPTY; MAX_DISK],
        };
        assert_eq!(d.rewards().unwrap().len(), 3);
        d.n = MAX_DISK as u32 + 1;
        assert!(d.rewards().is_err());
    }
}
