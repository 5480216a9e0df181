//! The controller FMU's optional LCM mirror: with `lcm_url` set, an FMPy co-simulation
//! shows up on LCM as one robot_state_t / robot_command_t pair per replanning (what
//! lcm-spy would show), carrying exactly the FMU's actions; with it unset, nothing.

mod common;
#[path = "fmu/fixture.rs"]
mod fixture;

use std::collections::BTreeMap;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fixture::{fixture, python_path, repo};
use mbmpc::fmu::controller::{MIRROR_COMMAND, MIRROR_STATE};
use mbmpc::lcm::transport::Lcm;
use mbmpc::msg::{robot_command_t, robot_state_t};

fn run_cosim(
    f: &fixture::Fixture,
    url: Option<&str>,
) -> (serde_json::Value, BTreeMap<i64, f64>, usize) {
    let mirror_url = common::unique_lcm_url();
    let mut lcm = Lcm::new(Some(&mirror_url)).unwrap();
    let cmds = lcm
        .subscribe_with_capacity::<robot_command_t>(MIRROR_COMMAND, 10_000)
        .unwrap();
    let states = lcm
        .subscribe_with_capacity::<robot_state_t>(MIRROR_STATE, 10_000)
        .unwrap();
    let out = f.dir.join(format!("mirror-{}.json", url.is_some()));
    let mut cmd = Command::new("python3");
    cmd.arg(repo().join("tests/fmu/fmpy_checks.py"))
        .args([
            "cosim",
            f.fmu("plant", 2).to_str().unwrap(),
            f.fmu("controller", 2).to_str().unwrap(),
        ])
        .args(["--steps", "100", "--seed", "4"])
        .env("PYTHONPATH", python_path())
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap());
    if url.is_some() {
        cmd.args(["--lcm-url", &mirror_url]);
    }
    let mut child = cmd.spawn().unwrap();
    let mut got = BTreeMap::new();
    let mut n_states = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        lcm.handle_timeout(Duration::from_millis(20)).unwrap();
        while let Some(c) = cmds.pop() {
            got.insert(c.seq, c.joint_torque[0]);
        }
        while states.pop().is_some() {
            n_states += 1;
        }
        if let Some(st) = child.try_wait().unwrap() {
            assert!(st.success(), "cosim failed");
            break;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("cosim timed out");
        }
    }
    // Late datagrams.
    let settle = Instant::now() + Duration::from_millis(300);
    while Instant::now() < settle {
        lcm.handle_timeout(Duration::from_millis(20)).unwrap();
        while let Some(c) = cmds.pop() {
            got.insert(c.seq, c.joint_torque[0]);
        }
        while states.pop().is_some() {
            n_states += 1;
        }
    }
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    (r, got, n_states)
}

#[test]
fn the_mirror_carries_every_replanning_and_is_off_by_default() {
    let f = fixture(&common::unique_lcm_url());
    let (r, got, n_states) = run_cosim(f, Some("on"));
    assert_eq!(got.len(), 100, "one command per replanning");
    assert_eq!(n_states, 100);
    let bits = r["action_bits"].as_array().unwrap();
    for (k, (seq, u)) in got.iter().enumerate() {
        assert_eq!(*seq, k as i64);
        assert_eq!(u.to_bits(), bits[k][0].as_u64().unwrap(), "step {k}");
    }
    let (_, got, n_states) = run_cosim(f, None);
    assert!(got.is_empty() && n_states == 0, "off by default");
}
