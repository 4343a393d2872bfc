//! A mock Marlin motion board on a pty, for the `direct` driver's tests and the demo.
//!
//! It checks line numbers and checksums like Marlin (`Error:…` + `Resend: n` + `ok`), queues `G1`
//! moves on its own clock (× time scale) and answers `M400` / `G28` only when they are done (with
//! `echo:busy: processing` every keep-alive interval meanwhile). At light-on (a configurable
//! pair, `M106 S255` / `M107` by default) it reads the file-backed framebuffer, un-packs it to 8-bit
//! panel pixels and remembers their CRC-32 and the plate's *current* Z (mid-move if the host did
//! not wait); at light-off it journals one [`JournalEntry`] per exposure, its `exposure` the time
//! the light was on (÷ time scale), however many light-ons it took. With a command log it appends
//! every line it takes, so a test can act at the instant a command arrives.

use crate::printer::faults::{fault_list, FaultListError};

use super::framebuffer::{FbGeometry, FrameLayout, Framebuffer};
use crate::printer::journal::{self, JournalEntry};
use crate::printer::lampshade::mock::MockError;
use crate::printer::lampshade::protocol::{parse_command_line, CommandWords, ParsedLine};
use crate::printer::pty::{MockThread, Pty, PtyError};
use nix::poll::{PollFd, PollFlags, PollTimeout};
use std::collections::VecDeque;
use std::fs::File;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Faults the board injects; each layer-triggered one fires once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BoardFaults {
    /// Hang up (a new pty behind the same link, the board reset) on the first line after the
    /// light-off of exposure K.
    pub disconnect_at: Option<u32>,
    /// Hang up (the board reset, its light off) [`LIT_CUT_S`] board seconds into exposure K.
    pub disconnect_lit: Option<u32>,
    /// Hang up on the light-on of exposure K: the light goes on, its `ok` never goes out.
    pub disconnect_on_light: Option<u32>,
    /// Stop with `Error:Printer stopped …` after the light-off of exposure K, until `M999`.
    pub error_at: Option<u32>,
    /// Probability that an `ok` is not sent.
    pub drop_ok: f64,
    /// Probability that a received bit is flipped.
    pub bit_error: f64,
}

impl BoardFaults {
    /// Parse `disconnect-at=K,disconnect-lit=K,disconnect-on-light=K,error-at=K,drop-ok=P,bit-error=P`.
    pub fn parse(s: &str) -> Result<BoardFaults, FaultListError> {
        let mut f = BoardFaults::default();
        for item in fault_list(s) {
            let item = item?;
            match item.name {
                "disconnect-at" => f.disconnect_at = Some(item.layer()?),
                "disconnect-lit" => f.disconnect_lit = Some(item.layer()?),
                "disconnect-on-light" => f.disconnect_on_light = Some(item.layer()?),
                "error-at" => f.error_at = Some(item.layer()?),
                "drop-ok" => f.drop_ok = item.probability()?,
                "bit-error" => f.bit_error = item.probability()?,
                _ => {
                    return Err(item.unknown(
                        "for the direct board; known: disconnect-at, disconnect-lit, disconnect-on-light, \
                         error-at, drop-ok, bit-error",
                    ))
                }
            }
        }
        Ok(f)
    }
}

/// How to run a mock board.
#[derive(Debug, Clone)]
pub struct BoardOptions {
    /// Where to put the symlink to the pty slave.
    pub link: PathBuf,
    /// Multiplies every motion time; exposures are journaled divided by it. Must be > 0.
    pub time_scale: f64,
    /// One JSON line per exposure is appended here.
    pub journal: Option<PathBuf>,
    /// Every command received (line number and checksum stripped) is appended here, one a line.
    pub command_log: Option<PathBuf>,
    /// The file-backed framebuffer read at light-on (created, sparse, when missing).
    pub framebuffer: Option<PathBuf>,
    /// Its geometry.
    pub fb_geometry: Option<FbGeometry>,
    /// Panel pixels (x, y): how the framebuffer un-packs.
    pub panel: (u32, u32),
    /// Command that turns the light on.
    pub light_on: String,
    /// Command that turns the light off.
    pub light_off: String,
    /// Faults.
    pub faults: BoardFaults,
    /// Seed of the fault RNG.
    pub seed: u64,
    /// `echo:busy:` interval while a motion blocks (Marlin: 2 s), real time.
    pub keepalive: Duration,
    /// Homing speed, mm/min.
    pub homing_speed: f64,
}

impl BoardOptions {
    /// Defaults: time scale 1, `M106 S255` / `M107`, no framebuffer, no faults.
    pub fn new(link: impl Into<PathBuf>) -> BoardOptions {
        BoardOptions {
            link: link.into(),
            time_scale: 1.0,
            journal: None,
            command_log: None,
            framebuffer: None,
            fb_geometry: None,
            panel: (0, 0),
            light_on: "M106 S255".into(),
            light_off: "M107".into(),
            faults: BoardFaults::default(),
            seed: 1,
            keepalive: Duration::from_secs(2),
            homing_speed: 600.0,
        }
    }
}

/// What a running board counted.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BoardStats {
    /// Exposures journaled.
    pub exposures: u32,
    /// Lines answered with `Resend:`.
    pub resends_requested: u32,
    /// `ok`s dropped by the fault.
    pub oks_dropped: u32,
    /// Bits flipped by the fault.
    pub bits_flipped: u64,
    /// Hang-ups performed.
    pub disconnects: u32,
    /// `busy:` keep-alives sent.
    pub busy_sent: u32,
    /// Longest wait from the `ok` of a motion wait (`M400`) to the next light-on, board seconds
    /// (÷ time scale; includes the layer's light-off delay the host waits on purpose).
    pub max_wait_move_to_light_s: f64,
    /// Longest wait from the `ok` of a light-off to the host's next command, board seconds.
    pub max_wait_after_light_off_s: f64,
    /// Exposures whose framebuffer changed between light-on and light-off.
    pub changed_while_lit: u32,
}

/// Why a mock board could not start.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    /// The pty or its link.
    #[error(transparent)]
    Pty(#[from] PtyError),
    /// The journal or the board's thread.
    #[error(transparent)]
    Mock(#[from] MockError),
    /// The framebuffer file or its geometry.
    #[error("{0}")]
    Framebuffer(String),
}

/// A running mock board; stops when dropped.
pub struct MockBoard {
    stats: Arc<Mutex<BoardStats>>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    thread: MockThread,
}

impl MockBoard {
    /// Make the pty, place the link and start the board thread.
    pub fn spawn(o: BoardOptions) -> Result<MockBoard, BoardError> {
        if !(o.time_scale > 0.0 && o.time_scale.is_finite()) {
            return Err(BoardError::Framebuffer(format!("time scale {} must be > 0", o.time_scale)));
        }
        let panel = match (&o.framebuffer, o.fb_geometry) {
            (Some(path), Some(g)) => Some(open_fb(path, g, o.panel)?),
            (Some(path), None) => {
                return Err(BoardError::Framebuffer(format!(
                    "{}: a file-backed framebuffer needs its geometry (--fb-geometry WxHxBPP)",
                    path.display()
                )))
            }
            _ => None,
        };
        let append = |p: &Option<PathBuf>| match p {
            Some(p) => std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map(Some)
                .map_err(|e| MockError::Journal { path: p.clone(), detail: e.to_string() }),
            None => Ok(None),
        };
        let (journal_file, command_file) = (append(&o.journal)?, append(&o.command_log)?);
        let pty = Pty::open(&o.link)?;
        let stats = Arc::new(Mutex::new(BoardStats::default()));
        let journal = Arc::new(Mutex::new(Vec::new()));
        let mut b = Board::new(o.clone(), pty, panel, journal_file, stats.clone(), journal.clone());
        b.command_file = command_file;
        let thread = MockThread::spawn("mock-board", &o.link, move |stop| b.run(stop))
            .map_err(|e| MockError::Thread(e.to_string()))?;
        Ok(MockBoard { stats, journal, thread })
    }

    /// The symlink a host opens.
    pub fn link(&self) -> &Path {
        self.thread.link()
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> BoardStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// The exposures so far.
    pub fn journal(&self) -> Vec<JournalEntry> {
        self.journal.lock().map(|j| j.clone()).unwrap_or_default()
    }

    /// True while the board thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.is_running()
    }

    /// Stop the board and remove its link.
    pub fn stop(&mut self) {
        self.thread.stop();
    }
}

/// The framebuffer file (made, sparse, when missing) and how it un-packs to the panel.
fn open_fb(path: &Path, g: FbGeometry, panel: (u32, u32)) -> Result<(Framebuffer, FrameLayout), BoardError> {
    let fail = |e: String| BoardError::Framebuffer(format!("{}: {e}", path.display()));
    if !path.exists() {
        let f = File::create(path).map_err(|e| fail(e.to_string()))?;
        f.set_len(g.frame_len() as u64).map_err(|e| fail(e.to_string()))?;
    }
    let layout = FrameLayout::new(panel, g).map_err(|e| fail(e.to_string()))?;
    let fb =
        Framebuffer::open(path, Some(&g.describe())).map_err(|e| BoardError::Framebuffer(e.to_string()))?;
    Ok((fb, layout))
}

/// A queued Z move.
#[derive(Clone, Copy)]
struct Segment {
    t0: Instant,
    t1: Instant,
    z0: f64,
    z1: f64,
}

struct Lit {
    at: Instant,
    z: f32,
    crc: u32,
}

struct Board {
    o: BoardOptions,
    pty: Pty,
    panel: Option<(Framebuffer, FrameLayout)>,
    frame: Vec<u8>,
    pixels: Vec<u8>,
    journal_file: Option<File>,
    command_file: Option<File>,
    stats_out: Arc<Mutex<BoardStats>>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    stats: BoardStats,
    rng: fastrand::Rng,
    bits_to_next_error: u64,
    inbuf: Vec<u8>,
    last_line: u32,
    relative: bool,
    feed: f64,
    /// Z at the end of the last queued move.
    planned_z: f64,
    segments: VecDeque<Segment>,
    /// A command waiting for the moves to finish: its name and when it began.
    blocking: Option<&'static str>,
    last_busy: Instant,
    lit: Option<Lit>,
    stopped: bool,
    job: String,
    armed_disconnect: bool,
    /// Fired: disconnect-at, error-at, disconnect-lit, disconnect-on-light.
    fired: [bool; 4],
    motion_ok_at: Option<Instant>,
    light_off_ok_at: Option<Instant>,
}

/// Board seconds into an exposure at which `disconnect-lit` hangs up.
pub(crate) const LIT_CUT_S: f64 = 0.5;

const STOPPED: &str = "Printer stopped due to errors. Fix the error and use M999 to restart.";

impl Board {
    fn new(
        o: BoardOptions,
        pty: Pty,
        panel: Option<(Framebuffer, FrameLayout)>,
        journal_file: Option<File>,
        stats_out: Arc<Mutex<BoardStats>>,
        journal: Arc<Mutex<Vec<JournalEntry>>>,
    ) -> Board {
        let rng = fastrand::Rng::with_seed(o.seed);
        let mut b = Board {
            pty,
            panel,
            frame: Vec::new(),
            pixels: Vec::new(),
            journal_file,
            command_file: None,
            stats_out,
            journal,
            stats: BoardStats::default(),
            rng,
            bits_to_next_error: u64::MAX,
            inbuf: Vec::new(),
            last_line: 0,
            relative: false,
            feed: 300.0,
            planned_z: 0.0,
            segments: VecDeque::new(),
            blocking: None,
            last_busy: Instant::now(),
            lit: None,
            stopped: false,
            job: String::new(),
            armed_disconnect: false,
            fired: [false; 4],
            motion_ok_at: None,
            light_off_ok_at: None,
            o,
        };
        b.bits_to_next_error = b.draw_error_gap();
        b
    }

    fn run(&mut self, stop: &AtomicBool) {
        self.say("start");
        let mut buf = vec![0u8; 4096];
        while !stop.load(Ordering::Relaxed) {
            self.publish();
            if self
                .lit
                .as_ref()
                .is_some_and(|l| l.at.elapsed().as_secs_f64() >= LIT_CUT_S * self.o.time_scale)
                && self.o.faults.disconnect_lit == Some(self.stats.exposures)
                && !self.fired[2]
            {
                self.fired[2] = true;
                self.disconnect();
            }
            if let Some(what) = self.blocking {
                let now = Instant::now();
                let end = self.motion_end();
                if now >= end {
                    self.blocking = None;
                    self.segments.clear();
                    if what == "M400" {
                        self.motion_ok_at = Some(now);
                    }
                    self.ok();
                } else {
                    if now.duration_since(self.last_busy) >= self.o.keepalive {
                        self.say("echo:busy: processing");
                        self.stats.busy_sent += 1;
                        self.last_busy = now;
                    }
                    std::thread::sleep((end - now).min(Duration::from_millis(5)));
                    continue;
                }
            }
            // Lines already read are handled before reading more (Marlin's command queue).
            if self.handle_buffered() {
                continue;
            }
            let ready = {
                let mut fds = [PollFd::new(self.pty.master.as_fd(), PollFlags::POLLIN)];
                nix::poll::poll(&mut fds, PollTimeout::from(10u16)).unwrap_or(0) > 0
                    && fds[0].revents().is_some_and(|r| r.contains(PollFlags::POLLIN))
            };
            if !ready {
                continue;
            }
            let n = match nix::unistd::read(&self.pty.master, &mut buf) {
                Ok(n) => n,
                Err(nix::errno::Errno::EAGAIN) | Err(nix::errno::Errno::EINTR) => continue,
                Err(_) => {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
            };
            self.inject_bit_errors(&mut buf[..n]);
            self.inbuf.extend_from_slice(&buf[..n]);
        }
        self.publish();
    }

    /// Handle one complete line from the input buffer; false when there is none.
    fn handle_buffered(&mut self) -> bool {
        let Some(nl) = self.inbuf.iter().position(|&b| b == b'\n') else {
            if self.inbuf.len() > 4096 {
                self.inbuf.clear();
            }
            return false;
        };
        let raw: Vec<u8> = self.inbuf.drain(..=nl).collect();
        let line = String::from_utf8_lossy(&raw).trim().to_string();
        if !line.is_empty() {
            self.handle_line(&line);
        }
        true
    }

    fn publish(&self) {
        if let Ok(mut s) = self.stats_out.lock() {
            *s = self.stats.clone();
        }
    }

    fn draw_error_gap(&mut self) -> u64 {
        let p = self.o.faults.bit_error;
        if p <= 0.0 {
            return u64::MAX;
        }
        let u = self.rng.f64().max(1e-300);
        (u.ln() / (1.0 - p).ln()).floor() as u64
    }

    fn inject_bit_errors(&mut self, data: &mut [u8]) {
        if self.o.faults.bit_error <= 0.0 {
            return;
        }
        let total = data.len() as u64 * 8;
        let mut bit = 0u64;
        loop {
            let gap = self.bits_to_next_error;
            if bit + gap >= total {
                self.bits_to_next_error = gap - (total - bit);
                return;
            }
            bit += gap;
            data[(bit / 8) as usize] ^= 1 << (bit % 8);
            self.stats.bits_flipped += 1;
            bit += 1;
            self.bits_to_next_error = self.draw_error_gap();
        }
    }

    fn say(&self, line: &str) {
        let mut b = Vec::with_capacity(line.len() + 2);
        b.extend_from_slice(line.as_bytes());
        b.push(b'\n');
        self.pty.write(&b);
    }

    fn ok(&mut self) {
        if self.o.faults.drop_ok > 0.0 && self.rng.f64() < self.o.faults.drop_ok {
            self.stats.oks_dropped += 1;
            return;
        }
        self.say("ok");
    }

    fn resend(&mut self, why: &str) {
        self.stats.resends_requested += 1;
        self.say(&format!("Error:{why}, Last Line: {}", self.last_line));
        self.say(&format!("Resend: {}", self.last_line + 1));
        self.ok();
    }

    fn motion_end(&self) -> Instant {
        self.segments.back().map_or_else(Instant::now, |s| s.t1)
    }

    /// Z now, between the ends of the move under way.
    fn current_z(&self) -> f64 {
        let now = Instant::now();
        let mut z = self.planned_z;
        for s in self.segments.iter().rev() {
            if now >= s.t1 {
                break;
            }
            z = if now <= s.t0 {
                s.z0
            } else {
                let f = (now - s.t0).as_secs_f64() / (s.t1 - s.t0).as_secs_f64().max(1e-9);
                s.z0 + (s.z1 - s.z0) * f
            };
        }
        z
    }

    fn queue_move(&mut self, to: f64, feed_mm_min: f64) {
        let start = self.motion_end().max(Instant::now());
        let secs = (to - self.planned_z).abs() / feed_mm_min.max(1e-3) * 60.0 * self.o.time_scale;
        let seg =
            Segment { t0: start, t1: start + Duration::from_secs_f64(secs), z0: self.planned_z, z1: to };
        // Moves that finished are history.
        let now = Instant::now();
        while self.segments.front().is_some_and(|s| s.t1 <= now) {
            self.segments.pop_front();
        }
        self.segments.push_back(seg);
        self.planned_z = to;
    }

    fn handle_line(&mut self, line: &str) {
        if let Some(t) = self.light_off_ok_at.take() {
            let w = t.elapsed().as_secs_f64() / self.o.time_scale;
            self.stats.max_wait_after_light_off_s = self.stats.max_wait_after_light_off_s.max(w);
        }
        if self.armed_disconnect {
            self.armed_disconnect = false;
            self.disconnect();
            return;
        }
        let cmd = match parse_command_line(line) {
            ParsedLine::Corrupt(_) => return self.resend("checksum mismatch"),
            ParsedLine::Numbered { n, cmd } => {
                if let Some(w) = CommandWords::parse(cmd).filter(|w| w.code.eq_ignore_ascii_case("M110")) {
                    self.last_line = w.req('N').unwrap_or(n);
                    return self.ok();
                }
                if n != self.last_line + 1 {
                    return self.resend("Line Number is not Last Line Number+1");
                }
                self.last_line = n;
                cmd.to_string()
            }
            ParsedLine::Plain(cmd) => cmd.to_string(),
        };
        if let Some(f) = self.command_file.as_mut() {
            use std::io::Write;
            // One write per line, unbuffered: a reader sees each command as it is taken.
            let _ = f.write_all(format!("{cmd}\n").as_bytes());
        }
        self.execute(&cmd);
    }

    fn is_cmd(cmd: &str, pattern: &str) -> bool {
        let norm = |s: &str| s.split_ascii_whitespace().collect::<Vec<_>>().join(" ").to_ascii_uppercase();
        norm(cmd) == norm(pattern)
    }

    fn execute(&mut self, cmd: &str) {
        let Some(w) = CommandWords::parse(cmd) else { return self.ok() };
        let code = w.code.to_ascii_uppercase();
        if code == "M110" {
            self.last_line = w.req('N').unwrap_or(0);
            return self.ok();
        }
        if self.stopped && !matches!(code.as_str(), "M999" | "M105" | "M114" | "M115" | "M117") {
            self.say(&format!("Error:{STOPPED}"));
            return self.ok();
        }
        let on_code = self.o.light_on.split_ascii_whitespace().next().unwrap_or("").to_ascii_uppercase();
        let off_code = self.o.light_off.split_ascii_whitespace().next().unwrap_or("").to_ascii_uppercase();
        if Self::is_cmd(cmd, &self.o.light_off)
            || (code == on_code && w.get('S').is_some_and(|s| s.parse::<f64>() == Ok(0.0)))
        {
            return self.light_off();
        }
        if Self::is_cmd(cmd, &self.o.light_on) || code == on_code {
            return self.light_on();
        }
        if code == off_code {
            return self.light_off();
        }
        match code.as_str() {
            "G0" | "G1" => {
                if let Some(f) = w.get('F').and_then(|v| v.parse::<f64>().ok()).filter(|f| *f > 0.0) {
                    self.feed = f;
                }
                if let Some(z) = w.get('Z').and_then(|v| v.parse::<f64>().ok()) {
                    let to = if self.relative { self.planned_z + z } else { z };
                    self.queue_move(to, self.feed);
                }
                self.ok();
            }
            "G28" => {
                self.queue_move(0.0, self.o.homing_speed);
                self.block("G28");
            }
            "G4" => {
                let ms = w.get('P').and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0)
                    + 1e3 * w.get('S').and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
                let start = self.motion_end().max(Instant::now());
                let end = start + Duration::from_secs_f64(ms / 1e3 * self.o.time_scale);
                let z = self.planned_z;
                self.segments.push_back(Segment { t0: start, t1: end, z0: z, z1: z });
                self.block("G4");
            }
            "M400" => self.block("M400"),
            "G90" => {
                self.relative = false;
                self.ok();
            }
            "G91" => {
                self.relative = true;
                self.ok();
            }
            "M114" => {
                self.say(&format!(
                    "X:0.00 Y:0.00 Z:{:.2} E:0.00 Count X:0 Y:0 Z:{}",
                    self.planned_z,
                    (self.planned_z * 400.0).round()
                ));
                self.ok();
            }
            "M115" => {
                self.say("FIRMWARE_NAME:Marlin lampshade-mock-board SOURCE_CODE_URL:- PROTOCOL_VERSION:1.0 MACHINE_TYPE:mock-board EXTRUDER_COUNT:0");
                self.ok();
            }
            "M117" => {
                self.job = cmd.trim()[4..].trim().to_string();
                self.ok();
            }
            "M999" => {
                self.stopped = false;
                self.ok();
            }
            "M105" => self.say("ok T:25.00 /0.00"),
            "M17" | "M18" | "M84" | "M82" | "M83" => self.ok(),
            _ => {
                self.say(&format!("echo:Unknown command: \"{cmd}\""));
                self.ok();
            }
        }
    }

    fn block(&mut self, what: &'static str) {
        self.blocking = Some(what);
        self.last_busy = Instant::now();
    }

    /// CRC-32 of the 8-bit panel pixels on the framebuffer now (0 without one).
    fn screen_crc(&mut self) -> u32 {
        let Some((fb, layout)) = &self.panel else { return 0 };
        if let Err(e) = fb.read(&mut self.frame) {
            tracing::error!("mock board: {e}");
            return 0;
        }
        layout.panel_pixels(&self.frame, &mut self.pixels);
        crc32fast::hash(&self.pixels)
    }

    fn light_on(&mut self) {
        if self.lit.is_none() {
            let now = Instant::now();
            if let Some(t) = self.motion_ok_at.take() {
                let w = (now - t).as_secs_f64() / self.o.time_scale;
                self.stats.max_wait_move_to_light_s = self.stats.max_wait_move_to_light_s.max(w);
            }
            let z = self.current_z() as f32;
            let cut = self.o.faults.disconnect_on_light == Some(self.stats.exposures) && !self.fired[3];
            // Answer first: reading a 12K frame takes a while and the exposure runs on the host.
            if !cut {
                self.ok();
            }
            let crc = self.screen_crc();
            self.lit = Some(Lit { at: now, z, crc });
            if cut {
                self.fired[3] = true;
                self.disconnect();
            }
        } else {
            self.ok();
        }
    }

    /// The light goes off (by command or by a reset): journal the exposure; its index.
    fn end_exposure(&mut self, lit: Lit) -> u32 {
        let exposure = (lit.at.elapsed().as_secs_f64() / self.o.time_scale) as f32;
        if self.panel.is_some() && self.screen_crc() != lit.crc {
            self.stats.changed_while_lit += 1;
        }
        let index = self.stats.exposures;
        let entry = JournalEntry { job: self.job.clone(), index, z: lit.z, exposure, crc: lit.crc };
        journal::record(entry, self.journal_file.as_mut(), &self.journal);
        self.stats.exposures += 1;
        index
    }

    fn light_off(&mut self) {
        let Some(lit) = self.lit.take() else { return self.ok() };
        let index = self.end_exposure(lit);
        self.ok();
        self.light_off_ok_at = Some(Instant::now());
        let f = self.o.faults.clone();
        if f.error_at == Some(index) && !self.fired[1] {
            self.fired[1] = true;
            self.stopped = true;
            self.say(&format!("Error:{STOPPED}"));
        }
        if f.disconnect_at == Some(index) && !self.fired[0] {
            self.fired[0] = true;
            self.armed_disconnect = true;
        }
    }

    /// Hang up and come back as a freshly reset board behind the same link (a reset turns the
    /// light off: an exposure under way ends there, and is journaled).
    fn disconnect(&mut self) {
        self.stats.disconnects += 1;
        if let Some(lit) = self.lit.take() {
            self.end_exposure(lit);
        }
        match Pty::open(&self.o.link) {
            Ok(p) => self.pty = p, // the old pair closes here: the host sees a hang-up
            Err(e) => tracing::error!("mock board: cannot reopen its pty: {e}"),
        }
        self.inbuf.clear();
        self.last_line = 0;
        self.segments.clear();
        self.blocking = None;
        self.planned_z = 0.0;
        self.relative = false;
        self.lit = None;
        self.stopped = false;
        self.motion_ok_at = None;
        self.light_off_ok_at = None;
        self.say("start");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_and_reject_nonsense() {
        let f = BoardFaults::parse(
            "disconnect-at=12,disconnect-lit=4,disconnect-on-light=5,error-at=3,drop-ok=0.01,bit-error=1e-5",
        )
        .unwrap();
        assert_eq!(f.disconnect_at, Some(12));
        assert_eq!((f.disconnect_lit, f.disconnect_on_light), (Some(4), Some(5)));
        assert_eq!(f.error_at, Some(3));
        assert_eq!(f.drop_ok, 0.01);
        assert!(BoardFaults::parse("drop-ok=3").is_err());
        assert!(BoardFaults::parse("reboot-at=3").unwrap_err().to_string().contains("known: disconnect-at"));
    }
}
