//! Shared by the FMU tests: a cart-pole model trained by `mbmpc run` (3 iterations, a
//! port of its own), the four FMUs built from it by `mbmpc fmu`, and a runner for the
//! FMPy scripts in tests/fmu/ (stdout is one JSON object; every run has a timeout).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

pub struct Fixture {
    pub dir: PathBuf,
    pub model: PathBuf,
}

impl Fixture {
    pub fn fmu(&self, kind: &str, fmi: u8) -> PathBuf {
        self.dir.join(format!("{kind}{fmi}.fmu"))
    }
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn config() -> PathBuf {
    repo().join("configs/cartpole-cem.toml")
}

fn mbmpc(args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_mbmpc"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("run mbmpc");
    assert!(
        out.status.success(),
        "mbmpc {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The cdylib that `cargo test` builds with the examples.
pub fn library() -> PathBuf {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_mbmpc"));
    let lib = exe
        .parent()
        .unwrap()
        .join("examples")
        .join(mbmpc::fmu::package::LIBRARY);
    assert!(
        lib.exists(),
        "{} is missing: run the whole `cargo test` (it builds the examples) or \
         `cargo build --example mbmpc_fmu` first",
        lib.display()
    );
    // Stale when the library crate was rebuilt after it (e.g. `cargo test --test X`
    // rebuilds the lib but not the examples).
    let deps = exe.parent().unwrap().join("deps");
    let newest_rlib = std::fs::read_dir(&deps)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with("libmbmpc-") && n.ends_with(".rlib")
        })
        .filter_map(|e| e.metadata().ok()?.modified().ok())
        .max();
    let built = std::fs::metadata(&lib).and_then(|m| m.modified()).ok();
    if let (Some(rlib), Some(built)) = (newest_rlib, built) {
        assert!(
            built >= rlib,
            "{} is older than the mbmpc library: run `cargo build --example mbmpc_fmu` \
             (or the whole `cargo test`)",
            lib.display()
        );
    }
    lib
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();

pub fn fixture(url: &str) -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
        // The folders of earlier test processes (each holds four FMUs) go.
        for e in std::fs::read_dir(&tmp).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix("fmu-") {
                if !Path::new("/proc").join(pid).exists() {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let dir = tmp.join(format!("fmu-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let run = dir.join("run");
        let url_set = format!("lcm.url=\"{url}\"");
        mbmpc(&[
            "run",
            config().to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
            "--quiet",
            "--set",
            &url_set,
            "--set",
            "experiment.iterations=3",
        ]);
        let model = run.join("models/model-003.json");
        assert!(model.exists(), "{} was not trained", model.display());
        let lib = library();
        for fmi in ["2", "3"] {
            let ctl = dir.join(format!("controller{fmi}.fmu"));
            let plant = dir.join(format!("plant{fmi}.fmu"));
            mbmpc(&[
                "fmu",
                "controller",
                "--model",
                model.to_str().unwrap(),
                "--config",
                config().to_str().unwrap(),
                "--out",
                ctl.to_str().unwrap(),
                "--fmi",
                fmi,
                "--library",
                lib.to_str().unwrap(),
            ]);
            mbmpc(&[
                "fmu",
                "plant",
                "--config",
                config().to_str().unwrap(),
                "--out",
                plant.to_str().unwrap(),
                "--fmi",
                fmi,
                "--library",
                lib.to_str().unwrap(),
            ]);
        }
        Fixture { dir, model }
    })
}

/// PYTHONPATH: the caller's, then the project's .deps/python (fmpy, numpy, lcm).
pub fn python_path() -> String {
    let deps = repo().join(".deps/python");
    match std::env::var("PYTHONPATH") {
        Ok(p) if !p.is_empty() => format!("{p}:{}", deps.display()),
        _ => deps.display().to_string(),
    }
}

/// Runs `tests/fmu/fmpy_checks.py ARGS` and parses its JSON output.
pub fn fmpy(args: &[&str], work: &Path) -> serde_json::Value {
    let script = repo().join("tests/fmu/fmpy_checks.py");
    let stdout = work.join(format!(
        "py-{}.out",
        args.join("-")
            .replace('/', "_")
            .chars()
            .take(60)
            .collect::<String>()
    ));
    let stderr = stdout.with_extension("err");
    let mut child = Command::new("python3")
        .arg(&script)
        .args(args)
        .env("PYTHONPATH", python_path())
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&stdout).unwrap())
        .stderr(std::fs::File::create(&stderr).unwrap())
        .spawn()
        .expect("python3");
    let status =
        match crate::common::wait_with_timeout(&mut child, Duration::from_secs(180)).unwrap() {
            Some(s) => s,
            None => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("fmpy_checks.py {args:?} timed out");
            }
        };
    let out = std::fs::read_to_string(&stdout).unwrap_or_default();
    let err = std::fs::read_to_string(&stderr).unwrap_or_default();
    assert!(
        status.success(),
        "fmpy_checks.py {args:?} failed ({status}); is fmpy installed (scripts/setup.sh)?\n{err}"
    );
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("bad JSON ({e}):\n{out}\n{err}"))
}
