//! The local queue: one host's inbox is the queue, and a drop is claimed by moving it into work/
//! (renames that cannot clobber, under the job's lock), so two daemons on one folder take each job
//! once. It holds no leases: the job's lock in work/ is its hold for as long as the daemon lives.

use super::host::Lost;
use super::{JobQueue, QueueError, WorkingPrinter};
use crate::farm::intake::SizeCaps;
use crate::farm::spool::{ClaimedJob, Dropped, JobRecord, Spool};
use std::path::Path;

/// The queue of a single host (the default when `[queue]` names no database).
pub struct LocalQueue {
    spool: Spool,
}

impl LocalQueue {
    /// The queue of `spool`'s inbox.
    pub fn new(spool: Spool) -> Self {
        LocalQueue { spool }
    }
}

#[async_trait::async_trait]
impl JobQueue for LocalQueue {
    async fn intake(&self, ready: Vec<Dropped>, _caps: &SizeCaps) -> Vec<ClaimedJob> {
        let spool = self.spool.clone();
        let claimed = tokio::task::spawn_blocking(move || {
            let mut out = Vec::new();
            for d in ready {
                match spool.claim(&d) {
                    Ok(Some(job)) => out.push(job),
                    // Another daemon on the same folder moved it first.
                    Ok(None) => {}
                    Err(e) => tracing::error!("claiming {}: {e}", d.stem()),
                }
            }
            out
        })
        .await;
        claimed.unwrap_or_else(|e| {
            tracing::error!("claim task failed: {e}");
            Vec::new()
        })
    }

    async fn claim(&self, _working: &[WorkingPrinter], _want: usize) -> Vec<ClaimedJob> {
        Vec::new()
    }

    async fn claimable(&self) {
        std::future::pending::<()>().await
    }

    fn unstarted(&self) -> usize {
        0
    }

    async fn start_print(&self, _rec: &JobRecord, _printer: &str) -> Result<(), QueueError> {
        Ok(())
    }

    async fn keep_found(&self, _job: &mut ClaimedJob) -> bool {
        true
    }

    async fn retake(&self, _job: &ClaimedJob) -> Result<bool, QueueError> {
        Ok(true)
    }

    fn finished(&self, _rec: &JobRecord, _dir: &Path) {}

    fn take_lost(&self) -> Vec<Lost> {
        Vec::new()
    }

    async fn released(&self, _interrupted: &[String]) -> Vec<String> {
        Vec::new()
    }
}
