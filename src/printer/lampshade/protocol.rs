//! The lampshade printer protocol (docs/printer-protocol.md): Marlin-style command lines and
//! binary frames for layer data. Pure encoding and parsing; no I/O.

use std::fmt::Write as _;

/// Protocol version announced in the capability line.
pub(crate) const PROTOCOL_VERSION: u32 = 1;
/// First two bytes of every binary frame. 0xB5 never starts an ASCII command line.
pub(crate) const FRAME_TOKEN: [u8; 2] = [0xB5, 0xAD];
/// Bytes before the payload: token 2, seq 2, type 1, flags 1, offset 4, length 2, header checksum 2.
pub(crate) const FRAME_HEADER_LEN: usize = 14;
/// Bytes after the payload: CRC-32 of the payload.
pub(crate) const FRAME_TRAILER_LEN: usize = 4;
/// Frame type: a slice of the layer being transferred.
pub(crate) const FRAME_DATA: u8 = 1;
/// Frame type: abandon the layer transfer in progress and return to command mode.
pub(crate) const FRAME_ABORT: u8 = 2;
/// Largest payload the protocol allows in one frame.
pub(crate) const MAX_FRAME_PAYLOAD: usize = 16384;

/// Marlin line checksum: XOR of every byte before the `*`.
pub fn line_checksum(body: &str) -> u8 {
    body.bytes().fold(0u8, |a, b| a ^ b)
}

/// `N<n> <cmd>*<xor>` without the newline.
pub(crate) fn numbered_line(n: u32, cmd: &str) -> String {
    let body = format!("N{n} {cmd}");
    let cs = line_checksum(&body);
    format!("{body}*{cs}")
}

/// A command line as the printer receives it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum ParsedLine<'a> {
    /// `N<n> <cmd>*<cs>` with a correct checksum.
    Numbered {
        /// Line number.
        n: u32,
        /// The command without line number and checksum.
        cmd: &'a str,
    },
    /// A plain command without line number (Marlin accepts them; the lampshade dialect only M110).
    Plain(&'a str),
    /// `N…*…` whose checksum or shape is wrong; holds the line number if it could be read.
    Corrupt(Option<u32>),
}

/// Parse one received command line (no trailing newline).
///
/// A line carrying a `*` checksum is checked before anything else is read, so a flipped bit
/// anywhere in it, even in the `N`, makes it [`ParsedLine::Corrupt`] (a resend), never a command.
pub(crate) fn parse_command_line(line: &str) -> ParsedLine<'_> {
    let line = line.trim();
    let number = |body: &str| -> (Option<u32>, usize) {
        let Some(rest) = body.strip_prefix('N') else { return (None, 0) };
        let digits = rest.bytes().take_while(|b| b.is_ascii_digit()).count();
        (rest[..digits].parse().ok(), digits)
    };
    let Some(star) = line.rfind('*') else {
        return match line.strip_prefix('N') {
            // Numbered but its checksum is gone: damaged on the way.
            Some(_) => ParsedLine::Corrupt(number(line).0),
            None => ParsedLine::Plain(line),
        };
    };
    let (body, cs) = (&line[..star], &line[star + 1..]);
    let (n, digits) = number(body);
    match (n, cs.trim().parse::<u8>()) {
        (Some(n), Ok(cs)) if line_checksum(body) == cs => {
            ParsedLine::Numbered { n, cmd: body[1 + digits..].trim() }
        }
        _ => ParsedLine::Corrupt(n),
    }
}

/// A command's word letter → value pairs, e.g. `M6001 L3 S100` → code `M6001`, `L`→`3`, `S`→`100`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CommandWords<'a> {
    /// `G1`, `M6001`, … upper-cased as sent.
    pub code: &'a str,
    /// The remaining words as (letter, value text).
    pub params: Vec<(char, &'a str)>,
}

impl<'a> CommandWords<'a> {
    /// Split a command into its words; `None` for an empty command.
    pub fn parse(cmd: &'a str) -> Option<Self> {
        let cmd = cmd.split(';').next().unwrap_or("").trim();
        let mut words = cmd.split_ascii_whitespace();
        let code = words.next()?;
        let params = words
            .filter_map(|w| {
                let mut c = w.chars();
                let letter = c.next()?.to_ascii_uppercase();
                Some((letter, c.as_str()))
            })
            .collect();
        Some(CommandWords { code, params })
    }

    /// The value text of parameter `letter`.
    pub fn get(&self, letter: char) -> Option<&'a str> {
        self.params.iter().find(|(l, _)| *l == letter).map(|(_, v)| *v)
    }

    /// Parameter `letter` parsed as `T`, or what is missing or wrong.
    pub fn req<T: std::str::FromStr>(&self, letter: char) -> Result<T, WordError> {
        let code = self.code.to_string();
        let v = self.get(letter).ok_or_else(|| WordError::Missing { code: code.clone(), letter })?;
        v.parse().map_err(|_| WordError::Invalid { code, letter, value: v.to_string() })
    }
}

/// A command's parameter that is missing or does not parse.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub(crate) enum WordError {
    /// The command needs this parameter.
    #[error("{code} needs {letter}")]
    Missing {
        /// The command (`M6001`, …).
        code: String,
        /// The parameter's letter.
        letter: char,
    },
    /// The parameter's value is not one the command takes.
    #[error("{code} {letter}{value}: not a valid value")]
    Invalid {
        /// The command.
        code: String,
        /// The parameter's letter.
        letter: char,
        /// The value as sent.
        value: String,
    },
}

/// What the printer announces on connect (reply to `M115`, and after `start`).
#[derive(Debug, Clone, PartialEq)]
pub struct Capabilities {
    /// Protocol version.
    pub proto: u32,
    /// Firmware name.
    pub firmware: String,
    /// Printer model name.
    pub printer: String,
    /// Display resolution in pixels (x, y).
    pub resolution: (u32, u32),
    /// Pixel pitch (x, y), micrometres.
    pub pitch_um: (f32, f32),
    /// Z travel, mm.
    pub z_max_mm: f32,
    /// Number of layer slots (layers the printer can hold ahead of the one exposing).
    pub slots: u32,
    /// Largest frame payload the printer accepts, bytes.
    pub max_payload: u32,
    /// Frames the printer can buffer in flight.
    pub window: u32,
    /// Random value chosen at every boot; a change means the printer restarted.
    pub boot_id: u64,
}

impl Capabilities {
    /// The `cap:` line.
    pub fn to_line(&self) -> String {
        format!(
            "cap: proto={} fw={} printer={} res={}x{} pitch_um={}x{} z_mm={} slots={} max_payload={} window={} boot={:016x}",
            self.proto,
            self.firmware,
            self.printer,
            self.resolution.0,
            self.resolution.1,
            self.pitch_um.0,
            self.pitch_um.1,
            self.z_max_mm,
            self.slots,
            self.max_payload,
            self.window,
            self.boot_id
        )
    }

    /// Parse a `cap:` line.
    pub fn parse(line: &str) -> Option<Self> {
        let rest = line.strip_prefix("cap:")?;
        let kv = |key: &str| {
            rest.split_ascii_whitespace().find_map(|w| w.strip_prefix(key).and_then(|v| v.strip_prefix('=')))
        };
        let (rx, ry) = kv("res")?.split_once('x')?;
        // `<x>x<y>`, or one number for square pixels.
        let pitch = kv("pitch_um")?;
        let (px, py) = pitch.split_once('x').unwrap_or((pitch, pitch));
        Some(Capabilities {
            proto: kv("proto")?.parse().ok()?,
            firmware: kv("fw").unwrap_or("?").to_string(),
            printer: kv("printer").unwrap_or("?").to_string(),
            resolution: (rx.parse().ok()?, ry.parse().ok()?),
            pitch_um: (px.parse().ok()?, py.parse().ok()?),
            z_max_mm: kv("z_mm")?.parse().ok()?,
            slots: kv("slots")?.parse().ok()?,
            max_payload: kv("max_payload")?.parse().ok()?,
            window: kv("window").and_then(|v| v.parse().ok()).unwrap_or(4),
            boot_id: u64::from_str_radix(kv("boot")?, 16).ok()?,
        })
    }
}

/// What the board is doing with the job it holds, as its `status:` line says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoardState {
    /// No job.
    Idle,
    /// Exposing layers.
    Printing,
    /// Paused by the host (`M6005`).
    Paused,
    /// Stopped for a physical reason; goes on when cleared.
    Fault,
    /// Every layer exposed.
    Finished,
    /// Cancelled (`M6007`).
    Cancelled,
}

impl BoardState {
    /// The word on the `status:` line.
    pub fn as_str(self) -> &'static str {
        match self {
            BoardState::Idle => "idle",
            BoardState::Printing => "printing",
            BoardState::Paused => "paused",
            BoardState::Fault => "fault",
            BoardState::Finished => "finished",
            BoardState::Cancelled => "cancelled",
        }
    }

    /// The state a `status:` line's word names, `None` for a word the protocol does not have.
    pub fn parse(word: &str) -> Option<BoardState> {
        [
            BoardState::Idle,
            BoardState::Printing,
            BoardState::Paused,
            BoardState::Fault,
            BoardState::Finished,
            BoardState::Cancelled,
        ]
        .into_iter()
        .find(|s| s.as_str() == word)
    }
}

impl std::fmt::Display for BoardState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PartialEq<&str> for BoardState {
    fn eq(&self, word: &&str) -> bool {
        self.as_str() == *word
    }
}

/// The printer's job state (reply to `M6003`).
#[derive(Debug, Clone, PartialEq)]
pub struct StatusReply {
    /// Id of the job the printer holds, if any.
    pub job: Option<String>,
    /// What the board is doing with it.
    pub state: BoardState,
    /// Number of layers in the job.
    pub layers: u32,
    /// Last layer fully executed (exposed and lifted).
    pub last_finished: Option<u32>,
    /// Next layer index the printer will accept.
    pub next: u32,
    /// Free layer slots.
    pub free: u32,
}

impl StatusReply {
    /// The `status:` line.
    pub fn to_line(&self) -> String {
        let opt = |v: Option<u32>| v.map_or("-".to_string(), |v| v.to_string());
        format!(
            "status: job={} state={} layers={} last={} next={} free={}",
            self.job.as_deref().unwrap_or("-"),
            self.state,
            self.layers,
            opt(self.last_finished),
            self.next,
            self.free
        )
    }

    /// Parse a `status:` line.
    pub fn parse(line: &str) -> Option<Self> {
        let rest = line.strip_prefix("status:")?;
        let kv = |key: &str| {
            rest.split_ascii_whitespace().find_map(|w| w.strip_prefix(key).and_then(|v| v.strip_prefix('=')))
        };
        let opt = |v: &str| if v == "-" { None } else { Some(v.to_string()) };
        Some(StatusReply {
            job: opt(kv("job")?),
            state: BoardState::parse(kv("state")?)?,
            layers: kv("layers")?.parse().ok()?,
            last_finished: opt(kv("last")?).map(|v| v.parse()).transpose().ok()?,
            next: kv("next")?.parse().ok()?,
            free: kv("free")?.parse().ok()?,
        })
    }
}

/// One line from the printer, classified.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum PrinterMsg {
    /// `ok`: the last command line was consumed.
    Ok,
    /// `Resend: <n>` (or `rs <n>`): resend from line n.
    Resend(u32),
    /// `busy: …` / `echo:busy: …`: still working, keep waiting.
    Busy,
    /// `wait`: idle, the printer waits for a command.
    Wait,
    /// `Error:fault <reason>`: the printer stopped for a physical reason and paused the job.
    Fault(String),
    /// `Error:transfer timeout`: the host went quiet mid-layer for 5 s; it follows the
    /// `layer_abort` it explains and answers no command.
    TransferTimeout,
    /// `Error:<text>` other than a fault: the command (or line) was refused.
    Error(String),
    /// `echo:<text>`.
    Echo(String),
    /// `start`: the printer (re)booted.
    Start,
    /// `cap: …`.
    Caps(Capabilities),
    /// `status: …`.
    Status(StatusReply),
    /// `ack <seq> <have>`: frame seq arrived intact; the first `have` bytes of the layer are complete.
    Ack {
        /// Sequence id of the acknowledged frame.
        seq: u16,
        /// Contiguous bytes received from the start of the layer.
        have: u32,
    },
    /// `nak <seq> <have>`: frame seq failed its CRC (or was refused); resend it.
    Nak {
        /// Sequence id of the refused frame.
        seq: u16,
        /// Contiguous bytes received from the start of the layer.
        have: u32,
    },
    /// `layer_ok <k>`: layer k verified (whole-layer CRC) and stored in a slot.
    LayerOk(u32),
    /// `layer_bad <k> <reason>`: layer k failed verification and was discarded.
    LayerBad(u32, String),
    /// `layer_abort <k>`: the transfer of layer k was abandoned (abort frame or timeout).
    LayerAbort(u32),
    /// `layer_start <k>`: layer k began executing.
    LayerStart(u32),
    /// `layer_done <k> free=<n>`: layer k was exposed and lifted; n slots are free.
    LayerDone {
        /// Layer index.
        index: u32,
        /// Free slots after the layer left its slot.
        free: u32,
    },
    /// `job_done <id>`: the last layer of the job finished.
    JobDone(String),
    /// Anything else (kept for logging).
    Other(String),
}

impl PrinterMsg {
    /// Classify one received line (without newline).
    pub fn parse(line: &str) -> PrinterMsg {
        let line = line.trim();
        let num = |s: &str| s.trim().parse::<u32>().ok();
        if line == "ok" || line.starts_with("ok ") {
            return PrinterMsg::Ok;
        }
        if let Some(n) = line.strip_prefix("Resend:").or_else(|| line.strip_prefix("rs ")).and_then(num) {
            return PrinterMsg::Resend(n);
        }
        if line.starts_with("busy:") || line.starts_with("echo:busy:") {
            return PrinterMsg::Busy;
        }
        if line == "wait" {
            return PrinterMsg::Wait;
        }
        if line == "start" {
            return PrinterMsg::Start;
        }
        if let Some(e) = line.strip_prefix("Error:") {
            return match e.strip_prefix("fault ") {
                Some(reason) => PrinterMsg::Fault(reason.to_string()),
                None if e.trim() == "transfer timeout" => PrinterMsg::TransferTimeout,
                None => PrinterMsg::Error(e.trim().to_string()),
            };
        }
        if let Some(e) = line.strip_prefix("echo:") {
            return PrinterMsg::Echo(e.to_string());
        }
        if line.starts_with("cap:") {
            if let Some(c) = Capabilities::parse(line) {
                return PrinterMsg::Caps(c);
            }
        }
        if line.starts_with("status:") {
            if let Some(s) = StatusReply::parse(line) {
                return PrinterMsg::Status(s);
            }
        }
        let mut w = line.split_ascii_whitespace();
        let parsed = match (w.next(), w.next(), w.next()) {
            (Some("ack"), Some(s), Some(h)) => {
                s.parse().ok().zip(num(h)).map(|(seq, have)| PrinterMsg::Ack { seq, have })
            }
            (Some("nak"), Some(s), Some(h)) => {
                s.parse().ok().zip(num(h)).map(|(seq, have)| PrinterMsg::Nak { seq, have })
            }
            (Some("layer_ok"), Some(k), _) => num(k).map(PrinterMsg::LayerOk),
            (Some("layer_bad"), Some(k), r) => {
                num(k).map(|k| PrinterMsg::LayerBad(k, r.unwrap_or("").to_string()))
            }
            (Some("layer_abort"), Some(k), _) => num(k).map(PrinterMsg::LayerAbort),
            (Some("layer_start"), Some(k), _) => num(k).map(PrinterMsg::LayerStart),
            (Some("layer_done"), Some(k), Some(f)) => num(k)
                .zip(f.strip_prefix("free=").and_then(num))
                .map(|(index, free)| PrinterMsg::LayerDone { index, free }),
            (Some("job_done"), Some(id), _) => Some(PrinterMsg::JobDone(id.to_string())),
            _ => None,
        };
        parsed.unwrap_or_else(|| PrinterMsg::Other(line.to_string()))
    }
}

/// The motion and exposure parameters of a layer announcement (`M6001`), without the mask.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LayerAnnounce {
    /// Layer index.
    pub index: u32,
    /// Mask bytes.
    pub size: u32,
    /// Payload bytes per frame for this layer (every frame but the last is full).
    pub frame_payload: u32,
    /// CRC-32 of the whole mask.
    pub crc: u32,
    /// Layer top, mm.
    pub z_mm: f32,
    /// Exposure, s.
    pub exposure_s: f32,
    /// Light-off delay, s.
    pub light_off_delay_s: f32,
    /// Lift distance, mm.
    pub lift_mm: f32,
    /// Lift speed, mm/min.
    pub lift_speed_mm_min: f32,
    /// Retract speed, mm/min.
    pub retract_speed_mm_min: f32,
    /// Light PWM.
    pub pwm: u8,
}

impl LayerAnnounce {
    /// The `M6001` command (without line number).
    pub(crate) fn to_command(&self) -> String {
        let mut s = String::with_capacity(96);
        let _ = write!(
            s,
            "M6001 L{} S{} F{} C{:08x} Z{} E{} D{} H{} U{} R{} P{}",
            self.index,
            self.size,
            self.frame_payload,
            self.crc,
            self.z_mm,
            self.exposure_s,
            self.light_off_delay_s,
            self.lift_mm,
            self.lift_speed_mm_min,
            self.retract_speed_mm_min,
            self.pwm
        );
        s
    }

    /// Read an `M6001` command's words.
    pub(crate) fn from_words(w: &CommandWords<'_>) -> Result<Self, WordError> {
        let code = w.code.to_string();
        let crc = w.get('C').ok_or_else(|| WordError::Missing { code: code.clone(), letter: 'C' })?;
        Ok(LayerAnnounce {
            index: w.req('L')?,
            size: w.req('S')?,
            frame_payload: w.req('F')?,
            crc: u32::from_str_radix(crc, 16).map_err(|_| WordError::Invalid {
                code,
                letter: 'C',
                value: crc.to_string(),
            })?,
            z_mm: w.req('Z')?,
            exposure_s: w.req('E')?,
            light_off_delay_s: w.req('D')?,
            lift_mm: w.req('H')?,
            lift_speed_mm_min: w.req('U')?,
            retract_speed_mm_min: w.req('R')?,
            pwm: w.req('P')?,
        })
    }
}

/// Seconds a layer takes on the printer: light-off delay + exposure + lift up + retract down.
pub(crate) fn layer_duration_s(
    light_off: f32,
    exposure: f32,
    lift_mm: f32,
    lift_speed: f32,
    retract_speed: f32,
) -> f64 {
    let mv = |speed: f32| if speed > 0.0 { lift_mm as f64 / speed as f64 * 60.0 } else { 0.0 };
    light_off.max(0.0) as f64 + exposure.max(0.0) as f64 + mv(lift_speed) + mv(retract_speed)
}

/// Fletcher-16 over the frame header bytes after the token.
pub(crate) fn fletcher16(data: &[u8]) -> u16 {
    let (mut a, mut b) = (0u16, 0u16);
    for &x in data {
        a = (a + x as u16) % 255;
        b = (b + a) % 255;
    }
    (b << 8) | a
}

/// A decoded frame header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct FrameHeader {
    /// Sequence id of this transmission (every send, including a resend, takes a new one).
    pub seq: u16,
    /// `FRAME_DATA` or `FRAME_ABORT`.
    pub kind: u8,
    /// Byte offset of the payload within the layer.
    pub offset: u32,
    /// Payload length.
    pub len: u16,
}

/// Append one frame (header, payload, CRC-32) to `out`.
pub(crate) fn encode_frame(out: &mut Vec<u8>, seq: u16, kind: u8, offset: u32, payload: &[u8]) {
    let start = out.len();
    out.extend_from_slice(&FRAME_TOKEN);
    out.extend_from_slice(&seq.to_le_bytes());
    out.push(kind);
    out.push(0);
    out.extend_from_slice(&offset.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    let cs = fletcher16(&out[start + 2..start + 12]);
    out.extend_from_slice(&cs.to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
}

/// Decode a 14-byte header; `None` when the token or header checksum is wrong.
pub(crate) fn decode_header(h: &[u8]) -> Option<FrameHeader> {
    if h.len() < FRAME_HEADER_LEN || h[..2] != FRAME_TOKEN {
        return None;
    }
    let cs = u16::from_le_bytes([h[12], h[13]]);
    if fletcher16(&h[2..12]) != cs {
        return None;
    }
    Some(FrameHeader {
        seq: u16::from_le_bytes([h[2], h[3]]),
        kind: h[4],
        offset: u32::from_le_bytes([h[6], h[7], h[8], h[9]]),
        len: u16::from_le_bytes([h[10], h[11]]),
    })
}

/// What the printer-side byte parser produced.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Inbound {
    /// A text line (command mode only), without newline.
    Line(String),
    /// A frame whose header and payload CRC verified.
    Frame(FrameHeader, Vec<u8>),
    /// A frame with a valid header whose payload failed its CRC.
    BadFrame(FrameHeader),
}

/// Printer-side incremental parser: splits the byte stream into command lines and frames.
///
/// In command mode, bytes up to `\n` form a line, unless the line holds a non-ASCII byte (noise,
/// dropped). A frame token is recognised in both modes. In binary mode (a layer transfer is
/// open), bytes outside a frame are discarded until the next token.
#[derive(Debug, Default)]
pub(crate) struct InboundParser {
    buf: Vec<u8>,
    /// True while a layer transfer is open: no text lines are recognised.
    pub binary: bool,
    /// Largest payload accepted; larger lengths mean a corrupt header.
    pub max_payload: usize,
    /// Bytes discarded as noise (statistics).
    pub noise_bytes: u64,
}

impl InboundParser {
    /// A parser accepting payloads up to `max_payload`.
    pub fn new(max_payload: usize) -> Self {
        InboundParser { max_payload, ..Default::default() }
    }

    /// Forget any partial line or frame (new connection).
    pub fn reset(&mut self) {
        self.buf.clear();
        self.binary = false;
    }

    /// Feed received bytes.
    pub fn push(&mut self, data: &[u8]) {
        self.buf.extend_from_slice(data);
    }

    /// Take the next complete item, if any. Call until `None` after every `push`.
    pub(crate) fn next_item(&mut self) -> Option<Inbound> {
        loop {
            let tok = self.buf.iter().position(|&b| b == FRAME_TOKEN[0]);
            if !self.binary {
                let nl = self.buf.iter().position(|&b| b == b'\n');
                match (nl, tok) {
                    (Some(nl), t) if t.is_none_or(|t| nl < t) => {
                        let raw: Vec<u8> = self.buf.drain(..=nl).collect();
                        if raw
                            .iter()
                            .any(|&b| b >= 0x80 || (b < 0x20 && b != b'\n' && b != b'\r' && b != b'\t'))
                        {
                            self.noise_bytes += raw.len() as u64;
                            continue;
                        }
                        let s = String::from_utf8_lossy(&raw).trim().to_string();
                        if s.is_empty() {
                            continue;
                        }
                        return Some(Inbound::Line(s));
                    }
                    (_, Some(t)) => {
                        // Text before a token is a line cut short by noise: drop it.
                        self.noise_bytes += t as u64;
                        self.buf.drain(..t);
                    }
                    _ => {
                        if self.buf.len() > 4096 {
                            self.noise_bytes += self.buf.len() as u64;
                            self.buf.clear();
                        }
                        return None;
                    }
                }
            } else {
                match tok {
                    Some(t) => {
                        self.noise_bytes += t as u64;
                        self.buf.drain(..t);
                    }
                    None => {
                        self.noise_bytes += self.buf.len() as u64;
                        self.buf.clear();
                        return None;
                    }
                }
            }
            // buf starts with 0xB5.
            if self.buf.len() < FRAME_HEADER_LEN {
                if self.buf.len() >= 2 && self.buf[1] != FRAME_TOKEN[1] {
                    self.drop_one();
                    continue;
                }
                return None;
            }
            let Some(h) = decode_header(&self.buf[..FRAME_HEADER_LEN]) else {
                self.drop_one();
                continue;
            };
            if h.len as usize > self.max_payload || (h.kind != FRAME_DATA && h.kind != FRAME_ABORT) {
                self.drop_one();
                continue;
            }
            let total = FRAME_HEADER_LEN + h.len as usize + FRAME_TRAILER_LEN;
            if self.buf.len() < total {
                return None;
            }
            let payload = self.buf[FRAME_HEADER_LEN..FRAME_HEADER_LEN + h.len as usize].to_vec();
            let t = &self.buf[total - 4..total];
            let crc = u32::from_le_bytes([t[0], t[1], t[2], t[3]]);
            self.buf.drain(..total);
            return Some(if crc32fast::hash(&payload) == crc {
                Inbound::Frame(h, payload)
            } else {
                Inbound::BadFrame(h)
            });
        }
    }

    /// Drop a frame whose bytes stopped coming before it was complete (its sender died or was
    /// stopped mid-frame); true if there was one. Left in place, it would take the next host's
    /// handshake, up to `max_payload` bytes of it, for the rest of its payload.
    pub(crate) fn drop_partial_frame(&mut self) -> bool {
        if self.buf.first() != Some(&FRAME_TOKEN[0]) {
            return false;
        }
        self.noise_bytes += self.buf.len() as u64;
        self.buf.clear();
        true
    }

    fn drop_one(&mut self) {
        self.noise_bytes += 1;
        self.buf.drain(..1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbered_line_round_trips_and_detects_a_flipped_bit() {
        let l = numbered_line(7, "M6001 L3 S10");
        assert_eq!(parse_command_line(&l), ParsedLine::Numbered { n: 7, cmd: "M6001 L3 S10" });
        let mut b = l.into_bytes();
        b[6] ^= 0x04;
        let bad = String::from_utf8(b).unwrap();
        assert!(matches!(parse_command_line(&bad), ParsedLine::Corrupt(_)));
        assert_eq!(parse_command_line("G28"), ParsedLine::Plain("G28"));
    }

    #[test]
    fn every_single_bit_flip_of_a_numbered_line_is_caught() {
        // The held-out run's failure: `N1303` became `O1303` and was run as a plain command.
        let l = numbered_line(1303, "M6001 L1303 S73211 P4096 C3735928559 Z65.150 E2.500");
        for i in 0..l.len() {
            for bit in 0..8 {
                let mut b = l.clone().into_bytes();
                b[i] ^= 1 << bit;
                let Ok(bad) = String::from_utf8(b) else { continue };
                if !bad.contains('\n') {
                    let p = parse_command_line(&bad);
                    assert!(
                        matches!(p, ParsedLine::Corrupt(_)),
                        "byte {i} bit {bit}: {bad:?} parsed as {p:?}"
                    );
                    continue;
                }
                // A newline splits the line in two: the numbered part lost its checksum (corrupt),
                // the rest is unnumbered noise the printer asks again for.
                for part in bad.split('\n').filter(|p| !p.trim().is_empty()) {
                    let p = parse_command_line(part);
                    assert!(
                        matches!(p, ParsedLine::Corrupt(_) | ParsedLine::Plain(_)),
                        "byte {i} bit {bit}: {part:?} parsed as {p:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn frames_survive_interleaving_and_corruption_is_reported() {
        let mut bytes = b"N1 M105*39\n".to_vec();
        let payload: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 251) as u8).collect();
        encode_frame(&mut bytes, 5, FRAME_DATA, 4096, &payload);
        let mut bad = Vec::new();
        encode_frame(&mut bad, 6, FRAME_DATA, 0, &payload);
        bad[FRAME_HEADER_LEN + 10] ^= 1;
        bytes.extend_from_slice(&bad);
        let mut p = InboundParser::new(4096);
        // Feed in awkward pieces.
        for c in bytes.chunks(13) {
            p.push(c);
        }
        assert_eq!(p.next_item(), Some(Inbound::Line("N1 M105*39".into())));
        match p.next_item() {
            Some(Inbound::Frame(h, d)) => {
                assert_eq!((h.seq, h.offset, h.len), (5, 4096, 1000));
                assert_eq!(d, payload);
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(p.next_item(), Some(Inbound::BadFrame(h)) if h.seq == 6));
        assert_eq!(p.next_item(), None);
    }

    #[test]
    fn a_corrupt_header_resyncs_on_the_next_frame() {
        let mut bytes = Vec::new();
        encode_frame(&mut bytes, 1, FRAME_DATA, 0, &[1, 2, 3]);
        bytes[8] ^= 0x10;
        encode_frame(&mut bytes, 2, FRAME_DATA, 3, &[4, 5, 6]);
        let mut p = InboundParser::new(4096);
        p.binary = true;
        p.push(&bytes);
        assert!(matches!(p.next_item(), Some(Inbound::Frame(h, _)) if h.seq == 2));
    }

    #[test]
    fn printer_lines_classify() {
        assert_eq!(PrinterMsg::parse("Resend: 12"), PrinterMsg::Resend(12));
        assert_eq!(PrinterMsg::parse("ack 3 8192"), PrinterMsg::Ack { seq: 3, have: 8192 });
        assert_eq!(PrinterMsg::parse("layer_done 4 free=2"), PrinterMsg::LayerDone { index: 4, free: 2 });
        assert_eq!(PrinterMsg::parse("Error:fault resin low"), PrinterMsg::Fault("resin low".into()));
        let caps = Capabilities {
            proto: 1,
            firmware: "x".into(),
            printer: "p".into(),
            resolution: (11520, 5120),
            pitch_um: (19.0, 24.0),
            z_max_mm: 260.0,
            slots: 4,
            max_payload: 4096,
            window: 8,
            boot_id: 0xdead,
        };
        assert_eq!(PrinterMsg::parse(&caps.to_line()), PrinterMsg::Caps(caps.clone()));
        let square = caps.to_line().replace("pitch_um=19x24", "pitch_um=50");
        let PrinterMsg::Caps(sq) = PrinterMsg::parse(&square) else { panic!("{square}") };
        assert_eq!(sq.pitch_um, (50.0, 50.0));
        let st = StatusReply {
            job: Some("j1".into()),
            state: BoardState::Printing,
            layers: 9,
            last_finished: None,
            next: 3,
            free: 1,
        };
        assert_eq!(PrinterMsg::parse(&st.to_line()), PrinterMsg::Status(st));
    }
}
