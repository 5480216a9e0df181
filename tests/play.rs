//! `mbmpc play`: episodes of MPC over a finished run's model, without exploration or
//! learning, in a directory of their own; the run itself is left as it was. Isolated
//! LCM: a port of each test's own, ttl=0 (the suite runs inside scripts/netns-run.sh).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_lcm_url, ChildGuard};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn play(run: &Path, out: &Path, extra: &[&str]) -> ChildGuard {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("play")
        .arg(run)
        .arg("--out")
        .arg(out)
        .arg("-q")
        .args(["--set", &format!("lcm.url=\"{}\"", unique_lcm_url())])
        .args(extra);
    ChildGuard::spawn("play", cmd).unwrap()
}

#[test]
fn play_runs_the_newest_model_without_exploration_and_leaves_the_run_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let mut r = ChildGuard::spawn(
        "run",
        common::mbmpc_run(
            &repo().join("configs/cartpole-smoke.toml"),
            &run,
            &unique_lcm_url(),
        ),
    )
    .unwrap();
    r.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}", r.log_report()));
    let before = read(&run.join("dataset.csv"));

    let out = tmp.path().join("played");
    let mut p = play(&run, &out, &["-n", "4"]);
    p.expect_success(Duration::from_secs(60))
        .unwrap_or_else(|e| panic!("{e}\n{}", p.log_report()));
    let log = p.log();
    assert!(
        log.contains("play: 4/4 successes with") && log.contains("model-003.json"),
        "the smoke run's last model balances every episode: {log}"
    );
    let summary = read(&out.join("play.toml"));
    for want in [
        "episodes = 4",
        "successes = 4",
        "epsilon = 0.0",
        "iteration = 4",
    ] {
        assert!(summary.contains(want), "{want} in play.toml:\n{summary}");
    }
    let episodes = read(&out.join("episodes.csv"));
    let rows: Vec<Vec<&str>> = episodes
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 4, "{episodes}");
    for (e, row) in rows.iter().enumerate() {
        assert_eq!(
            (row[0], row[1], row[2]),
            ("4", e.to_string().as_str(), "mpc"),
            "{episodes}"
        );
    }
    let played: usize = rows.iter().map(|r| r[4].parse::<usize>().unwrap()).sum();
    assert_eq!(read(&out.join("dataset.csv")).lines().count(), 1 + played);
    assert!(read(&out.join("config.toml")).contains("epsilon = 0.0"));
    // The run itself is as it was: no rows added, no model trained.
    assert_eq!(read(&run.join("dataset.csv")), before);
    assert!(!run.join("models/model-004.json").exists());

    // An explicit model, and exploration kept (the smoke config has none: set some).
    let out2 = tmp.path().join("played2");
    let model = run.join("models/model-001.json");
    let mut p = play(
        &run,
        &out2,
        &[
            "-n",
            "1",
            "--explore",
            "--set",
            "experiment.epsilon=0.3",
            "--model",
            model.to_str().unwrap(),
        ],
    );
    p.expect_success(Duration::from_secs(60))
        .unwrap_or_else(|e| panic!("{e}\n{}", p.log_report()));
    let summary = read(&out2.join("play.toml"));
    assert!(
        summary.contains("model-001.json") && summary.contains("iteration = 2"),
        "{summary}"
    );
    assert!(summary.contains("epsilon = 0.3"), "{summary}");

    // The same --out again is refused; so is a directory without models.
    let mut p = play(&run, &out, &["-n", "1"]);
    let status = p.wait_timeout(Duration::from_secs(30));
    assert!(status.is_some_and(|s| !s.success()));
    assert!(
        p.log().contains("already holds played episodes"),
        "{}",
        p.log()
    );
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(empty.join("models")).unwrap();
    std::fs::copy(run.join("config.toml"), empty.join("config.toml")).unwrap();
    let mut p = play(&empty, &tmp.path().join("p3"), &[]);
    let status = p.wait_timeout(Duration::from_secs(30));
    assert!(status.is_some_and(|s| !s.success()));
    assert!(p.log().contains("no model yet"), "{}", p.log());
}
