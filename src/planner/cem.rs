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
//!
//! Gradient refinement (a choice beyond the thesis' Algorithm 4, after Huang et al. 2021's
//! CEM-GD; off by default): after the last iteration, the final mean and the `n − 1`
//! cheapest elites of that iteration are each refined by gradient steps through the model
//! ([`GradientDescent::refine`], each step kept only if the predicted cost falls), and the
//! one cheapest after its refinement becomes the mean: it gives the action and the next
//! call's warm start. CEM finds the basin; the gradient goes down it.
//!
//! Candidates (a choice beyond the thesis' Algorithm 4, off unless given): sequences
//! handed over by [`Planner::set_candidates`] (the controller's PD prior,
//! `[experiment] pd_candidates`) are scored at the start of the call. When the cheapest
//! of them is cheaper than the warm start, the first iteration samples around it
//! instead; when it is still cheaper than the final (refined) mean, it is the plan.
//!
//! Sampling (`[planner] sampling`): by default each draw is `mean + sd · z` with z
//! standard normal, clipped to the bounds, so a wide variance puts many draws on the
//! bounds themselves. `"truncated"` draws as Chua et al.'s `CEMOptimizer` does instead:
//! z from the standard normal truncated to [−2, 2], and each step and dimension's sd
//! capped at half the distance from its mean to the nearer bound, so that every draw
//! falls inside the bounds ([`capped_sd`]); the refit is unchanged.

use rand::{RngCore, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

use super::gradient::GradientDescent;
use super::population::{Lanes, Population, Sampler};
use super::rollout::FoldedSet;
use super::{
    argmin_finite, check_dims, Bounds, Candidates, Dynamics, Fallback, PerDim, Plan, PlanError,
    Planner,
};
use crate::cost::Cost;

/// How CEM draws its samples around the mean (module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampling {
    /// `mean + sd · z`, z standard normal, clipped to the bounds (the default).
    #[default]
    Clipped,
    /// Chua et al.'s: z truncated to [−2, 2] and the sd capped by [`capped_sd`].
    Truncated,
}

/// Bound of the truncated normal's z, in standard deviations.
const TRUNCATION: f32 = 2.0;

/// The floor of the truncated sampling's sd cap, as a fraction of the bounds' width: a
/// mean on a bound (the gradient refinement's projection can put it there) still
/// samples away from it instead of freezing there for the rest of the call.
const CAP_FLOOR: f32 = 0.025;

/// Chua et al.'s cap on the sampling sd: for each entry of the H × m `sd`, at most half
/// the distance from `mean` to the nearer bound (so `mean ± 2 sd` stays inside), and at
/// least 2.5 % of the bounds' width (`CAP_FLOOR`).
pub fn capped_sd(sd: &mut [f32], mean: &[f32], bounds: &Bounds) {
    let m = bounds.dim();
    for (row_sd, row_mean) in sd.chunks_exact_mut(m).zip(mean.chunks_exact(m)) {
        for (((s, mu), lo), hi) in row_sd
            .iter_mut()
            .zip(row_mean)
            .zip(&bounds.lo)
            .zip(&bounds.hi)
        {
            let half_room = 0.5 * (mu - lo).min(hi - mu);
            *s = s.min(half_room.max(CAP_FLOOR * (hi - lo)));
        }
    }
}

/// `u = mean + sd · z` per step and dimension (H × m each), z standard normal (or
/// truncated to ±[`TRUNCATION`]), clipped to the bounds.
struct Gaussian<'a> {
    mean: &'a [f32],
    sd: &'a [f32],
    bounds: &'a Bounds,
    truncated: bool,
}

impl Sampler for Gaussian<'_> {
    #[inline(always)]
    fn fill(&self, rng: &mut Lanes, t: usize, _prev: &[f32], rows: &mut [f32]) {
        let m = self.bounds.dim();
        let (mean, sd) = (&self.mean[t * m..(t + 1) * m], &self.sd[t * m..(t + 1) * m]);
        for row in rows.chunks_exact_mut(m) {
            for ((u, mu), sd) in row.iter_mut().zip(mean).zip(sd) {
                let mut z: f32 = StandardNormal.sample(rng);
                // Rejection: 95.4 % of draws are kept at once.
                while self.truncated && z.abs() > TRUNCATION {
                    z = StandardNormal.sample(rng);
                }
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
    /// The predicted costs of `elite_seqs`, in the same order.
    elite_costs: Vec<f32>,
    one_cost: Vec<f32>,
    /// The gradient refinement of the final mean and elites, if on (module docs).
    refine: Option<GradientDescent>,
    /// How many sequences are refined when the refinement is on: the mean and the
    /// `candidates − 1` cheapest elites (at least 1).
    candidates: usize,
    /// The last iteration's elites (indices into `elite_seqs`), cheapest first.
    ranked: Vec<usize>,
    /// A sequence being refined, and the cheapest refined so far (H × m each).
    seq: Vec<f32>,
    chosen: Vec<f32>,
    sampling: Sampling,
    /// [`Planner::set_candidates`]' sequences.
    extra: Candidates,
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
            elite_costs: vec![0.0; p.elites],
            folded: FoldedSet::default(),
            one_cost: vec![0.0; 1],
            refine: None,
            candidates: 1,
            ranked: Vec::with_capacity(p.elites),
            seq: vec![0.0; h * m],
            chosen: vec![0.0; h * m],
            sampling: Sampling::Clipped,
            extra: Candidates::default(),
            bounds,
        };
        cem.reset();
        Ok(cem)
    }

    /// The planner with the final mean (and, with [`Self::with_refine_candidates`], the
    /// cheapest elites) refined by up to `steps` gradient steps of `learning_rate` (action
    /// units per unit of dV/du), each kept only if the predicted cost falls (module docs);
    /// `steps` 0 leaves it off.
    pub fn with_refine(mut self, steps: usize, learning_rate: f32) -> Result<Cem, PlanError> {
        self.refine =
            GradientDescent::refiner("cem", &self.bounds, self.horizon, steps, learning_rate)?;
        Ok(self)
    }

    /// With the refinement on, `n` (at least 1) sequences are refined: the final mean and
    /// the last iteration's `n − 1` cheapest elites (at most all of them); the one
    /// cheapest after its refinement becomes the mean (module docs). Without it, `n` is
    /// checked but has no effect. Either order with [`Self::with_refine`].
    pub fn with_refine_candidates(mut self, n: usize) -> Result<Cem, PlanError> {
        self.candidates = GradientDescent::check_candidates("cem", n)?;
        Ok(self)
    }

    /// The planner drawing its samples by `sampling` (module docs).
    pub fn with_sampling(mut self, sampling: Sampling) -> Cem {
        self.sampling = sampling;
        self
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

impl Cem {
    /// The refinement (module docs): refines the mean (predicted cost `mean_cost`) and
    /// the `candidates − 1` cheapest of the `n_last` elites in `elite_seqs`, puts the
    /// cheapest result in `mean` and returns its predicted cost (infinite if none was
    /// finite, the mean then left as it was).
    fn refine_mean(
        &mut self,
        model: &dyn Dynamics,
        cost: &Cost,
        x0: &[f32],
        mean_cost: f32,
        n_last: usize,
    ) -> Result<f32, PlanError> {
        let Some(gd) = self.refine.as_mut() else {
            return Ok(mean_cost);
        };
        let hm = self.mean.len();
        let costs = &self.elite_costs[..n_last];
        self.ranked.clear();
        self.ranked.extend(0..n_last);
        self.ranked
            .sort_unstable_by(|a, b| costs[*a].total_cmp(&costs[*b]));
        self.ranked.truncate(self.candidates - 1);
        let mut best = f32::INFINITY;
        // The mean first, then the elites cheapest first; a later one replaces the
        // best so far only if strictly cheaper after its refinement.
        for i in 0..=self.ranked.len() {
            let c = if i == 0 {
                self.seq.copy_from_slice(&self.mean);
                mean_cost
            } else {
                let e = self.ranked[i - 1];
                self.seq
                    .copy_from_slice(&self.elite_seqs[e * hm..(e + 1) * hm]);
                costs[e]
            };
            if !c.is_finite() {
                continue;
            }
            let v = gd.refined_cost(model, cost, x0, &mut self.seq, c)?;
            if v < best {
                best = v;
                std::mem::swap(&mut self.seq, &mut self.chosen);
            }
        }
        if best.is_finite() {
            self.mean.copy_from_slice(&self.chosen);
        }
        Ok(best)
    }
}

impl Planner for Cem {
    fn reset(&mut self) {
        self.mean = self.init_mean.repeat(self.horizon);
        self.warm = false;
        self.extra.clear();
    }

    fn set_candidates(&mut self, seqs: &[f32]) {
        self.extra.set(&self.bounds, self.horizon, seqs);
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
        let model_in = model;
        let model = self.folded.load(model);
        // The cheapest candidate ([`Planner::set_candidates`]), if any has a finite cost:
        // CEM starts from it when the warm start is not cheaper (module docs).
        let mut best_extra: Option<(f32, usize)> = None;
        if self.extra.count() > 0 {
            let scratch = self.population.scratch();
            let costs = self.extra.score(&model, cost, x0, h, scratch);
            if let Some(j) = argmin_finite(costs) {
                best_extra = Some((costs[j], j));
                let scratch = self.population.scratch();
                model.costs(cost, x0, &self.mean, 1, h, m, &mut self.one_cost, scratch);
                let warm_cost = self.one_cost[0];
                if warm_cost.is_nan() || warm_cost > costs[j] {
                    self.extra.copy_sequence(j, &mut self.mean);
                }
            }
        }
        let mut best: Option<(f32, usize)> = None;
        // How many of `elite_seqs` hold this call's last refit's elites.
        let mut n_last = 0;
        let truncated = self.sampling == Sampling::Truncated;
        for _ in 0..self.iterations {
            // Sample: u = mean + sqrt(var) · z, clipped to the bounds; roll out.
            for (sd, var) in self.sd.iter_mut().zip(&self.var) {
                *sd = var.sqrt();
            }
            if truncated {
                capped_sd(&mut self.sd, &self.mean, &self.bounds);
            }
            let seed = self.rng.next_u64();
            let sampler = Gaussian {
                mean: &self.mean,
                sd: &self.sd,
                bounds: &self.bounds,
                truncated,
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
            if self.refine.is_some() {
                for (&i, c) in self.order.iter().zip(self.elite_costs.iter_mut()) {
                    *c = costs[i];
                }
            }
            for (&i, seq) in self.order.iter().zip(self.elite_seqs.chunks_exact_mut(hm)) {
                pop.sequence(i, seq);
            }
            n_last = n_elites;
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
        let mut mean_cost = self.one_cost[0];
        if self.refine.is_some() {
            mean_cost = self.refine_mean(model_in, cost, x0, mean_cost, n_last)?;
        }
        // The candidate itself when the result is not cheaper (or not finite).
        if let Some((c, j)) = best_extra {
            if mean_cost.is_nan() || mean_cost > c {
                self.extra.copy_sequence(j, &mut self.mean);
                mean_cost = c;
            }
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds() -> Bounds {
        Bounds::new(&[-6.0, -1.0], &[6.0, 1.0]).unwrap()
    }

    #[test]
    fn capped_sd_keeps_two_sd_inside_the_bounds() {
        let b = bounds();
        // Two steps: the mean in the middle, then near the upper bounds and on them.
        let mean = [0.0, 0.0, 5.0, 1.0];
        let mut sd = [6.0, 1.0, 6.0, 1.0];
        capped_sd(&mut sd, &mean, &b);
        // Half the room to the nearer bound: 3 and 0.5 in the middle, 0.5 at 5 of 6.
        assert_eq!(sd[..3], [3.0, 0.5, 0.5]);
        // On the bound: the floor, 2.5 % of the width 2.
        assert!((sd[3] - 0.05).abs() < 1e-6, "{}", sd[3]);
        // A narrower sd is left as it is.
        let mut narrow = [0.1, 0.1, 0.1, 0.01];
        capped_sd(&mut narrow, &mean, &b);
        assert_eq!(narrow, [0.1, 0.1, 0.1, 0.01]);
    }

    #[test]
    fn truncated_draws_stay_within_two_sd_and_off_the_bounds() {
        let b = bounds();
        let mean = [4.0, 0.5];
        let (mut sd, wide) = ([6.0f32, 1.0], [6.0f32, 1.0]);
        capped_sd(&mut sd, &mean, &b);
        let rows = 4000;
        let draw = |sd: &[f32], truncated: bool| {
            let g = Gaussian {
                mean: &mean,
                sd,
                bounds: &b,
                truncated,
            };
            let mut us = vec![0.0f32; rows * 2];
            g.fill(&mut Lanes::new(7), 0, &[], &mut us);
            us
        };
        let us = draw(&sd, true);
        for row in us.chunks_exact(2) {
            for ((u, mu), s) in row.iter().zip(&mean).zip(&sd) {
                assert!(
                    (u - mu).abs() <= TRUNCATION * s + 1e-5,
                    "{u} from {mu} sd {s}"
                );
            }
            assert!(row[0] < 6.0 && row[1] < 1.0, "{row:?} on a bound");
        }
        // The spread is still there: the draws reach past one sd on both sides.
        assert!(us.chunks_exact(2).any(|r| r[0] < mean[0] - sd[0]));
        assert!(us.chunks_exact(2).any(|r| r[0] > mean[0] + sd[0]));
        // The default sampling, with the same wide sd, piles draws on the bounds.
        let clipped = draw(&wide, false);
        let on_bound = clipped.chunks_exact(2).filter(|r| r[0] == 6.0).count();
        assert!(on_bound > rows / 5, "{on_bound} of {rows} on the bound");
    }
}
