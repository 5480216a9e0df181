//! Rolling a batch of action sequences out through the model and summing the stage cost
//! in the same pass: V = Σ_t c(x_{t+1}, u_t) for each of n rows.
//!
//! For the learned model ([`Dynamics::mlp_step`]) the input normalisation is folded into
//! the first layer and the output de-normalisation into the last, once per plan:
//! `W₀' = diag(1/σ_in) W₀`, `b₀' = b₀ − (μ_in/σ_in) W₀`, `W_L' = W_L diag(σ_out)`,
//! `b_L' = b_L σ_out + μ_out` (equal to the model's step up to f32 rounding). A step is
//! then one pass of the tiled kernel per layer that reads the state and the action where
//! they are (no joined input row) and adds the state to the last layer's output in its
//! epilogue, `x' = x + f(x, u)`; the stage cost follows on the rows still in L1. Any
//! other model is stepped through [`Dynamics::step`].

use super::Dynamics;
use crate::cost::Cost;
use crate::model::features::{self, DistanceFeature};
use crate::model::mlp::{
    dense_fused, row_times_rows, with_wide_vectors, FusedInput, Layer, ROW_LANES,
};
use crate::model::{MlpStep, Workspace};

/// A copy of the learned model's layers with its normalisations folded in, reused across
/// plans (refolded by every [`Folded::load`]).
#[derive(Debug, Default)]
pub(crate) struct Folded {
    layers: Vec<Layer>,
    state_dim: usize,
    /// The model's derived inputs φ(x), read after the state: the first layer takes
    /// `[x, φ(x)]` as its first part and u as its second.
    features: Vec<DistanceFeature>,
    /// Sums of the folded first-layer bias, in f64.
    bias_acc: Vec<f64>,
    /// Each layer's weights transposed, for [`Folded::vjp`] (see [`Folded::load_with`]).
    transposed: Vec<Vec<f32>>,
}

/// The folded members of the model a planner plans over: one for a learned model, N
/// for an ensemble ([`Dynamics::mlp_member`]); reused across plans.
#[derive(Debug, Default)]
pub(crate) struct FoldedSet {
    nets: Vec<Folded>,
    /// Weight of the members' spread in a candidate's cost ([`Dynamics::ensemble_spread`]).
    spread: f32,
}

impl FoldedSet {
    /// Folds the normalisations of every member of `model` into this copy of its weights
    /// ([`StepModel::Folded`]: one member for a learned model, several for an ensemble);
    /// [`StepModel::Generic`] when the model is no learned MLP or a folded value is not
    /// finite. Allocates only when the model's shapes change.
    pub(crate) fn load<'a>(&'a mut self, model: &'a dyn Dynamics) -> StepModel<'a> {
        self.load_with(model, false)
    }

    /// [`FoldedSet::load`], keeping the transposed weights [`Folded::vjp`] needs.
    pub(crate) fn load_with<'a>(
        &'a mut self,
        model: &'a dyn Dynamics,
        transposed: bool,
    ) -> StepModel<'a> {
        let members = model.mlp_member_count();
        if members == 0 {
            return StepModel::Generic(model);
        }
        self.nets.truncate(members);
        while self.nets.len() < members {
            self.nets.push(Folded::default());
        }
        for (i, net) in self.nets.iter_mut().enumerate() {
            let Some(step) = model.mlp_member(i) else {
                return StepModel::Generic(model);
            };
            if !net.fold(&step, model.state_dim()) {
                return StepModel::Generic(model);
            }
            if transposed {
                net.transpose();
            }
        }
        self.spread = model.ensemble_spread();
        StepModel::Folded(self)
    }
}

/// The model a planner plans over: the folded members of a learned model (one) or of an
/// ensemble (several), or any [`Dynamics`]. A candidate's cost is the mean of its costs
/// under the members, plus the spread weight times their standard deviation.
#[derive(Clone, Copy)]
pub(crate) enum StepModel<'a> {
    /// The learned model's members, normalisations folded into the weights.
    Folded(&'a FoldedSet),
    /// Any model, through [`Dynamics::step`].
    Generic(&'a dyn Dynamics),
}

/// One member of a [`StepModel`].
#[derive(Clone, Copy)]
pub(crate) enum Member<'a> {
    /// A folded learned MLP.
    Folded(&'a Folded),
    /// Any model, through [`Dynamics::step`].
    Generic(&'a dyn Dynamics),
}

impl<'a> StepModel<'a> {
    /// The number of members (1 for [`StepModel::Generic`]).
    pub(crate) fn len(&self) -> usize {
        match self {
            StepModel::Folded(set) => set.nets.len(),
            StepModel::Generic(_) => 1,
        }
    }

    /// The members, one at a time.
    pub(crate) fn members(self) -> impl Iterator<Item = Member<'a>> {
        let (nets, generic): (&[Folded], _) = match self {
            StepModel::Folded(set) => (&set.nets, None),
            StepModel::Generic(model) => (&[], Some(model)),
        };
        nets.iter()
            .map(Member::Folded)
            .chain(generic.map(Member::Generic))
    }
}

impl Folded {
    fn fold(&mut self, step: &MlpStep<'_>, state_dim: usize) -> bool {
        let src = &step.mlp.layers;
        let n_layers = src.len();
        if n_layers == 0
            || step.input_norm.dim() != src[0].inputs
            || step.output_norm.dim() != src[n_layers - 1].outputs
        {
            return false;
        }
        self.state_dim = state_dim;
        if self.features != step.features {
            self.features = step.features.to_vec();
        }
        self.layers.truncate(n_layers);
        for (l, layer) in src.iter().enumerate() {
            if let Some(dst) = self.layers.get_mut(l) {
                dst.inputs = layer.inputs;
                dst.outputs = layer.outputs;
                dst.weights.clone_from(&layer.weights);
                dst.bias.clone_from(&layer.bias);
            } else {
                self.layers.push(layer.clone());
            }
        }
        // First layer: z = ((v − μ) / σ) · W + b = v · (W / σ) + (b − (μ / σ) · W).
        let (mean, std) = (&step.input_norm.mean, &step.input_norm.std);
        let first = &mut self.layers[0];
        let c = first.outputs;
        self.bias_acc.clear();
        self.bias_acc
            .extend(first.bias.iter().map(|b| f64::from(*b)));
        for (i, (mu, sd)) in mean.iter().zip(std).enumerate() {
            let inv = 1.0 / sd;
            let shift = f64::from(mu * inv);
            for (w, acc) in first.weights[i * c..(i + 1) * c]
                .iter_mut()
                .zip(&mut self.bias_acc)
            {
                *acc -= shift * f64::from(*w);
                *w *= inv;
            }
        }
        for (b, acc) in first.bias.iter_mut().zip(&self.bias_acc) {
            *b = *acc as f32;
        }
        // Last layer: out · σ + μ = h · (W σ) + (b σ + μ).
        let (mean, std) = (&step.output_norm.mean, &step.output_norm.std);
        let last = &mut self.layers[n_layers - 1];
        let c = last.outputs;
        for row in last.weights.chunks_exact_mut(c) {
            for (w, sd) in row.iter_mut().zip(std) {
                *w *= sd;
            }
        }
        for ((b, sd), mu) in last.bias.iter_mut().zip(std).zip(mean) {
            *b = *b * sd + mu;
        }
        self.layers
            .iter()
            .all(|l| l.weights.iter().chain(&l.bias).all(|v| v.is_finite()))
    }
}

/// Buffers of one rollout (one per thread), reused across calls.
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    xs: Vec<f32>,
    x_next: Vec<f32>,
    /// Hidden activations, one buffer per hidden layer.
    hidden: Vec<Vec<f32>>,
    /// The joined input row of the `sgemm` path.
    join: Vec<f32>,
    /// The state rows joined with the model's derived inputs, `[x, φ(x)]`.
    aug: Vec<f32>,
    stage: Vec<f32>,
    /// One ensemble member's costs.
    member: Vec<f32>,
    /// The sums of the members' squared costs.
    member_sq: Vec<f32>,
    ws: Workspace,
}

fn fit(v: &mut Vec<f32>, len: usize) {
    if v.len() < len {
        v.resize(len, 0.0);
    }
}

impl StepModel<'_> {
    /// Total cost V of each of n sequences into `costs` (n); `seqs` is laid out step
    /// major, `seqs[(t · n + j) · m + d]`, so each step's actions are one contiguous batch.
    /// Non-finite totals become +inf.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn costs(
        &self,
        cost: &Cost,
        x0: &[f32],
        seqs: &[f32],
        n: usize,
        horizon: usize,
        m: usize,
        costs: &mut [f32],
        sc: &mut Scratch,
    ) {
        let k = self.len();
        if k == 1 {
            if let Some(one) = self.members().next() {
                rollout(one, cost, x0, seqs, n, horizon, m, costs, sc);
            }
            return;
        }
        // An ensemble: the mean over the members, plus the spread weight times their
        // standard deviation when it is not 0.
        let spread = match self {
            StepModel::Folded(set) => set.spread,
            StepModel::Generic(_) => 0.0,
        };
        let mut member = std::mem::take(&mut sc.member);
        let mut sq = std::mem::take(&mut sc.member_sq);
        fit(&mut member, n);
        costs[..n].fill(0.0);
        if spread != 0.0 {
            sq.clear();
            sq.resize(n, 0.0);
        }
        for one in self.members() {
            rollout(one, cost, x0, seqs, n, horizon, m, &mut member, sc);
            for (c, v) in costs[..n].iter_mut().zip(&member[..n]) {
                *c += v;
            }
            if spread != 0.0 {
                for (q, v) in sq.iter_mut().zip(&member[..n]) {
                    *q += v * v;
                }
            }
        }
        let k = k as f32;
        for (j, c) in costs[..n].iter_mut().enumerate() {
            let mean = *c / k;
            *c = if spread == 0.0 {
                mean
            } else {
                mean + spread * (sq[j] / k - mean * mean).max(0.0).sqrt()
            };
        }
        sc.member = member;
        sc.member_sq = sq;
    }
}

/// [`StepModel::costs`] through one member.
#[allow(clippy::too_many_arguments)]
fn rollout(
    model: Member<'_>,
    cost: &Cost,
    x0: &[f32],
    seqs: &[f32],
    n: usize,
    horizon: usize,
    m: usize,
    costs: &mut [f32],
    sc: &mut Scratch,
) {
    let s = x0.len();
    sc.xs.clear();
    for _ in 0..n {
        sc.xs.extend_from_slice(x0);
    }
    fit(&mut sc.x_next, n * s);
    fit(&mut sc.stage, n);
    costs[..n].fill(0.0);
    for t in 0..horizon {
        let us = &seqs[t * n * m..(t + 1) * n * m];
        match model {
            Member::Folded(f) => f.step(us, n, sc),
            Member::Generic(model) => {
                model.step(&sc.xs, us, n, &mut sc.x_next[..n * s], &mut sc.ws)
            }
        }
        cost.stage_batch(&sc.x_next[..n * s], us, n, &mut sc.stage);
        for (c, st) in costs.iter_mut().zip(&sc.stage[..n]) {
            *c += st;
        }
        std::mem::swap(&mut sc.xs, &mut sc.x_next);
    }
    for c in costs[..n].iter_mut() {
        if !c.is_finite() {
            *c = f32::INFINITY;
        }
    }
}

impl Folded {
    /// `sc.x_next = x + f(x, u)` for n rows of `sc.xs` and `us`.
    fn step(&self, us: &[f32], n: usize, sc: &mut Scratch) {
        let s = self.state_dim;
        let Scratch {
            xs,
            x_next,
            hidden,
            join,
            aug,
            ..
        } = sc;
        self.step_rows(&xs[..n * s], us, n, &mut x_next[..n * s], hidden, join, aug);
    }

    /// `x_next = x + f(x, u)` for n rows, the hidden activations left in `hidden` (one
    /// buffer per hidden layer, n × width) for [`Folded::vjp`]; `aug` holds `[x, φ(x)]`
    /// when the model has derived inputs.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn step_rows(
        &self,
        xs: &[f32],
        us: &[f32],
        n: usize,
        x_next: &mut [f32],
        hidden: &mut Vec<Vec<f32>>,
        join: &mut Vec<f32>,
        aug: &mut Vec<f32>,
    ) {
        let s = self.state_dim;
        let k_first = s + self.features.len();
        let first = features::state_input(&self.features, xs, s, n, aug);
        let n_layers = self.layers.len();
        if hidden.len() < n_layers - 1 {
            hidden.resize(n_layers - 1, Vec::new());
        }
        for (l, layer) in self.layers.iter().enumerate() {
            let last = l + 1 == n_layers;
            let (before, after) = hidden.split_at_mut(l);
            let input = FusedInput {
                a: if l == 0 {
                    first
                } else {
                    &before[l - 1][..n * layer.inputs]
                },
                k1: if l == 0 { k_first } else { layer.inputs },
                a2: if l == 0 { us } else { &[] },
                residual: if last { xs } else { &[] },
                relu: !last,
            };
            let out = if last {
                &mut *x_next
            } else {
                let h = &mut after[0];
                fit(h, n * layer.outputs);
                &mut h[..n * layer.outputs]
            };
            dense_fused(n, layer, &input, out, join);
        }
    }

    /// The vector-Jacobian product of the step last computed by [`Folded::step_rows`]
    /// into `hidden` (one row, the state `x`): given `g_next` = dL/dx', writes dL/dx into
    /// `gx` and dL/du into `gu`. Backwards through the layers as `δ_{l−1} = (δ_l · W_lᵀ) ⊙ [h_{l−1} > 0]`
    /// with the transposed weights of [`Folded::load_with`] (rows contiguous, so each
    /// product is a sum of scaled rows), and `dL/dx = g_next + δ_in[..s]` for the
    /// residual.
    pub(crate) fn vjp(
        &self,
        x: &[f32],
        hidden: &[Vec<f32>],
        g_next: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        sc: &mut VjpScratch,
    ) {
        let s = self.state_dim;
        sc.delta.clear();
        sc.delta.extend_from_slice(g_next);
        for l in (0..self.layers.len()).rev() {
            let layer = &self.layers[l];
            fit(&mut sc.prev, layer.inputs);
            let prev = &mut sc.prev[..layer.inputs];
            let stride = padded(layer.inputs);
            with_wide_vectors(
                #[inline(always)]
                || row_times_rows(&sc.delta, &self.transposed[l], stride, prev),
            );
            if l > 0 {
                for (d, h) in prev.iter_mut().zip(&hidden[l - 1]) {
                    if *h <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
            std::mem::swap(&mut sc.delta, &mut sc.prev);
            sc.delta.truncate(layer.inputs);
        }
        for ((g, n), d) in gx.iter_mut().zip(g_next).zip(&sc.delta[..s]) {
            *g = n + d;
        }
        let f = self.features.len();
        if f > 0 {
            features::add_grad(&self.features, x, &sc.delta[s..s + f], gx);
        }
        gu.copy_from_slice(&sc.delta[s + f..s + f + gu.len()]);
    }

    /// Keeps each layer's weights transposed, `outputs × inputs` with rows padded (with
    /// zeros) to [`padded`] columns.
    fn transpose(&mut self) {
        self.transposed.resize(self.layers.len(), Vec::new());
        for (t, layer) in self.transposed.iter_mut().zip(&self.layers) {
            let (k, c) = (layer.inputs, layer.outputs);
            let kp = padded(k);
            t.clear();
            t.resize(c * kp, 0.0);
            for o in 0..c {
                for i in 0..k {
                    t[o * kp + i] = layer.weights[i * c + o];
                }
            }
        }
    }
}

/// `k` rounded up to the column block of [`row_times_rows`].
fn padded(k: usize) -> usize {
    k.div_ceil(ROW_LANES) * ROW_LANES
}

/// Buffers of [`Folded::vjp`].
#[derive(Debug, Default)]
pub(crate) struct VjpScratch {
    delta: Vec<f32>,
    prev: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::CostConfig;
    use crate::model::{DistanceFeature, DynamicsModel, Ensemble, Mlp, Normalizer, WeightInit};
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    /// A model with non-trivial normalisations on both sides.
    fn model(sizes: &[usize], rng: &mut Pcg64Mcg) -> DynamicsModel {
        let (s, m) = (sizes[sizes.len() - 1], sizes[0] - sizes[sizes.len() - 1]);
        let mlp = Mlp::init(sizes, WeightInit::GlorotUniform, rng);
        let norm = |dim: usize, rng: &mut Pcg64Mcg, sd: f32| Normalizer {
            mean: (0..dim).map(|_| rng.gen_range(-0.5..0.5)).collect(),
            std: (0..dim).map(|_| sd * rng.gen_range(0.5..2.0)).collect(),
        };
        let (input, output) = (norm(s + m, rng, 1.0), norm(s, rng, 0.05));
        DynamicsModel::new(s, m, input, output, mlp).expect("model")
    }

    /// Layer widths: tiled (64, 32, 16) and ones that take the sgemm path (5 → 12 → 4).
    const SHAPES: [&[usize]; 4] = [&[39, 64, 32], &[9, 16, 32, 7], &[5, 12, 4], &[6, 4]];

    #[test]
    fn the_folded_rollout_matches_the_model_step() {
        let mut rng = Pcg64Mcg::seed_from_u64(8);
        for sizes in SHAPES {
            let dyn_model = model(sizes, &mut rng);
            let (s, m) = (dyn_model.state_dim(), dyn_model.action_dim());
            let cfg: CostConfig = toml::from_str(&format!(
                "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, {}]\n\
                 [[terms]]\nkind = \"action_quadratic\"\nweight = 0.1\n",
                s - 1
            ))
            .expect("cost");
            let cost = Cost::new(&cfg, s, m).expect("cost");
            let (n, h) = (29, 4);
            let x0: Vec<f32> = (0..s).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let seqs: Vec<f32> = (0..h * n * m).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let mut folded = FoldedSet::default();
            let fast = folded.load(&dyn_model);
            assert!(matches!(fast, StepModel::Folded(set) if set.nets.len() == 1));
            let (mut got, mut want) = (vec![0.0; n], vec![0.0; n]);
            let mut sc = Scratch::default();
            fast.costs(&cost, &x0, &seqs, n, h, m, &mut got, &mut sc);
            StepModel::Generic(&dyn_model).costs(&cost, &x0, &seqs, n, h, m, &mut want, &mut sc);
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-4 * w.abs().max(1.0),
                    "{sizes:?}: {g} vs {w}"
                );
            }
            // Each row's cost is the same whatever rows share the call.
            let mut one = vec![0.0; 1];
            let first: Vec<f32> = (0..h)
                .flat_map(|t| seqs[t * n * m..t * n * m + m].to_vec())
                .collect();
            fast.costs(&cost, &x0, &first, 1, h, m, &mut one, &mut sc);
            assert_eq!(one[0].to_bits(), got[0].to_bits(), "{sizes:?}");
        }
    }

    #[test]
    fn the_folded_vjp_matches_the_model_vjp() {
        let mut rng = Pcg64Mcg::seed_from_u64(9);
        for sizes in SHAPES {
            let dyn_model = model(sizes, &mut rng);
            let (s, m) = (dyn_model.state_dim(), dyn_model.action_dim());
            let x: Vec<f32> = (0..s).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let u: Vec<f32> = (0..m).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let g: Vec<f32> = (0..s).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let mut ws = Workspace::new();
            let (mut want_next, mut want_gx, mut want_gu) =
                (vec![0.0; s], vec![0.0; s], vec![0.0; m]);
            dyn_model.step(&x, &u, 1, &mut want_next, &mut ws);
            dyn_model.vjp(&x, &u, 1, &g, &mut want_gx, &mut want_gu, &mut ws);
            let mut folded = FoldedSet::default();
            let StepModel::Folded(set) = folded.load_with(&dyn_model, true) else {
                panic!("not folded");
            };
            let f = &set.nets[0];
            let (mut hidden, mut join, mut sc) = (Vec::new(), Vec::new(), VjpScratch::default());
            let mut aug = Vec::new();
            let (mut next, mut gx, mut gu) = (vec![0.0; s], vec![0.0; s], vec![0.0; m]);
            f.step_rows(&x, &u, 1, &mut next, &mut hidden, &mut join, &mut aug);
            f.vjp(&x, &hidden, &g, &mut gx, &mut gu, &mut sc);
            for (got, want) in [(&next, &want_next), (&gx, &want_gx), (&gu, &want_gu)] {
                for (a, b) in got.iter().zip(want.iter()) {
                    assert!(
                        (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                        "{sizes:?}: {a} vs {b}"
                    );
                }
            }
        }
    }

    /// A model with two derived inputs (distances of state components from targets):
    /// the folded rollout and its vector-Jacobian product agree with the model's own.
    #[test]
    fn derived_inputs_fold_like_the_model() {
        let mut rng = Pcg64Mcg::seed_from_u64(11);
        let (s, m) = (32, 7);
        let feats = vec![
            DistanceFeature {
                indices: vec![14, 15],
                target: vec![0.3, -0.2],
                radius: None,
            },
            DistanceFeature {
                indices: vec![20, 21, 3],
                target: vec![0.1, 0.0, 0.5],
                radius: Some(1.2),
            },
        ];
        let d_in = s + feats.len() + m;
        let mlp = Mlp::init(&[d_in, 64, s], WeightInit::GlorotUniform, &mut rng);
        let norm = |dim: usize, rng: &mut Pcg64Mcg, sd: f32| Normalizer {
            mean: (0..dim).map(|_| rng.gen_range(-0.5..0.5)).collect(),
            std: (0..dim).map(|_| sd * rng.gen_range(0.5..2.0)).collect(),
        };
        let (input, output) = (norm(d_in, &mut rng, 1.0), norm(s, &mut rng, 0.05));
        let dyn_model =
            DynamicsModel::with_features(s, m, feats, input, output, mlp).expect("model");
        assert!(DynamicsModel::new(
            s,
            m,
            dyn_model.input_norm.clone(),
            dyn_model.output_norm.clone(),
            dyn_model.mlp.clone()
        )
        .is_err());
        let cfg: CostConfig =
            toml::from_str("[[terms]]\nkind = \"state_quadratic\"\nindices = [14, 15, 31]\n")
                .expect("cost");
        let cost = Cost::new(&cfg, s, m).expect("cost");
        let (n, h) = (17, 3);
        let x0: Vec<f32> = (0..s).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let seqs: Vec<f32> = (0..h * n * m).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let mut folded = FoldedSet::default();
        let fast = folded.load(&dyn_model);
        assert!(matches!(fast, StepModel::Folded(_)));
        let (mut got, mut want) = (vec![0.0; n], vec![0.0; n]);
        let mut sc = Scratch::default();
        fast.costs(&cost, &x0, &seqs, n, h, m, &mut got, &mut sc);
        StepModel::Generic(&dyn_model).costs(&cost, &x0, &seqs, n, h, m, &mut want, &mut sc);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-4 * w.abs().max(1.0), "{g} vs {w}");
        }
        // The features are read: zeroing their rows of the first layer's weights changes
        // the prediction.
        let mut blind = dyn_model.clone();
        let c = blind.mlp.layers[0].outputs;
        blind.mlp.layers[0].weights[s * c..(s + 2) * c].fill(0.0);
        let mut ws = Workspace::new();
        let (mut a, mut b) = (vec![0.0; s], vec![0.0; s]);
        let u = &seqs[..m];
        dyn_model.step(&x0, u, 1, &mut a, &mut ws);
        blind.step(&x0, u, 1, &mut b, &mut ws);
        assert!(a.iter().zip(&b).any(|(p, q)| (p - q).abs() > 1e-3), "{a:?}");
        // The gradient: folded against the model's, and the model's against finite
        // differences through the features.
        let g: Vec<f32> = (0..s).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let (mut want_gx, mut want_gu) = (vec![0.0; s], vec![0.0; m]);
        dyn_model.step(&x0, u, 1, &mut a, &mut ws);
        dyn_model.vjp(&x0, u, 1, &g, &mut want_gx, &mut want_gu, &mut ws);
        let mut folded = FoldedSet::default();
        let StepModel::Folded(set) = folded.load_with(&dyn_model, true) else {
            panic!("not folded");
        };
        let (mut hidden, mut join, mut aug, mut vsc) =
            (Vec::new(), Vec::new(), Vec::new(), VjpScratch::default());
        let (mut next, mut gx, mut gu) = (vec![0.0; s], vec![0.0; s], vec![0.0; m]);
        set.nets[0].step_rows(&x0, u, 1, &mut next, &mut hidden, &mut join, &mut aug);
        set.nets[0].vjp(&x0, &hidden, &g, &mut gx, &mut gu, &mut vsc);
        for (got, want) in [(&gx, &want_gx), (&gu, &want_gu)] {
            for (p, q) in got.iter().zip(want.iter()) {
                assert!((p - q).abs() <= 1e-4 * q.abs().max(1.0), "{p} vs {q}");
            }
        }
        let mut dot = |x: &[f32]| {
            let mut out = vec![0.0; s];
            dyn_model.step(x, u, 1, &mut out, &mut ws);
            out.iter()
                .zip(&g)
                .map(|(o, g)| f64::from(o * g))
                .sum::<f64>()
        };
        for j in [3, 14, 15, 20, 21] {
            let hstep = 1e-2;
            let (mut p, mut q) = (x0.clone(), x0.clone());
            p[j] += hstep;
            q[j] -= hstep;
            let fd = (dot(&p) - dot(&q)) / (2.0 * f64::from(hstep));
            let an = f64::from(want_gx[j]);
            assert!(
                (an - fd).abs() <= 2e-2 * fd.abs().max(1.0),
                "x[{j}]: {an} vs {fd}"
            );
        }
    }

    /// An ensemble's cost of a candidate is the mean of its members' costs, plus the
    /// spread weight times their standard deviation.
    #[test]
    fn the_ensemble_cost_is_the_members_mean_plus_spread() {
        let mut rng = Pcg64Mcg::seed_from_u64(10);
        let sizes: &[usize] = &[39, 64, 32];
        let members: Vec<DynamicsModel> = (0..3).map(|_| model(sizes, &mut rng)).collect();
        let (s, m) = (32, 7);
        let cfg: CostConfig = toml::from_str(
            "[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 5, 31]\n\
             [[terms]]\nkind = \"action_quadratic\"\nweight = 0.1\n",
        )
        .expect("cost");
        let cost = Cost::new(&cfg, s, m).expect("cost");
        let (n, h) = (21, 3);
        let x0: Vec<f32> = (0..s).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let seqs: Vec<f32> = (0..h * n * m).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let mut sc = Scratch::default();
        let each: Vec<Vec<f32>> = members
            .iter()
            .map(|d| {
                let mut c = vec![0.0; n];
                FoldedSet::default()
                    .load(d)
                    .costs(&cost, &x0, &seqs, n, h, m, &mut c, &mut sc);
                c
            })
            .collect();
        assert!(
            each[0]
                .iter()
                .zip(&each[1])
                .any(|(a, b)| (a - b).abs() > 1e-3),
            "the members should disagree"
        );
        for spread in [0.0f32, 1.5] {
            let ensemble = Ensemble::new(members.clone())
                .expect("ensemble")
                .with_spread(spread);
            let mut set = FoldedSet::default();
            let fast = set.load(&ensemble);
            assert!(matches!(fast, StepModel::Folded(set) if set.nets.len() == 3));
            let mut got = vec![0.0; n];
            fast.costs(&cost, &x0, &seqs, n, h, m, &mut got, &mut sc);
            for (j, g) in got.iter().enumerate() {
                let v: Vec<f64> = each.iter().map(|c| f64::from(c[j])).collect();
                let mean = v.iter().sum::<f64>() / 3.0;
                let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 3.0).sqrt();
                let want = mean + f64::from(spread) * sd;
                assert!(
                    (f64::from(*g) - want).abs() <= 1e-4 * want.abs().max(1.0),
                    "spread {spread}, row {j}: {g} vs {want}"
                );
            }
        }
        // One member is that member, bit for bit.
        let one = Ensemble::from(members[0].clone());
        let mut got = vec![0.0; n];
        FoldedSet::default()
            .load(&one)
            .costs(&cost, &x0, &seqs, n, h, m, &mut got, &mut sc);
        assert_eq!(got, each[0]);
    }
}
