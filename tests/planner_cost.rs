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
