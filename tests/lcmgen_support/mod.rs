//! Shared support for the lcmgen tests: the schema (parsed by the generator itself),
//! a registry of every generated type, schema-driven random values with their expected
//! `Debug` rendering and wire bytes, a JSON form for the Python oracle, and child
//! processes with timeouts.
#![allow(dead_code)]

#[path = "../../build_support/lcmgen/mod.rs"]
pub mod lcmgen;

use lcmgen::{Dim, Member, Prim, Struct, Type};
use mbmpc::lcm::LcmMessage;
use rand::Rng;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The .lcm directories build.rs generates from.
pub fn lcm_dirs() -> [PathBuf; 2] {
    [root().join("lcmtypes"), root().join("tests/lcmtypes")]
}

/// Every parsed struct of both directories, by full LCM name.
pub fn schema() -> HashMap<String, Struct> {
    let mut m = HashMap::new();
    for d in lcm_dirs() {
        for s in lcmgen::parse_dir(&d).expect("parse .lcm dir") {
            m.insert(s.full_name(), s);
        }
    }
    m
}

/// Decodes with the generated type: its `Debug` rendering and its re-encoding.
pub type RoundTrip = fn(&[u8]) -> Result<(String, Vec<u8>), String>;

pub struct Entry {
    pub name: &'static str,
    pub fingerprint: u64,
    pub roundtrip: RoundTrip,
}

fn roundtrip<T: LcmMessage + Debug>(b: &[u8]) -> Result<(String, Vec<u8>), String> {
    let v = T::decode(b).map_err(|e| e.to_string())?;
    let re = v.encode().map_err(|e| e.to_string())?;
    Ok((format!("{v:?}"), re))
}

fn entry<T: LcmMessage + Debug>() -> Entry {
    Entry {
        name: T::TYPE_NAME,
        fingerprint: T::fingerprint(),
        roundtrip: roundtrip::<T>,
    }
}

/// Every generated type (the tests check that this covers the schema exactly).
pub fn registry() -> Vec<Entry> {
    use mbmpc::msg;
    use mbmpc::test_lcmtypes as t;
    vec![
        entry::<msg::robot_state_t>(),
        entry::<msg::robot_substates_t>(),
        entry::<msg::robot_command_t>(),
        entry::<msg::episode_control_t>(),
        entry::<msg::episode_report_t>(),
        entry::<msg::model_update_t>(),
        entry::<msg::process_status_t>(),
        entry::<t::lcmtest::primitives_t>(),
        entry::<t::lcmtest::keywords_t>(),
        entry::<t::lcmtest::arrays_t>(),
        entry::<t::lcmtest::empty_t>(),
        entry::<t::lcmtest::fixed_only_t>(),
        entry::<t::lcmtest::hexdim_t>(),
        entry::<t::lcmtest::zero_size_t>(),
        entry::<t::lcmtest::point_t>(),
        entry::<t::lcmtest::segment_t>(),
        entry::<t::lcmtest::path_t>(),
        entry::<t::lcmtest::tree_t>(),
        entry::<t::lcmtest::ping_t>(),
        entry::<t::lcmtest::pong_t>(),
        entry::<t::lcmtest::mode_t>(),
        entry::<t::lcmtest::uses_enum_t>(),
        entry::<t::lcmtest::deep::deep_t>(),
        entry::<t::lcmother::tag_t>(),
        entry::<t::lcmother::point_t>(),
        entry::<t::nopkg_t>(),
    ]
}

/// A schema-typed value.
#[derive(Debug, Clone, PartialEq)]
pub enum Val {
    Int(i64),
    F32(f32),
    F64(f64),
    Str(String),
    Bool(bool),
    List(Vec<Val>),
    Struct(String, Vec<(String, Val)>),
}

const CHARS: &[char] = &[
    'a', 'Z', '0', ' ', '"', '\\', '\n', '\t', 'é', 'ß', '日', '本', '🙂', '\u{7f}', '\u{1}',
];

fn rand_prim(p: Prim, rng: &mut impl Rng) -> Val {
    match p {
        Prim::I8 => Val::Int(rng.gen::<i8>().into()),
        Prim::I16 => Val::Int(rng.gen::<i16>().into()),
        Prim::I32 => Val::Int(rng.gen::<i32>().into()),
        Prim::I64 => Val::Int(rng.gen::<i64>()),
        Prim::Byte => Val::Int(rng.gen::<u8>().into()),
        Prim::Bool => Val::Bool(rng.gen()),
        Prim::F32 => Val::F32(loop {
            let v = match rng.gen_range(0..4) {
                0 => f32::from_bits(rng.gen()),
                1 => rng.gen_range(-1000..1000) as f32 / 8.0,
                2 => [0.0, -0.0, f32::MIN_POSITIVE, f32::MAX, 1e-45][rng.gen_range(0..5)],
                _ => rng.gen::<f32>(),
            };
            if v.is_finite() {
                break v;
            }
        }),
        Prim::F64 => Val::F64(loop {
            let v = match rng.gen_range(0..4) {
                0 => f64::from_bits(rng.gen()),
                1 => rng.gen_range(-1000..1000) as f64 / 8.0,
                2 => [0.0, -0.0, f64::MIN_POSITIVE, f64::MAX, 5e-324][rng.gen_range(0..5)],
                _ => rng.gen::<f64>(),
            };
            if v.is_finite() {
                break v;
            }
        }),
        Prim::Str => {
            let n = rng.gen_range(0..7);
            Val::Str(
                (0..n)
                    .map(|_| CHARS[rng.gen_range(0..CHARS.len())])
                    .collect(),
            )
        }
    }
}

fn is_count(s: &Struct, name: &str) -> bool {
    s.members.iter().any(|m| {
        m.dims
            .iter()
            .any(|d| matches!(d, Dim::Var { member } if member == name))
    })
}

/// A random value of the struct `name`; counts are 0..=3 (0 from depth 3 on, so that
/// recursive types end).
pub fn gen_struct(
    schema: &HashMap<String, Struct>,
    name: &str,
    rng: &mut impl Rng,
    depth: usize,
) -> Val {
    let s = &schema[name];
    let mut counts: HashMap<&str, i64> = HashMap::new();
    let mut fields = Vec::new();
    for m in &s.members {
        let v = if is_count(s, &m.name) {
            let c = if depth >= 3 { 0 } else { rng.gen_range(0..=3) };
            counts.insert(&m.name, c);
            Val::Int(c)
        } else {
            gen_member(schema, m, 0, &counts, rng, depth)
        };
        fields.push((m.name.clone(), v));
    }
    Val::Struct(name.to_string(), fields)
}

fn gen_member(
    schema: &HashMap<String, Struct>,
    m: &Member,
    level: usize,
    counts: &HashMap<&str, i64>,
    rng: &mut impl Rng,
    depth: usize,
) -> Val {
    match m.dims.get(level) {
        None => match &m.ty {
            Type::Prim(p) => rand_prim(*p, rng),
            t @ Type::Struct { .. } => gen_struct(schema, &t.full_name(), rng, depth + 1),
        },
        Some(d) => {
            let n = match d {
                Dim::Fixed { size, .. } => *size,
                Dim::Var { member } => counts[member.as_str()] as usize,
            };
            Val::List(
                (0..n)
                    .map(|_| gen_member(schema, m, level + 1, counts, rng, depth))
                    .collect(),
            )
        }
    }
}

/// What `{:?}` of the generated Rust value prints.
pub fn render_debug(v: &Val) -> String {
    match v {
        Val::Int(i) => i.to_string(),
        Val::F32(f) => format!("{f:?}"),
        Val::F64(f) => format!("{f:?}"),
        Val::Str(s) => format!("{s:?}"),
        Val::Bool(b) => b.to_string(),
        Val::List(l) => format!(
            "[{}]",
            l.iter().map(render_debug).collect::<Vec<_>>().join(", ")
        ),
        Val::Struct(name, fields) => {
            let short = name.rsplit('.').next().unwrap_or(name);
            if fields.is_empty() {
                short.to_string()
            } else {
                let fs: Vec<String> = fields
                    .iter()
                    .map(|(k, v)| format!("{k}: {}", render_debug(v)))
                    .collect();
                format!("{short} {{ {} }}", fs.join(", "))
            }
        }
    }
}

/// The LCM encoding of `v` (without fingerprint), by the schema: an independent
/// encoder to cross-check the generated one.
pub fn encode_dyn(schema: &HashMap<String, Struct>, v: &Val, out: &mut Vec<u8>) {
    let Val::Struct(name, fields) = v else {
        panic!("not a struct")
    };
    let s = &schema[name];
    for (m, (_, fv)) in s.members.iter().zip(fields) {
        encode_member(schema, m, fv, out);
    }
}

fn encode_member(schema: &HashMap<String, Struct>, m: &Member, v: &Val, out: &mut Vec<u8>) {
    match (v, &m.ty) {
        (Val::List(l), _) => {
            for x in l {
                encode_member(schema, m, x, out)
            }
        }
        (Val::Struct(..), _) => encode_dyn(schema, v, out),
        (Val::Int(i), Type::Prim(p)) => match p {
            Prim::I8 | Prim::Byte => out.push(*i as u8),
            Prim::I16 => out.extend((*i as i16).to_be_bytes()),
            Prim::I32 => out.extend((*i as i32).to_be_bytes()),
            Prim::I64 => out.extend(i.to_be_bytes()),
            _ => panic!("int for {p:?}"),
        },
        (Val::F32(f), _) => out.extend(f.to_be_bytes()),
        (Val::F64(f), _) => out.extend(f.to_be_bytes()),
        (Val::Bool(b), _) => out.push(u8::from(*b)),
        (Val::Str(s), _) => {
            out.extend(((s.len() + 1) as i32).to_be_bytes());
            out.extend(s.as_bytes());
            out.push(0);
        }
        (v, t) => panic!("value {v:?} for {t:?}"),
    }
}

/// The whole message: fingerprint then body.
pub fn message_dyn(schema: &HashMap<String, Struct>, fingerprint: u64, v: &Val) -> Vec<u8> {
    let mut out = fingerprint.to_be_bytes().to_vec();
    encode_dyn(schema, v, &mut out);
    out
}

/// JSON for oracle.py: floats as the hex of their f64 bits (exact both ways).
pub fn to_json(v: &Val) -> Value {
    match v {
        Val::Int(i) => json!(i),
        Val::F32(f) => json!({ "f": format!("{:016x}", f64::from(*f).to_bits()) }),
        Val::F64(f) => json!({ "f": format!("{:016x}", f.to_bits()) }),
        Val::Str(s) => json!(s),
        Val::Bool(b) => json!(b),
        Val::List(l) => Value::Array(l.iter().map(to_json).collect()),
        Val::Struct(name, fields) => {
            let fs: serde_json::Map<String, Value> = fields
                .iter()
                .map(|(k, v)| (k.clone(), to_json(v)))
                .collect();
            json!({ "__struct": name, "fields": fs })
        }
    }
}

/// Reads oracle.py's JSON back, typed by the schema.
pub fn from_json(schema: &HashMap<String, Struct>, name: &str, j: &Value) -> Result<Val, String> {
    let s = schema.get(name).ok_or(format!("unknown type {name}"))?;
    let got = j["__struct"].as_str().ok_or("no __struct")?;
    if got != name {
        return Err(format!("struct {got}, expected {name}"));
    }
    let mut fields = Vec::new();
    for m in &s.members {
        let fj = &j["fields"][&m.name];
        fields.push((
            m.name.clone(),
            member_from_json(schema, m, m.dims.len(), fj)?,
        ));
    }
    Ok(Val::Struct(name.to_string(), fields))
}

fn member_from_json(
    schema: &HashMap<String, Struct>,
    m: &Member,
    dims_left: usize,
    j: &Value,
) -> Result<Val, String> {
    if dims_left > 0 {
        let a = j
            .as_array()
            .ok_or(format!("{}: expected list, got {j}", m.name))?;
        return a
            .iter()
            .map(|x| member_from_json(schema, m, dims_left - 1, x))
            .collect::<Result<Vec<_>, _>>()
            .map(Val::List);
    }
    let bad = || format!("{}: bad value {j}", m.name);
    Ok(match &m.ty {
        Type::Struct { .. } => from_json(schema, &m.ty.full_name(), j)?,
        Type::Prim(p) => match p {
            Prim::I8 | Prim::I16 | Prim::I32 | Prim::I64 | Prim::Byte => {
                Val::Int(j.as_i64().ok_or_else(bad)?)
            }
            Prim::Bool => Val::Bool(j.as_bool().ok_or_else(bad)?),
            Prim::Str => Val::Str(j.as_str().ok_or_else(bad)?.to_string()),
            Prim::F32 | Prim::F64 => {
                let h = j["f"].as_str().ok_or_else(bad)?;
                let f = f64::from_bits(u64::from_str_radix(h, 16).map_err(|_| bad())?);
                if *p == Prim::F32 {
                    Val::F32(f as f32)
                } else {
                    Val::F64(f)
                }
            }
        },
    })
}

pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

pub fn unhex(s: &str) -> Vec<u8> {
    (0..s.len() / 2)
        .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).expect("hex"))
        .collect()
}

/// A child process killed when dropped.
pub struct KillOnDrop(pub Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs `cmd` to completion within `timeout` (the child is killed otherwise); returns
/// whether it succeeded, its stdout and its stderr.
pub fn run_status(cmd: &mut Command, timeout: Duration) -> (bool, String, String) {
    let desc = format!("{cmd:?}");
    let tmp = tempfile::tempdir().expect("tempdir");
    let out_p = tmp.path().join("stdout");
    let err_p = tmp.path().join("stderr");
    let child = cmd
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_p).expect("stdout file"))
        .stderr(std::fs::File::create(&err_p).expect("stderr file"))
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {desc}: {e}"));
    let mut child = KillOnDrop(child);
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(st) = child.0.try_wait().expect("try_wait") {
            break st;
        }
        if Instant::now() > deadline {
            panic!("{desc} timed out after {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let out = std::fs::read_to_string(&out_p).unwrap_or_default();
    let err = std::fs::read_to_string(&err_p).unwrap_or_default();
    (status.success(), out, err)
}

/// Like [`run_status`], but panics with the output unless the command succeeded.
pub fn run(cmd: &mut Command, timeout: Duration) -> String {
    let desc = format!("{cmd:?}");
    let (ok, out, err) = run_status(cmd, timeout);
    assert!(ok, "{desc} failed:\nstdout:\n{out}\nstderr:\n{err}");
    out
}

/// Runs `lcm-gen --python` on every .lcm file (one file per run, as the generator resets
/// the package per file) into `dir`.
pub fn lcm_gen_python(dir: &Path) {
    for d in lcm_dirs() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&d)
            .map(|rd| rd.filter_map(|e| e.ok()).map(|e| e.path()).collect())
            .unwrap_or_default();
        files.retain(|p| p.extension().is_some_and(|x| x == "lcm"));
        files.sort();
        for f in files {
            let out = run(
                Command::new("lcm-gen")
                    .arg("--python")
                    .arg("--ppath")
                    .arg(dir)
                    .arg(&f),
                Duration::from_secs(30),
            );
            // lcm-gen 1.3.1 prints its errors on stdout.
            assert!(out.trim().is_empty(), "lcm-gen on {}: {out}", f.display());
        }
    }
}

/// Type names sorted, for coverage checks.
pub fn names<'a>(it: impl Iterator<Item = &'a str>) -> Vec<String> {
    let m: BTreeMap<String, ()> = it.map(|s| (s.to_string(), ())).collect();
    m.into_keys().collect()
}

/// Runs oracle.py `mode` over `cases` with lcm-gen's Python output in `py_dir` on the
/// PYTHONPATH; `work` holds the JSON files.
pub fn oracle(py_dir: &Path, work: &Path, mode: &str, cases: &Value) -> Vec<Value> {
    let inp = work.join(format!("{mode}_in.json"));
    let outp = work.join(format!("{mode}_out.json"));
    std::fs::write(&inp, serde_json::to_vec(cases).expect("json")).expect("write cases");
    run(
        Command::new("python3")
            .arg(root().join("tests/lcmgen_support/oracle.py"))
            .arg(mode)
            .arg(&inp)
            .arg(&outp)
            .env("PYTHONPATH", py_dir)
            .env("PYTHONDONTWRITEBYTECODE", "1"),
        Duration::from_secs(60),
    );
    let text = std::fs::read_to_string(&outp).expect("oracle output");
    match serde_json::from_str(&text).expect("oracle json") {
        Value::Array(a) => a,
        v => panic!("oracle output not a list: {v}"),
    }
}
