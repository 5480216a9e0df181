//! Training: the loss falls on a synthetic linear system, a seed fixes the result, the
//! iteration window, config parsing, and the cart-pole-sized fit stays fast.

#![allow(clippy::needless_range_loop)]

use mbmpc::model::{train, Dynamics, TrainConfig, TrainError, Transitions, Workspace};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// x' = A x + B u with a stable A, plus a small nonlinearity-free offset.
fn linear_data(rows: usize, seed: u64) -> Transitions {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let a = [
        [1.0, 0.02, 0.0, 0.0],
        [0.0, 0.98, 0.05, 0.0],
        [0.0, 0.0, 1.0, 0.02],
        [0.01, 0.0, -0.1, 0.97],
    ];
    let b = [0.0, 0.1, 0.0, 0.5];
    let mut d = Transitions::new(4, 1);
    for i in 0..rows {
        let x: Vec<f32> = (0..4).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let u = [rng.gen_range(-1.0f32..1.0)];
        let xn: Vec<f32> = (0..4)
            .map(|r| (0..4).map(|c| a[r][c] * x[c]).sum::<f32>() + b[r] * u[0])
            .collect();
        d.push(&x, &u, &xn, (i % 3) as i32 - 1)
            .expect("row lengths");
    }
    d
}

fn zero_change_loss(d: &Transitions) -> f32 {
    let n = d.len();
    let sum: f32 = (0..n * 4).map(|i| (d.x_next[i] - d.x[i]).powi(2)).sum();
    sum / n as f32
}

#[test]
fn training_reduces_loss_and_is_deterministic() {
    let data = linear_data(2000, 1);
    let cfg = TrainConfig {
        epochs: 40,
        ..TrainConfig::default()
    };
    let (model, report) = train(&data, &cfg, 42).expect("train");
    let baseline = zero_change_loss(&data);
    assert_eq!(report.samples, 2000);
    assert_eq!(report.val_samples, 200);
    assert_eq!(report.train_samples, 1800);
    assert_eq!(report.epoch_losses.len(), 40);
    assert!(report.epoch_losses[39] < 0.1 * report.epoch_losses[0]);
    let val = report.val_loss.expect("validation split");
    assert!(
        report.train_loss < 0.02 * baseline,
        "{report:?} baseline {baseline}"
    );
    assert!(val < 0.02 * baseline, "{report:?} baseline {baseline}");
    assert_eq!(model.state_dim(), 4);
    assert_eq!(model.hidden(), vec![32]);

    let (again, report2) = train(&data, &cfg, 42).expect("train");
    assert_eq!(model, again, "same seed, same model");
    assert_eq!(report.epoch_losses, report2.epoch_losses);
    let (other, _) = train(&data, &cfg, 43).expect("train");
    assert_ne!(model, other, "another seed, another model");

    // The model predicts x' for a fresh row.
    let mut ws = Workspace::new();
    let x = [0.5f32, -0.3, 0.2, 0.1];
    let u = [0.4f32];
    let mut xn = [0.0f32; 4];
    model.step(&x, &u, 1, &mut xn, &mut ws);
    let truth = [
        0.5 - 0.006,
        -0.294 + 0.01 + 0.04,
        0.202,
        0.005 - 0.02 + 0.097 + 0.2,
    ];
    for j in 0..4 {
        assert!((xn[j] - truth[j]).abs() < 0.05, "{xn:?} vs {truth:?}");
    }
}

#[test]
fn window_keeps_the_most_recent_iterations() {
    let data = linear_data(30, 2); // iterations -1, 0, 1 in turn
    let w = data.window(2);
    assert_eq!(w.len(), 20);
    assert!(w.iteration.iter().all(|&i| i >= 0));
    assert_eq!(data.window(1).iteration, vec![1; 10]);
    assert_eq!(data.window(5).len(), 30);
    assert_eq!(data.window(0).len(), 0);
    assert_eq!(w.x.len(), 80);
    assert_eq!(w.u.len(), 20);

    let cfg = TrainConfig {
        epochs: 1,
        window_iterations: Some(1),
        ..TrainConfig::default()
    };
    let (_, report) = train(&data, &cfg, 0).expect("train");
    assert_eq!(report.samples, 10);
}

#[test]
fn bad_inputs_are_errors() {
    let empty = Transitions::new(4, 1);
    assert!(matches!(
        train(&empty, &TrainConfig::default(), 0),
        Err(TrainError::NoData { .. })
    ));
    let mut data = linear_data(10, 3);
    data.x[5] = f32::NAN;
    assert!(matches!(
        train(&data, &TrainConfig::default(), 0),
        Err(TrainError::NonFiniteData { row: 1 })
    ));
    let cfg = TrainConfig {
        batch_size: 0,
        ..TrainConfig::default()
    };
    assert!(matches!(
        train(&linear_data(10, 3), &cfg, 0),
        Err(TrainError::Config(_))
    ));
    let mut d = Transitions::new(2, 1);
    assert!(d.push(&[0.0; 2], &[0.0; 2], &[0.0; 2], 0).is_err());
    assert_eq!(d.len(), 0);
}

#[test]
fn train_config_parses_with_defaults_and_rejects_unknown_keys() {
    let cfg: TrainConfig =
        toml::from_str("hidden = [64]\nbatch_size = 128\nepochs = 100\nwindow_iterations = 5")
            .expect("parse");
    assert_eq!(cfg.hidden, vec![64]);
    assert_eq!(cfg.window_iterations, Some(5));
    assert_eq!(cfg.learning_rate, 1e-3);
    assert!(toml::from_str::<TrainConfig>("epoch = 3").is_err());
    let round: TrainConfig =
        serde_json::from_str(&serde_json::to_string(&cfg).expect("json")).expect("json");
    assert_eq!(round, cfg);
}

/// Cart-pole-like data: Euler steps of the cart-pole equations at 50 Hz.
fn cartpole_data(rows: usize, seed: u64) -> Transitions {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut d = Transitions::new(4, 1);
    let (g, mc, mp, l, dt) = (9.81f32, 1.0f32, 0.1f32, 0.5f32, 0.02f32);
    for _ in 0..rows {
        let x = [
            rng.gen_range(-0.5f32..0.5),
            rng.gen_range(-0.2f32..0.2),
            rng.gen_range(-1.0f32..1.0),
            rng.gen_range(-2.0f32..2.0),
        ];
        let u = [rng.gen_range(-10.0f32..10.0)];
        let (th, thd) = (x[1], x[3]);
        let (s, c) = th.sin_cos();
        let temp = (u[0] + mp * l * thd * thd * s) / (mc + mp);
        let thacc = (g * s - c * temp) / (l * (4.0 / 3.0 - mp * c * c / (mc + mp)));
        let xacc = temp - mp * l * thacc * c / (mc + mp);
        let xn = [
            x[0] + dt * x[2],
            x[1] + dt * x[3],
            x[2] + dt * xacc,
            x[3] + dt * thacc,
        ];
        d.push(&x, &u, &xn, -1).expect("row");
    }
    d
}

#[test]
fn cartpole_sized_training_is_fast() {
    let data = cartpole_data(7500, 5);
    let (_, report) = train(&data, &TrainConfig::default(), 1).expect("train");
    eprintln!(
        "cart-pole 7500 rows, 200 epochs: {:.2} s, train {:.3e}, val {:?}",
        report.seconds, report.train_loss, report.val_loss
    );
    assert!(report.seconds < 30.0, "{} s", report.seconds);
    assert!(report.train_loss < 1e-3, "{report:?}");
}

/// Measurement behind `normalize_output = true`: per-dimension relative error on
/// held-out cart-pole-like data with and without output normalisation.
/// `cargo test --release --test model_train -- --ignored --nocapture`
#[test]
#[ignore]
fn measure_output_normalisation() {
    let data = cartpole_data(7500, 5);
    let test = cartpole_data(2000, 6);
    for normalize_output in [false, true] {
        let cfg = TrainConfig {
            normalize_output,
            ..TrainConfig::default()
        };
        let (model, report) = train(&data, &cfg, 1).expect("train");
        let mut ws = Workspace::new();
        let mut pred = vec![0.0; test.x.len()];
        model.step(&test.x, &test.u, test.len(), &mut pred, &mut ws);
        let mut rel = [0.0f64; 4];
        for j in 0..4 {
            let (mut err, mut var) = (0.0f64, 0.0f64);
            for i in 0..test.len() {
                let k = i * 4 + j;
                err += f64::from(pred[k] - test.x_next[k]).powi(2);
                var += f64::from(test.x_next[k] - test.x[k]).powi(2);
            }
            rel[j] = err / var;
        }
        eprintln!(
            "normalize_output={normalize_output}: val {:?}, relative error of the change per dim {rel:?}",
            report.val_loss
        );
    }
}

/// Predictions of `model` on the first `rows` rows of `data`.
fn predictions(model: &mbmpc::model::DynamicsModel, data: &Transitions, rows: usize) -> Vec<f32> {
    let (s, m) = (data.state_dim, data.action_dim);
    let mut out = vec![0.0; rows * s];
    let mut ws = Workspace::new();
    model
        .predict_batch(
            &data.x[..rows * s],
            &data.u[..rows * m],
            rows,
            &mut out,
            &mut ws,
        )
        .expect("predict");
    out
}

#[test]
fn renormalize_keeps_the_function() {
    use mbmpc::model::{renormalize, Normalizer};
    let data = linear_data(500, 3);
    let cfg = TrainConfig {
        epochs: 5,
        ..TrainConfig::default()
    };
    let (mut model, _) = train(&data, &cfg, 1).expect("train");
    let before = predictions(&model, &data, 100);
    // Other normalisers, far from the fitted ones.
    let mut rng = Pcg64Mcg::seed_from_u64(9);
    let mut other = |n: usize| Normalizer {
        mean: (0..n).map(|_| rng.gen_range(-2.0..2.0)).collect(),
        std: (0..n).map(|_| rng.gen_range(0.1..5.0)).collect(),
    };
    let (input_norm, output_norm) = (other(5), other(4));
    let mlp = renormalize(&model, &input_norm, &output_norm);
    assert_ne!(mlp, model.mlp, "the weights must change");
    model.mlp = mlp;
    model.input_norm = input_norm;
    model.output_norm = output_norm;
    let after = predictions(&model, &data, 100);
    for (a, b) in before.iter().zip(&after) {
        assert!((a - b).abs() <= 1e-4 * (1.0 + a.abs()), "{a} vs {b}");
    }
}

#[test]
fn warm_start_continues_from_the_given_model() {
    use mbmpc::model::train_from;
    let data = linear_data(2000, 1);
    let cfg = TrainConfig {
        epochs: 10,
        ..TrainConfig::default()
    };
    let (first, r1) = train(&data, &cfg, 5).expect("train");
    // Ten more epochs from the first model beat ten from scratch (same seed).
    let (_, warm) = train_from(&data, &cfg, 6, Some(&first)).expect("warm");
    let (_, cold) = train_from(&data, &cfg, 6, None).expect("cold");
    assert!(
        warm.epoch_losses[0] < 0.5 * cold.epoch_losses[0],
        "{warm:?} {cold:?}"
    );
    assert!(warm.train_loss < r1.train_loss, "{warm:?} {r1:?}");
    assert!(warm.train_loss < cold.train_loss, "{warm:?} {cold:?}");
    // A model of another shape is ignored: the result is the from-scratch one.
    let wide = TrainConfig {
        hidden: vec![8],
        ..cfg.clone()
    };
    let (other, _) = train(&data, &wide, 5).expect("train");
    let (ignored, _) = train_from(&data, &cfg, 6, Some(&other)).expect("ignored");
    let (scratch, _) = train(&data, &cfg, 6).expect("scratch");
    assert_eq!(ignored.mlp, scratch.mlp);
}

/// A peg over a hole: x = [px, py, z], u = [push]; z sinks by 0.05·push only within 0.1
/// of the axis (px, py) = (0.3, −0.2), and never elsewhere.
fn hole_data(rows: usize, seed: u64) -> Transitions {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut d = Transitions::new(3, 1);
    for _ in 0..rows {
        let x = [
            rng.gen_range(0.0f32..0.6),
            rng.gen_range(-0.5f32..0.1),
            rng.gen_range(0.0f32..1.0),
        ];
        let u = [rng.gen_range(0.0f32..1.0)];
        let r = ((x[0] - 0.3).powi(2) + (x[1] + 0.2).powi(2)).sqrt();
        let sink = if r < 0.1 { 0.05 * u[0] } else { 0.0 };
        d.push(&x, &u, &[x[0], x[1], x[2] - sink], 1).expect("row");
    }
    d
}

/// `[model] distance_features`: the network also sees the distance from the axis, one
/// ReLU of which gates the sinking. With the same epochs it fits the gate far better than
/// from the coordinates alone; the features survive the model file, and a warm start
/// needs the same features.
#[test]
fn a_distance_feature_fits_a_radial_gate() {
    use mbmpc::model::{load, save, train_from, DistanceFeature, ModelMeta};
    let data = hole_data(4000, 3);
    let plain = TrainConfig {
        epochs: 30,
        hidden: vec![16],
        ..TrainConfig::default()
    };
    let axis = vec![DistanceFeature {
        indices: vec![0, 1],
        target: vec![0.3, -0.2],
        radius: None,
    }];
    let with = TrainConfig {
        distance_features: axis.clone(),
        ..plain.clone()
    };
    let (m_plain, r_plain) = train(&data, &plain, 4).expect("train");
    let (m_with, r_with) = train(&data, &with, 4).expect("train");
    assert_eq!(m_plain.mlp.input_dim(), 4);
    assert_eq!(m_with.mlp.input_dim(), 5);
    // The error of the predicted sinking on new rows.
    let test = hole_data(2000, 4);
    let z_err = |model: &mbmpc::model::DynamicsModel| {
        let mut ws = Workspace::new();
        let mut next = vec![0.0; test.x.len()];
        model.step(&test.x, &test.u, test.len(), &mut next, &mut ws);
        let sum: f32 = (0..test.len())
            .map(|i| (next[3 * i + 2] - test.x_next[3 * i + 2]).powi(2))
            .sum();
        sum / test.len() as f32
    };
    let (ep, ew) = (z_err(&m_plain), z_err(&m_with));
    assert!(ew < 0.5 * ep, "with the feature {ew}, without {ep}");
    eprintln!("sinking error: {ew} with the feature, {ep} without");

    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    save(&path, &m_with, &ModelMeta::new(&r_with, 1, 4, &with)).expect("save");
    let back = load(&path).expect("load");
    assert_eq!(back, m_with);
    assert_eq!(back.features, axis);
    // A file without features has no `distance_features` key at all.
    save(&path, &m_plain, &ModelMeta::new(&r_plain, 1, 4, &plain)).expect("save");
    let text = std::fs::read_to_string(&path).expect("read");
    assert!(!text.contains("distance_features"), "{text}");

    // Warm start: from a model with the same features it continues; from one without
    // them it starts afresh (the result is the from-scratch one).
    let (_, warm) = train_from(&data, &with, 5, Some(&m_with)).expect("warm");
    let (cold, cold_r) = train_from(&data, &with, 5, None).expect("cold");
    assert!(
        warm.epoch_losses[0] < 0.5 * cold_r.epoch_losses[0],
        "{warm:?}"
    );
    let (ignored, _) = train_from(&data, &with, 5, Some(&m_plain)).expect("ignored");
    assert_eq!(ignored.mlp, cold.mlp);

    // An index outside the state is a config error.
    let bad = TrainConfig {
        distance_features: vec![DistanceFeature {
            indices: vec![3],
            target: vec![0.0],
            radius: None,
        }],
        ..plain
    };
    let err = train(&data, &bad, 4).expect_err("bad index");
    assert!(err.to_string().contains("index 3"), "{err}");
}
