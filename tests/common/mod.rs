//! Shared helpers for the integration tests (`mod common;`): an LCM URL of the test's
//! own, a child-process guard that kills and reaps on drop and prints the child's log when
//! a test fails, and waits that always have a timeout.
#![allow(dead_code)]

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::thread;
use std::time::{Duration, Instant};

/// How often the waits below poll.
pub const POLL: Duration = Duration::from_millis(10);

static URL_COUNTER: AtomicU32 = AtomicU32::new(0);

/// A `udpm://…?ttl=0` URL on a port of this test's own: derived from the process id (so
/// test binaries running side by side differ) and a per-process counter (so tests in one
/// binary differ). Each pid gets a block of 32 ports in 10000..58000.
pub fn unique_lcm_url() -> String {
    let n = URL_COUNTER.fetch_add(1, Ordering::Relaxed) % 32;
    let port = 10_000 + (std::process::id() % 1_500) * 32 + n;
    format!("udpm://239.255.76.67:{port}?ttl=0")
}

/// Polls `cond` every [`POLL`] until it holds or `timeout` passes; returns whether it held.
pub fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        thread::sleep(POLL);
    }
}

/// Waits for `child` to exit for at most `timeout`; `Ok(None)` if it is still running.
pub fn wait_with_timeout(
    child: &mut Child,
    timeout: Duration,
) -> std::io::Result<Option<ExitStatus>> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(status) = child.try_wait()? {
            return Ok(Some(status));
        }
        if Instant::now() >= deadline {
            return Ok(None);
        }
        thread::sleep(POLL);
    }
}

/// A child process whose stdout and stderr go to a log file. On drop it is killed and
/// reaped; if the test is panicking, its log is printed to stderr first.
pub struct ChildGuard {
    name: String,
    child: Child,
    log_path: PathBuf,
    // Keeps the log's directory alive as long as the guard.
    _dir: tempfile::TempDir,
}

impl ChildGuard {
    /// Spawns `cmd` with stdin closed and stdout+stderr captured into one log file.
    pub fn spawn(name: &str, mut cmd: Command) -> std::io::Result<ChildGuard> {
        let dir = tempfile::Builder::new().prefix("mbmpc-child-").tempdir()?;
        let log_path = dir.path().join(format!("{name}.log"));
        let log = File::create(&log_path)?;
        let child = cmd
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .map_err(|e| {
                std::io::Error::new(e.kind(), format!("spawning {name} ({cmd:?}): {e}"))
            })?;
        Ok(ChildGuard {
            name: name.to_string(),
            child,
            log_path,
            _dir: dir,
        })
    }

    /// The child's name as given to [`ChildGuard::spawn`].
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The child's process id.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Where the child's output goes.
    pub fn log_path(&self) -> &Path {
        &self.log_path
    }

    /// Everything the child has written so far (lossy UTF-8).
    pub fn log(&self) -> String {
        let mut bytes = Vec::new();
        if let Ok(mut f) = File::open(&self.log_path) {
            let _ = f.read_to_end(&mut bytes);
        }
        String::from_utf8_lossy(&bytes).into_owned()
    }

    /// The log framed with the child's name, for a panic message.
    pub fn log_report(&self) -> String {
        format!(
            "----- {} log ({}) -----\n{}\n----- end of {} log -----",
            self.name,
            self.log_path.display(),
            self.log(),
            self.name
        )
    }

    /// Waits until a line of the log contains `needle`, at most `timeout`. Fails early,
    /// with the log, if the child exits first.
    pub fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> Result<(), String> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.log().lines().any(|l| l.contains(needle)) {
                return Ok(());
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                // It may have printed the line just before exiting.
                if self.log().lines().any(|l| l.contains(needle)) {
                    return Ok(());
                }
                return Err(format!(
                    "{} exited ({status}) before printing {needle:?}\n{}",
                    self.name,
                    self.log_report()
                ));
            }
            if Instant::now() >= deadline {
                return Err(format!(
                    "{} did not print {needle:?} within {timeout:?}\n{}",
                    self.name,
                    self.log_report()
                ));
            }
            thread::sleep(POLL);
        }
    }

    /// Has the child exited? `None` while it runs.
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// Waits for the child to exit for at most `timeout`.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        wait_with_timeout(&mut self.child, timeout).ok().flatten()
    }

    /// Waits for the child to exit with success within `timeout`; the error carries the
    /// exit status (or the timeout) and the log.
    pub fn expect_success(&mut self, timeout: Duration) -> Result<(), String> {
        match self.wait_timeout(timeout) {
            Some(s) if s.success() => Ok(()),
            Some(s) => Err(format!("{} failed ({s})\n{}", self.name, self.log_report())),
            None => Err(format!(
                "{} still running after {timeout:?}\n{}",
                self.name,
                self.log_report()
            )),
        }
    }

    /// Kills the child (if running) and reaps it.
    pub fn kill(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
        }
        let _ = wait_with_timeout(&mut self.child, Duration::from_secs(5));
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.kill();
        if thread::panicking() {
            eprintln!("{}", self.log_report());
        }
    }
}

/// The pids of a process's children.
pub fn children_of(pid: u32) -> Vec<u32> {
    let path = format!("/proc/{pid}/task/{pid}/children");
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect()
}

/// Whether a process is running (a zombie has exited).
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

/// `mbmpc run CONFIG --out OUT --quiet --no-report --set lcm.url="URL"`.
pub fn mbmpc_run(config: &Path, out: &Path, url: &str) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg(config)
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .arg("--no-report")
        .arg("--set")
        .arg(format!("lcm.url=\"{url}\""));
    cmd
}
