//! The controller FMU's slave: [`crate::controller::Controller`] (the same planner and
//! model code as `mbmpc control`) sampled every control period of the task.
//!
//! Timing: the controller replans at each control tick `t0 + k·T` that falls in the
//! communication step `[t, t + h)`, from the inputs the master set before the step (FMI
//! co-simulation inputs are constant over a step), and holds that action until the next
//! tick; the outputs after `doStep(t, h)` are the action of the last tick in the step. A
//! step shorter than T holds the action; a step that is not a multiple of T replans at the
//! ticks inside it; a step of several periods replans several times on the same input
//! (a closed loop should use h = T).
//!
//! With the `lcm_url` parameter set (default empty: off), every replanning is mirrored on
//! LCM as a `robot_state_t` (the inputs) on `MBMPC_FMU_STATE` and a `robot_command_t`
//! (the outputs) on `MBMPC_FMU_COMMAND`, so that lcm-spy can watch an FMI co-simulation.
//! A thread of its own publishes; the step hands it the messages through a bounded queue
//! and never waits (a full queue drops the pair and counts it).

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use serde::Deserialize;

use super::instance::Slave;
use super::vars::{Causality, Value, VarList, Variability};
use super::FmuError;
use crate::config::{Config, PolicyKind};
use crate::controller::Controller;
use crate::msg::{robot_command_t, robot_state_t};
use crate::planner::PlannerConfig;

/// The value references of the controller FMU.
#[derive(Debug, Clone)]
pub struct Layout {
    pub x: Vec<u32>,
    pub u: Vec<u32>,
    pub compute_time: u32,
    pub predicted_cost: u32,
    pub planner_kind: u32,
    pub samples: u32,
    pub horizon: u32,
    pub iterations: u32,
    pub seed: u32,
    pub episode_seed: u32,
    pub lcm_url: u32,
}

/// The channels of the LCM mirror (not the experiment's: a running `mbmpc sim` must not
/// take the mirrored commands for its own).
pub const MIRROR_STATE: &str = "MBMPC_FMU_STATE";
pub const MIRROR_COMMAND: &str = "MBMPC_FMU_COMMAND";

/// Publishes mirrored messages from a thread of its own.
struct Mirror {
    tx: SyncSender<(robot_state_t, robot_command_t)>,
    dropped: u64,
}

impl Mirror {
    fn start(url: &str) -> Result<Mirror, String> {
        crate::lcm::transport::validate_url(url).map_err(|e| format!("lcm_url: {e}"))?;
        let (tx, rx) = sync_channel::<(robot_state_t, robot_command_t)>(256);
        let (ready_tx, ready_rx) = sync_channel::<Result<(), String>>(1);
        let url = url.to_string();
        std::thread::Builder::new()
            .name("fmu-lcm-mirror".into())
            .spawn(move || {
                let lcm = match crate::lcm::transport::Lcm::new(Some(&url)) {
                    Ok(l) => l,
                    Err(e) => {
                        let _ = ready_tx.send(Err(format!("lcm_url {url}: {e}")));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(()));
                // Ends when the slave (the sender) is dropped.
                while let Ok((st, cmd)) = rx.recv() {
                    let _ = lcm.publish(MIRROR_STATE, &st);
                    let _ = lcm.publish(MIRROR_COMMAND, &cmd);
                }
            })
            .map_err(|e| format!("cannot start the LCM mirror: {e}"))?;
        match ready_rx.recv_timeout(Duration::from_secs(5)) {
            Ok(Ok(())) => Ok(Mirror { tx, dropped: 0 }),
            Ok(Err(e)) => Err(e),
            Err(_) => Err("the LCM mirror did not start".into()),
        }
    }

    fn send(&mut self, st: robot_state_t, cmd: robot_command_t) {
        match self.tx.try_send((st, cmd)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => self.dropped += 1,
        }
    }
}

fn planner_numbers(p: &PlannerConfig) -> (&'static str, usize, usize, usize) {
    match p {
        PlannerConfig::RandomShooting {
            horizon, samples, ..
        } => ("random_shooting", *samples, *horizon, 0),
        PlannerConfig::Cem {
            horizon,
            samples,
            iterations,
            ..
        } => ("cem", *samples, *horizon, *iterations),
        PlannerConfig::Gradient { horizon, steps, .. } => ("gradient", 0, *horizon, *steps),
    }
}

/// The controller FMU's variables for a task.
pub fn variables(config: &Config) -> (VarList, Layout) {
    let mut l = VarList::new();
    let x = l.add_state(&config.state_names(), Causality::Input);
    let u = config
        .action_names()
        .iter()
        .map(|n| {
            l.add(
                n,
                Causality::Output,
                Variability::Discrete,
                Value::Real(0.0),
                "actuator command (N or N m), held over a control period",
            )
        })
        .collect();
    let compute_time = l.add(
        "compute_time",
        Causality::Output,
        Variability::Discrete,
        Value::Real(0.0),
        "wall-clock time of the last replanning, s",
    );
    let predicted_cost = l.add(
        "predicted_cost",
        Causality::Output,
        Variability::Discrete,
        Value::Real(0.0),
        "the planner's predicted cost over its horizon at the last replanning",
    );
    let (kind, k, h, it) = planner_numbers(&config.planner);
    let planner_kind = l.add(
        "planner_kind",
        Causality::Parameter,
        Variability::Fixed,
        Value::String(kind.into()),
        "random_shooting, cem or gradient",
    );
    let samples = l.add(
        "K",
        Causality::Parameter,
        Variability::Fixed,
        Value::Integer(k as i32),
        "sampled action sequences per iteration (random_shooting, cem; 0: the config's)",
    );
    let horizon = l.add(
        "H",
        Causality::Parameter,
        Variability::Fixed,
        Value::Integer(h as i32),
        "planning horizon, control periods",
    );
    let iterations = l.add(
        "iterations",
        Causality::Parameter,
        Variability::Fixed,
        Value::Integer(it as i32),
        "cem iterations or gradient steps (0: the config's)",
    );
    let seed = l.add(
        "seed",
        Causality::Parameter,
        Variability::Fixed,
        Value::Integer(0),
        "episode seed of the exploration and planner streams (as episode_control_t.seed)",
    );
    let episode_seed = l.add(
        "episode_seed",
        Causality::Parameter,
        Variability::Fixed,
        Value::String(String::new()),
        "a 64-bit episode seed in decimal (an mbmpc run's episode_control_t.seed); overrides seed when set",
    );
    let lcm_url = l.add(
        "lcm_url",
        Causality::Parameter,
        Variability::Fixed,
        Value::String(String::new()),
        "mirror inputs and outputs on LCM at this URL (empty: off), channels MBMPC_FMU_STATE / MBMPC_FMU_COMMAND",
    );
    l.add(
        "control_period",
        Causality::Local,
        Variability::Constant,
        Value::Real(config.plant.control_period),
        "replanning period T, s",
    );
    let layout = Layout {
        x,
        u,
        compute_time,
        predicted_cost,
        planner_kind,
        samples,
        horizon,
        iterations,
        seed,
        episode_seed,
        lcm_url,
    };
    (l, layout)
}

/// The controller slave.
pub struct ControllerSlave {
    base: toml::Value,
    resources: PathBuf,
    mjcf: String,
    model_path: PathBuf,
    layout: Layout,
    period: f64,
    controller: Option<Controller>,
    start: f64,
    tick: u64,
    x: Vec<f64>,
    joints: usize,
    points: usize,
    mirror: Option<Mirror>,
}

fn int(values: &[Value], vr: u32) -> i64 {
    match values.get(vr as usize) {
        Some(Value::Integer(i)) => *i as i64,
        _ => 0,
    }
}

impl ControllerSlave {
    /// Reads the config and the model from an FMU's resources.
    pub fn load(
        resources: &Path,
        config: &str,
        mjcf: &str,
        model: &str,
    ) -> Result<(ControllerSlave, VarList), FmuError> {
        let path = resources.join(config);
        let text = std::fs::read_to_string(&path).map_err(FmuError::io(&path))?;
        let base: toml::Value = toml::from_str(&text)
            .map_err(|e| FmuError::Invalid(format!("{}: {e}", path.display())))?;
        let cfg = config_from(&base, resources, mjcf)?;
        let (vars, layout) = variables(&cfg);
        Ok((
            ControllerSlave {
                base,
                resources: resources.to_path_buf(),
                mjcf: mjcf.to_string(),
                model_path: resources.join(model),
                layout,
                period: cfg.plant.control_period,
                controller: None,
                start: 0.0,
                tick: 0,
                x: vec![0.0; cfg.state_dim()],
                joints: cfg.plant.joints.len(),
                points: cfg.plant.points.len(),
                mirror: None,
            },
            vars,
        ))
    }

    /// The task config with the FMU's planner parameters applied.
    fn config(&self, values: &[Value]) -> Result<Config, String> {
        let mut v = self.base.clone();
        let l = &self.layout;
        let kind = match values.get(l.planner_kind as usize) {
            Some(Value::String(s)) => s.clone(),
            _ => return Err("planner_kind is not a string".into()),
        };
        let planner = v
            .get_mut("planner")
            .and_then(|p| p.as_table_mut())
            .ok_or("the config has no [planner] table")?;
        if planner.get("kind").and_then(|k| k.as_str()) != Some(kind.as_str()) {
            planner.clear();
            planner.insert("kind".into(), toml::Value::String(kind.clone()));
        }
        let (k, h, it) = (
            int(values, l.samples),
            int(values, l.horizon),
            int(values, l.iterations),
        );
        if k < 0 || h < 0 || it < 0 {
            return Err("K, H and iterations must not be negative".into());
        }
        if h > 0 {
            planner.insert("horizon".into(), toml::Value::Integer(h));
        }
        if k > 0 && kind != "gradient" {
            planner.insert("samples".into(), toml::Value::Integer(k));
        }
        if it > 0 && kind == "cem" {
            planner.insert("iterations".into(), toml::Value::Integer(it));
        }
        if it > 0 && kind == "gradient" {
            planner.insert("steps".into(), toml::Value::Integer(it));
        }
        let seed = int(values, l.seed);
        if seed < 0 {
            return Err(format!("seed {seed} is negative"));
        }
        if let Some(e) = v.get_mut("experiment").and_then(|e| e.as_table_mut()) {
            e.insert("seed".into(), toml::Value::Integer(seed));
        }
        config_from(&v, &self.resources, &self.mjcf).map_err(|e| e.to_string())
    }
}

/// The LCM messages of one replanning: the state it saw, the command it gave.
fn mirror_messages(
    x: &[f64],
    joints: usize,
    points: usize,
    seq: i64,
    t: f64,
    a: &crate::controller::Action,
    secs: f64,
) -> (robot_state_t, robot_command_t) {
    let at = |i: usize| x.get(i).copied().unwrap_or(0.0);
    let p0 = 2 * joints;
    let v0 = p0 + 3 * points;
    let utime = (t * 1e6).round() as i64;
    let st = robot_state_t {
        utime,
        seq,
        num_joints: joints as i32,
        joint_position: (0..joints).map(at).collect(),
        joint_velocity: (joints..2 * joints).map(at).collect(),
        joint_torque_measured: vec![0.0; joints],
        num_points: points as i32,
        point_position: (0..points)
            .map(|k| [at(p0 + 3 * k), at(p0 + 3 * k + 1), at(p0 + 3 * k + 2)])
            .collect(),
        point_velocity: (0..points)
            .map(|k| [at(v0 + 3 * k), at(v0 + 3 * k + 1), at(v0 + 3 * k + 2)])
            .collect(),
        status: robot_state_t::STATUS_RUNNING,
        command_seq: seq - 1,
        ..Default::default()
    };
    let cmd = robot_command_t {
        utime,
        seq,
        num_joints: a.u.len() as i32,
        joint_torque: a.u.clone(),
        policy: a.policy,
        compute_us: (secs * 1e6) as i64,
        predicted_cost: a.predicted_cost,
        ..Default::default()
    };
    (st, cmd)
}

/// Deserialises and checks a config whose MJCF lies in `resources`.
pub(crate) fn config_from(
    v: &toml::Value,
    resources: &Path,
    mjcf: &str,
) -> Result<Config, FmuError> {
    let mut cfg = Config::deserialize(v.clone())
        .map_err(|e: toml::de::Error| FmuError::Invalid(format!("FMU config: {e}")))?;
    cfg.plant.model = resources.join(mjcf);
    cfg.validate()
        .map_err(|(key, why)| FmuError::Invalid(format!("FMU config: key `{key}`: {why}")))?;
    Ok(cfg)
}

impl Slave for ControllerSlave {
    fn initialize(&mut self, values: &mut [Value], start_time: f64) -> Result<(), String> {
        let cfg = self.config(values)?;
        let mut c = Controller::new(&cfg).map_err(|e| format!("{e:#}"))?;
        crate::control::load_model(&mut c, &self.model_path)
            .map_err(|e| format!("model {}: {e}", self.model_path.display()))?;
        let seed = match values.get(self.layout.episode_seed as usize) {
            Some(Value::String(s)) if !s.trim().is_empty() => s
                .trim()
                .parse::<u64>()
                .map_err(|e| format!("episode_seed `{s}`: {e}"))?,
            _ => int(values, self.layout.seed) as u64,
        };
        c.begin_episode(PolicyKind::Mpc, seed);
        self.controller = Some(c);
        self.mirror = match values.get(self.layout.lcm_url as usize) {
            Some(Value::String(url)) if !url.is_empty() => Some(Mirror::start(url)?),
            _ => None,
        };
        self.start = start_time;
        self.tick = 0;
        for &vr in self
            .layout
            .u
            .iter()
            .chain([&self.layout.compute_time, &self.layout.predicted_cost])
        {
            values[vr as usize] = Value::Real(0.0);
        }
        Ok(())
    }

    fn do_step(&mut self, values: &mut [Value], t: f64, h: f64) -> Result<(), String> {
        let c = self
            .controller
            .as_mut()
            .ok_or("the controller is not initialised")?;
        for (d, &vr) in self.x.iter_mut().zip(&self.layout.x) {
            if let Some(Value::Real(v)) = values.get(vr as usize) {
                *d = *v;
            }
        }
        let end = t + h - 1e-6 * self.period;
        while self.start + self.tick as f64 * self.period < end {
            let started = Instant::now();
            let a = c.act(&self.x);
            let secs = started.elapsed().as_secs_f64();
            for (&vr, &u) in self.layout.u.iter().zip(&a.u) {
                values[vr as usize] = Value::Real(u);
            }
            values[self.layout.compute_time as usize] = Value::Real(secs);
            values[self.layout.predicted_cost as usize] = Value::Real(a.predicted_cost);
            if let Some(m) = self.mirror.as_mut() {
                let tick_time = self.start + self.tick as f64 * self.period;
                let (st, cmd) = mirror_messages(
                    &self.x,
                    self.joints,
                    self.points,
                    self.tick as i64,
                    tick_time,
                    &a,
                    secs,
                );
                m.send(st, cmd);
            }
            self.tick += 1;
        }
        Ok(())
    }
}
