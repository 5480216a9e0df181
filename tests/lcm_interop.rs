//! Cross-process interop: every mbmpc message type goes from this Rust process to a
//! Python peer built from `lcm-gen --python` output (over the PyPI `lcm` package in
//! `.deps/python`), and back. The peer checks every field and that re-encoding gives the
//! same bytes; the Rust side checks every field and the bytes against its own encoder.
//! Each test runs on a udpm port of its own with `ttl=0`; the peer is killed on drop and
//! its output printed when a test fails.
//!
//! Also here, ignored: `publish_for_lcm_spy`, which publishes the same messages in a loop
//! for a look at them in scripts/lcm-spy.sh:
//!
//! ```text
//! LCM_DEFAULT_URL='udpm://239.255.76.67:17667?ttl=0' MBMPC_SPY_SECONDS=30 \
//!   cargo test --test lcm_interop publish_for_lcm_spy -- --ignored --nocapture
//! ```

mod common;

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use common::ChildGuard;
use mbmpc::lcm::{Inbox, Lcm, LcmMessage, RawMessage};
use mbmpc::msg;
use serde_json::{json, Value};

/// Every wait on the peer: start-up, messages, exit.
const TIMEOUT: Duration = Duration::from_secs(30);

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// One message of each type, with values that catch swapped fields, sign and width
/// errors, precision loss through JSON, and UTF-8 strings.
struct Samples {
    state: msg::robot_state_t,
    substates: msg::robot_substates_t,
    command: msg::robot_command_t,
    control: msg::episode_control_t,
    report: msg::episode_report_t,
    model: msg::model_update_t,
    process: msg::process_status_t,
}

fn samples() -> Samples {
    Samples {
        state: msg::robot_state_t {
            utime: 1_765_000_000_123_457,
            seq: -9_007_199_254_740_993, // not representable as f64
            iteration: -1,
            episode: 2_147_483_647,
            num_joints: 7,
            joint_position: vec![0.1, -0.2, 0.3, -0.4, 0.5, -0.6, std::f64::consts::PI],
            joint_velocity: vec![1e-300, -1e300, 2.5, -0.0, 6.02214076e23, -7.75, 0.0],
            joint_torque_measured: vec![6.0, -6.0, 5.5, 2.0, -1.0, 1.0, -0.999],
            num_points: 3,
            point_position: vec![[0.11, 0.12, 0.13], [0.21, -0.22, 0.23], [-0.31, 0.32, 0.33]],
            point_velocity: vec![[1.1, 1.2, 1.3], [2.1, 2.2, -2.3], [3.1, -3.2, 3.3]],
            status: msg::robot_state_t::STATUS_FAULT,
            faults: -17,
            deadline_misses: 99,
            command_seq: i64::MIN + 1,
        },
        substates: msg::robot_substates_t {
            utime: 1_765_000_000_050_000,
            seq: 99,
            iteration: 20,
            episode: -4,
            num_samples: 2,
            fraction: vec![0.2, 0.8],
            state_dim: 3,
            state: vec![vec![0.5, -1e-300, 7.0], vec![-0.0, 1e300, -2.25]],
        },
        command: msg::robot_command_t {
            utime: i64::MAX,
            seq: i64::MIN,
            iteration: 12,
            episode: -34,
            num_joints: 4,
            joint_torque: vec![-10.0, 10.0, 0.125, -3.0e-5],
            policy: msg::robot_command_t::POLICY_EXPLORE,
            compute_us: 4_321,
            predicted_cost: 1234.5678,
        },
        control: msg::episode_control_t {
            utime: -1,
            iteration: 5,
            episode: 6,
            action: msg::episode_control_t::ACTION_SHUTDOWN,
            policy: -128,
            seed: 0x7eed_5eed_0123_4567,
            steps: 100,
        },
        report: msg::episode_report_t {
            utime: 42,
            iteration: 3,
            episode: 9,
            steps: 87,
            rows_written: 86,
            state_cost: 0.015625,
            input_cost: 123.456,
            success: true,
            compute_ms_mean: 2.75,
            compute_ms_max: 9.125,
            faults: 1,
            deadline_misses: 2,
            gaps: 3,
            duplicates: 4,
            dropped: 5,
        },
        model: msg::model_update_t {
            utime: 1_765_000_000_000_001,
            iteration: 8,
            model_path: "/tmp/mbmpc ü run/models/iter-0008.model".to_string(),
            content_hash: "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
                .to_string(),
            samples: 5_000_000_000,
            train_loss: 3.25e-4,
            val_loss: 4.5e-4,
            status: msg::model_update_t::STATUS_REJECTED,
            message: String::new(),
        },
        process: msg::process_status_t {
            utime: -1,
            process: "control".to_string(),
            pid: i32::MAX,
            state: msg::process_status_t::STATE_ERROR,
            message: "model file «m.json» rejected: 3 non-finite weights".to_string(),
        },
    }
}

/// The peer's spec: per channel, the lcm-gen type name and every field's value.
fn spec(s: &Samples) -> Value {
    let st = &s.state;
    let ss = &s.substates;
    let c = &s.command;
    let e = &s.control;
    let r = &s.report;
    let m = &s.model;
    let p = &s.process;
    json!([
        {"channel": "INTEROP_STATE", "type": "robot_state_t", "fields": {
            "utime": st.utime, "seq": st.seq, "iteration": st.iteration,
            "episode": st.episode, "num_joints": st.num_joints,
            "joint_position": st.joint_position, "joint_velocity": st.joint_velocity,
            "joint_torque_measured": st.joint_torque_measured,
            "num_points": st.num_points, "point_position": st.point_position,
            "point_velocity": st.point_velocity, "status": st.status,
            "faults": st.faults, "deadline_misses": st.deadline_misses,
            "command_seq": st.command_seq}},
        {"channel": "INTEROP_SUBSTATES", "type": "robot_substates_t", "fields": {
            "utime": ss.utime, "seq": ss.seq, "iteration": ss.iteration,
            "episode": ss.episode, "num_samples": ss.num_samples, "fraction": ss.fraction,
            "state_dim": ss.state_dim, "state": ss.state}},
        {"channel": "INTEROP_COMMAND", "type": "robot_command_t", "fields": {
            "utime": c.utime, "seq": c.seq, "iteration": c.iteration, "episode": c.episode,
            "num_joints": c.num_joints, "joint_torque": c.joint_torque, "policy": c.policy,
            "compute_us": c.compute_us, "predicted_cost": c.predicted_cost}},
        {"channel": "INTEROP_EPISODE", "type": "episode_control_t", "fields": {
            "utime": e.utime, "iteration": e.iteration, "episode": e.episode,
            "action": e.action, "policy": e.policy, "seed": e.seed, "steps": e.steps}},
        {"channel": "INTEROP_EPISODE_REPORT", "type": "episode_report_t", "fields": {
            "utime": r.utime, "iteration": r.iteration, "episode": r.episode,
            "steps": r.steps, "rows_written": r.rows_written, "state_cost": r.state_cost,
            "input_cost": r.input_cost, "success": r.success,
            "compute_ms_mean": r.compute_ms_mean, "compute_ms_max": r.compute_ms_max,
            "faults": r.faults, "deadline_misses": r.deadline_misses, "gaps": r.gaps,
            "duplicates": r.duplicates, "dropped": r.dropped}},
        {"channel": "INTEROP_MODEL", "type": "model_update_t", "fields": {
            "utime": m.utime, "iteration": m.iteration, "model_path": m.model_path,
            "content_hash": m.content_hash, "samples": m.samples,
            "train_loss": m.train_loss, "val_loss": m.val_loss, "status": m.status,
            "message": m.message}},
        {"channel": "INTEROP_PROCESS_STATUS", "type": "process_status_t", "fields": {
            "utime": p.utime, "process": p.process, "pid": p.pid, "state": p.state,
            "message": p.message}},
    ])
}

/// Publishes every sample once, on `prefix` + the spec's channel suffix.
fn publish_all(lcm: &Lcm, s: &Samples, prefix: &str) {
    let ch = |suffix: &str| format!("{prefix}{suffix}");
    let fail = |e: mbmpc::lcm::LcmError| panic!("publish: {e}");
    lcm.publish(&ch("STATE"), &s.state).unwrap_or_else(fail);
    lcm.publish(&ch("SUBSTATES"), &s.substates)
        .unwrap_or_else(fail);
    lcm.publish(&ch("COMMAND"), &s.command).unwrap_or_else(fail);
    lcm.publish(&ch("EPISODE"), &s.control).unwrap_or_else(fail);
    lcm.publish(&ch("EPISODE_REPORT"), &s.report)
        .unwrap_or_else(fail);
    lcm.publish(&ch("MODEL"), &s.model).unwrap_or_else(fail);
    lcm.publish(&ch("PROCESS_STATUS"), &s.process)
        .unwrap_or_else(fail);
}

/// A temp dir with the peer's inputs: lcm-gen's Python types and the spec.
struct PeerFiles {
    dir: tempfile::TempDir,
}

impl PeerFiles {
    fn types(&self) -> PathBuf {
        self.dir.path().join("py")
    }
    fn spec(&self) -> PathBuf {
        self.dir.path().join("spec.json")
    }
}

fn python_path() -> String {
    let deps = root().join(".deps/python");
    match std::env::var("PYTHONPATH") {
        Ok(p) if !p.is_empty() => format!("{}:{p}", deps.display()),
        _ => deps.display().to_string(),
    }
}

/// Runs a helper command to completion (with the timeout), panicking with its output.
fn run_helper(name: &str, cmd: Command) {
    let mut child =
        ChildGuard::spawn(name, cmd).unwrap_or_else(|e| panic!("{name}: {e} (scripts/setup.sh)"));
    if let Err(e) = child.expect_success(TIMEOUT) {
        panic!("{e}");
    }
}

/// Checks the Python side works, generates the Python types and writes the spec.
fn prepare_peer(s: &Samples) -> PeerFiles {
    let dir = tempfile::Builder::new()
        .prefix("mbmpc-interop-")
        .tempdir()
        .expect("temp dir");
    let files = PeerFiles { dir };
    let mut check = Command::new("python3");
    check
        .args(["-c", "import lcm; print('lcm from', lcm.__file__)"])
        .env("PYTHONPATH", python_path());
    run_helper("python-import-lcm", check);

    let mut gen = Command::new("lcm-gen");
    gen.arg("--python").arg("--ppath").arg(files.types());
    let mut lcm_files: Vec<PathBuf> = std::fs::read_dir(root().join("lcmtypes"))
        .expect("lcmtypes/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "lcm"))
        .collect();
    lcm_files.sort();
    assert_eq!(lcm_files.len(), 7, "the seven mbmpc types: {lcm_files:?}");
    gen.args(&lcm_files);
    run_helper("lcm-gen", gen);

    std::fs::write(files.spec(), spec(s).to_string()).expect("write spec");
    files
}

fn peer(mode: &str, url: &str, files: &PeerFiles) -> ChildGuard {
    let mut cmd = Command::new("python3");
    cmd.arg(root().join("tests/interop/peer.py"))
        .arg(mode)
        .arg("--url")
        .arg(url)
        .arg("--types")
        .arg(files.types())
        .arg("--spec")
        .arg(files.spec())
        .arg("--timeout")
        .arg(TIMEOUT.as_secs().to_string())
        .env("PYTHONPATH", python_path())
        .env("PYTHONUNBUFFERED", "1")
        .env_remove("LCM_DEFAULT_URL");
    ChildGuard::spawn(&format!("python-peer-{mode}"), cmd).expect("spawn python peer")
}

fn new_lcm(url: &str) -> Lcm {
    Lcm::new(Some(url)).unwrap_or_else(|e| panic!("LCM on {url}: {e}"))
}

#[test]
fn rust_publishes_python_decodes_every_type() {
    let s = samples();
    let files = prepare_peer(&s);
    let url = common::unique_lcm_url();
    let lcm = new_lcm(&url);
    let mut peer = peer("check", &url, &files);
    if let Err(e) = peer.wait_for_line("READY", TIMEOUT) {
        panic!("{e}");
    }
    // Publish until the peer has seen (and checked) every type and exited.
    let deadline = Instant::now() + TIMEOUT;
    let status = loop {
        publish_all(&lcm, &s, "INTEROP_");
        if let Some(status) = peer.wait_timeout(Duration::from_millis(50)) {
            break Some(status);
        }
        if Instant::now() >= deadline {
            break None;
        }
    };
    let log = peer.log();
    assert!(
        status.is_some_and(|st| st.success()),
        "python peer did not accept our messages ({status:?})\n{}",
        peer.log_report()
    );
    for ty in [
        "robot_state_t",
        "robot_substates_t",
        "robot_command_t",
        "episode_control_t",
        "episode_report_t",
        "model_update_t",
        "process_status_t",
    ] {
        assert!(
            log.lines().any(|l| l.starts_with(&format!("OK {ty} "))),
            "no OK for {ty}\n{}",
            peer.log_report()
        );
    }
}

/// Waits for one message on `inbox`, failing with the peer's log on timeout.
fn expect_one<T>(lcm: &mut Lcm, inbox: &Inbox<T>, peer: &mut ChildGuard) -> T {
    let deadline = Instant::now() + TIMEOUT;
    loop {
        match lcm.wait_for(inbox, Duration::from_millis(100)) {
            Ok(Some(m)) => return m,
            Ok(None) => {}
            Err(e) => panic!("handling on {}: {e}", inbox.channel()),
        }
        if let Some(st) = peer.try_wait() {
            panic!(
                "python peer exited ({st}) before {} arrived\n{}",
                inbox.channel(),
                peer.log_report()
            );
        }
        assert!(
            Instant::now() < deadline,
            "nothing on {} within {TIMEOUT:?} (dropped: {}, last error: {:?})\n{}",
            inbox.channel(),
            inbox.dropped(),
            inbox.last_decode_error(),
            peer.log_report()
        );
    }
}

#[test]
fn python_publishes_rust_decodes_every_type() {
    let s = samples();
    let files = prepare_peer(&s);
    let url = common::unique_lcm_url();
    let mut lcm = new_lcm(&url);
    let state = lcm
        .subscribe::<msg::robot_state_t>("INTEROP_STATE")
        .expect("subscribe");
    let substates = lcm
        .subscribe::<msg::robot_substates_t>("INTEROP_SUBSTATES")
        .expect("subscribe");
    let command = lcm
        .subscribe::<msg::robot_command_t>("INTEROP_COMMAND")
        .expect("subscribe");
    let control = lcm
        .subscribe::<msg::episode_control_t>("INTEROP_EPISODE")
        .expect("subscribe");
    let report = lcm
        .subscribe::<msg::episode_report_t>("INTEROP_EPISODE_REPORT")
        .expect("subscribe");
    let model = lcm
        .subscribe::<msg::model_update_t>("INTEROP_MODEL")
        .expect("subscribe");
    let process = lcm
        .subscribe::<msg::process_status_t>("INTEROP_PROCESS_STATUS")
        .expect("subscribe");
    let raw: Inbox<RawMessage> = lcm
        .subscribe_raw_pattern("INTEROP_.*", 0)
        .expect("subscribe raw");
    let mut peer = peer("publish", &url, &files);

    let got_state = expect_one(&mut lcm, &state, &mut peer);
    let got_substates = expect_one(&mut lcm, &substates, &mut peer);
    let got_command = expect_one(&mut lcm, &command, &mut peer);
    let got_control = expect_one(&mut lcm, &control, &mut peer);
    let got_report = expect_one(&mut lcm, &report, &mut peer);
    let got_model = expect_one(&mut lcm, &model, &mut peer);
    let got_process = expect_one(&mut lcm, &process, &mut peer);
    peer.kill();
    let report_peer = peer.log_report();
    assert_eq!(got_state, s.state, "robot_state_t\n{report_peer}");
    assert_eq!(
        got_substates, s.substates,
        "robot_substates_t\n{report_peer}"
    );
    assert_eq!(got_command, s.command, "robot_command_t\n{report_peer}");
    assert_eq!(got_control, s.control, "episode_control_t\n{report_peer}");
    assert_eq!(got_report, s.report, "episode_report_t\n{report_peer}");
    assert_eq!(got_model, s.model, "model_update_t\n{report_peer}");
    assert_eq!(got_process, s.process, "process_status_t\n{report_peer}");
    for (name, dropped) in [
        ("robot_state_t", state.dropped()),
        ("robot_substates_t", substates.dropped()),
        ("robot_command_t", command.dropped()),
        ("episode_control_t", control.dropped()),
        ("episode_report_t", report.dropped()),
        ("model_update_t", model.dropped()),
        ("process_status_t", process.dropped()),
    ] {
        assert_eq!(dropped, 0, "{name}: undecodable messages\n{report_peer}");
    }

    // Byte for byte: lcm-gen's Python encoder and ours agree.
    lcm.drain().expect("drain");
    let mut bytes: HashMap<String, Vec<u8>> = HashMap::new();
    while let Some(m) = raw.pop() {
        bytes.entry(m.channel).or_insert(m.data);
    }
    let ours: [(&str, Vec<u8>); 7] = [
        ("INTEROP_STATE", s.state.encode().expect("encode")),
        ("INTEROP_SUBSTATES", s.substates.encode().expect("encode")),
        ("INTEROP_COMMAND", s.command.encode().expect("encode")),
        ("INTEROP_EPISODE", s.control.encode().expect("encode")),
        ("INTEROP_EPISODE_REPORT", s.report.encode().expect("encode")),
        ("INTEROP_MODEL", s.model.encode().expect("encode")),
        (
            "INTEROP_PROCESS_STATUS",
            s.process.encode().expect("encode"),
        ),
    ];
    for (channel, want) in ours {
        assert_eq!(
            bytes.get(channel),
            Some(&want),
            "{channel}: python's bytes differ from ours\n{report_peer}"
        );
    }
}

/// Not a test: publishes the samples at 20 Hz for `MBMPC_SPY_SECONDS` (default 30) on
/// `LCM_DEFAULT_URL` (which must have `ttl=0`) under `MBMPC_`-prefixed channels, for a
/// look in scripts/lcm-spy.sh. Moves the state along so that plots show something.
#[test]
#[ignore = "manual: publishes for lcm-spy"]
fn publish_for_lcm_spy() {
    let url = std::env::var("LCM_DEFAULT_URL").unwrap_or_else(|_| common::unique_lcm_url());
    assert!(url.contains("ttl=0"), "{url}: use ttl=0");
    let seconds: u64 = std::env::var("MBMPC_SPY_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let lcm = new_lcm(&url);
    println!("publishing on {url} for {seconds} s");
    let mut s = samples();
    let deadline = Instant::now() + Duration::from_secs(seconds);
    let mut k: i64 = 0;
    while Instant::now() < deadline {
        s.state.seq = k;
        s.state.utime = k * 50_000;
        s.state.joint_position[0] = (k as f64 * 0.1).sin();
        s.command.seq = k;
        publish_all(&lcm, &s, "MBMPC_");
        k += 1;
        std::thread::sleep(Duration::from_millis(50));
    }
}
