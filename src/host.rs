//! `DIR/host.toml`: the machine of each session of a run (its start and every resume):
//! the CPU, its logical CPUs, the kernels it runs ([`crate::model::vector_kernels`]) and
//! mbmpc's version. A run repeats bit for bit only on CPUs with the same kernels (each
//! sums in its own order, and the trajectories of a learning loop soon part), so results
//! compared across machines should be read with this file, and a resume on other kernels
//! is warned about.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// One session of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostSession {
    /// UTC, `YYYYMMDD-HHMMSS`.
    pub started: String,
    pub mbmpc: String,
    /// The CPU's model name (`/proc/cpuinfo`), or "unknown".
    pub cpu: String,
    pub logical_cpus: usize,
    pub vector_kernels: String,
}

#[derive(Debug, Default, Serialize, Deserialize)]
struct HostFile {
    #[serde(default)]
    session: Vec<HostSession>,
}

/// This machine, now.
pub fn this_host() -> HostSession {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    HostSession {
        started: crate::run::utc_stamp(),
        mbmpc: env!("CARGO_PKG_VERSION").into(),
        cpu,
        logical_cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
        vector_kernels: crate::model::vector_kernels().into(),
    }
}

/// Appends `session` to `dir/host.toml`. Returns a warning to print when the run's first
/// session ran other kernels, or when the file cannot be read as a host file (it is then
/// left as it is, and nothing is recorded).
pub fn record(dir: &Path, session: HostSession) -> std::io::Result<Option<String>> {
    let path = dir.join("host.toml");
    let mut file = match std::fs::read_to_string(&path) {
        Ok(text) => match toml::from_str::<HostFile>(&text) {
            Ok(f) => f,
            Err(e) => {
                return Ok(Some(format!(
                    "{}: not a host file ({}); this session is not recorded",
                    path.display(),
                    e.message()
                )))
            }
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => HostFile::default(),
        Err(e) => return Err(e),
    };
    let warning = file.session.first().and_then(|first| {
        (first.vector_kernels != session.vector_kernels).then(|| {
            format!(
                "this run started on {} kernels ({}) and continues on {} ({}): the iterations \
                 from here on will not repeat those of an uninterrupted run on the first machine",
                first.vector_kernels, first.cpu, session.vector_kernels, session.cpu
            )
        })
    });
    file.session.push(session);
    let text = toml::to_string(&file).map_err(std::io::Error::other)?;
    crate::fsutil::write_atomic(&path, text.as_bytes())?;
    Ok(warning)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(kernels: &str) -> HostSession {
        HostSession {
            vector_kernels: kernels.into(),
            ..this_host()
        }
    }

    #[test]
    fn sessions_accumulate_and_other_kernels_are_warned_about() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(record(dir.path(), session("avx512")).unwrap(), None);
        assert_eq!(record(dir.path(), session("avx512")).unwrap(), None);
        let w = record(dir.path(), session("avx2+fma"))
            .unwrap()
            .expect("a warning");
        assert!(w.contains("avx512") && w.contains("avx2+fma"), "{w}");
        let text = std::fs::read_to_string(dir.path().join("host.toml")).unwrap();
        let f: HostFile = toml::from_str(&text).unwrap();
        let kernels: Vec<&str> = f
            .session
            .iter()
            .map(|s| s.vector_kernels.as_str())
            .collect();
        assert_eq!(kernels, ["avx512", "avx512", "avx2+fma"]);
    }

    #[test]
    fn a_foreign_file_is_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("host.toml");
        std::fs::write(&path, "not = [toml").unwrap();
        let w = record(dir.path(), this_host()).unwrap().expect("a warning");
        assert!(w.contains("not a host file"), "{w}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "not = [toml");
    }
}
