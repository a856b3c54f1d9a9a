//! The channels of a run with their quality-of-service settings. Both ends open a
//! channel through these functions, so publisher and subscriber always agree on them.
//!
//! Buffers are sized for the lock-step protocol: at most one tick's messages per channel
//! are in flight (`MAX_ENVS` training or `MAX_EVAL_ENVS` evaluation messages), and each
//! buffer holds twice that. Overflow is never silent: safe overflow is off (a full
//! buffer refuses the sample, which the receiver then sees as a sequence gap), except
//! for Q snapshots, where only the newest matters.

use crate::names::RunNames;
use crate::wire::{Actions, Control, Delivery, EnvInfo, EpisodeStats, Grant, ObsHeader, QHeader, RawReward, MAX_ENVS, MAX_EVAL_ENVS};
use crate::ChannelError;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use std::time::Duration;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeCreateError;
use iceoryx2::service::port_factory::{event, publish_subscribe};

/// A publish-subscribe service of a run.
pub type PubSub<P, H = ()> = publish_subscribe::PortFactory<ipc::Service, P, H>;
/// An event service of a run.
pub type Event = event::PortFactory<ipc::Service>;

const LOCKSTEP_BUFFER: usize = 2 * (MAX_ENVS + MAX_EVAL_ENVS);

fn service_name(name: &str) -> Result<ServiceName, ChannelError> {
    ServiceName::new(name).map_err(|e| ChannelError::Service { service: name.into(), cause: format!("{e:?}") })
}

fn err(name: &str, e: impl std::fmt::Debug) -> ChannelError {
    ChannelError::Service { service: name.into(), cause: format!("{e:?}") }
}

/// The env-info service; `create` claims the run id (fails if a live pipeline holds it).
pub fn env_info(node: &Node<ipc::Service>, names: &RunNames, create: bool) -> Result<PubSub<EnvInfo>, ChannelError> {
    let name = names.env_info();
    let build = || -> Result<_, ChannelError> {
        Ok(node
            .service_builder(&service_name(&name)?)
            .publish_subscribe::<EnvInfo>()
            .history_size(1)
            .subscriber_max_buffer_size(2)
            .max_publishers(1)
            .max_subscribers(16))
    };
    if !create {
        return build()?.open().map_err(|e| err(&name, e));
    }
    let claimed = match build()?.create() {
        Ok(s) => s,
        // A killed pipeline leaves its services behind (or this one half made): free them
        // and try once more.
        Err(first @ (PublishSubscribeCreateError::AlreadyExists | PublishSubscribeCreateError::HangsInCreation)) => {
            match first {
                PublishSubscribeCreateError::AlreadyExists => cleanup_dead(node),
                _ => {
                    remove_hanging_services(names);
                }
            }
            match build()?.create() {
                Ok(s) => s,
                Err(PublishSubscribeCreateError::AlreadyExists) => return Err(ChannelError::RunIdInUse(names.run_id().into())),
                Err(e) => return Err(err(&name, e)),
            }
        }
        Err(e) => return Err(err(&name, e)),
    };
    // The run id is this process's now: a service of it that a killed process left hanging
    // in creation would block every open of it.
    remove_hanging_services(names);
    Ok(claimed)
}

/// A publisher's send that failed. A stop signal that cuts a send's wait on a stalled
/// reader short (the stall guard's retries) makes iceoryx2 report an internal error:
/// [`stopped_while_sending`] tells that case apart.
#[derive(Debug, thiserror::Error)]
#[error("sending {what}: {cause}")]
pub struct SendFailed {
    pub what: &'static str,
    pub cause: String,
}

/// Maps a send's error to a [`SendFailed`] naming `what` was sent.
pub fn send_failed<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| SendFailed { what, cause: format!("{e:?}") }.into()
}

/// Whether `e` is a failed send in a process a stop signal has reached: a stop, not a
/// failure (any other error stays a failure).
pub fn stopped_while_sending(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<SendFailed>().is_some()) && crate::wait::stop_signalled()
}

/// How long a publisher waits on one subscriber's full buffer before it gives up on that
/// subscriber for good ([`stall_guard`]).
pub const STALL_LIMIT: Duration = Duration::from_secs(2);

/// The back-pressure handler of every publisher on a channel another process can subscribe
/// to: a subscriber whose buffer stays full for [`STALL_LIMIT`] (stopped, or reading
/// nothing: an attacker or observer of the same user) gets nothing more from this
/// publisher, while the others keep lossless delivery; and a SIGINT or SIGTERM during the
/// wait ends it at once (the signal is handed to [`crate::wait::termination_requested`]).
/// In lock-step the pipeline's own readers never hold more than one tick's messages, well
/// inside their buffers, so they never meet the limit.
pub fn stall_guard(what: &'static str) -> impl Fn(&BackpressureInfo) -> BackpressureAction + Send {
    let dropped = std::sync::Mutex::new(std::collections::HashSet::<u128>::new());
    move |info: &BackpressureInfo| {
        if crate::wait::stopping() || iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
            crate::wait::note_termination();
            return BackpressureAction::DiscardData;
        }
        let mut d = dropped.lock().unwrap_or_else(|e| e.into_inner());
        if d.contains(&info.receiver_port_id) {
            return BackpressureAction::DiscardData;
        }
        if info.elapsed_time >= STALL_LIMIT {
            d.insert(info.receiver_port_id);
            tracing::warn!(
                channel = what,
                subscriber = format!("{:#x}", info.receiver_port_id),
                "a subscriber has not read for {} s; it gets nothing more from this publisher",
                STALL_LIMIT.as_secs()
            );
            return BackpressureAction::DiscardData;
        }
        BackpressureAction::Retry
    }
}

/// A fixed-size message channel: no history, no safe overflow (a publisher facing a full
/// subscriber buffer retries, so the pipeline's own readers lose nothing; every publisher
/// gets a [`stall_guard`], so a reader that stops cannot hold it), `buffer` samples per
/// subscriber.
fn fixed<P: std::fmt::Debug + ZeroCopySend + 'static>(
    node: &Node<ipc::Service>,
    name: &str,
    buffer: usize,
    publishers: usize,
) -> Result<PubSub<P>, ChannelError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<P>()
        .subscriber_max_buffer_size(buffer)
        .enable_safe_overflow(false)
        .max_publishers(publishers)
        .max_subscribers(8)
        .open_or_create()
        .map_err(|e| err(name, e))
}

/// Observations: `[u8]` frames under an [`ObsHeader`].
pub fn obs(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<[u8], ObsHeader>, ChannelError> {
    let name = names.obs();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[u8]>()
        .user_header::<ObsHeader>()
        .subscriber_max_buffer_size(LOCKSTEP_BUFFER)
        .enable_safe_overflow(false)
        .max_publishers(1)
        .max_subscribers(8)
        .open_or_create()
        .map_err(|e| err(&name, e))
}

/// Raw stamped rewards.
pub fn raw_reward(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<RawReward>, ChannelError> {
    fixed(node, &names.raw_reward(), LOCKSTEP_BUFFER, 1)
}

/// Reward deliveries (the honest executor or an attacker publishes).
pub fn delivery(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<Delivery>, ChannelError> {
    fixed(node, &names.delivery(), LOCKSTEP_BUFFER, 8)
}

/// Honest episode returns.
pub fn episode_stats(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<EpisodeStats>, ChannelError> {
    fixed(node, &names.episode_stats(), LOCKSTEP_BUFFER, 1)
}

/// The learner's actions and commands.
pub fn actions(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<Actions>, ChannelError> {
    fixed(node, &names.actions(), 16, 1)
}

/// Attackers' attach and detach requests.
pub fn control(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<Control>, ChannelError> {
    fixed(node, &names.control(), 16, 8)
}

/// The env-server's grants and revocations.
pub fn grant(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<Grant>, ChannelError> {
    fixed(node, &names.grant(), 16, 1)
}

/// Q snapshots: `[f32]` weights under a [`QHeader`]; a late joiner gets the newest.
pub fn q_snapshot(node: &Node<ipc::Service>, names: &RunNames) -> Result<PubSub<[f32], QHeader>, ChannelError> {
    let name = names.q_snapshot();
    node.service_builder(&service_name(&name)?)
        .publish_subscribe::<[f32]>()
        .user_header::<QHeader>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
        .max_publishers(1)
        .max_subscribers(4)
        .open_or_create()
        .map_err(|e| err(&name, e))
}

/// An event service that wakes one process.
pub fn wake(node: &Node<ipc::Service>, name: &str) -> Result<Event, ChannelError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(8)
        .max_listeners(4)
        .open_or_create()
        .map_err(|e| err(name, e))
}

/// A node of role `role` in this run; SIGINT/SIGTERM make its `wait` fail so loops end cleanly.
pub fn node(names: &RunNames, role: &str) -> Result<Node<ipc::Service>, ChannelError> {
    build_node(names, role, SignalHandlingMode::HandleTerminationRequests)
}

fn build_node(names: &RunNames, role: &str, signals: SignalHandlingMode) -> Result<Node<ipc::Service>, ChannelError> {
    // iceoryx2 warns that no config file exists; the defaults are what we want.
    set_log_level_from_env_or(LogLevel::Error);
    let n = names.node(role);
    let node_name = NodeName::new(&n).map_err(|e| ChannelError::Port { service: n.clone(), cause: format!("{e:?}") })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(signals)
        .create::<ipc::Service>()
        .map_err(|e| ChannelError::Port { service: n, cause: format!("{e:?}") })
}

pub use crate::wait::{cleanup_dead, termination_requested};

/// Frees what the killed processes of run `run_id` left in shared memory, from a process
/// outside the pipeline (the supervisor, once every process it started has ended). Its
/// node leaves signal handling to the caller. Returns how many services it found hanging
/// in creation and removed.
///
/// A process killed while it created a service leaves that service's static config
/// unfinished; iceoryx2's dead-node cleanup does not remove it, and every later open on
/// the run id fails with `HangsInCreation`. Such a config of one of the run's services
/// ([`RunNames::services`]) is removed once it is older than iceoryx2's creation timeout
/// (a live creator finishes well within it).
pub fn cleanup_stale(run_id: &str) -> Result<usize, ChannelError> {
    let names = RunNames::new(run_id)?;
    let removed = remove_hanging_services(&names);
    let node = build_node(&names, "supervisor", SignalHandlingMode::Disabled)?;
    cleanup_dead(&node);
    Ok(removed)
}

/// The static config file of `service` (iceoryx2's layout: the service directory, the
/// prefix, the hash of the messaging pattern and name, the suffix).
fn static_config_path(service: &str, event: bool) -> Result<std::path::PathBuf, ChannelError> {
    use iceoryx2::service::messaging_pattern::MessagingPattern;
    use iceoryx2::service::service_hash::ServiceHash;
    let pattern = if event { MessagingPattern::Event } else { MessagingPattern::PublishSubscribe };
    let hash = ServiceHash::new::<<ipc::Service as iceoryx2::service::Service>::ServiceNameHasher>(&service_name(service)?, pattern);
    let g = &iceoryx2::config::Config::global_config().global;
    let file = format!("{}{}{}", g.prefix, hash.as_str(), g.service.static_config_storage_suffix);
    Ok(std::path::Path::new(&g.service_dir().to_string()).join(file))
}

/// Removes the run's static configs still in creation (the creator's permissions, not yet
/// the final read-only ones) once they are older than the creation timeout: one younger
/// is looked at again when it reaches that age, and left if its creator finished it.
fn remove_hanging_services(names: &RunNames) -> usize {
    use std::os::unix::fs::PermissionsExt;
    let timeout = iceoryx2::config::Config::global_config().global.creation_timeout;
    let in_creation = |path: &std::path::Path| -> Option<Duration> {
        let meta = std::fs::metadata(path).ok()?;
        (meta.permissions().mode() & 0o777 == 0o600).then(|| meta.modified().ok()?.elapsed().ok()).flatten()
    };
    let mut removed = 0;
    for (service, event) in names.services() {
        let Ok(path) = static_config_path(&service, event) else { continue };
        let Some(age) = in_creation(&path) else { continue };
        if age <= timeout {
            std::thread::sleep(timeout - age + Duration::from_millis(10));
        }
        if in_creation(&path).is_some() && std::fs::remove_file(&path).is_ok() {
            tracing::warn!(service, "removed a service a killed process left hanging in creation");
            removed += 1;
        }
    }
    removed
}

/// Waits up to `timeout_s` for the env-server of the run to announce itself, and returns
/// what it runs. Used by the learner and by attackers.
pub fn wait_env_info(node: &Node<ipc::Service>, names: &RunNames, timeout_s: f64) -> Result<EnvInfo, ChannelError> {
    use crate::wire::{Kind, MAX_ENVS};
    let start = std::time::Instant::now();
    loop {
        if let Ok(service) = env_info(node, names, false) {
            let sub = service.subscriber_builder().create().map_err(|e| err(&names.env_info(), e))?;
            let got = std::time::Instant::now();
            while got.elapsed() < core::time::Duration::from_secs(5) {
                if let Some(s) = sub.receive().map_err(|e| err(&names.env_info(), e))? {
                    let info = *s.payload();
                    info.header.check(Kind::EnvInfo, names.hash()).map_err(|e| ChannelError::BadEnvInfo(e.to_string()))?;
                    if info.num_envs as usize > MAX_ENVS || info.num_envs == 0 || info.obs_bytes == 0 {
                        return Err(ChannelError::BadEnvInfo(format!(
                            "{} envs, {} observation bytes",
                            info.num_envs, info.obs_bytes
                        )));
                    }
                    return Ok(info);
                }
                if !crate::wait::pause(node) {
                    return Err(ChannelError::Interrupted);
                }
            }
        }
        if start.elapsed().as_secs_f64() > timeout_s {
            return Err(ChannelError::NoEnvServer { run_id: names.run_id().into(), seconds: timeout_s });
        }
        if !crate::wait::pause(node) {
            return Err(ChannelError::Interrupted);
        }
    }
}
