//! `mbmpc control`: the controller process. On each `robot_state_t` it publishes the
//! `robot_command_t` answering the same seq, with its compute time; it follows the
//! policy of each `episode_control_t`, and loads the model of each `model_update_t`
//! (echoing accepted or rejected on MODEL_STATUS).

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Result;

use crate::config::{Config, PolicyKind};
use crate::controller::Controller;
use crate::msg::{episode_control_t, model_update_t, robot_command_t, robot_state_t};
use crate::proc::{self, Heartbeat};

/// The model's state vector of a state message, or why it does not fit the task.
pub fn state_vector(msg: &robot_state_t, joints: usize, points: usize) -> Result<Vec<f64>, String> {
    check_shape(msg, joints, points)?;
    let mut x = Vec::with_capacity(2 * joints + 6 * points);
    x.extend_from_slice(&msg.joint_position);
    x.extend_from_slice(&msg.joint_velocity);
    for p in &msg.point_position {
        x.extend_from_slice(p);
    }
    for p in &msg.point_velocity {
        x.extend_from_slice(p);
    }
    Ok(x)
}

/// Whether a state message has the task's `joints` and `points`, or why not.
pub fn check_shape(msg: &robot_state_t, joints: usize, points: usize) -> Result<(), String> {
    if msg.joint_position.len() != joints || msg.joint_velocity.len() != joints {
        return Err(format!(
            "state has {} joints, the task {joints}",
            msg.joint_position.len()
        ));
    }
    if msg.point_position.len() != points || msg.point_velocity.len() != points {
        return Err(format!(
            "state has {} points, the task {points}",
            msg.point_position.len()
        ));
    }
    Ok(())
}

/// Loads and checks a model file for the controller; the error says why it was refused.
/// With `[model] ensemble = N` it loads the N member files ([`crate::model::member_path`]).
pub fn load_model(controller: &mut Controller, path: &Path) -> Result<(), String> {
    let cfg = &controller.config().model;
    let model = crate::model::file::load_ensemble(path, cfg.ensemble)
        .map_err(|e| e.to_string())?
        .with_spread(cfg.ensemble_spread);
    controller.set_ensemble(model)
}

pub fn run(config: &Config) -> Result<()> {
    let mut controller = Controller::new(config)?;
    let mut lcm = proc::open_lcm(config)?;
    let ch = config.lcm.channels();
    let episodes = lcm.subscribe::<episode_control_t>(&ch.episode)?;
    let states = lcm.subscribe_with_capacity::<robot_state_t>(&ch.state, 1000)?;
    let models = lcm.subscribe::<model_update_t>(&ch.model)?;
    let mut hb = Heartbeat::start(&lcm, &ch, "control");
    let joints = config.plant.joints.len();
    let points = config.plant.points.len();

    // The episode being answered, and the last command sent (re-sent on a repeated state).
    let mut current: Option<(i32, i32)> = None;
    let mut pending_episodes: HashMap<(i32, i32), (PolicyKind, u64)> = HashMap::new();
    let mut last: Option<robot_command_t> = None;
    let mut held: Vec<robot_state_t> = Vec::new();
    let mut rejected_states: u64 = 0;

    let result = (|| -> Result<()> {
        while proc::turn(&mut lcm, &mut hb, Duration::from_millis(20))? {
            while let Some(ctl) = episodes.pop() {
                match ctl.action {
                    episode_control_t::ACTION_RESET => {
                        let policy =
                            PolicyKind::from_code(ctl.policy).unwrap_or(PolicyKind::Random);
                        pending_episodes
                            .insert((ctl.iteration, ctl.episode), (policy, ctl.seed as u64));
                    }
                    episode_control_t::ACTION_SHUTDOWN => return Ok(()),
                    _ => {}
                }
            }
            while let Some(update) = models.pop() {
                if update.status != model_update_t::STATUS_NEW {
                    continue;
                }
                let mut reply = update.clone();
                reply.utime = proc::now_us();
                match load_model(&mut controller, Path::new(&update.model_path)) {
                    Ok(()) => {
                        reply.status = model_update_t::STATUS_ACCEPTED;
                    }
                    Err(why) => {
                        eprintln!(
                            "control: rejected model {}: {why}; keeping the previous one",
                            update.model_path
                        );
                        reply.status = model_update_t::STATUS_REJECTED;
                        reply.message = why;
                    }
                }
                lcm.publish(&ch.model_status, &reply)?;
            }

            held.extend(std::iter::from_fn(|| states.pop()));
            let mut keep = Vec::new();
            for st in held.drain(..) {
                if st.status != robot_state_t::STATUS_RUNNING {
                    continue;
                }
                let key = (st.iteration, st.episode);
                if current != Some(key) {
                    match pending_episodes.remove(&key) {
                        Some((policy, seed)) => {
                            controller.begin_episode(policy, seed);
                            current = Some(key);
                            last = None;
                        }
                        None => {
                            // Its episode message has not arrived yet: answer later.
                            if keep.len() < 64 {
                                keep.push(st);
                            }
                            continue;
                        }
                    }
                }
                if let Some(prev) = &last {
                    if prev.seq == st.seq {
                        // The plant re-sent a state: answer with the same command.
                        lcm.publish(&ch.command, prev)?;
                        continue;
                    }
                    if st.seq < prev.seq {
                        rejected_states += 1;
                        continue;
                    }
                }
                let started = Instant::now();
                let (u, policy, predicted_cost) = match state_vector(&st, joints, points) {
                    Ok(x) => {
                        let a = controller.act(&x);
                        (a.u, a.policy, a.predicted_cost)
                    }
                    Err(why) => {
                        rejected_states += 1;
                        eprintln!("control: {why}; sending zero torque");
                        let mut u = vec![0.0; config.action_dim()];
                        config.task.clamp_action(&mut u);
                        (u, crate::controller::POLICY_FALLBACK, 0.0)
                    }
                };
                let cmd = robot_command_t {
                    utime: proc::now_us(),
                    seq: st.seq,
                    iteration: st.iteration,
                    episode: st.episode,
                    num_joints: u.len() as i32,
                    joint_torque: u,
                    policy,
                    compute_us: started.elapsed().as_micros() as i64,
                    predicted_cost,
                };
                lcm.publish(&ch.command, &cmd)?;
                last = Some(cmd);
            }
            held = keep;
        }
        Ok(())
    })();
    if rejected_states > 0 {
        eprintln!("control: {rejected_states} stale or malformed states");
    }
    let dropped = states.dropped() + episodes.dropped() + models.dropped();
    if dropped > 0 {
        eprintln!("control: {dropped} malformed messages dropped");
    }
    proc::report_errors(&lcm, &hb, result)
}
