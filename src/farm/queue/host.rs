//! One host's side of the shared queue: the leases it holds (each also in its job's folder, so a
//! restart can name its epoch), the mirror that writes its jobs' states under those leases in the
//! order they happened, and the renewal that finds the leases it lost.

use super::{Claimed, JobQueue, Lease, QueueError, SharedQueue, StateWrite, Submitted, WorkingPrinter};
use crate::farm::config::JobSettings;
use crate::farm::intake::{read_capped, SizeCaps};
use crate::farm::spool::{ClaimedJob, Dropped, JobRecord, JobState, Mirror, Spool};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, Notify};
use tokio_util::sync::CancellationToken;

/// The file in a job's folder that holds its lease epoch.
pub(crate) const LEASE_FILE: &str = "lease";

#[derive(Clone, Debug)]
struct Held {
    epoch: i64,
    /// Its print began (an expiry interrupts it instead of freeing it).
    started: bool,
    /// Local state last mirrored.
    state: JobState,
    dir: PathBuf,
    /// Which span of the job's life here the mirrored states belong to: an operator's retry begins
    /// a new one, and a state from an earlier span is never written (it would end the new lease).
    era: u64,
}

struct Write {
    job: String,
    write: StateWrite,
    /// Ends the lease once written (done, failed, interrupted).
    last: bool,
    /// The job's era when the state was recorded.
    era: u64,
    reply: Option<oneshot::Sender<Result<(), QueueError>>>,
}

/// What a host does when it finds a lease lost.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Lost {
    /// Not started: another host may have it; drop the local copy before printing.
    Unstarted(String),
    /// Started and taken back under a new epoch: the print goes on.
    Retaken(String),
    /// Started, and an operator retried it elsewhere (or it ended): stop the local print.
    Gone(String),
}

/// A host's leases and the task that mirrors its jobs' states into the queue.
pub struct HostQueue {
    /// The database.
    pub queue: SharedQueue,
    /// Where claimed jobs are held.
    spool: Spool,
    /// This host queue itself, for the mirror hooks its jobs carry.
    me: Weak<HostQueue>,
    held: Mutex<HashMap<String, Held>>,
    tx: mpsc::UnboundedSender<Write>,
    rx: Mutex<Option<mpsc::UnboundedReceiver<Write>>>,
    /// Woken by NOTIFY and by anything that frees a printer.
    pub wake: Arc<Notify>,
    up: AtomicBool,
    /// Lost leases the scheduler has yet to act on.
    lost: Mutex<Vec<Lost>>,
    /// The next era to hand out (from 1; 0 means no lease).
    eras: AtomicU64,
}

fn write_of(rec: &JobRecord, note: &str) -> StateWrite {
    StateWrite {
        state: rec.state.as_str().to_string(),
        printer: rec.printer.clone(),
        layers: rec.layers,
        last_layer: rec.last_finished_layer,
        copies_done: rec.copies_done,
        error: rec.error.as_ref().map(|e| e.to_string()),
        outputs: None,
        note: note.to_string(),
    }
}

/// Files under `dir` (two levels) with their sizes, as paths.
fn outputs_of(dir: &Path) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    let mut stack = vec![(dir.to_path_buf(), 0)];
    while let Some((d, depth)) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else { continue };
        for e in rd.filter_map(|e| e.ok()) {
            let Ok(m) = e.metadata() else { continue };
            if m.is_dir() && depth < 1 {
                stack.push((e.path(), depth + 1));
            } else if m.is_file() {
                out.push((e.path().display().to_string(), m.len()));
            }
        }
    }
    out.sort();
    out
}

impl HostQueue {
    /// A host on `queue` holding its jobs in `spool`, holding nothing yet.
    pub fn new(queue: SharedQueue, spool: Spool) -> Arc<Self> {
        let (tx, rx) = mpsc::unbounded_channel();
        Arc::new_cyclic(|me| HostQueue {
            queue,
            spool,
            me: me.clone(),
            held: Mutex::new(HashMap::new()),
            tx,
            rx: Mutex::new(Some(rx)),
            wake: Arc::new(Notify::new()),
            up: AtomicBool::new(true),
            lost: Mutex::new(Vec::new()),
            eras: AtomicU64::new(1),
        })
    }

    /// Note whether the database answered (logged once per change).
    pub(crate) fn set_up(&self, up: bool, why: &dyn std::fmt::Display) {
        if self.up.swap(up, Ordering::Relaxed) != up {
            if up {
                tracing::info!("queue database is back; claiming again");
            } else {
                tracing::error!(
                    "queue database unreachable: {why}; printing what this host holds, claiming nothing until it is back"
                );
            }
        }
    }

    /// Hold `lease` for the job in `dir`, remembering its epoch there; a job held already keeps its
    /// era (a lease taken back mid-print goes on with the same print).
    pub fn hold(&self, lease: &Lease, dir: &Path, state: JobState, started: bool) {
        let _ = crate::farm::spool::write_atomic(&dir.join(LEASE_FILE), lease.epoch.to_string().as_bytes());
        let mut held = self.held.lock().unwrap();
        let era = held.get(&lease.job).map_or_else(|| self.eras.fetch_add(1, Ordering::Relaxed), |h| h.era);
        held.insert(
            lease.job.clone(),
            Held { epoch: lease.epoch, started, state, dir: dir.to_path_buf(), era },
        );
    }

    /// The era of a held job.
    fn era_of(&self, job: &str) -> Option<u64> {
        self.held.lock().unwrap().get(job).map(|h| h.era)
    }

    /// The lease epoch recorded in a job's folder by [`HostQueue::hold`].
    pub(crate) fn recorded_epoch(dir: &Path) -> Option<i64> {
        std::fs::read_to_string(dir.join(LEASE_FILE)).ok()?.trim().parse().ok()
    }

    /// Whether this host holds a lease on `job`.
    pub fn holds(&self, job: &str) -> bool {
        self.held.lock().unwrap().contains_key(job)
    }

    /// Leases held on jobs whose print has not begun (each waits for one of this host's printers).
    pub fn unstarted(&self) -> usize {
        self.held.lock().unwrap().values().filter(|h| !h.started).count()
    }

    /// Mirror a saved record (done and failed go through [`HostQueue::finished`]).
    pub fn mirror(&self, rec: &JobRecord, note: &str) {
        if matches!(rec.state, JobState::Done | JobState::Failed) {
            return;
        }
        let mut held = self.held.lock().unwrap();
        let Some(h) = held.get_mut(&rec.id) else { return };
        h.state = rec.state;
        let last = rec.state == JobState::Interrupted;
        let era = h.era;
        let _ =
            self.tx.send(Write { job: rec.id.clone(), write: write_of(rec, note), last, era, reply: None });
    }

    /// The job ended in `dir` (done/ or failed/): record its outputs and end the lease.
    pub fn finished(&self, rec: &JobRecord, dir: &Path) {
        let Some(era) = self.era_of(&rec.id) else { return };
        let mut w = write_of(rec, "");
        w.outputs = Some(outputs_of(dir));
        let _ = self.tx.send(Write { job: rec.id.clone(), write: w, last: true, era, reply: None });
    }

    /// Record, and wait for the database to accept, that `rec`'s print starts on `printer`: the only
    /// write a print waits for, so a host without its lease never starts one.
    pub async fn start_print(&self, rec: &JobRecord, printer: &str) -> Result<(), QueueError> {
        let (reply, answer) = oneshot::channel();
        let mut w = write_of(rec, &format!("printing on {printer}"));
        w.state = JobState::Printing.as_str().to_string();
        w.printer = Some(printer.to_string());
        // Eras start at 1, so a job this host holds no lease on (era 0) is refused by the mirror.
        let era = self.era_of(&rec.id).unwrap_or(0);
        let _ = self.tx.send(Write { job: rec.id.clone(), write: w, last: false, era, reply: Some(reply) });
        let r = answer.await.unwrap_or_else(|_| Err(self.no_lease(&rec.id, "printing")));
        if r.is_ok() {
            if let Some(h) = self.held.lock().unwrap().get_mut(&rec.id) {
                h.started = true;
                h.state = JobState::Printing;
            }
        }
        r
    }

    fn no_lease(&self, job: &str, state: &str) -> QueueError {
        QueueError::NotHeld { job: job.into(), state: state.into() }
    }

    /// Let every save of `job`'s record tell the queue what it says.
    fn attach(&self, job: &mut ClaimedJob) {
        let me = self.me.clone();
        job.set_mirror(Mirror(Arc::new(move |rec| {
            if let Some(hq) = me.upgrade() {
                let note = rec.history.last().map_or("", |t| t.note.as_str());
                hq.mirror(rec, note);
            }
        })));
    }

    /// Hold a job claimed from the queue in work/.
    async fn take_claimed(&self, c: Claimed) -> Option<ClaimedJob> {
        let spool = self.spool.clone();
        let (id, stem, files) = (c.lease.job.clone(), c.stem, c.files);
        let held = tokio::task::spawn_blocking(move || spool.hold_shared(&id, &stem, &files)).await;
        match held {
            Ok(Ok(mut job)) => {
                self.hold(&c.lease, &job.dir, JobState::Claimed, false);
                self.attach(&mut job);
                tracing::info!(job = job.id(), epoch = c.lease.epoch, "claimed from the farm's queue");
                job.log(&format!("claimed from the farm's queue under lease epoch {}", c.lease.epoch));
                Some(job)
            }
            // Its lease runs out and another host (or this one) takes it again.
            Ok(Err(e)) => {
                tracing::error!(job = %c.lease.job, "cannot hold the claimed job here: {e}");
                None
            }
            Err(e) => {
                tracing::error!(job = %c.lease.job, "cannot hold the claimed job here: {e}");
                None
            }
        }
    }

    /// Lost leases found since the last call.
    pub(crate) fn take_lost(&self) -> Vec<Lost> {
        std::mem::take(&mut *self.lost.lock().unwrap())
    }

    /// A lease of this host was superseded: take a started job back, drop an unstarted one.
    async fn on_lost(&self, job: &str) -> Option<i64> {
        let h = self.held.lock().unwrap().get(job).cloned()?;
        if !h.started {
            self.held.lock().unwrap().remove(job);
            tracing::warn!(job, "lease lost before the print began; the job is another host's now");
            self.lost.lock().unwrap().push(Lost::Unstarted(job.to_string()));
            self.wake.notify_one();
            return None;
        }
        match self.queue.reacquire(job, h.state.as_str()).await {
            Ok(Some(l)) => {
                tracing::warn!(
                    job,
                    epoch = l.epoch,
                    "lease had lapsed mid-print; taken back (the printer holds the print)"
                );
                self.hold(&l, &h.dir, h.state, true);
                self.lost.lock().unwrap().push(Lost::Retaken(job.to_string()));
                Some(l.epoch)
            }
            Ok(None) => {
                self.held.lock().unwrap().remove(job);
                tracing::warn!(
                    job,
                    "lease lost mid-print and the job was retried elsewhere; stopping the print here"
                );
                self.lost.lock().unwrap().push(Lost::Gone(job.to_string()));
                self.wake.notify_one();
                None
            }
            Err(e) => {
                self.set_up(false, &e);
                None
            }
        }
    }

    /// Write the mirrored states in order, coalescing a job's unsent ones, until `stop`; a write the
    /// database could not take waits and is tried again.
    pub async fn run_mirror(self: Arc<Self>, stop: CancellationToken) {
        let Some(mut rx) = self.rx.lock().unwrap().take() else { return };
        let mut pending: Vec<Write> = Vec::new();
        let push = |pending: &mut Vec<Write>, w: Write| match pending
            .iter_mut()
            .find(|p| p.job == w.job && p.reply.is_none())
        {
            // A newer state of the same job replaces one not yet sent; an end stays an end.
            Some(p) if !p.last => {
                *p = w;
            }
            _ => pending.push(w),
        };
        loop {
            if pending.is_empty() {
                tokio::select! {
                    w = rx.recv() => match w { Some(w) => push(&mut pending, w), None => return },
                    _ = stop.cancelled() => return,
                }
            }
            while let Ok(w) = rx.try_recv() {
                push(&mut pending, w);
            }
            let mut stalled = false;
            while !pending.is_empty() {
                let w = pending.remove(0);
                let held = self.held.lock().unwrap().get(&w.job).map(|h| (h.epoch, h.era));
                let Some((mut epoch, era)) = held.filter(|&(_, era)| era == w.era) else {
                    if held.is_some() {
                        // Recorded before an operator's retry here: the retry's lease supersedes it.
                        tracing::debug!(job = %w.job, state = %w.write.state, "not written: from before the retry");
                    }
                    if let Some(r) = w.reply {
                        let _ = r.send(Err(self.no_lease(&w.job, &w.write.state)));
                    }
                    continue;
                };
                let mut r = self.queue.write(&Lease { job: w.job.clone(), epoch }, &w.write).await;
                if matches!(&r, Err(e) if e.is_fenced()) {
                    if self.era_of(&w.job) != Some(era) {
                        // Fenced by the retry's own take-back, which began while this was written.
                        tracing::debug!(job = %w.job, state = %w.write.state, "not written: from before the retry");
                        if let Some(reply) = w.reply {
                            let _ = reply.send(r);
                        }
                        continue;
                    }
                    tracing::warn!(job = %w.job, "{}", r.as_ref().unwrap_err());
                    if let Some(e2) = self.on_lost(&w.job).await {
                        epoch = e2;
                        r = self.queue.write(&Lease { job: w.job.clone(), epoch }, &w.write).await;
                    }
                }
                match r {
                    Err(e) if !e.is_fenced() => {
                        self.set_up(false, &e);
                        match w.reply {
                            // A print waiting to start is told now; it asks again later.
                            Some(reply) => {
                                let _ = reply.send(Err(e));
                            }
                            None => {
                                pending.insert(0, w);
                                stalled = true;
                                break;
                            }
                        }
                    }
                    r => {
                        if r.is_ok() {
                            self.set_up(true, &"");
                            let mut held = self.held.lock().unwrap();
                            // An end ends only its own era: a retry begun meanwhile keeps its lease.
                            if w.last && held.get(&w.job).is_some_and(|h| h.era == era) {
                                held.remove(&w.job);
                            }
                        }
                        if let Some(reply) = w.reply {
                            let _ = reply.send(r);
                        }
                    }
                }
            }
            if stalled {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = stop.cancelled() => return,
                }
            }
        }
    }

    /// Put a ready drop into the queue, then take it out of the inbox (the database holds it now);
    /// a drop the database did not take stays for the next rescan.
    async fn submit_drop(&self, d: SharedDrop) {
        let r =
            self.queue.submit(&d.stem, &d.files, d.want_printer.as_deref(), d.want_material.as_deref()).await;
        match r {
            Ok(Submitted::New(id)) => {
                tracing::info!(stem = %d.stem, job = %id, "submitted to the farm's queue")
            }
            Ok(Submitted::Known { id, state }) => tracing::warn!(
                stem = %d.stem,
                job = %id,
                "the same inputs are job {id} already ({state}): not queued twice"
            ),
            Err(e) => return self.set_up(false, &e),
        }
        match &d.drop {
            Dropped::Files { files, .. } => {
                for f in files {
                    let _ = std::fs::remove_file(f);
                }
            }
            Dropped::Folder { dir, .. } => {
                let _ = std::fs::remove_dir_all(dir);
            }
        }
    }

    /// Renew every held lease each third of the lease, and this host's row; act on the lost ones.
    pub(crate) async fn run_renewal(self: Arc<Self>, printers: Vec<WorkingPrinter>, stop: CancellationToken) {
        let period = self.queue.lease() / 3;
        let mut registered = false;
        while !stop.is_cancelled() {
            if !registered {
                registered = self.queue.register(&printers).await.is_ok();
            }
            let held: Vec<Lease> = self
                .held
                .lock()
                .unwrap()
                .iter()
                .filter(|(_, h)| h.state != JobState::Interrupted)
                .map(|(j, h)| Lease { job: j.clone(), epoch: h.epoch })
                .collect();
            match self.queue.renew(&held).await {
                Ok(kept) => {
                    self.set_up(true, &"");
                    for l in held.iter().filter(|l| !kept.contains(l)) {
                        // Written meanwhile under a newer epoch (a take-back): not lost.
                        let now = self.held.lock().unwrap().get(&l.job).map(|h| h.epoch);
                        if now == Some(l.epoch) {
                            self.on_lost(&l.job).await;
                        }
                    }
                    if let Err(e) = self.queue.sweep().await {
                        self.set_up(false, &e);
                    }
                }
                Err(e) => self.set_up(false, &e),
            }
            tokio::select! {
                _ = tokio::time::sleep(period) => {}
                _ = stop.cancelled() => return,
            }
        }
    }
}

#[async_trait::async_trait]
impl JobQueue for HostQueue {
    async fn intake(&self, ready: Vec<Dropped>, caps: &SizeCaps) -> Vec<ClaimedJob> {
        let caps = *caps;
        let read = tokio::task::spawn_blocking(move || {
            ready
                .into_iter()
                .filter_map(|d| {
                    read_drop(d, &caps)
                        .map_err(|(stem, e)| tracing::error!("reading {stem} for the farm's queue: {e}"))
                        .ok()
                })
                .collect::<Vec<_>>()
        })
        .await
        .unwrap_or_default();
        for d in read {
            self.submit_drop(d).await;
        }
        Vec::new()
    }

    async fn claim(&self, working: &[WorkingPrinter], want: usize) -> Vec<ClaimedJob> {
        let mut out = Vec::new();
        while out.len() < want {
            match self.queue.claim(working).await {
                Ok(Some(c)) => {
                    self.set_up(true, &"");
                    if let Some(job) = self.take_claimed(c).await {
                        out.push(job);
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    self.set_up(false, &e);
                    break;
                }
            }
        }
        out
    }

    async fn claimable(&self) {
        self.wake.notified().await
    }

    fn unstarted(&self) -> usize {
        HostQueue::unstarted(self)
    }

    async fn start_print(&self, rec: &JobRecord, printer: &str) -> Result<(), QueueError> {
        HostQueue::start_print(self, rec, printer).await
    }

    /// Jobs with no lease recorded (a refused drop, failed here) are kept; a started one takes its
    /// lease back under a new epoch unless an operator retried it elsewhere; an unstarted one is kept
    /// only if its lease is still this host's.
    async fn keep_found(&self, job: &mut ClaimedJob) -> bool {
        let Some(epoch) = HostQueue::recorded_epoch(&job.dir) else { return true };
        let state = job.record.state;
        let lease = Lease { job: job.id().to_string(), epoch };
        let started = matches!(
            state,
            JobState::Printing | JobState::Paused | JobState::AtPrinter | JobState::Interrupted
        );
        let kept = if started {
            match self.queue.reacquire(job.id(), state.as_str()).await {
                Ok(Some(l)) => Some(l),
                Ok(None) => None,
                Err(e) => {
                    tracing::warn!(job = job.id(), "cannot ask the queue about it yet: {e}");
                    Some(lease)
                }
            }
        } else if matches!(state, JobState::Done | JobState::Failed) {
            Some(lease)
        } else {
            match self.queue.renew(std::slice::from_ref(&lease)).await {
                Ok(k) if k.contains(&lease) => Some(lease),
                // The queue may have been told the print began while the local record was not:
                // the host died between the two writes (a print reaches the printer only after
                // both), and the sweep then interrupted it. The printer never had it, so take it
                // back here from layer 0; a job an operator gave to another host stays there.
                Ok(_) => self.queue.reacquire(job.id(), JobState::Queued.as_str()).await.ok().flatten(),
                Err(_) => Some(lease),
            }
        };
        match kept {
            Some(l) => {
                self.hold(&l, &job.dir, state, started || state == JobState::Done);
                self.attach(job);
                true
            }
            None => {
                tracing::warn!(
                    job = job.id(),
                    ?state,
                    "its lease went to another host while this one was down; dropping the local copy"
                );
                let _ = std::fs::remove_dir_all(&job.dir);
                false
            }
        }
    }

    /// The operator's retry here begins a new era before the take-back, so that the interruption
    /// still waiting in the mirror (the database may have been away) can neither overwrite the retry
    /// nor end its lease; if the take-back fails, the interruption is mirrored again in the new era.
    async fn retake(&self, job: &ClaimedJob) -> Result<bool, QueueError> {
        if let Some(h) = self.held.lock().unwrap().get_mut(job.id()) {
            h.era = self.eras.fetch_add(1, Ordering::Relaxed);
        }
        match self.queue.reacquire(job.id(), JobState::Queued.as_str()).await {
            Ok(Some(l)) => {
                self.hold(&l, &job.dir, JobState::Queued, false);
                Ok(true)
            }
            Ok(None) => {
                self.held.lock().unwrap().remove(job.id());
                Ok(false)
            }
            Err(e) => {
                let note = job.record.history.last().map_or("", |t| t.note.as_str());
                self.mirror(&job.record, note);
                Err(e)
            }
        }
    }

    fn finished(&self, rec: &JobRecord, dir: &Path) {
        HostQueue::finished(self, rec, dir)
    }

    fn take_lost(&self) -> Vec<Lost> {
        HostQueue::take_lost(self)
    }

    async fn released(&self, interrupted: &[String]) -> Vec<String> {
        match self.queue.released(interrupted).await {
            Ok(v) => v,
            Err(e) => {
                self.set_up(false, &e);
                Vec::new()
            }
        }
    }
}

/// A ready drop, read whole for the farm's queue.
struct SharedDrop {
    drop: Dropped,
    stem: String,
    files: Vec<(String, Vec<u8>)>,
    want_printer: Option<String>,
    want_material: Option<String>,
}

/// Read a drop's files (each within its cap) and the printer and material its settings ask for; a
/// settings file that does not parse asks for nothing here and fails on the host that claims it.
fn read_drop(drop: Dropped, caps: &SizeCaps) -> Result<SharedDrop, (String, std::io::Error)> {
    let stem = drop.stem().to_string();
    let paths: Vec<PathBuf> = match &drop {
        Dropped::Files { files, .. } => files.clone(),
        Dropped::Folder { dir, .. } => {
            let rd = std::fs::read_dir(dir).map_err(|e| (stem.clone(), e))?;
            let mut v: Vec<PathBuf> =
                rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
            v.sort();
            v
        }
    };
    let mut files = Vec::new();
    for p in paths {
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let Some(kind) = crate::farm::watch::kind_of(&p) else { continue };
        let (cap, key) = caps.of(kind);
        let bytes = read_capped(&p, cap, key).map_err(|e| (format!("{stem}/{name}"), e))?;
        files.push((name, bytes));
    }
    let settings: Option<JobSettings> = files
        .iter()
        .find(|(n, _)| n.to_ascii_lowercase().ends_with(".toml"))
        .and_then(|(_, b)| toml::from_str(std::str::from_utf8(b).ok()?).ok());
    let (want_printer, want_material) = settings.map_or((None, None), |s| (s.printer, s.material));
    Ok(SharedDrop { drop, stem, files, want_printer, want_material })
}
