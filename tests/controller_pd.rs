//! The PD initial policy's exploration noise (thesis 4.4.1, eq. 4.15): white by default,
//! correlated in time with `task.pd.noise_correlation`, the same spread either way, every
//! action within the torque limits; a correlation outside [0, 1) is a config error.

use std::path::PathBuf;

use mbmpc::config::{self, PolicyKind};
use mbmpc::controller::Controller;

/// The PD's noise on joint 0 over `steps` steps at the target and at rest (Kp, Kd act on
/// zero errors, so the action is the noise).
fn noise(correlation: f64, steps: usize) -> Vec<f64> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let sets = vec![
        "task.pd.noise=0.5".to_string(),
        format!("task.pd.noise_correlation={correlation}"),
    ];
    let cfg = config::load(&root.join("configs/insertion-cem.toml"), &sets)
        .expect("config")
        .config;
    let pd = cfg.task.pd.clone().expect("pd");
    let mut x = vec![0.0; cfg.state_dim()];
    x[..7].copy_from_slice(&pd.target);
    let mut c = Controller::new(&cfg).expect("controller");
    c.begin_episode(PolicyKind::Pd, 11);
    (0..steps)
        .map(|_| {
            let a = c.act(&x);
            for (j, u) in a.u.iter().enumerate() {
                assert!(u.is_finite());
                assert!(*u >= cfg.task.action_low[j] && *u <= cfg.task.action_high[j]);
            }
            a.u[0]
        })
        .collect()
}

fn std_and_lag1(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n;
    let cov = v
        .windows(2)
        .map(|w| (w[0] - mean) * (w[1] - mean))
        .sum::<f64>()
        / (n - 1.0);
    (var.sqrt(), cov / var)
}

#[test]
fn pd_noise_is_white_or_correlated_with_the_same_spread() {
    let (sd_white, r_white) = std_and_lag1(&noise(0.0, 4000));
    let (sd_corr, r_corr) = std_and_lag1(&noise(0.9, 4000));
    // Uniform within ±0.5 × 6 N m: standard deviation 3 / √3 = 1.73.
    assert!((sd_white - 1.732).abs() < 0.1, "white sd {sd_white}");
    assert!(r_white.abs() < 0.06, "white lag-1 correlation {r_white}");
    assert!((r_corr - 0.9).abs() < 0.04, "lag-1 correlation {r_corr}");
    assert!(
        (sd_corr / sd_white - 1.0).abs() < 0.2,
        "{sd_corr} vs {sd_white}"
    );
}

#[test]
fn noise_correlation_out_of_range_is_a_config_error() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    for bad in ["1.0", "-0.1"] {
        let err = config::load(
            &root.join("configs/insertion-cem.toml"),
            &[format!("task.pd.noise_correlation={bad}")],
        )
        .err()
        .unwrap_or_else(|| panic!("noise_correlation = {bad} accepted"));
        assert!(
            err.to_string().contains("noise_correlation"),
            "error does not name the key: {err}"
        );
    }
}

/// A bad ensemble size or spread weight names the file and the key.
#[test]
fn bad_ensemble_settings_are_config_errors() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let file = root.join("configs/insertion-cem.toml");
    for (set, key) in [
        ("model.ensemble=0", "model.ensemble"),
        ("model.ensemble=17", "model.ensemble"),
        ("model.ensemble_spread=-1.0", "model.ensemble_spread"),
    ] {
        let err = config::load(&file, &[set.to_string()])
            .err()
            .unwrap_or_else(|| panic!("{set} accepted"));
        let text = err.to_string();
        assert!(
            text.contains(key) && text.contains("insertion-cem.toml"),
            "{set}: {text}"
        );
    }
    let ok = config::load(&file, &["model.ensemble=3".to_string()]).expect("3 members");
    assert_eq!(ok.config.model.ensemble, 3);
}
