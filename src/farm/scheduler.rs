//! The daemon's core: recover what a previous run left in work/, claim what the inbox offers,
//! generate and slice on a bounded pool off the async runtime, and keep one task per printer taking
//! jobs it fits. Every transition is saved before it is acted on.

use super::book::JobBook;
use super::config::{Config, JobSettings, PrinterConfig, ResolvedJob};
use super::intake::{open_no_follow, read_capped, SizeCaps};
use super::operator::{self, Request};
use super::pipeline::{GenerateRequest, JobPipeline, SliceTarget, TargetFit};
use super::printers::{
    control_channel, Backoff, Control as PrintControl, DriverError, DriverEvent, DriverFactory, ErrorKind,
    JobFile, Outcome, PrinterDriver, Proof, Start,
};
use super::queue::host::{HostQueue, Lost};
use super::queue::local::LocalQueue;
use super::queue::{JobQueue, QueueError, WorkingPrinter};
use super::spool::{ClaimedJob, Ending, JobStage, JobState, Spool, SpoolError, StageError, Unfinished};
use super::status::{write_status_file, PrinterState, PrinterStatus, StatusBoard};
use super::systemd::{self, Heartbeats};
use super::watch::{watch_inbox, Scanner};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, Notify, Semaphore};
use tokio_util::sync::CancellationToken;

/// What the daemon can be told from outside (signals, the demo).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Control {
    /// Re-read the config file (SIGHUP).
    Reload,
    /// Stop taking jobs, let printers finish their layer, record state, return (SIGTERM).
    Stop,
}

/// Print attempts before a requeued job fails anyway.
const MAX_ATTEMPTS: u32 = 3;
/// How long a restarted farm keeps asking a printer that does not answer where its print is.
const PROOF_WAIT: Duration = Duration::from_secs(60);
/// The file in a job's folder where its printer's driver may keep a durable record of the print
/// (`direct`: its light, written ahead of each light-on, the proof of the last layer after a crash).
const PRINT_RECORD: &str = "print-record";

/// The running farm.
pub struct Farm {
    cfg: RwLock<Arc<Config>>,
    config_path: Option<PathBuf>,
    spool: Spool,
    pipeline: Arc<dyn JobPipeline>,
    drivers: DriverFactory,
    /// Live status.
    pub status: Arc<StatusBoard>,
    beats: Arc<Heartbeats>,
    /// Every job this host holds, by why it waits.
    book: JobBook,
    /// Where jobs come from: the spool's inbox, or the farm's database when `[queue]` names one
    /// (chosen once at start).
    queue: RwLock<Arc<dyn JobQueue>>,
    /// The status socket this daemon bound (device, inode), removed at exit if still the same.
    socket_id: Mutex<Option<(u64, u64)>>,
    shutdown: CancellationToken,
    workers: Semaphore,
    memory: Semaphore,
    sizes: Mutex<(usize, u32)>,
}

fn budget_permits(mb: u64) -> u32 {
    mb.clamp(1, u32::MAX as u64 / 2) as u32
}

/// Why the farm could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum FarmError {
    /// The spool could not be opened, locked or recovered.
    #[error(transparent)]
    Spool(#[from] super::spool::SpoolError),
    /// The web page's listener could not start.
    #[error(transparent)]
    Http(#[from] super::http::HttpError),
    /// The shared queue's database refused or could not be reached at start.
    #[error(transparent)]
    Queue(#[from] QueueError),
    /// A start-up task died.
    #[error("a start-up task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
}

impl Farm {
    /// A farm on `cfg`'s spool using these stages. `config_path` is re-read on [`Control::Reload`].
    pub fn new(
        cfg: Config,
        config_path: Option<PathBuf>,
        pipeline: Arc<dyn JobPipeline>,
        drivers: DriverFactory,
    ) -> Result<Arc<Self>, FarmError> {
        let spool = Spool::open(&cfg.spool.root)?;
        let printers = cfg.printers.iter().map(printer_line).collect();
        let local = LocalQueue::new(spool.clone());
        let (w, m) = (cfg.limits.workers, budget_permits(cfg.limits.memory_budget_mb));
        Ok(Arc::new(Farm {
            cfg: RwLock::new(Arc::new(cfg)),
            config_path,
            spool,
            pipeline,
            drivers,
            status: Arc::new(StatusBoard::new(printers)),
            beats: Arc::new(Heartbeats::default()),
            book: JobBook::new(),
            queue: RwLock::new(Arc::new(local)),
            socket_id: Mutex::new(None),
            shutdown: CancellationToken::new(),
            workers: Semaphore::new(w),
            memory: Semaphore::new(m as usize),
            sizes: Mutex::new((w, m)),
        }))
    }

    /// The current configuration.
    pub fn config(&self) -> Arc<Config> {
        self.cfg.read().unwrap().clone()
    }

    /// The spool.
    pub fn spool(&self) -> &Spool {
        &self.spool
    }

    /// The queue jobs come from.
    fn queue(&self) -> Arc<dyn JobQueue> {
        self.queue.read().unwrap().clone()
    }

    /// Run until told to stop (or the control channel closes).
    pub async fn run(
        self: Arc<Self>,
        mut control: mpsc::UnboundedReceiver<Control>,
    ) -> Result<(), FarmError> {
        let cfg = self.config();
        // One daemon per spool: a second one refuses here, before it touches jobs or the socket.
        let _held = self.spool.lock_daemon()?;
        let mut farm_queue = None;
        if let Some(queue) = super::queue::SharedQueue::open(&cfg.queue).await? {
            tracing::info!(host = queue.host(), schema = %cfg.queue.schema, "on the farm's shared queue");
            let hq = HostQueue::new(queue, self.spool.clone());
            *self.queue.write().unwrap() = hq.clone();
            farm_queue = Some(hq);
        }
        let orphans = {
            let spool = self.spool.clone();
            tokio::task::spawn_blocking(move || spool.adopt_orphans()).await??
        };
        let queue = self.queue();
        for mut job in orphans {
            if queue.keep_found(&mut job).await {
                self.recover(job);
            }
        }
        // Bound before READY: a bad [http] (no token beyond loopback, a taken port) stops the start.
        let http = super::http::Server::bind(&cfg.http, self.clone(), self.shutdown.clone()).await?;
        let mut tasks = tokio::task::JoinSet::new();
        if let Some(server) = http {
            tasks.spawn(server.serve());
        }
        tasks.spawn(self.clone().status_writer());
        if let Some(sock) = cfg.status.socket.clone() {
            tasks.spawn(self.clone().status_socket(sock));
        }
        let mut printer_tasks = tokio::task::JoinSet::new();
        for pc in cfg.printers.clone() {
            printer_tasks.spawn(self.clone().printer_loop(pc));
        }
        tasks.spawn(self.clone().scan_loop());
        tasks.spawn(self.clone().watchdog());
        let mirror_stop = CancellationToken::new();
        let mut mirror = None;
        if let Some(hq) = farm_queue {
            let printers = cfg
                .printers
                .iter()
                .map(|p| WorkingPrinter { name: p.name.clone(), material: p.material.clone() })
                .collect();
            // The mirror outlives the printers' last layer so their last states are written.
            mirror = Some(tokio::spawn(hq.clone().run_mirror(mirror_stop.clone())));
            tasks.spawn(hq.clone().run_renewal(printers, self.shutdown.clone()));
            let listener = hq.queue.listen(hq.wake.clone(), self.shutdown.clone());
            tasks.spawn(async move {
                let _ = listener.await;
            });
            // Only a queue that claims after intake needs the loop (one host claims at intake).
            tasks.spawn(self.clone().claim_loop());
        }
        systemd::notify(&[
            sd_notify::NotifyState::Ready,
            sd_notify::NotifyState::Status(&self.status.snapshot().summary()),
        ]);
        tracing::info!(root = %cfg.spool.root.display(), printers = cfg.printers.len(), "lampshade daemon ready");
        while let Some(Control::Reload) = control.recv().await {
            self.reload();
        }
        tracing::info!("stopping: no new jobs; printers finish their current layer");
        systemd::notify(&[sd_notify::NotifyState::Stopping]);
        self.shutdown.cancel();
        self.status.set_accepting(false);
        self.book.wake();
        let limit = Duration::from_secs_f64(self.config().stop_timeout_secs);
        let drained =
            tokio::time::timeout(limit, async { while printer_tasks.join_next().await.is_some() {} }).await;
        if drained.is_err() {
            tracing::warn!("printers did not stop within {:.0} s; exiting anyway", limit.as_secs_f64());
        }
        tasks.abort_all();
        if let Some(m) = mirror {
            // What is still unsent has a second to go; a lease not ended simply runs out.
            tokio::time::sleep(Duration::from_millis(300)).await;
            mirror_stop.cancel();
            let _ = tokio::time::timeout(Duration::from_secs(1), m).await;
        }
        self.remove_own_socket();
        if let Some(f) = &self.config().status.file {
            let _ = write_status_file(f, &self.status.snapshot());
        }
        tracing::info!("stopped; job states recorded in {}", self.spool.work.display());
        Ok(())
    }

    /// Decide what to do with a job found in work/ at start.
    fn recover(self: &Arc<Self>, job: ClaimedJob) {
        let state = job.record.state;
        tracing::info!(job = job.id(), ?state, "found after restart");
        job.log(&format!("found in state {state:?} after a restart"));
        match state {
            JobState::Done => {
                let rec = job.record.clone();
                match job.finish_done(&self.spool) {
                    Ok(dir) => self.finished(&rec, &dir),
                    Err(u) => self.hold_unfinished(*u),
                }
            }
            JobState::Failed => {
                let err = job
                    .record
                    .error
                    .clone()
                    .unwrap_or_else(|| StageError::new(JobStage::Spool, "failed", ""));
                let rec = job.record.clone();
                match job.finish_failed(&self.spool, err) {
                    Ok(dir) => self.finished(&rec, &dir),
                    Err(u) => self.hold_unfinished(*u),
                }
            }
            JobState::Claimed | JobState::Generating | JobState::Slicing => self.submit(job),
            JobState::Queued => {
                if job.dir.join(job.record.job_file_name()).exists() && job.record.layers.is_some() {
                    self.enqueue(job);
                } else {
                    self.submit(job);
                }
            }
            JobState::Printing | JobState::Paused | JobState::AtPrinter => {
                let printer = job.record.printer.clone().unwrap_or_default();
                if self.config().printer(&printer).is_some() {
                    self.status.job(&job.record);
                    self.book.recovering(&printer, job);
                } else {
                    self.interrupt(job, None, format!("printer {printer:?} is not configured any more"));
                }
            }
            JobState::Interrupted => {
                self.status.job(&job.record);
                self.book.interrupted(job);
            }
        }
    }

    fn interrupt(&self, mut job: ClaimedJob, last: Option<u32>, reason: String) {
        tracing::warn!(job = job.id(), "interrupted: {reason}");
        job.record.last_finished_layer = last;
        job.record.error = Some(StageError::new(
            JobStage::Print,
            reason.clone(),
            format!(
                "check the printer and plate; to print it again from layer 0, create {}",
                job.dir.join("retry").display()
            ),
        ));
        job.log(&format!("interrupted: {reason}"));
        if let Err(e) = job.transition(JobState::Interrupted, reason) {
            tracing::error!("{e}");
        }
        self.status.job(&job.record);
        self.book.interrupted(job);
    }

    fn reload(&self) {
        let Some(path) = &self.config_path else { return };
        let old = self.config();
        let refused = |why: String| {
            tracing::error!("config reload refused, keeping the running configuration: {why}");
            self.status.set_config_error(Some(why));
        };
        let new = match Config::load(path) {
            Ok(c) => c,
            Err(e) => return refused(e.to_string()),
        };
        if new.spool.root != old.spool.root {
            return refused(format!(
                "{}: spool.root cannot change while running; restart the daemon",
                path.display()
            ));
        }
        if new.http != old.http {
            tracing::warn!("[http] changed; the web server takes it at the next restart");
        }
        if new.printers != old.printers {
            tracing::warn!("printer list changed; printers are re-read at the next restart");
        }
        {
            let mut sizes = self.sizes.lock().unwrap();
            let (w, m) = (new.limits.workers, budget_permits(new.limits.memory_budget_mb));
            resize(&self.workers, sizes.0, w);
            resize(&self.memory, sizes.1 as usize, m as usize);
            *sizes = (w, m);
        }
        *self.cfg.write().unwrap() = Arc::new(new);
        self.status.set_config_error(None);
        tracing::info!("configuration reloaded from {}", path.display());
    }

    /// Hand a claimed job to the generate/slice pool.
    fn submit(self: &Arc<Self>, job: ClaimedJob) {
        self.status.job(&job.record);
        let me = self.clone();
        tokio::spawn(async move { me.prepare(job).await });
    }

    fn enqueue(&self, job: ClaimedJob) {
        self.status.job(&job.record);
        self.book.ready(job);
    }

    async fn prepare(self: Arc<Self>, job: ClaimedJob) {
        let cfg = self.config();
        let budget = budget_permits(cfg.limits.memory_budget_mb);
        let estimate = match (job.input(&job.record.inputs.image), job.input(&job.record.inputs.surface)) {
            (Some(i), Some(s)) => self.pipeline.memory_estimate_mb(&i, &s),
            _ => 1,
        };
        // The settings file is read whole too (capped, but counted).
        let settings_mb = job
            .input(&job.record.inputs.settings)
            .and_then(|p| std::fs::metadata(p).ok())
            .map_or(0, |m| m.len().div_ceil(1 << 20));
        let need = budget_permits(estimate + settings_mb).min(budget);
        let Ok(_worker) = self.workers.acquire().await else { return };
        let Ok(_mem) = self.memory.acquire_many(need).await else { return };
        // Admission: a job that would fill the disk halfway through waits for space instead.
        if !self.wait_for_disk_space().await {
            return;
        }
        if self.shutdown.is_cancelled() {
            return; // stays in its state on disk; the next start picks it up
        }
        let pipeline = self.pipeline.clone();
        let status = self.status.clone();
        let outcome = tokio::task::spawn_blocking(move || {
            let mut job = job;
            let r = prepare_job(&mut job, &cfg, pipeline.as_ref(), &status);
            (job, r)
        })
        .await;
        let (job, result) = match outcome {
            Ok(v) => v,
            Err(e) => {
                tracing::error!("pipeline task failed: {e}");
                return;
            }
        };
        match result {
            // Cancelled while it was being generated or sliced: nothing to print.
            Ok(()) if operator::take(&job.dir, Request::Cancel) => self.fail(
                job,
                StageError::new(
                    JobStage::Cancel,
                    "cancelled by the operator before printing",
                    "drop the inputs again to print it",
                ),
            ),
            Ok(()) => self.enqueue(job),
            Err(err) => self.fail(job, err),
        }
    }

    fn fail(&self, job: ClaimedJob, err: StageError) {
        let id = job.id().to_string();
        tracing::warn!(job = %id, stage = %err.stage, "failed: {}", err.reason);
        let mut rec = job.record.clone();
        rec.error = Some(err.clone());
        match job.finish_failed(&self.spool, err) {
            Ok(dir) => {
                tracing::info!(job = %id, "moved to {}", dir.display());
                rec.state = JobState::Failed;
                self.status.job(&rec);
                self.finished(&rec, &dir);
            }
            Err(u) => self.hold_unfinished(*u),
        }
    }

    /// Keep a job that could not be moved to done/ or failed/ (its lock held) until it can be.
    fn hold_unfinished(&self, u: Unfinished) {
        let what = match u.ending {
            Ending::Done => "printed",
            Ending::Failed(_) => "failed",
        };
        tracing::error!(
            job = u.job.id(),
            "cannot finish the {what} job yet ({}); it stays in work/ and is retried at every rescan",
            u.cause
        );
        self.status.job(&u.job.record);
        self.book.unfinished(u.job, u.ending);
    }

    /// Try again to move the jobs that could not be moved (space may have been freed).
    fn retry_unfinished(&self) {
        for (job, ending) in self.book.take_unfinished() {
            let id = job.id().to_string();
            let mut rec = job.record.clone();
            rec.state = match ending {
                Ending::Done => JobState::Done,
                Ending::Failed(_) => JobState::Failed,
            };
            match job.finish(&self.spool, ending) {
                Ok(dir) => {
                    tracing::info!(job = %id, "job finished at last: moved to {}", dir.display());
                    self.status.job(&rec);
                    self.finished(&rec, &dir);
                }
                Err(u) => self.book.unfinished(u.job, u.ending),
            }
        }
    }

    /// Remove the status socket at exit if it is still the one this daemon bound.
    fn remove_own_socket(&self) {
        use std::os::unix::fs::MetadataExt;
        let (Some(path), Some(id)) = (self.config().status.socket.clone(), *self.socket_id.lock().unwrap())
        else {
            return;
        };
        if std::fs::symlink_metadata(&path).is_ok_and(|m| (m.dev(), m.ino()) == id) {
            let _ = std::fs::remove_file(&path);
        }
    }

    /// Wait until the spool's disk has `limits.min_free_mb` free; false if shutting down meanwhile.
    async fn wait_for_disk_space(&self) -> bool {
        let mut warned = false;
        loop {
            let cfg = self.config();
            let min = cfg.limits.min_free_mb;
            let free = free_mb(&self.spool.root);
            match free {
                Some(free) if min > 0 && free < min => {
                    let why = format!(
                        "{free} MiB free on {}, below limits.min_free_mb ({min} MiB): jobs wait for space",
                        self.spool.root.display()
                    );
                    if !warned {
                        tracing::warn!("{why}");
                        warned = true;
                    }
                    self.status.set_disk(Some(why));
                }
                _ => {
                    self.status.set_disk(None);
                    return true;
                }
            }
            let wait = cfg.spool.poll_interval().min(Duration::from_secs(5));
            tokio::select! {
                _ = tokio::time::sleep(wait) => {}
                _ = self.shutdown.cancelled() => return false,
            }
        }
    }

    /// What the printer proves about `job` found printing after a restart, asked again with back-off
    /// while the printer cannot be reached or does not answer: only its answer that it holds
    /// nothing makes the job `interrupted`, not a printer still booting or a line still settling.
    /// `None` when the farm shuts down first.
    async fn proof_after_restart(
        &self,
        pc: &PrinterConfig,
        driver: &mut dyn PrinterDriver,
        job: &ClaimedJob,
    ) -> Option<Result<Proof, DriverError>> {
        let beat = format!("printer:{}", pc.name);
        let mut backoff = Backoff::new(Duration::from_millis(200), PROOF_WAIT);
        loop {
            self.beats.beat(&beat);
            match driver.proof_of(&print_id(job), job.record.last_finished_layer).await {
                Err(e) if matches!(e.kind, ErrorKind::Connect | ErrorKind::Link) && !backoff.exhausted() => {
                    tracing::warn!(job = job.id(), printer = %pc.name, "cannot ask the printer where the print is yet: {e}");
                    driver.close().await;
                    if !backoff.pause(&self.shutdown).await {
                        return None;
                    }
                }
                Err(e) if backoff.exhausted() => {
                    let message = format!(
                        "asked for {} s after the restart, no answer: {}",
                        PROOF_WAIT.as_secs(),
                        e.message
                    );
                    return Some(Err(DriverError { message, ..e }));
                }
                Err(e) => return Some(Err(e)),
                Ok(p) => return Some(Ok(p)),
            }
        }
    }

    async fn printer_loop(self: Arc<Self>, pc: PrinterConfig) {
        let beat = format!("printer:{}", pc.name);
        self.beats.beat(&beat);
        let found = self.book.take_recovering(&pc.name);
        let mut driver = match (self.drivers)(&pc) {
            Ok(d) => d,
            Err(e) => {
                tracing::error!(printer = %pc.name, "{e}");
                self.status.printer(&pc.name, |p| {
                    p.state = PrinterState::Error;
                    p.last_error = Some(e.to_string());
                });
                for job in found {
                    let last = job.record.last_finished_layer;
                    self.interrupt(job, last, e.to_string());
                }
                self.beats.retire(&beat);
                return;
            }
        };
        for mut job in found {
            let last = job.record.last_finished_layer;
            let Some(proof) = self.proof_after_restart(&pc, driver.as_mut(), &job).await else {
                // Shut down while asking: the job stays `printing` for the next start to ask again.
                self.book.park(job);
                continue;
            };
            match proof {
                Ok(Proof::Holds(Some(k))) => {
                    tracing::info!(job = job.id(), printer = %pc.name, "printer proves layer {k} finished; resuming");
                    job.log(&format!(
                        "{}: printer proves layer {k} finished (state said {last:?}); resuming",
                        pc.name
                    ));
                    self.print_job(&pc, driver.as_mut(), job, Start::Resume { next: k + 1 }).await;
                }
                Ok(Proof::Holds(None)) => {
                    tracing::info!(job = job.id(), printer = %pc.name, "printer holds the print, no layer finished yet; going on");
                    job.log(&format!(
                        "{}: printer holds the print with no layer finished; going on from its record",
                        pc.name
                    ));
                    self.print_job(&pc, driver.as_mut(), job, Start::Resume { next: 0 }).await;
                }
                Ok(Proof::Finished { how }) => {
                    let note = format!(
                        "{}: copy {} finished while the daemon was down: {how}",
                        pc.name,
                        job.record.copies_done + 1
                    );
                    tracing::info!(job = job.id(), printer = %pc.name, "{note}");
                    job.log(&note);
                    job.record.copies_done += 1;
                    job.record.last_finished_layer = None;
                    if let Err(e) = job.transition(job.record.state, note) {
                        tracing::error!(job = job.id(), "{e}");
                    }
                    // A normal finish: the copies left print from layer 0, then the job goes to done/.
                    self.print_job(&pc, driver.as_mut(), job, Start::Beginning).await;
                }
                Ok(Proof::Nothing) => {
                    self.interrupt(job, last, format!("{} cannot prove which layer it finished", pc.name))
                }
                Err(e) => self.interrupt(job, last, e.to_string()),
            }
        }
        self.status.printer(&pc.name, |p| p.state = PrinterState::Idle);
        while !self.shutdown.is_cancelled() {
            self.beats.beat(&beat);
            match self.book.take_ready(|j| job_fits(j, &pc)) {
                Some(job) => self.print_job(&pc, driver.as_mut(), job, Start::Beginning).await,
                None => {
                    tokio::select! {
                        _ = tokio::time::timeout(Duration::from_secs(1), self.book.ready_changed()) => {}
                        _ = self.shutdown.cancelled() => {}
                    }
                }
            }
        }
        driver.close().await;
        self.beats.retire(&beat);
        self.status.printer(&pc.name, |p| p.state = PrinterState::Stopped);
    }

    /// Print all remaining copies of `job`, the current one from `start`.
    async fn print_job(
        &self,
        pc: &PrinterConfig,
        driver: &mut dyn PrinterDriver,
        mut job: ClaimedJob,
        mut start: Start,
    ) {
        let copies = job.record.settings.as_ref().map_or(1, |s| s.copies);
        let layers = job.record.layers.unwrap_or(0);
        let beat = format!("printer:{}", pc.name);
        while job.record.copies_done < copies {
            let from = match start {
                Start::Beginning => 0,
                Start::Resume { next } => next,
            };
            let before = job.record.clone();
            if start == Start::Beginning {
                job.record.attempts += 1;
                job.record.last_finished_layer = None;
            }
            job.record.printer = Some(pc.name.clone());
            let note =
                format!("{} copy {}/{} from layer {from}", pc.name, job.record.copies_done + 1, copies);
            job.log(&format!("printing on {note}"));
            let mut unsaved = Unsaved::default();
            // A farm's print starts only once the queue took it under this host's lease.
            if let Err(e) = self.queue().start_print(&job.record, &pc.name).await {
                let resuming = matches!(start, Start::Resume { .. });
                if resuming && !e.is_fenced() {
                    // Already on the printer and still this host's: go on, the mirror catches up.
                    tracing::warn!(job = job.id(), "resuming without the queue's word: {e}");
                } else {
                    job.record = before;
                    self.status.printer(&pc.name, |p| p.state = PrinterState::Idle);
                    if resuming {
                        let hint = "the farm's queue gave it to another host";
                        self.fail(job, StageError::new(JobStage::Print, e.to_string(), hint));
                    } else if e.is_fenced() {
                        self.drop_lost(job, &e.to_string());
                    } else {
                        tracing::warn!(job = job.id(), printer = %pc.name, "not starting the print: {e}");
                        self.enqueue(job);
                        tokio::select! {
                            _ = tokio::time::sleep(Duration::from_secs(2)) => {}
                            _ = self.shutdown.cancelled() => {}
                        }
                    }
                    return;
                }
            }
            let id = job.id().to_string();
            // The status names the print before its record says printing: whoever sees the record
            // printing can at once pause it by printer name (`POST /api/printers/{name}/pause`).
            self.status.printer(&pc.name, |p| {
                p.state = PrinterState::Printing;
                p.job = Some(id.clone());
                p.layers = Some(layers);
                p.layer = from.checked_sub(1);
                p.percent = Some(100.0 * from as f64 / layers.max(1) as f64);
                p.eta_s = None;
                p.last_error = None;
                p.started_at = Some(super::spool::unix_now());
                p.started_layer = Some(from);
            });
            // A job whose file waited at a printer with no link waits there again: it is not printing.
            let state = match start {
                Start::Resume { .. } if job.record.state == JobState::AtPrinter => JobState::AtPrinter,
                _ => JobState::Printing,
            };
            if let Err(e) = job.transition(state, note) {
                if start == Start::Beginning {
                    // Nothing is on the printer yet: a print the farm could not account for after a
                    // crash must not start. The job waits in the queue until its state can be written.
                    tracing::error!(job = job.id(), printer = %pc.name, "not starting the print: {e}");
                    self.status.set_disk(Some(format!("cannot record job state: {e}")));
                    self.status.printer(&pc.name, |p| {
                        p.state = PrinterState::Idle;
                        p.job = None;
                    });
                    job.record = before;
                    self.enqueue(job);
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_secs(5)) => {}
                        _ = self.shutdown.cancelled() => {}
                    }
                    return;
                }
                // Resuming: the print is on the printer already. It stays paused until recorded.
                unsaved.cause = Some(e.to_string());
                unsaved.paused = true;
            }
            self.status.job(&job.record);
            // The print's record lives in the job's folder (the farm's, the driver never picks a
            // place in the spool) and goes where the job goes.
            let jf = JobFile::open(&print_id(&job), &job.dir.join(job.record.job_file_name()));
            let jf = match jf.map(|jf| jf.with_record(job.dir.join(PRINT_RECORD))) {
                Ok(jf) => jf,
                Err(e) => {
                    let reason = format!("{}: {}", pc.name, e.message);
                    self.status.printer(&pc.name, |p| p.state = PrinterState::Idle);
                    self.fail(
                        job,
                        StageError::new(
                            JobStage::Print,
                            reason,
                            "the sliced file is unreadable: drop the inputs again",
                        ),
                    );
                    return;
                }
            };
            let mut operator_cancel = false;
            // The operator's reason, when a print at a printer with no link failed there.
            let mut failed_at_printer: Option<String> = None;
            let checked = if start == Start::Beginning { driver.check(&jf).await } else { Ok(()) };
            let result = match checked {
                Err(e) => Err(e),
                Ok(()) => {
                    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel();
                    let (ctl_tx, ctl_rx) = control_channel();
                    if unsaved.paused {
                        let _ = ctl_tx.send(PrintControl::Pause);
                    }
                    let r = {
                        let print = driver.print(&jf, start, ev_tx, ctl_rx, self.shutdown.child_token());
                        tokio::pin!(print);
                        let mut tick = tokio::time::interval(Duration::from_secs(1));
                        loop {
                            tokio::select! {
                                r = &mut print => break r,
                                Some(e) = ev_rx.recv() => {
                                    if let Err(err) = self.on_print_event(pc, &mut job, e, layers) {
                                        self.hold_for_save(pc, &job, &mut unsaved, err, &ctl_tx);
                                    }
                                }
                                _ = tick.tick() => {
                                    // A live await means a live task: the drivers have their own timeouts.
                                    self.beats.beat(&beat);
                                    if unsaved.cause.is_some() {
                                        self.retry_save(pc, &mut job, &mut unsaved, &ctl_tx);
                                    }
                                    // Operator requests (`lampshade cancel|pause|resume ID`) arrive as marker files.
                                    if operator::take(&job.dir, Request::Cancel) {
                                        operator_cancel = true;
                                        let _ = ctl_tx.send(PrintControl::Stop);
                                    }
                                    if operator::take(&job.dir, Request::Pause) {
                                        let _ = ctl_tx.send(PrintControl::Pause);
                                    }
                                    // The part is on the plate: a retry of a paused print goes on with it.
                                    if operator::take(&job.dir, Request::Resume) || operator::take(&job.dir, Request::Retry) {
                                        let _ = ctl_tx.send(PrintControl::Resume);
                                    }
                                    // How a print at a printer with no link went: only the operator can say.
                                    if job.record.state == JobState::AtPrinter {
                                        if operator::take(&job.dir, Request::Printed) {
                                            let _ = ctl_tx.send(PrintControl::Printed);
                                        } else if let Some(why) = operator::take_words(&job.dir, Request::Failed) {
                                            failed_at_printer = Some(why);
                                            let _ = ctl_tx.send(PrintControl::Stop);
                                        }
                                    }
                                }
                            }
                        }
                    };
                    while let Ok(e) = ev_rx.try_recv() {
                        // The print has ended: what follows saves again, or holds the job.
                        if let Err(err) = self.on_print_event(pc, &mut job, e, layers) {
                            tracing::error!(job = job.id(), "{err}");
                        }
                    }
                    if unsaved.cause.is_some() {
                        self.status.set_disk(None);
                    }
                    r
                }
            };
            match result {
                Ok(Outcome::Finished) => {
                    job.record.copies_done += 1;
                    job.record.last_finished_layer = None;
                    job.log(&format!("{}: copy {} finished", pc.name, job.record.copies_done));
                    // Unsaved, the next copy does not start and the job is held until it can be
                    // finished; after a crash the printer proves the copy finished.
                    if let Err(e) = job.save() {
                        tracing::error!(job = job.id(), "{e}");
                    }
                    start = Start::Beginning;
                }
                Ok(Outcome::Detached { last_finished }) => {
                    job.record.last_finished_layer = last_finished.or(job.record.last_finished_layer);
                    job.log(&format!("{}: stopped for shutdown after layer {last_finished:?}", pc.name));
                    // Unsaved, the next start asks the printer, which proves the layer itself.
                    if let Err(e) = job.save() {
                        tracing::error!(job = job.id(), "{e}");
                    }
                    self.status.printer(&pc.name, |p| p.state = PrinterState::Stopping);
                    // The job stays `printing` on disk; the next start asks the printer where it is.
                    // Hold its lock for as long as this farm lives.
                    self.book.park(job);
                    return;
                }
                Ok(Outcome::Stopped { last_finished }) => {
                    let who = if operator_cancel { "the operator" } else { "request" };
                    let (reason, hint) = match failed_at_printer.take() {
                        // The operator's words are the reason: they saw what the daemon cannot.
                        Some(why) if !operator_cancel => (
                            format!("failed at the printer: {why}"),
                            "fix the printer as the reason says; drop the inputs again to print it",
                        ),
                        _ => (
                            format!(
                                "{}: print stopped by {who} after layer {}",
                                pc.name,
                                last_finished.map_or("none".into(), |l| l.to_string())
                            ),
                            "clear the plate; drop the inputs again to print it",
                        ),
                    };
                    job.log(&reason);
                    self.status.printer(&pc.name, |p| {
                        p.state = PrinterState::Idle;
                        p.job = None;
                        p.last_error = None;
                    });
                    self.fail(job, StageError::new(JobStage::Print, reason, hint));
                    return;
                }
                Ok(Outcome::Interrupted { last_finished, reason }) => {
                    let reason = format!("{}: {reason}", pc.name);
                    self.status.printer(&pc.name, |p| {
                        p.state = PrinterState::Error;
                        p.job = None;
                        p.last_error = Some(reason.clone());
                    });
                    self.interrupt(job, last_finished, reason);
                    return;
                }
                Err(e) => {
                    let reason = e.to_string();
                    tracing::warn!(job = job.id(), "print failed: {reason}");
                    job.log(&format!("print failed: {reason}"));
                    self.status.printer(&pc.name, |p| {
                        p.state = PrinterState::Error;
                        p.job = None;
                        p.last_error = Some(reason.clone());
                    });
                    let policy = self.config().on_printer_failure;
                    // A printer that is not the one the job was sliced for, or whose storage or display
                    // is unusable, fails the same way on every attempt: no point requeueing on it.
                    let fixable_here =
                        matches!(e.kind, ErrorKind::Mismatch | ErrorKind::Storage | ErrorKind::Display);
                    if policy == super::config::FailurePolicy::Requeue
                        && job.record.attempts < MAX_ATTEMPTS
                        && !fixable_here
                    {
                        job.record.last_finished_layer = None;
                        job.record.printer = None;
                        if let Err(e) = job.transition(JobState::Queued, format!("requeued: {reason}")) {
                            tracing::error!("{e}");
                        }
                        self.enqueue(job);
                    } else {
                        let hint = if fixable_here {
                            format!("fix {} as the reason says, then drop the inputs again", pc.name)
                        } else if policy == super::config::FailurePolicy::Requeue {
                            format!("failed on {MAX_ATTEMPTS} attempts; check the printers, then drop the inputs again")
                        } else {
                            "check the printer, then drop the inputs again".to_string()
                        };
                        self.fail(job, StageError::new(JobStage::Print, reason, hint));
                    }
                    // Give a failing printer a moment before it takes the next job.
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_secs(2)) => {}
                        _ = self.shutdown.cancelled() => {}
                    }
                    self.status.printer(&pc.name, |p| p.state = PrinterState::Idle);
                    return;
                }
            }
        }
        let id = job.id().to_string();
        let mut rec = job.record.clone();
        match job.finish_done(&self.spool) {
            Ok(dir) => {
                tracing::info!(job = %id, printer = %pc.name, "printed; outputs in {}", dir.display());
                rec.state = JobState::Done;
                self.status.job(&rec);
                self.finished(&rec, &dir);
            }
            Err(u) => self.hold_unfinished(*u),
        }
        self.status.printer(&pc.name, |p| {
            p.state = PrinterState::Idle;
            p.job = None;
            p.last_error = None;
            p.eta_s = None;
        });
    }

    /// Record what a running print reported; an error says the job's state could not be saved.
    fn on_print_event(
        &self,
        pc: &PrinterConfig,
        job: &mut ClaimedJob,
        e: DriverEvent,
        layers: u32,
    ) -> Result<(), SpoolError> {
        let name = &pc.name;
        let mut saved = Ok(());
        match e {
            DriverEvent::LayerFinished(p) => {
                let k = p.index();
                job.record.last_finished_layer = Some(k);
                saved = job.save();
                self.status.layer_finished(name, k, layers);
                if let Some(eta) = p.eta {
                    self.status.printer(name, |s| s.eta_s = Some(eta.as_secs_f64()));
                }
            }
            DriverEvent::LayerStarted(_) => {}
            DriverEvent::Connected(info) => job.log(&format!("{name}: connected: {}", info.detail)),
            DriverEvent::Paused { reason, printer_error } => {
                if printer_error {
                    tracing::warn!(job = job.id(), printer = %name, "paused by the printer: {reason}");
                    job.log(&format!(
                        "{name}: printer error: {reason}; paused until it clears or is resumed"
                    ));
                } else {
                    tracing::info!(job = job.id(), printer = %name, "paused: {reason}");
                    job.log(&format!("{name}: paused: {reason}"));
                }
                // The printer's state first, as at the start: a record that says paused is always
                // shown on a paused printer.
                self.status.printer(name, |p| {
                    p.state = PrinterState::Paused;
                    p.last_error = Some(reason.clone());
                });
                saved = job.transition(JobState::Paused, reason);
                self.status.job(&job.record);
            }
            DriverEvent::Resumed => {
                job.log(&format!("{name}: resumed"));
                self.status.printer(name, |p| {
                    p.state = PrinterState::Printing;
                    p.last_error = None;
                });
                saved = job.transition(JobState::Printing, "resumed");
                self.status.job(&job.record);
            }
            DriverEvent::LinkLost { attempt, reason } => {
                tracing::warn!(printer = %name, "link lost (attempt {attempt}): {reason}");
                job.log(&format!("{name}: reconnecting (attempt {attempt}): {reason}"));
            }
            DriverEvent::Reconnected => job.log(&format!("{name}: reconnected")),
            DriverEvent::Note(what) => job.log(&format!("{name}: {what}")),
            DriverEvent::AtPrinter { path } => {
                let note = format!(
                    "{name}: the job file is on the printer's drive as {}; start it at the printer, then \
                     `lampshade printed {id}` (or `lampshade failed {id} --reason \"…\"`)",
                    path.display(),
                    id = job.id()
                );
                tracing::info!(job = job.id(), printer = %name, "waiting at the printer: {}", path.display());
                job.log(&note);
                // Found there again after a restart: the record says so already.
                if job.record.state != JobState::AtPrinter {
                    saved = job.transition(JobState::AtPrinter, note);
                    self.status.job(&job.record);
                }
            }
            DriverEvent::Ended { how } => {
                // The record says how the end was judged: a printer that cannot say "complete".
                let note = format!("{name}: the print ended: {how}");
                job.log(&note);
                saved = job.transition(job.record.state, note);
            }
        }
        saved
    }

    /// A running print's state could not be saved: pause it at the printer until it can be, so the
    /// farm never prints what it could not account for after a crash.
    fn hold_for_save(
        &self,
        pc: &PrinterConfig,
        job: &ClaimedJob,
        unsaved: &mut Unsaved,
        err: SpoolError,
        ctl: &mpsc::UnboundedSender<PrintControl>,
    ) {
        let why = format!("cannot record the progress of job {}: {err}", job.id());
        if unsaved.cause.is_none() {
            tracing::error!(printer = %pc.name, "{why}; pausing the print until it can be recorded");
        }
        // Only a print that runs is paused here: a printer's own pause stays the printer's to clear.
        if !unsaved.paused && job.record.state == JobState::Printing {
            let _ = ctl.send(PrintControl::Pause);
            unsaved.paused = true;
        }
        self.status.set_disk(Some(why.clone()));
        self.status.printer(&pc.name, |p| p.last_error = Some(why.clone()));
        unsaved.cause = Some(why);
    }

    /// Try again to save a held print's state; resume the print this daemon paused once it is saved.
    fn retry_save(
        &self,
        pc: &PrinterConfig,
        job: &mut ClaimedJob,
        unsaved: &mut Unsaved,
        ctl: &mpsc::UnboundedSender<PrintControl>,
    ) {
        if job.save().is_err() {
            return;
        }
        tracing::info!(job = job.id(), printer = %pc.name, "progress recorded again; going on");
        job.log(&format!("{}: progress recorded again; going on", pc.name));
        if unsaved.paused {
            let _ = ctl.send(PrintControl::Resume);
        }
        *unsaved = Unsaved::default();
        self.status.set_disk(None);
        self.status.printer(&pc.name, |p| p.last_error = None);
    }

    /// A job ended in `dir`: the queue records where its outputs are.
    fn finished(&self, rec: &super::spool::JobRecord, dir: &Path) {
        self.queue().finished(rec, dir);
    }

    /// A job whose lease another host now holds: forget it here, before anything is printed.
    fn drop_lost(&self, job: ClaimedJob, why: &str) {
        tracing::warn!(job = job.id(), "dropping the local copy: {why}");
        self.status.forget(job.id());
        let dir = job.dir.clone();
        drop(job);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Claim jobs while a working printer here has no job held ready for it; woken by the queue, by
    /// a job lost, and once a second. Run only for a queue that claims after intake (the farm's).
    async fn claim_loop(self: Arc<Self>) {
        let queue = self.queue();
        while !self.shutdown.is_cancelled() {
            self.beats.beat("claim");
            for lost in queue.take_lost() {
                match lost {
                    Lost::Unstarted(id) => {
                        if let Some(job) = self.book.take_ready_id(&id) {
                            self.drop_lost(job, "its lease went to another host");
                        }
                    }
                    Lost::Gone(id) => {
                        let _ = std::fs::write(self.spool.work.join(&id).join(Request::Cancel.as_str()), b"");
                    }
                    Lost::Retaken(_) => {}
                }
            }
            // One job held ready per working printer: it is generated and sliced while the printer
            // prints the one before, as on a single host.
            let cfg = self.config();
            let working: Vec<WorkingPrinter> = self
                .status
                .snapshot()
                .printers
                .iter()
                .filter(|p| {
                    matches!(p.state, PrinterState::Idle | PrinterState::Printing | PrinterState::Paused)
                })
                .filter_map(|p| cfg.printer(&p.name))
                .map(|p| WorkingPrinter { name: p.name.clone(), material: p.material.clone() })
                .collect();
            let want = working.len().saturating_sub(queue.unstarted());
            if want > 0 {
                for job in queue.claim(&working, want).await {
                    self.submit(job);
                }
            }
            tokio::select! {
                _ = queue.claimable() => {}
                _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                _ = self.shutdown.cancelled() => {}
            }
        }
        self.beats.retire("claim");
    }

    async fn scan_loop(self: Arc<Self>) {
        let wake = Arc::new(Notify::new());
        let cfg = self.config();
        let _watcher = watch_inbox(&self.spool.inbox, cfg.spool.poll, wake.clone());
        let mut scanner = Some(Scanner::new(cfg.spool.settle(), cfg.spool.pair_timeout()));
        let mut reported = std::collections::HashSet::<String>::new();
        while !self.shutdown.is_cancelled() {
            self.beats.beat("scan");
            let cfg = self.config();
            let mut sc = scanner.take().unwrap();
            sc.settle = cfg.spool.settle();
            sc.pair_timeout = cfg.spool.pair_timeout();
            let spool = self.spool.clone();
            self.take_cancelled();
            let queue = self.queue();
            for mut job in self.book.take_interrupted(|j| j.dir.join("retry").exists()) {
                let _ = std::fs::remove_file(job.dir.join("retry"));
                // In a farm the job prints here again only under a new lease.
                match queue.retake(&job).await {
                    Ok(true) => {}
                    Ok(false) => {
                        self.drop_lost(job, "the farm's queue has given it to another host");
                        continue;
                    }
                    Err(e) => {
                        tracing::error!(job = job.id(), "retry postponed: {e}");
                        let _ = std::fs::write(job.dir.join("retry"), b"");
                        self.book.interrupted(job);
                        continue;
                    }
                }
                let before = job.record.clone();
                job.record.last_finished_layer = None;
                job.record.error = None;
                if let Err(e) = job.transition(JobState::Queued, "retry requested by the operator") {
                    // Unsaved, a retry would print with a record that says otherwise: not yet.
                    tracing::error!(job = job.id(), "retry postponed: {e}");
                    job.record = before;
                    let _ = std::fs::write(job.dir.join("retry"), b"");
                    self.book.interrupted(job);
                    continue;
                }
                job.log("operator asked for a retry from layer 0");
                self.enqueue(job);
            }
            // Retried by an operator on the farm's queue (and maybe printed elsewhere): not ours now.
            for id in queue.released(&self.book.interrupted_ids()).await {
                for job in self.book.take_interrupted(|j| j.id() == id) {
                    self.drop_lost(job, "an operator retried it on the farm's queue");
                }
            }
            self.retry_unfinished();
            sc.caps = SizeCaps::from_limits(&cfg.limits);
            self.status.count_rescan();
            let r = tokio::task::spawn_blocking(move || {
                let mut ready = Vec::new();
                let mut unfinished = Vec::new();
                let mut failed = 0u64;
                let mut ignored = Vec::new();
                let next = match sc.scan(&spool.inbox, Instant::now()) {
                    Ok(r) => {
                        ignored = r.ignored;
                        ready = r.ready;
                        // A drop that cannot become a job fails here, on the host that saw it.
                        for (d, err) in r.rejected {
                            match spool.claim(&d) {
                                Ok(Some(job)) => {
                                    tracing::warn!(stem = d.stem(), "{err}");
                                    match job.finish_failed(&spool, err) {
                                        Ok(_) => failed += 1,
                                        Err(u) => unfinished.push(*u),
                                    }
                                }
                                Ok(None) => {}
                                Err(e) => tracing::error!("claiming {}: {e}", d.stem()),
                            }
                        }
                        r.next_check
                    }
                    Err(e) => {
                        tracing::error!("scanning {}: {e}", spool.inbox.display());
                        None
                    }
                };
                (sc, ready, failed, unfinished, ignored, next)
            })
            .await;
            let Ok((sc, ready, failed, unfinished, ignored, next)) = r else { return };
            let claimed = queue.intake(ready, &sc.caps).await;
            scanner = Some(sc);
            self.status.count_failed(failed);
            for u in unfinished {
                self.hold_unfinished(u);
            }
            // Each ignored name is reported once while it stays (again if it comes back).
            for name in ignored.iter().filter(|n| !reported.contains(*n)) {
                tracing::warn!("inbox/{name}: ignored");
            }
            reported = ignored.iter().cloned().collect();
            self.status.set_ignored(ignored);
            for job in claimed {
                tracing::info!(job = job.id(), "claimed");
                self.submit(job);
            }
            // Wait for an event, the next settle/pair deadline, or the poll interval, beating meanwhile.
            let mut wait = cfg.spool.poll_interval();
            if let Some(n) = next {
                wait = wait.min(n + Duration::from_millis(10));
            }
            let deadline = tokio::time::Instant::now() + wait;
            loop {
                let now = tokio::time::Instant::now();
                if now >= deadline || self.shutdown.is_cancelled() {
                    break;
                }
                let step = (deadline - now).min(Duration::from_secs(1));
                if tokio::time::timeout(step, wake.notified()).await.is_ok() {
                    // Let a burst of events (a copy in progress) collapse into one rescan: wait for
                    // a quiet 50 ms, at most half a second.
                    let burst = tokio::time::Instant::now() + Duration::from_millis(500);
                    while tokio::time::timeout_at(
                        burst.min(tokio::time::Instant::now() + Duration::from_millis(50)),
                        wake.notified(),
                    )
                    .await
                    .is_ok()
                    {}
                    break;
                }
                self.beats.beat("scan");
            }
        }
        self.beats.retire("scan");
    }

    /// Fail the queued and interrupted jobs an operator cancelled (`lampshade cancel ID`).
    fn take_cancelled(&self) {
        for job in self.book.take_cancelled(|j| operator::take(&j.dir, Request::Cancel)) {
            let state = format!("{:?}", job.record.state).to_lowercase();
            job.log(&format!("cancelled by the operator while {state}"));
            self.fail(
                job,
                StageError::new(
                    JobStage::Cancel,
                    format!("cancelled by the operator while {state}"),
                    "drop the inputs again to print it",
                ),
            );
        }
    }

    async fn watchdog(self: Arc<Self>) {
        let Some(period) = systemd::watchdog_period() else { return };
        loop {
            tokio::time::sleep(period / 3).await;
            let stale = self.beats.stale(period);
            if stale.is_empty() {
                systemd::notify(&[sd_notify::NotifyState::Watchdog]);
            } else {
                tracing::error!("no heartbeat from {}: withholding WATCHDOG=1", stale.join(", "));
            }
        }
    }

    async fn status_writer(self: Arc<Self>) {
        let mut last_summary = String::new();
        loop {
            let snap = self.status.snapshot();
            if let Some(f) = &self.config().status.file {
                let (f, s) = (f.clone(), snap.clone());
                let _ = tokio::task::spawn_blocking(move || {
                    if let Err(e) = write_status_file(&f, &s) {
                        tracing::warn!("writing {}: {e}", f.display());
                    }
                })
                .await;
            }
            let summary = snap.summary();
            if summary != last_summary {
                systemd::notify(&[sd_notify::NotifyState::Status(&summary)]);
                last_summary = summary;
            }
            self.status.changed.notified().await;
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    async fn status_socket(self: Arc<Self>, path: PathBuf) {
        use tokio::io::AsyncWriteExt;
        if let Some(d) = path.parent() {
            let _ = std::fs::create_dir_all(d);
        }
        // A socket someone still answers on is not ours to take over; a dead one is left by a crash.
        if std::os::unix::net::UnixStream::connect(&path).is_ok() {
            tracing::error!(
                "status socket {} is served by another process; not taking it over",
                path.display()
            );
            return;
        }
        let _ = std::fs::remove_file(&path);
        let listener = match tokio::net::UnixListener::bind(&path) {
            Ok(l) => l,
            Err(e) => {
                tracing::error!("status socket {}: {e}", path.display());
                return;
            }
        };
        {
            use std::os::unix::fs::{MetadataExt, PermissionsExt};
            // Owner and group (the unit's group) may read the status; nobody else.
            if let Err(e) = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o660)) {
                tracing::warn!("status socket {}: setting its mode: {e}", path.display());
            }
            if let Ok(m) = std::fs::symlink_metadata(&path) {
                *self.socket_id.lock().unwrap() = Some((m.dev(), m.ino()));
            }
        }
        loop {
            let Ok((mut s, _)) = listener.accept().await else { continue };
            let body = serde_json::to_vec_pretty(&self.status.snapshot()).unwrap_or_default();
            tokio::spawn(async move {
                let _ = s.write_all(&body).await;
                let _ = s.shutdown().await;
            });
        }
    }
}

/// A print whose state could not be saved, and whether this daemon paused it for that.
#[derive(Debug, Default)]
struct Unsaved {
    cause: Option<String>,
    paused: bool,
}

fn resize(s: &Semaphore, old: usize, new: usize) {
    if new > old {
        s.add_permits(new - old);
    } else if new < old {
        s.forget_permits(old - new);
    }
}

/// The id the printer records for the current copy of a job.
fn print_id(job: &ClaimedJob) -> String {
    format!("{}.c{}", job.id(), job.record.copies_done)
}

fn printer_line(p: &PrinterConfig) -> PrinterStatus {
    PrinterStatus {
        name: p.name.clone(),
        port: p.endpoint(),
        profile: p.profile.clone(),
        material: p.material.clone(),
        state: PrinterState::Starting,
        job: None,
        layer: None,
        layers: None,
        percent: None,
        eta_s: None,
        last_error: None,
        started_at: None,
        started_layer: None,
    }
}

/// Whether printer `pc` can print sliced job `j`: same profile and material, and the job's own
/// printer/material settings allow it.
fn job_fits(j: &ClaimedJob, pc: &PrinterConfig) -> bool {
    let r = &j.record;
    r.profile.as_deref() == Some(pc.slice_profile().as_str())
        && r.material.as_deref().is_some_and(|m| m.eq_ignore_ascii_case(&pc.material))
        && r.settings.as_ref().is_some_and(|s| s.fits(pc))
}

/// Resolve settings, generate, slice: everything between claim and queue. Runs on a blocking thread.
fn prepare_job(
    job: &mut ClaimedJob,
    cfg: &Config,
    pipeline: &dyn JobPipeline,
    status: &StatusBoard,
) -> Result<(), StageError> {
    let (Some(image), Some(surface)) =
        (job.input(&job.record.inputs.image), job.input(&job.record.inputs.surface))
    else {
        return Err(StageError::new(
            JobStage::Pair,
            format!(
                "job {} lacks {}",
                job.id(),
                if job.record.inputs.image.is_none() { "an image" } else { "a surface" }
            ),
            "a job needs one image and one surface with the same stem",
        ));
    };
    check_inputs(job, cfg)?;
    let settings = resolve_settings(job, cfg)?;
    job.record.settings = Some(settings.clone());
    let targets = slice_targets(cfg, &settings);
    if targets.is_empty() {
        return Err(StageError::new(
            JobStage::Settings,
            format!(
                "no configured printer fits (printer {:?}, material {:?})",
                settings.printer.as_deref().unwrap_or("any"),
                settings.material.as_deref().unwrap_or("any")
            ),
            "add a [[printer]] to lampshade.toml or change the job's settings",
        ));
    }
    let stl = job.dir.join("lampshade.stl");
    if !stl.exists() {
        transition(job, JobState::Generating, "", status)?;
        let report = job.dir.join("generate.json");
        let t0 = std::time::Instant::now();
        pipeline.generate(&GenerateRequest {
            image: &image,
            surface: &surface,
            settings: &settings,
            limits: &cfg.limits,
            stl_out: &stl,
            report_out: &report,
            preview_out: Some(&job.dir.join("preview.png")),
            first_target: targets.first(),
        })?;
        status.metrics.stage_took(JobStage::Generate, t0.elapsed().as_secs_f64());
        job.log("generated lampshade.stl");
    }
    transition(job, JobState::Slicing, "", status)?;
    let fits = pipeline.fit(&stl, &targets)?;
    let targets = fitting_targets(&targets, &fits)?;
    let targets = least_loaded_first(targets, cfg, job.dir.parent().unwrap_or(&job.dir));
    let mut errors = Vec::new();
    let mut sliced = None;
    let t0 = std::time::Instant::now();
    for t in &targets {
        // The job file is in the format of the printer it is sliced for.
        let name = format!("job.{}", pipeline.file_format(t).extension());
        match pipeline.slice(&stl, &settings, t, &job.dir.join(&name), &job.dir.join("slice.json")) {
            Ok(s) => {
                sliced = Some((t.clone(), s, name));
                break;
            }
            Err(e) => errors.push(format!("{}/{}: {}", t.profile, t.material, e.reason)),
        }
    }
    let Some((target, s, name)) = sliced else {
        return Err(StageError::new(
            JobStage::Slice,
            errors.join("; "),
            "scale the shade to fit a configured printer, or fix the mesh problems named",
        ));
    };
    status.metrics.stage_took(JobStage::Slice, t0.elapsed().as_secs_f64());
    job.log(&format!("sliced for {}/{}: {} layers", target.profile, target.material, s.layers));
    job.record.profile = Some(target.profile);
    job.record.material = Some(target.material);
    job.record.layers = Some(s.layers);
    job.record.job_file = Some(name);
    write_report(job);
    transition(job, JobState::Queued, "", status)
}

fn transition(job: &mut ClaimedJob, s: JobState, note: &str, status: &StatusBoard) -> Result<(), StageError> {
    job.transition(s, note)
        .map_err(|e| StageError::new(JobStage::Spool, e.to_string(), "check the spool's disk"))?;
    status.job(&job.record);
    Ok(())
}

/// report.json: the job's settings and the stage reports gathered in one document.
fn write_report(job: &ClaimedJob) {
    let read = |n: &str| {
        std::fs::read(job.dir.join(n)).ok().and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
    };
    let report = serde_json::json!({
        "job": job.id(),
        "inputs": job.record.inputs,
        "settings": job.record.settings,
        "profile": job.record.profile,
        "material": job.record.material,
        "layers": job.record.layers,
        "generate": read("generate.json"),
        "slice": read("slice.json"),
    });
    let _ = super::spool::write_atomic(
        &job.dir.join("report.json"),
        &serde_json::to_vec_pretty(&report).unwrap_or_default(),
    );
}

fn resolve_settings(job: &ClaimedJob, cfg: &Config) -> Result<ResolvedJob, StageError> {
    let hint = "settings may be tmin, tmax, curve, printer, material and copies, within [limits]";
    match job.input(&job.record.inputs.settings) {
        None => JobSettings::default()
            .resolve(cfg, Path::new("-"), "")
            .map_err(|e| StageError::new(JobStage::Settings, e.to_string(), hint)),
        Some(p) => {
            let bytes = read_capped(&p, cfg.limits.max_settings_bytes, "limits.max_settings_bytes")
                .map_err(|e| StageError::new(JobStage::Settings, format!("{}: {e}", p.display()), hint))?;
            let text = String::from_utf8(bytes).map_err(|_| {
                StageError::new(JobStage::Settings, format!("{}: not UTF-8 text", p.display()), hint)
            })?;
            let name = PathBuf::from(p.file_name().unwrap_or_default());
            JobSettings::parse(&name, &text)
                .and_then(|s| s.resolve(cfg, &name, &text))
                .map_err(|e| StageError::new(JobStage::Settings, e.to_string(), hint))
        }
    }
}

/// The targets the part fits, in order; none is an error saying by how much the part is too large
/// for the largest target (by build volume), per axis.
fn fitting_targets(targets: &[SliceTarget], fits: &[TargetFit]) -> Result<Vec<SliceTarget>, StageError> {
    let fitting: Vec<SliceTarget> = targets
        .iter()
        .zip(fits)
        .filter(|(_, f)| matches!(f, TargetFit::Fits { .. }))
        .map(|(t, _)| t.clone())
        .collect();
    if !fitting.is_empty() {
        return Ok(fitting);
    }
    let volume = |b: &[f64; 3]| b[0] * b[1] * b[2];
    let largest = targets
        .iter()
        .zip(fits)
        .filter_map(|(t, f)| match f {
            TargetFit::TooLarge { build_mm, reason } => Some((t, build_mm, reason)),
            TargetFit::Fits { .. } => None,
        })
        .max_by(|a, b| volume(a.1).total_cmp(&volume(b.1)));
    let reason = match largest {
        Some((t, _, reason)) => {
            format!("the part fits no configured printer; the largest is {} ({reason})", t.profile)
        }
        None => "no configured printer to fit the part to".into(),
    };
    Err(StageError::new(
        JobStage::Slice,
        reason,
        "scale the shade down or add a larger printer to lampshade.toml",
    ))
}

/// Every input a regular file (opened without following links) within its size cap: the scanner
/// checked the inbox, this checks what a restart adopted too, right before anything is read.
fn check_inputs(job: &ClaimedJob, cfg: &Config) -> Result<(), StageError> {
    let caps = SizeCaps::from_limits(&cfg.limits);
    let i = &job.record.inputs;
    for name in [&i.image, &i.surface, &i.settings].into_iter().flatten() {
        let path = job.inputs_dir().join(name);
        let refused = |reason: String| {
            StageError::new(
                JobStage::Intake,
                reason,
                "drop regular files (not links) within the sizes [limits] allows",
            )
        };
        let f = open_no_follow(&path).map_err(|e| refused(format!("{}: {e}", path.display())))?;
        let len = f.metadata().map_or(0, |m| m.len());
        if let Some(kind) = super::watch::kind_of(&path) {
            if let Some(why) = caps.refusal(&path.display().to_string(), kind, len) {
                return Err(refused(why));
            }
        }
    }
    Ok(())
}

/// Free space on the filesystem holding `root`, MiB.
fn free_mb(root: &Path) -> Option<u64> {
    let s = nix::sys::statvfs::statvfs(root).ok()?;
    Some((s.blocks_available() as u64 * s.fragment_size() as u64) >> 20)
}

/// Distinct (profile, material) pairs of the printers this job may use, in config order.
/// `targets` ordered by the work already waiting for or on their printers (sliced jobs not yet done,
/// per printer of that target), least first; config order breaks ties. A farm of a Mars 2 Pro and a
/// Saturn 3 Ultra then spreads its jobs over both, each sliced in its printer's format, instead of
/// queueing everything for the first printer that fits.
fn least_loaded_first(targets: Vec<SliceTarget>, cfg: &Config, work: &Path) -> Vec<SliceTarget> {
    if targets.len() < 2 {
        return targets;
    }
    let records = super::spool::read_records(work);
    let load = |t: &SliceTarget| {
        let printers = cfg
            .printers
            .iter()
            .filter(|p| p.slice_profile() == t.profile && p.material.eq_ignore_ascii_case(&t.material))
            .count()
            .max(1);
        let waiting = records
            .iter()
            .filter(|r| matches!(r.state, JobState::Queued | JobState::Printing | JobState::Paused))
            .filter(|r| {
                r.profile.as_deref() == Some(t.profile.as_str())
                    && r.material.as_deref().is_some_and(|m| m.eq_ignore_ascii_case(&t.material))
            })
            .count();
        waiting as f64 / printers as f64
    };
    let mut loaded: Vec<(f64, SliceTarget)> = targets.into_iter().map(|t| (load(&t), t)).collect();
    // Stable: equal loads keep the config's order.
    loaded.sort_by(|a, b| a.0.total_cmp(&b.0));
    loaded.into_iter().map(|(_, t)| t).collect()
}

fn slice_targets(cfg: &Config, s: &ResolvedJob) -> Vec<SliceTarget> {
    let mut v: Vec<SliceTarget> = Vec::new();
    for p in cfg.printers.iter().filter(|p| s.fits(p)) {
        let t = SliceTarget { profile: p.slice_profile(), material: p.material.clone() };
        if !v.contains(&t) {
            v.push(t);
        }
    }
    v
}
