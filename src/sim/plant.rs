//! The MuJoCo plant, free of any I/O: loads an MJCF, names the joints, actuators and
//! sites that make the state and action, resets to a seeded noisy nominal state, applies
//! clamped commands over a fixed number of physics substeps and reads observations.
//! The LCM process loop (`process.rs`) wraps this; nothing here knows about LCM.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

/// How far `control_period / timestep` may be from an integer before it is an error.
const SUBSTEP_TOLERANCE: f64 = 1e-6;

/// Plant settings: which MJCF, which names make the state and the action, the control
/// rate and the initial-state distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// MJCF file. A relative path is relative to the config file: call
    /// [`PlantConfig::resolve`] with that file's directory. Required, unless `external`.
    #[serde(default)]
    pub model: PathBuf,
    /// The plant is a process of the user's, not one `mbmpc run` starts: a real robot's
    /// bridge, or `mbmpc sim` started by hand (on another machine, say). It speaks the
    /// step protocol on the run's channels and sends `PROCESS_STATUS` heartbeats as
    /// process `sim` (docs/robot.md). `model` may then be left out. Default false.
    #[serde(default)]
    pub external: bool,
    /// Joints whose positions and velocities make the state, in order (hinge or slide,
    /// one dof each). Required.
    pub joints: Vec<String>,
    /// Actuators that the action drives, in order; each must have a ctrlrange. Required.
    pub actuators: Vec<String>,
    /// Sites whose world positions (m) and linear velocities (m/s) are tracked, in order.
    /// Default: none.
    #[serde(default)]
    pub points: Vec<String>,
    /// Control period in seconds; must be an integer multiple (≥ 1) of the model's
    /// timestep (`substeps = round(control_period / timestep)`). Required.
    pub control_period: f64,
    /// MJCF keyframe that gives the nominal state (all of qpos, qvel, ctrl). Default: none
    /// (the model's qpos0 and zero velocity).
    #[serde(default)]
    pub keyframe: Option<String>,
    /// Nominal positions of the named joints (rad or m), overriding the keyframe / qpos0.
    /// Default: none.
    #[serde(default)]
    pub initial_qpos: Option<Vec<f64>>,
    /// Nominal velocities of the named joints (rad/s or m/s), overriding the keyframe /
    /// zero. Default: none.
    #[serde(default)]
    pub initial_qvel: Option<Vec<f64>>,
    /// Half-width of the uniform noise added at reset to each named joint's position and
    /// velocity (same units as the joint): one number for all joints or one per joint.
    /// Default: 0 (no noise). Thesis 4.3.1: 0.01 for the cart-pole.
    #[serde(default)]
    pub initial_noise: Noise,
}

/// Reset noise half-widths: one for every joint or one per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Noise {
    /// The same half-width for every named joint.
    Uniform(f64),
    /// One half-width per named joint, in the order of `joints`.
    PerJoint(Vec<f64>),
}

impl Default for Noise {
    fn default() -> Self {
        Noise::Uniform(0.0)
    }
}

impl PlantConfig {
    /// Returns the config with a relative `model` path made relative to `base_dir` (the
    /// directory of the config file it was read from).
    pub fn resolve(mut self, base_dir: &Path) -> Self {
        if self.model.is_relative() && !self.model.as_os_str().is_empty() {
            self.model = base_dir.join(&self.model);
        }
        self
    }
}

/// What can go wrong when loading or running the plant.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// MuJoCo could not load or compile the MJCF.
    #[error("cannot load MJCF {path}: {message}")]
    Load { path: PathBuf, message: String },
    /// A joint, actuator, site or keyframe name is not in the model.
    #[error("{kind} `{name}` not found in {path}")]
    UnknownName {
        kind: &'static str,
        name: String,
        path: PathBuf,
    },
    /// A state joint is not a hinge or slide joint.
    #[error("joint `{name}` in {path} is a {kind} joint: only hinge and slide joints (one dof) can be state joints")]
    UnsupportedJoint {
        name: String,
        kind: &'static str,
        path: PathBuf,
    },
    /// An action actuator is not control-limited or drives more than one control.
    #[error("actuator `{name}` in {path} {problem}")]
    BadActuator {
        name: String,
        problem: &'static str,
        path: PathBuf,
    },
    /// The control period is not a positive integer multiple of the timestep.
    #[error("control_period {period} s is not a positive integer multiple of the timestep {timestep} s of {path}")]
    ControlPeriod {
        period: f64,
        timestep: f64,
        path: PathBuf,
    },
    /// A per-joint config vector has the wrong length or a bad value.
    #[error("plant config `{field}`: {problem}")]
    Config {
        field: &'static str,
        problem: String,
    },
    /// A command has the wrong number of entries.
    #[error("command has {got} entries, the plant has {expected} actuators")]
    ActionLength { expected: usize, got: usize },
    /// A command entry is NaN or infinite; the plant did not step.
    #[error("command entry {index} is not finite ({value}); the plant did not step")]
    NonFiniteCommand { index: usize, value: f64 },
    /// The simulation became unstable (NaN/Inf or huge values in qpos, qvel or qacc).
    /// MuJoCo has reset its data; call [`Plant::reset`] before stepping again.
    #[error("simulation diverged at t = {time} s: {reason}; reset the plant")]
    Diverged { time: f64, reason: String },
}

/// One observation of the plant, in the order of the config's names.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Simulation time (s) since the last reset.
    pub time: f64,
    /// Joint positions (rad or m).
    pub q: Vec<f64>,
    /// Joint velocities (rad/s or m/s).
    pub qd: Vec<f64>,
    /// Actuator force on each joint's dof (N·m or N): MuJoCo's `qfrc_actuator`.
    pub tau: Vec<f64>,
    /// Tracked site positions in the world frame (m).
    pub points: Vec<[f64; 3]>,
    /// Tracked site linear velocities in the world frame (m/s).
    pub point_vel: Vec<[f64; 3]>,
}

/// The state layout of the learned model: `[q, qd, points flattened, point_vel
/// flattened]` (thesis 4.4: 7 + 7 + 9 + 9 = 32 values for the insertion task).
pub fn state_vector(obs: &Observation) -> Vec<f64> {
    let mut x = Vec::with_capacity(obs.q.len() * 2 + obs.points.len() * 6);
    x.extend_from_slice(&obs.q);
    x.extend_from_slice(&obs.qd);
    x.extend(obs.points.iter().flatten());
    x.extend(obs.point_vel.iter().flatten());
    x
}

/// A MuJoCo model and its data, with the named state, action and tracked points.
#[derive(Debug)]
pub struct Plant {
    data: MjData<Box<MjModel>>,
    path: PathBuf,
    qpos_adr: Vec<usize>,
    dof_adr: Vec<usize>,
    ctrl_adr: Vec<usize>,
    site_ids: Vec<usize>,
    ctrl_lo: Vec<f64>,
    ctrl_hi: Vec<f64>,
    substeps: usize,
    timestep: f64,
    keyframe: Option<usize>,
    initial_qpos: Option<Vec<f64>>,
    initial_qvel: Option<Vec<f64>>,
    noise: Vec<f64>,
}

/// The divergence warnings that MuJoCo raises (and then resets the data) in mj_step.
const DIVERGENCE_WARNINGS: [(MjtWarning, &str); 3] = [
    (MjtWarning::mjWARN_BADQPOS, "bad qpos (NaN, Inf or huge)"),
    (MjtWarning::mjWARN_BADQVEL, "bad qvel (NaN, Inf or huge)"),
    (MjtWarning::mjWARN_BADQACC, "bad qacc (NaN, Inf or huge)"),
];

fn lookup(
    model: &MjModel,
    kind: &'static str,
    ty: MjtObjBase,
    name: &str,
    path: &Path,
) -> Result<usize, PlantError> {
    // mj_name2id through mujoco-rs panics on a NUL; such a name cannot be in a model.
    let valid = !name.is_empty() && !name.contains('\0');
    valid
        .then(|| model.name_to_id(ty, name))
        .flatten()
        .ok_or_else(|| PlantError::UnknownName {
            kind,
            name: name.to_string(),
            path: path.to_path_buf(),
        })
}

fn check_len(field: &'static str, v: &[f64], n: usize) -> Result<(), PlantError> {
    if v.len() != n {
        return Err(PlantError::Config {
            field,
            problem: format!("has {} entries, expected {n} (one per joint)", v.len()),
        });
    }
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(PlantError::Config {
            field,
            problem: format!("entry {x} is not finite"),
        });
    }
    Ok(())
}

impl Plant {
    /// Loads the MJCF of `cfg` and resolves every name. The plant starts at the nominal
    /// state without noise (call [`Plant::reset`] to draw an initial state).
    ///
    /// # Errors
    /// The file does not load; a name is unknown; a state joint is not hinge/slide; an
    /// action actuator has no ctrlrange; the control period is not a multiple of the
    /// timestep; a per-joint vector has the wrong length.
    pub fn load(cfg: &PlantConfig) -> Result<Plant, PlantError> {
        let path = cfg.model.clone();
        if path.as_os_str().is_empty() {
            return Err(PlantError::Config {
                field: "model",
                problem: "is not set: the simulator needs the MJCF file (only a config \
                          with plant.external = true, whose plant is another process, \
                          may leave it out)"
                    .into(),
            });
        }
        // MuJoCo's loader panics on a NUL in the path; reject it first.
        if path.to_string_lossy().contains('\0') {
            return Err(PlantError::Load {
                path,
                message: "path contains a NUL byte".into(),
            });
        }
        let model = MjModel::from_xml(&path).map_err(|e| PlantError::Load {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let n = cfg.joints.len();
        let mut qpos_adr = Vec::with_capacity(n);
        let mut dof_adr = Vec::with_capacity(n);
        for name in &cfg.joints {
            let id = lookup(&model, "joint", MjtObjBase::mjOBJ_JOINT, name, &path)?;
            let kind = match model.jnt_type()[id] {
                MjtJoint::mjJNT_HINGE | MjtJoint::mjJNT_SLIDE => None,
                MjtJoint::mjJNT_BALL => Some("ball"),
                MjtJoint::mjJNT_FREE => Some("free"),
            };
            if let Some(kind) = kind {
                return Err(PlantError::UnsupportedJoint {
                    name: name.clone(),
                    kind,
                    path,
                });
            }
            qpos_adr.push(model.jnt_qposadr()[id] as usize);
            dof_adr.push(model.jnt_dofadr()[id] as usize);
        }
        let mut ctrl_adr = Vec::new();
        let mut ctrl_lo = Vec::new();
        let mut ctrl_hi = Vec::new();
        for name in &cfg.actuators {
            let id = lookup(&model, "actuator", MjtObjBase::mjOBJ_ACTUATOR, name, &path)?;
            let bad = |problem| PlantError::BadActuator {
                name: name.clone(),
                problem,
                path: path.clone(),
            };
            if model.actuator_ctrlnum()[id] != 1 {
                return Err(bad("does not have exactly one control"));
            }
            let adr = model.actuator_ctrladr()[id] as usize;
            let range = model.actuator_ctrlrange()[adr];
            let ordered = range[0] < range[1];
            if !model.actuator_ctrllimited()[adr] || !ordered {
                return Err(bad(
                    "has no ctrlrange: set ctrlrange (and ctrllimited=\"true\")",
                ));
            }
            ctrl_adr.push(adr);
            ctrl_lo.push(range[0]);
            ctrl_hi.push(range[1]);
        }
        let site_ids = cfg
            .points
            .iter()
            .map(|name| lookup(&model, "site", MjtObjBase::mjOBJ_SITE, name, &path))
            .collect::<Result<Vec<_>, _>>()?;
        let keyframe = cfg
            .keyframe
            .as_deref()
            .map(|name| lookup(&model, "keyframe", MjtObjBase::mjOBJ_KEY, name, &path))
            .transpose()?;
        let timestep = model.opt().timestep;
        let ratio = cfg.control_period / timestep;
        let substeps = ratio.round();
        if !(ratio.is_finite() && substeps >= 1.0 && (ratio - substeps).abs() < SUBSTEP_TOLERANCE) {
            return Err(PlantError::ControlPeriod {
                period: cfg.control_period,
                timestep,
                path,
            });
        }
        if let Some(q) = &cfg.initial_qpos {
            check_len("initial_qpos", q, n)?;
        }
        if let Some(v) = &cfg.initial_qvel {
            check_len("initial_qvel", v, n)?;
        }
        let noise = match &cfg.initial_noise {
            Noise::Uniform(x) => vec![*x; n],
            Noise::PerJoint(v) => {
                check_len("initial_noise", v, n)?;
                v.clone()
            }
        };
        if let Some(x) = noise.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
            return Err(PlantError::Config {
                field: "initial_noise",
                problem: format!("{x} is not a finite non-negative half-width"),
            });
        }
        let data = MjData::try_new(Box::new(model)).map_err(|e| PlantError::Load {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let mut plant = Plant {
            data,
            path,
            qpos_adr,
            dof_adr,
            ctrl_adr,
            site_ids,
            ctrl_lo,
            ctrl_hi,
            substeps: substeps as usize,
            timestep,
            keyframe,
            initial_qpos: cfg.initial_qpos.clone(),
            initial_qvel: cfg.initial_qvel.clone(),
            noise,
        };
        plant.reset_nominal();
        plant.data.forward();
        Ok(plant)
    }

    /// Sets the nominal state (keyframe or qpos0, then the config's overrides), zero
    /// controls, time 0. Does not call mj_forward.
    fn reset_nominal(&mut self) {
        match self.keyframe {
            // The id came from the model, so it is in range.
            Some(k) => {
                if self.data.reset_keyframe(k).is_err() {
                    self.data.reset();
                }
            }
            None => self.data.reset(),
        }
        self.data.ctrl_mut().fill(0.0);
        if let Some(q) = &self.initial_qpos {
            let qpos = self.data.qpos_mut();
            for (&adr, &x) in self.qpos_adr.iter().zip(q) {
                qpos[adr] = x;
            }
        }
        if let Some(v) = &self.initial_qvel {
            let qvel = self.data.qvel_mut();
            for (&adr, &x) in self.dof_adr.iter().zip(v) {
                qvel[adr] = x;
            }
        }
    }

    /// Resets to the nominal state plus uniform noise `U(-n_i, n_i)` on each named joint's
    /// position, then on each named joint's velocity (in that order, from a Pcg64 seeded
    /// with `seed`), zero controls, time 0, and runs mj_forward. The same seed gives the
    /// same state, bit for bit.
    pub fn reset(&mut self, seed: u64) {
        self.reset_nominal();
        let mut rng = Pcg64::seed_from_u64(seed);
        let mut draw = |n: f64| if n > 0.0 { rng.gen_range(-n..=n) } else { 0.0 };
        let dq: Vec<f64> = self.noise.iter().map(|&n| draw(n)).collect();
        let dv: Vec<f64> = self.noise.iter().map(|&n| draw(n)).collect();
        let qpos = self.data.qpos_mut();
        for (&adr, d) in self.qpos_adr.iter().zip(&dq) {
            qpos[adr] += d;
        }
        let qvel = self.data.qvel_mut();
        for (&adr, d) in self.dof_adr.iter().zip(&dv) {
            qvel[adr] += d;
        }
        self.data.forward();
    }

    /// Sets the named joints' positions and velocities (other joints keep theirs) and
    /// runs mj_forward. For tests and tools that start from a chosen state.
    ///
    /// # Errors
    /// [`PlantError::Config`] when a slice has the wrong length or a non-finite value.
    pub fn set_state(&mut self, q: &[f64], qd: &[f64]) -> Result<(), PlantError> {
        check_len("q", q, self.state_dofs())?;
        check_len("qd", qd, self.state_dofs())?;
        let qpos = self.data.qpos_mut();
        for (&adr, &x) in self.qpos_adr.iter().zip(q) {
            qpos[adr] = x;
        }
        let qvel = self.data.qvel_mut();
        for (&adr, &x) in self.dof_adr.iter().zip(qd) {
            qvel[adr] = x;
        }
        self.data.forward();
        Ok(())
    }

    /// Applies the command `u` (one entry per actuator, in the config's order, clamped to
    /// each actuator's ctrlrange) for one control period: `substeps` calls of mj_step,
    /// then mj_forward so that the observation's positions, velocities and forces all
    /// belong to the new state.
    ///
    /// # Errors
    /// - [`PlantError::ActionLength`] / [`PlantError::NonFiniteCommand`]: the plant did
    ///   not step and its state is unchanged (the caller may step with zeros instead).
    /// - [`PlantError::Diverged`]: MuJoCo found NaN/Inf/huge values in qpos, qvel or
    ///   qacc (and reset its data), or the state is not finite; call [`Plant::reset`].
    pub fn step(&mut self, u: &[f64]) -> Result<(), PlantError> {
        self.step_sampled(u, &[]).map(|_| ())
    }

    /// [`Plant::step`], also returning the state vector ([`state_vector`]) after each
    /// physics substep listed in `at` (1-based, increasing, below [`Plant::substeps`]:
    /// [`Plant::sample_substeps`]). Sampling does not change the trajectory: each sample
    /// is an mj_forward of the state reached, which the next mj_step recomputes the same.
    ///
    /// # Errors
    /// As [`Plant::step`].
    pub fn step_sampled(&mut self, u: &[f64], at: &[usize]) -> Result<Vec<Vec<f64>>, PlantError> {
        if u.len() != self.ctrl_adr.len() {
            return Err(PlantError::ActionLength {
                expected: self.ctrl_adr.len(),
                got: u.len(),
            });
        }
        if let Some((index, &value)) = u.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(PlantError::NonFiniteCommand { index, value });
        }
        let ctrl = self.data.ctrl_mut();
        for (i, &adr) in self.ctrl_adr.iter().enumerate() {
            ctrl[adr] = u[i].clamp(self.ctrl_lo[i], self.ctrl_hi[i]);
        }
        let before = self.warning_counts();
        let mut samples = Vec::with_capacity(at.len());
        let mut next = at.iter().peekable();
        for substep in 1..=self.substeps {
            let t0 = self.data.time();
            self.data.step();
            let after = self.warning_counts();
            for (k, (_, reason)) in DIVERGENCE_WARNINGS.iter().enumerate() {
                if after[k] > before[k] {
                    return Err(PlantError::Diverged {
                        time: t0,
                        reason: (*reason).to_string(),
                    });
                }
            }
            let advanced = self.data.time() > t0;
            if !advanced {
                return Err(PlantError::Diverged {
                    time: t0,
                    reason: "MuJoCo reset the simulation".into(),
                });
            }
            if next.next_if_eq(&&substep).is_some() {
                self.data.forward();
                samples.push(state_vector(&self.observe()));
            }
        }
        self.data.forward();
        let finite = self.data.qpos().iter().all(|x| x.is_finite())
            && self.data.qvel().iter().all(|x| x.is_finite())
            && self
                .data
                .site_xpos()
                .iter()
                .flatten()
                .all(|x| x.is_finite());
        if !finite {
            return Err(PlantError::Diverged {
                time: self.data.time(),
                reason: "non-finite state".into(),
            });
        }
        Ok(samples)
    }

    /// The physics substeps after which a period is sampled `n` times, evenly spaced:
    /// round(j · substeps / (n + 1)) for j = 1..n (5, 10, 15, 20 for n = 4 and 25
    /// substeps). Their fractions of the period are these over [`Plant::substeps`].
    ///
    /// # Errors
    /// [`PlantError::Config`] when `n` is not below the number of substeps.
    pub fn sample_substeps(&self, n: usize) -> Result<Vec<usize>, PlantError> {
        if n >= self.substeps {
            return Err(PlantError::Config {
                field: "model.substate_samples",
                problem: format!(
                    "{n} samples do not fit inside a control period of {} physics substeps \
                     of {} (at most {})",
                    self.substeps,
                    self.model_path().display(),
                    self.substeps - 1
                ),
            });
        }
        let s = self.substeps as f64;
        Ok((1..=n)
            .map(|j| ((j as f64) * s / (n as f64 + 1.0)).round() as usize)
            .collect())
    }

    fn warning_counts(&self) -> [i32; 3] {
        let w = self.data.warning();
        DIVERGENCE_WARNINGS.map(|(k, _)| w[k as usize].number)
    }

    /// The current observation (valid after [`Plant::load`], [`Plant::reset`] and every
    /// successful [`Plant::step`]).
    pub fn observe(&self) -> Observation {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let qfrc = self.data.qfrc_actuator();
        let xpos = self.data.site_xpos();
        Observation {
            time: self.data.time(),
            q: self.qpos_adr.iter().map(|&a| qpos[a]).collect(),
            qd: self.dof_adr.iter().map(|&a| qvel[a]).collect(),
            tau: self.dof_adr.iter().map(|&a| qfrc[a]).collect(),
            points: self.site_ids.iter().map(|&s| xpos[s]).collect(),
            point_vel: self
                .site_ids
                .iter()
                .map(|&s| {
                    // [angular; linear] in the world frame (flg_local = 0).
                    let v = self.data.object_velocity(MjtObjBase::mjOBJ_SITE, s, false);
                    [v[3], v[4], v[5]]
                })
                .collect(),
        }
    }

    /// Number of state joints.
    pub fn state_dofs(&self) -> usize {
        self.qpos_adr.len()
    }

    /// Length of [`state_vector`]: `2 * joints + 6 * points`.
    pub fn state_dim(&self) -> usize {
        2 * self.qpos_adr.len() + 6 * self.site_ids.len()
    }

    /// Number of actuators in the action.
    pub fn action_dim(&self) -> usize {
        self.ctrl_adr.len()
    }

    /// Lower control bounds, one per actuator (the actuators' ctrlrange).
    pub fn ctrl_lower(&self) -> &[f64] {
        &self.ctrl_lo
    }

    /// Upper control bounds, one per actuator (the actuators' ctrlrange).
    pub fn ctrl_upper(&self) -> &[f64] {
        &self.ctrl_hi
    }

    /// Physics timestep of the model (s).
    pub fn timestep(&self) -> f64 {
        self.timestep
    }

    /// Physics steps per control period.
    pub fn substeps(&self) -> usize {
        self.substeps
    }

    /// Control period (s): `substeps * timestep`.
    pub fn control_period(&self) -> f64 {
        self.substeps as f64 * self.timestep
    }

    /// The MJCF file the plant was loaded from.
    pub fn model_path(&self) -> &Path {
        &self.path
    }

    /// MuJoCo's integration state (`mj_getState` with `mjSTATE_INTEGRATION`: time, qpos,
    /// qvel, act, warm start, ctrl, applied forces, mocap, user data): everything the next
    /// [`Plant::step`] depends on. The FMU saves and restores its state with this.
    pub fn physics_state(&self) -> Vec<f64> {
        self.data
            .state(MjtState::mjSTATE_INTEGRATION as u32)
            .into_vec()
    }

    /// Restores a [`Plant::physics_state`] (`mj_setState`) and runs mj_forward.
    ///
    /// # Errors
    /// [`PlantError::Config`] when the vector has the wrong length (another model) or a
    /// non-finite entry; the plant is unchanged.
    pub fn set_physics_state(&mut self, state: &[f64]) -> Result<(), PlantError> {
        let spec = MjtState::mjSTATE_INTEGRATION as u32;
        let n = self.data.model().state_size(spec);
        if state.len() != n {
            return Err(PlantError::Config {
                field: "physics_state",
                problem: format!("has {} entries, this model's state has {n}", state.len()),
            });
        }
        if state.iter().any(|x| !x.is_finite()) {
            return Err(PlantError::Config {
                field: "physics_state",
                problem: "has a non-finite entry".into(),
            });
        }
        self.data
            .set_state(state, spec)
            .map_err(|e| PlantError::Config {
                field: "physics_state",
                problem: e.to_string(),
            })?;
        self.data.forward();
        Ok(())
    }

    /// The MuJoCo data (and through it the model), for diagnostics and tests.
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }
}

/// Measures the task targets from a keyframe: `q_r` (the named joints' positions) and
/// `p_r` (the tracked sites' world positions, flattened), as thesis eq. 4.16 uses them.
///
/// # Errors
/// Loading fails, or the keyframe is not in the model.
pub fn measure_targets(
    cfg: &PlantConfig,
    keyframe: &str,
) -> Result<(Vec<f64>, Vec<f64>), PlantError> {
    let cfg = PlantConfig {
        keyframe: Some(keyframe.to_string()),
        initial_qpos: None,
        initial_qvel: None,
        initial_noise: Noise::Uniform(0.0),
        ..cfg.clone()
    };
    let mut plant = Plant::load(&cfg)?;
    plant.reset(0);
    let obs = plant.observe();
    Ok((obs.q, obs.points.iter().flatten().copied().collect()))
}
