//! lcm-gen 1.3.1 itself is the oracle: its `--python` output (run here, in a temp dir)
//! gives the fingerprint and the bytes of every type in `lcmtypes/` and
//! `tests/lcmtypes/`; the generated Rust must match byte for byte, and Python must
//! decode the Rust bytes back to the same values.

mod lcmgen_support;

use lcmgen_support::*;
use mbmpc::lcm::LcmMessage;
use mbmpc::msg;
use rand::SeedableRng;
use serde_json::{json, Value};
use std::collections::HashMap;

/// Types whose lcm-gen 1.3.1 Python decoder is itself broken (their encoder works, so
/// they are still checked in the other direction): for hexdim_t `'>0x4h'` reads 0
/// bytes; uses_enum_t's `__init__` calls `mode_t()` without the value it requires.
const PYTHON_CANNOT_DECODE: &[&str] = &["lcmtest.hexdim_t", "lcmtest.uses_enum_t"];

const CASES_PER_TYPE: u64 = 6;

/// Hand-built values of the project types, fixed field by field in Rust.
fn project_values() -> Vec<(&'static str, Vec<u8>, String)> {
    let state = msg::robot_state_t {
        utime: 1_234_567,
        seq: 42,
        iteration: -1,
        episode: 3,
        num_joints: 2,
        joint_position: vec![0.5, -1.25],
        joint_velocity: vec![1e-9, 3.0],
        joint_torque_measured: vec![-0.0, 7.5],
        num_points: 3,
        point_position: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]],
        point_velocity: vec![[0.1, 0.2, 0.3], [0.4, 0.5, 0.6], [0.7, 0.8, 0.9]],
        status: msg::robot_state_t::STATUS_FAULT,
        faults: 2,
        deadline_misses: 1,
        command_seq: 6,
    };
    let subs = msg::robot_substates_t {
        utime: 1_250_000,
        seq: 43,
        iteration: 2,
        episode: -1,
        num_samples: 2,
        fraction: vec![0.25, 0.75],
        state_dim: 3,
        state: vec![vec![1.5, -2.0, 1e-12], vec![0.0, 4.25, -8.0]],
    };
    let cmd = msg::robot_command_t {
        utime: 99,
        seq: 42,
        iteration: 5,
        episode: 6,
        num_joints: 3,
        joint_torque: vec![1.0, -2.0, 0.25],
        policy: msg::robot_command_t::POLICY_MPC,
        compute_us: 1500,
        predicted_cost: 12.5,
    };
    let ctl = msg::episode_control_t {
        utime: 1,
        iteration: 2,
        episode: 3,
        action: msg::episode_control_t::ACTION_SHUTDOWN,
        policy: msg::robot_command_t::POLICY_EXPLORE,
        seed: -77,
        steps: 200,
    };
    let rep = msg::episode_report_t {
        utime: 10,
        iteration: 1,
        episode: 2,
        steps: 200,
        rows_written: 200,
        state_cost: 3.5,
        input_cost: 0.125,
        success: true,
        compute_ms_mean: 1.5,
        compute_ms_max: 4.0,
        faults: 0,
        deadline_misses: 1,
        gaps: 2,
        duplicates: 3,
        dropped: 4,
    };
    let upd = msg::model_update_t {
        utime: 5,
        iteration: 7,
        model_path: "/tmp/run/model_7.json".into(),
        content_hash: "ab12".repeat(16),
        samples: 12345,
        train_loss: 0.01,
        val_loss: 0.02,
        status: msg::model_update_t::STATUS_REJECTED,
        message: "shape mismatch: état ✓".into(),
    };
    let proc_status = msg::process_status_t {
        utime: 9,
        process: "sim".into(),
        pid: 4242,
        state: msg::process_status_t::STATE_READY,
        message: String::new(),
    };
    vec![
        (
            msg::process_status_t::TYPE_NAME,
            proc_status.encode().expect("encode"),
            format!("{proc_status:?}"),
        ),
        (
            msg::robot_state_t::TYPE_NAME,
            state.encode().expect("encode"),
            format!("{state:?}"),
        ),
        (
            msg::robot_substates_t::TYPE_NAME,
            subs.encode().expect("encode"),
            format!("{subs:?}"),
        ),
        (
            msg::robot_command_t::TYPE_NAME,
            cmd.encode().expect("encode"),
            format!("{cmd:?}"),
        ),
        (
            msg::episode_control_t::TYPE_NAME,
            ctl.encode().expect("encode"),
            format!("{ctl:?}"),
        ),
        (
            msg::episode_report_t::TYPE_NAME,
            rep.encode().expect("encode"),
            format!("{rep:?}"),
        ),
        (
            msg::model_update_t::TYPE_NAME,
            upd.encode().expect("encode"),
            format!("{upd:?}"),
        ),
    ]
}

#[test]
fn generated_types_match_lcm_gen_python() {
    let schema = schema();
    let reg = registry();
    let by_name: HashMap<&str, &Entry> = reg.iter().map(|e| (e.name, e)).collect();
    assert_eq!(
        names(reg.iter().map(|e| e.name)),
        names(schema.keys().map(|s| s.as_str())),
        "the test registry must list exactly the types of lcmtypes/ and tests/lcmtypes/"
    );

    let work = tempfile::tempdir().expect("tempdir");
    let py_dir = work.path().join("py");
    std::fs::create_dir(&py_dir).expect("mkdir");
    lcm_gen_python(&py_dir);

    // 1. Random values (built in Rust from the schema) encoded by lcm-gen's Python.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0x1c3_5eed);
    let mut vals = Vec::new();
    for e in &reg {
        for _ in 0..CASES_PER_TYPE {
            vals.push((e.name, gen_struct(&schema, e.name, &mut rng, 0)));
        }
    }
    let cases: Vec<Value> = vals
        .iter()
        .map(|(t, v)| json!({"type": t, "value": to_json(v)}))
        .collect();
    let encoded = oracle(&py_dir, work.path(), "encode", &Value::Array(cases));
    assert_eq!(encoded.len(), vals.len());

    let mut ours = Vec::new();
    for ((name, val), py) in vals.iter().zip(&encoded) {
        let e = by_name[name];
        let fp = u64::from_str_radix(py["fingerprint"].as_str().expect("fp"), 16).expect("hex");
        assert_eq!(
            e.fingerprint, fp,
            "{name}: fingerprint {:#018x} vs lcm-gen {fp:#018x}",
            e.fingerprint
        );
        let py_bytes = unhex(py["bytes"].as_str().expect("bytes"));
        // The test's own schema encoder agrees with Python (checks the harness).
        assert_eq!(
            hex(&message_dyn(&schema, fp, val)),
            hex(&py_bytes),
            "{name}: harness encoder"
        );
        // Ours decodes Python's bytes to the same values and re-encodes them identically.
        let (debug, re) =
            (e.roundtrip)(&py_bytes).unwrap_or_else(|err| panic!("{name}: decode: {err}"));
        assert_eq!(debug, render_debug(val), "{name}: decoded value");
        assert_eq!(
            hex(&re),
            hex(&py_bytes),
            "{name}: our bytes differ from lcm-gen's"
        );
        ours.push((*name, re, Some(val.clone()), debug));
    }

    // 2. Hand-built project values encoded by us.
    for (name, bytes, debug) in project_values() {
        ours.push((name, bytes, None, debug));
    }

    // 3. Python decodes our bytes back to the same values.
    let cases: Vec<Value> = ours
        .iter()
        .map(|(t, b, _, _)| json!({"type": t, "bytes": hex(b)}))
        .collect();
    let decoded = oracle(&py_dir, work.path(), "decode", &Value::Array(cases));
    assert_eq!(decoded.len(), ours.len());
    let mut checked = 0;
    for ((name, bytes, val, debug), py) in ours.iter().zip(&decoded) {
        if PYTHON_CANNOT_DECODE.contains(name) {
            continue;
        }
        if let Some(err) = py.get("error") {
            panic!("{name}: lcm-gen's Python could not decode our bytes: {err}");
        }
        let back = from_json(&schema, name, &py["value"]).unwrap_or_else(|e| panic!("{name}: {e}"));
        if let Some(v) = val {
            assert_eq!(&back, v, "{name}: Python decoded other values");
        }
        assert_eq!(
            &render_debug(&back),
            debug,
            "{name}: Python decoded other values"
        );
        assert_eq!(
            py["reencoded"].as_str(),
            Some(hex(bytes).as_str()),
            "{name}: Python re-encoding"
        );
        checked += 1;
    }
    assert!(checked >= ours.len() - CASES_PER_TYPE as usize * PYTHON_CANNOT_DECODE.len());

    // 4. Base hashes: lcm-gen writes each as the first term of `_get_hash_recursive`.
    for s in schema.values() {
        let file = py_dir.join(s.full_name().replace('.', "/") + ".py");
        let src =
            std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        let want = if s.enum_values.is_some() {
            format!("return 0x{:x}", lcmgen::base_hash(s))
        } else {
            format!("tmphash = (0x{:x}", lcmgen::base_hash(s))
        };
        assert!(
            src.contains(&want),
            "{}: base hash {want} not in lcm-gen's output",
            s.full_name()
        );
    }
}

#[test]
fn project_fingerprints_for_the_report() {
    for e in registry().iter().filter(|e| e.name.starts_with("mbmpc.")) {
        println!("{:<26} {:#018x}", e.name, e.fingerprint);
    }
}

/// lcm-spy is Java: lcm-gen's Java output for the project types has the same base hash.
#[test]
fn java_base_hashes_match_for_lcm_spy() {
    let work = tempfile::tempdir().expect("tempdir");
    let mut checked = 0;
    for s in lcmgen::parse_dir(&root().join("lcmtypes")).expect("parse") {
        // `s.file` is relative to the crate root (or absolute): root().join handles both.
        let file = root().join(&s.file);
        run(
            std::process::Command::new("lcm-gen")
                .arg("--java")
                .arg("--jpath")
                .arg(work.path())
                .arg(&file),
            std::time::Duration::from_secs(30),
        );
        let java = work
            .path()
            .join(s.package.replace('.', "/"))
            .join(format!("{}.java", s.name));
        let src =
            std::fs::read_to_string(&java).unwrap_or_else(|e| panic!("{}: {e}", java.display()));
        let want = format!("LCM_FINGERPRINT_BASE = {:#018x}L;", lcmgen::base_hash(&s));
        assert!(
            src.contains(&want),
            "{}: {want} not in lcm-gen's Java",
            s.name
        );
        checked += 1;
    }
    assert_eq!(checked, 7);
}
