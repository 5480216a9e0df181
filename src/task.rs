//! The task as data: episode length, action bounds, termination limits, the success
//! test, the evaluation cost (thesis eqs. 4.8, 4.11) and the PD initial policy
//! (eq. 4.15). Nothing here knows which robot it is.

use serde::{Deserialize, Serialize};

/// A state entry whose magnitude ends the episode as a failure (cart-pole: |θ| > 0.2).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Limit {
    /// Index into the state vector.
    pub index: usize,
    /// The episode ends when `|x[index]|` exceeds this.
    pub max_abs: f64,
}

/// When an episode counts as a success.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Success {
    /// All steps taken without hitting a termination limit (cart-pole: balanced).
    Survive,
    /// At the last step every point is within `radius` of its target: `indices` holds 3
    /// state indices per point, `target` the matching coordinates (insertion: the peg in
    /// the hole, 1 cm).
    PointsNear {
        indices: Vec<usize>,
        target: Vec<f64>,
        /// m.
        radius: f64,
    },
}

/// One quadratic term of the evaluation state cost: `Σ_i (x[indices[i]] − target[i])²`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EvalTerm {
    pub indices: Vec<usize>,
    /// Default: zeros.
    #[serde(default)]
    pub target: Vec<f64>,
}

/// Joint-space PD toward a target (thesis 4.4.1): u = Kp (q_r - q) + Kd (0 - q̇) + n,
/// clamped to the action bounds. Joint j of the state drives actuator j.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PdConfig {
    /// Target joint positions q_r (one per actuator), rad.
    pub target: Vec<f64>,
    /// Proportional gain (thesis: 10), N·m/rad.
    pub kp: f64,
    /// Derivative gain (thesis: 3), N·m·s/rad.
    pub kd: f64,
    /// Exploration noise: uniform ± this fraction of each action bound. Default 0.1.
    #[serde(default = "default_pd_noise")]
    pub noise: f64,
    /// Step-to-step correlation ρ of the noise, in [0, 1): n_k = ρ n_{k-1} + √(1 − ρ²) w_k
    /// with w_k the uniform draw above (the first step: n_0 = w_0), so each step's noise
    /// has the same spread as white noise but persists for about 1/(1 − ρ) steps and
    /// carries the arm away from the PD's path instead of averaging out. Default 0 (white).
    #[serde(default)]
    pub noise_correlation: f64,
}

impl PdConfig {
    /// The PD's torque on actuator `j` without its noise, Kp (q_r − q) − Kd q̇, in state
    /// `x` laid out [q (`joints`), q̇ (`joints`), …].
    pub fn feedback(&self, x: &[f64], joints: usize, j: usize) -> f64 {
        self.kp * (self.target[j] - x[j]) - self.kd * x[joints + j]
    }
}

fn default_pd_noise() -> f64 {
    0.1
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// A short name, used in the run directory's name.
    pub name: String,
    /// Control steps per MPC episode (cart-pole: 100 at 50 Hz; insertion: 100 at 20 Hz).
    pub steps: usize,
    /// Lower action bounds, one per actuator (N or N·m).
    pub action_low: Vec<f64>,
    /// Upper action bounds.
    pub action_high: Vec<f64>,
    /// State limits that end an episode as a failure. Default: none.
    #[serde(default)]
    pub terminate: Vec<Limit>,
    /// The success test.
    pub success: Success,
    /// Evaluation state cost (thesis eqs. 4.8 / 4.11): the sum over the episode's states
    /// of these terms; not what the planner minimises.
    pub eval: Vec<EvalTerm>,
    /// The PD initial policy, where the task has one.
    #[serde(default)]
    pub pd: Option<PdConfig>,
}

impl TaskConfig {
    pub fn validate(&self, n: usize, m: usize) -> Result<(), (String, String)> {
        let bad = |k: &str, w: String| Err((format!("task.{k}"), w));
        if self.action_low.len() != m || self.action_high.len() != m {
            return bad(
                "action_low",
                format!("action bounds need {m} entries (one per actuator)"),
            );
        }
        for i in 0..m {
            let (lo, hi) = (self.action_low[i], self.action_high[i]);
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return bad("action_high", format!("entry {i}: need finite low <= high"));
            }
        }
        for l in &self.terminate {
            if l.index >= n {
                return bad("terminate", format!("index {} >= state size {n}", l.index));
            }
        }
        if let Success::PointsNear {
            indices,
            target,
            radius,
        } = &self.success
        {
            if indices.len() % 3 != 0 || indices.len() != target.len() || indices.is_empty() {
                return bad(
                    "success",
                    "points_near needs 3 indices per point and a target for each".into(),
                );
            }
            if indices.iter().any(|&i| i >= n) || *radius <= 0.0 {
                return bad("success", "index out of range or radius <= 0".into());
            }
        }
        for (k, t) in self.eval.iter().enumerate() {
            if t.indices.iter().any(|&i| i >= n) {
                return bad("eval", format!("term {k}: index out of range"));
            }
            if !t.target.is_empty() && t.target.len() != t.indices.len() {
                return bad("eval", format!("term {k}: target length != indices length"));
            }
        }
        if let Some(pd) = &self.pd {
            if pd.target.len() != m || n < 2 * m {
                return bad(
                    "pd.target",
                    format!("needs {m} entries and a joint per actuator"),
                );
            }
            if !(0.0..1.0).contains(&pd.noise_correlation) {
                return bad("pd.noise_correlation", "must be in [0, 1)".into());
            }
        }
        Ok(())
    }

    /// True when `x` violates a termination limit.
    pub fn terminated(&self, x: &[f64]) -> bool {
        self.terminate.iter().any(|l| {
            x.get(l.index)
                .is_none_or(|v| !v.is_finite() || v.abs() > l.max_abs)
        })
    }

    /// Evaluation state cost of one state.
    pub fn eval_cost(&self, x: &[f64]) -> f64 {
        self.eval
            .iter()
            .map(|t| {
                t.indices
                    .iter()
                    .enumerate()
                    .map(|(k, &i)| {
                        let d = x.get(i).copied().unwrap_or(f64::NAN)
                            - t.target.get(k).copied().unwrap_or(0.0);
                        d * d
                    })
                    .sum::<f64>()
            })
            .sum()
    }

    /// The success test, given the final state and whether the episode ran its course.
    pub fn success(&self, x_final: &[f64], completed: bool) -> bool {
        match &self.success {
            Success::Survive => completed,
            Success::PointsNear { radius, .. } => {
                self.point_distance(x_final).is_some_and(|d| d <= *radius)
            }
        }
    }

    /// Whether a recorded episode succeeded, from its last transition's next state and its
    /// number of rows: it ran its course when it has `steps` rows and its final state is
    /// not past a termination limit (the logger's test, without the sim's status, which a
    /// dataset does not keep).
    pub fn recorded_success(&self, x_final: &[f64], rows: usize) -> bool {
        self.success(x_final, rows >= self.steps && !self.terminated(x_final))
    }

    /// For a `points_near` task, the distance that decides success: the largest of the
    /// tracked points' distances to their targets in state `x`, m (NaN if a coordinate is
    /// missing or not finite). None for other success tests.
    pub fn point_distance(&self, x: &[f64]) -> Option<f64> {
        let Success::PointsNear {
            indices, target, ..
        } = &self.success
        else {
            return None;
        };
        let mut worst = 0.0f64;
        for (ix, t) in indices.chunks(3).zip(target.chunks(3)) {
            let d2: f64 = ix
                .iter()
                .zip(t)
                .map(|(&i, &ti)| {
                    let d = x.get(i).copied().unwrap_or(f64::NAN) - ti;
                    d * d
                })
                .sum();
            let d = d2.sqrt();
            if d.is_nan() {
                return Some(f64::NAN);
            }
            worst = worst.max(d);
        }
        Some(worst)
    }

    /// Clamps an action to the bounds; a non-finite entry becomes the bound-clamped zero.
    pub fn clamp_action(&self, u: &mut [f64]) {
        for (i, v) in u.iter_mut().enumerate() {
            let (lo, hi) = (self.action_low[i], self.action_high[i]);
            if !v.is_finite() {
                *v = 0.0;
            }
            *v = v.clamp(lo, hi);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn task() -> TaskConfig {
        TaskConfig {
            name: "t".into(),
            steps: 10,
            action_low: vec![-1.0],
            action_high: vec![2.0],
            terminate: vec![Limit {
                index: 1,
                max_abs: 0.2,
            }],
            success: Success::Survive,
            eval: vec![EvalTerm {
                indices: vec![1],
                target: vec![],
            }],
            pd: None,
        }
    }

    #[test]
    fn clamp_and_terminate() {
        let t = task();
        let mut u = [f64::NAN];
        t.clamp_action(&mut u);
        assert_eq!(u, [0.0]);
        let mut u = [5.0];
        t.clamp_action(&mut u);
        assert_eq!(u, [2.0]);
        assert!(t.terminated(&[0.0, 0.3]));
        assert!(t.terminated(&[0.0, f64::NAN]));
        assert!(!t.terminated(&[9.0, -0.1]));
        assert_eq!(t.eval_cost(&[3.0, 0.5]), 0.25);
        assert!(t.validate(2, 1).is_ok());
        assert!(t.validate(1, 1).is_err());
    }

    #[test]
    fn points_near() {
        let mut t = task();
        t.success = Success::PointsNear {
            indices: vec![0, 1, 2],
            target: vec![0.0, 0.0, 0.0],
            radius: 0.01,
        };
        assert!(t.success(&[0.005, 0.005, 0.005], true));
        assert!(!t.success(&[0.01, 0.01, 0.0], true));
        // Two points: the distance is the larger one's, and it decides success.
        t.success = Success::PointsNear {
            indices: vec![0, 1, 2, 3, 4, 5],
            target: vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
            radius: 0.01,
        };
        let x = [0.003, 0.004, 0.0, 1.0, 1.009, 1.0];
        assert!((t.point_distance(&x).unwrap() - 0.009).abs() < 1e-9);
        assert!(t.success(&x, true));
        let far = [0.0, 0.0, 0.0, 1.0, 1.02, 1.0];
        assert!((t.point_distance(&far).unwrap() - 0.02).abs() < 1e-9);
        assert!(!t.success(&far, true));
        let nan = [f64::NAN, 0.0, 0.0, 1.0, 1.0, 1.0];
        assert!(t.point_distance(&nan).unwrap().is_nan());
        assert!(!t.success(&nan, true));
        assert!(
            !t.success(&x[..4], true),
            "a missing coordinate is no success"
        );
        t.success = Success::Survive;
        assert_eq!(t.point_distance(&x), None);
    }

    #[test]
    fn recorded_success() {
        let mut t = task();
        // Survive: every step recorded and the last state within the limits.
        assert!(t.recorded_success(&[0.0, 0.1], 10));
        assert!(!t.recorded_success(&[0.0, 0.1], 9), "cut short");
        assert!(
            !t.recorded_success(&[0.0, 0.3], 10),
            "past a limit at the last step"
        );
        // Points near: the final state decides, whatever the number of rows.
        t.success = Success::PointsNear {
            indices: vec![0],
            target: vec![0.0],
            radius: 0.01,
        };
        assert!(t.recorded_success(&[0.005, 0.0], 10));
        assert!(t.recorded_success(&[0.005, 0.0], 3));
        assert!(!t.recorded_success(&[0.02, 0.0], 10));
    }
}
