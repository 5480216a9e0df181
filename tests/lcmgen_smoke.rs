//! Smoke test of the generated project types: the fingerprints lcm-gen 1.3.1 computes
//! and the bytes its Python encoder writes for one robot_state_t.

use mbmpc::lcm::LcmMessage;
use mbmpc::msg;

#[test]
fn project_fingerprints_match_lcm_gen() {
    // From `lcm-gen --python` 1.3.1: `_get_hash_recursive([])`.
    assert_eq!(msg::episode_control_t::fingerprint(), 0x2aa70b0a37a7aa8f);
    assert_eq!(msg::episode_report_t::fingerprint(), 0x67f569d82a8a5aae);
    assert_eq!(msg::model_update_t::fingerprint(), 0xa73d970a97c9c325);
    assert_eq!(msg::process_status_t::fingerprint(), 0x98064f671d969a99);
    assert_eq!(msg::robot_command_t::fingerprint(), 0x62ca51713ed7e4ca);
    assert_eq!(msg::robot_state_t::fingerprint(), 0xeca9e2babea1173b);
    for (name, fp) in [
        (
            msg::episode_control_t::TYPE_NAME,
            msg::episode_control_t::fingerprint(),
        ),
        (
            msg::episode_report_t::TYPE_NAME,
            msg::episode_report_t::fingerprint(),
        ),
        (
            msg::model_update_t::TYPE_NAME,
            msg::model_update_t::fingerprint(),
        ),
        (
            msg::robot_command_t::TYPE_NAME,
            msg::robot_command_t::fingerprint(),
        ),
        (
            msg::robot_state_t::TYPE_NAME,
            msg::robot_state_t::fingerprint(),
        ),
    ] {
        println!("{name}: {fp:#018x}");
    }
}

#[test]
fn robot_state_bytes_match_lcm_gen_python() {
    let m = msg::robot_state_t {
        utime: 7,
        num_joints: 2,
        joint_position: vec![1.0, 2.0],
        joint_velocity: vec![3.0, 4.0],
        joint_torque_measured: vec![5.0, 6.0],
        num_points: 1,
        point_position: vec![[1.0, 2.0, 3.0]],
        point_velocity: vec![[4.0, 5.0, 6.0]],
        status: msg::robot_state_t::STATUS_DONE,
        ..Default::default()
    };
    // python3: lcm-gen --python output, same values, `.encode().hex()`.
    let want = "eca9e2babea1173b000000000000000700000000000000000000000000000000000000023ff000000000000040000000000000004008000000000000401000000000000040140000000000004018000000000000000000013ff0000000000000400000000000000040080000000000004010000000000000401400000000000040180000000000000100000000000000000000000000000000";
    let got: String = m
        .encode()
        .expect("encode")
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(got, want);
    let back = msg::robot_state_t::decode(&m.encode().expect("encode")).expect("decode");
    assert_eq!(back, m);
}
