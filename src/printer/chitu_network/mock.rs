//! A mock networked ChiTu board on a UDP port: greets nobody before `M4001`, takes files with
//! `M28` / data datagrams / `M29` into its storage directory (checking each datagram's XOR byte and
//! offset, asking `resend` for what it lacks), lists them with `M20`, deletes with `M30`, and
//! prints a `.ctb` / `.cbddlp` / `.photon` started with `M6030` on its own clock, reporting bytes in
//! `M4000` and journaling each exposed layer like the other mocks.
//!
//! Faults, as a busy LAN has them: `drop` loses datagrams either way, `reorder` holds a reply back
//! until after the next, `resend-at` makes the board refuse the K-th data datagram once.

use crate::printer::chitu_network::udp::{parse_chunk, CHUNK};
use crate::printer::faults::{fault_list, FaultListError};
use crate::printer::journal::{self, JournalEntry};
use crate::slice::format::JobReader;
use std::fs::File;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::ops::Range;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The firmware version the mock reports.
pub const FIRMWARE: &str = "V4.13.2_LCDC";
/// Printer seconds the board homes before the first layer.
pub const HOMING_S: f64 = 2.0;
/// Printer seconds the board ends a print after its last layer (it reports the whole file read).
pub const ENDING_S: f64 = 2.0;

/// The lossy network the mock stands behind.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NetFaults {
    /// Probability each datagram (in or out) is lost.
    pub drop: f64,
    /// Probability a reply is held back and sent after the next one.
    pub reorder: f64,
    /// The data datagram (1-based count of those received) the board refuses once with `resend`.
    pub resend_at: Option<u32>,
}

impl NetFaults {
    /// `drop=P,reorder=P,resend-at=K`.
    pub fn parse(list: &str) -> Result<NetFaults, FaultListError> {
        let mut f = NetFaults::default();
        for item in fault_list(list) {
            let item = item?;
            match item.name {
                "drop" => f.drop = item.probability()?,
                "reorder" => f.reorder = item.probability()?,
                "resend-at" => f.resend_at = Some(item.count()?),
                _ => return Err(item.unknown("drop=P, reorder=P, resend-at=K")),
            }
        }
        Ok(f)
    }
}

/// How to run a mock networked ChiTu board.
#[derive(Clone, Debug)]
pub struct ChituNetMockOptions {
    /// The UDP address to listen on.
    pub listen: SocketAddr,
    /// Where the board keeps its files.
    pub storage: PathBuf,
    /// Multiplies every layer time and the homing time.
    pub time_scale: f64,
    /// One JSON line per exposed layer is appended here.
    pub journal: Option<PathBuf>,
    /// Every command received is appended here (data datagrams as `<data offset len>`).
    pub command_log: Option<PathBuf>,
    /// The network's faults.
    pub faults: NetFaults,
    /// Seed for the fault generator.
    pub seed: u64,
}

impl ChituNetMockOptions {
    /// Defaults: time scale 0.001, no journal, no faults.
    pub fn new(listen: SocketAddr, storage: impl Into<PathBuf>) -> Self {
        ChituNetMockOptions {
            listen,
            storage: storage.into(),
            time_scale: 0.001,
            journal: None,
            command_log: None,
            faults: NetFaults::default(),
            seed: 1,
        }
    }
}

/// A running mock; stops when dropped.
pub struct ChituNetMock {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ChituNetMock {
    /// Bind the port and start the board thread.
    pub fn spawn(o: ChituNetMockOptions) -> std::io::Result<ChituNetMock> {
        let sock = UdpSocket::bind(o.listen)?;
        sock.set_read_timeout(Some(Duration::from_millis(5)))?;
        let addr = sock.local_addr()?;
        let open = |p: &Option<PathBuf>| -> std::io::Result<Option<File>> {
            p.as_ref().map(|p| std::fs::OpenOptions::new().create(true).append(true).open(p)).transpose()
        };
        let journal = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let mut b = Board {
            rng: fastrand::Rng::with_seed(o.seed),
            journal_file: open(&o.journal)?,
            log_file: open(&o.command_log)?,
            o,
            sock,
            greeted: Default::default(),
            held: None,
            upload: None,
            data_seen: 0,
            resend_fired: false,
            selected: None,
            print: None,
            journal: journal.clone(),
            z: 0.0,
        };
        let s = stop.clone();
        let thread = std::thread::Builder::new().name("mock-chitu-net".into()).spawn(move || b.run(&s))?;
        Ok(ChituNetMock { addr, stop, journal, thread: Some(thread) })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The layers exposed so far.
    pub fn journal(&self) -> Vec<JournalEntry> {
        self.journal.lock().map(|j| j.clone()).unwrap_or_default()
    }

    /// True while the board thread runs.
    pub fn is_running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stop the board.
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ChituNetMock {
    fn drop(&mut self) {
        self.stop();
    }
}

struct Upload {
    name: String,
    file: File,
    /// The next offset the board wants.
    want: u64,
    /// Where the last datagram written began (a repeat of it, its `ok` lost, is answered `ok`).
    last: Option<u64>,
}

struct Print {
    name: String,
    reader: Box<dyn JobReader>,
    spans: Vec<Range<u64>>,
    size: u64,
    /// `None` while homing.
    layer: Option<u32>,
    ending: bool,
    phase_end: Instant,
    paused: Option<Duration>,
}

struct Board {
    o: ChituNetMockOptions,
    sock: UdpSocket,
    rng: fastrand::Rng,
    /// Hosts that sent `M4001`.
    greeted: std::collections::BTreeSet<SocketAddr>,
    /// A reply held back by the `reorder` fault.
    held: Option<(Vec<u8>, SocketAddr)>,
    upload: Option<Upload>,
    data_seen: u32,
    resend_fired: bool,
    selected: Option<String>,
    print: Option<Print>,
    journal_file: Option<File>,
    log_file: Option<File>,
    journal: Arc<Mutex<Vec<JournalEntry>>>,
    z: f32,
}

impl Board {
    fn run(&mut self, stop: &AtomicBool) {
        let mut buf = vec![0u8; 65536];
        while !stop.load(Ordering::Relaxed) {
            self.tick();
            let (n, from) = match self.sock.recv_from(&mut buf) {
                Ok(r) => r,
                Err(_) => continue,
            };
            if self.rng.f64() < self.o.faults.drop {
                continue;
            }
            let d = buf[..n].to_vec();
            if parse_chunk(&d).is_some() {
                match self.upload.is_some() {
                    true => self.data(&d, from),
                    // Data for a file that is not open (its M28 was lost): nothing is written.
                    false => self.say("Error:no file open for writing", from),
                }
                continue;
            }
            let line = String::from_utf8_lossy(&d).trim_matches(['\0', '\r', '\n', ' ']).to_string();
            if line.is_empty() {
                continue;
            }
            self.command(&line, from);
        }
    }

    /// Send one reply line as one datagram, through the lossy network.
    fn say(&mut self, line: &str, to: SocketAddr) {
        if self.rng.f64() < self.o.faults.drop {
            return;
        }
        let d = format!("{line}\r\n").into_bytes();
        if self.held.is_none() && self.rng.f64() < self.o.faults.reorder {
            self.held = Some((d, to));
            return;
        }
        let _ = self.sock.send_to(&d, to);
        if let Some((h, to)) = self.held.take() {
            let _ = self.sock.send_to(&h, to);
        }
    }

    fn log(&mut self, line: &str) {
        if let Some(f) = &mut self.log_file {
            let _ = writeln!(f, "{line}");
        }
    }

    fn scaled(&self, printer_s: f64) -> Duration {
        Duration::from_secs_f64((printer_s * self.o.time_scale).max(0.0))
    }

    fn files(&self) -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = std::fs::read_dir(&self.o.storage)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let m = e.metadata().ok().filter(|m| m.is_file())?;
                Some((e.file_name().to_string_lossy().into_owned(), m.len()))
            })
            .collect();
        v.sort();
        v
    }

    /// One upload datagram: written when it is at the offset wanted.
    fn data(&mut self, d: &[u8], from: SocketAddr) {
        let Some((data, offset)) = parse_chunk(d) else { return };
        let (offset, len) = (offset as u64, data.len() as u64);
        self.data_seen += 1;
        self.log(&format!("<data {offset} {len}>"));
        if self.o.faults.resend_at == Some(self.data_seen) && !self.resend_fired {
            self.resend_fired = true;
            let want = self.upload.as_ref().map_or(0, |u| u.want);
            return self.say(&format!("resend {want},offset error:{offset}"), from);
        }
        let Some(u) = self.upload.as_mut() else { return };
        if offset == u.want && len <= CHUNK as u64 {
            if u.file.write_all(data).is_err() {
                return self.say("Error:write dat", from);
            }
            u.last = Some(offset);
            u.want += len;
            self.say("ok", from);
        } else if u.last == Some(offset) {
            // Its `ok` was lost: written already.
            self.say("ok", from);
        } else {
            let want = u.want;
            self.say(&format!("resend {want}"), from);
        }
    }

    fn command(&mut self, line: &str, from: SocketAddr) {
        self.log(line);
        let word = line.split_whitespace().next().unwrap_or("").to_ascii_uppercase();
        let arg = line[line.find(char::is_whitespace).unwrap_or(line.len())..].trim();
        let name_of =
            |a: &str| a.trim_matches('\'').trim_start_matches(':').trim_start_matches('/').to_string();
        if word == "M4001" {
            self.greeted.insert(from);
            return self.say("ok X:0.00125 Y:0.00125 Z:0.00125 E:0.0 T:0/0/0/0/0 U:'UTF-8' B:0", from);
        }
        if word == "M99999" {
            return self.say(
                "ok MAC:00:00:00:00:00:01 IP:127.0.0.1 VER:V1.0.0 ID:00,00,00,00,00,00,00,01 NAME:mock-chitu",
                from,
            );
        }
        // All the commands that you can't follow are unresponsive: nothing before `M4001`.
        if !self.greeted.contains(&from) {
            return;
        }
        match word.as_str() {
            "M4002" => self.say(&format!("ok {FIRMWARE}"), from),
            "M4000" => self.status(from),
            "M4006" => {
                let s = format!("ok '{}'", self.selected.clone().unwrap_or_default());
                self.say(&s, from)
            }
            "M114" => {
                self.tick();
                let s = format!("ok X:0.000000 Y:0.000000 Z:{:.6} E:0.000000", self.z);
                self.say(&s, from)
            }
            "M22" => self.say("ok", from),
            "M20" => {
                self.say("Begin file list", from);
                for (n, s) in self.files() {
                    self.say(&format!("{n} {s}"), from);
                }
                self.say("End file list", from);
                self.say("ok N:0", from);
            }
            "M30" => {
                let name = name_of(arg);
                match std::fs::remove_file(self.o.storage.join(&name)) {
                    Ok(()) => self.say("ok", from),
                    Err(_) => self.say(&format!("Error:Delete failed, file {name} not found"), from),
                }
            }
            "M28" => {
                let name = name_of(arg);
                if let Some(p) = &self.print {
                    let s = format!("Error!File: {} is opened", p.name);
                    return self.say(&s, from);
                }
                match File::create(self.o.storage.join(&name)) {
                    Ok(file) => {
                        self.upload = Some(Upload { name, file, want: 0, last: None });
                        self.say("ok", from)
                    }
                    Err(e) => self.say(&format!("Error:{e}"), from),
                }
            }
            "M29" => {
                if let Some(u) = self.upload.take() {
                    let _ = u.file.sync_all();
                    self.log(&format!("<closed {} at {} bytes>", u.name, u.want));
                }
                self.say("ok", from)
            }
            "M6030" => self.start(&name_of(arg), from),
            "M25" => match &mut self.print {
                Some(p) if p.paused.is_none() => {
                    p.paused = Some(p.phase_end.saturating_duration_since(Instant::now()));
                    self.say("ok", from)
                }
                _ => self.say("Error:It's not printing now!", from),
            },
            "M24" => {
                if let Some(p) = &mut self.print {
                    if let Some(left) = p.paused.take() {
                        p.phase_end = Instant::now() + left;
                    }
                }
                self.say("ok", from)
            }
            "M33" => {
                if self.print.take().is_some() {
                    self.say("ok", from)
                } else {
                    self.say("Error:It's not printing now!", from)
                }
            }
            _ => self.say("ok", from),
        }
    }

    fn start(&mut self, name: &str, from: SocketAddr) {
        if self.print.is_some() {
            return self.say("Error:printing now!", from);
        }
        let path = self.o.storage.join(name);
        let opened = crate::slice::format::open(&path);
        // The firmware opens only its own formats.
        let reads = crate::printer::chitu_board::READS;
        match opened {
            Ok(reader) if reads.contains(&reader.header().format.format) => {
                let spans = reader.layer_spans();
                let size = std::fs::metadata(&path).map_or(0, |m| m.len());
                let phase_end = Instant::now() + self.scaled(HOMING_S);
                self.selected = Some(name.to_string());
                self.print = Some(Print {
                    name: name.to_string(),
                    reader,
                    spans,
                    size,
                    layer: None,
                    ending: false,
                    phase_end,
                    paused: None,
                });
                self.say("ok", from)
            }
            _ => self.say(&format!("Error:cann't open file {name}"), from),
        }
    }

    fn status(&mut self, from: SocketAddr) {
        self.tick();
        let (a, b, paused) = match &self.print {
            None => (0, 0, 0),
            Some(p) => {
                let read = if p.ending { p.size } else { p.layer.map_or(0, |l| p.spans[l as usize].end) };
                (read, p.size, u8::from(p.paused.is_some()))
            }
        };
        let s =
            format!("ok B:0/0 E1:0/0 E2:0/0 X:0.000 Y:0.000 Z:{:.3} F:0/0 D:{a}/{b}/{paused} T:0", self.z);
        self.say(&s, from);
    }

    /// Run every phase that has ended by now.
    fn tick(&mut self) {
        loop {
            let now = Instant::now();
            let Some(p) = &mut self.print else { return };
            if p.paused.is_some() || now < p.phase_end {
                return;
            }
            if p.ending {
                self.print = None;
                return;
            }
            if let Some(index) = p.layer {
                if let Ok(layer) = p.reader.layer(index) {
                    self.z = layer.z_mm;
                    let e = JournalEntry::of_layer(&p.name, &layer);
                    journal::record(e, self.journal_file.as_mut(), &self.journal);
                }
            }
            let next = p.layer.map_or(0, |i| i + 1);
            if next as usize >= p.spans.len() {
                p.ending = true;
                p.phase_end = now + Duration::from_secs_f64((ENDING_S * self.o.time_scale).max(0.0));
                continue;
            }
            let secs = p.reader.layer_settings(next).map_or(0.0, |l| l.seconds());
            p.layer = Some(next);
            p.phase_end = now + Duration::from_secs_f64((secs * self.o.time_scale).max(0.0));
        }
    }
}
