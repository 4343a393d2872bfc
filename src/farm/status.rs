//! The daemon's live state as `lampshade status` shows it: the queue, each printer's state and the
//! job on it (layer k/N, %, ETA, last error). Written atomically to status.json and served on a
//! unix socket.

use super::spool::{unix_now, write_atomic, JobRecord, JobState};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// What a printer is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PrinterState {
    /// Connecting or checking a job found after a restart.
    Starting,
    /// Waiting for a job.
    Idle,
    /// Printing.
    Printing,
    /// Paused on a printer error (`last_error` holds the printer's words) or by the operator.
    Paused,
    /// Finishing its current layer before shutdown.
    Stopping,
    /// Last attempt failed; see `last_error`.
    Error,
    /// Stopped.
    Stopped,
}

impl PrinterState {
    /// The state's name, as `state.json` and the status write it.
    pub fn as_str(self) -> &'static str {
        match self {
            PrinterState::Starting => "starting",
            PrinterState::Idle => "idle",
            PrinterState::Printing => "printing",
            PrinterState::Paused => "paused",
            PrinterState::Stopping => "stopping",
            PrinterState::Error => "error",
            PrinterState::Stopped => "stopped",
        }
    }
}

impl std::fmt::Display for PrinterState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One printer's line in the status.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrinterStatus {
    /// Name.
    pub name: String,
    /// Port.
    pub port: PathBuf,
    /// Profile.
    pub profile: String,
    /// Material loaded.
    pub material: String,
    /// State.
    pub state: PrinterState,
    /// Job on it.
    pub job: Option<String>,
    /// Layers finished of the current job.
    pub layer: Option<u32>,
    /// Layers in the current job.
    pub layers: Option<u32>,
    /// Percent done.
    pub percent: Option<f64>,
    /// Seconds left, from the layers so far.
    pub eta_s: Option<f64>,
    /// Last error, kept until the next successful print.
    pub last_error: Option<String>,
    /// When the current print started (unix s).
    #[serde(default)]
    pub started_at: Option<f64>,
    /// Layer the current print started at (resumes start past 0).
    #[serde(default)]
    pub started_layer: Option<u32>,
}

/// One job in the queue.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QueueEntry {
    /// Job id.
    pub id: String,
    /// State.
    pub state: JobState,
    /// Printer, if on one.
    pub printer: Option<String>,
    /// Copies done of the total.
    pub copies: String,
}

/// The whole status document.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct FarmStatus {
    /// Daemon pid.
    pub pid: u32,
    /// Unix time of this snapshot.
    pub updated: f64,
    /// Taking new jobs (false while stopping).
    pub accepting: bool,
    /// Jobs not finished, by id.
    pub queue: Vec<QueueEntry>,
    /// Every printer.
    pub printers: Vec<PrinterStatus>,
    /// Jobs finished since start.
    pub done: u64,
    /// Jobs failed since start.
    pub failed: u64,
    /// Why the last config reload was refused, if it was.
    pub config_error: Option<String>,
    /// Top-level inbox names the farm does not take, each with why.
    #[serde(default)]
    pub ignored: Vec<String>,
    /// Why jobs wait for disk space (not admitted, or a print paused because its state cannot be
    /// saved), while that is so.
    #[serde(default)]
    pub disk: Option<String>,
    /// Inbox rescans since start (an idle inbox is rescanned only every poll interval).
    #[serde(default)]
    pub rescans: u64,
}

impl FarmStatus {
    /// One line for systemd's STATUS=.
    pub fn summary(&self) -> String {
        let waiting = self.queue.iter().filter(|q| q.printer.is_none()).count();
        let printers: Vec<String> = self
            .printers
            .iter()
            .map(|p| match (p.state, p.layer, p.layers) {
                (PrinterState::Printing, Some(k), Some(n)) => format!("{} {}/{}", p.name, k + 1, n),
                (s, _, _) => {
                    format!("{} {s}", p.name)
                }
            })
            .collect();
        format!("queue {waiting}, done {}, failed {}; {}", self.done, self.failed, printers.join(", "))
    }

    /// Human-readable text for `lampshade status`.
    pub fn render(&self) -> String {
        let mut s = format!(
            "lampshade daemon pid {} — {} ({} done, {} failed)\n",
            self.pid,
            if self.accepting { "accepting jobs" } else { "stopping" },
            self.done,
            self.failed
        );
        if let Some(e) = &self.config_error {
            s += &format!("config reload refused: {e}\n");
        }
        if let Some(d) = &self.disk {
            s += &format!("not admitting jobs: {d}\n");
        }
        for i in &self.ignored {
            s += &format!("inbox ignores {i}\n");
        }
        s += "printers:\n";
        for p in &self.printers {
            let state = p.state.as_str();
            s += &format!(
                "  {:<12} {:<9} {} ({}, {})",
                p.name,
                state,
                p.port.display(),
                p.profile,
                p.material
            );
            if let (Some(job), Some(n)) = (&p.job, p.layers) {
                let k = p.layer.map_or(0, |l| l + 1);
                s += &format!("  {job}: layer {k}/{n}");
                if let Some(pc) = p.percent {
                    s += &format!(" {pc:.1}%");
                }
                if let Some(eta) = p.eta_s {
                    s += &format!(" ETA {}", format_secs(eta));
                }
            }
            if let Some(e) = &p.last_error {
                s += &format!("  last error: {e}");
            }
            s += "\n";
        }
        s += &format!("queue ({}):\n", self.queue.len());
        for q in &self.queue {
            let state = q.state.as_str();
            s += &format!("  {:<40} {:<12} copies {}", q.id, state, q.copies);
            if let Some(p) = &q.printer {
                s += &format!(" on {p}");
            }
            s += "\n";
        }
        s
    }
}

/// Seconds as h:mm:ss.
pub(crate) fn format_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Shared, mutable status; every change marks it dirty for the writer task.
#[derive(Debug)]
pub struct StatusBoard {
    inner: Mutex<Inner>,
    /// Woken on every change.
    pub changed: tokio::sync::Notify,
    /// A change counter for any number of listeners (the web page's event streams): `changed`
    /// wakes one waiter only, and the status writer is that one.
    version: tokio::sync::watch::Sender<u64>,
    /// Stage times and failures since start, for `GET /metrics`.
    pub metrics: super::metrics::Metrics,
}

impl Default for StatusBoard {
    fn default() -> Self {
        Self {
            inner: Mutex::default(),
            changed: tokio::sync::Notify::new(),
            version: tokio::sync::watch::channel(0).0,
            metrics: super::metrics::Metrics::default(),
        }
    }
}

#[derive(Debug, Default)]
struct Inner {
    status: FarmStatus,
    jobs: BTreeMap<String, QueueEntry>,
}

impl StatusBoard {
    /// A board for these printers.
    pub fn new(printers: Vec<PrinterStatus>) -> Self {
        let b = StatusBoard::default();
        {
            let mut i = b.inner.lock().unwrap();
            i.status.pid = std::process::id();
            i.status.accepting = true;
            i.status.printers = printers;
        }
        b
    }

    fn edit(&self, f: impl FnOnce(&mut Inner)) {
        {
            let mut i = self.inner.lock().unwrap();
            f(&mut i);
            i.status.updated = unix_now();
        }
        self.changed.notify_one();
        self.version.send_modify(|v| *v += 1);
    }

    /// A receiver that sees every later change (its value is a change counter).
    pub(crate) fn subscribe(&self) -> tokio::sync::watch::Receiver<u64> {
        self.version.subscribe()
    }

    /// Record a job's current state; finished jobs leave the queue and count.
    pub fn job(&self, r: &JobRecord) {
        self.edit(|i| match r.state {
            JobState::Done => {
                i.jobs.remove(&r.id);
                i.status.done += 1;
            }
            JobState::Failed => {
                i.jobs.remove(&r.id);
                i.status.failed += 1;
                self.metrics.failed(r.error.as_ref().map(|e| e.stage));
            }
            state => {
                let total = r.settings.as_ref().map_or(1, |s| s.copies);
                let printer = if matches!(state, JobState::Printing | JobState::Paused | JobState::AtPrinter)
                {
                    r.printer.clone()
                } else {
                    None
                };
                i.jobs.insert(
                    r.id.clone(),
                    QueueEntry {
                        id: r.id.clone(),
                        state,
                        printer,
                        copies: format!("{}/{}", r.copies_done, total),
                    },
                );
            }
        });
    }

    /// Drop a job from the queue without counting it (a farm's job now held by another host).
    pub(crate) fn forget(&self, id: &str) {
        self.edit(|i| {
            i.jobs.remove(id);
        });
    }

    /// Count drops that failed before they became jobs (unpaired, ambiguous).
    pub(crate) fn count_failed(&self, n: u64) {
        if n > 0 {
            for _ in 0..n {
                self.metrics.failed(Some(super::spool::JobStage::Pair));
            }
            self.edit(|i| i.status.failed += n);
        }
    }

    /// Change one printer's line.
    pub fn printer(&self, name: &str, f: impl FnOnce(&mut PrinterStatus)) {
        self.edit(|i| {
            if let Some(p) = i.status.printers.iter_mut().find(|p| p.name == name) {
                f(p);
            }
        });
    }

    /// A printer finished layer `k` of `n`: update %, ETA from the pace since the print started.
    pub(crate) fn layer_finished(&self, name: &str, k: u32, n: u32) {
        self.printer(name, |p| {
            p.layer = Some(k);
            p.layers = Some(n);
            p.percent = Some(100.0 * (k + 1) as f64 / n.max(1) as f64);
            if let (Some(t0), Some(l0)) = (p.started_at, p.started_layer) {
                let done = (k + 1).saturating_sub(l0) as f64;
                if done > 0.0 {
                    let per = (unix_now() - t0) / done;
                    p.eta_s = Some(per * (n - k - 1) as f64);
                }
            }
        });
    }

    /// Set whether the daemon is taking new jobs.
    pub(crate) fn set_accepting(&self, yes: bool) {
        self.edit(|i| i.status.accepting = yes);
    }

    /// Record (or clear) a refused config reload.
    pub(crate) fn set_config_error(&self, e: Option<String>) {
        self.edit(|i| i.status.config_error = e);
    }

    /// Record the inbox names ignored at the last rescan.
    pub(crate) fn set_ignored(&self, names: Vec<String>) {
        if self.inner.lock().unwrap().status.ignored != names {
            self.edit(|i| i.status.ignored = names);
        }
    }

    /// Record (or clear) why jobs wait for disk space.
    pub(crate) fn set_disk(&self, why: Option<String>) {
        if self.inner.lock().unwrap().status.disk != why {
            self.edit(|i| i.status.disk = why);
        }
    }

    /// Count one rescan (not a change worth rewriting status.json for).
    pub(crate) fn count_rescan(&self) {
        self.inner.lock().unwrap().status.rescans += 1;
    }

    /// A consistent copy of the status.
    pub fn snapshot(&self) -> FarmStatus {
        let i = self.inner.lock().unwrap();
        let mut s = i.status.clone();
        s.queue = i.jobs.values().cloned().collect();
        s
    }
}

/// Write `status` to `path` atomically.
pub(crate) fn write_status_file(path: &Path, status: &FarmStatus) -> std::io::Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    write_atomic(path, &serde_json::to_vec_pretty(status).expect("status serialises"))
}

/// Why the daemon's status could not be read.
#[derive(Debug, thiserror::Error)]
pub enum StatusReadError {
    /// Reading the socket or the file failed part way.
    #[error("reading {path}: {error}")]
    Io {
        /// The socket or file.
        path: PathBuf,
        /// The I/O error (in the message, so not a `source` that a report would print again).
        error: std::io::Error,
    },
    /// What came back is not a status document.
    #[error("{path}: not a status document: {error}")]
    NotStatus {
        /// The socket or file.
        path: PathBuf,
        /// The parse error (in the message, so not a `source` that a report would print again).
        error: serde_json::Error,
    },
    /// The socket exists but this user may not connect.
    #[error("{path}: permission denied: {hint}")]
    PermissionDenied {
        /// The socket.
        path: PathBuf,
        /// Who may read it.
        hint: String,
    },
    /// Neither a status file nor a socket is configured.
    #[error("the config names no status file or socket ([status] file/socket)")]
    NotConfigured,
    /// Neither answered.
    #[error("daemon status unavailable ({0}); is `lampshade daemon` running?")]
    Unavailable(String),
}

/// Read the status from a socket (preferred, live) or the file.
pub fn read_status(socket: Option<&Path>, file: Option<&Path>) -> Result<FarmStatus, StatusReadError> {
    use std::io::Read;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |error| StatusReadError::Io { path, error }
    };
    let parse = |path: &Path| {
        let path = path.to_path_buf();
        move |error| StatusReadError::NotStatus { path, error }
    };
    let mut why = Vec::new();
    if let Some(sock) = socket {
        match std::os::unix::net::UnixStream::connect(sock) {
            Ok(mut s) => {
                s.set_read_timeout(Some(std::time::Duration::from_secs(5))).map_err(io(sock))?;
                let mut buf = Vec::new();
                s.read_to_end(&mut buf).map_err(io(sock))?;
                return serde_json::from_slice(&buf).map_err(parse(sock));
            }
            Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => {
                return Err(StatusReadError::PermissionDenied {
                    path: sock.to_path_buf(),
                    hint: socket_access_hint(sock),
                });
            }
            Err(e) => why.push(format!("{}: {e}", sock.display())),
        }
    }
    if let Some(f) = file {
        match std::fs::read(f) {
            Ok(b) => return serde_json::from_slice(&b).map_err(parse(f)),
            Err(e) => why.push(format!("{}: {e}", f.display())),
        }
    }
    if why.is_empty() {
        return Err(StatusReadError::NotConfigured);
    }
    Err(StatusReadError::Unavailable(why.join("; ")))
}

/// Who may read the status socket: its group (the unit's group), named.
fn socket_access_hint(sock: &Path) -> String {
    use std::os::unix::fs::MetadataExt;
    let Ok(md) = std::fs::metadata(sock) else {
        return format!(
            "a directory above it is closed to you; the socket is for the daemon's group (see {})",
            sock.parent().map_or("/".into(), |p| p.display().to_string())
        );
    };
    let group = nix::unistd::Group::from_gid(nix::unistd::Gid::from_raw(md.gid()))
        .ok()
        .flatten()
        .map_or_else(|| md.gid().to_string(), |g| g.name);
    format!(
        "only members of group {group} (the daemon's group) may read it; add yourself \
         (usermod -aG {group} $USER, then log in again) or read the status file with --file"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eta_and_percent_follow_layers() {
        let b = StatusBoard::new(vec![PrinterStatus {
            name: "p".into(),
            port: "/dev/x".into(),
            profile: "a".into(),
            material: "m".into(),
            state: PrinterState::Printing,
            job: Some("j".into()),
            layer: None,
            layers: Some(10),
            percent: None,
            eta_s: None,
            last_error: None,
            started_at: Some(unix_now() - 4.0),
            started_layer: Some(0),
        }]);
        b.layer_finished("p", 3, 10);
        let s = b.snapshot();
        let p = &s.printers[0];
        assert_eq!(p.percent, Some(40.0));
        let eta = p.eta_s.unwrap();
        assert!((eta - 6.0).abs() < 0.5, "4 layers in 4 s, 6 to go: {eta}");
        assert!(s.summary().contains("p 4/10"), "{}", s.summary());
        assert!(s.render().contains("layer 4/10 40.0% ETA 0:00:06"), "{}", s.render());
    }
}
