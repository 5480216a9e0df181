//! MLP backward pass against finite differences (weights and input VJP), the dynamics
//! model's VJP, and Adam on a problem with a known minimum.

use mbmpc::model::adam::Adam;
use mbmpc::model::{Dynamics, DynamicsModel, Mlp, Normalizer, WeightInit, Workspace};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

fn rand_vec(rng: &mut Pcg64Mcg, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-scale..scale)).collect()
}

/// L = Σ r ⊙ mlp(input).
fn loss(mlp: &Mlp, input: &[f32], n: usize, r: &[f32]) -> f64 {
    let mut ws = Workspace::new();
    let out = mlp.forward(input, n, &mut ws);
    out.iter().zip(r).map(|(o, r)| f64::from(o * r)).sum()
}

fn close(analytic: f32, numeric: f64, what: &str) {
    let err = (f64::from(analytic) - numeric).abs();
    let tol = 2e-2 * numeric.abs().max(1.0);
    assert!(
        err < tol,
        "{what}: analytic {analytic} vs numeric {numeric}"
    );
}

#[test]
fn mlp_backward_matches_finite_differences() {
    let mut rng = Pcg64Mcg::seed_from_u64(7);
    let sizes = [5, 8, 6, 3];
    let mut mlp = Mlp::init(&sizes, WeightInit::HeUniform, &mut rng);
    for l in &mut mlp.layers {
        l.bias = rand_vec(&mut rng, l.outputs, 0.3);
    }
    let n = 4;
    let input = rand_vec(&mut rng, n * 5, 1.0);
    let r = rand_vec(&mut rng, n * 3, 1.0);
    let mut ws = Workspace::new();
    mlp.forward(&input, n, &mut ws);
    let mut grads = mlp.zero_grads();
    mlp.backward(&mut ws, &r, Some(&mut grads), true);
    let gin = mlp.grad_input(&ws).to_vec();
    let eps = 1e-3f32;
    for l in 0..mlp.layers.len() {
        for i in 0..mlp.layers[l].weights.len() {
            let w0 = mlp.layers[l].weights[i];
            mlp.layers[l].weights[i] = w0 + eps;
            let lp = loss(&mlp, &input, n, &r);
            mlp.layers[l].weights[i] = w0 - eps;
            let lm = loss(&mlp, &input, n, &r);
            mlp.layers[l].weights[i] = w0;
            close(
                grads.weights[l][i],
                (lp - lm) / (2.0 * f64::from(eps)),
                "dW",
            );
        }
        for i in 0..mlp.layers[l].bias.len() {
            let b0 = mlp.layers[l].bias[i];
            mlp.layers[l].bias[i] = b0 + eps;
            let lp = loss(&mlp, &input, n, &r);
            mlp.layers[l].bias[i] = b0 - eps;
            let lm = loss(&mlp, &input, n, &r);
            mlp.layers[l].bias[i] = b0;
            close(grads.bias[l][i], (lp - lm) / (2.0 * f64::from(eps)), "db");
        }
    }
    let mut inp = input.clone();
    for i in 0..inp.len() {
        let v0 = inp[i];
        inp[i] = v0 + eps;
        let lp = loss(&mlp, &inp, n, &r);
        inp[i] = v0 - eps;
        let lm = loss(&mlp, &inp, n, &r);
        inp[i] = v0;
        close(gin[i], (lp - lm) / (2.0 * f64::from(eps)), "d input");
    }
    // The gradients are not trivially zero.
    assert!(gin.iter().any(|g| g.abs() > 1e-3));
}

#[test]
fn batched_forward_equals_row_by_row() {
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    let mlp = Mlp::init(&[7, 16, 5], WeightInit::GlorotUniform, &mut rng);
    let n = 33;
    let input = rand_vec(&mut rng, n * 7, 2.0);
    let mut ws = Workspace::new();
    let batch = mlp.forward(&input, n, &mut ws).to_vec();
    let mut ws1 = Workspace::new();
    for i in 0..n {
        let row = mlp.forward(&input[i * 7..(i + 1) * 7], 1, &mut ws1);
        for j in 0..5 {
            assert!((row[j] - batch[i * 5 + j]).abs() < 1e-5);
        }
    }
}

fn random_model(rng: &mut Pcg64Mcg, s: usize, m: usize, hidden: usize) -> DynamicsModel {
    let mut mlp = Mlp::init(&[s + m, hidden, s], WeightInit::GlorotUniform, rng);
    for l in &mut mlp.layers {
        l.bias = rand_vec(rng, l.outputs, 0.3);
    }
    let input_norm = Normalizer {
        mean: rand_vec(rng, s + m, 0.5),
        std: (0..s + m).map(|_| rng.gen_range(0.5..2.0)).collect(),
    };
    let output_norm = Normalizer {
        mean: rand_vec(rng, s, 0.1),
        std: (0..s).map(|_| rng.gen_range(0.1..1.0)).collect(),
    };
    DynamicsModel::new(s, m, input_norm, output_norm, mlp).expect("consistent model")
}

#[test]
fn dynamics_vjp_matches_finite_differences() {
    let mut rng = Pcg64Mcg::seed_from_u64(11);
    let (s, m, n) = (4, 2, 3);
    let model = random_model(&mut rng, s, m, 12);
    let xs = rand_vec(&mut rng, n * s, 1.0);
    let us = rand_vec(&mut rng, n * m, 1.0);
    let g = rand_vec(&mut rng, n * s, 1.0);
    let mut ws = Workspace::new();
    let mut next = vec![0.0; n * s];
    model.step(&xs, &us, n, &mut next, &mut ws);
    let (mut gx, mut gu) = (vec![0.0; n * s], vec![0.0; n * m]);
    model.vjp(&xs, &us, n, &g, &mut gx, &mut gu, &mut ws);
    let l = |xs: &[f32], us: &[f32]| -> f64 {
        let mut out = vec![0.0; n * s];
        let mut w = Workspace::new();
        model
            .predict_batch(xs, us, n, &mut out, &mut w)
            .expect("shapes");
        out.iter().zip(&g).map(|(o, g)| f64::from(o * g)).sum()
    };
    let eps = 1e-3f32;
    let (mut xp, mut up) = (xs.clone(), us.clone());
    for i in 0..xs.len() {
        xp[i] = xs[i] + eps;
        let a = l(&xp, &us);
        xp[i] = xs[i] - eps;
        let b = l(&xp, &us);
        xp[i] = xs[i];
        close(gx[i], (a - b) / (2.0 * f64::from(eps)), "dx");
    }
    for i in 0..us.len() {
        up[i] = us[i] + eps;
        let a = l(&xs, &up);
        up[i] = us[i] - eps;
        let b = l(&xs, &up);
        up[i] = us[i];
        close(gu[i], (a - b) / (2.0 * f64::from(eps)), "du");
    }
}

#[test]
fn predict_batch_rejects_wrong_lengths() {
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let model = random_model(&mut rng, 3, 1, 4);
    let mut ws = Workspace::new();
    let mut out = vec![0.0; 6];
    assert!(model
        .predict_batch(&[0.0; 6], &[0.0; 1], 2, &mut out, &mut ws)
        .is_err());
    assert!(model
        .predict_batch(&[0.0; 6], &[0.0; 2], 2, &mut out, &mut ws)
        .is_ok());
}

#[test]
fn adam_finds_the_minimum_of_a_quadratic() {
    // f(p) = Σ a_i (p_i − c_i)², minimum at c.
    let c = [3.0f32, -1.5, 0.25];
    let a = [1.0f32, 10.0, 0.1];
    let mut p = vec![0.0f32; 3];
    let mut adam = Adam::new(&[3], 0.05, 0.9, 0.999, 1e-8);
    for _ in 0..3000 {
        let g: Vec<f32> = (0..3).map(|i| 2.0 * a[i] * (p[i] - c[i])).collect();
        adam.step(&mut [&mut p], &[&g]);
    }
    for i in 0..3 {
        assert!((p[i] - c[i]).abs() < 1e-2, "p = {p:?}");
    }
}
