//! FMI co-simulation: the MPC controller and the MuJoCo plant of a task as Co-Simulation
//! FMUs for FMI 2.0 and 3.0. The FMI-independent core lives here (the variables, the FMI
//! state machine, the two slaves over [`crate::controller::Controller`] and
//! [`crate::sim::plant::Plant`], the packager); the C-ABI shims, one per FMI version, are
//! the `mbmpc_fmu` cdylib in `src/fmu/cabi/` (a Cargo example, so that the normal build
//! does not link it). See docs/fmi.md.

pub mod cli;
pub mod controller;
pub mod instance;
pub mod package;
pub mod plant;
pub mod vars;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Which side of the loop an FMU is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// The MPC controller: state in, torques out.
    Controller,
    /// The MuJoCo plant: torques in, state out.
    Plant,
}

/// `resources/mbmpc-fmu.json`: what the shared library needs to know to become this FMU.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Controller or plant.
    pub kind: Kind,
    /// FMI major version of the modelDescription (2 or 3).
    pub fmi: u8,
    /// The GUID (2.0) / instantiationToken (3.0) of the modelDescription.
    pub token: String,
    /// The task config inside resources/.
    pub config: String,
    /// The MJCF inside resources/.
    pub mjcf: String,
    /// The model file inside resources/ (controller only).
    pub model: Option<String>,
}

/// The file name of the manifest in resources/.
pub const MANIFEST: &str = "mbmpc-fmu.json";

/// What can go wrong building or packaging an FMU.
#[derive(Debug, thiserror::Error)]
pub enum FmuError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Plant(#[from] crate::sim::plant::PlantError),
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
}

impl FmuError {
    pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> FmuError + '_ {
        move |source| FmuError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Decodes a `file:` URI (FMI 2.0's `fmuResourceLocation`, percent-encoded) or returns a
/// plain path as it is (FMI 3.0's `resourcePath`).
pub fn path_from_location(location: &str) -> Result<PathBuf, String> {
    let rest = match location.strip_prefix("file:") {
        None => return Ok(PathBuf::from(location)),
        Some(r) => r,
    };
    // file:///p, file://localhost/p, file:/p
    let path = if let Some(r) = rest.strip_prefix("//") {
        match r.find('/') {
            Some(0) => r,
            Some(i) if &r[..i] == "localhost" => &r[i..],
            _ => return Err(format!("unsupported file URI host in `{location}`")),
        }
    } else {
        rest
    };
    let bytes = path.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = bytes
                .get(i + 1..i + 3)
                .and_then(|h| std::str::from_utf8(h).ok())
                .and_then(|h| u8::from_str_radix(h, 16).ok())
                .ok_or_else(|| format!("bad percent escape in `{location}`"))?;
            out.push(hex);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    use std::os::unix::ffi::OsStringExt;
    Ok(PathBuf::from(std::ffi::OsString::from_vec(out)))
}

/// The resources folder of the FMU whose shared library holds this code: the library is
/// `<fmu>/binaries/<platform>/<id>.so`, so resources are `<fmu>/resources` (used when an
/// FMI 3.0 master passes a NULL resourcePath).
pub fn resources_beside_library() -> Option<PathBuf> {
    let mut info = libc::Dl_info {
        dli_fname: std::ptr::null(),
        dli_fbase: std::ptr::null_mut(),
        dli_sname: std::ptr::null(),
        dli_saddr: std::ptr::null_mut(),
    };
    let addr = resources_beside_library as *const libc::c_void;
    // SAFETY: dladdr only reads the loader's tables and fills `info`.
    let found = unsafe { libc::dladdr(addr, &mut info) };
    if found == 0 || info.dli_fname.is_null() {
        return None;
    }
    // SAFETY: dladdr returned a NUL-terminated path owned by the loader.
    let lib = unsafe { std::ffi::CStr::from_ptr(info.dli_fname) };
    let lib = PathBuf::from(lib.to_string_lossy().into_owned());
    let lib = std::fs::canonicalize(&lib).unwrap_or(lib);
    Some(lib.parent()?.parent()?.parent()?.join("resources"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_uris_decode() {
        assert_eq!(
            path_from_location("file:///tmp/a%20b/resources").unwrap(),
            PathBuf::from("/tmp/a b/resources")
        );
        assert_eq!(
            path_from_location("file:/tmp/x").unwrap(),
            PathBuf::from("/tmp/x")
        );
        assert_eq!(
            path_from_location("file://localhost/tmp/x").unwrap(),
            PathBuf::from("/tmp/x")
        );
        assert_eq!(
            path_from_location("/plain/path/").unwrap(),
            PathBuf::from("/plain/path/")
        );
        assert!(path_from_location("file:///bad%2").is_err());
        assert!(path_from_location("file://host/x").is_err());
    }
}
