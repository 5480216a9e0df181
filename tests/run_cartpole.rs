//! `mbmpc run` on the cart-pole task as real child processes over isolated LCM (a port of
//! each test's own, ttl=0; the suite runs inside scripts/netns-run.sh): learning happens,
//! runs are deterministic, children never outlive the runner, a crashed child stops the
//! run with its name, bad configs name the file and key.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{alive, children_of, unique_lcm_url, wait_until, ChildGuard};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn mbmpc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mbmpc"))
}

/// `mbmpc run CONFIG --out DIR --quiet` with the test's own LCM URL and extra overrides.
fn run_cmd(config: &str, out: &Path, sets: &[&str]) -> Command {
    let mut cmd = mbmpc();
    cmd.arg("run")
        .arg(repo().join("configs").join(config))
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .arg("--set")
        .arg(format!("lcm.url=\"{}\"", unique_lcm_url()));
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    cmd
}

fn read_csv(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

fn run_to_end(config: &str, out: &Path, sets: &[&str], timeout: Duration) {
    let mut child = ChildGuard::spawn("run", run_cmd(config, out, sets)).expect("spawn mbmpc run");
    if let Err(e) = child.expect_success(timeout) {
        panic!("mbmpc run {config} failed: {e}\n{}", child.log_report());
    }
}

/// A shortened run of each optimizer balances the pole in its last iteration.
fn learns(config: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    run_to_end(
        config,
        &out,
        &[
            "experiment.iterations=3",
            "experiment.episodes=3",
            "initial.episodes=30",
        ],
        Duration::from_secs(240),
    );
    let iters = read_csv(&out.join("iterations.csv"));
    assert_eq!(iters.len(), 3, "three iterations in iterations.csv");
    let last = iters.last().unwrap();
    assert_eq!(last[1], "3", "episodes in the last iteration");
    assert_eq!(
        last[2], "3",
        "every episode of the last iteration balances: {last:?}"
    );
    let state_cost: f64 = last[3].parse().unwrap();
    assert!(state_cost <= 1e-3, "state cost {state_cost} > 1e-3");
    // Every episode's rows are in the data set, each once.
    let episodes = read_csv(&out.join("episodes.csv"));
    assert_eq!(episodes.len(), 30 + 3 * 3);
    let rows: usize = episodes
        .iter()
        .map(|e| e[4].parse::<usize>().unwrap())
        .sum();
    let data = read_csv(&out.join("dataset.csv"));
    assert_eq!(
        data.len(),
        rows,
        "dataset rows = rows reported by the logger"
    );
    for e in &episodes {
        assert_eq!(
            &e[12..15],
            &["0", "0", "0"],
            "no gaps, duplicates or drops: {e:?}"
        );
    }
    for it in 1..=3 {
        assert!(out.join(format!("models/model-{it:03}.json")).exists());
    }
    assert!(out.join("config.toml").exists());
    for log in ["sim", "log", "control", "train"] {
        assert!(
            out.join(format!("logs/{log}.log")).exists(),
            "logs/{log}.log"
        );
    }
}

#[test]
fn shooting_learns_to_balance() {
    learns("cartpole-shooting.toml");
}

#[test]
fn cem_learns_to_balance() {
    learns("cartpole-cem.toml");
}

#[test]
fn gradient_learns_to_balance() {
    learns("cartpole-gradient.toml");
}

/// The same config and seed in lock-step mode give a byte-identical dataset.csv.
#[test]
fn same_seed_same_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let sets = [
        "experiment.iterations=2",
        "experiment.episodes=2",
        "initial.episodes=10",
    ];
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let c = dir.path().join("c");
    run_to_end("cartpole-cem.toml", &a, &sets, Duration::from_secs(120));
    run_to_end("cartpole-cem.toml", &b, &sets, Duration::from_secs(120));
    let mut other = sets.to_vec();
    other.push("experiment.seed=2");
    run_to_end("cartpole-cem.toml", &c, &other, Duration::from_secs(120));
    let da = std::fs::read(a.join("dataset.csv")).unwrap();
    let db = std::fs::read(b.join("dataset.csv")).unwrap();
    let dc = std::fs::read(c.join("dataset.csv")).unwrap();
    assert!(da.len() > 10_000);
    assert!(
        da == db,
        "two runs with the same seed wrote different data sets"
    );
    assert!(da != dc, "another seed wrote the same data set");
    let ma = std::fs::read(a.join("models/model-002.json")).unwrap();
    let mb = std::fs::read(b.join("models/model-002.json")).unwrap();
    // Model files differ only in their creation time stamp.
    let strip = |m: &[u8]| -> String {
        String::from_utf8_lossy(m)
            .lines()
            .filter(|l| !l.contains("created_utime") && !l.contains("seconds"))
            .collect()
    };
    assert_eq!(strip(&ma), strip(&mb));
}

/// One iteration of two CEM episodes after three initial ones, with more `--set`s: the
/// temporary folder and the run directory in it.
fn short_run(more: &[&str]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut sets = vec![
        "experiment.iterations=1",
        "experiment.episodes=2",
        "initial.episodes=3",
    ];
    sets.extend_from_slice(more);
    run_to_end("cartpole-cem.toml", &out, &sets, Duration::from_secs(120));
    (dir, out)
}

/// `[model] substate_samples`: the plant's samples inside every period reach
/// substates.csv, one per transition under its keys, and each refit trains on them too;
/// more samples than a period has substeps stop the run, naming the key.
#[test]
fn samples_inside_the_periods_are_recorded_and_trained_on() {
    let (dir, out) = short_run(&["model.substate_samples=1"]);
    let rows = read_csv(&out.join("dataset.csv"));
    let subs = read_csv(&out.join("substates.csv"));
    assert!(rows.len() > 100, "{} rows", rows.len());
    assert_eq!(subs.len(), rows.len(), "one sample per transition");
    for (r, s) in rows.iter().zip(&subs) {
        assert_eq!(r[..3], s[..3], "the same iteration, episode and step");
        assert_eq!(s[3], "0.5", "cart-pole's period has two substeps");
        assert_eq!(s.len(), 4 + 4);
    }
    let logs = std::fs::read_dir(out.join("logs")).unwrap();
    let text: String = logs
        .filter_map(|e| std::fs::read_to_string(e.unwrap().path()).ok())
        .collect();
    assert!(
        text.contains("rows from the states sampled inside the periods"),
        "no refit used the samples:\n{text}"
    );

    let bad = dir.path().join("bad");
    let cmd = run_cmd(
        "cartpole-cem.toml",
        &bad,
        &["experiment.iterations=1", "model.substate_samples=2"],
    );
    let mut run = ChildGuard::spawn("run", cmd).expect("spawn mbmpc run");
    let status = run.wait_timeout(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| !s.success()),
        "the run must stop with an error"
    );
    let log = run.log();
    assert!(
        log.contains("sim") && log.contains("model.substate_samples"),
        "{log}"
    );
}

/// `[model] distance_features`: a run trains its models with the derived input and its
/// controller plans over them (the run completes; every model file carries the feature
/// and takes s + 1 + m inputs); with `feature_members = 1` of an ensemble of two, member
/// 1 is trained without it.
#[test]
fn distance_features_reach_the_models() {
    let feature = "model.distance_features=[{indices=[1],target=[0.0]}]";
    for (more, plain_member) in [
        (vec![feature], false),
        (
            vec![feature, "model.ensemble=2", "model.feature_members=1"],
            true,
        ),
    ] {
        let (_dir, out) = short_run(&more);
        let models: Vec<PathBuf> = std::fs::read_dir(out.join("models"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "json"))
            .collect();
        let mut counts = [0usize; 2];
        for path in &models {
            let model = mbmpc::model::load(path).unwrap_or_else(|e| panic!("{e}"));
            let member = path.to_string_lossy().contains(".m1.");
            let f = model.features.len();
            assert_eq!(f, usize::from(!member), "{}", path.display());
            assert_eq!(model.mlp.input_dim(), 4 + f + 1, "{}", path.display());
            counts[usize::from(member)] += 1;
        }
        assert!(counts[0] > 0, "{more:?}: no model files");
        assert_eq!(counts[1] > 0, plain_member, "{more:?}: {counts:?}");
        let episodes = read_csv(&out.join("episodes.csv"));
        let mpc = episodes.iter().filter(|r| r[2] == "mpc").count();
        assert_eq!(mpc, 2, "{more:?}: {episodes:?}");
    }
}

/// Starts a long run and waits until its three children are up and an episode ran.
fn long_run(out: &Path) -> (ChildGuard, Vec<u32>) {
    let mut cmd = run_cmd(
        "cartpole-shooting.toml",
        out,
        &["experiment.iterations=1000", "initial.episodes=100000"],
    );
    cmd.arg("--set").arg("lcm.command_timeout_ms=100000");
    let run = ChildGuard::spawn("run", cmd).expect("spawn mbmpc run");
    let pid = run.id();
    let mut kids = Vec::new();
    let up = wait_until(Duration::from_secs(60), || {
        kids = children_of(pid);
        kids.len() >= 3 && out.join("episodes.csv").exists()
    });
    assert!(up, "children did not start: {kids:?}\n{}", run.log_report());
    (run, kids)
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: sending a signal to a pid this test started.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

#[test]
fn no_orphans_after_sigint() {
    let dir = tempfile::tempdir().unwrap();
    let (mut run, kids) = long_run(&dir.path().join("run"));
    signal(run.id(), libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(20));
    assert!(status.is_some(), "runner did not exit after SIGINT");
    assert!(
        !status.unwrap().success(),
        "an interrupted run reports failure"
    );
    assert!(
        wait_until(Duration::from_secs(10), || kids.iter().all(|&k| !alive(k))),
        "children outlived the runner: {kids:?}"
    );
    assert!(run.log().contains("interrupted"), "{}", run.log_report());
}

#[test]
fn no_orphans_after_sigkill() {
    let dir = tempfile::tempdir().unwrap();
    let (mut run, kids) = long_run(&dir.path().join("run"));
    signal(run.id(), libc::SIGKILL);
    assert!(run.wait_timeout(Duration::from_secs(10)).is_some());
    assert!(
        wait_until(Duration::from_secs(10), || kids.iter().all(|&k| !alive(k))),
        "children outlived a SIGKILLed runner: {kids:?}"
    );
}

#[test]
fn crashed_child_stops_the_run_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (mut run, kids) = long_run(&out);
    let cmdline =
        |pid: u32| std::fs::read_to_string(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    let control = kids
        .iter()
        .copied()
        .find(|&k| cmdline(k).split('\0').nth(1) == Some("control"))
        .unwrap_or_else(|| panic!("no control child among {kids:?}"));
    signal(control, libc::SIGKILL);
    let status = run.wait_timeout(Duration::from_secs(30));
    assert!(
        status.is_some_and(|s| !s.success()),
        "the run must stop with an error"
    );
    let log = run.log();
    assert!(log.contains("control exited unexpectedly"), "{log}");
    assert!(
        log.contains("control.log"),
        "the message names the child's log: {log}"
    );
    assert!(
        wait_until(Duration::from_secs(10), || kids.iter().all(|&k| !alive(k))),
        "children outlived the runner: {kids:?}"
    );
}

#[test]
fn config_errors_name_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let src = std::fs::read_to_string(repo().join("configs/cartpole-cem.toml")).unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        src.replace("[experiment]", "[experiment]\nepisodez = 3"),
    )
    .unwrap();
    let out = mbmpc()
        .args(["run"])
        .arg(&bad)
        .arg("--out")
        .arg(dir.path().join("r"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("bad.toml") && err.contains("episodez"),
        "{err}"
    );

    let out = mbmpc()
        .arg("run")
        .arg(repo().join("configs/cartpole-cem.toml"))
        .args(["--set", "planner.sampels=3", "--out"])
        .arg(dir.path().join("r2"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("cartpole-cem.toml") && err.contains("sampels"),
        "{err}"
    );

    let out = mbmpc()
        .arg("run")
        .arg(repo().join("configs/cartpole-cem.toml"))
        .args(["--set", "lcm.url=\"udpm://239.255.76.67?ttl=0\"", "--out"])
        .arg(dir.path().join("r3"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("lcm.url"), "{err}");

    let out = mbmpc()
        .arg("run")
        .arg(dir.path().join("missing.toml"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("missing.toml"),
        "{err}"
    );
    assert!(!dir.path().join("r").exists() || !dir.path().join("r/dataset.csv").exists());
}

/// The CI smoke config runs as it is and balances in its last iteration.
#[test]
fn smoke_config_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    run_to_end("cartpole-smoke.toml", &out, &[], Duration::from_secs(120));
    let iters = read_csv(&out.join("iterations.csv"));
    assert_eq!(iters.len(), 3);
    assert_eq!(iters[2][2], "3", "{:?}", iters[2]);
}
