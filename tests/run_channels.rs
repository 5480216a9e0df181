//! Two experiments on the same channels (`lcm.url` and `lcm.prefix`): the second run
//! refuses to start, before it writes anything, and leaves the first one's data as it
//! would have been alone; a run that hears a foreign mbmpc process on its channels stops
//! with a message that says so and does not send that process its shutdown. Isolated
//! LCM: a port of each test's own, ttl=0 (the suite runs inside scripts/netns-run.sh).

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

/// A cart-pole run long enough to overlap with the other process of each test.
fn run_cmd(out: &Path, url: &str, iterations: usize) -> Command {
    let mut cmd = common::mbmpc_run(&repo().join("configs/cartpole-smoke.toml"), out, url);
    cmd.args(["--set", &format!("experiment.iterations={iterations}")])
        .args(["--set", "experiment.seed=7"]);
    cmd
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

const IN_USE: &str = "another experiment is on this run's channels";

/// The two tests take turns: the first compares a run's data with the same run alone,
/// and beside the other test's runs (debug builds on a 2-core machine) a lock-step
/// run's logger used to miss a step now and then (`gaps` 1): the command of step k
/// reached it after the state of step k+1. The logger now waits for such a command
/// (`mbmpc::logger::COMMAND_WAIT`); the turns keep this comparison off a loaded machine.
static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn turn() -> std::sync::MutexGuard<'static, ()> {
    TURN.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn second_run_on_the_same_channels_refuses_and_the_first_is_undisturbed() {
    let _turn = turn();
    let tmp = tempfile::tempdir().unwrap();
    let url = unique_lcm_url();

    // The first run's data alone, on a port of its own.
    let alone = tmp.path().join("alone");
    let mut a = ChildGuard::spawn("alone", run_cmd(&alone, &unique_lcm_url(), 40)).unwrap();
    a.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}", a.log_report()));

    let first = tmp.path().join("first");
    let mut a = ChildGuard::spawn("first", run_cmd(&first, &url, 40)).unwrap();
    assert!(
        wait_until(Duration::from_secs(60), || first
            .join("dataset.csv")
            .exists()),
        "the first run did not start:\n{}",
        a.log_report()
    );
    let second = tmp.path().join("second");
    let mut b = ChildGuard::spawn("second", run_cmd(&second, &url, 3)).unwrap();
    let status = b
        .wait_timeout(Duration::from_secs(20))
        .unwrap_or_else(|| panic!("the second run did not stop:\n{}", b.log_report()));
    assert!(!status.success(), "the second run succeeded");
    let log = b.log();
    assert!(log.contains(IN_USE), "second run's error: {log}");
    assert!(
        log.contains("lcm.prefix"),
        "second run's error names no key: {log}"
    );
    assert!(
        !second.exists(),
        "the second run wrote {}",
        second.display()
    );

    a.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}", a.log_report()));
    assert_eq!(
        read(&first.join("dataset.csv")),
        read(&alone.join("dataset.csv")),
        "the first run's data differs from the same run alone"
    );
}

#[test]
fn a_foreign_process_on_the_channels_stops_the_run_without_its_shutdown() {
    let _turn = turn();
    let tmp = tempfile::tempdir().unwrap();
    let url = unique_lcm_url();
    let out = tmp.path().join("run");
    let mut run = ChildGuard::spawn("run", run_cmd(&out, &url, 100)).unwrap();
    assert!(
        wait_until(Duration::from_secs(60), || out.join("dataset.csv").exists()),
        "the run did not start:\n{}",
        run.log_report()
    );
    let children = children_of(run.id());
    assert!(children.len() >= 3, "the run's children: {children:?}");
    // A controller of another experiment, started after the run's check.
    let mut foreign = mbmpc();
    foreign
        .arg("control")
        .arg(out.join("config.toml"))
        .env("LCM_DEFAULT_URL", &url);
    let mut foreign = ChildGuard::spawn("foreign control", foreign).unwrap();
    let status = run
        .wait_timeout(Duration::from_secs(20))
        .unwrap_or_else(|| panic!("the run did not stop:\n{}", run.log_report()));
    assert!(!status.success(), "the run succeeded");
    let log = run.log();
    assert!(
        log.contains(IN_USE) && log.contains("control (pid"),
        "the run's error: {log}"
    );
    // The run sent no shutdown on the shared channels: the other controller is still up.
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        foreign.try_wait().is_none(),
        "the foreign controller exited:\n{}",
        foreign.log_report()
    );
    // It stopped its own children all the same.
    for pid in children {
        assert!(
            wait_until(Duration::from_secs(5), || !alive(pid)),
            "child {pid} of the run outlived it"
        );
    }
}
