//! `mbmpc sim`: the plant process. Publishes `robot_state_t` every control step, applies
//! `robot_command_t` torques, resets on `episode_control_t`. Speaks only the state /
//! command / episode protocol, so a real robot bridge can take its place.
//!
//! Lock-step: state k is published and the plant waits for the command answering k
//! (re-publishing k every `resend_ms`, giving up after `command_timeout_ms`). Real-time:
//! the plant steps on the wall clock and applies the latest command (zero-order hold);
//! a command older than `command_timeout_ms` is not applied (zero torque, a fault).

use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::config::{Config, StepMode};
use crate::msg::{episode_control_t, robot_command_t, robot_state_t, robot_substates_t};
use crate::proc::{self, Heartbeat};
use crate::seeds::{stream_seed, Stream};
use crate::sim::plant::{Observation, Plant};

/// The episode being stepped.
struct Episode {
    iteration: i32,
    episode: i32,
    steps: i64,
    seq: i64,
    started: Instant,
    /// When the current state was last published (lock-step resend).
    sent: Instant,
    /// When the current state was first published (lock-step timeout).
    first_sent: Instant,
    faults: i32,
    deadline_misses: i32,
    /// Seq of the command applied over the last step (-1: none, zero torque).
    applied: i64,
    /// Real time: the latest command for this episode and when it arrived.
    latest: Option<(robot_command_t, Instant)>,
    next_tick: Instant,
}

/// Runs the plant until SHUTDOWN or a signal.
pub fn run(config: &Config) -> Result<()> {
    let mut plant = Plant::load(&config.plant)
        .with_context(|| format!("loading plant model {}", config.plant.model.display()))?;
    let mut lcm = proc::open_lcm(config)?;
    let ch = config.lcm.channels();
    let episodes = lcm.subscribe::<episode_control_t>(&ch.episode)?;
    let commands = lcm.subscribe_with_capacity::<robot_command_t>(&ch.command, 1000)?;
    let mut hb = Heartbeat::start(&lcm, &ch, "sim");
    let period = Duration::from_secs_f64(plant.control_period());
    let resend = Duration::from_millis(config.lcm.resend_ms.max(1));
    let timeout = Duration::from_millis(config.lcm.command_timeout_ms.max(1));
    let m = plant.action_dim();
    // The substeps after which each period is sampled (`[model] substate_samples`).
    let at = plant.sample_substeps(config.model.substate_samples)?;
    let fractions: Vec<f64> = at
        .iter()
        .map(|&d| d as f64 / plant.substeps() as f64)
        .collect();
    let mut current: Option<Episode> = None;
    // The episode that ended and its last state's status: that state is published again
    // every `resend_ms` until the next episode control, so that a lost last state (or a
    // lost report, which the logger sends again on it) cannot stall the run.
    let mut ended: Option<(Episode, i8)> = None;
    let mut stale_commands: u64 = 0;

    let result = (|| -> Result<()> {
        loop {
            let wait = match (&current, config.lcm.mode) {
                (Some(ep), StepMode::Realtime) => {
                    ep.next_tick.saturating_duration_since(Instant::now())
                }
                _ => Duration::from_millis(20),
            };
            if !proc::turn(&mut lcm, &mut hb, wait.min(Duration::from_millis(20)))? {
                return Ok(());
            }

            while let Some(ctl) = episodes.pop() {
                ended = None;
                match ctl.action {
                    episode_control_t::ACTION_RESET => {
                        plant.reset(stream_seed(ctl.seed as u64, Stream::InitialState));
                        let now = Instant::now();
                        let ep = Episode {
                            iteration: ctl.iteration,
                            episode: ctl.episode,
                            steps: ctl.steps.max(1) as i64,
                            seq: 0,
                            started: now,
                            sent: now,
                            first_sent: now,
                            faults: 0,
                            deadline_misses: 0,
                            applied: -1,
                            latest: None,
                            next_tick: now + period,
                        };
                        publish(
                            &lcm,
                            &ch.state,
                            config,
                            &plant,
                            &ep,
                            robot_state_t::STATUS_RUNNING,
                        )?;
                        current = Some(ep);
                    }
                    episode_control_t::ACTION_STOP => {
                        if let Some(mut ep) = current.take() {
                            publish(
                                &lcm,
                                &ch.state,
                                config,
                                &plant,
                                &ep,
                                robot_state_t::STATUS_DONE,
                            )?;
                            ep.sent = Instant::now();
                            ended = Some((ep, robot_state_t::STATUS_DONE));
                        }
                    }
                    episode_control_t::ACTION_SHUTDOWN => return Ok(()),
                    other => eprintln!("sim: ignoring episode action {other}"),
                }
            }

            let Some(ep) = current.as_mut() else {
                // Commands for a finished episode are late answers: drop them.
                while commands.pop().is_some() {
                    stale_commands += 1;
                }
                if let Some((ep, status)) = ended.as_mut() {
                    if ep.sent.elapsed() > resend {
                        ep.sent = Instant::now();
                        publish(&lcm, &ch.state, config, &plant, ep, *status)?;
                    }
                }
                continue;
            };

            match config.lcm.mode {
                StepMode::Lockstep => {
                    let mut answer = None;
                    while let Some(cmd) = commands.pop() {
                        if cmd.iteration == ep.iteration
                            && cmd.episode == ep.episode
                            && cmd.seq == ep.seq
                        {
                            answer = Some(cmd);
                        } else {
                            stale_commands += 1;
                        }
                    }
                    if let Some(cmd) = answer {
                        let u = command_torques(&cmd, m, &mut ep.faults, &mut ep.applied);
                        let (status, samples) = advance(&mut plant, ep, &u, config, &at);
                        publish_samples(&lcm, &ch.substates, &plant, ep, &fractions, samples)?;
                        publish(&lcm, &ch.state, config, &plant, ep, status)?;
                        if status != robot_state_t::STATUS_RUNNING {
                            ended = current.take().map(|ep| (ep, status));
                        }
                    } else if ep.first_sent.elapsed() > timeout {
                        ep.faults += 1;
                        eprintln!(
                            "sim: no command for iteration {} episode {} seq {} within {} ms; ending the episode as a fault",
                            ep.iteration, ep.episode, ep.seq, config.lcm.command_timeout_ms
                        );
                        publish(
                            &lcm,
                            &ch.state,
                            config,
                            &plant,
                            ep,
                            robot_state_t::STATUS_FAULT,
                        )?;
                        ended = current.take().map(|ep| (ep, robot_state_t::STATUS_FAULT));
                    } else if ep.sent.elapsed() > resend {
                        ep.sent = Instant::now();
                        publish(
                            &lcm,
                            &ch.state,
                            config,
                            &plant,
                            ep,
                            robot_state_t::STATUS_RUNNING,
                        )?;
                    }
                }
                StepMode::Realtime => {
                    while let Some(cmd) = commands.pop() {
                        if cmd.iteration == ep.iteration
                            && cmd.episode == ep.episode
                            && cmd.seq <= ep.seq
                        {
                            let newer = ep.latest.as_ref().is_none_or(|(l, _)| cmd.seq > l.seq);
                            if newer {
                                ep.latest = Some((cmd, Instant::now()));
                            }
                        } else {
                            stale_commands += 1;
                        }
                    }
                    let now = Instant::now();
                    if now >= ep.next_tick {
                        if now > ep.next_tick + period {
                            ep.deadline_misses += 1;
                        }
                        let fresh = ep
                            .latest
                            .as_ref()
                            .filter(|(_, at)| now.duration_since(*at) <= timeout)
                            .map(|(c, _)| c.clone());
                        let u = match fresh {
                            Some(c) => {
                                if c.seq != ep.seq {
                                    // The controller missed this period: hold its last command.
                                    ep.deadline_misses += 1;
                                }
                                command_torques(&c, m, &mut ep.faults, &mut ep.applied)
                            }
                            None => {
                                ep.faults += 1;
                                ep.applied = -1;
                                vec![0.0; m]
                            }
                        };
                        ep.next_tick += period;
                        if ep.next_tick < now {
                            ep.next_tick = now + period;
                        }
                        let (status, samples) = advance(&mut plant, ep, &u, config, &at);
                        publish_samples(&lcm, &ch.substates, &plant, ep, &fractions, samples)?;
                        publish(&lcm, &ch.state, config, &plant, ep, status)?;
                        if status != robot_state_t::STATUS_RUNNING {
                            ended = current.take().map(|ep| (ep, status));
                        }
                    }
                }
            }
        }
    })();
    if stale_commands > 0 {
        eprintln!("sim: {stale_commands} stale or duplicate commands dropped");
    }
    let dropped = episodes.dropped() + commands.dropped();
    if dropped > 0 {
        eprintln!("sim: {dropped} malformed messages dropped");
    }
    proc::report_errors(&lcm, &hb, result)
}

/// The torques of a command, or zeros (a counted fault) when it is malformed; records
/// which command was applied.
fn command_torques(
    cmd: &robot_command_t,
    m: usize,
    faults: &mut i32,
    applied: &mut i64,
) -> Vec<f64> {
    if cmd.joint_torque.len() != m || cmd.joint_torque.iter().any(|v| !v.is_finite()) {
        *faults += 1;
        *applied = -1;
        vec![0.0; m]
    } else {
        *applied = cmd.seq;
        cmd.joint_torque.clone()
    }
}

/// Steps the plant one control period; returns the status of the new state.
/// With `at`, also the states sampled inside the period ([`Plant::step_sampled`]).
fn advance(
    plant: &mut Plant,
    ep: &mut Episode,
    u: &[f64],
    config: &Config,
    at: &[usize],
) -> (i8, Vec<Vec<f64>>) {
    let samples = match plant.step_sampled(u, at) {
        Ok(samples) => samples,
        Err(e) => {
            eprintln!("sim: {e}");
            ep.seq += 1;
            return (robot_state_t::STATUS_FAULT, Vec::new());
        }
    };
    ep.seq += 1;
    let now = Instant::now();
    ep.sent = now;
    ep.first_sent = now;
    let x = crate::sim::plant::state_vector(&plant.observe());
    let status = if ep.seq >= ep.steps || config.task.terminated(&x) {
        robot_state_t::STATUS_DONE
    } else {
        robot_state_t::STATUS_RUNNING
    };
    (status, samples)
}

/// Publishes the states sampled inside the period that ended at `ep.seq` (nothing when
/// there are none), before the state that ends it.
fn publish_samples(
    lcm: &crate::lcm::transport::Lcm,
    channel: &str,
    plant: &Plant,
    ep: &Episode,
    fractions: &[f64],
    samples: Vec<Vec<f64>>,
) -> Result<()> {
    if samples.is_empty() || samples.len() != fractions.len() {
        return Ok(());
    }
    let msg = robot_substates_t {
        utime: (plant.data().time() * 1e6).round() as i64,
        seq: ep.seq,
        iteration: ep.iteration,
        episode: ep.episode,
        num_samples: samples.len() as i32,
        fraction: fractions.to_vec(),
        state_dim: samples[0].len() as i32,
        state: samples,
    };
    lcm.publish(channel, &msg)
        .with_context(|| format!("publishing substates on {channel}"))?;
    Ok(())
}

/// The state message of the plant's current state.
pub fn state_message(
    obs: &Observation,
    ep_iteration: i32,
    ep_episode: i32,
    seq: i64,
) -> robot_state_t {
    let nj = obs.q.len();
    let np = obs.points.len();
    robot_state_t {
        utime: (obs.time * 1e6).round() as i64,
        seq,
        iteration: ep_iteration,
        episode: ep_episode,
        num_joints: nj as i32,
        joint_position: obs.q.clone(),
        joint_velocity: obs.qd.clone(),
        joint_torque_measured: obs.tau.clone(),
        num_points: np as i32,
        point_position: obs.points.clone(),
        point_velocity: obs.point_vel.clone(),
        status: robot_state_t::STATUS_RUNNING,
        faults: 0,
        deadline_misses: 0,
        command_seq: -1,
    }
}

fn publish(
    lcm: &crate::lcm::transport::Lcm,
    channel: &str,
    _config: &Config,
    plant: &Plant,
    ep: &Episode,
    status: i8,
) -> Result<()> {
    let mut msg = state_message(&plant.observe(), ep.iteration, ep.episode, ep.seq);
    msg.status = status;
    msg.faults = ep.faults;
    msg.deadline_misses = ep.deadline_misses;
    msg.command_seq = if ep.seq == 0 { -1 } else { ep.applied };
    let _ = ep.started;
    lcm.publish(channel, &msg)
        .with_context(|| format!("publishing state on {channel}"))?;
    Ok(())
}
