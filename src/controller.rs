//! The controller as pure computation: given a state, the action of the episode's
//! policy (random, PD, or MPC over the learned model with epsilon-greedy exploration).
//! `mbmpc control` wraps it in an LCM loop; nothing here does I/O. Every action it
//! returns is finite and within the task's bounds.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::config::{Config, PolicyKind};
use crate::cost::Cost;
use crate::model::{DynamicsModel, Ensemble};
use crate::planner::{self, Planner};
use crate::seeds::{stream_seed, Stream};

/// One decision.
#[derive(Debug, Clone)]
pub struct Action {
    /// Torques/forces, within bounds.
    pub u: Vec<f64>,
    /// `robot_command_t.POLICY_*`.
    pub policy: i8,
    /// The planner's predicted cost over its horizon (0 when no planner ran).
    pub predicted_cost: f64,
}

pub struct Controller {
    config: Config,
    cost: Cost,
    planner: Box<dyn Planner>,
    model: Option<Ensemble>,
    policy: PolicyKind,
    rng: Pcg64Mcg,
    x32: Vec<f32>,
    /// The PD's exploration noise of the previous step (empty at an episode's start).
    pd_noise: Vec<f64>,
    /// `[experiment.stall]`'s watched state indices (empty: off).
    stall_watch: Vec<usize>,
    /// The watched point at each MPC step of this episode, flat.
    stall_history: Vec<f64>,
    /// `[experiment] pd_candidates`' sequences of the current step, n × H × m.
    candidates: Vec<f32>,
}

/// The `POLICY_*` codes of robot_command_t.
pub const POLICY_EXPLORE: i8 = 3;
pub const POLICY_FALLBACK: i8 = 4;

impl Controller {
    pub fn new(config: &Config) -> anyhow::Result<Controller> {
        let n = config.state_dim();
        let m = config.action_dim();
        let cost = Cost::new(&config.cost, n, m)?;
        let lo: Vec<f32> = config.task.action_low.iter().map(|&v| v as f32).collect();
        let hi: Vec<f32> = config.task.action_high.iter().map(|&v| v as f32).collect();
        let planner = planner::build(&config.planner, &lo, &hi, config.experiment.seed)?;
        let stall_watch = match &config.experiment.stall {
            Some(st) => st.watched(&config.task),
            None => Vec::new(),
        };
        let stall_capacity = stall_watch.len() * (config.task.steps + 1);
        Ok(Controller {
            config: config.clone(),
            cost,
            planner,
            model: None,
            policy: PolicyKind::Random,
            rng: Pcg64Mcg::seed_from_u64(0),
            x32: vec![0.0; n],
            pd_noise: Vec::new(),
            stall_watch,
            stall_history: Vec::with_capacity(stall_capacity),
            candidates: Vec::new(),
        })
    }

    /// The config the controller was built from.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Checks a model against the task and makes it the current one.
    pub fn set_model(&mut self, model: DynamicsModel) -> Result<(), String> {
        self.set_ensemble(model.into())
    }

    /// Checks every member of an ensemble model against the task and makes it the
    /// current model.
    pub fn set_ensemble(&mut self, model: Ensemble) -> Result<(), String> {
        model
            .validate(self.config.state_dim(), self.config.action_dim())
            .map_err(|e| e.to_string())?;
        self.model = Some(model);
        Ok(())
    }

    pub fn has_model(&self) -> bool {
        self.model.is_some()
    }

    /// Starts an episode: its policy and its random streams.
    pub fn begin_episode(&mut self, policy: PolicyKind, seed: u64) {
        self.policy = policy;
        self.rng = Pcg64Mcg::seed_from_u64(stream_seed(seed, Stream::Control));
        self.planner.reseed(stream_seed(seed, Stream::Planner));
        self.planner.reset();
        self.pd_noise.clear();
        self.stall_history.clear();
    }

    /// The exploration probability and range of a stalled step (`[experiment.stall]`),
    /// `None` otherwise: records the watched point, then compares it with its value
    /// `steps` MPC steps ago.
    fn stall_exploration(&mut self, x: &[f64]) -> Option<(f64, f64)> {
        let st = self.config.experiment.stall.as_ref()?;
        // Validation makes `stall_watch` non-empty whenever the table is there.
        let d = self.stall_watch.len().max(1);
        // An index past the state (a config built without validation) reads NaN: never
        // a stall.
        self.stall_history.extend(
            self.stall_watch
                .iter()
                .map(|&i| x.get(i).copied().unwrap_or(f64::NAN)),
        );
        let n = self.stall_history.len() / d;
        if n <= st.steps {
            return None;
        }
        let now = &self.stall_history[(n - 1) * d..];
        let then = &self.stall_history[(n - 1 - st.steps) * d..(n - st.steps) * d];
        let moved = now
            .iter()
            .zip(then)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            .sqrt();
        (moved < st.distance && !self.config.task.success(x, true))
            .then_some((st.epsilon, st.range))
    }

    fn uniform(&mut self, scale: f64) -> Vec<f64> {
        let t = &self.config.task;
        (0..t.action_low.len())
            .map(|i| {
                let (lo, hi) = (t.action_low[i], t.action_high[i]);
                let mid = 0.5 * (lo + hi);
                let half = 0.5 * (hi - lo) * scale;
                if half > 0.0 {
                    self.rng.gen_range(mid - half..=mid + half)
                } else {
                    mid
                }
            })
            .collect()
    }

    /// The action for state `x` (the model's state layout).
    pub fn act(&mut self, x: &[f64]) -> Action {
        let m = self.config.action_dim();
        let mut action = if x.len() != self.config.state_dim() || x.iter().any(|v| !v.is_finite()) {
            Action {
                u: vec![0.0; m],
                policy: POLICY_FALLBACK,
                predicted_cost: 0.0,
            }
        } else {
            match self.policy {
                PolicyKind::Random => Action {
                    u: self.uniform(1.0),
                    policy: PolicyKind::Random.code(),
                    predicted_cost: 0.0,
                },
                PolicyKind::Pd => self.pd(x),
                PolicyKind::Mpc => self.mpc(x),
            }
        };
        self.config.task.clamp_action(&mut action.u);
        if !action.predicted_cost.is_finite() {
            action.predicted_cost = 0.0;
        }
        action
    }

    fn pd(&mut self, x: &[f64]) -> Action {
        let m = self.config.action_dim();
        let nj = self.config.plant.joints.len();
        let Some(pd) = self.config.task.pd.clone() else {
            return Action {
                u: vec![0.0; m],
                policy: POLICY_FALLBACK,
                predicted_cost: 0.0,
            };
        };
        // w_k: the uniform draw, centred on the middle of the bounds.
        let mut centred = self.uniform(pd.noise);
        let t = &self.config.task;
        for (j, w) in centred.iter_mut().enumerate() {
            *w -= 0.5 * (t.action_low[j] + t.action_high[j]);
        }
        // n_k = ρ n_{k-1} + √(1 − ρ²) w_k: the same spread per step, persisting ~1/(1 − ρ).
        let rho = pd.noise_correlation;
        if self.pd_noise.len() == m {
            let keep = (1.0 - rho * rho).sqrt();
            for (n, w) in self.pd_noise.iter_mut().zip(&centred) {
                *n = rho * *n + keep * w;
            }
        } else {
            self.pd_noise = centred;
        }
        let u = (0..m)
            .map(|j| pd.feedback(x, nj, j) + self.pd_noise[j])
            .collect();
        Action {
            u,
            policy: PolicyKind::Pd.code(),
            predicted_cost: 0.0,
        }
    }

    /// `[experiment] pd_candidates`: for each gain scale g, the PD's action at `x`
    /// without its noise, g · (Kp (q_r − q) − Kd q̇), clamped to the bounds and held over
    /// the planner's horizon; none without `[task.pd]`.
    fn pd_candidates(&mut self, x: &[f64]) {
        self.candidates.clear();
        let Some(pd) = self.config.task.pd.as_ref() else {
            return;
        };
        let t = &self.config.task;
        let nj = self.config.plant.joints.len();
        let (h, m) = (self.planner.horizon(), t.action_low.len());
        for &g in &self.config.experiment.pd_candidates {
            let start = self.candidates.len();
            self.candidates.extend((0..m).map(|j| {
                let u = g * pd.feedback(x, nj, j);
                u.clamp(t.action_low[j], t.action_high[j]) as f32
            }));
            // The same action at every step of the horizon.
            for _ in 1..h {
                self.candidates.extend_from_within(start..start + m);
            }
        }
    }

    fn mpc(&mut self, x: &[f64]) -> Action {
        let m = self.config.action_dim();
        let (eps, scale) = self.stall_exploration(x).unwrap_or((
            self.config.experiment.epsilon,
            self.config.experiment.explore_range,
        ));
        if eps > 0.0 && self.rng.gen::<f64>() < eps {
            return Action {
                u: self.uniform(scale),
                policy: POLICY_EXPLORE,
                predicted_cost: 0.0,
            };
        }
        if !self.config.experiment.pd_candidates.is_empty() {
            self.pd_candidates(x);
            self.planner.set_candidates(&self.candidates);
        }
        let Some(model) = self.model.as_ref() else {
            return Action {
                u: vec![0.0; m],
                policy: POLICY_FALLBACK,
                predicted_cost: 0.0,
            };
        };
        for (d, s) in self.x32.iter_mut().zip(x) {
            *d = *s as f32;
        }
        match self.planner.plan(model, &self.cost, &self.x32) {
            Ok(plan) if plan.fallback.is_none() => Action {
                u: plan.action.iter().map(|&v| v as f64).collect(),
                policy: PolicyKind::Mpc.code(),
                predicted_cost: plan.predicted_cost as f64,
            },
            Ok(plan) => Action {
                u: plan.action.iter().map(|&v| v as f64).collect(),
                policy: POLICY_FALLBACK,
                predicted_cost: 0.0,
            },
            Err(_) => Action {
                u: vec![0.0; m],
                policy: POLICY_FALLBACK,
                predicted_cost: 0.0,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pd_candidates_are_the_noiseless_pd_scaled_clamped_and_held() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let sets = vec!["experiment.pd_candidates=[0.5, 4.0]".to_string()];
        let cfg = crate::config::load(&root.join("configs/insertion-cem.toml"), &sets)
            .expect("config")
            .config;
        let pd = cfg.task.pd.clone().expect("pd");
        let (nj, m) = (cfg.plant.joints.len(), cfg.action_dim());
        // Each joint 0.1 rad short of its target, moving at 0.2 rad/s.
        let mut x = vec![0.0; cfg.state_dim()];
        for j in 0..nj {
            x[j] = pd.target[j] - 0.1;
            x[nj + j] = 0.2;
        }
        let mut c = Controller::new(&cfg).expect("controller");
        c.begin_episode(PolicyKind::Mpc, 1);
        c.pd_candidates(&x);
        let h = c.planner.horizon();
        assert_eq!(c.candidates.len(), 2 * h * m);
        for (i, g) in [0.5, 4.0].into_iter().enumerate() {
            let seq = &c.candidates[i * h * m..(i + 1) * h * m];
            for row in seq.chunks_exact(m) {
                for (j, &v) in row.iter().enumerate() {
                    let u = (g * (pd.kp * 0.1 - pd.kd * 0.2))
                        .clamp(cfg.task.action_low[j], cfg.task.action_high[j]);
                    assert!((v as f64 - u).abs() < 1e-5, "g {g} joint {j}: {v}");
                }
            }
        }
        // Scaled by 4 the wrist's torque (limit 1 N m) is on its bound, by 0.5 not.
        assert_eq!(c.candidates[h * m + m - 1], 1.0);
        assert!(c.candidates[m - 1] < 1.0);
    }
}
