//! `sdcp`: Elegoo network printers speaking SDCP V3 (Saturn 4 Ultra, Mars 5 Ultra and later;
//! `../shared/specs/real-printers.md` §3). *File + control*, like `chitu-serial`, over the network.
//!
//! The driver opens the printer's WebSocket (`ws://ADDR:3030/websocket`), checks its attributes
//! (display) against the job before anything is sent, uploads the `.goo` in 1 MB chunks by HTTP,
//! starts it (Cmd 128) and follows the status pushes (current layer / total). A dropped WebSocket
//! is reopened with back-off and the print followed on; a printer found idle afterwards rebooted
//! (`interrupted`). A printer that reports the job's file `Complete` finished it, also when it did
//! so while the daemon was down ([`crate::printer::ends`] judges and words every end). SDCP has no
//! authentication: printers belong on their own network segment.

pub mod discovery;
pub mod link;
pub mod mock;
pub mod protocol;
pub mod upload;

use crate::printer::driver::{
    Backoff, CancellationToken, Control, ControlReceiver, DriverError, DriverEvent, DriverKind, DriverSpec,
    ErrorKind, EventSender, JobFile, Outcome, PrinterDriver, PrinterInfo, Progress, Proof, Start,
};
use crate::printer::ends::{self, End, Plan, Seen, Word};
use crate::printer::job_name::{file_name_for, is_file_of, is_ours};
use link::{Link, LinkError};
use protocol::{
    ack_of, print_ack_is_mismatch, print_ack_words, Attributes, Cmd, Incoming, PrintState, Status,
};
use serde_json::json;
use std::net::SocketAddr;
use std::time::Duration;
use tokio::time::Instant;

/// How long a request may take to be answered.
const REPLY_TIMEOUT: Duration = Duration::from_secs(5);
/// How long opening the WebSocket may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// How long discovery looks for a printer named by its mainboard id.
const DISCOVERY_TIMEOUT: Duration = Duration::from_secs(3);
/// The heartbeat at real speed (scaled by the spec's time scale, so tests notice a dead link sooner).
const PING: Duration = Duration::from_secs(10);
/// Heartbeats without a word from the printer before the link counts as lost.
const SILENT_PINGS: u32 = 3;
/// Printer seconds a printer may take from Cmd 128 to its first status showing the print.
const START_GRACE_S: f64 = 60.0;

/// The `sdcp` driver for `spec`.
pub fn driver(spec: DriverSpec) -> Result<Box<dyn PrinterDriver>, DriverError> {
    Ok(Box::new(SdcpDriver::new(spec)?))
}

/// What the host measured, for the log and the bench.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Timings {
    /// The upload of the last job.
    pub upload: Option<upload::UploadReport>,
    /// From the start of [`PrinterDriver::print`] (the claim) to Cmd 128's acknowledgement.
    pub claim_to_start: Option<Duration>,
    /// From the start of [`PrinterDriver::print`] to the first status showing layer 0 exposing.
    pub claim_to_first_layer: Option<Duration>,
}

/// An SDCP V3 printer on the network.
pub struct SdcpDriver {
    spec: DriverSpec,
    http: reqwest::Client,
    link: Option<Link>,
    attrs: Option<Attributes>,
    /// `host:port` of the WebSocket and upload server, once known.
    server: Option<String>,
    timings: Timings,
}

/// Where a followed print is.
struct Follow {
    name: String,
    total: u32,
    /// Layers finished (reported).
    done: u32,
    task_id: Option<String>,
    seen_printing: bool,
    host_paused: bool,
    printer_paused: bool,
    /// When Cmd 128 was acknowledged (`None` when following a print met running).
    started_at: Option<Instant>,
    /// When [`PrinterDriver::print`] was called.
    claimed_at: Instant,
    since: Instant,
}

impl Follow {
    fn last_finished(&self) -> Option<u32> {
        self.done.checked_sub(1)
    }
}

/// `host` or `host:port` → `host:port` (port 3030 when left out; IPv6 in brackets).
pub(crate) fn server_of(address: &str) -> String {
    let a = address.trim();
    if a.parse::<SocketAddr>().is_ok() {
        return a.to_string();
    }
    if let Ok(ip) = a.parse::<std::net::IpAddr>() {
        return SocketAddr::new(ip, protocol::CONTROL_PORT).to_string();
    }
    match a.rsplit_once(':') {
        Some((_, p)) if p.parse::<u16>().is_ok() => a.to_string(),
        _ => format!("{a}:{}", protocol::CONTROL_PORT),
    }
}

impl SdcpDriver {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> Result<SdcpDriver, DriverError> {
        let http = reqwest::Client::builder()
            .connect_timeout(CONNECT_TIMEOUT)
            .build()
            .map_err(|e| DriverError::new(&spec.name, ErrorKind::Connect, format!("HTTP client: {e}")))?;
        Ok(SdcpDriver {
            server: spec.address.as_deref().map(server_of),
            spec,
            http,
            link: None,
            attrs: None,
            timings: Timings::default(),
        })
    }

    /// What the host measured so far.
    pub fn timings(&self) -> &Timings {
        &self.timings
    }

    fn err(&self, kind: ErrorKind, e: impl std::fmt::Display) -> DriverError {
        DriverError::new(&self.spec.name, kind, e.to_string())
    }

    fn where_(&self) -> String {
        match (&self.server, &self.spec.mainboard_id) {
            (Some(s), _) => s.clone(),
            (None, Some(m)) => format!("mainboard {m}"),
            (None, None) => "an unknown address".into(),
        }
    }

    fn ping_interval(&self) -> Duration {
        PING.mul_f64(self.spec.time_scale.clamp(0.0, 1.0)).max(Duration::from_millis(50))
    }

    fn info(&self) -> PrinterInfo {
        let a = self.attrs.clone().unwrap_or_default();
        PrinterInfo {
            model: a.machine_name.clone(),
            firmware: a.firmware_version.clone(),
            resolution: a.resolution(),
            detail: format!(
                "SDCP {} printer \"{}\" ({} {}), mainboard {} at {}",
                a.protocol_version,
                a.name,
                a.brand_name,
                a.machine_name,
                a.mainboard_id,
                self.where_()
            ),
        }
    }

    /// Find the server: the configured address, or discovery of the configured mainboard id.
    async fn locate(&mut self) -> Result<String, DriverError> {
        if let Some(s) = &self.server {
            return Ok(s.clone());
        }
        let Some(id) = self.spec.mainboard_id.clone() else {
            return Err(self.err(ErrorKind::Connect, "an sdcp printer needs `address` or `mainboard_id`"));
        };
        let found = discovery::discover(self.spec.discovery, DISCOVERY_TIMEOUT, Some(&id))
            .await
            .map_err(|e| self.err(ErrorKind::Connect, e))?;
        let Some(f) = found.iter().find(|f| f.data.mainboard_id.eq_ignore_ascii_case(&id)) else {
            return Err(self.err(
                ErrorKind::Connect,
                format!(
                    "no printer with mainboard id {id} answered discovery at {} within {:.0} s ({} others did)",
                    self.spec.discovery,
                    DISCOVERY_TIMEOUT.as_secs_f64(),
                    found.len()
                ),
            ));
        };
        let s = SocketAddr::new(f.ip(), protocol::CONTROL_PORT).to_string();
        self.server = Some(s.clone());
        Ok(s)
    }

    /// Open the WebSocket and read the attributes (checking the mainboard id when configured).
    async fn open(&mut self) -> Result<(), DriverError> {
        if self.link.is_some() {
            return Ok(());
        }
        let server = self.locate().await?;
        let url = format!("ws://{server}{}", protocol::WEBSOCKET_PATH);
        let want = self.spec.mainboard_id.clone().unwrap_or_default();
        let mut link =
            Link::connect(&url, &want, CONNECT_TIMEOUT).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let mut attrs = link.attributes(REPLY_TIMEOUT).await;
        if attrs.is_err() && !want.is_empty() {
            // A printer ignores requests for another mainboard: ask unaddressed who is there, so
            // a wrong id is told as such rather than as silence.
            link.set_mainboard("");
            if let Ok(a) = link.attributes(REPLY_TIMEOUT).await {
                attrs = Ok(a);
            }
        }
        let attrs = match attrs {
            Ok(a) => a,
            Err(e) => {
                link.close().await;
                return Err(self.err(ErrorKind::Connect, format!("{url}: no SDCP attributes: {e}")));
            }
        };
        if !want.is_empty() && !attrs.mainboard_id.eq_ignore_ascii_case(&want) {
            link.close().await;
            return Err(self.err(
                ErrorKind::Connect,
                format!("the printer at {server} is mainboard {}, not {want}", attrs.mainboard_id),
            ));
        }
        link.set_mainboard(&attrs.mainboard_id);
        self.attrs = Some(attrs);
        self.link = Some(link);
        Ok(())
    }

    async fn drop_link(&mut self) {
        if let Some(l) = self.link.take() {
            l.close().await;
        }
    }

    fn link(&mut self) -> Result<&mut Link, LinkError> {
        self.link.as_mut().ok_or_else(|| LinkError::Closed("not connected".into()))
    }

    async fn request(&mut self, cmd: Cmd, data: serde_json::Value) -> Result<serde_json::Value, LinkError> {
        self.link()?.request(cmd, data, REPLY_TIMEOUT).await
    }

    async fn status(&mut self) -> Result<Status, LinkError> {
        self.link()?.status(REPLY_TIMEOUT).await
    }

    /// The status on a link known to work: a session left open since the last job (which the
    /// printer may have closed meanwhile) is opened again once; queued news of that job is dropped.
    async fn fresh_status(&mut self) -> Result<Status, DriverError> {
        self.open().await?;
        if let Some(l) = self.link.as_mut() {
            l.discard_queued();
        }
        match self.status().await {
            Ok(s) => Ok(s),
            Err(_) => {
                self.drop_link().await;
                self.open().await?;
                self.status().await.map_err(|e| self.err(ErrorKind::Connect, e))
            }
        }
    }

    /// Our files on the printer's storage (`/local/lampshade-…`).
    async fn our_files(&mut self) -> Result<Vec<String>, LinkError> {
        let data = self.request(Cmd::List, json!({ "Url": "/local/" })).await?;
        let list = data.get("FileList").and_then(|l| l.as_array()).cloned().unwrap_or_default();
        Ok(list
            .iter()
            .filter(|f| f.get("type").and_then(|t| t.as_u64()) == Some(1))
            .filter_map(|f| f.get("name").and_then(|n| n.as_str()).map(str::to_string))
            .filter(|n| is_ours(n))
            .collect())
    }

    /// Delete our files of ended prints (all ours but `keep`).
    async fn clean_storage(&mut self, keep: Option<&str>, events: &EventSender) -> Result<(), LinkError> {
        let files: Vec<String> =
            self.our_files().await?.into_iter().filter(|f| keep.is_none_or(|k| !f.ends_with(k))).collect();
        if files.is_empty() {
            return Ok(());
        }
        let data = self.request(Cmd::Delete, json!({ "FileList": files, "FolderList": [] })).await?;
        let failed = data.get("ErrData").and_then(|e| e.as_array()).map_or(0, Vec::len);
        let _ = events.send(DriverEvent::Note(format!(
            "removed ended job files from the printer: {}{}",
            files.join(", "),
            if failed > 0 { format!(" ({failed} could not be deleted)") } else { String::new() }
        )));
        Ok(())
    }

    /// The print ended on the printer: its file goes from the printer's storage.
    async fn ended(&mut self, outcome: Outcome, events: &EventSender) -> Result<Outcome, DriverError> {
        if let Err(e) = self.clean_storage(None, events).await {
            let _ = events.send(DriverEvent::Note(format!("could not remove the ended job file: {e}")));
        }
        Ok(outcome)
    }

    /// Refuse a job for another display, in the printer's own words.
    fn check_attributes(&self, job: &JobFile) -> Result<(), DriverError> {
        let a = self.attrs.clone().unwrap_or_default();
        let Some(res) = a.resolution() else {
            return Err(self.err(
                ErrorKind::Mismatch,
                format!(
                    "the printer \"{}\" ({}) gives no display resolution (Resolution \"{}\"): cannot check {}",
                    a.name,
                    a.machine_name,
                    a.resolution,
                    job.path.display()
                ),
            ));
        };
        if res != job.resolution {
            return Err(self.err(
                ErrorKind::Mismatch,
                format!(
                    "{} is sliced for {}x{} px but the printer \"{}\" says MachineName \"{}\", Resolution \"{}\" (mainboard {}); slice it for this printer",
                    job.path.display(),
                    job.resolution.0,
                    job.resolution.1,
                    a.name,
                    a.machine_name,
                    a.resolution,
                    a.mainboard_id
                ),
            ));
        }
        let caps = &a.capabilities;
        let offers = |c: &str| caps.iter().any(|x| x == c);
        // An empty list is firmware that does not say: it is not refused for that.
        let says_enough = caps.is_empty() || (offers("FILE_TRANSFER") && offers("PRINT_CONTROL"));
        if !says_enough {
            return Err(self.err(
                ErrorKind::Refused,
                format!("the printer offers {caps:?}, not FILE_TRANSFER and PRINT_CONTROL"),
            ));
        }
        Ok(())
    }

    /// Upload the job (verified by the printer's MD5 check and its file list) and start it.
    async fn upload_and_start(
        &mut self,
        job: &JobFile,
        f: &mut Follow,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        self.clean_storage(None, events).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let url = format!("http://{}{}", self.server.clone().unwrap_or_default(), protocol::UPLOAD_PATH);
        let ev = events.clone();
        let report = upload::upload(&self.http, &url, &job.path, &f.name, protocol::CHUNK, |n| {
            let _ = ev.send(DriverEvent::Note(n));
        })
        .await
        .map_err(|e| match e {
            upload::UploadError::Mismatch { .. } => self.err(ErrorKind::Mismatch, e),
            upload::UploadError::Read { .. } => self.err(ErrorKind::Job, e),
            upload::UploadError::Failed { .. } => self.err(ErrorKind::Storage, e),
        })?;
        let _ = events.send(DriverEvent::Note(format!(
            "uploaded {} as {} ({:.1} MB in {} requests, {:.1} MB/s{})",
            job.path.display(),
            f.name,
            report.bytes as f64 / 1e6,
            report.requests,
            report.mb_per_s(),
            if report.resent + report.restarted > 0 {
                format!(", {} chunks re-sent, {} whole re-sends", report.resent, report.restarted)
            } else {
                String::new()
            }
        )));
        self.timings.upload = Some(report);
        // The printer keeps only files that passed its check: the list proves this one did.
        let files = self.our_files().await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        if !files.iter().any(|n| n.ends_with(&f.name)) {
            return Err(self.err(
                ErrorKind::Storage,
                format!("the printer acknowledged the upload of {} but does not list it ({files:?})", f.name),
            ));
        }
        let data = self
            .request(Cmd::Start, json!({ "Filename": f.name, "StartLayer": 0 }))
            .await
            .map_err(|e| self.err(ErrorKind::Connect, e))?;
        match ack_of(&data) {
            Some(0) => {}
            a => {
                let ack = a.unwrap_or(u64::MAX);
                let kind = if print_ack_is_mismatch(ack) { ErrorKind::Mismatch } else { ErrorKind::Refused };
                let e = self.err(
                    kind,
                    format!("the printer refused to start {} (Ack {ack}: {})", f.name, print_ack_words(ack)),
                );
                let _ = self.clean_storage(None, events).await;
                return Err(e);
            }
        }
        self.timings.claim_to_start = Some(f.claimed_at.elapsed());
        f.started_at = Some(Instant::now());
        f.since = Instant::now();
        Ok(())
    }

    fn progress(&self, f: &Follow) -> Progress {
        let elapsed = f.since.elapsed();
        let eta =
            (f.done > 0).then(|| elapsed.mul_f64(f.total.saturating_sub(f.done) as f64 / f.done as f64));
        Progress { layer: f.done, total: f.total, elapsed, eta }
    }

    /// How the print of `name` (`total` layers, `done` known finished) ended, judged from the
    /// printer's word on its file (`pi`).
    fn judge_end(name: &str, total: u32, done: u32, pi: &protocol::PrintInfo) -> End {
        let ours = pi.filename.rsplit('/').next() == Some(name);
        let word = match pi.state() {
            PrintState::Complete if ours => Word::Complete,
            PrintState::Stopping | PrintState::Stopped if ours => {
                Word::Stopped(match pi.error_status_reason {
                    0 => String::new(),
                    c => format!(": {}", protocol::cause_words(c)),
                })
            }
            _ => Word::Silent,
        };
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

    /// The outcome of a judged end: a finish reports the layers left and how it was judged.
    fn judged(&self, f: &mut Follow, end: End, events: &EventSender) -> Outcome {
        match end {
            End::Finished { how } => {
                self.advance(f, f.total, events);
                let _ = events.send(DriverEvent::Ended { how });
                Outcome::Finished
            }
            End::Interrupted { reason } => Outcome::Interrupted { last_finished: f.last_finished(), reason },
        }
    }

    /// Report every layer up to `done` finished.
    fn advance(&self, f: &mut Follow, done: u32, events: &EventSender) {
        let done = done.min(f.total);
        while f.done < done {
            f.done += 1;
            let _ = events.send(DriverEvent::LayerFinished(self.progress(f)));
            if f.done < f.total {
                let _ = events.send(DriverEvent::LayerStarted(f.done));
            }
        }
    }

    /// Take in a status push; `Some` when the print ended.
    fn on_status(
        &mut self,
        f: &mut Follow,
        s: &Status,
        events: &EventSender,
    ) -> Result<Option<Outcome>, DriverError> {
        let pi = &s.print_info;
        let ours = pi.filename.rsplit('/').next() == Some(f.name.as_str());
        let state = pi.state();
        let interrupted = |f: &Follow, reason: String| {
            Ok(Some(Outcome::Interrupted { last_finished: f.last_finished(), reason }))
        };
        if !ours && !pi.filename.is_empty() && (f.seen_printing || state.is_running()) {
            if f.seen_printing || f.started_at.is_some_and(|t| t.elapsed().as_secs_f64() > 1.0) {
                return interrupted(f, format!("the printer prints {}, not {}", pi.filename, f.name));
            }
            return Ok(None);
        }
        if ours && !pi.task_id.is_empty() {
            match &f.task_id {
                None => f.task_id = Some(pi.task_id.clone()),
                Some(t) if *t != pi.task_id => {
                    return interrupted(
                        f,
                        format!(
                            "the printer runs task {} of {}, not task {t}: it started the file again",
                            pi.task_id, f.name
                        ),
                    );
                }
                Some(_) => {}
            }
        }
        if ours && pi.error_number != 0 && !f.seen_printing {
            let n = pi.error_number;
            let kind = if matches!(n, 3..=5) { ErrorKind::Mismatch } else { ErrorKind::Refused };
            return Err(self
                .err(
                    kind,
                    format!(
                        "the printer refused {} (ErrorNumber {n}: {})",
                        f.name,
                        protocol::print_error_words(n)
                    ),
                )
                .after(f.last_finished()));
        }
        match state {
            _ if state.is_running() && ours => {
                if !f.seen_printing {
                    f.seen_printing = true;
                    let _ = events.send(DriverEvent::LayerStarted(f.done));
                }
                if state == PrintState::Exposing && self.timings.claim_to_first_layer.is_none() {
                    self.timings.claim_to_first_layer = Some(f.claimed_at.elapsed());
                }
                // `CurrentLayer` is the layer being worked on: those before it are finished.
                self.advance(f, pi.current_layer, events);
                if f.host_paused || f.printer_paused {
                    f.host_paused = false;
                    f.printer_paused = false;
                    let _ = events.send(DriverEvent::Resumed);
                }
            }
            PrintState::Pausing | PrintState::Paused if ours => {
                f.seen_printing = true;
                self.advance(f, pi.current_layer, events);
                if !f.host_paused && !f.printer_paused {
                    f.printer_paused = true;
                    let reason = match pi.error_status_reason {
                        0 => "the printer paused the print itself (it gave no reason)".to_string(),
                        c => format!("{} (ErrorStatusReason {c})", protocol::cause_words(c)),
                    };
                    let _ = events.send(DriverEvent::Paused { reason, printer_error: true });
                }
            }
            PrintState::Stopping | PrintState::Stopped | PrintState::Complete
                if ours && (f.seen_printing || f.started_at.is_some()) =>
            {
                let end = Self::judge_end(&f.name, f.total, f.done, pi);
                return Ok(Some(self.judged(f, end, events)));
            }
            _ if f.seen_printing => {
                // Its print of our file is gone: it rebooted or lost the job.
                let end = Self::judge_end(&f.name, f.total, f.done, pi);
                return Ok(Some(self.judged(f, end, events)));
            }
            _ => {
                let waited = f.started_at.map_or(f64::INFINITY, |t| t.elapsed().as_secs_f64());
                if waited > START_GRACE_S * self.spec.time_scale.max(0.0) {
                    return interrupted(f, format!("the printer did not start printing {}", f.name));
                }
            }
        }
        Ok(None)
    }

    /// Reconnect with back-off until `reconnect_for` runs out; `None` when shutdown fired first.
    async fn reconnect(
        &mut self,
        reason: String,
        f: &Follow,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<Option<()>, DriverError> {
        self.drop_link().await;
        let mut backoff = Backoff::new(Duration::from_millis(50), self.spec.reconnect_for);
        let mut last = reason.clone();
        loop {
            backoff.announce(events, &last);
            match self.open().await {
                Ok(()) => {
                    let _ = events.send(DriverEvent::Reconnected);
                    return Ok(Some(()));
                }
                Err(e) => last = e.message,
            }
            if backoff.exhausted() {
                return Err(self
                    .err(
                        ErrorKind::Link,
                        format!(
                            "link to {} lost ({reason}); no answer for {:.0} s ({last})",
                            self.where_(),
                            self.spec.reconnect_for.as_secs_f64()
                        ),
                    )
                    .after(f.last_finished()));
            }
            if !backoff.pause(shutdown).await {
                return Ok(None);
            }
        }
    }

    /// After a lost link: reopen, then read the status afresh. `Some` when the print ended.
    async fn recover(
        &mut self,
        why: String,
        f: &mut Follow,
        events: &EventSender,
        shutdown: &CancellationToken,
    ) -> Result<Option<Outcome>, DriverError> {
        let mut why = why;
        loop {
            if self.reconnect(why, f, events, shutdown).await?.is_none() {
                return Ok(Some(Outcome::Detached { last_finished: f.last_finished() }));
            }
            match self.status().await {
                Ok(s) => return self.on_status(f, &s, events),
                Err(e) => why = e.to_string(),
            }
        }
    }

    async fn control(
        &mut self,
        c: Control,
        f: &mut Follow,
        events: &EventSender,
    ) -> Result<Option<Outcome>, LinkError> {
        let cmd = match c {
            Control::Pause => Cmd::Pause,
            Control::Resume => Cmd::Resume,
            Control::Stop => Cmd::Stop,
            // The printer reports its own end.
            Control::Printed => return Ok(None),
        };
        let data = self.request(cmd, json!({})).await?;
        let ack = ack_of(&data).unwrap_or(u64::MAX);
        match c {
            // Stopping a print the printer already ended is still stopped.
            Control::Stop => {
                let _ = events.send(DriverEvent::Note(match ack {
                    0 => "stopped on the printer (Cmd 130)".to_string(),
                    a => format!("Cmd 130: Ack {a} ({})", print_ack_words(a)),
                }));
                return Ok(Some(Outcome::Stopped { last_finished: f.last_finished() }));
            }
            _ if ack != 0 => {
                let _ = events.send(DriverEvent::Note(format!(
                    "Cmd {} refused: Ack {ack} ({})",
                    cmd.code(),
                    print_ack_words(ack)
                )));
            }
            Control::Pause => {
                f.host_paused = true;
                let _ = events.send(DriverEvent::Paused {
                    reason: "paused by the host (Cmd 129)".into(),
                    printer_error: false,
                });
            }
            Control::Resume => {
                f.host_paused = false;
                f.printer_paused = false;
                let _ = events.send(DriverEvent::Resumed);
            }
            Control::Printed => {}
        }
        Ok(None)
    }

    async fn follow(
        &mut self,
        mut f: Follow,
        events: &EventSender,
        control: &mut ControlReceiver,
        shutdown: &CancellationToken,
    ) -> Result<Outcome, DriverError> {
        // One value per loop turn, taken apart at once: boxing the large variant would only add
        // an allocation per message.
        #[allow(clippy::large_enum_variant)]
        enum Ev {
            Shutdown,
            Control(Option<Control>),
            Msg(Result<Incoming, LinkError>),
            Ping,
        }
        let ping = self.ping_interval();
        let mut next_ping = Instant::now() + ping;
        let mut control_open = true;
        loop {
            let ev = match self.link.as_mut() {
                None => Ev::Msg(Err(LinkError::Closed("not connected".into()))),
                Some(link) => tokio::select! {
                    biased;
                    _ = shutdown.cancelled() => Ev::Shutdown,
                    c = control.recv(), if control_open => Ev::Control(c),
                    m = link.next() => Ev::Msg(m),
                    _ = tokio::time::sleep_until(next_ping) => Ev::Ping,
                },
            };
            let lost = match ev {
                Ev::Shutdown => return Ok(Outcome::Detached { last_finished: f.last_finished() }),
                Ev::Control(None) => {
                    control_open = false;
                    None
                }
                Ev::Control(Some(c)) => match self.control(c, &mut f, events).await {
                    Ok(Some(o)) => return self.ended(o, events).await,
                    Ok(None) => None,
                    Err(e) => Some(e.to_string()),
                },
                Ev::Msg(Ok(Incoming::Status(s))) => match self.on_status(&mut f, &s, events)? {
                    Some(o) => return self.ended(o, events).await,
                    None => None,
                },
                Ev::Msg(Ok(Incoming::Error(code))) => {
                    let _ = events.send(DriverEvent::Note(format!(
                        "the printer reports error {code}: {}",
                        protocol::error_code_words(code)
                    )));
                    None
                }
                Ev::Msg(Ok(Incoming::Notice(m))) => {
                    let _ = events.send(DriverEvent::Note(format!("the printer says: {m}")));
                    None
                }
                Ev::Msg(Ok(Incoming::Attributes(a))) => {
                    self.attrs = Some(a);
                    None
                }
                Ev::Msg(Ok(Incoming::Response { .. } | Incoming::Pong)) => None,
                Ev::Msg(Err(e)) => Some(e.to_string()),
                Ev::Ping => {
                    next_ping = Instant::now() + ping;
                    let silent = self.link.as_ref().map_or(Duration::MAX, |l| l.last_heard().elapsed());
                    if silent > ping * SILENT_PINGS {
                        Some(format!("no word from the printer for {:.1} s", silent.as_secs_f64()))
                    } else {
                        match self.link.as_mut() {
                            Some(l) => l.ping().await.err().map(|e| e.to_string()),
                            None => Some("not connected".into()),
                        }
                    }
                }
            };
            if let Some(why) = lost {
                if let Some(o) = self.recover(why, &mut f, events, shutdown).await? {
                    if matches!(o, Outcome::Detached { .. }) {
                        return Ok(o);
                    }
                    return self.ended(o, events).await;
                }
                next_ping = Instant::now() + ping;
            }
        }
    }
}

#[async_trait::async_trait]
impl PrinterDriver for SdcpDriver {
    fn name(&self) -> &str {
        &self.spec.name
    }

    fn kind(&self) -> DriverKind {
        DriverKind::Sdcp
    }

    async fn connect(&mut self) -> Result<PrinterInfo, DriverError> {
        self.open().await?;
        Ok(self.info())
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // Fresh attributes: the display is what the printer says now, before anything is sent.
        self.fresh_status().await?;
        let fresh = match self.link.as_mut() {
            Some(l) => l.attributes(REPLY_TIMEOUT).await,
            None => Err(LinkError::Closed("not connected".into())),
        };
        let fresh = fresh.map_err(|e| self.err(ErrorKind::Connect, e))?;
        self.attrs = Some(fresh);
        std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        crate::printer::driver::check_file_format(&self.spec, &[], job)?;
        self.check_attributes(job)
    }

    async fn print(
        &mut self,
        job: &JobFile,
        start: Start,
        events: EventSender,
        mut control: ControlReceiver,
        shutdown: CancellationToken,
    ) -> Result<Outcome, DriverError> {
        let claimed_at = Instant::now();
        let name = file_name_for(&job.print_id, job.format.format);
        let st = self.fresh_status().await?;
        let _ = events.send(DriverEvent::Connected(self.info()));
        let pi = &st.print_info;
        let holds = pi.filename.rsplit('/').next() == Some(name.as_str())
            && (pi.state().is_running() || matches!(pi.state(), PrintState::Paused | PrintState::Pausing));
        let mut f = Follow {
            name: name.clone(),
            total: job.layers,
            done: 0,
            task_id: holds.then(|| pi.task_id.clone()).filter(|t| !t.is_empty()),
            seen_printing: false,
            host_paused: false,
            printer_paused: false,
            started_at: None,
            claimed_at,
            since: Instant::now(),
        };
        if let Start::Resume { next } = start {
            let ended =
                matches!(pi.state(), PrintState::Complete | PrintState::Stopped | PrintState::Stopping);
            if !holds && ended && pi.filename.rsplit('/').next() == Some(name.as_str()) {
                // It ended since it proved the print: its word says how.
                f.done = next.min(job.layers);
                let end = Self::judge_end(&f.name, f.total, f.done, pi);
                let o = self.judged(&mut f, end, &events);
                return self.ended(o, &events).await;
            }
            if !holds {
                return Ok(Outcome::Interrupted {
                    last_finished: next.checked_sub(1),
                    reason: format!(
                        "the printer does not print {name} (it shows {:?}, state {:?}); a print is never continued blind",
                        pi.filename,
                        pi.state()
                    ),
                });
            }
            f.done = next.min(job.layers);
        }
        if holds {
            let _ = events
                .send(DriverEvent::Note(format!("the printer is already printing {name}: following it")));
            let s = st.clone();
            if let Some(o) = self.on_status(&mut f, &s, &events)? {
                return self.ended(o, &events).await;
            }
        } else {
            let busy = st.current_status.iter().any(|&c| c != protocol::machine::IDLE);
            if busy {
                return Err(self.err(
                    ErrorKind::Refused,
                    format!(
                        "the printer is busy (CurrentStatus {:?}, printing {:?})",
                        st.current_status, pi.filename
                    ),
                ));
            }
            self.upload_and_start(job, &mut f, &events).await?;
        }
        self.follow(f, &events, &mut control, &shutdown).await
    }

    async fn proof_of(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Proof, DriverError> {
        let st = self.fresh_status().await?;
        let pi = &st.print_info;
        let name = pi.filename.rsplit('/').next().unwrap_or_default().to_string();
        let printing =
            pi.state().is_running() || matches!(pi.state(), PrintState::Paused | PrintState::Pausing);
        let ours = is_file_of(print_id, &name);
        if printing && ours {
            return Ok(Proof::Holds(pi.current_layer.checked_sub(1)));
        }
        // A file it reports complete is a print that finished while the daemon was down.
        if ours && pi.state() == PrintState::Complete {
            let done = recorded.map_or(0, |k| k + 1);
            if let End::Finished { how } = Self::judge_end(&name, pi.total_layer, done, pi) {
                // Its file goes from the printer, as after a finish followed to the end.
                let (quiet, _) = tokio::sync::mpsc::unbounded_channel();
                let _ = self.clean_storage(None, &quiet).await;
                return Ok(Proof::Finished { how });
            }
        }
        Ok(Proof::Nothing)
    }

    async fn close(&mut self) {
        self.drop_link().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_address_without_a_port_gets_the_control_port() {
        assert_eq!(server_of("192.0.2.10"), "192.0.2.10:3030");
        assert_eq!(server_of("127.0.0.1:40123"), "127.0.0.1:40123");
        assert_eq!(server_of("printer.lan"), "printer.lan:3030");
        assert_eq!(server_of("printer.lan:81"), "printer.lan:81");
        assert_eq!(server_of("::1"), "[::1]:3030");
    }
}
