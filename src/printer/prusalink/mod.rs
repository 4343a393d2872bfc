//! `prusalink`: Prusa SL1 / SL1S over PrusaLink, the legacy OctoPrint-compatible HTTP API the SL1
//! firmware serves (`../shared/specs/printer-formats.md` §3). *File + control*, like `sdcp`:
//! the `.sl1s` / `.sl1` goes up by one multipart `POST /api/files/local`, is started, and the
//! print is followed by polling `GET /api/job` / `GET /api/printer` (the SL1 tells the layer it
//! prints and the project's layer count); pause, resume and cancel are `POST /api/job`. The
//! printer's own error (resin too low, cover open) pauses the print with its words. Requests carry
//! the printer's API key (`X-Api-Key`) or answer its HTTP Digest challenge ([`digest`]).

pub mod client;
pub mod digest;
pub mod mock;

use crate::printer::driver::{
    check_configured_resolution, check_file_format, check_resolution, Backoff, CancellationToken, Control,
    ControlReceiver, DriverError, DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile,
    Outcome, PrinterDriver, PrinterInfo, Progress, Proof, Start,
};
use crate::printer::ends::{self, End, Plan, Seen, Word};
use crate::printer::job_name::{file_name_for, is_file_of, is_ours};
use crate::slice::format::Format;
use client::{Auth, Client, ClientError, State, Status, Version};
use std::time::Duration;
use tokio::time::Instant;

/// How long one request may take.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(10);
/// How long an upload may take, per MB of the file (plus one request's time).
const UPLOAD_PER_MB: Duration = Duration::from_millis(500);
/// The status poll at real speed (scaled by the spec's time scale, so tests follow layers of
/// milliseconds).
const POLL: Duration = Duration::from_secs(2);
/// Printer seconds a printer may take from the start request to a status showing the print.
const START_GRACE_S: f64 = 60.0;
/// The formats PrusaLink printers open.
const READS: [Format; 2] = [Format::Sl1, Format::Sl1s];

/// The `prusalink` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(PrusaLinkDriver::new(spec)?))
}

/// A Prusa SL1 / SL1S reached through PrusaLink.
pub struct PrusaLinkDriver {
    spec: DriverSpec,
    client: Client,
    version: Option<Version>,
}

/// Where a followed print is.
struct Follow {
    name: String,
    total: u32,
    /// Layers finished (reported).
    done: u32,
    seen_printing: bool,
    host_paused: bool,
    printer_paused: bool,
    /// When the start was acknowledged (`None`: following a print met running).
    started_at: Option<Instant>,
    since: Instant,
}

impl Follow {
    fn last_finished(&self) -> Option<u32> {
        self.done.checked_sub(1)
    }
}

/// The credentials `spec` names: the API key, the Digest password for its user, or none.
fn auth_of(spec: &DriverSpec) -> Result<Auth, ClientError> {
    match (&spec.api_key_file, &spec.password_file) {
        (Some(_), Some(_)) => Err(ClientError::Setup("give api_key_file or password_file, not both".into())),
        (Some(k), None) => Auth::from_file(k, None),
        (None, Some(p)) => Auth::from_file(p, Some(spec.user.as_deref().unwrap_or(client::DEFAULT_USER))),
        (None, None) => Ok(Auth::None),
    }
}

impl PrusaLinkDriver {
    /// A driver for `spec` (the credentials read, nothing sent yet).
    pub fn new(spec: DriverSpec) -> Result<PrusaLinkDriver, DriverError> {
        let err = |m: String| DriverError::new(&spec.name, ErrorKind::Connect, m);
        let Some(address) = spec.address.clone() else {
            return Err(err("a prusalink printer needs `address` (host or host:port)".into()));
        };
        let auth = auth_of(&spec).map_err(|e| err(e.to_string()))?;
        let client = Client::new(&address, auth, REQUEST_TIMEOUT).map_err(|e| err(e.to_string()))?;
        Ok(PrusaLinkDriver { spec, client, version: None })
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    /// A client error as the driver's: refused credentials and refusals are the printer's word.
    fn client_err(&self, e: ClientError) -> DriverError {
        let kind = match &e {
            ClientError::Connect(_) | ClientError::Protocol(_) => ErrorKind::Connect,
            ClientError::Unauthorized(_) | ClientError::Refused { .. } => ErrorKind::Refused,
            ClientError::Setup(_) => ErrorKind::Job,
        };
        self.err(kind, e)
    }

    fn poll(&self) -> Duration {
        POLL.mul_f64(self.spec.time_scale.clamp(0.0, 1.0)).max(Duration::from_millis(20))
    }

    fn info(&self) -> PrinterInfo {
        let v = self.version.clone().unwrap_or_default();
        let model = v.model();
        PrinterInfo {
            model: match model {
                Some(Format::Sl1s) => "Prusa SL1S".into(),
                Some(_) => "Prusa SL1".into(),
                None => v.text.clone(),
            },
            firmware: v.firmware.clone(),
            resolution: model.and_then(crate::slice::format::sl1::prusa_panel).map(|[w, h]| (w, h)),
            detail: format!(
                "PrusaLink {} \"{}\" ({}) at {}",
                v.server,
                v.hostname,
                v.text,
                self.client.base()
            ),
        }
    }

    async fn open(&mut self) -> Result<(), DriverError> {
        let v = self.client.version().await.map_err(|e| self.client_err(e))?;
        self.version = Some(v);
        Ok(())
    }

    async fn status(&self) -> Result<Status, DriverError> {
        self.client.status().await.map_err(|e| self.client_err(e))
    }

    /// Delete our job files of ended prints.
    async fn clean_storage(&self, events: &EventSender) {
        let Ok(files) = self.client.files().await else { return };
        let ours: Vec<String> = files.into_iter().filter(|f| is_ours(f)).collect();
        let mut gone = Vec::new();
        for f in &ours {
            match self.client.delete(f).await {
                Ok(()) => gone.push(f.clone()),
                Err(e) => {
                    let _ =
                        events.send(DriverEvent::Note(format!("could not remove {f} from the printer: {e}")));
                }
            }
        }
        if !gone.is_empty() {
            let _ = events.send(DriverEvent::Note(format!(
                "removed ended job files from the printer: {}",
                gone.join(", ")
            )));
        }
    }

    /// Upload the job, see the printer list it (it keeps only projects it opened), start it.
    async fn upload_and_start(
        &self,
        job: &JobFile,
        f: &mut Follow,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        self.clean_storage(events).await;
        let size = std::fs::metadata(&job.path).map(|m| m.len()).unwrap_or(0);
        let timeout = REQUEST_TIMEOUT + UPLOAD_PER_MB.mul_f64(size as f64 / 1e6);
        let t0 = Instant::now();
        let sent = self.client.upload(&job.path, &f.name, timeout).await.map_err(|e| match e {
            // The printer's own refusal of the project (another model's display, a broken file).
            ClientError::Refused { status: 409 | 415, .. } => self.err(ErrorKind::Mismatch, e),
            e => self.client_err(e),
        })?;
        let secs = t0.elapsed().as_secs_f64().max(1e-6);
        let _ = events.send(DriverEvent::Note(format!(
            "uploaded {} as {} ({:.1} MB, {:.1} MB/s)",
            job.path.display(),
            f.name,
            sent as f64 / 1e6,
            sent as f64 / 1e6 / secs
        )));
        let files = self.client.files().await.map_err(|e| self.client_err(e))?;
        if !files.iter().any(|n| *n == f.name) {
            return Err(self.err(
                ErrorKind::Storage,
                format!("the printer acknowledged the upload of {} but does not list it ({files:?})", f.name),
            ));
        }
        if let Err(e) = self.client.start(&f.name).await {
            let e = self.client_err(e);
            self.clean_storage(events).await;
            return Err(e);
        }
        f.started_at = Some(Instant::now());
        f.since = Instant::now();
        Ok(())
    }

    fn progress(f: &Follow) -> Progress {
        let elapsed = f.since.elapsed();
        let eta =
            (f.done > 0).then(|| elapsed.mul_f64(f.total.saturating_sub(f.done) as f64 / f.done as f64));
        Progress { layer: f.done, total: f.total, elapsed, eta }
    }

    /// Report every layer up to `done` finished.
    fn advance(f: &mut Follow, done: u32, events: &EventSender) {
        let done = done.min(f.total);
        while f.done < done {
            f.done += 1;
            let _ = events.send(DriverEvent::LayerFinished(Self::progress(f)));
            if f.done < f.total {
                let _ = events.send(DriverEvent::LayerStarted(f.done));
            }
        }
    }

    /// How the print of `name` ended, judged from what the printer shows of its project: 100 %
    /// of it is the printer's word that it completed it.
    fn judge_end(name: &str, total: u32, done: u32, s: &Status) -> End {
        let ours = s.file.as_deref() == Some(name);
        let word =
            if ours && s.completion.is_some_and(|c| c >= 100.0) { Word::Complete } else { Word::Silent };
        let seen = Seen {
            file: name.to_string(),
            word,
            selected: Some(ours),
            z_mm: None,
            done,
            last_layer_read: false,
            since: None,
        };
        ends::judge(&Plan { layers: total, seconds: &[], top_z: None }, &seen)
    }

    fn judged(f: &mut Follow, end: End, events: &EventSender) -> Outcome {
        match end {
            End::Finished { how } => {
                Self::advance(f, f.total, events);
                let _ = events.send(DriverEvent::Ended { how });
                Outcome::Finished
            }
            End::Interrupted { reason } => Outcome::Interrupted { last_finished: f.last_finished(), reason },
        }
    }

    /// Take in a status; `Some` when the print ended.
    fn on_status(&self, f: &mut Follow, s: &Status, events: &EventSender) -> Option<Outcome> {
        let ours = s.file.as_deref() == Some(f.name.as_str());
        if s.state.in_print() && !ours {
            return Some(Outcome::Interrupted {
                last_finished: f.last_finished(),
                reason: format!("the printer prints {:?}, not {}", s.file.as_deref().unwrap_or("?"), f.name),
            });
        }
        if s.state.in_print() {
            if !f.seen_printing {
                f.seen_printing = true;
                let _ = events.send(DriverEvent::LayerStarted(f.done));
            }
            Self::advance(f, s.layers_done().unwrap_or(0), events);
            let paused = matches!(s.state, State::Paused | State::Pausing);
            if let Some(words) = s.printer_error() {
                if !f.printer_paused {
                    f.printer_paused = true;
                    let _ = events.send(DriverEvent::Paused { reason: words, printer_error: true });
                }
            } else if paused && !f.host_paused && !f.printer_paused {
                f.printer_paused = true;
                let _ = events.send(DriverEvent::Paused {
                    reason: "paused at the printer".into(),
                    printer_error: false,
                });
            } else if s.state == State::Printing && (f.host_paused || f.printer_paused) {
                f.host_paused = false;
                f.printer_paused = false;
                let _ = events.send(DriverEvent::Resumed);
            }
            return None;
        }
        if s.state == State::Error && ours {
            // In its error state with the job: the print waits for the operator like a pause.
            if !f.printer_paused {
                f.printer_paused = true;
                let words = s.printer_error().unwrap_or_default();
                let _ = events.send(DriverEvent::Paused { reason: words, printer_error: true });
            }
            return None;
        }
        if f.seen_printing {
            let end = Self::judge_end(&f.name, f.total, f.done, s);
            return Some(Self::judged(f, end, events));
        }
        let waited = f.started_at.map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
        if ours && s.completion.is_some_and(|c| c >= 100.0) && f.started_at.is_some() {
            // Printed whole between two polls.
            let end = Self::judge_end(&f.name, f.total, f.done, s);
            return Some(Self::judged(f, end, events));
        }
        if waited > START_GRACE_S * self.spec.time_scale.max(0.0) {
            return Some(Outcome::Interrupted {
                last_finished: f.last_finished(),
                reason: format!("the printer did not start printing {} (it is {})", f.name, s.state.as_str()),
            });
        }
        None
    }

    /// Poll again until the printer answers, within `reconnect_for`; `None` when shutdown fired.
    async fn recover(
        &self,
        why: String,
        f: &Follow,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<Option<Status>, DriverError> {
        let mut backoff = Backoff::new(Duration::from_millis(50), self.spec.reconnect_for);
        let mut last = why.clone();
        loop {
            backoff.announce(events, &last);
            if !backoff.pause(shutdown).await {
                return Ok(None);
            }
            match self.client.status().await {
                Ok(s) => {
                    let _ = events.send(DriverEvent::Reconnected);
                    return Ok(Some(s));
                }
                Err(e @ ClientError::Unauthorized(_)) => {
                    return Err(self.client_err(e).after(f.last_finished()))
                }
                Err(e) => last = e.to_string(),
            }
            if backoff.exhausted() {
                return Err(self
                    .err(
                        ErrorKind::Link,
                        format!(
                            "{} lost ({why}); no answer for {:.0} s ({last})",
                            self.client.base(),
                            self.spec.reconnect_for.as_secs_f64()
                        ),
                    )
                    .after(f.last_finished()));
            }
        }
    }

    async fn control(
        &self,
        c: Control,
        f: &mut Follow,
        events: &EventSender,
    ) -> Result<Option<Outcome>, DriverError> {
        let r = match c {
            Control::Pause => self.client.pause().await,
            Control::Resume => self.client.resume().await,
            Control::Stop => self.client.cancel().await,
            // The printer tells its own end.
            Control::Printed => return Ok(None),
        };
        match (c, r) {
            (Control::Stop, r) => {
                let _ = events.send(DriverEvent::Note(match r {
                    Ok(()) => "cancelled on the printer".to_string(),
                    Err(e) => format!("cancel: {e}"),
                }));
                Ok(Some(Outcome::Stopped { last_finished: f.last_finished() }))
            }
            (_, Err(e @ ClientError::Connect(_))) => Err(self.client_err(e)),
            (_, Err(e)) => {
                let _ = events.send(DriverEvent::Note(format!("the printer refused: {e}")));
                Ok(None)
            }
            (Control::Pause, Ok(())) => {
                f.host_paused = true;
                let _ = events
                    .send(DriverEvent::Paused { reason: "paused by the host".into(), printer_error: false });
                Ok(None)
            }
            (_, Ok(())) => {
                let was = f.host_paused || f.printer_paused;
                f.host_paused = false;
                f.printer_paused = false;
                if was {
                    let _ = events.send(DriverEvent::Resumed);
                }
                Ok(None)
            }
        }
    }

    async fn follow(
        &self,
        mut f: Follow,
        events: &EventSender,
        control: &mut ControlReceiver,
        shutdown: &CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let poll = self.poll();
        let mut control_open = true;
        loop {
            let c = tokio::select! {
                biased;
                _ = shutdown.cancelled() => return Ok(Outcome::Detached { last_finished: f.last_finished() }),
                c = control.recv(), if control_open => {
                    control_open = c.is_some();
                    c
                }
                _ = tokio::time::sleep(poll) => None,
            };
            let mut lost = None;
            if let Some(c) = c {
                match self.control(c, &mut f, events).await {
                    Ok(Some(o)) => return self.ended(o, events).await,
                    Ok(None) => {}
                    Err(e) => lost = Some(e.message),
                }
            }
            let status = match lost {
                Some(why) => Err(why),
                None => match self.client.status().await {
                    Ok(s) => Ok(s),
                    Err(e @ ClientError::Unauthorized(_)) => {
                        return Err(self.client_err(e).after(f.last_finished()))
                    }
                    Err(e) => Err(e.to_string()),
                },
            };
            let s = match status {
                Ok(s) => s,
                Err(why) => match self.recover(why, &f, events, shutdown).await? {
                    Some(s) => s,
                    None => return Ok(Outcome::Detached { last_finished: f.last_finished() }),
                },
            };
            if let Some(o) = self.on_status(&mut f, &s, events) {
                return self.ended(o, events).await;
            }
        }
    }

    /// The print ended: its file goes from the printer's storage.
    async fn ended(&self, o: Outcome, events: &EventSender) -> Result<Outcome, DriverError> {
        self.clean_storage(events).await;
        Ok(o)
    }
}

#[async_trait::async_trait]
impl PrinterDriver for PrusaLinkDriver {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn kind(&self) -> DriverKind {
        DriverKind::Prusalink
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        self.open().await?;
        Ok(self.info())
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // What the printer says it is now, before anything is sent.
        self.open().await?;
        std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        check_file_format(&self.spec, &READS, job)?;
        check_configured_resolution(&self.spec, job)?;
        check_resolution(&self.spec.name, &self.info(), job)
    }

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        if self.version.is_none() {
            self.open().await?;
        }
        let _ = events.send(DriverEvent::Connected(self.info()));
        let name = file_name_for(&job.print_id, job.format.format);
        let s = self.status().await?;
        let ours = s.file.as_deref() == Some(name.as_str());
        let holds = ours && (s.state.in_print() || s.state == State::Error);
        let mut f = Follow {
            name: name.clone(),
            total: job.layers,
            done: 0,
            seen_printing: false,
            host_paused: false,
            printer_paused: false,
            started_at: None,
            since: Instant::now(),
        };
        if let Start::Resume { next } = start {
            f.done = next.min(job.layers);
            if !holds && ours {
                // It ended since it proved the print: what it shows of the project says how.
                let end = Self::judge_end(&name, f.total, f.done, &s);
                let o = Self::judged(&mut f, end, &events);
                return self.ended(o, &events).await;
            }
            if !holds {
                return Ok(Outcome::Interrupted {
                    last_finished: next.checked_sub(1),
                    reason: format!(
                        "the printer does not print {name} (it shows {:?}, {}); a print is never continued blind",
                        s.file.as_deref().unwrap_or("no project"),
                        s.state.as_str()
                    ),
                });
            }
        }
        if holds {
            let _ = events
                .send(DriverEvent::Note(format!("the printer is already printing {name}: following it")));
            if let Some(o) = self.on_status(&mut f, &s, &events) {
                return self.ended(o, &events).await;
            }
        } else {
            if s.state != State::Operational {
                return Err(self.err(
                    ErrorKind::Refused,
                    format!(
                        "the printer is busy ({}, project {:?})",
                        s.state.as_str(),
                        s.file.as_deref().unwrap_or("none")
                    ),
                ));
            }
            self.upload_and_start(job, &mut f, &events).await?;
        }
        self.follow(f, &events, &mut control, &shutdown).await
    }

    async fn proof_of(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Proof, DriverError> {
        let s = self.status().await?;
        let Some(file) = s.file.clone().filter(|f| is_file_of(print_id, f)) else {
            return Ok(Proof::Nothing);
        };
        if s.state.in_print() || s.state == State::Error {
            return Ok(Proof::Holds(s.layers_done().and_then(|d| d.checked_sub(1))));
        }
        let total = s.total_layers.unwrap_or(0);
        if let End::Finished { how } = Self::judge_end(&file, total, recorded.map_or(0, |k| k + 1), &s) {
            let (quiet, _) = tokio::sync::mpsc::unbounded_channel();
            self.clean_storage(&quiet).await;
            return Ok(Proof::Finished { how });
        }
        Ok(Proof::Nothing)
    }

    async fn close(&mut self) {}
}
