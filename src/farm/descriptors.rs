//! The process's file descriptors: the soft limit raised to the hard one at start (systemd gives
//! 1 024 soft unless the unit says otherwise), and the room left for HTTP connections once a
//! reserve is kept for the spool, the printers and the workers, so that clients can never take
//! the descriptors a scan, a claim or a print needs.

use nix::sys::resource::{getrlimit, setrlimit, Resource};
use std::time::{Duration, Instant};

/// How often the accept loop recounts the descriptors the rest of the daemon holds.
const RECOUNT: Duration = Duration::from_millis(250);

/// Raise the soft open-file limit to the hard one; returns the soft limit before and after.
pub fn raise_limit() -> Result<(u64, u64), nix::Error> {
    let (soft, hard) = getrlimit(Resource::RLIMIT_NOFILE)?;
    if soft < hard {
        setrlimit(Resource::RLIMIT_NOFILE, hard, hard)?;
    }
    Ok((soft, getrlimit(Resource::RLIMIT_NOFILE)?.0))
}

/// [`raise_limit`] at the daemon's start, saying what it did.
pub fn raise_limit_logged() {
    match raise_limit() {
        Ok((was, now)) if now > was => {
            tracing::info!("open-file limit raised from {was} to {now} (the hard limit)")
        }
        Ok(_) => {}
        Err(e) => tracing::warn!("cannot raise the open-file limit to the hard one: {e}"),
    }
}

/// The soft open-file limit now (a very large or unlimited one counts as 2^20).
pub(crate) fn soft_limit() -> usize {
    getrlimit(Resource::RLIMIT_NOFILE).map_or(1024, |(soft, _)| soft.min(1 << 20) as usize)
}

/// Descriptors kept from HTTP clients out of `limit`: a quarter, at least 64 and at most 1 024.
pub(crate) fn reserve_of(limit: usize) -> usize {
    (limit / 4).clamp(64, 1024)
}

/// How many descriptors this process has open, where the system says (`/proc/self/fd`).
fn open_now() -> Option<usize> {
    // The directory's own descriptor is among those listed: it counts as one more in use.
    std::fs::read_dir("/proc/self/fd").ok().map(|d| d.count())
}

/// The descriptors HTTP connections may take: the limit, less the reserve, less what the rest
/// of the daemon holds (recounted at most every [`RECOUNT`]).
#[derive(Debug)]
pub(crate) struct Budget {
    limit: usize,
    reserve: usize,
    others: usize,
    counted: Option<Instant>,
}

impl Budget {
    /// A budget from the current soft limit.
    pub fn new() -> Self {
        Self::of_limit(soft_limit())
    }

    /// A budget for a soft limit of `limit`.
    pub fn of_limit(limit: usize) -> Self {
        Budget { limit, reserve: reserve_of(limit), others: 0, counted: None }
    }

    /// How many connections may be open in all, `live` of them open now.
    pub fn room_for_connections(&mut self, live: usize) -> usize {
        if self.counted.is_none_or(|t| t.elapsed() >= RECOUNT) {
            if let Some(n) = open_now() {
                self.others = n.saturating_sub(live);
            }
            self.counted = Some(Instant::now());
        }
        self.limit.saturating_sub(self.reserve + self.others)
    }

    /// The limit and the reserve, for the log.
    pub fn describe(&self) -> (usize, usize) {
        (self.limit, self.reserve)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reserve_is_a_quarter_within_bounds() {
        assert_eq!(reserve_of(1024), 256);
        assert_eq!(reserve_of(100), 64);
        assert_eq!(reserve_of(65536), 1024);
    }

    #[test]
    fn room_leaves_the_reserve_and_what_the_rest_holds() {
        let mut b = Budget::of_limit(1024);
        let open = open_now().unwrap();
        // No connections: everything open is the rest of the process's.
        let room = b.room_for_connections(0);
        assert!(room <= 1024 - 256 - (open - 1) && room + 64 > 1024 - 256 - open, "{room} with {open} open");
    }
}
