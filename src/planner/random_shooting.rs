//! Random shooting (thesis Algorithm 3, Nagabandi et al. 2017): K action sequences drawn
//! uniformly within the bounds (or a narrower ±range), rolled out through the model in
//! one batch per step, the first action of the cheapest returned.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::{
    argmin_finite, check_dims, Bounds, Dynamics, Fallback, PerDim, Plan, PlanError, Planner,
    Rollout,
};
use crate::cost::Cost;

/// The random-shooting planner.
#[derive(Debug)]
pub struct RandomShooting {
    bounds: Bounds,
    /// Sampling interval per action dimension (the bounds ∩ ±range).
    sample_lo: Vec<f32>,
    sample_hi: Vec<f32>,
    horizon: usize,
    samples: usize,
    rng: Pcg64Mcg,
    seqs: Vec<f32>,
    costs: Vec<f32>,
    rollout: Rollout,
}

impl RandomShooting {
    /// A planner with horizon H = `horizon` and K = `samples` sequences; `range` (if
    /// given) narrows sampling to ±range per dimension within the bounds.
    pub fn new(
        bounds: Bounds,
        horizon: usize,
        samples: usize,
        range: Option<&PerDim>,
        seed: u64,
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
        Ok(RandomShooting {
            seqs: vec![0.0; horizon * samples * m],
            costs: vec![0.0; samples],
            bounds,
            sample_lo,
            sample_hi,
            horizon,
            samples,
            rng: Pcg64Mcg::seed_from_u64(seed),
            rollout: Rollout::default(),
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
        let m = self.bounds.dim();
        for row in self.seqs.chunks_exact_mut(m) {
            for ((u, l), h) in row.iter_mut().zip(&self.sample_lo).zip(&self.sample_hi) {
                *u = l + (h - l) * self.rng.gen::<f32>();
            }
        }
        self.bounds.clamp_rows(&mut self.seqs);
        let k = self.samples;
        self.rollout.costs(
            model,
            cost,
            x0,
            &self.seqs,
            k,
            self.horizon,
            m,
            &mut self.costs,
        );
        match argmin_finite(&self.costs) {
            Some(j) => Ok(Plan {
                action: self.seqs[j * m..(j + 1) * m].to_vec(),
                predicted_cost: self.costs[j],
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
