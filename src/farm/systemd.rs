//! systemd integration: READY/STATUS/STOPPING notifications and a watchdog that only pings while
//! the loops doing the work are alive.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Send a notification to the service manager (a no-op without `NOTIFY_SOCKET`).
///
/// Never blocks: `sd_notify::notify` sends on a blocking socket, and a manager that stops reading
/// (a full receive queue) would then freeze the runtime thread that reports, shutdown included.
/// A message that finds the queue full is dropped; the next status or heartbeat follows soon.
pub fn notify(states: &[sd_notify::NotifyState<'_>]) {
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return;
    };
    let msg: String = states.iter().map(|s| format!("{s}\n")).collect();
    if let Err(e) = send_nonblocking(&path, msg.as_bytes()) {
        tracing::debug!("sd_notify: {e}");
    }
}

fn send_nonblocking(path: &std::ffi::OsStr, msg: &[u8]) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    use std::os::unix::net::{SocketAddr, UnixDatagram};
    let sock = UnixDatagram::unbound()?;
    sock.set_nonblocking(true)?;
    let bytes = path.as_bytes();
    let addr = match bytes.strip_prefix(b"@") {
        // An abstract socket, as systemd may pass in containers.
        Some(name) => {
            use std::os::linux::net::SocketAddrExt;
            SocketAddr::from_abstract_name(name)?
        }
        None => SocketAddr::from_pathname(std::path::Path::new(path))?,
    };
    sock.send_to_addr(msg, &addr)?;
    Ok(())
}

/// Heartbeats of the working loops. WATCHDOG=1 goes out only when every registered loop beat within
/// the watchdog period, so a wedged printer task or scanner gets the service restarted.
#[derive(Debug, Default)]
pub(crate) struct Heartbeats {
    beats: Mutex<HashMap<String, Instant>>,
}

impl Heartbeats {
    /// Loop `name` is alive (registers it on first call).
    pub(crate) fn beat(&self, name: &str) {
        self.beats.lock().unwrap().insert(name.to_string(), Instant::now());
    }

    /// Loop `name` ended on purpose; stop expecting beats from it.
    pub(crate) fn retire(&self, name: &str) {
        self.beats.lock().unwrap().remove(name);
    }

    /// Loops that have not beaten within `period`.
    pub fn stale(&self, period: Duration) -> Vec<String> {
        let now = Instant::now();
        let mut v: Vec<String> = self
            .beats
            .lock()
            .unwrap()
            .iter()
            .filter(|(_, t)| now.duration_since(**t) > period)
            .map(|(n, _)| n.clone())
            .collect();
        v.sort();
        v
    }
}

/// The watchdog period systemd asked for (`WATCHDOG_USEC`), if any.
pub(crate) fn watchdog_period() -> Option<Duration> {
    sd_notify::watchdog_enabled()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_loops_are_named() {
        let h = Heartbeats::default();
        h.beat("scan");
        h.beat("printer:a");
        // 5× margins both ways: "printer:a" is 500 ms old against a 100 ms limit, "scan" is checked
        // at once after its beat and would need a 100 ms stall to look stale.
        std::thread::sleep(Duration::from_millis(500));
        h.beat("scan");
        assert_eq!(h.stale(Duration::from_millis(100)), vec!["printer:a".to_string()]);
        h.retire("printer:a");
        assert!(h.stale(Duration::from_millis(100)).is_empty());
    }

    #[test]
    fn a_manager_that_stops_reading_never_blocks_the_sender() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("notify.sock");
        let reader = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        // Far more than a datagram queue holds; a blocking send would hang here.
        let t = Instant::now();
        for _ in 0..10_000 {
            send_nonblocking(path.as_os_str(), b"STATUS=a fairly long status line for the queue\n").ok();
        }
        assert!(t.elapsed() < Duration::from_secs(5));
        let mut buf = [0u8; 128];
        let n = reader.recv(&mut buf).unwrap();
        assert!(buf[..n].starts_with(b"STATUS="));
        // The message format systemd expects.
        let msg: String = [sd_notify::NotifyState::Ready, sd_notify::NotifyState::Status("x")]
            .iter()
            .map(|s| format!("{s}\n"))
            .collect();
        assert_eq!(msg, "READY=1\nSTATUS=x\n");
    }
}
