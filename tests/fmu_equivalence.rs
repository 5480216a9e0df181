//! The closed loop through FMI (plant FMU + controller FMU under FMPy, Gauss-Seidel
//! lock-step at the control period) and through LCM (`mbmpc sim` + `mbmpc control` as
//! real children) give the same actions and states, step for step, bit for bit: the
//! same model file, the same episode seed, the same planner code and the same MuJoCo
//! steps, with no lossy conversion on either path (LCM carries doubles, FMI Real is a
//! double, the planner's f32 casts are the same in both).

mod common;
#[path = "fmu/fixture.rs"]
mod fixture;

use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

use common::{unique_lcm_url, ChildGuard};
use fixture::{config, fixture, fmpy};
use mbmpc::lcm::transport::Lcm;
use mbmpc::msg::{
    episode_control_t, model_update_t, process_status_t, robot_command_t, robot_state_t,
};

const SEED: i64 = 11;
const STEPS: usize = 100;

fn role(role: &str, url: &str) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg(role).arg(config()).env("LCM_DEFAULT_URL", url);
    cmd
}

/// Actions and states of one MPC episode through `mbmpc sim` + `mbmpc control`.
fn lcm_episode(url: &str, model: &std::path::Path) -> (Vec<f64>, Vec<Vec<f64>>) {
    let mut lcm = Lcm::new(Some(url)).unwrap();
    let status = lcm
        .subscribe::<process_status_t>("MBMPC_PROCESS_STATUS")
        .unwrap();
    let replies = lcm
        .subscribe::<model_update_t>("MBMPC_MODEL_STATUS")
        .unwrap();
    let commands = lcm
        .subscribe_with_capacity::<robot_command_t>("MBMPC_COMMAND", 10_000)
        .unwrap();
    let states = lcm
        .subscribe_with_capacity::<robot_state_t>("MBMPC_STATE", 10_000)
        .unwrap();
    let _sim = ChildGuard::spawn("sim", role("sim", url)).unwrap();
    let _control = ChildGuard::spawn("control", role("control", url)).unwrap();
    let mut seen: Vec<String> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !(seen.iter().any(|s| s == "sim") && seen.iter().any(|s| s == "control")) {
        assert!(Instant::now() < deadline, "not ready: seen {seen:?}");
        lcm.handle_timeout(Duration::from_millis(50)).unwrap();
        while let Some(s) = status.pop() {
            seen.push(s.process);
        }
    }
    let update = model_update_t {
        iteration: 1,
        model_path: model.display().to_string(),
        status: model_update_t::STATUS_NEW,
        ..Default::default()
    };
    lcm.publish("MBMPC_MODEL", &update).unwrap();
    let r = lcm
        .wait_for(&replies, Duration::from_secs(20))
        .unwrap()
        .expect("a model status");
    assert_eq!(r.status, model_update_t::STATUS_ACCEPTED, "{}", r.message);
    let reset = episode_control_t {
        iteration: 1,
        episode: 0,
        action: episode_control_t::ACTION_RESET,
        policy: 2,
        seed: SEED,
        steps: STEPS as i32,
        ..Default::default()
    };
    lcm.publish("MBMPC_EPISODE", &reset).unwrap();
    let mut us: BTreeMap<i64, f64> = BTreeMap::new();
    let mut xs: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while us.len() < STEPS || xs.len() < STEPS + 1 {
        assert!(
            Instant::now() < deadline,
            "episode incomplete: {} commands, {} states",
            us.len(),
            xs.len()
        );
        lcm.handle_timeout(Duration::from_millis(20)).unwrap();
        while let Some(c) = commands.pop() {
            if c.iteration == 1 && c.episode == 0 {
                us.insert(c.seq, c.joint_torque[0]);
            }
        }
        while let Some(s) = states.pop() {
            if s.iteration == 1 && s.episode == 0 {
                xs.insert(s.seq, mbmpc::control::state_vector(&s, 2, 0).unwrap());
            }
        }
    }
    let stop = episode_control_t {
        action: episode_control_t::ACTION_SHUTDOWN,
        ..Default::default()
    };
    lcm.publish("MBMPC_EPISODE", &stop).unwrap();
    assert_eq!(
        us.keys().copied().collect::<Vec<_>>(),
        (0..STEPS as i64).collect::<Vec<_>>()
    );
    (
        us.into_values().collect(),
        xs.into_values().take(STEPS + 1).collect(),
    )
}

fn bits(v: &serde_json::Value) -> Vec<Vec<u64>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_u64().unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn fmi_and_lcm_closed_loops_give_the_same_actions_bit_for_bit() {
    let f = fixture(&unique_lcm_url());
    let url = unique_lcm_url();
    let (lcm_u, lcm_x) = lcm_episode(&url, &f.model);
    let seed = SEED.to_string();
    for fmi in [2, 3] {
        let r = fmpy(
            &[
                "cosim",
                f.fmu("plant", fmi).to_str().unwrap(),
                f.fmu("controller", fmi).to_str().unwrap(),
                "--steps",
                "100",
                "--seed",
                &seed,
            ],
            &f.dir,
        );
        let fmi_u: Vec<f64> = bits(&r["action_bits"])
            .iter()
            .map(|a| f64::from_bits(a[0]))
            .collect();
        let fmi_x: Vec<Vec<f64>> = bits(&r["state_bits"])
            .iter()
            .map(|x| x.iter().map(|&b| f64::from_bits(b)).collect())
            .collect();
        assert_eq!(fmi_u.len(), STEPS);
        for k in 0..STEPS {
            assert_eq!(
                fmi_x[k].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                lcm_x[k].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "FMI {fmi}: state {k}: {:?} vs {:?}",
                fmi_x[k],
                lcm_x[k]
            );
            assert_eq!(
                fmi_u[k].to_bits(),
                lcm_u[k].to_bits(),
                "FMI {fmi}: action {k}: {} vs {}",
                fmi_u[k],
                lcm_u[k]
            );
        }
        assert_eq!(fmi_x[STEPS], lcm_x[STEPS], "FMI {fmi}: final state");
    }
}
