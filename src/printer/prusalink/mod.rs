//! `prusalink`: Prusa SL1 / SL1S over PrusaLink, the legacy OctoPrint-compatible HTTP API the SL1
//! firmware serves (`../shared/specs/printer-formats.md` §3). *File + control*, like `sdcp`:
//! the `.sl1s` / `.sl1` goes up by one multipart `POST /api/files/local`, is started, and the
//! print is followed by polling `GET /api/job` / `GET /api/printer` (the SL1 tells the layer it
//! prints and the project's layer count); pause, resume and cancel are `POST /api/job`. The
//! printer's own error (resin too low, cover open) pauses the print with its words. Requests carry
//! the printer's API key (`X-Api-Key`) or answer its HTTP Digest challenge ([`digest`]). The
//! driver is the file printers' [`Follower`] over the [`PrusaLink`] transport.

pub mod client;
pub mod digest;
pub mod mock;

use crate::printer::driver::{
    check_configured_resolution, check_file_format, check_resolution, Control, DriverError, DriverEvent,
    DriverKind, DriverSpec, ErrorKind, EventSender, JobFile, PrinterDriver, PrinterInfo, Start,
};
use crate::printer::ends::{Plan, Seen, Word};
use crate::printer::follow::{Answer, Evidence, Fault, Followed, Follower, Found, Report, Transport};
use crate::printer::job_name::{is_file_of, is_ours};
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
/// The formats PrusaLink printers open.
const READS: [Format; 2] = [Format::Sl1, Format::Sl1s];

/// The `prusalink` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(PrusaLinkDriver::new(spec)?))
}

/// The `prusalink` driver: the file printers' follower over PrusaLink.
pub type PrusaLinkDriver = Follower<PrusaLink>;

impl Follower<PrusaLink> {
    /// A driver for `spec` (the credentials read, nothing sent yet).
    pub fn new(spec: DriverSpec) -> Result<PrusaLinkDriver, DriverError> {
        Ok(Follower::over(PrusaLink::new(spec)?))
    }
}

/// A Prusa SL1 / SL1S reached through PrusaLink: the transport under the follower.
pub struct PrusaLink {
    spec: DriverSpec,
    client: Client,
    version: Option<Version>,
    /// Layers of the job prepared (or of the print last proven).
    total: u32,
    /// The last status read, for the words of a pause the host did not ask for.
    last: Option<Status>,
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

impl PrusaLink {
    /// A transport for `spec` (the credentials read, nothing sent yet).
    pub fn new(spec: DriverSpec) -> Result<PrusaLink, DriverError> {
        let err = |m: String| DriverError::new(&spec.name, ErrorKind::Connect, m);
        let Some(address) = spec.address.clone() else {
            return Err(err("a prusalink printer needs `address` (host or host:port)".into()));
        };
        let auth = auth_of(&spec).map_err(|e| err(e.to_string()))?;
        let client = Client::new(&address, auth, REQUEST_TIMEOUT).map_err(|e| err(e.to_string()))?;
        Ok(PrusaLink { spec, client, version: None, total: 0, last: None })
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

    /// A client error while following: a printer that does not answer is a lost link, refused
    /// credentials end the print.
    fn fault(&self, e: ClientError) -> Fault {
        match e {
            ClientError::Connect(m) | ClientError::Protocol(m) => Fault::Lost(m),
            e => Fault::Failed(self.client_err(e)),
        }
    }

    fn poll(&self) -> Duration {
        POLL.mul_f64(self.spec.time_scale.clamp(0.0, 1.0)).max(Duration::from_millis(20))
    }

    async fn status(&mut self) -> Result<Status, ClientError> {
        let s = self.client.status().await?;
        self.last = Some(s.clone());
        Ok(s)
    }

    /// Delete our job files of ended prints.
    async fn clean_storage(&self, events: &EventSender) -> Result<(), ClientError> {
        let files = self.client.files().await?;
        let mut gone = Vec::new();
        for f in files.into_iter().filter(|f| is_ours(f)) {
            match self.client.delete(&f).await {
                Ok(()) => gone.push(f),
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
        Ok(())
    }

    /// What the printer shows of the project `name` it no longer prints (`done` layers known
    /// finished): 100 % of it is its word that it completed it.
    fn seen_of(name: &str, done: u32, s: &Status) -> Seen {
        let ours = s.file.as_deref() == Some(name);
        let word =
            if ours && s.completion.is_some_and(|c| c >= 100.0) { Word::Complete } else { Word::Silent };
        Seen {
            file: name.to_string(),
            word,
            selected: Some(ours),
            z_mm: None,
            done,
            last_layer_read: false,
            since: None,
        }
    }

    /// What a status says about the followed print `f`.
    fn on_status(f: &Followed, s: &Status) -> Report {
        let ours = s.file.as_deref() == Some(f.name.as_str());
        if s.state.in_print() && !ours {
            return Report::Interrupted(format!(
                "the printer prints {:?}, not {}",
                s.file.as_deref().unwrap_or("?"),
                f.name
            ));
        }
        // In its Error state with the job, the print waits for the operator like a pause.
        if ours && (s.state.in_print() || s.state == State::Error) {
            let paused = matches!(s.state, State::Paused | State::Pausing | State::Error) || s.error_flag;
            return Report::Printing { done: s.layers_done(), paused };
        }
        // Printed whole between two polls: the project at 100 % says so.
        let complete = ours && s.completion.is_some_and(|c| c >= 100.0) && f.started_at.is_some();
        if f.seen_printing || complete {
            return Report::Ended(Self::seen_of(&f.name, f.done, s));
        }
        Report::NotStarted
    }
}

#[async_trait::async_trait]
impl Transport for PrusaLink {
    type Tick = ();
    const START_GRACE_S: f64 = 60.0;
    const FIRST_RETRY: Duration = Duration::from_millis(50);

    fn kind(&self) -> DriverKind {
        DriverKind::Prusalink
    }

    fn spec(&self) -> &DriverSpec {
        &self.spec
    }

    fn address(&self) -> String {
        self.client.base().to_string()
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
            // The legacy API tells no display: the model names it.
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

    async fn close(&mut self) {}

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // What the printer says it is now, before anything is sent.
        self.open().await?;
        std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        check_file_format(&self.spec, &READS, job)?;
        check_configured_resolution(&self.spec, job)?;
        check_resolution(&self.spec.name, &self.info(), job)
    }

    async fn prepare(&mut self, job: &JobFile) -> Result<(), DriverError> {
        self.total = job.layers;
        Ok(())
    }

    fn plan(&self) -> Plan<'_> {
        Plan { layers: self.total, seconds: &[], top_z: None }
    }

    async fn find(&mut self, name: &str, start: Start) -> Result<Found<()>, DriverError> {
        let s = self.status().await.map_err(|e| self.client_err(e))?;
        let ours = s.file.as_deref() == Some(name);
        let holds = ours && (s.state.in_print() || s.state == State::Error);
        let ended = match start {
            // It ended since it proved the print: what it shows of the project says how.
            Start::Resume { next } if !holds && ours => Some(Self::seen_of(name, next.min(self.total), &s)),
            _ => None,
        };
        let busy = (!holds && s.state != State::Operational).then(|| {
            format!(
                "the printer is busy ({}, project {:?})",
                s.state.as_str(),
                s.file.as_deref().unwrap_or("none")
            )
        });
        let why_not = format!(
            "the printer does not print {name} (it shows {:?}, {}); a print is never continued blind",
            s.file.as_deref().unwrap_or("no project"),
            s.state.as_str()
        );
        Ok(Found { holds, ended, busy, why_not, first: holds.then_some(()) })
    }

    /// Upload the job, see the printer list it (it keeps only projects it opened), start it.
    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        if let Err(e) = self.clean_storage(events).await {
            let _ = events.send(DriverEvent::Note(format!("could not list the printer's files: {e}")));
        }
        let size = std::fs::metadata(&job.path).map(|m| m.len()).unwrap_or(0);
        let timeout = REQUEST_TIMEOUT + UPLOAD_PER_MB.mul_f64(size as f64 / 1e6);
        let t0 = Instant::now();
        let sent = self.client.upload(&job.path, name, timeout).await.map_err(|e| match e {
            // The printer's own refusal of the project (another model's display, a broken file).
            ClientError::Refused { status: 409 | 415, .. } => self.err(ErrorKind::Mismatch, e),
            e => self.client_err(e),
        })?;
        let secs = t0.elapsed().as_secs_f64().max(1e-6);
        let _ = events.send(DriverEvent::Note(format!(
            "uploaded {} as {name} ({:.1} MB, {:.1} MB/s)",
            job.path.display(),
            sent as f64 / 1e6,
            sent as f64 / 1e6 / secs
        )));
        let files = self.client.files().await.map_err(|e| self.client_err(e))?;
        if !files.iter().any(|n| n == name) {
            return Err(self.err(
                ErrorKind::Storage,
                format!("the printer acknowledged the upload of {name} but does not list it ({files:?})"),
            ));
        }
        if let Err(e) = self.client.start(name).await {
            let e = self.client_err(e);
            let _ = self.clean_storage(events).await;
            return Err(e);
        }
        Ok(())
    }

    async fn wait(&mut self) {
        tokio::time::sleep(self.poll()).await;
    }

    async fn status(&mut self, _: (), f: &Followed, _: &EventSender) -> Result<Report, Fault> {
        match self.status().await {
            Ok(s) => Ok(Self::on_status(f, &s)),
            Err(e) => Err(self.fault(e)),
        }
    }

    async fn after_reconnect(&mut self, f: &Followed, _: &EventSender) -> Result<Report, Fault> {
        match self.status().await {
            Ok(s) => Ok(Self::on_status(f, &s)),
            Err(e) => Err(self.fault(e)),
        }
    }

    async fn control(&mut self, c: Control) -> Result<Answer, Fault> {
        let (r, done) = match c {
            Control::Pause => (self.client.pause().await, "paused by the host (POST /api/job pause)"),
            Control::Resume => (self.client.resume().await, "resumed (POST /api/job resume)"),
            Control::Stop => (self.client.cancel().await, "cancelled on the printer (POST /api/job cancel)"),
            Control::Printed => return Ok(Answer::Done(String::new())),
        };
        match r {
            Ok(()) => Ok(Answer::Done(done.into())),
            Err(ClientError::Refused { message, status, .. }) => {
                Ok(Answer::Refused(format!("the printer refused: HTTP {status}: {message}")))
            }
            Err(e) => Err(self.fault(e)),
        }
    }

    fn pause_reason(&mut self) -> String {
        self.last
            .as_ref()
            .and_then(Status::printer_error)
            .unwrap_or_else(|| "paused at the printer (it gave no error)".into())
    }

    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), String> {
        self.clean_storage(events).await.map_err(|e| e.to_string())
    }

    async fn evidence(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Evidence, DriverError> {
        let s = self.status().await.map_err(|e| self.client_err(e))?;
        let Some(file) = s.file.clone().filter(|f| is_file_of(print_id, f)) else {
            return Ok(Evidence::Nothing);
        };
        if s.state.in_print() || s.state == State::Error {
            return Ok(Evidence::Holds(s.layers_done().and_then(|d| d.checked_sub(1))));
        }
        // Idle with the print's project selected: how it ended is judged from what it shows.
        self.total = s.total_layers.unwrap_or(0);
        Ok(Evidence::Ended(Self::seen_of(&file, recorded.map_or(0, |k| k + 1), &s)))
    }
}
