//! `[experiment] refit = "failure"`: the model is refitted at the start and after every
//! MPC episode that failed (with `keep_after_failure`, unless the model mostly
//! succeeded), and kept after every success. Checked on a cart-pole run
//! whose models are trained for one epoch, so that some episodes fail. Isolated LCM: a
//! port of its own, ttl=0 (the suite runs inside scripts/netns-run.sh).

mod common;

use std::path::PathBuf;
use std::time::Duration;

use common::{unique_lcm_url, ChildGuard};

#[test]
fn models_are_refitted_after_failures_only() {
    let (refits, kept) = check_refits(&[], None);
    assert!(
        refits > 0 && kept > 0,
        "both cases seen: {refits} refits after failures, {kept} models kept"
    );
}

/// With `keep_after_failure = 1` (of the smoke config's 3 episodes per iteration): a
/// model that failed stays in use when it succeeded once in its last three episodes.
#[test]
fn a_model_with_a_success_in_its_last_episodes_survives_a_failure() {
    let (refits, _) = check_refits(&["experiment.keep_after_failure=1"], Some(1));
    assert!(refits > 0, "some failures still refit");
}

/// Runs the cart-pole smoke config with one-epoch models and refits after failures,
/// plus `extra` settings; checks that a model was trained before exactly the episodes
/// the rule (`keep` of the last 3) asks for, and that a kept model's iteration has no
/// losses. Returns (refits after the first, models kept after an episode).
fn check_refits(extra: &[&str], keep: Option<usize>) -> (usize, usize) {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let mut cmd = common::mbmpc_run(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/cartpole-smoke.toml"),
        &out,
        &unique_lcm_url(),
    );
    for s in [
        "experiment.refit=failure",
        "experiment.iterations=4",
        "model.epochs=1",
    ]
    .iter()
    .chain(extra)
    {
        cmd.args(["--set", s]);
    }
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    run.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}", run.log_report()));
    let text = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let mpc: Vec<(i32, i32, bool)> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[0] != "0")
        .map(|f| (f[0].parse().unwrap(), f[1].parse().unwrap(), f[7] == "1"))
        .collect();
    assert_eq!(mpc.len(), 4 * 3, "{text}");
    let (mut refits, mut kept, mut kept_after_failure) = (0, 0, 0);
    // The rule by hand: the outcomes of the model in use since it was trained.
    let mut under: Vec<bool> = Vec::new();
    for (k, &(it, e, _)) in mpc.iter().enumerate() {
        let name = if e == 0 {
            format!("model-{it:03}.json")
        } else {
            format!("model-{it:03}-e{e}.json")
        };
        let trained = out.join("models").join(&name).is_file();
        // The first episode has no model before it; every other follows one episode,
        // and refits after it if it failed and the model's last three episodes hold
        // fewer than `keep` successes.
        let expected = k == 0 || {
            let failed = !mpc[k - 1].2;
            let tail = &under[under.len().saturating_sub(3)..];
            let record = tail.iter().filter(|&&s| s).count();
            let keeps = keep.is_some_and(|n| record >= n);
            if failed && keeps {
                kept_after_failure += 1;
            }
            failed && !keeps
        };
        assert_eq!(
            trained, expected,
            "{name}: trained {trained}, expected {expected}\n{text}"
        );
        if expected {
            under.clear();
        }
        under.push(mpc[k].2);
        if k > 0 {
            if expected {
                refits += 1;
            } else {
                kept += 1;
            }
        }
    }
    if keep.is_some() {
        assert!(
            kept_after_failure > 0,
            "a model kept after a failure\n{text}"
        );
    }
    // iterations.csv: an iteration that began with the model kept has no losses.
    let iterations = std::fs::read_to_string(out.join("iterations.csv")).unwrap();
    assert_eq!(iterations.lines().count(), 1 + 4, "{iterations}");
    for line in iterations.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let trained = out
            .join("models")
            .join(format!("model-{:03}.json", f[0].parse::<i32>().unwrap()))
            .is_file();
        assert_eq!(f[10] == "NaN", !trained, "train_loss of {line}");
    }
    (refits, kept)
}
