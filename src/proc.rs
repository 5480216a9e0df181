//! What every mbmpc process loop shares: the LCM handle with the run's channels, the
//! liveness heartbeat (`process_status_t`), clocks, and the stop flag set by SIGINT and
//! SIGTERM.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};

use crate::config::{Channels, Config};
use crate::lcm::transport::Lcm;
use crate::msg::process_status_t;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Installs SIGINT/SIGTERM handlers that only set the stop flag; loops poll `stopping()`.
pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// True once SIGINT or SIGTERM arrived.
pub fn stopping() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Wall clock in microseconds since the Unix epoch.
pub fn now_us() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as i64)
        .unwrap_or(0)
}

/// Opens LCM at the config's URL (or the default) for a process of the run.
pub fn open_lcm(config: &Config) -> Result<Lcm> {
    let url = lcm_url(config);
    Lcm::new(Some(&url)).with_context(|| format!("opening LCM at {url}"))
}

/// The URL a process of the run opens: the config's (or `LCM_DEFAULT_URL`, or the
/// default), with [`RECEIVE_BUFFER`] unless it sets a receive buffer of its own.
pub fn lcm_url(config: &Config) -> String {
    let url = crate::lcm::transport::resolve_url(config.lcm.url.as_deref());
    with_recv_buf(&url, RECEIVE_BUFFER)
}

/// The receive buffer of every process's socket, bytes (liblcm's `recv_buf_size`, which
/// the kernel caps at net.core.rmem_max), unless the URL sets one. Every socket on the
/// run's port receives all of its traffic, and a process that falls behind a plant
/// running as fast as its CPU loses what overflows: the default 208 KiB held about 50 of
/// the insertion task's steps with `[model] substate_samples = 4`, and on two busy cores
/// the logger lost states (a gap) or an episode's last state (a run waiting for its
/// report), the other processes' sockets overflowed too.
pub const RECEIVE_BUFFER: usize = 8 << 20;

/// `url` with `recv_buf_size=bytes` added, unless it is not a `udpm://` URL or already
/// sets one.
fn with_recv_buf(url: &str, bytes: usize) -> String {
    if !url.starts_with("udpm://") || url.contains("recv_buf_size=") {
        return url.to_string();
    }
    let sep = if url.contains('?') { '&' } else { '?' };
    format!("{url}{sep}recv_buf_size={bytes}")
}

/// Publishes READY at start, then a heartbeat about once a second, and EXITING or ERROR
/// at the end.
pub struct Heartbeat {
    role: String,
    channel: String,
    last: Instant,
    period: Duration,
}

impl Heartbeat {
    pub fn start(lcm: &Lcm, channels: &Channels, role: &str) -> Heartbeat {
        let hb = Heartbeat {
            role: role.to_string(),
            channel: channels.process.clone(),
            last: Instant::now(),
            period: Duration::from_millis(1000),
        };
        hb.send(lcm, process_status_t::STATE_READY, "");
        hb
    }

    fn send(&self, lcm: &Lcm, state: i8, message: &str) {
        let msg = process_status_t {
            utime: now_us(),
            process: self.role.clone(),
            pid: std::process::id() as i32,
            state,
            message: message.to_string(),
        };
        if let Err(e) = lcm.publish(&self.channel, &msg) {
            eprintln!("{}: cannot publish heartbeat: {e}", self.role);
        }
    }

    /// Sends a heartbeat when one is due.
    pub fn tick(&mut self, lcm: &Lcm) {
        if self.last.elapsed() >= self.period {
            self.last = Instant::now();
            self.send(lcm, process_status_t::STATE_READY, "");
        }
    }

    pub fn exiting(&self, lcm: &Lcm) {
        self.send(lcm, process_status_t::STATE_EXITING, "");
    }

    pub fn error(&self, lcm: &Lcm, message: &str) {
        self.send(lcm, process_status_t::STATE_ERROR, message);
    }
}

/// One turn of a process loop: handles traffic for up to `wait` (everything already
/// queued too) and sends a heartbeat when due. Returns false once a stop was signalled.
pub fn turn(lcm: &mut Lcm, hb: &mut Heartbeat, wait: Duration) -> Result<bool> {
    if stopping() {
        return Ok(false);
    }
    lcm.handle_timeout(wait)?;
    lcm.drain()?;
    hb.tick(lcm);
    Ok(true)
}

/// Runs a process body and reports a failure on the process channel before returning it.
pub fn report_errors(lcm: &Lcm, hb: &Heartbeat, result: Result<()>) -> Result<()> {
    match &result {
        Ok(()) => hb.exiting(lcm),
        Err(e) => hb.error(lcm, &format!("{e:#}")),
    }
    result
}

#[cfg(test)]
mod tests {
    use super::with_recv_buf;

    #[test]
    fn recv_buf_is_added_to_udpm_urls_that_do_not_set_one() {
        let b = 1 << 20;
        assert_eq!(
            with_recv_buf("udpm://239.255.76.67:7667?ttl=0", b),
            "udpm://239.255.76.67:7667?ttl=0&recv_buf_size=1048576"
        );
        assert_eq!(
            with_recv_buf("udpm://239.255.76.67:7667", b),
            "udpm://239.255.76.67:7667?recv_buf_size=1048576"
        );
        let set = "udpm://239.255.76.67:7667?ttl=0&recv_buf_size=4096";
        assert_eq!(with_recv_buf(set, b), set);
        assert_eq!(with_recv_buf("memq://", b), "memq://");
    }
}
