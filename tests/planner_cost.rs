//! Costs as data: parsing, validation, the thesis' cart-pole cost (eq. 4.10) and the
//! gradient against finite differences (including the log term of eq. 4.16).

use mbmpc::cost::{Cost, CostConfig, CostError};

const CARTPOLE: &str = r#"
[[terms]]
kind = "state_quadratic"
indices = [0, 1]
weights = [1.0, 1e6]

[[terms]]
kind = "action_quadratic"
weight = 0.1
"#;

#[test]
fn cartpole_cost_is_eq_4_10() {
    let cfg: CostConfig = toml::from_str(CARTPOLE).expect("parse");
    let cost = Cost::new(&cfg, 4, 1).expect("valid");
    let x = [0.3f32, 0.01, 5.0, -7.0];
    let u = [2.0f32];
    let expected = 0.3f32 * 0.3 + 1e6 * 0.01 * 0.01 + 0.1 * 4.0;
    assert!((cost.stage(&x, &u) - expected).abs() < 1e-3);
    let mut out = [0.0f32; 2];
    cost.stage_batch(&[x, [0.0; 4]].concat(), &[2.0, 0.0], 2, &mut out);
    assert!((out[0] - expected).abs() < 1e-3);
    assert_eq!(out[1], 0.0);
}

#[test]
fn invalid_configs_are_rejected() {
    let cfg: CostConfig = toml::from_str(CARTPOLE).expect("parse");
    assert!(matches!(
        Cost::new(&cfg, 1, 1),
        Err(CostError::Index { index: 1, .. })
    ));
    let bad: CostConfig =
        toml::from_str("[[terms]]\nkind = \"state_quadratic\"\nindices = [0, 1]\ntarget = [1.0]\n")
            .expect("parse");
    let err = Cost::new(&bad, 4, 1).expect_err("length");
    assert!(
        err.to_string().contains("target has 1 values, expected 2"),
        "{err}"
    );
    let bad: CostConfig =
        toml::from_str("[[terms]]\nkind = \"action_quadratic\"\nweights = [1.0, 2.0]\n")
            .expect("parse");
    assert!(Cost::new(&bad, 4, 1).is_err());
    let bad: CostConfig = toml::from_str(
        "[[terms]]\nkind = \"log_distance\"\nindices = [0]\ntarget = [0.0]\nalpha = 0.0\n",
    )
    .expect("parse");
    assert!(Cost::new(&bad, 4, 1).is_err());
    // Unknown kinds and unknown keys fail at parse time.
    assert!(toml::from_str::<CostConfig>("[[terms]]\nkind = \"cubic\"\n").is_err());
    assert!(
        toml::from_str::<CostConfig>("[[terms]]\nkind = \"action_quadratic\"\nweigth = 1.0\n")
            .is_err()
    );
}

#[test]
fn gradient_matches_finite_differences() {
    // Insertion-like: quadratic on p and q with targets, velocity penalty, log term.
    let cfg: CostConfig = toml::from_str(
        r#"
[[terms]]
kind = "state_quadratic"
indices = [0, 1, 2]
target = [0.1, -0.2, 0.3]
[[terms]]
kind = "state_quadratic"
indices = [3, 4]
weight = 0.02
[[terms]]
kind = "action_quadratic"
weights = [0.05, 0.001]
[[terms]]
kind = "log_distance"
indices = [0, 1, 2]
target = [0.1, -0.2, 0.3]
weight = 1.0
alpha = 1e-2
"#,
    )
    .expect("parse");
    let (s, m) = (5, 2);
    let cost = Cost::new(&cfg, s, m).expect("valid");
    let xs = [0.3f32, 0.1, -0.2, 1.0, -2.0, 0.12, -0.15, 0.31, 0.0, 0.5];
    let us = [1.5f32, -3.0, 0.2, 0.7];
    let n = 2;
    let (mut gx, mut gu) = (vec![0.0; n * s], vec![0.0; n * m]);
    cost.grad_batch(&xs, &us, n, &mut gx, &mut gu);
    let eps = 1e-3f32;
    let total = |xs: &[f32], us: &[f32]| -> f64 {
        let mut out = vec![0.0f32; n];
        cost.stage_batch(xs, us, n, &mut out);
        out.iter().map(|&c| f64::from(c)).sum()
    };
    let check = |a: f32, num: f64| {
        assert!(
            (f64::from(a) - num).abs() < 1e-2 * num.abs().max(1.0),
            "analytic {a} numeric {num}"
        )
    };
    for i in 0..xs.len() {
        let (mut p, mut q) = (xs.to_vec(), xs.to_vec());
        p[i] += eps;
        q[i] -= eps;
        check(
            gx[i],
            (total(&p, &us) - total(&q, &us)) / (2.0 * f64::from(eps)),
        );
    }
    for i in 0..us.len() {
        let (mut p, mut q) = (us.to_vec(), us.to_vec());
        p[i] += eps;
        q[i] -= eps;
        check(
            gu[i],
            (total(&xs, &p) - total(&xs, &q)) / (2.0 * f64::from(eps)),
        );
    }
    // The log term makes the cost negative near the target.
    let at_target = [0.1f32, -0.2, 0.3, 0.0, 0.0];
    assert!(cost.stage(&at_target, &[0.0, 0.0]) < 0.0);
}

/// The thesis' insertion cost (eq. 4.16) on a 23-dimensional state and 7 torques.
fn insertion() -> CostConfig {
    CostConfig::insertion(
        &[
            0.4001, 0.0, 0.0218, 0.4001, 0.0, 0.0718, 0.4001, 0.0, 0.1218,
        ],
        &[-0.4418, 2.3409, 2.2246, 1.0392, -2.5351, 1.5942, 0.0],
        0.001,
    )
}

/// c(x, u) straight from the config's terms, in f64.
fn reference(cfg: &CostConfig, x: &[f32], u: &[f32]) -> f64 {
    use mbmpc::cost::CostTerm;
    let mut c = 0.0f64;
    for term in &cfg.terms {
        match term {
            CostTerm::StateQuadratic {
                indices,
                target,
                weight,
                weights,
            } => {
                for (k, &i) in indices.iter().enumerate() {
                    let t = target.as_ref().map_or(0.0, |t| f64::from(t[k]));
                    let w = weights.as_ref().map_or(1.0, |w| f64::from(w[k]));
                    let d = f64::from(x[i]) - t;
                    c += f64::from(*weight) * w * d * d;
                }
            }
            CostTerm::ActionQuadratic { weight, weights } => {
                for (j, &uj) in u.iter().enumerate() {
                    let w = weights.as_ref().map_or(1.0, |w| f64::from(w[j]));
                    c += f64::from(*weight) * w * f64::from(uj) * f64::from(uj);
                }
            }
            CostTerm::LogDistance {
                indices,
                target,
                weight,
                alpha,
            } => {
                let d2: f64 = indices
                    .iter()
                    .zip(target)
                    .map(|(&i, &t)| (f64::from(x[i]) - f64::from(t)).powi(2))
                    .sum();
                c += f64::from(*weight) * (d2 + f64::from(*alpha)).ln();
            }
        }
    }
    c
}

/// A random cost on s state and m action dimensions: quadratic terms on random indices
/// (some shared with the log terms, at the same or a different target), an action term
/// and one or two log terms.
fn random_cost(rng: &mut rand_pcg::Pcg64Mcg, s: usize, m: usize) -> CostConfig {
    use mbmpc::cost::CostTerm;
    use rand::Rng;
    fn pick(rng: &mut rand_pcg::Pcg64Mcg, s: usize, k: usize) -> Vec<usize> {
        let mut all: Vec<usize> = (0..s).collect();
        for i in 0..k {
            let j = rng.gen_range(i..s);
            all.swap(i, j);
        }
        all.truncate(k);
        all
    }
    let mut terms = Vec::new();
    let p = {
        let k = 1 + rng.gen_range(0..s.min(9));
        pick(rng, s, k)
    };
    let p_target: Vec<f32> = p.iter().map(|_| rng.gen_range(-1.0..1.0)).collect();
    terms.push(CostTerm::StateQuadratic {
        indices: p.clone(),
        target: Some(p_target.clone()),
        weight: rng.gen_range(0.1..2.0),
        weights: Some(p.iter().map(|_| rng.gen_range(0.0..3.0)).collect()),
    });
    let q = {
        let k = 1 + rng.gen_range(0..s);
        pick(rng, s, k)
    };
    let q: Vec<usize> = q.into_iter().filter(|i| !p.contains(i)).collect();
    terms.push(CostTerm::StateQuadratic {
        indices: q.clone(),
        target: None,
        weight: rng.gen_range(0.001..1.0),
        weights: None,
    });
    terms.push(CostTerm::ActionQuadratic {
        weight: rng.gen_range(0.0001..0.1),
        weights: Some((0..m).map(|_| rng.gen_range(0.0..2.0)).collect()),
    });
    terms.push(CostTerm::LogDistance {
        indices: p,
        target: p_target,
        weight: rng.gen_range(0.5..2.0),
        alpha: rng.gen_range(1e-5..1e-2),
    });
    if rng.gen_bool(0.5) {
        let l = {
            let k = 1 + rng.gen_range(0..s.min(4));
            pick(rng, s, k)
        };
        terms.push(CostTerm::LogDistance {
            target: l.iter().map(|_| rng.gen_range(-1.0..1.0)).collect(),
            indices: l,
            weight: rng.gen_range(0.1..1.0),
            alpha: 1e-3,
        });
    }
    CostConfig { terms }
}

/// The batch (rows in vector lanes, full blocks and the rest) agrees with the row-by-row
/// cost and with the config's terms for row counts around the block size.
#[test]
fn stage_batch_matches_scalar_for_any_row_count() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
    let insertion = insertion();
    let mut cases = vec![(insertion, 23, 7)];
    for _ in 0..12 {
        let (s, m) = (rng.gen_range(1..40), rng.gen_range(1..9));
        cases.push((random_cost(&mut rng, s, m), s, m));
    }
    for (cfg, s, m) in &cases {
        let (s, m) = (*s, *m);
        let cost = Cost::new(cfg, s, m).expect("valid");
        for n in [1usize, 15, 16, 17, 48, 50] {
            let xs: Vec<f32> = (0..n * s).map(|_| rng.gen_range(-2.0..2.0)).collect();
            let us: Vec<f32> = (0..n * m).map(|_| rng.gen_range(-50.0..50.0)).collect();
            let mut out = vec![f32::NAN; n + 3];
            cost.stage_batch(&xs, &us, n, &mut out);
            for r in 0..n {
                let (x, u) = (&xs[r * s..(r + 1) * s], &us[r * m..(r + 1) * m]);
                let one = cost.stage(x, u);
                let want = reference(cfg, x, u);
                let tol = 1e-5 * (want.abs() + 1.0) + 1e-4;
                assert!(
                    (f64::from(out[r]) - want).abs() < tol && (f64::from(one) - want).abs() < tol,
                    "s {s} m {m} n {n} row {r}: batch {} scalar {one} reference {want}",
                    out[r]
                );
            }
            assert!(out[n..].iter().all(|v| v.is_nan()), "wrote past n rows");
        }
    }
}

/// A non-finite value in a column the cost reads spoils that row only (as in the scalar
/// cost), one in a column it does not read spoils nothing, and a row at the log term's
/// target (distance 0) is finite.
#[test]
fn stage_batch_non_finite_rows_stay_in_their_row() {
    let cfg = insertion();
    let (s, m, n) = (30usize, 7usize, 48usize);
    let cost = Cost::new(&cfg, s, m).expect("valid");
    let mut xs: Vec<f32> = (0..n * s)
        .map(|i| ((i * 37 % 101) as f32) * 0.02 - 1.0)
        .collect();
    let us: Vec<f32> = (0..n * m).map(|i| ((i * 13 % 29) as f32) - 14.0).collect();
    xs[3 * s + 15] = f32::NAN;
    xs[20 * s + 16] = f32::INFINITY;
    xs[21 * s + 25] = f32::NAN; // column 25 is read by no term
    xs[33 * s + 2] = f32::NEG_INFINITY;
    let p = [
        0.4001f32, 0.0, 0.0218, 0.4001, 0.0, 0.0718, 0.4001, 0.0, 0.1218,
    ];
    xs[40 * s + 14..40 * s + 23].copy_from_slice(&p);
    let mut out = vec![0.0f32; n];
    cost.stage_batch(&xs, &us, n, &mut out);
    for r in 0..n {
        let one = cost.stage(&xs[r * s..(r + 1) * s], &us[r * m..(r + 1) * m]);
        match r {
            3 => assert!(out[r].is_nan(), "row 3: {}", out[r]),
            20 | 33 => assert_eq!(out[r], f32::INFINITY, "row {r}"),
            _ => {
                assert!(out[r].is_finite(), "row {r}: {}", out[r]);
                assert!(
                    (out[r] - one).abs() <= 1e-5 * one.abs().max(1.0),
                    "row {r}: batch {} scalar {one}",
                    out[r]
                );
            }
        }
    }
}
