//! A mock Prusa SL1 / SL1S behind PrusaLink's legacy API: checks the API key (`X-Api-Key`) or an
//! HTTP Digest answer, takes the multipart upload, opens the `.sl1` / `.sl1s` it stored (through
//! `slice::format`) and refuses one for another display, prints it layer by layer on its own
//! clock, and journals each layer like the other mocks. Faults on request: a printer error that
//! pauses the print (resin too low), a reboot (the print forgotten, the nonces too), a network
//! drop (connections refused for a while, the print going on).
//!
//! Each connection serves one request (no keep-alive), so a fault that takes the printer off the
//! network is seen by the very next request, as a real printer's lost Wi-Fi is.

use super::digest::{Algorithm, Answer, Challenge};
use crate::printer::faults::{fault_list, FaultListError};
use crate::printer::journal::{self, JournalEntry};
use crate::slice::format::{Format, JobReader};
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, Multipart, Path as UrlPath, Request, State};
use axum::http::{HeaderMap, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use hyper_util::rt::TokioIo;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_util::sync::CancellationToken;
use tower::ServiceExt;

/// Faults to inject; each fires once, after the layer (0-based index) it names finished.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PrusaLinkFaults {
    /// Off the network for a while (every connection refused); the print goes on.
    pub disconnect_at: Option<u32>,
    /// Reboot: off the network while it boots; the print, the selection and the nonces forgotten.
    pub reboot_at: Option<u32>,
    /// Pause the print by itself with an error (resin too low) until resumed.
    pub error_at: Option<u32>,
}

impl PrusaLinkFaults {
    /// Parse `disconnect-at=K,reboot-at=K,error-at=K`.
    pub fn parse(s: &str) -> Result<PrusaLinkFaults, FaultListError> {
        let mut f = PrusaLinkFaults::default();
        for item in fault_list(s) {
            let item = item?;
            let slot = match item.name {
                "disconnect-at" => &mut f.disconnect_at,
                "reboot-at" => &mut f.reboot_at,
                "error-at" => &mut f.error_at,
                _ => {
                    return Err(item.unknown("the prusalink dialect knows disconnect-at, reboot-at, error-at"))
                }
            };
            *slot = Some(item.layer()?);
        }
        Ok(f)
    }
}

/// How to run a mock PrusaLink printer.
#[derive(Clone, Debug)]
pub struct PrusaLinkMockOptions {
    /// TCP address of the HTTP server (port 0: any free port).
    pub listen: SocketAddr,
    /// The model it names itself (`SL1S`, `SL1`) in `/api/version`.
    pub model: String,
    /// Its display: a project for another is refused.
    pub resolution: (u32, u32),
    /// Firmware version reported.
    pub firmware: String,
    /// Where uploaded files are kept.
    pub storage: PathBuf,
    /// Multiplies every layer time (from the file's layer settings), the homing and the boot time.
    pub time_scale: f64,
    /// The API key it takes (`None`: none).
    pub api_key: Option<String>,
    /// The Digest user.
    pub user: String,
    /// The Digest password (`None`: Digest off).
    pub password: Option<String>,
    /// One JSON line per exposed layer is appended here.
    pub journal: Option<PathBuf>,
    /// One line per request (`METHOD /path STATUS`) is appended here.
    pub request_log: Option<PathBuf>,
    /// Faults.
    pub faults: PrusaLinkFaults,
}

impl PrusaLinkMockOptions {
    /// An SL1S on `listen`, keeping files in `storage`, time scale 0.001, no credentials.
    pub fn new(listen: SocketAddr, storage: impl Into<PathBuf>) -> PrusaLinkMockOptions {
        let [w, h] = crate::slice::format::sl1::prusa_panel(Format::Sl1s).unwrap_or([1620, 2560]);
        PrusaLinkMockOptions {
            listen,
            model: "SL1S".into(),
            resolution: (w, h),
            firmware: FIRMWARE.into(),
            storage: storage.into(),
            time_scale: 0.001,
            api_key: None,
            user: super::client::DEFAULT_USER.into(),
            password: None,
            journal: None,
            request_log: None,
            faults: PrusaLinkFaults::default(),
        }
    }
}

/// The firmware version the mock reports.
pub const FIRMWARE: &str = "1.8.1";
/// The realm of the mock's Digest challenge.
pub const REALM: &str = "Printer API";
/// Printer seconds of homing (tower and tilt) before the first layer.
pub const HOMING_S: f64 = 2.0;
/// Printer seconds a reboot takes (connections refused meanwhile).
pub const BOOT_S: f64 = 5.0;
/// Printer seconds off the network after `disconnect-at`.
pub const DISCONNECT_S: f64 = 10.0;
/// The error `error-at` pauses with: the SL1's own code, title and text for low resin.
pub const RESIN_LOW: (&str, &str, &str) = (
    "10108",
    "RESIN TOO LOW",
    "Measured resin volume is lower than required for this print. Refill the tank and resume the print.",
);

/// Why the mock could not start.
#[derive(Debug, thiserror::Error)]
pub enum PrusaLinkMockError {
    /// The address could not be bound.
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

/// A running mock PrusaLink printer; stops when dropped.
pub struct PrusaLinkMock {
    addr: SocketAddr,
    shared: Arc<Shared>,
    stop: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
}

struct Shared {
    m: Mutex<Machine>,
    journal: Mutex<Vec<JournalEntry>>,
    requests: Mutex<Vec<String>>,
}

struct Print {
    name: String,
    reader: Box<dyn JobReader>,
    layers: u32,
    /// Layers finished.
    done: u32,
    /// Layer `done` is exposing (else homing, or paused between layers).
    exposing: bool,
    phase_end: Instant,
    /// Pause asked: after the layer exposing.
    pausing: bool,
    /// Paused between layers.
    paused: bool,
    started: Instant,
    total_s: f64,
}

/// How the last print ended, as `/api/job` goes on showing it.
#[derive(Clone, Copy)]
struct Ended {
    completion: f64,
    current_layer: u32,
}

struct Machine {
    o: PrusaLinkMockOptions,
    files: BTreeMap<String, u64>,
    /// The selected project and its layer count.
    selected: Option<(String, u32)>,
    print: Option<Print>,
    ended: Option<Ended>,
    fault: Option<(String, String, String)>,
    /// Connections are refused until then (booting, or off the network).
    away_until: Option<Instant>,
    /// The nonces this boot handed out.
    nonces: Vec<String>,
    /// disconnect, reboot, error fired.
    fired: [bool; 3],
    journal_file: Option<std::fs::File>,
    request_log: Option<std::fs::File>,
}

impl PrusaLinkMock {
    /// Bind the address and start the printer.
    pub fn spawn(o: PrusaLinkMockOptions) -> Result<PrusaLinkMock, PrusaLinkMockError> {
        let bind = |source| PrusaLinkMockError::Bind { addr: o.listen, source };
        let tcp = std::net::TcpListener::bind(o.listen).map_err(bind)?;
        tcp.set_nonblocking(true).map_err(bind)?;
        let addr = tcp.local_addr().map_err(bind)?;
        std::fs::create_dir_all(&o.storage)
            .map_err(|source| PrusaLinkMockError::File { path: o.storage.clone(), source })?;
        let open = |p: &Option<PathBuf>| -> Result<Option<std::fs::File>, PrusaLinkMockError> {
            p.as_ref()
                .map(|p| {
                    std::fs::OpenOptions::new()
                        .create(true)
                        .append(true)
                        .open(p)
                        .map_err(|source| PrusaLinkMockError::File { path: p.clone(), source })
                })
                .transpose()
        };
        let (journal_file, request_log) = (open(&o.journal)?, open(&o.request_log)?);
        // Files kept from before: a printer's storage outlives its power cycles.
        let files = std::fs::read_dir(&o.storage)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let m = e.metadata().ok().filter(|m| m.is_file())?;
                let name = e.file_name().to_string_lossy().into_owned();
                (!name.starts_with('.')).then_some((name, m.len()))
            })
            .collect();
        let mut o = o;
        o.listen = addr;
        let shared = Arc::new(Shared {
            m: Mutex::new(Machine {
                o,
                files,
                selected: None,
                print: None,
                ended: None,
                fault: None,
                away_until: None,
                nonces: Vec::new(),
                fired: [false; 3],
                journal_file,
                request_log,
            }),
            journal: Mutex::new(Vec::new()),
            requests: Mutex::new(Vec::new()),
        });
        let stop = CancellationToken::new();
        let (s, st) = (shared.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("mock-prusalink".into())
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => return tracing::error!("mock prusalink: no runtime: {e}"),
                };
                rt.block_on(serve(s, st, tcp));
            })
            .map_err(|e| PrusaLinkMockError::Thread(e.to_string()))?;
        Ok(PrusaLinkMock { addr, shared, stop, thread: Some(thread) })
    }

    /// The HTTP server's address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The layers exposed so far.
    pub fn journal(&self) -> Vec<JournalEntry> {
        self.shared.journal.lock().map(|j| j.clone()).unwrap_or_default()
    }

    /// Every request answered so far (`METHOD /path STATUS`).
    pub fn requests(&self) -> Vec<String> {
        self.shared.requests.lock().map(|r| r.clone()).unwrap_or_default()
    }

    /// The files in its storage (name → size).
    pub fn files(&self) -> BTreeMap<String, u64> {
        self.shared.m.lock().map(|m| m.files.clone()).unwrap_or_default()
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

impl Drop for PrusaLinkMock {
    fn drop(&mut self) {
        self.stop();
    }
}

type St = Arc<Shared>;

async fn serve(s: St, stop: CancellationToken, tcp: std::net::TcpListener) {
    let tcp = match tokio::net::TcpListener::from_std(tcp) {
        Ok(t) => t,
        Err(e) => return tracing::error!("mock prusalink: {e}"),
    };
    tokio::spawn(clock(s.clone(), stop.clone()));
    let app = Router::new()
        .route("/api/version", get(version))
        .route("/api/printer", get(printer))
        .route("/api/printer/error", get(printer_error))
        .route("/api/job", get(job).post(job_command))
        .route("/api/files/local", get(list).post(upload))
        .route("/api/files/local/{name}", post(file_command).delete(delete))
        .layer(DefaultBodyLimit::max(1 << 30))
        .layer(axum::middleware::from_fn_with_state(s.clone(), guard))
        .with_state(s.clone());
    let mut http = hyper::server::conn::http1::Builder::new();
    http.keep_alive(false);
    loop {
        let stream = tokio::select! {
            _ = stop.cancelled() => return,
            r = tcp.accept() => match r { Ok((st, _)) => st, Err(_) => continue },
        };
        // Off the network: the connection is closed before a word.
        if s.m.lock().map(|m| m.away()).unwrap_or(true) {
            drop(stream);
            continue;
        }
        let app = app.clone();
        let service = hyper::service::service_fn(move |req: hyper::Request<hyper::body::Incoming>| {
            let app = app.clone();
            async move { app.oneshot(req.map(Body::new)).await }
        });
        let conn = http.serve_connection(TokioIo::new(stream), service);
        let stop = stop.clone();
        tokio::spawn(async move {
            tokio::select! {
                _ = conn => {}
                _ = stop.cancelled() => {}
            }
        });
    }
}

/// The print's clock: advance phases, journal layers, fire faults.
async fn clock(s: St, stop: CancellationToken) {
    let mut tick = tokio::time::interval(Duration::from_millis(2));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = tick.tick() => {}
        }
        match s.m.lock() {
            Ok(mut m) => m.tick(&s),
            Err(_) => return,
        }
    }
}

/// Authentication and the request log, around every route.
async fn guard(State(s): State<St>, req: Request, next: Next) -> Response {
    let (method, uri) = (req.method().clone(), req.uri().clone());
    let target = uri.path_and_query().map_or(uri.path().to_string(), |p| p.as_str().to_string());
    let refused = match s.m.lock() {
        Ok(mut m) => m.authenticate(&method, &target, req.headers()),
        Err(_) => return StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    };
    let resp = match refused {
        Some(r) => r,
        None => next.run(req).await,
    };
    let line = format!("{method} {} {}", uri.path(), resp.status().as_u16());
    if let Ok(mut m) = s.m.lock() {
        if let Some(f) = &mut m.request_log {
            let _ = writeln!(f, "{line}");
        }
    }
    if let Ok(mut r) = s.requests.lock() {
        r.push(line);
    }
    resp
}

/// An error answer as PrusaLink gives one: its title and text (JSON; the client asks for it).
fn refuse(status: StatusCode, title: &str, text: impl Into<String>) -> Response {
    (status, Json(json!({ "title": title, "text": text.into() }))).into_response()
}

async fn version(State(s): State<St>) -> Response {
    let Ok(m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    Json(json!({
        "api": "0.1",
        "server": "1.1.0",
        "text": format!("Prusa SLA {} {}", m.o.model, m.o.firmware),
        "hostname": format!("prusa-{}", m.o.model.to_ascii_lowercase()),
        "firmware": m.o.firmware,
    }))
    .into_response()
}

async fn printer(State(s): State<St>) -> Response {
    let Ok(m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    let state = m.state();
    let in_print = m.print.is_some();
    Json(json!({
        "temperature": { "tool0": { "actual": 40.1 }, "bed": { "actual": 45.0 }, "chamber": { "actual": 23.4 } },
        "sd": { "ready": false },
        "state": {
            "text": state,
            "flags": {
                "operational": !in_print,
                "paused": state == "Paused",
                "printing": state == "Printing",
                "pausing": state == "Pausing",
                "cancelling": false,
                "sdReady": false,
                "error": m.fault.is_some(),
                "ready": !in_print,
                "closedOrError": false,
                "busy": in_print,
            }
        },
        "telemetry": { "coverClosed": true, "tempAmbient": 23.4, "tempCpu": 46.9, "tempUvLed": 38.0 },
    }))
    .into_response()
}

async fn printer_error(State(s): State<St>) -> Response {
    let Ok(m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    match &m.fault {
        Some((code, title, text)) => {
            Json(json!({ "code": code, "title": title, "text": text })).into_response()
        }
        None => StatusCode::NO_CONTENT.into_response(),
    }
}

async fn job(State(s): State<St>) -> Response {
    let Ok(m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    Json(m.job()).into_response()
}

async fn list(State(s): State<St>) -> Response {
    let Ok(m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    let files: Vec<Value> = m
        .files
        .iter()
        .map(|(n, size)| {
            json!({ "name": n, "display": n, "path": format!("local/{n}"), "origin": "local",
                    "type": "machinecode", "typePath": ["machinecode", "gcode"], "size": size })
        })
        .collect();
    Json(json!({ "files": files, "free": 4u64 << 30, "total": 8u64 << 30 })).into_response()
}

async fn upload(State(s): State<St>, mut form: Multipart) -> Response {
    let (mut file, mut print) = (None, false);
    loop {
        match form.next_field().await {
            Ok(Some(f)) => {
                let name = f.name().unwrap_or("").to_string();
                if name == "file" {
                    let fname = f.file_name().unwrap_or("").to_string();
                    match f.bytes().await {
                        Ok(b) => file = Some((fname, b)),
                        Err(e) => return refuse(StatusCode::BAD_REQUEST, "UPLOAD FAILED", e.to_string()),
                    }
                } else {
                    let v = f.text().await.unwrap_or_default();
                    if name == "print" {
                        print = v.trim().eq_ignore_ascii_case("true");
                    }
                }
            }
            Ok(None) => break,
            Err(e) => return refuse(StatusCode::BAD_REQUEST, "UPLOAD FAILED", e.to_string()),
        }
    }
    let Some((name, data)) = file.filter(|(n, _)| !n.is_empty()) else {
        return refuse(StatusCode::BAD_REQUEST, "NO FILE", "The upload has no `file` part with a file name.");
    };
    let Ok(mut m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    m.store(&name, &data, print)
}

async fn file_command(
    State(s): State<St>,
    UrlPath(name): UrlPath<String>,
    body: Option<Json<Value>>,
) -> Response {
    let body = body.map(|Json(v)| v).unwrap_or(Value::Null);
    if body.get("command").and_then(Value::as_str) != Some("select") {
        return refuse(StatusCode::NOT_IMPLEMENTED, "NOT IMPLEMENTED", "Only the select command is.");
    }
    let print = body.get("print").and_then(Value::as_bool).unwrap_or(false);
    let Ok(mut m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    if !m.files.contains_key(&name) {
        return refuse(StatusCode::NOT_FOUND, "NOT FOUND", format!("{name} is not in local storage."));
    }
    if m.print.is_some() {
        return refuse(StatusCode::CONFLICT, "PRINTER IS PRINTING", "A print is under way.");
    }
    match m.select(&name, print) {
        Ok(()) => StatusCode::NO_CONTENT.into_response(),
        Err(r) => r,
    }
}

async fn delete(State(s): State<St>, UrlPath(name): UrlPath<String>) -> Response {
    let Ok(mut m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    if m.print.as_ref().is_some_and(|p| p.name == name) {
        return refuse(StatusCode::CONFLICT, "FILE IS PRINTING", format!("{name} is being printed."));
    }
    if m.files.remove(&name).is_none() {
        return refuse(StatusCode::NOT_FOUND, "NOT FOUND", format!("{name} is not in local storage."));
    }
    let _ = std::fs::remove_file(m.o.storage.join(&name));
    if m.selected.as_ref().is_some_and(|(n, _)| *n == name) {
        m.selected = None;
        m.ended = None;
    }
    StatusCode::NO_CONTENT.into_response()
}

async fn job_command(State(s): State<St>, body: Option<Json<Value>>) -> Response {
    let body = body.map(|Json(v)| v).unwrap_or(Value::Null);
    let Ok(mut m) = s.m.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
    match body.get("command").and_then(Value::as_str).unwrap_or("") {
        "start" => {
            let Some((name, _)) = m.selected.clone() else {
                return refuse(StatusCode::CONFLICT, "NO PROJECT", "No project is selected.");
            };
            if m.print.is_some() {
                return refuse(StatusCode::CONFLICT, "PRINTER IS PRINTING", "A print is under way.");
            }
            match m.select(&name, true) {
                Ok(()) => StatusCode::NO_CONTENT.into_response(),
                Err(r) => r,
            }
        }
        "pause" => {
            let action = body.get("action").and_then(Value::as_str).unwrap_or("toggle").to_string();
            let Some(p) = m.print.as_mut() else {
                return refuse(StatusCode::CONFLICT, "NOT PRINTING", "No print to pause or resume.");
            };
            let resume = match action.as_str() {
                "pause" => false,
                "resume" => true,
                _ => p.paused || p.pausing,
            };
            if resume {
                if p.pausing && !p.paused {
                    p.pausing = false;
                } else if p.paused {
                    p.paused = false;
                    p.pausing = false;
                    // The next layer begins now.
                    p.phase_end = Instant::now();
                }
                m.fault = None;
            } else if !p.paused {
                p.pausing = true;
            }
            StatusCode::NO_CONTENT.into_response()
        }
        "cancel" => {
            let Some(p) = m.print.take() else {
                return refuse(StatusCode::CONFLICT, "NOT PRINTING", "No print to cancel.");
            };
            let done = p.done;
            m.ended =
                Some(Ended { completion: 100.0 * done as f64 / p.layers.max(1) as f64, current_layer: done });
            m.fault = None;
            StatusCode::NO_CONTENT.into_response()
        }
        c => {
            refuse(StatusCode::NOT_IMPLEMENTED, "NOT IMPLEMENTED", format!("Command {c:?} is not supported."))
        }
    }
}

impl Machine {
    fn away(&self) -> bool {
        self.away_until.is_some_and(|t| Instant::now() < t)
    }

    fn scaled(&self, printer_s: f64) -> Duration {
        Duration::from_secs_f64((printer_s * self.o.time_scale).max(0.0))
    }

    fn challenge(&mut self, stale: bool) -> Challenge {
        let nonce = format!("{:016x}{:016x}", fastrand::u64(..), fastrand::u64(..));
        self.nonces.push(nonce.clone());
        // A few recent ones stay good: requests may overlap.
        if self.nonces.len() > 16 {
            self.nonces.remove(0);
        }
        Challenge {
            realm: REALM.into(),
            nonce,
            opaque: Some("lampshade-mock".into()),
            algorithm: Algorithm::Md5,
            qop_auth: true,
            stale,
        }
    }

    /// `None` when the request may pass; the refusal otherwise.
    fn authenticate(&mut self, method: &Method, target: &str, headers: &HeaderMap) -> Option<Response> {
        if self.o.api_key.is_none() && self.o.password.is_none() {
            return None;
        }
        let key = headers.get("x-api-key").and_then(|v| v.to_str().ok());
        if let (Some(want), Some(got)) = (&self.o.api_key, key) {
            if want == got {
                return None;
            }
        }
        let mut stale = false;
        if let Some(password) = self.o.password.clone() {
            let auth = headers.get(axum::http::header::AUTHORIZATION).and_then(|v| v.to_str().ok());
            if let Some(a) = auth.and_then(|a| Answer::parse(a).ok()) {
                let known = self.nonces.contains(&a.nonce);
                let fits = a.realm == REALM && a.uri == target && a.user == self.o.user;
                if known && fits && a.verifies(&password, method.as_str()) {
                    return None;
                }
                // A nonce from before a reboot, answered with the right password: ask again.
                stale = !known && fits && a.verifies(&password, method.as_str());
            }
        }
        let text = match key {
            Some(_) => "Invalid API key.",
            None => "Authorization required.",
        };
        let mut resp = refuse(StatusCode::UNAUTHORIZED, "UNAUTHORIZED", text);
        if self.o.password.is_some() {
            let c = self.challenge(stale);
            if let Ok(v) = c.header().parse() {
                resp.headers_mut().insert(axum::http::header::WWW_AUTHENTICATE, v);
            }
        }
        Some(resp)
    }

    fn state(&self) -> &'static str {
        match &self.print {
            None => "Operational",
            Some(p) if p.paused => "Paused",
            Some(p) if p.pausing => "Pausing",
            Some(_) => "Printing",
        }
    }

    fn job(&self) -> Value {
        let file = self.selected.as_ref().map(|(name, layers)| {
            json!({ "name": name, "path": format!("local/{name}"), "origin": "local",
                    "size": self.files.get(name).copied().unwrap_or(0), "layers": layers })
        });
        let progress = match (&self.print, &self.ended) {
            (Some(p), _) => {
                // 1-based: the layer exposing, or (homing, paused) the last one finished.
                let current = if p.exposing { p.done + 1 } else { p.done };
                let done = p.done;
                let elapsed = p.started.elapsed().as_secs_f64() / self.o.time_scale.max(1e-9);
                json!({
                    "completion": 100.0 * done as f64 / p.layers.max(1) as f64,
                    "printTime": elapsed.round(),
                    "printTimeLeft": (p.total_s - elapsed).max(0.0).round(),
                    "currentLayer": current,
                })
            }
            (None, Some(e)) => json!({
                "completion": e.completion, "printTime": null, "printTimeLeft": 0, "currentLayer": e.current_layer
            }),
            (None, None) => {
                json!({ "completion": null, "printTime": null, "printTimeLeft": null, "currentLayer": null })
            }
        };
        json!({ "job": { "file": file, "estimatedPrintTime": self.print.as_ref().map(|p| p.total_s.round()) },
                "progress": progress, "state": self.state() })
    }

    /// Keep an uploaded project: open it as the firmware would and refuse one it cannot print.
    fn store(&mut self, name: &str, data: &[u8], print: bool) -> Response {
        let ext = std::path::Path::new(name).extension().and_then(|e| e.to_str()).unwrap_or("");
        if !matches!(ext.to_ascii_lowercase().as_str(), "sl1" | "sl1s") {
            return refuse(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "UNSUPPORTED FILE",
                format!("{name}: not an .sl1 or .sl1s project."),
            );
        }
        if name.contains('/') || name.starts_with('.') {
            return refuse(StatusCode::BAD_REQUEST, "BAD FILE NAME", format!("{name:?}"));
        }
        if self.files.contains_key(name) {
            return refuse(
                StatusCode::CONFLICT,
                "FILE EXISTS",
                "Project with same name has been already uploaded.",
            );
        }
        let path = self.o.storage.join(name);
        let part = self.o.storage.join(format!(".{name}.part"));
        if let Err(e) = std::fs::write(&part, data) {
            return refuse(StatusCode::INTERNAL_SERVER_ERROR, "STORAGE FAILED", e.to_string());
        }
        if let Err(r) = self.check_project(&part) {
            let _ = std::fs::remove_file(&part);
            return r;
        }
        if let Err(e) = std::fs::rename(&part, &path) {
            return refuse(StatusCode::INTERNAL_SERVER_ERROR, "STORAGE FAILED", e.to_string());
        }
        self.files.insert(name.to_string(), data.len() as u64);
        if self.print.is_none() {
            if let Err(r) = self.select(name, print) {
                return r;
            }
        }
        (
            StatusCode::CREATED,
            Json(json!({ "done": true, "files": { "local": { "name": name, "origin": "local", "path": format!("local/{name}"),
                "refs": { "resource": format!("http://{}/api/files/local/{name}", self.o.listen) } } } })),
        )
            .into_response()
    }

    /// Open the project; its layer count, or the refusal.
    fn check_project(&self, path: &std::path::Path) -> Result<(Box<dyn JobReader>, u32), Response> {
        let r = crate::slice::format::open(path)
            .map_err(|e| refuse(StatusCode::CONFLICT, "PROJECT IS CORRUPTED", e.to_string()))?;
        let [w, h] = r.header().resolution_px;
        if (w, h) != self.o.resolution {
            return Err(refuse(
                StatusCode::CONFLICT,
                "WRONG PRINTER MODEL",
                format!(
                    "The project is for a {w}x{h} px display; this {} has {}x{} px.",
                    self.o.model, self.o.resolution.0, self.o.resolution.1
                ),
            ));
        }
        let layers = r.layer_count();
        Ok((r, layers))
    }

    /// Select `name` (and start it).
    fn select(&mut self, name: &str, print: bool) -> Result<(), Response> {
        let (mut reader, layers) = self.check_project(&self.o.storage.join(name))?;
        self.selected = Some((name.to_string(), layers));
        self.ended = None;
        if !print {
            return Ok(());
        }
        let total_s = HOMING_S
            + (0..layers).map(|i| reader.layer_settings(i).map_or(0.0, |l| l.seconds())).sum::<f64>();
        self.print = Some(Print {
            name: name.to_string(),
            reader,
            layers,
            done: 0,
            exposing: false,
            phase_end: Instant::now() + self.scaled(HOMING_S),
            pausing: false,
            paused: false,
            started: Instant::now(),
            total_s,
        });
        Ok(())
    }

    fn tick(&mut self, s: &Shared) {
        let Some(p) = &mut self.print else { return };
        if p.paused || Instant::now() < p.phase_end {
            return;
        }
        if p.exposing {
            // Layer `done` is exposed and the tilt done: journal it.
            let index = p.done;
            p.exposing = false;
            p.done += 1;
            if let Ok(layer) = p.reader.layer(index) {
                journal::record(
                    JournalEntry::of_layer(&p.name, &layer),
                    self.journal_file.as_mut(),
                    &s.journal,
                );
            }
            if p.done >= p.layers {
                let layers = p.layers;
                self.print = None;
                self.ended = Some(Ended { completion: 100.0, current_layer: layers });
                return;
            }
            if self.faults_after(index) {
                return;
            }
        }
        let Some(p) = &mut self.print else { return };
        if p.pausing {
            p.paused = true;
            p.pausing = false;
            return;
        }
        let d = p.reader.layer_settings(p.done).map_or(0.0, |l| l.seconds());
        p.exposing = true;
        p.phase_end = Instant::now() + Duration::from_secs_f64((d * self.o.time_scale).max(0.0));
    }

    /// Fire the faults due after layer `index`; true when the print does not go on now.
    fn faults_after(&mut self, index: u32) -> bool {
        let f = self.o.faults.clone();
        if f.disconnect_at == Some(index) && !self.fired[0] {
            self.fired[0] = true;
            self.away_until =
                Some(Instant::now() + self.scaled(DISCONNECT_S).max(Duration::from_millis(200)));
        }
        if f.reboot_at == Some(index) && !self.fired[1] {
            self.fired[1] = true;
            self.print = None;
            self.selected = None;
            self.ended = None;
            self.fault = None;
            self.nonces.clear();
            self.away_until = Some(Instant::now() + self.scaled(BOOT_S).max(Duration::from_millis(100)));
            return true;
        }
        if f.error_at == Some(index) && !self.fired[2] {
            self.fired[2] = true;
            if let Some(p) = &mut self.print {
                p.paused = true;
                p.pausing = false;
                let (c, t, x) = RESIN_LOW;
                self.fault = Some((c.into(), t.into(), x.into()));
                return true;
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_and_unknown_ones_are_named() {
        let f = PrusaLinkFaults::parse("disconnect-at=4, reboot-at=9,error-at=2").unwrap();
        assert_eq!(f, PrusaLinkFaults { disconnect_at: Some(4), reboot_at: Some(9), error_at: Some(2) });
        assert_eq!(PrusaLinkFaults::parse("").unwrap(), PrusaLinkFaults::default());
        assert!(PrusaLinkFaults::parse("chunk-lost=1").unwrap_err().to_string().contains("error-at"));
        assert!(PrusaLinkFaults::parse("reboot-at=x").is_err());
    }
}
