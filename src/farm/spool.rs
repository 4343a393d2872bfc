//! The spool: claiming jobs out of the inbox exactly once, their crash-safe state, and moving them
//! to done/ or failed/.
//!
//! Layout: `inbox/` (watched), `work/<id>/` (a claimed job: `lock`, `state.json`, `inputs/`, outputs),
//! `done/<id>/`, `failed/<id>/`. A job directory's `lock` is held with `flock` by the daemon working on
//! it, so after a crash (even `kill -9`) another or a restarted daemon can tell orphans from jobs that
//! are alive in a second daemon on the same folder.

use nix::errno::Errno;
use nix::fcntl::{Flock, FlockArg, RenameFlags, AT_FDCWD};
use serde::{Deserialize, Serialize};
use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use super::config::ResolvedJob;

/// The stage of a job that failed, as `error.json` names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobStage {
    /// `pair`.
    Pair,
    /// `intake`.
    Intake,
    /// `settings`.
    Settings,
    /// `read-surface`.
    ReadSurface,
    /// `read-image`.
    ReadImage,
    /// `generate`.
    Generate,
    /// `slice`.
    Slice,
    /// `print`.
    Print,
    /// `spool`.
    Spool,
    /// `cancel`.
    Cancel,
}

impl JobStage {
    /// The stage's name in `error.json` and the log.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStage::Pair => "pair",
            JobStage::Intake => "intake",
            JobStage::Settings => "settings",
            JobStage::ReadSurface => "read-surface",
            JobStage::ReadImage => "read-image",
            JobStage::Generate => "generate",
            JobStage::Slice => "slice",
            JobStage::Print => "print",
            JobStage::Spool => "spool",
            JobStage::Cancel => "cancel",
        }
    }
}

impl std::fmt::Display for JobStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PartialEq<&str> for JobStage {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

/// Why a job stopped: which stage, what went wrong, what to do about it (`error.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[error("{stage}: {reason}")]
pub struct StageError {
    /// Stage that failed.
    pub stage: JobStage,
    /// What went wrong, naming the file.
    pub reason: String,
    /// What the operator can do.
    pub hint: String,
}

impl StageError {
    /// A stage error from its parts.
    pub fn new(stage: JobStage, reason: impl Into<String>, hint: impl Into<String>) -> Self {
        Self { stage, reason: reason.into(), hint: hint.into() }
    }
}

/// Where a job stands. Written to `state.json` at every change.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobState {
    /// Inputs moved into work/; nothing done yet.
    Claimed,
    /// Lithophane generation running.
    Generating,
    /// Slicing running.
    Slicing,
    /// Sliced, waiting for a printer.
    Queued,
    /// On a printer (`printer`, `last_finished_layer`).
    Printing,
    /// On a printer that paused (a printer error in its own words, or an operator's pause): resumes
    /// when the printer clears or on `lampshade resume ID`; `lampshade cancel ID` ends it.
    Paused,
    /// The job file is on the drive of a printer with no link (`storage`): waits for the operator to
    /// print it there and say how it went (`lampshade printed ID`, `lampshade failed ID --reason …`).
    AtPrinter,
    /// Found mid-print after a restart and the printer could not prove where it stopped: waits for an
    /// operator (create `work/<id>/retry` to print it again from layer 0).
    Interrupted,
    /// Printed (all copies).
    Done,
    /// Gave up; see `error`.
    Failed,
}

impl JobState {
    /// The state's name, as `state.json` and the status write it.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Claimed => "claimed",
            JobState::Generating => "generating",
            JobState::Slicing => "slicing",
            JobState::Queued => "queued",
            JobState::Printing => "printing",
            JobState::Paused => "paused",
            JobState::AtPrinter => "at-printer",
            JobState::Interrupted => "interrupted",
            JobState::Done => "done",
            JobState::Failed => "failed",
        }
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The inputs of a job, as names inside `inputs/`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Inputs {
    /// The photo.
    pub image: Option<String>,
    /// The open surface.
    pub surface: Option<String>,
    /// `<stem>.toml` or `job.toml`.
    pub settings: Option<String>,
}

/// One state change, for the record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// New state.
    pub state: JobState,
    /// Unix time, seconds.
    pub at: f64,
    /// Why, briefly.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub note: String,
}

/// Everything `state.json` holds about a job.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// Job id (also the directory name).
    pub id: String,
    /// The stem it was dropped under.
    pub stem: String,
    /// Current state.
    pub state: JobState,
    /// Input file names inside `inputs/`.
    pub inputs: Inputs,
    /// Settings once resolved.
    pub settings: Option<ResolvedJob>,
    /// Printer profile the job was sliced for.
    pub profile: Option<String>,
    /// Material the job was sliced for.
    #[serde(default)]
    pub material: Option<String>,
    /// Number of layers once sliced.
    pub layers: Option<u32>,
    /// The job file's name in the job's folder once sliced (`job.ctb`, …); records from before
    /// formats were chosen per printer have none and mean `job.goo`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub job_file: Option<String>,
    /// Printer it is on or was last on.
    pub printer: Option<String>,
    /// Last layer the printer reported finished in the current copy.
    pub last_finished_layer: Option<u32>,
    /// Copies finished.
    pub copies_done: u32,
    /// Print attempts started (requeues count).
    pub attempts: u32,
    /// Why it failed or was interrupted.
    pub error: Option<StageError>,
    /// Every transition.
    pub history: Vec<Transition>,
}

impl JobRecord {
    /// The record of a job just claimed with these input names.
    pub fn claimed(id: &str, stem: &str, names: &[String], note: String) -> Self {
        JobRecord {
            id: id.to_string(),
            stem: stem.to_string(),
            state: JobState::Claimed,
            inputs: classify_inputs(names),
            settings: None,
            profile: None,
            material: None,
            layers: None,
            job_file: None,
            printer: None,
            last_finished_layer: None,
            copies_done: 0,
            attempts: 0,
            error: None,
            history: vec![Transition { state: JobState::Claimed, at: unix_now(), note }],
        }
    }

    /// The job file's name in the job's folder (`job.goo` for records that name none).
    pub fn job_file_name(&self) -> &str {
        self.job_file.as_deref().unwrap_or("job.goo")
    }

    /// Move to `state`, remembering when and why.
    pub(crate) fn set_state(&mut self, state: JobState, note: impl Into<String>) {
        self.state = state;
        self.history.push(Transition { state, at: unix_now(), note: note.into() });
    }
}

/// Seconds since the epoch.
pub fn unix_now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Why a spool operation failed.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A filesystem operation failed.
    #[error("{what} {path}: {error}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// On which path.
        path: PathBuf,
        /// The error (in the message, so not a `source` that a report would print again).
        error: io::Error,
    },
    /// Another daemon holds the spool.
    #[error("{path}: the spool is in use by another lampshade daemon (pid {pid}); stop that one first, or give this one its own spool.root")]
    Held {
        /// The spool's lock file.
        path: PathBuf,
        /// The holder's pid, as it wrote it ("unknown" if unreadable).
        pid: String,
    },
    /// state.json is unreadable.
    #[error("{path}: bad state file: {message}")]
    BadState {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

fn io_err<'a>(what: &'static str, path: &'a Path) -> impl FnOnce(io::Error) -> SpoolError + 'a {
    move |error| SpoolError::Io { what, path: path.to_owned(), error }
}

/// Write `bytes` to `path` so that a crash leaves either the old or the new content: write a temp
/// file, fsync it, rename over, fsync the directory.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    fsync_dir(dir)
}

/// fsync a directory so a rename or create in it survives a crash.
pub(crate) fn fsync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// Rename that never replaces an existing `to`: `renameat2(RENAME_NOREPLACE)`, or where the
/// filesystem lacks it, link + unlink for files (only one of two racing unlinks succeeds).
/// `Ok(false)` means `from` was gone: someone else took it.
pub(crate) fn rename_noreplace(from: &Path, to: &Path) -> io::Result<bool> {
    match nix::fcntl::renameat2(AT_FDCWD, from, AT_FDCWD, to, RenameFlags::RENAME_NOREPLACE) {
        Ok(()) => Ok(true),
        Err(Errno::ENOENT) => Ok(false),
        Err(Errno::EINVAL) | Err(Errno::ENOSYS) => {
            if from.is_dir() {
                if to.exists() {
                    return Err(io::Error::from(io::ErrorKind::AlreadyExists));
                }
                return match fs::rename(from, to) {
                    Ok(()) => Ok(true),
                    Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(false),
                    Err(e) => Err(e),
                };
            }
            match fs::hard_link(from, to) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(false),
                Err(e) => return Err(e),
            }
            match fs::remove_file(from) {
                Ok(()) => Ok(true),
                Err(e) if e.kind() == io::ErrorKind::NotFound => {
                    let _ = fs::remove_file(to);
                    Ok(false)
                }
                Err(e) => Err(e),
            }
        }
        Err(e) => Err(io::Error::from(e)),
    }
}

/// What the watcher hands over for claiming.
#[derive(Clone, Debug, PartialEq)]
pub enum Dropped {
    /// Loose files sharing a stem: `key` first (its rename decides who owns the job).
    Files {
        /// The stem, as dropped.
        stem: String,
        /// Paths in inbox/, the first one is the key.
        files: Vec<PathBuf>,
    },
    /// A job folder dropped as one.
    Folder {
        /// The folder's name.
        stem: String,
        /// Its path in inbox/.
        dir: PathBuf,
    },
}

impl Dropped {
    /// The stem the job was dropped under.
    pub fn stem(&self) -> &str {
        match self {
            Dropped::Files { stem, .. } | Dropped::Folder { stem, .. } => stem,
        }
    }
}

/// The spool directories.
#[derive(Clone, Debug)]
pub struct Spool {
    /// Root.
    pub root: PathBuf,
    /// Watched drop folder.
    pub inbox: PathBuf,
    /// Claimed jobs.
    pub work: PathBuf,
    /// Finished jobs.
    pub done: PathBuf,
    /// Failed jobs.
    pub failed: PathBuf,
}

/// The spool's `daemon.lock`, flocked for as long as one daemon runs on it (released by the
/// kernel when the process dies, even by `kill -9`).
#[derive(Debug)]
pub(crate) struct DaemonLock {
    _lock: Flock<File>,
}

/// How a job ends: where it goes and why.
#[derive(Debug, Clone)]
pub enum Ending {
    /// Printed: to done/.
    Done,
    /// Failed, for this reason: to failed/.
    Failed(StageError),
}

/// A job whose move to done/ or failed/ could not be completed (a full disk, say): still held, to be
/// finished again later, never left behind in work/ unaccounted for.
#[derive(Debug)]
pub struct Unfinished {
    /// The job, lock still held.
    pub job: ClaimedJob,
    /// Where it was going.
    pub ending: Ending,
    /// Why finishing it failed.
    pub cause: SpoolError,
}

/// Names in a failed job's directory that stay: the inputs and the reasons.
const KEPT_WHEN_FAILED: [&str; 5] = ["inputs", "error.json", "state.json", "print.log", "lock"];

/// Remove the temp files a `write_atomic` interrupted by a crash leaves (`.<name>.<pid>.tmp`).
fn remove_stale_temps(dir: &Path) {
    let Ok(rd) = fs::read_dir(dir) else { return };
    for e in rd.filter_map(|e| e.ok()) {
        let n = e.file_name().to_string_lossy().into_owned();
        if n.starts_with('.') && n.ends_with(".tmp") {
            let _ = fs::remove_file(e.path());
        }
    }
}

/// Whether an error's text says the disk is full (ENOSPC, whichever layer reported it).
fn says_disk_full(text: &str) -> bool {
    text.contains("os error 28") || text.contains("No space left")
}

/// A job this daemon holds (its `lock` flocked), with its record.
#[derive(Debug)]
pub struct ClaimedJob {
    /// Directory (work/<id>/).
    pub dir: PathBuf,
    /// The record as last saved.
    pub record: JobRecord,
    _lock: Flock<File>,
    mirror: Option<Mirror>,
}

/// Told every record a job saves (a farm's shared queue copies them under the job's lease).
#[derive(Clone)]
pub(crate) struct Mirror(pub std::sync::Arc<dyn Fn(&JobRecord) + Send + Sync>);

impl std::fmt::Debug for Mirror {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Mirror")
    }
}

static COUNTER: AtomicU32 = AtomicU32::new(0);

fn lock_file(path: &Path, create_new: bool) -> io::Result<Option<Flock<File>>> {
    let f =
        OpenOptions::new().read(true).write(true).create(!create_new).create_new(create_new).open(path)?;
    match Flock::lock(f, FlockArg::LockExclusiveNonblock) {
        Ok(l) => Ok(Some(l)),
        Err((_, Errno::EWOULDBLOCK)) => Ok(None),
        Err((_, e)) => Err(io::Error::from(e)),
    }
}

/// A filesystem-safe version of a stem for job ids.
/// A stem as it may appear in a job id: letters, digits, '-' and '_', at most 48.
pub(crate) fn id_safe(stem: &str) -> String {
    let s: String = stem
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .collect();
    s.chars().take(48).collect()
}

impl Spool {
    /// Open (creating if needed) the spool under `root`.
    pub fn open(root: &Path) -> Result<Self, SpoolError> {
        let s = Spool {
            root: root.to_owned(),
            inbox: root.join("inbox"),
            work: root.join("work"),
            done: root.join("done"),
            failed: root.join("failed"),
        };
        for d in [&s.inbox, &s.work, &s.done, &s.failed] {
            fs::create_dir_all(d).map_err(io_err("creating", d))?;
        }
        Ok(s)
    }

    /// Hold the spool for this daemon: one daemon per spool, so two never share the status socket
    /// or the printers. Refused, naming the holder's pid, while another daemon runs on it.
    pub(crate) fn lock_daemon(&self) -> Result<DaemonLock, SpoolError> {
        use std::io::{Read, Seek};
        let path = self.root.join("daemon.lock");
        let f = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io_err("opening", &path))?;
        match Flock::lock(f, FlockArg::LockExclusiveNonblock) {
            Ok(mut l) => {
                let pid = std::process::id().to_string();
                l.set_len(0).map_err(io_err("writing", &path))?;
                l.rewind().map_err(io_err("writing", &path))?;
                l.write_all(pid.as_bytes()).map_err(io_err("writing", &path))?;
                Ok(DaemonLock { _lock: l })
            }
            Err((mut f, Errno::EWOULDBLOCK)) => {
                let mut pid = String::new();
                let _ = f.read_to_string(&mut pid);
                let pid = if pid.trim().is_empty() { "unknown".into() } else { pid.trim().to_string() };
                Err(SpoolError::Held { path, pid })
            }
            Err((_, e)) => Err(io_err("locking", &path)(io::Error::from(e))),
        }
    }

    /// Claim a drop exactly once: make `work/<id>/` with its lock held, then move the inputs in by
    /// renames that cannot clobber. `Ok(None)` when another daemon got there first.
    pub fn claim(&self, drop: &Dropped) -> Result<Option<ClaimedJob>, SpoolError> {
        let (dir, lock) = loop {
            let n = COUNTER.fetch_add(1, Ordering::Relaxed);
            let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
            let id = format!("{}-{secs}-{:x}{n:x}", id_safe(drop.stem()), std::process::id());
            let dir = self.work.join(&id);
            match fs::create_dir(&dir) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(io_err("creating", &dir)(e)),
            }
            match lock_file(&dir.join("lock"), true) {
                Ok(Some(l)) => break (dir, l),
                // Another daemon's recovery locked our fresh, empty directory: let it clean up.
                Ok(None) => return Ok(None),
                Err(e) => return Err(io_err("locking", &dir)(e)),
            }
        };
        let id = dir.file_name().unwrap().to_string_lossy().into_owned();
        let inputs_dir = dir.join("inputs");
        let abandon = |dir: &Path| {
            let _ = fs::remove_dir_all(dir);
        };
        let mut names = Vec::new();
        match drop {
            Dropped::Files { files, .. } => {
                if let Err(e) = fs::create_dir(&inputs_dir) {
                    abandon(&dir);
                    return Err(io_err("creating", &inputs_dir)(e));
                }
                for (k, f) in files.iter().enumerate() {
                    let name = f.file_name().unwrap().to_string_lossy().into_owned();
                    let moved = match rename_noreplace(f, &inputs_dir.join(&name)) {
                        Ok(m) => m,
                        // Before the first input is in, the job holds nothing yet.
                        Err(e) if k == 0 => {
                            abandon(&dir);
                            return Err(io_err("claiming", f)(e));
                        }
                        Err(e) => return Err(io_err("claiming", f)(e)),
                    };
                    if !moved && k == 0 {
                        abandon(&dir);
                        return Ok(None);
                    }
                    if moved {
                        names.push(name);
                    }
                }
            }
            Dropped::Folder { dir: src, .. } => {
                match rename_noreplace(src, &inputs_dir) {
                    Ok(true) => {}
                    Ok(false) => {
                        abandon(&dir);
                        return Ok(None);
                    }
                    // Nothing half-claimed stays in work/ (a folder it may not rename, say).
                    Err(e) => {
                        abandon(&dir);
                        return Err(io_err("claiming", src)(e));
                    }
                }
                // A folder the daemon cannot read is claimed to be failed: its names stay unknown.
                names = fs::read_dir(&inputs_dir)
                    .map(|rd| {
                        rd.filter_map(|e| e.ok())
                            .filter(|e| e.path().is_file())
                            .map(|e| e.file_name().to_string_lossy().into_owned())
                            .collect()
                    })
                    .unwrap_or_default();
                names.sort();
            }
        }
        fsync_dir(&self.inbox).map_err(io_err("syncing", &self.inbox))?;
        let record = JobRecord::claimed(&id, drop.stem(), &names, names.join(", "));
        let mut job = ClaimedJob { dir, record, _lock: lock, mirror: None };
        job.save()?;
        fsync_dir(&self.work).map_err(io_err("syncing", &self.work))?;
        Ok(Some(job))
    }

    /// Hold job `id` of a farm's shared queue here: `work/<id>/` with its lock held and `files` as its
    /// inputs. A folder left by an earlier hold of the same job (a lease since lost) is replaced.
    pub(crate) fn hold_shared(
        &self,
        id: &str,
        stem: &str,
        files: &[(String, Vec<u8>)],
    ) -> Result<ClaimedJob, SpoolError> {
        if id.is_empty() || !id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(SpoolError::Io {
                what: "holding",
                path: self.work.clone(),
                error: io::Error::new(
                    io::ErrorKind::InvalidInput,
                    format!("job id {id:?} is not a plain name"),
                ),
            });
        }
        let dir = self.work.join(id);
        if dir.exists() {
            match lock_file(&dir.join("lock"), false) {
                Ok(Some(_)) | Err(_) => {
                    let _ = fs::remove_dir_all(&dir);
                }
                Ok(None) => {
                    return Err(SpoolError::Io {
                        what: "holding",
                        path: dir,
                        error: io::Error::new(io::ErrorKind::AlreadyExists, "this job is held here already"),
                    })
                }
            }
        }
        fs::create_dir(&dir).map_err(io_err("creating", &dir))?;
        let lock = match lock_file(&dir.join("lock"), true) {
            Ok(Some(l)) => l,
            Ok(None) => return Err(io_err("locking", &dir)(io::Error::from(io::ErrorKind::WouldBlock))),
            Err(e) => return Err(io_err("locking", &dir)(e)),
        };
        let inputs = dir.join("inputs");
        fs::create_dir(&inputs).map_err(io_err("creating", &inputs))?;
        let mut names = Vec::new();
        for (name, bytes) in files {
            // Names came from a drop folder; never let one leave inputs/.
            let safe =
                Path::new(name).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if safe.is_empty() || safe.starts_with('.') {
                continue;
            }
            let p = inputs.join(&safe);
            write_atomic(&p, bytes).map_err(io_err("writing", &p))?;
            names.push(safe);
        }
        names.sort();
        let note = format!("from the farm's queue: {}", names.join(", "));
        let record = JobRecord::claimed(id, stem, &names, note);
        let mut job = ClaimedJob { dir, record, _lock: lock, mirror: None };
        job.save()?;
        fsync_dir(&self.work).map_err(io_err("syncing", &self.work))?;
        Ok(job)
    }

    /// Jobs in work/ that no live daemon holds (after a crash or restart), now held by us. Directories
    /// left half-claimed get a fresh record from their inputs, or are removed when they hold none.
    pub fn adopt_orphans(&self) -> Result<Vec<ClaimedJob>, SpoolError> {
        let mut out = Vec::new();
        let entries = fs::read_dir(&self.work).map_err(io_err("reading", &self.work))?;
        let mut dirs: Vec<PathBuf> =
            entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
        dirs.sort();
        for dir in dirs {
            let lock = match lock_file(&dir.join("lock"), false) {
                Ok(Some(l)) => l,
                Ok(None) => continue, // alive in another daemon
                Err(e) if e.kind() == io::ErrorKind::NotFound => continue, // moved away meanwhile
                Err(e) => return Err(io_err("locking", &dir)(e)),
            };
            remove_stale_temps(&dir); // a write the previous daemon did not finish
            let state_path = dir.join("state.json");
            let record = match fs::read(&state_path) {
                Ok(bytes) => serde_json::from_slice::<JobRecord>(&bytes)
                    .map_err(|e| SpoolError::BadState { path: state_path.clone(), message: e.to_string() })?,
                Err(e) if e.kind() == io::ErrorKind::NotFound => {
                    let inputs_dir = dir.join("inputs");
                    let names: Vec<String> = fs::read_dir(&inputs_dir)
                        .map(|rd| {
                            rd.filter_map(|e| e.ok())
                                .map(|e| e.file_name().to_string_lossy().into_owned())
                                .collect()
                        })
                        .unwrap_or_default();
                    if names.is_empty() {
                        let _ = fs::remove_dir_all(&dir);
                        continue;
                    }
                    let id = dir.file_name().unwrap().to_string_lossy().into_owned();
                    let stem = id.rsplitn(3, '-').last().unwrap_or(&id).to_string();
                    JobRecord::claimed(&id, &stem, &names, "claim completed after a restart".into())
                }
                Err(e) => return Err(io_err("reading", &state_path)(e)),
            };
            let mut job = ClaimedJob { dir, record, _lock: lock, mirror: None };
            if !job.dir.join("state.json").exists() {
                job.save()?;
            }
            out.push(job);
        }
        Ok(out)
    }

    #[cfg(test)]
    /// Records of every job in work/ (held by anyone), for status.
    pub(crate) fn work_records(&self) -> Vec<JobRecord> {
        read_records(&self.work)
    }
}

/// Records in `dir/*/state.json`, unreadable ones skipped.
pub fn read_records(dir: &Path) -> Vec<JobRecord> {
    let Ok(rd) = fs::read_dir(dir) else { return Vec::new() };
    let mut v: Vec<JobRecord> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| fs::read(e.path().join("state.json")).ok())
        .filter_map(|b| serde_json::from_slice(&b).ok())
        .collect();
    v.sort_by(|a: &JobRecord, b| a.id.cmp(&b.id));
    v
}

/// Sort input names into image, surface and settings by extension (case-insensitive).
pub(crate) fn classify_inputs(names: &[String]) -> Inputs {
    let mut inputs = Inputs::default();
    for n in names {
        match super::watch::kind_of(Path::new(n)) {
            Some(super::watch::FileKind::Image) if inputs.image.is_none() => inputs.image = Some(n.clone()),
            Some(super::watch::FileKind::Surface) if inputs.surface.is_none() => {
                inputs.surface = Some(n.clone())
            }
            Some(super::watch::FileKind::Settings) if inputs.settings.is_none() => {
                inputs.settings = Some(n.clone())
            }
            _ => {}
        }
    }
    inputs
}

impl ClaimedJob {
    /// Job id.
    pub fn id(&self) -> &str {
        &self.record.id
    }

    /// Where the inputs are.
    pub(crate) fn inputs_dir(&self) -> PathBuf {
        self.dir.join("inputs")
    }

    /// Path of an input by name.
    pub fn input(&self, name: &Option<String>) -> Option<PathBuf> {
        name.as_ref().map(|n| self.inputs_dir().join(n))
    }

    /// Write `state.json` atomically, then tell the mirror.
    pub fn save(&mut self) -> Result<(), SpoolError> {
        let path = self.dir.join("state.json");
        let bytes = serde_json::to_vec_pretty(&self.record).expect("record serialises");
        write_atomic(&path, &bytes).map_err(io_err("writing", &path))?;
        if let Some(m) = &self.mirror {
            (m.0)(&self.record);
        }
        Ok(())
    }

    /// Tell `mirror` every record this job saves from now on.
    pub(crate) fn set_mirror(&mut self, mirror: Mirror) {
        self.mirror = Some(mirror);
    }

    /// Change state and save.
    pub fn transition(&mut self, state: JobState, note: impl Into<String>) -> Result<(), SpoolError> {
        self.record.set_state(state, note);
        self.save()
    }

    /// Append a line to the job's print.log.
    pub fn log(&self, line: &str) {
        if let Ok(mut f) = OpenOptions::new().create(true).append(true).open(self.dir.join("print.log")) {
            let _ = writeln!(f, "{:.3} {line}", unix_now());
        }
    }

    /// Mark done and move to done/<id>/. Returns the new directory; if it cannot be finished, the
    /// job comes back still held.
    pub fn finish_done(mut self, spool: &Spool) -> Result<PathBuf, Box<Unfinished>> {
        if let Err(cause) = self.transition(JobState::Done, "") {
            return Err(Box::new(Unfinished { job: self, ending: Ending::Done, cause }));
        }
        match self.rename_into(&spool.done) {
            Ok(p) => Ok(p),
            Err(cause) => Err(Box::new(Unfinished { job: self, ending: Ending::Done, cause })),
        }
    }

    /// Finish the job as `ending` says.
    pub fn finish(self, spool: &Spool, ending: Ending) -> Result<PathBuf, Box<Unfinished>> {
        match ending {
            Ending::Done => self.finish_done(spool),
            Ending::Failed(e) => self.finish_failed(spool, e),
        }
    }

    /// Mark failed and move to failed/<id>/ with the inputs untouched and `error.json`; outputs are
    /// removed first (they are what fills a disk). Paths in the error name the job where it ends up,
    /// and a full disk says so. If it cannot be finished, the job comes back still held.
    pub(crate) fn finish_failed(
        mut self,
        spool: &Spool,
        error: StageError,
    ) -> Result<PathBuf, Box<Unfinished>> {
        if let Ok(rd) = fs::read_dir(&self.dir) {
            for e in rd.filter_map(|e| e.ok()) {
                if KEPT_WHEN_FAILED.contains(&e.file_name().to_string_lossy().as_ref()) {
                    continue;
                }
                let p = e.path();
                let _ = if p.is_dir() { fs::remove_dir_all(&p) } else { fs::remove_file(&p) };
            }
        }
        let to = spool.failed.join(&self.record.id);
        let (here, there) = (self.dir.display().to_string(), to.display().to_string());
        let mut error = StageError {
            stage: error.stage,
            reason: error.reason.replace(&here, &there),
            hint: error.hint.replace(&here, &there),
        };
        if says_disk_full(&error.reason) {
            error.hint = format!(
                "no space left on {}: free some space there, then drop the inputs again (kept in {there}/inputs)",
                spool.root.display()
            );
        }
        let path = self.dir.join("error.json");
        let bytes = serde_json::to_vec_pretty(&error).expect("error serialises");
        if let Err(e) = write_atomic(&path, &bytes) {
            let cause = io_err("writing", &path)(e);
            return Err(Box::new(Unfinished { job: self, ending: Ending::Failed(error), cause }));
        }
        self.log(&format!("failed: {error}"));
        self.record.error = Some(error.clone());
        if let Err(cause) = self.transition(JobState::Failed, error.to_string()) {
            return Err(Box::new(Unfinished { job: self, ending: Ending::Failed(error), cause }));
        }
        match self.rename_into(&spool.failed) {
            Ok(p) => Ok(p),
            Err(cause) => Err(Box::new(Unfinished { job: self, ending: Ending::Failed(error), cause })),
        }
    }

    /// Rename the job's directory into `to_dir`; on an error nothing has moved.
    fn rename_into(&self, to_dir: &Path) -> Result<PathBuf, SpoolError> {
        let to = to_dir.join(&self.record.id);
        remove_stale_temps(&self.dir);
        if !rename_noreplace(&self.dir, &to).map_err(io_err("moving", &self.dir))? {
            return Err(SpoolError::Io {
                what: "moving",
                path: self.dir.clone(),
                error: io::Error::from(io::ErrorKind::NotFound),
            });
        }
        let _ = fsync_dir(to_dir);
        let _ = fsync_dir(self.dir.parent().unwrap_or(Path::new(".")));
        // The lock only matters in work/; leave no clutter behind.
        let _ = fs::remove_file(to.join("lock"));
        Ok(to)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(p: &Path, s: &str) -> PathBuf {
        fs::write(p, s).unwrap();
        p.to_owned()
    }

    #[test]
    fn state_times_read_back_exactly() {
        // serde_json's default float parser can be one ulp off; job records compare times exactly.
        let mut rng = fastrand::Rng::with_seed(7);
        for _ in 0..100_000 {
            let at = 1.7973e9 + rng.f64() * 1e6; // unix times with µs-and-finer fractions
            let back: f64 = serde_json::from_str(&serde_json::to_string(&at).unwrap()).unwrap();
            assert_eq!(back.to_bits(), at.to_bits(), "{at}");
        }
    }

    #[test]
    fn claim_moves_inputs_and_writes_state() {
        let t = tempfile::tempdir().unwrap();
        let s = Spool::open(t.path()).unwrap();
        let img = touch(&s.inbox.join("Anna.JPG"), "i");
        let stl = touch(&s.inbox.join("anna.stl"), "s");
        let job =
            s.claim(&Dropped::Files { stem: "Anna".into(), files: vec![img.clone(), stl] }).unwrap().unwrap();
        assert!(!img.exists());
        assert_eq!(job.record.inputs.image.as_deref(), Some("Anna.JPG"));
        assert_eq!(job.record.inputs.surface.as_deref(), Some("anna.stl"));
        let on_disk: JobRecord =
            serde_json::from_slice(&fs::read(job.dir.join("state.json")).unwrap()).unwrap();
        assert_eq!(on_disk, job.record);
        // A second claim of the same (gone) key file gets nothing and leaves no directory behind.
        let again = s.claim(&Dropped::Files { stem: "Anna".into(), files: vec![img] }).unwrap();
        assert!(again.is_none());
        assert_eq!(fs::read_dir(&s.work).unwrap().count(), 1);
    }

    #[test]
    fn racing_claims_take_each_job_exactly_once() {
        let t = tempfile::tempdir().unwrap();
        let s = Spool::open(t.path()).unwrap();
        let n = 40;
        let drops: Vec<Dropped> = (0..n)
            .map(|i| {
                let a = touch(&s.inbox.join(format!("j{i}.png")), "i");
                let b = touch(&s.inbox.join(format!("j{i}.stl")), "s");
                Dropped::Files { stem: format!("j{i}"), files: vec![a, b] }
            })
            .collect();
        let won: Vec<usize> = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..4)
                .map(|_| {
                    sc.spawn(|| {
                        let mut jobs = Vec::new();
                        for d in &drops {
                            if let Some(j) = s.claim(d).unwrap() {
                                jobs.push(j);
                            }
                        }
                        jobs.len()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(won.iter().sum::<usize>(), n);
        let recs = s.work_records();
        assert_eq!(recs.len(), n);
        for r in &recs {
            assert!(r.inputs.image.is_some() && r.inputs.surface.is_some(), "{r:?}");
        }
    }

    #[test]
    fn orphans_are_adopted_only_when_unlocked() {
        let t = tempfile::tempdir().unwrap();
        let s = Spool::open(t.path()).unwrap();
        let a = touch(&s.inbox.join("a.png"), "i");
        let held = s.claim(&Dropped::Files { stem: "a".into(), files: vec![a] }).unwrap().unwrap();
        let id = held.record.id.clone();
        assert!(s.adopt_orphans().unwrap().is_empty(), "a held job is not an orphan");
        drop(held); // what a crash does to the lock
        let orphans = s.adopt_orphans().unwrap();
        assert_eq!(orphans.len(), 1);
        assert_eq!(orphans[0].record.id, id);
        // A half-claimed directory (crash before state.json) is completed from its inputs.
        let half = s.work.join("b-1-1");
        fs::create_dir_all(half.join("inputs")).unwrap();
        touch(&half.join("inputs/b.stl"), "s");
        let empty = s.work.join("c-1-1");
        fs::create_dir_all(&empty).unwrap();
        let more = s.adopt_orphans().unwrap();
        assert_eq!(more.len(), 1);
        assert_eq!(more[0].record.stem, "b");
        assert_eq!(more[0].record.inputs.surface.as_deref(), Some("b.stl"));
        assert!(!empty.exists());
    }

    #[test]
    fn failed_jobs_keep_inputs_and_say_why() {
        let t = tempfile::tempdir().unwrap();
        let s = Spool::open(t.path()).unwrap();
        let d = s.inbox.join("lamp");
        fs::create_dir(&d).unwrap();
        touch(&d.join("photo.jpg"), "not really a jpeg");
        let job = s.claim(&Dropped::Folder { stem: "lamp".into(), dir: d }).unwrap().unwrap();
        let out = job
            .finish_failed(&s, StageError::new(JobStage::ReadImage, "photo.jpg: not an image", "re-export"))
            .map_err(|u| u.cause)
            .unwrap();
        assert_eq!(fs::read_to_string(out.join("inputs/photo.jpg")).unwrap(), "not really a jpeg");
        let e: StageError = serde_json::from_slice(&fs::read(out.join("error.json")).unwrap()).unwrap();
        assert_eq!(e.stage, "read-image");
        assert!(!out.join("lock").exists());
        assert!(fs::read_dir(&s.work).unwrap().next().is_none());
    }

    #[test]
    fn rename_noreplace_never_clobbers() {
        let t = tempfile::tempdir().unwrap();
        let a = touch(&t.path().join("a"), "a");
        let b = touch(&t.path().join("b"), "b");
        assert!(rename_noreplace(&a, &b).is_err());
        assert_eq!(fs::read_to_string(&b).unwrap(), "b");
        assert!(!rename_noreplace(&t.path().join("zz"), &t.path().join("c")).unwrap());
    }
}
