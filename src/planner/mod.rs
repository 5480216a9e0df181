//! MPC planners over a learned (or any) [`Dynamics`] model (thesis 3.4–3.5): random
//! shooting (Algorithm 3), the cross-entropy method (Algorithm 4) and gradient descent
//! through the rollout (Algorithm 2), behind one [`Planner`] trait. Pure computation: no
//! I/O, buffers owned by the planner and reused, a seeded RNG per planner.
//!
//! The cost of an action sequence u_0..u_{H−1} from x_0 is
//! `V = Σ_{k=0}^{H−1} c(x_{k+1}, u_k)` with `x_{k+1} = step(x_k, u_k)`: eq. 3.4/3.8 with
//! each action paired with the state it leads to. The thesis' sum pairs u_k with x_k
//! instead; the two differ by c(x_0, ·), a constant the actions cannot change, and by the
//! state reached by the last action, which this form also scores.
//!
//! Every plan is finite and within the bounds. When no candidate has a finite cost (the
//! model gave NaN or ±inf) or x_0 is not finite, the planner returns the safe action —
//! zero clamped to the bounds — and says so in [`Plan::fallback`].

pub mod cem;
pub mod gradient;
mod pool;
mod population;
pub mod random_shooting;
mod rollout;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::cost::Cost;
pub use crate::model::Dynamics;

pub use cem::Cem;
pub use gradient::GradientDescent;
pub use population::BLOCK_ROWS;
pub use random_shooting::RandomShooting;

/// The result of one planning step.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The first action of the best sequence: finite, within [lo, hi].
    pub action: Vec<f32>,
    /// The predicted cost V over the horizon of the returned sequence; `f32::MAX` when
    /// the planner fell back.
    pub predicted_cost: f32,
    /// Why the planner returned the safe action instead of a planned one, if it did.
    pub fallback: Option<Fallback>,
}

/// Why a plan is the safe action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fallback {
    /// Every candidate's predicted cost was NaN or infinite.
    NonFiniteCost,
    /// The current state had a NaN or infinite value.
    NonFiniteState,
}

/// Errors of building or calling a planner: wrong dimensions or a bad configuration.
#[derive(Debug, Error)]
pub enum PlanError {
    /// The model, cost, bounds or state disagree on a dimension.
    #[error("planner: {what} has dimension {got}, expected {expected}")]
    Dimension {
        /// Which one.
        what: &'static str,
        /// Its dimension.
        got: usize,
        /// The planner's.
        expected: usize,
    },
    /// The planner configuration is invalid.
    #[error("planner config: {0}")]
    Config(String),
}

/// A receding-horizon optimiser (mujoco_mpc's `Planner`, mbrl-lib's
/// `TrajectoryOptimizer`).
pub trait Planner: Send {
    /// Forgets the warm start: call at the start of every episode.
    fn reset(&mut self);
    /// Restarts the random stream (give each episode its own seed).
    fn reseed(&mut self, seed: u64);
    /// Plans from `x0` over `model` and `cost`; returns the first action.
    fn plan(&mut self, model: &dyn Dynamics, cost: &Cost, x0: &[f32]) -> Result<Plan, PlanError>;
    /// The planning horizon H.
    fn horizon(&self) -> usize;
    /// The algorithm's config name ("random_shooting", "cem", "gradient").
    fn kind(&self) -> &'static str;
    /// Sequences (each H × m, flat, clamped to the bounds; a partial last one is
    /// dropped) to score beside the planner's own at the next calls, e.g. a prior
    /// policy's actions held over the horizon; replaced by each call of this method,
    /// none after [`Planner::reset`]. Random shooting and CEM use them (each planner's
    /// module docs say how); gradient descent ignores them.
    fn set_candidates(&mut self, _seqs: &[f32]) {}
}

/// A scalar or one value per action dimension.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerDim {
    /// The same value for every dimension.
    Scalar(f32),
    /// One value per action dimension.
    Vector(Vec<f32>),
}

impl PerDim {
    /// The values for `dim` dimensions, or an error naming `what`.
    pub fn expand(&self, dim: usize, what: &str) -> Result<Vec<f32>, PlanError> {
        let v = match self {
            PerDim::Scalar(s) => vec![*s; dim],
            PerDim::Vector(v) if v.len() == dim => v.clone(),
            PerDim::Vector(v) if v.len() == 1 => vec![v[0]; dim],
            PerDim::Vector(v) => {
                return Err(PlanError::Config(format!(
                    "{what} has {} values for {dim} action dimensions",
                    v.len()
                )))
            }
        };
        if v.iter().all(|x| x.is_finite()) {
            Ok(v)
        } else {
            Err(PlanError::Config(format!("{what} must be finite")))
        }
    }
}

/// Which planner and its settings; `[planner] kind = "cem"` in the task config. Defaults
/// are the thesis' insertion settings (4.4.2–4.4.4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PlannerConfig {
    /// Random shooting, Algorithm 3.
    RandomShooting {
        /// Horizon H, steps. Default 10.
        #[serde(default = "default_horizon")]
        horizon: usize,
        /// Sequences K. Default 2000.
        #[serde(default = "default_rs_samples")]
        samples: usize,
        /// Sample actions uniformly in ±range (per dimension), intersected with the
        /// bounds. Default: the bounds themselves.
        #[serde(default)]
        range: Option<PerDim>,
        /// Threads the K rollouts are split across (1 = the calling thread only). The
        /// plan does not depend on it. Default 1.
        #[serde(default = "default_threads")]
        threads: usize,
        /// Score the previous call's chosen sequence, shifted one step, beside the K
        /// fresh ones and keep it while it is the cheapest (a choice beyond the thesis'
        /// Algorithm 3, like CEM's warm start). Default false.
        #[serde(default)]
        warm_start: bool,
        /// Probability in [0, 1) that a sampled torque repeats the same sequence's
        /// previous step instead of a fresh uniform draw: each value is still uniform
        /// within the bounds, but a sequence pushes the same way for 1 / (1 − hold) steps
        /// on average (a choice beyond the thesis' Algorithm 3). Default 0: every step
        /// drawn afresh.
        #[serde(default)]
        hold: f32,
        /// Gradient steps that refine the chosen sequence through the model, each kept
        /// only if the predicted cost falls (a choice beyond the thesis' Algorithm 3; see
        /// `planner/random_shooting.rs`). Default 0: off, the cheapest draw's first
        /// action as it is.
        #[serde(default)]
        refine_steps: usize,
        /// The refinement's first step size γ (action units per unit of dV/du), halved
        /// after every step that would raise the cost. Default 0.5.
        #[serde(default = "default_lr")]
        refine_learning_rate: f32,
        /// With the refinement on, how many of the cheapest sequences (the carried-over
        /// one among them, with warm start) are refined; the one cheapest after its
        /// refinement gives the action. Default 1: the cheapest only.
        #[serde(default = "default_candidates")]
        refine_candidates: usize,
    },
    /// Cross-entropy method, Algorithm 4.
    Cem {
        /// Horizon H, steps. Default 10.
        #[serde(default = "default_horizon")]
        horizon: usize,
        /// Samples K per iteration. Default 200.
        #[serde(default = "default_cem_samples")]
        samples: usize,
        /// Elites refitted per iteration (the thesis' "rarity parameter"). Default 10.
        #[serde(default = "default_elites")]
        elites: usize,
        /// Iterations. Default 4.
        #[serde(default = "default_iterations")]
        iterations: usize,
        /// Initial mean per action dimension (action units). Default 0.
        #[serde(default = "default_init_mean")]
        init_mean: PerDim,
        /// Initial variance per action dimension (action units²), e.g.
        /// `[36, 36, 36, 4, 1, 1, 1]`. Default 1.
        #[serde(default = "default_init_var")]
        init_var: PerDim,
        /// Smoothing of the refit, `new = alpha · old + (1 − alpha) · elites`, in [0, 1).
        /// Default 0 (Algorithm 4; Chua et al. use 0.1).
        #[serde(default)]
        alpha: f32,
        /// Threads the K rollouts are split across (1 = the calling thread only). The
        /// plan does not depend on it. Default 1.
        #[serde(default = "default_threads")]
        threads: usize,
        /// Gradient steps that refine the final mean (and the cheapest elites) through
        /// the model, each kept only if the predicted cost falls (a choice beyond the
        /// thesis' Algorithm 4, after Huang et al. 2021's CEM-GD; see `planner/cem.rs`).
        /// Default 0: off, the final mean's first action as it is.
        #[serde(default)]
        refine_steps: usize,
        /// The refinement's first step size γ (action units per unit of dV/du), halved
        /// after every step that would raise the cost. Default 0.5.
        #[serde(default = "default_lr")]
        refine_learning_rate: f32,
        /// With the refinement on, how many sequences are refined: the final mean and
        /// the last iteration's `refine_candidates − 1` cheapest elites; the one cheapest
        /// after its refinement becomes the mean. Default 1: the mean only.
        #[serde(default = "default_candidates")]
        refine_candidates: usize,
        /// How the samples are drawn: `"clipped"` (the default: a normal around the
        /// mean, clipped to the bounds) or `"truncated"` (Chua et al.'s: the normal
        /// truncated to ±2 sd, the sd capped at half the room to the nearer bound; see
        /// `planner/cem.rs`).
        #[serde(default)]
        sampling: cem::Sampling,
    },
    /// Gradient descent through the rollout, Algorithm 2.
    Gradient {
        /// Horizon H, steps. Default 10.
        #[serde(default = "default_horizon")]
        horizon: usize,
        /// Gradient steps n_steps. Default 9.
        #[serde(default = "default_steps")]
        steps: usize,
        /// Learning rate γ (action units per unit of dV/du). Default 0.5.
        #[serde(default = "default_lr")]
        learning_rate: f32,
        /// Accepted for a uniform config; one sequence is planned on the calling thread.
        /// Default 1.
        #[serde(default = "default_threads")]
        threads: usize,
    },
}

fn default_threads() -> usize {
    1
}
fn default_horizon() -> usize {
    10
}
fn default_rs_samples() -> usize {
    2000
}
fn default_cem_samples() -> usize {
    200
}
fn default_elites() -> usize {
    10
}
fn default_iterations() -> usize {
    4
}
fn default_init_mean() -> PerDim {
    PerDim::Scalar(0.0)
}
fn default_init_var() -> PerDim {
    PerDim::Scalar(1.0)
}
fn default_steps() -> usize {
    9
}
fn default_lr() -> f32 {
    0.5
}
fn default_candidates() -> usize {
    1
}

/// The sequences of [`Planner::set_candidates`] as random shooting and CEM keep them:
/// whole, clamped to the bounds, laid out step major as the batched rollout takes them.
#[derive(Debug, Default)]
pub(crate) struct Candidates {
    /// `[(t · n + j) · m + d]` for sequence j of n, step t, dimension d
    /// ([`rollout::StepModel::costs`]' layout).
    by_step: Vec<f32>,
    costs: Vec<f32>,
    n: usize,
    m: usize,
}

impl Candidates {
    /// Keeps the whole H × m sequences of `seqs` (each contiguous; a partial last one
    /// dropped), clamped.
    pub(crate) fn set(&mut self, bounds: &Bounds, horizon: usize, seqs: &[f32]) {
        let m = bounds.dim();
        let hm = horizon * m;
        self.m = m;
        self.n = seqs.len().checked_div(hm).unwrap_or(0);
        self.by_step.clear();
        self.by_step.resize(self.n * hm, 0.0);
        for (j, seq) in seqs.chunks_exact(hm).enumerate() {
            for (t, u) in seq.chunks_exact(m).enumerate() {
                let at = (t * self.n + j) * m;
                self.by_step[at..at + m].copy_from_slice(u);
            }
        }
        bounds.clamp_rows(&mut self.by_step);
    }

    /// Forgets them.
    pub(crate) fn clear(&mut self) {
        self.n = 0;
        self.by_step.clear();
    }

    /// How many there are.
    pub(crate) fn count(&self) -> usize {
        self.n
    }

    /// Each one's predicted cost V from `x0` (+inf where not finite), in their order.
    pub(crate) fn score(
        &mut self,
        model: &rollout::StepModel,
        cost: &Cost,
        x0: &[f32],
        horizon: usize,
        sc: &mut rollout::Scratch,
    ) -> &[f32] {
        self.costs.resize(self.n, 0.0);
        if self.n > 0 {
            let (n, m) = (self.n, self.m);
            model.costs(cost, x0, &self.by_step, n, horizon, m, &mut self.costs, sc);
        }
        &self.costs
    }

    /// Copies sequence `j` into `out` (H × m).
    pub(crate) fn copy_sequence(&self, j: usize, out: &mut [f32]) {
        let (n, m) = (self.n, self.m);
        for (t, u) in out.chunks_exact_mut(m).enumerate() {
            let at = (t * n + j) * m;
            u.copy_from_slice(&self.by_step[at..at + m]);
        }
    }
}

/// Action bounds, checked: same length, finite, lo ≤ hi.
#[derive(Clone, Debug, PartialEq)]
pub struct Bounds {
    /// Lower bound per action dimension.
    pub lo: Vec<f32>,
    /// Upper bound per action dimension.
    pub hi: Vec<f32>,
}

impl Bounds {
    /// Checks and stores the bounds.
    pub fn new(lo: &[f32], hi: &[f32]) -> Result<Bounds, PlanError> {
        if lo.len() != hi.len() {
            return Err(PlanError::Dimension {
                what: "hi bound",
                got: hi.len(),
                expected: lo.len(),
            });
        }
        if lo.is_empty() {
            return Err(PlanError::Config("action bounds are empty".into()));
        }
        for (l, h) in lo.iter().zip(hi) {
            if !(l.is_finite() && h.is_finite() && l <= h) {
                return Err(PlanError::Config(format!(
                    "action bounds must be finite with lo <= hi, got [{l}, {h}]"
                )));
            }
        }
        Ok(Bounds {
            lo: lo.to_vec(),
            hi: hi.to_vec(),
        })
    }

    /// Action dimension.
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// Clamps a sequence of actions (any number of rows) into the bounds in place;
    /// NaN becomes the safe value.
    pub fn clamp_rows(&self, us: &mut [f32]) {
        let m = self.dim();
        for row in us.chunks_exact_mut(m) {
            for ((u, l), h) in row.iter_mut().zip(&self.lo).zip(&self.hi) {
                *u = if u.is_nan() {
                    0.0f32.clamp(*l, *h)
                } else {
                    u.clamp(*l, *h)
                };
            }
        }
    }

    /// The safe action: zero clamped to the bounds.
    pub fn safe_action(&self) -> Vec<f32> {
        self.lo
            .iter()
            .zip(&self.hi)
            .map(|(l, h)| 0.0f32.clamp(*l, *h))
            .collect()
    }

    /// The fallback plan.
    pub fn fallback(&self, why: Fallback) -> Plan {
        Plan {
            action: self.safe_action(),
            predicted_cost: f32::MAX,
            fallback: Some(why),
        }
    }
}

/// Builds the configured planner for the bounds, seeded.
impl PlannerConfig {
    /// The planning horizon H, steps.
    pub fn horizon(&self) -> usize {
        match self {
            PlannerConfig::RandomShooting { horizon, .. }
            | PlannerConfig::Cem { horizon, .. }
            | PlannerConfig::Gradient { horizon, .. } => *horizon,
        }
    }
    /// Threads the rollouts are split across.
    pub fn threads(&self) -> usize {
        match self {
            PlannerConfig::RandomShooting { threads, .. }
            | PlannerConfig::Cem { threads, .. }
            | PlannerConfig::Gradient { threads, .. } => *threads,
        }
    }
    /// Sets the number of threads the rollouts are split across (at least 1).
    pub fn set_threads(&mut self, n: usize) {
        match self {
            PlannerConfig::RandomShooting { threads, .. }
            | PlannerConfig::Cem { threads, .. }
            | PlannerConfig::Gradient { threads, .. } => *threads = n.max(1),
        }
    }
    /// The `kind` key of this planner (`random_shooting`, `cem`, `gradient`).
    pub fn kind_name(&self) -> &'static str {
        match self {
            PlannerConfig::RandomShooting { .. } => "random_shooting",
            PlannerConfig::Cem { .. } => "cem",
            PlannerConfig::Gradient { .. } => "gradient",
        }
    }
}

/// Builds the configured planner for actions within `lo..=hi`.
pub fn build(
    cfg: &PlannerConfig,
    lo: &[f32],
    hi: &[f32],
    seed: u64,
) -> Result<Box<dyn Planner>, PlanError> {
    let bounds = Bounds::new(lo, hi)?;
    if cfg.threads() == 0 {
        return Err(PlanError::Config("threads must be at least 1".into()));
    }
    Ok(match cfg {
        PlannerConfig::RandomShooting {
            horizon,
            samples,
            range,
            threads,
            warm_start,
            hold,
            refine_steps,
            refine_learning_rate,
            refine_candidates,
        } => Box::new(
            RandomShooting::new(
                bounds,
                *horizon,
                *samples,
                range.as_ref(),
                seed,
                *threads,
                *warm_start,
            )?
            .with_hold(*hold)?
            .with_refine(*refine_steps, *refine_learning_rate)?
            .with_refine_candidates(*refine_candidates)?,
        ),
        PlannerConfig::Cem {
            horizon,
            samples,
            elites,
            iterations,
            init_mean,
            init_var,
            alpha,
            threads,
            refine_steps,
            refine_learning_rate,
            refine_candidates,
            sampling,
        } => Box::new(
            Cem::new(
                bounds,
                cem::CemParams {
                    horizon: *horizon,
                    samples: *samples,
                    elites: *elites,
                    iterations: *iterations,
                    init_mean: init_mean.clone(),
                    init_var: init_var.clone(),
                    alpha: *alpha,
                },
                seed,
                *threads,
            )?
            .with_refine(*refine_steps, *refine_learning_rate)?
            .with_refine_candidates(*refine_candidates)?
            .with_sampling(*sampling),
        ),
        PlannerConfig::Gradient {
            horizon,
            steps,
            learning_rate,
            threads: _,
        } => Box::new(GradientDescent::new(
            bounds,
            *horizon,
            *steps,
            *learning_rate,
        )?),
    })
}

/// Checks that the model, cost, bounds and state agree.
pub(crate) fn check_dims(
    model: &dyn Dynamics,
    cost: &Cost,
    bounds: &Bounds,
    x0: &[f32],
) -> Result<(), PlanError> {
    let s = model.state_dim();
    let m = bounds.dim();
    for (what, got, expected) in [
        ("model action", model.action_dim(), m),
        ("cost state", cost.state_dim(), s),
        ("cost action", cost.action_dim(), m),
        ("state x0", x0.len(), s),
    ] {
        if got != expected {
            return Err(PlanError::Dimension {
                what,
                got,
                expected,
            });
        }
    }
    Ok(())
}

/// Index of the smallest finite cost, if any.
pub(crate) fn argmin_finite(costs: &[f32]) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (i, &c) in costs.iter().enumerate() {
        if c.is_finite() && best.is_none_or(|(_, b)| c < b) {
            best = Some((i, c));
        }
    }
    best.map(|(i, _)| i)
}
