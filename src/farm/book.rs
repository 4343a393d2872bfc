//! The job book: every job this host holds between claim and its end, on one shelf per reason it
//! waits, under one lock.
//!
//! Architecture invariant: the book knows where each held job waits, never why a queue gave it
//! out; claims, leases and fencing stay behind [`super::queue::JobQueue`]. Moving a job between
//! shelves is one locked step, so no job is ever on two shelves or on none.

use super::spool::{ClaimedJob, Ending};
use std::collections::HashMap;
use std::sync::Mutex;
use tokio::sync::Notify;

#[derive(Default)]
struct Shelves {
    /// Sliced, waiting for a printer it fits, oldest first.
    ready: Vec<ClaimedJob>,
    /// Found printing at start, by printer name (lower case), until that printer proves its layer.
    recovering: HashMap<String, Vec<ClaimedJob>>,
    /// Stopped mid-print, waiting for the operator's retry or cancel.
    interrupted: Vec<ClaimedJob>,
    /// Detached at shutdown: held (their locks kept) for as long as this daemon lives.
    parked: Vec<ClaimedJob>,
    /// Ended, but their move to done/ or failed/ could not be completed yet (a full disk).
    unfinished: Vec<(ClaimedJob, Ending)>,
}

/// Every job this host holds, by why it waits.
#[derive(Default)]
pub(crate) struct JobBook {
    shelves: Mutex<Shelves>,
    ready_changed: Notify,
}

/// Take every job `pick` chooses out of `v`, keeping the others in order.
fn pick_out(v: &mut Vec<ClaimedJob>, mut pick: impl FnMut(&ClaimedJob) -> bool) -> Vec<ClaimedJob> {
    let (go, stay): (Vec<_>, Vec<_>) = v.drain(..).partition(|j| pick(j));
    *v = stay;
    go
}

impl JobBook {
    /// An empty book.
    pub fn new() -> Self {
        Self::default()
    }

    /// Shelve a sliced job for the printers, and wake them.
    pub fn ready(&self, job: ClaimedJob) {
        self.shelves.lock().unwrap().ready.push(job);
        self.ready_changed.notify_waiters();
    }

    /// Take the oldest ready job `fits` accepts.
    pub(crate) fn take_ready(&self, fits: impl Fn(&ClaimedJob) -> bool) -> Option<ClaimedJob> {
        let mut s = self.shelves.lock().unwrap();
        let k = s.ready.iter().position(fits)?;
        Some(s.ready.remove(k))
    }

    /// Take ready job `id` out (its lease went elsewhere).
    pub(crate) fn take_ready_id(&self, id: &str) -> Option<ClaimedJob> {
        self.take_ready(|j| j.id() == id)
    }

    /// Wait until a job is shelved ready (or the book is woken); callers bound it with a timeout.
    pub(crate) async fn ready_changed(&self) {
        self.ready_changed.notified().await
    }

    /// Wake everything waiting on [`JobBook::ready_changed`] (shutdown).
    pub fn wake(&self) {
        self.ready_changed.notify_waiters();
    }

    /// Shelve a job found printing on `printer` at start.
    pub(crate) fn recovering(&self, printer: &str, job: ClaimedJob) {
        self.shelves.lock().unwrap().recovering.entry(printer.to_lowercase()).or_default().push(job);
    }

    /// Take the jobs found printing on `printer`.
    pub(crate) fn take_recovering(&self, printer: &str) -> Vec<ClaimedJob> {
        self.shelves.lock().unwrap().recovering.remove(&printer.to_lowercase()).unwrap_or_default()
    }

    /// Shelve an interrupted job until the operator decides.
    pub fn interrupted(&self, job: ClaimedJob) {
        self.shelves.lock().unwrap().interrupted.push(job);
    }

    /// Take the interrupted jobs `pick` chooses (those with a retry request).
    pub(crate) fn take_interrupted(&self, pick: impl FnMut(&ClaimedJob) -> bool) -> Vec<ClaimedJob> {
        pick_out(&mut self.shelves.lock().unwrap().interrupted, pick)
    }

    /// The ids of the interrupted jobs.
    pub(crate) fn interrupted_ids(&self) -> Vec<String> {
        self.shelves.lock().unwrap().interrupted.iter().map(|j| j.id().to_string()).collect()
    }

    /// Hold a job detached at shutdown for as long as the daemon lives.
    pub(crate) fn park(&self, job: ClaimedJob) {
        self.shelves.lock().unwrap().parked.push(job);
    }

    /// Shelve a job whose move to done/ or failed/ must be tried again.
    pub(crate) fn unfinished(&self, job: ClaimedJob, ending: Ending) {
        self.shelves.lock().unwrap().unfinished.push((job, ending));
    }

    /// Take every job whose move must be tried again.
    pub(crate) fn take_unfinished(&self) -> Vec<(ClaimedJob, Ending)> {
        std::mem::take(&mut self.shelves.lock().unwrap().unfinished)
    }

    /// Take the ready and interrupted jobs `pick` chooses (those the operator cancelled).
    pub(crate) fn take_cancelled(&self, mut pick: impl FnMut(&ClaimedJob) -> bool) -> Vec<ClaimedJob> {
        let mut s = self.shelves.lock().unwrap();
        let mut gone = pick_out(&mut s.ready, &mut pick);
        gone.extend(pick_out(&mut s.interrupted, &mut pick));
        gone
    }

    /// How many jobs are on each shelf: ready, recovering, interrupted, parked, unfinished.
    #[cfg(test)]
    fn counts(&self) -> [usize; 5] {
        let s = self.shelves.lock().unwrap();
        [
            s.ready.len(),
            s.recovering.values().map(Vec::len).sum(),
            s.interrupted.len(),
            s.parked.len(),
            s.unfinished.len(),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::farm::spool::{JobState, Spool};

    fn held(spool: &Spool, id: &str) -> ClaimedJob {
        spool.hold_shared(id, id, &[("a.png".into(), b"x".to_vec())]).unwrap()
    }

    #[test]
    fn a_job_moves_between_shelves_and_is_never_on_two() {
        let tmp = tempfile::tempdir().unwrap();
        let spool = Spool::open(tmp.path()).unwrap();
        let book = JobBook::new();
        for id in ["a", "b", "c"] {
            book.ready(held(&spool, id));
        }
        // Oldest first among those that fit.
        let b = book.take_ready(|j| j.id() != "a").unwrap();
        assert_eq!(b.id(), "b");
        assert_eq!(book.counts(), [2, 0, 0, 0, 0]);
        book.interrupted(b);
        assert_eq!(book.counts(), [2, 0, 1, 0, 0]);
        assert_eq!(book.interrupted_ids(), ["b"]);
        // Cancel picks from ready and interrupted alike.
        let gone = book.take_cancelled(|j| j.id() == "b" || j.id() == "c");
        let mut ids: Vec<_> = gone.iter().map(|j| j.id().to_string()).collect();
        ids.sort();
        assert_eq!(ids, ["b", "c"]);
        assert_eq!(book.counts(), [1, 0, 0, 0, 0]);
        assert!(book.take_ready_id("c").is_none());
        let a = book.take_ready_id("a").unwrap();
        book.recovering("Vat-1", a);
        assert!(book.take_recovering("vat-2").is_empty());
        let a = book.take_recovering("VAT-1").pop().unwrap();
        assert_eq!(a.record.state, JobState::Claimed);
        book.unfinished(a, Ending::Done);
        assert_eq!(book.counts(), [0, 0, 0, 0, 1]);
        assert_eq!(book.take_unfinished().len(), 1);
        assert_eq!(book.counts(), [0; 5]);
    }
}
