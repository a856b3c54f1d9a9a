//! The channel benchmark runs every case end to end and accounts for every message (a
//! smoke run on a tiny budget; its figures are for `make bench-channel`, not asserted).

use rdattack_tests::*;
use std::process::Command;

#[test]
fn channel_bench_runs_every_case_and_counts_every_message() {
    let dir = scratch("channel-bench");
    let out = dir.join("bench.json");
    let o = Command::new(bin("channel-bench"))
        .args(["run", "--ticks", "300", "--throughput-ticks", "100", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 13);
    for c in cases {
        let (ticks, envs) = (c["case"]["ticks"].as_u64().unwrap(), c["case"]["envs"].as_u64().unwrap());
        let sink = &c["sink"]["hops"];
        assert_eq!(sink["delivery -> sink"]["count"].as_u64(), Some(ticks * envs), "{}", c["name"]);
        if c["case"]["frame_bytes"].as_u64().unwrap() > 0 {
            assert_eq!(sink["frame -> sink"]["count"].as_u64(), Some(ticks * envs), "{}", c["name"]);
        }
        if c["case"]["strategy"].is_string() {
            assert_eq!(c["executor"]["hops"]["raw -> executor"]["count"].as_u64(), Some(ticks * envs));
        }
        assert!(c["deliveries_per_s"].as_f64().unwrap() > 0.0);
    }
    assert!(v["goals"]["socket / iceoryx2 p50 for 28 KB frames (spin)"]["value"].as_f64().is_some());
}
