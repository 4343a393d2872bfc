//! systemd integration: READY/STATUS/STOPPING notifications and a watchdog that only pings while
//! the loops doing the work are alive.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Send a notification to the service manager (a no-op without `NOTIFY_SOCKET`).
pub fn notify(states: &[sd_notify::NotifyState<'_>]) {
    if let Err(e) = sd_notify::notify(states) {
        tracing::debug!("sd_notify: {e}");
    }
}

/// Heartbeats of the working loops. WATCHDOG=1 goes out only when every registered loop beat within
/// the watchdog period, so a wedged printer task or scanner gets the service restarted.
#[derive(Debug, Default)]
pub struct Heartbeats {
    beats: Mutex<HashMap<String, Instant>>,
}

impl Heartbeats {
    /// Loop `name` is alive (registers it on first call).
    pub fn beat(&self, name: &str) {
        self.beats.lock().unwrap().insert(name.to_string(), Instant::now());
    }

    /// Loop `name` ended on purpose; stop expecting beats from it.
    pub fn retire(&self, name: &str) {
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
pub fn watchdog_period() -> Option<Duration> {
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
        std::thread::sleep(Duration::from_millis(30));
        h.beat("scan");
        assert_eq!(h.stale(Duration::from_millis(20)), vec!["printer:a".to_string()]);
        h.retire("printer:a");
        assert!(h.stale(Duration::from_millis(20)).is_empty());
    }
}
