//! The plant FMU's slave: [`crate::sim::plant::Plant`] (the same code as `mbmpc sim`)
//! loaded with one physics step per call. `doStep(t, h)` runs MuJoCo steps until its
//! clock reaches the communication point `t + h`: `ceil(h / timestep)` steps when steps
//! start on the physics grid (always, when h is a multiple of the timestep), so the plant
//! is never behind the master and at most one timestep ahead. The FMU state is MuJoCo's
//! integration state (`mj_getState` / `mj_setState`).

use std::path::Path;

use super::controller::config_from;
use super::instance::{Reader, Slave};
use super::vars::{Causality, Value, VarList, Variability};
use super::FmuError;
use crate::config::Config;
use crate::seeds::{stream_seed, Stream};
use crate::sim::plant::{state_vector, Noise, Plant, PlantConfig};

/// The value references of the plant FMU.
#[derive(Debug, Clone)]
pub struct Layout {
    pub u: Vec<u32>,
    pub x: Vec<u32>,
    pub seed: u32,
    pub initial_noise: u32,
    pub q0: Vec<u32>,
    pub qd0: Vec<u32>,
}

/// The plant FMU's variables for a task; `nominal` is the plant's nominal state
/// (the start of the initial-state parameters).
pub fn variables(config: &Config, nominal_q: &[f64], nominal_qd: &[f64]) -> (VarList, Layout) {
    let mut l = VarList::new();
    let u = config
        .action_names()
        .iter()
        .map(|n| {
            l.add(
                n,
                Causality::Input,
                Variability::Continuous,
                Value::Real(0.0),
                "actuator command (N or N m), clamped to the ctrlrange",
            )
        })
        .collect();
    let x = l.add_state(&config.state_names(), Causality::Output);
    let seed = l.add(
        "seed",
        Causality::Parameter,
        Variability::Fixed,
        Value::Integer(0),
        "episode seed of the initial-state noise (as episode_control_t.seed for mbmpc sim)",
    );
    let initial_noise = l.add(
        "initial_noise",
        Causality::Parameter,
        Variability::Fixed,
        Value::Boolean(true),
        "add the task's uniform initial-state noise (plant.initial_noise) to q0, qd0",
    );
    let q0 = config
        .plant
        .joints
        .iter()
        .zip(nominal_q)
        .map(|(j, &q)| {
            l.add(
                &format!("q0_{j}"),
                Causality::Parameter,
                Variability::Fixed,
                Value::Real(q),
                "initial joint position before noise, rad or m",
            )
        })
        .collect();
    let qd0 = config
        .plant
        .joints
        .iter()
        .zip(nominal_qd)
        .map(|(j, &v)| {
            l.add(
                &format!("qd0_{j}"),
                Causality::Parameter,
                Variability::Fixed,
                Value::Real(v),
                "initial joint velocity before noise, rad/s or m/s",
            )
        })
        .collect();
    let layout = Layout {
        u,
        x,
        seed,
        initial_noise,
        q0,
        qd0,
    };
    (l, layout)
}

/// The plant slave.
pub struct PlantSlave {
    cfg: PlantConfig,
    layout: Layout,
    nominal_q: Vec<f64>,
    nominal_qd: Vec<f64>,
    timestep: f64,
    plant: Option<Plant>,
    start: f64,
    u: Vec<f64>,
}

fn real(values: &[Value], vr: u32) -> f64 {
    match values.get(vr as usize) {
        Some(Value::Real(x)) => *x,
        _ => f64::NAN,
    }
}

impl PlantSlave {
    /// Reads the config and the MJCF from an FMU's resources (or any folder).
    pub fn load(
        resources: &Path,
        config: &str,
        mjcf: &str,
    ) -> Result<(PlantSlave, VarList), FmuError> {
        let path = resources.join(config);
        let text = std::fs::read_to_string(&path).map_err(FmuError::io(&path))?;
        let base: toml::Value = toml::from_str(&text)
            .map_err(|e| FmuError::Invalid(format!("{}: {e}", path.display())))?;
        let cfg = config_from(&base, resources, mjcf)?;
        Self::from_config(&cfg)
    }

    /// The slave of a loaded config.
    pub fn from_config(cfg: &Config) -> Result<(PlantSlave, VarList), FmuError> {
        let nominal = Plant::load(&PlantConfig {
            initial_noise: Noise::Uniform(0.0),
            ..cfg.plant.clone()
        })?;
        let obs = nominal.observe();
        let timestep = nominal.timestep();
        let (vars, layout) = variables(cfg, &obs.q, &obs.qd);
        Ok((
            PlantSlave {
                cfg: PlantConfig {
                    control_period: timestep,
                    ..cfg.plant.clone()
                },
                layout,
                nominal_q: obs.q,
                nominal_qd: obs.qd,
                timestep,
                plant: None,
                start: 0.0,
                u: vec![0.0; cfg.action_dim()],
            },
            vars,
        ))
    }

    fn write_outputs(&self, values: &mut [Value]) {
        if let Some(p) = &self.plant {
            let x = state_vector(&p.observe());
            for (&vr, v) in self.layout.x.iter().zip(x) {
                values[vr as usize] = Value::Real(v);
            }
        }
    }
}

impl Slave for PlantSlave {
    fn initialize(&mut self, values: &mut [Value], start_time: f64) -> Result<(), String> {
        let l = &self.layout;
        let noise = !matches!(
            values.get(l.initial_noise as usize),
            Some(Value::Boolean(false))
        );
        let seed = match values.get(l.seed as usize) {
            Some(Value::Integer(s)) if *s >= 0 => *s as u64,
            other => return Err(format!("seed {other:?} must be a non-negative integer")),
        };
        let mut cfg = self.cfg.clone();
        if !noise {
            cfg.initial_noise = Noise::Uniform(0.0);
        }
        let mut plant = Plant::load(&cfg).map_err(|e| e.to_string())?;
        plant.reset(stream_seed(seed, Stream::InitialState));
        let q0: Vec<f64> = l.q0.iter().map(|&vr| real(values, vr)).collect();
        let qd0: Vec<f64> = l.qd0.iter().map(|&vr| real(values, vr)).collect();
        if q0 != self.nominal_q || qd0 != self.nominal_qd {
            // Chosen initial state: the same noise around it.
            let obs = plant.observe();
            let q: Vec<f64> = (0..q0.len())
                .map(|i| q0[i] + (obs.q[i] - self.nominal_q[i]))
                .collect();
            let qd: Vec<f64> = (0..qd0.len())
                .map(|i| qd0[i] + (obs.qd[i] - self.nominal_qd[i]))
                .collect();
            plant.set_state(&q, &qd).map_err(|e| e.to_string())?;
        }
        self.plant = Some(plant);
        self.start = start_time;
        self.write_outputs(values);
        Ok(())
    }

    fn do_step(&mut self, values: &mut [Value], t: f64, h: f64) -> Result<(), String> {
        for (d, &vr) in self.u.iter_mut().zip(&self.layout.u) {
            *d = real(values, vr);
        }
        let plant = self.plant.as_mut().ok_or("the plant is not initialised")?;
        let target = t + h - self.start;
        let behind = (target - plant.observe().time) / self.timestep;
        let n = (behind - 1e-9).ceil().max(0.0) as usize;
        for _ in 0..n {
            plant.step(&self.u).map_err(|e| e.to_string())?;
        }
        self.write_outputs(values);
        Ok(())
    }

    fn can_save(&self) -> bool {
        true
    }

    fn save(&self) -> Result<Vec<u8>, String> {
        let p = self.plant.as_ref().ok_or("the plant is not initialised")?;
        let s = p.physics_state();
        let mut b = Vec::with_capacity(8 * (s.len() + 2));
        b.extend(self.start.to_le_bytes());
        b.extend((s.len() as u64).to_le_bytes());
        for x in s {
            b.extend(x.to_le_bytes());
        }
        Ok(b)
    }

    fn restore(&mut self, bytes: &[u8]) -> Result<(), String> {
        let mut r = Reader { b: bytes, at: 0 };
        let start = r.f64()?;
        let n = r.u64()? as usize;
        if n > bytes.len() / 8 {
            return Err("corrupt plant state".into());
        }
        let s = (0..n)
            .map(|_| r.f64())
            .collect::<Result<Vec<f64>, String>>()?;
        let p = self.plant.as_mut().ok_or("the plant is not initialised")?;
        p.set_physics_state(&s).map_err(|e| e.to_string())?;
        self.start = start;
        Ok(())
    }
}
