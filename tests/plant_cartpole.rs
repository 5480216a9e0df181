//! Cart-pole plant (sim/cartpole.xml, thesis 4.3): loading, dimensions, seeded reset
//! noise, the passive fall, pushes, clamping, bad names and bad commands.

use std::path::PathBuf;

use mbmpc::sim::{state_vector, Noise, Plant, PlantConfig, PlantError};

fn model_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("sim/cartpole.xml")
}

fn config() -> PlantConfig {
    PlantConfig {
        model: model_path(),
        joints: vec!["slider".into(), "hinge".into()],
        actuators: vec!["slide".into()],
        points: vec![],
        control_period: 0.02,
        keyframe: None,
        initial_qpos: None,
        initial_qvel: None,
        initial_noise: Noise::Uniform(0.01),
        external: false,
    }
}

fn plant() -> Plant {
    Plant::load(&config()).expect("cartpole.xml loads")
}

#[test]
fn loads_with_thesis_dimensions() {
    let p = plant();
    assert_eq!(p.state_dim(), 4);
    assert_eq!(p.action_dim(), 1);
    assert_eq!(p.ctrl_lower(), &[-10.0]);
    assert_eq!(p.ctrl_upper(), &[10.0]);
    assert_eq!(p.timestep(), 0.01);
    assert_eq!(p.substeps(), 2);
    assert!((p.control_period() - 0.02).abs() < 1e-12);
    let obs = p.observe();
    assert_eq!(state_vector(&obs).len(), 4);
}

#[test]
fn config_parses_from_toml_and_rejects_unknown_keys() {
    let cfg: PlantConfig = toml::from_str(
        r#"model = "cartpole.xml"
           joints = ["slider", "hinge"]
           actuators = ["slide"]
           control_period = 0.02
           initial_noise = [0.01, 0.02]"#,
    )
    .expect("parses");
    assert_eq!(cfg.initial_noise, Noise::PerJoint(vec![0.01, 0.02]));
    let cfg = cfg.resolve(&PathBuf::from("/base"));
    assert_eq!(cfg.model, PathBuf::from("/base/cartpole.xml"));
    let cfg: PlantConfig = toml::from_str(
        r#"model = "/abs/cartpole.xml"
           joints = ["slider", "hinge"]
           actuators = ["slide"]
           control_period = 0.02
           initial_noise = 0"#,
    )
    .expect("parses an integer noise");
    assert_eq!(cfg.initial_noise, Noise::Uniform(0.0));
    assert_eq!(
        cfg.clone().resolve(&PathBuf::from("/base")),
        cfg,
        "absolute stays"
    );
    let bad = toml::from_str::<PlantConfig>(
        r#"model = "m.xml"
           joints = []
           actuators = []
           control_period = 0.02
           substeps = 3"#,
    );
    assert!(bad.is_err());
}

#[test]
fn reset_noise_is_bounded_and_deterministic_per_seed() {
    let mut p = plant();
    let mut distinct = std::collections::BTreeSet::new();
    for seed in 0..50 {
        p.reset(seed);
        let x = state_vector(&p.observe());
        assert!(x.iter().all(|v| v.abs() <= 0.01), "seed {seed}: {x:?}");
        distinct.insert(format!("{x:?}"));
        let mut q = plant();
        q.reset(seed);
        assert_eq!(
            state_vector(&q.observe())
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>(),
            x.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }
    assert_eq!(distinct.len(), 50, "different seeds give different states");
}

#[test]
fn same_seed_and_commands_give_bit_identical_trajectories() {
    let run = || {
        let mut p = plant();
        p.reset(7);
        let mut out = Vec::new();
        for k in 0..100 {
            let u = 10.0 * ((k as f64) * 0.37).sin();
            p.step(&[u]).expect("steps");
            out.extend(state_vector(&p.observe()).iter().map(|v| v.to_bits()));
        }
        out
    };
    assert_eq!(run(), run());
}

#[test]
fn zero_force_pole_falls_past_0_2_rad_within_2_s() {
    let mut cfg = config();
    cfg.initial_noise = Noise::Uniform(0.0);
    cfg.initial_qpos = Some(vec![0.0, 0.01]);
    let mut p = Plant::load(&cfg).expect("loads");
    p.reset(0);
    let mut fell_at = None;
    for k in 0..100 {
        p.step(&[0.0]).expect("steps");
        let obs = p.observe();
        assert!(obs.q[1] >= 0.0, "falls to the side it leans to");
        if obs.q[1] > 0.2 {
            fell_at = Some(k);
            break;
        }
    }
    let k = fell_at.expect("pole passes 0.2 rad within 100 steps (2 s)");
    eprintln!(
        "zero force: theta > 0.2 rad after {} steps ({:.2} s)",
        k + 1,
        0.02 * (k + 1) as f64
    );
}

#[test]
fn push_moves_the_cart_in_the_force_direction() {
    for sign in [1.0, -1.0] {
        let mut p = plant();
        p.reset(3);
        let x0 = p.observe().q[0];
        for _ in 0..10 {
            p.step(&[sign * 10.0]).expect("steps");
        }
        let obs = p.observe();
        assert!(sign * (obs.q[0] - x0) > 0.005, "x moved {}", obs.q[0] - x0);
        assert!(sign * obs.qd[0] > 0.0);
        assert!((obs.tau[0] - sign * 10.0).abs() < 1e-9, "tau {:?}", obs.tau);
    }
}

#[test]
fn commands_are_clamped_to_ctrlrange() {
    let traj = |u: f64| {
        let mut p = plant();
        p.reset(11);
        for _ in 0..20 {
            p.step(&[u]).expect("steps");
        }
        state_vector(&p.observe())
    };
    assert_eq!(traj(1e6), traj(10.0));
    assert_eq!(traj(-1e6), traj(-10.0));
    assert_ne!(traj(5.0), traj(10.0));
}

#[test]
fn unknown_names_are_errors_that_name_them_and_the_file() {
    for (field, name) in [
        ("joint", "nul\0joint"),
        ("joint", "nope_joint"),
        ("actuator", "nope_act"),
        ("site", "nope_site"),
    ] {
        let mut cfg = config();
        match field {
            "joint" => cfg.joints.push(name.into()),
            "actuator" => cfg.actuators.push(name.into()),
            _ => cfg.points.push(name.into()),
        }
        let err = Plant::load(&cfg).expect_err("unknown name");
        let msg = err.to_string();
        assert!(matches!(err, PlantError::UnknownName { .. }), "{msg}");
        assert!(
            msg.contains(name) && msg.contains("cartpole.xml") && msg.contains(field),
            "{msg}"
        );
    }
    let mut cfg = config();
    cfg.keyframe = Some("nokey".into());
    assert!(Plant::load(&cfg).unwrap_err().to_string().contains("nokey"));
    let mut cfg = config();
    cfg.model = PathBuf::from("/nonexistent/model.xml");
    assert!(matches!(Plant::load(&cfg), Err(PlantError::Load { .. })));
}

#[test]
fn bad_control_period_and_vector_lengths_are_errors() {
    let mut cfg = config();
    cfg.control_period = 0.025;
    assert!(matches!(
        Plant::load(&cfg),
        Err(PlantError::ControlPeriod { .. })
    ));
    cfg.control_period = 0.0;
    assert!(matches!(
        Plant::load(&cfg),
        Err(PlantError::ControlPeriod { .. })
    ));
    let mut cfg = config();
    cfg.initial_qpos = Some(vec![0.0]);
    assert!(matches!(Plant::load(&cfg), Err(PlantError::Config { .. })));
    let mut cfg = config();
    cfg.initial_noise = Noise::PerJoint(vec![0.1, 0.1, 0.1]);
    assert!(matches!(Plant::load(&cfg), Err(PlantError::Config { .. })));
}

#[test]
fn non_finite_or_misshaped_commands_are_errors_and_do_not_step() {
    let mut p = plant();
    p.reset(5);
    let before = p.observe();
    for u in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        assert!(matches!(
            p.step(&[u]),
            Err(PlantError::NonFiniteCommand { index: 0, .. })
        ));
    }
    assert!(matches!(
        p.step(&[]),
        Err(PlantError::ActionLength {
            expected: 1,
            got: 0
        })
    ));
    assert_eq!(p.observe(), before, "state unchanged");
    p.step(&[0.0]).expect("steps after a rejected command");
    assert!(p.observe().time > before.time);
}

/// A hand-tuned linear state feedback balances the pole with |u| <= 10 N from the
/// thesis' initial-state distribution: the ±10 N actuator (gear 1) keeps the task
/// controllable.
#[test]
fn pole_is_controllable_with_10_newtons() {
    let mut p = plant();
    for seed in 0..5 {
        p.reset(seed);
        let mut max_theta: f64 = 0.0;
        let mut max_u: f64 = 0.0;
        for _ in 0..100 {
            let o = p.observe();
            let u = K[0] * o.q[0] + K[1] * o.q[1] + K[2] * o.qd[0] + K[3] * o.qd[1];
            max_u = max_u.max(u.abs());
            p.step(&[u]).expect("steps");
            max_theta = max_theta.max(p.observe().q[1].abs());
        }
        eprintln!("seed {seed}: max |theta| {max_theta:.4} rad, max |u| {max_u:.2} N");
        assert!(max_theta < 0.05, "seed {seed}: max |theta| {max_theta}");
    }
}

const K: [f64; 4] = [2.0, 120.0, 4.0, 15.0];

#[test]
fn ball_and_free_joints_are_rejected_as_state_joints() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("ball.xml");
    std::fs::write(
        &path,
        r#"<mujoco><worldbody><body><joint name="b" type="ball"/>
             <geom type="sphere" size="0.1"/></body></worldbody></mujoco>"#,
    )
    .expect("write");
    let cfg = PlantConfig {
        model: path,
        joints: vec!["b".into()],
        actuators: vec![],
        points: vec![],
        control_period: 0.002,
        keyframe: None,
        initial_qpos: None,
        initial_qvel: None,
        initial_noise: Noise::Uniform(0.0),
        external: false,
    };
    let err = Plant::load(&cfg).expect_err("ball joint");
    assert!(matches!(err, PlantError::UnsupportedJoint { .. }), "{err}");
    assert!(err.to_string().contains("ball"));
}

#[test]
fn step_cost() {
    let mut p = plant();
    p.reset(1);
    let t = std::time::Instant::now();
    for k in 0..1000 {
        if p.step(&[if k % 20 < 10 { 10.0 } else { -10.0 }]).is_err() {
            p.reset(1);
        }
    }
    eprintln!(
        "cart-pole: {:.1} us per control period",
        t.elapsed().as_secs_f64() * 1e3
    );
}

/// States sampled inside a period (`[model] substate_samples`) are the states of the same
/// plant stepped with a shorter period, bit for bit, and sampling leaves the period's
/// end where it was.
#[test]
fn samples_inside_a_period_are_a_finer_steppings_states_and_change_nothing() {
    let mut coarse = config();
    coarse.control_period = 0.08;
    let mut a = Plant::load(&coarse).unwrap();
    let mut b = plant();
    a.reset(3);
    b.reset(3);
    assert_eq!(a.substeps(), 8);
    let at = a.sample_substeps(3).unwrap();
    assert_eq!(at, vec![2, 4, 6]);
    assert_eq!(a.sample_substeps(0).unwrap(), Vec::<usize>::new());
    let err = a.sample_substeps(8).unwrap_err().to_string();
    assert!(
        err.contains("model.substate_samples") && err.contains("at most 7"),
        "{err}"
    );
    let u = [6.0];
    let samples = a.step_sampled(&u, &at).unwrap();
    assert_eq!(samples.len(), 3);
    for s in &samples {
        b.step(&u).unwrap();
        assert_eq!(&state_vector(&b.observe()), s);
    }
    assert_ne!(samples[0], samples[2], "the cart moves within the period");
    b.step(&u).unwrap();
    assert_eq!(state_vector(&a.observe()), state_vector(&b.observe()));
}
