//! `sdcp`: Elegoo network printers speaking SDCP V3 (Saturn 4 Ultra, Mars 5 Ultra and later;
//! `../shared/specs/real-printers.md` §3) or SDCP V1 (Saturn 3 Ultra, Mars 4 Ultra, Saturn 2,
//! Mars 3; `../shared/specs/printer-formats.md` §3). *File + control*, like `chitu-serial`, over
//! the network.
//!
//! V3: the driver opens the printer's WebSocket (`ws://ADDR:3030/websocket`) and uploads the
//! `.goo` in 1 MB chunks by HTTP. V1 ([`v1`]): the printer is a client — told by UDP to join an
//! MQTT broker ([`broker`]) on this host, it downloads the job from this host's [`file_server`].
//! Either way the driver checks the printer's attributes (display) against the job before anything
//! is sent, starts it (Cmd 128) and follows the status pushes (current layer / total) — the file
//! printers' follower ([`crate::printer::follow`]) over [`Sdcp`], one transport for both wires.
//! A dropped link is reopened with back-off and the print followed on; a printer found idle
//! afterwards rebooted (`interrupted`). A printer that reports the job's file `Complete` finished
//! it, also when it did so while the daemon was down ([`crate::printer::ends`] judges and words
//! every end). SDCP has no authentication: printers belong on their own network segment.

pub mod broker;
pub mod discovery;
pub mod file_server;
pub mod link;
pub mod mock;
pub mod protocol;
pub mod upload;
pub mod v1;

use crate::printer::driver::{
    Control, DriverError, DriverEvent, DriverKind, DriverSpec, ErrorKind, EventSender, JobFile,
    PrinterDriver, PrinterInfo, Start,
};
use crate::printer::ends::{Plan, Seen, Word};
use crate::printer::follow::{Answer, Evidence, Fault, Followed, Follower, Found, Report, Transport};
use crate::printer::job_name::{is_file_of, is_ours};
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
/// How long a printer of unknown version given by address may take to answer discovery.
const DETECT_TIMEOUT: Duration = Duration::from_secs(1);
/// How often a V1 printer is offered the file when its check of the download fails.
const DOWNLOAD_TRIES: u32 = 3;
/// How long discovery looks for a printer named by its mainboard id.
const DISCOVERY_TIMEOUT: Duration = Duration::from_secs(3);
/// The heartbeat at real speed (scaled by the spec's time scale, so tests notice a dead link sooner).
const PING: Duration = Duration::from_secs(10);
/// Heartbeats without a word from the printer before the link counts as lost.
const SILENT_PINGS: u32 = 3;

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

/// The SDCP version a printer speaks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// V1: MQTT (the printer a client of the host's broker), HTTP download by the printer.
    V1,
    /// V3: WebSocket on the printer, HTTP upload to it.
    V3,
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Protocol, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "v1" | "1" | "v1.0.0" => Ok(Protocol::V1),
            "v3" | "3" | "v3.0.0" => Ok(Protocol::V3),
            _ => Err(format!("protocol {s:?}: not \"v1\" or \"v3\"")),
        }
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Protocol::V1 => "V1",
            Protocol::V3 => "V3",
        })
    }
}

/// The `sdcp` driver's own settings (`[[printer]] protocol`, `[sdcp]`).
#[derive(Clone, Debug, PartialEq)]
pub struct SdcpOptions {
    /// The version, when configured (otherwise read from the printer's discovery answer).
    pub protocol: Option<Protocol>,
    /// V1: the broker printers join.
    pub broker: broker::BrokerConfig,
    /// V1: where the file server listens (printers must reach it).
    pub serve: SocketAddr,
}

/// Where the V1 file server listens unless configured.
pub const DEFAULT_SERVE: SocketAddr =
    SocketAddr::new(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED), 8081);

impl Default for SdcpOptions {
    fn default() -> SdcpOptions {
        SdcpOptions { protocol: None, broker: broker::BrokerConfig::default(), serve: DEFAULT_SERVE }
    }
}

/// The `sdcp` driver: the file printers' follower over an SDCP session (V1 or V3).
pub type SdcpDriver = Follower<Sdcp>;

impl Follower<Sdcp> {
    /// A driver for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> Result<SdcpDriver, DriverError> {
        Ok(Follower::over(Sdcp::new(spec)?))
    }

    /// What the host measured so far.
    pub fn timings(&self) -> &Timings {
        &self.transport().timings
    }
}

/// An SDCP printer on the network: the transport under [`SdcpDriver`].
pub struct Sdcp {
    spec: DriverSpec,
    http: reqwest::Client,
    link: Option<Link>,
    attrs: Option<Attributes>,
    /// The version, once configured or read from the printer.
    protocol: Option<Protocol>,
    /// V3: `host:port` of the WebSocket and upload server; V1: of the printer's UDP port.
    server: Option<String>,
    timings: Timings,
    /// Layers in the followed (or last proven) print.
    total: u32,
    /// The printer's task of the followed print, once seen.
    task_id: Option<String>,
    /// The last print info the printer pushed (its pause reason).
    last_pi: Option<protocol::PrintInfo>,
    /// When [`PrinterDriver::print`] was called.
    claimed_at: Instant,
    /// When the next heartbeat is due.
    next_ping: Instant,
}

/// What the printer has told while a print is followed.
// One per message, taken apart at once: boxing the large variant would only add an allocation.
#[allow(clippy::large_enum_variant)]
pub enum Tick {
    /// A message from the printer (or why the link failed).
    Msg(Result<Incoming, LinkError>),
    /// A heartbeat is due.
    Ping,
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

impl Sdcp {
    /// A transport for `spec` (nothing is opened yet).
    pub fn new(spec: DriverSpec) -> Result<Sdcp, DriverError> {
        let http = reqwest::Client::builder()
            .connect_timeout(CONNECT_TIMEOUT)
            .build()
            .map_err(|e| DriverError::new(&spec.name, ErrorKind::Connect, format!("HTTP client: {e}")))?;
        let protocol = spec.sdcp.protocol;
        Ok(Sdcp {
            server: spec.address.as_deref().map(|a| match protocol {
                Some(Protocol::V1) => v1::printer_of(a),
                _ => server_of(a),
            }),
            protocol,
            spec,
            http,
            link: None,
            attrs: None,
            timings: Timings::default(),
            total: 0,
            task_id: None,
            last_pi: None,
            claimed_at: Instant::now(),
            next_ping: Instant::now(),
        })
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

    fn printer_info(&self) -> PrinterInfo {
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
        if self.protocol.is_none() {
            self.protocol = Some(if f.is_v1() { Protocol::V1 } else { Protocol::V3 });
        }
        let s = match self.protocol {
            // A V1 printer is told things on the port it answered from.
            Some(Protocol::V1) => SocketAddr::new(f.ip(), f.from.port()).to_string(),
            _ => SocketAddr::new(f.ip(), protocol::CONTROL_PORT).to_string(),
        };
        self.server = Some(s.clone());
        Ok(s)
    }

    /// A printer configured by address whose version is not set, with no WebSocket there: true
    /// when it answers discovery at the address as a V1 printer (then it is one from now on).
    async fn detect_v1(&mut self) -> bool {
        let Some(a) = self.spec.address.clone() else { return false };
        let printer = v1::printer_of(&a);
        let Ok(to) = v1::resolve(&printer).await else { return false };
        match v1::ask(to, DETECT_TIMEOUT).await {
            Ok((d, Some(_), _)) if protocol::is_v1(&d.protocol_version) => {
                self.protocol = Some(Protocol::V1);
                self.server = Some(printer);
                true
            }
            _ => false,
        }
    }

    /// V1: ask the printer what it is by UDP, join the broker and have the printer join it.
    async fn open_v1(&mut self, printer: &str) -> Result<(), DriverError> {
        let to = v1::resolve(printer).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        let attrs = self.v1_attributes(to).await?;
        let want = self.spec.mainboard_id.clone().unwrap_or_default();
        if !want.is_empty() && !attrs.mainboard_id.eq_ignore_ascii_case(&want) {
            return Err(self.err(
                ErrorKind::Connect,
                format!("the printer at {printer} is mainboard {}, not {want}", attrs.mainboard_id),
            ));
        }
        let (host, port) = self.spec.sdcp.broker.endpoint().map_err(|e| self.err(ErrorKind::Connect, e))?;
        let link = v1::connect((&host, port), to, &attrs.mainboard_id, CONNECT_TIMEOUT)
            .await
            .map_err(|e| self.err(ErrorKind::Connect, format!("{printer}: {e}")))?;
        self.attrs = Some(attrs);
        self.link = Some(link);
        self.next_ping = Instant::now() + self.ping_interval();
        Ok(())
    }

    /// V1: the attributes the printer at `to` tells by UDP.
    async fn v1_attributes(&self, to: SocketAddr) -> Result<Attributes, DriverError> {
        let (d, attrs, _) =
            v1::ask(to, CONNECT_TIMEOUT).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        attrs.ok_or_else(|| {
            self.err(
                ErrorKind::Connect,
                format!(
                    "the printer at {to} answered discovery as SDCP {} without V1's attributes (set protocol = \"v3\")",
                    d.protocol_version
                ),
            )
        })
    }

    /// Open the WebSocket and read the attributes (checking the mainboard id when configured).
    async fn open_link(&mut self) -> Result<(), DriverError> {
        if self.link.is_some() {
            return Ok(());
        }
        let server = self.locate().await?;
        if self.protocol == Some(Protocol::V1) {
            return self.open_v1(&server).await;
        }
        let url = format!("ws://{server}{}", protocol::WEBSOCKET_PATH);
        let want = self.spec.mainboard_id.clone().unwrap_or_default();
        let mut link = match Link::connect(&url, &want, CONNECT_TIMEOUT).await {
            Ok(l) => l,
            // No WebSocket there and no version set: a V1 printer answers discovery instead.
            Err(e) if self.protocol.is_none() => {
                if self.detect_v1().await {
                    let printer = self.server.clone().unwrap_or_default();
                    return self.open_v1(&printer).await;
                }
                return Err(self
                    .err(ErrorKind::Connect, format!("{e} (nor does a V1 printer answer discovery there)")));
            }
            Err(e) => return Err(self.err(ErrorKind::Connect, e)),
        };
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
        self.protocol = Some(Protocol::V3);
        self.next_ping = Instant::now() + self.ping_interval();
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

    async fn ask_status(&mut self) -> Result<Status, LinkError> {
        self.link()?.status(REPLY_TIMEOUT).await
    }

    /// The status on a link known to work: a session left open since the last job (which the
    /// printer may have closed meanwhile) is opened again once; queued news of that job is dropped.
    async fn fresh_status(&mut self) -> Result<Status, DriverError> {
        self.open_link().await?;
        if let Some(l) = self.link.as_mut() {
            l.discard_queued();
        }
        match self.ask_status().await {
            Ok(s) => Ok(s),
            Err(_) => {
                self.drop_link().await;
                self.open_link().await?;
                self.ask_status().await.map_err(|e| self.err(ErrorKind::Connect, e))
            }
        }
    }

    fn is_v1(&self) -> bool {
        self.protocol == Some(Protocol::V1)
    }

    /// Our files on the printer's storage (`/local/lampshade-…`); V1 lists none (it has no file
    /// list: each download clears the printer's cache, `CleanCache`).
    async fn our_files(&mut self) -> Result<Vec<String>, LinkError> {
        if self.is_v1() {
            return Ok(Vec::new());
        }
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

    /// V1: have the printer download the job from the file server (checked by its MD5; offered
    /// again when the check fails).
    async fn download(&mut self, job: &JobFile, name: &str, events: &EventSender) -> Result<(), DriverError> {
        let server =
            file_server::FileServer::at(self.spec.sdcp.serve).map_err(|e| self.err(ErrorKind::Connect, e))?;
        let p = job.path.clone();
        let md5 = tokio::task::spawn_blocking(move || upload::file_md5(&p))
            .await
            .map_err(|e| self.err(ErrorKind::Job, e))?
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        let bytes = std::fs::metadata(&job.path).map(|m| m.len()).unwrap_or(0);
        let t0 = Instant::now();
        let mut report = upload::UploadReport { bytes, ..upload::UploadReport::default() };
        for attempt in 1..=DOWNLOAD_TRIES {
            let before = self.ask_status().await.map(|s| s.file_transfer_info).unwrap_or_default();
            if let Some(l) = self.link.as_mut() {
                l.discard_queued();
            }
            let link = self
                .link
                .as_mut()
                .ok_or_else(|| DriverError::new(&self.spec.name, ErrorKind::Connect, "not connected"))?;
            report.requests += 1;
            let fetched = v1::download(link, &server, &job.path, name, &md5, &before, REPLY_TIMEOUT)
                .await
                .map_err(|e| self.err(ErrorKind::Connect, e))?;
            match fetched {
                v1::Fetched::Done => {
                    report.elapsed = t0.elapsed();
                    let _ = events.send(DriverEvent::Note(format!(
                        "the printer downloaded {} as {} from http://{} ({:.1} MB, {:.1} MB/s{})",
                        job.path.display(),
                        name,
                        server.addr(),
                        bytes as f64 / 1e6,
                        report.mb_per_s(),
                        if report.restarted > 0 {
                            format!(", {} whole re-sends", report.restarted)
                        } else {
                            String::new()
                        }
                    )));
                    self.timings.upload = Some(report);
                    return Ok(());
                }
                v1::Fetched::Failed(words) if attempt < DOWNLOAD_TRIES => {
                    report.restarted += 1;
                    report.refusals.push(words.clone());
                    let _ = events.send(DriverEvent::Note(format!("{words}: offering {name} again")));
                }
                v1::Fetched::Failed(words) => {
                    return Err(
                        self.err(ErrorKind::Storage, format!("{words}, {DOWNLOAD_TRIES} times for {name}"))
                    )
                }
                v1::Fetched::Error(words) => return Err(self.err(ErrorKind::Storage, words)),
            }
        }
        unreachable!("the last attempt returns")
    }

    /// V3: upload the job (verified by the printer's MD5 check and its file list).
    async fn upload(&mut self, job: &JobFile, name: &str, events: &EventSender) -> Result<(), DriverError> {
        let url = format!("http://{}{}", self.server.clone().unwrap_or_default(), protocol::UPLOAD_PATH);
        let ev = events.clone();
        let report = upload::upload(&self.http, &url, &job.path, name, protocol::CHUNK, |n| {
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
            name,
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
        if !files.iter().any(|n| n.ends_with(name)) {
            return Err(self.err(
                ErrorKind::Storage,
                format!("the printer acknowledged the upload of {} but does not list it ({files:?})", name),
            ));
        }
        Ok(())
    }

    /// Put the job on the printer (V3's upload, V1's download) and start it.
    async fn upload_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        self.clean_storage(None, events).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
        if self.is_v1() {
            self.download(job, name, events).await?;
        } else {
            self.upload(job, name, events).await?;
        }
        let data = self
            .request(Cmd::Start, json!({ "Filename": name, "StartLayer": 0 }))
            .await
            .map_err(|e| self.err(ErrorKind::Connect, e))?;
        match ack_of(&data) {
            Some(0) => {}
            a => {
                let ack = a.unwrap_or(u64::MAX);
                let kind = if print_ack_is_mismatch(ack) { ErrorKind::Mismatch } else { ErrorKind::Refused };
                let e = self.err(
                    kind,
                    format!("the printer refused to start {} (Ack {ack}: {})", name, print_ack_words(ack)),
                );
                let _ = self.clean_storage(None, events).await;
                return Err(e);
            }
        }
        self.timings.claim_to_start = Some(self.claimed_at.elapsed());
        // The upload kept the printer busy, not silent: the heartbeat starts now.
        self.next_ping = Instant::now() + self.ping_interval();
        Ok(())
    }

    /// What the printer's print info `pi` shows of the job `name` it no longer prints (`done`
    /// layers known finished): its own word on the end, and whether it still names the file.
    fn seen_of(name: &str, done: u32, pi: &protocol::PrintInfo) -> Seen {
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

    /// What a status push says about the followed print `f`.
    fn on_status(&mut self, f: &Followed, s: &Status) -> Report {
        let pi = &s.print_info;
        self.last_pi = Some(pi.clone());
        let ours = pi.filename.rsplit('/').next() == Some(f.name.as_str());
        let state = pi.state();
        if !ours && !pi.filename.is_empty() && (f.seen_printing || state.is_running()) {
            if f.seen_printing || f.started_at.is_some_and(|t| t.elapsed().as_secs_f64() > 1.0) {
                return Report::Interrupted(format!("the printer prints {}, not {}", pi.filename, f.name));
            }
            return Report::Quiet;
        }
        if ours && !pi.task_id.is_empty() {
            match &self.task_id {
                None => self.task_id = Some(pi.task_id.clone()),
                Some(t) if *t != pi.task_id => {
                    return Report::Interrupted(format!(
                        "the printer runs task {} of {}, not task {t}: it started the file again",
                        pi.task_id, f.name
                    ));
                }
                Some(_) => {}
            }
        }
        if ours && pi.error_number != 0 && !f.seen_printing {
            let n = pi.error_number;
            let kind = if matches!(n, 3..=5) { ErrorKind::Mismatch } else { ErrorKind::Refused };
            return Report::Refused(self.err(
                kind,
                format!(
                    "the printer refused {} (ErrorNumber {n}: {})",
                    f.name,
                    protocol::print_error_words(n)
                ),
            ));
        }
        match state {
            _ if state.is_running() && ours => {
                if state == PrintState::Exposing && self.timings.claim_to_first_layer.is_none() {
                    self.timings.claim_to_first_layer = Some(self.claimed_at.elapsed());
                }
                // `CurrentLayer` is the layer being worked on: those before it are finished.
                Report::Printing { done: Some(pi.current_layer), paused: false }
            }
            PrintState::Pausing | PrintState::Paused if ours => {
                Report::Printing { done: Some(pi.current_layer), paused: true }
            }
            PrintState::Stopping | PrintState::Stopped | PrintState::Complete
                if ours && (f.seen_printing || f.started_at.is_some()) =>
            {
                Report::Ended(Self::seen_of(&f.name, f.done, pi))
            }
            // Its print of our file is gone: it rebooted or lost the job.
            _ if f.seen_printing => Report::Ended(Self::seen_of(&f.name, f.done, pi)),
            _ => Report::NotStarted,
        }
    }
}

#[async_trait::async_trait]
impl Transport for Sdcp {
    type Tick = Tick;
    const START_GRACE_S: f64 = 60.0;
    const FIRST_RETRY: Duration = Duration::from_millis(50);

    fn kind(&self) -> DriverKind {
        DriverKind::Sdcp
    }

    fn spec(&self) -> &DriverSpec {
        &self.spec
    }

    fn address(&self) -> String {
        self.where_()
    }

    fn info(&self) -> PrinterInfo {
        self.printer_info()
    }

    async fn open(&mut self) -> Result<(), DriverError> {
        self.open_link().await
    }

    async fn close(&mut self) {
        self.drop_link().await;
    }

    async fn check(&mut self, job: &JobFile) -> Result<(), DriverError> {
        // Fresh attributes: the display is what the printer says now, before anything is sent.
        self.fresh_status().await?;
        let fresh = if self.is_v1() {
            let printer = self.server.clone().unwrap_or_default();
            let to = v1::resolve(&printer).await.map_err(|e| self.err(ErrorKind::Connect, e))?;
            self.v1_attributes(to).await?
        } else {
            let fresh = match self.link.as_mut() {
                Some(l) => l.attributes(REPLY_TIMEOUT).await,
                None => Err(LinkError::Closed("not connected".into())),
            };
            fresh.map_err(|e| self.err(ErrorKind::Connect, e))?
        };
        self.attrs = Some(fresh);
        std::fs::metadata(&job.path)
            .map_err(|e| self.err(ErrorKind::Job, format!("{}: {e}", job.path.display())))?;
        crate::printer::driver::check_file_format(&self.spec, &[], job)?;
        self.check_attributes(job)
    }

    async fn prepare(&mut self, job: &JobFile) -> Result<(), DriverError> {
        self.claimed_at = Instant::now();
        self.total = job.layers;
        self.task_id = None;
        Ok(())
    }

    fn plan(&self) -> Plan<'_> {
        Plan { layers: self.total, seconds: &[], top_z: None }
    }

    async fn find(&mut self, name: &str, start: Start) -> Result<Found<Tick>, DriverError> {
        let st = self.fresh_status().await?;
        let pi = &st.print_info;
        let named = pi.filename.rsplit('/').next() == Some(name);
        let holds = named
            && (pi.state().is_running() || matches!(pi.state(), PrintState::Paused | PrintState::Pausing));
        self.task_id = holds.then(|| pi.task_id.clone()).filter(|t| !t.is_empty());
        let ended = match start {
            // It ended since it proved the print: its word says how.
            Start::Resume { next }
                if !holds
                    && named
                    && matches!(
                        pi.state(),
                        PrintState::Complete | PrintState::Stopped | PrintState::Stopping
                    ) =>
            {
                Some(Self::seen_of(name, next.min(self.total), pi))
            }
            _ => None,
        };
        let busy = st.current_status.iter().any(|&c| c != protocol::machine::IDLE).then(|| {
            format!("the printer is busy (CurrentStatus {:?}, printing {:?})", st.current_status, pi.filename)
        });
        let why_not = format!(
            "the printer does not print {name} (it shows {:?}, state {:?}); a print is never continued blind",
            pi.filename,
            pi.state()
        );
        Ok(Found { holds, ended, busy, why_not, first: holds.then_some(Tick::Msg(Ok(Incoming::Status(st)))) })
    }

    async fn put_and_start(
        &mut self,
        job: &JobFile,
        name: &str,
        events: &EventSender,
    ) -> Result<(), DriverError> {
        self.upload_and_start(job, name, events).await
    }

    async fn wait(&mut self) -> Tick {
        let next_ping = self.next_ping;
        match self.link.as_mut() {
            None => Tick::Msg(Err(LinkError::Closed("not connected".into()))),
            Some(link) => tokio::select! {
                biased;
                m = link.next() => Tick::Msg(m),
                _ = tokio::time::sleep_until(next_ping) => Tick::Ping,
            },
        }
    }

    async fn status(&mut self, tick: Tick, f: &Followed, events: &EventSender) -> Result<Report, Fault> {
        Ok(match tick {
            Tick::Msg(Ok(Incoming::Status(s))) => self.on_status(f, &s),
            Tick::Msg(Ok(Incoming::Error(code))) => {
                let _ = events.send(DriverEvent::Note(format!(
                    "the printer reports error {code}: {}",
                    protocol::error_code_words(code)
                )));
                Report::Quiet
            }
            Tick::Msg(Ok(Incoming::Notice(m))) => {
                let _ = events.send(DriverEvent::Note(format!("the printer says: {m}")));
                Report::Quiet
            }
            Tick::Msg(Ok(Incoming::Attributes(a))) => {
                self.attrs = Some(a);
                Report::Quiet
            }
            Tick::Msg(Ok(Incoming::Response { .. } | Incoming::Pong)) => Report::Quiet,
            Tick::Msg(Err(e)) => return Err(Fault::Lost(e.to_string())),
            Tick::Ping => {
                let ping = self.ping_interval();
                self.next_ping = Instant::now() + ping;
                let silent = self.link.as_ref().map_or(Duration::MAX, |l| l.last_heard().elapsed());
                if silent > ping * SILENT_PINGS {
                    return Err(Fault::Lost(format!(
                        "no word from the printer for {:.1} s",
                        silent.as_secs_f64()
                    )));
                }
                match self.link.as_mut() {
                    Some(l) => l.ping().await.map_err(|e| Fault::Lost(e.to_string()))?,
                    None => return Err(Fault::Lost("not connected".into())),
                }
                Report::Quiet
            }
        })
    }

    async fn after_reconnect(&mut self, f: &Followed, _: &EventSender) -> Result<Report, Fault> {
        match self.ask_status().await {
            Ok(s) => Ok(self.on_status(f, &s)),
            Err(e) => Err(Fault::Lost(e.to_string())),
        }
    }

    async fn control(&mut self, c: Control) -> Result<Answer, Fault> {
        let cmd = match c {
            Control::Pause => Cmd::Pause,
            Control::Resume => Cmd::Resume,
            Control::Stop => Cmd::Stop,
            Control::Printed => return Ok(Answer::Done(String::new())),
        };
        let data = self.request(cmd, json!({})).await.map_err(|e| Fault::Lost(e.to_string()))?;
        Ok(match (c, ack_of(&data).unwrap_or(u64::MAX)) {
            (Control::Stop, 0) => Answer::Done("stopped on the printer (Cmd 130)".into()),
            (Control::Stop, a) => Answer::Refused(format!("Cmd 130: Ack {a} ({})", print_ack_words(a))),
            (_, 0) if c == Control::Pause => Answer::Done("paused by the host (Cmd 129)".into()),
            (_, 0) => Answer::Done(format!("resumed (Cmd {})", cmd.code())),
            (_, ack) => {
                Answer::Refused(format!("Cmd {} refused: Ack {ack} ({})", cmd.code(), print_ack_words(ack)))
            }
        })
    }

    fn pause_reason(&mut self) -> String {
        match self.last_pi.as_ref().map_or(0, |pi| pi.error_status_reason) {
            0 => "the printer paused the print itself (it gave no reason)".to_string(),
            c => format!("{} (ErrorStatusReason {c})", protocol::cause_words(c)),
        }
    }

    async fn remove_ended(&mut self, events: &EventSender) -> Result<(), String> {
        self.clean_storage(None, events).await.map_err(|e| e.to_string())
    }

    async fn evidence(&mut self, print_id: &str, recorded: Option<u32>) -> Result<Evidence, DriverError> {
        let st = self.fresh_status().await?;
        let pi = &st.print_info;
        let name = pi.filename.rsplit('/').next().unwrap_or_default().to_string();
        let printing =
            pi.state().is_running() || matches!(pi.state(), PrintState::Paused | PrintState::Pausing);
        let ours = is_file_of(print_id, &name);
        if printing && ours {
            return Ok(Evidence::Holds(pi.current_layer.checked_sub(1)));
        }
        // A file it reports complete is a print that finished while the daemon was down.
        if ours && pi.state() == PrintState::Complete {
            self.total = pi.total_layer;
            return Ok(Evidence::Ended(Self::seen_of(&name, recorded.map_or(0, |k| k + 1), pi)));
        }
        Ok(Evidence::Nothing)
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
