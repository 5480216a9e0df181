//! `[experiment.stall]`: an MPC step where the watched point has moved less than
//! `distance` over the last `steps` steps, away from the task's success, explores with the
//! stall's probability and range; a moving point or a finished task does not; bad
//! settings are config errors naming their key.

use std::path::PathBuf;

use mbmpc::config::{self, Config, PolicyKind};
use mbmpc::controller::{Controller, POLICY_EXPLORE, POLICY_FALLBACK};

const STALL: &str = "experiment.stall={epsilon=1.0, range=1.0, steps=5, distance=0.003}";

fn load(file: &str, sets: &[&str]) -> Result<Config, anyhow::Error> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Ok(config::load(&root.join(file), &sets)?.config)
}

/// The policy codes of 20 MPC steps (no model: a step that does not explore falls back
/// to zero torque) through the states `tip(k)` gives the peg's tip, the other two points
/// `offset` above it; every action is checked against the bounds.
fn policies(cfg: &Config, tip: impl Fn(usize) -> [f64; 3], offset: f64) -> Vec<i8> {
    let mut c = Controller::new(cfg).expect("controller");
    c.begin_episode(PolicyKind::Mpc, 5);
    let mut wide = false;
    let codes = (0..20)
        .map(|k| {
            let mut x = vec![0.0; cfg.state_dim()];
            let p = tip(k);
            for (j, dz) in [0.0, offset, 2.0 * offset].iter().enumerate() {
                x[14 + 3 * j..17 + 3 * j].copy_from_slice(&[p[0], p[1], p[2] + dz]);
            }
            let a = c.act(&x);
            for (j, u) in a.u.iter().enumerate() {
                assert!(u.is_finite());
                assert!(*u >= cfg.task.action_low[j] && *u <= cfg.task.action_high[j]);
            }
            // Range 1.0: joint 1's draws spread over ±6 N m, past explore_range's ±3.
            wide |= a.policy == POLICY_EXPLORE && a.u[0].abs() > 3.0;
            a.policy
        })
        .collect::<Vec<_>>();
    if codes.contains(&POLICY_EXPLORE) {
        assert!(wide, "stall actions never left ±0.5 of the bounds");
    }
    codes
}

#[test]
fn a_stalled_point_explores_a_moving_or_finished_one_does_not() {
    let cfg = load(
        "configs/insertion-cem.toml",
        &["experiment.epsilon=0", STALL],
    )
    .unwrap();
    // Stuck on the block's top face, 10 cm from the hole: the first 5 steps have no
    // history to compare with, every later one explores (epsilon 1).
    let stuck = policies(&cfg, |_| [0.30, 0.0, 0.08], 0.05);
    assert!(
        stuck[..5].iter().all(|&p| p == POLICY_FALLBACK),
        "{stuck:?}"
    );
    assert!(stuck[5..].iter().all(|&p| p == POLICY_EXPLORE), "{stuck:?}");
    // Sliding 1 mm per step: 5 mm over 5 steps is not a stall.
    let moving = policies(&cfg, |k| [0.30 + 0.001 * k as f64, 0.0, 0.08], 0.05);
    assert!(moving.iter().all(|&p| p == POLICY_FALLBACK), "{moving:?}");
    // At rest in the hole (every tracked point at its target): the task is done.
    let done = policies(&cfg, |_| [0.4001, 0.0, 0.0218], 0.05);
    assert!(done.iter().all(|&p| p == POLICY_FALLBACK), "{done:?}");
    // Without [experiment.stall] the same stuck states never explore (epsilon 0).
    let off = load("configs/insertion-cem.toml", &["experiment.epsilon=0"]).unwrap();
    let plain = policies(&off, |_| [0.30, 0.0, 0.08], 0.05);
    assert!(plain.iter().all(|&p| p == POLICY_FALLBACK), "{plain:?}");
}

#[test]
fn bad_stall_settings_name_their_key() {
    let cases = [
        (
            "configs/insertion-cem.toml",
            "experiment.stall={epsilon=1.5, range=1.0, steps=5, distance=0.003}",
            "experiment.stall.epsilon",
        ),
        (
            "configs/insertion-cem.toml",
            "experiment.stall={epsilon=0.5, range=1.0, steps=0, distance=0.003}",
            "experiment.stall.steps",
        ),
        (
            "configs/insertion-cem.toml",
            "experiment.stall={epsilon=0.5, range=1.0, steps=5, distance=0.0}",
            "experiment.stall.distance",
        ),
        (
            "configs/insertion-cem.toml",
            "experiment.stall={epsilon=0.5, range=1.0, steps=5, distance=0.003, indices=[30, 31, 32]}",
            "experiment.stall.indices",
        ),
        // Cart-pole's success test has no point: the indices must be given.
        (
            "configs/cartpole-cem.toml",
            "experiment.stall={epsilon=0.5, range=1.0, steps=5, distance=0.003}",
            "experiment.stall.indices",
        ),
    ];
    for (file, set, key) in cases {
        let err = load(file, &[set])
            .err()
            .unwrap_or_else(|| panic!("{file} with {set} accepted"));
        assert!(
            format!("{err:#}").contains(key),
            "{set}: the error does not name {key}: {err:#}"
        );
    }
    // Cart-pole with an explicit index is fine.
    load(
        "configs/cartpole-cem.toml",
        &["experiment.stall={epsilon=0.5, range=1.0, steps=5, distance=0.01, indices=[0]}"],
    )
    .unwrap();
}
