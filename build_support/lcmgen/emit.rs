//! Rust code emission for parsed LCM structs: checks that the set of types is complete
//! and representable in Rust, then writes one `pub mod` per package component with the
//! structs, their consts, the `codec::Field` impl (unfingerprinted body) and the
//! `LcmMessage` impl (fingerprinted message). See mod.rs for the mapping.

use super::hash;
use super::parse::{member_decl, ConstValue, Dim, Member, Prim, Struct, Type};
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;

const CODEC: &str = "crate::lcm::codec";
const RESULT: &str = "::core::result::Result";
const OK: &str = "::core::result::Result::Ok";

/// Associated consts the generator adds to every struct (an LCM const may not use them).
const RESERVED_CONSTS: &[&str] = &["BASE_HASH", "FINGERPRINT", "TYPE_NAME"];

const RAW_OK_KEYWORDS: &[&str] = &[
    "as", "break", "const", "continue", "else", "enum", "extern", "false", "fn", "for", "if",
    "impl", "in", "let", "loop", "match", "mod", "move", "mut", "pub", "ref", "return", "static",
    "struct", "trait", "true", "type", "unsafe", "use", "where", "while", "async", "await", "dyn",
    "abstract", "become", "box", "do", "final", "macro", "override", "priv", "typeof", "unsized",
    "virtual", "yield", "try", "gen",
];
const NO_RAW_KEYWORDS: &[&str] = &["self", "Self", "super", "crate", "_"];
const PRIMITIVE_TYPES: &[&str] = &[
    "i8", "i16", "i32", "i64", "i128", "isize", "u8", "u16", "u32", "u64", "u128", "usize", "f32",
    "f64", "bool", "char", "str",
];

fn ident(s: &str, what: &str, where_: &str) -> Result<String, String> {
    if NO_RAW_KEYWORDS.contains(&s) {
        return Err(format!(
            "{where_}: {what} '{s}' cannot be a Rust identifier"
        ));
    }
    if RAW_OK_KEYWORDS.contains(&s) {
        Ok(format!("r#{s}"))
    } else {
        Ok(s.to_string())
    }
}

/// A comment from a .lcm file as Markdown text: `<`, `>`, `[`, `]` escaped so that
/// rustdoc reads no HTML tags or links into it.
fn doc_text(text: &str) -> String {
    let mut s = String::with_capacity(text.len());
    for c in text.chars() {
        if matches!(c, '<' | '>' | '[' | ']') {
            s.push('\\');
        }
        s.push(c);
    }
    s
}

fn doc_line(out: &mut String, indent: &str, text: &str) {
    for l in text.lines() {
        let _ = writeln!(out, "{indent}/// {}", doc_text(l.trim_end()));
    }
}

struct Ctx<'a> {
    types: HashMap<String, &'a Struct>,
    min_sizes: HashMap<String, u128>,
}

impl<'a> Ctx<'a> {
    /// Fewest wire bytes of one value of `ty` (0 when a variable dimension may be empty).
    fn min_size(&mut self, ty: &Type) -> u128 {
        match ty {
            Type::Prim(p) => p.min_size(),
            Type::Struct { .. } => {
                let name = ty.full_name();
                if let Some(&v) = self.min_sizes.get(&name) {
                    return v;
                }
                let Some(s) = self.types.get(&name).copied() else {
                    return 0;
                };
                let mut total: u128 = 0;
                for m in &s.members {
                    total = total.saturating_add(self.elem_min(m, 0));
                }
                self.min_sizes.insert(name, total);
                total
            }
        }
    }

    /// Fewest wire bytes of `m` with its first `level` dimensions indexed away.
    fn elem_min(&mut self, m: &Member, level: usize) -> u128 {
        let mut n: u128 = 1;
        for d in &m.dims[level..] {
            match d {
                Dim::Fixed { size, .. } => n = n.saturating_mul(*size as u128),
                Dim::Var { .. } => return 0,
            }
        }
        n.saturating_mul(self.min_size(&m.ty))
    }
}

fn package_depth(pkg: &str) -> usize {
    if pkg.is_empty() {
        0
    } else {
        pkg.split('.').count()
    }
}

fn rust_base_type(ty: &Type, from_pkg: &str) -> Result<String, String> {
    match ty {
        Type::Prim(p) => Ok(p.rust().to_string()),
        Type::Struct { package, name } => {
            let n = ident(name, "type name", &ty.full_name())?;
            if package == from_pkg {
                return Ok(n);
            }
            let mut s = "super::".repeat(package_depth(from_pkg));
            if !package.is_empty() {
                for c in package.split('.') {
                    s.push_str(&ident(c, "package name", package)?);
                    s.push_str("::");
                }
            }
            s.push_str(&n);
            Ok(s)
        }
    }
}

fn rust_type(m: &Member, from_pkg: &str) -> Result<String, String> {
    let mut t = rust_base_type(&m.ty, from_pkg)?;
    for d in m.dims.iter().rev() {
        t = match d {
            Dim::Fixed { size, .. } => format!("[{t}; {size}]"),
            Dim::Var { .. } => format!("::std::vec::Vec<{t}>"),
        };
    }
    Ok(t)
}

fn default_expr(m: &Member, level: usize) -> String {
    match m.dims.get(level) {
        None => "::core::default::Default::default()".to_string(),
        Some(Dim::Fixed { .. }) => {
            format!("::core::array::from_fn(|_| {})", default_expr(m, level + 1))
        }
        Some(Dim::Var { .. }) => "::std::vec::Vec::new()".to_string(),
    }
}

fn const_rust(c: &super::parse::Const) -> String {
    match c.value {
        ConstValue::Int(v) => format!("{v}"),
        ConstValue::Float(v) => {
            let (ty, v32) = if c.ty == Prim::F32 {
                ("f32", Some(v as f32))
            } else {
                ("f64", None)
            };
            let finite = v.is_finite();
            if !finite {
                if v.is_nan() {
                    format!("{ty}::NAN")
                } else if v > 0.0 {
                    format!("{ty}::INFINITY")
                } else {
                    format!("{ty}::NEG_INFINITY")
                }
            } else if let Some(f) = v32 {
                format!("{f:?}")
            } else {
                format!("{v:?}")
            }
        }
    }
}

/// Checks the whole set of types: no duplicates, every nested type declared, no type
/// that contains itself without a variable-length array in between, names usable in Rust.
fn check(structs: &[Struct], types: &HashMap<String, &Struct>) -> Result<(), String> {
    let mut seen: HashMap<String, &Struct> = HashMap::new();
    for s in structs {
        let full = s.full_name();
        if let Some(prev) = seen.get(&full) {
            return Err(format!(
                "{}:{}: duplicate type {full} (first declared at {}:{})",
                s.file, s.line, prev.file, prev.line
            ));
        }
        seen.insert(full, s);
        if PRIMITIVE_TYPES.contains(&s.name.as_str()) {
            return Err(format!(
                "{}:{}: struct name '{}' would shadow a Rust primitive type",
                s.file, s.line, s.name
            ));
        }
        for m in &s.members {
            if let Type::Struct { .. } = &m.ty {
                let n = m.ty.full_name();
                if !types.contains_key(&n) {
                    return Err(format!(
                        "{}:{}: unknown type '{n}' for member '{}' (not declared in any .lcm file of this directory)",
                        s.file, m.line, m.name
                    ));
                }
            }
        }
        for c in &s.consts {
            if RESERVED_CONSTS.contains(&c.name.as_str()) {
                return Err(format!(
                    "{}:{}: const name '{}' is reserved by the Rust generator",
                    s.file, c.line, c.name
                ));
            }
        }
        for (vn, _) in s.enum_values.iter().flatten() {
            if RESERVED_CONSTS.contains(&vn.as_str()) {
                return Err(format!(
                    "{}:{}: enum value name '{vn}' is reserved by the Rust generator",
                    s.file, s.line
                ));
            }
        }
    }
    // A struct may not contain itself through members without a variable dimension
    // (that type would have infinite size, in C as in Rust).
    fn visit(
        name: &str,
        types: &HashMap<String, &Struct>,
        state: &mut HashMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Result<(), String> {
        match state.get(name) {
            Some(2) => return Ok(()),
            Some(1) => {
                let s = types[name];
                return Err(format!(
                    "{}:{}: type {name} contains itself without a variable-length array ({} -> {name})",
                    s.file,
                    s.line,
                    stack.join(" -> ")
                ));
            }
            _ => {}
        }
        state.insert(name.to_string(), 1);
        stack.push(name.to_string());
        let s = types[name];
        for m in &s.members {
            if m.dims.iter().any(|d| matches!(d, Dim::Var { .. })) {
                continue;
            }
            if let Type::Struct { .. } = &m.ty {
                visit(&m.ty.full_name(), types, state, stack)?;
            }
        }
        stack.pop();
        state.insert(name.to_string(), 2);
        Ok(())
    }
    let mut state = HashMap::new();
    let mut names: Vec<&String> = types.keys().collect();
    names.sort();
    for n in names {
        visit(n, types, &mut state, &mut Vec::new())?;
    }
    Ok(())
}

#[derive(Default)]
struct ModNode<'a> {
    structs: Vec<&'a Struct>,
    children: BTreeMap<String, ModNode<'a>>,
}

/// Generates the Rust source for a set of parsed structs.
pub fn generate(structs: &[Struct]) -> Result<String, String> {
    let mut types: HashMap<String, &Struct> = HashMap::new();
    for s in structs {
        types.entry(s.full_name()).or_insert(s);
    }
    check(structs, &types)?;
    let mut ctx = Ctx {
        types: types.clone(),
        min_sizes: HashMap::new(),
    };

    let mut root = ModNode::default();
    for s in structs {
        let mut node = &mut root;
        if !s.package.is_empty() {
            for c in s.package.split('.') {
                node = node.children.entry(c.to_string()).or_default();
            }
        }
        node.structs.push(s);
    }

    let mut out = String::new();
    out.push_str(
        "// Generated by build_support/lcmgen from .lcm files; do not edit.\n\
         // One `pub mod` per package component; struct and field names as in LCM.\n\n",
    );
    emit_node(&mut out, &root, "", 0, &mut ctx, &types)?;
    Ok(out)
}

fn emit_node(
    out: &mut String,
    node: &ModNode<'_>,
    pkg: &str,
    depth: usize,
    ctx: &mut Ctx<'_>,
    types: &HashMap<String, &Struct>,
) -> Result<(), String> {
    let indent = "    ".repeat(depth);
    let mut structs = node.structs.clone();
    structs.sort_by(|a, b| a.name.cmp(&b.name));
    for s in &structs {
        if node.children.contains_key(&s.name) {
            return Err(format!(
                "{}:{}: struct {} has the same name as package {}, which Rust cannot hold in one module",
                s.file,
                s.line,
                s.full_name(),
                super::parse::full_name(pkg, &s.name)
            ));
        }
        emit_struct(out, s, &indent, ctx, types)?;
    }
    for (name, child) in &node.children {
        let child_pkg = super::parse::full_name(pkg, name);
        let _ = writeln!(out, "{indent}/// LCM package `{child_pkg}`.");
        let _ = writeln!(
            out,
            "{indent}#[allow(non_camel_case_types, non_snake_case, non_upper_case_globals, clippy::all)]"
        );
        let _ = writeln!(
            out,
            "{indent}pub mod {} {{",
            ident(name, "package name", &child_pkg)?
        );
        emit_node(out, child, &child_pkg, depth + 1, ctx, types)?;
        let _ = writeln!(out, "{indent}}}\n");
    }
    Ok(())
}

fn emit_encode(out: &mut String, m: &Member, field: &str, ind: &str) {
    // Nested loops over the dimensions, outer to inner (row-major).
    let mut expr = format!("self.{field}");
    let mut cur_ind = ind.to_string();
    let mut closes = 0;
    for (level, d) in m.dims.iter().enumerate() {
        if let Dim::Var { member } = d {
            let count = ident_unchecked(member);
            let _ = writeln!(
                out,
                "{cur_ind}{CODEC}::check_len({expr}.len(), i64::from(self.{count}), {:?})?;",
                m.name
            );
        }
        let v = format!("v{level}");
        let _ = writeln!(out, "{cur_ind}for {v} in {expr}.iter() {{");
        expr = v;
        cur_ind.push_str("    ");
        closes += 1;
    }
    let r = if m.dims.is_empty() {
        format!("&{expr}")
    } else {
        expr
    };
    let _ = writeln!(
        out,
        "{cur_ind}{CODEC}::Field::encode_field({r}, {:?}, buf)?;",
        m.name
    );
    for _ in 0..closes {
        cur_ind.truncate(cur_ind.len() - 4);
        let _ = writeln!(out, "{cur_ind}}}");
    }
}

fn ident_unchecked(s: &str) -> String {
    if RAW_OK_KEYWORDS.contains(&s) {
        format!("r#{s}")
    } else {
        s.to_string()
    }
}

fn decode_expr(m: &Member, level: usize, base: &str, ctx: &mut Ctx<'_>) -> String {
    match m.dims.get(level) {
        None => format!("<{base} as {CODEC}::Field>::decode_field(r, {:?})", m.name),
        Some(d) => {
            let min = ctx.elem_min(m, level + 1).min(u128::from(u32::MAX)) as u64;
            let inner = decode_expr(m, level + 1, base, ctx);
            match d {
                Dim::Fixed { size, .. } => format!(
                    "{CODEC}::decode_fixed::<_, {size}>(r, {min}, {:?}, |r| {inner})",
                    m.name
                ),
                Dim::Var { member } => format!(
                    "{CODEC}::decode_vec(r, i64::from(m_{member}), {min}, {:?}, |r| {inner})",
                    m.name
                ),
            }
        }
    }
}

fn emit_struct(
    out: &mut String,
    s: &Struct,
    ind: &str,
    ctx: &mut Ctx<'_>,
    types: &HashMap<String, &Struct>,
) -> Result<(), String> {
    let full = s.full_name();
    let name = ident(&s.name, "struct name", &full)?;
    let base = hash::base_hash(s);
    let fp = hash::fingerprint(&full, types, &mut Vec::new());
    let ind2 = format!("{ind}    ");
    let ind3 = format!("{ind}        ");

    let kind = if s.enum_values.is_some() {
        "enum"
    } else {
        "type"
    };
    let _ = writeln!(out, "{ind}/// LCM {kind} `{full}` ({}:{}).", s.file, s.line);
    if !s.doc.is_empty() {
        let _ = writeln!(out, "{ind}///");
        for d in &s.doc {
            doc_line(out, ind, d);
        }
    }
    let big = s.members.iter().any(|m| {
        m.dims
            .iter()
            .any(|d| matches!(d, Dim::Fixed { size, .. } if *size > 32))
    });
    if big {
        let _ = writeln!(out, "{ind}#[derive(Debug, Clone, PartialEq)]");
    } else {
        let _ = writeln!(out, "{ind}#[derive(Debug, Clone, PartialEq, Default)]");
    }
    let _ = writeln!(out, "{ind}#[allow(non_camel_case_types, non_snake_case)]");
    let _ = writeln!(out, "{ind}pub struct {name} {{");
    let mut fields = Vec::new();
    for m in &s.members {
        let f = ident(&m.name, "member name", &format!("{}:{}", s.file, m.line))?;
        let _ = write!(out, "{ind2}/// `{}`", member_decl(m));
        match &m.doc {
            Some(d) => {
                let _ = writeln!(out, ": {}", doc_text(d.lines().next().unwrap_or("")));
            }
            None => out.push('\n'),
        }
        let _ = writeln!(out, "{ind2}pub {f}: {},", rust_type(m, &s.package)?);
        fields.push(f);
    }
    let _ = writeln!(out, "{ind}}}\n");

    if big {
        let _ = writeln!(out, "{ind}impl ::core::default::Default for {name} {{");
        let _ = writeln!(out, "{ind2}fn default() -> Self {{");
        let _ = writeln!(out, "{ind3}Self {{");
        for (m, f) in s.members.iter().zip(&fields) {
            let _ = writeln!(out, "{ind3}    {f}: {},", default_expr(m, 0));
        }
        let _ = writeln!(out, "{ind3}}}");
        let _ = writeln!(out, "{ind2}}}");
        let _ = writeln!(out, "{ind}}}\n");
    }

    // Consts and hashes.
    let _ = writeln!(out, "{ind}#[allow(non_upper_case_globals)]");
    let _ = writeln!(out, "{ind}impl {name} {{");
    for (vn, v) in s.enum_values.iter().flatten() {
        let cn = ident(vn, "enum value name", &format!("{}:{}", s.file, s.line))?;
        let _ = writeln!(out, "{ind2}/// Enum value `{vn} = {v}`.");
        let _ = writeln!(out, "{ind2}pub const {cn}: i32 = {v};");
    }
    for c in &s.consts {
        let cn = ident(&c.name, "const name", &format!("{}:{}", s.file, c.line))?;
        let _ = write!(
            out,
            "{ind2}/// `const {} {} = {}`",
            c.ty.lcm_name(),
            c.name,
            c.text
        );
        match &c.doc {
            Some(d) => {
                let _ = writeln!(out, ": {}", doc_text(d.lines().next().unwrap_or("")));
            }
            None => out.push('\n'),
        }
        let _ = writeln!(
            out,
            "{ind2}pub const {cn}: {} = {};",
            c.ty.rust(),
            const_rust(c)
        );
    }
    let _ = writeln!(
        out,
        "{ind2}/// lcm-gen's base hash of this type, before nested types are combined in."
    );
    let _ = writeln!(out, "{ind2}pub const BASE_HASH: u64 = {base:#018x};");
    let _ = writeln!(
        out,
        "{ind2}/// The fingerprint that starts every encoded message (lcm-gen's recursive hash)."
    );
    let _ = writeln!(out, "{ind2}pub const FINGERPRINT: u64 = {fp:#018x};");
    let _ = writeln!(out, "{ind2}/// Fully qualified LCM type name.");
    let _ = writeln!(out, "{ind2}pub const TYPE_NAME: &'static str = {full:?};");
    let _ = writeln!(out, "{ind}}}\n");

    // Field: the body without fingerprint, used for nesting.
    let _ = writeln!(out, "{ind}#[allow(unused_variables)]");
    let _ = writeln!(out, "{ind}impl {CODEC}::Field for {name} {{");
    let _ = writeln!(
        out,
        "{ind2}fn encode_field(&self, _field: &'static str, buf: &mut ::std::vec::Vec<u8>) -> {RESULT}<(), crate::lcm::EncodeError> {{"
    );
    for (m, f) in s.members.iter().zip(&fields) {
        emit_encode(out, m, f, &ind3);
    }
    let _ = writeln!(out, "{ind3}{OK}(())");
    let _ = writeln!(out, "{ind2}}}\n");
    let _ = writeln!(
        out,
        "{ind2}fn decode_field(r: &mut {CODEC}::Reader<'_>, _field: &'static str) -> {RESULT}<Self, crate::lcm::DecodeError> {{"
    );
    let _ = writeln!(out, "{ind3}r.enter()?;");
    for m in &s.members {
        let base_ty = rust_base_type(&m.ty, &s.package)?;
        let e = decode_expr(m, 0, &base_ty, ctx);
        let _ = writeln!(out, "{ind3}let m_{} = {e}?;", m.name);
    }
    let _ = writeln!(out, "{ind3}r.leave();");
    let _ = writeln!(out, "{ind3}{OK}(Self {{");
    for (m, f) in s.members.iter().zip(&fields) {
        let _ = writeln!(out, "{ind3}    {f}: m_{},", m.name);
    }
    let _ = writeln!(out, "{ind3}}})");
    let _ = writeln!(out, "{ind2}}}");
    let _ = writeln!(out, "{ind}}}\n");

    // LcmMessage.
    let _ = writeln!(out, "{ind}impl crate::lcm::LcmMessage for {name} {{");
    let _ = writeln!(out, "{ind2}const TYPE_NAME: &'static str = {full:?};");
    let _ = writeln!(out, "{ind2}fn fingerprint() -> u64 {{");
    let _ = writeln!(out, "{ind3}{fp:#018x}");
    let _ = writeln!(out, "{ind2}}}");
    let _ = writeln!(
        out,
        "{ind2}fn encode_into(&self, buf: &mut ::std::vec::Vec<u8>) -> {RESULT}<(), crate::lcm::EncodeError> {{"
    );
    let _ = writeln!(out, "{ind3}{CODEC}::encode_message(self, {fp:#018x}, buf)");
    let _ = writeln!(out, "{ind2}}}");
    let _ = writeln!(
        out,
        "{ind2}fn decode(buf: &[u8]) -> {RESULT}<Self, crate::lcm::DecodeError> {{"
    );
    let _ = writeln!(out, "{ind3}{CODEC}::decode_message(buf, {fp:#018x})");
    let _ = writeln!(out, "{ind2}}}");
    let _ = writeln!(out, "{ind}}}\n");
    Ok(())
}
