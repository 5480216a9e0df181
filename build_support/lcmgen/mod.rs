//! LCM type generator used by build.rs (std only): parses `.lcm` files the way lcm-gen
//! 1.3.1 does and emits Rust structs with encode/decode and lcm-gen-identical
//! fingerprints.
//!
//! Mapping (the generated code calls `crate::lcm::codec` and `crate::lcm::LcmMessage`):
//! - package `a.b` becomes nested modules `pub mod a { pub mod b { .. } }`; types without
//!   a package sit at the top of the generated file. Types in other packages are named
//!   by relative `super::` paths, so the file can be `include!`d in any module.
//! - struct and field names are kept as written (Rust keywords become raw identifiers);
//!   count members stay real fields.
//! - int8_t..int64_t → i8..i64, float → f32, double → f64, string → String,
//!   boolean → bool, byte → u8, nested → the struct; a fixed dimension N → `[T; N]`, a
//!   variable one → `Vec<T>`, outer to inner (`double p[n][3]` → `Vec<[f64; 3]>`).
//! - consts become associated consts; every struct also gets `BASE_HASH`,
//!   `FINGERPRINT` and `TYPE_NAME` associated consts, computed here at build time.
//! - an `enum` (deprecated upstream, still accepted by 1.3.1) becomes a struct with one
//!   field `pub value: i32` (its wire form) and its values as `i32` associated consts;
//!   its fingerprint is lcm-gen's enum hash. Any int32 decodes.
//!
//! Deliberate differences from lcm-gen: the package is reset at the start of every
//! file (lcm-gen carries it over between files given on one command line); unknown
//! nested types, types that contain themselves without a variable array, names that
//! cannot be Rust identifiers (`self`, `super`, ...), int64 consts that overflow, hex
//! float consts and integer literals with trailing garbage in consts and enum values
//! are errors here.

#![allow(dead_code, unused_imports)]

mod emit;
mod hash;
mod parse;

pub use emit::generate;
pub use hash::base_hash;
pub use parse::{parse_str, Const, ConstValue, Dim, Member, Prim, Struct, Type};

use std::path::Path;

/// Every struct's full LCM name and fingerprint (what `FINGERPRINT` will be).
pub fn fingerprints(structs: &[Struct]) -> Vec<(String, u64)> {
    let types: std::collections::HashMap<String, &Struct> =
        structs.iter().map(|s| (s.full_name(), s)).collect();
    structs
        .iter()
        .map(|s| {
            let n = s.full_name();
            let fp = hash::fingerprint(&n, &types, &mut Vec::new());
            (n, fp)
        })
        .collect()
}

/// How a file is named in error messages: relative to the crate root when it is under
/// it (`lcmtypes/foo.lcm`), else as given.
fn display_path(p: &Path) -> String {
    if let Ok(root) = std::env::var("CARGO_MANIFEST_DIR") {
        if let Ok(rel) = p.strip_prefix(&root) {
            return rel.display().to_string();
        }
    }
    p.display().to_string()
}

/// Parses every `*.lcm` file in `dir` (sorted by name; none, or no `dir`, is fine).
pub fn parse_dir(dir: &Path) -> Result<Vec<Struct>, String> {
    let mut files = Vec::new();
    match std::fs::read_dir(dir) {
        Ok(rd) => {
            for e in rd {
                let e = e.map_err(|e| format!("{}: {e}", display_path(dir)))?;
                let p = e.path();
                if p.extension().is_some_and(|x| x == "lcm") && p.is_file() {
                    files.push(p);
                }
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(format!("{}: {e}", display_path(dir))),
    }
    files.sort();
    let mut structs = Vec::new();
    for f in &files {
        let name = display_path(f);
        let text = std::fs::read_to_string(f).map_err(|e| format!("{name}: {e}"))?;
        structs.extend(parse_str(&name, &text)?);
    }
    Ok(structs)
}

/// Generates the Rust source for every `*.lcm` file in `dir` into `out`. A missing or
/// empty `dir` gives a valid file with no items. The error names file, line and what
/// was expected, e.g. `lcmtypes/foo.lcm:12: expected ';' after member name, found '}'`.
pub fn generate_dir(dir: &Path, out: &Path) -> Result<(), String> {
    let structs = parse_dir(dir)?;
    let code = generate(&structs)?;
    // Only rewrite when changed, so dependants are not rebuilt for nothing.
    if std::fs::read_to_string(out).ok().as_deref() == Some(code.as_str()) {
        return Ok(());
    }
    std::fs::write(out, code).map_err(|e| format!("{}: {e}", out.display()))
}
