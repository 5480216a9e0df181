//! lcm-gen's fingerprint: the per-struct base hash (`lcm_struct_hash` in lcmgen.c) and
//! the recursive combination with nested types that every lcm-gen back end emits
//! (`_get_hash_recursive` in Python, `__<type>_hash_recursive` in C).

use super::parse::{Dim, Struct, Type};
use std::collections::HashMap;

/// `v = ((v << 8) ^ (v >> 55)) + c` on signed 64-bit integers: arithmetic right shift,
/// wrapping add, and `c` a C `char` (signed on x86/ARM Linux as lcm-gen was built).
fn hash_update(v: i64, c: i8) -> i64 {
    ((v << 8) ^ (v >> 55)).wrapping_add(i64::from(c))
}

/// The length (truncated to a signed char, as `hash_update(v, strlen(s))` does) then
/// every byte as a signed char.
fn hash_string(mut v: i64, s: &str) -> i64 {
    v = hash_update(v, s.len() as u8 as i8);
    for &b in s.as_bytes() {
        v = hash_update(v, b as i8);
    }
    v
}

/// lcm-gen's base hash of one struct: not its name, but for every member its name,
/// the primitive type name (primitives only), the number of dimensions, and per
/// dimension its mode (0 constant, 1 variable) and its size as written.
pub fn base_hash(s: &Struct) -> u64 {
    if s.enum_values.is_some() {
        // lcm_enum_hash: only the short name, so that values can be added later.
        return hash_string(0x87654321, &s.name) as u64;
    }
    let mut v: i64 = 0x12345678;
    for m in &s.members {
        v = hash_string(v, &m.name);
        if let Type::Prim(p) = m.ty {
            v = hash_string(v, p.lcm_name());
        }
        v = hash_update(v, m.dims.len() as u8 as i8);
        for d in &m.dims {
            let (mode, text) = match d {
                Dim::Fixed { text, .. } => (0, text.as_str()),
                Dim::Var { member } => (1, member.as_str()),
            };
            v = hash_update(v, mode);
            v = hash_string(v, text);
        }
    }
    v as u64
}

/// The fingerprint of `name`: (base + one term per non-primitive member, each that
/// type's recursive hash, 0 for a type already on the path) rotated left by one. An
/// enum's is its base hash as it is.
pub fn fingerprint(name: &str, types: &HashMap<String, &Struct>, path: &mut Vec<String>) -> u64 {
    if path.iter().any(|p| p == name) {
        return 0;
    }
    let Some(s) = types.get(name) else {
        return 0;
    };
    if s.enum_values.is_some() {
        // An enum's recursive hash is its hash, neither rotated nor path-checked.
        return base_hash(s);
    }
    path.push(name.to_string());
    let mut h = base_hash(s);
    for m in &s.members {
        if let Type::Struct { .. } = &m.ty {
            h = h.wrapping_add(fingerprint(&m.ty.full_name(), types, path));
        }
    }
    path.pop();
    h.rotate_left(1)
}
