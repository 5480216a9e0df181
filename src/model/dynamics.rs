//! The learned dynamics model (thesis 3.3): inputs [x, u] normalised by the data's mean
//! and standard deviation, an MLP predicting the (optionally normalised) state change, and
//! s' = s + f(s, u) (eq. 3.6). Also the [`Dynamics`] trait the planners are generic over,
//! so that tests can plan over analytic models.

use super::features::{self, DistanceFeature};
use super::mlp::{with_wide_vectors, Mlp, Workspace};
use super::ModelError;

/// Standard deviations below this are replaced by 1 (the feature is left unscaled), so a
/// feature that is constant in the data cannot blow up its normalised value.
pub const STD_FLOOR: f32 = 1e-6;

/// A batched, differentiable one-step model `x' = step(x, u)`.
///
/// Rows are row-major: `xs` is n × state_dim, `us` n × action_dim. Callers pass slices of
/// exactly those lengths (the planners check the dimensions once per plan). `Sync` so
/// that a planner can roll out parts of a population on several threads.
pub trait Dynamics: Sync {
    /// State dimension s.
    fn state_dim(&self) -> usize;
    /// Action dimension m.
    fn action_dim(&self) -> usize;
    /// Next states for n rows into `x_next` (n × s). May record what [`Dynamics::vjp`]
    /// needs in `ws`.
    fn step(&self, xs: &[f32], us: &[f32], n: usize, x_next: &mut [f32], ws: &mut Workspace);
    /// Vector-Jacobian product of the step last computed into `ws` with the same `xs`,
    /// `us`, `n`: given `g_next` = dL/dx' (n × s), writes `gx` = dL/dx (n × s) and `gu` =
    /// dL/du (n × m).
    #[allow(clippy::too_many_arguments)]
    fn vjp(
        &self,
        xs: &[f32],
        us: &[f32],
        n: usize,
        g_next: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        ws: &mut Workspace,
    );
    /// The model's parts when it is the learned MLP step of [`DynamicsModel`], so that a
    /// planner can fold the normalisations into the weights; `None` (the default) for
    /// any other model.
    fn mlp_step(&self) -> Option<MlpStep<'_>> {
        None
    }
    /// How many learned MLP members the model has: several for an ensemble
    /// ([`Ensemble`]), so that a planner can score each candidate under every member and
    /// average; by default 1 when [`Dynamics::mlp_step`] is some, else 0.
    fn mlp_member_count(&self) -> usize {
        usize::from(self.mlp_step().is_some())
    }
    /// Member `i`'s parts (`i` < [`Dynamics::mlp_member_count`]); by default member 0 is
    /// [`Dynamics::mlp_step`].
    fn mlp_member(&self, i: usize) -> Option<MlpStep<'_>> {
        if i == 0 {
            self.mlp_step()
        } else {
            None
        }
    }
    /// For an ensemble, the weight of the members' spread (standard deviation) of a
    /// candidate's cost added to their mean; 0 (risk-neutral) by default.
    fn ensemble_spread(&self) -> f32 {
        0.0
    }
}

/// The parts of a model `x' = x + out_std · mlp(([x, φ(x), u] − in_mean) / in_std) +
/// out_mean`, φ the derived inputs (none unless `[model] distance_features`).
#[derive(Clone, Copy, Debug)]
pub struct MlpStep<'a> {
    /// The derived inputs φ(x), after the state in the network's input.
    pub features: &'a [DistanceFeature],
    /// Normalisation of the network input [x, φ(x), u].
    pub input_norm: &'a Normalizer,
    /// Normalisation of the state change the network predicts.
    pub output_norm: &'a Normalizer,
    /// The network.
    pub mlp: &'a Mlp,
}

/// Per-feature affine normalisation `z = (v - mean) / std`.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    /// Per-feature mean.
    pub mean: Vec<f32>,
    /// Per-feature standard deviation, already floored (see [`STD_FLOOR`]).
    pub std: Vec<f32>,
}

impl Normalizer {
    /// Mean and (population) standard deviation of each column of `rows` (n × dim),
    /// accumulated in f64; a standard deviation below [`STD_FLOOR`] becomes 1.
    pub fn fit(rows: &[f32], dim: usize) -> Normalizer {
        let n = rows.len().checked_div(dim).unwrap_or(0);
        let mut mean = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for row in rows.chunks_exact(dim.max(1)).take(n) {
            for (j, &v) in row.iter().enumerate() {
                mean[j] += f64::from(v);
            }
        }
        let nf = (n.max(1)) as f64;
        for m in &mut mean {
            *m /= nf;
        }
        for row in rows.chunks_exact(dim.max(1)).take(n) {
            for (j, &v) in row.iter().enumerate() {
                let d = f64::from(v) - mean[j];
                sq[j] += d * d;
            }
        }
        let std = sq
            .iter()
            .map(|s| {
                let sd = (s / nf).sqrt() as f32;
                if sd.is_finite() && sd >= STD_FLOOR {
                    sd
                } else {
                    1.0
                }
            })
            .collect();
        Normalizer {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std,
        }
    }

    /// The identity normalisation (mean 0, std 1).
    pub fn identity(dim: usize) -> Normalizer {
        Normalizer {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Number of features.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

/// The learned model: normalise [x, φ(x), u], MLP, de-normalise the predicted change, add
/// to x.
#[derive(Clone, Debug, PartialEq)]
pub struct DynamicsModel {
    pub(crate) state_dim: usize,
    pub(crate) action_dim: usize,
    /// Derived inputs φ(x) (`[model] distance_features`), F of them; none by default.
    pub features: Vec<DistanceFeature>,
    /// Normalisation of the MLP input [x, φ(x), u] (dimension s + F + m).
    pub input_norm: Normalizer,
    /// Normalisation of the state change x' − x that the MLP is trained on (dimension s);
    /// the identity when output normalisation is off.
    pub output_norm: Normalizer,
    /// The network: s + F + m inputs, s outputs.
    pub mlp: Mlp,
}

impl DynamicsModel {
    /// Assembles a model, checking that the parts agree on the dimensions and are finite.
    pub fn new(
        state_dim: usize,
        action_dim: usize,
        input_norm: Normalizer,
        output_norm: Normalizer,
        mlp: Mlp,
    ) -> Result<DynamicsModel, ModelError> {
        DynamicsModel::with_features(
            state_dim,
            action_dim,
            Vec::new(),
            input_norm,
            output_norm,
            mlp,
        )
    }

    /// [`DynamicsModel::new`] with derived inputs: the network takes [x, φ(x), u].
    pub fn with_features(
        state_dim: usize,
        action_dim: usize,
        features: Vec<DistanceFeature>,
        input_norm: Normalizer,
        output_norm: Normalizer,
        mlp: Mlp,
    ) -> Result<DynamicsModel, ModelError> {
        let model = DynamicsModel {
            state_dim,
            action_dim,
            features,
            input_norm,
            output_norm,
            mlp,
        };
        model.check_consistent()?;
        Ok(model)
    }

    /// The network's input width: s + F + m.
    pub fn input_dim(&self) -> usize {
        self.state_dim + self.features.len() + self.action_dim
    }

    /// State dimension s.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Action dimension m.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Hidden layer widths.
    pub fn hidden(&self) -> Vec<usize> {
        let s = self.mlp.sizes();
        s[1..s.len().saturating_sub(1)].to_vec()
    }

    /// Internal consistency: layer chain, dimensions, finite values, positive stds.
    pub(crate) fn check_consistent(&self) -> Result<(), ModelError> {
        let (s, m) = (self.state_dim, self.action_dim);
        let bad = |msg: String| Err(ModelError::Invalid(msg));
        if s == 0 {
            return bad("state dimension is 0".into());
        }
        if self.mlp.layers.is_empty() {
            return bad("network has no layers".into());
        }
        for (i, l) in self.mlp.layers.iter().enumerate() {
            if l.weights.len() != l.inputs * l.outputs || l.bias.len() != l.outputs {
                return bad(format!(
                    "layer {i}: {} weights and {} biases for a {}×{} layer",
                    l.weights.len(),
                    l.bias.len(),
                    l.inputs,
                    l.outputs
                ));
            }
            if i > 0 && self.mlp.layers[i - 1].outputs != l.inputs {
                return bad(format!(
                    "layer {i} takes {} inputs but layer {} gives {}",
                    l.inputs,
                    i - 1,
                    self.mlp.layers[i - 1].outputs
                ));
            }
        }
        if let Err(e) = features::check(&self.features, s) {
            return bad(e);
        }
        let d_in = self.input_dim();
        if self.mlp.input_dim() != d_in || self.mlp.output_dim() != s {
            return bad(format!(
                "network is {}→{} but state/action dims {s}/{m} and {} features need {d_in}→{s}",
                self.mlp.input_dim(),
                self.mlp.output_dim(),
                self.features.len(),
            ));
        }
        for (name, norm, dim) in [
            ("input", &self.input_norm, d_in),
            ("output", &self.output_norm, s),
        ] {
            if norm.mean.len() != dim || norm.std.len() != dim {
                return bad(format!(
                    "{name} normalisation has {}/{} mean/std values, expected {dim}",
                    norm.mean.len(),
                    norm.std.len()
                ));
            }
            if !norm.mean.iter().all(|v| v.is_finite())
                || !norm.std.iter().all(|v| v.is_finite() && *v > 0.0)
            {
                return bad(format!(
                    "{name} normalisation has a non-finite mean or a non-positive std"
                ));
            }
        }
        if !self.mlp.is_finite() {
            return bad("network has non-finite weights or biases".into());
        }
        Ok(())
    }

    /// Checks that this model fits a task with the given dimensions.
    pub fn validate(&self, state_dim: usize, action_dim: usize) -> Result<(), ModelError> {
        if self.state_dim != state_dim || self.action_dim != action_dim {
            return Err(ModelError::ShapeMismatch {
                model_state: self.state_dim,
                model_action: self.action_dim,
                state: state_dim,
                action: action_dim,
            });
        }
        self.check_consistent()
    }

    /// Fills the network input for n rows: ([x, φ(x), u] − mean) / std.
    #[inline(always)]
    fn fill_input(&self, xs: &[f32], us: &[f32], n: usize, ws: &mut Workspace) {
        let (s, m) = (self.state_dim + self.features.len(), self.action_dim);
        let mut aug = std::mem::take(&mut ws.scratch3);
        let xs = features::state_input(&self.features, xs, self.state_dim, n, &mut aug);
        // Multiplying by 1/std (computed once per call) instead of dividing every value.
        let mut inv_std = std::mem::take(&mut ws.scratch2);
        inv_std.clear();
        inv_std.extend(self.input_norm.std.iter().map(|sd| 1.0 / sd));
        let input = self.mlp.input_buffer(n, ws);
        let mean = &self.input_norm.mean;
        let (mean_x, mean_u) = mean.split_at(s);
        let (inv_x, inv_u) = inv_std.split_at(s);
        for (i, (row, x)) in input
            .chunks_exact_mut(s + m)
            .zip(xs.chunks_exact(s))
            .take(n)
            .enumerate()
        {
            let u = &us[i * m..(i + 1) * m];
            let (row_x, row_u) = row.split_at_mut(s);
            for (((r, v), mu), inv) in row_x.iter_mut().zip(x).zip(mean_x).zip(inv_x) {
                *r = (v - mu) * inv;
            }
            for (((r, v), mu), inv) in row_u.iter_mut().zip(u).zip(mean_u).zip(inv_u) {
                *r = (v - mu) * inv;
            }
        }
        ws.scratch2 = inv_std;
        ws.scratch3 = aug;
    }

    /// Predicted next states x' = x + f(x, u) (eq. 3.6) for n rows, into `out_next`
    /// (n × s). Checks the slice lengths.
    pub fn predict_batch(
        &self,
        xs: &[f32],
        us: &[f32],
        n: usize,
        out_next: &mut [f32],
        ws: &mut Workspace,
    ) -> Result<(), ModelError> {
        let (s, m) = (self.state_dim, self.action_dim);
        if xs.len() != n * s || us.len() != n * m || out_next.len() != n * s {
            return Err(ModelError::BatchShape {
                n,
                xs: xs.len(),
                us: us.len(),
                out: out_next.len(),
                state_dim: s,
                action_dim: m,
            });
        }
        self.step_unchecked(xs, us, n, out_next, ws);
        Ok(())
    }

    fn step_unchecked(
        &self,
        xs: &[f32],
        us: &[f32],
        n: usize,
        out_next: &mut [f32],
        ws: &mut Workspace,
    ) {
        with_wide_vectors(
            #[inline(always)]
            || self.step_body(xs, us, n, out_next, ws),
        );
    }

    #[inline(always)]
    fn step_body(
        &self,
        xs: &[f32],
        us: &[f32],
        n: usize,
        out_next: &mut [f32],
        ws: &mut Workspace,
    ) {
        let s = self.state_dim;
        self.fill_input(xs, us, n, ws);
        let delta = self.mlp.forward_in_place(n, ws);
        let (mean, std) = (&self.output_norm.mean, &self.output_norm.std);
        for ((out, x), d) in out_next
            .chunks_exact_mut(s)
            .zip(xs.chunks_exact(s))
            .zip(delta.chunks_exact(s))
        {
            for ((((o, x), d), sd), mu) in out.iter_mut().zip(x).zip(d).zip(std).zip(mean) {
                *o = x + d * sd + mu;
            }
        }
    }
}

impl Dynamics for DynamicsModel {
    fn state_dim(&self) -> usize {
        self.state_dim
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn step(&self, xs: &[f32], us: &[f32], n: usize, x_next: &mut [f32], ws: &mut Workspace) {
        self.step_unchecked(xs, us, n, x_next, ws);
    }

    fn mlp_step(&self) -> Option<MlpStep<'_>> {
        Some(MlpStep {
            features: &self.features,
            input_norm: &self.input_norm,
            output_norm: &self.output_norm,
            mlp: &self.mlp,
        })
    }

    fn vjp(
        &self,
        xs: &[f32],
        _us: &[f32],
        n: usize,
        g_next: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        ws: &mut Workspace,
    ) {
        let (s, m) = (self.state_dim, self.action_dim);
        // d/d(network output) = g_next · out_std.
        let mut g_out = std::mem::take(&mut ws.scratch);
        g_out.clear();
        for row in g_next.chunks_exact(s).take(n) {
            g_out.extend(row.iter().zip(&self.output_norm.std).map(|(g, sd)| g * sd));
        }
        self.mlp.backward(ws, &g_out, None, true);
        ws.scratch = g_out;
        let f = self.features.len();
        let mut g_phi = std::mem::take(&mut ws.scratch2);
        g_phi.clear();
        g_phi.resize(f, 0.0);
        let gin = self.mlp.grad_input(ws);
        let std = &self.input_norm.std;
        let d_in = s + f + m;
        for i in 0..n {
            let row = &gin[i * d_in..(i + 1) * d_in];
            for j in 0..s {
                gx[i * s + j] = g_next[i * s + j] + row[j] / std[j];
            }
            if f > 0 {
                for (k, g) in g_phi.iter_mut().enumerate() {
                    *g = row[s + k] / std[s + k];
                }
                let x = &xs[i * s..(i + 1) * s];
                features::add_grad(&self.features, x, &g_phi, &mut gx[i * s..(i + 1) * s]);
            }
            for j in 0..m {
                gu[i * m + j] = row[s + f + j] / std[s + f + j];
            }
        }
        ws.scratch2 = g_phi;
    }
}

/// An ensemble of learned models of the same task, trained on the same data from
/// different seeds (`[model] ensemble = N`). Its [`Dynamics::step`] is the members' mean
/// prediction; the planners instead score every candidate under each member and average
/// the costs ([`Dynamics::mlp_member`]), so a plan is good under every member, not under
/// one member's error (Chua et al., PETS, 2018). One member behaves exactly as that
/// member.
#[derive(Clone, Debug, PartialEq)]
pub struct Ensemble {
    members: Vec<DynamicsModel>,
    spread: f32,
}

impl Ensemble {
    /// An ensemble of `members`: at least one, all of the same dimensions.
    pub fn new(members: Vec<DynamicsModel>) -> Result<Ensemble, ModelError> {
        let Some(first) = members.first() else {
            return Err(ModelError::Invalid("an ensemble needs a member".into()));
        };
        let (s, m) = (first.state_dim, first.action_dim);
        if let Some(i) = members
            .iter()
            .position(|d| d.state_dim != s || d.action_dim != m)
        {
            return Err(ModelError::Invalid(format!(
                "ensemble member {i} has state/action dims {}/{}, member 0 {s}/{m}",
                members[i].state_dim, members[i].action_dim
            )));
        }
        Ok(Ensemble {
            members,
            spread: 0.0,
        })
    }

    /// The weight of the members' spread in a planner's candidate cost
    /// ([`Dynamics::ensemble_spread`]).
    pub fn with_spread(mut self, spread: f32) -> Ensemble {
        self.spread = spread;
        self
    }

    /// The members.
    pub fn members(&self) -> &[DynamicsModel] {
        &self.members
    }

    /// Checks every member against the task's dimensions.
    pub fn validate(&self, state_dim: usize, action_dim: usize) -> Result<(), ModelError> {
        for (i, member) in self.members.iter().enumerate() {
            member.validate(state_dim, action_dim).map_err(|e| {
                if self.members.len() == 1 {
                    e
                } else {
                    ModelError::Invalid(format!("ensemble member {i}: {e}"))
                }
            })?;
        }
        Ok(())
    }
}

impl From<DynamicsModel> for Ensemble {
    fn from(model: DynamicsModel) -> Ensemble {
        Ensemble {
            members: vec![model],
            spread: 0.0,
        }
    }
}

impl Dynamics for Ensemble {
    fn state_dim(&self) -> usize {
        self.members[0].state_dim
    }

    fn action_dim(&self) -> usize {
        self.members[0].action_dim
    }

    /// The members' mean next state.
    fn step(&self, xs: &[f32], us: &[f32], n: usize, x_next: &mut [f32], ws: &mut Workspace) {
        if let [one] = self.members.as_slice() {
            return one.step(xs, us, n, x_next, ws);
        }
        let len = n * self.state_dim();
        let mut sum = vec![0f32; len];
        for member in &self.members {
            member.step(xs, us, n, &mut x_next[..len], ws);
            for (a, v) in sum.iter_mut().zip(&x_next[..len]) {
                *a += v;
            }
        }
        let k = self.members.len() as f32;
        for (o, a) in x_next[..len].iter_mut().zip(&sum) {
            *o = a / k;
        }
    }

    /// The vector-Jacobian product of the mean step (each member's step is recomputed).
    fn vjp(
        &self,
        xs: &[f32],
        us: &[f32],
        n: usize,
        g_next: &[f32],
        gx: &mut [f32],
        gu: &mut [f32],
        ws: &mut Workspace,
    ) {
        if let [one] = self.members.as_slice() {
            return one.vjp(xs, us, n, g_next, gx, gu, ws);
        }
        let (s, m) = (self.state_dim(), self.action_dim());
        let k = self.members.len() as f32;
        let scaled: Vec<f32> = g_next[..n * s].iter().map(|g| g / k).collect();
        let (mut sx, mut su) = (vec![0f32; n * s], vec![0f32; n * m]);
        let (mut mx, mut mu) = (vec![0f32; n * s], vec![0f32; n * m]);
        let mut next = vec![0f32; n * s];
        for member in &self.members {
            member.step(xs, us, n, &mut next, ws);
            member.vjp(xs, us, n, &scaled, &mut mx, &mut mu, ws);
            for (a, v) in sx.iter_mut().zip(&mx) {
                *a += v;
            }
            for (a, v) in su.iter_mut().zip(&mu) {
                *a += v;
            }
        }
        gx[..n * s].copy_from_slice(&sx);
        gu[..n * m].copy_from_slice(&su);
    }

    fn mlp_step(&self) -> Option<MlpStep<'_>> {
        match self.members.as_slice() {
            [one] => one.mlp_step(),
            _ => None,
        }
    }

    fn mlp_member_count(&self) -> usize {
        self.members.len()
    }

    fn mlp_member(&self, i: usize) -> Option<MlpStep<'_>> {
        self.members.get(i).and_then(|d| d.mlp_step())
    }

    fn ensemble_spread(&self) -> f32 {
        self.spread
    }
}
