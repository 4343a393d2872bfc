//! The PrusaLink client: the legacy, OctoPrint-compatible HTTP API a Prusa SL1 / SL1S serves
//! (`Prusa-Link-Web spec/openapi-legacy.yaml`). Upload to `POST /api/files/local` (multipart),
//! start by `POST /api/files/local/<name>` (`select` + `print`), follow `GET /api/job` and
//! `GET /api/printer`, pause / resume / cancel by `POST /api/job`, the printer's error in its own
//! words from `GET /api/printer/error`. Authenticated by the `X-Api-Key` header or by HTTP Digest
//! (RFC 7616) with the printer's user and password, whichever the printer is set to.

use super::digest::Challenge;
use serde::Deserialize;
use serde_json::{json, Value};
use std::path::Path;
use std::sync::Mutex;
use std::time::Duration;

/// The port PrusaLink serves on when an address names none.
pub const HTTP_PORT: u16 = 80;
/// The user PrusaLink is set up with unless its owner changed it.
pub const DEFAULT_USER: &str = "maker";
/// Where job files go.
pub const UPLOAD_PATH: &str = "/api/files/local";

/// How the printer wants requests authenticated.
#[derive(Clone, PartialEq, Eq)]
pub enum Auth {
    /// The `X-Api-Key` header (the SL1's API key, shown on its display and web page).
    ApiKey(String),
    /// HTTP Digest with the printer's user (default `maker`) and password.
    Digest {
        /// The user.
        user: String,
        /// The password.
        password: String,
    },
    /// None (a printer with authentication switched off).
    None,
}

impl std::fmt::Debug for Auth {
    /// The kind only: secrets stay out of logs.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Auth::ApiKey(_) => f.write_str("ApiKey(…)"),
            Auth::Digest { user, .. } => write!(f, "Digest({user})"),
            Auth::None => f.write_str("None"),
        }
    }
}

impl Auth {
    /// The API key kept in `path` (its first line), or the password kept there for `user`.
    pub fn from_file(path: &Path, digest_user: Option<&str>) -> Result<Auth, ClientError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ClientError::Setup(format!("{}: {e}", path.display())))?;
        let secret = text.lines().next().unwrap_or("").trim().to_string();
        if secret.is_empty() {
            return Err(ClientError::Setup(format!(
                "{}: empty (the first line is the secret)",
                path.display()
            )));
        }
        Ok(match digest_user {
            Some(u) => Auth::Digest { user: u.to_string(), password: secret },
            None => Auth::ApiKey(secret),
        })
    }

    fn words(&self) -> String {
        match self {
            Auth::ApiKey(_) => "the API key (X-Api-Key)".into(),
            Auth::Digest { user, .. } => format!("user {user:?} and its password (HTTP Digest)"),
            Auth::None => "no credentials".into(),
        }
    }
}

/// Why a request failed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ClientError {
    /// The printer could not be reached (or did not answer in time).
    #[error("{0}")]
    Connect(String),
    /// The printer refused the credentials.
    #[error("{0}")]
    Unauthorized(String),
    /// The printer answered with an error status; its words.
    #[error("{what}: HTTP {status}: {message}")]
    Refused {
        /// The request.
        what: String,
        /// The status code.
        status: u16,
        /// The printer's message (its error title and text, or its plain-text body).
        message: String,
    },
    /// The answer was not what the API says.
    #[error("{0}")]
    Protocol(String),
    /// The client cannot be set up (credentials file, job file).
    #[error("{0}")]
    Setup(String),
}

/// What `GET /api/version` says.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(default)]
pub struct Version {
    /// API version.
    pub api: String,
    /// PrusaLink's version.
    pub server: String,
    /// The printer and firmware in words (`Prusa SLA SL1 1.0.5`).
    pub text: String,
    /// The printer's host name.
    pub hostname: String,
    /// Firmware version.
    pub firmware: String,
}

impl Version {
    /// The Prusa model the printer names itself (`SL1S` before `SL1`: the one contains the other).
    pub fn model(&self) -> Option<crate::slice::format::Format> {
        let t = format!("{} {}", self.text, self.hostname).to_ascii_uppercase();
        if t.contains("SL1S") {
            Some(crate::slice::format::Format::Sl1s)
        } else if t.contains("SL1") {
            Some(crate::slice::format::Format::Sl1)
        } else {
            None
        }
    }
}

/// The printer's state, as the legacy API names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    /// Idle, ready for a job.
    Operational,
    /// Printing.
    Printing,
    /// Going to pause (after the layer exposing).
    Pausing,
    /// Paused.
    Paused,
    /// Going to stop.
    Cancelling,
    /// In an error (its words in `GET /api/printer/error`).
    Error,
    /// Not connected to its own hardware.
    Offline,
    /// Busy with something that is not a print (calibration, a wizard).
    Busy,
    /// A state this client does not know.
    Other,
}

impl State {
    /// The state named `s`.
    pub fn parse(s: &str) -> State {
        match s.trim().to_ascii_lowercase().as_str() {
            "operational" | "ready" | "idle" | "finished" | "stopped" => State::Operational,
            "printing" => State::Printing,
            "pausing" => State::Pausing,
            "paused" => State::Paused,
            "cancelling" => State::Cancelling,
            "error" => State::Error,
            "offline" => State::Offline,
            "busy" => State::Busy,
            _ => State::Other,
        }
    }

    /// The name the API uses.
    pub fn as_str(self) -> &'static str {
        match self {
            State::Operational => "Operational",
            State::Printing => "Printing",
            State::Pausing => "Pausing",
            State::Paused => "Paused",
            State::Cancelling => "Cancelling",
            State::Error => "Error",
            State::Offline => "Offline",
            State::Busy => "Busy",
            State::Other => "Other",
        }
    }

    /// A print is under way (printing, or paused in it).
    pub fn in_print(self) -> bool {
        matches!(self, State::Printing | State::Pausing | State::Paused | State::Cancelling)
    }
}

/// The printer's error, in its own words (`GET /api/printer/error`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(default)]
pub struct PrinterFault {
    /// Prusa error code (`10108`).
    pub code: String,
    /// Its title (`RESIN TOO LOW`).
    pub title: String,
    /// What it says to do.
    pub text: String,
}

impl PrinterFault {
    /// `TITLE: text (Prusa error CODE)`.
    pub fn words(&self) -> String {
        let mut w = match (self.title.is_empty(), self.text.is_empty()) {
            (false, false) => format!("{}: {}", self.title, self.text),
            (false, true) => self.title.clone(),
            (true, false) => self.text.clone(),
            (true, true) => "the printer reports an error without words".into(),
        };
        if !self.code.is_empty() {
            w.push_str(&format!(" (Prusa error {})", self.code));
        }
        w
    }
}

/// What the printer says about its job and state, from `GET /api/job` and `GET /api/printer`.
#[derive(Clone, Debug, PartialEq)]
pub struct Status {
    /// The state.
    pub state: State,
    /// The job's file (its name without path), when one is selected.
    pub file: Option<String>,
    /// Layers in the job's file, when the printer tells them.
    pub total_layers: Option<u32>,
    /// The layer being printed (1-based), when printing.
    pub current_layer: Option<u32>,
    /// Percent done.
    pub completion: Option<f64>,
    /// Seconds spent printing.
    pub print_time_s: Option<f64>,
    /// Seconds left, as the printer estimates.
    pub time_left_s: Option<f64>,
    /// The printer flags an error (`state.flags.error`).
    pub error_flag: bool,
    /// The error in its words, when it flags one.
    pub fault: Option<PrinterFault>,
}

impl Status {
    /// Layers finished as the printer tells it: the one in progress is not; a print the printer
    /// says is at 100 % has all of them.
    pub fn layers_done(&self) -> Option<u32> {
        if self.completion.is_some_and(|c| c >= 100.0) {
            if let Some(t) = self.total_layers {
                return Some(t);
            }
        }
        self.current_layer.map(|k| k.saturating_sub(1))
    }

    /// The printer stopped the print by itself on an error (paused in it, or in its Error state
    /// with the job): its words.
    pub fn printer_error(&self) -> Option<String> {
        let errored = self.error_flag || self.state == State::Error;
        errored.then(|| {
            self.fault.as_ref().map_or_else(
                || format!("the printer is in its {} state and gives no words", self.state.as_str()),
                PrinterFault::words,
            )
        })
    }
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JobAnswer {
    job: Option<JobPart>,
    progress: Option<ProgressPart>,
    state: Option<String>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JobPart {
    file: Option<JobFilePart>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct JobFilePart {
    name: Option<String>,
    path: Option<String>,
    layers: Option<u32>,
}

#[derive(Deserialize, Default)]
#[serde(default, rename_all = "camelCase")]
struct ProgressPart {
    completion: Option<f64>,
    print_time: Option<f64>,
    print_time_left: Option<f64>,
    current_layer: Option<u32>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct PrinterAnswer {
    state: Option<PrinterStatePart>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct PrinterStatePart {
    text: Option<String>,
    flags: Option<Flags>,
}

#[derive(Deserialize, Default)]
#[serde(default)]
struct Flags {
    error: bool,
    paused: bool,
    printing: bool,
}

/// A PrusaLink printer at one address.
pub struct Client {
    http: reqwest::Client,
    base: String,
    auth: Auth,
    /// The last Digest challenge and how often its nonce was used.
    challenge: Mutex<Option<(Challenge, u32)>>,
}

/// `host`, `host:port` or `http://host[:port]` → `http://host:port` (port 80 when left out).
pub fn base_url(address: &str) -> String {
    let a = address.trim().trim_end_matches('/');
    let a = a.strip_prefix("http://").unwrap_or(a);
    if a.parse::<std::net::SocketAddr>().is_ok() {
        return format!("http://{a}");
    }
    if let Ok(ip) = a.parse::<std::net::IpAddr>() {
        return format!("http://{}", std::net::SocketAddr::new(ip, HTTP_PORT));
    }
    match a.rsplit_once(':') {
        Some((_, p)) if p.parse::<u16>().is_ok() => format!("http://{a}"),
        _ => format!("http://{a}:{HTTP_PORT}"),
    }
}

/// Percent-encode a file name for a path segment.
fn segment(name: &str) -> String {
    name.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            b => format!("%{b:02X}"),
        })
        .collect()
}

impl Client {
    /// A client for the printer at `address`, each request given `timeout` (an upload its own).
    pub fn new(address: &str, auth: Auth, timeout: Duration) -> Result<Client, ClientError> {
        let http = reqwest::Client::builder()
            .connect_timeout(timeout)
            .timeout(timeout)
            .build()
            .map_err(|e| ClientError::Setup(format!("HTTP client: {e}")))?;
        Ok(Client { http, base: base_url(address), auth, challenge: Mutex::new(None) })
    }

    /// `http://host:port`.
    pub fn base(&self) -> &str {
        &self.base
    }

    fn digest_header(&self, method: &str, uri: &str) -> Option<String> {
        let Auth::Digest { user, password } = &self.auth else { return None };
        let mut slot = self.challenge.lock().ok()?;
        let (c, nc) = slot.as_mut()?;
        *nc += 1;
        let cnonce = format!("{:016x}", fastrand::u64(..));
        Some(c.authorize(user, password, method, uri, *nc, &cnonce))
    }

    /// Send the request `build` makes (once more after a Digest challenge, made afresh).
    async fn send(
        &self,
        what: &str,
        method: reqwest::Method,
        uri: &str,
        build: impl Fn(reqwest::RequestBuilder) -> Result<reqwest::RequestBuilder, ClientError>,
    ) -> Result<reqwest::Response, ClientError> {
        let url = format!("{}{uri}", self.base);
        for attempt in 0..2 {
            let mut rb =
                self.http.request(method.clone(), &url).header(reqwest::header::ACCEPT, "application/json");
            match &self.auth {
                Auth::ApiKey(k) => rb = rb.header("X-Api-Key", k),
                Auth::Digest { .. } => {
                    if let Some(h) = self.digest_header(method.as_str(), uri) {
                        rb = rb.header(reqwest::header::AUTHORIZATION, h);
                    }
                }
                Auth::None => {}
            }
            let resp = build(rb)?.send().await.map_err(|e| {
                ClientError::Connect(format!("{what}: {} does not answer: {}", self.base, error_chain(&e)))
            })?;
            if resp.status() != reqwest::StatusCode::UNAUTHORIZED {
                return Ok(resp);
            }
            let challenge = resp
                .headers()
                .get_all(reqwest::header::WWW_AUTHENTICATE)
                .iter()
                .filter_map(|v| v.to_str().ok())
                .find_map(|v| Challenge::parse(v).ok());
            let message = refusal_words(resp).await;
            let stale = challenge.as_ref().is_some_and(|c| c.stale);
            let had = self.challenge.lock().map(|c| c.is_some()).unwrap_or(false);
            if let (Auth::Digest { .. }, Some(c)) = (&self.auth, challenge) {
                // The first 401 is the challenge itself, a stale one a nonce the printer forgot
                // (it restarted): answer it once; a second refusal is the credentials.
                if attempt == 0 && (stale || !had) {
                    if let Ok(mut slot) = self.challenge.lock() {
                        *slot = Some((c, 0));
                    }
                    continue;
                }
            }
            return Err(ClientError::Unauthorized(format!(
                "{what}: the printer at {} refused {} (HTTP 401{}); check the printer's PrusaLink settings and the configured {}",
                self.base,
                self.auth.words(),
                if message.is_empty() { String::new() } else { format!(": {message}") },
                match self.auth {
                    Auth::ApiKey(_) => "api_key_file",
                    Auth::Digest { .. } => "user and password_file",
                    Auth::None => "api_key_file or password_file",
                }
            )));
        }
        Err(ClientError::Unauthorized(format!(
            "{what}: the printer at {} keeps asking for credentials",
            self.base
        )))
    }

    /// The answer, or its status and the printer's words as the error.
    async fn ok(&self, what: &str, resp: reqwest::Response) -> Result<reqwest::Response, ClientError> {
        let status = resp.status();
        if status.is_success() {
            return Ok(resp);
        }
        let message = refusal_words(resp).await;
        Err(ClientError::Refused { what: what.to_string(), status: status.as_u16(), message })
    }

    async fn get_json(&self, uri: &str) -> Result<Option<Value>, ClientError> {
        let what = format!("GET {uri}");
        let resp = self.send(&what, reqwest::Method::GET, uri, Ok).await?;
        let resp = self.ok(&what, resp).await?;
        if resp.status() == reqwest::StatusCode::NO_CONTENT {
            return Ok(None);
        }
        let text = resp.text().await.map_err(|e| ClientError::Connect(format!("{what}: {e}")))?;
        if text.trim().is_empty() {
            return Ok(None);
        }
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| ClientError::Protocol(format!("{what}: not JSON ({e}): {}", clip(&text))))
    }

    /// `GET /api/version`: what the printer is (also the first authenticated request).
    pub async fn version(&self) -> Result<Version, ClientError> {
        let v = self.get_json("/api/version").await?.unwrap_or(Value::Null);
        serde_json::from_value(v).map_err(|e| ClientError::Protocol(format!("GET /api/version: {e}")))
    }

    /// `GET /api/printer/error`: the printer's error in its words (`None`: it has none).
    pub async fn fault(&self) -> Result<Option<PrinterFault>, ClientError> {
        match self.get_json("/api/printer/error").await {
            Ok(Some(v)) => {
                let f: PrinterFault = serde_json::from_value(v).unwrap_or_default();
                Ok((!f.title.is_empty() || !f.text.is_empty() || !f.code.is_empty()).then_some(f))
            }
            Ok(None) => Ok(None),
            Err(ClientError::Refused { status: 404, .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// `GET /api/printer` and `GET /api/job` (and the error's words when it flags one).
    pub async fn status(&self) -> Result<Status, ClientError> {
        // The printer's state first: a print that ends between the two requests then reads as still
        // printing with its job at 100 % (judged at the next poll), never as idle at the job's last
        // progress, which would look like a print stopped short.
        let printer: PrinterAnswer = match self.get_json("/api/printer").await? {
            Some(v) => serde_json::from_value(v)
                .map_err(|e| ClientError::Protocol(format!("GET /api/printer: {e}")))?,
            None => PrinterAnswer::default(),
        };
        let job: JobAnswer = match self.get_json("/api/job").await? {
            Some(v) => {
                serde_json::from_value(v).map_err(|e| ClientError::Protocol(format!("GET /api/job: {e}")))?
            }
            None => JobAnswer::default(),
        };
        let ps = printer.state.unwrap_or_default();
        let flags = ps.flags.unwrap_or_default();
        // The printer's own state first; the job's when it gives none.
        let mut state = State::parse(ps.text.as_deref().or(job.state.as_deref()).unwrap_or(""));
        if state == State::Other {
            state = match (flags.paused, flags.printing) {
                (true, _) => State::Paused,
                (false, true) => State::Printing,
                _ => State::parse(job.state.as_deref().unwrap_or("")),
            };
        }
        let file = job.job.and_then(|j| j.file);
        let name = file.as_ref().and_then(|f| {
            f.name.clone().or_else(|| f.path.as_ref().map(|p| p.rsplit('/').next().unwrap_or(p).to_string()))
        });
        let progress = job.progress.unwrap_or_default();
        let mut s = Status {
            state,
            file: name.filter(|n| !n.is_empty()),
            total_layers: file.as_ref().and_then(|f| f.layers),
            current_layer: progress.current_layer,
            completion: progress.completion,
            print_time_s: progress.print_time,
            time_left_s: progress.print_time_left,
            error_flag: flags.error,
            fault: None,
        };
        if s.error_flag || s.state == State::Error {
            s.fault = self.fault().await?;
        }
        Ok(s)
    }

    /// `GET /api/files/local`: the names of the files in the printer's local storage.
    pub async fn files(&self) -> Result<Vec<String>, ClientError> {
        let v = self.get_json(UPLOAD_PATH).await?.unwrap_or(Value::Null);
        let mut names = Vec::new();
        fn walk(v: &Value, out: &mut Vec<String>) {
            for f in v.as_array().into_iter().flatten() {
                if f.get("type").and_then(Value::as_str) == Some("folder") {
                    walk(f.get("children").unwrap_or(&Value::Null), out);
                } else if let Some(n) = f.get("name").and_then(Value::as_str) {
                    out.push(n.to_string());
                }
            }
        }
        walk(v.get("files").unwrap_or(&Value::Null), &mut names);
        Ok(names)
    }

    /// `DELETE /api/files/local/<name>` (a file that is not there counts as deleted).
    pub async fn delete(&self, name: &str) -> Result<(), ClientError> {
        let uri = format!("{UPLOAD_PATH}/{}", segment(name));
        let what = format!("DELETE {uri}");
        let resp = self.send(&what, reqwest::Method::DELETE, &uri, Ok).await?;
        if resp.status() == reqwest::StatusCode::NOT_FOUND {
            return Ok(());
        }
        self.ok(&what, resp).await.map(drop)
    }

    /// Upload the job file at `path` as `name` (`POST /api/files/local`, multipart), selected but
    /// not started; `timeout` bounds the whole transfer.
    pub async fn upload(&self, path: &Path, name: &str, timeout: Duration) -> Result<u64, ClientError> {
        let what = format!("POST {UPLOAD_PATH} ({name})");
        if matches!(self.auth, Auth::Digest { .. })
            && self.challenge.lock().map(|c| c.is_none()).unwrap_or(true)
        {
            // Take the challenge on a small request first: the file is sent once.
            self.version().await?;
        }
        let read = || std::fs::read(path).map_err(|e| ClientError::Setup(format!("{}: {e}", path.display())));
        let data = read()?;
        let size = data.len() as u64;
        // Sent as read; a second attempt (a stale nonce) reads the file again rather than keep a copy.
        let first = Mutex::new(Some(data));
        let resp = self
            .send(&what, reqwest::Method::POST, UPLOAD_PATH, |rb| {
                let data = match first.lock().ok().and_then(|mut d| d.take()) {
                    Some(d) => d,
                    None => read()?,
                };
                let part = reqwest::multipart::Part::bytes(data)
                    .file_name(name.to_string())
                    .mime_str("application/octet-stream")
                    .map_err(|e| ClientError::Setup(e.to_string()))?;
                let form = reqwest::multipart::Form::new()
                    .text("path", "")
                    .text("select", "true")
                    .text("print", "false")
                    .part("file", part);
                Ok(rb.multipart(form).timeout(timeout))
            })
            .await?;
        self.ok(&what, resp).await?;
        Ok(size)
    }

    /// Start printing the uploaded `name` (`POST /api/files/local/<name>`: select and print).
    pub async fn start(&self, name: &str) -> Result<(), ClientError> {
        let uri = format!("{UPLOAD_PATH}/{}", segment(name));
        self.post_json(&uri, json!({ "command": "select", "print": true })).await
    }

    /// Pause the print (`POST /api/job` pause/pause).
    pub async fn pause(&self) -> Result<(), ClientError> {
        self.post_json("/api/job", json!({ "command": "pause", "action": "pause" })).await
    }

    /// Resume the print (`POST /api/job` pause/resume), also after the printer's own error.
    pub async fn resume(&self) -> Result<(), ClientError> {
        self.post_json("/api/job", json!({ "command": "pause", "action": "resume" })).await
    }

    /// Cancel the print (`POST /api/job` cancel).
    pub async fn cancel(&self) -> Result<(), ClientError> {
        self.post_json("/api/job", json!({ "command": "cancel" })).await
    }

    async fn post_json(&self, uri: &str, body: Value) -> Result<(), ClientError> {
        let what = format!("POST {uri} {body}");
        let text = body.to_string();
        let resp = self
            .send(&what, reqwest::Method::POST, uri, |rb| {
                Ok(rb.header(reqwest::header::CONTENT_TYPE, "application/json").body(text.clone()))
            })
            .await?;
        self.ok(&what, resp).await.map(drop)
    }
}

/// The printer's words on a refusal: its error JSON's title and text, or its plain-text body.
async fn refusal_words(resp: reqwest::Response) -> String {
    let text = resp.text().await.unwrap_or_default();
    if let Ok(f) = serde_json::from_str::<PrinterFault>(&text) {
        if !f.title.is_empty() || !f.text.is_empty() {
            return f.words();
        }
    }
    clip(text.trim())
}

fn clip(s: &str) -> String {
    let mut c: String = s.chars().take(300).collect();
    if c.len() < s.len() {
        c.push('…');
    }
    c
}

/// An error and its causes on one line (reqwest's own says only "error sending request").
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        s.push_str(&format!(": {c}"));
        src = c.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_get_the_http_port_and_names_are_encoded() {
        assert_eq!(base_url("192.0.2.7"), "http://192.0.2.7:80");
        assert_eq!(base_url("127.0.0.1:8080"), "http://127.0.0.1:8080");
        assert_eq!(base_url("http://prusa-sl1s.lan/"), "http://prusa-sl1s.lan:80");
        assert_eq!(base_url("::1"), "http://[::1]:80");
        assert_eq!(segment("lampshade-a b.sl1s"), "lampshade-a%20b.sl1s");
    }

    #[test]
    fn progress_maps_to_layers_finished_and_errors_to_words() {
        let mut s = Status {
            state: State::Printing,
            file: Some("x.sl1s".into()),
            total_layers: Some(10),
            current_layer: Some(4),
            completion: Some(35.0),
            print_time_s: None,
            time_left_s: None,
            error_flag: false,
            fault: None,
        };
        assert_eq!(s.layers_done(), Some(3));
        assert_eq!(s.printer_error(), None);
        s.completion = Some(100.0);
        assert_eq!(s.layers_done(), Some(10));
        s.state = State::Paused;
        s.error_flag = true;
        s.fault = Some(PrinterFault {
            code: "10108".into(),
            title: "RESIN TOO LOW".into(),
            text: "Refill.".into(),
        });
        assert_eq!(s.printer_error().unwrap(), "RESIN TOO LOW: Refill. (Prusa error 10108)");
        assert_eq!(State::parse("Cancelling"), State::Cancelling);
        assert!(State::Paused.in_print() && !State::Operational.in_print());
        let v = Version { text: "Prusa SLA SL1S 1.8.1".into(), ..Version::default() };
        assert_eq!(v.model(), Some(crate::slice::format::Format::Sl1s));
    }
}
