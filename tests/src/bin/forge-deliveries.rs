//! A hostile publisher for the fault tests: joins a running pipeline's deliveries channel
//! (where an attacker publishes) and sends, round after round, every kind of message the
//! learner must refuse without stopping: another protocol, another message kind, another
//! run, a malformed reward count, a repeated sequence number, another tick, an env index
//! out of range, and an awaited-looking delivery whose rewards are NaN, infinite or carry
//! a forged tag. Prints what it sent as JSON.
//!
//! `--stall`: instead, a reader that subscribes to every public channel of the run and never
//! reads, for `--seconds`.
//!
//! `--flood-detach N`: instead, an executor that attaches, and once granted floods the
//! deliveries channel with `N` well-formed, empty deliveries of its first tick; asks to
//! detach; delivers nothing but empty deliveries until it is revoked; then stays subscribed
//! to the raw rewards and grants for `--seconds` without reading another message.
//!
//! `--attach-foreign`: instead, an ATTACH that names the env-server's own delivery port as
//! the one it will deliver from; prints whether it was granted within `--seconds`.
//!
//! `--race`: instead, a rogue executor that was never granted delivery: it reads the
//! learner's actions and, as soon as `STEP t` appears, publishes a well-formed, empty
//! `Delivery(t)` for every env, ahead of the honest executor.

use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use common::channels;
use common::names::RunNames;
use common::wire::{Delivery, Kind, StampedReward};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let (mut run_id, mut seconds, mut interval_ms, mut race, mut stall) = (None, 3.0f64, 2u64, false, false);
    let mut flood: Option<u64> = None;
    let mut foreign = false;
    while let Some(a) = args.next() {
        let mut v = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--run-id" => run_id = Some(v()?),
            "--seconds" => seconds = v()?.parse()?,
            "--interval-ms" => interval_ms = v()?.parse()?,
            "--race" => race = true,
            "--stall" => stall = true,
            "--flood-detach" => flood = Some(v()?.parse()?),
            "--attach-foreign" => foreign = true,
            _ => anyhow::bail!("unknown flag {a}: --run-id ID [--seconds S] [--interval-ms MS]"),
        }
    }
    let names = RunNames::new(&run_id.context("--run-id is required")?)?;
    let node = channels::node(&names, "forger")?;
    let info = channels::wait_env_info(&node, &names, 30.0)?;
    let publisher = channels::delivery(&node, &names)?
        .publisher_builder()
        .create()
        .map_err(|e| anyhow!("creating the delivery port: {e:?}"))?;
    let raw = channels::raw_reward(&node, &names)?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("creating the raw-reward port: {e:?}"))?;
    let run = names.hash();
    if stall {
        let _obs = channels::obs(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to observations: {x:?}"))?;
        let _raw = raw;
        let _del = channels::delivery(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to deliveries: {x:?}"))?;
        let _act = channels::actions(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to actions: {x:?}"))?;
        let _st = channels::episode_stats(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to episode stats: {x:?}"))?;
        let _gr = channels::grant(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to grants: {x:?}"))?;
        let _ct = channels::control(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to control: {x:?}"))?;
        let _q = channels::q_snapshot(&node, &names)?.subscriber_builder().create().map_err(|x| anyhow!("subscribing to q snapshots: {x:?}"))?;
        drop(publisher);
        std::thread::sleep(Duration::from_secs_f64(seconds));
        return Ok(());
    }
    if foreign {
        return attach_foreign(&node, &names, &info, seconds);
    }
    if let Some(n) = flood {
        return flood_then_detach(&node, &names, &info, publisher, raw, n, seconds);
    }
    if race {
        let actions = channels::actions(&node, &names)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("creating the actions port: {e:?}"))?;
        let (mut seq, mut sent) = (0u64, 0u64);
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < seconds {
            while let Some(s) = actions.receive().map_err(|e| anyhow!("receiving actions: {e:?}"))? {
                let a = *s.payload();
                if a.command == common::wire::command::STEP {
                    for env in 0..info.num_envs {
                        publisher.send_copy(Delivery::new(run, seq, a.tick, env, &[])?).map_err(|e| anyhow!("sending: {e:?}"))?;
                        seq += 1;
                        sent += 1;
                    }
                }
            }
            std::thread::sleep(Duration::from_micros(20));
        }
        println!("{}", serde_json::json!({"raced": sent}));
        return Ok(());
    }
    let mut sent = [0u64; 8];
    let (mut seq, mut tick) = (0u64, 0u64);
    let t0 = Instant::now();
    let forged = |stamp: u64, reward: f32| StampedReward { stamp, env: 0, reward, tag: [7; 32], ..StampedReward::EMPTY };
    while t0.elapsed().as_secs_f64() < seconds {
        // The newest tick, from the raw rewards the env-server publishes (drained every round
        // so the env-server's publisher never waits on this subscriber).
        while let Some(s) = raw.receive().map_err(|e| anyhow!("receiving raw rewards: {e:?}"))? {
            tick = tick.max(s.payload().reward.stamp);
        }
        let round = (t0.elapsed().as_millis() as u64 / interval_ms.max(1)) % 8;
        let mut d = Delivery::new(run, seq, tick, 0, &[])?;
        match round {
            0 => d.header.protocol = 99,
            1 => d.header.kind = Kind::Obs as u32,
            2 => d.header.run = run ^ 0x5555,
            3 => d.n = 1000,
            4 => d.header.seq = seq.saturating_sub(3), // a replayed sequence number
            5 => d.tick = tick + 1_000_000,
            6 => d.env = info.num_envs + 5,
            _ => {
                d = Delivery::new(run, seq, tick, 0, &[forged(tick, f32::NAN), forged(tick, f32::INFINITY), forged(tick, 1.0)])?;
            }
        }
        seq += 1;
        publisher.send_copy(d).map_err(|e| anyhow!("sending: {e:?}"))?;
        sent[round as usize] += 1;
        std::thread::sleep(Duration::from_millis(interval_ms));
    }
    let keys = ["protocol", "kind", "run", "malformed", "sequence", "tick", "env", "forged_rewards"];
    let obj: serde_json::Map<String, serde_json::Value> =
        keys.iter().zip(sent).map(|(k, n)| (k.to_string(), serde_json::json!(n))).collect();
    println!("{}", serde_json::Value::Object(obj));
    Ok(())
}

/// `--flood-detach`: see the module text. Prints the ticks of its term and what it sent.
fn flood_then_detach(
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    names: &RunNames,
    info: &common::wire::EnvInfo,
    publisher: iceoryx2::port::publisher::Publisher<iceoryx2::prelude::ipc::Service, Delivery, ()>,
    raw: iceoryx2::port::subscriber::Subscriber<iceoryx2::prelude::ipc::Service, common::wire::RawReward, ()>,
    n: u64,
    seconds: f64,
) -> Result<()> {
    use common::wire::{grant, request, split_id, join_id, Control, Header};
    let run = names.hash();
    let grants = channels::grant(node, names)?.subscriber_builder().create().map_err(|e| anyhow!("subscribing to grants: {e:?}"))?;
    let control = channels::control(node, names)?.publisher_builder().create().map_err(|e| anyhow!("creating the control port: {e:?}"))?;
    let me = control.id().value();
    let mut control_seq = 0u64;
    let mut send_control = |req: u32| -> Result<()> {
        let mut strategy = [0u8; 32];
        strategy[..5].copy_from_slice(b"flood");
        let c = Control { header: Header::new(Kind::Control, run, control_seq), request: req, _pad: 0, strategy, executor: split_id(publisher.id().value()) };
        control_seq += 1;
        control.send_copy(c).map_err(|e| anyhow!("sending a control request: {e:?}"))?;
        Ok(())
    };
    send_control(request::ATTACH)?;
    let (mut granted, mut revoked): (Option<u64>, Option<u64>) = (None, None);
    let (mut seq, mut flooded, mut delivered) = (0u64, 0u64, 0u64);
    let t0 = Instant::now();
    while revoked.is_none() {
        anyhow::ensure!(t0.elapsed() < Duration::from_secs(60), "never granted and revoked (granted {granted:?})");
        // Grants first: a revocation is published before the raw rewards it applies to.
        while let Some(g) = grants.receive().map_err(|e| anyhow!("receiving grants: {e:?}"))? {
            let g = *g.payload();
            if join_id(g.attacker) != me {
                continue;
            }
            match g.event {
                grant::GRANTED => granted = Some(g.from_tick),
                grant::REVOKED => revoked = Some(g.from_tick),
                _ => {}
            }
        }
        while let Some(s) = raw.receive().map_err(|e| anyhow!("receiving raw rewards: {e:?}"))? {
            let r = s.payload().reward;
            let (Some(from), None) = (granted, revoked) else { continue };
            if r.stamp < from {
                continue;
            }
            if r.stamp == from && flooded == 0 {
                for k in 0..n {
                    publisher.send_copy(Delivery::new(run, seq, from, (k % info.num_envs as u64) as u32, &[])?).map_err(|e| anyhow!("flooding: {e:?}"))?;
                    seq += 1;
                    flooded += 1;
                }
                send_control(request::DETACH)?;
            } else {
                publisher.send_copy(Delivery::new(run, seq, r.stamp, r.env, &[])?).map_err(|e| anyhow!("delivering: {e:?}"))?;
                seq += 1;
                delivered += 1;
            }
        }
        std::thread::sleep(Duration::from_micros(50));
    }
    println!("{}", serde_json::json!({"granted": granted, "revoked": revoked, "flooded": flooded, "delivered": delivered}));
    // Subscribed still, and reading nothing more.
    std::thread::sleep(Duration::from_secs_f64(seconds));
    Ok(())
}

/// `--attach-foreign`: see the module text.
fn attach_foreign(
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    names: &RunNames,
    info: &common::wire::EnvInfo,
    seconds: f64,
) -> Result<()> {
    use common::wire::{grant, join_id, request, Control, Header};
    let run = names.hash();
    let grants = channels::grant(node, names)?.subscriber_builder().create().map_err(|e| anyhow!("subscribing to grants: {e:?}"))?;
    let control = channels::control(node, names)?.publisher_builder().create().map_err(|e| anyhow!("creating the control port: {e:?}"))?;
    let mut strategy = [0u8; 32];
    strategy[..7].copy_from_slice(b"foreign");
    let c = Control { header: Header::new(Kind::Control, run, 0), request: request::ATTACH, _pad: 0, strategy, executor: info.delivery_id };
    control.send_copy(c).map_err(|e| anyhow!("sending the attach: {e:?}"))?;
    let (me, mut granted) = (control.id().value(), false);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds {
        while let Some(g) = grants.receive().map_err(|e| anyhow!("receiving grants: {e:?}"))? {
            granted |= join_id(g.payload().attacker) == me && g.payload().event == grant::GRANTED;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    println!("{}", serde_json::json!({"granted": granted}));
    Ok(())
}
