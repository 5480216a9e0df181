//! The generator's parser against lcm-gen 1.3.1: which snippets each accepts or rejects
//! (lcm-gen is run on every snippet, so the expectations below are checked, not
//! assumed), fingerprints of the odd-but-legal snippets against lcm-gen's Python, and
//! error messages that name file, line and what was expected.

mod lcmgen_support;

// The generator itself, `#[path]`-included by the support module.
use lcmgen_support::lcmgen;
use lcmgen_support::{oracle, run_status};
use serde_json::{json, Value};
use std::process::Command;
use std::time::Duration;

/// Ours: parse and generate.
fn ours(src: &str) -> Result<Vec<(String, u64)>, String> {
    let structs = lcmgen::parse_str("t.lcm", src)?;
    lcmgen::generate(&structs)?;
    Ok(lcmgen::fingerprints(&structs))
}

/// (snippet, lcm-gen accepts, we accept)
const SNIPPETS: &[(&str, bool, bool)] = &[
    // Accepted by both.
    ("struct a_t { int32_t x,y[2]; }", true, true),
    // (With a package: lcm-gen 1.3.1's Python cannot hash package-less nested types.)
    (
        "package p; struct a_t { int32_t x; } struct b_t { a_t y; a_t z[2]; }",
        true,
        true,
    ),
    (
        "package p.q; struct a_t { int8_t n; int32_t x[ n ]; double d[n][3][n]; }",
        true,
        true,
    ),
    (
        "package p; struct a_t { int32_t x; } package q; struct b_t { p.a_t y; }",
        true,
        true,
    ),
    ("struct a_t { }", true, true),
    (
        "/* c */ struct // c\n a_t /* c */ { // c\n int64_t /* c */ x; // c\n }",
        true,
        true,
    ),
    (
        "struct a_t { int32_t x[3abc]; int16_t y[0x10]; }",
        true,
        true,
    ), // strtol prefix; hashed as written
    ("struct a_t { int32_t x[010]; }", true, true), // octal 8, hashed "010"
    (
        "struct a_t { const int8_t A=1, B=0x7f; const double D=1e3, E=-2.5; const float F=3; }",
        true,
        true,
    ),
    (
        "struct a_t { const int64_t A=-9223372036854775808; const int16_t B=-0x10; }",
        true,
        true,
    ),
    ("struct a_t { double café; string naïve[2]; }", true, true), // bytes hashed as signed chars
    (
        "struct a_t { boolean b; byte c; float f; string s; }",
        true,
        true,
    ),
    ("struct a_t { int16_t n, a[n][n]; }", true, true), // count declared in the same line
    (
        "struct a_t { int32_t struct; int32_t type, fn; }",
        true,
        true,
    ), // raw identifiers
    (
        "package p; struct a_t { int8_t x; } package q; struct a_t { p.a_t y; }",
        true,
        true,
    ),
    // Rejected by both.
    ("struct a_t{ int32_t x; }", false, false), // lcm-gen's tokenizer: "a_t{" is one token
    ("struct a_t { int32_t x; };", false, false),
    ("struct a_t { int32_t x }", false, false),
    ("struct a_t { int32_t x[-1]; }", false, false),
    ("struct a_t { int32_t x[0]; }", false, false),
    ("struct a_t { int32_t x[]; }", false, false),
    ("struct a_t { double n; int32_t x[n]; }", false, false),
    ("struct a_t { int32_t n[2]; int32_t x[n]; }", false, false),
    ("struct a_t { int32_t x[m]; int32_t m; }", false, false),
    ("struct a_t { int32_t x; int32_t x; }", false, false),
    (
        "struct a_t { int32_t x; const int8_t x = 1; }",
        false,
        false,
    ),
    ("struct a_t { const int8_t A=128; }", false, false),
    ("struct a_t { const int16_t A=40000; }", false, false),
    ("struct a_t { const string A=\"x\"; }", false, false),
    ("struct a_t { const boolean A=1; }", false, false),
    ("struct a_t { const int32_t A=1.5; }", false, false),
    ("struct a_t { const float A=1e39; }", false, false),
    ("struct a_t { int32_t 9x; }", false, false),
    ("struct a_t { int32_t x; /* unterminated", false, false),
    ("struct a_t { int32_t x; }\njunk", false, false),
    ("struct a_t { struct b_t { int8_t y; } }", false, false),
    ("struct a_t { int32_t x; ", false, false),
    (
        "struct a_t { const int32_t N=3; int8_t a[N]; }",
        false,
        false,
    ), // consts are no sizes
    ("struct a_t { const int8_t A=+1; }", false, false), // "=+" is one operator token
    (
        "struct a_t { int32_t x; } struct a_t { int8_t y; }",
        false,
        false,
    ), // duplicate type
    ("enum e_t { A, B }", true, true),
    (
        "package p; enum e_t { A=-3, B; C=0x10 } struct s_t { e_t x; int8_t n; e_t y[n][2]; }",
        true,
        true,
    ),
    ("enum e_t { A, A }", false, false),
    ("enum e_t { A=1, B=1 }", false, false),
    // Accepted by lcm-gen, rejected here on purpose (documented in lcmgen/mod.rs).
    ("enum e_t { A=1x }", true, false),           // strtol prefix
    ("struct a_t { foo.bar_t x; }", true, false), // unknown type
    ("struct a_t { a_t x; }", true, false),       // infinite size
    (
        "struct a_t { const int64_t A=99999999999999999999; }",
        true,
        false,
    ),
    ("struct a_t { int32_t self; }", true, false), // not a Rust identifier
];

/// Snippets whose lcm-gen 1.3.1 Python output is itself broken (it pastes the size
/// text into Python code: `3abc`, `010`); their base hashes are still checked against
/// lcm-gen's C output.
const PYTHON_BROKEN: &[&str] = &["3abc", "[010]"];

#[test]
fn accepts_and_rejects_like_lcm_gen() {
    let work = tempfile::tempdir().expect("tempdir");
    let mut fp_checks = 0;
    let mut base_checks = 0;
    // Names of 128 bytes or more: their length is hashed as a (negative) signed char.
    let long = format!(
        "package p; struct a_t {{ int32_t {}; double {}[2]; int8_t n; byte {}[n]; }}",
        "x".repeat(130),
        "y".repeat(200),
        "z".repeat(255)
    );
    let mut all: Vec<(&str, bool, bool)> = SNIPPETS.to_vec();
    all.push((&long, true, true));
    for (i, (src, lcm_ok, our_ok)) in all.iter().enumerate() {
        let dir = work.path().join(format!("s{i}"));
        std::fs::create_dir(&dir).expect("mkdir");
        let file = dir.join("t.lcm");
        std::fs::write(&file, src).expect("write");
        let py = dir.join("py");
        // lcm-gen 1.3.1 prints its errors on stdout (and exits 1 on most of them).
        let (ok, out, _) = run_status(
            Command::new("lcm-gen")
                .arg("--python")
                .arg("--ppath")
                .arg(&py)
                .arg(&file),
            Duration::from_secs(30),
        );
        assert_eq!(
            ok && out.trim().is_empty(),
            *lcm_ok,
            "lcm-gen on {src:?}: {out}"
        );
        let mine = ours(src);
        assert_eq!(mine.is_ok(), *our_ok, "ours on {src:?}: {mine:?}");
        if let (true, Ok(fps)) = (*lcm_ok, mine) {
            // Base hashes: lcm-gen's C output has `(uint64_t)0x<base>LL` for each type.
            let c_dir = dir.join("c");
            std::fs::create_dir(&c_dir).expect("mkdir");
            // (lcm-gen's C emitter gives up on very long names; Python checks those.)
            let (c_ok, out, _) = run_status(
                Command::new("lcm-gen")
                    .arg("-c")
                    .arg("--c-cpath")
                    .arg(&c_dir)
                    .arg("--c-hpath")
                    .arg(&c_dir)
                    .arg(&file),
                Duration::from_secs(30),
            );
            let python_broken = PYTHON_BROKEN.iter().any(|b| src.contains(b));
            assert!(c_ok || !python_broken, "lcm-gen -c on {src:?}: {out}");
            if c_ok {
                let mut c_src = String::new();
                for e in std::fs::read_dir(&c_dir).expect("c dir") {
                    c_src += &std::fs::read_to_string(e.expect("entry").path()).expect("read c");
                }
                for s in lcmgen::parse_str("t.lcm", src).expect("parsed above") {
                    let want = if s.enum_values.is_some() {
                        format!("return {:#018x}LL;", lcmgen::base_hash(&s))
                    } else {
                        format!("(uint64_t){:#018x}LL", lcmgen::base_hash(&s))
                    };
                    assert!(
                        c_src.contains(&want),
                        "{} in {src:?}: {want} not in lcm-gen's C",
                        s.name
                    );
                    base_checks += 1;
                }
            }
            if python_broken {
                continue;
            }
            let cases: Vec<Value> = fps.iter().map(|(t, _)| json!({"type": t})).collect();
            let got = oracle(&py, &dir, "fingerprint", &Value::Array(cases));
            for ((name, fp), py) in fps.iter().zip(&got) {
                assert_eq!(
                    format!("{fp:016x}"),
                    py["fingerprint"].as_str().unwrap_or(""),
                    "{name} in {src:?}"
                );
                fp_checks += 1;
            }
        }
    }
    assert!(
        fp_checks >= 12 && base_checks >= 14,
        "{fp_checks} {base_checks}"
    );
}

#[test]
fn errors_name_file_line_and_what_was_expected() {
    let src = "package mbmpc;\n\nstruct foo_t\n{\n  int32_t x\n}\n";
    assert_eq!(
        lcmgen::parse_str("lcmtypes/foo.lcm", src).unwrap_err(),
        "lcmtypes/foo.lcm:6: expected ';' after member name, found '}'"
    );
    let cases = [
        (
            "struct a_t\n{\n  int32_t x[n];\n}",
            "t.lcm:3: unknown variable array index 'n'",
        ),
        (
            "struct a_t { int8_t x; }\n\nstruct",
            "t.lcm:3: expected struct name after 'struct', found end of file",
        ),
        (
            "package p\nstruct a_t { }",
            "t.lcm:2: expected ';' after package name, found 'struct'",
        ),
        (
            "struct a_t {\n  const int8_t A = 300;\n}",
            "t.lcm:2: integer value out of range for int8_t",
        ),
        (
            "struct a_t {\n  int32_t x;\n  int32_t x;\n}",
            "t.lcm:3: duplicate member name 'x'",
        ),
        ("\n/* open", "t.lcm:2: end of file inside a /* comment"),
        (
            "struct a_t {\n  q.b_t x;\n}",
            "t.lcm:2: unknown type 'q.b_t' for member 'x'",
        ),
    ];
    for (src, want) in cases {
        let got = lcmgen::parse_str("t.lcm", src).and_then(|s| lcmgen::generate(&s).map(|_| ()));
        let err = got.expect_err(src);
        assert!(err.starts_with(want), "{src:?}: {err}");
    }
}

#[test]
fn generate_dir_reports_the_file_and_handles_empty_dirs() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("types");
    let out = tmp.path().join("out.rs");
    // Missing and empty directories give a valid file with no items.
    lcmgen::generate_dir(&dir, &out).expect("missing dir");
    let text = std::fs::read_to_string(&out).expect("read");
    assert!(!text.contains("pub struct"));
    std::fs::create_dir(&dir).expect("mkdir");
    lcmgen::generate_dir(&dir, &out).expect("empty dir");
    // One good file, one bad: the error names the bad one.
    std::fs::write(dir.join("a.lcm"), "package p;\nstruct a_t { int32_t x; }\n").expect("write");
    std::fs::write(dir.join("b.lcm"), "package p;\nstruct b_t {\n  a_t y\n}\n").expect("write");
    let err = lcmgen::generate_dir(&dir, &out).unwrap_err();
    assert!(
        err.ends_with("b.lcm:4: expected ';' after member name, found '}'"),
        "{err}"
    );
    std::fs::write(dir.join("b.lcm"), "package p;\nstruct b_t {\n  a_t y;\n}\n").expect("write");
    lcmgen::generate_dir(&dir, &out).expect("good dir");
    let text = std::fs::read_to_string(&out).expect("read");
    assert!(
        text.contains("pub mod p {")
            && text.contains("pub struct b_t {")
            && text.contains("pub y: a_t,")
    );
    // Duplicate types across files are an error naming both places.
    std::fs::write(dir.join("c.lcm"), "package p;\nstruct a_t { int8_t z; }\n").expect("write");
    let err = lcmgen::generate_dir(&dir, &out).unwrap_err();
    assert!(
        err.contains("c.lcm:2: duplicate type p.a_t") && err.contains("a.lcm:2"),
        "{err}"
    );
}
