//! A service whose creator was killed halfway leaves its static config in creation; every
//! open of it then fails with `HangsInCreation`. `cleanup_stale` removes it, and the
//! env-server's claim of the run id does the same.

use common::channels;
use common::names::RunNames;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;

/// The static config file of `run_id`'s delivery service, found by what it names.
fn delivery_config(run_id: &str) -> Option<PathBuf> {
    let needle = format!("service_name = \"rdattack/{run_id}/executor/delivery\"");
    std::fs::read_dir("/tmp/iceoryx2/services")
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "service") && std::fs::read_to_string(p).is_ok_and(|s| s.contains(&needle)))
}

/// Leaves `run_id`'s delivery service as a creator killed between writing its static
/// config and finishing it would: the file with the creator's permissions, and no more.
fn leave_hanging(run_id: &str) -> PathBuf {
    let names = RunNames::new(run_id).unwrap();
    let node = channels::node(&names, "creator").unwrap();
    let service = channels::delivery(&node, &names).unwrap();
    let path = delivery_config(run_id).expect("the delivery service's static config");
    let contents = std::fs::read(&path).unwrap();
    drop(service);
    drop(node);
    assert!(!path.exists(), "the last owner removes the service");
    std::fs::write(&path, contents).unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    path
}

fn open_fails_hanging(run_id: &str) -> bool {
    let names = RunNames::new(run_id).unwrap();
    let node = channels::node(&names, "opener").unwrap();
    match channels::delivery(&node, &names) {
        Ok(_) => false,
        Err(e) => {
            assert!(format!("{e}").contains("HangsInCreation"), "another failure: {e}");
            true
        }
    }
}

#[test]
fn cleanup_stale_removes_a_service_left_hanging_in_creation() {
    let run_id = format!("hanging-{}", std::process::id());
    let path = leave_hanging(&run_id);
    assert!(open_fails_hanging(&run_id), "the half-made service blocks an open");
    assert_eq!(channels::cleanup_stale(&run_id).unwrap(), 1, "one hanging service removed");
    assert!(!path.exists());
    assert!(!open_fails_hanging(&run_id), "the service opens again");
    assert_eq!(channels::cleanup_stale(&run_id).unwrap(), 0, "nothing left to remove");
}

#[test]
fn claiming_the_run_id_removes_a_service_left_hanging_in_creation() {
    let run_id = format!("hanging-claim-{}", std::process::id());
    let path = leave_hanging(&run_id);
    let names = RunNames::new(&run_id).unwrap();
    let node = channels::node(&names, "env-server").unwrap();
    let _claim = channels::env_info(&node, &names, true).unwrap();
    assert!(!path.exists(), "the claim removed the hanging service");
    assert!(channels::delivery(&node, &names).is_ok());
}
