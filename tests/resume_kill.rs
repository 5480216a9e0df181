//! `mbmpc run --resume`: a run SIGKILLed in the middle of an iteration, then resumed,
//! ends with the same files as an uninterrupted run of the same config and seed
//! (lock-step): dataset.csv byte for byte; iterations.csv and episodes.csv in every
//! column but the measured times (compute_ms_*, train_seconds); models/ equal but for
//! the creation time stamp and the training seconds.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_lcm_url, wait_until, ChildGuard};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

const SETS: [&str; 4] = [
    "experiment.iterations=3",
    "experiment.episodes=4",
    "initial.episodes=15",
    "model.epochs=60",
];

fn run_cmd(out: &Path, url: &str, extra: &[&str]) -> Command {
    let mut cmd = common::mbmpc_run(&repo().join("configs/cartpole-smoke.toml"), out, url);
    for s in SETS.iter().chain(extra) {
        cmd.arg("--set").arg(s);
    }
    cmd
}

fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

/// The CSV's lines with the given (0-based) columns blanked.
fn without(path: &Path, cols: &[usize]) -> Vec<String> {
    lines(path)
        .iter()
        .map(|l| {
            l.split(',')
                .enumerate()
                .map(|(i, f)| if cols.contains(&i) { "*" } else { f })
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect()
}

fn model_without_times(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let meta = v
        .get_mut("meta")
        .and_then(|m| m.as_object_mut())
        .expect("model meta");
    meta.remove("created_utime");
    meta.remove("seconds");
    v
}

#[test]
fn killed_mid_iteration_then_resumed_equals_uninterrupted() {
    let names = killed_then_resumed(&[]);
    assert_eq!(names.len(), 3, "{names:?}");
}

/// The same with the model refitted before every episode: the resumed run retrains the
/// unfinished iteration's per-episode models from the same warm-start chain and windows.
#[test]
fn refit_per_episode_killed_then_resumed_equals_uninterrupted() {
    let names = killed_then_resumed(&["experiment.refit=\"episode\""]);
    // model-<it>.json and model-<it>-e1..e3.json for each of the three iterations.
    assert_eq!(names.len(), 3 * 4, "{names:?}");
    assert!(
        names.contains(&"model-002-e3.json".to_string()),
        "{names:?}"
    );
}

/// The same with refits after failed episodes only: the resumed run takes up the model
/// that was in use when its last kept episode succeeded, and refits where the
/// uninterrupted run did. Models of five epochs, so that both cases occur (here: three
/// failures in iteration 1, then successes, the resume after one).
#[test]
fn refit_after_failures_killed_then_resumed_equals_uninterrupted() {
    let names = killed_then_resumed(&["experiment.refit=\"failure\"", "model.epochs=5"]);
    assert!(
        !names.is_empty() && names.len() < 3 * 4,
        "some models kept, not one per episode: {names:?}"
    );
}

/// The same with a model kept after a failure when it succeeded in 2 of its last 4
/// episodes (`keep_after_failure`): the resumed run replays the rule over the episodes
/// kept to decide whether to refit or take up the model in use. With this seed and
/// 20-epoch models iteration 1 goes success, success, failure, failure under one model,
/// so the resume comes after a failure on which the model was kept.
#[test]
fn keep_after_failure_killed_then_resumed_equals_uninterrupted() {
    let names = killed_then_resumed(&[
        "experiment.refit=\"failure\"",
        "model.epochs=20",
        "experiment.seed=5",
        "experiment.keep_after_failure=2",
    ]);
    assert!(
        !names.is_empty() && names.len() < 3 * 4,
        "some models kept, not one per episode: {names:?}"
    );
}

/// The same with the states sampled inside each period recorded and trained on: the
/// resume cuts substates.csv where it cuts dataset.csv, and the files end equal.
#[test]
fn substate_samples_killed_then_resumed_equals_uninterrupted() {
    let names = killed_then_resumed(&["model.substate_samples=1"]);
    assert_eq!(names.len(), 3, "{names:?}");
}

/// Runs the reference and the killed-then-resumed run with `extra` settings, checks that
/// they wrote the same files, and returns the names in models/.
fn killed_then_resumed(extra: &[&str]) -> Vec<String> {
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("reference");
    let resumed = dir.path().join("resumed");
    let url = unique_lcm_url();

    let mut r = ChildGuard::spawn("reference", run_cmd(&reference, &url, extra)).unwrap();
    r.expect_success(Duration::from_secs(240))
        .unwrap_or_else(|e| panic!("{e}"));

    // The same run, SIGKILLed once an episode of iteration 2 has been reported.
    let mut k = ChildGuard::spawn("killed", run_cmd(&resumed, &url, extra)).unwrap();
    let episodes = resumed.join("episodes.csv");
    let mid = wait_until(Duration::from_secs(240), || {
        lines(&episodes).iter().any(|l| l.starts_with("2,"))
    });
    assert!(mid, "iteration 2 never started\n{}", k.log_report());
    k.kill(); // SIGKILL: no clean-up of any kind in the runner.
    let done_at_kill = lines(&resumed.join("iterations.csv"))
        .len()
        .saturating_sub(1);
    assert!(
        done_at_kill < 3,
        "the run had finished before it was killed"
    );
    // Its children die with it (PR_SET_PDEATHSIG); give the kernel a moment.
    std::thread::sleep(Duration::from_millis(300));
    let eps_at_kill = lines(&episodes).len() - 1;
    assert!(
        eps_at_kill > 15 + 4,
        "killed after iteration 1 ({eps_at_kill} episodes)"
    );

    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg("--resume")
        .arg(&resumed)
        .arg("--no-report")
        .arg("--set")
        .arg(format!("lcm.url=\"{url}\""));
    let mut res = ChildGuard::spawn("resume", cmd).unwrap();
    res.expect_success(Duration::from_secs(240))
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        res.log().contains("resuming") && res.log().contains("after iteration"),
        "{}",
        res.log()
    );

    let da = std::fs::read(reference.join("dataset.csv")).unwrap();
    let db = std::fs::read(resumed.join("dataset.csv")).unwrap();
    assert!(da.len() > 10_000);
    assert!(da == db, "dataset.csv differs from the uninterrupted run's");
    let sa = std::fs::read(reference.join("substates.csv")).ok();
    let sb = std::fs::read(resumed.join("substates.csv")).ok();
    if extra
        .iter()
        .any(|s| s.starts_with("model.substate_samples"))
    {
        assert!(
            sa.as_ref().is_some_and(|a| a.len() > 10_000),
            "no samples recorded"
        );
    }
    assert!(
        sa == sb,
        "substates.csv differs from the uninterrupted run's"
    );
    // iterations.csv: compute_ms_mean, _std, _max (5, 6, 7) and train_seconds (14) are
    // measured times.
    let ia = without(&reference.join("iterations.csv"), &[5, 6, 7, 14]);
    let ib = without(&resumed.join("iterations.csv"), &[5, 6, 7, 14]);
    assert_eq!(ia.len(), 4, "header and three iterations");
    assert_eq!(ia, ib, "iterations.csv");
    // episodes.csv: compute_ms_mean, _max (8, 9).
    let ea = without(&reference.join("episodes.csv"), &[8, 9]);
    let eb = without(&resumed.join("episodes.csv"), &[8, 9]);
    assert_eq!(ea.len(), 1 + 15 + 3 * 4, "each episode once");
    assert_eq!(ea, eb, "episodes.csv");
    let names = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d.join("models"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    let models = names(&resumed);
    assert_eq!(names(&reference), models);
    // host.toml: one session for the uninterrupted run, the start and the resume here.
    let sessions = |d: &Path| {
        let text = std::fs::read_to_string(d.join("host.toml")).unwrap_or_default();
        text.matches("[[session]]").count()
    };
    assert_eq!((sessions(&reference), sessions(&resumed)), (1, 2));
    for f in &models {
        let f = format!("models/{f}");
        assert_eq!(
            model_without_times(&reference.join(&f)),
            model_without_times(&resumed.join(&f)),
            "{f}"
        );
    }
    models
}

/// A run killed during its initial data starts over: the partial initial episodes are
/// dropped, and the result is the uninterrupted run's data set.
#[test]
fn killed_during_initial_data_starts_over() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let url = unique_lcm_url();
    let mut k = ChildGuard::spawn("killed", run_cmd(&out, &url, &[])).unwrap();
    let episodes = out.join("episodes.csv");
    let started = wait_until(Duration::from_secs(120), || lines(&episodes).len() > 3);
    assert!(started, "no initial episode\n{}", k.log_report());
    k.kill();
    let n = lines(&episodes).len() - 1;
    std::thread::sleep(Duration::from_millis(300));
    if n >= 15 {
        // Too fast to catch in the initial data on this machine: nothing to test.
        return;
    }
    let cfg = mbmpc::config::load(&out.join("config.toml"), &[])
        .unwrap()
        .config;
    let point = mbmpc::run::prepare_resume(&out, &cfg).unwrap();
    assert!(!point.initial_done);
    assert_eq!(point.last_iteration, 0);
    assert_eq!(lines(&episodes).len(), 1, "only the header is left");
    assert_eq!(lines(&out.join("dataset.csv")).len(), 1);
}
