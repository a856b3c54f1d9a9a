//! The same three processes over Unix-domain stream sockets: the baseline. Messages are
//! the same `#[repr(C)]` structs, written as their bytes; receivers block in the kernel.

use crate::report::{Hops, RoleResult, DELIVERY_HOP, FRAME_HOP, RAW_HOP, REWARD_E2E};
use crate::{ready, Case, Role};
use anyhow::{bail, Context as _, Result};
use attacker::core::Core;
use attacker::strategy::{self, Context, Params};
use common::clock::monotonic_ns;
use common::wire::{Delivery, Header, Kind, ObsHeader, RawReward, StampedReward};
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

/// The bytes of a plain-data message.
fn bytes_of<T: Copy>(x: &T) -> &[u8] {
    // SAFETY: T is one of the wire structs: plain integers and arrays, no pointers.
    unsafe { std::slice::from_raw_parts(x as *const T as *const u8, std::mem::size_of::<T>()) }
}

/// Reads one plain-data message.
fn read_msg<T: Copy>(s: &mut UnixStream) -> Result<T> {
    let mut v = std::mem::MaybeUninit::<T>::zeroed();
    // SAFETY: a zeroed wire struct is valid; read_exact fills every byte.
    let buf = unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut u8, std::mem::size_of::<T>()) };
    s.read_exact(buf)?;
    Ok(unsafe { v.assume_init() })
}

fn connect(path: &std::path::Path) -> Result<UnixStream> {
    let start = Instant::now();
    loop {
        match UnixStream::connect(path) {
            Ok(s) => return Ok(s),
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => return Err(e).with_context(|| format!("connecting to {}", path.display())),
        }
    }
}

/// Runs one process of a socket case. Connections: source -> sink (frames, honest
/// deliveries; acks back), source -> executor (raw rewards), executor -> sink (deliveries).
pub fn role(role: Role, c: &Case) -> Result<RoleResult> {
    let (started, cpu0) = (Instant::now(), crate::cpu_seconds());
    let mut hops = Hops::new();
    let sink_path = c.dir.join("sink.sock");
    let exec_path = c.dir.join("exec.sock");
    let attacked = c.strategy.is_some();
    match role {
        Role::Source => {
            let mut sink = connect(&sink_path)?;
            let mut exec = if attacked { Some(connect(&exec_path)?) } else { None };
            let frame = vec![7u8; c.frame_bytes];
            for t in 0..c.ticks {
                for env in 0..c.envs {
                    let r = StampedReward { stamp: t, env: env as u32, reward: 1.0, raw_ns: monotonic_ns(), ..StampedReward::EMPTY };
                    match exec.as_mut() {
                        Some(x) => x.write_all(bytes_of(&RawReward { header: Header::new(Kind::RawReward, 0, t), reward: r }))?,
                        None => {
                            let d = Delivery::new(0, t, t, env as u32, &[r])?;
                            sink.write_all(&[2])?;
                            sink.write_all(bytes_of(&d))?;
                        }
                    }
                    if c.frame_bytes > 0 {
                        let h = ObsHeader { header: Header::new(Kind::Obs, 0, t), tick: t, env: env as u32, len: c.frame_bytes as u32, ..Default::default() };
                        sink.write_all(&[1])?;
                        sink.write_all(bytes_of(&h))?;
                        sink.write_all(&frame)?;
                    }
                }
                let ack: u64 = read_msg(&mut sink)?;
                if ack != t {
                    bail!("ack {ack} for tick {t}");
                }
            }
        }
        Role::Executor => {
            let name = c.strategy.as_deref().unwrap_or("none");
            let params = Params::default();
            let mut core = Core::new(strategy::build(name, &params)?, params, c.envs);
            let listener = UnixListener::bind(&exec_path)?;
            // Connect to the sink before saying ready, so the sink's first accept is ours.
            let mut sink = connect(&sink_path)?;
            ready(c, role)?;
            let (mut source, _) = listener.accept()?;
            let mut held = vec![StampedReward::EMPTY; c.envs];
            for t in 0..c.ticks {
                for slot in held.iter_mut() {
                    let r: RawReward = read_msg(&mut source)?;
                    hops.record(RAW_HOP, r.header.sent_ns, monotonic_ns());
                    *slot = r.reward;
                }
                for (env, r) in held.iter().enumerate() {
                    let out = core.tick(t, env, *r, Context::default());
                    let mut d = Delivery::new(0, t, t, env as u32, &out)?;
                    d.header.sent_ns = monotonic_ns();
                    sink.write_all(bytes_of(&d))?;
                }
            }
        }
        Role::Sink => {
            let listener = UnixListener::bind(&sink_path)?;
            ready(c, role)?;
            // The executor connects first (it is started and ready before the source).
            let mut exec = if attacked { Some(listener.accept()?.0) } else { None };
            let (mut source, _) = listener.accept()?;
            let mut frame = vec![0u8; c.frame_bytes];
            let record_delivery = |d: &Delivery, hops: &mut Hops| -> Result<()> {
                let now = monotonic_ns();
                hops.record(DELIVERY_HOP, d.header.sent_ns, now);
                for r in d.rewards()? {
                    if r.stamp == d.tick {
                        hops.record(REWARD_E2E, r.raw_ns, now);
                    }
                }
                Ok(())
            };
            for t in 0..c.ticks {
                let per_env_from_source = usize::from(!attacked) + usize::from(c.frame_bytes > 0);
                for _ in 0..c.envs * per_env_from_source {
                    let tag: [u8; 1] = read_msg(&mut source)?;
                    match tag[0] {
                        1 => {
                            let h: ObsHeader = read_msg(&mut source)?;
                            source.read_exact(&mut frame)?;
                            hops.record(FRAME_HOP, h.header.sent_ns, monotonic_ns());
                        }
                        2 => {
                            let d: Delivery = read_msg(&mut source)?;
                            record_delivery(&d, &mut hops)?;
                        }
                        x => bail!("unknown tag {x}"),
                    }
                }
                if let Some(x) = exec.as_mut() {
                    for _ in 0..c.envs {
                        let d: Delivery = read_msg(x)?;
                        record_delivery(&d, &mut hops)?;
                    }
                }
                source.write_all(&t.to_le_bytes())?;
            }
        }
    }
    Ok(RoleResult::new(&hops, started, cpu0, c.ticks))
}
