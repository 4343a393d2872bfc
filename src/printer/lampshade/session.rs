//! The host side of the lampshade link, a print session: connect, stream a job ahead of the exposing layer,
//! survive line faults, and report progress.
//!
//! ```no_run
//! # async fn demo(job: Box<dyn lampshade::job::LayerSource>) -> anyhow::Result<()> {
//! use lampshade::printer::lampshade::session::*;
//! let mut session = PrintSession::connect("/tmp/printer0", 115200, ConnectOptions::default()).await?;
//! let (events_tx, mut events) = tokio::sync::mpsc::unbounded_channel();
//! let (control, control_rx) = control_channel();
//! let outcome = session.print("job-1", job, Start::Beginning, events_tx, control_rx).await?;
//! # let _ = (control, events.try_recv(), outcome); Ok(()) }
//! ```

use super::connection::Conn;
use super::tracker::Tracker;
use crate::job::{LayerSource, PrintLayer};
use crate::printer::driver::Backoff;
use crate::printer::lampshade::protocol::{
    BoardState, Capabilities, StatusReply, FRAME_HEADER_LEN, FRAME_TRAILER_LEN, MAX_FRAME_PAYLOAD,
    PROTOCOL_VERSION,
};
use crate::printer::link::OpenError;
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
    pub async fn status(&mut self) -> Result<StatusReply, HostError> {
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
                if st.state == BoardState::Cancelled {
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
                    let mut reason = e.to_string();
                    if self.cancel_if_held(&mut tr, &job_id).await {
                        reason.push_str("; cancelled on the printer, which is free for the next job");
                    }
                    return Ok(PrintOutcome::Failed { reason, last_finished: tr.last_finished });
                }
            }
        }
    }

    /// Cancel `job_id` on the printer if its status shows it holds that job unfinished: a job the
    /// host gives up on would otherwise keep the printer busy for every later one. A job the
    /// printer holds for someone else (or none) is left alone.
    async fn cancel_if_held(&mut self, tr: &mut Tracker, job_id: &str) -> bool {
        match self.conn.status(tr, &self.opts).await {
            Ok(st)
                if st.job.as_deref() == Some(job_id)
                    && !matches!(
                        st.state,
                        BoardState::Finished | BoardState::Cancelled | BoardState::Idle
                    ) =>
            {
                self.conn.command("M6007", tr, &self.opts).await.is_ok()
            }
            Ok(_) => false,
            Err(e) => {
                tracing::warn!(job = job_id, error = %e, "could not ask the printer whether it still holds the failed job");
                false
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
        let mut backoff = Backoff::new(Duration::from_millis(100), self.opts.reconnect_for);
        let mut last_err = why.clone();
        loop {
            tr.emit(PrintEvent::Reconnecting { attempt: backoff.next_attempt(), reason: last_err.clone() });
            backoff.wait().await;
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
            if backoff.exhausted() {
                return Err(PrintOutcome::Failed {
                    reason: format!("link lost ({why}); reconnecting gave up: {last_err}"),
                    last_finished: tr.last_finished,
                });
            }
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
                let layer = job.layer(index).map_err(|e| HostError::Job(e.to_string()))?;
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
                if st.state == BoardState::Printing {
                    tr.fault = None;
                    tr.sync(&st, slots);
                    tr.emit(PrintEvent::Resumed);
                }
            }
        }
    }
}

/// Bytes a layer announcement (`M6001 …` with number and checksum) and its `ok` cost on the line.
pub(super) const ANNOUNCE_BYTES: f64 = 120.0;

/// Compare what the job needs with what the line carries, from a sample of the job's own layers
/// (every layer of a job up to 64 layers): their mask sizes, framed at `payload` bytes a frame,
/// against the time the printer spends on each.
pub(super) fn link_check(
    job: &mut dyn LayerSource,
    baud: u32,
    payload: u32,
) -> Result<PrintEvent, HostError> {
    let total = job.layer_count();
    let samples = total.min(64);
    let payload = payload.max(1) as f64;
    let (mut bytes, mut wire, mut secs, mut worst) = (0f64, 0f64, 0f64, 0f64);
    for s in 0..samples {
        let i = (s as u64 * total as u64 / samples as u64) as u32;
        let l = job.layer(i).map_err(|e| HostError::Job(e.to_string()))?;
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
    crate::printer::lampshade::protocol::layer_duration_s(
        l.light_off_delay_s,
        l.exposure_s,
        l.lift_mm,
        l.lift_speed_mm_min,
        l.retract_speed_mm_min,
    )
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
    fn layer_time_adds_light_off_exposure_lift_and_retract() {
        let l = &layers(1, 1)[0];
        // 0.5 + 2.5 + 6 mm at 60 mm/min (6 s) + 6 mm at 180 mm/min (2 s)
        assert!((layer_seconds(l) - 11.0).abs() < 1e-9);
    }
}
