//! `plant.external = true`: `mbmpc run` does not start the plant; a process of the
//! user's (a robot's bridge; here `mbmpc sim` started by the test) speaks the step
//! protocol on the run's channels. The run's data is then what a run with its own
//! simulator gives; a missing plant, and a plant that exits in the middle, stop the run
//! with a message that says so, and the run continues with `--resume` once the plant is
//! back. Isolated LCM: a port of each test's own, ttl=0 (the suite runs inside
//! scripts/netns-run.sh).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{alive, children_of, unique_lcm_url, wait_until, ChildGuard};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn config() -> PathBuf {
    repo().join("configs/cartpole-smoke.toml")
}

fn run_cmd(out: &Path, url: &str, iterations: usize, external: bool) -> Command {
    let mut cmd = common::mbmpc_run(&config(), out, url);
    cmd.args(["--set", &format!("experiment.iterations={iterations}")])
        .args(["--set", "experiment.seed=5"]);
    if external {
        cmd.args(["--set", "plant.external=true"]);
    }
    cmd
}

/// `mbmpc sim` on `url`, as the plant of an external-plant run.
fn plant(url: &str) -> ChildGuard {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("sim")
        .arg(config())
        .args(["--set", &format!("lcm.url=\"{url}\"")]);
    ChildGuard::spawn("plant", cmd).expect("spawn mbmpc sim")
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The run's dataset with a simulator of its own, on a port of its own.
fn alone(tmp: &Path, iterations: usize) -> String {
    let dir = tmp.join("alone");
    let mut a =
        ChildGuard::spawn("alone", run_cmd(&dir, &unique_lcm_url(), iterations, false)).unwrap();
    a.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}", a.log_report()));
    read(&dir.join("dataset.csv"))
}

/// Waits for `run` to exit with a failure and returns its log; panics with `why` if it
/// does not within `timeout`.
fn failure_log(run: &mut ChildGuard, timeout: Duration, why: &str) -> String {
    let status = run.wait_timeout(timeout);
    assert!(
        status.is_some_and(|s| !s.success()),
        "{why}: {status:?}\n{}",
        run.log_report()
    );
    run.log()
}

/// Every process in `pids` is gone within 5 s.
fn assert_gone(pids: &[u32]) {
    assert!(
        wait_until(Duration::from_secs(5), || pids.iter().all(|&c| !alive(c))),
        "processes left behind: {pids:?}"
    );
}

#[test]
fn an_external_sim_gives_the_data_of_a_run_with_its_own() {
    let tmp = tempfile::tempdir().unwrap();
    let expected = alone(tmp.path(), 3);

    let url = unique_lcm_url();
    let mut sim = plant(&url);
    let dir = tmp.path().join("external");
    let mut run = ChildGuard::spawn("external", run_cmd(&dir, &url, 3, true)).unwrap();
    run.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}\n{}", run.log_report(), sim.log_report()));
    assert!(
        read(&dir.join("dataset.csv")) == expected,
        "the external plant's data differs from the run's own simulator's"
    );
    assert!(
        !dir.join("logs/sim.log").exists(),
        "the run started a simulator of its own"
    );
    assert!(read(&dir.join("config.toml")).contains("external = true"));
    // The run's shutdown reached the plant: mbmpc sim exits on it.
    let status = sim.wait_timeout(Duration::from_secs(10));
    assert!(
        status.is_some_and(|s| s.success()),
        "the plant did not exit on the run's shutdown: {status:?}\n{}",
        sim.log_report()
    );
}

#[test]
fn without_a_plant_the_run_stops_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let mut cmd = run_cmd(&dir, &unique_lcm_url(), 3, true);
    cmd.args(["--set", "lcm.ready_timeout_s=2"]);
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    let pid = run.id();
    let mut children = Vec::new();
    wait_until(Duration::from_secs(10), || {
        children = children_of(pid);
        children.len() >= 2
    });
    let log = failure_log(&mut run, Duration::from_secs(30), "the run did not fail");
    assert!(
        log.contains("no plant on this run's channels") && log.contains("mbmpc sim"),
        "{log}"
    );
    assert_eq!(
        children.len(),
        2,
        "the run started log and control only: {children:?}"
    );
    assert_gone(&children);
}

#[test]
fn a_plant_that_exits_stops_the_run_and_resume_continues_it() {
    let tmp = tempfile::tempdir().unwrap();
    let expected = alone(tmp.path(), 8);

    let url = unique_lcm_url();
    let sim = plant(&url);
    let dir = tmp.path().join("run");
    let mut run = ChildGuard::spawn("run", run_cmd(&dir, &url, 8, true)).unwrap();
    let pid = run.id();
    assert!(
        wait_until(Duration::from_secs(60), || read_or_empty(
            &dir.join("iterations.csv")
        )
        .lines()
        .count()
            >= 3),
        "the run did not get to its second iteration:\n{}",
        run.log_report()
    );
    let children = children_of(pid);
    // SIGTERM: mbmpc sim says it is exiting, as a bridge that shuts down should.
    // SAFETY: kill(2) on the test's own child.
    unsafe { libc::kill(sim.id() as i32, libc::SIGTERM) };
    let log = failure_log(
        &mut run,
        Duration::from_secs(20),
        "the run went on without its plant",
    );
    assert!(
        log.contains("the external plant") && log.contains("exited") && log.contains("--resume"),
        "{log}"
    );
    assert_gone(&children);

    // The plant back, the run continues after its last whole iteration.
    let mut sim = plant(&url);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg("--resume")
        .arg(&dir)
        .args(["--quiet", "--no-report"]);
    let mut resumed = ChildGuard::spawn("resume", cmd).unwrap();
    resumed
        .expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}\n{}", resumed.log_report(), sim.log_report()));
    assert!(
        read(&dir.join("dataset.csv")) == expected,
        "the resumed run's data differs from the uninterrupted run's"
    );
    assert_eq!(read(&dir.join("iterations.csv")).lines().count(), 1 + 8);
    assert!(sim.wait_timeout(Duration::from_secs(10)).is_some());
}

/// A plant whose states do not have the config's joints stops the run at its first
/// state, with a message that says what the config names and what the plant sent,
/// instead of an episode timeout.
#[test]
fn a_plant_of_another_shape_stops_the_run_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let src = read(&config());
    let three = src.replace(
        "joints = [\"slider\", \"hinge\"]",
        "joints = [\"slider\", \"hinge\", \"wrist\"]",
    );
    assert_ne!(three, src, "the smoke config's joints line");
    // No MJCF: the run does not need one when the plant is external.
    let model_line = src.lines().find(|l| l.starts_with("model = ")).unwrap();
    let cfg = tmp.path().join("three-joints.toml");
    std::fs::write(&cfg, three.replace(model_line, "")).unwrap();
    let url = unique_lcm_url();
    let _sim = plant(&url);
    let dir = tmp.path().join("run");
    let mut cmd = common::mbmpc_run(&cfg, &dir, &url);
    cmd.args(["--set", "plant.external=true"]);
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    let log = failure_log(
        &mut run,
        Duration::from_secs(15),
        "the run did not stop on the plant's shape",
    );
    assert!(
        log.contains("the plant's states do not fit the config")
            && log.contains("state has 2 joints, the task 3")
            && log.contains("wrist"),
        "{log}"
    );
}

/// A "plant" that sends heartbeats but, on STATE, bytes that are no robot_state_t (a
/// plant built from other lcmtypes): the run's episode timeout says so.
#[test]
fn undecodable_states_are_named_in_the_episode_timeout() {
    use mbmpc::lcm::Lcm;
    use mbmpc::msg::process_status_t;
    let tmp = tempfile::tempdir().unwrap();
    let url = unique_lcm_url();
    let dir = tmp.path().join("run");
    let mut cmd = run_cmd(&dir, &url, 3, true);
    cmd.args(["--set", "lcm.episode_timeout_s=3"]);
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    let lcm = Lcm::new(Some(&url)).unwrap();
    let beat = process_status_t {
        utime: 0,
        process: "sim".into(),
        pid: std::process::id() as i32,
        state: process_status_t::STATE_READY,
        message: String::new(),
    };
    let stopped = wait_until(Duration::from_secs(30), || {
        lcm.publish("MBMPC_PROCESS_STATUS", &beat).unwrap();
        lcm.publish_raw("MBMPC_STATE", &[0u8; 40]).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        run.try_wait().is_some()
    });
    assert!(stopped, "the run did not stop:\n{}", run.log_report());
    let log = failure_log(&mut run, Duration::from_secs(1), "the run did not fail");
    assert!(
        log.contains("no episode report within 3 s")
            && log.contains("were not robot_state_t")
            && log.contains("MBMPC_STATE"),
        "{log}"
    );
}

/// lcm-gen's Python types of `lcmtypes/` in `dir`.
fn python_types(dir: &Path) {
    let mut files: Vec<PathBuf> = std::fs::read_dir(repo().join("lcmtypes"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "lcm"))
        .collect();
    files.sort();
    let mut gen = Command::new("lcm-gen");
    gen.arg("--python").arg("--ppath").arg(dir).args(&files);
    let mut g = ChildGuard::spawn("lcm-gen", gen).expect("lcm-gen (scripts/setup.sh)");
    g.expect_success(Duration::from_secs(60))
        .unwrap_or_else(|e| panic!("{e}\n{}", g.log_report()));
}

/// examples/robot_bridge.py, the Python reference bridge with its stand-in cart-pole,
/// is the plant of a whole run: the protocol of docs/robot.md, implemented outside
/// mbmpc from lcm-gen's types, is enough, and the run learns to balance its pole.
#[test]
fn the_python_reference_bridge_is_a_plant() {
    let tmp = tempfile::tempdir().unwrap();
    let types = tmp.path().join("py");
    python_types(&types);
    let url = unique_lcm_url();
    let mut cmd = Command::new("python3");
    cmd.arg(repo().join("examples/robot_bridge.py"))
        .arg("--config")
        .arg(config())
        .arg("--url")
        .arg(&url)
        .env(
            "PYTHONPATH",
            format!(
                "{}:{}",
                repo().join(".deps/python").display(),
                types.display()
            ),
        )
        .env("PYTHONUNBUFFERED", "1");
    let mut bridge = ChildGuard::spawn("bridge", cmd).expect("spawn the Python bridge");
    let dir = tmp.path().join("run");
    let mut run = ChildGuard::spawn("run", run_cmd(&dir, &url, 3, true)).unwrap();
    run.expect_success(Duration::from_secs(120))
        .unwrap_or_else(|e| panic!("{e}\n{}\n{}", run.log_report(), bridge.log_report()));
    let iterations = read(&dir.join("iterations.csv"));
    let last: Vec<&str> = iterations.lines().last().unwrap().split(',').collect();
    assert_eq!(
        (last[0], last[1], last[2]),
        ("3", "3", "3"),
        "every episode of the last iteration balances: {iterations}"
    );
    let episodes = read(&dir.join("episodes.csv"));
    let mut rows = 0;
    for line in episodes.lines().skip(1) {
        let e: Vec<&str> = line.split(',').collect();
        assert_eq!(e[3], e[4], "every step of the episode logged: {line}");
        assert_eq!(&e[10..15], &["0"; 5], "no faults, misses, gaps: {line}");
        rows += e[4].parse::<usize>().unwrap();
    }
    assert_eq!(read(&dir.join("dataset.csv")).lines().count(), 1 + rows);
    let status = bridge.wait_timeout(Duration::from_secs(10));
    assert!(
        status.is_some_and(|s| s.success()),
        "the bridge did not exit on the run's shutdown: {status:?}\n{}",
        bridge.log_report()
    );
}

fn read_or_empty(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

#[test]
fn a_sweep_refuses_an_external_plant() {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_mbmpc"))
        .arg("sweep")
        .arg(config())
        .args(["--seeds", "1", "--set", "plant.external=true", "--out"])
        .arg(tmp.path().join("sweep"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("plant.external"), "{err}");
    assert!(
        !tmp.path().join("sweep").exists(),
        "the sweep wrote its directory"
    );
}
