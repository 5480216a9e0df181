//! The cross-entropy method (thesis Algorithm 4, after Chua et al. 2018's code): a
//! diagonal Gaussian over the H × m action sequence; each iteration draws K sequences
//! (clipped to the bounds), rolls them out in one batch per step, and refits the mean and
//! variance to the `elites` cheapest. The returned action is the first step of the final
//! mean.
//!
//! Warm start (as in Chua et al.'s `MPC` optimiser): each call starts from the previous
//! call's final mean shifted one step earlier, the last step filled with the initial mean;
//! the variance restarts from the initial variance at every call, so the search width does
//! not collapse across steps. [`Planner::reset`] restarts the mean from the initial mean.
//!
//! The sampling, the batched rollout and the threads are `Population`'s (`planner/population.rs`); this file is
//! the algorithm: sample around the mean, score, refit to the elites, repeat.

use rand::{RngCore, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

use super::population::{Lanes, Population, Sampler};
use super::rollout::FoldedSet;
use super::{
    argmin_finite, check_dims, Bounds, Dynamics, Fallback, PerDim, Plan, PlanError, Planner,
};
use crate::cost::Cost;

/// `u = mean + sd · N(0, 1)` per step and dimension (H × m each), clipped to the bounds.
struct Gaussian<'a> {
    mean: &'a [f32],
    sd: &'a [f32],
    bounds: &'a Bounds,
}

impl Sampler for Gaussian<'_> {
    #[inline(always)]
    fn fill(&self, rng: &mut Lanes, t: usize, _prev: &[f32], rows: &mut [f32]) {
        let m = self.bounds.dim();
        let (mean, sd) = (&self.mean[t * m..(t + 1) * m], &self.sd[t * m..(t + 1) * m]);
        for row in rows.chunks_exact_mut(m) {
            for ((u, mu), sd) in row.iter_mut().zip(mean).zip(sd) {
                let z: f32 = StandardNormal.sample(rng);
                *u = mu + sd * z;
            }
        }
        self.bounds.clamp_rows(rows);
    }
}

/// CEM settings (see [`super::PlannerConfig::Cem`] for their meaning and defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct CemParams {
    /// Horizon H.
    pub horizon: usize,
    /// Samples K per iteration.
    pub samples: usize,
    /// Elites per refit.
    pub elites: usize,
    /// Iterations.
    pub iterations: usize,
    /// Initial mean per action dimension.
    pub init_mean: PerDim,
    /// Initial variance per action dimension.
    pub init_var: PerDim,
    /// Refit smoothing in [0, 1).
    pub alpha: f32,
}

/// The CEM planner.
#[derive(Debug)]
pub struct Cem {
    bounds: Bounds,
    horizon: usize,
    samples: usize,
    elites: usize,
    iterations: usize,
    alpha: f32,
    init_mean: Vec<f32>,
    init_var: Vec<f32>,
    rng: Pcg64Mcg,
    /// Current mean, H × m; after a plan, its solution.
    mean: Vec<f32>,
    var: Vec<f32>,
    /// √var, the sampling width of the current iteration.
    sd: Vec<f32>,
    /// Whether `mean` holds a previous solution to shift.
    warm: bool,
    population: Population,
    folded: FoldedSet,
    order: Vec<usize>,
    /// The elites' sequences of the current iteration, e × H × m.
    elite_seqs: Vec<f32>,
    one_cost: Vec<f32>,
}

impl Cem {
    /// A CEM planner for the bounds; the samples are rolled out on up to `threads`
    /// threads (the result does not depend on it).
    pub fn new(bounds: Bounds, p: CemParams, seed: u64, threads: usize) -> Result<Cem, PlanError> {
        let m = bounds.dim();
        if p.horizon == 0 || p.samples == 0 || p.elites == 0 {
            return Err(PlanError::Config(
                "cem: horizon, samples and elites must be at least 1".into(),
            ));
        }
        if p.elites > p.samples {
            return Err(PlanError::Config(format!(
                "cem: elites ({}) must not exceed samples ({})",
                p.elites, p.samples
            )));
        }
        if !(0.0..1.0).contains(&p.alpha) {
            return Err(PlanError::Config("cem: alpha must be in [0, 1)".into()));
        }
        let init_mean = p.init_mean.expand(m, "cem init_mean")?;
        let init_var = p.init_var.expand(m, "cem init_var")?;
        if init_var.iter().any(|v| *v < 0.0) {
            return Err(PlanError::Config("cem: init_var must be >= 0".into()));
        }
        let mut init_mean_clamped = init_mean;
        bounds.clamp_rows(&mut init_mean_clamped);
        let h = p.horizon;
        let mut cem = Cem {
            horizon: h,
            samples: p.samples,
            elites: p.elites,
            iterations: p.iterations,
            alpha: p.alpha,
            init_mean: init_mean_clamped,
            init_var,
            rng: Pcg64Mcg::seed_from_u64(seed),
            mean: vec![0.0; h * m],
            var: vec![0.0; h * m],
            sd: vec![0.0; h * m],
            warm: false,
            population: Population::new(p.samples, h, m, threads),
            order: (0..p.samples).collect(),
            elite_seqs: vec![0.0; p.elites * h * m],
            folded: FoldedSet::default(),
            one_cost: vec![0.0; 1],
            bounds,
        };
        cem.reset();
        Ok(cem)
    }

    /// The mean sequence (H × m): after a plan, the solution it took its action from.
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }

    /// The mean the next plan will start from: the solution shifted one step (the last
    /// step the initial mean), or the initial mean after [`Planner::reset`].
    pub fn warm_start_mean(&self) -> Vec<f32> {
        let m = self.bounds.dim();
        if !self.warm {
            return self.init_mean.repeat(self.horizon);
        }
        let mut out = self.mean[m..].to_vec();
        out.extend_from_slice(&self.init_mean);
        out
    }
}

impl Planner for Cem {
    fn reset(&mut self) {
        self.mean = self.init_mean.repeat(self.horizon);
        self.warm = false;
    }

    fn reseed(&mut self, seed: u64) {
        self.rng = Pcg64Mcg::seed_from_u64(seed);
    }

    fn plan(&mut self, model: &dyn Dynamics, cost: &Cost, x0: &[f32]) -> Result<Plan, PlanError> {
        check_dims(model, cost, &self.bounds, x0)?;
        if !x0.iter().all(|v| v.is_finite()) {
            return Ok(self.bounds.fallback(Fallback::NonFiniteState));
        }
        let (m, h, k, e) = (self.bounds.dim(), self.horizon, self.samples, self.elites);
        if self.warm {
            self.mean.copy_within(m.., 0);
            self.mean[(h - 1) * m..].copy_from_slice(&self.init_mean);
        }
        for t in 0..h {
            self.var[t * m..(t + 1) * m].copy_from_slice(&self.init_var);
        }
        let model = self.folded.load(model);
        let mut best: Option<(f32, usize)> = None;
        for _ in 0..self.iterations {
            // Sample: u = mean + sqrt(var) · N(0, 1), clipped to the bounds; roll out.
            for (sd, var) in self.sd.iter_mut().zip(&self.var) {
                *sd = var.sqrt();
            }
            let seed = self.rng.next_u64();
            let sampler = Gaussian {
                mean: &self.mean,
                sd: &self.sd,
                bounds: &self.bounds,
            };
            let pop = &mut self.population;
            pop.sample_and_evaluate(model, cost, x0, seed, &sampler);
            let costs = pop.costs();
            let Some(j) = argmin_finite(costs) else {
                best = None;
                break;
            };
            best = Some((costs[j], j));
            // Elites: the e cheapest (infinite costs sort last), the finite ones kept.
            self.order.clear();
            self.order.extend(0..k);
            if e < k {
                self.order
                    .select_nth_unstable_by(e - 1, |a, b| costs[*a].total_cmp(&costs[*b]));
            }
            self.order.truncate(e);
            self.order.retain(|&i| costs[i].is_finite());
            let n_elites = self.order.len();
            if n_elites == 0 {
                break;
            }
            let hm = h * m;
            for (&i, seq) in self.order.iter().zip(self.elite_seqs.chunks_exact_mut(hm)) {
                pop.sequence(i, seq);
            }
            let elites = &self.elite_seqs[..n_elites * hm];
            // Refit: the elites' mean and (population) variance per step and dimension.
            let inv = 1.0 / n_elites as f32;
            for i in 0..hm {
                let mu = elites.iter().skip(i).step_by(hm).sum::<f32>() * inv;
                let var = elites
                    .iter()
                    .skip(i)
                    .step_by(hm)
                    .map(|u| (u - mu) * (u - mu))
                    .sum::<f32>()
                    * inv;
                let a = self.alpha;
                self.mean[i] = a * self.mean[i] + (1.0 - a) * mu;
                self.var[i] = a * self.var[i] + (1.0 - a) * var;
            }
        }
        self.bounds.clamp_rows(&mut self.mean);
        // Score the mean itself: its cost is the plan's predicted cost.
        let scratch = self.population.scratch();
        model.costs(cost, x0, &self.mean, 1, h, m, &mut self.one_cost, scratch);
        self.warm = true;
        let mean_cost = self.one_cost[0];
        if mean_cost.is_finite() {
            return Ok(Plan {
                action: self.mean[..m].to_vec(),
                predicted_cost: mean_cost,
                fallback: None,
            });
        }
        match best {
            // The mean is not finite but the last iteration's best sample was: use it.
            Some((c, j)) if self.iterations > 0 => {
                let mut action = vec![0.0; m];
                self.population.first_action(j, &mut action);
                Ok(Plan {
                    action,
                    predicted_cost: c,
                    fallback: None,
                })
            }
            _ => {
                self.reset();
                Ok(self.bounds.fallback(Fallback::NonFiniteCost))
            }
        }
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn kind(&self) -> &'static str {
        "cem"
    }
}
