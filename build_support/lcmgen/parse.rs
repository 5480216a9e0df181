//! Tokenizer and recursive-descent parser for the LCM type language, following lcm-gen
//! 1.3.1's `tokenize.c` / `lcmgen.c`: the same token rules (a token runs to whitespace,
//! one of `();",:'[]` or an operator character, so `struct a{` is rejected as lcm-gen
//! rejects it), the same semantic checks (legal names, duplicate members, array
//! dimension rules, const types and ranges), and errors as `file:line: what`.

use std::fmt::Write as _;

/// A primitive LCM type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prim {
    I8,
    I16,
    I32,
    I64,
    F32,
    F64,
    Str,
    Bool,
    Byte,
}

impl Prim {
    /// The primitive named `s` in LCM, if any.
    pub fn from_lcm(s: &str) -> Option<Prim> {
        Some(match s {
            "int8_t" => Prim::I8,
            "int16_t" => Prim::I16,
            "int32_t" => Prim::I32,
            "int64_t" => Prim::I64,
            "float" => Prim::F32,
            "double" => Prim::F64,
            "string" => Prim::Str,
            "boolean" => Prim::Bool,
            "byte" => Prim::Byte,
            _ => return None,
        })
    }

    /// The LCM spelling (hashed into the fingerprint).
    pub fn lcm_name(self) -> &'static str {
        match self {
            Prim::I8 => "int8_t",
            Prim::I16 => "int16_t",
            Prim::I32 => "int32_t",
            Prim::I64 => "int64_t",
            Prim::F32 => "float",
            Prim::F64 => "double",
            Prim::Str => "string",
            Prim::Bool => "boolean",
            Prim::Byte => "byte",
        }
    }

    /// The Rust type.
    pub fn rust(self) -> &'static str {
        match self {
            Prim::I8 => "i8",
            Prim::I16 => "i16",
            Prim::I32 => "i32",
            Prim::I64 => "i64",
            Prim::F32 => "f32",
            Prim::F64 => "f64",
            Prim::Str => "::std::string::String",
            Prim::Bool => "bool",
            Prim::Byte => "u8",
        }
    }

    /// The fewest bytes one value takes on the wire.
    pub fn min_size(self) -> u128 {
        match self {
            Prim::I8 | Prim::Bool | Prim::Byte => 1,
            Prim::I16 => 2,
            Prim::I32 | Prim::F32 => 4,
            Prim::I64 | Prim::F64 => 8,
            Prim::Str => 5,
        }
    }

    /// Usable as a variable array dimension (lcm-gen's `array_dimension_types`).
    pub fn is_dimension_type(self) -> bool {
        matches!(self, Prim::I8 | Prim::I16 | Prim::I32 | Prim::I64)
    }
}

/// A member's type: a primitive or a struct named by its full LCM name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Type {
    Prim(Prim),
    /// `package` is "" for types declared without a package.
    Struct {
        package: String,
        name: String,
    },
}

impl Type {
    /// The full LCM name (`pkg.name`, or `name` without a package).
    pub fn full_name(&self) -> String {
        match self {
            Type::Prim(p) => p.lcm_name().to_string(),
            Type::Struct { package, name } => full_name(package, name),
        }
    }
}

/// `pkg.name`, or `name` in the empty package.
pub fn full_name(package: &str, name: &str) -> String {
    if package.is_empty() {
        name.to_string()
    } else {
        format!("{package}.{name}")
    }
}

/// One array dimension.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dim {
    /// A constant size; `text` is the literal as written (it is what gets hashed).
    Fixed { text: String, size: usize },
    /// Sized by the earlier integer member `member`.
    Var { member: String },
}

/// A struct member.
#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    pub name: String,
    pub ty: Type,
    pub dims: Vec<Dim>,
    pub line: usize,
    /// The `//` comment on the member's line, if any.
    pub doc: Option<String>,
}

/// The value of a `const`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConstValue {
    Int(i64),
    Float(f64),
}

/// A `const` declaration.
#[derive(Debug, Clone, PartialEq)]
pub struct Const {
    pub name: String,
    pub ty: Prim,
    /// The value as written in the .lcm file.
    pub text: String,
    pub value: ConstValue,
    pub line: usize,
    pub doc: Option<String>,
}

/// A parsed `struct`.
#[derive(Debug, Clone, PartialEq)]
pub struct Struct {
    /// The package in force where the struct was declared ("" if none).
    pub package: String,
    pub name: String,
    pub members: Vec<Member>,
    pub consts: Vec<Const>,
    /// File (as given to the parser) and line of the `struct` keyword.
    pub file: String,
    pub line: usize,
    /// Comment lines directly above the struct.
    pub doc: Vec<String>,
    /// For an LCM `enum`: its values. An enum is represented as a struct with the one
    /// member `int32_t value` (its wire form, as in lcm-gen's Java and Python), its
    /// values as consts, and lcm-gen's enum hash as its fingerprint.
    pub enum_values: Option<Vec<(String, i32)>>,
}

impl Struct {
    pub fn full_name(&self) -> String {
        full_name(&self.package, &self.name)
    }
}

#[derive(Debug, Clone)]
struct Token {
    text: String,
    line: usize,
}

struct Comment {
    line: usize,
    /// Line where the comment ends (for block comments).
    end_line: usize,
    text: String,
    /// Whether code precedes the comment on its line.
    trailing: bool,
}

const SINGLE_CHAR: &[u8] = b"();\",:'[]";
const OP_CHARS: &[u8] = b"!~<>=&|^%*+=";

fn tokenize(file: &str, src: &str) -> Result<(Vec<Token>, Vec<Comment>), String> {
    let b = src.as_bytes();
    let mut toks = Vec::new();
    let mut comments = Vec::new();
    let mut i = 0;
    let mut line = 1;
    let mut last_tok_line = 0;
    while i < b.len() {
        let c = b[i];
        if c == b'\n' {
            line += 1;
            i += 1;
            continue;
        }
        if c.is_ascii_whitespace() {
            i += 1;
            continue;
        }
        let start = i;
        let start_line = line;
        if c == b'/' && b.get(i + 1) == Some(&b'/') {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
            let text = src[start..i].trim_start_matches('/').trim().to_string();
            comments.push(Comment {
                line: start_line,
                end_line: start_line,
                text,
                trailing: last_tok_line == start_line,
            });
            continue;
        }
        if c == b'/' && b.get(i + 1) == Some(&b'*') {
            i += 2;
            loop {
                if i + 1 >= b.len() {
                    return Err(format!(
                        "{file}:{start_line}: end of file inside a /* comment (expected '*/')"
                    ));
                }
                if b[i] == b'*' && b[i + 1] == b'/' {
                    i += 2;
                    break;
                }
                if b[i] == b'\n' {
                    line += 1;
                }
                i += 1;
            }
            let body = &src[start + 2..i - 2];
            let text = body
                .lines()
                .map(|l| l.trim().trim_start_matches('*').trim())
                .filter(|l| !l.is_empty())
                .collect::<Vec<_>>()
                .join(" ");
            comments.push(Comment {
                line: start_line,
                end_line: line,
                text,
                trailing: last_tok_line == start_line,
            });
            continue;
        }
        if c == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    i += 1;
                }
                if i < b.len() && b[i] == b'\n' {
                    line += 1;
                }
                i += 1;
            }
            i = (i + 1).min(b.len());
        } else if SINGLE_CHAR.contains(&c) {
            i += 1;
        } else if OP_CHARS.contains(&c) {
            while i < b.len() && OP_CHARS.contains(&b[i]) {
                i += 1;
            }
        } else {
            while i < b.len()
                && !b[i].is_ascii_whitespace()
                && !SINGLE_CHAR.contains(&b[i])
                && !OP_CHARS.contains(&b[i])
            {
                i += 1;
            }
        }
        toks.push(Token {
            text: src[start..i].to_string(),
            line: start_line,
        });
        last_tok_line = line;
    }
    Ok((toks, comments))
}

struct Parser<'a> {
    file: &'a str,
    toks: Vec<Token>,
    comments: Vec<Comment>,
    pos: usize,
    package: String,
}

/// A name usable in LCM and Rust: starts with `[A-Za-z_]` (lcm-gen's check, C locale),
/// then letters, digits or `_` (non-ASCII letters allowed, as Rust allows them).
fn is_ident(s: &str) -> bool {
    let mut cs = s.chars();
    match cs.next() {
        Some(c) if c.is_ascii_alphabetic() || c == '_' => {}
        _ => return false,
    }
    cs.all(|c| c.is_alphanumeric() || c == '_')
}

/// C's `strtoll(s, &end, 0)` requiring the whole token to be consumed: optional sign,
/// `0x` hex, leading-`0` octal, else decimal. `None` if it is not an integer or overflows.
fn parse_c_int(s: &str) -> Option<i64> {
    let (neg, rest) = match s.as_bytes().first() {
        Some(b'-') => (true, &s[1..]),
        Some(b'+') => (false, &s[1..]),
        _ => (false, s),
    };
    let (radix, digits) = if let Some(h) = rest.strip_prefix("0x").or(rest.strip_prefix("0X")) {
        (16, h)
    } else if rest.len() > 1 && rest.starts_with('0') {
        (8, &rest[1..])
    } else {
        (10, rest)
    };
    if digits.is_empty() || digits.starts_with(['+', '-']) {
        return None;
    }
    let mag = i128::from_str_radix(digits, radix).ok()?;
    let v = if neg { -mag } else { mag };
    i64::try_from(v).ok()
}

/// C's `strtol(s, NULL, 0)` on a token that starts with a digit: the longest valid
/// prefix ("3abc" is 3, "0x10" is 16, "010" is 8). lcm-gen does exactly this for sizes.
fn parse_c_size_prefix(s: &str) -> u128 {
    let b = s.as_bytes();
    let (radix, start) = if b.len() > 2
        && b[0] == b'0'
        && (b[1] == b'x' || b[1] == b'X')
        && b[2].is_ascii_hexdigit()
    {
        (16, 2)
    } else if b.first() == Some(&b'0') {
        (8, 0)
    } else {
        (10, 0)
    };
    let mut v: u128 = 0;
    for &c in &b[start..] {
        let d = match (c as char).to_digit(radix) {
            Some(d) => d,
            None => break,
        };
        v = v
            .saturating_mul(u128::from(radix))
            .saturating_add(u128::from(d));
    }
    v
}

impl<'a> Parser<'a> {
    fn peek(&self) -> Option<&Token> {
        self.toks.get(self.pos)
    }

    fn line(&self) -> usize {
        match self.toks.get(self.pos).or(self.toks.last()) {
            Some(t) => t.line,
            None => 1,
        }
    }

    fn found(&self) -> String {
        match self.peek() {
            Some(t) => format!("'{}'", t.text),
            None => "end of file".to_string(),
        }
    }

    fn err<T>(&self, line: usize, msg: impl AsRef<str>) -> Result<T, String> {
        Err(format!("{}:{}: {}", self.file, line, msg.as_ref()))
    }

    /// Error at the current token: "expected X, found Y".
    fn expected<T>(&self, what: &str) -> Result<T, String> {
        self.err(
            self.line(),
            format!("expected {what}, found {}", self.found()),
        )
    }

    fn next(&mut self, what: &str) -> Result<Token, String> {
        match self.toks.get(self.pos) {
            Some(t) => {
                self.pos += 1;
                Ok(t.clone())
            }
            None => self.expected(what),
        }
    }

    fn try_consume(&mut self, s: &str) -> bool {
        if self.peek().is_some_and(|t| t.text == s) {
            self.pos += 1;
            true
        } else {
            false
        }
    }

    fn require(&mut self, s: &str, context: &str) -> Result<(), String> {
        if self.try_consume(s) {
            Ok(())
        } else {
            self.expected(&format!("'{s}' {context}"))
        }
    }

    fn trailing_comment(&self, line: usize) -> Option<String> {
        self.comments
            .iter()
            .find(|c| c.line == line && c.trailing && !c.text.is_empty())
            .map(|c| c.text.clone())
    }

    /// Comment lines directly above `line` (no blank line or code in between).
    fn leading_comments(&self, line: usize) -> Vec<String> {
        let mut out = Vec::new();
        let mut want = line;
        for c in self.comments.iter().rev() {
            if c.trailing || c.end_line >= line {
                continue;
            }
            if c.end_line + 1 == want {
                out.push(c.text.clone());
                want = c.line;
            } else if c.end_line + 1 < want {
                break;
            }
        }
        out.reverse();
        out
    }

    fn parse_file(&mut self) -> Result<Vec<Struct>, String> {
        let mut structs = Vec::new();
        while let Some(t) = self.peek().cloned() {
            self.pos += 1;
            match t.text.as_str() {
                "package" => {
                    let name = self.next("package name after 'package'")?;
                    if !name.text.split('.').all(is_ident) {
                        return self
                            .err(name.line, format!("invalid package name '{}'", name.text));
                    }
                    self.package = name.text;
                    self.require(";", "after package name")?;
                }
                "struct" => structs.push(self.parse_struct(t.line)?),
                "enum" => structs.push(self.parse_enum(t.line)?),
                _ => {
                    return self.err(
                        t.line,
                        format!("expected 'struct' or 'package', found '{}'", t.text),
                    )
                }
            }
        }
        Ok(structs)
    }

    fn parse_struct(&mut self, line: usize) -> Result<Struct, String> {
        let name = self.next("struct name after 'struct'")?;
        if !is_ident(&name.text) {
            return self.err(name.line, format!("invalid struct name '{}'", name.text));
        }
        self.require("{", "after struct name")?;
        let mut s = Struct {
            package: self.package.clone(),
            name: name.text,
            members: Vec::new(),
            consts: Vec::new(),
            file: self.file.to_string(),
            line,
            doc: self.leading_comments(line),
            enum_values: None,
        };
        loop {
            if self.try_consume("}") {
                break;
            }
            if self.peek().is_none() {
                return self.expected("'}' at the end of the struct");
            }
            self.parse_member(&mut s)?;
        }
        Ok(s)
    }

    /// `enum name { A, B = 5, C; }`: like lcm-gen, a value without `=` is one more
    /// than the largest so far (which starts at 0), and values and names must be unique.
    fn parse_enum(&mut self, line: usize) -> Result<Struct, String> {
        let name = self.next("enum name after 'enum'")?;
        if !is_ident(&name.text) {
            return self.err(name.line, format!("invalid enum name '{}'", name.text));
        }
        self.require("{", "after enum name")?;
        let mut values: Vec<(String, i32)> = Vec::new();
        loop {
            if self.try_consume("}") {
                break;
            }
            let v = self.next("enum value name or '}'")?;
            if !is_ident(&v.text) {
                return self.err(v.line, format!("invalid enum value name '{}'", v.text));
            }
            let value = if self.try_consume("=") {
                let lit = self.next("enum value literal")?;
                match parse_c_int(&lit.text).and_then(|x| i32::try_from(x).ok()) {
                    Some(x) => x,
                    None => {
                        return self.err(
                            lit.line,
                            format!("expected int32 enum value, found '{}'", lit.text),
                        )
                    }
                }
            } else {
                let max = values.iter().map(|(_, x)| *x).fold(0, i32::max);
                match max.checked_add(1) {
                    Some(x) => x,
                    None => return self.err(v.line, "enum value overflows int32"),
                }
            };
            if let Some((other, _)) = values.iter().find(|(_, x)| *x == value) {
                return self.err(
                    v.line,
                    format!(
                        "enum values {other} and {} have the same value {value}",
                        v.text
                    ),
                );
            }
            if values.iter().any(|(n, _)| *n == v.text) {
                return self.err(v.line, format!("enum value {} declared twice", v.text));
            }
            values.push((v.text, value));
            self.try_consume(",");
            self.try_consume(";");
        }
        Ok(Struct {
            package: self.package.clone(),
            members: vec![Member {
                name: "value".to_string(),
                ty: Type::Prim(Prim::I32),
                dims: Vec::new(),
                line: name.line,
                doc: Some("the enum's value, one of the associated consts".to_string()),
            }],
            name: name.text,
            consts: Vec::new(),
            file: self.file.to_string(),
            line,
            doc: self.leading_comments(line),
            enum_values: Some(values),
        })
    }

    fn check_new_name(&self, s: &Struct, tok: &Token) -> Result<(), String> {
        if !tok
            .text
            .starts_with(|c: char| c.is_ascii_alphabetic() || c == '_')
        {
            return self.err(
                tok.line,
                format!(
                    "invalid member name '{}': must start with [a-zA-Z_]",
                    tok.text
                ),
            );
        }
        if !is_ident(&tok.text) {
            return self.err(
                tok.line,
                format!(
                    "invalid member name '{}': only letters, digits and _ allowed",
                    tok.text
                ),
            );
        }
        if s.members.iter().any(|m| m.name == tok.text)
            || s.consts.iter().any(|c| c.name == tok.text)
        {
            return self.err(tok.line, format!("duplicate member name '{}'", tok.text));
        }
        Ok(())
    }

    fn parse_member(&mut self, s: &mut Struct) -> Result<(), String> {
        let first = self.peek().cloned();
        if let Some(t) = &first {
            match t.text.as_str() {
                "struct" | "enum" => {
                    return self.err(t.line, "nested struct/enum declarations are not supported")
                }
                "const" => {
                    self.pos += 1;
                    return self.parse_const(s);
                }
                _ => {}
            }
        }
        let ty_tok = self.next("member type")?;
        if !ty_tok
            .text
            .starts_with(|c: char| c.is_ascii_alphabetic() || c == '_')
        {
            return self.err(
                ty_tok.line,
                format!("expected member type, found '{}'", ty_tok.text),
            );
        }
        let ty = match Prim::from_lcm(&ty_tok.text) {
            Some(p) => Type::Prim(p),
            None => {
                let (package, name) = match ty_tok.text.rfind('.') {
                    Some(i) => (
                        ty_tok.text[..i].to_string(),
                        ty_tok.text[i + 1..].to_string(),
                    ),
                    None => (self.package.clone(), ty_tok.text.clone()),
                };
                if !is_ident(&name) || !(package.is_empty() || package.split('.').all(is_ident)) {
                    return self.err(ty_tok.line, format!("invalid type name '{}'", ty_tok.text));
                }
                Type::Struct { package, name }
            }
        };
        loop {
            let name = self.next("member name")?;
            self.check_new_name(s, &name)?;
            let mut dims = Vec::new();
            while self.try_consume("[") {
                let size = self.next("array size")?;
                if size.text.starts_with(|c: char| c.is_ascii_digit()) {
                    let n = parse_c_size_prefix(&size.text);
                    // lcm-gen keeps strtol's value in an int.
                    if n == 0 || n > i32::MAX as u128 {
                        return self.err(
                            size.line,
                            "constant array size must be > 0 (and fit in int32)",
                        );
                    }
                    dims.push(Dim::Fixed {
                        text: size.text,
                        size: n as usize,
                    });
                } else {
                    if size.text == "]" {
                        return self.err(
                            size.line,
                            "array sizes must be declared either as a constant or variable",
                        );
                    }
                    if !size
                        .text
                        .starts_with(|c: char| c.is_ascii_alphabetic() || c == '_')
                    {
                        return self.err(
                            size.line,
                            format!(
                                "invalid array size variable name '{}': must start with [a-zA-Z_]",
                                size.text
                            ),
                        );
                    }
                    match s.members.iter().find(|m| m.name == size.text) {
                        None => {
                            return self.err(
                                size.line,
                                format!(
                                    "unknown variable array index '{}': index variables must be declared before the array",
                                    size.text
                                ),
                            )
                        }
                        Some(m) => {
                            if !m.dims.is_empty() {
                                return self.err(
                                    size.line,
                                    format!("array dimension '{}' must not be an array", size.text),
                                );
                            }
                            if !matches!(m.ty, Type::Prim(p) if p.is_dimension_type()) {
                                return self.err(
                                    size.line,
                                    format!("array dimension '{}' must be an integer type", size.text),
                                );
                            }
                        }
                    }
                    dims.push(Dim::Var { member: size.text });
                }
                self.require("]", "after array size")?;
            }
            s.members.push(Member {
                name: name.text,
                ty: ty.clone(),
                dims,
                line: name.line,
                doc: self.trailing_comment(name.line),
            });
            if !self.try_consume(",") {
                break;
            }
        }
        self.require(";", "after member name")
    }

    fn parse_const(&mut self, s: &mut Struct) -> Result<(), String> {
        let ty_tok = self.next("const type")?;
        let ty = match Prim::from_lcm(&ty_tok.text) {
            Some(p @ (Prim::I8 | Prim::I16 | Prim::I32 | Prim::I64 | Prim::F32 | Prim::F64)) => p,
            _ => {
                return self.err(
                    ty_tok.line,
                    format!(
                        "invalid type for const '{}' (int8_t, int16_t, int32_t, int64_t, float or double)",
                        ty_tok.text
                    ),
                )
            }
        };
        loop {
            let name = self.next("const name")?;
            self.check_new_name(s, &name)?;
            self.require("=", "after const name")?;
            let val = self.next("constant value")?;
            let value = match ty {
                Prim::F32 | Prim::F64 => {
                    let v: f64 = match val.text.parse() {
                        Ok(v) => v,
                        Err(_) => {
                            return self.err(
                                val.line,
                                format!("expected floating point value, found '{}'", val.text),
                            )
                        }
                    };
                    if ty == Prim::F32 && v.is_finite() && v.abs() > f32::MAX as f64 {
                        return self.err(val.line, "floating point value out of range for float");
                    }
                    ConstValue::Float(v)
                }
                _ => {
                    let v = match parse_c_int(&val.text) {
                        Some(v) => v,
                        None => {
                            return self.err(
                                val.line,
                                format!("expected integer value, found '{}'", val.text),
                            )
                        }
                    };
                    let (lo, hi) = match ty {
                        Prim::I8 => (i8::MIN as i64, i8::MAX as i64),
                        Prim::I16 => (i16::MIN as i64, i16::MAX as i64),
                        Prim::I32 => (i32::MIN as i64, i32::MAX as i64),
                        _ => (i64::MIN, i64::MAX),
                    };
                    if v < lo || v > hi {
                        return self.err(
                            val.line,
                            format!("integer value out of range for {}", ty.lcm_name()),
                        );
                    }
                    ConstValue::Int(v)
                }
            };
            s.consts.push(Const {
                name: name.text,
                ty,
                text: val.text,
                value,
                line: name.line,
                doc: self.trailing_comment(name.line),
            });
            if !self.try_consume(",") {
                break;
            }
        }
        self.require(";", "after const value")
    }
}

/// Parses one .lcm file's text; `file` is used in error messages. The package starts
/// empty in every file.
pub fn parse_str(file: &str, src: &str) -> Result<Vec<Struct>, String> {
    let (toks, comments) = tokenize(file, src)?;
    let mut p = Parser {
        file,
        toks,
        comments,
        pos: 0,
        package: String::new(),
    };
    p.parse_file()
}

/// Renders a member declaration back as LCM text (for doc comments).
pub fn member_decl(m: &Member) -> String {
    let mut s = format!("{} {}", m.ty.full_name(), m.name);
    for d in &m.dims {
        match d {
            Dim::Fixed { text, .. } => {
                let _ = write!(s, "[{text}]");
            }
            Dim::Var { member } => {
                let _ = write!(s, "[{member}]");
            }
        }
    }
    s
}
