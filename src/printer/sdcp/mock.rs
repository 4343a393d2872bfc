//! A mock SDCP V3 printer: answers discovery on UDP, serves the WebSocket (`/websocket`) and the
//! chunked upload (`/uploadFile/upload`, MD5 and display checked) on one TCP port, prints the
//! uploaded `.goo` on its own clock pushing status on every change, and journals each layer like
//! the other mocks. Faults on request: a dropped WebSocket, a chunk lost or corrupted, a printer
//! error that pauses the print, a reboot. With [`Protocol::V1`] the same printer speaks SDCP V1
//! instead ([`v1`]): UDP on `listen`, the host's MQTT broker, downloads by Cmd 256.

mod v1;

use crate::printer::faults::{fault_list, FaultListError};

use super::protocol::{
    self, attributes_message, error_message, response_message, status_message, Attributes, Cmd,
    DiscoveryAnswer, DiscoveryData, PrintInfo, PrintState, Request, Status, UploadReply,
};
use super::Protocol;
use crate::printer::journal::{self, JournalEntry};
use crate::slice::format::JobReader;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, Multipart, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use md5::{Digest, Md5};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

/// Faults to inject; each fires once.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SdcpFaults {
    /// Drop every WebSocket (no closing handshake) after this layer finished; the print goes on.
    pub disconnect_at: Option<u32>,
    /// Reboot after this layer finished: sockets drop, the print and its state are forgotten.
    pub reboot_at: Option<u32>,
    /// Pause the print by itself with a cause (resin level low) after this layer finished.
    pub error_at: Option<u32>,
    /// The n-th chunk received (0-based) is lost: not stored, refused.
    pub chunk_lost: Option<u32>,
    /// The n-th chunk received (0-based) is stored with a byte flipped (the file's MD5 then fails).
    pub chunk_corrupt: Option<u32>,
    /// V1: the n-th download (0-based) arrives with a byte flipped (the printer's MD5 check fails).
    pub download_corrupt: Option<u32>,
}

impl SdcpFaults {
    /// Parse `disconnect-at=K,reboot-at=K,error-at=K,chunk-lost=N,chunk-corrupt=N,download-corrupt=N`.
    pub fn parse(s: &str) -> Result<SdcpFaults, FaultListError> {
        let mut f = SdcpFaults::default();
        for item in fault_list(s) {
            let item = item?;
            // The name first, so an unknown fault is named whatever its value.
            let slot = match item.name {
                "disconnect-at" => &mut f.disconnect_at,
                "reboot-at" => &mut f.reboot_at,
                "error-at" => &mut f.error_at,
                "chunk-lost" => &mut f.chunk_lost,
                "chunk-corrupt" => &mut f.chunk_corrupt,
                "download-corrupt" => &mut f.download_corrupt,
                _ => return Err(item.unknown(
                    "the sdcp dialects know disconnect-at, reboot-at, error-at, chunk-lost, chunk-corrupt (V3), download-corrupt (V1)",
                )),
            };
            *slot = Some(item.count()?);
        }
        Ok(f)
    }
}

/// How to run a mock SDCP printer.
#[derive(Clone, Debug)]
pub struct SdcpMockOptions {
    /// The version it speaks.
    pub protocol: Protocol,
    /// V3: TCP address of the WebSocket and upload server; V1: the UDP address it answers
    /// discovery and `M66666` on (port 0: any free port).
    pub listen: SocketAddr,
    /// UDP address discovery is answered on (`None`: no discovery).
    pub discovery: Option<SocketAddr>,
    /// The name the owner gave it.
    pub name: String,
    /// Model.
    pub machine_name: String,
    /// Display.
    pub resolution: (u32, u32),
    /// Its id.
    pub mainboard_id: String,
    /// Firmware version reported.
    pub firmware: String,
    /// Where uploaded files are kept.
    pub storage: PathBuf,
    /// Multiplies every layer time (from the layer definitions), the homing and the boot time.
    pub time_scale: f64,
    /// One JSON line per exposed layer is appended here.
    pub journal: Option<PathBuf>,
    /// One line per chunk received (`uuid offset len outcome`) is appended here.
    pub upload_log: Option<PathBuf>,
    /// Faults.
    pub faults: SdcpFaults,
}

impl SdcpMockOptions {
    /// A 12K Saturn-like printer on `listen`, keeping files in `storage`, time scale 0.001.
    pub fn new(listen: SocketAddr, storage: impl Into<PathBuf>) -> SdcpMockOptions {
        SdcpMockOptions {
            protocol: Protocol::V3,
            listen,
            discovery: None,
            name: "mock-sdcp".into(),
            machine_name: "Saturn 4 Ultra".into(),
            resolution: (11520, 5120),
            mainboard_id: MAINBOARD_ID.into(),
            firmware: FIRMWARE.into(),
            storage: storage.into(),
            time_scale: 0.001,
            journal: None,
            upload_log: None,
            faults: SdcpFaults::default(),
        }
    }
}

/// The mainboard id the mock reports unless told otherwise.
pub const MAINBOARD_ID: &str = "000000000001d354";
/// The firmware version the mock reports.
pub(crate) const FIRMWARE: &str = "V1.0.0";
/// Printer seconds of homing before the first layer.
pub const HOMING_S: f64 = 2.0;
/// Printer seconds a reboot takes (the server refuses meanwhile).
pub(crate) const BOOT_S: f64 = 5.0;
/// The cause (`ErrorStatusReason`) the `error-at` fault pauses with: resin level low.
pub(crate) const ERROR_CAUSE: u32 = 3;

/// One chunk as the mock received it.
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkRecord {
    /// The transfer.
    pub uuid: String,
    /// Its offset.
    pub offset: u64,
    /// Its length.
    pub len: usize,
    /// `ok`, `lost`, `corrupted`, `md5-failed`, `refused: …`.
    pub outcome: String,
}

/// Why the mock could not start.
#[derive(Debug, thiserror::Error)]
pub enum SdcpMockError {
    /// An address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file could not be opened.
    #[error("{path}: {source}")]
    File {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The server thread could not start.
    #[error("cannot start the mock printer: {0}")]
    Thread(String),
}

/// A running mock SDCP printer; stops when dropped.
pub struct SdcpMock {
    addr: SocketAddr,
    discovery: Option<SocketAddr>,
    shared: Arc<Shared>,
    stop: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// What the server tasks share.
struct Shared {
    m: Mutex<Machine>,
    push: broadcast::Sender<Push>,
    journal: Mutex<Vec<JournalEntry>>,
    chunks: Mutex<Vec<ChunkRecord>>,
}

#[derive(Clone, Debug)]
enum Push {
    Text(String),
    /// Drop every WebSocket.
    Kick,
}

struct Print {
    name: String,
    reader: Box<dyn JobReader>,
    layers: u32,
    /// `None` while homing.
    layer: Option<u32>,
    phase_end: Instant,
    /// Time left in the phase while paused.
    paused: Option<Duration>,
    task_id: String,
    started: Instant,
    total_s: f64,
}

struct Partial {
    name: String,
    total: u64,
    data: Vec<u8>,
}

struct Machine {
    o: SdcpMockOptions,
    files: BTreeMap<String, u64>,
    uploads: HashMap<String, Partial>,
    chunks_received: u32,
    print: Option<Print>,
    /// The print info as last shown (it keeps the last sub-state after a print ended).
    info: PrintInfo,
    transferring: bool,
    booting_until: Option<Instant>,
    /// disconnect, reboot, error, lost, corrupt, download-corrupt fired.
    fired: [bool; 6],
    /// V1: the download the printer makes (or made last).
    transfer: protocol::FileTransferInfo,
    /// V1: downloads begun.
    downloads: u32,
    journal_file: Option<std::fs::File>,
    upload_log: Option<std::fs::File>,
}

impl SdcpMock {
    /// Bind the addresses and start the printer.
    pub fn spawn(o: SdcpMockOptions) -> Result<SdcpMock, SdcpMockError> {
        let bind = |addr: SocketAddr| move |source| SdcpMockError::Bind { addr, source };
        let v1 = o.protocol == Protocol::V1;
        let tcp = if v1 {
            None
        } else {
            let t = std::net::TcpListener::bind(o.listen).map_err(bind(o.listen))?;
            t.set_nonblocking(true).map_err(bind(o.listen))?;
            Some(t)
        };
        let udp = match (v1, o.discovery) {
            // A V1 printer answers everything on its one UDP port.
            (true, _) => {
                let s = std::net::UdpSocket::bind(o.listen).map_err(bind(o.listen))?;
                s.set_nonblocking(true).map_err(bind(o.listen))?;
                Some(s)
            }
            (false, Some(d)) => {
                let s = std::net::UdpSocket::bind(d).map_err(bind(d))?;
                s.set_nonblocking(true).map_err(bind(d))?;
                Some(s)
            }
            (false, None) => None,
        };
        let discovery = udp.as_ref().and_then(|s| s.local_addr().ok());
        let addr = match &tcp {
            Some(t) => t.local_addr().map_err(bind(o.listen))?,
            None => discovery.unwrap_or(o.listen),
        };
        std::fs::create_dir_all(&o.storage)
            .map_err(|source| SdcpMockError::File { path: o.storage.clone(), source })?;
        let open = |p: &Option<PathBuf>| -> Result<Option<std::fs::File>, SdcpMockError> {
            p.as_ref()
                .map(|p| {
                    std::fs::OpenOptions::new()
                        .create(true)
                        .append(true)
                        .open(p)
                        .map_err(|source| SdcpMockError::File { path: p.clone(), source })
                })
                .transpose()
        };
        let (journal_file, upload_log) = (open(&o.journal)?, open(&o.upload_log)?);
        // Files kept from before (a printer's storage outlives its power cycles).
        let files: BTreeMap<String, u64> = std::fs::read_dir(&o.storage)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let m = e.metadata().ok().filter(|m| m.is_file())?;
                Some((e.file_name().to_string_lossy().into_owned(), m.len()))
            })
            .collect();
        let mut o = o;
        o.listen = addr;
        let (push, _) = broadcast::channel(4096);
        let shared = Arc::new(Shared {
            m: Mutex::new(Machine {
                o,
                files,
                uploads: HashMap::new(),
                chunks_received: 0,
                print: None,
                info: PrintInfo::default(),
                transferring: false,
                booting_until: None,
                fired: [false; 6],
                transfer: protocol::FileTransferInfo::default(),
                downloads: 0,
                journal_file,
                upload_log,
            }),
            push,
            journal: Mutex::new(Vec::new()),
            chunks: Mutex::new(Vec::new()),
        });
        let stop = CancellationToken::new();
        let (s, st) = (shared.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("mock-sdcp".into())
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => return tracing::error!("mock sdcp: no runtime: {e}"),
                };
                rt.block_on(serve(s, st, tcp, udp));
            })
            .map_err(|e| SdcpMockError::Thread(e.to_string()))?;
        Ok(SdcpMock { addr, discovery, shared, stop, thread: Some(thread) })
    }

    /// The WebSocket and upload server's address (V1: its UDP address).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Where discovery is answered.
    pub fn discovery_addr(&self) -> Option<SocketAddr> {
        self.discovery
    }

    /// The layers exposed so far.
    pub fn journal(&self) -> Vec<JournalEntry> {
        self.shared.journal.lock().map(|j| j.clone()).unwrap_or_default()
    }

    /// Every chunk received so far.
    pub fn chunks(&self) -> Vec<ChunkRecord> {
        self.shared.chunks.lock().map(|c| c.clone()).unwrap_or_default()
    }

    /// The files in its storage (name → size).
    pub fn files(&self) -> BTreeMap<String, u64> {
        self.shared.m.lock().map(|m| m.files.clone()).unwrap_or_default()
    }

    /// The current print's task id (a print restarted gets a new one).
    pub fn task_id(&self) -> Option<String> {
        self.shared.m.lock().ok().and_then(|m| m.print.as_ref().map(|p| p.task_id.clone()))
    }

    /// True while the server runs.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stop the server.
    pub fn stop(&mut self) {
        self.stop.cancel();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for SdcpMock {
    fn drop(&mut self) {
        self.stop();
    }
}

async fn serve(
    s: Arc<Shared>,
    stop: CancellationToken,
    tcp: Option<std::net::TcpListener>,
    udp: Option<std::net::UdpSocket>,
) {
    let Some(tcp) = tcp else {
        if let Some(udp) = udp {
            v1::serve(s, stop, udp).await;
        }
        return;
    };
    let tcp = match tokio::net::TcpListener::from_std(tcp) {
        Ok(t) => t,
        Err(e) => return tracing::error!("mock sdcp: {e}"),
    };
    if let Some(udp) = udp.and_then(|u| tokio::net::UdpSocket::from_std(u).ok()) {
        tokio::spawn(answer_discovery(s.clone(), udp, stop.clone()));
    }
    tokio::spawn(clock(s.clone(), stop.clone()));
    let app = Router::new()
        .route(protocol::WEBSOCKET_PATH, get(websocket))
        .route(protocol::UPLOAD_PATH, post(upload))
        .layer(DefaultBodyLimit::max(protocol::CHUNK * 4))
        .with_state((s, stop.clone()));
    let _ = axum::serve(tcp, app).with_graceful_shutdown(stop.cancelled_owned()).await;
}

async fn answer_discovery(s: Arc<Shared>, udp: tokio::net::UdpSocket, stop: CancellationToken) {
    let mut buf = [0u8; 512];
    loop {
        let (n, from) = tokio::select! {
            _ = stop.cancelled() => return,
            r = udp.recv_from(&mut buf) => match r { Ok(r) => r, Err(_) => continue },
        };
        if String::from_utf8_lossy(&buf[..n]).trim() != protocol::DISCOVERY_PROBE {
            continue;
        }
        let answer = {
            let Ok(m) = s.m.lock() else { return };
            if m.booting() {
                continue;
            }
            DiscoveryAnswer {
                id: m.o.mainboard_id.clone(),
                data: DiscoveryData {
                    name: m.o.name.clone(),
                    machine_name: m.o.machine_name.clone(),
                    brand_name: "ELEGOO".into(),
                    mainboard_ip: m.o.listen.ip().to_string(),
                    mainboard_id: m.o.mainboard_id.clone(),
                    protocol_version: "V3.0.0".into(),
                    firmware_version: m.o.firmware.clone(),
                },
            }
        };
        let _ = udp.send_to(serde_json::to_string(&answer).unwrap_or_default().as_bytes(), from).await;
    }
}

/// The print's clock: advance phases, journal layers, fire faults, push status.
async fn clock(s: Arc<Shared>, stop: CancellationToken) {
    let mut tick = tokio::time::interval(Duration::from_millis(2));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = tick.tick() => {}
        }
        let pushes = match s.m.lock() {
            Ok(mut m) => m.tick(&s),
            Err(_) => return,
        };
        for p in pushes {
            let _ = s.push.send(p);
        }
    }
}

type AppState = (Arc<Shared>, CancellationToken);

async fn websocket(State((s, stop)): State<AppState>, ws: WebSocketUpgrade) -> Response {
    if s.m.lock().map(|m| m.booting()).unwrap_or(true) {
        return (StatusCode::SERVICE_UNAVAILABLE, "booting").into_response();
    }
    ws.on_upgrade(move |sock| session(s, stop, sock))
}

async fn session(s: Arc<Shared>, stop: CancellationToken, mut sock: WebSocket) {
    let mut pushes = s.push.subscribe();
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            m = sock.recv() => {
                let text = match m {
                    Some(Ok(Message::Text(t))) => t.as_str().to_string(),
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    Some(Ok(_)) => continue,
                };
                let (replies, broadcasts) = if text.trim() == "ping" {
                    (vec!["pong".to_string()], Vec::new())
                } else {
                    match serde_json::from_str::<Request>(&text) {
                        Ok(req) => match s.m.lock() {
                            Ok(mut m) => m.request(&req),
                            Err(_) => return,
                        },
                        Err(_) => continue,
                    }
                };
                for r in replies {
                    if sock.send(Message::Text(r.into())).await.is_err() {
                        return;
                    }
                }
                for b in broadcasts {
                    let _ = s.push.send(b);
                }
            }
            p = pushes.recv() => match p {
                Ok(Push::Text(t)) => {
                    if sock.send(Message::Text(t.into())).await.is_err() {
                        return;
                    }
                }
                // Gone without a closing handshake, as when the printer's Wi-Fi drops.
                Ok(Push::Kick) => return,
                Err(broadcast::error::RecvError::Lagged(_)) => continue,
                Err(broadcast::error::RecvError::Closed) => return,
            },
        }
    }
}

async fn upload(State((s, _)): State<AppState>, mut form: Multipart) -> Response {
    let mut fields: HashMap<String, String> = HashMap::new();
    let mut file: Option<(String, Vec<u8>)> = None;
    loop {
        match form.next_field().await {
            Ok(Some(f)) => {
                let name = f.name().unwrap_or("").to_string();
                if name == "File" {
                    let fname = f.file_name().unwrap_or("").to_string();
                    match f.bytes().await {
                        Ok(b) => file = Some((fname, b.to_vec())),
                        Err(e) => return reply(UploadReply::failed(&[("File", json!(e.to_string()))])),
                    }
                } else {
                    fields.insert(name, f.text().await.unwrap_or_default());
                }
            }
            Ok(None) => break,
            Err(e) => {
                return reply(UploadReply::failed(&[
                    ("common_field", json!(-4)),
                    ("form", json!(e.to_string())),
                ]))
            }
        }
    }
    let (r, pushes) = match s.m.lock() {
        Ok(mut m) => m.chunk(&s, &fields, file),
        Err(_) => return StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    };
    for p in pushes {
        let _ = s.push.send(p);
    }
    reply(r)
}

fn reply(r: UploadReply) -> Response {
    Json(r).into_response()
}

fn text(v: Value) -> String {
    v.to_string()
}

impl Machine {
    fn version(&self) -> &'static str {
        match self.o.protocol {
            Protocol::V1 => "V1.0.0",
            Protocol::V3 => "V3.0.0",
        }
    }

    fn booting(&self) -> bool {
        self.booting_until.is_some_and(|t| Instant::now() < t)
    }

    fn scaled(&self, printer_s: f64) -> Duration {
        Duration::from_secs_f64((printer_s * self.o.time_scale).max(0.0))
    }

    fn attributes(&self) -> Attributes {
        Attributes {
            name: self.o.name.clone(),
            machine_name: self.o.machine_name.clone(),
            brand_name: "ELEGOO".into(),
            protocol_version: self.version().into(),
            firmware_version: self.o.firmware.clone(),
            resolution: format!("{}x{}", self.o.resolution.0, self.o.resolution.1),
            xyz_size: "218.88x122.88x220".into(),
            mainboard_ip: self.o.listen.ip().to_string(),
            mainboard_id: self.o.mainboard_id.clone(),
            capabilities: vec!["FILE_TRANSFER".into(), "PRINT_CONTROL".into()],
            support_file_type: vec!["GOO".into(), "CTB".into()],
            remaining_memory: 8 << 30,
        }
    }

    fn status(&self) -> Status {
        let mut info = self.info.clone();
        let mut current = Vec::new();
        if let Some(p) = &self.print {
            info.current_ticks =
                (p.started.elapsed().as_secs_f64() / self.o.time_scale.max(1e-9) * 1e3) as u64;
            info.total_ticks = (p.total_s * 1e3) as u64;
            current.push(protocol::machine::PRINTING);
        }
        if self.transferring {
            current.push(protocol::machine::FILE_TRANSFERRING);
        }
        if current.is_empty() {
            current.push(protocol::machine::IDLE);
        }
        Status {
            current_status: current,
            previous_status: 0,
            print_info: info,
            file_transfer_info: self.transfer.clone(),
        }
    }

    fn status_push(&self) -> Push {
        Push::Text(text(status_message(&self.o.mainboard_id, &self.status())))
    }

    fn set_state(&mut self, state: PrintState) -> Push {
        self.info.status = state.code();
        self.status_push()
    }

    /// Answer one request: (to this client, to every client).
    fn request(&mut self, req: &Request) -> (Vec<String>, Vec<Push>) {
        let d = &req.data;
        let id = self.o.mainboard_id.clone();
        // A request for another printer is not for us.
        if !d.mainboard_id.is_empty() && !d.mainboard_id.eq_ignore_ascii_case(&id) {
            return (Vec::new(), Vec::new());
        }
        let ack = |a: u32| json!({ "Ack": a });
        let respond = |data: Value| text(response_message(&id, d, data));
        match Cmd::from_code(d.cmd) {
            Some(Cmd::Status) => {
                let st = text(status_message(&id, &self.status()));
                (vec![respond(ack(0)), st], Vec::new())
            }
            Some(Cmd::Attributes) => {
                let a = text(attributes_message(&id, &self.attributes()));
                (vec![respond(ack(0)), a], Vec::new())
            }
            Some(Cmd::Start) => {
                let name = d.data.get("Filename").and_then(Value::as_str).unwrap_or("").to_string();
                let name = name.trim_start_matches("/local/").to_string();
                let (code, push) = self.start(&name);
                (vec![respond(ack(code))], push.into_iter().collect())
            }
            Some(Cmd::Pause) => match &mut self.print {
                Some(p) if p.paused.is_none() => {
                    p.paused = Some(p.phase_end.saturating_duration_since(Instant::now()));
                    let push = self.set_state(PrintState::Paused);
                    (vec![respond(ack(0))], vec![push])
                }
                _ => (vec![respond(ack(1))], Vec::new()),
            },
            Some(Cmd::Resume) => match &mut self.print {
                Some(p) if p.paused.is_some() => {
                    let left = p.paused.take().unwrap_or_default();
                    p.phase_end = Instant::now() + left;
                    let state = if p.layer.is_some() { PrintState::Exposing } else { PrintState::Homing };
                    self.info.error_status_reason = 0;
                    let push = self.set_state(state);
                    (vec![respond(ack(0))], vec![push])
                }
                _ => (vec![respond(ack(1))], Vec::new()),
            },
            Some(Cmd::Stop) => {
                if self.print.take().is_some() {
                    let push = self.set_state(PrintState::Stopped);
                    (vec![respond(ack(0))], vec![push])
                } else {
                    (vec![respond(ack(1))], Vec::new())
                }
            }
            Some(Cmd::CancelTransfer) => {
                let had = !self.uploads.is_empty();
                self.uploads.clear();
                self.transferring = false;
                (vec![respond(ack(if had { 0 } else { 1 }))], Vec::new())
            }
            Some(Cmd::List) => {
                let list: Vec<Value> = self
                    .files
                    .iter()
                    .map(|(n, size)| json!({ "name": format!("/local/{n}"), "usedSize": size, "totalSize": size, "storageType": 0, "type": 1 }))
                    .collect();
                (vec![respond(json!({ "Ack": 0, "FileList": list }))], Vec::new())
            }
            Some(Cmd::Delete) => {
                let mut failed = Vec::new();
                let names = d.data.get("FileList").and_then(Value::as_array).cloned().unwrap_or_default();
                for n in names.iter().filter_map(Value::as_str) {
                    let base = n.trim_start_matches("/local/").to_string();
                    let printing = self.print.as_ref().is_some_and(|p| p.name == base);
                    if printing || self.files.remove(&base).is_none() {
                        failed.push(n.to_string());
                    } else {
                        let _ = std::fs::remove_file(self.o.storage.join(&base));
                    }
                }
                let data = if failed.is_empty() {
                    json!({ "Ack": 0 })
                } else {
                    json!({ "Ack": 1, "ErrData": failed })
                };
                (vec![respond(data)], Vec::new())
            }
            // V1's commands: the V1 face answers them itself.
            None | Some(Cmd::Download | Cmd::Disconnect) => (vec![respond(ack(1))], Vec::new()),
        }
    }

    /// Cmd 128: the Ack and the status to push.
    fn start(&mut self, name: &str) -> (u32, Option<Push>) {
        if self.print.is_some() || self.transferring {
            return (1, None);
        }
        if !self.files.contains_key(name) {
            return (2, None);
        }
        let mut reader = match crate::slice::format::open(&self.o.storage.join(name)) {
            Ok(r) => r,
            Err(_) => return (4, None),
        };
        let h = reader.header();
        if (h.resolution_px[0], h.resolution_px[1]) != self.o.resolution {
            self.info.error_number = 3;
            return (5, None);
        }
        let layers = reader.layer_count();
        let total_s = HOMING_S
            + (0..layers).map(|i| reader.layer_settings(i).map_or(0.0, |l| l.seconds())).sum::<f64>();
        let task_id = format!("{:016x}{:016x}", fastrand::u64(..), fastrand::u64(..));
        self.info = PrintInfo {
            status: PrintState::Homing.code(),
            current_layer: 0,
            total_layer: layers,
            filename: name.to_string(),
            task_id: task_id.clone(),
            ..PrintInfo::default()
        };
        self.print = Some(Print {
            name: name.to_string(),
            reader,
            layers,
            layer: None,
            phase_end: Instant::now() + self.scaled(HOMING_S),
            paused: None,
            task_id,
            started: Instant::now(),
            total_s,
        });
        (0, Some(self.status_push()))
    }

    /// One upload chunk: the reply and the pushes.
    fn chunk(
        &mut self,
        s: &Shared,
        fields: &HashMap<String, String>,
        file: Option<(String, Vec<u8>)>,
    ) -> (UploadReply, Vec<Push>) {
        let get = |k: &str| fields.get(k).map(String::as_str).unwrap_or("");
        let uuid = get("Uuid").to_string();
        let offset: Option<u64> = get("Offset").trim().parse().ok();
        let total: Option<u64> = get("TotalSize").trim().parse().ok();
        let md5 = get("S-File-MD5").to_ascii_lowercase();
        let check = get("Check").trim() != "0";
        let index = self.chunks_received;
        self.chunks_received += 1;
        let (name, mut data) = file.unwrap_or_default();
        let len = data.len();
        let record = |m: &mut Machine, outcome: &str| {
            let r = ChunkRecord {
                uuid: uuid.clone(),
                offset: offset.unwrap_or(0),
                len,
                outcome: outcome.to_string(),
            };
            if let Some(f) = &mut m.upload_log {
                let _ = writeln!(f, "{} {} {} {}", r.uuid, r.offset, r.len, r.outcome);
            }
            if let Ok(mut c) = s.chunks.lock() {
                c.push(r);
            }
        };
        let (Some(offset), Some(total)) = (offset, total) else {
            record(self, "refused: no Offset or TotalSize");
            return (UploadReply::failed(&[("common_field", json!(-1))]), Vec::new());
        };
        if uuid.is_empty() || name.is_empty() || md5.len() != 32 {
            record(self, "refused: missing field");
            return (
                UploadReply::failed(&[
                    ("Uuid", json!("Cannot be empty")),
                    ("filename", json!("Cannot be empty")),
                ]),
                Vec::new(),
            );
        }
        if self.booting() || self.print.is_some() {
            record(self, "refused: busy");
            return (UploadReply::failed(&[("common_field", json!(-4))]), Vec::new());
        }
        if self.o.faults.chunk_lost == Some(index) && !self.fired[3] {
            self.fired[3] = true;
            record(self, "lost");
            return (UploadReply::failed(&[("common_field", json!(-4))]), Vec::new());
        }
        let have = self.uploads.get(&uuid).map_or(0, |p| p.data.len() as u64);
        if offset != have {
            record(self, "refused: offset not match");
            return (UploadReply::failed(&[("common_field", json!(-2))]), Vec::new());
        }
        let mut outcome = "ok";
        if self.o.faults.chunk_corrupt == Some(index) && !self.fired[4] && !data.is_empty() {
            self.fired[4] = true;
            let k = data.len() / 2;
            data[k] ^= 0x40;
            outcome = "corrupted";
        }
        self.transferring = true;
        let p = self.uploads.entry(uuid.clone()).or_insert_with(|| Partial {
            name: name.clone(),
            total,
            data: Vec::new(),
        });
        p.data.extend_from_slice(&data);
        if (p.data.len() as u64) < p.total {
            record(self, outcome);
            return (UploadReply::ok(), Vec::new());
        }
        let p = self.uploads.remove(&uuid).expect("just inserted");
        self.transferring = !self.uploads.is_empty();
        let got = Md5::digest(&p.data).iter().map(|b| format!("{b:02x}")).collect::<String>();
        if check && got != md5 {
            record(self, if outcome == "corrupted" { "corrupted md5-failed" } else { "md5-failed" });
            let push = Push::Text(text(error_message(&self.o.mainboard_id, 1)));
            return (UploadReply::failed(&[("S-File-MD5", json!("File MD5 check failed"))]), vec![push]);
        }
        match self.store(&p.name, &p.data) {
            Ok(()) => {
                self.files.insert(p.name.clone(), p.total);
                record(self, outcome);
                (UploadReply::ok(), Vec::new())
            }
            Err((what, message)) => {
                record(self, what);
                let push = (what == "refused: format")
                    .then(|| Push::Text(text(error_message(&self.o.mainboard_id, 2))));
                let mut reasons = vec![("File", json!(message))];
                if what == "refused: write" {
                    reasons.insert(0, ("common_field", json!(-3)));
                }
                (UploadReply::failed(&reasons), push.into_iter().collect())
            }
        }
    }

    /// Keep `data` as `name` if it is a job for this printer's display: what was refused and why.
    fn store(&mut self, name: &str, data: &[u8]) -> Result<(), (&'static str, String)> {
        // The printer parses what it stored: write it aside, open it, and keep it only if it prints.
        let path = self.o.storage.join(name);
        let part = self.o.storage.join(format!(".{name}.part"));
        let stored = std::fs::write(&part, data);
        let opened = stored.as_ref().ok().map(|_| crate::slice::format::open(&part));
        let refusal = match &opened {
            Some(Ok(r))
                if (r.header().resolution_px[0], r.header().resolution_px[1]) != self.o.resolution =>
            {
                let [w, h] = r.header().resolution_px;
                Some((
                    "refused: resolution",
                    format!(
                        "Resolution mismatch: the file is {w}x{h}, the printer {}x{}",
                        self.o.resolution.0, self.o.resolution.1
                    ),
                ))
            }
            Some(Err(e)) => Some(("refused: format", format!("Unknown format: {e}"))),
            _ => None,
        };
        drop(opened);
        if let Some(r) = refusal {
            let _ = std::fs::remove_file(&part);
            return Err(r);
        }
        stored.and_then(|_| std::fs::rename(&part, &path)).map_err(|e| ("refused: write", e.to_string()))
    }

    fn tick(&mut self, s: &Shared) -> Vec<Push> {
        let mut pushes = Vec::new();
        let Some(p) = &self.print else { return pushes };
        if p.paused.is_some() || Instant::now() < p.phase_end {
            return pushes;
        }
        let (finished, layers) = (p.layer, p.layers);
        if let Some(index) = finished {
            self.expose(s, index);
        }
        let next = finished.map_or(0, |i| i + 1);
        if next >= layers {
            self.print = None;
            self.info.current_layer = layers;
            pushes.push(self.set_state(PrintState::Complete));
            return pushes;
        }
        let d = match self.print.as_mut().map(|p| p.reader.layer_settings(next)) {
            Some(Ok(l)) => l.seconds(),
            _ => 0.0,
        };
        let end = Instant::now() + self.scaled(d);
        if let Some(p) = &mut self.print {
            p.layer = Some(next);
            p.phase_end = end;
        }
        self.info.current_layer = next;
        pushes.push(self.set_state(PrintState::Exposing));
        if let Some(index) = finished {
            self.faults_after(index, &mut pushes);
        }
        pushes
    }

    /// Layer `index` is exposed and lifted: journal it.
    fn expose(&mut self, s: &Shared, index: u32) {
        let Some(p) = &mut self.print else { return };
        let Ok(layer) = p.reader.layer(index) else { return };
        let e = JournalEntry::of_layer(&p.name, &layer);
        journal::record(e, self.journal_file.as_mut(), &s.journal);
    }

    fn faults_after(&mut self, index: u32, pushes: &mut Vec<Push>) {
        let f = self.o.faults.clone();
        if f.disconnect_at == Some(index) && !self.fired[0] {
            self.fired[0] = true;
            pushes.push(Push::Kick);
        }
        if f.reboot_at == Some(index) && !self.fired[1] {
            self.fired[1] = true;
            // A reboot forgets the print and its state; the server is away while it boots.
            self.print = None;
            self.uploads.clear();
            self.transferring = false;
            self.transfer = protocol::FileTransferInfo::default();
            self.info = PrintInfo::default();
            self.booting_until = Some(Instant::now() + self.scaled(BOOT_S).max(Duration::from_millis(50)));
            pushes.clear();
            pushes.push(Push::Kick);
        }
        if f.error_at == Some(index) && !self.fired[2] {
            self.fired[2] = true;
            if let Some(p) = &mut self.print {
                p.paused = Some(p.phase_end.saturating_duration_since(Instant::now()));
                self.info.error_status_reason = ERROR_CAUSE;
                pushes.push(self.set_state(PrintState::Paused));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_and_unknown_ones_are_named() {
        let f = SdcpFaults::parse("disconnect-at=4, reboot-at=9,error-at=2,chunk-lost=0,chunk-corrupt=1")
            .unwrap();
        assert_eq!(
            f,
            SdcpFaults {
                disconnect_at: Some(4),
                reboot_at: Some(9),
                error_at: Some(2),
                chunk_lost: Some(0),
                chunk_corrupt: Some(1),
                download_corrupt: None,
            }
        );
        assert_eq!(SdcpFaults::parse("").unwrap(), SdcpFaults::default());
        assert!(SdcpFaults::parse("bit-error=0.1").unwrap_err().to_string().contains("chunk-corrupt"));
        assert!(SdcpFaults::parse("reboot-at=x").is_err());
    }
}
