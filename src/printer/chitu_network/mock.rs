//! A mock networked ChiTu board on a UDP port: greets nobody before `M4001`, takes files with
//! `M28` / data datagrams / `M29` into its storage directory (checking each datagram's XOR byte and
//! offset, asking `resend` for what it lacks), lists them with `M20`, deletes with `M30`, and
//! prints a `.ctb` / `.cbddlp` / `.photon` started with `M6030` on the ChiTu board's clock
//! ([`crate::printer::chitu_board_mock`], the serial mock's too), reporting bytes in `M4000` and
//! journaling each exposed layer like the other mocks.
//!
//! Faults, as a busy LAN has them: `drop` loses datagrams either way, `reorder` holds a reply back
//! until after the next, `resend-at` makes the board refuse the K-th data datagram once. And as a
//! board has them, after layer K: `disconnect-at` (the board answers nothing for `disconnect-s`
//! real seconds, printing on), `reboot-at` (it forgets the print, the selection and who greeted
//! it, and answers nothing while it boots), `error-at` (it pauses, saying [`ERROR_WORDS`]).

use crate::printer::chitu_board_mock::{append_to, BoardFaults, BoardSim, StartRefused, Struck};
pub use crate::printer::chitu_board_mock::{ENDING_S, ERROR_WORDS, HOMING_S};
use crate::printer::chitu_network::udp::{parse_chunk, CHUNK};
use crate::printer::faults::{fault_list, FaultListError};
use crate::printer::journal::JournalEntry;
use std::collections::BTreeSet;
use std::fs::File;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The firmware version the mock reports.
pub const FIRMWARE: &str = "V4.13.2_LCDC";
/// Real seconds the board answers nothing after `disconnect-at`, unless `disconnect-s` says: longer
/// than a host at real speed waits for a command (its tries of 0.4 s), so any host sees the link go.
pub const DISCONNECT_S: f64 = 3.0;
/// Printer seconds a reboot takes (the board answers nothing meanwhile).
pub const BOOT_S: f64 = 5.0;

/// The lossy network the mock stands behind, and the board's own faults.
#[derive(Clone, Debug, PartialEq)]
pub struct NetFaults {
    /// Probability each datagram (in or out) is lost.
    pub drop: f64,
    /// Probability a reply is held back and sent after the next one.
    pub reorder: f64,
    /// The data datagram (1-based count of those received) the board refuses once with `resend`.
    pub resend_at: Option<u32>,
    /// After this layer the board answers nothing for `disconnect_s`, printing on.
    pub disconnect_at: Option<u32>,
    /// Real seconds the `disconnect_at` silence lasts.
    pub disconnect_s: f64,
    /// After this layer the board reboots: the print is forgotten.
    pub reboot_at: Option<u32>,
    /// After this layer the board pauses with [`ERROR_WORDS`].
    pub error_at: Option<u32>,
}

impl Default for NetFaults {
    fn default() -> NetFaults {
        NetFaults {
            drop: 0.0,
            reorder: 0.0,
            resend_at: None,
            disconnect_at: None,
            disconnect_s: DISCONNECT_S,
            reboot_at: None,
            error_at: None,
        }
    }
}

impl NetFaults {
    /// `drop=P,reorder=P,resend-at=K,disconnect-at=K,disconnect-s=S,reboot-at=K,error-at=K`.
    pub fn parse(list: &str) -> Result<NetFaults, FaultListError> {
        let mut f = NetFaults::default();
        for item in fault_list(list) {
            let item = item?;
            match item.name {
                "drop" => f.drop = item.probability()?,
                "reorder" => f.reorder = item.probability()?,
                "resend-at" => f.resend_at = Some(item.count()?),
                "disconnect-at" => f.disconnect_at = Some(item.layer()?),
                "disconnect-s" => f.disconnect_s = item.seconds(3600.0)?,
                "reboot-at" => f.reboot_at = Some(item.layer()?),
                "error-at" => f.error_at = Some(item.layer()?),
                _ => {
                    return Err(item.unknown(
                        "drop=P, reorder=P, resend-at=K, disconnect-at=K, disconnect-s=S, reboot-at=K, error-at=K",
                    ))
                }
            }
        }
        Ok(f)
    }

    fn board(&self) -> BoardFaults {
        BoardFaults { disconnect_at: self.disconnect_at, reboot_at: self.reboot_at, error_at: self.error_at }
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
        let journal = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let sim = BoardSim::new(
            o.time_scale,
            crate::printer::chitu_board_mock::Quirk::None,
            o.faults.board(),
            append_to(&o.journal)?,
            journal.clone(),
        );
        let mut b = Board {
            rng: fastrand::Rng::with_seed(o.seed),
            log_file: append_to(&o.command_log)?,
            o,
            sock,
            greeted: BTreeSet::new(),
            held: None,
            upload: None,
            data_seen: 0,
            resend_fired: false,
            silent_until: None,
            sim,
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

struct Board {
    o: ChituNetMockOptions,
    sock: UdpSocket,
    rng: fastrand::Rng,
    /// Hosts that sent `M4001`.
    greeted: BTreeSet<SocketAddr>,
    /// A reply held back by the `reorder` fault.
    held: Option<(Vec<u8>, SocketAddr)>,
    upload: Option<Upload>,
    data_seen: u32,
    resend_fired: bool,
    /// The board answers nothing until then (a link gone, a reboot).
    silent_until: Option<Instant>,
    sim: BoardSim,
    log_file: Option<File>,
}

impl Board {
    fn run(&mut self, stop: &AtomicBool) {
        let mut buf = vec![0u8; 65536];
        while !stop.load(Ordering::Relaxed) {
            let struck = self.sim.tick();
            self.wire(struck);
            let (n, from) = match self.sock.recv_from(&mut buf) {
                Ok(r) => r,
                Err(_) => continue,
            };
            if self.silent_until.is_some_and(|t| Instant::now() < t) || self.rng.f64() < self.o.faults.drop {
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

    /// What the network port does about faults that struck the board.
    fn wire(&mut self, struck: Vec<Struck>) {
        for s in struck {
            match s {
                Struck::Disconnect => {
                    self.log("<disconnected>");
                    self.silent_until =
                        Some(Instant::now() + Duration::from_secs_f64(self.o.faults.disconnect_s));
                }
                Struck::Reboot => {
                    // It comes back knowing nobody: a host greets it again with M4001.
                    self.log("<rebooted>");
                    self.greeted.clear();
                    self.upload = None;
                    self.held = None;
                    let boot = self.sim.real(BOOT_S).max(Duration::from_millis(50));
                    self.silent_until = Some(Instant::now() + boot);
                }
                Struck::Error => {
                    // Said on its own, to every host that greeted it.
                    for to in self.greeted.clone() {
                        self.say(ERROR_WORDS, to);
                    }
                }
            }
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
                let s = format!("ok '{}'", self.sim.selected().unwrap_or_default());
                self.say(&s, from)
            }
            "M114" => {
                let struck = self.sim.tick();
                self.wire(struck);
                let s = format!("ok X:0.000000 Y:0.000000 Z:{:.6} E:0.000000", self.sim.z());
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
                if let Some(p) = self.sim.printing() {
                    let s = format!("Error!File: {p} is opened");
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
            "M6030" => {
                let name = name_of(arg);
                match self.sim.start(&self.o.storage.join(&name), &name) {
                    Ok(()) => self.say("ok", from),
                    Err(StartRefused::Printing) => self.say("Error:printing now!", from),
                    Err(_) => self.say(&format!("Error:cann't open file {name}"), from),
                }
            }
            "M25" => match self.sim.pause() {
                true => self.say("ok", from),
                false => self.say("Error:It's not printing now!", from),
            },
            "M24" => {
                self.sim.resume();
                self.say("ok", from)
            }
            "M33" => match self.sim.stop() {
                true => self.say("ok", from),
                false => self.say("Error:It's not printing now!", from),
            },
            _ => self.say("ok", from),
        }
    }

    fn status(&mut self, from: SocketAddr) {
        let (c, struck) = self.sim.counter();
        self.wire(struck);
        let (a, b, paused) = c.map_or((0, 0, 0), |c| (c.counter, c.size, u8::from(c.paused)));
        let z = self.sim.z();
        let s = format!("ok B:0/0 E1:0/0 E2:0/0 X:0.000 Y:0.000 Z:{z:.3} F:0/0 D:{a}/{b}/{paused} T:0");
        self.say(&s, from);
    }
}
