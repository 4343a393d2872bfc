//! The host side of the printer link: connect, stream a job ahead of the exposing layer,
//! survive line faults, and report progress.
//!
//! ```no_run
//! # async fn demo(job: Box<dyn lampshade::printer::job::LayerSource>) -> anyhow::Result<()> {
//! use lampshade::printer::host::*;
//! let mut session = PrintSession::connect("/tmp/printer0", 115200, ConnectOptions::default()).await?;
//! let (events_tx, mut events) = tokio::sync::mpsc::unbounded_channel();
//! let (control, control_rx) = control_channel();
//! let outcome = session.print("job-1", job, Start::Beginning, events_tx, control_rx).await?;
//! # let _ = (control, events.try_recv(), outcome); Ok(()) }
//! ```

use crate::printer::job::{LayerSource, PrintLayer};
use crate::printer::link::{self, LinkEvent, OpenError, SerialLink};
use crate::printer::protocol::{
    encode_frame, numbered_line, Capabilities, LayerAnnounce, PrinterMsg, PrinterStatus, FRAME_ABORT,
    FRAME_DATA, FRAME_HEADER_LEN, FRAME_TRAILER_LEN, MAX_FRAME_PAYLOAD, PROTOCOL_VERSION,
};
use std::collections::VecDeque;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio::time::Instant;

/// How the host talks to a printer.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// Give up connecting (no capability answer) after this long.
    pub handshake_timeout: Duration,
    /// Wait this long for a command's `ok` (each `busy:` restarts it) before re-syncing.
    pub command_timeout: Duration,
    /// Preferred frame payload; the printer's `max_payload` caps it.
    pub frame_payload: u32,
    /// Preferred frames in flight; the printer's `window` caps it.
    pub window: u32,
    /// Keep trying to reopen a lost port this long.
    pub reconnect_for: Duration,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            handshake_timeout: Duration::from_secs(3),
            command_timeout: Duration::from_secs(2),
            frame_payload: 4096,
            window: 16,
            reconnect_for: Duration::from_secs(30),
        }
    }
}

/// Why the host could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    /// The port could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// The device did not answer like a lampshade printer.
    #[error("{port}: no lampshade printer answered within {waited_ms} ms ({heard})")]
    NoProtocol {
        /// Port path.
        port: String,
        /// How long we waited.
        waited_ms: u128,
        /// What we heard instead.
        heard: String,
    },
    /// The printer speaks a protocol version we do not.
    #[error("{port}: printer speaks protocol {got}, this host speaks {PROTOCOL_VERSION}")]
    Version {
        /// Port path.
        port: String,
        /// Announced version.
        got: u32,
    },
    /// The line was lost (hang-up, read/write failure).
    #[error("link lost: {0}")]
    Lost(String),
    /// The printer restarted.
    #[error("printer rebooted")]
    Rebooted,
    /// The printer refused a command.
    #[error("printer refused `{cmd}`: {reason}")]
    Refused {
        /// The command.
        cmd: String,
        /// The printer's `Error:` text.
        reason: String,
    },
    /// The printer stopped answering a command.
    #[error("no answer to `{0}` after re-syncing")]
    NoAnswer(String),
    /// The printer went silent: no line at all for this long while a command waited.
    #[error("printer silent for {waited_ms} ms (no answer to `{cmd}`)")]
    Silent {
        /// The command left unanswered.
        cmd: String,
        /// How long nothing was heard.
        waited_ms: u128,
    },
    /// A resume was asked for but the printer does not hold this job.
    #[error("cannot resume job {job}: the printer holds {printer}")]
    ResumeRefused {
        /// The job we wanted to resume.
        job: String,
        /// What the printer reports.
        printer: String,
    },
    /// The job's layers could not be read.
    #[error("job: {0}")]
    Job(String),
    /// Cancel was asked for during a transfer.
    #[error("cancelled")]
    Cancelled,
}

/// Where a print starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// A new job from layer 0 (the printer must not be mid-job).
    Beginning,
    /// Continue a job the printer holds, from the layer it proves it needs next.
    Resume,
}

/// How a print ended.
#[derive(Debug, Clone, PartialEq)]
pub enum PrintOutcome {
    /// Every layer was exposed.
    Finished {
        /// Layers in the job.
        layers: u32,
    },
    /// The printer rebooted or lost the job; it was not continued blind.
    Interrupted {
        /// Last layer the printer reported finished before the interruption.
        last_finished: Option<u32>,
        /// What happened.
        reason: String,
    },
    /// Cancelled through the control handle.
    Cancelled {
        /// Last layer finished before the cancel.
        last_finished: Option<u32>,
    },
    /// The link failed for good (reconnect gave up) or the printer refused to go on.
    Failed {
        /// Why.
        reason: String,
        /// Last layer finished.
        last_finished: Option<u32>,
    },
}

/// A request to a running print.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControlCmd {
    /// Pause after the layer exposing now.
    Pause,
    /// Resume a pause (also after a printer fault has been cleared).
    Resume,
    /// Cancel the job.
    Cancel,
}

/// Handle to pause, resume and cancel a running print; clone freely.
#[derive(Debug, Clone)]
pub struct PrintControl(mpsc::UnboundedSender<ControlCmd>);

impl PrintControl {
    /// Pause after the layer exposing now.
    pub fn pause(&self) {
        let _ = self.0.send(ControlCmd::Pause);
    }
    /// Resume.
    pub fn resume(&self) {
        let _ = self.0.send(ControlCmd::Resume);
    }
    /// Cancel.
    pub fn cancel(&self) {
        let _ = self.0.send(ControlCmd::Cancel);
    }
}

/// The receiving end `print` takes.
pub type ControlReceiver = mpsc::UnboundedReceiver<ControlCmd>;

/// A control handle and the receiver to pass to [`PrintSession::print`].
pub fn control_channel() -> (PrintControl, ControlReceiver) {
    let (tx, rx) = mpsc::unbounded_channel();
    (PrintControl(tx), rx)
}

/// Progress after a finished layer.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// Layers finished (k of N, 1-based).
    pub layer: u32,
    /// Layers in the job.
    pub total: u32,
    /// Percent finished.
    pub percent: f64,
    /// Since the print started.
    pub elapsed: Duration,
    /// Estimated time left.
    pub eta: Option<Duration>,
    /// Mask bytes per second while the link was transferring.
    pub throughput_bps: f64,
    /// Layers stored in the printer ahead of the one exposing.
    pub ahead: u32,
}

/// What a print reports while it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum PrintEvent {
    /// Before the first layer: does the line keep up with the printer?
    LinkCheck {
        /// Mask bytes per second the job needs on average at the printer's real speed.
        needed_bps: f64,
        /// Worst single sampled layer, bytes per second.
        worst_bps: f64,
        /// What the line carries (baud / 10, less framing).
        line_bps: f64,
        /// True when the printer will wait for data.
        too_slow: bool,
        /// The same said in words, with numbers.
        message: String,
    },
    /// A layer reached a printer slot (verified).
    LayerSent {
        /// Layer index.
        index: u32,
        /// Mask bytes.
        bytes: usize,
    },
    /// The printer started exposing a layer.
    LayerStarted(u32),
    /// The printer finished a layer.
    LayerFinished(Progress),
    /// The job paused (by request or printer fault).
    Paused(String),
    /// The job resumed.
    Resumed,
    /// The printer reported a fault; the job is paused until resumed.
    PrinterError(String),
    /// The printer stopped answering (a hung firmware, a stalled line); the host keeps trying.
    NotAnswering {
        /// What the host was waiting for.
        waiting_for: String,
        /// How long it has heard nothing.
        silent: Duration,
    },
    /// The printer answers again after [`PrintEvent::NotAnswering`].
    Answering {
        /// How long it was silent.
        silent: Duration,
    },
    /// The line was lost; retrying.
    Reconnecting {
        /// Attempt number.
        attempt: u32,
        /// Why.
        reason: String,
    },
    /// Reconnected; streaming goes on from this layer.
    Reconnected {
        /// Next layer to send.
        next: u32,
        /// Last layer the printer reports finished.
        last_finished: Option<u32>,
    },
    /// A frame was resent (corrupt or lost).
    FrameResent {
        /// Layer index.
        layer: u32,
        /// Byte offset.
        offset: u32,
    },
}

/// Events go here; unbounded so the link never waits on a slow listener.
pub type EventSender = mpsc::UnboundedSender<PrintEvent>;

/// An open connection to a printer that answered the handshake.
pub struct PrintSession {
    port: String,
    baud: u32,
    opts: ConnectOptions,
    conn: Conn,
}

struct Conn {
    link: SerialLink,
    baud: u32,
    next_line: u32,
    seq: u16,
    caps: Capabilities,
    /// When the printer last said anything.
    last_heard: Instant,
    /// Whether [`PrintEvent::NotAnswering`] went out and no line came since.
    silent_reported: bool,
}

/// Job state as the reports tell it.
struct Tracker {
    total: u32,
    next_to_send: u32,
    started: u32,
    last_finished: Option<u32>,
    fault: Option<String>,
    rebooted: bool,
    job_done: bool,
    t0: std::time::Instant,
    finished_this_session: u32,
    first_finish: Option<std::time::Instant>,
    /// Printer seconds of each layer (0 until sent), for the ETA.
    layer_s: Vec<f64>,
    /// Printer seconds of the layers finished after `first_finish`.
    nominal_since_first: f64,
    bytes_sent: u64,
    link_busy: Duration,
    events: EventSender,
    pending: VecDeque<ControlCmd>,
}

impl Tracker {
    fn emit(&self, e: PrintEvent) {
        let _ = self.events.send(e);
    }

    /// Update from an unsolicited report; returns false for messages meant for the waiter.
    fn on_report(&mut self, msg: &PrinterMsg, boot_id: u64) -> bool {
        match msg {
            PrinterMsg::LayerStart(k) => {
                self.started = self.started.max(k + 1);
                self.emit(PrintEvent::LayerStarted(*k));
            }
            PrinterMsg::LayerDone { index, .. } => {
                if self.last_finished.is_none_or(|l| *index > l) {
                    self.last_finished = Some(*index);
                    self.started = self.started.max(index + 1);
                    self.finished_this_session += 1;
                    let now = std::time::Instant::now();
                    if self.first_finish.is_some() {
                        self.nominal_since_first += self.layer_s.get(*index as usize).copied().unwrap_or(0.0);
                    }
                    let first = *self.first_finish.get_or_insert(now);
                    let done = index + 1;
                    let eta = self.eta(*index, now.duration_since(first));
                    let busy = self.link_busy.as_secs_f64();
                    self.emit(PrintEvent::LayerFinished(Progress {
                        layer: done,
                        total: self.total,
                        percent: 100.0 * done as f64 / self.total.max(1) as f64,
                        elapsed: self.t0.elapsed(),
                        eta,
                        throughput_bps: if busy > 0.0 { self.bytes_sent as f64 / busy } else { 0.0 },
                        ahead: self.next_to_send.saturating_sub(self.started),
                    }));
                }
            }
            PrinterMsg::JobDone(_) => self.job_done = true,
            PrinterMsg::Fault(reason) => {
                self.fault = Some(reason.clone());
                self.emit(PrintEvent::PrinterError(reason.clone()));
                self.emit(PrintEvent::Paused(format!("printer fault: {reason}")));
            }
            PrinterMsg::Start => self.rebooted = true,
            PrinterMsg::Caps(c) if c.boot_id != boot_id => self.rebooted = true,
            _ => return false,
        }
        true
    }

    /// Time left after layer `done_index` finished, `wall` after the first finish this session.
    ///
    /// The printer's own layer times (bottom layers are several times longer) scaled by how fast
    /// it really went (a time-scaled mock, waits for data); layers not yet read count as the last
    /// one sent (after the bottom and transition layers, a job's layers take the same time).
    fn eta(&self, done_index: u32, wall: Duration) -> Option<Duration> {
        if self.finished_this_session < 2 {
            return None;
        }
        let remaining = self.total.saturating_sub(done_index + 1) as f64;
        if self.nominal_since_first <= 0.0 {
            // No layer times known (all finished layers were sent by an earlier session).
            let per = wall.as_secs_f64() / (self.finished_this_session - 1) as f64;
            return Some(Duration::from_secs_f64(per * remaining));
        }
        let last_known = self.layer_s[..self.next_to_send.min(self.total) as usize]
            .iter()
            .rev()
            .find(|&&s| s > 0.0)
            .copied()
            .unwrap_or(0.0);
        let left: f64 = self.layer_s[(done_index + 1).min(self.total) as usize..]
            .iter()
            .map(|&s| if s > 0.0 { s } else { last_known })
            .sum();
        let rate = wall.as_secs_f64() / self.nominal_since_first;
        Some(Duration::from_secs_f64((left * rate).max(0.0)))
    }

    fn sync(&mut self, st: &PrinterStatus, slots: u32) {
        self.next_to_send = st.next;
        self.last_finished = st.last_finished;
        // Stored layers not yet started occupy slots.
        let stored = slots.saturating_sub(st.free);
        self.started = st.next.saturating_sub(stored);
        if st.state == "fault" && self.fault.is_none() {
            self.fault = Some("printer reports a fault".into());
        }
        if st.state == "finished" {
            self.job_done = true;
        }
    }
}

/// What a command got back.
#[derive(Debug, Default)]
struct Reply {
    lines: Vec<PrinterMsg>,
}

impl PrintSession {
    /// Open `port` and handshake: a clear error within `handshake_timeout` for a missing or
    /// busy port or a device that does not speak the protocol.
    pub async fn connect(port: &str, baud: u32, opts: ConnectOptions) -> Result<PrintSession, HostError> {
        let conn = Conn::open(port, baud, &opts).await?;
        Ok(PrintSession { port: port.to_string(), baud, opts, conn })
    }

    /// Close the port and wait until it is released (it is held exclusively).
    pub async fn close(mut self) {
        self.conn.link.close().await;
    }

    /// What the printer announced.
    pub fn capabilities(&self) -> &Capabilities {
        &self.conn.caps
    }

    /// Ask the printer which job it holds and which layer it last finished (daemon restart).
    pub async fn status(&mut self) -> Result<PrinterStatus, HostError> {
        let mut tr = Tracker::detached();
        self.conn.status(&mut tr, &self.opts).await
    }

    /// Send one command outside a print (for example `M6006` to unpause a held job).
    pub async fn command(&mut self, cmd: &str) -> Result<(), HostError> {
        let mut tr = Tracker::detached();
        self.conn.command(cmd, &mut tr, &self.opts).await.map(|_| ())
    }

    /// Stream `job` (id `job_id`, no spaces) to the printer and follow it to the end.
    ///
    /// `Err` only when the job could not start (refused, resume not provable); once it runs,
    /// every ending is a [`PrintOutcome`].
    pub async fn print(
        &mut self,
        job_id: &str,
        mut job: Box<dyn LayerSource>,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
    ) -> Result<PrintOutcome, HostError> {
        let job_id: String =
            job_id.chars().map(|c| if c.is_ascii_graphic() && c != ';' { c } else { '_' }).collect();
        let total = job.layer_count();
        if total == 0 {
            return Err(HostError::Job("the job has no layers".into()));
        }
        let mut tr = Tracker::new(total, events);
        let payload =
            self.opts.frame_payload.min(self.conn.caps.max_payload).clamp(64, MAX_FRAME_PAYLOAD as u32);
        tr.emit(link_check(job.as_mut(), self.baud, payload)?);
        let slots = self.conn.caps.slots;
        match start {
            Start::Beginning => {
                let cmd = format!("M6000 J{job_id} L{total}");
                self.conn.command(&cmd, &mut tr, &self.opts).await?;
                tr.next_to_send = 0;
            }
            Start::Resume => {
                let st = self.conn.status(&mut tr, &self.opts).await?;
                if st.job.as_deref() != Some(job_id.as_str()) || st.layers != total {
                    return Err(HostError::ResumeRefused { job: job_id, printer: st.to_line() });
                }
                if matches!(st.state.as_str(), "cancelled") {
                    return Err(HostError::ResumeRefused { job: job_id, printer: st.to_line() });
                }
                tr.sync(&st, slots);
                // Found in a fault after a restart: say so, and wait for it to clear.
                if let Some(f) = tr.fault.clone() {
                    tr.emit(PrintEvent::PrinterError(f));
                }
            }
        }
        loop {
            let r = self.run_job(job.as_mut(), &mut tr, &mut control).await;
            match r {
                Ok(outcome) => return Ok(outcome),
                Err(HostError::Rebooted) => {
                    return Ok(PrintOutcome::Interrupted {
                        last_finished: tr.last_finished,
                        reason: "the printer rebooted mid-job".into(),
                    })
                }
                Err(HostError::Cancelled) => {
                    return Ok(self.cancel_job(&mut tr).await);
                }
                // A silent printer is treated like a lost line: reopen, re-sync from its status and
                // go on; a printer that never answers again fails the job when reconnecting gives up.
                Err(e @ HostError::Silent { .. }) => {
                    match self.reconnect(&mut tr, &job_id, e.to_string()).await {
                        Ok(()) => {}
                        Err(outcome) => return Ok(outcome),
                    }
                }
                Err(HostError::Lost(why)) => match self.reconnect(&mut tr, &job_id, why).await {
                    Ok(()) => {}
                    Err(outcome) => return Ok(outcome),
                },
                Err(e) => {
                    return Ok(PrintOutcome::Failed {
                        reason: e.to_string(),
                        last_finished: tr.last_finished,
                    });
                }
            }
        }
    }

    async fn cancel_job(&mut self, tr: &mut Tracker) -> PrintOutcome {
        let _ = self.conn.command("M6007", tr, &self.opts).await;
        PrintOutcome::Cancelled { last_finished: tr.last_finished }
    }

    /// Reopen the port with back-off; `Err` is the job's final outcome.
    async fn reconnect(&mut self, tr: &mut Tracker, job_id: &str, why: String) -> Result<(), PrintOutcome> {
        let boot = self.conn.caps.boot_id;
        let deadline = Instant::now() + self.opts.reconnect_for;
        let mut delay = Duration::from_millis(100);
        let mut attempt = 0;
        let mut last_err = why.clone();
        loop {
            attempt += 1;
            tr.emit(PrintEvent::Reconnecting { attempt, reason: last_err.clone() });
            tokio::time::sleep(delay).await;
            // Close the dead link first: the port is opened exclusively.
            self.conn.link.close().await;
            match Conn::open(&self.port, self.baud, &self.opts).await {
                Ok(c) => {
                    self.conn = c;
                    if self.conn.caps.boot_id != boot {
                        return Err(PrintOutcome::Interrupted {
                            last_finished: tr.last_finished,
                            reason: "the printer rebooted while the line was down".into(),
                        });
                    }
                    match self.conn.status(tr, &self.opts).await {
                        Ok(st) if st.job.as_deref() == Some(job_id) => {
                            tr.sync(&st, self.conn.caps.slots);
                            tr.emit(PrintEvent::Reconnected {
                                next: tr.next_to_send,
                                last_finished: tr.last_finished,
                            });
                            return Ok(());
                        }
                        Ok(st) => {
                            return Err(PrintOutcome::Interrupted {
                                last_finished: tr.last_finished,
                                reason: format!(
                                    "after reconnecting the printer no longer holds the job ({})",
                                    st.to_line()
                                ),
                            })
                        }
                        Err(e) => last_err = e.to_string(),
                    }
                }
                Err(e) => last_err = e.to_string(),
            }
            if Instant::now() + delay > deadline {
                return Err(PrintOutcome::Failed {
                    reason: format!("link lost ({why}); reconnecting gave up: {last_err}"),
                    last_finished: tr.last_finished,
                });
            }
            delay = (delay * 2).min(Duration::from_secs(2));
        }
    }

    async fn run_job(
        &mut self,
        job: &mut dyn LayerSource,
        tr: &mut Tracker,
        control: &mut ControlReceiver,
    ) -> Result<PrintOutcome, HostError> {
        let slots = self.conn.caps.slots;
        let mut paused = false;
        let mut idle_since = Instant::now();
        loop {
            while let Ok(c) = control.try_recv() {
                tr.pending.push_back(c);
            }
            while let Some(c) = tr.pending.pop_front() {
                match c {
                    ControlCmd::Cancel => return Err(HostError::Cancelled),
                    ControlCmd::Pause if !paused => {
                        self.conn.command("M6005", tr, &self.opts).await?;
                        paused = true;
                        tr.emit(PrintEvent::Paused("paused by request".into()));
                    }
                    ControlCmd::Resume if paused || tr.fault.is_some() => {
                        self.conn.command("M6006", tr, &self.opts).await?;
                        paused = false;
                        tr.fault = None;
                        tr.emit(PrintEvent::Resumed);
                    }
                    _ => {}
                }
            }
            if tr.rebooted {
                return Err(HostError::Rebooted);
            }
            if tr.job_done || tr.last_finished.is_some_and(|l| l + 1 >= tr.total) {
                return Ok(PrintOutcome::Finished { layers: tr.total });
            }
            let in_printer = tr.next_to_send.saturating_sub(tr.started);
            let can_send = !paused && tr.fault.is_none() && tr.next_to_send < tr.total && in_printer < slots;
            if can_send {
                let index = tr.next_to_send;
                let layer = job.layer(index).map_err(|e| HostError::Job(format!("layer {index}: {e:#}")))?;
                if layer.index != index {
                    return Err(HostError::Job(format!(
                        "asked for layer {index}, got layer {}",
                        layer.index
                    )));
                }
                let t = Instant::now();
                self.conn.send_layer(&layer, tr, control, &self.opts).await?;
                tr.link_busy += t.elapsed();
                tr.bytes_sent += layer.mask.len() as u64;
                if let Some(s) = tr.layer_s.get_mut(index as usize) {
                    *s = layer_seconds(&layer);
                }
                tr.next_to_send = index + 1;
                tr.emit(PrintEvent::LayerSent { index, bytes: layer.mask.len() });
                idle_since = Instant::now();
                continue;
            }
            // Nothing to send: wait for a report or a control request.
            let deadline = Instant::now() + Duration::from_millis(500);
            let events = tr.events.clone();
            tokio::select! {
                c = control.recv() => {
                    if let Some(c) = c { tr.pending.push_back(c); }
                }
                m = self.conn.next_msg(deadline, &events) => {
                    if let Some(m) = m? {
                        tr.on_report(&m, self.conn.caps.boot_id);
                    }
                }
            }
            // Reports can be lost with a line; re-sync from the printer after a quiet spell.
            if idle_since.elapsed() > Duration::from_secs(3) && !paused && tr.fault.is_none() {
                let st = self.conn.status(tr, &self.opts).await?;
                tr.sync(&st, slots);
                idle_since = Instant::now();
            }
            // A fault cleared at the printer itself (its operator pressed resume there): go on.
            if tr.fault.is_some() && !paused && idle_since.elapsed() > Duration::from_secs(1) {
                let st = self.conn.status(tr, &self.opts).await?;
                idle_since = Instant::now();
                if st.state == "printing" {
                    tr.fault = None;
                    tr.sync(&st, slots);
                    tr.emit(PrintEvent::Resumed);
                }
            }
        }
    }
}

impl Tracker {
    fn new(total: u32, events: EventSender) -> Self {
        Tracker {
            total,
            next_to_send: 0,
            started: 0,
            last_finished: None,
            fault: None,
            rebooted: false,
            job_done: false,
            t0: std::time::Instant::now(),
            finished_this_session: 0,
            first_finish: None,
            layer_s: vec![0.0; total as usize],
            nominal_since_first: 0.0,
            bytes_sent: 0,
            link_busy: Duration::ZERO,
            events,
            pending: VecDeque::new(),
        }
    }

    fn detached() -> Self {
        let (tx, _rx) = mpsc::unbounded_channel();
        Tracker::new(0, tx)
    }
}

/// Bytes a layer announcement (`M6001 …` with number and checksum) and its `ok` cost on the line.
const ANNOUNCE_BYTES: f64 = 120.0;

/// Compare what the job needs with what the line carries, from a sample of the job's own layers
/// (every layer of a job up to 64 layers): their mask sizes, framed at `payload` bytes a frame,
/// against the time the printer spends on each.
fn link_check(job: &mut dyn LayerSource, baud: u32, payload: u32) -> Result<PrintEvent, HostError> {
    let total = job.layer_count();
    let samples = total.min(64);
    let payload = payload.max(1) as f64;
    let (mut bytes, mut wire, mut secs, mut worst) = (0f64, 0f64, 0f64, 0f64);
    for s in 0..samples {
        let i = (s as u64 * total as u64 / samples as u64) as u32;
        let l = job.layer(i).map_err(|e| HostError::Job(format!("layer {i}: {e:#}")))?;
        let d = layer_seconds(&l).max(0.05);
        let m = l.mask.len() as f64;
        bytes += m;
        wire += m + (m / payload).ceil() * (FRAME_HEADER_LEN + FRAME_TRAILER_LEN) as f64 + ANNOUNCE_BYTES;
        secs += d;
        worst = f64::max(worst, m / d);
    }
    let needed = if secs > 0.0 { bytes / secs } else { 0.0 };
    // 8N1 is 10 bits a byte; of those, the share that is mask (frame headers, CRCs, announcements
    // cost the rest; acks travel the other way).
    let line = baud as f64 / 10.0 * if wire > 0.0 { bytes / wire } else { 1.0 };
    let too_slow = needed > line;
    let mean_layer = bytes / samples.max(1) as f64;
    let mean_time = secs / samples.max(1) as f64;
    let mut message = if too_slow {
        format!(
            "link too slow: layers average {:.1} KB every {:.1} s, needing {:.1} KB/s; {} baud carries {:.1} KB/s, so the printer will wait about {:.1} s per layer",
            mean_layer / 1e3,
            mean_time,
            needed / 1e3,
            baud,
            line / 1e3,
            mean_layer / line - mean_time
        )
    } else {
        format!(
            "link ok: layers average {:.1} KB every {:.1} s, needing {:.1} KB/s of the {:.1} KB/s {} baud carries ({:.0} %)",
            mean_layer / 1e3,
            mean_time,
            needed / 1e3,
            line / 1e3,
            baud,
            100.0 * needed / line
        )
    };
    if !too_slow && worst > line {
        message.push_str(&format!(
            "; the busiest layer needs {:.1} KB/s, more than the line, so the printer may wait where such layers run longer than its slots hold",
            worst / 1e3
        ));
    }
    Ok(PrintEvent::LinkCheck { needed_bps: needed, worst_bps: worst, line_bps: line, too_slow, message })
}

/// Real seconds the printer spends on a layer.
pub fn layer_seconds(l: &PrintLayer) -> f64 {
    crate::printer::protocol::layer_duration_s(
        l.light_off_delay_s,
        l.exposure_s,
        l.lift_mm,
        l.lift_speed_mm_min,
        l.retract_speed_mm_min,
    )
}

struct Frame {
    offset: u32,
    len: u32,
    acked: bool,
    /// Seq of the latest transmission, while in flight.
    in_flight: Option<u16>,
}

impl Conn {
    async fn open(port: &str, baud: u32, opts: &ConnectOptions) -> Result<Conn, HostError> {
        let link = link::open(port, baud)?;
        let mut c = Conn {
            link,
            baud,
            next_line: 1,
            seq: 0,
            caps: Capabilities {
                proto: 0,
                firmware: String::new(),
                printer: String::new(),
                resolution: (0, 0),
                pitch_um: (0.0, 0.0),
                z_max_mm: 0.0,
                slots: 0,
                max_payload: 0,
                window: 0,
                boot_id: 0,
            },
            last_heard: Instant::now(),
            silent_reported: false,
        };
        c.handshake(port, opts).await?;
        Ok(c)
    }

    async fn handshake(&mut self, port: &str, opts: &ConnectOptions) -> Result<(), HostError> {
        let t0 = Instant::now();
        let deadline = t0 + opts.handshake_timeout;
        let mut heard: Vec<String> = Vec::new();
        while Instant::now() < deadline {
            // An abort frame first: a printer left in a layer transfer returns to command mode.
            let mut abort = Vec::new();
            encode_frame(&mut abort, 0, FRAME_ABORT, 0, &[]);
            abort.push(b'\n');
            self.link.send(abort);
            self.link.send_line("M110 N0");
            self.link.send_line(&numbered_line(1, "M115"));
            let attempt_end = (Instant::now() + Duration::from_millis(1000)).min(deadline);
            let mut caps: Option<Capabilities> = None;
            loop {
                let ev = self.link.recv_until(attempt_end).await;
                match ev {
                    None => break,
                    Some(LinkEvent::Closed(why)) => return Err(HostError::Lost(format!("{port}: {why}"))),
                    Some(LinkEvent::Line(l)) => {
                        if heard.len() < 4 {
                            heard.push(l.chars().take(60).collect());
                        }
                        match PrinterMsg::parse(&l) {
                            PrinterMsg::Caps(c) => caps = Some(c),
                            PrinterMsg::Ok if caps.is_some() => {
                                let c = caps.take().unwrap();
                                if c.proto != PROTOCOL_VERSION {
                                    return Err(HostError::Version { port: port.to_string(), got: c.proto });
                                }
                                self.caps = c;
                                self.next_line = 2;
                                return Ok(());
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
        let heard = if heard.is_empty() {
            "heard nothing".to_string()
        } else {
            format!("heard {:?}", heard.join(" | "))
        };
        Err(HostError::NoProtocol { port: port.to_string(), waited_ms: t0.elapsed().as_millis(), heard })
    }

    async fn next_msg(
        &mut self,
        deadline: Instant,
        events: &EventSender,
    ) -> Result<Option<PrinterMsg>, HostError> {
        match self.link.recv_until(deadline).await {
            None => Ok(None),
            Some(LinkEvent::Closed(why)) => Err(HostError::Lost(why)),
            Some(LinkEvent::Line(l)) => {
                tracing::trace!(line = %l, "printer");
                if std::mem::take(&mut self.silent_reported) {
                    let _ = events.send(PrintEvent::Answering { silent: self.last_heard.elapsed() });
                }
                self.last_heard = Instant::now();
                Ok(Some(PrinterMsg::parse(&l)))
            }
        }
    }

    /// Report once that the printer has said nothing for `threshold` although we wait for it.
    fn note_silence(&mut self, tr: &Tracker, waiting_for: &str, threshold: Duration) {
        let silent = self.last_heard.elapsed();
        if !self.silent_reported && silent >= threshold {
            self.silent_reported = true;
            tr.emit(PrintEvent::NotAnswering { waiting_for: waiting_for.to_string(), silent });
        }
    }

    async fn status(&mut self, tr: &mut Tracker, opts: &ConnectOptions) -> Result<PrinterStatus, HostError> {
        let r = self.command("M6003", tr, opts).await?;
        r.lines
            .into_iter()
            .rev()
            .find_map(|m| if let PrinterMsg::Status(s) = m { Some(s) } else { None })
            .ok_or_else(|| HostError::NoAnswer("M6003 (no status line)".into()))
    }

    /// Send one numbered command and wait for its `ok`, handling `Resend:` (with or without a
    /// following `ok`), `busy:`, and lost `ok`s (timeout → abort frame, `M110`, resend).
    async fn command(
        &mut self,
        cmd: &str,
        tr: &mut Tracker,
        opts: &ConnectOptions,
    ) -> Result<Reply, HostError> {
        let n = self.next_line;
        let mut reply = Reply::default();
        let mut errors: Vec<String> = Vec::new();
        let mut timeouts = 0;
        let mut resends = 0;
        self.link.send_line(&numbered_line(n, cmd));
        let mut deadline = Instant::now() + opts.command_timeout;
        loop {
            let Some(m) = self.next_msg(deadline, &tr.events).await? else {
                timeouts += 1;
                self.note_silence(tr, cmd, opts.command_timeout);
                if timeouts > 3 {
                    let waited_ms = self.last_heard.elapsed().as_millis();
                    if waited_ms >= opts.command_timeout.as_millis() {
                        return Err(HostError::Silent { cmd: cmd.to_string(), waited_ms });
                    }
                    return Err(HostError::NoAnswer(cmd.to_string()));
                }
                // Lost ok: bring the printer back to command mode at our line number and resend.
                let mut abort = Vec::new();
                encode_frame(&mut abort, self.next_seq(), FRAME_ABORT, 0, &[]);
                abort.push(b'\n');
                self.link.send(abort);
                self.link.send_line(&format!("M110 N{}", n - 1));
                tokio::time::sleep(Duration::from_millis(50)).await;
                self.drain_until_quiet(tr, Duration::from_millis(100)).await?;
                errors.clear();
                self.link.send_line(&numbered_line(n, cmd));
                deadline = Instant::now() + opts.command_timeout;
                continue;
            };
            if tr.on_report(&m, self.caps.boot_id) {
                if tr.rebooted {
                    return Err(HostError::Rebooted);
                }
                continue;
            }
            match m {
                PrinterMsg::Ok => {
                    self.next_line = n + 1;
                    if let Some(e) = errors.pop() {
                        return Err(HostError::Refused { cmd: cmd.to_string(), reason: e });
                    }
                    return Ok(reply);
                }
                PrinterMsg::Resend(r) if r == n + 1 => {
                    // Our line was already consumed (its ok was lost); a trailing ok may follow.
                    self.swallow_ok(tr, Duration::from_millis(100)).await?;
                    self.next_line = n + 1;
                    return Ok(reply);
                }
                PrinterMsg::Resend(r) => {
                    resends += 1;
                    if resends > 10 {
                        return Err(HostError::NoAnswer(format!("{cmd} (resent 10 times)")));
                    }
                    errors.clear();
                    self.swallow_ok(tr, Duration::from_millis(100)).await?;
                    if r != n {
                        // The printer expects another number: tell it ours.
                        self.link.send_line(&format!("M110 N{}", n - 1));
                        self.swallow_ok(tr, Duration::from_millis(200)).await?;
                    }
                    self.link.send_line(&numbered_line(n, cmd));
                    deadline = Instant::now() + opts.command_timeout;
                }
                PrinterMsg::Busy => deadline = Instant::now() + opts.command_timeout,
                PrinterMsg::Error(e) => errors.push(e),
                other => reply.lines.push(other),
            }
        }
    }

    /// Wait up to `grace` for an `ok` that belongs to a resend request.
    async fn swallow_ok(&mut self, tr: &mut Tracker, grace: Duration) -> Result<(), HostError> {
        let deadline = Instant::now() + grace;
        while let Some(m) = self.next_msg(deadline, &tr.events).await? {
            if tr.on_report(&m, self.caps.boot_id) {
                continue;
            }
            if m == PrinterMsg::Ok {
                return Ok(());
            }
        }
        Ok(())
    }

    async fn drain_until_quiet(&mut self, tr: &mut Tracker, quiet: Duration) -> Result<(), HostError> {
        while let Some(m) = self.next_msg(Instant::now() + quiet, &tr.events).await? {
            tr.on_report(&m, self.caps.boot_id);
        }
        Ok(())
    }

    fn next_seq(&mut self) -> u16 {
        self.seq = self.seq.wrapping_add(1);
        self.seq
    }

    /// Announce a layer and stream its frames with a window, selective resend and a backstop
    /// timer, until the printer verifies it (`layer_ok`).
    async fn send_layer(
        &mut self,
        layer: &PrintLayer,
        tr: &mut Tracker,
        control: &mut ControlReceiver,
        opts: &ConnectOptions,
    ) -> Result<(), HostError> {
        let payload = opts.frame_payload.min(self.caps.max_payload).clamp(64, MAX_FRAME_PAYLOAD as u32);
        let window = opts.window.min(self.caps.window).max(1) as usize;
        let mask = &layer.mask;
        let ann = LayerAnnounce {
            index: layer.index,
            size: mask.len() as u32,
            frame_payload: payload,
            crc: crc32fast::hash(mask),
            z_mm: layer.z_mm,
            exposure_s: layer.exposure_s,
            light_off_delay_s: layer.light_off_delay_s,
            lift_mm: layer.lift_mm,
            lift_speed_mm_min: layer.lift_speed_mm_min,
            retract_speed_mm_min: layer.retract_speed_mm_min,
            pwm: layer.pwm,
        };
        let frame_time = Duration::from_secs_f64(
            (payload as usize + FRAME_HEADER_LEN + FRAME_TRAILER_LEN) as f64 * 10.0
                / self.baud.max(300) as f64,
        );
        let backstop = frame_time * (window as u32 + 2) + Duration::from_millis(500);
        let mut attempts = 0;
        'layer: loop {
            attempts += 1;
            if attempts > 3 {
                return Err(HostError::NoAnswer(format!(
                    "layer {} failed verification 3 times",
                    layer.index
                )));
            }
            match self.command(&ann.to_command(), tr, opts).await {
                Ok(_) => {}
                Err(HostError::Refused { reason, .. }) if reason.contains("already stored") => return Ok(()),
                Err(e) => return Err(e),
            }
            let mut frames: Vec<Frame> = (0..mask.len().div_ceil(payload as usize))
                .map(|k| {
                    let off = k * payload as usize;
                    Frame {
                        offset: off as u32,
                        len: (mask.len() - off).min(payload as usize) as u32,
                        acked: false,
                        in_flight: None,
                    }
                })
                .collect();
            // (seq, frame index, sent at) in send order.
            let mut flight: VecDeque<(u16, usize, Instant)> = VecDeque::new();
            let mut resend: VecDeque<usize> = VecDeque::new();
            let mut next_new = 0usize;
            let mut buf = Vec::with_capacity(window * (payload as usize + 32));
            loop {
                if let Ok(c) = control.try_recv() {
                    if c == ControlCmd::Cancel {
                        let mut abort = Vec::new();
                        encode_frame(&mut abort, self.next_seq(), FRAME_ABORT, 0, &[]);
                        self.link.send(abort);
                        return Err(HostError::Cancelled);
                    }
                    tr.pending.push_back(c);
                }
                // Fill the window: resends first, then new frames.
                buf.clear();
                while flight.len() < window {
                    let k = match resend.pop_front() {
                        Some(k) if !frames[k].acked => k,
                        Some(_) => continue,
                        None if next_new < frames.len() => {
                            next_new += 1;
                            next_new - 1
                        }
                        None => break,
                    };
                    let seq = self.next_seq();
                    let f = &mut frames[k];
                    f.in_flight = Some(seq);
                    let (o, l) = (f.offset as usize, f.len as usize);
                    encode_frame(&mut buf, seq, FRAME_DATA, f.offset, &mask[o..o + l]);
                    flight.push_back((seq, k, Instant::now()));
                }
                if !buf.is_empty() {
                    self.link.send(std::mem::take(&mut buf));
                }
                let deadline = flight.front().map_or(Instant::now() + backstop, |(_, _, t)| *t + backstop);
                let Some(m) = self.next_msg(deadline, &tr.events).await? else {
                    let waiting_for = format!("acks for layer {}", layer.index);
                    self.note_silence(tr, &waiting_for, opts.command_timeout);
                    // As long as a command would wait for its ok through all its re-syncs.
                    let waited_ms = self.last_heard.elapsed().as_millis();
                    if waited_ms > 4 * opts.command_timeout.as_millis() {
                        return Err(HostError::Silent { cmd: waiting_for, waited_ms });
                    }
                    // Backstop: the oldest frame (or its ack) vanished; resend it.
                    if let Some((_, k, _)) = flight.pop_front() {
                        frames[k].in_flight = None;
                        if !frames[k].acked {
                            tr.emit(PrintEvent::FrameResent { layer: layer.index, offset: frames[k].offset });
                            resend.push_back(k);
                        }
                    }
                    continue;
                };
                if tr.on_report(&m, self.caps.boot_id) {
                    if tr.rebooted {
                        return Err(HostError::Rebooted);
                    }
                    continue;
                }
                match m {
                    PrinterMsg::Ack { seq, have } | PrinterMsg::Nak { seq, have } => {
                        let is_ack = matches!(m, PrinterMsg::Ack { .. });
                        for f in frames.iter_mut() {
                            if f.offset + f.len <= have {
                                f.acked = true;
                            }
                        }
                        let Some(pos) = flight.iter().position(|(s, _, _)| *s == seq) else { continue };
                        let (_, k, _) = flight.remove(pos).unwrap();
                        frames[k].in_flight = None;
                        if is_ack {
                            frames[k].acked = true;
                        } else if !frames[k].acked {
                            tr.emit(PrintEvent::FrameResent { layer: layer.index, offset: frames[k].offset });
                            resend.push_back(k);
                        }
                        // The line keeps order: frames sent before this one and still unanswered are lost.
                        for (_, k2, _) in flight.drain(..pos) {
                            frames[k2].in_flight = None;
                            if !frames[k2].acked {
                                tr.emit(PrintEvent::FrameResent {
                                    layer: layer.index,
                                    offset: frames[k2].offset,
                                });
                                resend.push_back(k2);
                            }
                        }
                        flight.retain(|(_, k, _)| !frames[*k].acked);
                    }
                    PrinterMsg::LayerOk(k) if k == layer.index => return Ok(()),
                    PrinterMsg::LayerBad(k, why) if k == layer.index => {
                        tracing::warn!(layer = k, %why, "layer failed its CRC; sending it again");
                        continue 'layer;
                    }
                    PrinterMsg::LayerAbort(k) if k == layer.index => continue 'layer,
                    PrinterMsg::Error(e) => tracing::debug!(%e, "printer error during transfer"),
                    _ => {}
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layers(n: u32, bytes: usize) -> Vec<PrintLayer> {
        (0..n)
            .map(|i| PrintLayer {
                index: i,
                z_mm: 0.05 * (i + 1) as f32,
                exposure_s: 2.5,
                light_off_delay_s: 0.5,
                lift_mm: 6.0,
                lift_speed_mm_min: 60.0,
                retract_speed_mm_min: 180.0,
                pwm: 255,
                mask: vec![0x55; bytes],
            })
            .collect()
    }

    #[test]
    fn a_slow_link_is_called_out_with_numbers_before_starting() {
        // 11 s per layer; 200 KB per layer needs 18.2 KB/s, 115200 baud carries 11.4 KB/s.
        let mut job = layers(10, 200_000);
        let PrintEvent::LinkCheck { too_slow, needed_bps, line_bps, message, .. } =
            link_check(&mut job, 115200, 4096).unwrap()
        else {
            panic!()
        };
        assert!(too_slow);
        assert!((needed_bps - 200_000.0 / 11.0).abs() < 1.0, "{needed_bps}");
        // 49 frames of 18 bytes' framing and one announcement per 200 KB layer.
        let wire = 200_000.0 + 49.0 * 18.0 + ANNOUNCE_BYTES;
        assert!((line_bps - 11_520.0 * 200_000.0 / wire).abs() < 1.0, "{line_bps}");
        assert!(
            message.contains("link too slow") && message.contains("18.2 KB/s") && message.contains("115200"),
            "{message}"
        );
        let PrintEvent::LinkCheck { too_slow, .. } = link_check(&mut job, 921600, 4096).unwrap() else {
            panic!()
        };
        assert!(!too_slow);
        // Framing counts: 230400 baud carries the 18.2 KB/s in 4 KiB frames, not in 64-byte ones
        // (18 bytes of framing each: 78 % of the line is mask).
        let PrintEvent::LinkCheck { too_slow, .. } = link_check(&mut job, 230400, 4096).unwrap() else {
            panic!()
        };
        assert!(!too_slow);
        let PrintEvent::LinkCheck { too_slow, line_bps, .. } = link_check(&mut job, 230400, 64).unwrap()
        else {
            panic!()
        };
        assert!(too_slow && line_bps < 23_040.0 * 0.8, "{line_bps}");
    }

    #[test]
    fn eta_weighs_the_remaining_layers_by_their_own_times() {
        // 2 bottom layers of 40 s, then 8 normal ones of 10 s; the printer runs at 1/100 speed.
        let (tx, _rx) = mpsc::unbounded_channel();
        let mut tr = Tracker::new(10, tx);
        tr.layer_s[..2].fill(40.0);
        tr.layer_s[2..4].fill(10.0);
        tr.next_to_send = 4;
        let boot = 0;
        tr.on_report(&PrinterMsg::LayerDone { index: 0, free: 3 }, boot);
        tr.on_report(&PrinterMsg::LayerDone { index: 1, free: 3 }, boot);
        // After layer 1 (40 s nominal) in 0.4 s wall: 8 layers of 10 s left (unsent ones count as
        // the last sent), so 80 s nominal = 0.8 s wall, not 8 × 0.4 s.
        let eta = tr.eta(1, Duration::from_millis(400)).unwrap().as_secs_f64();
        assert!((eta - 0.8).abs() < 1e-9, "{eta}");
    }

    #[test]
    fn layer_time_adds_light_off_exposure_lift_and_retract() {
        let l = &layers(1, 1)[0];
        // 0.5 + 2.5 + 6 mm at 60 mm/min (6 s) + 6 mm at 180 mm/min (2 s)
        assert!((layer_seconds(l) - 11.0).abs() < 1e-9);
    }
}
