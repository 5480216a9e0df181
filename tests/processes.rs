//! The processes one by one, as real children over a port of each test's own: the
//! simulator in real-time mode (late commands are not applied and are counted), the
//! controller refusing a bad model, and the runner noticing a hung child.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{unique_lcm_url, wait_until, ChildGuard};
use mbmpc::lcm::transport::Lcm;
use mbmpc::msg::{
    episode_control_t, episode_report_t, model_update_t, process_status_t, robot_state_t,
};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn config() -> PathBuf {
    repo().join("configs/cartpole-shooting.toml")
}

/// `mbmpc run` of the test config into `out`, quiet, on a port of its own, with overrides.
fn run_cmd(out: &Path, sets: &[String]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg(config())
        .arg("--out")
        .arg(out)
        .arg("--quiet");
    cmd.arg("--set")
        .arg(format!("lcm.url=\"{}\"", unique_lcm_url()));
    for s in sets {
        cmd.arg("--set").arg(s);
    }
    cmd
}

fn role(role: &str, url: &str, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg(role).arg(config()).env("LCM_DEFAULT_URL", url);
    cmd.args(extra);
    cmd
}

/// Waits until every named role has reported ready on PROCESS_STATUS.
fn wait_ready(lcm: &mut Lcm, inbox: &mbmpc::lcm::Inbox<process_status_t>, roles: &[&str]) {
    let mut seen: Vec<String> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while roles.iter().any(|r| !seen.iter().any(|s| s == r)) {
        assert!(
            Instant::now() < deadline,
            "not ready: {roles:?}, seen {seen:?}"
        );
        lcm.handle_timeout(Duration::from_millis(50)).unwrap();
        while let Some(s) = inbox.pop() {
            seen.push(s.process);
        }
    }
}

/// Real-time mode with no controller: the plant keeps time, applies zero torque, and
/// every step counts as a fault; the logger writes the zero-torque transitions.
/// A plant and a logger in real-time mode, with no controller, on a URL of their own:
/// the LCM handle, the report inbox and the two processes (killed on drop).
struct PlantAndLog {
    lcm: Lcm,
    reports: mbmpc::lcm::Inbox<episode_report_t>,
    _sim: ChildGuard,
    _log: ChildGuard,
}

fn plant_and_log(dir: &Path, extra: &[&str]) -> PlantAndLog {
    let url = unique_lcm_url();
    let mut rt = vec![
        "--set",
        "lcm.mode=realtime",
        "--set",
        "lcm.command_timeout_ms=30",
    ];
    rt.extend_from_slice(extra);
    let mut lcm = Lcm::new(Some(&url)).unwrap();
    let status = lcm
        .subscribe::<process_status_t>("MBMPC_PROCESS_STATUS")
        .unwrap();
    let reports = lcm
        .subscribe::<episode_report_t>("MBMPC_EPISODE_REPORT")
        .unwrap();
    let sim = ChildGuard::spawn("sim", role("sim", &url, &rt)).unwrap();
    let mut log_args = rt.clone();
    let out = dir.display().to_string();
    log_args.extend(["--out", out.as_str()]);
    let log = ChildGuard::spawn("log", role("log", &url, &log_args)).unwrap();
    wait_ready(&mut lcm, &status, &["sim", "log"]);
    PlantAndLog {
        lcm,
        reports,
        _sim: sim,
        _log: log,
    }
}

impl PlantAndLog {
    /// Starts episode `episode` of iteration 1 (PD policy, seed 5) with `steps` steps and
    /// returns its report.
    fn episode(&mut self, episode: i32, steps: i32) -> episode_report_t {
        let reset = episode_control_t {
            iteration: 1,
            episode,
            action: episode_control_t::ACTION_RESET,
            policy: 2,
            seed: 5,
            steps,
            ..Default::default()
        };
        self.lcm.publish("MBMPC_EPISODE", &reset).unwrap();
        self.next_report()
    }

    fn next_report(&mut self) -> episode_report_t {
        self.lcm
            .wait_for(&self.reports, Duration::from_secs(20))
            .unwrap()
            .expect("an episode report")
    }
}

#[test]
fn realtime_plant_without_controller_counts_faults() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = plant_and_log(dir.path(), &[]);
    let steps = 25;
    let started = Instant::now();
    let report = p.episode(0, steps);
    let elapsed = started.elapsed().as_secs_f64();
    // 25 steps at 50 Hz take 0.5 s of wall clock.
    assert!(elapsed >= 0.45, "real time: {elapsed} s for {steps} steps");
    assert_eq!(report.steps, steps);
    assert_eq!(
        report.faults, steps,
        "every step without a command is a fault"
    );
    assert_eq!(
        report.rows_written, steps,
        "zero-torque transitions are logged"
    );
    assert_eq!(report.gaps, 0);
    let rows = mbmpc::dataset::read_rows(&dir.path().join("dataset.csv"), 4, 1).unwrap();
    assert_eq!(rows.len(), steps as usize);
    assert!(
        rows.iter().all(|r| r.u == vec![0.0]),
        "no command: zero torque"
    );
}

/// The plant publishes an episode's last state again every `resend_ms` until the next
/// episode control, and the logger answers each repeat with the episode's report again:
/// a lost last state or report cannot stall the run.
#[test]
fn the_last_state_and_its_report_come_again_until_the_next_episode() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = plant_and_log(dir.path(), &["--set", "lcm.resend_ms=50"]);
    let states = p.lcm.subscribe::<robot_state_t>("MBMPC_STATE").unwrap();
    let first = p.episode(0, 5);
    let again = p.next_report();
    assert_eq!(again, first);
    p.lcm.drain().unwrap();
    let mut done = 0;
    while let Some(st) = states.pop() {
        if st.status == robot_state_t::STATUS_DONE {
            assert_eq!((st.iteration, st.episode, st.seq), (1, 0, 5));
            done += 1;
        }
    }
    assert!(done >= 2, "the last state {done} times");
    let rows = mbmpc::dataset::read_rows(&dir.path().join("dataset.csv"), 4, 1).unwrap();
    assert_eq!(rows.len(), 5, "the repeats wrote nothing");
    // The next episode control ends the repeats: past the reports still queued, the
    // next one is the new episode's.
    let r = p.episode(1, 5);
    let mut key = (r.iteration, r.episode);
    let deadline = Instant::now() + Duration::from_secs(20);
    while key == (1, 0) && Instant::now() < deadline {
        let r = p.next_report();
        key = (r.iteration, r.episode);
    }
    assert_eq!(key, (1, 1));
}

/// A whole shortened run in real-time mode: the controller keeps up at 50 Hz.
#[test]
fn realtime_run_completes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let cmd = run_cmd(
        &out,
        &[
            "lcm.mode=realtime".into(),
            "lcm.command_timeout_ms=100".into(),
            "initial.episodes=4".into(),
            "initial.steps=25".into(),
            "experiment.iterations=1".into(),
            "experiment.episodes=1".into(),
            "task.steps=50".into(),
        ],
    );
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    if let Err(e) = run.expect_success(Duration::from_secs(60)) {
        panic!("{e}\n{}", run.log_report());
    }
    let text = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let last = text.lines().last().unwrap().to_string();
    let fields: Vec<&str> = last.split(',').collect();
    assert_eq!(fields[2], "mpc");
    // Columns: ... faults (10), deadline_misses (11), gaps (12).
    let faults: i32 = fields[10].parse().unwrap();
    assert!(faults <= 2, "the controller kept up: {last}");
    assert_eq!(fields[12], "0", "no gaps: {last}");
}

/// A real-time run whose commands are always too old to apply (a timeout of 1 ms, the
/// command arriving after the plant's tick) completes, every step at zero torque, and
/// says so for each episode on stderr, --quiet or not, beside episodes.csv's counts.
#[test]
fn realtime_faults_are_reported_as_they_happen() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let cmd = run_cmd(
        &out,
        &[
            "lcm.mode=realtime".into(),
            "lcm.command_timeout_ms=1".into(),
            "initial.episodes=3".into(),
            "initial.steps=10".into(),
            "experiment.iterations=1".into(),
            "experiment.episodes=1".into(),
            "task.steps=10".into(),
        ],
    );
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    if let Err(e) = run.expect_success(Duration::from_secs(60)) {
        panic!("{e}\n{}", run.log_report());
    }
    let log = run.log();
    let text = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let faults: i32 = f[10].parse().unwrap();
        assert!(faults > 0, "no command applied in time: {line}");
        let warning = format!(
            "warning: iteration {} episode {}: commands not applied (late, stale or \
             malformed: zero torque instead): {faults}",
            f[0], f[1]
        );
        assert!(log.contains(&warning), "{warning}\n{log}");
    }
}

/// The controller refuses a model file that does not fit the task, keeps running and
/// says why on MODEL_STATUS.
#[test]
fn controller_rejects_a_bad_model() {
    let url = unique_lcm_url();
    let dir = tempfile::tempdir().unwrap();
    let mut lcm = Lcm::new(Some(&url)).unwrap();
    let status = lcm
        .subscribe::<process_status_t>("MBMPC_PROCESS_STATUS")
        .unwrap();
    let replies = lcm
        .subscribe::<model_update_t>("MBMPC_MODEL_STATUS")
        .unwrap();
    let _control = ChildGuard::spawn("control", role("control", &url, &[])).unwrap();
    wait_ready(&mut lcm, &status, &["control"]);

    let ask = |lcm: &mut Lcm, path: &Path| -> model_update_t {
        let msg = model_update_t {
            iteration: 1,
            model_path: path.display().to_string(),
            status: model_update_t::STATUS_NEW,
            ..Default::default()
        };
        lcm.publish("MBMPC_MODEL", &msg).unwrap();
        lcm.wait_for(&replies, Duration::from_secs(20))
            .unwrap()
            .expect("a model status")
    };
    let missing = dir.path().join("missing.json");
    let r = ask(&mut lcm, &missing);
    assert_eq!(r.status, model_update_t::STATUS_REJECTED);
    assert!(r.message.contains("missing.json"), "{}", r.message);

    let garbage = dir.path().join("garbage.json");
    std::fs::write(&garbage, "{\"format\": \"not a model\"}").unwrap();
    let r = ask(&mut lcm, &garbage);
    assert_eq!(r.status, model_update_t::STATUS_REJECTED);
    assert!(!r.message.is_empty());

    // A model of another task's shape (3 states instead of 4).
    let mut t = mbmpc::model::Transitions::new(3, 1);
    for i in 0..50 {
        let v = i as f32 * 0.01;
        t.push(&[v, -v, 0.5], &[v], &[v, -v, 0.5 + v], 1).unwrap();
    }
    let cfg = mbmpc::model::TrainConfig {
        epochs: 2,
        ..Default::default()
    };
    let (model, report) = mbmpc::model::train(&t, &cfg, 1).unwrap();
    let wrong = dir.path().join("wrong-shape.json");
    let meta = mbmpc::model::ModelMeta::new(&report, 1, 1, &cfg);
    mbmpc::model::save(&wrong, &model, &meta).unwrap();
    let r = ask(&mut lcm, &wrong);
    assert_eq!(r.status, model_update_t::STATUS_REJECTED);
    assert!(
        r.message.contains('3') && r.message.contains('4'),
        "names the shapes: {}",
        r.message
    );
}

/// A child that stops answering (SIGSTOP) is reported as hung, by name.
#[test]
fn runner_reports_a_hung_child() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let cmd = run_cmd(
        &out,
        &[
            "initial.episodes=100000".into(),
            "lcm.command_timeout_ms=600000".into(),
            "lcm.episode_timeout_s=600".into(),
        ],
    );
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    let pid = run.id();
    let mut log_pid = None;
    assert!(
        wait_until(Duration::from_secs(60), || {
            let kids = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
                .unwrap_or_default();
            log_pid = kids
                .split_whitespace()
                .filter_map(|k| k.parse::<i32>().ok())
                .find(|k| {
                    std::fs::read_to_string(format!("/proc/{k}/cmdline"))
                        .unwrap_or_default()
                        .split('\0')
                        .nth(1)
                        == Some("log")
                });
            log_pid.is_some() && out.join("episodes.csv").exists()
        }),
        "the run did not start\n{}",
        run.log_report()
    );
    let log_pid = log_pid.unwrap();
    // SAFETY: stopping a process this test started (the runner kills it at the end).
    unsafe {
        libc::kill(log_pid, libc::SIGSTOP);
    }
    let status = run.wait_timeout(Duration::from_secs(40));
    assert!(
        status.is_some_and(|s| !s.success()),
        "the runner must stop with an error\n{}",
        run.log_report()
    );
    let text = run.log();
    assert!(text.contains("log is hung"), "{text}");
    assert!(
        wait_until(Duration::from_secs(10), || !Path::new(&format!(
            "/proc/{log_pid}"
        ))
        .exists()
            || std::fs::read_to_string(format!("/proc/{log_pid}/stat"))
                .is_ok_and(|s| s.contains(") Z"))),
        "the hung child was killed"
    );
}

/// The runner starts its children (`train` anew every iteration) from its own executable,
/// so replacing the file during a run, as `cargo build` does, does not break the run.
#[test]
fn run_survives_its_executable_being_replaced() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let exe = tmp.path().join("mbmpc");
    std::fs::copy(env!("CARGO_BIN_EXE_mbmpc"), &exe).expect("copy the binary");
    let out = tmp.path().join("run");
    let mut copy = Command::new(&exe);
    copy.args(run_cmd(&out, &["experiment.iterations=3".into()]).get_args());
    let mut run = ChildGuard::spawn("mbmpc-run", copy).expect("spawn the copy");
    // Once the first model exists the children are up; then the file goes away and
    // something that is not mbmpc takes its place.
    let first_model = out.join("models/model-001.json");
    assert!(
        wait_until(Duration::from_secs(60), || first_model.exists()),
        "no first model within 60 s: {}",
        run.log_report()
    );
    std::fs::remove_file(&exe).expect("remove the binary");
    std::fs::write(&exe, "#!/bin/sh\nexit 3\n").expect("replace the binary");
    if let Err(e) = run.expect_success(Duration::from_secs(120)) {
        panic!("{e}");
    }
    let iterations = std::fs::read_to_string(out.join("iterations.csv")).expect("iterations");
    assert_eq!(iterations.lines().count(), 4, "{iterations}");
}
