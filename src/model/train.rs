//! Fitting the dynamics model (thesis 3.3): normalise [x, u] (and the state change),
//! mini-batch Adam on the mean squared error of the predicted state change (eq. 3.7),
//! shuffling every epoch, with a held-out validation split. Deterministic for a seed.

use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::adam::Adam;
use super::data::Transitions;
use super::dynamics::{DynamicsModel, Normalizer};
use super::features::{self, DistanceFeature};
use super::mlp::{Mlp, WeightInit, Workspace};

/// Training hyperparameters (thesis 3.3, 4.3.1, 4.4.1). Defaults are the cart-pole ones.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Hidden layer widths, ReLU after each. Default `[32]` (cart-pole; insertion `[64]`).
    pub hidden: Vec<usize>,
    /// Rows per mini-batch. Default 64 (insertion 128).
    pub batch_size: usize,
    /// Passes over the training split. Default 200 (insertion 100).
    pub epochs: usize,
    /// Adam step size α. Default 1e-3.
    pub learning_rate: f32,
    /// Adam β1. Default 0.9.
    pub beta1: f32,
    /// Adam β2. Default 0.999.
    pub beta2: f32,
    /// Adam ε. Default 1e-8.
    pub eps: f32,
    /// Fraction of rows held out for validation, in [0, 1). Default 0.1.
    pub validation_fraction: f32,
    /// Train only on the rows of the most recent N distinct iterations (thesis 4.4.1 uses
    /// 5); `None` (the default) uses all data.
    pub window_iterations: Option<usize>,
    /// Initial weight distribution. Default `glorot_uniform` (TensorFlow's default).
    pub init: WeightInit,
    /// Normalise the state change the network is trained on by its mean and standard
    /// deviation (as Nagabandi et al. do). Default true: without it the small position
    /// changes are drowned by the large velocity changes in the loss. Measured on
    /// cart-pole-like data (7500 rows, default config, `measure_output_normalisation` in
    /// tests/model_train.rs): validation loss 4.6e-7 with vs 2.2e-6 without, and the
    /// relative error of the predicted change in x and θ 1e-6 with vs 1.5e-3 / 7.8e-4
    /// without.
    pub normalize_output: bool,
    /// Start each iteration's training from the previous iteration's model instead of
    /// fresh random weights (`mbmpc run` passes `models/model-<i-1>.json`; the first
    /// model starts from random weights). The old network is first re-expressed exactly
    /// for the new data's normalisation (first layer's weights and bias, last layer's),
    /// so training begins from the same function and accumulates over iterations.
    /// Default false (every model from scratch).
    pub warm_start: bool,
    /// Members of the model: N networks of the same shape trained on the same data from
    /// different seeds (member i ≥ 1 in `<model>.m<i>.json` beside the model file, warm
    /// started from the previous iteration's member i). The planners score each candidate
    /// under every member and average the costs, so a plan has to be good under all of
    /// them. Default 1 (one network, as in the thesis).
    pub ensemble: usize,
    /// With an ensemble, a candidate's planned cost is the members' mean plus this weight
    /// times their standard deviation: > 0 prefers plans the members agree on (random
    /// shooting and CEM; gradient descent minimises the mean). Default 0.
    pub ensemble_spread: f32,
    /// How many times the rows of each failed MPC episode in the training window count
    /// (`mbmpc train` appends the copies; the initial data is never repeated). The window
    /// of the most recent iterations forgets the failures once the controller succeeds;
    /// repeated, their rows weigh more where the controller fails (ours; each config sets
    /// its own and gives its measurements, docs/insertion.md the rest). Default 1 (every
    /// row once).
    pub failed_episode_copies: usize,
    /// States sampled inside each control period (ours): the simulator samples the state
    /// this many times at evenly spaced physics substeps of every period and publishes
    /// them (`robot_substates_t`), the logger writes them to `substates.csv`, and each
    /// refit adds, for every sample, the transition that starts that far into a period
    /// and ends one period later, its action the two commands it spans weighted by time
    /// (`dataset::substate_rows`). The same trials give N + 1 times the rows. Default 0
    /// (the thesis' transitions only).
    pub substate_samples: usize,
    /// Derived inputs of the network (ours): each the distance of some state components
    /// from a target ([`DistanceFeature`]), fed after the state, `[x, φ(x), u]`. Default
    /// none (the thesis' `[x, u]`); left out of the model file's metadata when empty.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub distance_features: Vec<DistanceFeature>,
    /// With an ensemble, only members 0..k see the distance features; the others are
    /// trained on `[x, u]` alone (ours). `None` (the default): every member sees them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feature_members: Option<usize>,
}

impl Default for TrainConfig {
    fn default() -> TrainConfig {
        TrainConfig {
            hidden: vec![32],
            batch_size: 64,
            epochs: 200,
            learning_rate: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            validation_fraction: 0.1,
            window_iterations: None,
            init: WeightInit::GlorotUniform,
            normalize_output: true,
            warm_start: false,
            ensemble: 1,
            ensemble_spread: 0.0,
            failed_episode_copies: 1,
            substate_samples: 0,
            distance_features: Vec::new(),
            feature_members: None,
        }
    }
}

/// What a training run did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Rows used (after the iteration window), training plus validation.
    pub samples: usize,
    /// Rows in the training split.
    pub train_samples: usize,
    /// Rows in the validation split.
    pub val_samples: usize,
    /// Eq. 3.7 on the training split after training, in state units:
    /// mean over rows of ‖(x' − x) − f(x, u)‖².
    pub train_loss: f32,
    /// Eq. 3.7 on the validation split; `None` when the split is empty.
    pub val_loss: Option<f32>,
    /// Epochs run.
    pub epochs: usize,
    /// Wall-clock training time, seconds.
    pub seconds: f64,
    /// Mean mini-batch loss of each epoch, in the network's (normalised) units.
    pub epoch_losses: Vec<f32>,
}

/// Why training could not produce a model.
#[derive(Debug, Error)]
pub enum TrainError {
    /// No rows to train on (after the window).
    #[error("no training data (after a window of {window:?} iterations)")]
    NoData {
        /// The configured window.
        window: Option<usize>,
    },
    /// The data's vectors disagree with its dimensions, or a dimension is 0.
    #[error("data shape: {0}")]
    Shape(String),
    /// The data has a NaN or infinite value.
    #[error("data row {row} has a non-finite value")]
    NonFiniteData {
        /// First offending row.
        row: usize,
    },
    /// A hyperparameter is out of range.
    #[error("train config: {0}")]
    Config(String),
    /// The loss became NaN or infinite (learning rate too high?).
    #[error("training diverged in epoch {epoch} (non-finite loss); lower the learning rate")]
    Diverged {
        /// The epoch where it happened.
        epoch: usize,
    },
}

fn check_config(cfg: &TrainConfig) -> Result<(), TrainError> {
    let bad = |m: &str| Err(TrainError::Config(m.to_string()));
    if cfg.batch_size == 0 {
        return bad("batch_size must be at least 1");
    }
    if cfg.hidden.contains(&0) {
        return bad("hidden layer widths must be at least 1");
    }
    if !(cfg.validation_fraction >= 0.0 && cfg.validation_fraction < 1.0) {
        return bad("validation_fraction must be in [0, 1)");
    }
    if !(cfg.learning_rate > 0.0 && cfg.learning_rate.is_finite()) {
        return bad("learning_rate must be positive");
    }
    if !((0.0..1.0).contains(&cfg.beta1) && (0.0..1.0).contains(&cfg.beta2)) {
        return bad("beta1 and beta2 must be in [0, 1)");
    }
    if !(cfg.eps > 0.0 && cfg.eps.is_finite()) {
        return bad("eps must be positive");
    }
    if cfg.window_iterations == Some(0) {
        return bad("window_iterations must be at least 1 (or absent)");
    }
    Ok(())
}

fn check_data(data: &Transitions) -> Result<(), TrainError> {
    let (s, m, n) = (data.state_dim, data.action_dim, data.len());
    if s == 0 {
        return Err(TrainError::Shape("state_dim is 0".into()));
    }
    if data.x.len() != n * s || data.x_next.len() != n * s || data.u.len() != n * m {
        return Err(TrainError::Shape(format!(
            "{n} rows but x/u/x_next have {}/{}/{} values for dims {s}/{m}",
            data.x.len(),
            data.u.len(),
            data.x_next.len()
        )));
    }
    for i in 0..n {
        let finite = data.x[i * s..(i + 1) * s]
            .iter()
            .chain(&data.u[i * m..(i + 1) * m])
            .chain(&data.x_next[i * s..(i + 1) * s])
            .all(|v| v.is_finite());
        if !finite {
            return Err(TrainError::NonFiniteData { row: i });
        }
    }
    Ok(())
}

/// Eq. 3.7 in state units over the given rows.
fn mse(model: &DynamicsModel, data: &Transitions, rows: &[usize], ws: &mut Workspace) -> f32 {
    let (s, m) = (data.state_dim, data.action_dim);
    const CHUNK: usize = 512;
    let mut xs = Vec::with_capacity(CHUNK * s);
    let mut us = Vec::with_capacity(CHUNK * m);
    let mut pred = vec![0.0; CHUNK * s];
    let mut total = 0f64;
    for chunk in rows.chunks(CHUNK) {
        xs.clear();
        us.clear();
        for &i in chunk {
            xs.extend_from_slice(&data.x[i * s..(i + 1) * s]);
            us.extend_from_slice(&data.u[i * m..(i + 1) * m]);
        }
        let n = chunk.len();
        // Shapes are right by construction, so this cannot fail.
        if model
            .predict_batch(&xs, &us, n, &mut pred[..n * s], ws)
            .is_err()
        {
            return f32::NAN;
        }
        for (r, &i) in chunk.iter().enumerate() {
            for j in 0..s {
                let e = f64::from(pred[r * s + j]) - f64::from(data.x_next[i * s + j]);
                total += e * e;
            }
        }
    }
    (total / rows.len().max(1) as f64) as f32
}

/// Fits a [`DynamicsModel`] to `data` with mini-batch Adam from random weights. The same
/// data, config and seed give the same model, bit for bit.
pub fn train(
    data: &Transitions,
    cfg: &TrainConfig,
    seed: u64,
) -> Result<(DynamicsModel, TrainReport), TrainError> {
    train_from(data, cfg, seed, None)
}

/// `old`'s network, re-expressed for new normalisers: the returned MLP maps inputs
/// normalised by `input_norm` to outputs normalised by `output_norm` exactly as `old`
/// maps its own (up to f32 rounding). Only the first and last layers change.
pub fn renormalize(old: &DynamicsModel, input_norm: &Normalizer, output_norm: &Normalizer) -> Mlp {
    let mut mlp = old.mlp.clone();
    // z_old_i = a_i + c_i z_new_i with c = σ_new/σ_old, a = (μ_new − μ_old)/σ_old.
    if let Some(first) = mlp.layers.first_mut() {
        let outs = first.outputs;
        for i in 0..first.inputs {
            let c = input_norm.std[i] / old.input_norm.std[i];
            let a = (input_norm.mean[i] - old.input_norm.mean[i]) / old.input_norm.std[i];
            for o in 0..outs {
                let w = first.weights[i * outs + o];
                first.bias[o] += a * w;
                first.weights[i * outs + o] = c * w;
            }
        }
    }
    // y_new_j = (μ_old_j − μ_new_j)/σ_new_j + (σ_old_j/σ_new_j) y_old_j.
    if let Some(last) = mlp.layers.last_mut() {
        let outs = last.outputs;
        for j in 0..outs {
            let r = old.output_norm.std[j] / output_norm.std[j];
            let shift = (old.output_norm.mean[j] - output_norm.mean[j]) / output_norm.std[j];
            for k in 0..last.inputs {
                last.weights[k * outs + j] *= r;
            }
            last.bias[j] = r * last.bias[j] + shift;
        }
    }
    mlp
}

/// [`train`], starting from `init`'s weights when it is given and has the configured
/// shape (hidden widths, state and action sizes); otherwise from random weights.
pub fn train_from(
    data: &Transitions,
    cfg: &TrainConfig,
    seed: u64,
    init: Option<&DynamicsModel>,
) -> Result<(DynamicsModel, TrainReport), TrainError> {
    let start = Instant::now();
    check_config(cfg)?;
    let windowed;
    let data = match cfg.window_iterations {
        Some(n) => {
            windowed = data.window(n);
            &windowed
        }
        None => data,
    };
    check_data(data)?;
    let n = data.len();
    if n == 0 {
        return Err(TrainError::NoData {
            window: cfg.window_iterations,
        });
    }
    let (s, m) = (data.state_dim, data.action_dim);
    let feats = &cfg.distance_features;
    features::check(feats, s).map_err(|e| TrainError::Config(format!("distance_features: {e}")))?;
    let sf = s + feats.len();
    let d_in = sf + m;
    // [x, φ(x)] of every row (x itself without features).
    let mut aug = Vec::new();
    let xa = features::state_input(feats, &data.x, s, n, &mut aug);

    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let n_val = ((n as f64) * f64::from(cfg.validation_fraction)).floor() as usize;
    let n_val = n_val.min(n - 1);
    let (val_rows, train_rows) = order.split_at(n_val);
    let mut train_rows = train_rows.to_vec();
    let val_rows = val_rows.to_vec();

    // Normalisation from the training split only.
    let mut inputs = Vec::with_capacity(train_rows.len() * d_in);
    let mut deltas = Vec::with_capacity(train_rows.len() * s);
    for &i in &train_rows {
        inputs.extend_from_slice(&xa[i * sf..(i + 1) * sf]);
        inputs.extend_from_slice(&data.u[i * m..(i + 1) * m]);
        for j in 0..s {
            deltas.push(data.x_next[i * s + j] - data.x[i * s + j]);
        }
    }
    let input_norm = Normalizer::fit(&inputs, d_in);
    let output_norm = if cfg.normalize_output {
        Normalizer::fit(&deltas, s)
    } else {
        Normalizer::identity(s)
    };

    // Normalised inputs and targets for every row, indexed by original row.
    let mut z_in = vec![0.0f32; n * d_in];
    let mut z_out = vec![0.0f32; n * s];
    for i in 0..n {
        for j in 0..d_in {
            let v = if j < sf {
                xa[i * sf + j]
            } else {
                data.u[i * m + j - sf]
            };
            z_in[i * d_in + j] = (v - input_norm.mean[j]) / input_norm.std[j];
        }
        for j in 0..s {
            let d = data.x_next[i * s + j] - data.x[i * s + j];
            z_out[i * s + j] = (d - output_norm.mean[j]) / output_norm.std[j];
        }
    }

    let mut sizes = vec![d_in];
    sizes.extend_from_slice(&cfg.hidden);
    sizes.push(s);
    let mut mlp = Mlp::init(&sizes, cfg.init, &mut rng);
    if let Some(old) = init {
        let fits = old.state_dim == s
            && old.action_dim == m
            && old.features == *feats
            && old.mlp.sizes() == sizes
            && old.input_norm.dim() == d_in
            && old.output_norm.dim() == s;
        if fits {
            let warm = renormalize(old, &input_norm, &output_norm);
            if warm.is_finite() {
                mlp = warm;
            }
        }
    }
    let mut grads = mlp.zero_grads();
    let lengths: Vec<usize> = grads.tensors().iter().map(|t| t.len()).collect();
    let mut adam = Adam::new(&lengths, cfg.learning_rate, cfg.beta1, cfg.beta2, cfg.eps);
    let mut ws = Workspace::new();
    let mut grad_out = Vec::with_capacity(cfg.batch_size * s);
    let mut epoch_losses = Vec::with_capacity(cfg.epochs);

    for epoch in 0..cfg.epochs {
        train_rows.shuffle(&mut rng);
        let mut epoch_loss = 0f64;
        for batch in train_rows.chunks(cfg.batch_size) {
            let b = batch.len();
            let input = mlp.input_buffer(b, &mut ws);
            for (r, &i) in batch.iter().enumerate() {
                input[r * d_in..(r + 1) * d_in].copy_from_slice(&z_in[i * d_in..(i + 1) * d_in]);
            }
            let out = mlp.forward_in_place(b, &mut ws);
            // J = (1/b) Σ ‖out − target‖², dJ/dout = 2 (out − target) / b.
            grad_out.clear();
            let mut loss = 0f64;
            let scale = 2.0 / b as f32;
            for (r, &i) in batch.iter().enumerate() {
                for j in 0..s {
                    let e = out[r * s + j] - z_out[i * s + j];
                    loss += f64::from(e * e);
                    grad_out.push(scale * e);
                }
            }
            epoch_loss += loss;
            grads.zero();
            mlp.backward(&mut ws, &grad_out, Some(&mut grads), false);
            let g = grads.tensors();
            adam.step(&mut mlp.params_mut(), &g);
        }
        let epoch_loss = (epoch_loss / train_rows.len() as f64) as f32;
        if !epoch_loss.is_finite() || !mlp.is_finite() {
            return Err(TrainError::Diverged { epoch });
        }
        epoch_losses.push(epoch_loss);
    }

    let model = DynamicsModel {
        state_dim: s,
        action_dim: m,
        features: feats.clone(),
        input_norm,
        output_norm,
        mlp,
    };
    let train_loss = mse(&model, data, &train_rows, &mut ws);
    let val_loss = (!val_rows.is_empty()).then(|| mse(&model, data, &val_rows, &mut ws));
    if !train_loss.is_finite() || val_loss.is_some_and(|v| !v.is_finite()) {
        return Err(TrainError::Diverged { epoch: cfg.epochs });
    }
    let report = TrainReport {
        samples: n,
        train_samples: train_rows.len(),
        val_samples: val_rows.len(),
        train_loss,
        val_loss,
        epochs: cfg.epochs,
        seconds: start.elapsed().as_secs_f64(),
        epoch_losses,
    };
    Ok((model, report))
}
