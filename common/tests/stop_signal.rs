//! A pipeline process that has called `catch_stop_signals` survives a SIGINT that arrives
//! before it has created any iceoryx2 node, and notices it at its first check. (Its own
//! test binary: the signal goes to the whole process.)

use common::channels;
use common::names::RunNames;
use common::proc::{signal, Signal};

#[test]
fn a_sigint_before_the_node_exists_is_noted_not_fatal() {
    common::wait::catch_stop_signals();
    assert!(signal(std::process::id(), Signal::Int), "kill(2) on this process failed");
    // Without the handler, the default action would have ended the process here.
    std::thread::sleep(std::time::Duration::from_millis(50));
    let names = RunNames::new(&format!("stop-signal-{}", std::process::id())).unwrap();
    let node = channels::node(&names, "test").unwrap();
    assert!(channels::termination_requested(&node), "the SIGINT was not noted");
    assert!(!channels::termination_requested(&node), "one SIGINT is reported once");
}
