//! Random shooting (thesis Algorithm 3, Nagabandi et al. 2017): K action sequences drawn
//! uniformly within the bounds (or a narrower ±range), rolled out through the model in
//! one batch per step, the first action of the cheapest returned.
//!
//! The sampling, the batched rollout and the threads are [`Population`]'s; this file is
//! the algorithm: draw K sequences, score them, take the best one's first action.

use rand::{RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::population::{uniform_pair, Population, Sampler};
use super::{
    argmin_finite, check_dims, Bounds, Dynamics, Fallback, PerDim, Plan, PlanError, Planner,
};
use crate::cost::Cost;

/// Uniform sampling in `[lo, lo + width]` per action dimension (within the bounds).
#[derive(Debug)]
struct Uniform {
    lo: Vec<f32>,
    width: Vec<f32>,
    hi: Vec<f32>,
}

impl Sampler for Uniform {
    #[inline(always)]
    fn sample(&self, rng: &mut Pcg64Mcg, _t: usize, row: &mut [f32]) {
        for (d, pair) in row.chunks_mut(2).enumerate() {
            let (a, b) = uniform_pair(rng);
            for (j, (u, r)) in pair.iter_mut().zip([a, b]).enumerate() {
                let i = 2 * d + j;
                // `min` guards the rounding of lo + width · r against passing hi.
                *u = (self.lo[i] + self.width[i] * r).min(self.hi[i]);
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
}

impl RandomShooting {
    /// A planner with horizon H = `horizon` and K = `samples` sequences; `range` (if
    /// given) narrows sampling to ±range per dimension within the bounds; the samples are
    /// rolled out on up to `threads` threads (the result does not depend on it).
    pub fn new(
        bounds: Bounds,
        horizon: usize,
        samples: usize,
        range: Option<&PerDim>,
        seed: u64,
        threads: usize,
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
        let width = sample_hi
            .iter()
            .zip(&sample_lo)
            .map(|(h, l)| h - l)
            .collect();
        Ok(RandomShooting {
            population: Population::new(samples, horizon, m, threads),
            bounds,
            uniform: Uniform {
                lo: sample_lo,
                width,
                hi: sample_hi,
            },
            horizon,
            rng: Pcg64Mcg::seed_from_u64(seed),
        })
    }
}

impl Planner for RandomShooting {
    fn reset(&mut self) {}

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
        pop.sample_and_evaluate(model, cost, x0, seed, &self.uniform);
        match argmin_finite(pop.costs()) {
            Some(j) => Ok(Plan {
                action: pop.action(j, 0).to_vec(),
                predicted_cost: pop.costs()[j],
                fallback: None,
            }),
            None => Ok(self.bounds.fallback(Fallback::NonFiniteCost)),
        }
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn kind(&self) -> &'static str {
        "random_shooting"
    }
}
