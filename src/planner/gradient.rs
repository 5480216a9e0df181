//! Gradient descent on the action sequence (thesis Algorithm 2): `n_steps` updates
//! `u ← proj(u − γ · dV/du)`, the gradient by backpropagation through the model rollout
//! and the cost (reverse mode: one forward pass recording each step, one backward pass of
//! vector-Jacobian products). The sequence starts at zero at the start of an episode and
//! from the previous solution shifted one step after (last step zero); after every step it
//! is projected onto the action bounds (the thesis leaves its gradient planner
//! unconstrained and relies on the input penalty; projection keeps the same update inside
//! the bounds).

use super::rollout::{FoldedSet, Member, StepModel, VjpScratch};
use super::{check_dims, Bounds, Dynamics, Fallback, Plan, PlanError, Planner};
use crate::cost::Cost;
use crate::model::Workspace;

/// The gradient-descent planner over one action sequence.
#[derive(Debug)]
pub struct GradientDescent {
    bounds: Bounds,
    horizon: usize,
    steps: usize,
    learning_rate: f32,
    /// The action sequence, H × m.
    us: Vec<f32>,
    warm: bool,
    grad: Vec<f32>,
    /// States x_0..x_H, (H + 1) × s.
    xs: Vec<f32>,
    /// The learned model with its normalisations folded in (refolded every plan).
    folded: FoldedSet,
    /// One recorded model pass per step: the hidden activations of the folded model, or
    /// the workspace of any other.
    hidden: Vec<Vec<Vec<f32>>>,
    ws: Vec<Workspace>,
    join: Vec<f32>,
    /// The state joined with the model's derived inputs (for `Folded::step_rows`).
    aug: Vec<f32>,
    vjp: VjpScratch,
    lambda: Vec<f32>,
    gx: Vec<f32>,
    gu: Vec<f32>,
    cgx: Vec<f32>,
    cgu: Vec<f32>,
    stage: Vec<f32>,
    /// The safe action (zero clamped to the bounds), the warm start's new last step.
    safe: Vec<f32>,
    /// One ensemble member's gradient.
    member_grad: Vec<f32>,
    /// [`GradientDescent::refine`]'s candidate sequence and its gradient.
    cand: Vec<f32>,
    cand_grad: Vec<f32>,
}

impl GradientDescent {
    /// The refinement another planner (`planner`, for the messages) runs on its chosen
    /// sequences: `None` with `steps` 0, else up to `steps` steps from `learning_rate`,
    /// which must be finite and > 0 (checked for random shooting and CEM alike).
    pub(super) fn refiner(
        planner: &str,
        bounds: &Bounds,
        horizon: usize,
        steps: usize,
        learning_rate: f32,
    ) -> Result<Option<GradientDescent>, PlanError> {
        if !(learning_rate.is_finite() && learning_rate > 0.0) {
            return Err(PlanError::Config(format!(
                "{planner}: refine_learning_rate must be finite and > 0"
            )));
        }
        if steps == 0 {
            return Ok(None);
        }
        GradientDescent::new(bounds.clone(), horizon, steps, learning_rate).map(Some)
    }

    /// Checks a planner's `refine_candidates` (at least 1), see [`Self::refiner`].
    pub(super) fn check_candidates(planner: &str, n: usize) -> Result<usize, PlanError> {
        if n == 0 {
            return Err(PlanError::Config(format!(
                "{planner}: refine_candidates must be at least 1"
            )));
        }
        Ok(n)
    }

    /// A planner with horizon H, `steps` gradient steps and learning rate γ.
    pub fn new(
        bounds: Bounds,
        horizon: usize,
        steps: usize,
        learning_rate: f32,
    ) -> Result<GradientDescent, PlanError> {
        if horizon == 0 {
            return Err(PlanError::Config(
                "gradient: horizon must be at least 1".into(),
            ));
        }
        if !(learning_rate.is_finite() && learning_rate >= 0.0) {
            return Err(PlanError::Config(
                "gradient: learning_rate must be finite and >= 0".into(),
            ));
        }
        let m = bounds.dim();
        let mut g = GradientDescent {
            horizon,
            steps,
            learning_rate,
            us: vec![0.0; horizon * m],
            warm: false,
            grad: vec![0.0; horizon * m],
            xs: Vec::new(),
            folded: FoldedSet::default(),
            member_grad: Vec::new(),
            cand: Vec::new(),
            cand_grad: Vec::new(),
            hidden: vec![Vec::new(); horizon],
            ws: (0..horizon).map(|_| Workspace::new()).collect(),
            join: Vec::new(),
            aug: Vec::new(),
            vjp: VjpScratch::default(),
            lambda: Vec::new(),
            gx: Vec::new(),
            gu: vec![0.0; m],
            cgx: Vec::new(),
            cgu: vec![0.0; m],
            stage: vec![0.0; 1],
            safe: bounds.safe_action(),
            bounds,
        };
        g.reset();
        Ok(g)
    }

    /// The current action sequence (H × m): after a plan, its solution.
    pub fn solution(&self) -> &[f32] {
        &self.us
    }

    /// V(us) from x0 (eq. 3.8) and, into `grad` (H × m), dV/dus by backpropagation
    /// through the rollout. `us` need not be within the bounds. Non-finite results are
    /// returned as they are.
    pub fn value_and_gradient(
        &mut self,
        model: &dyn Dynamics,
        cost: &Cost,
        x0: &[f32],
        us: &[f32],
        grad: &mut [f32],
    ) -> Result<f32, PlanError> {
        check_dims(model, cost, &self.bounds, x0)?;
        let hm = self.horizon * self.bounds.dim();
        for (what, got) in [("action sequence", us.len()), ("gradient", grad.len())] {
            if got != hm {
                return Err(PlanError::Dimension {
                    what,
                    got,
                    expected: hm,
                });
            }
        }
        let mut folded = std::mem::take(&mut self.folded);
        let v = self.backprop(folded.load_with(model, true), cost, x0, us, grad);
        self.folded = folded;
        Ok(v)
    }

    /// [`Self::refine`] for a planner that has V of `us` already (`before`): V after the
    /// refinement, or `before` when no step was kept (or V at `us` was not finite), `us`
    /// then unchanged.
    pub(super) fn refined_cost(
        &mut self,
        model: &dyn Dynamics,
        cost: &Cost,
        x0: &[f32],
        us: &mut [f32],
        before: f32,
    ) -> Result<f32, PlanError> {
        Ok(match self.refine(model, cost, x0, us)? {
            Some((kept, v)) if kept > 0 => v,
            _ => before,
        })
    }

    /// Refines `us` (H × m, within the bounds), the sequence another planner chose, by up
    /// to the planner's `steps` projected gradient steps `u ← proj(u − γ · dV/du)` on V
    /// from x0, each kept only if V falls: after a rise (or a non-finite V) γ halves and
    /// the step is tried again, at most 4 · `steps` tries in all, starting from the
    /// planner's learning rate. Returns the steps kept and V of the result, `None` (and
    /// `us` unchanged) when V or its gradient at `us` is not finite. The planner's own
    /// sequence is left alone.
    pub fn refine(
        &mut self,
        model: &dyn Dynamics,
        cost: &Cost,
        x0: &[f32],
        us: &mut [f32],
    ) -> Result<Option<(usize, f32)>, PlanError> {
        check_dims(model, cost, &self.bounds, x0)?;
        let hm = self.horizon * self.bounds.dim();
        if us.len() != hm {
            return Err(PlanError::Dimension {
                what: "action sequence",
                got: us.len(),
                expected: hm,
            });
        }
        let mut grad = std::mem::take(&mut self.grad);
        let mut cand_grad = std::mem::take(&mut self.cand_grad);
        grad.resize(hm, 0.0);
        cand_grad.resize(hm, 0.0);
        let mut cand = std::mem::take(&mut self.cand);
        cand.resize(hm, 0.0);
        let mut folded = std::mem::take(&mut self.folded);
        let model = folded.load_with(model, true);
        let mut v = self.backprop(model, cost, x0, us, &mut grad);
        let mut out = None;
        if v.is_finite() && grad.iter().all(|g| g.is_finite()) {
            let (steps, mut lr, mut kept, mut tries) = (self.steps, self.learning_rate, 0, 0);
            // A zero gradient (a flat cost, or a model without one) leaves nothing to do.
            let moves = |g: &[f32]| g.iter().all(|g| g.is_finite()) && g.iter().any(|g| *g != 0.0);
            while kept < steps && tries < 4 * steps && moves(&grad) {
                tries += 1;
                for ((c, u), g) in cand.iter_mut().zip(us.iter()).zip(&grad) {
                    *c = u - lr * g;
                }
                self.bounds.clamp_rows(&mut cand);
                let vc = self.backprop(model, cost, x0, &cand, &mut cand_grad);
                if vc.is_finite() && vc < v {
                    v = vc;
                    us.copy_from_slice(&cand);
                    std::mem::swap(&mut grad, &mut cand_grad);
                    kept += 1;
                } else {
                    lr *= 0.5;
                }
            }
            out = Some((kept, v));
        }
        self.grad = grad;
        self.cand = cand;
        self.cand_grad = cand_grad;
        self.folded = folded;
        Ok(out)
    }

    /// V(us) from x0: the mean over the model's members (one unless an ensemble).
    fn forward(&mut self, model: StepModel<'_>, cost: &Cost, x0: &[f32], us: &[f32]) -> f32 {
        let mut v = 0.0;
        for one in model.members() {
            v += self.forward_one(one, cost, x0, us);
        }
        v / model.len() as f32
    }

    fn forward_one(&mut self, model: Member<'_>, cost: &Cost, x0: &[f32], us: &[f32]) -> f32 {
        let (s, m) = (x0.len(), self.bounds.dim());
        self.xs.resize((self.horizon + 1) * s, 0.0);
        self.xs[..s].copy_from_slice(x0);
        let mut v = 0.0;
        for t in 0..self.horizon {
            let (done, rest) = self.xs.split_at_mut((t + 1) * s);
            let u = &us[t * m..(t + 1) * m];
            let (x, x_next) = (&done[t * s..], &mut rest[..s]);
            match model {
                Member::Folded(f) => f.step_rows(
                    x,
                    u,
                    1,
                    x_next,
                    &mut self.hidden[t],
                    &mut self.join,
                    &mut self.aug,
                ),
                Member::Generic(model) => model.step(x, u, 1, x_next, &mut self.ws[t]),
            }
            cost.stage_batch(&rest[..s], u, 1, &mut self.stage);
            v += self.stage[0];
        }
        v
    }

    /// V(us) and dV/dus into `grad`: the means over the model's members.
    fn backprop(
        &mut self,
        model: StepModel<'_>,
        cost: &Cost,
        x0: &[f32],
        us: &[f32],
        grad: &mut [f32],
    ) -> f32 {
        let mut member = std::mem::take(&mut self.member_grad);
        member.resize(grad.len(), 0.0);
        grad.fill(0.0);
        let mut v = 0.0;
        for one in model.members() {
            v += self.backprop_one(one, cost, x0, us, &mut member);
            for (g, d) in grad.iter_mut().zip(&member) {
                *g += d;
            }
        }
        self.member_grad = member;
        let k = model.len() as f32;
        for g in grad.iter_mut() {
            *g /= k;
        }
        v / k
    }

    fn backprop_one(
        &mut self,
        model: Member<'_>,
        cost: &Cost,
        x0: &[f32],
        us: &[f32],
        grad: &mut [f32],
    ) -> f32 {
        let (s, m) = (x0.len(), self.bounds.dim());
        let v = self.forward_one(model, cost, x0, us);
        self.lambda.resize(s, 0.0);
        self.lambda.fill(0.0);
        self.gx.resize(s, 0.0);
        self.cgx.resize(s, 0.0);
        // λ = dV/dx_{t+1} accumulated backwards; V = Σ_t c(x_{t+1}, u_t).
        for t in (0..self.horizon).rev() {
            let x_next = &self.xs[(t + 1) * s..(t + 2) * s];
            let u = &us[t * m..(t + 1) * m];
            cost.grad_batch(x_next, u, 1, &mut self.cgx, &mut self.cgu);
            for (l, c) in self.lambda.iter_mut().zip(&self.cgx) {
                *l += c;
            }
            let x = &self.xs[t * s..(t + 1) * s];
            match model {
                Member::Folded(f) => f.vjp(
                    x,
                    &self.hidden[t],
                    &self.lambda,
                    &mut self.gx,
                    &mut self.gu,
                    &mut self.vjp,
                ),
                Member::Generic(model) => model.vjp(
                    x,
                    u,
                    1,
                    &self.lambda,
                    &mut self.gx,
                    &mut self.gu,
                    &mut self.ws[t],
                ),
            }
            for d in 0..m {
                grad[t * m + d] = self.gu[d] + self.cgu[d];
            }
            std::mem::swap(&mut self.lambda, &mut self.gx);
        }
        v
    }
}

impl Planner for GradientDescent {
    fn reset(&mut self) {
        self.us.fill(0.0);
        self.bounds.clamp_rows(&mut self.us);
        self.warm = false;
    }

    fn reseed(&mut self, _seed: u64) {}

    fn plan(&mut self, model: &dyn Dynamics, cost: &Cost, x0: &[f32]) -> Result<Plan, PlanError> {
        check_dims(model, cost, &self.bounds, x0)?;
        if !x0.iter().all(|v| v.is_finite()) {
            return Ok(self.bounds.fallback(Fallback::NonFiniteState));
        }
        let (m, h) = (self.bounds.dim(), self.horizon);
        if self.warm {
            self.us.copy_within(m.., 0);
            self.us[(h - 1) * m..].copy_from_slice(&self.safe);
        }
        let mut us = std::mem::take(&mut self.us);
        let mut grad = std::mem::take(&mut self.grad);
        let mut folded = std::mem::take(&mut self.folded);
        let model = folded.load_with(model, true);
        for _ in 0..self.steps {
            self.backprop(model, cost, x0, &us, &mut grad);
            if !grad.iter().all(|g| g.is_finite()) {
                break;
            }
            for (u, g) in us.iter_mut().zip(&grad) {
                *u -= self.learning_rate * g;
            }
            self.bounds.clamp_rows(&mut us);
        }
        let v = self.forward(model, cost, x0, &us);
        self.us = us;
        self.grad = grad;
        self.folded = folded;
        if v.is_finite() {
            self.warm = true;
            Ok(Plan {
                action: self.us[..m].to_vec(),
                predicted_cost: v,
                fallback: None,
            })
        } else {
            self.reset();
            Ok(self.bounds.fallback(Fallback::NonFiniteCost))
        }
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn kind(&self) -> &'static str {
        "gradient"
    }
}
