//! `mbmpc run --record`: DIR/traffic.lcmlog is a standard LCM event log: every event
//! decodes as the type of its channel, the counts match the run, and Debian's
//! `lcm-logplayer` replays it onto another LCM URL where every message arrives and
//! decodes.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_lcm_url, wait_until, ChildGuard};
use mbmpc::lcm::transport::Lcm;
use mbmpc::lcm::LcmMessage;
use mbmpc::msg::{
    episode_control_t, episode_report_t, model_update_t, process_status_t, robot_command_t,
    robot_state_t,
};
use mbmpc::record::read_log;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Decodes `data` as the type of `channel` (prefix `MBMPC_`); the error names both.
fn decode(channel: &str, data: &[u8]) -> Result<&'static str, String> {
    let name = channel
        .strip_prefix("MBMPC_")
        .ok_or_else(|| format!("channel {channel} outside the run's prefix"))?;
    let r = match name {
        "STATE" => robot_state_t::decode(data).map(|_| ()),
        "COMMAND" => robot_command_t::decode(data).map(|_| ()),
        "EPISODE" => episode_control_t::decode(data).map(|_| ()),
        "EPISODE_REPORT" => episode_report_t::decode(data).map(|_| ()),
        "MODEL" | "MODEL_STATUS" => model_update_t::decode(data).map(|_| ()),
        "PROCESS_STATUS" => process_status_t::decode(data).map(|_| ()),
        other => return Err(format!("unknown channel {other}")),
    };
    r.map(|()| match name {
        "STATE" => "STATE",
        "COMMAND" => "COMMAND",
        "EPISODE" => "EPISODE",
        "EPISODE_REPORT" => "EPISODE_REPORT",
        "MODEL" => "MODEL",
        "MODEL_STATUS" => "MODEL_STATUS",
        _ => "PROCESS_STATUS",
    })
    .map_err(|e| format!("{channel}: {e:?}"))
}

fn count(events: &[(String, Vec<u8>)], name: &str) -> usize {
    events
        .iter()
        .filter(|(c, _)| c == &format!("MBMPC_{name}"))
        .count()
}

fn csv_rows(path: &Path) -> usize {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .count()
        .saturating_sub(1)
}

#[test]
fn recorded_traffic_decodes_and_replays() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let url = unique_lcm_url();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg(repo().join("configs/cartpole-smoke.toml"))
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .arg("--no-report")
        .arg("--record");
    for s in [
        format!("lcm.url=\"{url}\""),
        "experiment.iterations=1".into(),
        "experiment.episodes=2".into(),
        "initial.episodes=5".into(),
        "model.epochs=20".into(),
    ] {
        cmd.arg("--set").arg(s);
    }
    let mut run = ChildGuard::spawn("run", cmd).unwrap();
    run.expect_success(Duration::from_secs(180))
        .unwrap_or_else(|e| panic!("{e}"));

    let log = out.join("traffic.lcmlog");
    let (events, truncated) = read_log(&log).unwrap();
    assert!(!truncated, "the log ends with a whole event");
    assert!(events.len() > 500, "{} events", events.len());
    for (k, e) in events.iter().enumerate() {
        assert_eq!(e.number, k as i64, "event numbers count from 0");
        if let Err(why) = decode(&e.channel, &e.data) {
            panic!("event {k}: {why}");
        }
    }
    assert!(events.windows(2).all(|w| w[0].utime <= w[1].utime));
    let pairs: Vec<(String, Vec<u8>)> = events
        .iter()
        .map(|e| (e.channel.clone(), e.data.clone()))
        .collect();
    // One report per episode; a RESET per episode (+ the final SHUTDOWN); states at
    // least one per dataset row.
    let episodes = csv_rows(&out.join("episodes.csv"));
    assert_eq!(episodes, 7);
    assert_eq!(count(&pairs, "EPISODE_REPORT"), episodes);
    assert!(count(&pairs, "EPISODE") >= episodes);
    assert!(count(&pairs, "STATE") >= csv_rows(&out.join("dataset.csv")));
    assert!(count(&pairs, "COMMAND") >= csv_rows(&out.join("dataset.csv")));
    assert!(count(&pairs, "MODEL") >= 1);
    assert!(count(&pairs, "MODEL_STATUS") >= 1);
    assert!(count(&pairs, "PROCESS_STATUS") >= 3);

    // Replay with Debian's lcm-logplayer onto another URL and listen.
    let player = Path::new("/usr/bin/lcm-logplayer");
    assert!(
        player.exists(),
        "lcm-logplayer (Debian liblcm-bin) is needed"
    );
    let replay_url = unique_lcm_url();
    let mut lcm = Lcm::new(Some(&replay_url)).unwrap();
    let inbox = lcm.subscribe_raw_pattern(".*", 100_000).unwrap();
    let mut cmd = Command::new(player);
    cmd.arg("--speed=4")
        .arg(format!("--lcm-url={replay_url}"))
        .arg(&log);
    let mut play = ChildGuard::spawn("lcm-logplayer", cmd).unwrap();
    let mut got: Vec<(String, Vec<u8>)> = Vec::new();
    let all = wait_until(Duration::from_secs(120), || {
        let _ = lcm.handle_timeout(Duration::from_millis(5));
        let _ = lcm.drain();
        while let Some(m) = inbox.pop() {
            got.push((m.channel, m.data));
        }
        got.len() >= events.len()
    });
    play.kill();
    assert!(
        all,
        "replayed {} of {} events\n{}",
        got.len(),
        events.len(),
        play.log_report()
    );
    assert_eq!(got.len(), events.len());
    for (k, (c, d)) in got.iter().enumerate() {
        if let Err(why) = decode(c, d) {
            panic!("replayed message {k}: {why}");
        }
    }
    assert_eq!(
        got, pairs,
        "the replay carries the recorded messages in order"
    );
}
