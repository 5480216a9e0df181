//! Random shooting (thesis Algorithm 3, Nagabandi et al. 2017): K action sequences drawn
//! uniformly within the bounds (or a narrower ±range), rolled out through the model in
//! one batch per step, the first action of the cheapest returned.
//!
//! The sampling, the batched rollout and the threads are `Population`'s (`planner/population.rs`); this file is
//! the algorithm: draw K sequences, score them, take the best one's first action.
//!
//! Warm start (optional, off by default; a choice beyond the thesis' Algorithm 3, as CEM's
//! and gradient descent's warm starts are): the previous call's chosen sequence, shifted
//! one step earlier with the safe action (zero clamped to the bounds) appended, is scored
//! beside the K fresh ones and kept when it is still the cheapest. A plan found once is
//! then not lost to the next call's draw, so the executed actions follow one sequence
//! until a better one turns up instead of jumping between unrelated random ones.
//!
//! Hold (optional, off by default; also beyond Algorithm 3): each sampled torque repeats
//! the same sequence's torque of the step before with probability `hold` instead of
//! being drawn afresh. Every value is still uniform within the bounds, but a sequence
//! keeps pushing one way for 1 / (1 − hold) steps on average. With every step drawn
//! afresh, a sequence's torques over the horizon mostly cancel, and among K = 2000 draws
//! hardly any pushes steadily in one direction, which is what moving the arm or sliding
//! the peg takes.
//!
//! Refine (optional, off by default; also beyond Algorithm 3): the chosen sequence is
//! then improved by a few projected gradient steps on the same cost through the same
//! model ([`GradientDescent::refine`], each step kept only if the predicted cost falls),
//! and the action is the refined sequence's first. The K draws find where to push; the
//! gradient sets how hard, which the best of K uniform draws leaves to chance. With
//! `refine_candidates` n > 1 the n cheapest sequences (the carried-over one among them,
//! with warm start) are each refined, and the one cheapest after its refinement gives
//! the action: the cheapest draw is not always the one the gradient improves most.
//!
//! Candidates (also beyond Algorithm 3, off unless given): sequences handed over by
//! [`Planner::set_candidates`] (the controller's PD prior, `[experiment]
//! pd_candidates`) are scored beside the K draws and ranked with them, before a draw of
//! equal cost.

use rand::{RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::population::{Lanes, Population, Sampler, LANES};
use super::rollout::FoldedSet;
use super::{
    check_dims, Bounds, Candidates, Dynamics, Fallback, GradientDescent, PerDim, Plan, PlanError,
    Planner,
};
use crate::cost::Cost;

/// Uniform sampling in `[lo, lo + width]` per action dimension (within the bounds). The
/// three are stored repeated over [`LANES`] rows (`lo[r · m + d] = lo_d`), so that a
/// batch of rows is filled [`LANES`] values at a time by plain vector arithmetic.
#[derive(Debug)]
struct Uniform {
    lo: Vec<f32>,
    width: Vec<f32>,
    hi: Vec<f32>,
    /// Probability that a value repeats the previous step's instead of a fresh draw.
    hold: f32,
}

impl Uniform {
    /// `lo + width · r`, kept at most `hi` (`min` guards the rounding against passing hi).
    #[inline(always)]
    fn map(out: &mut [f32], r: &[f32], lo: &[f32], width: &[f32], hi: &[f32]) {
        for ((((u, r), lo), width), hi) in out.iter_mut().zip(r).zip(lo).zip(width).zip(hi) {
            let v = lo + width * r;
            *u = if v > *hi { *hi } else { v };
        }
    }

    /// Fresh uniform values for every entry of `rows`.
    #[inline(always)]
    fn fresh(&self, rng: &mut Lanes, rows: &mut [f32]) {
        let mut groups = rows.chunks_exact_mut(self.lo.len());
        for group in &mut groups {
            let pattern = self
                .lo
                .chunks_exact(LANES)
                .zip(self.width.chunks_exact(LANES));
            for ((out, (lo, width)), hi) in group
                .chunks_exact_mut(LANES)
                .zip(pattern)
                .zip(self.hi.chunks_exact(LANES))
            {
                // Into a local first: the output cannot alias the bounds, so the whole
                // row of LANES values is computed as one vector.
                let r = rng.next_unit();
                let mut u = [0f32; LANES];
                for l in 0..LANES {
                    let v = lo[l] + width[l] * r[l];
                    u[l] = if v > hi[l] { hi[l] } else { v };
                }
                out.copy_from_slice(&u);
            }
        }
        // The last rows, fewer than LANES, from whole draws of LANES values.
        for (i, out) in groups.into_remainder().chunks_mut(LANES).enumerate() {
            let at = i * LANES..i * LANES + out.len();
            let r = rng.next_unit();
            Self::map(
                out,
                &r,
                &self.lo[at.clone()],
                &self.width[at.clone()],
                &self.hi[at],
            );
        }
    }
}

impl Sampler for Uniform {
    #[inline(always)]
    fn fill(&self, rng: &mut Lanes, _t: usize, prev: &[f32], rows: &mut [f32]) {
        self.fresh(rng, rows);
        if self.hold > 0.0 && !prev.is_empty() {
            for (out, before) in rows.chunks_mut(LANES).zip(prev.chunks(LANES)) {
                let r = rng.next_unit();
                for ((u, b), r) in out.iter_mut().zip(before).zip(r) {
                    if r < self.hold {
                        *u = *b;
                    }
                }
            }
        }
    }
}

/// The random-shooting planner.
#[derive(Debug)]
pub struct RandomShooting {
    bounds: Bounds,
    /// Sampling interval per action dimension (the bounds ∩ ±range).
    uniform: Uniform,
    horizon: usize,
    rng: Pcg64Mcg,
    population: Population,
    folded: FoldedSet,
    /// Whether the previous plan is carried over (see the module docs).
    warm_start: bool,
    /// The previous call's chosen sequence (H × m).
    prev: Vec<f32>,
    /// Whether `prev` holds a sequence to carry over (only ever set with `warm_start`).
    warm: bool,
    /// The safe action, the shifted sequence's new last step.
    safe: Vec<f32>,
    one_cost: Vec<f32>,
    /// The gradient refinement of the chosen sequence, if on (module docs).
    refine: Option<GradientDescent>,
    /// How many of the cheapest candidates are refined when the refinement is on (at
    /// least 1; module docs).
    candidates: usize,
    /// The plan's candidates, (predicted cost, draw or [`PREVIOUS`]), cheapest first.
    top: Vec<(f32, usize)>,
    /// A candidate's sequence, being refined (H × m).
    seq: Vec<f32>,
    /// The sequence the action is taken from (H × m).
    chosen: Vec<f32>,
    /// [`Planner::set_candidates`]' sequences.
    extra: Candidates,
}

/// The first of [`Planner::set_candidates`]' sequences as an index in `top`.
const EXTRA: usize = usize::MAX / 2;

/// The candidate that is the previous plan carried over, not one of the draws.
const PREVIOUS: usize = usize::MAX;

impl RandomShooting {
    /// The planner with the chosen sequence refined by up to `steps` gradient steps of
    /// `learning_rate` (action units per unit of dV/du), each kept only if the predicted
    /// cost falls (module docs); `steps` 0 leaves it off.
    pub fn with_refine(
        mut self,
        steps: usize,
        learning_rate: f32,
    ) -> Result<RandomShooting, PlanError> {
        self.refine = GradientDescent::refiner(
            "random_shooting",
            &self.bounds,
            self.horizon,
            steps,
            learning_rate,
        )?;
        Ok(self)
    }

    /// With the refinement on, the `n` (at least 1) cheapest candidates are refined, and
    /// the one cheapest after its refinement gives the action (module docs); without it,
    /// `n` is checked but has no effect. Either order with [`Self::with_refine`].
    pub fn with_refine_candidates(mut self, n: usize) -> Result<RandomShooting, PlanError> {
        self.candidates = GradientDescent::check_candidates("random_shooting", n)?;
        self.top.reserve(n + 1);
        Ok(self)
    }

    /// The planner with each sampled value repeating the same sequence's previous step
    /// with probability `hold` in [0, 1) instead of a fresh uniform draw (module docs).
    pub fn with_hold(mut self, hold: f32) -> Result<RandomShooting, PlanError> {
        if !(0.0..1.0).contains(&hold) {
            return Err(PlanError::Config(
                "random_shooting: hold must be in [0, 1)".into(),
            ));
        }
        self.uniform.hold = hold;
        Ok(self)
    }

    /// A planner with horizon H = `horizon` and K = `samples` sequences; `range` (if
    /// given) narrows sampling to ±range per dimension within the bounds; the samples are
    /// rolled out on up to `threads` threads (the result does not depend on it);
    /// `warm_start` carries the chosen sequence over to the next call (module docs).
    pub fn new(
        bounds: Bounds,
        horizon: usize,
        samples: usize,
        range: Option<&PerDim>,
        seed: u64,
        threads: usize,
        warm_start: bool,
    ) -> Result<RandomShooting, PlanError> {
        if horizon == 0 || samples == 0 {
            return Err(PlanError::Config(
                "random_shooting: horizon and samples must be at least 1".into(),
            ));
        }
        let m = bounds.dim();
        let (mut sample_lo, mut sample_hi) = (bounds.lo.clone(), bounds.hi.clone());
        if let Some(r) = range {
            let r = r.expand(m, "random_shooting range")?;
            for d in 0..m {
                if r[d] < 0.0 {
                    return Err(PlanError::Config(
                        "random_shooting: range must be >= 0".into(),
                    ));
                }
                sample_lo[d] = (-r[d]).clamp(bounds.lo[d], bounds.hi[d]);
                sample_hi[d] = r[d].clamp(bounds.lo[d], bounds.hi[d]);
            }
        }
        let width: Vec<f32> = sample_hi
            .iter()
            .zip(&sample_lo)
            .map(|(h, l)| h - l)
            .collect();
        Ok(RandomShooting {
            warm_start,
            prev: vec![0.0; horizon * m],
            warm: false,
            safe: bounds.safe_action(),
            one_cost: vec![0.0; 1],
            extra: Candidates::default(),
            population: Population::new(samples, horizon, m, threads),
            folded: FoldedSet::default(),
            bounds,
            uniform: Uniform {
                lo: sample_lo.repeat(LANES),
                width: width.repeat(LANES),
                hi: sample_hi.repeat(LANES),
                hold: 0.0,
            },
            horizon,
            rng: Pcg64Mcg::seed_from_u64(seed),
            refine: None,
            candidates: 1,
            top: Vec::with_capacity(2),
            seq: vec![0.0; horizon * m],
            chosen: vec![0.0; horizon * m],
        })
    }

    /// With warm start, the sequence (H × m) the last plan took its action from, which
    /// the next plan scores shifted; `None` without warm start or after a reset.
    pub fn sequence(&self) -> Option<&[f32]> {
        self.warm.then_some(&self.prev[..])
    }
}

impl Planner for RandomShooting {
    fn reset(&mut self) {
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
        let seed = self.rng.next_u64();
        let pop = &mut self.population;
        let model_in = model;
        let model = self.folded.load(model);
        pop.sample_and_evaluate(model, cost, x0, seed, &self.uniform);
        let (m, h) = (self.bounds.dim(), self.horizon);
        // The candidates: the cheapest `k` of the draws and (with warm start) the previous
        // plan one step on, cheapest first; the previous plan goes before a draw of equal
        // cost, a draw before a later draw of equal cost.
        let k = if self.refine.is_some() {
            self.candidates
        } else {
            1
        };
        let top = &mut self.top;
        top.clear();
        let mut offer = |c: f32, j: usize, before_equal: bool| {
            let at = top.partition_point(|&(o, _)| o < c || (!before_equal && o == c));
            if at < k {
                top.insert(at, (c, j));
                top.truncate(k);
            }
        };
        for (j, &c) in pop.costs().iter().enumerate() {
            if c.is_finite() {
                offer(c, j, false);
            }
        }
        if self.warm {
            self.prev.copy_within(m.., 0);
            self.prev[(h - 1) * m..].copy_from_slice(&self.safe);
            let scratch = pop.scratch();
            model.costs(cost, x0, &self.prev, 1, h, m, &mut self.one_cost, scratch);
            let c = self.one_cost[0];
            if c.is_finite() {
                offer(c, PREVIOUS, true);
            }
        }
        if self.extra.count() > 0 {
            let costs = self.extra.score(&model, cost, x0, h, pop.scratch());
            for (i, &c) in costs.iter().enumerate() {
                if c.is_finite() {
                    offer(c, EXTRA + i, true);
                }
            }
        }
        if top.is_empty() {
            self.warm = false;
            return Ok(self.bounds.fallback(Fallback::NonFiniteCost));
        }
        // Each candidate as it is, or refined; the cheapest result gives the action.
        let mut predicted_cost = f32::INFINITY;
        for (i, &(c, j)) in top.iter().enumerate() {
            if j == PREVIOUS {
                self.seq.copy_from_slice(&self.prev);
            } else if j >= EXTRA {
                self.extra.copy_sequence(j - EXTRA, &mut self.seq);
            } else {
                pop.sequence(j, &mut self.seq);
            }
            let v = match self.refine.as_mut() {
                Some(gd) => gd.refined_cost(model_in, cost, x0, &mut self.seq, c)?,
                None => c,
            };
            // The first candidate, or a later one that is strictly cheaper.
            if i == 0 || v < predicted_cost {
                predicted_cost = v;
                std::mem::swap(&mut self.seq, &mut self.chosen);
            }
        }
        let action = self.chosen[..m].to_vec();
        if self.warm_start {
            self.prev.copy_from_slice(&self.chosen);
            self.warm = true;
        }
        Ok(Plan {
            action,
            predicted_cost,
            fallback: None,
        })
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn kind(&self) -> &'static str {
        "random_shooting"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hold_repeats_the_previous_step_with_its_probability_and_stays_uniform() {
        let (rows, bounds) = (20_000, [(-2.0f32, 1.0f32), (0.0, 4.0)]);
        for hold in [0.0f32, 0.5, 0.8] {
            let b = Bounds::new(&[-2.0, 0.0], &[1.0, 4.0]).expect("bounds");
            let rs = RandomShooting::new(b, 2, rows, None, 1, 1, false)
                .and_then(|p| p.with_hold(hold))
                .expect("planner");
            // Steps 0 and 1 of `rows` sequences.
            let mut rng = Lanes::new(7);
            let (mut first, mut second) = (vec![0.0; rows * 2], vec![0.0; rows * 2]);
            rs.uniform.fill(&mut rng, 0, &[], &mut first);
            rs.uniform.fill(&mut rng, 1, &first, &mut second);
            let repeated = first.iter().zip(&second).filter(|(a, b)| a == b).count();
            let share = repeated as f32 / (2 * rows) as f32;
            assert!((share - hold).abs() < 0.015, "hold {hold}: {share}");
            // Each dimension stays uniform within its bounds: its mean is the midpoint.
            for (d, (lo, hi)) in bounds.into_iter().enumerate() {
                let vals: Vec<f32> = second.iter().skip(d).step_by(2).copied().collect();
                assert!(vals.iter().all(|v| (lo..=hi).contains(v)));
                let mean = vals.iter().sum::<f32>() / rows as f32;
                assert!((mean - (lo + hi) / 2.0).abs() < 0.03 * (hi - lo), "{mean}");
            }
        }
    }
}
