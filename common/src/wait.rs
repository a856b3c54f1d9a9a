//! The one wait of every pipeline process: between drains of its subscribers, a process
//! blocks on its wake event for at most one [`SLICE`]; after [`PEER_CHECK`] without
//! progress it frees what dead processes left in shared memory and asks whether its peer
//! still lives. Signals (SIGINT, SIGTERM through the iceoryx2 node) end the wait.
//!
//! The timings live here and nowhere else: every process notices a dead peer within
//! `PEER_CHECK` plus one `SLICE` of the pipeline stalling.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

/// The longest one wait blocks on the wake event before the process looks again.
pub const SLICE: Duration = Duration::from_millis(20);
/// How long without progress before a process checks that its peer lives.
pub const PEER_CHECK: Duration = Duration::from_millis(200);

/// What a wait ended with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Waited {
    /// Something may have arrived (or one slice passed): drain again.
    Ready,
    /// `PEER_CHECK` passed without progress; dead nodes were cleaned and the peer lives.
    /// The process may do its periodic work (timeouts, evictions), then drain again.
    Checked,
    /// The peer is gone.
    PeerGone,
    /// A termination signal arrived. Reported once; later waits go on as usual (an
    /// attacker keeps delivering after it has asked to detach).
    Interrupted,
}

/// The wait loop's state for one process.
pub struct Waiter {
    listener: Listener<ipc::Service>,
    last_progress: Instant,
    interrupted: bool,
    /// How long to keep draining without blocking after the last progress (0: block at once).
    spin: Duration,
}

/// The spin of process `role` (`learner`, `env-server`, `attacker`): microseconds from
/// `RDATTACK_SPIN_US_<ROLE>` (dashes as underscores), else `RDATTACK_SPIN_US`, else 0:
/// event-only waiting, the measured default (docs/measurements.md: on two cores a spinning
/// process takes the core its peer needs).
pub fn spin_for(role: &str) -> Duration {
    spin_set_for(role).unwrap_or(Duration::ZERO)
}

/// The spin the environment sets for process `role` ([`spin_for`]), if it sets one.
pub fn spin_set_for(role: &str) -> Option<Duration> {
    let own = format!("RDATTACK_SPIN_US_{}", role.to_uppercase().replace('-', "_"));
    let us = [own.as_str(), "RDATTACK_SPIN_US"].iter().find_map(|k| std::env::var(k).ok()).and_then(|v| v.trim().parse::<u64>().ok());
    us.map(Duration::from_micros)
}

impl Waiter {
    /// A waiter that blocks on `listener`, the process's wake event, after spinning
    /// `spin` ([`spin_for`]) since the last progress.
    pub fn new(listener: Listener<ipc::Service>, spin: Duration) -> Waiter {
        Waiter { listener, last_progress: Instant::now(), interrupted: false, spin }
    }

    /// Spins `spin` from the next wait on.
    pub fn set_spin(&mut self, spin: Duration) {
        self.spin = spin;
    }

    /// Called after draining every subscriber: `progressed` says whether anything arrived.
    /// With progress it returns [`Waited::Ready`] at once; otherwise it blocks up to one
    /// [`SLICE`], and after [`PEER_CHECK`] without progress cleans dead nodes and calls
    /// `peer_alive`.
    pub fn after_drain(&mut self, node: &Node<ipc::Service>, progressed: bool, peer_alive: impl FnOnce() -> bool) -> Waited {
        if !self.interrupted && termination_requested(node) {
            self.interrupted = true;
            return Waited::Interrupted;
        }
        if progressed {
            self.last_progress = Instant::now();
            return Waited::Ready;
        }
        if self.last_progress.elapsed() < self.spin {
            // Spin-then-block: drain again without a system call while the spin lasts.
            std::hint::spin_loop();
            return Waited::Ready;
        }
        // Events only wake; what arrived is read from the subscribers.
        let _ = self.listener.timed_wait(|_| {}, SLICE);
        if self.last_progress.elapsed() < PEER_CHECK {
            return Waited::Ready;
        }
        self.last_progress = Instant::now();
        cleanup_dead(node);
        if peer_alive() {
            Waited::Checked
        } else if !self.interrupted && termination_requested(node) {
            // The peer left on the stop that reached this process during the wait.
            self.interrupted = true;
            Waited::Interrupted
        } else {
            Waited::PeerGone
        }
    }

    /// Something arrived outside [`Waiter::after_drain`] (a process that returns as soon as
    /// it has a message): the peer check waits another `PEER_CHECK` of silence.
    pub fn progressed(&mut self) {
        self.last_progress = Instant::now();
    }
}

/// A termination signal seen by a publisher's stall guard ([`crate::channels::stall_guard`]),
/// which took it from iceoryx2's handler: handed on to the next [`termination_requested`].
static SIGNALLED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Set for good once a termination signal has been seen: the stall guards stop waiting on
/// any subscriber from then on, so a process with several stalled readers still exits at once.
static STOPPING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Notes a termination signal for [`termination_requested`].
pub(crate) fn note_termination() {
    SIGNALLED.store(true, std::sync::atomic::Ordering::SeqCst);
    STOPPING.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// Whether a termination signal has ever reached this process (for the stall guards).
pub(crate) fn stopping() -> bool {
    STOPPING.load(std::sync::atomic::Ordering::SeqCst)
}

/// Puts SIGINT and SIGTERM under iceoryx2's handler, which only notes them, from the first
/// line of a pipeline process's `main`. Until a process first asks iceoryx2 about signals,
/// they keep their default action: a stop that arrived while the process was creating a
/// service ended it halfway through, and the half-made service blocked the run id.
pub fn catch_stop_signals() {
    // The first query installs the handler; a signal noted in between is handed on.
    take_handler_signal();
}

/// Moves a stop signal iceoryx2's handler has noted (and not yet reported) into this
/// module's flags, where every later check sees it.
fn take_handler_signal() {
    if iceoryx2_bb_posix::signal::SignalHandler::termination_requested() {
        note_termination();
    }
}

/// Whether a SIGINT or SIGTERM has reached this process (it stays noted for the next
/// [`termination_requested`]). An operation that failed because such a signal cut its
/// wait short (a publisher waiting on a full subscriber sees its sleep interrupted, and
/// iceoryx2 reports an internal error) is a stop, not a failure.
pub fn stop_signalled() -> bool {
    take_handler_signal();
    stopping()
}

/// Whether a SIGINT or SIGTERM reached this process.
pub fn termination_requested(node: &Node<ipc::Service>) -> bool {
    let seen = SIGNALLED.swap(false, std::sync::atomic::Ordering::SeqCst) || node.wait(Duration::ZERO).is_err();
    if seen {
        STOPPING.store(true, std::sync::atomic::Ordering::SeqCst);
    }
    seen
}

/// Frees what dead processes left behind in shared memory (after a `kill -9`).
pub fn cleanup_dead(node: &Node<ipc::Service>) {
    let _ = node.try_cleanup_dead_nodes();
}

/// Sleeps one [`SLICE`] where there is no event to block on yet (waiting for a service to
/// appear); false if a termination signal arrived.
pub fn pause(node: &Node<ipc::Service>) -> bool {
    if termination_requested(node) {
        return false;
    }
    std::thread::sleep(SLICE);
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::channels;
    use crate::names::RunNames;

    #[test]
    fn the_waiter_wakes_on_an_event_and_reports_a_dead_peer_only_after_the_check() {
        let names = RunNames::new(&format!("wait-test-{}", std::process::id())).unwrap();
        let node = channels::node(&names, "waiter").unwrap();
        let event = channels::wake(&node, &names.learner_wake()).unwrap();
        let notifier = event.notifier_builder().create().unwrap();
        let mut w = Waiter::new(event.listener_builder().create().unwrap(), Duration::ZERO);

        // Progress: no wait at all.
        assert_eq!(w.after_drain(&node, true, || panic!("no peer check with progress")), Waited::Ready);
        // Without progress, no peer check before PEER_CHECK (a notification only wakes).
        notifier.notify().unwrap();
        assert_eq!(w.after_drain(&node, false, || panic!("no peer check before PEER_CHECK")), Waited::Ready);
        // Without progress the peer is asked once PEER_CHECK has passed, not before.
        let mut asked = 0;
        let mut last = Waited::Ready;
        while last == Waited::Ready {
            last = w.after_drain(&node, false, || {
                asked += 1;
                false
            });
        }
        assert_eq!((last, asked), (Waited::PeerGone, 1));
        let mut again = Waited::Ready;
        while again == Waited::Ready {
            again = w.after_drain(&node, false, || true);
        }
        assert_eq!(again, Waited::Checked);
        // Progress reported from outside puts the next check off again.
        w.progressed();
        assert_eq!(w.after_drain(&node, false, || panic!("no peer check right after progress")), Waited::Ready);
    }
}
