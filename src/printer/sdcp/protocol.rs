//! SDCP messages as they travel on the V3 WebSocket, the V1 MQTT topics and the discovery port:
//! requests with a `Cmd` number, the printer's responses, status and attribute pushes, and the
//! codes' meanings in words (from the published V3 specification,
//! `cbd-tech/SDCP-Smart-Device-Control-Protocol-V3.0.0`; V1's envelope and codes as the Saturn 3
//! Ultra sends them, `../shared/specs/printer-formats.md` §3).

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The port printers answer discovery on.
pub const DISCOVERY_PORT: u16 = 3000;
/// The port of the printer's WebSocket and HTTP upload server.
pub const CONTROL_PORT: u16 = 3030;
/// What a client broadcasts to find printers.
pub(crate) const DISCOVERY_PROBE: &str = "M99999";
/// The WebSocket path.
pub const WEBSOCKET_PATH: &str = "/websocket";
/// The upload path (multipart POST, one chunk per request).
pub(crate) const UPLOAD_PATH: &str = "/uploadFile/upload";
/// Chunk size the specification asks for.
pub(crate) const CHUNK: usize = 1024 * 1024;
/// `From` of every request: a PC on the local network.
pub(crate) const FROM_PC: u32 = 0;

/// Command numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Cmd {
    /// 0: push the status again.
    Status,
    /// 1: push the attributes again.
    Attributes,
    /// 128: start printing `Filename` from `StartLayer`.
    Start,
    /// 129: pause.
    Pause,
    /// 130: stop.
    Stop,
    /// 131: continue.
    Resume,
    /// 255: terminate a file transfer.
    CancelTransfer,
    /// 256 (V1): download the file at `URL` (`MD5`, `FileSize`, `Filename`, `Check`, `CleanCache`,
    /// `Compress`).
    Download,
    /// 64 (V1): leave the broker.
    Disconnect,
    /// 258: list files under `Url`.
    List,
    /// 259: delete files.
    Delete,
}

impl Cmd {
    /// The number on the wire.
    pub fn code(self) -> u32 {
        match self {
            Cmd::Status => 0,
            Cmd::Attributes => 1,
            Cmd::Start => 128,
            Cmd::Pause => 129,
            Cmd::Stop => 130,
            Cmd::Resume => 131,
            Cmd::CancelTransfer => 255,
            Cmd::Download => 256,
            Cmd::Disconnect => 64,
            Cmd::List => 258,
            Cmd::Delete => 259,
        }
    }

    /// The command with number `code`.
    pub(crate) fn from_code(code: u32) -> Option<Cmd> {
        Some(match code {
            0 => Cmd::Status,
            1 => Cmd::Attributes,
            128 => Cmd::Start,
            129 => Cmd::Pause,
            130 => Cmd::Stop,
            131 => Cmd::Resume,
            255 => Cmd::CancelTransfer,
            256 => Cmd::Download,
            64 => Cmd::Disconnect,
            258 => Cmd::List,
            259 => Cmd::Delete,
            _ => return None,
        })
    }
}

/// A request: the envelope and its `Data`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Request {
    /// Brand identifier (clients send the mainboard id).
    #[serde(rename = "Id", default)]
    pub id: String,
    /// The command.
    #[serde(rename = "Data")]
    pub data: RequestData,
    /// `sdcp/request/<MainboardID>`.
    #[serde(rename = "Topic", default)]
    pub topic: String,
}

/// The body of a request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RequestData {
    /// Command number.
    #[serde(rename = "Cmd")]
    pub cmd: u32,
    /// Command parameters.
    #[serde(rename = "Data", default)]
    pub data: Value,
    /// Chosen by the client; the response carries it back.
    #[serde(rename = "RequestID", default)]
    pub request_id: String,
    /// The printer addressed.
    #[serde(rename = "MainboardID", default)]
    pub mainboard_id: String,
    /// Seconds since the epoch.
    #[serde(rename = "TimeStamp", default)]
    pub timestamp: u64,
    /// Who sends it ([`FROM_PC`]).
    #[serde(rename = "From", default)]
    pub from: u32,
}

impl Request {
    /// A request for `cmd` to `mainboard` with parameters `data`.
    pub fn new(cmd: Cmd, mainboard: &str, request_id: &str, data: Value) -> Request {
        Request {
            id: mainboard.to_string(),
            data: RequestData {
                cmd: cmd.code(),
                data,
                request_id: request_id.to_string(),
                mainboard_id: mainboard.to_string(),
                timestamp: now_s(),
                from: FROM_PC,
            },
            topic: format!("sdcp/request/{mainboard}"),
        }
    }
}

/// Seconds since the epoch.
pub(crate) fn now_s() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// The printer's attributes (what it is).
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "PascalCase", default)]
pub struct Attributes {
    /// The name the owner gave it.
    pub name: String,
    /// Model.
    pub machine_name: String,
    /// Brand.
    pub brand_name: String,
    /// `V3.0.0`.
    pub protocol_version: String,
    /// Firmware version.
    pub firmware_version: String,
    /// Display, `WxH`.
    pub resolution: String,
    /// Build volume, `XxYxZ` mm.
    #[serde(rename = "XYZsize")]
    pub xyz_size: String,
    /// Its IP address.
    #[serde(rename = "MainboardIP")]
    pub mainboard_ip: String,
    /// Its id (the topics carry it).
    #[serde(rename = "MainboardID")]
    pub mainboard_id: String,
    /// Sub-protocols: `FILE_TRANSFER`, `PRINT_CONTROL`, `VIDEO_STREAM`.
    pub capabilities: Vec<String>,
    /// File types it prints.
    pub support_file_type: Vec<String>,
    /// Free storage.
    pub remaining_memory: u64,
}

impl Attributes {
    /// The display resolution, when `Resolution` reads `WxH`.
    pub fn resolution(&self) -> Option<(u32, u32)> {
        parse_resolution(&self.resolution)
    }
}

/// True for a `ProtocolVersion` of SDCP V1 (`V1.0.0`).
pub fn is_v1(version: &str) -> bool {
    version.trim().trim_start_matches(['V', 'v']).starts_with("1.")
}

/// `"11520x5120"` → (11520, 5120).
pub(crate) fn parse_resolution(s: &str) -> Option<(u32, u32)> {
    let (x, y) = s.trim().split_once(['x', 'X', '*'])?;
    Some((x.trim().parse().ok()?, y.trim().parse().ok()?))
}

/// The machine's top-level states (`CurrentStatus`).
pub mod machine {
    /// Idle.
    pub(crate) const IDLE: u32 = 0;
    /// Executing a print.
    pub(crate) const PRINTING: u32 = 1;
    /// Receiving a file.
    pub(crate) const FILE_TRANSFERRING: u32 = 2;
}

/// The print sub-state (`PrintInfo.Status`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PrintState {
    /// 0
    Idle,
    /// 1
    Homing,
    /// 2
    Dropping,
    /// 3
    Exposing,
    /// 4
    Lifting,
    /// 5
    Pausing,
    /// 6
    Paused,
    /// 7
    Stopping,
    /// 8
    Stopped,
    /// 9
    Complete,
    /// 10
    FileChecking,
    /// Anything newer firmware may add.
    Other(u32),
}

impl PrintState {
    /// From the number on the wire.
    pub(crate) fn from_code(c: u32) -> PrintState {
        match c {
            0 => PrintState::Idle,
            1 => PrintState::Homing,
            2 => PrintState::Dropping,
            3 => PrintState::Exposing,
            4 => PrintState::Lifting,
            5 => PrintState::Pausing,
            6 => PrintState::Paused,
            7 => PrintState::Stopping,
            8 => PrintState::Stopped,
            9 => PrintState::Complete,
            10 => PrintState::FileChecking,
            n => PrintState::Other(n),
        }
    }

    /// The number on the wire.
    pub fn code(self) -> u32 {
        match self {
            PrintState::Idle => 0,
            PrintState::Homing => 1,
            PrintState::Dropping => 2,
            PrintState::Exposing => 3,
            PrintState::Lifting => 4,
            PrintState::Pausing => 5,
            PrintState::Paused => 6,
            PrintState::Stopping => 7,
            PrintState::Stopped => 8,
            PrintState::Complete => 9,
            PrintState::FileChecking => 10,
            PrintState::Other(n) => n,
        }
    }

    /// A layer is being worked on (not paused, stopped or ended).
    pub fn is_running(self) -> bool {
        matches!(
            self,
            PrintState::Homing
                | PrintState::Dropping
                | PrintState::Exposing
                | PrintState::Lifting
                | PrintState::FileChecking
                | PrintState::Other(_)
        )
    }
}

/// `PrintInfo` of a status push.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "PascalCase", default)]
pub struct PrintInfo {
    /// Sub-state ([`PrintState`]); it keeps the last one after a print ended ("complete").
    pub status: u32,
    /// Layer being printed (0-based; equals `TotalLayer` once complete).
    pub current_layer: u32,
    /// Layers in the file.
    pub total_layer: u32,
    /// Print time so far, ms.
    pub current_ticks: u64,
    /// Estimated print time, ms.
    pub total_ticks: u64,
    /// The file printed.
    pub filename: String,
    /// File check result ([`print_error_words`]).
    pub error_number: u32,
    /// Id of this print.
    pub task_id: String,
    /// Why the printer stopped or paused a print by itself ([`cause_words`]); 0 when it did not.
    /// The specification lists these codes for task details; firmware reports them here too.
    pub error_status_reason: u32,
}

impl PrintInfo {
    /// The sub-state.
    pub fn state(&self) -> PrintState {
        PrintState::from_code(self.status)
    }
}

/// The status (what it is doing).
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "PascalCase", default)]
pub struct Status {
    /// Top-level states ([`machine`]): a list in V3, one number in V1.
    #[serde(deserialize_with = "one_or_many")]
    pub current_status: Vec<u32>,
    /// The one before.
    pub previous_status: u32,
    /// The print.
    pub print_info: PrintInfo,
    /// V1: the download the printer makes of a file (Cmd 256).
    #[serde(skip_serializing_if = "FileTransferInfo::is_none")]
    pub file_transfer_info: FileTransferInfo,
}

/// V1's `FileTransferInfo`: the printer's download of a file (Cmd 256).
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "PascalCase", default)]
pub struct FileTransferInfo {
    /// [`transfer`]: 0 none or under way, 2 done and checked, 3 failed.
    pub status: u32,
    /// Bytes downloaded.
    pub download_offset: u64,
    /// Bytes checked.
    pub check_offset: u64,
    /// The file's size.
    pub file_total_size: u64,
    /// The file downloaded.
    pub filename: String,
}

impl FileTransferInfo {
    fn is_none(&self) -> bool {
        *self == FileTransferInfo::default()
    }
}

/// V1's `FileTransferInfo.Status` codes.
pub mod transfer {
    /// No download, or one under way.
    pub const NONE: u32 = 0;
    /// Downloaded and checked.
    pub const DONE: u32 = 2;
    /// The download or its check failed.
    pub const FAILED: u32 = 3;
}

/// A number or a list of numbers, as a list (V1 sends `CurrentStatus` as one number).
fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<u32>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(u32),
        Many(Vec<u32>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(n) => vec![n],
        OneOrMany::Many(v) => v,
    })
}

/// V1's print sub-state codes as V3's: the Saturn 3 Ultra ends a print at 16 (complete) and 14
/// (stopped), 13 cancelled; the rest match.
pub(crate) fn v1_print_state(code: u32) -> u32 {
    match code {
        16 => PrintState::Complete.code(),
        13 | 14 => PrintState::Stopped.code(),
        n => n,
    }
}

/// A message from the printer, sorted by its topic.
#[derive(Clone, Debug, PartialEq)]
pub enum Incoming {
    /// `sdcp/response/…`: the answer to a request.
    Response {
        /// Command answered.
        cmd: u32,
        /// The request's id.
        request_id: String,
        /// The response's `Data` (`Ack` and more).
        data: Value,
    },
    /// `sdcp/status/…`.
    Status(Status),
    /// `sdcp/attributes/…`.
    Attributes(Attributes),
    /// `sdcp/error/…`: an error code ([`error_code_words`]).
    Error(u32),
    /// `sdcp/notice/…`: a message.
    Notice(String),
    /// The heartbeat's answer.
    Pong,
}

/// Why a text frame is not an SDCP message.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ParseError {
    /// Not JSON.
    #[error("not JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// A topic this client does not know.
    #[error("unknown topic `{0}`")]
    Topic(String),
}

/// Parse one text frame from the printer.
pub(crate) fn parse_incoming(text: &str) -> Result<Incoming, ParseError> {
    if text.trim() == "pong" {
        return Ok(Incoming::Pong);
    }
    let v: Value = serde_json::from_str(text)?;
    let topic = v.get("Topic").and_then(Value::as_str).unwrap_or("");
    parse_message(topic, &v)
}

/// Parse one V1 MQTT message: the topic (`/sdcp/status/<id>`, …) and its payload, whose pushes
/// carry `Status` and `Attributes` inside `Data`, with V1's print codes.
pub(crate) fn parse_v1(topic: &str, payload: &[u8]) -> Result<Incoming, ParseError> {
    let v: Value = serde_json::from_slice(payload)?;
    let mut m = parse_message(topic, &v)?;
    if let Incoming::Status(s) = &mut m {
        s.print_info.status = v1_print_state(s.print_info.status);
    }
    Ok(m)
}

fn parse_message(topic: &str, v: &Value) -> Result<Incoming, ParseError> {
    let kind = topic.trim_start_matches('/').split('/').nth(1).unwrap_or("");
    let inner = |k: &str| v.get("Data").and_then(|d| d.get(k)).cloned().unwrap_or(Value::Null);
    // V3 pushes carry `Status` / `Attributes` at the top, V1 inside `Data`.
    let pushed = |k: &str| v.get(k).cloned().filter(|x| !x.is_null()).unwrap_or_else(|| inner(k));
    Ok(match kind {
        "response" => Incoming::Response {
            cmd: inner("Cmd").as_u64().unwrap_or(u64::MAX) as u32,
            request_id: inner("RequestID").as_str().unwrap_or("").to_string(),
            data: inner("Data"),
        },
        "status" => Incoming::Status(serde_json::from_value(pushed("Status"))?),
        "attributes" => Incoming::Attributes(serde_json::from_value(pushed("Attributes"))?),
        "error" => {
            let code = inner("Data").get("ErrorCode").cloned().unwrap_or_default();
            // The specification shows the code as a string; accept a number too.
            let n = code.as_u64().or_else(|| code.as_str().and_then(|s| s.trim().parse().ok()));
            Incoming::Error(n.unwrap_or(0) as u32)
        }
        "notice" => {
            let m = inner("Data").get("Message").cloned().unwrap_or_default();
            Incoming::Notice(m.as_str().map_or_else(|| m.to_string(), str::to_string))
        }
        _ => return Err(ParseError::Topic(topic.to_string())),
    })
}

/// A status push as the printer sends it.
pub(crate) fn status_message(mainboard: &str, s: &Status) -> Value {
    serde_json::json!({
        "Status": s,
        "MainboardID": mainboard,
        "TimeStamp": now_s(),
        "Topic": format!("sdcp/status/{mainboard}"),
    })
}

/// An attributes push as the printer sends it.
pub(crate) fn attributes_message(mainboard: &str, a: &Attributes) -> Value {
    serde_json::json!({
        "Attributes": a,
        "MainboardID": mainboard,
        "TimeStamp": now_s(),
        "Topic": format!("sdcp/attributes/{mainboard}"),
    })
}

/// A response to `req` with `data` (an `Ack` and whatever the command returns).
pub(crate) fn response_message(mainboard: &str, req: &RequestData, data: Value) -> Value {
    serde_json::json!({
        "Id": mainboard,
        "Data": {
            "Cmd": req.cmd,
            "Data": data,
            "RequestID": req.request_id,
            "MainboardID": mainboard,
            "TimeStamp": now_s(),
        },
        "Topic": format!("sdcp/response/{mainboard}"),
    })
}

/// An error push with `code`.
pub(crate) fn error_message(mainboard: &str, code: u32) -> Value {
    serde_json::json!({
        "Id": mainboard,
        "Data": { "Data": { "ErrorCode": code.to_string() }, "MainboardID": mainboard, "TimeStamp": now_s() },
        "Topic": format!("sdcp/error/{mainboard}"),
    })
}

/// The `Ack` of a response's data (`None` without one).
pub(crate) fn ack_of(data: &Value) -> Option<u64> {
    data.get("Ack").and_then(Value::as_u64)
}

/// What a start-print (and pause, stop, resume) `Ack` means.
pub(crate) fn print_ack_words(ack: u64) -> &'static str {
    match ack {
        0 => "OK",
        1 => "busy",
        2 => "file not found",
        3 => "MD5 verification failed",
        4 => "file read failed",
        5 => "resolution mismatch",
        6 => "unrecognized file format",
        7 => "machine model mismatch",
        _ => "unknown refusal",
    }
}

/// True when a start `Ack` says the file is not for this printer (resolution, format, model).
pub(crate) fn print_ack_is_mismatch(ack: u64) -> bool {
    matches!(ack, 5..=7)
}

/// What `PrintInfo.ErrorNumber` means.
pub(crate) fn print_error_words(n: u32) -> &'static str {
    match n {
        0 => "normal",
        1 => "file MD5 check failed",
        2 => "file read failed",
        3 => "resolution mismatch",
        4 => "format mismatch",
        5 => "machine model mismatch",
        _ => "unknown file error",
    }
}

/// What an `sdcp/error` code means.
pub(crate) fn error_code_words(n: u32) -> &'static str {
    match n {
        1 => "file transfer MD5 check failed",
        2 => "file format is incorrect",
        _ => "unknown error",
    }
}

/// What a cause code (`ErrorStatusReason`) means, in the specification's words.
pub(crate) fn cause_words(n: u32) -> &'static str {
    match n {
        0 => "normal",
        1 => "over-temperature",
        2 => "strain gauge calibration failed",
        3 => "resin level low detected",
        4 => "the volume of resin required by the model exceeds the maximum capacity of the resin vat",
        5 => "no resin detected",
        6 => "foreign object detected",
        7 => "auto-leveling failed",
        8 => "model detachment detected",
        9 => "strain gauge not connected",
        10 => "LCD screen connection abnormal",
        11 => "the cumulative release film usage has reached the maximum value",
        12 => "USB drive detected as removed, printing has been stopped",
        13 => "X-axis motor anomaly, printing has been stopped",
        14 => "Z-axis motor anomaly, printing has been stopped",
        15 => "resin level exceeds the maximum value, printing has been stopped",
        16 => "resin level too low, printing has been stopped",
        17 => "home position calibration failed",
        18 => "a model is detected on the platform; clean it and restart printing",
        19 => "printing exception",
        20 => "motor movement abnormality",
        21 => "no model detected",
        22 => "warping of the model detected",
        24 => "error file",
        25 => "camera error",
        26 => "network connection error",
        _ => "unknown cause",
    }
}

/// The discovery answer's `Data`.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "PascalCase", default)]
pub struct DiscoveryData {
    /// The name the owner gave it.
    pub name: String,
    /// Model.
    pub machine_name: String,
    /// Brand.
    pub brand_name: String,
    /// Its IP address.
    #[serde(rename = "MainboardIP")]
    pub mainboard_ip: String,
    /// Its id.
    #[serde(rename = "MainboardID")]
    pub mainboard_id: String,
    /// `V3.0.0`.
    pub protocol_version: String,
    /// Firmware version.
    pub firmware_version: String,
}

/// A discovery answer.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
pub(crate) struct DiscoveryAnswer {
    /// Brand identifier.
    #[serde(rename = "Id", default)]
    pub id: String,
    /// What the printer is.
    #[serde(rename = "Data", default)]
    pub data: DiscoveryData,
}

/// Parse a discovery answer of either version: what it is, and (V1) its full attributes.
pub(crate) fn parse_discovery(bytes: &[u8]) -> Option<(DiscoveryData, Option<Attributes>)> {
    let v: Value = serde_json::from_slice(bytes).ok()?;
    let data = v.get("Data")?;
    if let Some(a) = data.get("Attributes") {
        let a: Attributes = serde_json::from_value(a.clone()).ok()?;
        let d = DiscoveryData {
            name: a.name.clone(),
            machine_name: a.machine_name.clone(),
            brand_name: a.brand_name.clone(),
            mainboard_ip: a.mainboard_ip.clone(),
            mainboard_id: a.mainboard_id.clone(),
            protocol_version: a.protocol_version.clone(),
            firmware_version: a.firmware_version.clone(),
        };
        return Some((d, Some(a)));
    }
    let d: DiscoveryData = serde_json::from_value(data.clone()).ok()?;
    Some((d, None))
}

/// What a chunk upload answered.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub(crate) struct UploadReply {
    /// `000000` on success.
    pub code: String,
    /// Why it failed: `{field, message}` pairs.
    pub messages: Option<Vec<UploadMessage>>,
    /// True on success.
    pub success: bool,
}

/// One reason an upload failed.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub(crate) struct UploadMessage {
    /// The form field, or `common_field` for an error code.
    pub field: String,
    /// The reason or the code.
    pub message: Value,
}

impl UploadReply {
    /// A success.
    pub fn ok() -> UploadReply {
        UploadReply { code: "000000".into(), messages: None, success: true }
    }

    /// A failure with `(field, message)` reasons.
    pub fn failed(reasons: &[(&str, Value)]) -> UploadReply {
        UploadReply {
            code: "111111".into(),
            messages: Some(
                reasons
                    .iter()
                    .map(|(f, m)| UploadMessage { field: f.to_string(), message: m.clone() })
                    .collect(),
            ),
            success: false,
        }
    }

    /// The reasons in words (`common_field` codes named).
    pub fn words(&self) -> String {
        let ms = self.messages.as_deref().unwrap_or_default();
        if ms.is_empty() {
            return format!("code {}", self.code);
        }
        ms.iter()
            .map(|m| {
                let text = m.message.as_str().map_or_else(|| m.message.to_string(), str::to_string);
                if m.field == "common_field" {
                    let name = match m.message.as_i64() {
                        Some(-1) => " (offset error)",
                        Some(-2) => " (offset not match)",
                        Some(-3) => " (file open failed)",
                        Some(-4) => " (unknown error)",
                        _ => "",
                    };
                    format!("error {text}{name}")
                } else {
                    format!("{}: {text}", m.field)
                }
            })
            .collect::<Vec<_>>()
            .join("; ")
    }

    /// True when the printer says the file's MD5 did not check.
    pub(crate) fn is_md5_failure(&self) -> bool {
        self.messages
            .as_deref()
            .unwrap_or_default()
            .iter()
            .any(|m| m.field == "S-File-MD5" || m.message.as_str().is_some_and(|s| s.contains("MD5")))
    }

    /// True when the printer says the file is not for it (resolution, model, format).
    pub(crate) fn is_mismatch(&self) -> bool {
        self.messages.as_deref().unwrap_or_default().iter().any(|m| {
            m.message.as_str().is_some_and(|s| {
                let s = s.to_ascii_lowercase();
                s.contains("resolution") || s.contains("model") || s.contains("format")
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_status_push_from_the_specification_parses() {
        let text = r#"{"Status":{"CurrentStatus":[1],"PreviousStatus":0,"PrintScreen":0,"ReleaseFilm":0,
            "TempOfUVLED":0,"TimeLapseStatus":0,"TempOfBox":0,"TempTargetBox":0,
            "PrintInfo":{"Status":3,"CurrentLayer":100,"TotalLayer":1000,"CurrentTicks":65535,
            "TotalTicks":65535,"Filename":"HitWork.ctb","ErrorNumber":1,"TaskId":"xxx"}},
            "MainboardID":"ffffffff","TimeStamp":1687069655,"Topic":"sdcp/status/ffffffff"}"#;
        let Incoming::Status(s) = parse_incoming(text).unwrap() else { panic!() };
        assert_eq!(s.current_status, vec![1]);
        assert_eq!(s.print_info.state(), PrintState::Exposing);
        assert_eq!((s.print_info.current_layer, s.print_info.total_layer), (100, 1000));
        assert_eq!(s.print_info.filename, "HitWork.ctb");
    }

    #[test]
    fn attributes_responses_and_errors_parse() {
        let a = r#"{"Attributes":{"Name":"P","MachineName":"Saturn 4 Ultra","Resolution":"11520x5120",
            "MainboardID":"000000000001d354","Capabilities":["FILE_TRANSFER"]},"MainboardID":"000000000001d354",
            "TimeStamp":1,"Topic":"sdcp/attributes/000000000001d354"}"#;
        let Incoming::Attributes(a) = parse_incoming(a).unwrap() else { panic!() };
        assert_eq!(a.resolution(), Some((11520, 5120)));
        let r = r#"{"Id":"x","Data":{"Cmd":128,"Data":{"Ack":5},"RequestID":"r1","MainboardID":"m","TimeStamp":1},
            "Topic":"sdcp/response/m"}"#;
        let Incoming::Response { cmd, request_id, data } = parse_incoming(r).unwrap() else { panic!() };
        assert_eq!((cmd, request_id.as_str(), ack_of(&data)), (128, "r1", Some(5)));
        assert_eq!(print_ack_words(5), "resolution mismatch");
        let e = r#"{"Id":"x","Data":{"Data":{"ErrorCode":"1"},"MainboardID":"m","TimeStamp":1},"Topic":"sdcp/error/m"}"#;
        assert_eq!(parse_incoming(e).unwrap(), Incoming::Error(1));
        assert_eq!(parse_incoming("pong").unwrap(), Incoming::Pong);
        assert!(parse_incoming(r#"{"Topic":"sdcp/other/m"}"#).is_err());
    }

    #[test]
    fn a_request_carries_the_envelope_the_specification_shows() {
        let r =
            Request::new(Cmd::Start, "abc", "r7", serde_json::json!({"Filename": "f.goo", "StartLayer": 0}));
        let v = serde_json::to_value(&r).unwrap();
        assert_eq!(v["Topic"], "sdcp/request/abc");
        assert_eq!(v["Data"]["Cmd"], 128);
        assert_eq!(v["Data"]["MainboardID"], "abc");
        assert_eq!(v["Data"]["RequestID"], "r7");
        assert_eq!(v["Data"]["From"], 0);
        assert_eq!(v["Data"]["Data"]["Filename"], "f.goo");
        for c in [Cmd::Status, Cmd::Pause, Cmd::Stop, Cmd::Resume, Cmd::List, Cmd::Delete] {
            assert_eq!(Cmd::from_code(c.code()), Some(c));
        }
    }

    #[test]
    fn v1_messages_and_discovery_answers_parse() {
        // As the Saturn 3 Ultra sends them: `Data` around the status, one `CurrentStatus`, 16 for
        // complete.
        let status = br#"{"Id":"f2","Data":{"Status":{"CurrentStatus":1,"PreviousStatus":0,
            "PrintInfo":{"Status":16,"CurrentLayer":310,"TotalLayer":310,"Filename":"a.goo"},
            "FileTransferInfo":{"Status":2,"DownloadOffset":5,"CheckOffset":5,"FileTotalSize":5,"Filename":"a.goo"}},
            "MainboardID":"ABCD","TimeStamp":1}}"#;
        let Incoming::Status(s) = parse_v1("/sdcp/status/ABCD", status).unwrap() else { panic!() };
        assert_eq!(s.current_status, vec![1]);
        assert_eq!(s.print_info.state(), PrintState::Complete);
        assert_eq!(s.file_transfer_info.status, transfer::DONE);
        let r = br#"{"Id":"f2","Data":{"Cmd":1,"Data":{"Ack":0},"RequestID":"13","MainboardID":"ABCD","TimeStamp":1}}"#;
        let Incoming::Response { request_id, .. } = parse_v1("/sdcp/response/ABCD", r).unwrap() else {
            panic!()
        };
        assert_eq!(request_id, "13");
        let d = br#"{"Id":"0a","Data":{"Attributes":{"Name":"S3U","MachineName":"ELEGOO Saturn 3 Ultra",
            "ProtocolVersion":"V1.0.0","Resolution":"11520x5120","MainboardID":"ABCD"},"Status":{"CurrentStatus":0}}}"#;
        let (data, attrs) = parse_discovery(d).unwrap();
        assert!(is_v1(&data.protocol_version) && data.mainboard_id == "ABCD");
        assert_eq!(attrs.unwrap().resolution(), Some((11520, 5120)));
        let v3 = br#"{"Id":"x","Data":{"Name":"P","MachineName":"Saturn 4 Ultra","ProtocolVersion":"V3.0.0","MainboardID":"m"}}"#;
        let (data, attrs) = parse_discovery(v3).unwrap();
        assert!(!is_v1(&data.protocol_version) && attrs.is_none());
    }

    #[test]
    fn upload_failures_are_told_in_words() {
        let r = UploadReply::failed(&[("common_field", serde_json::json!(-2))]);
        assert_eq!(r.words(), "error -2 (offset not match)");
        assert!(!r.is_md5_failure());
        let r = UploadReply::failed(&[("S-File-MD5", serde_json::json!("File MD5 check failed"))]);
        assert!(r.is_md5_failure());
        assert_eq!(parse_resolution("7680x4320"), Some((7680, 4320)));
    }
}
