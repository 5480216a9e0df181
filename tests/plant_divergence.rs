//! Divergence detection, alone in its test binary: it installs mujoco-rs's logging hook
//! (which needs no other thread to be using MuJoCo) so that MuJoCo's instability warning
//! goes to the `log` crate instead of a MUJOCO_LOG.TXT in the working directory.

use mbmpc::sim::{state_vector, Noise, Plant, PlantConfig, PlantError};

/// A model whose acceleration exceeds MuJoCo's limit makes MuJoCo warn (BADQACC) and
/// reset its data; the plant reports that as `Diverged`, and recovers after a reset.
#[test]
fn divergence_is_reported() {
    // SAFETY: the only test in this binary; no other thread uses MuJoCo yet.
    unsafe { mujoco_rs::prelude::install_logging_hook() };
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("explode.xml");
    std::fs::write(
        &path,
        r#"<mujoco><option timestep="0.01"/><worldbody><body>
             <joint name="x" type="slide" axis="1 0 0"/>
             <geom type="sphere" size="0.1" mass="1"/></body></worldbody>
           <actuator><motor name="m" joint="x" gear="1e12" ctrlrange="-1 1"/></actuator>
           </mujoco>"#,
    )
    .expect("write");
    let cfg = PlantConfig {
        model: path,
        joints: vec!["x".into()],
        actuators: vec!["m".into()],
        points: vec![],
        control_period: 0.02,
        keyframe: None,
        initial_qpos: None,
        initial_qvel: None,
        initial_noise: Noise::Uniform(0.0),
        external: false,
    };
    let mut p = Plant::load(&cfg).expect("loads");
    p.reset(0);
    let err = p.step(&[1.0]).expect_err("diverges");
    assert!(matches!(err, PlantError::Diverged { .. }), "{err}");
    p.reset(0);
    p.step(&[0.0]).expect("steps after reset");
    assert!(state_vector(&p.observe()).iter().all(|x| x.is_finite()));
}
