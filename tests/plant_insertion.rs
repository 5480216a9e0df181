//! Insertion plant (sim/insertion.xml, sim/insertion-obstacle.xml, thesis 4.4-4.5):
//! gravity compensation, contact robustness under the torque limits, the keyframes and
//! the requirement that a PD controller cannot solve the task.

use std::path::PathBuf;
use std::time::Instant;

use mbmpc::sim::{measure_targets, state_vector, Noise, Plant, PlantConfig};
use mujoco_rs::prelude::*;

const JOINTS: [&str; 7] = ["j1", "j2", "j3", "j4", "j5", "j6", "j7"];
const MOTORS: [&str; 7] = ["m1", "m2", "m3", "m4", "m5", "m6", "m7"];
const POINTS: [&str; 3] = ["peg_tip", "peg_middle", "peg_top"];
const LIMITS: [f64; 7] = [6.0, 6.0, 6.0, 2.0, 1.0, 1.0, 1.0];
const BLOCK: [&str; 5] = [
    "block_bottom",
    "block_wall_px",
    "block_wall_nx",
    "block_wall_py",
    "block_wall_ny",
];

fn config(file: &str) -> PlantConfig {
    PlantConfig {
        model: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("sim")
            .join(file),
        joints: JOINTS.map(String::from).to_vec(),
        actuators: MOTORS.map(String::from).to_vec(),
        points: POINTS.map(String::from).to_vec(),
        control_period: 0.05,
        keyframe: Some("start".into()),
        initial_qpos: None,
        initial_qvel: None,
        initial_noise: Noise::Uniform(0.0),
        external: false,
    }
}

fn plant(file: &str) -> Plant {
    let mut p = Plant::load(&config(file)).expect("loads");
    p.reset(0);
    p
}

/// A box geom: name, world centre, world rotation (row-major), half sizes.
type BoxGeom = (String, [f64; 3], [f64; 9], [f64; 3]);

/// The named box geoms in the current pose.
fn boxes(p: &Plant, names: &[&str]) -> Vec<BoxGeom> {
    let d = p.data();
    let m = d.model();
    names
        .iter()
        .map(|n| {
            let id = m.name_to_id(MjtObjBase::mjOBJ_GEOM, n).expect("geom");
            (
                n.to_string(),
                d.geom_xpos()[id],
                d.geom_xmat()[id],
                m.geom_size()[id],
            )
        })
        .collect()
}

/// How deep `x` is inside the box (positive inside), in metres.
fn depth_inside(x: &[f64; 3], c: &[f64; 3], r: &[f64; 9], h: &[f64; 3]) -> f64 {
    let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
    (0..3)
        .map(|j| {
            let local = r[j] * d[0] + r[3 + j] * d[1] + r[6 + j] * d[2];
            h[j] - local.abs()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Eleven points along the peg axis, tip to top.
fn peg_samples(obs_points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let (tip, top) = (obs_points[0], obs_points[2]);
    let mut out = Vec::new();
    for k in 0..=10 {
        let s = k as f64 / 10.0;
        let c = [0, 1, 2].map(|j| tip[j] + s * (top[j] - tip[j]));
        out.push(c);
    }
    out
}

fn max_penetration(p: &Plant, names: &[&str]) -> (f64, String) {
    let obs = p.observe();
    let mut worst = (f64::NEG_INFINITY, String::new());
    for (name, c, r, h) in boxes(p, names) {
        for x in peg_samples(&obs.points) {
            let d = depth_inside(&x, &c, &r, &h);
            if d > worst.0 {
                worst = (d, name.clone());
            }
        }
    }
    worst
}

#[test]
fn loads_with_thesis_dimensions() {
    let p = plant("insertion.xml");
    assert_eq!(p.state_dim(), 32);
    assert_eq!(p.action_dim(), 7);
    assert_eq!(p.ctrl_upper(), &LIMITS);
    assert_eq!(p.ctrl_lower(), &LIMITS.map(|x| -x));
    assert_eq!(p.substeps(), 25);
    assert_eq!(state_vector(&p.observe()).len(), 32);
    let o = plant("insertion-obstacle.xml");
    assert_eq!(o.state_dim(), 32);
    let m = o.data().model();
    assert!(m.name_to_id(MjtObjBase::mjOBJ_GEOM, "obstacle").is_some());
}

#[test]
fn keyframes_match_the_documented_geometry() {
    let (q_s, p_s) = measure_targets(&config("insertion.xml"), "start").expect("start");
    let (q_r, p_r) = measure_targets(&config("insertion.xml"), "inserted").expect("inserted");
    eprintln!("start    q {q_s:.4?}\n         p {p_s:.4?}");
    eprintln!("inserted q {q_r:.4?}\n         p {p_r:.4?}");
    let near = |a: &[f64], b: [f64; 3], tol: f64| (0..3).all(|j| (a[j] - b[j]).abs() < tol);
    assert!(
        near(&p_s[0..3], [0.28, 0.0, 0.03], 1e-3),
        "start tip {p_s:?}"
    );
    assert!(
        near(&p_r[0..3], [0.40, 0.0, 0.022], 1e-3),
        "inserted tip {p_r:?}"
    );
    // Vertical peg: top straight above the tip, 0.10 m.
    assert!(
        near(&p_r[6..9], [0.40, 0.0, 0.122], 1e-3),
        "inserted top {p_r:?}"
    );
    // Same targets in the obstacle variant.
    let (q_o, p_o) = measure_targets(&config("insertion-obstacle.xml"), "inserted").expect("o");
    assert_eq!((q_o, p_o), (q_r, p_r));
}

/// Whether the peg tip is in the hole: inside the hole's square and below its top.
fn tip_in_hole(tip: &[f64; 3]) -> bool {
    (tip[0] - 0.40).abs() < 0.0115 && tip[1].abs() < 0.0115 && tip[2] < 0.07
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|j| (a[j] - b[j]).powi(2)).sum::<f64>().sqrt()
}

#[test]
fn zero_torque_holds_the_start_pose_for_5_s() {
    for file in ["insertion.xml", "insertion-obstacle.xml"] {
        let mut p = plant(file);
        // Gravity does act (about 4.5 N m on the shoulder); gravcomp cancels it.
        let g = p.data().qfrc_bias()[1];
        assert!(g.abs() > 1.0, "gravity torque on j2 {g}");
        // M qacc = qfrc_passive + qfrc_actuator - qfrc_bias + ...
        assert!((p.data().qfrc_passive()[1] - g).abs() < 1e-9);
        let o0 = p.observe();
        let t = Instant::now();
        for _ in 0..100 {
            p.step(&[0.0; 7]).expect("steps");
        }
        let us = t.elapsed().as_secs_f64() * 1e6 / 100.0;
        let o = p.observe();
        let drift = (0..3)
            .map(|i| dist(&o.points[i], &o0.points[i]))
            .fold(0.0, f64::max);
        let qdrift = (0..7).map(|i| (o.q[i] - o0.q[i]).abs()).fold(0.0, f64::max);
        eprintln!(
            "{file}: zero torque 5 s: peg drift {:.3} mm, max |dq| {qdrift:.2e} rad, \
             {us:.0} us per control period ({} substeps)",
            drift * 1e3,
            p.substeps()
        );
        assert!(drift < 2e-3, "drift {drift} m");
    }
}

#[test]
fn inserted_pose_is_in_the_hole_and_held_by_gravity_compensation() {
    let mut cfg = config("insertion.xml");
    cfg.keyframe = Some("inserted".into());
    let mut p = Plant::load(&cfg).expect("loads");
    p.reset(0);
    let o = p.observe();
    for x in peg_samples(&o.points) {
        if x[2] < 0.07 {
            assert!(tip_in_hole(&x), "peg point {x:?} in the hole");
        }
    }
    let (pen, wall) = max_penetration(&p, &BLOCK[1..]);
    assert!(
        pen < -0.0099,
        "peg axis {pen} m from {wall}: peg would touch"
    );
    let gap = o.points[0][2] - 0.02;
    assert!(
        gap > 0.0 && gap < 0.005,
        "tip {gap} m above the hole bottom"
    );
    // Contacts at the nominal pose are light or absent.
    let d = p.data();
    let worst = (0..d.ncon() as usize)
        .map(|i| d.contact()[i].dist)
        .fold(0.0, f64::min);
    eprintln!(
        "inserted: {} contacts, deepest {:.2} mm",
        d.ncon(),
        worst * 1e3
    );
    assert!(worst > -1e-3);
    let tip0 = o.points[0];
    for _ in 0..40 {
        p.step(&[0.0; 7]).expect("steps");
    }
    let tip = p.observe().points[0];
    eprintln!(
        "inserted: zero torque 2 s tip drift {:.3} mm",
        dist(&tip, &tip0) * 1e3
    );
    assert!(dist(&tip, &tip0) < 2e-3 && tip_in_hole(&tip));
}

/// Soft-contact penetration allowed for the peg's end faces (m); a point on the peg's axis
/// deeper than this inside a box means the peg is passing through it.
const PASS_THROUGH: f64 = 0.005;

/// Runs `policy` for 100 control steps (5 s) and checks that no point of the peg's axis
/// (tip, top and nine between) ever gets deeper than [`PASS_THROUGH`] into a block box
/// (for a point off the end faces that means 15 mm into the wall) and nothing is NaN. Returns the deepest axis point (m, negative = outside) and the final observation.
fn run_checked(
    file: &str,
    names: &[&str],
    steps: usize,
    mut policy: impl FnMut(usize, &mbmpc::sim::Observation) -> [f64; 7],
) -> (f64, mbmpc::sim::Observation) {
    let mut p = plant(file);
    let mut worst: f64 = f64::NEG_INFINITY;
    let mut busy = std::time::Duration::ZERO;
    for k in 0..steps {
        let u = policy(k, &p.observe());
        let t = Instant::now();
        p.step(&u)
            .unwrap_or_else(|e| panic!("{file} step {k}: {e}"));
        busy += t.elapsed();
        let o = p.observe();
        assert!(state_vector(&o).iter().all(|x| x.is_finite()));
        let (pen, wall) = max_penetration(&p, names);
        assert!(
            pen < PASS_THROUGH,
            "{file} step {k}: peg axis {pen} m inside {wall}"
        );
        worst = worst.max(pen);
    }
    eprintln!(
        "{file}: {:.0} us per control period in motion",
        busy.as_secs_f64() * 1e4
    );
    (worst, p.observe())
}

#[test]
fn full_torques_never_push_the_peg_through_the_block() {
    let (q_r, _) = measure_targets(&config("insertion.xml"), "inserted").expect("targets");
    let mut names = BLOCK.to_vec();
    names.push("obstacle");
    for (file, names) in [
        ("insertion.xml", &BLOCK[..]),
        ("insertion-obstacle.xml", &names[..]),
    ] {
        // Bang-bang at the full limits toward the inserted pose: straight into the wall.
        let (pen, o) = run_checked(file, names, 100, |_, o| {
            std::array::from_fn(|i| LIMITS[i] * (q_r[i] - o.q[i]).signum())
        });
        eprintln!(
            "{file}: bang-bang toward q_r: deepest axis point {:.2} mm inside, tip {:.3?}",
            pen * 1e3,
            o.points[0]
        );
        assert!(!tip_in_hole(&o.points[0]));
        // Constant full torques of varying signs.
        for pattern in 0..8u32 {
            let u: [f64; 7] = std::array::from_fn(|i| {
                let s = if (pattern >> (i % 3)) & 1 == 0 {
                    1.0
                } else {
                    -1.0
                };
                s * LIMITS[i] * if i % 2 == 0 { 1.0 } else { -1.0 }
            });
            run_checked(file, names, 100, |_, _| u);
        }
        // Seeded random bang-bang, switching every 3 steps.
        let mut state = 12345u64;
        let mut u = [0.0; 7];
        run_checked(file, names, 100, |k, _| {
            if k % 3 == 0 {
                for (i, ui) in u.iter_mut().enumerate() {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    *ui = if state >> 63 == 0 {
                        LIMITS[i]
                    } else {
                        -LIMITS[i]
                    };
                }
            }
            u
        });
    }
}

/// Thesis 4.4.1's PD (Kp 10, Kd 3) toward the inserted pose must not solve the task:
/// the direct path runs through the block's wall.
#[test]
fn pd_toward_the_inserted_pose_hits_the_block() {
    let (q_r, p_r) = measure_targets(&config("insertion.xml"), "inserted").expect("targets");
    let target_tip = [p_r[0], p_r[1], p_r[2]];
    for file in ["insertion.xml", "insertion-obstacle.xml"] {
        let mut names = BLOCK.to_vec();
        names.push("obstacle");
        let names = if file == "insertion.xml" {
            &BLOCK[..]
        } else {
            &names[..]
        };
        let mut min_dist = f64::INFINITY;
        let (_, o) = run_checked(file, names, 100, |_, o| {
            min_dist = min_dist.min(dist(&o.points[0], &target_tip));
            std::array::from_fn(|i| 10.0 * (q_r[i] - o.q[i]) - 3.0 * o.qd[i])
        });
        let qerr = (0..7)
            .map(|i| (q_r[i] - o.q[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        eprintln!(
            "{file}: PD after 5 s: tip {:.4?}, {:.1} mm from the target (closest {:.1} mm), |q - q_r| {qerr:.3} rad",
            o.points[0],
            dist(&o.points[0], &target_tip) * 1e3,
            min_dist * 1e3
        );
        assert!(
            !tip_in_hole(&o.points[0]),
            "PD inserted the peg: {:?}",
            o.points[0]
        );
        assert!(dist(&o.points[0], &target_tip) > 0.03);
    }
}

#[test]
fn noisy_resets_and_contact_rich_runs_are_deterministic() {
    let (q_r, _) = measure_targets(&config("insertion.xml"), "inserted").expect("targets");
    let run = || {
        let mut cfg = config("insertion.xml");
        cfg.initial_noise = Noise::Uniform(0.01);
        let mut p = Plant::load(&cfg).expect("loads");
        p.reset(42);
        let mut bits = Vec::new();
        for _ in 0..60 {
            let o = p.observe();
            let u: [f64; 7] = std::array::from_fn(|i| LIMITS[i] * (q_r[i] - o.q[i]).signum());
            p.step(&u).expect("steps");
            bits.extend(state_vector(&p.observe()).iter().map(|x| x.to_bits()));
        }
        bits
    };
    assert_eq!(run(), run());
}

/// Elbow-up inverse kinematics of the planar chain (j1 = j3 = j5 = j7 = 0) for a vertical
/// peg with its tip at (x, 0, z): the geometry documented in sim/insertion.xml.
fn planar_ik(x: f64, z: f64) -> [f64; 7] {
    let (l, shoulder_z, wrist_to_tip) = (0.25, 0.35, 0.16);
    let (dx, dz) = (x, z + wrist_to_tip - shoulder_z);
    let d = dx.hypot(dz);
    let phi = dx.atan2(dz);
    let alpha = (d / (2.0 * l)).acos();
    let (phi1, phi2) = (phi - alpha, phi + alpha);
    [
        0.0,
        phi1,
        0.0,
        phi2 - phi1,
        0.0,
        std::f64::consts::PI - phi2,
        0.0,
    ]
}

/// The task is solvable within the torque limits: the same PD (Kp 10, Kd 3) through
/// waypoints over the wall and down into the hole inserts the peg (in 200 steps, 10 s:
/// the PD waits at every waypoint; a planner using the full torques is faster), so the
/// hole's 3 mm clearance and the contact model let a peg in. In the obstacle variant the
/// waypoints go over the obstacle wall as well.
#[test]
fn pd_through_waypoints_over_the_wall_inserts_the_peg() {
    let (q_r, p_r) = measure_targets(&config("insertion.xml"), "inserted").expect("targets");
    // The keyframe "inserted" is a swivelled configuration; the planar chain's elbow-up
    // solution puts the peg at the same points.
    let ik = planar_ik(p_r[0], p_r[2]);
    let mut probe = plant("insertion.xml");
    probe.set_state(&ik, &[0.0; 7]).expect("state");
    let planar = probe.observe().points;
    for (i, pt) in planar.iter().enumerate() {
        let target = [p_r[3 * i], p_r[3 * i + 1], p_r[3 * i + 2]];
        assert!(dist(pt, &target) < 2e-4, "{pt:?} vs {target:?}");
    }
    assert!(
        (0..7).map(|i| (ik[i] - q_r[i]).abs()).fold(0.0, f64::max) > 0.5,
        "q_r {q_r:?} is the planar pose"
    );
    for (file, height) in [("insertion.xml", 0.10), ("insertion-obstacle.xml", 0.15)] {
        // Up, over, then straight down in 1 cm steps (a joint-space PD between two far
        // poses does not move the tip along a straight line).
        let mut waypoints = vec![planar_ik(0.28, height), planar_ik(0.40, height)];
        let mut z = height - 0.01;
        while z > p_r[2] {
            waypoints.push(planar_ik(0.40, z));
            z -= 0.01;
        }
        waypoints.push(ik);
        let mut names = BLOCK.to_vec();
        names.push("obstacle");
        let names = if file == "insertion.xml" {
            &BLOCK[..]
        } else {
            &names[..]
        };
        let mut w = 0;
        let mut reached = Vec::new();
        let (_, o) = run_checked(file, names, 200, |k, o| {
            let q_w = waypoints[w];
            let err = (0..7).map(|i| (q_w[i] - o.q[i]).abs()).fold(0.0, f64::max);
            let speed = o.qd.iter().fold(0.0, |m: f64, v| m.max(v.abs()));
            if w + 1 < waypoints.len() && err < 0.01 && speed < 0.2 {
                reached.push(k);
                w += 1;
            }
            let q_w = waypoints[w];
            std::array::from_fn(|i| 10.0 * (q_w[i] - o.q[i]) - 3.0 * o.qd[i])
        });
        let tip = o.points[0];
        eprintln!(
            "{file}: waypoint PD: waypoints reached at steps {reached:?}, final tip {tip:.4?}, \
             {:.1} mm from the target",
            dist(&tip, &[p_r[0], p_r[1], p_r[2]]) * 1e3
        );
        assert!(tip_in_hole(&tip) && tip[2] < 0.03, "not inserted: {tip:?}");
    }
}

/// Gravity compensation holds the arm anywhere, not only at the start pose: random poses
/// (±0.4 rad about a raised pose, at rest) drift less than 1 mm in 5 s at zero torque.
#[test]
fn zero_torque_holds_random_poses() {
    let mut p = plant("insertion.xml");
    let raised = planar_ik(0.30, 0.20);
    let mut state = 99u64;
    for trial in 0..5 {
        let q: Vec<f64> = raised
            .iter()
            .map(|&x| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                x + 0.8 * ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5)
            })
            .collect();
        p.set_state(&q, &[0.0; 7]).expect("state");
        let o0 = p.observe();
        for _ in 0..100 {
            p.step(&[0.0; 7]).expect("steps");
        }
        let o = p.observe();
        let drift = (0..3)
            .map(|i| dist(&o.points[i], &o0.points[i]))
            .fold(0.0, f64::max);
        eprintln!(
            "random pose {trial}: zero-torque drift {:.4} mm",
            drift * 1e3
        );
        assert!(drift < 1e-3, "pose {q:?}: drift {drift} m");
    }
}

#[test]
fn a_freshly_loaded_plant_observes_its_nominal_state() {
    let p = Plant::load(&config("insertion.xml")).expect("loads");
    let tip = p.observe().points[0];
    assert!(dist(&tip, &[0.28, 0.0, 0.03]) < 1e-3, "{tip:?}");
}
