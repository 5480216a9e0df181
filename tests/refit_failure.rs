//! `[experiment] refit = "failure"`: the model is refitted at the start and after every
//! MPC episode that failed, and kept after every success. Checked on a cart-pole run
//! whose models are trained for one epoch, so that some episodes fail. Isolated LCM: a
//! port of its own, ttl=0 (the suite runs inside scripts/netns-run.sh).

mod common;

use std::path::PathBuf;
use std::time::Duration;

use common::{unique_lcm_url, ChildGuard};

#[test]
fn models_are_refitted_after_failures_only() {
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
    ] {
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
    let (mut refits, mut kept) = (0, 0);
    for (k, &(it, e, _)) in mpc.iter().enumerate() {
        let name = if e == 0 {
            format!("model-{it:03}.json")
        } else {
            format!("model-{it:03}-e{e}.json")
        };
        let trained = out.join("models").join(&name).is_file();
        // The first episode has no model before it; every other follows one episode.
        let expected = k == 0 || !mpc[k - 1].2;
        assert_eq!(
            trained, expected,
            "{name}: trained {trained}, the episode before it failed {expected}\n{text}"
        );
        if k > 0 {
            if expected {
                refits += 1;
            } else {
                kept += 1;
            }
        }
    }
    assert!(
        refits > 0 && kept > 0,
        "both cases seen: {refits} refits after failures, {kept} models kept\n{text}"
    );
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
}
