//! Making an FMU: the modelDescription.xml, the resources (task config, MJCF, model file,
//! manifest), the shared library with its runpath rewritten to `$ORIGIN` and the
//! libraries it needs from outside the system (libmujoco, liblcm) beside it, all in a zip
//! laid out as the standard says. Also [`instantiate`], which the C shims call to turn a
//! resources folder back into an [`Instance`].

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::controller::ControllerSlave;
use super::instance::{Instance, LogFn};
use super::plant::PlantSlave;
use super::vars::{model_description, Description, Var};
use super::{FmuError, Kind, Manifest, MANIFEST};
use crate::config::Config;

/// The name of the cdylib that holds the FMI functions (`src/fmu/cabi/`).
pub const LIBRARY: &str = "libmbmpc_fmu.so";

/// What to package.
#[derive(Debug, Clone)]
pub struct Options {
    pub kind: Kind,
    pub config: PathBuf,
    pub sets: Vec<String>,
    /// The model file (controller only).
    pub model: Option<PathBuf>,
    pub out: PathBuf,
    /// 2 or 3.
    pub fmi: u8,
    /// The cdylib; default: found beside the running executable.
    pub library: Option<PathBuf>,
}

/// What [`package`] made.
#[derive(Debug, Clone)]
pub struct Packaged {
    pub model_identifier: String,
    pub token: String,
    pub variables: Vec<Var>,
    pub files: Vec<String>,
}

/// Finds the cdylib: `MBMPC_FMU_LIBRARY`, else beside the executable (`examples/`, the
/// folder itself, or the profile folder above a test's `deps/`).
pub fn find_library() -> Result<PathBuf, FmuError> {
    if let Some(p) = std::env::var_os("MBMPC_FMU_LIBRARY") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().map_err(|e| FmuError::Invalid(e.to_string()))?;
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut candidates = vec![dir.join("examples").join(LIBRARY), dir.join(LIBRARY)];
    if let Some(up) = dir.parent() {
        candidates.push(up.join("examples").join(LIBRARY));
    }
    candidates
        .iter()
        .find(|p| p.exists())
        .cloned()
        .ok_or_else(|| {
            FmuError::Invalid(format!(
                "the FMU library {LIBRARY} was not found (looked at {}): build it with \
                 `cargo build --release --example mbmpc_fmu`, or pass --library",
                candidates
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
}

fn model_identifier(cfg: &Config, kind: Kind) -> String {
    let k = match kind {
        Kind::Controller => "controller",
        Kind::Plant => "plant",
    };
    let raw = format!("mbmpc_{}_{k}", cfg.task.name);
    raw.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

fn uuid_from(bytes: &[u8]) -> String {
    let h = Sha256::digest(bytes);
    let x: String = h.iter().take(16).map(|b| format!("{b:02x}")).collect();
    format!(
        "{{{}-{}-{}-{}-{}}}",
        &x[0..8],
        &x[8..12],
        &x[12..16],
        &x[16..20],
        &x[20..32]
    )
}

/// Builds the FMU file.
pub fn package(opts: &Options) -> Result<Packaged, FmuError> {
    if opts.fmi != 2 && opts.fmi != 3 {
        return Err(FmuError::Invalid(format!(
            "--fmi {}: only 2 and 3",
            opts.fmi
        )));
    }
    let cfg = crate::config::load(&opts.config, &opts.sets)?.config;
    let mjcf_name = cfg
        .plant
        .model
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| FmuError::Invalid("plant.model has no file name".into()))?;
    let mjcf = std::fs::read(&cfg.plant.model).map_err(FmuError::io(&cfg.plant.model))?;
    // The config as the FMU reads it: the MJCF beside it.
    let mut value = toml::Value::try_from(&cfg)
        .map_err(|e| FmuError::Invalid(format!("cannot serialise the config: {e}")))?;
    if let Some(p) = value.get_mut("plant").and_then(|p| p.as_table_mut()) {
        p.insert("model".into(), toml::Value::String(mjcf_name.clone()));
    }
    let config_text = format!(
        "# The task config of this FMU (mbmpc fmu); plant.model is beside it.\n{}",
        toml::to_string_pretty(&value)
            .map_err(|e| FmuError::Invalid(format!("cannot serialise the config: {e}")))?
    );

    let mut resources: Vec<(String, Vec<u8>)> = vec![
        ("config.toml".into(), config_text.clone().into_bytes()),
        (mjcf_name.clone(), mjcf),
    ];
    let (vars, model_name, can_save, description) = match opts.kind {
        Kind::Controller => {
            let model_path = opts
                .model
                .as_ref()
                .ok_or_else(|| FmuError::Invalid("the controller FMU needs --model".into()))?;
            // With `[model] ensemble = N`, the members go beside it as model.m<i>.json.
            let members = cfg.model.ensemble.max(1);
            let model = crate::model::file::load_ensemble(model_path, members)?;
            model.validate(cfg.state_dim(), cfg.action_dim())?;
            for i in 0..members {
                let path = crate::model::member_path(model_path, i);
                let bytes = std::fs::read(&path).map_err(FmuError::io(&path))?;
                let name = crate::model::member_path(Path::new("model.json"), i);
                resources.push((name.display().to_string(), bytes));
            }
            let (vars, _) = super::controller::variables(&cfg);
            (
                vars.vars,
                format!("mbmpc {} MPC controller", cfg.task.name),
                false,
                format!(
                    "MPC over a learned dynamics model ({} planner), replanning every {} s",
                    super::vars::xml_escape(planner_kind(&cfg)),
                    cfg.plant.control_period
                ),
            )
        }
        Kind::Plant => {
            let (_, vars) = PlantSlave::from_config(&cfg)?;
            (
                vars.vars,
                format!("mbmpc {} MuJoCo plant", cfg.task.name),
                true,
                format!("MuJoCo plant of the {} task ({mjcf_name})", cfg.task.name),
            )
        }
    };
    let id = model_identifier(&cfg, opts.kind);
    let mut desc = Description {
        fmi: opts.fmi,
        model_name,
        model_identifier: id.clone(),
        token: String::new(),
        description,
        can_get_set_state: can_save,
        step_size: cfg.plant.control_period,
        stop_time: cfg.plant.control_period * cfg.task.steps as f64,
    };
    let mut hasher = Vec::new();
    hasher.extend(model_description(&desc, &vars).into_bytes());
    for (_, b) in &resources {
        hasher.extend(b);
    }
    desc.token = uuid_from(&hasher);
    let xml = model_description(&desc, &vars);
    let manifest = Manifest {
        kind: opts.kind,
        fmi: opts.fmi,
        token: desc.token.clone(),
        config: "config.toml".into(),
        mjcf: mjcf_name,
        model: (opts.kind == Kind::Controller).then(|| "model.json".into()),
    };
    let manifest_text =
        serde_json::to_string_pretty(&manifest).map_err(|e| FmuError::Invalid(e.to_string()))?;
    resources.push((MANIFEST.into(), manifest_text.into_bytes()));

    // The shared library and the libraries it needs from outside the system.
    let lib_path = match &opts.library {
        Some(p) => p.clone(),
        None => find_library()?,
    };
    let mut lib = std::fs::read(&lib_path).map_err(FmuError::io(&lib_path))?;
    let dynamic = elf::dynamic(&lib).map_err(FmuError::Invalid)?;
    let mut search: Vec<PathBuf> = dynamic
        .runpath
        .as_ref()
        .map(|(_, _, s)| s.split(':').map(PathBuf::from).collect())
        .unwrap_or_default();
    search.extend(
        [
            "/usr/lib/x86_64-linux-gnu",
            "/lib/x86_64-linux-gnu",
            "/usr/lib",
            "/lib",
        ]
        .iter()
        .map(PathBuf::from),
    );
    elf::set_runpath_origin(&mut lib, &dynamic).map_err(FmuError::Invalid)?;
    let platform = if opts.fmi == 2 {
        "linux64"
    } else {
        "x86_64-linux"
    };
    let mut entries: Vec<(String, Vec<u8>)> =
        vec![("modelDescription.xml".into(), xml.into_bytes())];
    entries.push((format!("binaries/{platform}/{id}.so"), lib));
    for needed in &dynamic.needed {
        if !(needed.starts_with("libmujoco") || needed.starts_with("liblcm")) {
            continue;
        }
        let found = search
            .iter()
            .map(|d| d.join(needed))
            .find(|p| p.exists())
            .ok_or_else(|| {
                FmuError::Invalid(format!(
                    "{needed} (needed by {}) not found",
                    lib_path.display()
                ))
            })?;
        let bytes = std::fs::read(&found).map_err(FmuError::io(&found))?;
        entries.push((format!("binaries/{platform}/{needed}"), bytes));
    }
    for (name, b) in resources {
        entries.push((format!("resources/{name}"), b));
    }
    let files = entries.iter().map(|(n, _)| n.clone()).collect();
    let zip = zip::stored(&entries);
    if let Some(dir) = opts.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(FmuError::io(dir))?;
    }
    crate::fsutil::write_atomic(&opts.out, &zip).map_err(FmuError::io(&opts.out))?;
    Ok(Packaged {
        model_identifier: id,
        token: desc.token,
        variables: vars,
        files,
    })
}

fn planner_kind(cfg: &Config) -> &'static str {
    match cfg.planner {
        crate::planner::PlannerConfig::RandomShooting { .. } => "random shooting",
        crate::planner::PlannerConfig::Cem { .. } => "CEM",
        crate::planner::PlannerConfig::Gradient { .. } => "gradient",
    }
}

/// Makes an instance from an FMU's resources: `location` is FMI 2.0's resource URI or
/// FMI 3.0's resource path (None: the resources beside this shared library). The token
/// must be the modelDescription's.
pub fn instantiate(
    name: &str,
    fmi: u8,
    token: Option<&str>,
    location: Option<&str>,
    logger: Option<LogFn>,
    logging_on: bool,
) -> Result<Instance, (Option<LogFn>, String)> {
    let resources = match location.filter(|l| !l.is_empty()) {
        Some(l) => match super::path_from_location(l) {
            Ok(p) => p,
            Err(e) => return Err((logger, e)),
        },
        None => match super::resources_beside_library() {
            Some(p) => p,
            None => return Err((logger, "cannot locate the FMU's resources".into())),
        },
    };
    let manifest_path = resources.join(MANIFEST);
    let manifest: Manifest = match std::fs::read_to_string(&manifest_path)
        .map_err(|e| e.to_string())
        .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
    {
        Ok(m) => m,
        Err(e) => return Err((logger, format!("{}: {e}", manifest_path.display()))),
    };
    if manifest.fmi != fmi {
        return Err((
            logger,
            format!(
                "this is an FMI {}.0 FMU, instantiated through FMI {fmi}.0",
                manifest.fmi
            ),
        ));
    }
    if let Some(t) = token {
        if t != manifest.token {
            return Err((
                logger,
                format!("token {t} is not this FMU's {}", manifest.token),
            ));
        }
    }
    let built = match manifest.kind {
        Kind::Controller => {
            let model = manifest.model.as_deref().unwrap_or("model.json");
            ControllerSlave::load(&resources, &manifest.config, &manifest.mjcf, model)
                .map(|(s, v)| (Box::new(s) as Box<dyn super::instance::Slave>, v))
        }
        Kind::Plant => PlantSlave::load(&resources, &manifest.config, &manifest.mjcf)
            .map(|(s, v)| (Box::new(s) as Box<dyn super::instance::Slave>, v)),
    };
    match built {
        Ok((slave, vars)) => Ok(Instance::new(
            name, fmi, slave, vars.vars, logger, logging_on,
        )),
        Err(e) => Err((logger, e.to_string())),
    }
}

/// A zip of stored (uncompressed) entries: what an FMU needs, without a compression crate.
pub mod zip {
    fn crc32(data: &[u8]) -> u32 {
        let mut table = [0u32; 256];
        for (i, t) in table.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *t = c;
        }
        let mut crc = 0xFFFF_FFFFu32;
        for &b in data {
            crc = table[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
        }
        !crc
    }

    /// The zip file of `entries` (name, bytes), each stored, dated 1980-01-01.
    pub fn stored(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut central = Vec::new();
        const DATE: u16 = (1 << 5) | 1; // 1980-01-01
        for (name, data) in entries {
            let offset = out.len() as u32;
            let crc = crc32(data);
            let size = data.len() as u32;
            let n = name.as_bytes();
            out.extend(0x0403_4b50u32.to_le_bytes());
            out.extend(20u16.to_le_bytes()); // version needed
            out.extend(0u16.to_le_bytes()); // flags
            out.extend(0u16.to_le_bytes()); // stored
            out.extend(0u16.to_le_bytes()); // time
            out.extend(DATE.to_le_bytes());
            out.extend(crc.to_le_bytes());
            out.extend(size.to_le_bytes());
            out.extend(size.to_le_bytes());
            out.extend((n.len() as u16).to_le_bytes());
            out.extend(0u16.to_le_bytes());
            out.extend(n);
            out.extend(data);
            central.extend(0x0201_4b50u32.to_le_bytes());
            central.extend((0x0300u16 | 20).to_le_bytes()); // made by: Unix
            central.extend(20u16.to_le_bytes());
            central.extend(0u16.to_le_bytes());
            central.extend(0u16.to_le_bytes());
            central.extend(0u16.to_le_bytes());
            central.extend(DATE.to_le_bytes());
            central.extend(crc.to_le_bytes());
            central.extend(size.to_le_bytes());
            central.extend(size.to_le_bytes());
            central.extend((n.len() as u16).to_le_bytes());
            central.extend(0u16.to_le_bytes()); // extra
            central.extend(0u16.to_le_bytes()); // comment
            central.extend(0u16.to_le_bytes()); // disk
            central.extend(0u16.to_le_bytes()); // internal attributes
            let mode: u32 = if name.ends_with(".so") || name.contains(".so.") {
                0o100755
            } else {
                0o100644
            };
            central.extend((mode << 16).to_le_bytes());
            central.extend(offset.to_le_bytes());
            central.extend(n);
        }
        let cd_offset = out.len() as u32;
        let cd_size = central.len() as u32;
        out.extend(central);
        out.extend(0x0605_4b50u32.to_le_bytes());
        out.extend(0u16.to_le_bytes());
        out.extend(0u16.to_le_bytes());
        out.extend((entries.len() as u16).to_le_bytes());
        out.extend((entries.len() as u16).to_le_bytes());
        out.extend(cd_size.to_le_bytes());
        out.extend(cd_offset.to_le_bytes());
        out.extend(0u16.to_le_bytes());
        out
    }
}

/// Just enough ELF64 (little-endian) to list a shared library's DT_NEEDED and rewrite its
/// DT_RUNPATH / DT_RPATH in place to `$ORIGIN` (shorter than the build's absolute path,
/// so the string table keeps its size, as `patchelf --set-rpath` does in that case).
pub mod elf {
    /// The dynamic section's facts.
    #[derive(Debug, Clone)]
    pub struct Dynamic {
        pub needed: Vec<String>,
        /// (file offset, length, text) of the runpath string.
        pub runpath: Option<(usize, usize, String)>,
    }

    fn u16_at(b: &[u8], at: usize) -> Result<u16, String> {
        b.get(at..at + 2)
            .map(|s| u16::from_le_bytes([s[0], s[1]]))
            .ok_or_else(|| "truncated ELF".to_string())
    }
    fn u64_at(b: &[u8], at: usize) -> Result<u64, String> {
        let s = b
            .get(at..at + 8)
            .ok_or_else(|| "truncated ELF".to_string())?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(u64::from_le_bytes(a))
    }
    fn cstr_at(b: &[u8], at: usize) -> Result<(usize, String), String> {
        let rest = b.get(at..).ok_or_else(|| "bad string offset".to_string())?;
        let len = rest
            .iter()
            .position(|&c| c == 0)
            .ok_or("unterminated string")?;
        Ok((len, String::from_utf8_lossy(&rest[..len]).into_owned()))
    }

    pub fn dynamic(b: &[u8]) -> Result<Dynamic, String> {
        if b.get(0..4) != Some(b"\x7fELF") || b.get(4) != Some(&2) || b.get(5) != Some(&1) {
            return Err("not a 64-bit little-endian ELF file".into());
        }
        let phoff = u64_at(b, 0x20)? as usize;
        let phentsize = u16_at(b, 0x36)? as usize;
        let phnum = u16_at(b, 0x38)? as usize;
        let mut loads = Vec::new();
        let mut dynamic = None;
        for i in 0..phnum {
            let ph = phoff + i * phentsize;
            let ty = u64_at(b, ph)? as u32;
            let offset = u64_at(b, ph + 8)?;
            let vaddr = u64_at(b, ph + 0x10)?;
            let filesz = u64_at(b, ph + 0x20)?;
            match ty {
                1 => loads.push((offset, vaddr, filesz)),
                2 => dynamic = Some((offset, filesz)),
                _ => {}
            }
        }
        let (doff, dsize) = dynamic.ok_or("no dynamic section")?;
        let mut strtab = None;
        let mut needed = Vec::new();
        let mut runpath = None;
        let mut at = doff as usize;
        while at + 16 <= (doff + dsize) as usize {
            let tag = u64_at(b, at)?;
            let val = u64_at(b, at + 8)?;
            match tag {
                0 => break,
                1 => needed.push(val),
                5 => strtab = Some(val),
                15 | 29 => runpath = Some(val),
                _ => {}
            }
            at += 16;
        }
        let strtab = strtab.ok_or("no DT_STRTAB")?;
        let file_off = loads
            .iter()
            .find(|(_, v, s)| strtab >= *v && strtab < v + s)
            .map(|(o, v, _)| (strtab - v + o) as usize)
            .ok_or("DT_STRTAB outside the loaded segments")?;
        let needed = needed
            .iter()
            .map(|&n| cstr_at(b, file_off + n as usize).map(|(_, s)| s))
            .collect::<Result<Vec<_>, _>>()?;
        let runpath = match runpath {
            Some(r) => {
                let at = file_off + r as usize;
                let (len, s) = cstr_at(b, at)?;
                Some((at, len, s))
            }
            None => None,
        };
        Ok(Dynamic { needed, runpath })
    }

    /// Overwrites the runpath with `$ORIGIN` (NUL-padded).
    pub fn set_runpath_origin(b: &mut [u8], d: &Dynamic) -> Result<(), String> {
        const ORIGIN: &[u8] = b"$ORIGIN";
        let (at, len, _) = d
            .runpath
            .as_ref()
            .ok_or("the library has no runpath to rewrite")?;
        if *len < ORIGIN.len() {
            return Err("the library's runpath is shorter than $ORIGIN".into());
        }
        b[*at..*at + ORIGIN.len()].copy_from_slice(ORIGIN);
        for x in &mut b[*at + ORIGIN.len()..*at + len] {
            *x = 0;
        }
        Ok(())
    }
}
