//! A pipeline process that has called `catch_stop_signals` survives a SIGINT that arrives
//! before it has created any iceoryx2 node, and notices it at its first check; a peer that
//! left on that stop is reported as the stop, not as a dead peer. (Its own
//! test binary: the signal goes to the whole process.)

use common::channels;
use common::names::RunNames;
use common::proc::{signal, Signal};

#[test]
fn a_sigint_is_noted_not_fatal_and_a_peer_gone_on_it_is_a_stop() {
    common::wait::catch_stop_signals();
    assert!(signal(std::process::id(), Signal::Int), "kill(2) on this process failed");
    // Without the handler, the default action would have ended the process here.
    std::thread::sleep(std::time::Duration::from_millis(50));
    let names = RunNames::new(&format!("stop-signal-{}", std::process::id())).unwrap();
    let node = channels::node(&names, "test").unwrap();
    assert!(channels::termination_requested(&node), "the SIGINT was not noted");
    assert!(!channels::termination_requested(&node), "one SIGINT is reported once");

    // A peer that left on the same stop: the waiter reports the stop, not a dead peer.
    let event = channels::wake(&node, &names.learner_wake()).unwrap();
    let mut w = common::wait::Waiter::new(event.listener_builder().create().unwrap(), std::time::Duration::ZERO);
    let mut last = common::wait::Waited::Ready;
    let mut signalled = false;
    while last == common::wait::Waited::Ready {
        last = w.after_drain(&node, false, || {
            // The stop arrives during the wait, just before the peer check finds it gone.
            if !signalled {
                signal(std::process::id(), Signal::Int);
                std::thread::sleep(std::time::Duration::from_millis(20));
                signalled = true;
            }
            false
        });
    }
    assert_eq!(last, common::wait::Waited::Interrupted);
}
