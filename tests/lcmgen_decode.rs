//! Decoding hostile input and round trips of the generated types: random bytes never
//! panic, every schema-valid message round-trips, truncations and trailing bytes are
//! errors, counts are checked before anything is allocated, strings are validated,
//! and a failed encode leaves the buffer as it was.

mod lcmgen_support;

use lcmgen_support::*;
use mbmpc::lcm::{DecodeError, EncodeError, LcmMessage};
use mbmpc::msg;
use mbmpc::test_lcmtypes::lcmtest;
use proptest::prelude::*;
use rand::SeedableRng;
use std::collections::HashMap;
use std::sync::OnceLock;

fn schema_cached() -> &'static HashMap<String, lcmgen::Struct> {
    static S: OnceLock<HashMap<String, lcmgen::Struct>> = OnceLock::new();
    S.get_or_init(schema)
}

fn registry_cached() -> &'static [Entry] {
    static R: OnceLock<Vec<Entry>> = OnceLock::new();
    R.get_or_init(registry)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Random bytes, with and without the right fingerprint in front, for every type:
    /// decode returns Ok or Err, never panics.
    #[test]
    fn random_bytes_never_panic(which in 0usize..64, with_fp in any::<bool>(),
                                body in proptest::collection::vec(any::<u8>(), 0..200)) {
        let reg = registry_cached();
        let e = &reg[which % reg.len()];
        let mut buf = Vec::new();
        if with_fp {
            buf.extend(e.fingerprint.to_be_bytes());
        }
        buf.extend(&body);
        if let Ok((_, re)) = (e.roundtrip)(&buf) {
            // Whatever decodes re-encodes to a message that decodes again.
            prop_assert!((e.roundtrip)(&re).is_ok(), "{}", e.name);
        }
    }

    /// Random schema-valid values: our decode of the independent encoding gives the
    /// same values, re-encodes to the same bytes; every strict prefix and one extra
    /// byte are errors.
    #[test]
    fn valid_messages_round_trip(which in 0usize..64, seed in any::<u64>()) {
        let reg = registry_cached();
        let schema = schema_cached();
        let e = &reg[which % reg.len()];
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let v = gen_struct(schema, e.name, &mut rng, 0);
        let bytes = message_dyn(schema, e.fingerprint, &v);
        let (debug, re) = (e.roundtrip)(&bytes).map_err(|err| TestCaseError::fail(format!("{}: {err}", e.name)))?;
        prop_assert_eq!(debug, render_debug(&v));
        prop_assert_eq!(&re, &bytes);
        for cut in 0..bytes.len() {
            prop_assert!((e.roundtrip)(&bytes[..cut]).is_err(), "{}: prefix {cut} decoded", e.name);
        }
        let mut longer = bytes.clone();
        longer.push(0);
        prop_assert!((e.roundtrip)(&longer).is_err());
        let mut bad_fp = bytes.clone();
        bad_fp[7] ^= 1;
        prop_assert!((e.roundtrip)(&bad_fp).is_err());
    }

    /// Typed random robot_state_t values (Rust-built) round-trip exactly.
    #[test]
    fn robot_state_round_trip(n in 0usize..8, p in 0usize..5, utime in any::<i64>(),
                              x in proptest::collection::vec(-1e6f64..1e6, 48), status in any::<i8>()) {
        let m = msg::robot_state_t {
            utime,
            seq: utime.wrapping_mul(3),
            iteration: -1,
            episode: 2,
            num_joints: n as i32,
            joint_position: x[..n].to_vec(),
            joint_velocity: x[8..8 + n].to_vec(),
            joint_torque_measured: x[16..16 + n].to_vec(),
            num_points: p as i32,
            point_position: (0..p).map(|i| [x[24 + i], x[25 + i], x[26 + i]]).collect(),
            point_velocity: (0..p).map(|i| [x[36 + i], x[37 + i], x[38 + i]]).collect(),
            status,
            faults: 1,
            deadline_misses: 0,
            command_seq: -1,
        };
        let b = m.encode().map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(b.len(), 8 + 8 + 8 + 4 + 4 + 4 + 24 * n + 4 + 48 * p + 1 + 4 + 4 + 8);
        prop_assert_eq!(msg::robot_state_t::decode(&b), Ok(m));
    }
}

fn state_with(n: usize) -> msg::robot_state_t {
    msg::robot_state_t {
        num_joints: n as i32,
        joint_position: vec![1.0; n],
        joint_velocity: vec![2.0; n],
        joint_torque_measured: vec![3.0; n],
        ..Default::default()
    }
}

/// Offset of robot_state_t.num_joints: fingerprint, utime, seq, iteration, episode.
const NUM_JOINTS_AT: usize = 8 + 8 + 8 + 4 + 4;

#[test]
fn negative_and_huge_counts_are_rejected_before_allocating() {
    let mut b = state_with(1).encode().expect("encode");
    b[NUM_JOINTS_AT..NUM_JOINTS_AT + 4].copy_from_slice(&(-1i32).to_be_bytes());
    assert_eq!(
        msg::robot_state_t::decode(&b),
        Err(DecodeError::ArrayLength {
            field: "joint_position",
            len: -1
        })
    );
    b[NUM_JOINTS_AT..NUM_JOINTS_AT + 4].copy_from_slice(&i32::MAX.to_be_bytes());
    assert!(matches!(
        msg::robot_state_t::decode(&b),
        Err(DecodeError::Truncated { .. })
    ));

    // Elements of zero wire size: n = i32::MAX empty rows must not be allocated.
    let z = lcmtest::zero_size_t::default();
    let mut b = z.encode().expect("encode");
    b[8..12].copy_from_slice(&i32::MAX.to_be_bytes());
    let t0 = std::time::Instant::now();
    assert!(matches!(
        lcmtest::zero_size_t::decode(&b),
        Err(DecodeError::ArrayLength { field: "rows", .. })
    ));
    assert!(t0.elapsed() < std::time::Duration::from_secs(5));
    // A modest zero-size count still decodes.
    let ok = lcmtest::zero_size_t {
        n: 1000,
        m: 0,
        rows: vec![Vec::new(); 1000],
        nothing: vec![lcmtest::empty_t {}; 1000],
    };
    let b = ok.encode().expect("encode");
    assert_eq!(b.len(), 16);
    assert_eq!(lcmtest::zero_size_t::decode(&b), Ok(ok));
}

fn update_with_message(raw: &[u8], len: i32) -> Vec<u8> {
    // model_update_t's last member is the string `message`.
    let m = msg::model_update_t::default();
    let mut b = m.encode().expect("encode");
    b.truncate(b.len() - 5); // empty string: length 1, NUL
    b.extend(len.to_be_bytes());
    b.extend(raw);
    b
}

#[test]
fn strings_are_validated() {
    let ok = update_with_message(b"hi\0", 3);
    assert_eq!(
        msg::model_update_t::decode(&ok).expect("decode").message,
        "hi"
    );
    let cases: &[(&[u8], i32, &str)] = &[
        (b"", 0, "length 0"),
        (b"", -5, "negative length"),
        (b"hi!", 3, "no NUL"),
        (b"h\0i\0", 4, "interior NUL"),
        (b"\xff\xfe\0", 3, "not UTF-8"),
    ];
    for (raw, len, why) in cases {
        let b = update_with_message(raw, *len);
        assert!(
            matches!(
                msg::model_update_t::decode(&b),
                Err(DecodeError::String {
                    field: "message",
                    ..
                })
            ),
            "{why}: {:?}",
            msg::model_update_t::decode(&b)
        );
    }
    let b = update_with_message(b"hi\0", i32::MAX);
    assert!(matches!(
        msg::model_update_t::decode(&b),
        Err(DecodeError::Truncated { .. })
    ));
}

#[test]
fn booleans_decode_like_lcm_gen() {
    // lcm-gen's C, Java and Python decoders take any non-zero byte as true.
    let m = msg::episode_report_t {
        success: true,
        ..Default::default()
    };
    let b = m.encode().expect("encode");
    let at = b.iter().rposition(|&x| x == 1).expect("the boolean byte");
    for (byte, want) in [(0u8, false), (1, true), (2, true), (0xff, true)] {
        let mut c = b.clone();
        c[at] = byte;
        assert_eq!(
            msg::episode_report_t::decode(&c).expect("decode").success,
            want
        );
    }
}

#[test]
fn wrong_fingerprint_and_short_buffers() {
    let b = msg::robot_command_t::default().encode().expect("encode");
    assert_eq!(
        msg::robot_state_t::decode(&b).unwrap_err(),
        DecodeError::Fingerprint {
            expected: msg::robot_state_t::fingerprint(),
            got: msg::robot_command_t::fingerprint(),
        }
    );
    assert!(matches!(
        msg::robot_command_t::decode(&[]),
        Err(DecodeError::Truncated { .. })
    ));
    let mut t = b.clone();
    t.extend([0, 0]);
    assert_eq!(
        msg::robot_command_t::decode(&t),
        Err(DecodeError::Trailing(2))
    );
}

#[test]
fn failed_encode_leaves_the_buffer_untouched() {
    let mut m = state_with(2);
    m.joint_velocity.pop();
    let mut buf = vec![9, 9, 9];
    assert_eq!(
        m.encode_into(&mut buf),
        Err(EncodeError::Length {
            field: "joint_velocity",
            len: 1,
            count: 2
        })
    );
    assert_eq!(buf, [9, 9, 9]);

    // Inner dimension of [Vec<i64>; 2] checked per row; negative counts never match.
    let mut a = lcmtest::arrays_t {
        m: 2,
        mixed_fv: [vec![1, 2], vec![3]],
        ..Default::default()
    };
    assert!(matches!(
        a.encode(),
        Err(EncodeError::Length {
            field: "mixed_fv",
            ..
        })
    ));
    a.mixed_fv[1].push(4);
    // grid has n = 0 rows, fine; big_count = -1 with an empty blob is an error.
    a.big_count = -1;
    assert!(matches!(
        a.encode(),
        Err(EncodeError::Length { field: "blob", .. })
    ));
    a.big_count = 0;
    assert!(a.encode().is_ok());

    let u = msg::model_update_t {
        message: "a\0b".into(),
        ..Default::default()
    };
    let mut buf = vec![1];
    assert_eq!(
        u.encode_into(&mut buf),
        Err(EncodeError::Nul { field: "message" })
    );
    assert_eq!(buf, [1]);
}

#[test]
fn generated_shapes() {
    // Type mapping and consts as documented in build_support/lcmgen/mod.rs.
    let a = lcmtest::arrays_t::default();
    let _: &Vec<[f32; 2]> = &a.mixed_vf;
    let _: &[Vec<i64>; 2] = &a.mixed_fv;
    let _: &Vec<Vec<u8>> = &a.grid;
    let _: &[Vec<[bool; 3]>; 2] = &a.cube;
    let _: &[f64; 40] = &a.big;
    let _: &Vec<Vec<Vec<i8>>> = &a.grid3;
    let k = mbmpc::test_lcmtypes::lcmtest::keywords_t::default();
    let _: (i32, f64, &String, bool) = (k.r#type, k.r#match, &k.r#impl, k.r#loop);
    assert_eq!(lcmtest::primitives_t::C, 0x7f_i8);
    assert_eq!(lcmtest::primitives_t::B, -2_i8);
    assert_eq!(lcmtest::primitives_t::H, i16::MAX);
    assert_eq!(lcmtest::primitives_t::I32_MIN, i32::MIN);
    assert_eq!(lcmtest::primitives_t::BIG, i64::MAX);
    assert_eq!(lcmtest::primitives_t::G, -2000.0_f32);
    assert_eq!(lcmtest::primitives_t::TINY, 1e-300_f64);
    assert_eq!(mbmpc::test_lcmtypes::lcmtest::deep::deep_t::SCALE, 0.5);
    assert_eq!(msg::robot_state_t::STATUS_RUNNING, 0_i8);
    // Enums: a struct with `value: i32`; values counted on from the largest, from 0.
    let e = lcmtest::mode_t {
        value: lcmtest::mode_t::AUTO,
    };
    assert_eq!(
        (
            lcmtest::mode_t::OFF,
            lcmtest::mode_t::ON,
            e.value,
            lcmtest::mode_t::NEG
        ),
        (1, 5, 6, -1)
    );
    assert_eq!(e.encode().expect("encode")[8..], 6i32.to_be_bytes());
    assert_eq!(msg::robot_state_t::TYPE_NAME, "mbmpc.robot_state_t");
    assert_eq!(
        <mbmpc::test_lcmtypes::nopkg_t as LcmMessage>::TYPE_NAME,
        "nopkg_t"
    );
    assert_eq!(
        msg::robot_state_t::FINGERPRINT,
        msg::robot_state_t::fingerprint()
    );
    assert_eq!(
        msg::robot_state_t::BASE_HASH.rotate_left(1),
        msg::robot_state_t::FINGERPRINT,
        "no nested types: the fingerprint is the rotated base hash"
    );
}

#[test]
fn large_nested_messages_decode() {
    // grid3[k][m][n] with n = 1: four million one-byte rows, i.e. more array elements
    // than wire bytes; all of them are paid for by bytes, none may hit a budget.
    let (k, m) = (127usize, 32767usize);
    let a = lcmtest::arrays_t {
        n: 1,
        m: m as i16,
        k: k as i8,
        var1: vec![5],
        mixed_vf: vec![[1.0, 2.0]],
        mixed_fv: [vec![1; m], vec![2; m]],
        grid: vec![vec![7; m]],
        cube: [vec![[true, false, true]; k], vec![[false; 3]; k]],
        names: vec![String::new(); k],
        grid3: vec![vec![vec![-3]; m]; k],
        ..Default::default()
    };
    let b = a.encode().expect("encode");
    assert!(b.len() > k * m);
    assert_eq!(lcmtest::arrays_t::decode(&b), Ok(a));
}

/// A chain of `depth` tree_t nodes, each with one child but the last.
fn tree_chain(depth: usize) -> Vec<u8> {
    let mut b = lcmtest::tree_t::fingerprint().to_be_bytes().to_vec();
    for i in 0..depth {
        b.extend((i as i32).to_be_bytes());
        b.extend(i32::from(i + 1 < depth).to_be_bytes());
    }
    b
}

#[test]
fn deep_recursion_is_bounded() {
    let limit = mbmpc::lcm::codec::MAX_DEPTH;
    let ok = lcmtest::tree_t::decode(&tree_chain(limit)).expect("depth at the limit");
    assert_eq!(ok.encode().expect("encode"), tree_chain(limit));
    assert_eq!(
        lcmtest::tree_t::decode(&tree_chain(limit + 1)),
        Err(DecodeError::TooDeep { limit })
    );
    // A hostile 8 MB chain fails fast instead of overflowing the stack.
    assert_eq!(
        lcmtest::tree_t::decode(&tree_chain(1 << 20)),
        Err(DecodeError::TooDeep { limit })
    );
}
